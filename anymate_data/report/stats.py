"""stats: an HTML report of a run with PNG plots, written to RUN/report/.

- the funnel: assets per stage (ok / dropped / failed) and the drop and failure reasons;
- vertex-count and bone-count histograms (the paper's Fig. 2): the measured assets, the kept ones,
  and the filter's bounds;
- split sizes, and the mix of sources and file types;
- when the run trained (RUN/model, `run` with `[train] steps`): the model's metrics next to the
  baselines', and its loss curve;
- a grid of previews (`choose_previews`: each source and split in turn, and one asset's keyframe
  poses): a sample's points colored by dominant bone with the skeleton drawn over them.
"""

from __future__ import annotations

import csv
import html
import json
import shutil
from collections import Counter
from pathlib import Path

import numpy as np

from anymate_data.run.atomic import atomic_path, atomic_write_text
from anymate_data.run.engine import STAGE_ORDER, read_stage_records, stage_options
from anymate_data.run.layout import RunDir
from anymate_data.run.provenance import provenance_by_asset
from anymate_data.status import run_status

PREVIEWS = 12
#: Digits of an asset id shown in the report (as `ls` shows them); the full id is in a tooltip.
SHORT_ID = 12
MEASURED, KEPT, BOUND = "#c9c9c9", "#4a78b5", "#c0504d"
ACTION_CHARS = 26  # of an action's name in a preview caption (a panel is 3 inches wide)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # no display, and never a GUI backend in workers
    import matplotlib.pyplot as plt

    return plt


def _integer_ticks(axis) -> None:
    """Counts of assets are whole numbers: no 2.5 on their axis."""
    from matplotlib.ticker import MaxNLocator

    axis.set_major_locator(MaxNLocator(integer=True))


def _save(fig, path: Path) -> str:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    _pyplot().close(fig)
    return path.name


def caption(key: str) -> str:
    """A figure's key as words: ``file_types`` -> ``File types``."""
    return key.replace("_", " ").capitalize()


# Each plot returns its matplotlib figure; `write_report` saves it (and the tests read it).

def funnel_plot(status: dict):
    plt = _pyplot()
    stages = [s for s in STAGE_ORDER if sum(status["stages"][s][k] for k in ("ok", "dropped", "failed"))]
    fig, ax = plt.subplots(figsize=(7, 3))
    left = np.zeros(len(stages))
    for key, color in (("ok", "#4c9a5b"), ("dropped", "#d9a441"), ("failed", "#c0504d")):
        values = np.array([status["stages"][s][key] for s in stages])
        ax.barh(stages, values, left=left, color=color, label=key)
        left += values
    for row, total in enumerate(left):  # each stage's total at the end of its bar
        ax.text(total, row, f" {int(total)}", va="center", fontsize=8)
    ax.set_xlim(0, max(left.max(initial=0), 1) * 1.08)
    ax.invert_yaxis()
    ax.set_xlabel("assets")
    _integer_ticks(ax.xaxis)
    # Outside the axes: inside, it covers the ends of the longest bars.
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1), fontsize=8, frameon=False)
    ax.set_title("assets per stage")
    return fig


