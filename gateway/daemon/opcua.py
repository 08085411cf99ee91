"""The daemon's OPC UA server (``[daemon] opcua = "127.0.0.1:4840"``): what plant software
(a SCADA, an MES) reads, from asyncua, on the daemon's own event loop. Off unless the cell
file names the address. Read-only: no node can be written and no method moves anything
(a stop from the plant is not offered; `cellsync stop` and the hardware e-stop are).

The address space follows OPC 40010 (Robotics) where it fits, without loading its
nodeset: under Objects, ``DeviceSet/<cell>`` is the motion device system, with
``MotionDevices/<robot>`` (each arm: its mode, pose, joints, arm configuration) and
``Controllers/<robot>`` (each SmartController: its link's state and why it is down, its
latched error), and cellsync's own ``Run`` (the run in progress: id, mode, segment of
total, start skew, strain, pauses) and ``Journal`` (the last runs, one line each).

Values are refreshed every UPDATE_S from the daemon's status (the same the CLI shows:
one STATE request per controller), and at once on every published event.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable
from typing import Any

import structlog
from asyncua import ua
from asyncua.common.node import Node
from asyncua.server.server import Server

log = structlog.get_logger("cellsync.opcua")

# The values' refresh period: a SCADA polls at about a second; faster costs the links a
# STATE request per controller each time.
UPDATE_S = 1.0
NAMESPACE = "urn:cellsync"
LAST_RUNS = 10  # runs the Journal node lists
STOP_S = 2.0  # the server's stop waits at most this long for its clients' connections

Status = Callable[[], Awaitable[dict[str, Any]]]
LastRuns = Callable[[], list[str]]


class OpcUaServer:
    def __init__(self, cell: str, robots: list[str], status: Status, last_runs: LastRuns) -> None:
        self.cell, self.robots = cell, robots
        self.status, self.last_runs = status, last_runs
        self.server = Server()
        self._vars: dict[str, Node] = {}
        self._task: asyncio.Task[None] | None = None
        self._changed = asyncio.Event()
        self._last_event: dict[str, Any] = {}
        self.port: int | None = None

    async def start(self, host: str, port: int) -> None:
        await self.server.init()
        self.server.set_server_name(f"cellsync {self.cell}")
        self.server.set_endpoint(f"opc.tcp://{host}:{port}/cellsync/")
        self.server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
        idx = await self.server.register_namespace(NAMESPACE)
        objects = self.server.nodes.objects
        device_set = await objects.add_object(idx, "DeviceSet")
        system = await device_set.add_object(idx, self.cell)
        devices = await system.add_object(idx, "MotionDevices")
        controllers = await system.add_object(idx, "Controllers")
        await self._var(system, idx, "Ready", False)
        for robot in self.robots:
            arm = await devices.add_object(idx, robot)
            await self._var(arm, idx, "Mode", "", f"{robot}.mode")
            await self._var(arm, idx, "ArmConfiguration", "", f"{robot}.arm")
            await self._var(arm, idx, "Pose", [0.0] * 4, f"{robot}.pose")  # x y z yaw
            await self._var(arm, idx, "Joints", [0.0] * 4, f"{robot}.joints")
            ctl = await controllers.add_object(idx, robot)
            await self._var(ctl, idx, "LinkState", "", f"{robot}.link")
            await self._var(ctl, idx, "LinkError", "", f"{robot}.link_error")
            await self._var(ctl, idx, "Error", 0, f"{robot}.error")
        run = await system.add_object(idx, "Run")
        for name, value in (
            ("InProgress", False),
            ("Id", 0),
            ("Mode", ""),
            ("Segment", 0),
            ("Of", 0),
            ("SkewMs", 0.0),
            ("StrainMm", 0.0),
            ("Pauses", 0),
        ):
            await self._var(run, idx, name, value, f"run.{name}")
        journal = await system.add_object(idx, "Journal")
        await self._var(journal, idx, "LastRuns", [""], "journal.last")
        await self.server.start()
        self.port = port
        await self.refresh()
        self._task = asyncio.create_task(self._refresher(), name="opcua")

    async def _var(self, parent: Node, idx: int, name: str, value: Any, key: str = "") -> None:
        node = await parent.add_variable(idx, name, value)  # read-only: never set writable
        self._vars[key or name] = node

    def on_event(self, event: dict[str, Any]) -> None:
        """A published daemon event: the values are refreshed now, not at the next tick."""
        self._last_event = event
        self._changed.set()

    async def _refresher(self) -> None:
        while True:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._changed.wait(), UPDATE_S)  # the refresh period
            self._changed.clear()
            try:
                await self.refresh()
            except Exception as exc:  # noqa: BLE001 - a value not refreshed is logged, not fatal
                log.warning("OPC UA values not refreshed", error=str(exc))

    async def refresh(self) -> None:
        """Every value, from the daemon's status now."""
        st = await self.status()
        v = self._vars
        await v["Ready"].write_value(bool(st.get("ready")))
        for r in st.get("robots", []):
            name = r["name"]
            arm = r.get("arm") or ""
            await v[f"{name}.mode"].write_value(r.get("mode") or "")
            await v[f"{name}.arm"].write_value(arm)
            if r.get("pose") is not None:
                await v[f"{name}.pose"].write_value([float(x) for x in r["pose"]])
                await v[f"{name}.joints"].write_value([float(x) for x in r["joints"]])
            await v[f"{name}.link"].write_value(r["link"])
            await v[f"{name}.link_error"].write_value(r.get("link_error") or "")
            await v[f"{name}.error"].write_value(int(r.get("error") or 0))
        run = st.get("run")
        event = self._last_event
        await v["run.InProgress"].write_value(run is not None)
        if run is not None:
            await v["run.Id"].write_value(int(run["run"]))
            await v["run.Mode"].write_value(str(run["mode"]))
            await v["run.Segment"].write_value(int(run["segment"]))
            await v["run.Of"].write_value(int(run["of"]))
            if event.get("event") == "run.segment":
                for key, name, kind in (
                    ("skew_ms", "SkewMs", float),
                    ("strain_mm", "StrainMm", float),
                    ("pauses", "Pauses", int),
                ):
                    if event.get(key) is not None:
                        await v[f"run.{name}"].write_value(kind(event[key]))
        await v["journal.last"].write_value(self.last_runs() or [""])

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        try:  # a client that never closes its connection must not hold the daemon's stop
            await asyncio.wait_for(self.server.stop(), STOP_S)
        except TimeoutError:
            log.warning("OPC UA server stopped with clients still connected", within_s=STOP_S)
