"""The registry of input sources by name (the KISS-ICP pattern: one module per dataset behind one factory).

A source kind is registered with :func:`register_source` (the built-in ones on first use; a package can add its
own through the ``adi_prep.sources`` entry-point group, each entry point naming a :class:`SourceKind`).
:func:`open_source` opens a path with the kind named, or the one kind whose ``detect`` accepts it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib import import_module, metadata
from pathlib import Path
from typing import Any

from adi_prep.readers.errors import InputFormatError
from adi_prep.sources.protocol import Source

#: the built-in kinds: name -> module defining ``KIND`` (imported on first use: opening one source never imports
#: the readers of the others, e.g. rosbags)
BUILTIN: dict[str, str] = {
    "kitti": "adi_prep.sources.kitti_raw",
    "rig": "adi_prep.sources.rig",
    "bag": "adi_prep.sources.bag",
}
ENTRY_POINT_GROUP = "adi_prep.sources"


@dataclass(frozen=True)
class SourceKind:
    """A kind of input: how to recognise a path of it, how to open it, and the options it takes."""

    name: str
    summary: str  # one line for `adi-prep sources` and the help texts
    detect: Callable[[Path], bool]  # whether a path is of this kind (cheap: names and headers only)
    open: Callable[[Path, Mapping[str, Any]], Source]  # (path, options) -> the source
    options: tuple[str, ...] = ()  # the option names ``open`` accepts (others are refused)


class SourceRegistry:
    """Source kinds by name; the built-in kinds and the entry points are loaded on first use."""

    def __init__(self) -> None:
        self._kinds: dict[str, SourceKind] = {}
        self._loaded = False

    def register(self, kind: SourceKind, replace: bool = False) -> None:
        """Add a kind (a name already taken raises ValueError unless ``replace``)."""
        if kind.name in self._kinds and not replace and self._kinds[kind.name] is not kind:
            raise ValueError(f"a source kind {kind.name!r} is registered already")
        self._kinds[kind.name] = kind

    def unregister(self, name: str) -> None:
        """Remove a kind (tests that register their own)."""
        self._kinds.pop(name, None)

    def _load(self) -> None:
        if self._loaded:
            return
        self._loaded = True
        for name, module in BUILTIN.items():
            if name not in self._kinds:
                self.register(import_module(module).KIND)
        for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
            kind = ep.load()
            if not isinstance(kind, SourceKind):
                raise TypeError(f"entry point {ep.name} = {ep.value}: not a SourceKind")
            if kind.name not in self._kinds:
                self.register(kind)

    def kinds(self) -> dict[str, SourceKind]:
        """Every registered kind by name."""
        self._load()
        return dict(self._kinds)

    def get(self, name: str) -> SourceKind:
        """The kind of that name (ValueError listing the registered ones otherwise)."""
        kinds = self.kinds()
        if name not in kinds:
            raise ValueError(f"unknown source kind {name!r}; registered: {', '.join(sorted(kinds))}")
        return kinds[name]

    def detect(self, path: Path) -> SourceKind:
        """The one kind that accepts ``path`` (InputFormatError when none or several do)."""
        hits = [k for k in self.kinds().values() if k.detect(path)]
        if len(hits) == 1:
            return hits[0]
        if not hits:
            raise InputFormatError(path, f"not an input of any registered kind ({', '.join(sorted(self._kinds))})")
        raise InputFormatError(path, f"ambiguous input: {', '.join(k.name for k in hits)} all accept it; name one")

    def open(self, path: str | Path, kind: str | None = None, options: Mapping[str, Any] | None = None) -> Source:
        """Open ``path`` as the named kind (or the detected one) with its options."""
        path = Path(path)
        k = self.get(kind) if kind is not None else self.detect(path)
        opts = dict(options or {})
        unknown = sorted(set(opts) - set(k.options))
        if unknown:
            raise ValueError(f"source kind {k.name!r} takes no option {', '.join(unknown)}")
        return k.open(path, opts)


#: the registry the CLI and the cache commands use
REGISTRY = SourceRegistry()


def register_source(kind: SourceKind, replace: bool = False) -> None:
    """Register a source kind in the default registry."""
    REGISTRY.register(kind, replace)


def open_source(path: str | Path, kind: str | None = None, options: Mapping[str, Any] | None = None) -> Source:
    """Open an input through the default registry (``kind`` None: detected)."""
    return REGISTRY.open(path, kind, options)
