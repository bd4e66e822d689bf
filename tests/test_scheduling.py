"""Scheduling in one place (docs/ARCHITECTURE.md): the engine's executors are the only code that starts
pools of processes or threads for work; the one exception, the objaverse downloaders' own pool, is
entered from one module, fetch/download.py (docs/FETCH.md says why it stays)."""

import ast

from test_layering import PACKAGE, module_name

# Who may call what: the executors schedule the engine's tasks; download.py hands downloads to the package.
ALLOWED = {"ThreadPoolExecutor": "anymate_data.executors", "ProcessPoolExecutor": "anymate_data.executors",
           "Pool": "anymate_data.executors", "download_objects": "anymate_data.fetch.download"}


def calls_of(path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Call):
            func = node.func
            name = func.id if isinstance(func, ast.Name) else func.attr if isinstance(func, ast.Attribute) else ""
            if name in ALLOWED:
                found.add(name)
    return found


def test_only_the_executors_start_pools_and_only_download_py_enters_the_packages_pool():
    misplaced = [f"{module_name(path)} calls {name}" for path in sorted(PACKAGE.rglob("*.py"))
                 for name in sorted(calls_of(path)) if not module_name(path).startswith(ALLOWED[name])]
    assert not misplaced, "\n".join(misplaced)
    assert "download_objects" in calls_of(PACKAGE / "fetch" / "download.py")  # the check sees a call
