"""measure -> filter -> shard -> validate on rigs built in code (no Blender): planted cases are caught
with the right reason and value, clean assets all survive, shards validate and are deterministic."""

import json

import numpy as np
import pytest

from anymate_data.config import Config
from anymate_data.geometry.poses import normalize_to_unit_box
from anymate_data.geometry.sampling import asset_seed, sample_surface_points
from anymate_data.geometry.skinning import linear_blend_skinning
from anymate_data.run.engine import run_stage
from anymate_data.rig import read_rig
from anymate_data.run.layout import RunDir
from anymate_data.shards.reader import iter_samples
from anymate_data.shards.validate import validate_shards
from anymate_data.shards.writer import ASSET_TABLE_SUFFIX, read_asset_table
from anymate_data.run.engine import read_stage_records
from anymate_data.stages.filter import FilterStage
from anymate_data.stages.measure import MeasureStage
from anymate_data.stages.shard import ShardStage
from pipeline_fixtures import planted_rigs, write_extracted

EXPECTED_DROPS = {
    "too_few_bones": "too_few_bones",
    "too_many_bones": "too_many_bones",
    "skeleton_outside": "skeleton_outside",
    "unweighted_vertices": "unweighted_vertices",
}


def config(points=1024, test_fraction=0.2):
    base = Config()
    return type(base)(run=type(base.run)(workers=1, task_buckets=8),
                      filter=type(base.filter)(test_fraction=test_fraction),
                      shard=type(base.shard)(points=points, rows_per_shard=16))


def run_all(root, cfg):
    run = RunDir(root)
    ids = write_extracted(run, planted_rigs(), config=cfg)
    for stage in (MeasureStage(), FilterStage(), ShardStage()):
        run_stage(stage, run, cfg, quiet=True)
    return run, ids


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    cfg = config()
    run, ids = run_all(tmp_path_factory.mktemp("a") / "run", cfg)
    return run, ids, cfg


def test_every_planted_case_is_dropped_with_its_reason_and_value(built):
    run, ids, cfg = built
    by_name = {name: r for r in read_stage_records(run, "filter") for name, i in ids.items() if i == r.asset_id}
    for name, reason in EXPECTED_DROPS.items():
        assert by_name[name].status == "dropped", name
        assert by_name[name].reason == reason, name
    assert by_name["too_few_bones"].details["value"] == 5
    assert by_name["too_many_bones"].details["value"] == 70
    assert by_name["skeleton_outside"].details["value"] > cfg.filter.max_outside_ratio
    assert by_name["unweighted_vertices"].details["value"] == pytest.approx(1 / 3, abs=0.01)
    pair = sorted([ids["clean_15"], ids["duplicate_skeleton"]])  # same skeleton, different meshes
    records = {r.asset_id: r for r in read_stage_records(run, "filter")}
    assert records[pair[0]].status == "ok"
    assert records[pair[1]].status == "dropped" and records[pair[1]].reason == "duplicate"
    assert records[pair[1]].details["duplicate_of"] == pair[0] and records[pair[1]].details["measure"] == "skeleton"
    assert all(r.details["duplicate_of"] is None for r in records.values() if r.asset_id != pair[1])


