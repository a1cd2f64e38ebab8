"""Size limits of untrusted inputs (docs/architecture.md, "Untrusted inputs").

KITTI images are 375 x 1242 (0.47 Mpx), Cityscapes 1024 x 2048 (2.1 Mpx); the limits leave room for any
camera of the kind while keeping one frame's arrays (RGB, ADI, masks, depth, normals) within ~200 MB.
OpenCV's own limit (CV_IO_MAX_IMAGE_PIXELS, 2^30 pixels) would let a 0.9 MB PNG cost gigabytes.
"""

from __future__ import annotations

from pathlib import Path

from input_guard.errors import UntrustedInputError

#: most frames a cache may declare
MAX_FRAMES = 1_000_000
#: largest image height or width (cache frames and decoded images), pixels
MAX_IMAGE_SIDE = 8192
#: most pixels of one image (cache frame or decoded image): 2^24, e.g. 4096 x 4096
MAX_IMAGE_PIXELS = 2**24
#: longest frame id or category (characters)
MAX_NAME_LENGTH = 128


def check_image_size(path: str | Path, height: int, width: int, what: str = "image") -> None:
    """UntrustedInputError unless 1 <= height, width <= MAX_IMAGE_SIDE and height * width <= MAX_IMAGE_PIXELS."""
    if height < 1 or width < 1:
        raise UntrustedInputError(f"{path}: {what} declares {height} x {width} pixels (H x W): empty")
    if height > MAX_IMAGE_SIDE or width > MAX_IMAGE_SIDE or height * width > MAX_IMAGE_PIXELS:
        raise UntrustedInputError(
            f"{path}: {what} declares {height} x {width} pixels (H x W), over the limit of {MAX_IMAGE_SIDE} "
            f"pixels a side and {MAX_IMAGE_PIXELS} pixels in all (input_guard.limits)"
        )
