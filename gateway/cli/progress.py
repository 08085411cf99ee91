"""How a run shows its progress: a live bar on a terminal, JSON events one a line off it."""

from __future__ import annotations

import json
import sys
from types import TracebackType
from typing import Any, TextIO

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from gateway.run.vocabulary import CarryMode, RunEvent


class JsonEvents:
    def __init__(self, out: TextIO | None = None) -> None:
        self.out = out or sys.stdout

    def __call__(self, event: dict[str, Any]) -> None:
        self.out.write(json.dumps(event, sort_keys=True) + "\n")
        self.out.flush()

    def __enter__(self) -> JsonEvents:
        return self

    def __exit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        return None


class ProgressBar:
    """Segments done of total, time left and, for a carry, the current start skew and
    strain and the pauses a slow link caused: one line within 80 columns."""

    def __init__(self) -> None:
        self.console = Console(stderr=False)
        self.progress = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(bar_width=10),
            MofNCompleteColumn(),
            TimeRemainingColumn(compact=True),
            TextColumn("{task.fields[figures]}"),
            console=self.console,
        )
        self.task: Any = None
        self.carry = True

    def __call__(self, event: dict[str, Any]) -> None:
        kind = event.get("event")
        if kind == RunEvent.START:
            self.carry = event.get("mode") != CarryMode.WORKSPACE
            self.task = self.progress.add_task(
                f"run {event['run']}", total=event["segments"], figures=""
            )
        elif kind == RunEvent.SEGMENT and self.task is not None:
            self.progress.update(self.task, completed=event["done"], figures=self._figures(event))
        elif kind == RunEvent.FAULT:
            self.console.print(f"[bold red]FAULT[/] run {event['run']}: {event['reason']}")
        elif kind in (RunEvent.STOPPED, RunEvent.ABORTED):
            self.console.print(
                f"[bold yellow]{str(kind).upper()}[/] run {event['run']}: {event['reason']}; "
                f"`cellsync run resume {event['run']}` goes on from there"
            )
        elif kind == RunEvent.DONE and event.get("mode") == CarryMode.WORKSPACE:
            self.console.print(
                f"run {event['run']} done: {event.get('total_s')} s (each robot alone "
                f"{event.get('alone_s')} s), {event.get('grants')} grants, "
                f"{event.get('retreats')} retreats, {event.get('overtakes')} overtakes"
            )
        elif kind == RunEvent.DONE:
            self.console.print(
                f"run {event['run']} done: skew p99 {event.get('skew_ms_p99')} ms, gap p99 "
                f"{event.get('gap_ms_p99')} ms, strain p99 {event.get('strain_mm_p99')} mm "
                f"(max {event.get('strain_mm_max')}), {event.get('pauses')} pauses (longest "
                f"{event.get('pause_ms_max')} ms), {event.get('total_s')} s of a minimum "
                f"{event.get('min_total_s')} s"
            )

    def _figures(self, event: dict[str, Any]) -> str:
        """A carry's skew, strain and pauses as far as known (a workspace run has none:
        its robots do not start segments together)."""
        if not self.carry:
            return ""
        skew, strain = event.get("skew_ms"), event.get("strain_mm")
        out = []
        if skew is not None:
            out.append(f"skew {skew:.2f}ms")
        if strain is not None:
            out.append(f"strain {strain:.3f}mm")
        pauses = event.get("pauses") or 0
        if pauses:
            out.append(f"pauses {pauses}")
        return " ".join(out)

    def __enter__(self) -> ProgressBar:
        self.progress.start()
        return self

    def __exit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.progress.stop()


def reporter(json_out: bool) -> JsonEvents | ProgressBar:
    if json_out or not sys.stdout.isatty():
        return JsonEvents()
    return ProgressBar()
