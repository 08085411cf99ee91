"""Runs a gateway left running when it died, ended from the controllers' own counts:
the daemon does this before it says it is ready, and a resume before it goes on."""

from __future__ import annotations

from collections.abc import Mapping

from drivers.link import ControllerLink
from gateway.run.journal import Journal
from gateway.run.vocabulary import DoneVia, Outcome
from protocol.errors import CellsyncError
from protocol.messages import StateFlag


async def reconcile(journal: Journal, links: Mapping[str, ControllerLink]) -> list[str]:
    """End every run the journal holds as running (the gateway died during it): each
    robot's completions up to what its controller counted are recorded (the segment in
    flight finished after the gateway had gone), and the run ends ``interrupted``, saying
    what was found. One line per run reconciled."""
    said = []
    for row in journal.unfinished():
        known = journal.last_completed(row.id)
        found = []
        for name, link in links.items():
            try:
                st = await link.get_state()
            except CellsyncError as exc:
                found.append(f"{name} could not be asked ({exc})")
                continue
            if not row.controller_run or st.run != row.controller_run:
                found.append(f"{name}'s controller no longer holds the run")
                continue
            counted = row.offset(name) + st.segment
            for k in range(known.get(name, row.offset(name)) + 1, counted + 1):
                pose = st.pose if k == counted and not st.state_flags & StateFlag.MOVING else None
                journal.robot_done(row.id, k, name, None, pose, via=DoneVia.RECONCILED)
            found.append(f"{name} had completed segment {counted}")
        text = "the gateway stopped during the run; at restart " + ", ".join(found)
        journal.end_run(row.id, Outcome.INTERRUPTED, text, row.metrics)
        said.append(f"run {row.id}: {text}")
    return said
