"""The pipeline's import contract (docs/architecture.md): a stage imports only the stages before it.

adi_prep: readers -> navigation -> geometry -> adi -> sources -> cache; synth (the synthetic world) may use them
all, and nothing in adi_prep imports synth. roadseg_model imports of adi_prep only the modules both packages share
(SHARED_MODULES: the cache format, the contract between the packages, and the base layer). input_guard (the
checks of untrusted inputs both libraries share) imports only the standard library, numpy, h5py, the cache
format and the base layer. The shared modules themselves import only the standard library, numpy, h5py and each
other, so that importing them never pulls in the rest of adi_prep (or torch into adi_prep). The CLI (roadseg_cli)
may import anything. An AST walk over every module, so the test also fails on an import inside a function.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ADI_ORDER = ["readers", "navigation", "geometry", "adi", "sources", "cache", "synth"]
#: modules allowed to break the order, with the reason; the list may only shrink
ALLOWED: dict[str, str] = {}


def imported_modules(path: Path) -> list[tuple[int, str]]:
    """(line, absolute name) of every import in a file; ``from a.b import c`` gives 'a.b.c' (c may be a module)."""
    tree = ast.parse(path.read_text(), str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out += [(node.lineno, f"{node.module}.{a.name}") for a in node.names]
    return out


#: the adi_prep modules roadseg_model and input_guard may import, with the reason
SHARED_MODULES: dict[str, str] = {
    "adi_prep.cache_format": "the cache format is the contract between the packages: one definition of every "
    "dataset, dtype, shape, chunking and attribute, and the writing functions of the toy caches",
    "adi_prep.base": "the base layer (rotations, Earth model, atomic writes, HDF5 strings) every stage shares",
}


def _shared(mod: str, allowed: tuple[str, ...] = tuple(SHARED_MODULES)) -> bool:
    """Whether ``mod`` is one of ``allowed`` or inside it."""
    return any(mod == m or mod.startswith(m + ".") for m in allowed)


def stage_of(module: str) -> str | None:
    """'navigation' for adi_prep.navigation.x, None for modules outside adi_prep's stages."""
    parts = module.split(".")
    return parts[1] if parts[0] == "adi_prep" and len(parts) > 1 and parts[1] in ADI_ORDER else None


def violations(root: Path = ROOT) -> list[str]:
    """Every import against the contract, as 'file:line: what'."""
    out = _stage_order(root)
    out += [
        v
        for v in _top_level_imports(
            root / "packages" / "roadseg_model", root, "adi_prep", "roadseg_model imports adi_prep"
        )
        if not _shared(v.rsplit("(", 1)[1].rstrip(")"))
    ]
    out += _synthetic_world_users(root)
    out += _input_guard_imports(root)
    out += _shared_module_imports(root)
    # the libraries know no UI toolkit: the CLI is click
    out += _top_level_imports(root / "packages", root, "click", "a library module imports click")
    return out


#: what input_guard may import besides the standard library
GUARD_DEPENDENCIES = ("numpy", "h5py", "input_guard")
#: what the shared modules (and adi_prep/__init__.py, which importing them runs) may import besides the standard
#: library and each other
SHARED_DEPENDENCIES = ("numpy", "h5py")


def _light(mod: str, tops: tuple[str, ...], shared: tuple[str, ...]) -> bool:
    """Whether ``mod`` is in the standard library, under one of the packages ``tops`` or a shared module."""
    import sys

    top = mod.split(".")[0]
    return top in tops or top in sys.stdlib_module_names or _shared(mod, shared)


def _input_guard_imports(root: Path) -> list[str]:
    """input_guard modules importing anything but the standard library, numpy, h5py, the cache format and the
    base layer."""
    out = []
    for path in sorted((root / "packages" / "input_guard").rglob("*.py")):
        for line, mod in imported_modules(path):
            if not _light(mod, GUARD_DEPENDENCIES, ("adi_prep.cache_format", "adi_prep.base")):
                out.append(f"{path.relative_to(root)}:{line}: input_guard imports {mod}")
    return out


def _shared_module_imports(root: Path) -> list[str]:
    """Shared modules (and adi_prep's __init__) importing anything but the standard library, numpy, h5py and
    the other shared modules."""
    pkg = root / "packages" / "adi_prep"
    files = [pkg / "adi_prep" / "__init__.py"]
    for mod in SHARED_MODULES:
        rel = Path(*mod.split("."))
        files += [pkg / rel.with_suffix(".py"), *sorted((pkg / rel).rglob("*.py"))]
    out = []
    for path in (p for p in files if p.is_file()):
        for line, mod in imported_modules(path):
            if not _light(mod, SHARED_DEPENDENCIES, tuple(SHARED_MODULES)):
                out.append(f"{path.relative_to(root)}:{line}: a shared module imports {mod}")
    return out


def _stage_order(root: Path) -> list[str]:
    """adi_prep modules importing a later stage."""
    out = []
    pkg = root / "packages" / "adi_prep" / "adi_prep"
    for path in sorted(pkg.rglob("*.py")):
        rel = path.relative_to(root / "packages" / "adi_prep").as_posix()
        here = stage_of(".".join(path.relative_to(pkg.parent).with_suffix("").parts))
        if rel in ALLOWED or here is None:
            continue
        for line, mod in imported_modules(path):
            there = stage_of(mod)
            if there is not None and ADI_ORDER.index(there) > ADI_ORDER.index(here):
                out.append(f"{rel}:{line}: stage '{here}' imports the later stage '{there}' ({mod})")
    return out


