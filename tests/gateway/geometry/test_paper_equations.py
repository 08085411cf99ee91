"""The paper's equations 1-8 (section 2) as special cases of the planner's rigid-body model.

Each equation is written here literally as printed, then compared with what the planner
computes exactly. Where one holds only in a special case, the test says which case; where
it is wrong as printed, the test shows the corrected form that the planner uses:

- eq 1 (dx on the server -> client): holds for every alpha: the client sees R(-alpha) d.
- eq 2 (dy): the sign of dx' is wrong; correct is dx' = +dy sin(alpha). As printed it
  holds only where sin(alpha) = 0: alpha = 0 or 180 deg (robots facing each other).
- eq 3 (server position after a rotation by dtheta about x): with the grasp at +l1 along
  y from x, correct is P_s = P_si + (-l1 sin(dtheta), l1 (cos(dtheta) - 1)); as printed
  the y part lacks "- l1", so it does not reduce to the start at dtheta = 0.
- eqs 4 and 6 (the client's displacement from the server's): they hold when both grasps
  lie on the same side of x (x on the grasp line outside the segment); with x between the
  grasps, as the paper's text has it, the client moves the opposite way: dP_c = -(l2/l1) dP_s.
- eq 7 (the client's position in its own frame): with both grasps on the same side of x
  and the "- l2" constant of eq 3 restored, it holds where sin(alpha) = 0.
- eqs 3 and 8 (joint 4): theta4 = theta4_i - dtheta is the tool-yaw change with joint 4
  counted the other way (yaw = q1 + q2 - q4) and holds for the joint itself when the arm
  does not move (rotation about that robot's own grasp). In cellsync's convention
  (yaw = q1 + q2 + q4, as V+ reports it) every tool's yaw turns by +dtheta and joint 4
  follows from the inverse kinematics.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from gateway import config as config
from gateway.geometry.carry.planner import About, CarryRequest, Grasp, Move, PlanSettings, plan
from gateway.geometry.frames import to_robot

L = 150.0


def cell(alpha: float, x2: float = 900.0, y2: float = 0.0) -> config.CellConfig:
    return config.loads(
        f"""
[cell]
name = "paper"
[[robot]]
name = "r1"
host = "h"
port = 1
arm = "lefty"
[[robot]]
name = "r2"
host = "h"
port = 2
arm = "righty"
base = {{ x = {x2}, y = {y2}, alpha = {alpha} }}
"""
    )


def facing(alpha: float, grasp: tuple[float, float], reach: float = 400.0) -> config.CellConfig:
    """A cell whose robot 2, turned by alpha, stands ``reach`` mm behind its grasp."""
    a = math.radians(alpha)
    return cell(alpha, grasp[0] - reach * math.cos(a), grasp[1] - reach * math.sin(a))


def request(
    c: config.CellConfig, g1: tuple[float, float], g2: tuple[float, float], moves: tuple[Move, ...]
) -> CarryRequest:
    """Grasps given in the cell frame (yaw 0), converted to each robot's own frame."""
    poses = []
    for name, (x, y) in (("r1", g1), ("r2", g2)):
        p = to_robot(c.robot(name).base, np.array([x, y, 300.0, 0.0]))
        poses.append(Grasp(name, (float(p[0]), float(p[1]), float(p[2]), float(p[3]))))
    length = math.dist(g1, g2)
    return CarryRequest(
        "paper", length, tuple(poses), moves, PlanSettings(linkage_tolerance_mm=0.05)
    )


def displacement(c: config.CellConfig, req: CarryRequest, robot: int) -> np.ndarray:
    p = plan(c, req).robots[robot].points
    return p[-1] - p[0]  # in that robot's own frame


# ------------------------------------------------------------------ equations 1 and 2


@pytest.mark.parametrize("alpha", [0.0, 30.0, 135.0, 180.0, -60.0])
def test_eq1_a_server_dx_is_dx_cos_alpha_minus_dx_sin_alpha_for_the_client(alpha: float) -> None:
    c, dx = facing(alpha, (520.0, 290.0)), 20.0
    req = request(c, (420.0, 180.0), (520.0, 290.0), (Move("translate", by=(dx, 0.0, 0.0)),))
    d = displacement(c, req, 1)
    a = math.radians(alpha)
    paper = (dx * math.cos(a), -dx * math.sin(a))
    assert d[:2] == pytest.approx(paper, abs=1e-9)


@pytest.mark.parametrize("alpha", [0.0, 180.0])
def test_eq2_as_printed_holds_where_sin_alpha_is_zero(alpha: float) -> None:
    c, dy = facing(alpha, (520.0, 290.0)), 20.0
    req = request(c, (420.0, 180.0), (520.0, 290.0), (Move("translate", by=(0.0, dy, 0.0)),))
    a = math.radians(alpha)
    paper = (-dy * math.sin(a), dy * math.cos(a))
    assert displacement(c, req, 1)[:2] == pytest.approx(paper, abs=1e-9)


def test_eq2_as_printed_has_the_wrong_sign_otherwise_and_the_planner_uses_the_rotation() -> None:
    alpha, dy = 30.0, 20.0
    c = facing(alpha, (520.0, 290.0))
    req = request(c, (420.0, 180.0), (520.0, 290.0), (Move("translate", by=(0.0, dy, 0.0)),))
    d = displacement(c, req, 1)[:2]
    a = math.radians(alpha)
    assert d == pytest.approx((dy * math.sin(a), dy * math.cos(a)), abs=1e-9)  # R(-alpha)(0, dy)
    assert d[0] == pytest.approx(-(-dy * math.sin(a)))  # the printed dx' has the opposite sign
    # and eqs 1-2 together as printed are no rotation: their matrix has det cos^2 - sin^2
    printed = np.array([[math.cos(a), -math.sin(a)], [-math.sin(a), math.cos(a)]])
    assert np.linalg.det(printed) == pytest.approx(math.cos(2 * a))


