"""fetch from GitHub through the package's real GitHubDownloader, against bare repositories of a local
mirror reached through git's insteadOf: found, modified, missing, dead repo, LFS, symlink escape."""

import hashlib
import json

import pytest

from anymate_data.config import Config, RunSection
from anymate_data.testing.mirror import MirrorBuilder, Symlink, github_identifier, glb_bytes
from anymate_data.fetch.options import FetchSection
from anymate_data.run.layout import RunDir
from anymate_data.run.engine import Upstream, read_stage_records
from anymate_data.run.provenance import PROVENANCE_FIELDS, Provenance, provenance_by_asset
from anymate_data.stages.extract import ExtractStage
from anymate_data.stages.fetch import run_fetch

CONFIG = Config(run=RunSection(workers=1))
GLTF = json.dumps({"asset": {"version": "2.0"}, "buffers": [{"uri": "lamp.bin", "byteLength": 4}],
                   "images": [{"uri": "tex/skin%20color.png"}]}).encode()


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@pytest.fixture(scope="module")
def github_mirror(tmp_path_factory):
    root = tmp_path_factory.mktemp("github")
    secret = root / "secret.glb"
    secret.write_bytes(b"bytes from outside the repository")
    builder = MirrorBuilder(root / "mirror")
    good = builder.add_repo("studio/characters", [{
        "cat.fbx": b"fbx: a cat", "rigs/spider.glb": glb_bytes("spider"),
        "props/lamp.gltf": GLTF, "props/lamp.bin": b"\0\0\0\0", "props/tex/skin color.png": b"png",
        "notes.txt": b"not an asset", "static.obj": b"o obj",
        "escape.glb": Symlink(str(secret)),  # annotated with the sha256 of what it points to
        "huge.fbx": b"x" * 5000,
    }], license="CC0-1.0")[-1]
    builder.add_repo("studio/lfs-assets", [{"big.fbx": b"the real bytes behind an LFS pointer"}], lfs=(".fbx",))
    history = builder.add_repo("studio/history", [{"walk.dae": b"<dae>v1</dae>"}, {"walk.dae": b"<dae>v2</dae>"}],
                               annotate=False)
    # Pinned at the first commit, which is not the branch head: the package fetches it.
    builder.add_row(github_identifier("studio/history", history[0], "walk.dae"), sha(b"<dae>v1</dae>"), "github", "dae")
    # The same repository at a commit it does not have (history rewritten): a second clone, then missing.
    builder.add_row(github_identifier("studio/history", "9" * 40, "rewritten.dae"), "0" * 64, "github", "dae")
    builder.add_row(github_identifier("studio/characters", good, "missing.fbx"), "1" * 64, "github", "fbx")
    builder.add_row(github_identifier("studio/characters", good, "rigs/changed.fbx"), "2" * 64, "github", "fbx")
    builder.add_repo("studio/changed", [{"changed.fbx": b"edited after annotation"}], annotate=False)
    commit = builder.commits["studio/changed"][0]
    builder.add_row(github_identifier("studio/changed", commit, "changed.fbx"), sha(b"the annotated bytes"), "github", "fbx")
    builder.add_row(github_identifier("deleted/repo", "3" * 40, "hero.fbx"), "4" * 64, "github", "fbx")
    builder.add_row(github_identifier("deleted/repo", "3" * 40, "villain.glb"), "5" * 64, "github", "glb")
    return builder.build(), secret


def fetch(mirror, run, **options):
    section = FetchSection(github_url_base=mirror.git_dir.as_uri() + "/", annotations=(str(mirror.annotations),),
                           cache_dir=str(mirror.root / "cache"), concurrency=2, git_timeout_s=30,
                           max_file_bytes=4096, **options)
    return run_fetch(run, CONFIG, section, quiet=True)


def by_path(run):
    return {r.details["fileIdentifier"].split("/", 7)[7]: r for r in read_stage_records(run, "fetch")}


@pytest.fixture(scope="module")
def fetched(github_mirror, tmp_path_factory):
    mirror, secret = github_mirror
    run = RunDir(tmp_path_factory.mktemp("run") / "run")
    result = fetch(mirror, run)
    return mirror, secret, run, result


def test_every_candidate_ends_in_exactly_one_record_with_its_reason(fetched):
    _, _, run, result = fetched
    records = by_path(run)
    assert {path: (r.status, r.reason) for path, r in records.items()} == {
        "cat.fbx": ("ok", None), "rigs/spider.glb": ("ok", None), "props/lamp.gltf": ("ok", None),
        "walk.dae": ("ok", None),
        "escape.glb": ("failed", "symlink_escape"),
        "huge.fbx": ("failed", "too_large"),
        "big.fbx": ("failed", "lfs_failed"),
        "missing.fbx": ("failed", "missing"), "rigs/changed.fbx": ("failed", "missing"),
        "rewritten.dae": ("failed", "missing"),
        "changed.fbx": ("failed", "modified"),
        "hero.fbx": ("failed", "repo_gone"), "villain.glb": ("failed", "repo_gone"),
    }
    assert result.stage.assets == len(records) == result.candidates  # .obj and .txt are no candidates
    assert result.stage.reasons["repo_gone"] == 2
    assert "pinned commit 9999" in records["rewritten.dae"].error


