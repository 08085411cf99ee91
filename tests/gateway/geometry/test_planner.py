"""The cooperative-carry planner: the linkage holds, the robots are paced together, and
every bad input is refused with an error that names the move and the point."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from gateway import config as config
from gateway.errors import ConfigError
from gateway.geometry.carry import movefile
from gateway.geometry.carry.planner import PEAK_FACTOR, About, CarryRequest, Move, PlanError, plan
from gateway.geometry.frames import to_cell
from gateway.geometry.kinematics import ScaraModel
from gateway.geometry.profile import triangle_time

CELL = config.load_default_sim()
EXAMPLE = Path(__file__).with_name("bar-150.toml")  # the 150 mm bar these tests measure
REQ = movefile.load(EXAMPLE)


def with_moves(*moves: Move, **settings: float) -> CarryRequest:
    return replace(REQ, moves=moves, settings=replace(REQ.settings, **settings))


def cell_points(result, i: int) -> np.ndarray:  # type: ignore[no-untyped-def]
    rp = result.robots[i]
    return to_cell(CELL.robot(rp.robot).base, rp.points)


def test_the_example_carry_plans_and_returns_to_its_start() -> None:
    result = plan(CELL, REQ)
    assert result.segments_per_move == (4, 12, 20, 20)
    assert result.linkage_error_mm <= REQ.settings.linkage_tolerance_mm
    for rp in result.robots:
        assert rp.points[-1] == pytest.approx(rp.points[0], abs=1e-9)
        assert rp.points.shape == (result.segments + 1, 4)
        assert rp.speeds.shape == result.durations.shape


def test_a_translation_moves_every_grasp_by_the_same_vector_in_the_cell() -> None:
    result = plan(CELL, with_moves(Move("translate", by=(30.0, -20.0, 10.0))))
    assert result.segments == math.ceil(math.dist((0, 0, 0), (30, -20, 10)) / 5.0)
    for i in range(2):
        pts = cell_points(result, i)
        assert pts[-1, :3] - pts[0, :3] == pytest.approx((30.0, -20.0, 10.0))
        assert np.allclose(pts[:, 3], pts[0, 3])  # no turn
    # the same path length for both, so the same speed (paper: translations)
    assert result.robots[0].speeds == pytest.approx(result.robots[1].speeds)


def test_a_rotation_keeps_the_grasp_length_at_every_point_and_mid_segment() -> None:
    result = plan(CELL, with_moves(Move("rotate", angle=25.0, about=About("fraction", 0.3))))
    a, b = cell_points(result, 0), cell_points(result, 1)
    assert np.abs(np.linalg.norm(a[:, :2] - b[:, :2], axis=1) - REQ.grasp_length).max() < 1e-9
    mid = np.linalg.norm((a[1:, :2] + a[:-1, :2]) / 2 - (b[1:, :2] + b[:-1, :2]) / 2, axis=1)
    assert np.abs(mid - REQ.grasp_length).max() <= REQ.settings.linkage_tolerance_mm
    # different path lengths, the same durations: the farther grasp is faster (paper)
    assert result.robots[1].speeds.mean() > result.robots[0].speeds.mean()


def test_coarse_rotations_are_cut_finely_enough_for_the_chord_error() -> None:
    tol = 0.05
    result = plan(
        CELL,
        with_moves(
            Move("rotate", angle=20.0, about=About("fraction", 0.5)),
            max_segment_deg=20.0,
            max_segment_mm=1000.0,
        ),
    )
    delta = 2 * math.degrees(math.acos(1 - tol / REQ.grasp_length))
    assert result.segments == math.ceil(20.0 / delta)
    assert result.linkage_error_mm <= tol
    # and the chord error is the formula's: L (1 - cos(delta / 2)) at mid-segment
    one = plan(
        CELL,
        with_moves(
            Move("rotate", angle=6.0, about=About("fraction", 0.5)),
            max_segment_deg=20.0,
            max_segment_mm=1000.0,
            linkage_tolerance_mm=1.0,
        ),
    )
    assert one.segments == 1
    assert one.linkage_error_mm == pytest.approx(
        REQ.grasp_length * (1 - math.cos(math.radians(3.0)))
    )


def test_the_robot_that_needs_longest_sets_every_segments_duration() -> None:
    # about r1's own grasp: r1 stands still and turns, r2 swings round it
    result = plan(CELL, with_moves(Move("rotate", angle=15.0, about=About("grasp", robot="r1"))))
    r1, r2 = result.robots
    assert np.allclose(r1.speeds, 0.0)
    lengths = np.linalg.norm(np.diff(r2.points[:, :3], axis=0), axis=1)
    k = CELL.robot("r1").kinematics
    # rest to rest, a triangle each (gateway/geometry/profile.py): its peak at the speed
    # caps, its acceleration at the arm's
    need = np.maximum(
        triangle_time(lengths, REQ.settings.speed_mmps, k.linear_accel),
        triangle_time(np.abs(np.diff(r1.points[:, 3])), 45.0, k.angular_accel),
    )
    # the time needed, up to the point line's 1 ms grid: what is planned is what is sent
    assert (result.durations >= need - 1e-12).all() and (result.durations - need < 0.001).all()
    assert result.durations * 1000 == pytest.approx(np.round(result.durations * 1000), abs=1e-9)


def test_a_segment_whose_yaw_rate_is_slowest_takes_the_time_the_yaw_rate_sets() -> None:
    """A turn about r1's grasp with a low yaw-rate cap: every segment's time is r1's turn at
    that rate (a triangle, up to the 1 ms grid), longer than r2's swing at the speed cap."""
    result = plan(
        CELL,
        with_moves(Move("rotate", angle=15.0, about=About("grasp", robot="r1")), angular_degps=5.0),
    )
    r1, r2 = result.robots
    k = CELL.robot("r1").kinematics
    yaw = triangle_time(np.abs(np.diff(r1.points[:, 3])), 5.0, k.angular_accel)
    lengths = np.linalg.norm(np.diff(r2.points[:, :3], axis=0), axis=1)
    linear = triangle_time(lengths, REQ.settings.speed_mmps, k.linear_accel)
    assert (yaw > linear + 0.001).all()  # the yaw rate, not the speed, sets every segment
    assert np.array_equal(result.durations, np.ceil(yaw * 1000.0 - 1e-6) / 1000.0)


