"""The motion privilege on its own: one holder at a time, and what may replace it."""

from __future__ import annotations

import pytest

from gateway.daemon.privilege import Holder, Privilege, PrivilegeBusy


def test_a_free_privilege_is_granted_and_given_back() -> None:
    p = Privilege()
    grant = p.acquire(Holder.RUN, ("r1", "r2"), "a run")
    assert p.grant is grant and grant.as_json()["holder"] == "run"
    p.release(grant)
    assert p.grant is None


@pytest.mark.parametrize(
    ("first", "second"),
    [
        ((Holder.RUN, ("r1", "r2")), (Holder.RUN, ("r1", "r2"))),  # a second run
        ((Holder.RUN, ("r1", "r2")), (Holder.JOG, ("r1",))),  # a jog during a run
        ((Holder.JOG, ("r1",)), (Holder.RUN, ("r1", "r2"))),  # a run during a jog
        ((Holder.JOG, ("r1",)), (Holder.JOG, ("r2",))),  # the other robot's jog
    ],
)
def test_a_second_holder_is_refused_naming_the_first(
    first: tuple[Holder, tuple[str, ...]], second: tuple[Holder, tuple[str, ...]]
) -> None:
    p = Privilege()
    held = p.acquire(*first, "the first")
    with pytest.raises(PrivilegeBusy, match="held by the first") as exc:
        p.acquire(*second, "the second")
    assert exc.value.held is held and p.grant is held


def test_a_jog_of_the_robot_being_jogged_replaces_that_jog() -> None:
    p = Privilege()
    old = p.acquire(Holder.JOG, ("r1",), "jog r1 world")
    new = p.acquire(Holder.JOG, ("r1",), "jog r1 joint")
    assert p.grant is new and new is not old
    p.release(old)  # the replaced grant's release leaves the new one alone
    assert p.grant is new


def test_relabelling_keeps_the_grant_and_only_the_current_one() -> None:
    p = Privilege()
    grant = p.acquire(Holder.RUN, ("r1", "r2"), "a run")
    named = p.relabel(grant, "run 7 (run)")
    assert p.grant is named and named.since == grant.since and named.detail == "run 7 (run)"
    assert p.relabel(grant, "stale") is grant and p.grant is named  # a stale grant: no change
    p.release(grant)
    assert p.grant is named  # only the current grant gives it back
    p.release(named)
    assert p.grant is None


@pytest.mark.parametrize(
    ("first", "second"),
    [
        ((Holder.JOG, ("r1",)), (Holder.RUN, ("r1",))),  # same robots, but a run: not a jog
        ((Holder.RUN, ("r1", "r2")), (Holder.JOG, ("r1", "r2"))),  # same robots, run held
        ((Holder.JOG, ("r1",)), (Holder.JOG, ("r1", "r2"))),  # a jog of more robots
    ],
)
def test_only_a_jog_replaces_only_a_jog_of_the_same_robots(
    first: tuple[Holder, tuple[str, ...]], second: tuple[Holder, tuple[str, ...]]
) -> None:
    """Each condition of the replacement rule on its own: every other one holds."""
    p = Privilege()
    held = p.acquire(*first, "the first")
    with pytest.raises(PrivilegeBusy) as exc:
        p.acquire(*second, "the second")
    assert str(exc.value) == "the cell's motion privilege is held by the first"
    assert p.grant is held


def test_a_grant_says_who_holds_what_since_when() -> None:
    grant = Privilege().acquire(Holder.JOG, ("r2",), "jog r2 world")
    assert grant.as_json() == {
        "holder": "jog",
        "robots": ["r2"],
        "detail": "jog r2 world",
        "since": round(grant.since, 3),
    }