def test_found_objects_are_laid_out_like_ingest_with_provenance(fetched):
    mirror, _, run, _ = fetched
    lamp = by_path(run)["props/lamp.gltf"]
    assert lamp.asset_id == lamp.output_hash == sha(GLTF) == lamp.details["sha256"]
    folder = run.source_dir(lamp.asset_id)
    assert lamp.output == run.relative(folder / "lamp.gltf")
    assert sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file()) == [
        "lamp.bin", "lamp.gltf", "tex/skin color.png"]
    assert lamp.details["sidecars"] == ["lamp.bin", "tex/skin color.png"]
    commit = mirror.commits["studio/characters"][-1]
    assert lamp.details["repo"] == "studio/characters" and lamp.details["commit"] == commit
    provenance = {k: lamp.details[k] for k in PROVENANCE_FIELDS}
    assert provenance == {
        "source": "github", "fileIdentifier": github_identifier("studio/characters", commit, "props/lamp.gltf"),
        "license": "CC0-1.0", "sha256": sha(GLTF), "repo": "studio/characters", "commit": commit,
        "path_in_repo": "props/lamp.gltf", "annotations": "annotations.parquet", "file_type": "gltf",
        "file": "lamp.gltf", "also_at": [], "local_path": None}
    assert (lamp.details["file_type"], lamp.details["file"], lamp.details["size_bytes"]) == ("gltf", "lamp.gltf", len(GLTF))
    walk = by_path(run)["walk.dae"]  # the pinned, older commit's bytes
    assert run.absolute(walk.output).read_bytes() == b"<dae>v1</dae>"


def test_extract_consumes_fetched_assets_like_ingested_ones(fetched):
    _, _, run, _ = fetched
    items = {i.asset_id: i for i in ExtractStage().work_items(run, CONFIG, Upstream(run, "extract"), None)}
    ok = [r for r in read_stage_records(run, "fetch") if r.status == "ok"]
    assert set(items) == {r.asset_id for r in ok}
    provenance = provenance_by_asset(run)  # written once, by fetch; later stages look it up
    for record in ok:
        assert items[record.asset_id].payload["source"] == record.output
        assert provenance[record.asset_id] == Provenance(**{k: record.details[k] for k in PROVENANCE_FIELDS})
        assert provenance[record.asset_id].fileIdentifier == record.details["fileIdentifier"]


def test_a_modified_object_is_recorded_never_kept(fetched):
    _, _, run, _ = fetched
    changed = by_path(run)["changed.fbx"]
    assert changed.details["new_sha256"] == sha(b"edited after annotation")
    assert changed.output is None and not run.source_dir(changed.asset_id).exists()
    assert not run.source_dir(sha(b"edited after annotation")).exists()


def test_a_symlink_out_of_the_repository_is_never_read(fetched):
    _, secret, run, _ = fetched
    assert "leaves the repository" in by_path(run)["escape.glb"].error
    outside = secret.read_bytes()
    assert not any(outside in p.read_bytes() for p in run.root.rglob("*") if p.is_file() and not p.is_symlink())


def test_lfs_failure_ends_only_that_repository_objects(fetched):
    _, _, run, _ = fetched
    big = by_path(run)["big.fbx"]
    assert "LFS pointer" in big.error and "git lfs pull" in big.error


def test_rerun_clones_only_repositories_with_retryable_failures(fetched, github_mirror, tmp_path, monkeypatch):
    mirror, _, run, _ = fetched
    first = {r.asset_id: r.to_row() for r in read_stage_records(run, "fetch")}
    trace = tmp_path / "git.trace"
    monkeypatch.setenv("GIT_TRACE", str(trace))
    again = fetch(mirror, run)
    clones = [line for line in trace.read_text().splitlines() if "built-in: git clone" in line]
    # Only the LFS repository (lfs_failed is retryable) is cloned again; the dead one is remembered.
    assert len(clones) == 1 and "studio/lfs-assets" in clones[0]
    assert [c["asset_id"] for c in again.downloads.to_download] == [by_path(run)["big.fbx"].asset_id]
    assert len(again.downloads.remembered_gone) == 0  # its candidates already have final records
    assert {r.asset_id: r.to_row() for r in read_stage_records(run, "fetch")} == first


def test_a_new_candidate_of_a_gone_repository_is_not_cloned(github_mirror, tmp_path, monkeypatch):
    mirror, _ = github_mirror
    run = RunDir(tmp_path / "run")
    ids = tmp_path / "ids.txt"
    ids.write_text("4" * 64 + "\n")  # hero.fbx of deleted/repo
    fetch(mirror, run, id_list=str(ids))
    trace = tmp_path / "git.trace"
    monkeypatch.setenv("GIT_TRACE", str(trace))
    ids.write_text("4" * 64 + "\n" + "5" * 64 + "\n")  # now also villain.glb, same repo
    second = fetch(mirror, run, id_list=str(ids))
    assert not trace.exists() or "git clone" not in trace.read_text()
    assert [c["asset_id"] for c in second.downloads.remembered_gone] == ["5" * 64]
    assert {r.asset_id: r.reason for r in read_stage_records(run, "fetch")} == {"4" * 64: "repo_gone",
                                                                                 "5" * 64: "repo_gone"}


def test_a_repository_over_the_size_cap_is_too_large(github_mirror, tmp_path):
    mirror, _ = github_mirror
    run = RunDir(tmp_path / "run")
    ids = tmp_path / "ids.txt"
    ids.write_text(sha(b"fbx: a cat") + "\n")  # in studio/characters, whose files pass 5000 bytes
    result = fetch(mirror, run, id_list=str(ids), max_repo_bytes=3000)
    assert result.stage.reasons == {"too_large": 1}
    assert "git clone: stopped (too_large)" in read_stage_records(run, "fetch")[0].error
