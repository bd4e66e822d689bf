"""fetch killed with SIGKILL in the middle of its downloads, then run again: the rerun downloads
nothing that was already downloaded, and its records equal those of an uninterrupted fetch."""

import json
import os
import signal
import subprocess
import sys
import time

from anymate_data.config import Config, RunSection
from anymate_data.testing.mirror import SMITHSONIAN_HOST, MirrorBuilder, glb_bytes
from anymate_data.fetch.options import FetchSection
from anymate_data.run.layout import RunDir
from anymate_data.run.records import TIMING_COLUMNS
from anymate_data.run.engine import read_stage_records
from anymate_data.stages.fetch import run_fetch

CONFIG = Config(run=RunSection(workers=1))
MUSEUM = [f"content/document/3d_package:{i}/piece-{i}.glb" for i in range(6)]
FETCH_IN_A_PROCESS = """
import json, sys
from anymate_data.config import Config, RunSection
from anymate_data.fetch.options import FetchSection
from anymate_data.run.layout import RunDir
from anymate_data.stages.fetch import run_fetch
run_fetch(RunDir(sys.argv[1]), Config(run=RunSection(workers=1)), FetchSection(**json.loads(sys.argv[2])), quiet=True)
"""


def build_mirror(root):
    builder = MirrorBuilder(root)
    builder.add_repo("studio/a", [{"one.fbx": b"fbx one", "two.dae": b"<dae>two</dae>"}])
    builder.add_repo("studio/b", [{"three.fbx": b"fbx three"}])
    for path in MUSEUM:
        builder.add_smithsonian(path, glb_bytes(path))
    return builder.build()


def content(run):
    return [{k: v for k, v in r.to_row().items() if k not in TIMING_COLUMNS} for r in read_stage_records(run, "fetch")]


def outcome_ids(run):
    return {p.stem for p in (run.stage_dir("fetch") / "downloads").rglob("*.json")}


def test_sigkill_mid_fetch_then_rerun_downloads_nothing_twice(tmp_path, monkeypatch):
    mirror = build_mirror(tmp_path / "mirror")
    museum_ids = {r["sha256"]: r["fileIdentifier"][len(SMITHSONIAN_HOST):] for r in mirror.rows
                  if r["source"] == "smithsonian"}
    run = RunDir(tmp_path / "run")
    with mirror.serve(delay_s=0.3) as server:
        options = {**mirror.fetch_options(server), "concurrency": 1, "http_read_timeout_s": 10}
        env = {**os.environ, "GIT_TRACE": str(tmp_path / "killed.trace")}
        proc = subprocess.Popen([sys.executable, "-c", FETCH_IN_A_PROCESS, str(run.root), json.dumps(options)],
                                env=env, start_new_session=True, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 60
        while len(outcome_ids(run) & set(museum_ids)) < 2 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGKILL)  # the command, the package's pool, git: all at once
        proc.wait()
        done_before = outcome_ids(run)
        served_before = len(server.log)
        assert 2 <= len(done_before & set(museum_ids)) < len(museum_ids), "the kill did not land mid-fetch"
        assert not read_stage_records(run, "fetch")

        server.delay_s = 0
        monkeypatch.setenv("GIT_TRACE", str(tmp_path / "rerun.trace"))
        result = run_fetch(run, CONFIG, FetchSection(**options), quiet=True)
        rerun_paths = [entry["path"] for entry in server.log[served_before:]]

    assert result.stage.counts == {"ok": 9}
    # Both repositories were cloned before the kill, and are not cloned again.
    assert (tmp_path / "killed.trace").read_text().count("built-in: git clone") == 2
    rerun_trace = tmp_path / "rerun.trace"
    assert not rerun_trace.exists() or "git clone" not in rerun_trace.read_text()
    # Each object left is requested once; none of those done before the kill is requested again.
    expected = sorted("/smithsonian/" + museum_ids[i] for i in set(museum_ids) - done_before)
    assert sorted(rerun_paths) == expected
    assert {c["asset_id"] for c in result.downloads.to_download} == set(museum_ids) - done_before
    assert not list(run.root.rglob(".tmp-*"))  # no half-written file or folder is left

    uninterrupted = RunDir(tmp_path / "uninterrupted")
    with mirror.serve() as server:
        run_fetch(uninterrupted, CONFIG, FetchSection(**{**mirror.fetch_options(server), "concurrency": 1}), quiet=True)
    assert content(run) == content(uninterrupted)
    files = sorted(str(p.relative_to(run.root)) for p in run.sources.rglob("*") if p.is_file())
    assert files == sorted(str(p.relative_to(uninterrupted.root)) for p in uninterrupted.sources.rglob("*") if p.is_file())
