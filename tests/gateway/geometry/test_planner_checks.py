"""Each check of the planner on its own: the request that fails exactly that check (every
other check would pass it), the error's exact text and what it names, and the edge just
inside the check that plans."""

from __future__ import annotations

import math
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from gateway import config as config
from gateway.geometry.carry import planner
from gateway.geometry.carry.planner import (
    About,
    CarryRequest,
    Grasp,
    Move,
    Plan,
    PlanError,
    PlanSettings,
    plan,
)
from gateway.geometry.frames import to_cell, to_robot
from gateway.geometry.kinematics import ScaraModel
from tests.gateway.geometry.test_planner import CELL, REQ, with_moves

MODEL = ScaraModel.from_config(CELL.robot("r1").kinematics)
UP = Move("translate", by=(0.0, 0.0, 10.0))


def refused(req: CarryRequest) -> PlanError:
    with pytest.raises(PlanError) as info:
        plan(CELL, req)
    return info.value


# --------------------------------------------------------------------------- settings


@pytest.mark.parametrize(
    "name",
    ["max_segment_mm", "max_segment_deg", "linkage_tolerance_mm", "speed_mmps", "angular_degps"],
)
@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_each_setting_must_be_a_positive_number(name: str, bad: float) -> None:
    err = refused(with_moves(UP, **{name: bad}))
    assert str(err) == f"setting {name} must be a positive number, got {bad}"
    assert (err.move, err.point, err.robot) == (None, None, None)


def test_samples_per_segment_must_be_at_least_one() -> None:
    err = refused(replace(REQ, moves=(UP,), settings=replace(REQ.settings, samples_per_segment=0)))
    assert str(err) == "setting samples_per_segment must be at least 1"
    one = plan(
        CELL, replace(REQ, moves=(UP,), settings=replace(REQ.settings, samples_per_segment=1))
    )
    assert one.segments == 2


@pytest.mark.parametrize("length", [math.nan, -150.0, 0.0, math.inf])
def test_the_grasp_length_must_be_a_positive_number(length: float) -> None:
    err = refused(replace(REQ, grasp_length=length))
    assert str(err) == f"object 'bar': grasp length must be positive, got {length}"


def test_two_grasps_of_one_robot_are_refused() -> None:
    err = refused(replace(REQ, grasps=(REQ.grasps[0], REQ.grasps[0])))
    assert str(err) == "a robot holds two grasps: ['r1', 'r1']"


def test_a_grasp_of_a_robot_not_in_the_cell_is_refused() -> None:
    err = refused(replace(REQ, grasps=(REQ.grasps[0], replace(REQ.grasps[1], robot="r7"))))
    assert str(err) == "grasp of 'r7': no such robot in the cell"


@pytest.mark.parametrize("k", range(4))
def test_a_grasp_pose_that_is_not_finite_is_refused(k: int) -> None:
    pose = list(REQ.grasps[1].pose)
    pose[k] = math.nan
    err = refused(replace(REQ, grasps=(REQ.grasps[0], replace(REQ.grasps[1], pose=tuple(pose)))))
    assert str(err) == f"grasp of r2 pose is not a finite number: {pose}"


def test_one_grasp_is_not_enough() -> None:
    assert str(refused(replace(REQ, grasps=REQ.grasps[:1]))) == (
        "object 'bar': needs at least two grasps, got 1"
    )


# --------------------------------------------------------------------------- moves


def test_a_translation_with_an_angle_is_refused() -> None:
    err = refused(with_moves(UP, Move("translate", by=(1.0, 0.0, 0.0), angle=5.0)))
    assert (str(err), err.move) == ("move 2: a translation has no angle (use compose)", 2)


def test_a_rotation_with_a_translation_is_refused() -> None:
    err = refused(
        with_moves(Move("rotate", by=(0.0, 0.0, 1.0), angle=5.0, about=About("fraction", 0.5)))
    )
    assert str(err) == "move 1: a rotation has no translation (use compose)"


def test_a_compose_needs_its_rotation_point() -> None:
    err = refused(with_moves(Move("compose", by=(1.0, 0.0, 0.0), angle=5.0)))
    assert str(err) == "move 1: a compose needs a rotation point ('about')"


@pytest.mark.parametrize("k", range(2))
def test_a_rotation_point_that_is_not_finite_is_refused(k: int) -> None:
    point = [10.0, 10.0]
    point[k] = math.inf
    err = refused(
        with_moves(Move("rotate", angle=5.0, about=About("object", point=(point[0], point[1]))))
    )
    assert (
        str(err)
        == f"move 1: the rotation point is not a finite number: [0.0, {point[0]}, {point[1]}]"
    )


