"""filter on the 19 real assets: every decision, with the measured value behind it.

Vertex and bone counts are after pruning unweighted bones (Blender-made FBX lose their `*_end` leaves
that way). The three COLLADA conformance tubes are thick-walled pipes whose joints run through the
hollow: the generalized winding number is 0 at every joint, so their skeletons are genuinely outside.
"""

import json

import pytest

from anymate_data.run.layout import RunDir
from anymate_data.run.engine import read_stage_records
from conftest import cli

pytestmark = [pytest.mark.blender, pytest.mark.slow]

# file: (status, reason, vertices, bones, outside ratio, unweighted fraction)
EXPECTED = {
    "03_skinned_cylinder.gltf": ("dropped", "too_few_bones", 750, 4, 0.031, 0.0),
    "assimp_huesitos.fbx": ("dropped", "too_few_vertices", 62, 8, 0.016, 0.0),
    "assimp_library_animation_clips.dae": ("dropped", "too_few_vertices", 72, 4, 0.031, 0.0),
    "chinedufn_leg_with_control_bones.dae": ("dropped", "too_few_vertices", 28, 4, 0.031, 0.0),
    "collada_cts_skin_4_influence.dae": ("dropped", "too_few_bones", 1000, 4, 1.0, 0.0),
    "collada_cts_skin_joints.dae": ("dropped", "too_few_bones", 1000, 5, 1.0, 0.0),
    "collada_cts_skin_long_tube.dae": ("dropped", "skeleton_outside", 8400, 15, 1.0, 0.0),
    "godot_mannequiny.glb": ("ok", None, 12597, 45, 0.002, 0.0),
    "kenney_character_maya7700.fbx": ("ok", None, 804, 32, 0.0, 0.0),
    "khronos_CesiumMan.glb": ("ok", None, 3273, 19, 0.0, 0.0),
    "khronos_Fox.glb": ("ok", None, 1728, 22, 0.0, 0.0),
    "manny_med_mod.gltf": ("ok", None, 6578, 20, 0.010, 0.0),
    "quaternius_Cat.fbx": ("ok", None, 406, 20, 0.005, 0.0),
    "quaternius_Dragon.fbx": ("ok", None, 678, 27, 0.037, 0.0),
    "quaternius_Horse.glb": ("ok", None, 4400, 45, 0.0, 0.0),
    "quaternius_KnightCharacter.fbx": ("ok", None, 480, 28, 0.0, 0.0),
    "quaternius_Pistol.fbx": ("dropped", "too_few_bones", 764, 4, 0.018, 0.0),
    "quaternius_Spider.glb": ("ok", None, 5461, 35, 0.318, 0.0),
    "roth2_v2_Body.dae": ("ok", None, 9600, 30, 0.271, 0.0),
}


@pytest.fixture(scope="module")
def filtered(real_assets, tmp_path_factory):
    run = tmp_path_factory.mktemp("real") / "run"
    cli("ingest", str(run), str(real_assets), "--source", "real")
    cli("extract", str(run))
    cli("filter", str(run))
    return RunDir(run)


def test_every_real_asset_is_decided_as_measured(filtered):
    names = {r.asset_id: r.details["file"] for r in read_stage_records(filtered, "ingest")}
    decisions = {names[r.asset_id]: r for r in read_stage_records(filtered, "filter")}
    assert sorted(decisions) == sorted(EXPECTED)
    for name, (status, reason, vertices, bones, outside, unweighted) in EXPECTED.items():
        record = decisions[name]
        measured = record.details["measured"]
        assert (record.status, record.reason) == (status, reason), name
        assert measured["vertices"] == vertices and measured["bones"] == bones, name
        assert measured["outside_ratio"] == pytest.approx(outside, abs=0.01), name
        assert measured["unweighted_fraction"] == pytest.approx(unweighted, abs=1e-6), name
        if reason in ("too_few_vertices",):
            assert record.details["value"] == vertices and record.details["threshold"] == 128
        if reason == "too_few_bones":
            assert record.details["value"] == bones and record.details["threshold"] == 8
        if reason == "skeleton_outside":
            assert record.details["value"] > 0.7


def test_kept_real_assets_get_a_split_and_no_duplicates(filtered):
    kept = [r for r in read_stage_records(filtered, "filter") if r.status == "ok"]
    assert len(kept) == 11
    assert all(r.details["split"] in ("train", "test") for r in kept)
    assert not any(r.details["duplicate_of"] for r in read_stage_records(filtered, "filter"))


@pytest.fixture(scope="module")
def sharded(filtered):
    cli("shard", str(filtered.root))
    return filtered


