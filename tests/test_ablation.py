"""The ablation glue: dark/bright split by luminance, seed averaging, the Table 1 layout."""

from __future__ import annotations

import h5py
import numpy as np
from roadseg_cli.ablation import PAPER_ROWS, _luminance_split, _mean_over_seeds, markdown_table


def test_luminance_split_uses_the_evaluated_pixels(tmp_path) -> None:
    path = tmp_path / "val.h5"
    rgb = np.zeros((4, 2, 2, 3), np.uint8)
    rgb[0] = 10
    rgb[1] = 200
    rgb[2] = 60
    rgb[3, 0] = 250  # bright top row, but not evaluated
    rgb[3, 1] = 20
    label = np.ones((4, 2, 2), np.uint8)
    label[3, 0] = 255
    with h5py.File(path, "w") as f:
        f["rgb"] = rgb
        f["label"] = label
        f["frame_ids"] = np.array([b"a", b"b", b"c", b"d"])
    # luminance of grey v is v (0.299 + 0.587 + 0.114 = 1): a 10, b 200, c 60, d 20 -> median 40
    assert _luminance_split(path) == {"a": "dark", "b": "bright", "c": "bright", "d": "dark"}


def test_mean_over_seeds_and_table() -> None:
    m = {"MaxF": 80.0, "AP": 70.0, "PRE": 75.0, "REC": 85.0, "FPR": 5.0, "FNR": 15.0, "threshold": 0.5}
    m2 = dict(m, MaxF=90.0)
    mean = _mean_over_seeds([{"overall": m, "dark": m}, {"overall": m2, "dark": m2, "bright": m2}])
    assert mean["overall"]["MaxF"] == 85.0 and mean["overall"]["MaxF_std"] == 5.0
    assert "bright" not in mean  # only keys every seed has
    result = {
        "rows": [{"row": PAPER_ROWS[0][0], "config": PAPER_ROWS[0][1], "metrics": mean, "runtime_s": 0.5}],
        "runtime_size": [384, 1280],
        "config": {"frames_per_category": 4, "backbone": "b", "epochs": 1, "height": 64, "width": 96, "seeds": [0, 1]},
    }
    table = markdown_table(result)
    header, rule, row = table.splitlines()[:3]
    assert header.count("|") == rule.count("|") == row.count("|")  # row labels must not break the columns
    assert "| 85.00 | 70.00 |" in row and "| 85.00 | nan | 0.500 |" in row
