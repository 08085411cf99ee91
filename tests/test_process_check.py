"""The end-of-suite process check finds a live child of the suite, and only while it lives."""

from __future__ import annotations

import os
import subprocess
import sys

from tests.conftest import SESSION_MARK, marked_processes


def test_a_child_carrying_the_mark_is_found_until_it_ends() -> None:
    mark = os.environ[SESSION_MARK]
    child = subprocess.Popen(
        [sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE
    )
    try:
        assert child.pid in [pid for pid, _ in marked_processes(mark)]
        assert child.pid not in [pid for pid, _ in marked_processes("another-session")]
    finally:
        assert child.stdin is not None
        child.stdin.close()  # it ends when its input does
        child.wait(timeout=10)
    assert child.pid not in [pid for pid, _ in marked_processes(mark)]
