"""The demo's fetch: a mirror built from the bundled assets (manifests/demo), fetched through the
package's real GitHub downloader, gives each asset with the sha256 and license its manifest names."""

import json
from pathlib import Path

from anymate_data.config import Config, RunSection
from anymate_data.fetch.options import FetchSection
from anymate_data.run.layout import RunDir
from anymate_data.run.engine import read_stage_records
from anymate_data.recipe import fetch_sources

DEMO = Path(__file__).resolve().parents[1] / "manifests" / "demo"


def test_the_demo_mirror_serves_every_bundled_asset(tmp_path):
    manifest = json.loads((DEMO / "sources.json").read_text())
    run = RunDir(tmp_path / "run")
    result = fetch_sources(run, Config(run=RunSection(workers=1), fetch=FetchSection(mirror=str(DEMO))), quiet=True)
    assert result.stage.counts == {"ok": len(manifest)}
    records = {r.asset_id: r for r in read_stage_records(run, "fetch")}
    for entry in manifest:
        record = records[entry["sha256"]]
        assert record.details["repo"] == entry["repo"] and record.details["license"] == entry["license"]
        assert record.details["fileIdentifier"].endswith(entry["path_in_repo"].split(" (")[0])
    gltf = next(r for r in records.values() if r.details["file_type"] == "gltf")
    assert sorted(gltf.details["sidecars"]) == ["mannequin_texture.png", "manny_med_mod.bin"]
    # A second fetch rebuilds the same mirror (same commits) and has nothing to download.
    again = fetch_sources(run, Config(run=RunSection(workers=1), fetch=FetchSection(mirror=str(DEMO))), quiet=True)
    assert again.downloads.to_download == [] and again.stage.tasks_run == 0


def test_the_packages_own_progress_bars_show_only_with_verbose(tmp_path):
    from conftest import cli

    recipe = tmp_path / "mirror.toml"
    recipe.write_text(f'[run]\nworkers = 1\n[fetch]\nmirror = "{DEMO}"\n')
    loud = {"ANYMATE_QUIET": "0"}
    quiet = cli("fetch", str(tmp_path / "q"), "--config", str(recipe), "-q")
    plain = cli("fetch", str(tmp_path / "plain"), "--config", str(recipe), env=loud)
    verbose = cli("fetch", str(tmp_path / "v"), "--config", str(recipe), "-v", env=loud)
    package_bar = "Downloading repositories"  # the objaverse GitHub downloader's own tqdm description
    assert package_bar in verbose.stderr
    assert package_bar not in plain.stderr and "fetch:" in plain.stderr  # our bar stays
    assert quiet.stderr == "" and quiet.stdout == ""
    for result in (plain, verbose):
        assert "5 candidates, 5 downloaded by this call" in result.stdout


def test_fetch_alone_refuses_a_mirror_it_cannot_build(tmp_path):
    # The mirror is a test fixture (anymate_data/testing): only the recipe runner and the CLI build it.
    import pytest

    from anymate_data.errors import UserError
    from anymate_data.stages.fetch import run_fetch

    with pytest.raises(UserError, match="mirror"):
        run_fetch(RunDir(tmp_path / "run"), Config(), FetchSection(mirror=str(DEMO)), quiet=True)
    assert not (tmp_path / "run").exists()
