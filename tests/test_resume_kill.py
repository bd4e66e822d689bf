"""Kill -9 a run in the middle of extract, rerun the same command: the final records and outputs equal
those of an uninterrupted run, nothing is lost, nothing duplicated, nothing half-written is visible."""

import os
import shutil
import signal
import subprocess
import sys
import time

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from anymate_data.run.layout import RunDir
from anymate_data.run.records import TIMING_COLUMNS
from conftest import REPO, cli

pytestmark = [pytest.mark.blender, pytest.mark.slow]


@pytest.fixture(scope="module")
def ingested(tmp_path_factory):
    """A run with the vendored demo assets and a few synthesized ones registered, 2 tasks only."""
    root = tmp_path_factory.mktemp("kill")
    cli("synth", str(root / "synth"), "--count", "10", "--seed", "3", "--workers", "2")
    recipe = root / "recipe.toml"
    recipe.write_text("[run]\nworkers = 1\ntask_buckets = 2\n")
    run = root / "base"
    cli("ingest", str(run), str(REPO / "manifests" / "demo" / "files"), str(root / "synth"), "--config", str(recipe))
    return run


def records_table(run: RunDir, stage: str) -> pa.Table:
    files = sorted(run.tasks_dir(stage).glob("*/records.parquet"))
    table = pa.concat_tables([pq.read_table(f) for f in files]).sort_by("asset_id")
    return table.drop(list(TIMING_COLUMNS))


def journal_entries(run: RunDir) -> int:
    return len(list(run.tasks_dir("extract").glob("*/journal/*.json")))


def test_sigkill_mid_extract_then_rerun_equals_an_uninterrupted_run(ingested, tmp_path):
    whole, killed = RunDir(tmp_path / "whole"), RunDir(tmp_path / "killed")
    shutil.copytree(ingested, whole.root, symlinks=True)
    shutil.copytree(ingested, killed.root, symlinks=True)
    cli("extract", str(whole.root))

    env = {**os.environ, "ANYMATE_QUIET": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "anymate_data", "extract", str(killed.root)], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 120
    while journal_entries(killed) < 3 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "extract finished before it could be killed: nothing was tested"
    done_before = len(list(killed.tasks_dir("extract").glob("*/done.json")))
    assert done_before < 2  # the kill landed inside the stage

    cli("extract", str(killed.root))
    assert records_table(killed, "extract").equals(records_table(whole, "extract"))
    n_assets = len(list(ingested.glob("sources/*/*")))
    assert records_table(killed, "extract").num_rows == n_assets  # one record per asset, none twice
    outputs = sorted(p.relative_to(killed.root) for p in killed.stage_dir("extract").rglob("outputs/*/*"))
    assert outputs == sorted(p.relative_to(whole.root) for p in whole.stage_dir("extract").rglob("outputs/*/*"))
    assert not [p for p in killed.root.rglob(".tmp-*")], "a half-written file is visible"
    assert not list(killed.tasks_dir("extract").glob("*/journal"))


def test_a_rerun_of_a_complete_stage_does_nothing(ingested, tmp_path):
    run = RunDir(tmp_path / "run")
    shutil.copytree(ingested, run.root, symlinks=True)
    cli("extract", str(run.root))
    before = {p: p.stat().st_mtime_ns for p in run.tasks_dir("extract").rglob("records.parquet")}
    out = cli("extract", str(run.root), "--json").stdout
    assert '"tasks_run": 0' in out
    assert before == {p: p.stat().st_mtime_ns for p in run.tasks_dir("extract").rglob("records.parquet")}
