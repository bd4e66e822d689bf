"""executors.local.ordered_map: results in the jobs' order on worker processes, which are forked only
while the calling process runs no other thread."""

import os
import subprocess
import sys

import pytest

from anymate_data.executors import local


def square_and_pid(x: int) -> tuple[int, int]:
    return x * x, os.getpid()


@pytest.mark.parametrize("workers", [1, 2])
def test_results_come_in_job_order(workers):
    results = list(local.ordered_map(square_and_pid, range(40), workers))
    assert [r[0] for r in results] == [x * x for x in range(40)]
    pids = {pid for _, pid in results}
    assert (pids == {os.getpid()}) if workers == 1 else (os.getpid() not in pids)


# In a fresh interpreter: pytest's own process may hold threads that other tests left running.
FORK_RULE = """
import threading
from anymate_data.executors import local
from test_ordered_map import square_and_pid
assert threading.active_count() == 1
assert local._map_context().get_start_method() == "fork"
assert [r[0] for r in local.ordered_map(square_and_pid, range(6), 2)] == [x * x for x in range(6)]
release = threading.Event()
other = threading.Thread(target=release.wait)
other.start()
assert local._map_context().get_start_method() == "spawn"
assert [r[0] for r in local.ordered_map(square_and_pid, range(6), 2)] == [x * x for x in range(6)]
release.set()
other.join()
"""


def test_forks_only_without_other_threads():
    tests = os.path.dirname(os.path.abspath(__file__))
    subprocess.run([sys.executable, "-c", FORK_RULE], check=True, cwd=tests,
                   env=dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [tests, os.environ.get("PYTHONPATH")]))))


def test_a_failing_job_raises_in_the_caller():
    with pytest.raises(TypeError):
        list(local.ordered_map(square_and_pid, [1, "a", 3], 2))
