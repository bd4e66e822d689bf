"""The package imports, and its non-Blender parts work, without bpy, ray or torch."""

import subprocess
import sys
import textwrap
import zipfile

from conftest import REPO

BLOCKER = textwrap.dedent(
    """
    import importlib.abc, pkgutil, sys

    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in ("bpy", "ray", "torch", "mathutils"):
                raise ImportError(f"{name} blocked for this test")
            return None

    sys.meta_path.insert(0, Block())
    import anymate_data
    skipped = ("anymate_data.blender", "anymate_data.train")
    imported = []
    for module in pkgutil.walk_packages(anymate_data.__path__, "anymate_data."):
        if module.name.startswith(skipped) or module.name == "anymate_data.__main__":
            continue
        __import__(module.name)
        imported.append(module.name)
    print(len(imported))
    """
)


def test_every_module_outside_blender_imports_without_bpy_ray_torch():
    proc = subprocess.run([sys.executable, "-c", BLOCKER], capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    assert int(proc.stdout.strip()) >= 15


def test_cli_help_works_without_bpy_ray_torch():
    code = BLOCKER.split("import anymate_data")[0] + (
        "from anymate_data.cli.app import main\nsys.exit(main(['--help']))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    assert "extract" in proc.stdout


def test_export_writes_its_files_without_torch(tmp_path):
    """The Anymate export needs no torch (anymate_data.export.torch_file writes torch's format): with
    torch, bpy and ray blocked it writes both splits' files."""
    from pipeline_fixtures import write_extracted
    from rigs import chain_rig

    from anymate_data.config import Config
    from anymate_data.run.engine import run_stage
    from anymate_data.run.layout import RunDir
    from anymate_data.stages.filter import FilterStage
    from anymate_data.stages.measure import MeasureStage
    from anymate_data.stages.shard import ShardStage

    base = Config()
    config = type(base)(run=type(base.run)(workers=1, task_buckets=2),
                        filter=type(base.filter)(test_fraction=0.5), shard=type(base.shard)(points=8192))
    run = RunDir(tmp_path / "run")
    write_extracted(run, {f"chain_{n}": chain_rig(n_bones=n, seed=n) for n in (10, 12, 14, 16)}, config=config)
    for stage in (MeasureStage(), FilterStage(), ShardStage()):
        run_stage(stage, run, config, quiet=True)
    out = tmp_path / "out"
    code = BLOCKER.split("import anymate_data")[0] + (
        "from anymate_data.cli.app import main\n"
        f"sys.exit(main(['export', {str(run.root)!r}, '--format', 'anymate', '--out', {str(out)!r}]))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    for name in ("Anymate_train_0.pt", "Anymate_test.pt"):
        with zipfile.ZipFile(out / name) as archive:
            assert any(entry.endswith("/data.pkl") for entry in archive.namelist()), name