def test_joint_speeds_stay_under_their_limits_with_the_peak_margin() -> None:
    result = plan(
        CELL,
        with_moves(
            Move("compose", by=(0.0, 60.0, 0.0), angle=30.0, about=About("fraction", 0.5)),
            speed_mmps=2000.0,
        ),
    )
    for rp in result.robots:
        model = ScaraModel.from_config(CELL.robot(rp.robot).kinematics)
        rate = np.abs(np.diff(rp.joints, axis=0)) / result.durations[:, None]
        assert (rate * PEAK_FACTOR <= np.asarray(model.qdot_max) * (1 + 1e-9)).all()


def test_three_robots_hold_one_object_rigidly() -> None:
    text = (Path(config.__file__).parent / "examples" / "sim-cell.toml").read_text()
    three = config.loads(
        text + '\n[[robot]]\nname = "r3"\nhost = "127.0.0.1"\nport = 47103\n'
        'arm = "lefty"\nbase = { x = 450.0, y = 700.0, alpha = -90.0 }\n'
        "io = { go = [4, 5], done = 2 }\n"
    )
    from gateway.geometry.frames import to_robot

    g3 = to_robot(three.robot("r3").base, np.array([475.0, 300.0, 300.0, 0.0]))
    req = replace(REQ, grasps=(*REQ.grasps, replace(REQ.grasps[0], robot="r3", pose=tuple(g3))))
    result = plan(
        three,
        replace(
            req,
            moves=(
                Move(
                    "compose",
                    by=(0.0, 30.0, 5.0),
                    angle=10.0,
                    about=About("object", point=(75.0, 50.0)),
                ),
            ),
        ),
    )
    pts = [to_cell(three.robot(r.robot).base, r.points)[:, :2] for r in result.robots]
    for i, j in ((0, 1), (0, 2), (1, 2)):
        d = np.linalg.norm(pts[i] - pts[j], axis=1)
        assert np.ptp(d) < 1e-9
    assert result.linkage_error_mm <= 0.05


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("request_", "match"),
    [
        (
            with_moves(Move("translate", by=(300.0, 0.0, 0.0))),
            r"move 1, point \d+, robot r\d: .*outside the reach",
        ),
        (
            with_moves(Move("translate", by=(0.0, 0.0, 200.0))),
            r"move 1, point \d+, robot r1: .*joint 3 would be",
        ),
        (
            replace(
                with_moves(Move("rotate", angle=100.0, about=About("grasp", robot="r1"))),
                grasps=(replace(REQ.grasps[0], q4=300.0), REQ.grasps[1]),
            ),
            r"move 1, point \d+, robot r1: .*joint 4 would be 36\d\.\d+, outside -360..360",
        ),
        (
            replace(REQ, grasp_length=160.0),
            r"grasps are 150.000 mm apart, the object's grasp length is 160 mm",
        ),
        (replace(REQ, grasp_length=0.0), r"grasp length must be positive"),
        (
            replace(
                REQ,
                grasps=(
                    REQ.grasps[0],
                    replace(
                        REQ.grasps[1],
                        robot="r2",
                        pose=(REQ.grasps[0].pose[0] - 900.0 + 0.0, 0.0, 0.0, 0.0),
                    ),
                ),
            ),
            r"grasps are .* apart|outside",
        ),
        (
            with_moves(Move("translate", by=(math.nan, 0.0, 0.0))),
            r"move 1: the move's numbers is not a finite number",
        ),
        (
            with_moves(Move("rotate", angle=math.inf, about=About("fraction", 0.5))),
            r"move 1: the move's numbers is not a finite number",
        ),
        (
            with_moves(Move("rotate", angle=10.0, about=None)),
            r"move 1: a rotate needs a rotation point",
        ),
        (
            with_moves(Move("rotate", angle=10.0, about=About("grasp", robot="r9"))),
            r"move 1: rotation point: no grasp of robot 'r9'",
        ),
        (
            with_moves(Move("rotate", angle=10.0, about=About("fraction", math.nan))),
            r"move 1: the rotation point is not a finite number",
        ),
        (with_moves(), r"the move list is empty"),
        (with_moves(Move("translate")), r"move 1: the move does nothing"),
        (replace(REQ, grasps=REQ.grasps[:1]), r"needs at least two grasps"),
        (
            with_moves(Move("translate", by=(1.0, 0, 0)), max_segment_mm=0.0),
            r"setting max_segment_mm must be a positive number",
        ),
    ],
    ids=[
        "unreachable",
        "z-limit",
        "joint4-limit",
        "grasp-length",
        "zero-length",
        "misplaced-grasp",
        "nan",
        "inf",
        "no-pivot",
        "undefined-pivot",
        "nan-pivot",
        "empty",
        "no-op",
        "one-grasp",
        "bad-setting",
    ],
)
def test_bad_input_is_refused_with_the_move_and_point_named(
    request_: CarryRequest, match: str
) -> None:
    with pytest.raises(PlanError, match=match):
        plan(CELL, request_)


