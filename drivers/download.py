"""Downloading a run's point list to one controller, confirmed chunk by chunk.

PT lines take no reply; after each chunk a VERIFY asks the controller how many points it
holds and their Adler-32. Both must equal what was sent before anything can start. A list
longer than the controller's buffer is streamed: the first window is loaded and confirmed
before ARM, and top_up() loads more as segments complete, each chunk confirmed the same way.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from drivers.errors import ControllerRefused, DownloadFailed, LinkDown
from drivers.link import ControllerLink
from protocol import checksum, codec
from protocol import messages as m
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


class PointDownload:
    def __init__(
        self,
        link: ControllerLink,
        run_id: int,
        points: Sequence[PathPoint],
        config: ArmConfig,
        chunk: int = CHUNK,
    ) -> None:
        if len(points) < 2:
            raise ValueError("a run needs a start point and at least one more")
        # Every message is built (and so validated) before the first byte is sent.
        self._msgs = [
            m.Point(run=run_id, index=i, x=p.x, y=p.y, z=p.z, yaw=p.yaw,
                    speed=p.speed, duration=p.duration)
            for i, p in enumerate(points)
        ]  # fmt: skip
        self.link = link
        self.run_id = run_id
        self.config = config
        self.chunk = chunk
        self.sent = 0  # points sent and confirmed
        self._adler = checksum.ADLER_START

    @property
    def count(self) -> int:
        return len(self._msgs)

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
            batch = self._msgs[self.sent : end]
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