def histogram_plot(measured: list[int], kept: list[int], bounds: tuple[int, int] | None, title: str,
                   xlabel: str, log: bool = False):
    """The measured assets (grey) with the kept ones over them (blue): the grey that shows is what the
    filter dropped. ``bounds`` (dashed) are the filter's strict count bounds: kept is lower < x < upper."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(4.5, 3))
    values = measured or kept
    if values:
        ends = [min(values), max(values), *(bounds or ())]
        low, high = min(ends), max(ends)
        if log:
            bins = np.geomspace(max(1, low) / 1.15, high * 1.15, 31)
            ax.set_xscale("log")
        else:  # whole-number bins, a bar per value where the range allows
            width = max(1, int(np.ceil((high - low + 1) / 40)))
            bins = np.arange(low - 1, high + width + 1, width) - 0.5
        if measured:
            ax.hist(measured, bins=bins, color=MEASURED, label=f"measured ({len(measured)})")
        ax.hist(kept, bins=bins, color=KEPT, label=f"kept ({len(kept)})")
        if bounds:
            for bound in bounds:
                ax.axvline(bound, color=BOUND, linestyle="--", linewidth=1)
            ax.plot([], [], color=BOUND, linestyle="--", linewidth=1,
                    label=f"kept: {bounds[0]:,} < {xlabel} < {bounds[1]:,}")
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=3, fontsize=7, frameon=False)
    else:
        ax.text(0.5, 0.5, "no assets", ha="center", va="center", transform=ax.transAxes)
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("assets")
    _integer_ticks(ax.yaxis)
    return fig


def bar_plot(counts: dict[str, int], title: str):
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(4.5, 3))
    names = sorted(counts, key=lambda k: -counts[k])
    bars = ax.bar(names, [counts[n] for n in names], color="#7a6bb0")
    ax.bar_label(bars, fontsize=8)
    ax.set_title(title)
    ax.set_ylabel("assets")
    ax.margins(y=0.12)  # room for the count over the highest bar
    _integer_ticks(ax.yaxis)
    ax.tick_params(axis="x", rotation=30, labelsize=8)
    return fig


def preview_caption(sample: dict) -> str:
    """Which asset, split, source and pose a preview shows: two poses of one asset never read the same."""
    if sample["pose"] == "keyframe":
        action = str(sample["pose_action"])
        if len(action) > ACTION_CHARS:  # keep the end: glTF and FBX names run "Armature|...|Walking"
            action = "\u2026" + action[-(ACTION_CHARS - 1):]
        pose = f"{action}, frame {sample['pose_frame']:g}"
    else:
        pose = "rest pose"
    bones = sample["num_bones"] - sample["bones_added"]  # the file's own, which the filter counted
    added = f" + {sample['bones_added']} added" if sample["bones_added"] else ""
    return (f"{sample['asset_id'][:SHORT_ID]} ({sample['split']}, {sample['source']})\n"
            f"{pose}\n{bones} bones{added}")


KEYFRAME_PREVIEWS = 2  # of one training asset: what keyframe augmentation adds


def _round_robin(groups) -> list:
    """One item of each group in turn until every group is used up."""
    queues = [list(group) for group in groups]
    taken = []
    while any(queues):
        taken.extend(queue.pop(0) for queue in queues if queue)
    return taken


def choose_previews(rows: list[dict], count: int = PREVIEWS) -> list[str]:
    """Which samples to preview (sample ids, from rows of sample_id, asset_id, source, split, pose):
    rest poses taken from each source in turn, and from each split in turn within a source, so that
    a few real assets show beside many synthetic ones; then keyframe poses of the first training
    asset shown that has them."""
    by_source: dict[str, dict[str, list[dict]]] = {}
    for row in rows:
        if row["pose"] == "rest":
            by_source.setdefault(row["source"] or "?", {}).setdefault(row["split"], []).append(row)
    per_source = [_round_robin(by_split[split] for split in sorted(by_split, reverse=True))  # train first
                  for _, by_split in sorted(by_source.items())]
    has_keyframes = any(row["pose"] == "keyframe" for row in rows)
    chosen = _round_robin(per_source)[:count - KEYFRAME_PREVIEWS if has_keyframes else count]
    shown_in_train = [row["asset_id"] for row in chosen if row["split"] == "train"]
    posed = {}
    for row in rows:
        if row["pose"] == "keyframe" and row["asset_id"] in shown_in_train:
            posed.setdefault(row["asset_id"], []).append(row)
    first = next((asset for asset in shown_in_train if asset in posed), None)
    extra = posed[first][:KEYFRAME_PREVIEWS] if first else []
    return [row["sample_id"] for row in chosen + extra]


def preview_samples(shards_dir: Path, count: int = PREVIEWS) -> list[dict]:
    """The samples `choose_previews` picks, in its order: one pass over five small columns of the
    sample shards, then the chosen rows from the shards that hold them."""
    from anymate_data.shards.reader import iter_rows, samples_by_id, shard_files

    rows, file_of = [], {}
    for path in shard_files(shards_dir, "samples"):
        for row in iter_rows([path], ["sample_id", "asset_id", "source", "split", "pose"]):
            rows.append(row)
            file_of[row["sample_id"]] = path
    wanted = choose_previews(rows, count)
    found = samples_by_id(list(dict.fromkeys(file_of[sample_id] for sample_id in wanted)), wanted)
    return [found[sample_id] for sample_id in wanted]


def preview_plot(samples: list[dict]):
    """Points colored by dominant bone, skeleton over them; front view (x, y)."""
    plt = _pyplot()
    columns = 4
    rows = max(1, int(np.ceil(len(samples) / columns)))
    fig, axes = plt.subplots(rows, columns, figsize=(3 * columns, 3 * rows), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, sample in zip(axes.flat, samples):
        # View along the axis of least extent, so a character faces the reader whatever its up axis.
        extent = np.ptp(sample["points"], axis=0)
        view = np.sort(np.argsort(extent)[1:])
        points, joints = sample["points"][:, view], sample["joints"][:, view]
        dominant = sample["weights"].argmax(axis=1)
        ax.scatter(points[:, 0], points[:, 1], c=dominant, cmap="tab20", s=0.5, linewidths=0)
        connectivity = sample["connectivity"]
        for j, head in enumerate(connectivity):
            if head != j:
                ax.plot(*zip(joints[head], joints[j]), color="black", linewidth=1)
        ax.scatter(joints[:, 0], joints[:, 1], color="red", s=4, zorder=3)
        ax.set_aspect("equal")
        ax.set_title(preview_caption(sample), fontsize=8)
    return fig


def write_report(run: RunDir) -> Path:
    """Write RUN/report/index.html with its PNGs; returns the HTML path."""
    run.require()
    out = run.report
    out.mkdir(parents=True, exist_ok=True)
    status = run_status(run)
    # Vertex and bone counts: measure's own details, filter's `measured`, extract's `counts`.
    kept_records = [r for r in read_stage_records(run, "filter") if r.status == "ok"]
    extracted = [r for r in read_stage_records(run, "extract") if r.status == "ok"]
    kept = [r.details.get("measured", {}) for r in kept_records]
    measured = ([r.details for r in read_stage_records(run, "measure") if r.status == "ok"]
                or [r.details.get("counts", {}) for r in extracted])  # before measure: what extract counted
    filter_options = stage_options(run, "filter")
    origin = provenance_by_asset(run)
    provenance = [origin.get(r.asset_id) for r in (kept_records or extracted)]
    figures = {"funnel": funnel_plot(status)}
    for key, log in (("vertices", True), ("bones", False)):
        figures[key] = histogram_plot([int(c.get(key, 0)) for c in measured], [int(c.get(key, 0)) for c in kept],
                                      count_bounds(filter_options, key), f"{key} per asset", key, log=log)
    figures["splits"] = bar_plot(dict(status["splits"]), "splits")
    figures["sources"] = bar_plot(dict(Counter(getattr(p, "source", None) or "?" for p in provenance)), "sources")
    figures["file_types"] = bar_plot(dict(Counter(getattr(p, "file_type", None) or "?" for p in provenance)),
                                     "file types")
    samples = preview_samples(run.shards) if (run.shards / "index.json").is_file() else []
    if samples:
        figures["previews"] = preview_plot(samples)
    images = {key: _save(figure, out / f"{key}.png") for key, figure in figures.items()}
    training = read_training(run, out)
    html_path = out / "index.html"
    atomic_write_text(html_path, render_html(run, status, images, training, filter_options))
    return html_path


def count_bounds(filter_options: dict, key: str) -> tuple[int, int] | None:
    """The filter's strict bounds on ``key`` (vertices or bones) as it ran; None before it ran."""
    if f"min_{key}" not in filter_options:
        return None
    return filter_options[f"min_{key}"], filter_options[f"max_{key}"]


