"""How a run shows its progress: a live bar on a terminal, text lines off it, JSON events
one a line with --json."""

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
        elif (text := ending_text(event)) is not None:
            styles = {str(RunEvent.FAULT): "bold red", str(RunEvent.DONE): "bold"}
            style = styles.get(str(kind), "bold yellow")
            self.console.print(text, style=style, markup=False, highlight=False)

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


def ending_text(event: dict[str, Any]) -> str | None:
    """How a run ended, in words (None: the event is not a run's end)."""
    kind, run = event.get("event"), event.get("run")
    if kind == RunEvent.FAULT:
        return f"FAULT run {run}: {event.get('reason')}"
    if kind in (RunEvent.STOPPED, RunEvent.ABORTED):
        return (
            f"{str(kind).upper()} run {run}: {event.get('reason')}; "
            f"`cellsync run resume {run}` goes on from there"
        )
    if kind == RunEvent.DONE and event.get("mode") == CarryMode.WORKSPACE:
        return (
            f"run {run} done: {event.get('total_s')} s (each robot alone "
            f"{event.get('alone_s')} s), {event.get('grants')} grants, "
            f"{event.get('retreats')} retreats, {event.get('overtakes')} overtakes"
        )
    if kind == RunEvent.DONE:
        return (
            f"run {run} done: skew p99 {event.get('skew_ms_p99')} ms, gap p99 "
            f"{event.get('gap_ms_p99')} ms, strain p99 {event.get('strain_mm_p99')} mm "
            f"(max {event.get('strain_mm_max')}), {event.get('pauses')} pauses (longest "
            f"{event.get('pause_ms_max')} ms), {event.get('total_s')} s of a minimum "
            f"{event.get('min_total_s')} s"
        )
    return None


class TextEvents:
    """Off a terminal without --json (a log, a pipe): a line when the run starts, at each
    tenth of it, and how it ended; JSON is what --json asks for."""

    STEPS = 10  # progress lines a run prints

    def __init__(self, out: TextIO | None = None) -> None:
        self.out = out or sys.stdout
        self._next = 0
        self._step = 1

    def __call__(self, event: dict[str, Any]) -> None:
        kind, run = event.get("event"), event.get("run")
        line = None
        if kind == RunEvent.START:
            total = int(event.get("segments") or 0)
            self._step = max(1, -(-total // self.STEPS))
            self._next = self._step
            line = f"run {run} started ({event.get('mode')}): {total} segments"
        elif kind == RunEvent.SEGMENT:
            done = int(event.get("done") or 0)
            if done >= self._next:
                self._next = (done // self._step + 1) * self._step
                line = f"run {run}: {done} of {event.get('total')} segments done"
        else:
            line = ending_text(event)
        if line is not None:
            self.out.write(line + "\n")
            self.out.flush()

    def __enter__(self) -> TextEvents:
        return self

    def __exit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        return None


def reporter(json_out: bool) -> JsonEvents | ProgressBar | TextEvents:
    """JSON lines with --json; a live bar on a terminal; text lines otherwise."""
    if json_out:
        return JsonEvents()
    return ProgressBar() if sys.stdout.isatty() else TextEvents()
