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


MOVE_STYLES = ("-", "--", "-.", ":")  # move k of a plan drawn in style k (cycling)


def plot(cell: CellConfig, plan: Plan, out: str | Path, title: str = "") -> Path:
    """Three views of a plan: the cell (bases, reach, the arms at start and end, where the
    object is); the grasp paths' top view zoomed to the motion, each move told apart, the
    start and end marked; and a side view, each grasp's z along the plan, the moves'
    boundaries marked."""
    plt, path = pyplot(out)
    fig = plt.figure(figsize=(12, 8))
    grid = fig.add_gridspec(2, 2, height_ratios=(3, 2), width_ratios=(1, 1))
    overview, top, side = (
        fig.add_subplot(grid[0, 0]),
        fig.add_subplot(grid[0, 1]),
        (fig.add_subplot(grid[1, :])),
    )
    _overview(overview, cell, plan)
    _top_view(top, cell, plan)
    _side_view(side, cell, plan)
    fig.suptitle(title or f"{plan.segments} segments, {plan.duration_s:.2f} s")
    fig.tight_layout()
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path


def _overview(ax: Any, cell: CellConfig, plan: Plan) -> None:
    from matplotlib.patches import Circle, Rectangle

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
    lo, hi = _extent(cell, plan, margin=40.0)
    ax.add_patch(Rectangle(lo, *(hi - lo), fill=False, color="k", lw=1, label="zoomed (right)"))
    ax.set_aspect("equal")
    ax.set_xlabel("cell x [mm]")
    ax.set_ylabel("cell y [mm]")
    ax.set_title("the cell: arms at start (solid) and end (dashed)", fontsize=10)
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(True, lw=0.3)


def _top_view(ax: Any, cell: CellConfig, plan: Plan) -> None:
    """Each grasp's path, each move in its own style, zoomed to the motion."""
    moves = plan.move_of_segment
    for i, rp in enumerate(plan.robots):
        colour = COLOURS[i % len(COLOURS)]
        xy = to_cell(cell.robot(rp.robot).base, rp.points)[:, :2]
        for k in range(1, len(plan.segments_per_move) + 1):
            segs = np.flatnonzero(moves == k)
            if segs.size == 0:
                continue
            pts = xy[segs[0] : segs[-1] + 2]
            label = f"move {k}" if i == 0 else None
            ax.plot(
                pts[:, 0],
                pts[:, 1],
                MOVE_STYLES[(k - 1) % len(MOVE_STYLES)],
                color=colour,
                lw=1.5,
                label=label,
            )
        ax.plot(*xy[0], "o", color=colour, ms=9, mfc="none", mew=2)
        ax.plot(*xy[-1], "x", color=colour, ms=9, mew=2)
    starts = np.array([to_cell(cell.robot(r.robot).base, r.points[0])[:2] for r in plan.robots])
    ends = np.array([to_cell(cell.robot(r.robot).base, r.points[-1])[:2] for r in plan.robots])
    ax.plot(starts[:, 0], starts[:, 1], "k-", lw=4, alpha=0.35, label="object at start (o)")
    ax.plot(ends[:, 0], ends[:, 1], "k--", lw=2, alpha=0.8, label="object at end (x)")
    lo, hi = _extent(cell, plan, margin=40.0)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("cell x [mm]")
    ax.set_ylabel("cell y [mm]")
    same = bool(np.allclose(starts, ends, atol=0.5))
    ax.set_title("the grasps' paths" + (" (it ends where it starts)" if same else ""), fontsize=10)
    ax.legend(loc="best", fontsize=8)
    ax.grid(True, lw=0.3)


def _side_view(ax: Any, cell: CellConfig, plan: Plan) -> None:
    """Each grasp's z along the plan (against the plan's time), the moves' boundaries."""
    t = np.concatenate(([0.0], np.cumsum(plan.durations)))
    for i, rp in enumerate(plan.robots):
        z = to_cell(cell.robot(rp.robot).base, rp.points)[:, 2]
        style = ("-", "--")[i % 2]  # (two grasps at one height stay both visible)
        ax.plot(t, z, style, color=COLOURS[i % len(COLOURS)], lw=1.5, label=f"{rp.robot} grasp z")
    edges = [0, *np.cumsum(plan.segments_per_move)[:-1]]
    for k, edge in enumerate(edges, start=1):
        ax.axvline(t[edge], color="k", lw=0.6, ls=":")
        ax.annotate(
            f"move {k}",
            (t[edge], 1.0),
            xycoords=("data", "axes fraction"),
            xytext=(3, -12),
            textcoords="offset points",
            fontsize=8,
        )
    ax.set_xlabel("time along the plan [s]")
    ax.set_ylabel("cell z [mm]")
    ax.set_title("side view: each grasp's height", fontsize=10)
    ax.legend(loc="best", fontsize=8)
    ax.grid(True, lw=0.3)


def _extent(cell: CellConfig, plan: Plan, margin: float) -> tuple[Any, Any]:
    """The grasp paths' bounding box in the cell's x y, with a margin, at least 100 mm
    square (a short move is not drawn as if it were long)."""
    pts = np.concatenate(
        [to_cell(cell.robot(rp.robot).base, rp.points)[:, :2] for rp in plan.robots]
    )
    lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
    middle, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, 50.0)
    return middle - half, middle + half