def read_training(run: RunDir, out: Path) -> dict | None:
    """What RUN/model says about the run's training, or None when it did not train: its metrics
    (`evaluate`'s result, when it was evaluated), steps and losses, and its loss curve, copied into
    the report so that the report folder stands alone."""
    model = run.model
    if not (model / "losses.csv").is_file():
        return None
    with open(model / "losses.csv", newline="") as handle:
        history = list(csv.DictReader(handle))
    training = {"steps": len(history), "metrics": None, "loss_curve": None,
                "final_loss": float(history[-1]["loss"]) if history else None,
                "step_seconds": float(np.median([float(h["compute_seconds"]) + float(h["data_seconds"])
                                                 for h in history])) if history else None}
    if (model / "metrics.json").is_file():
        training["metrics"] = json.loads((model / "metrics.json").read_text())
    if (model / "loss_curve.png").is_file():
        with atomic_path(out / "loss_curve.png") as tmp:
            shutil.copyfile(model / "loss_curve.png", tmp)
        training["loss_curve"] = "loss_curve.png"
    return training


def _figure(key: str, name: str) -> str:
    return (f'<figure><img src="{html.escape(name)}" alt="{html.escape(caption(key))}">'
            f"<figcaption>{html.escape(caption(key))}</figcaption></figure>")


