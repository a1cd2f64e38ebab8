"""`make bench-prep`: `adi-prep kitti` frames/s on one core beside a baseline revision (roadseg_cli.benchmarks)."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from roadseg_cli.benchmarks.prep_throughput import _identical, bench_prep_throughput, markdown_lines


def _tiny_cache(path, value: float) -> None:
    with h5py.File(path, "w") as f:
        f.create_dataset("adi", data=np.full((2, 4, 5), value, dtype=np.float16), chunks=(1, 4, 5), compression="lzf")
        f.create_dataset("frame_ids", data=np.array(["a", "b"], dtype=object), dtype=h5py.string_dtype())


def test_identical_compares_decoded_values_and_storage(tmp_path):
    _tiny_cache(tmp_path / "a.h5", 0.5)
    _tiny_cache(tmp_path / "b.h5", 0.5)
    _tiny_cache(tmp_path / "c.h5", 0.25)
    assert _identical(tmp_path / "a.h5", tmp_path / "b.h5")
    assert not _identical(tmp_path / "a.h5", tmp_path / "c.h5")
    with h5py.File(tmp_path / "d.h5", "w") as f:  # same values, other filter
        f.create_dataset("adi", data=np.full((2, 4, 5), 0.5, dtype=np.float16), chunks=(1, 4, 5))
        f.create_dataset("frame_ids", data=np.array(["a", "b"], dtype=object), dtype=h5py.string_dtype())
    assert not _identical(tmp_path / "a.h5", tmp_path / "d.h5")


def test_throughput_of_this_code_alone(tmp_path):
    res = bench_prep_throughput(True, baseline=None, frames=3, repeats=1)
    this = res["revisions"]["this code"]
    assert this["frames"] == 3 and this["loop_frames_per_s"] > 0
    assert this["process_s"] * 1e3 > this["loop_ms_per_frame"] * 3  # the process includes the loop
    assert res["baseline_skipped"] and isinstance(res["meets_target"], bool)
    assert any("this code" in line for line in markdown_lines(res))


@pytest.mark.slow
def test_throughput_beside_head_checks_out_and_compares_caches():
    res = bench_prep_throughput(True, baseline="HEAD", frames=3, repeats=1)
    assert set(res["revisions"]) == {"this code", "baseline HEAD"}
    assert res["caches_byte_identical"] is True  # the working tree writes the caches HEAD writes
    assert res["speedup_loop"] > 0


def test_streamed_bench_resizes_the_network_until_the_stages_are_within_3x():
    from roadseg_cli.benchmarks.streaming import MAX_STAGE_RATIO, NETWORK_SIZES, _balanced_size

    assert _balanced_size((96, 320), 0.067, 0.147) == (96, 320)  # 2.2x apart: kept
    # preprocessing 39 ms, model 219 ms at 96x320 (this machine, 2026-12-19): a model of ~5,500 pixels balances
    small = _balanced_size((96, 320), 0.039, 0.219)
    assert small in NETWORK_SIZES and small[0] * small[1] < 96 * 320 / MAX_STAGE_RATIO
    # the other way round (a model much faster than the preprocessing): a larger network
    big = _balanced_size((64, 128), 0.050, 0.010)
    assert big[0] * big[1] > 64 * 128
