"""readers.images.read_image on the real road-benchmark PNGs and on the PNG kinds it must tell apart."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from adi_prep.readers import KittiFormatError
from adi_prep.readers.images import read_image


def test_real_camera_image_is_rgb_with_opencvs_pixels(road_sample_root: Path) -> None:
    path = road_sample_root / "training" / "image_2" / "um_000000.png"
    img = read_image(path)
    bgr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)  # the independent decode: BGR, channels swapped here
    assert img.dtype == np.uint8 and img.shape == (375, 1242, 3)
    assert np.array_equal(img, bgr[:, :, ::-1])


def test_real_ground_truth_png_is_read_as_colour(road_sample_root: Path) -> None:
    path = next((road_sample_root / "training" / "gt_image_2").glob("um_road_*.png"))
    img = read_image(path)
    assert np.array_equal(img, cv2.imread(str(path), cv2.IMREAD_UNCHANGED)[:, :, ::-1])


@pytest.mark.parametrize("kind", ["grey", "rgba", "rgb"])
def test_grey_rgba_and_rgb_pngs(tmp_path: Path, kind: str) -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (7, 9, 3), dtype=np.uint8)
    path = tmp_path / f"{kind}.png"
    if kind == "grey":
        cv2.imwrite(str(path), rgb[:, :, 0])
        assert np.array_equal(read_image(path), rgb[:, :, 0])
        return
    bgr = rgb[:, :, ::-1]
    if kind == "rgba":
        bgr = np.dstack([bgr, rng.integers(0, 256, (7, 9), dtype=np.uint8)])
    cv2.imwrite(str(path), bgr)
    assert np.array_equal(read_image(path), rgb)  # alpha dropped, channels RGB


def test_16_bit_and_truncated_pngs_are_errors_naming_the_file(tmp_path: Path) -> None:
    deep = tmp_path / "deep.png"
    cv2.imwrite(str(deep), np.full((4, 5, 3), 40000, dtype=np.uint16))
    with pytest.raises(KittiFormatError, match="8-bit"):
        read_image(deep)
    good = tmp_path / "good.png"
    cv2.imwrite(str(good), np.random.default_rng(1).integers(0, 256, (60, 80, 3), dtype=np.uint8))
    cut = tmp_path / "cut.png"
    cut.write_bytes(good.read_bytes()[:300])
    with pytest.raises(KittiFormatError, match="cut.png"):
        read_image(cut)
