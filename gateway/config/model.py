"""The cell configuration's model: frozen dataclasses, built only by gateway.config.cellfile.

Units: millimetres, degrees, seconds (keys say so where it helps: ``*_s``). The cell frame
is the base frame of the first robot (the paper's "server robot"); every robot's ``base``
is its pose in that frame, so the second robot's base is the paper's (X', Y', Z', alpha).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class BasePose:
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    alpha: float = 0.0  # rotation about the cell's Z axis, degrees


@dataclass(frozen=True)
class Kinematics:
    """Cobra s600 defaults: gateway/config/cobra-s600.md gives each figure's source."""

    a1: float = 325.0
    a2: float = 275.0
    z_top: float = 387.0
    tool_x: float = 0.0
    tool_y: float = 0.0
    joint_min: tuple[float, float, float, float] = (-105.0, -150.0, 0.0, -360.0)
    joint_max: tuple[float, float, float, float] = (105.0, 150.0, 210.0, 360.0)
    joint_speed: tuple[float, float, float, float] = (386.0, 720.0, 1100.0, 1200.0)
    joint_accel: tuple[float, float, float, float] = (2000.0, 4000.0, 4000.0, 6000.0)
    linear_accel: float = 5000.0


@dataclass(frozen=True)
class RobotIo:
    """This robot's lines on the cell's I/O module (numbers from 0, the module's own)."""

    go: int  # module output wired to the controller's go input
    done: int  # module input wired from the controller's done output


@dataclass(frozen=True)
class IoConfig:
    """The cell PC's digital I/O module."""

    backend: str = "memory"
    params: dict[str, Any] = field(default_factory=dict)  # the backend's own keywords
    timeout_s: float = 0.05  # deadline of one request; a module answers in a few ms
    poll_interval_s: float = 0.0  # pause between done polls (0: back to back)


@dataclass(frozen=True)
class SimRobot:
    """How the simulator starts this robot's controller. capacity, the jog caps and the
    controller's own go input and done output are also the settings `cellsync vplus
    export` writes into the V+ programs' CONFIGURATION block for the real controller."""

    home: tuple[float, float, float, float] = (0.0, 90.0, 50.0, 0.0)
    capacity: int = 2000
    jog_mmps: float = 250.0
    jog_degps: float = 60.0
    scan_period_s: float = 0.016
    scan_jitter_s: float = 0.0
    fast_go_latency_s: float = 0.002  # go on a fast input (INT.EVENT); 0: the scan applies
    go_input: int = 1001  # the controller's XDIO input wired to the go line (1001-1012)
    done_output: int = 1  # the controller's XDIO output wired back as the done line (1-8)


@dataclass(frozen=True)
class RobotConfig:
    name: str
    host: str
    port: int
    base: BasePose = field(default_factory=BasePose)
    arm: str = "lefty"  # the arm configuration runs use: lefty or righty
    kinematics: Kinematics = field(default_factory=Kinematics)
    sim: SimRobot = field(default_factory=SimRobot)
    io: RobotIo | None = None  # None: this robot has no handshake lines


@dataclass(frozen=True)
class LinkSettings:
    read_timeout_s: float = 1.0
    connect_timeout_s: float = 2.0
    request_timeout_s: float = 1.0


@dataclass(frozen=True)
class DaemonConfig:
    """How `cellsync serve` is reached. The unix socket is always on; a TCP listener only
    if configured, on loopback only, and every TCP client first presents the token."""

    group: str | None = None  # its members may use the control socket (besides root)
    listen: tuple[str, int] | None = None  # loopback (host, port) of the TCP listener
    token_file: str | None = None  # the listener's token: one line, unreadable to others


@dataclass(frozen=True)
class CellConfig:
    name: str
    robots: tuple[RobotConfig, ...]
    link: LinkSettings = field(default_factory=LinkSettings)
    io: IoConfig | None = None
    daemon: DaemonConfig = field(default_factory=DaemonConfig)
    expected_skew_ms: float = 2.0  # start skew of the go line: a CX fast input, INT.EVENT
    # How far a controller's reported pose at a segment's end may be from the planned
    # point (mm, and degrees of yaw) before the run faults there.
    pose_tolerance_mm: float = 0.5
    source: str = "<memory>"

    def robot(self, name: str) -> RobotConfig:
        for r in self.robots:
            if r.name == name:
                return r
        raise KeyError(f"no robot named {name!r} in {self.source}")
