"""The cache stage's one write loop (adi_prep.cache.runner) with a toy compute: order, resume, --skip-bad, workers."""

from __future__ import annotations

import json
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import pytest
from adi_prep.cache import runner
from adi_prep.cache.jobs import FrameCalib, RunOptions, RunSummary
from adi_prep.cache.lock import die_with_parent
from adi_prep.cache.runner import WorkItem, fill_cache, run_frames
from adi_prep.cache.writer import CacheSpec, CacheWriter, FrameRecord
from adi_prep.readers import KittiFormatError
from adi_prep.readers.calib import RawCalib, RoadCalib
from adi_prep.sources.kitti_raw import KittiRawSource
from adi_prep.sources.kitti_road import road_camera

H, W = 4, 6
NAMES = ["a", "b", "c", "d", "e"]


@dataclass(frozen=True)
class ToyCompute:
    """Frame k: every pixel of every array = k; ``bad`` frames raise a reading error; records the state seen."""

    bad: tuple[int, ...] = ()

    def __call__(self, k: int, state: dict | None) -> FrameRecord:
        if k in self.bad:
            raise KittiFormatError(Path(f"/data/{k}.bin"), "truncated scan")
        if state is not None:
            state.setdefault("seen", []).append(k)
        full = np.full((H, W, 3), k, dtype=np.float32)
        return FrameRecord(
            rgb=np.full((H, W, 3), k, np.uint8),
            adi=full,
            adi_valid=np.ones((H, W, 3), bool),
            depth=full[..., 0],
            normals=full,
            normals_valid=np.ones((H, W), bool),
            label=np.full((H, W), k, np.uint8),
            timestamp_ns=1000 + k,
            timings={"toy": 0.0},
            problems=[f"note {k}"],
        )


def _writer(out: Path) -> CacheWriter:
    return CacheWriter(out, CacheSpec(NAMES, ["src"] * 5, [""] * 5, H, W, {"toy": 1}, {"root": "toy"}))


def _items() -> list[WorkItem]:
    return [WorkItem(k, NAMES[k], k) for k in range(5)]


def _contents(path: Path) -> dict:
    with h5py.File(path, "r") as f:
        return {
            "ids": [x.decode() if isinstance(x, bytes) else str(x) for x in f["frame_ids"][()]],
            "rgb": f["rgb"][()][:, 0, 0, 0].tolist(),
            "ts": f["timestamps_ns"][()].tolist(),
            "left_out": json.loads(f.attrs.get("left_out", "[]")),
            "problems": json.loads(f.attrs.get("problems", "[]")),
        }


def test_sequential_run_writes_every_frame_in_order_and_shares_state(tmp_path, monkeypatch):
    states: list = []
    real = ToyCompute.__call__
    monkeypatch.setattr(ToyCompute, "__call__", lambda self, k, st: states.append(st) or real(self, k, st))
    out = tmp_path / "c.h5"
    writer = _writer(out)
    summary = RunSummary(out=out, total=5)
    fill_cache(_items(), ToyCompute(), writer, summary)
    got = _contents(out)
    assert got["ids"] == NAMES and got["rgb"] == [0, 1, 2, 3, 4] and got["ts"] == [1000, 1001, 1002, 1003, 1004]
    assert summary.written == 5 and summary.skipped == [] and got["problems"] == [f"note {k}" for k in range(5)]
    assert all(st is states[0] for st in states) and states[0]["seen"] == [0, 1, 2, 3, 4]  # one dict, in order


@pytest.mark.parametrize("workers", [1, 2])
def test_skip_bad_leaves_the_frame_out_and_records_it(tmp_path, workers):
    out = tmp_path / "c.h5"
    summary = RunSummary(out=out, total=5)
    fill_cache(_items(), ToyCompute(bad=(2,)), _writer(out), summary, RunOptions(skip_bad=True, workers=workers))
    got = _contents(out)
    assert got["ids"] == ["a", "b", "d", "e"] and got["rgb"] == [0, 1, 3, 4] and got["left_out"] == ["c"]
    assert summary.skipped == ["c"] and summary.written == 4
    assert "left out c: /data/2.bin: truncated scan" in summary.problems


def test_a_bad_frame_stops_the_run_and_a_rerun_resumes(tmp_path):
    out = tmp_path / "c.h5"
    with pytest.raises(KittiFormatError, match="truncated scan"):
        fill_cache(_items(), ToyCompute(bad=(3,)), _writer(out), RunSummary(out=out))
    assert not out.exists()
    writer = _writer(out)
    assert writer.pending() == [3, 4]
    ticks: list[int] = []

    class Bar:
        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return None

        def update(self, n):
            ticks.append(n)

    labels: list[str] = []
    progress = lambda label, n: labels.append(label) or ticks.append(-n) or Bar()  # noqa: E731
    summary = run_frames(_items(), ToyCompute(), writer, RunOptions(progress=progress))
    writer.finalize()
    writer.close()
    assert summary.written == 2 and ticks == [-2, 1, 1] and labels == ["frames"]  # sized to the pending frames
    assert _contents(out)["rgb"] == [0, 1, 2, 3, 4]


def test_worker_pool_runs_die_with_parent_and_gets_no_state(tmp_path, monkeypatch):
    seen: dict = {}

    class InlinePool:
        def __init__(self, max_workers, initializer):
            seen["initializer"], seen["workers"] = initializer, max_workers

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return None

        def submit(self, fn, *args):
            fut: Future = Future()
            fut.set_result(fn(*args))
            return fut

    monkeypatch.setattr(runner, "ProcessPoolExecutor", InlinePool)
    out = tmp_path / "c.h5"
    summary = RunSummary(out=out)
    fill_cache(_items(), ToyCompute(), _writer(out), summary, RunOptions(workers=3))
    assert seen == {"initializer": die_with_parent, "workers": 3}
    assert _contents(out)["rgb"] == [0, 1, 2, 3, 4] and summary.written == 5


