"""The daemon's runs: one at a time, started in the background, published as `run.*`
events, stopped at a boundary on request. A carry (move file), a resumed run, a shared-
workspace task or an approach: each is validated completely before it takes the robots'
privilege, and its start is answered once it runs or with why it did not.

API methods (params, result):
- `run_carry` {"move": text, "mode"?: lockstep|timed, "block"?: int} -> {"run": id}
- `run_resume` {"run": id, "mode"?, "block"?} -> {"run": id}: a carry or a workspace run,
  as the journal says it was
- `run_workspace` {"task": text} -> {"run": id}
- `run_approach` {"file": text (task or move file)} -> {"run": id}
- `run_stop` {"reason"?: text} -> {"run": id, "stopping": true}
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any, Protocol

import structlog

from drivers.io.base import IoBackend
from gateway.config import CellConfig
from gateway.daemon import params as req
from gateway.daemon.api import PEER
from gateway.daemon.privilege import Holder, Privilege, PrivilegeBusy
from gateway.errors import ApiCode, ApiError, ConfigError
from gateway.geometry.carry import movefile
from gateway.geometry.workspace import taskfile
from gateway.geometry.workspace.plan import plan_workspace
from gateway.geometry.workspace.task import TaskError
from gateway.run.carry.run import Carry, CarryOptions
from gateway.run.cell import Cell
from gateway.run.errors import CarryFault, CarryRefused
from gateway.run.journal import Journal, JournalFailed
from gateway.run.vocabulary import CARRY_MODES, CarryMode, Outcome, RunEvent, RunKind
from gateway.run.workspace.approach import approach_plan, start_joints
from gateway.run.workspace.run import WorkspaceRefused, WorkspaceRun, resumed_run
from protocol import codec
from protocol import messages as m
from protocol.errors import CellsyncError

log = structlog.get_logger("daemon")


class Stoppable(Protocol):
    """A run the operator can stop at its next boundary (Carry, WorkspaceRun)."""

    def stop(self, reason: str = ...) -> None: ...

    def brake(self, reason: str) -> None: ...


class Runs:
    def __init__(
        self,
        cfg: CellConfig,
        cell_text: str,
        cell: Cell,
        io: IoBackend | None,
        privilege: Privilege,
        publish: Callable[[dict[str, Any]], None],
        state_dir: Path,
        not_ready: Callable[[], str | None],
        on_start: Callable[[], None],
    ) -> None:
        self.cfg = cfg
        self.cell_text = cell_text
        self.cell = cell
        self.io = io
        self.privilege = privilege
        self.publish = publish
        self.state_dir = state_dir
        self.not_ready = not_ready  # why no run can start now (a link or the module down)
        self.on_start = on_start
        self.status: dict[str, Any] | None = None  # the run in progress, as status shows it
        self.task: asyncio.Task[None] | None = None
        self.runner: Stoppable | None = None  # for a stop at the next boundary
        self.starting = 0  # run requests being handled now
        # told each carry segment's figures as it is journalled (the daemon's telemetry)
        self.on_segment: Callable[[float | None, float | None], None] | None = None
        # A run exists from the moment its request is accepted: the requests being
        # validated or planned, which a stop ends there, and why it did.
        self._requests: set[asyncio.Task[Any]] = set()
        self._stopped: str | None = None

    def busy(self) -> bool:
        return self.starting > 0 or self.running()

    def running(self) -> bool:
        return self.task is not None and not self.task.done()

    # RunControl, for the object jogger
    def run_in_progress(self) -> int | None:
        return None if self.status is None else int(self.status["run"])

    def brake_run(self, reason: str) -> bool:
        """The operator brakes every robot (`cellsync stop`): the run in progress ends
        stopped, whatever its segment in progress does; one being built ends there."""
        if self.running() and self.runner is not None:
            self.runner.brake(reason)
            return True
        return self.stop_run(reason)

    def stop_run(self, reason: str) -> bool:
        """Stop the run: at its next boundary once its runner exists (before its START it
        then releases nothing), or, while its request is still validated or planned, end
        it there (nothing was sent to a controller). Whether there was a run to stop."""
        if self.running() and self.runner is not None:
            self.runner.stop(reason)
            return True
        building = self.task is not None and not self.task.done()
        if not (self._requests or building):
            return False
        self._stopped = reason
        for task in self._requests:
            task.cancel()
        if building and self.task is not None:
            self.task.cancel()
        return True

    async def _accepted(self, handle: Awaitable[dict[str, Any]]) -> dict[str, Any]:
        """A run request, from the moment it is accepted: a stop during its validation or
        planning ends it there, answered as stopped."""
        me = asyncio.current_task()
        assert me is not None
        if not self._requests and not self.running():
            self._stopped = None
        self._requests.add(me)
        try:
            return await handle
        except asyncio.CancelledError:
            if self._stopped is None:
                raise  # the daemon is going away, or the client: not a stop
            me.uncancel()
            raise ApiError(
                ApiCode.FAULT,
                f"{self._stopped} before the run started: nothing was sent to a controller",
            ) from None
        finally:
            self._requests.discard(me)

    # ---------------------------------------------------------------- API methods

    async def carry(self, params: dict[str, Any]) -> dict[str, Any]:
        return await self._accepted(self._carry_request(params))

    async def _carry_request(self, params: dict[str, Any]) -> dict[str, Any]:
        move = params.get("move")
        if not isinstance(move, str) or not move:
            raise ApiError(ApiCode.BAD_REQUEST, "move: the move file's text")
        source = _source(params)
        try:  # every problem named, before anything else; off the loop (a file may be long)
            await asyncio.to_thread(movefile.loads, move, source or "<move file>")
        except ConfigError as exc:
            raise ApiError(ApiCode.BAD_REQUEST, str(exc)) from None
        return await self._carry(
            params, lambda carry: carry.run(move, self.cell, self.io, source=source)
        )

    async def resume(self, params: dict[str, Any]) -> dict[str, Any]:
        return await self._accepted(self._resume_request(params))

    async def _resume_request(self, params: dict[str, Any]) -> dict[str, Any]:
        run_id = req.identifier(params, "run")
        try:
            with Journal.in_dir(self.state_dir) as journal:
                kind = journal.run(run_id).kind
        except CellsyncError as exc:  # no such run, or no journal
            code = ApiCode.UNAVAILABLE if isinstance(exc, JournalFailed) else ApiCode.REFUSED
            raise ApiError(code, str(exc)) from None
        if kind is RunKind.WORKSPACE:
            return await self._workspace_resume(run_id)
        return await self._carry(params, lambda carry: carry.resume(run_id, self.cell, self.io))

    async def workspace(self, params: dict[str, Any]) -> dict[str, Any]:
        return await self._accepted(self._workspace_request(params))

    async def _workspace_request(self, params: dict[str, Any]) -> dict[str, Any]:
        text = _text(params, "task", "the task file's text")
        source = _source(params)
        try:  # validated completely (reachability, a schedule, the buffer) off the loop
            plan = await asyncio.to_thread(
                lambda: plan_workspace(self.cfg, taskfile.loads(text, source or "<task file>"))
            )
        except (ConfigError, TaskError) as exc:  # its keys, or its plan: every problem named
            raise ApiError(ApiCode.BAD_REQUEST, str(exc)) from None

        async def planned() -> Any:
            return plan

        return await self._coordinated(text, planned, "run workspace", source)

    async def approach(self, params: dict[str, Any]) -> dict[str, Any]:
        return await self._accepted(self._approach_request(params))

    async def _approach_request(self, params: dict[str, Any]) -> dict[str, Any]:
        text = _text(params, "file", "the task or move file's text")
        name = _source(params) or "the task or move file"
        try:
            start = await asyncio.to_thread(start_joints, self.cfg, text, name)
        except CellsyncError as exc:  # the file does not validate or plan: every problem
            raise ApiError(ApiCode.BAD_REQUEST, str(exc)) from None
        return await self._coordinated(
            text,
            lambda: approach_plan(self.cfg, self.cell, start, name),
            "run approach",
            _source(params),
        )

    async def stop(self, params: dict[str, Any]) -> dict[str, Any]:
        """Stop the run at its next segment boundary (a carry's robots finish the segment
        in progress; a workspace run's, what they were granted); it ends "stopped" and can
        be resumed. `stop` is the one that brakes."""
        run = self.run_in_progress()
        if not self.stop_run(str(params.get("reason") or "stopped by the operator")):
            raise ApiError(ApiCode.NO_RUN, "no run is in progress")
        # a run that had not started yet: no id, ended where it was (validation, planning)
        return {"run": run, "stopping": True, "started": run is not None}

    async def start_linked(self, move: str, started_by: str) -> dict[str, Any]:
        return await self._carry(
            {"mode": CarryMode.LOCKSTEP},
            lambda carry: carry.run(move, self.cell, self.io),
            started_by,
        )

    # ---------------------------------------------------------------- starting

    async def _carry(
        self,
        params: dict[str, Any],
        start: Callable[[Any], Awaitable[Any]],
        started_by: str = "run",
    ) -> dict[str, Any]:
        mode = params.get("mode", CarryMode.LOCKSTEP)
        block = params.get("block", 20)
        most = codec.field_kinds(m.Arm)["block"].hi  # type: ignore[attr-defined]
        if (
            mode not in CARRY_MODES
            or isinstance(block, bool)
            or not isinstance(block, int)
            or not 1 <= block <= most
        ):
            raise ApiError(
                ApiCode.BAD_REQUEST, f"mode: lockstep or timed; block: an integer 1..{most}"
            )

        async def build(journal: Journal, emit: Callable[[dict[str, Any]], None], who: str) -> Any:
            options = CarryOptions(mode=CarryMode(mode), block=block)
            carry = Carry(
                self.cfg,
                journal,
                cell_text=self.cell_text,
                options=options,
                emit=emit,
                started_by=who,
            )
            carry.on_segment = self.on_segment
            return carry

        return await self._launch(started_by, build, start)

    async def _coordinated(
        self,
        text: str,
        make_plan: Callable[[], Awaitable[Any]],
        started_by: str,
        source: str | None = None,
    ) -> dict[str, Any]:
        """A workspace run (a task's, or an approach's: its plan needs where the robots
        stand, so it is made once the privilege is held)."""

        async def build(journal: Journal, emit: Callable[[dict[str, Any]], None], who: str) -> Any:
            plan = await make_plan()
            return WorkspaceRun(
                self.cfg,
                self.cell_text,
                text,
                plan,
                journal,
                emit=emit,
                started_by=who,
                source=source,
            )

        return await self._launch(started_by, build, self._run_workspace)

    async def _workspace_resume(self, run_id: int) -> dict[str, Any]:
        async def build(journal: Journal, emit: Callable[[dict[str, Any]], None], who: str) -> Any:
            return await resumed_run(
                self.cfg, self.cell_text, journal, run_id, self.cell, emit=emit, started_by=who
            )

        return await self._launch("run resume", build, self._run_workspace)

    async def _run_workspace(self, run: Any) -> Any:
        return await run.run(self.cell, self.io)

    async def _launch(
        self, started_by: str, build: Callable[..., Any], start: Callable[[Any], Awaitable[Any]]
    ) -> dict[str, Any]:
        """Start a run in the background; answer once it runs, or with why it did not.
        ``build`` makes the runner (a coroutine: an approach's plan needs the robots'
        positions), ``start`` runs it. The loop's lag is probed meanwhile."""
        self.starting += 1
        self.on_start()
        try:
            return await self._begin(started_by, build, start)
        finally:
            self.starting -= 1

    async def _begin(
        self, started_by: str, build: Callable[..., Any], start: Callable[[Any], Awaitable[Any]]
    ) -> dict[str, Any]:
        why = self.not_ready()
        if why is not None:
            raise ApiError(ApiCode.UNAVAILABLE, why)
        try:
            grant = self.privilege.acquire(Holder.RUN, tuple(self.cell.links), f"a {started_by}")
        except PrivilegeBusy as exc:
            raise ApiError(ApiCode.BUSY, str(exc)) from None
        started: asyncio.Future[int] = asyncio.get_running_loop().create_future()

        def emit(event: dict[str, Any]) -> None:
            nonlocal grant
            kind = event.get("event")
            if kind == RunEvent.START and not started.done():
                started.set_result(int(event["run"]))
                grant = self.privilege.relabel(grant, f"run {event['run']} ({started_by})")
                self.status = {
                    "run": event["run"],
                    "mode": event["mode"],
                    "by": started_by,
                    "segment": event["first"] - 1,
                    "of": event["of"],
                }
            elif kind == RunEvent.SEGMENT and self.status is not None:
                if "robot" in event:  # a workspace run: each robot on its own path
                    self.status.setdefault("robots", {})[event["robot"]] = event["segment"]
                    self.status["segment"] = event["done"]
                else:
                    self.status["segment"] = event["segment"]
            self.publish({**event, "event": "run." + str(kind)})

        try:  # the grant is the body's from here; until it runs, it is given back on failure
            journal = Journal.in_dir(self.state_dir)
        except JournalFailed as exc:
            self.privilege.release(grant)
            raise ApiError(ApiCode.UNAVAILABLE, f"no run can start: {exc}") from None
        who = PEER.get() or "the daemon"
        who = who if started_by == "run" else f"{who}, {started_by}"

        async def body() -> None:
            try:
                runner = await build(journal, emit, who)
                self.runner = runner
                if self._stopped is not None:  # stopped as it was built: release nothing
                    runner.stop(self._stopped)
                result = await start(runner)
                outcome = getattr(result, "outcome", Outcome.DONE)
                if outcome is not Outcome.DONE and not started.done():  # ended before START
                    started.set_exception(ApiError(ApiCode.FAULT, str(result.fault)))
            except Exception as exc:
                error = _api_error(exc)
                if error.code is ApiCode.FAILED:  # a bug must not take the daemon down
                    log.exception("run failed")
                elif error.code is ApiCode.FAULT:
                    stopped = getattr(exc, "outcome", None) is Outcome.STOPPED
                    (log.info if stopped else log.error)("run ended early", error=str(exc))
                if not started.done():
                    started.set_exception(error)
            finally:
                self.status = None
                self.runner = None
                self.privilege.release(grant)
                if not started.done():
                    started.set_exception(
                        ApiError(
                            ApiCode.FAULT,
                            f"{self._stopped} before the run started: "
                            "nothing was sent to a controller",
                        )
                        if self._stopped
                        else ApiError(ApiCode.FAILED, "the run did not start")
                    )
                # Last, and off the loop: the close checkpoints the journal's log into the
                # database and syncs it (some 20 ms), which on the loop delayed the links.
                await asyncio.to_thread(journal.close)

        self.task = asyncio.create_task(body(), name="run")
        return {"run": await started}


def _api_error(exc: Exception) -> ApiError:
    """How a run that did not start is answered."""
    if isinstance(exc, ApiError):
        return exc
    if isinstance(exc, CarryRefused | WorkspaceRefused | TaskError):
        return ApiError(ApiCode.REFUSED, str(exc))  # the robots are not where it starts
    if isinstance(exc, CarryFault):
        return ApiError(ApiCode.FAULT, str(exc))
    if isinstance(exc, ConfigError):
        return ApiError(ApiCode.BAD_REQUEST, str(exc))
    if isinstance(exc, CellsyncError):  # a link lost before the run started
        return ApiError(ApiCode.UNAVAILABLE, str(exc))
    return ApiError(ApiCode.FAILED, f"{type(exc).__name__}: {exc}")


def _source(params: dict[str, Any]) -> str | None:
    """The file's name as the client gave it (``file_name``, optional): its problems and
    the journal name it; a name that is not a short printable string is refused."""
    name = params.get("file_name")
    if name is None:
        return None
    if not isinstance(name, str) or not name or len(name) > 4096 or not name.isprintable():
        raise ApiError(ApiCode.BAD_REQUEST, "file_name: the file's name, printable text")
    return name


def _text(params: dict[str, Any], key: str, what: str) -> str:
    value = params.get(key)
    if not isinstance(value, str) or not value:
        raise ApiError(ApiCode.BAD_REQUEST, f"{key}: {what}")
    return value
