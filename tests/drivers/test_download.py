"""The point download's checks, each on its own, against the simulated controller running
the V+ programs: what the controller reports is altered on the wire (one field of one
LOADED reply) so that exactly one comparison fails while every other would pass."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.download import CHUNK, PathPoint, PointDownload, PointPath
from drivers.errors import DownloadFailed, LinkDown
from drivers.link import ControllerLink
from protocol import messages as m
from protocol.errors import ProtocolError
from protocol.messages import ArmConfig, Trigger
from sim_controller import SimController
from tests.conftest import SimFactory, link_for


class Lines:
    """Every line the controller received, in order (a pass-through tap on its stack)."""

    def __init__(self, sim: SimController) -> None:
        self.got: list[bytes] = []
        self._partial = b""
        sim.net.tap = self._feed  # type: ignore[union-attr]

    def _feed(self, data: bytes) -> bytes:
        *lines, self._partial = (self._partial + data).split(b"\n")
        self.got += lines
        return data

    def verbs(self, verb: bytes) -> list[bytes]:
        return [line for line in self.got if line.startswith(verb + b" ")]


def line_of(start: tuple[float, float, float, float], n: int, step: float = 2.0) -> list[PathPoint]:
    x, y, z, yaw = start
    return [PathPoint(x, y, z, yaw)] + [
        PathPoint(x + step * i, y, z, yaw, speed=100) for i in range(1, n + 1)
    ]


def never_armed(sim: SimController, run: int) -> None:
    view = sim.program.run
    assert view is not None and view.run_id == run and view.phase.value == "loading"


@pytest.mark.parametrize(
    ("delta", "found"),
    [
        ({"count": 1}, r"controller holds 6 points with checksum (\d+)/(\d+), sent 5 with \1/\2$"),
        ({"count": -1}, r"controller holds 4 points with checksum (\d+)/(\d+), sent 5 with \1/\2$"),
    ],
)
async def test_a_wrong_count_alone_is_refused(
    sim: SimController, link: ControllerLink, delta: dict[str, int], found: str
) -> None:
    """The checksum matches (the controller holds what was sent); only the count is off."""
    path = line_of((await link.get_state()).pose, 4)
    sim.misreport_loaded(**delta)  # type: ignore[union-attr]
    with pytest.raises(DownloadFailed, match=found) as info:
        await PointDownload(link, 21, path, ArmConfig.LEFTY).open()
    assert info.value.robot == "r1"
    never_armed(sim, 21)


@pytest.mark.parametrize("half", ["sum_a", "sum_b"])
async def test_a_wrong_checksum_half_alone_is_refused(
    sim: SimController, link: ControllerLink, half: str
) -> None:
    """The count matches; only one half of the Adler-32 differs from what was sent."""
    path = line_of((await link.get_state()).pose, 4)
    sim.misreport_loaded(**{half: 1})  # type: ignore[union-attr]
    with pytest.raises(DownloadFailed, match=r"controller holds 5 points with checksum") as info:
        await PointDownload(link, 22, path, ArmConfig.LEFTY).open()
    got, sent = str(info.value).split("checksum ")[1].split(", sent 5 with ")
    (ga, gb), (sa, sb) = (map(int, got.split("/")), map(int, sent.split("/")))
    assert (ga - sa, gb - sb) == ((1, 0) if half == "sum_a" else (0, 1))
    never_armed(sim, 22)


async def test_each_chunk_is_confirmed_and_the_checksum_runs_over_all_of_them(
    sim: SimController, link: ControllerLink
) -> None:
    lines = Lines(sim)
    path = line_of((await link.get_state()).pose, 6)  # 7 points
    dl = PointDownload(link, 23, path, ArmConfig.LEFTY, chunk=3)
    await dl.open()
    assert dl.complete and dl.sent == 7 and dl.count == 7
    points = lines.verbs(b"PT")
    assert [int(p.split()[2]) for p in points] == list(range(7))  # each once, in order
    # a VERIFY after points 0-2, 3-5 and 6: where each sits in the stream
    order = [line.split()[0] for line in lines.got if line.split()[0] in (b"PT", b"VERIFY")]
    assert order == [b"PT"] * 3 + [b"VERIFY"] + [b"PT"] * 3 + [b"VERIFY"] + [b"PT", b"VERIFY"]
    await link.ok(m.Arm, run=23, trigger=Trigger.NET, tolerance=0.1, block=1)


async def test_a_wrong_report_in_a_later_chunk_is_refused_and_keeps_what_was_confirmed(
    sim: SimController, link: ControllerLink
) -> None:
    path = line_of((await link.get_state()).pose, 6)
    dl = PointDownload(link, 24, path, ArmConfig.LEFTY, chunk=3)
    sent_first = []

    # the first LOADED passes untouched; the second has its count one short
    original = sim.net.write  # type: ignore[union-attr]

    def write(lun: int, handle: int | None, text: str) -> None:
        if text.startswith("LOADED "):
            sent_first.append(text)
            if len(sent_first) == 2:
                sim.misreport_loaded(count=-1)  # type: ignore[union-attr]
        original(lun, handle, text)

    sim.net.write = write  # type: ignore[union-attr]
    with pytest.raises(DownloadFailed, match="controller holds 5 points with checksum"):
        await dl.open()
    assert dl.sent == 3 and not dl.complete
    never_armed(sim, 24)


async def test_the_default_chunk_is_one_verify_per_64_points(make_sim: SimFactory) -> None:
    big = await make_sim(capacity=200)
    async with link_for(big) as lk:
        lines = Lines(big)
        path = line_of((await lk.get_state()).pose, 129, step=0.1)  # 130 points: 64 + 64 + 2
        await PointDownload(lk, 25, path, ArmConfig.LEFTY).open()
    assert CHUNK == 64
    points_before_each_verify, points = [], 0
    for line in lines.got:
        points += line.startswith(b"PT ")
        if line.startswith(b"VERIFY "):
            points_before_each_verify.append(points)
    assert points_before_each_verify == [64, 128, 130]


async def test_the_window_is_the_last_done_segment_plus_the_capacity(
    make_sim: SimFactory,
) -> None:
    sim = await make_sim(capacity=4)
    async with link_for(sim) as link:
        path = line_of((await link.get_state()).pose, 9)  # 10 points
        dl = PointDownload(link, 26, path, ArmConfig.LEFTY, chunk=8)
        await dl.open()
        assert dl.sent == 4
        await dl.top_up(0)
        assert dl.sent == 4  # nothing done: nothing more fits
        await link.ok(m.Arm, run=26, trigger=Trigger.NET, tolerance=0.1, block=1)
        await link.ok(m.Start, run=26)
        await link.ok(m.Go, run=26, segment=1)
        await sim.wait_until(lambda: sim.program.run.done_segment >= 1, timeout=5)  # type: ignore[union-attr]
        await dl.top_up(1)
        assert dl.sent == 5
        assert not dl.complete


async def test_a_refused_run_is_a_download_failure_naming_the_robot_and_run(
    sim: SimController, link: ControllerLink
) -> None:
    path = line_of((await link.get_state()).pose, 3)
    await PointDownload(link, 27, path, ArmConfig.LEFTY).open()
    await link.ok(m.Arm, run=27, trigger=Trigger.NET, tolerance=0.1, block=1)
    with pytest.raises(DownloadFailed, match=r"^r1: run 28: .*a run is armed or running") as info:
        await PointDownload(link, 28, path, ArmConfig.LEFTY).open()
    assert info.value.robot == "r1"


async def test_the_capacity_needs_a_session(sim: SimController) -> None:
    lk = link_for(sim)
    path = line_of((0.0, 300.0, 0.0, 0.0), 2)
    dl = PointDownload(lk, 29, path, ArmConfig.LEFTY)
    with pytest.raises(LinkDown, match="no session"):
        dl.capacity()
    with pytest.raises(DownloadFailed, match=r"^r1: run 29: "):
        await dl.open()


async def test_a_bad_point_is_refused_before_the_first_byte(
    sim: SimController, link: ControllerLink
) -> None:
    lines = Lines(sim)
    start = (await link.get_state()).pose
    path = line_of(start, 3)
    stopped = [*path[:2], PathPoint(*start, speed=0.0, duration=0.0), *path[3:]]
    with pytest.raises(ProtocolError, match="PT"):
        PointDownload(link, 30, stopped, ArmConfig.LEFTY)
    far = [*path[:2], PathPoint(10_000_000.0, 0.0, 0.0, 0.0, speed=10.0)]
    with pytest.raises(ProtocolError, match="field x"):
        PointDownload(link, 30, far, ArmConfig.LEFTY)
    with pytest.raises(ValueError, match="a start point and at least one more"):
        PointDownload(link, 30, path[:1], ArmConfig.LEFTY)
    await link.get_state()  # a round trip: anything sent before it has arrived
    assert lines.verbs(b"RUN") == [] and lines.verbs(b"PT") == []
    assert sim.program.run is None


def test_the_start_point_alone_may_have_no_speed() -> None:
    path = PointPath([[0, 300, 0, 0], [1, 300, 0, 0]], [0.0, 10.0], [0.0, 0.0])
    path.check(1)
    PointPath([[0, 300, 0, 0], [1, 300, 0, 0]], [0.0, 0.0], [0.0, 2.0]).check(1)
    with pytest.raises(ProtocolError):
        PointPath([[0, 300, 0, 0], [1, 300, 0, 0]], [10.0, 0.0], [0.0, 0.0]).check(1)


def test_a_path_with_more_points_than_an_index_can_name_is_refused() -> None:
    n = 1_000_001  # indices 0..1_000_000: the index field stops at 999_999
    path = PointPath(np.zeros((n, 4)), np.full(n, 10.0), np.zeros(n))
    with pytest.raises(ProtocolError, match=f"PT: {n} points, more than a run may have"):
        path.check(1)
    PointPath(np.zeros((n - 1, 4)), np.full(n - 1, 10.0), np.zeros(n - 1)).check(1)


def test_arrays_of_different_lengths_are_refused() -> None:
    with pytest.raises(ValueError, match="different lengths"):
        PointPath(np.zeros((3, 4)), np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="different lengths"):
        PointPath(np.zeros((3, 4)), np.zeros(2), np.zeros(3))
    p = PointPath.of([PathPoint(1, 2, 3, 4, 5, 6), PathPoint(7, 8, 9, 10, 11, 12)])
    assert p.poses.tolist() == [[1, 2, 3, 4], [7, 8, 9, 10]]
    assert p.speeds.tolist() == [5, 11] and p.durations.tolist() == [6, 12]
    msg = p.message(3, 1)
    assert (msg.run, msg.index, msg.x, msg.y, msg.z, msg.yaw, msg.speed, msg.duration) == (
        3,
        1,
        7,
        8,
        9,
        10,
        11,
        12,
    )


GOOD = [0.0, 300.0, 0.0, 0.0]


@pytest.mark.parametrize(
    ("column", "value", "field"),
    [
        (0, 10_000.0, "x"),
        (1, -10_000.0, "y"),
        (2, 10_000.0, "z"),
        (3, -10_000.0, "yaw"),
        (1, float("nan"), "y"),
        (2, float("inf"), "z"),
        (3, float("nan"), "yaw"),
        (4, 10_000.0, "speed"),
        (5, 4000.0, "duration"),
        (4, float("nan"), "speed"),
        (5, float("inf"), "duration"),
    ],
)
def test_each_column_is_checked_on_the_arrays(column: int, value: float, field: str) -> None:
    """One field of one later point out of its range (or not a number) while every other
    value is fine: check() finds it before anything is sent, naming the field."""
    rows = [[*GOOD, 0.0, 0.0], [*GOOD, 10.0, 0.0], [*GOOD, 10.0, 0.0]]
    rows[2][column] = value
    path = PointPath([r[:4] for r in rows], [r[4] for r in rows], [r[5] for r in rows])
    with pytest.raises(ProtocolError, match=f"field {field}"):
        path.check(1)


@pytest.mark.parametrize(
    ("speed", "duration"), [(0.0004, 0.0), (0.0, 0.0004), (0.0004, 0.0004), (0.00049, 0.00049)]
)
def test_a_speed_and_duration_that_both_round_to_zero_are_found(
    speed: float, duration: float
) -> None:
    path = PointPath([GOOD, GOOD], [0.0, speed], [0.0, duration])
    with pytest.raises(ProtocolError):
        path.check(1)
    PointPath([GOOD, GOOD], [0.0, 0.0006], [0.0, 0.0]).check(1)  # 0.001 on the wire
    PointPath([GOOD, GOOD], [0.0, 0.0], [0.0, 0.0006]).check(1)


def test_arrays_of_any_shape_are_taken_as_rows() -> None:
    path = PointPath(np.array(GOOD * 3), np.array([[0.0], [5.0], [5.0]]), np.zeros((3, 1)))
    assert path.poses.shape == (3, 4) and path.speeds.shape == (3,)
    assert path.durations.shape == (3,)
    path.check(1)
    assert path.message(1, 2).speed == 5.0


def test_the_length_mismatch_and_short_run_messages_are_exact() -> None:
    with pytest.raises(ValueError, match=r"^poses, speeds and durations of different lengths$"):
        PointPath(np.zeros((3, 4)), np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match=r"^a run needs a start point and at least one more$"):
        PointDownload(link_for_nothing(), 1, [PathPoint(0, 300, 0, 0)], ArmConfig.LEFTY)


def link_for_nothing() -> ControllerLink:
    from drivers.link import LinkConfig

    return ControllerLink(LinkConfig(robot="r1", host="127.0.0.1", port=9))


async def test_a_point_path_is_downloaded_as_it_is(
    sim: SimController, link: ControllerLink
) -> None:
    lines = Lines(sim)
    path = PointPath.of(line_of((await link.get_state()).pose, 3))
    dl = PointDownload(link, 31, path, ArmConfig.LEFTY)
    await dl.open()
    assert dl.complete and len(lines.verbs(b"PT")) == 4


async def test_no_session_is_named_with_its_robot(sim: SimController) -> None:
    dl = PointDownload(link_for(sim), 32, line_of((0.0, 300.0, 0.0, 0.0), 2), ArmConfig.LEFTY)
    with pytest.raises(LinkDown) as info:
        dl.capacity()
    assert info.value.robot == "r1" and str(info.value) == "r1: no session"


async def test_a_refused_verify_is_a_download_failure_naming_the_robot(
    make_sim: SimFactory,
) -> None:
    sim = await make_sim(capacity=4)
    async with link_for(sim) as link:
        path = line_of((await link.get_state()).pose, 8)
        dl = PointDownload(link, 33, path, ArmConfig.LEFTY, chunk=8)
        dl.capacity = lambda: 100  # type: ignore[method-assign]  # a gateway that ignores WELCOME
        with pytest.raises(DownloadFailed) as info:
            await dl.open()
    assert info.value.robot == "r1"
    assert str(info.value).startswith("r1: run 33: ")
    assert dl.sent == 0
