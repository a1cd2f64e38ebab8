"""Strings that become file names: one character set, and the one join of an output name under its folder."""

from __future__ import annotations

import re
from pathlib import Path

from input_guard.errors import UntrustedInputError
from input_guard.limits import MAX_NAME_LENGTH

#: a file-name component: starts with a letter or digit, then letters, digits, '.', '_', '-'; no '..'
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


def name_problem(name: str) -> str | None:
    """Why ``name`` cannot be a file-name component, or None when it can."""
    if not name:
        return "is empty"
    if len(name) > MAX_NAME_LENGTH:
        return f"is longer than {MAX_NAME_LENGTH} characters"
    if not _NAME.fullmatch(name):
        return "holds characters other than A-Z a-z 0-9 . _ - (or does not start with a letter or digit)"
    if ".." in name:
        return "holds '..'"
    return None


def check_name(name: str, where: str) -> str:
    """``name`` when it is a safe file-name component, else UntrustedInputError naming ``where``."""
    problem = name_problem(name)
    if problem is not None:
        raise UntrustedInputError(f"{where}: {name[:80]!r} {problem}: refused as part of an output file name")
    return name


def output_path(out: str | Path, *parts: str) -> Path:
    """``out/part/...`` for safe name components only, refused (UntrustedInputError) unless it stays under ``out``
    once resolved (symbolic links included)."""
    out = Path(out)
    for part in parts:
        check_name(part, f"{out}: output name")
    target = out.joinpath(*parts)
    root = out.resolve()
    if not target.resolve().is_relative_to(root) or target.resolve() == root:
        raise UntrustedInputError(f"{out}: output name {'/'.join(parts)!r} resolves outside the output folder")
    return target
