"""synth on the engine: kill -9 it mid-build and rerun, and it resumes through the engine's markers
(OUT/.run): what finished is not built again, the manifest equals an uninterrupted run's; a file that is
gone, and only it, is built again."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from anymate_data.run.engine import read_stage_records
from anymate_data.run.layout import RunDir
from anymate_data.stages.synth import ENGINE_DIR, MANIFEST
from conftest import REPO, cli

pytestmark = [pytest.mark.blender, pytest.mark.slow]

ARGS = ("--count", "8", "--seed", "5", "--workers", "1")


def done_markers(out) -> dict:
    return {p: p.stat().st_mtime_ns for p in (out / ENGINE_DIR).glob("stages/synth/tasks/*/done.json")}


def manifest_of(out) -> dict:
    return json.loads((out / MANIFEST).read_text())


def test_sigkill_mid_synth_then_rerun_resumes_through_the_engines_markers(tmp_path):
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    cli("synth", str(whole), *ARGS)

    env = {**os.environ, "ANYMATE_QUIET": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "anymate_data", "synth", str(killed), *ARGS], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 120
    while len(done_markers(killed)) < 2 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "synth finished before it could be killed: nothing was tested"
    finished = done_markers(killed)
    assert 2 <= len(finished) < len(done_markers(whole)) and not (killed / MANIFEST).exists()

    summary = json.loads(cli("synth", str(killed), *ARGS, "--json").stdout)
    assert summary["failed"] == 0 and summary["written"] == 8
    assert 0 < summary["built"] <= 8 - len(finished)
    assert all(done_markers(killed)[p] == mtime for p, mtime in finished.items())  # complete tasks not rerun
    assert manifest_of(killed) == manifest_of(whole)
    for entry in manifest_of(whole)["assets"]:
        (name,) = entry["files"]
        assert (killed / name).read_bytes() == (whole / name).read_bytes(), name
    tasks = (killed / ENGINE_DIR).glob("stages/synth/tasks/*")
    assert all((task / "done.json").is_file() for task in tasks)  # the kill may land after a marker, before its journal goes

    gone = manifest_of(whole)["assets"][3]["files"][0]
    (whole / gone).unlink()
    before = {r.asset_id: r.started_at for r in read_stage_records(RunDir(whole / ENGINE_DIR), "synth")}
    again = json.loads(cli("synth", str(whole), *ARGS, "--json").stdout)
    after = {r.asset_id: r.started_at for r in read_stage_records(RunDir(whole / ENGINE_DIR), "synth")}
    assert again["built"] == 1 and (whole / gone).is_file()
    assert [name for name in before if before[name] != after[name]] == [manifest_of(whole)["assets"][3]["name"]]
    # the rebuilt record is kept on the next call: no flip-flop between generations
    assert json.loads(cli("synth", str(whole), *ARGS, "--json").stdout)["built"] == 0