def test_a_move_that_does_nothing_is_refused_but_a_lift_alone_is_a_move() -> None:
    assert str(refused(with_moves(UP, Move("translate")))) == (
        "move 2: the move does nothing (no translation, no rotation)"
    )
    plan(CELL, with_moves(Move("translate", by=(0.0, 0.0, -1.0))))
    plan(CELL, with_moves(Move("translate", by=(0.0, 1.0, 0.0))))


def test_grasps_that_coincide_are_refused() -> None:
    g2 = to_robot(
        CELL.robot("r2").base, to_cell(CELL.robot("r1").base, np.array(REQ.grasps[0].pose))
    )
    err = refused(replace(REQ, grasps=(REQ.grasps[0], Grasp("r2", tuple(g2)))))
    assert str(err) == "object 'bar': grasps 1 and 2 coincide: a zero-length object"


@pytest.mark.parametrize(
    ("length", "ok"), [(150.049, True), (149.951, True), (150.051, False), (149.949, False)]
)
def test_the_grasps_must_be_the_grasp_length_apart_within_the_tolerance(
    length: float, ok: bool
) -> None:
    req = replace(REQ, grasp_length=length, moves=(UP,))
    if ok:
        plan(CELL, req)
        return
    assert str(refused(req)) == (
        f"object 'bar': the grasps are 150.000 mm apart, the object's grasp length is "
        f"{length:g} mm (tolerance 0.05)"
    )


# --------------------------------------------------------------------------- pivots


def pivot_cell_track(result: Plan) -> np.ndarray:
    """Each point's cell xy of grasp 1 and 2, shape (2, n, 2)."""
    return np.stack([to_cell(CELL.robot(rp.robot).base, rp.points)[:, :2] for rp in result.robots])


@pytest.mark.parametrize(
    ("about", "pivot"),
    [
        (About("fraction", 0.25), (437.5, 150.0)),
        (About("grasp", robot="r2"), (550.0, 150.0)),
        (About("grasp", robot="r1"), (400.0, 150.0)),
        (About("object", point=(30.0, 40.0)), (430.0, 190.0)),
        (About("cell", point=(480.0, 100.0)), (480.0, 100.0)),
    ],
    ids=["fraction", "grasp-r2", "grasp-r1", "object", "cell"],
)
def test_each_kind_of_rotation_point_stays_put(about: About, pivot: tuple[float, float]) -> None:
    result = plan(CELL, with_moves(Move("rotate", angle=12.0, about=about)))
    track = pivot_cell_track(result)
    for g in range(2):
        r = np.linalg.norm(track[g] - np.array(pivot), axis=1)
        assert np.ptp(r) < 1e-6  # each grasp on a circle about the pivot
    # and the object turned by the angle about it: grasp 1's bearing from the pivot
    a0 = np.degrees(np.arctan2(*(track[0, 0] - pivot)[::-1]))
    a1 = np.degrees(np.arctan2(*(track[0, -1] - pivot)[::-1]))
    if np.linalg.norm(track[0, 0] - pivot) > 1e-6:
        assert (a1 - a0 + 180) % 360 - 180 == pytest.approx(12.0)


def test_a_compose_moves_its_pivot_straight_while_turning() -> None:
    result = plan(
        CELL,
        with_moves(Move("compose", by=(0.0, 40.0, 0.0), angle=-10.0, about=About("fraction", 0.5))),
    )
    track = pivot_cell_track(result)
    mid = (track[0] + track[1]) / 2
    assert mid[-1] == pytest.approx((475.0, 190.0), abs=1e-9)
    u = np.linspace(0, 1, len(mid))
    assert mid == pytest.approx(np.column_stack([475.0 + 0 * u, 150.0 + 40 * u]), abs=1e-9)


def test_moves_after_a_turn_start_from_where_the_last_one_ended() -> None:
    """The second rotation's pivot, given as a cell point, is taken in the object frame
    after the first move: the grasp it names must stay put."""
    first = Move("rotate", angle=30.0, about=About("grasp", robot="r1"))
    result = plan(
        CELL, with_moves(first, Move("rotate", angle=-30.0, about=About("grasp", robot="r2")))
    )
    track = pivot_cell_track(result)
    n1 = result.segments_per_move[0]
    assert np.ptp(np.linalg.norm(track[0, n1:] - track[1, n1], axis=1)) < 1e-6
    assert np.ptp(track[1, n1:], axis=0) == pytest.approx((0, 0), abs=1e-9)


