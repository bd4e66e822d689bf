"""The package imports, and its non-Blender parts work, without bpy, ray or torch."""

import subprocess
import sys
import textwrap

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


def test_export_without_torch_names_the_extra(tmp_path):
    (tmp_path / "run.json").write_text("{}")
    code = BLOCKER.split("import anymate_data")[0] + (
        f"from anymate_data.cli.app import main\nsys.exit(main(['export', {str(tmp_path)!r}, '--format', 'anymate', '--out', {str(tmp_path / 'out')!r}]))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 2, proc.stderr
    assert "pip install 'anymate-data[train]'" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