def test_each_stage_s_records_hold_its_details_as_typed_columns(built):
    """Each record file's `details` is the stage's Details struct; a stage's `output` is its own."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from anymate_data.run.engine import complete_record_files
    from anymate_data.run.records import details_type

    run, ids, _ = built
    for stage in (MeasureStage(), FilterStage(), ShardStage()):
        for path in complete_record_files(run, stage.name):
            assert pq.read_schema(path).field("details").type == details_type(stage.Details), stage.name
    measure = pq.read_table(complete_record_files(run, "measure")[0])
    assert pc.struct_field(measure["details"], "bones").type == "int64"
    assert pc.struct_field(measure["details"], ["fingerprint", "descriptor"]).type.value_type == "double"
    extract = {r.asset_id: r for r in read_stage_records(run, "extract")}
    for record in read_stage_records(run, "measure") + read_stage_records(run, "filter"):
        assert record.output is None and record.output_hash is None  # they write no per-asset file
    for record in read_stage_records(run, "measure"):
        assert record.input_hash == extract[record.asset_id].output_hash  # the rig it read
    for record in read_stage_records(run, "shard"):
        assert record.output == run.relative(run.output_path("shard", record.asset_id, f".samples{ASSET_TABLE_SUFFIX}"))


@pytest.mark.parametrize("drop", [True, False])
def test_extract_s_lbs_mismatch_drops_the_asset_unless_configured_not_to(tmp_path, drop):
    import dataclasses

    from anymate_data.run.records import details_type

    cfg = config()
    cfg = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, drop_lbs_mismatch=drop))
    run = RunDir(tmp_path / "run")
    ids = write_extracted(run, {name: rig for name, rig in planted_rigs().items() if name.startswith("clean_")},
                          config=cfg, lbs_mismatch=("clean_12",))
    for stage in (MeasureStage(), FilterStage()):
        run_stage(stage, run, cfg, quiet=True)
    records = {r.asset_id: r for r in read_stage_records(run, "filter")}
    flagged = records[ids["clean_12"]]
    assert (flagged.status, flagged.reason) == (("dropped", "lbs_mismatch") if drop else ("ok", None))
    assert all(r.status == "ok" for a, r in records.items() if a != ids["clean_12"])
    # One field, carried one way: extract's record says it, and measure does not relay it.
    assert "lbs_mismatch" not in details_type(MeasureStage.Details).names


def test_no_clean_asset_is_dropped(built):
    run, ids, _ = built
    records = {r.asset_id: r for r in read_stage_records(run, "filter")}
    for name, asset in ids.items():
        if name.startswith("clean_") and not (name == "clean_15" and asset > ids["duplicate_skeleton"]):
            # (clean_15 may be the dropped half of the planted duplicate pair)
            assert records[asset].status == "ok", (name, records[asset].reason)
            assert records[asset].details["measured"]["outside_ratio"] < 0.05


def test_shards_validate_and_hold_every_kept_asset(built):
    run, ids, cfg = built
    result = validate_shards(run.root)
    assert result["ok"], result["errors"]
    kept = {r.asset_id: r.details["split"] for r in read_stage_records(run, "filter") if r.status == "ok"}
    samples = list(iter_samples(run.shards))
    assert {s["asset_id"] for s in samples} == set(kept)
    for s in samples:
        assert s["split"] == kept[s["asset_id"]]
        assert s["points"].shape == (cfg.shard.points, 3)
        np.testing.assert_allclose(s["weights"].sum(axis=1), 1.0, atol=1e-5)
        if s["split"] == "test":
            assert s["pose"] == "rest"  # never augment test assets
    train_assets = {a for a, split in kept.items() if split == "train"}
    posed = [s for s in samples if s["pose"] == "keyframe"]
    assert posed and {s["asset_id"] for s in posed} <= train_assets
    assert all(len([s for s in posed if s["asset_id"] == a]) <= 3 for a in train_assets)


def test_same_inputs_give_identical_shards(built, tmp_path):
    run, _, cfg = built
    again, _ = run_all(tmp_path / "again", cfg)
    index_a = json.loads((run.shards / "index.json").read_text())
    index_b = json.loads((again.shards / "index.json").read_text())
    assert [(e["path"], e["sha256"]) for e in index_a["shards"]] == [(e["path"], e["sha256"]) for e in index_b["shards"]]


def test_status_shows_the_funnel_and_splits(built):
    from anymate_data.status import run_status

    run, ids, _ = built
    status = run_status(run)
    assert status["stages"]["filter"]["dropped"] == 5
    assert status["stages"]["filter"]["reasons"]["too_few_bones"] == 1
    assert status["splits"]["train"] + status["splits"]["test"] == len(ids) - 5


def test_posed_sample_points_are_the_skinned_mesh(built):
    """A posed sample's points lie on the LBS-posed mesh (re-normalized), at the rest sample's faces."""
    run, ids, _ = built
    train = sorted(r.asset_id for r in read_stage_records(run, "filter") if r.details["split"] == "train")
    rows = read_asset_table(run.output_path("shard", train[0], f".samples{ASSET_TABLE_SUFFIX}")).to_pylist()
    rest, posed = rows[0], [r for r in rows if r["pose"] == "keyframe"]
    assert posed, "the chain rigs' bends are far above the pose-variation threshold"
    sample = posed[0]
    rig = read_rig(run.absolute(next(r.output for r in read_stage_records(run, "extract") if r.asset_id == train[0])))
    k = int(np.flatnonzero(rig.pose_frame == sample["pose_frame"])[0])
    posed_vertices = linear_blend_skinning(rig.vertices, rig.weight_indptr, rig.weight_bones, rig.weight_values,
                                           rig.pose_matrices[k])
    # The same seed gives the rest sample's faces and barycentric coordinates; on the posed mesh they
    # must give exactly the stored posed points, after the documented re-normalization.
    rest_sample = sample_surface_points(rig.vertices, rig.faces, rig.weight_indptr, rig.weight_bones,
                                        rig.weight_values, rig.n_bones, count=len(points := np.asarray(
                                            sample["points"]).reshape(-1, 3)), seed=asset_seed(train[0], 0))
    corners = posed_vertices[rig.faces[rest_sample.face_index]]
    expected = np.einsum("ni,nij->nj", rest_sample.barycentric.astype(np.float64), corners)
    center, scale = normalize_to_unit_box(expected)
    np.testing.assert_allclose(points, (expected - center) * scale, atol=1e-5)
    assert np.abs(points).max() == pytest.approx(1.0, abs=1e-5)
    assert not np.allclose(points, np.asarray(rest["points"]).reshape(-1, 3), atol=1e-2)


def test_stats_report_has_every_plot(built):
    from anymate_data.report.stats import write_report

    run, _, _ = built
    html = write_report(run)
    text = html.read_text()
    for name in ("funnel", "vertices", "bones", "splits", "sources", "file_types", "previews"):
        png = html.parent / f"{name}.png"
        assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert f'src="{name}.png"' in text
    assert "too_few_bones: 1" in text


def test_a_fixed_test_list_moves_whole_duplicate_clusters_and_small_marks_sketchfab(tmp_path):
    import dataclasses

    from pipeline_fixtures import asset_id

    rigs = planted_rigs()
    pair = sorted([asset_id("clean_15"), asset_id("duplicate_skeleton")])
    listed = tmp_path / "test_ids.txt"
    listed.write_text(f"# fixed test assets\n{pair[1]}\n{asset_id('clean_10')}\n")  # the dropped twin is listed
    cfg = config()
    cfg = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, test_list=str(listed)))
    run = RunDir(tmp_path / "run")
    ids = write_extracted(run, rigs, source="sketchfab", config=cfg)
    for stage in (MeasureStage(), FilterStage(), ShardStage()):
        run_stage(stage, run, cfg, quiet=True)
    records = {r.asset_id: r for r in read_stage_records(run, "filter")}
    assert records[pair[0]].details["split"] == "test"  # its cluster has a listed member
    # The shards' index names the dropped twin of a test asset, found from its record's duplicate_of.
    assert records[pair[1]].details["duplicate_of"] == pair[0]
    assert json.loads((run.shards / "index.json").read_text())["test_duplicates"] == [pair[1]]
    assert records[ids["clean_10"]].details["split"] == "test"
    kept = [r for r in records.values() if r.status == "ok"]
    assert {r.asset_id for r in kept if r.details["split"] == "test"} == {pair[0], ids["clean_10"]}
    assert all(r.details["small"] == (r.details["split"] == "train") for r in kept)  # every source is sketchfab
