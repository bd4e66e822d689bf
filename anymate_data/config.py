"""One resolved configuration: defaults < recipe (TOML) < command-line flags and ANYMATE_* variables.

A recipe (`pipelines/*.toml`) has one table per section below; unknown keys are an error, so a typo
never silently falls back to a default. The resolved configuration is stored in the run's `run.json`,
and later commands on the same run start from it.
"""

from __future__ import annotations

import dataclasses
import difflib
import tomllib
from pathlib import Path
from typing import Any

from anymate_data.errors import UserError
from anymate_data.fetch.options import FetchSection  # defined beside the fetch stage; imports nothing of ours


@dataclasses.dataclass(frozen=True)
class RunSection:
    workers: int = 2
    executor: str = "local"  # local | ray
    ray_address: str | None = None
    # Assets are grouped into this many tasks by a hash of their id: fixed, so adding assets to a run
    # never moves old assets to other tasks.
    task_buckets: int = 256
    # An asset whose attempts were all cut short by a crash of the whole run is not tried again (the
    # stages' retry policy, `Stage.max_attempts`).
    max_attempts: int = 2


@dataclasses.dataclass(frozen=True)
class SynthSource:
    count: int = 0
    seed: int = 0
    formats: tuple[str, ...] = ("fbx", "glb", "dae")
    plants: dict[str, int] = dataclasses.field(default_factory=dict)
    source: str = "synth"
    license: str = "CC0-1.0"


@dataclasses.dataclass(frozen=True)
class IngestSource:
    path: str = ""
    source: str = "local"
    license: str = "unknown"


@dataclasses.dataclass(frozen=True)
class SourcesSection:
    synth: SynthSource = SynthSource()
    ingest: tuple[IngestSource, ...] = ()


@dataclasses.dataclass(frozen=True)
class ExtractSection:
    timeout_s: float = 120.0
    memory_limit_mb: int = 4096
    recycle_after: int = 200
    fidelity_tolerance: float = 1e-4
    fidelity_frames: int = 3
    # An action with more keyframes is sampled evenly down to this many (posing costs a frame change each).
    max_keyframes_per_action: int = 512
    # Drop files that certainly hold no skin before a Blender worker imports them
    # (anymate_data.formats.prescreen); the outcome is the one Blender gives, so outputs do not change.
    prescreen: bool = True


@dataclasses.dataclass(frozen=True)
class FilterSection:
    """The paper's defaults. Count bounds are strict and apply to counts after pruning."""

    min_vertices: int = 128  # keep V > min_vertices
    max_vertices: int = 65535  # keep V < max_vertices
    min_bones: int = 8  # keep B > min_bones
    max_bones: int = 64  # keep B < max_bones
    # Drop when more than this fraction of the bone sample points lies outside the mesh.
    max_outside_ratio: float = 0.7
    bone_samples: int = 8
    # Triage: more than this fraction of vertices without any weight.
    max_unweighted_fraction: float = 0.05
    # Triage: more than this fraction of weighted vertices whose original weights summed below
    # `low_weight_sum` (the file's weights were not meant to be normalized away).
    low_weight_sum: float = 0.9
    max_low_weight_fraction: float = 0.5
    # Triage: more than this fraction of bones with (near) zero length.
    max_zero_length_fraction: float = 0.5
    drop_lbs_mismatch: bool = True
    # Near-duplicate skeletons: symmetric Chamfer distance between normalized joint sets, in units of
    # their bbox diagonal. Joints of real skeletons sit >= ~0.03 apart at this scale, so 0.02 accepts
    # re-exports and small edits, not different rigs.
    duplicate_threshold: float = 0.02
    # Split: fraction of test assets by id hash (the paper's 5.6K of 230K); optional fixed test ids.
    test_fraction: float = 0.024
    test_list: str | None = None
    small_sources: tuple[str, ...] = ("sketchfab",)


@dataclasses.dataclass(frozen=True)
class ShardSection:
    points: int = 8192  # surface samples per sample row
    seed: int = 0  # with the asset id, seeds each asset's sampling
    max_poses: int = 3  # keyframe poses added per training asset
    # A pose closer than this to the rest pose or to a chosen pose adds nothing (normalized units; the
    # [-1, 1] box is 2 wide, so 0.05 is 2.5% of its width). See geometry/poses.py `select_keyframes`.
    min_pose_variation: float = 0.05
    rows_per_shard: int = 256
    # 64: every sample gets the occupied cells of a 64^3 solid grid of its mesh (keyframe poses
    # included), the grid volumetric joint models read; 0: none.
    voxels: int = 0


@dataclasses.dataclass(frozen=True)
class TrainSection:
    """The short training run of `run` (the demo's proof that the shards train); 0 steps: none."""

    steps: int = 0
    holdout_fraction: float = 0.0  # of the training assets, held back for evaluation (the `train` default too)
    seed: int = 0