# ------------------------------------------------------------------ equations 3 to 8

# The grasp line along y: the server's grasp above, the client's below, so x between them
# at fraction f from the server's grasp: l1 = f L, l2 = (1 - f) L.
X0, YS, YC = 450.0, 200.0, 50.0


def rotation(fraction: float, dtheta: float, alpha: float = 180.0) -> tuple[np.ndarray, np.ndarray]:
    c = facing(alpha, (X0, YC))
    req = request(
        c, (X0, YS), (X0, YC), (Move("rotate", angle=dtheta, about=About("fraction", fraction)),)
    )
    return displacement(c, req, 0), displacement(c, req, 1)


def eq3(p_si: tuple[float, float], l1: float, dtheta: float) -> tuple[float, float]:
    d = math.radians(dtheta)
    return (p_si[0] - l1 * math.sin(d), p_si[1] + l1 * math.cos(d))  # as printed


@pytest.mark.parametrize("dtheta", [5.0, 15.0, -10.0])
def test_eq3_corrected_gives_the_servers_position(dtheta: float) -> None:
    f = 0.4
    l1 = f * L
    ds, _ = rotation(f, dtheta)
    d = math.radians(dtheta)
    assert ds[:2] == pytest.approx((-l1 * math.sin(d), l1 * (math.cos(d) - 1.0)), abs=1e-9)
    printed = eq3((X0, YS), l1, dtheta)
    assert printed[0] - X0 == pytest.approx(ds[0], abs=1e-9)  # the x part holds as printed
    assert printed[1] - YS - ds[1] == pytest.approx(l1)  # the y part is off by l1 ...
    assert eq3((X0, YS), l1, 0.0) != (X0, YS)  # ... so it does not reduce at dtheta = 0


@pytest.mark.parametrize("f", [0.25, 0.5, 0.8])
def test_eqs_4_and_6_hold_in_magnitude_only_with_x_between_the_grasps(f: float) -> None:
    ds, dc = rotation(f, 12.0, alpha=0.0)  # alpha 0: r2's frame is the cell's
    l1, l2 = f * L, (1 - f) * L
    assert dc[:2] == pytest.approx(-(l2 / l1) * ds[:2], abs=1e-9)  # opposite directions
    eq6 = (l1 * X0 + ds[0] * l2) / l1 - X0  # eq 6 as printed, as a displacement
    assert abs(eq6) == pytest.approx(abs(dc[0]), abs=1e-9)
    assert eq6 == pytest.approx(-dc[0], abs=1e-9)


@pytest.mark.parametrize("f", [-0.5, 1.5])
def test_eqs_4_and_6_hold_as_printed_with_both_grasps_on_one_side_of_x(f: float) -> None:
    ds, dc = rotation(f, 12.0, alpha=0.0)
    l1, l2 = abs(f) * L, abs(1 - f) * L
    assert ds[0] / dc[0] == pytest.approx(l1 / l2)  # eq 4
    assert ds[1] / dc[1] == pytest.approx(l1 / l2)
    pc = ((l1 * X0 + ds[0] * l2) / l1, (l1 * YC + ds[1] * l2) / l1)  # eq 6
    assert (pc[0] - X0, pc[1] - YC) == pytest.approx(tuple(dc[:2]), abs=1e-9)


@pytest.mark.parametrize("alpha", [0.0, 180.0])
@pytest.mark.parametrize("dtheta", [8.0, -14.0])
def test_eq7_with_its_constant_restored_holds_where_sin_alpha_is_zero(
    alpha: float, dtheta: float
) -> None:
    # both grasps below x (x above the segment), client at l2 from x; the client's own frame
    f = -0.5
    _, dc = rotation(f, dtheta, alpha)
    l2 = (1 - f) * L
    d, a = math.radians(dtheta), math.radians(alpha)
    # eq 7 with the grasp below x (l2 -> -l2) and the constant that eq 3 also lacks
    x7 = +l2 * math.sin(d + a) - l2 * math.sin(a)
    y7 = -l2 * math.cos(d - a) + l2 * math.cos(a)
    assert dc[:2] == pytest.approx((x7, y7), abs=1e-9)


def test_eq8_every_tool_turns_with_the_object_and_joint4_follows_the_arm() -> None:
    dtheta = 10.0
    c = facing(180.0, (X0, YC))
    req = request(
        c, (X0, YS), (X0, YC), (Move("rotate", angle=dtheta, about=About("grasp", robot="r1")),)
    )
    result = plan(c, req)
    for rp in result.robots:
        assert rp.points[-1, 3] - rp.points[0, 3] == pytest.approx(dtheta)  # tool yaw: +dtheta
    server = result.robots[0]
    dq = server.joints[-1] - server.joints[0]
    assert dq[:3] == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)  # the server's arm stays put
    assert dq[3] == pytest.approx(dtheta)  # so joint 4 alone turns: -dtheta counted the paper's way
    client = result.robots[1]
    dqc = client.joints[-1] - client.joints[0]
    assert dqc[3] == pytest.approx(dtheta - dqc[0] - dqc[1])  # joint 4 follows the arm
