"""The interface every input source implements: a :class:`Source` (opened once, in the main process) and the
small, picklable :class:`FrameReader` it hands to the workers that compute the frames.

A source gives neutral records only (sources.record): its frames in time order, its camera, its navigation
records, the cache parameters that say where it came from, and a reader of one frame's scan, image and label
by the keys of its FrameRefs. The cache runner, `inspect`, `poses` and the CLI use nothing else of it, so a new
kind of input is one module and one :func:`sources.registry.register_source` call.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from adi_prep.sources.record import CameraRecord, FrameRef, NavigationRecords

#: a scan with fewer points is empty or truncated, not data: a real HDL-64E sweep has ~120,000, the synthetic
#: world's smallest test drives ~1,000 (README "Data layout")
MIN_SCAN_POINTS = 100


class FrameReader(Protocol):
    """Reads one frame's data by key; picklable and small (it travels with every job to the workers).

    Errors: InputFormatError naming the file (or the bag and topic) and the problem.
    """

    def read_scan(self, key: str) -> np.ndarray:
        """(N, 4) float32 x, y, z (m, LiDAR frame) and intensity (0..1)."""
        ...

    def read_point_times(self, key: str) -> np.ndarray | None:
        """(N,) float64 each point's time relative to its frame's ``t_ns`` (s), where the scanner recorded one
        (None: deskew takes it from the azimuth)."""
        ...

    def read_image(self, key: str) -> np.ndarray:
        """(H, W, 3) uint8 RGB for the source's rectified pinhole camera (undistorted)."""
        ...

    def image_size(self, key: str) -> tuple[int, int]:
        """(H, W) of an image without decoding it where the format allows."""
        ...

    def read_label(self, key: str, H: int, W: int) -> np.ndarray:
        """(H, W) uint8 training label: 1 road, 0 not road, 255 unknown (adi.targets)."""
        ...


@runtime_checkable
class Source(Protocol):
    """One input (a KITTI raw drive, a rig folder, a bag ...) as neutral records."""

    kind: str  # the registry name of its kind
    location: str  # the path it was opened from, absolute (recorded in the cache)

    def frames(self) -> list[FrameRef]:
        """Every frame in time order (the positions ``--frames A:B`` selects from)."""
        ...

    def camera(self) -> CameraRecord:
        """The camera of the images, its rectification and its extrinsics (one for the whole source)."""
        ...

    def navigation(self) -> NavigationRecords:
        """The navigation records the poses are estimated from (or taken from, for given poses)."""
        ...

    def reader(self) -> FrameReader:
        """The reader of this source's frames."""
        ...

    def problems(self) -> list[str]:
        """What was found wrong but not fatal while opening (e.g. scan times taken from another clock)."""
        ...

    def cache_params(self) -> dict:
        """The cache parameters that describe where the frames came from (merged into the cache's params)."""
        ...

    def cache_attrs(self) -> dict:
        """Root attributes of the cache besides the format's own (e.g. ``drive``: the input's path)."""
        ...

    def describe(self) -> tuple[str, list[str]]:
        """A human summary for `adi-prep inspect` (what it holds, what the cache commands would use) and the
        problems found."""
        ...
