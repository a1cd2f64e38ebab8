"""Shared test fixtures: where the real KITTI samples live (../shared beside the repository, or $ROADSEG_SHARED)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


def _shared_dir() -> Path:
    env = os.environ.get("ROADSEG_SHARED")
    return Path(env) if env else REPO_ROOT.parent / "shared"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """The shared folder with docs/ and kitti_samples/ (CI has it beside the clone)."""
    path = _shared_dir()
    if not (path / "kitti_samples").is_dir():
        pytest.fail(f"shared KITTI samples not found at {path} (set ROADSEG_SHARED)")
    return path


@pytest.fixture(scope="session")
def kitti_samples(shared_dir: Path) -> Path:
    """../shared/kitti_samples: a real raw drive's OXTS/timestamps/calib and real road-benchmark files."""
    return shared_dir / "kitti_samples"


@pytest.fixture(scope="session")
def raw_sample_drive(kitti_samples: Path) -> Path:
    """The real partial drive 2011_09_26_drive_0001_sync (OXTS, timestamps; no scans or images)."""
    return kitti_samples / "raw" / "2011_09_26" / "2011_09_26_drive_0001_sync"


@pytest.fixture(scope="session")
def road_sample_root(kitti_samples: Path) -> Path:
    """The real data_road sample folder (training/ and testing/)."""
    return kitti_samples / "data_road"


@pytest.fixture(scope="session")
def real_drive_0052(shared_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The real raw drive 2011_09_26_drive_0052_sync (78 scans, OXTS), unpacked once per session."""
    import tarfile

    archive = shared_dir / "kitti_raw_0052.tar.xz"
    if not archive.is_file():
        pytest.fail(f"{archive} not found (set ROADSEG_SHARED)")
    out = tmp_path_factory.mktemp("kitti_raw_0052")
    with tarfile.open(archive) as tar:
        tar.extractall(out, filter="data")
    return out / "kitti_raw_0052" / "2011_09_26" / "2011_09_26_drive_0052_sync"


@pytest.fixture(scope="module")
def one_torch_thread():
    """One intra-op thread for a module's tests: on a shared 2-core machine OpenMP's spinning threads made small
    training and inference steps many times slower (use with pytestmark = pytest.mark.usefixtures(...))."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


_FAULT_ROWS: list[tuple[str, str]] = []


def pytest_runtest_logreport(report):
    """Collect the outcome of every fault-matrix case (tests/test_faults*.py) for `make faults`' table."""
    if "tests/test_faults" not in report.nodeid:
        return
    if report.when == "call" or (report.when == "setup" and report.outcome != "passed"):
        _FAULT_ROWS.append((report.nodeid.split("::", 1)[1], report.outcome))


def pytest_terminal_summary(terminalreporter):
    """`make faults`: case | outcome | verdict, then the counts."""
    if not _FAULT_ROWS:
        return
    if not any("test_faults" in str(a) for a in terminalreporter.config.args):
        return
    w = max(len(c) for c, _ in _FAULT_ROWS)
    terminalreporter.write_line("")
    terminalreporter.write_line(f"{'case':{w}s} | outcome | verdict")
    for case, outcome in _FAULT_ROWS:
        verdict = "holds" if outcome == "passed" else "FAILS"
        terminalreporter.write_line(f"{case:{w}s} | {outcome:7s} | {verdict}")
    ok = sum(o == "passed" for _, o in _FAULT_ROWS)
    terminalreporter.write_line(f"fault matrix: {ok} of {len(_FAULT_ROWS)} cases hold")
