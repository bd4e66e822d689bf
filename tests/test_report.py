"""The stats report as a reader sees it: plots whose legends cover no data, histograms with the
filter's bounds and the assets before and after filtering, whole-number count axes, captions in
words that tell previews apart, reason codes without ids, and the model's metrics once the run trained."""

import re
import shutil

import numpy as np
import pytest

from anymate_data.report.stats import (
    bar_plot,
    choose_previews,
    funnel_plot,
    histogram_plot,
    preview_caption,
    write_report,
)
from anymate_data.run.layout import RunDir
from test_pipeline_arrays import config, run_all


@pytest.fixture(scope="module")
def planted(tmp_path_factory):
    run, _ = run_all(tmp_path_factory.mktemp("report") / "run", config())
    return run


def drawn(figure):
    figure.canvas.draw()
    return figure.axes[0]


def test_the_funnel_legend_covers_no_bar():
    status = {"stages": {stage: {"ok": 0, "dropped": 0, "failed": 0}
                         for stage in ("fetch", "ingest", "extract", "measure", "filter", "shard")}}
    status["stages"].update({"extract": {"ok": 53, "dropped": 0, "failed": 0},
                             "filter": {"ok": 46, "dropped": 7, "failed": 0},
                             "shard": {"ok": 46, "dropped": 0, "failed": 0}})
    ax = drawn(funnel_plot(status))
    legend = ax.get_legend().get_window_extent()
    bars = [patch.get_window_extent() for patch in ax.patches if patch.get_width() > 0]
    assert len(bars) == 4
    assert not any(legend.overlaps(bar) for bar in bars)
    assert all(bar.x1 < ax.get_window_extent().x1 for bar in bars)  # no bar runs into the frame


def test_histograms_show_the_bounds_and_the_assets_before_and_after_filtering():
    measured, kept = [3, 5, 12, 20, 20, 70], [12, 20, 20]
    ax = drawn(histogram_plot(measured, kept, (8, 64), "bones per asset", "bones"))
    bound_lines = sorted(line.get_xdata()[0] for line in ax.lines if len(line.get_xdata()) == 2)
    assert bound_lines == [8, 64]
    # The two histograms, the kept assets drawn over the measured ones.
    layers = {bars[0].get_label(): sum(bar.get_height() for bar in bars) for bars in ax.containers}
    assert layers == {"measured (6)": 6, "kept (3)": 3}
    labels = [text.get_text() for text in ax.get_legend().get_texts()]
    assert labels == ["measured (6)", "kept (3)", "kept: 8 < bones < 64"]


@pytest.mark.parametrize("figure", [
    lambda: bar_plot({"fbx": 2, "glb": 1}, "file types"),
    lambda: histogram_plot([130, 140, 300], [140, 300], (128, 65535), "vertices per asset", "vertices", log=True),
])
def test_count_axes_have_whole_number_ticks(figure):
    ax = drawn(figure())
    ticks = [t for t in ax.get_yticks() if ax.get_ylim()[0] <= t <= ax.get_ylim()[1]]
    assert len(ticks) >= 2 and all(float(t).is_integer() for t in ticks), ticks


def test_preview_captions_tell_the_split_and_the_pose():
    sample = {"asset_id": "0013af362c28" + "0" * 52, "split": "train", "source": "synth", "num_bones": 52,
              "bones_added": 9, "pose": "keyframe", "pose_action": "rigAction", "pose_frame": np.float32(1.0)}
    first = preview_caption(sample)
    second = preview_caption({**sample, "pose_frame": np.float32(2.0)})
    rest = preview_caption({**sample, "pose": "rest", "pose_action": None, "pose_frame": None})
    assert first == "0013af362c28 (train, synth)\nrigAction, frame 1\n43 bones + 9 added"
    assert len({first, second, rest}) == 3 and "rest pose" in rest


def test_previews_show_every_source_both_splits_and_one_assets_keyframes():
    def row(asset, source, split, pose="rest", k=0):
        return {"sample_id": asset if pose == "rest" else f"{asset}@walk:{k}", "asset_id": asset, "source": source,
                "split": split, "pose": pose}

    rows = [row(f"s{i:02d}", "synth", "test" if i < 9 else "train") for i in range(40)]  # test shards first
    rows += [row(f"s{i:02d}", "synth", "train", "keyframe", k) for i in range(9, 40) for k in (1, 2, 3)]
    rows += [row(f"g{i}", "github", "train") for i in range(3)]
    rows += [row("g1", "github", "train", "keyframe", k) for k in (5, 9)]
    chosen = choose_previews(rows, 12)
    picked = [next(r for r in rows if r["sample_id"] == sample_id) for sample_id in chosen]
    assert len(chosen) == len(set(chosen)) == 12
    assert {r["asset_id"] for r in picked if r["source"] == "github"} == {"g0", "g1", "g2"}
    assert {r["split"] for r in picked if r["source"] == "synth"} == {"train", "test"}
    keyframes = [r for r in picked if r["pose"] == "keyframe"]
    assert len(keyframes) == 2 and len({r["asset_id"] for r in keyframes}) == 1
    assert keyframes[0]["asset_id"] in {r["asset_id"] for r in picked if r["pose"] == "rest"}
    assert choose_previews(rows[:3], 12) == ["s00", "s01", "s02"]


def test_the_report_of_a_run_reads_well(planted):
    text = write_report(planted).read_text()
    captions = re.findall(r"<figcaption>(.*?)</figcaption>", text)
    assert captions == ["Funnel", "Vertices", "Bones", "Splits", "Sources", "File types", "Previews"]
    assert "128 &lt; vertices &lt; 65,535 and 8 &lt; bones &lt; 64" in text
    assert "duplicate: 1" in text  # the duplicate's twin is its record's `duplicate_of`, not the reason's
    assert not re.search(r"[0-9a-f]{64}", text)  # no whole id in the text a reader sees
    assert "<h2>Model</h2>" not in text  # the run did not train


@pytest.mark.torch
def test_a_run_that_trained_reports_the_metrics_and_the_loss_curve(planted, tmp_path, capsys):
    import dataclasses

    from anymate_data.recipe import train_and_evaluate

    root = tmp_path / "run"
    shutil.copytree(planted.root, root)
    run = RunDir(root)
    cfg = config()
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, steps=3))
    said = []
    summary = train_and_evaluate(run, cfg, say=said.append)  # run's training step, not quiet
    assert summary["steps"] == 3 and summary["metrics"]
    assert "train: 100%" in capsys.readouterr().err and said[0].startswith("train: 3 steps")
    text = (run.report / "index.html").read_text()  # the report written after training
    assert "<h2>Model</h2><p>3 training steps" in text
    assert "<th>metric</th><th>Model</th><th>Mean skeleton</th><th>Nearest bone</th><th>Uniform weights</th>" in text
    model_cd = summary["metrics"]["model"]["joint_cd"]
    assert re.search(rf'<td title="lower is better">joint_cd</td><td>(<b>)?{model_cd:.4f}', text)
    assert '<img src="loss_curve.png" alt="Training loss">' in text
    assert (run.report / "loss_curve.png").read_bytes() == (run.model / "loss_curve.png").read_bytes()