def test_a_point_out_of_range_on_a_move_boundary_names_the_move_that_ends_there() -> None:
    """Joint 3's range passed by 1 um exactly at the end of move 1, where move 2 begins
    (every sample before it in range): the error names move 1 and its last point."""
    k = CELL.robot("r1").kinematics
    top = k.z_top - k.joint_min[2] - REQ.grasps[0].pose[2]  # the highest r1's grasp may go
    first = plan(CELL, with_moves(Move("translate", by=(0.0, 0.0, top))))
    up, down = Move("translate", by=(0.0, 0.0, top + 0.001)), Move("translate", by=(0.0, 0.0, -top))
    with pytest.raises(PlanError) as info:
        plan(CELL, with_moves(up, down))
    assert (info.value.move, info.value.point, info.value.robot) == (1, first.segments, "r1")
    assert "joint 3 would be -0.001, outside 0..210" in info.value.reason


def test_a_straight_segment_that_leaves_the_workspace_between_its_ends_is_found() -> None:
    # A long straight translation with one segment: its ends are reachable for r1, but
    # the line passes near r1's base, inside the inner reach radius (50 mm).
    from gateway.geometry.carry.planner import Grasp
    from gateway.geometry.frames import to_robot

    g1 = to_robot(CELL.robot("r1").base, np.array([200.0, 60.0, 300.0, 0.0]))
    g2 = to_robot(CELL.robot("r2").base, np.array([350.0, 60.0, 300.0, 0.0]))
    req = replace(
        REQ,
        grasps=(Grasp("r1", tuple(g1)), Grasp("r2", tuple(g2))),
        moves=(Move("translate", by=(-400.0, -120.0, 0.0)),),
        settings=replace(REQ.settings, max_segment_mm=1000.0, samples_per_segment=64),
    )
    with pytest.raises(
        PlanError, match=r"robot r1: segment 1, inside the straight line: .*joint 2"
    ):
        plan(CELL, req)


