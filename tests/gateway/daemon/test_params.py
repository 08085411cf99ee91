"""The control API's request checks on their own: each names its key, and nothing that
is not what it asks for gets through (gateway/daemon/params.py)."""

from __future__ import annotations

import math
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from gateway.daemon import params
from gateway.errors import ApiCode, ApiError

CELL = ("r1", "r2")
JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(), inner, max_size=4),
    max_leaves=12,
)


@pytest.mark.parametrize("given_robots", [None, []])
def test_no_robots_named_is_every_robot(given_robots: Any) -> None:
    assert params.robots({} if given_robots is None else {"robots": given_robots}, CELL) == list(
        CELL
    )


@pytest.mark.parametrize("bad", [0, False, "", "r1", {}, [1], ["r9"], [None]])
def test_anything_else_than_a_list_of_the_cells_robots_is_refused(bad: Any) -> None:
    with pytest.raises(ApiError, match="robots: a list of some of r1, r2") as exc:
        params.robots({"robots": bad}, CELL)
    assert exc.value.code is ApiCode.BAD_REQUEST


@pytest.mark.parametrize("bad", [True, "1", None, math.nan, math.inf, 10**400, [1.0]])
def test_a_number_is_finite_and_a_number(bad: Any) -> None:
    with pytest.raises(ApiError, match="speed must be a finite number"):
        params.number({"speed": bad}, "speed")


@pytest.mark.parametrize("bad", [0, -1, True, 1.0, "7", 2**63, 10**30])
def test_a_run_id_is_a_positive_integer_sqlite_can_hold(bad: Any) -> None:
    with pytest.raises(ApiError, match="run: a run id"):
        params.identifier({"run": bad}, "run")
    assert params.identifier({"run": 2**63 - 1}, "run") == 2**63 - 1


@given(value=JSON)
def test_every_reader_either_accepts_or_refuses_as_bad_request(value: Any) -> None:
    for read in (
        lambda: params.robots({"robots": value}, CELL),
        lambda: params.number({"k": value}, "k"),
        lambda: params.positive({"k": value}, "k"),
        lambda: params.vector({"k": value}, "k", 4),
        lambda: params.identifier({"k": value}, "k"),
    ):
        code = None
        try:
            read()
        except ApiError as exc:  # the only way a bad value may fail
            code = exc.code
        assert code in (None, ApiCode.BAD_REQUEST)
