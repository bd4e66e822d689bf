"""On synth output with planted cases, through the real stages (synth -> ingest -> extract -> filter):
every planted case is caught with the right reason, and no clean asset is dropped."""

import json

import pytest

from anymate_data.run.layout import RunDir
from anymate_data.run.engine import read_stage_records
from conftest import cli

pytestmark = [pytest.mark.blender, pytest.mark.slow]

PLANTS = {"too_few_bones": 2, "too_many_bones": 1, "skeleton_outside": 2, "duplicate_skeleton": 2,
          "unweighted_vertices": 2}


@pytest.fixture(scope="module")
def decided(tmp_path_factory):
    root = tmp_path_factory.mktemp("plants")
    plant_args = [a for name, n in PLANTS.items() for a in ("--plant", f"{name}={n}")]
    cli("synth", str(root / "assets"), "--count", "24", "--seed", "7", *plant_args)
    run = root / "run"
    cli("ingest", str(run), str(root / "assets"), "--source", "synth")
    cli("extract", str(run))
    cli("filter", str(run))
    manifest = json.loads((root / "assets" / "synth_manifest.json").read_text())
    return RunDir(run), manifest


def test_every_plant_is_caught_and_no_clean_asset_dropped(decided):
    run, manifest = decided
    assert not manifest["failed"]
    file_of = {r.asset_id: r.details["file"] for r in read_stage_records(run, "ingest")}
    id_of = {name: asset_id for asset_id, name in file_of.items()}
    extracted = {file_of[r.asset_id]: r for r in read_stage_records(run, "extract")}
    decision = {file_of[r.asset_id]: r for r in read_stage_records(run, "filter")}
    planted = {n: 0 for n in PLANTS}
    for entry in manifest["assets"]:
        (name,) = entry["files"]
        assert extracted[name].status == "ok", (name, extracted[name].reason, extracted[name].error)
        record = decision[name]
        plant = entry["plant"]
        if plant is None:
            # a clean asset survives, unless it is the later-id half of a planted duplicate pair
            twin = next((e for e in manifest["assets"] if e["duplicate_of"] == entry["name"]), None)
            if twin is None or record.status == "ok":
                assert record.status == "ok", (name, record.reason, record.details.get("value"))
                continue
            (twin_file,) = twin["files"]
            assert record.reason == "duplicate" and record.details["duplicate_of"] == id_of[twin_file]
            assert id_of[twin_file] < id_of[name]
            continue
        planted[plant] += 1
        if plant == "duplicate_skeleton":
            source = next(e for e in manifest["assets"] if e["name"] == entry["duplicate_of"])
            (source_file,) = source["files"]
            pair = sorted([id_of[name], id_of[source_file]])
            dropped = decision[file_of[pair[1]]]
            assert dropped.status == "dropped" and dropped.reason == "duplicate", name
            assert dropped.details["duplicate_of"] == pair[0], name
            assert decision[file_of[pair[0]]].status == "ok"
        else:
            assert record.status == "dropped" and record.reason == plant, (name, record.reason)
    assert planted == PLANTS
