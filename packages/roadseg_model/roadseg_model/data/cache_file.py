"""Opening an adi-prep cache for reading: the error every data module raises and the validated open
(input_guard.validate_cache runs before anything is read; docs/architecture.md, "Cache")."""

from __future__ import annotations

from pathlib import Path

import h5py
from input_guard import UntrustedInputError, validate_cache


class DataError(ValueError):
    """A cache that cannot be read as documented; the message starts with the file path."""


def open_cache(path: str | Path) -> h5py.File:
    """h5py.File(path, 'r') validated (input_guard), a truncated, non-HDF5 or refused file being a DataError that
    names it."""
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise DataError(f"{path}: not a readable HDF5 cache (truncated or damaged?): {exc}") from None
    try:
        validate_cache(f, path)
    except UntrustedInputError as exc:
        f.close()
        raise DataError(str(exc)) from None
    except (OSError, KeyError) as exc:
        f.close()
        raise DataError(f"{path}: damaged cache metadata ({exc})") from None
    return f
