"""`run`: every stage of a recipe in order, resuming where an earlier run stopped.

Sources first (synthesized assets, local folders, later Objaverse-XL), then extract; the stages that
are not built yet are named and skipped, so the recipe grows with the pipeline.
"""

from __future__ import annotations

from pathlib import Path

from anymate_data.config import Config
from anymate_data.pipeline import run_stage
from anymate_data.run.layout import RunDir
from anymate_data.status import format_status, run_status

NOT_BUILT_YET = ("fetch", "filter", "shard", "validate", "stats", "train")


def run_all(run: RunDir, config: Config, force: bool = False, quiet: bool = False, say=print) -> None:
    from anymate_data.stages.extract import ExtractStage
    from anymate_data.stages.ingest import IngestStage

    synth = config.sources.synth
    if synth.count:
        from anymate_data.synth.make import make_assets

        folder = run.root / "inputs" / "synth"
        summary = make_assets(folder, count=synth.count, seed=synth.seed, formats=tuple(synth.formats),
                              plants=dict(synth.plants), workers=config.run.workers, quiet=quiet)
        say(f"synth: {summary['written']} assets in {folder}")
        result = run_stage(IngestStage([str(folder)], synth.source, synth.license), run, config, quiet=quiet)
        say(result.line())
    for entry in config.sources.ingest:
        stage = IngestStage([entry.path], entry.source, entry.license)
        say(run_stage(stage, run, config, quiet=quiet).line())
    result = run_stage(ExtractStage(), run, config, force=force, quiet=quiet)
    say(result.line())
    for name in NOT_BUILT_YET:
        say(f"{name}: not built yet, skipped")
    say("")
    say(format_status(run_status(run)))
    say(f"\noutputs: records under {Path(run.root) / 'stages'}, rig records under "
        f"{run.stage_dir('extract') / 'outputs'}; `anymate-data status {run.root} --json` for the counts")
