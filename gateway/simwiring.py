"""Demo wiring: a simulated cell built from the cell configuration.

The only gateway module (with the CLI's `sim` and `demo` commands) that imports
sim_controller: it turns the gateway's configuration into the simulator's own specs, so
the simulator never imports the gateway.
"""

from __future__ import annotations

from dataclasses import replace

from gateway.config import CellConfig, RobotConfig
from sim_controller import ArmGeometry, ArmSpec, ProgramSpec, SimCell, SimControllerSpec


def controller_spec(robot: RobotConfig, *, ephemeral: bool = False) -> SimControllerSpec:
    k = robot.kinematics
    geometry = ArmGeometry(
        a1=k.a1, a2=k.a2, z_top=k.z_top, tool_x=k.tool_x, tool_y=k.tool_y,
        q_min=k.joint_min, q_max=k.joint_max,
    )  # fmt: skip
    arm = ArmSpec(
        geometry=geometry, joint_speed=k.joint_speed, joint_accel=k.joint_accel,
        linear_accel=k.linear_accel, home=robot.sim.home,
    )  # fmt: skip
    program = ProgramSpec(
        robot=robot.name, capacity=robot.sim.capacity, jog_mmps=robot.sim.jog_mmps,
        jog_degps=robot.sim.jog_degps, scan_period=robot.sim.scan_period_s,
    )  # fmt: skip
    return SimControllerSpec(
        program=program, arm=arm, host=robot.host, port=0 if ephemeral else robot.port
    )


def sim_cell(cfg: CellConfig, *, ephemeral: bool = False) -> SimCell:
    return SimCell([controller_spec(r, ephemeral=ephemeral) for r in cfg.robots])


def pointed_at(cfg: CellConfig, cell: SimCell) -> CellConfig:
    """The configuration with each robot's port replaced by its simulator's actual port."""
    robots = tuple(replace(r, host="127.0.0.1", port=cell[r.name].port) for r in cfg.robots)
    return replace(cfg, robots=robots)
