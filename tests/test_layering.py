"""The package's layers (docs/ARCHITECTURE.md): a module imports only from its own layer or below.

Every import is counted, the ones inside functions included: a lazy import is still a dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "anymate_data"

# Lowest first. A module belongs to the layer of the longest prefix that names it.
LAYERS: tuple[tuple[str, ...], ...] = (
    # foundation: what everything may use
    ("anymate_data", "anymate_data.errors", "anymate_data.hashing", "anymate_data.config",
     "anymate_data.fetch.options", "anymate_data.run.atomic"),
    # pure parts: file formats, geometry, the rig record, shards, the run directory, the worker supervisor
    ("anymate_data.formats", "anymate_data.geometry", "anymate_data.rig", "anymate_data.shards",
     "anymate_data.run.layout", "anymate_data.run.records", "anymate_data.run.tasks", "anymate_data.workers",
     "anymate_data.synth.spec", "anymate_data.synth.skeletons", "anymate_data.synth.meshes",
     "anymate_data.synth.expected", "anymate_data.synth.plan"),
    # what runs inside Blender workers, and the sources of assets
    ("anymate_data.blender", "anymate_data.fetch", "anymate_data.synth"),
    # the engine and the executors it hands tasks to
    ("anymate_data.run.engine", "anymate_data.run.provenance", "anymate_data.executors"),
    # the stages
    ("anymate_data.stages",),
    # what reads a run: status, report, export, the trainer
    ("anymate_data.status", "anymate_data.listing", "anymate_data.report", "anymate_data.export", "anymate_data.train"),
    # fixtures for tests, benchmarks and the demo: synthetic shards through the real writer, the local
    # Objaverse-XL mirror (only the recipe runner imports them)
    ("anymate_data.testing",),
    # every stage of a recipe in order
    ("anymate_data.recipe",),
    # the command line
    ("anymate_data.cli", "anymate_data.__main__"),
)


def layer_of(module: str) -> int:
    best, found = -1, None
    for index, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best:
                best, found = len(prefix), index
    assert found is not None, f"{module} is in no layer: add it to LAYERS and docs/ARCHITECTURE.md"
    return found


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path) -> set[str]:
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module)
        elif isinstance(node, ast.ImportFrom) and node.level:
            raise AssertionError(f"{path}: relative import; the layering test reads absolute ones")
        elif isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
    return {name for name in found if name == "anymate_data" or name.startswith("anymate_data.")}


def test_every_module_imports_only_from_its_layer_or_below():
    upward = []
    modules = sorted(PACKAGE.rglob("*.py"))
    assert len(modules) > 50
    for path in modules:
        module = module_name(path)
        for imported in sorted(imports_of(path)):
            if layer_of(imported) > layer_of(module):
                upward.append(f"{module} (layer {layer_of(module)}) imports {imported} (layer {layer_of(imported)})")
    assert not upward, "\n".join(upward)


def test_only_code_that_runs_inside_blender_imports_the_blender_package():
    outside = [f"{module_name(path)} imports {imported}"
               for path in sorted(PACKAGE.rglob("*.py")) if not module_name(path).startswith("anymate_data.blender")
               for imported in imports_of(path) if imported.startswith("anymate_data.blender")]
    assert not outside, "\n".join(outside)


def test_only_the_recipe_runner_and_the_command_line_import_the_testing_package():
    # The layers say it (testing sits above the stages); this names the product packages outright.
    importers = {module_name(path) for path in sorted(PACKAGE.rglob("*.py"))
                 if not module_name(path).startswith("anymate_data.testing")
                 and any(i.startswith("anymate_data.testing") for i in imports_of(path))}
    assert importers <= {"anymate_data.recipe"} and not any(m.startswith(("anymate_data.fetch", "anymate_data.stages"))
                                                           for m in importers), importers


def test_the_test_sees_an_upward_import():
    # The checker itself: a stage importing the CLI is found.
    assert layer_of("anymate_data.cli.app") > layer_of("anymate_data.stages.extract")
    assert layer_of("anymate_data.run.atomic") < layer_of("anymate_data.run.engine")
    assert layer_of("anymate_data.testing.mirror") > layer_of("anymate_data.stages.fetch") > layer_of("anymate_data.fetch")