def _top_level_imports(base: Path, root: Path, package: str, what: str) -> list[str]:
    """Modules under ``base`` importing ``package`` (or a module of it)."""
    out = []
    for path in sorted(base.rglob("*.py")):
        for line, mod in imported_modules(path):
            if mod.split(".")[0] == package:
                out.append(f"{path.relative_to(root)}:{line}: {what} ({mod})")
    return out


#: the CLI modules that may build synthetic inputs (the synthetic-world command, the ablation and the benchmarks)
SYNTH_USERS = ("roadseg_cli/adi_prep_cmds/synth_cmd.py", "roadseg_cli/ablation.py", "roadseg_cli/benchmarks/")
FIXTURES = ("adi_prep.synth", "adi_prep._testing", "roadseg_model._testing")


def _synthetic_world_users(root: Path) -> list[str]:
    """Imports of the synthetic world or the test fixtures from where they do not belong."""
    out = []
    for base in (root / "packages", root / "cli"):
        for path in sorted(base.rglob("*.py")):
            rel = path.relative_to(root).as_posix()
            inside = "/adi_prep/synth/" in rel or "/_testing/" in rel
            allowed = any(rel.startswith("cli/" + u) for u in SYNTH_USERS)
            for line, mod in imported_modules(path):
                if mod.startswith(FIXTURES) and not inside and not allowed:
                    out.append(f"{rel}:{line}: imports the synthetic world or a test fixture ({mod})")
    return out


def test_stages_import_only_earlier_stages():
    assert violations() == []


def test_the_contract_test_catches_a_violation(tmp_path):
    """Show that it can fail: a readers module importing the cache stage, and roadseg_model importing adi_prep."""
    fake = tmp_path / "packages" / "adi_prep" / "adi_prep"
    (fake / "readers").mkdir(parents=True)
    (fake / "readers" / "bad.py").write_text("def f():\n    from adi_prep.cache.writer import CacheWriter\n")
    model = tmp_path / "packages" / "roadseg_model" / "roadseg_model"
    model.mkdir(parents=True)
    (model / "bad.py").write_text("import adi_prep.readers\n")
    (model / "fixture.py").write_text("from roadseg_model._testing.toy_cache import write_cache\n")
    found = violations(tmp_path)
    assert len(found) == 3, found
    assert "stage 'readers' imports the later stage 'cache'" in found[0] and ":2:" in found[0]
    assert "roadseg_model imports adi_prep" in found[1]
    assert "fixture.py:1: imports the synthetic world or a test fixture" in found[2]


def test_allowed_exceptions_still_exist():
    gone = [rel for rel in ALLOWED if not (ROOT / "packages" / "adi_prep" / rel).is_file()]
    assert not gone, f"remove from ALLOWED: {gone}"


def test_the_architecture_figure_draws_the_enforced_order():
    import runpy

    fig = runpy.run_path(str(ROOT / "docs" / "architecture_figure.py"), run_name="figure")
    assert fig["STAGES"] == ADI_ORDER


def test_the_contract_test_catches_input_guard_importing_a_library(tmp_path):
    guard = tmp_path / "packages" / "input_guard" / "input_guard"
    guard.mkdir(parents=True)
    (guard / "bad.py").write_text("import json\nimport numpy\n\n\ndef f():\n    import torch\n")
    found = _input_guard_imports(tmp_path)
    assert len(found) == 1 and "bad.py:6: input_guard imports torch" in found[0], found


def test_roadseg_model_and_input_guard_import_only_the_shared_modules_of_adi_prep(tmp_path):
    """Show that the exceptions are exact: the cache format is allowed, the cache writer beside it is not, and a
    shared module that imports the rest of adi_prep (or torch) is a violation."""
    model = tmp_path / "packages" / "roadseg_model" / "roadseg_model"
    model.mkdir(parents=True)
    (model / "ok.py").write_text("from adi_prep import cache_format as fmt\nimport adi_prep.cache_format\n")
    (model / "bad.py").write_text("from adi_prep.cache import writer\n\n\ndef f():\n    import adi_prep\n")
    guard = tmp_path / "packages" / "input_guard" / "input_guard"
    guard.mkdir(parents=True)
    (guard / "ok.py").write_text(
        "from adi_prep.cache_format import FRAME_ARRAYS\nfrom adi_prep.base.hdf5 import as_str\n"
    )
    (guard / "bad.py").write_text("from adi_prep.cache.writer import CacheError\n")
    shared = tmp_path / "packages" / "adi_prep" / "adi_prep"
    shared.mkdir(parents=True)
    (shared / "__init__.py").write_text("import json\n")
    (shared / "cache_format.py").write_text(
        "import h5py\nfrom adi_prep.base import x\nfrom adi_prep.cache import writer\n"
    )
    (shared / "base").mkdir()
    (shared / "base" / "so3.py").write_text("import numpy\nimport torch\n")
    found = sorted(violations(tmp_path))
    assert found == [
        "packages/adi_prep/adi_prep/base/so3.py:2: a shared module imports torch",
        "packages/adi_prep/adi_prep/cache_format.py:3: a shared module imports adi_prep.cache.writer",
        "packages/input_guard/input_guard/bad.py:1: input_guard imports adi_prep.cache.writer.CacheError",
        "packages/roadseg_model/roadseg_model/bad.py:1: roadseg_model imports adi_prep (adi_prep.cache.writer)",
        "packages/roadseg_model/roadseg_model/bad.py:5: roadseg_model imports adi_prep (adi_prep)",
    ], found
