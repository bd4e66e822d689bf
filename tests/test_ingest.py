"""ingest: local files and folders become source assets with sha256 ids, copied into the run."""

import hashlib
import json
import os
from pathlib import Path

import pytest

from anymate_data.config import Config
from anymate_data.run.engine import run_stage
from anymate_data.run.layout import RunDir
from anymate_data.run.engine import read_stage_records
from anymate_data.stages.ingest import IngestStage


def make_library(root):
    (root / "chars").mkdir(parents=True)
    (root / "chars" / "a.fbx").write_bytes(b"fbx-a")
    (root / "chars" / "b.DAE").write_bytes(b"dae-b")
    (root / "chars" / "notes.txt").write_text("not an asset")
    (root / "chars" / ".hidden.glb").write_bytes(b"hidden")
    gltf = {"asset": {"version": "2.0"}, "buffers": [{"uri": "mesh.bin", "byteLength": 4}],
            "images": [{"uri": "tex/skin%20color.png"}]}
    (root / "props").mkdir()
    (root / "props" / "lamp.gltf").write_text(json.dumps(gltf))
    (root / "props" / "mesh.bin").write_bytes(b"\0\0\0\0")
    (root / "props" / "tex").mkdir()
    (root / "props" / "tex" / "skin color.png").write_bytes(b"png")
    return root


def ingest(run, paths, **kw):
    return run_stage(IngestStage([str(p) for p in paths], **kw), run, Config(), quiet=True)


def test_folder_ingest_registers_each_asset_with_its_sidecars(tmp_path):
    library = make_library(tmp_path / "lib")
    run = RunDir(tmp_path / "run")
    result = ingest(run, [library], source="studio", license="CC0-1.0")
    assert result.counts == {"ok": 3}
    records = {r.details["file"]: r for r in read_stage_records(run, "ingest")}
    assert sorted(records) == ["a.fbx", "b.DAE", "lamp.gltf"]
    lamp = records["lamp.gltf"]
    assert lamp.asset_id == hashlib.sha256((library / "props" / "lamp.gltf").read_bytes()).hexdigest()
    assert lamp.details["source"] == "studio" and lamp.details["license"] == "CC0-1.0"
    copied = run.source_dir(lamp.asset_id)
    assert sorted(str(p.relative_to(copied)) for p in copied.rglob("*") if p.is_file()) == [
        "lamp.gltf", "mesh.bin", "tex/skin color.png"]
    assert run.absolute(lamp.output).read_bytes() == (library / "props" / "lamp.gltf").read_bytes()


def test_ingest_is_idempotent_and_accumulates(tmp_path):
    library = make_library(tmp_path / "lib")
    run = RunDir(tmp_path / "run")
    ingest(run, [library / "chars"])
    first = read_stage_records(run, "ingest")
    again = ingest(run, [library / "chars"])
    assert again.tasks_run == 0  # nothing to redo
    ingest(run, [library / "props"])
    ids = [r.asset_id for r in read_stage_records(run, "ingest")]
    assert len(ids) == 3 and {r.asset_id for r in first} <= set(ids)


def test_a_symlink_out_of_the_folder_is_refused_with_a_record(tmp_path):
    library = make_library(tmp_path / "lib")
    secret = tmp_path / "secret.fbx"
    secret.write_bytes(b"outside bytes")
    os.symlink(secret, library / "chars" / "escape.fbx")
    run = RunDir(tmp_path / "run")
    result = ingest(run, [library / "chars"])
    assert result.counts == {"ok": 2, "failed": 1}
    assert result.reasons == {"symlink_rejected": 1}
    copied = b"".join(p.read_bytes() for p in run.sources.rglob("*") if p.is_file())
    assert b"outside bytes" not in copied


def test_a_gltf_naming_a_file_outside_its_folder_is_rejected(tmp_path):
    folder = tmp_path / "lib"
    folder.mkdir()
    (tmp_path / "passwd").write_text("root:x:0:0")
    (folder / "evil.gltf").write_text(json.dumps({"asset": {"version": "2.0"},
                                                  "buffers": [{"uri": "../passwd", "byteLength": 10}]}))
    run = RunDir(tmp_path / "run")
    result = ingest(run, [folder])
    assert result.reasons == {"external_reference_rejected": 1}
    assert not any(b"root:x" in p.read_bytes() for p in run.root.rglob("*") if p.is_file())


