"""`make bench`'s training-input section (roadseg_cli.benchmarks.loader) on tiny frames: both readers of this code
measured, the decoded cache's samples those of the LZF chunks, its size per frame the sum of its arrays."""

from __future__ import annotations

from roadseg_cli.benchmarks.loader import DECODED, LZF, bench_loader, markdown_lines


def test_loader_bench_measures_lzf_and_decoded_readers_side_by_side() -> None:
    res = bench_loader(quick=True, baseline=None, frames=3, frame_size=(45, 110), size=(64, 128), train_steps=False)
    assert set(res["revisions"]) == {LZF, DECODED}
    for name in (LZF, DECODED):
        r = res["revisions"][name]
        assert r["raw_items"] and r["cpu_ms_per_item"] > 0 and r["items_per_s_per_worker"] > 0, r
    assert res["same_samples_decoded"] is True and isinstance(res["meets_target"], bool)
    # per 45 x 110 frame: rgb 3 B, adi 6, adi_valid 3, label 1, depth 2, normals 6, normals_valid 1 per pixel, and
    # the 7 arrays' 128-byte .npy headers shared by the 3 frames
    assert abs(res["decoded_cache"]["mb_per_frame"] - (45 * 110 * 22 + 7 * 128 / 3) / 1e6) < 1e-9
    text = "\n".join(markdown_lines(res))
    assert DECODED in text and "MB per frame on disk" in text and "decoded vs LZF True" in text
