"""PNG plots of trajectories and tip paths (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from armloop.host.model.files import atomic_path
from armloop.host.model.trajectory.pieces import Samples


def pyplot():
    """matplotlib's pyplot on the Agg backend (files only, no display needed)."""
    # Deferred: matplotlib takes ~0.5 s to import and only the plotting commands need it.
    import matplotlib

    matplotlib.use("Agg")
    # Deferred: pyplot must be imported after the backend is chosen.
    import matplotlib.pyplot as plt

    return plt


def save_atomic(fig, path: str | Path, dpi: int = 110) -> Path:
    """Write a figure to ``path`` as PNG via a temporary file (no half-written PNG
    remains) and close it."""
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=dpi, format="png")
    finally:
        pyplot().close(fig)
    return path


def plot_trajectory(
    samples: Samples,
    joint_names: list[str],
    path: str | Path,
    title: str = "",
    tip_paths: dict[str, np.ndarray] | None = None,
    arm_poses: list[np.ndarray] | None = None,
) -> Path:
    """Position (deg), velocity, acceleration and jerk per joint; tip paths in the plane.

    ``tip_paths`` maps a label to an (m, 2) array of tip points (m); ``arm_poses`` are
    (n+1, 2) joint-position polylines drawn faintly (start and end arm).
    """
    plt = pyplot()
    ncols = 2 if tip_paths else 1
    fig = plt.figure(figsize=(12 if tip_paths else 8, 9))
    grid = fig.add_gridspec(4, ncols)
    rows = [
        (np.degrees(samples.q), "position (°)"),
        (samples.qd, "velocity (rad/s)"),
        (samples.qdd, "acceleration (rad/s²)"),
        (samples.qddd, "jerk (rad/s³)"),
    ]
    for r, (data, label) in enumerate(rows):
        ax = fig.add_subplot(grid[r, 0])
        for j, name in enumerate(joint_names):
            ax.plot(samples.t, data[:, j], label=name)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        if r == 0:
            ax.legend(loc="best", fontsize=8)
        if r == 3:
            ax.set_xlabel("t (s)")
    if tip_paths:
        ax = fig.add_subplot(grid[:, 1])
        for pose in arm_poses or []:
            ax.plot(pose[:, 0], pose[:, 1], "o-", color="0.75", lw=3)
        for label, pts in tip_paths.items():
            ax.plot(pts[:, 0], pts[:, 1], label=label)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title("tip path")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_atomic(fig, path)
