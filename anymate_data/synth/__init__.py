"""synth: procedural rigged, animated assets, deterministic by seed (demo, tests, benchmarks).

`plan_assets` (pure numpy, `plan.py`) decides everything about each asset; the `synth` handler in
`anymate_data/blender/synth.py` builds a spec in a Blender worker and exports it as fbx, glb or dae.
"""

from anymate_data.synth.plan import (
    FORMATS,
    PLANTS,
    TOPOLOGIES,
    ActionSpec,
    AssetSpec,
    MeshRecipe,
    SkinRecipe,
    SynthGeometry,
    build_geometry,
    expected,
    plan_asset,
    plan_assets,
    skeleton_outside_fraction,
    surviving_actions,
    topology_of,
)

__all__ = [
    "FORMATS", "PLANTS", "TOPOLOGIES", "ActionSpec", "AssetSpec", "MeshRecipe", "SkinRecipe",
    "SynthGeometry", "build_geometry", "expected", "plan_asset", "plan_assets", "skeleton_outside_fraction",
    "surviving_actions", "topology_of",
]
