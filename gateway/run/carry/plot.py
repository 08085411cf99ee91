"""`cellsync plot run ID`: a journalled run, segment by segment (SVG or PNG).

Four panels over the segment number: the start skew (ms), each robot's idle gap before the
segment (its start minus its previous end, on its own clock), the object's strain (mm,
with the plan's linkage tolerance and the strain the plan expected), and the pauses a slow
link caused (ms the release waited for a report); the moves' boundaries on each (from the
plan made again from the journalled files), and where a run that did not end done
stopped. Everything comes from the journal: the segments table and each robot's
controller times. matplotlib is the `plot` extra, imported only here, only when asked.
"""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

from gateway import config
from gateway.geometry.carry import movefile, planner
from gateway.geometry.plot import pyplot
from gateway.run.carry.lockstep import PAUSE_MIN_S
from gateway.run.journal import Journal, RunRow
from gateway.run.vocabulary import RunKind
from protocol.errors import CellsyncError

COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple")


def series(journal: Journal, run_id: int) -> dict[str, Any]:
    """The per-segment figures of a run, as plotted (also for tests and --json)."""
    row = journal.run(run_id)
    if row.kind is not RunKind.CARRY:  # skew, gaps and strain are a carry's figures
        raise CellsyncError(
            f"run {run_id} is a {row.kind} run: `cellsync runs show "
            f"{run_id}` says what it did, `cellsync plot workspace TASK` "
            "draws its task"
        )
    segs = journal.segments(run_id)
    robots: dict[str, dict[int, tuple[float, float]]] = {}
    for r in journal.robot_segments(run_id):
        if r["ctl_started"] is not None and r["ctl_ended"] is not None:
            robots.setdefault(r["robot"], {})[r["segment"]] = (r["ctl_started"], r["ctl_ended"])
    gaps = {
        name: {s: (t[0] - times[s - 1][1]) * 1000.0 for s, t in times.items() if s - 1 in times}
        for name, times in robots.items()
    }
    metrics = row.metrics or {}
    return {
        "run": run_id,
        "outcome": row.outcome,
        "mode": row.mode,
        "segment": [s["segment"] for s in segs],
        "skew_ms": [s["skew_ms"] for s in segs],
        "strain_mm": [s["strain_mm"] for s in segs],
        # a pause as the run's summary counts one (lockstep.PAUSE_MIN_S): the engine's
        # wait for the reports of the segment before is journalled even when it is a few
        # microseconds, which is no pause
        "pause_ms": [
            p if p is not None and p > PAUSE_MIN_S * 1000.0 else 0.0
            for p in (s["pause_ms"] for s in segs)
        ],
        "segments": row.segments,  # the plan's
        "first_segment": row.first_segment,
        "fault": row.fault,
        "fault_segment": _fault_segment(journal, run_id) if row.outcome != "done" else None,
        "gap_ms": {n: sorted(g.items()) for n, g in gaps.items()},
        "expected_strain_mm": metrics.get("expected_strain_mm"),
        "move_ends": _move_ends(row),
    }


def _move_ends(row: RunRow) -> list[int]:
    """The segments after which each move but the last ends, from the plan made again from
    the journalled move and cell files (as `run resume` makes it); none when it cannot be
    made again or comes out other than the run's (another planner version)."""
    try:
        cell = config.loads(row.cell_file, f"<the cell file of run {row.id}>")
        req = movefile.loads(row.move_file, f"<the move file of run {row.id}>")
        the_plan = planner.plan(cell, movefile.with_hints(req, row.hints))
    except CellsyncError:
        return []
    if the_plan.segments != row.segments:
        return []
    ends = itertools.accumulate(the_plan.segments_per_move)
    return list(ends)[:-1]


def _fault_segment(journal: Journal, run_id: int) -> int | None:
    """Where a run that did not end done stopped: the last segment released."""
    released = [int(s["segment"]) for s in journal.segments(run_id) if s["segment"] is not None]
    return max(released) if released else None


def plot_run(journal: Journal, run_id: int, out: str | Path, tolerance_mm: float | None) -> Path:
    plt, path = pyplot(out)
    data = series(journal, run_id)
    if not data["segment"]:
        raise CellsyncError(f"run {run_id} has no segments in the journal")
    seg = data["segment"]

    def clean(values: list[float | None]) -> list[float]:
        return [float("nan") if v is None else v for v in values]

    fig, (a_skew, a_gap, a_strain, a_pause) = plt.subplots(4, 1, figsize=(10, 9), sharex=True)
    a_skew.plot(seg, clean(data["skew_ms"]), ".", ms=3)
    a_skew.set_ylabel("start skew (ms)")
    for i, (name, pts) in enumerate(sorted(data["gap_ms"].items())):
        if pts:
            xs, ys = zip(*pts, strict=True)
            a_gap.plot(xs, ys, ".", ms=3, color=COLOURS[i % len(COLOURS)], label=name)
    a_gap.set_ylabel("idle gap (ms)")
    a_gap.ticklabel_format(axis="y", useOffset=False)  # a steady gap reads as its value
    a_gap.legend(loc="upper right")
    a_strain.plot(seg, clean(data["strain_mm"]), ".", ms=3, color="tab:red")
    if tolerance_mm is not None:
        a_strain.axhline(
            tolerance_mm, color="k", lw=0.8, ls="--", label=f"linkage tolerance {tolerance_mm:g} mm"
        )
    if data["expected_strain_mm"] is not None:
        a_strain.axhline(
            data["expected_strain_mm"],
            color="tab:gray",
            lw=0.8,
            ls=":",
            label=f"expected (plan) {data['expected_strain_mm']:.4g} mm",
        )
    for number, k in enumerate(data["move_ends"], 2):
        a_skew.annotate(  # each move from the second on, named where it begins
            f"move {number}",
            (k + 0.5, 1.0),
            xycoords=("data", "axes fraction"),
            xytext=(3, -10),
            textcoords="offset points",
            color="tab:gray",
            fontsize=8,
        )
    a_strain.set_ylabel("strain (mm)")
    a_strain.legend(loc="upper right")
    a_pause.bar(seg, clean(data["pause_ms"]), width=1.0, color="tab:purple")
    a_pause.set_ylabel("pause (ms)")
    a_pause.set_xlabel(f"segment (the plan has {data['segments']})")
    if not any(data["pause_ms"]):  # an empty panel says so, not a bare axis around 0
        a_pause.set_yticks([])
        a_pause.text(
            0.5,
            0.5,
            "no pauses",
            transform=a_pause.transAxes,
            ha="center",
            va="center",
            color="tab:gray",
        )
    end = data["fault_segment"]
    for ax in (a_skew, a_gap, a_strain, a_pause):
        ax.set_xlim(data["first_segment"] - 1, data["segments"] + 1)  # the whole plan's length
        for k in data["move_ends"]:  # where one move ends and the next begins
            ax.axvline(k + 0.5, color="tab:gray", lw=0.6, ls="-", alpha=0.6)
        if end is not None:  # where it stopped, on every panel
            ax.axvline(end, color="tab:red", lw=1.2, ls="--")
    if end is not None:
        a_skew.annotate(
            f"{data['outcome']} at segment {end}",
            (end, 1.0),
            xycoords=("data", "axes fraction"),
            xytext=(4, -12),
            textcoords="offset points",
            color="tab:red",
            fontsize=8,
        )
    fig.suptitle(f"run {run_id} ({data['mode']}, {data['outcome']})")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
