"""`anymate-data ls`: which files were dropped or failed, and why, from the records."""

import json
import os

import pytest

from anymate_data.cli.app import main
from anymate_data.run.engine import run_stage
from anymate_data.run.layout import RunDir
from anymate_data.stages.filter import FilterStage
from anymate_data.stages.measure import MeasureStage
from anymate_data.stages.shard import ShardStage
from pipeline_fixtures import planted_rigs, write_extracted
from test_pipeline_arrays import EXPECTED_DROPS, config


@pytest.fixture(scope="module")
def sharded(tmp_path_factory):
    """Planted rigs through measure, filter and shard; returns the run and {file name: asset id}."""
    cfg = config(points=256)
    run = RunDir(tmp_path_factory.mktemp("ls") / "run")
    ids = write_extracted(run, planted_rigs(), config=cfg)
    for stage in (MeasureStage(), FilterStage(), ShardStage()):
        run_stage(stage, run, cfg, quiet=True)
    return run, ids


def ls_json(capsys, *args) -> list[dict]:
    capsys.readouterr()
    assert main(["ls", *args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_each_asset_shows_its_final_outcome_with_its_file_and_source(sharded, capsys):
    run, ids = sharded
    rows = ls_json(capsys, str(run.root))
    assert sorted(r["asset_id"] for r in rows) == sorted(ids.values())  # one row per asset
    by_file = {r["file"]: r for r in rows}
    assert set(by_file) == set(ids) and {r["source"] for r in rows} == {"synth"}
    for name, reason in EXPECTED_DROPS.items():
        assert (by_file[name]["stage"], by_file[name]["status"], by_file[name]["reason"]) == ("filter", "dropped",
                                                                                             reason)
    kept = [r for r in rows if r["status"] == "ok"]
    assert kept and all(r["stage"] == "shard" and r["reason"] is None for r in kept)
    assert [r["file"] for r in rows] == sorted(r["file"] for r in rows)


def test_filters_by_status_reason_and_stage(sharded, capsys):
    run, ids = sharded
    dropped = ls_json(capsys, str(run.root), "--status", "dropped")
    names = {r["file"] for r in dropped}
    assert set(EXPECTED_DROPS) <= names and names <= set(EXPECTED_DROPS) | {"clean_15", "duplicate_skeleton"}
    assert [r["file"] for r in ls_json(capsys, str(run.root), "--reason", "too_few_bones")] == ["too_few_bones"]
    duplicate = ls_json(capsys, str(run.root), "--reason", "duplicate")
    assert len(duplicate) == 1 and duplicate[0]["file"] in ("clean_15", "duplicate_skeleton")
    extracted = ls_json(capsys, str(run.root), "--stage", "extract")
    assert len(extracted) == len(ids) and {r["stage"] for r in extracted} == {"extract"}
    assert {r["status"] for r in extracted} == {"ok"}
    assert ls_json(capsys, str(run.root), "--stage", "extract", "--status", "failed") == []


def test_text_is_one_line_per_asset(sharded, capsys):
    run, ids = sharded
    capsys.readouterr()
    assert main(["ls", str(run.root), "--status", "dropped"]) == 0
    header, *lines = capsys.readouterr().out.strip().splitlines()
    assert header.split() == ["ID", "FILE", "SOURCE", "STAGE", "STATUS", "REASON", "ERROR"]
    assert len(lines) == len(EXPECTED_DROPS) + 1  # and the dropped half of the duplicate pair
    line = next(line for line in lines if " too_many_bones " in f"{line} ")
    assert line.split()[:6] == [ids["too_many_bones"][:12], "too_many_bones", "synth", "filter", "dropped",
                                "too_many_bones"]


def test_failed_registrations_show_the_file_source_and_error(tmp_path, capsys):
    library = tmp_path / "library"
    library.mkdir()
    (library / "good.fbx").write_bytes(b"x")
    secret = tmp_path / "secret.fbx"
    secret.write_bytes(b"y")
    os.symlink(secret, library / "escape.fbx")
    assert main(["-q", "ingest", str(tmp_path / "run"), str(library), "--source", "studio", "-w", "1"]) == 0
    rows = ls_json(capsys, str(tmp_path / "run"), "--status", "failed")
    assert [(r["file"], r["source"], r["stage"], r["reason"]) for r in rows] == [
        ("escape.fbx", "studio", "ingest", "symlink_rejected")]
    assert "symlink" in rows[0]["error"]
    assert [r["file"] for r in ls_json(capsys, str(tmp_path / "run"))] == ["escape.fbx", "good.fbx"]
