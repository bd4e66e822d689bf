"""executors.local.keep_freed_memory: numpy temporaries allocated again and again stop faulting their
pages in anew (glibc's malloc otherwise trims the freed top of its heap back to the kernel)."""

import ctypes
import subprocess
import sys

import pytest

PROBE = """
import resource, sys, numpy as np
from anymate_data.executors.local import keep_freed_memory
if sys.argv[1] == "tuned":
    keep_freed_memory()

def page_faults(rounds):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for i in range(rounds):
        # ~54 MB of temporaries of 1-5 MB and one of 24 MB, all freed at the end of the round
        held = [np.ones((1 << 17) * (1 + (i + k) % 5)) for k in range(10)]
        big = np.ones(3 << 20)
        del held, big
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

page_faults(3)
print(page_faults(40))
"""


def _faults(mode: str) -> int:
    done = subprocess.run([sys.executable, "-c", PROBE, mode], check=True, capture_output=True, text=True)
    return int(done.stdout.strip())


@pytest.mark.skipif(not hasattr(ctypes.CDLL(None), "mallopt"), reason="the C library has no mallopt")
def test_repeated_temporaries_stop_faulting():
    plain, tuned = _faults("plain"), _faults("tuned")
    assert plain > 40 * 1000  # each round faults in megabytes of pages anew
    assert tuned < plain / 100
