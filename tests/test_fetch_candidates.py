"""fetch candidates: annotation files -> target types, distinct sha256s, a deterministic order, a
limit that a larger limit extends, an id list whose every entry gets a record, cached downloads."""

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from anymate_data.errors import UserError
from anymate_data.fetch.candidates import (
    annotation_files,
    read_annotations,
    select_candidates,
)
from anymate_data.testing.mirror import ANNOTATION_SCHEMA, MirrorBuilder
from anymate_data.fetch.options import FetchSection

C1, C2 = "a" * 40, "b" * 40


def row(identifier, sha, file_type, source="github", license="CC0-1.0"):
    return {"fileIdentifier": identifier, "source": source, "license": license, "fileType": file_type,
            "sha256": sha, "metadata": "{}"}


ROWS = [
    row(f"https://github.com/z/last/blob/{C1}/a.fbx", "1" * 64, "fbx"),
    row(f"https://github.com/a/first/blob/{C1}/b.GLB", "2" * 64, "glb"),
    row(f"https://github.com/a/first/blob/{C1}/copy-of-b.glb", "2" * 64, "glb"),  # same bytes elsewhere
    row(f"https://github.com/a/first/blob/{C1}/m.obj", "3" * 64, "obj"),
    row(f"https://github.com/a/first/blob/{C1}/s.blend", "4" * 64, "blend"),
    row(f"https://github.com/m/mid/blob/{C2}/c.dae", "5" * 64, "dae"),
    row(f"https://github.com/../up/blob/{C2}/d.fbx", "6" * 64, "fbx"),
    row("https://sketchfab.com/3d-models/" + "e" * 32, "7" * 64, "glb", source="sketchfab", license="CC-BY-4.0"),
    row("https://www.thingiverse.com/thing:1/x.stl", "8" * 64, "stl", source="thingiverse"),
    row(f"https://github.com/m/mid/blob/{C2}/no-hash.gltf", None, "gltf"),
]


@pytest.fixture
def annotations(tmp_path):
    path = tmp_path / "annotations.parquet"
    pq.write_table(pa.Table.from_pylist(ROWS, schema=ANNOTATION_SCHEMA), path)
    return path


def select(path, ids=None, **options):
    section = FetchSection(annotations=(str(path),), **options)
    scan = read_annotations(annotation_files(section), section.file_types, set(ids) if ids else None)
    return select_candidates(scan, section, ids).to_pylist()


def test_target_types_one_per_sha256_in_file_identifier_order(annotations):
    candidates = select(annotations)
    assert [(c["fileIdentifier"].split("/")[-1], c["dropped"]) for c in candidates] == [
        ("d.fbx", "bad_file_identifier"), ("b.GLB", None), ("c.dae", None), ("no-hash.gltf", "no_sha256"),
        ("a.fbx", None), ("e" * 32, None)]
    b = candidates[1]
    assert b["asset_id"] == "2" * 64 and b["also_at"] == [f"https://github.com/a/first/blob/{C1}/copy-of-b.glb"]
    assert (b["repo"], b["commit"], b["path_in_repo"], b["file_type"]) == ("a/first", C1, "b.GLB", "glb")
    assert candidates[-1]["license"] == "CC-BY-4.0" and candidates[-1]["repo"] is None


def test_a_larger_limit_extends_a_smaller_one_in_either_order(annotations):
    for order in ("file_identifier", "sha256"):
        full = [c["asset_id"] for c in select(annotations, order=order)]
        assert [c["asset_id"] for c in select(annotations, order=order, limit=2)] == full[:2]
        assert [c["asset_id"] for c in select(annotations, order=order, limit=4)] == full[:4]
    by_sha = [c["sha256"][0] for c in select(annotations, order="sha256") if c["sha256"]]
    assert by_sha == ["1", "2", "5", "6", "7"]


def test_sources_are_selectable(annotations):
    assert [c["source"] for c in select(annotations, sources=("sketchfab",))] == ["sketchfab"]


def test_every_listed_id_gets_a_candidate_with_a_reason(annotations):
    ids = ["5" * 64, f"https://github.com/z/last/blob/{C1}/a.fbx", "3" * 64, "9" * 64,
           "https://www.thingiverse.com/thing:1/x.stl", "https://github.com/nobody/x/blob/c/y.fbx"]
    candidates = {c["asset_id"]: c for c in select(annotations, ids=ids)}
    assert {k[:1]: c["dropped"] for k, c in candidates.items() if k[0] in "13589"} == {
        "5": None, "1": None, "3": "not_a_target_type", "9": "not_in_annotations", "8": "source_not_selected"}
    unknown = [c for c in candidates.values() if c["fileIdentifier"] == "https://github.com/nobody/x/blob/c/y.fbx"]
    assert len(unknown) == 1 and unknown[0]["dropped"] == "not_in_annotations" and unknown[0]["sha256"] is None
    assert len(candidates) == 6


def test_a_file_without_the_annotation_columns_is_refused(tmp_path):
    path = tmp_path / "other.parquet"
    pq.write_table(pa.table({"uid": ["x"]}), path)
    with pytest.raises(UserError, match="not an objaverse annotations file"):
        select(path)
    with pytest.raises(UserError, match="no such annotations file"):
        select(tmp_path / "absent.parquet")


def test_the_package_annotation_files_are_downloaded_once_atomically(tmp_path):
    builder = MirrorBuilder(tmp_path / "mirror")
    published = builder.root / "http" / "objaverse-xl" / "sketchfab" / "sketchfab.parquet"
    published.parent.mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(ROWS[7:8], schema=ANNOTATION_SCHEMA), published)
    mirror = builder.build()
    cache = tmp_path / "cache"
    with mirror.serve() as server:
        section = FetchSection(sources=("sketchfab",), cache_dir=str(cache),
                               annotations_base_url=server.url + "/objaverse-xl/")
        assert annotation_files(section) == [cache / "sketchfab" / "sketchfab.parquet"]
        assert annotation_files(section) == [cache / "sketchfab" / "sketchfab.parquet"]
        assert server.served("sketchfab.parquet") == 1
        assert [p.name for p in (cache / "sketchfab").iterdir()] == ["sketchfab.parquet"]  # no temp left
        missing = FetchSection(sources=("github",), cache_dir=str(cache), annotations_base_url=server.url + "/no/")
        with pytest.raises(UserError, match="could not download the github annotations"):
            annotation_files(missing)
    assert not (cache / "github" / "github.parquet").exists()