# --------------------------------------------------------------------------- joints


@pytest.mark.parametrize(
    ("dz", "ok"), [(86.999, True), (87.01, False), (-122.999, True), (-123.01, False)]
)
def test_the_joint_limits_are_exact(dz: float, ok: bool) -> None:
    """Both grasps at z 300: q3 = z_top - z = 87 mm; joint 3 runs 0..210 mm."""
    req = with_moves(Move("translate", by=(0.0, 0.0, dz)))
    if ok:
        result = plan(CELL, req)
        assert result.limit_margin[0] == pytest.approx(0.001, abs=1e-6)
        assert result.limit_margin[2] == 3
        return
    err = refused(req)
    q3 = 87.0 - dz
    assert err.robot == "r1" and err.move == 1 and err.point == result_points(req)
    assert err.reason.endswith(f": joint 3 would be {q3:.3f}, outside 0..210")


def result_points(req: CarryRequest) -> int:
    """The last point of a single-move plan (where a straight lift first crosses a limit)."""
    by = req.moves[0].by
    return math.ceil(math.dist((0, 0, 0), by) / req.settings.max_segment_mm)


def radial(d: float) -> Move:
    """r1's grasp d mm farther from r1's base (towards full stretch)."""
    x, y = REQ.grasps[0].pose[:2]
    r = math.hypot(x, y)
    return Move("translate", by=(d * x / r, d * y / r, 0.0))


def test_the_singularity_margin_is_a_limit_of_its_own() -> None:
    """Out along r1's radius until |q2| is 1.5 deg at the end: inside every joint range
    and within reach, refused with a 2 deg margin, planned with a 1 deg one."""
    q2 = math.radians(1.5)
    target = math.sqrt(MODEL.a1**2 + MODEL.a2**2 + 2 * MODEL.a1 * MODEL.a2 * math.cos(q2))
    d = target - math.hypot(*REQ.grasps[0].pose[:2])
    req = with_moves(radial(d), max_segment_mm=1000.0)
    loose = plan(CELL, replace(req, settings=replace(req.settings, singularity_margin_deg=1.0)))
    assert loose.singularity_margin_deg == pytest.approx(1.5, abs=1e-6)
    err = refused(req)  # the default margin: 2 deg
    assert (err.move, err.point, err.robot) == (1, 1, "r1")
    assert "joint 2 at 1.500 deg is within 2 deg of the stretched-arm singularity" in err.reason


def test_a_point_out_of_reach_names_the_point_and_the_reach() -> None:
    req = with_moves(radial(200.0), max_segment_mm=1000.0)
    err = refused(replace(req, settings=replace(req.settings, samples_per_segment=1)))
    assert (err.move, err.point, err.robot) == (1, 1, "r1")  # the end point
    assert re.fullmatch(
        r"\([-\d.]+, [-\d.]+, 300\.000, 0\.000\) is outside the reach of the "
        r"arm \(50 to 600 mm\)",
        err.reason,
    ), err.reason


def test_a_bad_sample_inside_a_segment_names_the_segment() -> None:
    err = refused(with_moves(radial(200.0), max_segment_mm=1000.0))  # 8 samples a segment
    assert (err.move, err.point, err.robot) == (1, 0, "r1")  # the segment from point 0
    assert err.reason.startswith("segment 1, inside the straight line: (")
    assert err.reason.endswith("is outside the reach of the arm (50 to 600 mm)")


def test_joint_4_stays_on_the_turn_of_the_grasp() -> None:
    q4 = 300.0  # the start's joint 4 one turn up: kept, not re-chosen
    req = replace(
        with_moves(Move("rotate", angle=10.0, about=About("fraction", 0.5))),
        grasps=(replace(REQ.grasps[0], q4=q4), REQ.grasps[1]),
    )
    result = plan(CELL, req)
    j4 = result.robots[0].joints[:, 3]
    assert j4[0] > 180.0  # the turn nearest 300
    assert np.abs(np.diff(j4)).max() < 2.0  # continuous
    free = plan(CELL, with_moves(Move("rotate", angle=10.0, about=About("fraction", 0.5))))
    assert free.robots[0].joints[:, 3] == pytest.approx(j4 - 360.0, abs=1e-6)


