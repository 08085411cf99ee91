"""`cellsync plot`: the top view of a plan (SVG or PNG, by the file's suffix).

Both bases, each robot's reach envelope (the annulus its wrist can reach), both arms at
the start and at the end, the object's grasp paths with the segment points. matplotlib is
an optional extra (`pip install cellsync[plot]`), imported only here, only when asked.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from gateway.config import CellConfig
from gateway.errors import InputError
from gateway.geometry.carry.planner import Plan
from gateway.geometry.frames import points_to_cell, to_cell
from gateway.geometry.kinematics import ScaraModel, link_points
from protocol.errors import CellsyncError

COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple")


def pyplot(out: str | Path) -> tuple[Any, Path]:
    """matplotlib's pyplot, without a display, and the output path checked: the `plot`
    extra is imported only here, only when a plot is asked for."""
    try:
        import matplotlib

        matplotlib.use("Agg")  # no display: files only
        import matplotlib.pyplot as plt
    except ImportError:
        raise CellsyncError("plotting needs matplotlib: pip install 'cellsync[plot]'") from None
    return plt, output_path(out)


def output_path(out: str | Path) -> Path:
    """A plot's file, checked before anything is computed: .svg or .png, in a directory
    that exists and can be written (InputError otherwise, naming it)."""
    path = Path(out)
    if path.suffix.lower() not in (".svg", ".png"):
        raise InputError(f"{path}: the plot is written as .svg or .png (by its suffix)")
    folder = path.parent
    if not folder.is_dir():
        raise InputError(f"{path}: there is no directory {folder}")
    if not os.access(folder, os.W_OK):
        raise InputError(f"{path}: the directory {folder} cannot be written")
    return path


def plot(cell: CellConfig, plan: Plan, out: str | Path, title: str = "") -> Path:
    plt, path = pyplot(out)
    from matplotlib.patches import Circle

    fig, ax = plt.subplots(figsize=(9, 7))
    for i, rp in enumerate(plan.robots):
        colour = COLOURS[i % len(COLOURS)]
        robot = cell.robot(rp.robot)
        model = ScaraModel.from_config(robot.kinematics)
        base = robot.base
        inner, outer = model.reach
        for radius in (inner, outer):
            ax.add_patch(Circle((base.x, base.y), radius, fill=False, ls=":", color=colour, lw=0.8))
        ax.plot([base.x], [base.y], marker="s", color=colour, ms=9, label=f"{rp.robot} base")
        for q, style in ((rp.joints[0], "-"), (rp.joints[-1], "--")):
            arm = points_to_cell(base, link_points(model, q))
            ax.plot(arm[:, 0], arm[:, 1], style, color=colour, lw=3, alpha=0.7, marker="o")
        path_xy = to_cell(base, rp.points)[:, :2]
        ax.plot(path_xy[:, 0], path_xy[:, 1], "-", color=colour, lw=1)
        ax.plot(path_xy[:, 0], path_xy[:, 1], ".", color=colour, ms=2)
    starts = np.array([to_cell(cell.robot(r.robot).base, r.points[0])[:2] for r in plan.robots])
    ends = np.array([to_cell(cell.robot(r.robot).base, r.points[-1])[:2] for r in plan.robots])
    ax.plot(starts[:, 0], starts[:, 1], "k-", lw=4, alpha=0.5, label="object at start")
    ax.plot(ends[:, 0], ends[:, 1], "k--", lw=4, alpha=0.5, label="object at end")
    ax.set_aspect("equal")
    ax.set_xlabel("cell x [mm]")
    ax.set_ylabel("cell y [mm]")
    ax.set_title(title or f"{plan.segments} segments, {plan.duration_s:.2f} s")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(True, lw=0.3)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path
