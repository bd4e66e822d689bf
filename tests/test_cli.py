"""The command line: every command exists with help, errors are one line with the right exit code."""

import json
from pathlib import Path

import pyarrow as pa
import pytest
import typer
from typer.testing import CliRunner

from anymate_data import __version__
from anymate_data.cli.app import app, main
from anymate_data.run.engine import read_stage_records
from anymate_data.run.layout import RunDir
from conftest import cli

COMMANDS = ("fetch", "ingest", "extract", "filter", "shard", "run", "validate", "stats", "status", "ls", "synth",
            "train", "evaluate", "export")


def test_help_lists_every_command():
    result = CliRunner().invoke(app, ["--help"])
    assert result.exit_code == 0
    for command in COMMANDS:
        assert command in result.output


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_help_with_an_example(command):
    result = CliRunner().invoke(app, [command, "--help"])
    assert result.exit_code == 0
    assert "Example: anymate-data " + command in " ".join(result.output.split())


def test_a_bad_option_exits_2_with_one_line(capsys):
    assert main(["extract", "somewhere", "--no-such-option"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--no-such-option" in err[0]


def test_a_missing_argument_exits_2_with_one_line(capsys):
    assert main(["ingest"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_status_of_a_non_run_is_a_user_error(capsys, tmp_path):
    assert main(["status", str(tmp_path / "nope")]) == 2
    assert "no such run directory" in capsys.readouterr().err
    assert main(["status", str(tmp_path)]) == 2
    assert "not a run directory" in capsys.readouterr().err


def test_env_variables_reach_options(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("ANYMATE_WORKERS", "0")
    (tmp_path / "a.fbx").write_bytes(b"x")
    assert main(["ingest", str(tmp_path / "run"), str(tmp_path / "a.fbx")]) == 2
    assert "--workers must be at least 1" in capsys.readouterr().err


def test_status_json_has_the_product_keys(tmp_path, capsys):
    (tmp_path / "lib").mkdir()
    (tmp_path / "lib" / "a.fbx").write_bytes(b"x")
    assert main(["-q", "ingest", str(tmp_path / "run"), str(tmp_path / "lib"), "--workers", "1"]) == 0
    capsys.readouterr()
    assert main(["status", str(tmp_path / "run"), "--json"]) == 0
    status = json.loads(capsys.readouterr().out)
    assert set(status) >= {"stages", "splits", "fidelity"}
    assert status["stages"]["ingest"] == {"ok": 1, "dropped": 0, "failed": 0, "reasons": {}, "warnings": {}}
    for stage in ("fetch", "extract", "filter", "shard"):
        assert set(status["stages"][stage]) == {"ok", "dropped", "failed", "reasons", "warnings"}
    assert set(status["splits"]) == {"train", "test", "small"}
    assert set(status["fidelity"]) == {"checked", "lbs_error_p50", "lbs_error_p99", "lbs_error_max",
                                       "poses_left_out_for_shape_keys", "lbs_mismatch"}
    meta = json.loads((tmp_path / "run" / "run.json").read_text())
    assert meta["versions"]["anymate_data"] and "config" in meta


def test_a_run_dir_that_is_a_file_is_refused(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    (tmp_path / "a.fbx").write_bytes(b"x")
    assert main(["ingest", str(tmp_path / "file"), str(tmp_path / "a.fbx")]) == 2


def registered_run(tmp_path) -> Path:
    """A run whose only stage so far is ingest (one file, not a real asset)."""
    (tmp_path / "lib").mkdir()
    (tmp_path / "lib" / "a.fbx").write_bytes(b"x")
    run = tmp_path / "run"
    assert main(["-q", "ingest", str(run), str(tmp_path / "lib"), "--workers", "1"]) == 0
    return run


def test_version_alone_prints_the_version(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"anymate-data {__version__}"


def test_shared_options_work_after_the_command_too(tmp_path, capsys):
    run = registered_run(tmp_path)
    capsys.readouterr()
    assert main(["status", str(run)]) == 0
    assert "ingest" in capsys.readouterr().out
    for args in (["-q", "status", str(run)], ["status", str(run), "-q"], ["status", str(run), "--quiet"]):
        assert main(args) == 0
        assert capsys.readouterr().out == ""
    assert main(["status", str(run), "-v"]) == 0 and main(["status", str(run), "--verbose"]) == 0
    # --debug after the command shows the traceback of an internal error (here: a corrupt records file)
    next(Path(run, "stages", "ingest").rglob("records.parquet")).write_bytes(b"not parquet")
    assert main(["status", str(run)]) == 1
    assert "internal error" in capsys.readouterr().err
    with pytest.raises(pa.ArrowInvalid):
        main(["status", str(run), "--debug"])


def test_shell_completion_is_typers_own():
    script = cli("--show-completion", "bash").stdout
    assert "_ANYMATE_DATA_COMPLETE" in script
    env = {"_ANYMATE_DATA_COMPLETE": "complete_bash", "COMP_WORDS": "anymate-data sta", "COMP_CWORD": "1"}
    assert cli(env=env).stdout.split() == ["stats", "status"]
    env.update(COMP_WORDS="anymate-data extract runs/x --executor ", COMP_CWORD="4")
    assert cli(env=env).stdout.split() == ["local", "ray"]


@pytest.mark.parametrize("command", COMMANDS)
def test_help_shows_choices_and_no_type_placeholders(command):
    text = CliRunner().invoke(app, [command, "--help"], terminal_width=200).output
    assert "<bool>" not in text and "<str>" not in text
    if "--executor" in text:
        assert "<local|ray>" in text
    for shared in ("--quiet", "--verbose", "--debug"):
        assert shared in text


def test_every_command_that_reports_has_json():
    group = typer.main.get_command(app)
    for name in COMMANDS:
        options = {opt for param in group.commands[name].params for opt in param.opts}
        assert "--json" in options, name


def test_a_stage_before_its_upstream_names_the_command_to_run_first(tmp_path, capsys):
    run = registered_run(tmp_path).absolute()
    capsys.readouterr()
    assert main(["shard", str(run)]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"error: shard: {run} has no filter records; run `anymate-data filter {run}` first"]
    assert main(["filter", str(run)]) == 2  # filter runs measure first, which reads extract's records
    assert capsys.readouterr().err.strip() == (
        f"error: filter: {run} has no extract records; run `anymate-data extract {run}` first")
    assert not (run / "stages" / "shard").exists() and not (run / "stages" / "measure").exists()


@pytest.mark.parametrize("command", ["extract", "filter", "shard", "stats", "status", "ls", "export"])
def test_a_mistyped_run_directory_is_an_error_and_is_not_created(tmp_path, capsys, command):
    missing = tmp_path / "runz"
    extra = ["--out", str(tmp_path / "out")] if command == "export" else []
    assert main([command, str(missing), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such run directory" in err[0]
    assert not missing.exists()


def test_the_first_stages_create_the_run_directory(tmp_path):
    assert registered_run(tmp_path).joinpath("run.json").is_file()


def test_a_recipe_key_unknown_in_its_section_names_the_file_and_the_right_key(tmp_path, capsys):
    run = registered_run(tmp_path)
    recipe = tmp_path / "my.toml"
    recipe.write_text("[extract]\ntimeout = 30\n")
    assert main(["extract", str(run), "--config", str(recipe)]) == 2
    err = capsys.readouterr().err.strip()
    assert str(recipe) in err and "[extract]" in err and "timeout (did you mean timeout_s?)" in err


@pytest.mark.torch
def test_evaluate_says_what_a_checkpoint_is(tmp_path, capsys):
    notes = tmp_path / "notes.txt"
    notes.write_text("some notes\n")
    assert main(["evaluate", str(notes), str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"error: {notes} is not a checkpoint written by `anymate-data train` (its --out folder holds last.pt)"
    assert main(["evaluate", str(tmp_path / "last.pt"), str(tmp_path)]) == 2
    assert capsys.readouterr().err.strip() == f"error: no such checkpoint: {tmp_path / 'last.pt'}"


@pytest.mark.blender
def test_run_and_stats_print_one_json_object(tmp_path):
    (tmp_path / "lib").mkdir()
    (tmp_path / "lib" / "a.fbx").write_bytes(b"x")  # registers, then fails to import
    recipe = tmp_path / "r.toml"
    recipe.write_text('[run]\nworkers = 1\n[[sources.ingest]]\npath = "lib"\nsource = "studio"\n')
    run = tmp_path / "run"
    summary = json.loads(cli("run", str(run), "--config", str(recipe), "--json").stdout)
    assert [s["stage"] for s in summary["stages"]] == ["ingest", "extract", "measure", "filter", "shard"]
    assert summary["stages"][1]["counts"] == {"failed": 1}
    assert summary["validate"]["ok"] is False and summary["validate"]["rows"] == 0  # nothing survived
    assert summary["status"]["stages"]["extract"]["failed"] == 1 and Path(summary["report"]).is_file()
    assert json.loads(cli("stats", str(run), "--json").stdout) == {"report": summary["report"]}
    (row,) = json.loads(cli("ls", str(run), "--json").stdout)
    assert (row["file"], row["source"], row["stage"], row["status"]) == ("a.fbx", "studio", "extract", "failed")


@pytest.mark.blender
def test_run_force_redoes_every_stage_and_keeps_every_source(tmp_path):
    for name in ("lib1", "lib2"):
        (tmp_path / name).mkdir()
        (tmp_path / name / f"{name}.fbx").write_bytes(name.encode())  # distinct files; they fail to import
    recipe = tmp_path / "r.toml"
    recipe.write_text('[run]\nworkers = 1\n' + "".join(
        f'[[sources.ingest]]\npath = "{name}"\nsource = "{name}"\n' for name in ("lib1", "lib2")))
    run = tmp_path / "run"
    first = json.loads(cli("run", str(run), "--config", str(recipe), "--json").stdout)
    before = {r.asset_id: r.started_at for r in read_stage_records(RunDir(run), "ingest")}
    again = json.loads(cli("run", str(run), "--config", str(recipe), "--json", "--force").stdout)
    after = {r.asset_id: r.started_at for r in read_stage_records(RunDir(run), "ingest")}
    assert len(before) == 2 and after.keys() == before.keys()  # the second source did not wipe the first
    assert all(after[a] > before[a] for a in before)  # both registered afresh
    assert [s["counts"] for s in again["stages"]] == [s["counts"] for s in first["stages"]]
    # The second source's ingest finds the first's task done in this run: every other stage redid all.
    assert all(s["tasks_run"] == s["tasks"] for s in again["stages"][2:])
