"""Draw docs/img/architecture.png: the pipeline's stages and the imports allowed between them.

Run: python docs/architecture_figure.py. tests/test_import_contract.py checks that STAGES is the order it enforces.
"""

from __future__ import annotations

from pathlib import Path

#: adi_prep's stages in import order: each may import the ones before it (tests/test_import_contract.py)
STAGES = ["readers", "navigation", "geometry", "adi", "sources", "cache", "synth"]
WHAT = {
    "readers": "KITTI raw / road / Cityscapes files,\ncalibration, timestamps, match-road",
    "navigation": "Earth model, so3, INS (NED),\nINS/GNSS filter, RTS smoother, poses",
    "geometry": "scan-to-scan transforms,\nprojection P·R·T",
    "adi": "ADI formula, temporal / PLARD /\ndense ADI, depth + normal targets",
    "sources": "one protocol, a registry:\nKITTI raw, rig folder, ROS bags",
    "cache": "jobs, compute, one runner,\nwriter (locked, checksummed)",
    "synth": "the synthetic KITTI world\n(imports every stage)",
}
MODEL = [
    ("backbone", "HRNet W18s/W18/W32/W48"),
    ("fusion", "F_rgb + α·F_lidar"),
    ("heads", "MTI-Net decoder"),
    ("model · losses · metrics", "configs, devkit metrics"),
    ("data", "CacheDataset (h5py)"),
    ("forward · training · inference", "train loop, checkpoints, DDP"),
    ("predict · fast_inference · onnx", "PNGs, engines"),
]


def draw(out: Path) -> None:
    """Write the figure to ``out`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import FancyBboxPatch

    fig, ax = plt.subplots(figsize=(12, 8.2))
    ax.set_xlim(0, 12)
    ax.set_ylim(-0.6, 7.6)
    ax.axis("off")

    def box(x, y, w, h, title, text, colour):
        ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.04", fc=colour, ec="0.3"))
        ax.text(x + w / 2, y + h - 0.18, title, ha="center", va="top", fontsize=10, weight="bold")
        ax.text(x + w / 2, y + h - 0.48, text, ha="center", va="top", fontsize=7.5)

    def arrow(x0, y0, x1, y1, style="-|>", colour="0.25"):
        ax.annotate("", (x1, y1), (x0, y0), arrowprops=dict(arrowstyle=style, color=colour, lw=1.2))

    ax.text(0.2, 7.35, "adi_prep (numpy, scipy, filterpy, pymap3d, OpenCV, h5py)", fontsize=10, weight="bold")
    ax.text(6.8, 7.35, "roadseg_model (torch, h5py; never imports adi_prep)", fontsize=10, weight="bold")
    h, w, y0, step = 0.9, 4.4, 6.25, 1.02
    for i, name in enumerate(STAGES):
        y = y0 - i * step
        box(0.4, y, w, h, f"{i + 1}. {name}", WHAT[name], "#fde7c8" if name != "synth" else "#e8e8e8")
        if i:
            arrow(0.4 + w / 2, y + h + 0.14, 0.4 + w / 2, y + h + 0.02)
    ax.text(
        4.95, 4.6, "a stage imports only\nthe stages above it", fontsize=8, style="italic", rotation=90, va="center"
    )
    for i, (name, text) in enumerate(MODEL):
        y = y0 - i * 0.96 + 0.1
        box(6.8, y, w, 0.78, name, text, "#d7e9f7")
    y_cache, y_data = y0 - STAGES.index("cache") * step + h / 2, y0 - 4 * 0.96 + 0.1 + 0.39
    arrow(0.4 + w + 0.05, y_cache, 6.75, y_data, colour="#1f77b4")
    ax.text(5.2, y_cache - 0.45, "HDF5 caches\n(the format in\ndocs/architecture.md)", fontsize=8, color="#1f77b4")
    ax.text(
        0.2,
        -0.45,
        "cli/roadseg_cli: the adi-prep and roadseg commands (thin click layers), demo, ablation, benchmarks/ — may "
        "import everything; only they (and tests) use synth and the _testing fixtures.",
        fontsize=8.5,
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)


if __name__ == "__main__":
    draw(Path(__file__).resolve().parent / "img" / "architecture.png")
