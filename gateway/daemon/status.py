"""What `cellsync status` shows of the cell: each robot's link, state and lines.

The same for the daemon (over its own links) and for `status` without a daemon (over
links of its own): every robot entry has every key, None where a value is unknown, so a
script never sees a key vanish while a link reconnects.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from drivers.errors import IoError
from drivers.io.base import IoBackend, IoState
from drivers.link import ControllerLink, LinkState
from gateway.config import CellConfig
from gateway.daemon.jogcaps import JogCaps
from gateway.run.iomap import IoMap
from protocol import messages as m
from protocol.errors import CellsyncError

STATUS_IO_TIMEOUT_S = 0.2  # status reads the lines once; a slow module must not stall it
# The fields of a robot in `status`, always all present (None where unknown), so that a
# script never sees a key vanish while a link reconnects.
ROBOT_STATUS_KEYS = (
    "mode",
    "joints",
    "pose",
    "error",
    "run",
    "segment",
    "flags",
    "arm",
    "jog_caps",
    "lines",
    "state_error",
    "link_error",
    "sessions",
)


def robot_mode(flags: int) -> str:
    """One word for what a controller is doing, most important first."""
    f = m.StateFlag(flags)
    for flag, word in (
        (m.StateFlag.ESTOP, "estop"),
        (m.StateFlag.FAULT, "fault"),
        (m.StateFlag.RUNNING, "running"),
        (m.StateFlag.ARMED, "armed"),
    ):
        if f & flag:
            return word
    if not f & m.StateFlag.POWER:
        return "power off"
    return "moving" if f & m.StateFlag.MOVING else "idle"


async def cell_status(
    cfg: CellConfig,
    links: Mapping[str, ControllerLink],
    io: IoBackend | None,
    iomap: IoMap | None,
    *,
    ready: bool,
    privilege: dict[str, object] | None = None,
    run: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The status of the cell: {"cell", "ready", "robots", "io", "privilege", "run"}."""
    lines = await line_levels(cfg, io, iomap)
    robots = []
    for name, link in links.items():
        entry: dict[str, Any] = {
            "name": name,
            "link": link.state.value,
            **dict.fromkeys(ROBOT_STATUS_KEYS),
        }
        entry["sessions"] = link.sessions  # sessions opened: one more is a drop
        if link.welcome is not None:
            entry["jog_caps"] = JogCaps.of(link.welcome).as_json()
        if link.state is not LinkState.READY:
            entry["link_error"] = link.last_error  # why it is not up, as the link saw it
        else:
            try:
                st = await link.get_state()
            except CellsyncError as exc:
                entry["state_error"] = str(exc)
            else:
                entry.update(
                    mode=robot_mode(st.state_flags),
                    joints=list(st.joints),
                    pose=list(st.pose),
                    error=st.error,
                    run=st.run,
                    segment=st.segment,
                    flags=[f.name for f in m.StateFlag if st.state_flags & f],
                    # the arm configuration it stands in, as a cell file names it
                    arm=_arm(st.state_flags),
                )
        if name in lines:
            entry["lines"] = lines[name]
        robots.append(entry)
    io_state: dict[str, Any] | None = None
    if io is not None:
        io_state = {"backend": io.name, "state": io.state.value}
        if io.state is not IoState.READY:
            io_state["error"] = io.last_error  # why it is not up, as the backend saw it
    return {
        "cell": cfg.name,
        "ready": ready,
        "robots": robots,
        "io": io_state,
        "privilege": privilege,
        "run": run,
    }


def _arm(flags: int) -> str:
    config = m.ArmConfig.LEFTY if flags & m.StateFlag.LEFTY else m.ArmConfig.RIGHTY
    return config.value.lower()


async def line_levels(
    cfg: CellConfig, io: IoBackend | None, iomap: IoMap | None
) -> dict[str, dict[str, bool]]:
    """Each robot's go output and done input as the module holds them now."""
    if io is None or iomap is None or io.state is not IoState.READY:
        return {}
    mp = iomap
    try:
        go = await io.read_outputs(mp.go_first, mp.go_count, STATUS_IO_TIMEOUT_S)
        done = await io.read_inputs(mp.done_first, mp.done_count, STATUS_IO_TIMEOUT_S)
    except IoError:
        return {}
    out = {}
    for r in cfg.robots:
        if r.io is not None:
            a, b = mp.go_offset[r.name]
            out[r.name] = {"go_a": go[a], "go_b": go[b], "done": done[mp.done_offset[r.name]]}
    return out
