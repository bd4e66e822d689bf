"""`run`: every stage of a recipe in order, resuming where an earlier run stopped.

Sources first (Objaverse-XL or a mirror of it, synthesized assets, local folders), then extract,
measure, filter, shard, validate and the report, with `[export] format` an export of the shards, and
with `[train] steps` a short training run scored against the trivial baselines.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterator
from pathlib import Path

from anymate_data.config import Config
from anymate_data.fetch.options import FetchSection
from anymate_data.run.engine import StageResult, run_stage
from anymate_data.run.layout import RunDir
from anymate_data.status import format_status, run_status


def run_all(run: RunDir, config: Config, force: bool = False, quiet: bool = False, say=print,
            downloader_bars: bool = False) -> dict:
    """Every stage of the recipe; returns what `run --json` prints: each stage's result in order, the
    validation, the report's path and the run's status. ``downloader_bars``: the objaverse
    package's own progress bars during fetch (`run -v`)."""
    from anymate_data.report.stats import write_report
    from anymate_data.shards.validate import validate_shards
    from anymate_data.stages.extract import ExtractStage
    from anymate_data.stages.filter import FilterStage
    from anymate_data.stages.ingest import IngestStage
    from anymate_data.stages.measure import MeasureStage
    from anymate_data.stages.shard import ShardStage

    stages: list[dict] = []

    def done(result: StageResult) -> None:
        stages.append(dataclasses.asdict(result))
        say(result.line())

    redo_ingest = [force]  # the first ingest of the recipe starts the stage afresh; later ones add to it

    def ingest(paths: list[str], source: str, license: str) -> None:
        done(run_stage(IngestStage(paths, source, license), run, config, force=redo_ingest[0], quiet=quiet))
        redo_ingest[0] = False

    fetch = config.fetch
    if fetch.mirror or fetch.annotations or fetch.id_list:
        done(fetch_sources(run, config, force=force, quiet=quiet, downloader_bars=downloader_bars).stage)
    synth = config.sources.synth
    if synth.count:
        from anymate_data.stages.synth import make_assets

        folder = run.root / "inputs" / "synth"
        summary = make_assets(folder, count=synth.count, seed=synth.seed, formats=tuple(synth.formats),
                              plants=dict(synth.plants), config=config, quiet=quiet)
        say(f"synth: {summary['written']} assets in {folder}")
        ingest([str(folder)], synth.source, synth.license)
    for entry in config.sources.ingest:
        ingest([entry.path], entry.source, entry.license)
    for stage in (ExtractStage(), MeasureStage(), FilterStage(), ShardStage()):
        done(run_stage(stage, run, config, force=force, quiet=quiet))
    validation = validate_shards(run.shards)
    say(f"validate: {validation['shards']} shards, {validation['rows']} rows: "
        f"{'ok' if validation['ok'] else 'NOT OK: ' + '; '.join(validation['errors'][:5])}")
    report = write_report(run)
    summary = {"stages": stages, "validate": validation, "report": str(report)}
    if config.export.format:
        summary["export"] = export_dataset(run, config, say)
    if config.train.steps:
        summary["train"] = train_and_evaluate(run, config, say, quiet=quiet)
    status = run_status(run)
    say("")
    say(format_status(status))
    say(f"\noutputs: shards {run.shards} (index.json), report {report}, records under {Path(run.root) / 'stages'}")
    return {**summary, "status": status}


def fetch_sources(run: RunDir, config: Config, force: bool = False, quiet: bool = False,
                  downloader_bars: bool = False):
    """The fetch stage as recipes and the `fetch` command run it: with `[fetch] mirror`, through a
    local mirror of that folder (the mirror is a test fixture: the product's fetch never imports it)."""
    from anymate_data.stages.fetch import run_fetch

    return run_fetch(run, config, force=force, quiet=quiet, downloader_bars=downloader_bars, resolve=mirror_options)


@contextlib.contextmanager
def mirror_options(run: RunDir, options: FetchSection) -> Iterator[FetchSection]:
    """With `mirror` set: build a local mirror of that folder in the run, serve it, point fetch at it."""
    if not options.mirror:
        yield options
        return
    from anymate_data.testing.mirror import mirror_from_folder

    mirror = mirror_from_folder(Path(options.mirror), run.root / "inputs" / "mirror")
    with mirror.serve() as server:
        yield dataclasses.replace(options, **mirror.fetch_options(server))


def export_dataset(run: RunDir, config: Config, say=print) -> dict:
    """The recipe's `[export]`: the shards in another dataset's format; its result. It needs no extra
    (the Anymate files are written without torch), so a failure is the run's, not a skip."""
    from anymate_data.errors import UserError
    from anymate_data.export import FORMATS, export_run

    if config.export.format not in FORMATS:
        raise UserError(f"[export] format must be one of {', '.join(FORMATS)} (or empty); got {config.export.format!r}")
    result = export_run(run.root, run.root / config.export.out / config.export.format, config.export.format)
    say(result.line())
    return dataclasses.asdict(result)


def train_and_evaluate(run: RunDir, config: Config, say=print, quiet: bool = False) -> dict:
    """A short run of the reference trainer on the shards into RUN/model, scored next to the
    baselines (with its progress bar unless ``quiet``), then the report again, now with the model's
    metrics and loss curve; the trainer's summary, or why it was skipped."""
    from anymate_data.errors import UserError
    from anymate_data.report.stats import write_report
    from anymate_data.train import require_torch

    try:
        require_torch()
    except UserError as exc:  # torch is an extra: without it the data pipeline is still complete
        say(f"train: skipped ({exc})")
        return {"skipped": str(exc)}
    from anymate_data.train.evaluation import format_evaluation
    from anymate_data.train.trainer import train

    summary = train(run.shards, run.model, steps=config.train.steps, seed=config.train.seed,
                    holdout_fraction=config.train.holdout_fraction, progress=not quiet)
    say(f"train: {summary['steps']} steps, {summary['parameters']:,} parameters, checkpoint {summary['checkpoint']}")
    if summary["metrics"]:
        say(format_evaluation(summary["metrics"]))
    write_report(run)
    return summary