# --------------------------------------------------------------------------- pacing


def test_joint_speed_binds_and_is_kept_with_the_profile_peak() -> None:
    """Caps on the Cartesian speed and yaw rate far above what the joints allow: every
    segment's duration is then set by its fastest joint, whose average rate times the
    triangle's peak factor (2, and 10 % for the controller's finer sampling: 2.2) stays
    under that joint's limit, and reaches it."""
    req = with_moves(
        Move("rotate", angle=40.0, about=About("grasp", robot="r1")),
        speed_mmps=1e6,
        angular_degps=1e6,
    )
    # and accelerations far above too (else they pace a rest-to-rest segment first)
    quick = replace(
        CELL,
        robots=tuple(
            replace(
                r,
                kinematics=replace(
                    r.kinematics, linear_accel=1e9, angular_accel=1e9, angular_speed=1e6
                ),
            )
            for r in CELL.robots
        ),
    )
    result = plan(quick, req)
    worst = 0.0
    for rp in result.robots:
        model = ScaraModel.from_config(CELL.robot(rp.robot).kinematics)
        rate = np.abs(np.diff(rp.joints, axis=0)) / result.durations[:, None]
        use = 2.2 * rate / np.asarray(model.qdot_max)
        assert (use <= 1 + 1e-9).all()
        worst = max(worst, float(use.max()))
    assert worst > 0.85  # the joint limit is what paced it (up to the 1 ms grid)


def test_durations_are_on_the_millisecond_grid_and_never_zero() -> None:
    # a turn about r1's own grasp in place: r1 only turns its tool, 1 ms steps at least
    result = plan(
        CELL,
        with_moves(
            Move("rotate", angle=1e-9, about=About("grasp", robot="r1")),
            angular_degps=1e6,
            speed_mmps=1e6,
        ),
    )
    assert result.durations.min() == pytest.approx(0.001)
    assert (np.abs(result.durations * 1000 - np.round(result.durations * 1000)) < 1e-9).all()
    lin = plan(CELL, with_moves(Move("translate", by=(0.0, 10.0, 0.0)), speed_mmps=3.0))
    # 5 mm with a peak of 3 mm/s: a triangle of 2 * 5 / 3 s, rounded up
    assert lin.durations.tolist() == [3.334, 3.334]
    assert lin.robots[0].speeds.tolist() == pytest.approx([5 / 3.334] * 2)


def test_the_longest_duration_a_point_line_carries_is_allowed() -> None:
    # a triangle: 1.8 mm with a peak of 0.001 mm/s lasts 2 * 1.8 / 0.001 = 3600 s
    ok = plan(CELL, with_moves(Move("translate", by=(0.0, 1.8, 0.0)), speed_mmps=0.001))
    assert ok.durations.tolist() == [3600.0]
    err = refused(with_moves(Move("translate", by=(0.0, 1.8005, 0.0)), speed_mmps=0.001))
    assert err.move == 1
    assert str(err).startswith("move 1: segment 1 would last 3601 s, longer than a point line")


def test_the_plan_reports_its_margins_speeds_and_budget() -> None:
    # 5 mm segments with a 100 mm/s peak: triangles of 0.1 s
    result = plan(CELL, with_moves(Move("translate", by=(0.0, 20.0, 0.0))))
    assert result.segments == 4 and result.duration_s == pytest.approx(0.4)
    assert result.max_grasp_speed == pytest.approx(100.0)
    assert result.skew_budget_s == pytest.approx(0.05 / 100.0)
    assert result.timed_allowed(0.0005) and not result.timed_allowed(0.00051)
    summary = result.summary()
    assert summary["segments"] == 4
    assert summary["segments_per_robot"] == {"r1": 4, "r2": 4}
    assert summary["segments_per_move"] == [4]
    assert summary["duration_s"] == 0.4
    assert summary["max_grasp_speed_mmps"] == 100.0
    assert summary["timed_skew_budget_ms"] == 0.5
    # a translation along the normal of the object, in step: no strain to speak of at
    # the cell's 2 ms of skew, so the requested speed is kept
    assert (summary["assumed_skew_ms"], summary["speed_mmps"], summary["speed_capped"]) == (
        2.0,
        100.0,
        False,
    )
    assert summary["expected_strain_mm"] <= 0.05
    margin, robot, joint = result.limit_margin
    assert summary["closest_joint_limit"] == {
        "robot": robot,
        "joint": joint,
        "margin": round(margin, 3),
    }
    assert summary["singularity_margin_deg"] == round(result.singularity_margin_deg, 3)
    assert result.move_of_segment.tolist() == [1, 1, 1, 1]