ROT = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
P2 = np.array([[700.0, 0.0, 600.0, 45.0], [0.0, 700.0, 180.0, 0.2], [0.0, 0.0, 1.0, 0.003]])


def _rt(t) -> np.ndarray:
    """4x4 [ROT | t] by hand."""
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = ROT, t
    return out


def test_frame_calib_from_road_calibration_pads_to_4x4():
    Rr = np.array([[1.0, 0.01, 0.0], [-0.01, 1.0, 0.0], [0.0, 0.0, 1.0]])
    c = RoadCalib(
        P0=P2,
        P1=P2,
        P2=P2,
        P3=P2,
        R0_rect=Rr,
        Tr_velo_to_cam=_rt([0.1, -0.2, -0.3])[:3],
        Tr_imu_to_velo=_rt([-0.8, 0.3, 0.9])[:3],
        Tr_cam_to_road=_rt([0.0, -1.6, 0.3])[:3],
    )
    fc = FrameCalib.from_camera(road_camera(c))
    R4 = np.eye(4)
    R4[:3, :3] = Rr
    np.testing.assert_array_equal(fc.P2, P2)
    np.testing.assert_array_equal(fc.R0_rect, R4)
    np.testing.assert_array_equal(fc.Tr_velo_to_cam, _rt([0.1, -0.2, -0.3]))
    np.testing.assert_array_equal(fc.Tr_cam_to_road, _rt([0.0, -1.6, 0.3]))
    np.testing.assert_array_equal(fc.T_velo_imu, _rt([-0.8, 0.3, 0.9]))


def test_frame_calib_from_raw_calibration_has_no_road_plane():
    c = RawCalib(
        cam_to_cam={"P_rect_02": P2.ravel(), "R_rect_00": np.eye(3).ravel()},
        velo_to_cam={"R": ROT.ravel(), "T": np.array([0.1, -0.2, -0.3])},
        imu_to_velo={"R": ROT.ravel(), "T": np.array([-0.8, 0.3, 0.9])},
    )
    fc = FrameCalib.from_camera(KittiRawSource.camera_of(c))
    np.testing.assert_array_equal(fc.P2, P2)
    np.testing.assert_array_equal(fc.R0_rect, np.eye(4))
    np.testing.assert_array_equal(fc.Tr_velo_to_cam, _rt([0.1, -0.2, -0.3]))
    np.testing.assert_array_equal(fc.T_velo_imu, _rt([-0.8, 0.3, 0.9]))
    assert fc.Tr_cam_to_road is None


@dataclass(frozen=True)
class PidCompute:
    """Item k: (k, the process that computed it); item 0 takes longest, so it would finish last."""

    def __call__(self, k: int, state: dict | None) -> tuple[int, int]:
        import os
        import time

        time.sleep(0.3 if k == 0 else 0.0)
        return k, os.getpid()


def test_the_pool_hands_results_over_in_order_from_worker_processes():
    import os

    got = list(runner.computed(_items()[:4], PidCompute(), workers=2, in_order=True))
    assert [it.slot for it, _, _ in got] == [0, 1, 2, 3] and all(err is None for _, _, err in got)
    assert [r[0] for _, r, _ in got] == [0, 1, 2, 3] and os.getpid() not in {r[1] for _, r, _ in got}


class LazyFuture(Future):
    """Pending until its result is asked for (then computed in this process)."""

    def __init__(self, fn, args) -> None:
        super().__init__()
        self.call = (fn, args)

    def result(self, timeout=None):
        if not self.done():
            fn, args = self.call
            self.set_result(fn(*args))
        return super().result(timeout)


def test_the_pool_keeps_two_frames_per_worker_ahead_and_cancels_the_rest_when_closed(monkeypatch):
    submitted: list[LazyFuture] = []

    class LazyPool:
        def __init__(self, max_workers, initializer):
            assert initializer is die_with_parent

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return None

        def submit(self, fn, *args):
            submitted.append(LazyFuture(fn, args))
            return submitted[-1]

    monkeypatch.setattr(runner, "ProcessPoolExecutor", LazyPool)
    items = [WorkItem(k, str(k), k) for k in range(8)]
    stream = runner.computed(items, ToyCompute(bad=(1,)), workers=2, in_order=True)
    it, rec, err = next(stream)
    # 2 x 2 in flight, and the next one submitted before frame 0's result is used
    assert it.slot == 0 and int(rec.rgb[0, 0, 0]) == 0 and err is None and len(submitted) == 5
    it, rec, err = next(stream)
    assert it.slot == 1 and rec is None and "truncated scan" in str(err) and len(submitted) == 6
    stream.close()
    assert [f.cancelled() for f in submitted] == [False, False, True, True, True, True]


def test_an_unexpected_error_stops_the_stream():
    class Broken:
        def __call__(self, k: int, state: dict | None) -> None:
            raise OSError(f"disk gone at {k}")

    with pytest.raises(OSError, match="disk gone at 0"):
        list(runner.computed(_items(), Broken()))
    got = list(runner.computed(_items()[:2], Broken(), expected=(OSError,)))
    assert [(it.slot, rec, str(err)) for it, rec, err in got] == [
        (0, None, "disk gone at 0"),
        (1, None, "disk gone at 1"),
    ]
