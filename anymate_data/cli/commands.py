"""What each command does once its options are parsed: resolve the config, call the library, print."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from anymate_data.cli.output import Output, emit_json
from anymate_data.config import Config, resolve
from anymate_data.errors import UserError
from anymate_data.run.engine import StageResult, run_stage
from anymate_data.run.layout import FIRST_COMMANDS, RunDir


def open_run(run_path: Path, recipe: Path | None, overrides: dict, command: str) -> tuple[RunDir, Config]:
    """The run directory and this command's resolved configuration (saved into run.json). Only the
    commands that start runs make the folder: elsewhere a mistyped path is an error."""
    run = RunDir(run_path)
    if run_path.exists() and not run_path.is_dir():
        raise UserError(f"{run_path} exists and is not a directory")
    if run_path.is_dir() and any(run_path.iterdir()) and not run.exists():
        raise UserError(f"{run_path} is not empty and is not a run directory (no run.json)")
    if command not in FIRST_COMMANDS:
        run.require()
    config = resolve(run.stored_config(), recipe, overrides)
    run.root.mkdir(parents=True, exist_ok=True)
    run.write_meta(config.to_dict(), command)
    return run, config


def run_overrides(workers=None, executor=None, ray_address=None) -> dict:
    return {"run": {"workers": workers, "executor": executor, "ray_address": ray_address}}


def report(output: Output, result: StageResult, json_out: bool) -> None:
    if json_out:
        emit_json(dataclasses.asdict(result))
        return
    output.say(result.line())
    if output.verbose or result.counts.get("failed") or result.counts.get("dropped"):
        for reason, n in sorted(result.reasons.items(), key=lambda kv: (-kv[1], kv[0])):
            output.say(f"  {n:5d}  {reason}")


def fetch(output: Output, run_path, annotations=None, limit=None, workers=None, executor=None, config=None, force=False,
          json_out=False):
    from anymate_data.recipe import fetch_sources

    overrides = run_overrides(workers, executor)
    overrides["fetch"] = {
        "annotations": [str(Path(p).expanduser().resolve()) for p in annotations] if annotations else None,
        "limit": limit,
    }
    run, cfg = open_run(run_path, config, overrides, "fetch")
    quiet = output.quiet or json_out
    result = fetch_sources(run, cfg, force=force, quiet=quiet, downloader_bars=output.verbose and not quiet)
    if not json_out:
        output.say(f"fetch: {result.candidates} candidates, {len(result.downloads.to_download)} downloaded by this call")
    report(output, result.stage, json_out)


def ingest(output: Output, run_path, paths, source, license, workers=None, executor=None, config=None, force=False,
           json_out=False):
    from anymate_data.stages.ingest import IngestStage

    run, cfg = open_run(run_path, config, run_overrides(workers, executor), "ingest")
    stage = IngestStage([str(p) for p in paths], source=source, license=license)
    report(output, run_stage(stage, run, cfg, force=force, quiet=output.quiet or json_out), json_out)


def extract(output: Output, run_path, workers=None, timeout=None, memory_limit=None, executor=None, ray_address=None,
            config=None, force=False, json_out=False):
    from anymate_data.stages.extract import ExtractStage

    overrides = run_overrides(workers, executor, ray_address)
    overrides["extract"] = {"timeout_s": timeout, "memory_limit_mb": memory_limit}
    run, cfg = open_run(run_path, config, overrides, "extract")
    result = run_stage(ExtractStage(), run, cfg, force=force, quiet=output.quiet or json_out)
    report(output, result, json_out)


def filter_(output: Output, run_path, workers=None, executor=None, config=None, force=False, json_out=False):
    from anymate_data.stages.filter import FilterStage
    from anymate_data.stages.measure import MeasureStage

    run, cfg = open_run(run_path, config, run_overrides(workers, executor), "filter")
    quiet = output.quiet or json_out
    measured = run_stage(MeasureStage(), run, cfg, force=force, quiet=quiet)
    decided = run_stage(FilterStage(), run, cfg, force=force, quiet=quiet)
    if json_out:
        emit_json({"measure": dataclasses.asdict(measured), "filter": dataclasses.asdict(decided)})
    else:
        report(output, measured, False)
        report(output, decided, False)


def shard(output: Output, run_path, workers=None, executor=None, config=None, force=False, json_out=False):
    from anymate_data.stages.shard import ShardStage

    run, cfg = open_run(run_path, config, run_overrides(workers, executor), "shard")
    result = run_stage(ShardStage(), run, cfg, force=force, quiet=output.quiet or json_out)
    report(output, result, json_out)
    if not json_out:
        output.say(f"shards: {run.shards}")


def validate(output: Output, path, allow_empty=False, json_out=False) -> int:
    """Exit code 1 when the shards are not valid (for CI)."""
    from anymate_data.shards.validate import validate_shards

    if not Path(path).exists():
        raise UserError(f"no such file or folder: {path}")
    result = validate_shards(Path(path), allow_empty=allow_empty)
    if json_out:
        emit_json(result)
    else:
        verdict = "ok" if result["ok"] else "NOT OK"
        errors = result["errors"]
        if len(errors) == 1:  # one line says it all
            verdict, errors = f"{verdict}: {errors[0]}", []
        output.say(f"validate: {result['shards']} shards, {result['rows']} rows: {verdict}")
        for line in errors:
            output.say(f"  {line}")
    return 0 if result["ok"] else 1


def stats(output: Output, run_path, json_out=False):
    from anymate_data.report.stats import write_report

    report_path = write_report(RunDir(run_path))
    if json_out:
        emit_json({"report": str(report_path)})
    else:
        output.say(f"report: {report_path}")


def train(output: Output, shards, out, json_out=False, **options):
    from anymate_data.train import require_torch

    require_torch()
    from anymate_data.train.evaluation import format_evaluation
    from anymate_data.train.trainer import train as train_model

    quiet = output.quiet or json_out

    def each_head(record: dict) -> None:  # the bar shows the total loss; -v adds the heads' every log_every steps
        output.say(f"step {record['step']:6d}  loss {record['loss']:.4f}  joint {record['joint']:.4f}  "
                   f"conn {record['connectivity']:.4f}  skin {record['skinning']:.4f}")

    small = options.pop("small")
    loader_workers = options.pop("loader_workers")
    summary = train_model(shards, out, on_log=each_head if output.verbose and not quiet else None,
                          progress=not quiet, small_only=small, num_workers=loader_workers, **options)
    if json_out:
        emit_json(summary)
        return
    output.say(f"trained {summary['steps']} steps ({summary['parameters']:,} parameters on {summary['device']}, "
               f"{summary['step_seconds']:.3f} s/step); checkpoint {summary['checkpoint']}")
    output.say(format_evaluation(summary["metrics"]) if summary["metrics"] else f"not evaluated: {summary['eval_skipped']}")


def evaluate(output: Output, checkpoint, shards, eval_set="auto", batch_size=16, device=None, convention="paper",
             json_out=False):
    from anymate_data.train import require_torch

    require_torch()
    from anymate_data.train.evaluation import evaluate as evaluate_model
    from anymate_data.train.evaluation import format_evaluation

    result = evaluate_model(checkpoint, shards, eval_set=eval_set, batch_size=batch_size, device=device,
                            convention=convention)
    if json_out:
        emit_json(result)
    else:
        output.say(format_evaluation(result))


def export(output: Output, run_path, out, format="anymate", split="all", chunk_size=10_000, json_out=False):
    from anymate_data.export import export_run

    run = RunDir(Path(run_path))
    run.require()
    result = export_run(run.root, out, format, split=split, chunk_records=chunk_size)
    if json_out:
        emit_json(dataclasses.asdict(result))
    else:
        output.say(result.line())


def status(output: Output, run_path, json_out=False):
    from anymate_data.status import format_status, run_status

    result = run_status(RunDir(run_path))
    if json_out:
        emit_json(result)
    else:
        output.say(format_status(result))


def parse_plants(plants: list[str]) -> dict[str, int]:
    parsed = {}
    for entry in plants:
        name, sep, count = entry.partition("=")
        if not sep or not count.isdigit():
            raise UserError(f"--plant takes NAME=COUNT, got {entry!r}")
        parsed[name] = int(count)
    return parsed


def synth(output: Output, out, count, seed, formats, plants, workers=None, json_out=False):
    from anymate_data.stages.synth import make_assets

    format_list = [f.strip().lower() for f in formats.split(",") if f.strip()]
    bad = sorted(set(format_list) - {"fbx", "glb", "dae"})
    if bad or not format_list:
        raise UserError(f"--formats takes fbx, glb, dae; got {formats!r}")
    if count < 0:
        raise UserError("--count must be >= 0")
    summary = make_assets(Path(out), count=count, seed=seed, formats=tuple(format_list), plants=parse_plants(plants),
                          config=resolve(None, None, run_overrides(workers)), quiet=output.quiet or json_out)
    if json_out:
        emit_json(summary)
    else:
        output.say(f"synth: {summary['written']} assets in {out} ({summary['failed']} failed)")


def run_recipe(output: Output, run_path, recipe, workers=None, executor=None, ray_address=None, force=False,
               json_out=False):
    from anymate_data.recipe import run_all

    run, cfg = open_run(run_path, recipe, run_overrides(workers, executor, ray_address), "run")
    quiet = output.quiet or json_out
    summary = run_all(run, cfg, force=force, quiet=quiet, say=(lambda text: None) if json_out else output.say,
                      downloader_bars=output.verbose and not quiet)
    if json_out:
        emit_json(summary)


def ls(output: Output, run_path, stage=None, status=None, reason=None, json_out=False):
    from anymate_data.listing import format_listing, list_assets

    rows = list_assets(RunDir(run_path), stage=stage, status=status, reason=reason)
    if json_out:
        emit_json(rows)
    elif rows:
        output.say(format_listing(rows))