@dataclasses.dataclass(frozen=True)
class ExportSection:
    """What `run` exports after the shards: `format = "anymate"` writes the released Anymate dataset's
    records (docs/EXPORT.md) into `RUN/<out>/anymate`; empty: no export."""

    format: str = ""
    out: str = "export"


@dataclasses.dataclass(frozen=True)
class Config:
    run: RunSection = RunSection()
    sources: SourcesSection = SourcesSection()
    extract: ExtractSection = ExtractSection()
    filter: FilterSection = FilterSection()
    shard: ShardSection = ShardSection()
    fetch: FetchSection = FetchSection()
    train: TrainSection = TrainSection()
    export: ExportSection = ExportSection()

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _build(cls, data: dict[str, Any], where: str, origin: str):
    """Build dataclass `cls` from a dict, rejecting unknown keys and coercing nested sections; errors
    start with `origin` (what holds the settings) and name the section `where`."""
    if not isinstance(data, dict):
        raise UserError(f"{origin}: [{where}] must be a table")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        named = []
        for key in unknown:
            close = difflib.get_close_matches(key, fields, n=1)
            named.append(f"{key} (did you mean {close[0]}?)" if close else key)
        section = f"in [{where}]" if where else "at the top level"
        raise UserError(f"{origin}: unknown key(s) {section}: {', '.join(named)}")
    values = {}
    for name, value in data.items():
        default = getattr(cls(), name)
        key = f"{where}.{name}" if where else name
        if dataclasses.is_dataclass(default):
            values[name] = _build(type(default), value, key, origin)
        elif name == "ingest":
            values[name] = tuple(_build(IngestSource, v, key, origin) for v in value)
        elif isinstance(default, tuple):
            values[name] = tuple(value)
        elif isinstance(default, bool) or isinstance(default, (int, float, str, dict)) or default is None:
            values[name] = _coerce(value, default, f"{origin}: {key}")
        else:
            values[name] = value
    return cls(**values)


def _coerce(value, default, where: str):
    if default is None or isinstance(default, dict):
        return value
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise UserError(f"{where} must be true or false")
        return value
    try:
        return type(default)(value)
    except (TypeError, ValueError):
        raise UserError(f"{where} must be a {type(default).__name__}, got {value!r}") from None


def config_from_dict(data: dict[str, Any], origin: str = "config") -> Config:
    extract = data.get("extract")
    if isinstance(extract, dict) and "max_attempts" in extract:  # where runs made before kept it
        extract = dict(extract)
        data = {**data, "extract": extract,
                "run": {**data.get("run", {}), "max_attempts": extract.pop("max_attempts")}}
    return _build(Config, data, "", origin)


def load_recipe(path: Path) -> dict[str, Any]:
    """Read a TOML recipe; relative source paths are made relative to the recipe's folder."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"config: no such recipe: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"config: {path}: {exc}") from None
    config_from_dict(data, origin=f"config: {path}")  # alone first, so that a mistake names its file
    for entry in data.get("sources", {}).get("ingest", []):
        if "path" in entry and not Path(entry["path"]).is_absolute():
            entry["path"] = str((path.parent / entry["path"]).resolve())
    fetch = data.get("fetch", {})
    for key in ("mirror", "id_list", "temp_dir"):
        if isinstance(fetch.get(key), str):
            fetch[key] = _relative_to(path, fetch[key])
    if isinstance(fetch.get("annotations"), list):
        fetch["annotations"] = [_relative_to(path, p) for p in fetch["annotations"]]
    return data


def _relative_to(recipe: Path, value: str) -> str:
    """A path in a recipe is relative to the recipe's folder (`~` and absolute paths stay as they are)."""
    if value.startswith("~") or Path(value).is_absolute():
        return value
    return str((recipe.parent / value).resolve())


def merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """Recursive dict merge; `override` wins. Values equal to None in `override` are ignored."""
    merged = dict(base)
    for key, value in override.items():
        if value is None:
            continue
        if isinstance(value, dict):
            merged[key] = merge(merged.get(key) if isinstance(merged.get(key), dict) else {}, value)
        else:
            merged[key] = value
    return merged


def resolve(stored: dict | None, recipe: Path | None, overrides: dict[str, Any]) -> Config:
    """The configuration of one command: stored run config, then the recipe, then flag overrides."""
    data: dict[str, Any] = dict(stored or {})
    if recipe is not None:
        data = merge(data, load_recipe(recipe))
    data = merge(data, overrides)
    config = config_from_dict(data)
    if config.run.executor not in ("local", "ray"):
        raise UserError(f"--executor must be 'local' or 'ray', got {config.run.executor!r}")
    if config.run.workers < 1:
        raise UserError("--workers must be at least 1")
    return config
