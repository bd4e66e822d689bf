import pytest

from anymate_data.config import Config, config_from_dict, resolve
from anymate_data.errors import UserError


def test_defaults_are_the_documented_ones():
    config = Config()
    assert config.extract.timeout_s == 120
    assert config.run.executor == "local"


def test_recipe_overrides_stored_and_flags_override_recipe(tmp_path):
    recipe = tmp_path / "r.toml"
    recipe.write_text("[run]\nworkers = 3\n[extract]\ntimeout_s = 30\n")
    stored = Config().to_dict()
    config = resolve(stored, recipe, {"run": {"workers": 5, "executor": None}})
    assert config.run.workers == 5  # flag wins
    assert config.extract.timeout_s == 30  # recipe wins over stored
    assert config.run.executor == "local"  # None means "not given"


def test_unknown_keys_are_refused_with_their_name(tmp_path):
    with pytest.raises(UserError, match="timeout_secs"):
        config_from_dict({"extract": {"timeout_secs": 3}})


def test_wrong_types_are_refused():
    with pytest.raises(UserError, match="workers"):
        config_from_dict({"run": {"workers": "many"}})


def test_ingest_paths_resolve_relative_to_the_recipe(tmp_path):
    recipe = tmp_path / "sub" / "r.toml"
    recipe.parent.mkdir()
    recipe.write_text('[[sources.ingest]]\npath = "../assets"\nsource = "s"\n')
    config = resolve(None, recipe, {})
    assert config.sources.ingest[0].path == str((tmp_path / "assets").resolve())


def test_round_trip_through_run_json_dict():
    config = config_from_dict({"sources": {"synth": {"count": 4, "plants": {"too_few_bones": 1}}}})
    again = config_from_dict(config.to_dict())
    assert again == config


def test_the_bundled_recipes_resolve():
    from conftest import REPO

    demo = resolve(None, REPO / "pipelines" / "demo.toml", {})
    assert demo.sources.synth.count > 0 and demo.fetch.mirror.endswith("manifests/demo")
    paper = resolve(None, REPO / "pipelines" / "anymate.toml", {})
    assert (paper.filter.min_vertices, paper.filter.max_vertices, paper.filter.min_bones, paper.filter.max_bones) == (
        128, 65535, 8, 64)
    assert paper.filter.max_outside_ratio == 0.7 and paper.shard.points == 8192
