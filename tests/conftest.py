"""Shared fixtures. Tests that need ../shared/assets skip when it is absent (the project's own tests
must pass without it)."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_ASSETS = REPO.parent / "shared" / "assets"
REAL_ASSETS = SHARED_ASSETS / "real"
BROKEN_ASSETS = SHARED_ASSETS / "broken"


def have(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


def pytest_collection_modifyitems(config, items):
    missing = {"blender": not have("bpy"), "ray": not have("ray"), "torch": not have("torch")}
    for item in items:
        for marker, absent in missing.items():
            if absent and marker in item.keywords:
                item.add_marker(pytest.mark.skip(reason=f"{marker}: its package is not installed"))


@pytest.fixture(scope="session")
def real_assets() -> Path:
    if not REAL_ASSETS.is_dir():
        pytest.skip("../shared/assets/real is not present")
    return REAL_ASSETS


@pytest.fixture(scope="session")
def broken_assets() -> Path:
    if not BROKEN_ASSETS.is_dir():
        pytest.skip("../shared/assets/broken is not present")
    return BROKEN_ASSETS


@pytest.fixture(scope="module")
def one_torch_thread():
    """One intra-op thread: on two cores shared with other processes, torch's spinning worker threads
    make a step several times slower than a single thread does."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def cli(*args: str, env: dict | None = None, timeout: float = 600, check: bool = True) -> subprocess.CompletedProcess:
    """Run the real console entry point in a subprocess."""
    full_env = {**os.environ, "ANYMATE_QUIET": "1", **(env or {})}
    proc = subprocess.run([sys.executable, "-m", "anymate_data", *args], capture_output=True, text=True,
                          env=full_env, timeout=timeout, cwd=REPO)
    if check and proc.returncode != 0:
        raise AssertionError(f"anymate-data {' '.join(args)} exited {proc.returncode}:\n{proc.stderr}")
    return proc


_EXIT_STATUS = {"code": 0}


def pytest_sessionfinish(session, exitstatus):
    _EXIT_STATUS["code"] = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    # bpy, once imported into this process, can deadlock in its C++ teardown at interpreter exit when
    # process pools were used (seen with bpy 4.5): everything is reported by now, so leave at once.
    if "bpy" in sys.modules:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_EXIT_STATUS["code"])
