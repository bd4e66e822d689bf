"""synth: procedural rigged, animated assets, deterministic by seed (demo, tests, benchmarks).

`plan_assets` (pure numpy, `plan.py`) decides everything about each asset: the spec (`spec.py`), its
skeleton (`skeletons.py`), its mesh and weights (`meshes.py`) and what an extractor must find in it
(`expected.py`). The `synth` handler in `anymate_data/blender/synth.py` builds a spec in a Blender
worker and exports it as fbx, glb or dae; the `synth` stage (`anymate_data/stages/synth.py`) runs
those builds on the engine.
"""

from anymate_data.synth.expected import expected, surviving_actions
from anymate_data.synth.meshes import SynthGeometry, build_geometry, skeleton_outside_fraction
from anymate_data.synth.plan import plan_asset, plan_assets, topology_of
from anymate_data.synth.spec import FORMATS, PLANTS, TOPOLOGIES, ActionSpec, AssetSpec, MeshRecipe, SkinRecipe

__all__ = [
    "FORMATS", "PLANTS", "TOPOLOGIES", "ActionSpec", "AssetSpec", "MeshRecipe", "SkinRecipe",
    "SynthGeometry", "build_geometry", "expected", "plan_asset", "plan_assets", "skeleton_outside_fraction",
    "surviving_actions", "topology_of",
]
