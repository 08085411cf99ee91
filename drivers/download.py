"""Downloading a run's point list to one controller, confirmed chunk by chunk.

PT lines take no reply; after each chunk a VERIFY asks the controller how many points it
holds and their Adler-32. Both must equal what was sent before anything can start. A list
longer than the controller's buffer is streamed: the first window is loaded and confirmed
before ARM, and top_up() loads more as segments complete, each chunk confirmed the same way.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from drivers.errors import ControllerRefused, DownloadFailed, LinkDown
from drivers.link import ControllerLink
from protocol import checksum, codec
from protocol import messages as m
from protocol.errors import ProtocolError
from protocol.fields import Int, Real
from protocol.messages import ArmConfig

# Points per VERIFY: 64 lines are about 3.5 kB, a few TCP segments. Larger chunks save
# round trips but make a refused point cost more to find.
CHUNK = 64


@dataclass(frozen=True, slots=True)
class PathPoint:
    """One point in the robot's own frame: mm, degrees; speed mm/s, duration s (0 = none)."""

    x: float
    y: float
    z: float
    yaw: float
    speed: float = 0.0
    duration: float = 0.0


class PointPath:
    """A run's point list as arrays, one row a point (index 0 the start): no object per
    point, so a list of hundreds of thousands is checked at once and each PT line built
    only when it is sent."""

    def __init__(self, poses: ArrayLike, speeds: ArrayLike, durations: ArrayLike) -> None:
        self.poses = np.asarray(poses, dtype=float).reshape(-1, 4)  # x, y, z mm; yaw deg
        self.speeds = np.asarray(speeds, dtype=float).reshape(-1)  # mm/s (0: none)
        self.durations = np.asarray(durations, dtype=float).reshape(-1)  # s (0: none)
        if not len(self.poses) == len(self.speeds) == len(self.durations):
            raise ValueError("poses, speeds and durations of different lengths")

    @classmethod
    def of(cls, points: Sequence[PathPoint]) -> PointPath:
        return cls(
            [(p.x, p.y, p.z, p.yaw) for p in points],
            [p.speed for p in points],
            [p.duration for p in points],
        )

    def __len__(self) -> int:
        return len(self.poses)

    def message(self, run: int, i: int) -> m.Point:
        x, y, z, yaw = (float(v) for v in self.poses[i])
        return m.Point(
            run=run,
            index=i,
            x=x,
            y=y,
            z=z,
            yaw=yaw,
            speed=float(self.speeds[i]),
            duration=float(self.durations[i]),
        )

    def check(self, run: int) -> None:
        """Every point as its PT line would be checked when built; ProtocolError for the
        first that fails. Rows that might fail are found on the arrays (a field outside its
        range or not finite: the ranges lie on the wire's grid, so a value inside one
        stays inside once rounded; or neither a speed nor a duration), then each is built,
        so the verdict is the message's own."""
        columns = dict(zip(("x", "y", "z", "yaw"), self.poses.T, strict=True))
        columns.update(speed=self.speeds, duration=self.durations)
        suspect = np.zeros(len(self), dtype=bool)
        for name, kind in codec.field_kinds(m.Point).items():
            if name in columns and isinstance(kind, Real):
                v = columns[name]
                suspect |= ~np.isfinite(v) | (v < kind.lo) | (v > kind.hi)
        grid = 0.5 * 10.0**-3  # below half a step of PT's grid, a speed or duration is 0
        suspect[1:] |= (self.speeds[1:] < grid) & (self.durations[1:] < grid)
        index_hi = codec.field_kinds(m.Point)["index"]
        if isinstance(index_hi, Int) and len(self) - 1 > index_hi.hi:
            raise ProtocolError(f"PT: {len(self)} points, more than a run may have")
        for i in np.flatnonzero(suspect):
            self.message(run, int(i))  # raises ProtocolError naming the point and the field


class PointDownload:
    def __init__(
        self,
        link: ControllerLink,
        run_id: int,
        points: Sequence[PathPoint] | PointPath,
        config: ArmConfig,
        chunk: int = CHUNK,
    ) -> None:
        path = points if isinstance(points, PointPath) else PointPath.of(points)
        if len(path) < 2:
            raise ValueError("a run needs a start point and at least one more")
        path.check(run_id)  # every point, before the first byte is sent
        self._path = path
        self.link = link
        self.run_id = run_id
        self.config = config
        self.chunk = chunk
        self.sent = 0  # points sent and confirmed
        self._adler = checksum.ADLER_START

    @property
    def count(self) -> int:
        return len(self._path)

    @property
    def complete(self) -> bool:
        return self.sent == self.count

    async def open(self) -> None:
        """RUN, then load and confirm the first window (all of it if it fits)."""
        try:
            await self.link.ok(m.RunOpen, run=self.run_id, count=self.count, config=self.config)
        except (ControllerRefused, LinkDown) as exc:
            raise DownloadFailed(self.link.robot, f"run {self.run_id}: {exc}") from exc
        await self.top_up(0)

    def capacity(self) -> int:
        welcome = self.link.welcome
        if welcome is None:
            raise LinkDown(self.link.robot, "no session")
        return welcome.capacity

    async def top_up(self, done_segment: int) -> None:
        """Load points up to the buffer's reach, given the last completed segment."""
        limit = min(self.count, done_segment + self.capacity())
        while self.sent < limit:
            end = min(self.sent + self.chunk, limit)
            batch = [self._path.message(self.run_id, i) for i in range(self.sent, end)]
            adler = checksum.extend(self._adler, (codec.encode(msg) for msg in batch))
            self.link.send_lines(batch)
            try:
                got = await self.link.expect(m.Loaded, m.Verify, run=self.run_id)
            except (ControllerRefused, LinkDown) as exc:
                raise DownloadFailed(self.link.robot, f"run {self.run_id}: {exc}") from exc
            want_a, want_b = checksum.halves(adler)
            if got.count != end or (got.sum_a, got.sum_b) != (want_a, want_b):
                raise DownloadFailed(
                    self.link.robot,
                    f"run {self.run_id}: controller holds {got.count} points with checksum "
                    f"{got.sum_a}/{got.sum_b}, sent {end} with {want_a}/{want_b}",
                )
            self.sent, self._adler = end, adler
