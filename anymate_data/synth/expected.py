"""What a correct extractor finds in the exported file of a spec (the synth tests' oracle)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from anymate_data.synth.meshes import SynthGeometry, build_geometry
from anymate_data.synth.spec import ActionSpec, AssetSpec

# ----------------------------------------------------------------------------------------------------
# What a correct extractor finds


def surviving_actions(spec: AssetSpec) -> list[ActionSpec]:
    """The actions the exported file carries: all of them, except Collada, which keeps only the first
    (Blender's Collada exporter writes the active action only, sampled over the scene's frame range)."""
    return spec.actions[:1] if spec.format == "dae" else list(spec.actions)


@dataclasses.dataclass(frozen=True)
class Expected:
    """What `expected` returns (as a dict, which the synth worker sends as JSON)."""

    format: str | None = None
    plant: str | None = None
    vertices: int | None = None
    triangles: int | None = None
    bones: int | None = None
    deform_bones: int | None = None
    unweighted_vertices: int | None = None
    max_influences: int | None = None
    actions: int | None = None
    action_names: list[str] = dataclasses.field(default_factory=list)
    keyframes_per_action: list[int] = dataclasses.field(default_factory=list)


def expected(spec: AssetSpec, geometry: SynthGeometry | None = None) -> dict[str, Any]:
    """The counts a correct extractor finds in the exported file of `spec`.

    vertices, triangles  : of the merged mesh after triangulation
    bones                : every bone in the file (no leaf bones: FBX is exported without them)
    deform_bones         : bones that carry weight, i.e. the bones left after pruning
    unweighted_vertices  : vertices with no weight at all
    actions, action_names, keyframes_per_action : what survives export (see `surviving_actions`); names as
        authored (importers decorate them: FBX `<armature>|<name>`, Collada `<armature>Action`)
    """
    geometry = geometry if geometry is not None else build_geometry(spec)
    weighted = geometry.weight_bones[geometry.weight_bones >= 0]
    actions = surviving_actions(spec)
    return dataclasses.asdict(Expected(
        format=spec.format,
        plant=spec.plant,
        vertices=len(geometry.vertices),
        triangles=geometry.n_triangles,
        bones=len(spec.bone_names),
        deform_bones=len(np.unique(weighted)),
        unweighted_vertices=int(np.sum(np.all(geometry.weight_bones < 0, axis=1))),
        max_influences=int(np.max(np.sum(geometry.weight_bones >= 0, axis=1))),
        actions=len(actions),
        action_names=[action.name for action in actions],
        keyframes_per_action=[len(action.frames) for action in actions],
    ))