def test_real_shards_validate(sharded):
    from anymate_data.shards.validate import validate_shards

    result = validate_shards(sharded.root)
    assert result["ok"], result["errors"]


def test_tail_repair_on_real_skeletons(sharded):
    """Every rest sample: one-child bones end at their child's head, tails are unique and non-zero."""
    import numpy as np

    from anymate_data.shards.reader import iter_samples

    rest = [s for s in iter_samples(sharded.shards) if s["pose"] == "rest"]
    assert len(rest) == 11
    for s in rest:
        heads, tails, parents = s["bone_heads"], s["bone_tails"], s["bone_parents"]
        assert np.all(np.linalg.norm(tails - heads, axis=1) > 0), s["asset_id"]
        tail_joints = s["bone_joints"][:, 1]
        assert len(set(tail_joints.tolist())) == len(tail_joints), "a joint is the tail of two bones"
        children = {b: np.flatnonzero(parents == b) for b in range(len(parents))}
        for b, kids in children.items():
            distinct = {tuple(np.round(heads[k], 4)) for k in kids if not np.allclose(heads[k], heads[b], atol=1e-5)}
            if len(distinct) == 1:
                np.testing.assert_allclose(tails[b], np.array(next(iter(distinct))), atol=1e-4)


def test_keyframe_augmentation_on_real_assets(sharded):
    """Animated training assets get 1 to 3 distinct poses; static-rigged and test assets none."""
    from collections import defaultdict

    from anymate_data.rig import read_rig
    from anymate_data.shards.reader import iter_samples

    poses = defaultdict(list)
    split = {}
    for s in iter_samples(sharded.shards, dense=False):
        split[s["asset_id"]] = s["split"]
        if s["pose"] == "keyframe":
            poses[s["asset_id"]].append(s)
    kept = {r.asset_id for r in read_stage_records(sharded, "filter") if r.status == "ok"}
    rigs = {r.asset_id: r.output for r in read_stage_records(sharded, "extract")}  # filter writes no file
    for asset_id in kept:
        rig = read_rig(sharded.absolute(rigs[asset_id]))
        if split[asset_id] == "test" or rig.n_poses == 0:
            assert not poses[asset_id]
        else:
            assert 1 <= len(poses[asset_id]) <= 3, asset_id
            frames = {(p["pose_action"], p["pose_frame"]) for p in poses[asset_id]}
            assert len(frames) == len(poses[asset_id])


def test_a_run_over_the_broken_files_completes_with_a_reason_for_each(broken_assets, tmp_path):
    """ingest + extract over every bad input: exit 0, one non-ok record per file with a specific
    reason (but for the rig whose only fault is a texture naming /etc/passwd: that texture is stripped),
    and not one byte of /etc/passwd anywhere in the run."""
    run = RunDir(tmp_path / "run")
    cli("ingest", str(run.root), str(broken_assets), "--source", "broken")
    cli("extract", str(run.root), "--timeout", "60")
    files = sorted(p.name for p in broken_assets.iterdir() if p.suffix.lower() in (".fbx", ".glb", ".gltf", ".dae"))
    ingest = {r.details["file"]: r for r in read_stage_records(run, "ingest")}
    extract = {r.asset_id: r for r in read_stage_records(run, "extract")}
    outcome = {}
    for record in read_stage_records(run, "ingest"):
        final = record if record.status != "ok" else extract[record.asset_id]
        name = record.details["file"]  # failed registrations name their file too
        outcome[name] = (final.status, final.reason)
    assert len(ingest) == len(files) and sorted(outcome) == files
    stripped = "external_image_uri_etc_passwd.glb"
    assert outcome.pop(stripped) == ("ok", None)
    assert "texture_references_stripped" in extract[ingest[stripped].asset_id].details["warnings"]
    for name, (status, reason) in outcome.items():
        assert status in ("dropped", "failed"), name
        assert reason and reason != "internal_error" and not reason.startswith("internal_error"), (name, reason)
    secret = open("/etc/passwd", "rb").read()[:24]
    for path in run.root.rglob("*"):
        if path.is_file():
            assert secret not in path.read_bytes(), path


def test_run_json_and_stage_json_name_the_blender_that_extracted(filtered):
    import bpy  # the version the workers run is this interpreter's bpy

    expected = bpy.app.version_string
    run_meta = json.loads(filtered.run_json.read_text())
    stage_meta = json.loads(filtered.stage_json("extract").read_text())
    assert run_meta["versions"]["blender"] == expected
    assert stage_meta["versions"]["blender"] == expected and stage_meta["versions"]["anymate_data"]
    assert "blender" not in json.loads(filtered.stage_json("filter").read_text())["versions"]