def test_a_plan_without_motion_has_no_speed_and_no_budget_limit() -> None:
    still = Plan(
        robots=(),
        durations=np.zeros(0),
        move_of_segment=np.zeros(0, dtype=np.int64),
        segments_per_move=(),
        linkage_error_mm=0.0,
        limit_margin=(1.0, "r1", 1),
        singularity_margin_deg=10.0,
    )
    assert still.max_grasp_speed == 0.0 and still.skew_budget_s == math.inf


# --------------------------------------------------------------------------- the linkage


def test_the_final_linkage_check_catches_a_rotation_cut_too_coarsely(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The cut keeps the chord error within the tolerance, so the final check never fires
    on its own: with the cut made coarse, the final check alone refuses the plan, naming
    the pair, the error, where it is and the move."""
    real = planner._cuts

    def coarse(*args, **kw):  # type: ignore[no-untyped-def]
        return [(c, c0, max(1, n // 4)) for c, c0, n in real(*args, **kw)]

    monkeypatch.setattr(planner, "_cuts", coarse)
    req = with_moves(
        UP, Move("rotate", angle=20.0, about=About("fraction", 0.5)), max_segment_deg=20.0
    )
    err = refused(req)
    assert err.move == 2
    m = re.match(
        r"the grasps of r1 and r2 are (\d+\.\d{4}) mm off the object's length "
        r"mid-segment \(tolerance 0\.05\)$",
        err.reason,
    )
    assert m is not None, err.reason
    n = real(req, *_frame(req))[1][2] // 4
    chord = 150.0 * (1 - math.cos(math.radians(20.0 / n / 2)))
    assert float(m.group(1)) == pytest.approx(chord, abs=1e-4)
    assert err.point == 1  # move 1 is one segment when cut coarsely: k = 1 is move 2's first


def _frame(req: CarryRequest) -> tuple[np.ndarray, float, np.ndarray, float]:
    body = np.array([[0.0, 0.0], [150.0, 0.0]])
    delta = 2.0 * math.degrees(math.acos(1.0 - req.settings.linkage_tolerance_mm / 150.0))
    return body, 0.0, np.array([400.0, 150.0]), delta


def test_the_default_settings_are_the_documented_ones() -> None:
    s = PlanSettings()
    assert (
        s.max_segment_mm,
        s.max_segment_deg,
        s.linkage_tolerance_mm,
        s.speed_mmps,
        s.angular_degps,
        s.samples_per_segment,
        s.singularity_margin_deg,
    ) == (5.0, 1.0, 0.05, 100.0, 45.0, 8, 2.0)


# --------------------------------------------------------------------------- a general object


def rigid(pose: np.ndarray, pivot: np.ndarray, angle: float, by: np.ndarray) -> np.ndarray:
    """A cell pose (x, y, z, yaw) after the object turned by ``angle`` about ``pivot`` and
    its pivot moved by ``by``: an independent statement of the move (rows of poses)."""
    a = math.radians(angle)
    r = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    out = pose.copy()
    out[..., :2] = (pose[..., :2] - pivot) @ r.T + pivot + by[:2]
    out[..., 2] += by[2]
    out[..., 3] += angle
    return out


def tilted() -> CarryRequest:
    """An object at 30 deg in the cell, its grasps at different heights, each tool turned
    its own way: nothing about it is zero or symmetric."""
    g1_cell = np.array([380.0, 120.0, 300.0, 25.0])
    d = np.array([math.cos(math.radians(30.0)), math.sin(math.radians(30.0))]) * 150.0
    g2_cell = np.array([g1_cell[0] + d[0], g1_cell[1] + d[1], 312.0, -40.0])
    g1 = to_robot(CELL.robot("r1").base, g1_cell)
    g2 = to_robot(CELL.robot("r2").base, g2_cell)
    return replace(REQ, grasps=(Grasp("r1", tuple(g1)), Grasp("r2", tuple(g2))))


def cell_start(req: CarryRequest) -> np.ndarray:
    return np.array([to_cell(CELL.robot(g.robot).base, np.array(g.pose)) for g in req.grasps])


def cell_end(result: Plan) -> np.ndarray:
    return np.array([to_cell(CELL.robot(rp.robot).base, rp.points[-1]) for rp in result.robots])


def test_a_general_object_moves_as_one_rigid_body() -> None:
    req = tilted()
    start = cell_start(req)
    mid = (start[0, :2] + start[1, :2]) / 2
    moves = (Move("compose", by=(10.0, -20.0, 5.0), angle=15.0, about=About("fraction", 0.5)),)
    result = plan(CELL, replace(req, moves=moves))
    want = rigid(start, mid, 15.0, np.array([10.0, -20.0, 5.0]))
    assert cell_end(result) == pytest.approx(want, abs=1e-6)


def test_headings_add_up_over_moves() -> None:
    """Three turns of 10 deg about a cell point: the object ends turned by 30 deg about it
    (each move starts where the last ended; a cell point is taken in the frame of the
    object as the move begins)."""
    req = tilted()
    start = cell_start(req)
    p = np.array([470.0, 180.0])
    turn = Move("rotate", angle=10.0, about=About("cell", point=(470.0, 180.0)))
    result = plan(CELL, replace(req, moves=(turn, turn, turn)))
    assert cell_end(result) == pytest.approx(rigid(start, p, 30.0, np.zeros(3)), abs=1e-6)
    both = plan(
        CELL,
        replace(
            req,
            moves=(
                Move("rotate", angle=10.0, about=About("grasp", robot="r2")),
                Move("rotate", angle=10.0, about=About("cell", point=(470.0, 180.0))),
            ),
        ),
    )
    after_first = rigid(start, start[1, :2], 10.0, np.zeros(3))
    assert cell_end(both) == pytest.approx(rigid(after_first, p, 10.0, np.zeros(3)), abs=1e-6)


def test_each_robots_arm_configuration_is_in_its_plan() -> None:
    result = plan(CELL, with_moves(UP))
    assert [(rp.robot, rp.lefty) for rp in result.robots] == [("r1", True), ("r2", False)]
    assert all(type(rp.lefty) is bool for rp in result.robots)
    assert result.move_of_segment.dtype == np.int64
    assert result.linkage_tolerance_mm == 0.05
    wide = plan(CELL, with_moves(UP, linkage_tolerance_mm=0.2))
    assert wide.linkage_tolerance_mm == 0.2


def test_a_tiny_object_is_an_object() -> None:
    """Half a millimetre between the grasps (a tolerance larger than the object): still a
    rigid body; a rotation is cut by max_segment_deg, the chord never binds (capped at 180)."""
    g1_cell = np.array([400.0, 150.0, 300.0, 0.0])
    g2_cell = np.array([400.5, 150.0, 300.0, 0.0])
    req = replace(
        REQ,
        grasp_length=0.5,
        grasps=(
            Grasp("r1", tuple(to_robot(CELL.robot("r1").base, g1_cell))),
            Grasp("r2", tuple(to_robot(CELL.robot("r2").base, g2_cell))),
        ),
        moves=(Move("rotate", angle=300.0, about=About("fraction", 0.5)),),
        settings=replace(REQ.settings, max_segment_deg=360.0, linkage_tolerance_mm=1.0),
    )
    # a turn of 150 deg in one segment would make the controller's yaw profile no triangle
    with pytest.raises(PlanError, match=r"segment 1 turns the tool 150\.000 deg: at most 34\.560"):
        plan(CELL, req)
    result = plan(CELL, replace(req, settings=replace(req.settings, max_segment_deg=30.0)))
    assert result.segments == 10  # 300 deg in steps of 30 (the chord's cap, 180, is above)


def test_a_rotation_is_cut_by_the_arc_its_farthest_grasp_travels() -> None:
    result = plan(
        CELL,
        with_moves(
            Move("rotate", angle=20.0, about=About("grasp", robot="r1")),
            max_segment_deg=90.0,
            linkage_tolerance_mm=5.0,
        ),
    )
    arc = math.radians(20.0) * 150.0  # r2's grasp, 150 mm from the pivot
    assert result.segments == math.ceil(arc / 5.0)


def test_a_vanishingly_short_move_is_one_segment() -> None:
    result = plan(CELL, with_moves(Move("translate", by=(0.0, 0.0, 1e-12))))
    assert result.segments == 1


def test_too_many_segments_by_angle_alone_names_the_angle() -> None:
    err = refused(
        with_moves(
            Move("rotate", angle=2e6, about=About("grasp", robot="r1")), max_segment_mm=100.0
        )
    )
    assert str(err).startswith(
        "move 1: it would be cut into 2e+06 segments (plan.max_segment_deg (or the linkage "
        "tolerance) over 5.23599e+06 mm and 2e+06 deg), more than a plan may have (1,000,000)"
    )


def _start_frame(req: CarryRequest) -> tuple[np.ndarray, float, np.ndarray, float]:
    start = cell_start(req)
    theta0 = math.degrees(math.atan2(*(start[1, :2] - start[0, :2])[::-1]))
    body = np.array([[0.0, 0.0], [req.grasp_length, 0.0]])
    return body, theta0, start[0, :2], 180.0


def test_exactly_the_most_segments_a_plan_may_have_is_allowed() -> None:
    req = with_moves(Move("translate", by=(0.0, 5e6, 0.0)), samples_per_segment=1)
    cuts = planner._cuts(req, *_start_frame(req))
    assert [n for _, _, n in cuts] == [1_000_000]
    over = with_moves(Move("translate", by=(0.0, 5e6 + 5.0, 0.0)), samples_per_segment=1)
    with pytest.raises(PlanError, match="more than a plan may have"):
        planner._cuts(over, *_start_frame(over))


def test_a_plan_too_big_in_memory_names_its_size() -> None:
    req = with_moves(Move("translate", by=(0.0, 3.5e6, 0.0)), samples_per_segment=10)
    with pytest.raises(PlanError) as info:
        planner._cuts(req, *_start_frame(req))
    assert str(info.value) == (
        "the plan would have 700,000 segments of 10 samples, about 2.3 GiB to plan, over the "
        "1,000,000 segments and 2 GiB a plan may take: fewer segments (plan.max_segment_mm, "
        "plan.max_segment_deg) or samples (plan.samples_per_segment), or a shorter move"
    )


def test_the_segment_too_long_for_a_point_line_is_named() -> None:
    err = refused(
        with_moves(
            Move("translate", by=(0.0, 0.1, 0.0)),
            Move("translate", by=(0.0, 5.0, 0.0)),
            speed_mmps=0.001,
        )
    )
    assert str(err) == (
        "move 2: segment 2 would last 10000 s, longer than a point line can carry (3600 s): "
        "raise plan.speed_mmps or plan.angular_degps, or cut finer"
    )


def test_the_summary_rounds_each_figure_to_its_own_places() -> None:
    result = plan(
        CELL, with_moves(Move("rotate", angle=7.0, about=About("fraction", 0.3)), speed_mmps=3.0)
    )
    s = result.summary()
    assert s["linkage_error_mm_max"] == round(result.linkage_error_mm, 6)
    assert s["max_grasp_speed_mmps"] == round(result.max_grasp_speed, 3)
    assert s["timed_skew_budget_ms"] == round(result.skew_budget_s * 1000.0, 3)
    # figures with more places than shown (so that a different rounding would show)
    assert s["linkage_error_mm_max"] != round(result.linkage_error_mm, 7)
    assert s["max_grasp_speed_mmps"] != round(result.max_grasp_speed, 4)
    assert s["timed_skew_budget_ms"] != round(result.skew_budget_s * 1000.0, 4)


def test_a_bad_sample_is_named_in_the_segment_it_lies_in() -> None:
    """Two segments out along r1's radius; the first sample past the reach is the first
    inside segment 2 (the stretched-arm margin off, so the reach is the only check)."""
    r0 = math.hypot(*REQ.grasps[0].pose[:2])
    d = 2 * (599.9 - r0)  # point 1 at 599.9 mm, the first sample after it past 600
    req = with_moves(radial(d), max_segment_mm=d / 2 + 1e-6, singularity_margin_deg=0.0)
    err = refused(req)
    assert (err.move, err.point, err.robot) == (1, 1, "r1")
    assert str(err).startswith("move 1, point 1, robot r1: segment 2, inside the straight line: (")


def test_a_bad_end_point_is_named_as_a_point_and_its_pose_exactly() -> None:
    req = with_moves(UP, radial(200.0), max_segment_mm=1000.0)
    req = replace(req, settings=replace(req.settings, samples_per_segment=1))
    err = refused(req)
    x, y, z, _ = REQ.grasps[0].pose
    r = math.hypot(x, y)
    want = f"({x + 200 * x / r:.3f}, {y + 200 * y / r:.3f}, {z + 10:.3f}, 0.000)"
    assert str(err) == (
        f"move 2, point 2, robot r1: {want} is outside the reach of the arm (50 to 600 mm)"
    )


def test_the_final_check_at_the_points_names_the_point_and_its_move(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The points are one rigid transform of the grasps, so they hold the linkage by
    construction: with r2's last point moved 1 mm (as if the frames disagreed), the final
    check alone refuses the plan, at that point."""
    real = planner.to_robot
    calls = []

    def shifted(base, pose):  # type: ignore[no-untyped-def]
        out = real(base, pose)
        calls.append(1)
        if len(calls) == 2 and out.ndim == 2:  # r2's points
            out = out.copy()
            out[-1, 0] += 1.0
        return out

    monkeypatch.setattr(planner, "to_robot", shifted)
    req = with_moves(UP, Move("translate", by=(0.0, 10.0, 0.0)))
    err = refused(req)
    assert err.move == 2 and err.point == 4  # the last point of the plan
    assert re.fullmatch(
        r"the grasps of r1 and r2 are 1\.0\d{3} mm off the object's length "
        r"\(tolerance 0\.05\)",
        err.reason,
    ), err.reason


def test_the_final_check_names_the_pair_that_is_off_among_three(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    text = (Path(config.__file__).parent / "examples" / "sim-cell.toml").read_text()
    three = config.loads(
        text + '\n[[robot]]\nname = "r3"\nhost = "127.0.0.1"\nport = 47103\n'
        'arm = "lefty"\nbase = { x = 450.0, y = 700.0, alpha = -90.0 }\n'
        "io = { go = [4, 5], done = 2 }\n"
    )
    g3 = to_robot(three.robot("r3").base, np.array([460.0, 300.0, 300.0, 0.0]))
    req = replace(
        REQ,
        grasps=(*REQ.grasps, replace(REQ.grasps[0], robot="r3", pose=tuple(g3))),
        moves=(Move("rotate", angle=20.0, about=About("fraction", 0.5)),),
        settings=replace(REQ.settings, max_segment_deg=20.0),
    )
    real = planner._cuts
    monkeypatch.setattr(
        planner, "_cuts", lambda *a, **k: [(c, c0, 1) for c, c0, _ in real(*a, **k)]
    )
    with pytest.raises(PlanError) as info:
        plan(three, req)
    # the pair farthest apart (r2 and r3, 175 mm; r1 and r3 162) has the largest chord error
    assert info.value.reason.startswith("the grasps of r2 and r3 are ")
    assert info.value.reason.endswith(" mm off the object's length mid-segment (tolerance 0.05)")
    assert (info.value.move, info.value.point) == (1, 0)


def test_grasps_exactly_the_tolerance_off_the_length_are_accepted() -> None:
    """0.125 mm apart, a grasp length of 0.0625 and a tolerance of 0.0625: binary-exact
    numbers, so the difference is exactly the tolerance, which is allowed (> refuses)."""
    g1_cell = np.array([400.0, 150.0, 300.0, 0.0])
    g2_cell = np.array([400.125, 150.0, 300.0, 0.0])
    grasps = (
        Grasp("r1", tuple(g1_cell)),  # r1's frame is the cell's
        Grasp("r2", tuple(to_robot(CELL.robot("r2").base, g2_cell))),
    )
    assert to_cell(CELL.robot("r2").base, np.array(grasps[1].pose))[0] == 400.125
    req = replace(
        REQ,
        grasp_length=0.0625,
        grasps=grasps,
        moves=(UP,),
        settings=replace(REQ.settings, linkage_tolerance_mm=0.0625),
    )
    plan(CELL, req)
    with pytest.raises(PlanError, match=r"the grasps are 0\.125 mm apart"):
        plan(CELL, replace(req, grasp_length=0.0624))


def test_an_object_frame_point_of_a_tilted_object_is_where_the_frame_puts_it() -> None:
    """The object frame: origin at grasp 1, x towards grasp 2 (here 30 deg in the cell).
    Its point (30, 40) is grasp 1 + R(30 deg) (30, 40) in the cell, and stays put."""
    req = tilted()
    start = cell_start(req)
    a = math.radians(30.0)
    pivot = start[0, :2] + np.array(
        [30 * math.cos(a) - 40 * math.sin(a), 30 * math.sin(a) + 40 * math.cos(a)]
    )
    result = plan(
        CELL,
        replace(
            req, moves=(Move("rotate", angle=12.0, about=About("object", point=(30.0, 40.0))),)
        ),
    )
    assert cell_end(result) == pytest.approx(rigid(start, pivot, 12.0, np.zeros(3)), abs=1e-6)
