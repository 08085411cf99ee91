"""`cellsync plot workspace TASK -o FILE`: the shared workspace, drawn.

Left, the top view: both robots' capsules (link 1, link 2, tool) at their start and at
each place, the tool paths, stacks and fixtures. Right, the conflict map: which segment of
r1 may come within the clearance of which segment of r2 (dark), and where no forward
schedule lets both finish (the non-viable cells, light). Rows and columns are labelled by
the steps of each robot's task.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gateway.geometry.plot import COLOURS, pyplot
from gateway.geometry.workspace.capsules import Part, capsule_axes, radii
from gateway.geometry.workspace.plan import WorkspacePlan


def plot_workspace(plan: WorkspacePlan, out: str | Path) -> Path:
    plt, path = pyplot(out)
    from matplotlib.patches import Polygon

    fig, (top, cmap) = plt.subplots(1, 2, figsize=(15, 7.5))
    margins = {c["robot"]: float(c["margin_mm"]) for c in plan.summary()["clearance"]}
    for x, (sw, p) in enumerate(zip(plan.sweeps, plan.paths, strict=True)):
        m = sw.mover
        colour = COLOURS[x]
        q = p.q
        tool = capsule_axes(m.model, m.body, m.base, q)[:, Part.TOOL, 1, :2]
        top.plot(tool[:, 0], tool[:, 1], "-", color=colour, lw=1, label=f"{p.robot} tool path")
        top.plot(m.base.x, m.base.y, "s", color=colour, ms=9)
        poses = [0, *[k for k, s in enumerate(p.step) if "place" in s and p.dwell[k]][:2]]
        for k in poses:
            axes = capsule_axes(m.model, m.body, m.base, q[k])
            for part in (Part.LINK1, Part.LINK2, Part.TOOL):
                a, b = axes[part, 0, :2], axes[part, 1, :2]
                r = float(radii(m.body)[part])
                top.add_patch(
                    Polygon(
                        _stadium(a, b, r), closed=True, fc=colour, alpha=0.12, ec=colour, lw=0.8
                    )
                )
                if k == 0:  # the clearance kept around it: the margin that makes pairs conflict
                    outline = _stadium(a, b, r + margins.get(p.robot, 0.0))
                    top.add_patch(
                        Polygon(outline, closed=True, fill=False, ec=colour, lw=0.8, ls="--")
                    )
    for f in plan.task.fixtures:
        top.plot(f.pose[0], f.pose[1], "k+", ms=12)
        top.annotate(f.name, f.pose[:2], textcoords="offset points", xytext=(6, 6))
    for j in plan.task.jobs:
        top.plot(j.stack[0], j.stack[1], "kx", ms=9)
        top.annotate(f"{j.robot} stack", j.stack[:2], textcoords="offset points", xytext=(6, -12))
    top.set_aspect("equal")
    top.set_xlabel("cell x (mm)")
    top.set_ylabel("cell y (mm)")
    top.set_title(
        f"{plan.task.name}: top view (dashed: each arm's clearance margin at its start, "
        + ", ".join(f"{r} {m:.0f} mm" for r, m in margins.items())
        + ")",
        fontsize=10,
    )
    top.plot([], [], "k--", lw=0.8, label="clearance margin")
    top.legend(loc="lower left", fontsize=9)
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    # 0: free, 1: no forward schedule from there, 2: the pair conflicts
    img = np.where(plan.conflict, 2, np.where(plan.viable, 0, 1))
    colours = ListedColormap(["white", "#f4c27a", "#c0392b"])
    cmap.imshow(
        img, origin="lower", cmap=colours, aspect="auto", interpolation="nearest", vmin=0, vmax=2
    )
    cmap.legend(
        handles=[
            Patch(color="#c0392b", label="conflict: within the clearance"),
            Patch(color="#f4c27a", label="no forward schedule lets both finish"),
        ],
        loc="lower left",
        bbox_to_anchor=(0.0, 1.01),  # above the map: it hides no cell
        ncol=2,
        fontsize=9,
        frameon=False,
    )
    pa, pb = plan.paths
    cmap.set_ylabel(f"{pa.robot} segment")
    cmap.set_xlabel(f"{pb.robot} segment")
    cmap.set_title(
        f"conflict map: {int(plan.conflict.sum())} of {plan.conflict.size} segment pairs",
        fontsize=10,
        pad=24,
    )
    for axis, p in ((cmap.yaxis, pa), (cmap.xaxis, pb)):
        steps = [k for k in range(p.segments) if k == 0 or p.step[k] != p.step[k - 1]]
        ticks: list[int] = []
        for k in steps:  # a step of a segment or two next to another: one label, not two
            if not ticks or k - ticks[-1] >= 3:
                ticks.append(k)
        axis.set_ticks(ticks)
        axis.set_ticklabels([p.step[k] for k in ticks], fontsize=8)
    plt.setp(cmap.get_xticklabels(), rotation=60, ha="right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _stadium(a: np.ndarray, b: np.ndarray, r: float, n: int = 12) -> np.ndarray:
    """The outline of a capsule seen from above: a segment swept by a disc of radius r."""
    d = b - a
    ang = float(np.arctan2(d[1], d[0])) if np.hypot(*d) > 0 else 0.0
    t1 = np.linspace(ang + np.pi / 2, ang + 3 * np.pi / 2, n)
    t2 = np.linspace(ang - np.pi / 2, ang + np.pi / 2, n)
    arc_a = a + r * np.stack([np.cos(t1), np.sin(t1)], -1)
    arc_b = b + r * np.stack([np.cos(t2), np.sin(t2)], -1)
    return np.concatenate([arc_a, arc_b])