def metrics_table(metrics: dict) -> str:
    """The model's metrics next to the baselines'; the best value of each row in bold."""
    from anymate_data.train.metrics import LOWER_IS_BETTER, comparison_rows

    scorers, rows = comparison_rows(metrics)
    head = "".join(f"<th>{html.escape(caption(name))}</th>" for name in scorers)
    body = []
    for key, values in rows:
        present = [v for v in values if v is not None]
        best = (min if key in LOWER_IS_BETTER else max)(present) if len(present) > 1 else None
        cells = "".join("<td>-</td>" if v is None else
                        f"<td><b>{v:.4f}</b></td>" if v == best else f"<td>{v:.4f}</td>" for v in values)
        direction = "lower is better" if key in LOWER_IS_BETTER else "higher is better"
        body.append(f'<tr><td title="{direction}">{html.escape(key)}</td>{cells}</tr>')
    eval_set = metrics["eval_set"]
    return (f"<p>Evaluated on the {html.escape(eval_set['name'])} set ({eval_set['samples']} samples of "
            f"{eval_set['assets']} assets), {html.escape(metrics.get('convention', 'paper'))} convention; "
            f"best of each row in bold.</p>"
            f'<table class="num"><tr><th>metric</th>{head}</tr>{"".join(body)}</table>')


def training_section(training: dict | None) -> str:
    if training is None:
        return ""
    parts = [f"<h2>Model</h2><p>{training['steps']} training steps"
             + (f", final loss {training['final_loss']:.4f}, {training['step_seconds']:.2f} s per step (median)"
                if training["steps"] else "") + ".</p>"]
    parts.append(metrics_table(training["metrics"]) if training["metrics"] else "<p>Not evaluated.</p>")
    if training["loss_curve"]:
        parts.append(_figure("training_loss", training["loss_curve"]))
    return "".join(parts)


def render_html(run: RunDir, status: dict, images: dict[str, str], training: dict | None = None,
                filter_options: dict | None = None) -> str:
    rows = []
    for stage, counts in status["stages"].items():
        reasons = ", ".join(f"{html.escape(k)}: {v}"
                            for k, v in sorted(counts["reasons"].items(), key=lambda kv: -kv[1]))
        rows.append(f"<tr><td>{stage}</td><td>{counts['ok']}</td><td>{counts['dropped']}</td>"
                    f"<td>{counts['failed']}</td><td>{reasons}</td></tr>")
    fid = status["fidelity"]
    fidelity = (f"{fid['checked']} animated assets checked; LBS error p50 {fid['lbs_error_p50']:.2e}, "
                f"p99 {fid['lbs_error_p99']:.2e}, max {fid['lbs_error_max']:.2e} of the bbox diagonal"
                if fid["checked"] else "no animated asset checked")
    figures = {key: _figure(key, name) for key, name in images.items()}
    counts = "".join(figures.get(k, "") for k in ("vertices", "bones"))
    mix = "".join(figures.get(k, "") for k in ("splits", "sources", "file_types"))
    previews = f"<h2>Previews</h2>{figures['previews']}" if "previews" in figures else ""
    bounds = [f"{b[0]:,} &lt; {key} &lt; {b[1]:,}" for key in ("vertices", "bones")
              if (b := count_bounds(filter_options or {}, key))]
    bounds_text = f" (kept: {' and '.join(bounds)})" if bounds else ""
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>anymate-data report: {html.escape(str(run.root))}</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1200px}} table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:4px 8px;font-size:14px}} table.num td:not(:first-child){{text-align:right}}
figure{{display:inline-block;margin:8px;vertical-align:top}} figcaption{{text-align:center;color:#444}}
img{{max-width:100%}}</style></head><body>
<h1>anymate-data report</h1><p>run <code>{html.escape(str(run.root))}</code></p>
<h2>Funnel</h2><table><tr><th>stage</th><th>ok</th><th>dropped</th><th>failed</th><th>reasons</th></tr>
{''.join(rows)}</table>
<p>Splits: train {status['splits']['train']}, test {status['splits']['test']}, small {status['splits']['small']}.
Fidelity: {fidelity}.</p>
{figures['funnel']}
<h2>Vertices and bones</h2><p>Grey: every measured asset; blue: the assets the filter kept; dashed: the
filter's count bounds{bounds_text}.</p>{counts}
<h2>Splits, sources and file types</h2><p>Of the kept assets (before filter runs: the extracted ones).</p>{mix}
{training_section(training)}
{previews}
</body></html>
"""