def test_a_path_through_the_stretched_arm_is_refused_as_a_possible_flip() -> None:
    result_ok = plan(CELL, with_moves(Move("translate", by=(0.0, 60.0, 0.0))))
    assert result_ok.singularity_margin_deg > 2.0
    with pytest.raises(PlanError, match=r"robot r1: .*(singularity|reach)"):
        plan(CELL, with_moves(Move("translate", by=(180.0, 250.0, 0.0))))


@pytest.mark.parametrize(
    ("edit", "expected"),
    [
        (
            ("by = [0.0, 60.0, 0.0]", "by = [nan, 60.0, 0.0]"),
            "move[1].by[0]: must be finite, got nan",
        ),
        (("angle = 20.0", "angle = inf"), "move[2].angle: must be finite, got inf"),
        (
            (
                'about = { fraction = 0.5 }\n\n[[move]]\ntype = "compose"',
                '\n[[move]]\ntype = "compose"',
            ),
            "move[2].about: a rotate needs a rotation point",
        ),
        (
            ("about = { fraction = 0.5 }", 'about = { fraction = 0.5, grasp = "r1" }'),
            "move[2].about: needs exactly one of",
        ),
        (
            ('type = "translate"                     # lift, then slide along +y', 'type = "spin"'),
            "move[0].type: must be one of",
        ),
        (("grasp_length = 150.0", "grasp_length = 0"), None),
        (
            ("pose = [400.0, 150.0, 300.0, 0.0]", "pose = [400.0, 150.0]"),
            "grasp[0].pose: must be a list of 4",
        ),
    ],
)
def test_move_file_problems_name_their_key(edit: tuple[str, str], expected: str | None) -> None:
    text = EXAMPLE.read_text().replace(edit[0], edit[1], 1)
    if expected is None:  # valid TOML and types: the planner refuses it
        with pytest.raises(PlanError, match="grasp length must be positive"):
            plan(CELL, movefile.loads(text))
        return
    with pytest.raises(ConfigError) as info:
        movefile.loads(text, "carry.toml")
    assert any(expected in p for p in info.value.problems), info.value.problems


def test_an_empty_move_list_in_a_file_is_refused() -> None:
    text = EXAMPLE.read_text()
    with pytest.raises(ConfigError, match="move: is required"):
        movefile.loads(text[: text.index("[[move]]")])


@pytest.mark.parametrize(
    ("request_", "pattern"),
    [
        (
            with_moves(Move("translate", by=(0.0, 20.0, 0.0)), max_segment_mm=1e-9),
            r"move 1: it would be cut into 2e\+10 segments \(plan\.max_segment_mm over 20 mm",
        ),
        (
            with_moves(Move("rotate", angle=1e9, about=About("fraction", 0.5))),
            r"move 1: it would be cut into .* segments \(plan\.max_segment_deg",
        ),
        (
            with_moves(Move("translate", by=(1e300, 0.0, 0.0))),
            r"move 1: it would be cut into 2e\+299 segments",
        ),
        (
            with_moves(
                Move("translate", by=(0.0, 20.0, 0.0)),
                max_segment_mm=0.0001,
                samples_per_segment=1000,
            ),
            r"200,000 segments of 1000 samples, about 59\.7 GiB to plan",
        ),
    ],
    ids=["tiny-segments", "a-billion-degrees", "1e300-mm", "samples"],
)
def test_a_plan_too_big_to_make_is_refused_before_anything_is_allocated(
    request_: CarryRequest, pattern: str
) -> None:
    with pytest.raises(PlanError, match=pattern):
        plan(CELL, request_)


def test_a_segment_longer_than_a_point_line_carries_is_refused() -> None:
    slow = with_moves(Move("translate", by=(0.0, 20.0, 0.0)), speed_mmps=0.001)  # 5 mm: 10000 s
    with pytest.raises(PlanError, match=r"segment 1 would last 10000 s, longer than a point line"):
        plan(CELL, slow)


def test_the_plan_plot_zooms_to_the_motion_not_the_cell() -> None:
    from gateway.geometry.plot import _extent

    the_plan = plan(CELL, REQ)
    lo, hi = _extent(CELL, the_plan, margin=40.0)
    size = hi - lo
    assert (size >= 100.0).all()  # a short move is not drawn as long
    assert (size < 600.0).all()  # the 150 mm bar and its 60 mm slide, not the 2,300 mm cell
    for rp in the_plan.robots:  # every grasp point inside the zoomed box
        from gateway.geometry.frames import to_cell

        xy = to_cell(CELL.robot(rp.robot).base, rp.points)[:, :2]
        assert (xy >= lo).all() and (xy <= hi).all()