def records_by_file(run):
    return {Path(r.details["local_path"]).name: r for r in read_stage_records(run, "ingest")}


@pytest.mark.timeout(60)
def test_symlinks_and_fifos_given_as_arguments_get_true_records_and_are_never_opened(tmp_path):
    untrusted = tmp_path / "untrusted"
    untrusted.mkdir()
    (untrusted / "good.glb").write_bytes(b"glTF-bytes")
    (untrusted / "passwd.glb").symlink_to("/etc/passwd")
    (untrusted / "inside.glb").symlink_to(untrusted / "good.glb")  # even a link that stays inside
    os.mkfifo(untrusted / "pipe.glb")  # opening it would block the run
    run = RunDir(tmp_path / "run")
    result = ingest(run, sorted(untrusted.iterdir()))
    assert result.counts == {"ok": 1, "failed": 3}
    records = records_by_file(run)
    assert records["passwd.glb"].reason == "symlink_rejected" and "/etc/passwd" in records["passwd.glb"].error
    assert records["inside.glb"].reason == "symlink_rejected"
    assert records["pipe.glb"].reason == "not_a_regular_file" and "FIFO" in records["pipe.glb"].error
    assert not any(b"root:x:0:0" in p.read_bytes() for p in run.root.rglob("*") if p.is_file())


@pytest.mark.timeout(60)
def test_a_fifo_inside_a_folder_is_not_a_regular_file(tmp_path):
    folder = tmp_path / "lib"
    folder.mkdir()
    os.mkfifo(folder / "pipe.fbx")
    run = RunDir(tmp_path / "run")
    result = ingest(run, [folder])
    record = records_by_file(run)["pipe.fbx"]
    assert result.reasons == {"not_a_regular_file": 1}
    assert "FIFO" in record.error and "outside" not in record.error


def test_the_size_cap_counts_sidecars_from_their_metadata(tmp_path, monkeypatch):
    folder = tmp_path / "lib"
    folder.mkdir()
    (folder / "tiny.gltf").write_text(json.dumps({"asset": {"version": "2.0"},
                                                  "buffers": [{"uri": "huge.bin", "byteLength": 4}]}))
    with open(folder / "huge.bin", "wb") as handle:  # sparse: 1.5 GiB apparent, almost nothing on disk
        handle.truncate(3 << 29)
    run = RunDir(tmp_path / "run")
    result = ingest(run, [folder])
    assert result.reasons == {"too_large": 1}
    assert "with its sidecars" in read_stage_records(run, "ingest")[0].error
    assert sum(p.stat().st_size for p in run.root.rglob("*") if p.is_file()) < 1 << 20


def test_a_gltf_whose_buffer_is_missing_is_a_missing_sidecar(tmp_path):
    folder = tmp_path / "lib"
    folder.mkdir()
    (folder / "lonely.gltf").write_text(json.dumps({"asset": {"version": "2.0"},
                                                    "buffers": [{"uri": "gone.bin", "byteLength": 4}]}))
    run = RunDir(tmp_path / "run")
    assert ingest(run, [folder]).reasons == {"missing_sidecar": 1}


def test_an_image_outside_the_folder_is_left_behind_and_the_asset_registered(tmp_path):
    folder = tmp_path / "lib"
    folder.mkdir()
    (tmp_path / "passwd").write_text("root:x:0:0")
    (folder / "mesh.bin").write_bytes(b"\0\0\0\0")
    (folder / "textured.gltf").write_text(json.dumps({
        "asset": {"version": "2.0"}, "buffers": [{"uri": "mesh.bin", "byteLength": 4}],
        "images": [{"uri": "../passwd"}]}))
    run = RunDir(tmp_path / "run")
    assert ingest(run, [folder]).counts == {"ok": 1}
    record = read_stage_records(run, "ingest")[0]
    assert record.details["sidecars"] == ["mesh.bin"]
    assert record.details["stripped_references"] == ["'../passwd'"]
    assert not any(b"root:x" in p.read_bytes() for p in run.root.rglob("*") if p.is_file())
