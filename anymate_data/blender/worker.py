"""The Blender worker: one long-lived process that imports bpy once and serves jobs over stdin/stdout.

Started by anymate_data.workers.pool as `python -I -m anymate_data.blender.worker` (isolated mode:
no PYTHON* variables, no user site, and neither the working directory nor the script's folder on
sys.path, so a planted `numpy.py` is never imported); synth's workers run with `-s -P` and a fixed
PYTHONHASHSEED instead (see workers.pool.worker_command). Protocol: one JSON object per line.

    request: {"job": "<id>", "kind": "extract" | "synth" | "ping" | ..., "params": {...}, "log": "<path>"}
    reply:   {"job": "<id>", "status": "ok" | "dropped" | "failed", "reason": str | None,
              "error": str | None, "result": {...}, "seconds": float}

The protocol lives on duplicates of fds 0 and 1. The real fds are repointed with dup2, so that C code
(Blender's importers print their ERROR lines with printf) writes where Python does: fd 0 reads
/dev/null, fds 1 and 2 append to the job's log during a job and go to /dev/null between jobs.
Before the first job fds 1 and 2 go to the stderr the supervisor gave us, so that a failing
`import bpy` leaves its traceback there.
"""

from __future__ import annotations

import ctypes
import gc
import importlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import traceback
import weakref

from anymate_data.errors import AssetOutcome

# Handlers by job kind, "module:function", imported on first use: the stages' handlers live in
# modules that import bpy themselves, and a missing or broken handler fails only its own jobs.
HANDLERS = {
    "extract": "anymate_data.blender.extract:extract_asset",
    "synth": "anymate_data.blender.synth:synth_asset",
}

# Kinds that never touch the scene, or whose handler resets it first (extract's `import_asset`), skip
# the worker's reset.
SCENE_FREE_KINDS = {"ping", "extract"}

# The `selftest` kind (sleep, allocate, crash on demand) exists only in workers started with this
# variable set to 1: the supervisor's tests use it to drive the real process machinery.
SELFTEST_ENV = "ANYMATE_WORKER_SELFTEST"
# The private directory the supervisor made for us (our cwd, HOME and TMPDIR). Normally the supervisor
# removes it; when the supervisor itself died, we do.
PRIVATE_DIR_ENV = "ANYMATE_WORKER_DIR"
PRIVATE_DIR_PREFIX = "anymate-worker-"
CPU_ENV = "ANYMATE_WORKER_CPU"  # the CPU to hold to, when the supervisor pins its workers
# Job kinds (comma-separated) whose handlers are made ready before the first ping is answered.
PRELOAD_ENV = "ANYMATE_WORKER_PRELOAD"

TRACEBACK_FRAMES = 8
PARENT_CHECK_INTERVAL_S = 0.5

_libc = ctypes.CDLL(None, use_errno=True)


class UnknownJobKind(Exception):
    """A request named a kind this worker has no handler for."""


class ProtocolStreams:
    """The request/reply pipes, moved off fds 0/1, and the fd plumbing for per-job logs."""

    def __init__(self):
        self.requests = os.fdopen(os.dup(0), "rb")
        self.replies = os.fdopen(os.dup(1), "wb")
        self.devnull = os.open(os.devnull, os.O_RDWR)
        os.dup2(self.devnull, 0)
        # A file-backed C stdout is fully buffered: a segfault would lose the importer's last lines.
        _set_c_stdout_line_buffered()
        sys.stdout.reconfigure(line_buffering=True)
        # Until the first job, C and Python output goes to the supervisor's startup log (our fd 2).
        self.point_output_at(2)

    def point_output_at(self, fd: int) -> None:
        """Send fds 1 and 2 (Python's and C's stdout/stderr) to `fd`, flushing what is buffered first."""
        sys.stdout.flush()
        sys.stderr.flush()
        _libc.fflush(None)
        if fd != 1:
            os.dup2(fd, 1)
        if fd != 2:
            os.dup2(fd, 2)

    def send(self, reply: dict) -> None:
        self.replies.write(json.dumps(reply).encode() + b"\n")
        self.replies.flush()


def _set_c_stdout_line_buffered() -> None:
    try:
        c_stdout = ctypes.c_void_p.in_dll(_libc, "stdout")
        _libc.setvbuf(c_stdout, None, 1, 0)  # 1 = _IOLBF
    except (ValueError, AttributeError):
        pass  # not glibc: keep the default buffering, fflush at the end of each job still applies


def exit_when_orphaned() -> None:
    """Kill our process group when the supervisor dies, even if a job hangs.

    An idle worker sees EOF on its request pipe; a busy one would run on. (PR_SET_PDEATHSIG is not
    usable: it fires when the *thread* that started us exits, and pools start workers from any thread.)
    """
    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(PARENT_CHECK_INTERVAL_S)
            if os.getppid() != parent:
                remove_private_dir()
                os.killpg(os.getpgrp(), signal.SIGKILL)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def remove_private_dir() -> None:
    private_dir = os.environ.get(PRIVATE_DIR_ENV, "")
    if os.path.basename(private_dir).startswith(PRIVATE_DIR_PREFIX):  # never a folder of someone else
        shutil.rmtree(private_dir, ignore_errors=True)


class Handlers:
    """Finds the function for a job kind, importing its module on first use."""

    def __init__(self, bpy, selftest: bool):
        self._functions = {"ping": lambda params: {"blender": bpy.app.version_string, "pid": os.getpid()}}
        if selftest:
            self._functions["selftest"] = selftest_job

    def find(self, kind):
        if kind not in self._functions:
            if kind not in HANDLERS:
                raise UnknownJobKind(f"no handler for job kind {kind!r}")
            module_name, function_name = HANDLERS[kind].split(":")
            self._functions[kind] = getattr(importlib.import_module(module_name), function_name)
        return self._functions[kind]

    def preload(self, kind: str) -> None:
        """Import the handler of `kind` and run its module's `warm_up()`, if it has one, so that the
        first job does not pay what every process pays once (module imports, Blender's first factory
        reset). A handler that fails here prints why and fails its own jobs later, as without it."""
        try:
            function = self.find(kind)
            warm_up = getattr(sys.modules[function.__module__], "warm_up", None)
            if warm_up is not None:
                warm_up()
        except Exception:  # noqa: BLE001
            traceback.print_exc(limit=-TRACEBACK_FRAMES)


_factory_reset_done = False


def reset_blender(bpy) -> None:
    """An empty scene of Blender's built-in startup file, so that nothing of the previous asset (or a
    half-failed import) leaks.

    The first reset of a process loads factory settings whole: preferences and add-ons too. Later ones
    reload only the built-in startup file, with the preferences kept: no asset changes them (no code
    from an asset runs), and re-registering every add-on is most of a factory reset's cost.
    """
    global _factory_reset_done
    if _factory_reset_done:
        bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    else:
        bpy.ops.wm.read_factory_settings(use_empty=True)
        _factory_reset_done = True
    # Off by default today; set after every reset so that no Python from an asset ever runs.
    bpy.context.preferences.filepaths.use_scripts_auto_execute = False


def open_log(path: str | None, streams: ProtocolStreams) -> int:
    if not path:
        return os.dup(streams.devnull)
    return os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND | os.O_CLOEXEC, 0o644)


def run_job(request: dict, bpy, handlers: Handlers, streams: ProtocolStreams) -> dict:
    """Run one request; every outcome, including a bug of ours, becomes a reply."""
    started = time.perf_counter()
    kind = request.get("kind")
    status, reason, error, result = "ok", None, None, {}
    log_fd = None
    try:
        log_fd = open_log(request.get("log"), streams)
        streams.point_output_at(log_fd)
        if kind not in SCENE_FREE_KINDS:
            reset_blender(bpy)
        result = handlers.find(kind)(request.get("params") or {})
        if not isinstance(result, dict):
            raise TypeError(f"handler for {kind!r} returned {type(result).__name__}, not dict")
        json.dumps(result)  # fail here, as this job's error, rather than while replying
    except AssetOutcome as outcome:
        status, reason, error, result = outcome.status, outcome.reason, outcome.message or None, {}
    # Any bug of a handler or an importer (sys.exit included) ends this job only, never the worker.
    except (Exception, SystemExit) as exc:  # noqa: BLE001
        traceback.print_exc(limit=-TRACEBACK_FRAMES)
        status, reason, error, result = "failed", f"internal_error:{type(exc).__name__}", str(exc), {}
    finally:
        streams.point_output_at(streams.devnull)
        if log_fd is not None:
            os.close(log_fd)
    return {"job": request.get("job"), "status": status, "reason": reason, "error": error,
            "result": result, "seconds": time.perf_counter() - started}


def settle_garbage() -> None:
    """Collect a job's cyclic garbage, then exempt what survives from later collections.

    What outlives a job is nearly all long-lived: bpy's and the importers' modules, caches. Python's
    full collections would otherwise traverse all of it again and again during every import (a tenth
    of a job's time); frozen, it is never traversed, and a job's own garbage is collected here, after
    its reply has gone. Frozen objects are still freed when nothing refers to them.
    """
    gc.collect()
    gc.freeze()


def serve(bpy, handlers: Handlers, streams: ProtocolStreams) -> None:
    """Answer requests until the supervisor closes our stdin."""
    for line in streams.requests:
        try:
            request = json.loads(line)
            if not isinstance(request, dict):
                raise TypeError("a request must be a JSON object")
        except (ValueError, TypeError) as exc:
            streams.send({"job": None, "status": "failed", "reason": "internal_error:BadRequest",
                          "error": str(exc), "result": {}, "seconds": 0.0})
            continue
        streams.send(run_job(request, bpy, handlers, streams))
        settle_garbage()


def hold_to_cpu() -> None:
    """Bind this process, and so every thread it starts later, to the CPU the supervisor chose."""
    cpu = os.environ.get(CPU_ENV)
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {int(cpu)})


def main() -> None:
    hold_to_cpu()
    streams = ProtocolStreams()
    exit_when_orphaned()
    import bpy  # after the fd moves: whatever Blender prints while starting must not reach the protocol

    handlers = Handlers(bpy, selftest=os.environ.get(SELFTEST_ENV) == "1")
    # Before the first ping is answered, so that it counts as start-up, not as the first asset's time.
    for kind in filter(None, os.environ.get(PRELOAD_ENV, "").split(",")):
        handlers.preload(kind)
    settle_garbage()
    streams.point_output_at(streams.devnull)
    serve(bpy, handlers, streams)
    # EOF on requests: the supervisor is gone (it kills us rather than closing the pipe when it is not).
    remove_private_dir()
    gc.unfreeze()  # with objects still frozen, Blender's exit hangs (seen once a class was defined)


# ---------------------------------------------------------------------------------------------------
# selftest: misbehaviour on demand, for the supervisor's tests (enabled only by ANYMATE_WORKER_SELFTEST=1)

ALLOCATION_CHUNK_MB = 64
_SELFTEST_EXCEPTIONS = {"AssetDropped", "AssetFailed", "ValueError", "SystemExit"}

_CHILD_ALLOCATE = """
import sys, time
chunks = []
for _ in range(int(sys.argv[1]) // 64):
    chunk = bytearray(64 << 20)
    chunk[::4096] = b"\\x01" * len(range(0, 64 << 20, 4096))
    chunks.append(chunk)
time.sleep(float(sys.argv[2]))
"""


def selftest_job(params: dict) -> dict:
    """Do, in this order, whatever `params` asks, then report facts about this process.

    print: str          written without a newline through C's printf, fd 2 and Python's print
    allocate_mb: int     allocate and touch that much memory (64 MB at a time), held until return
    child_allocate_mb: int  a child process of ours allocates that much; we wait for it
    sleep_s: float       sleep
    import_fbx: str      import that file with Blender's own FBX importer (untrusted-file behaviour)
    raise: str           AssetDropped | AssetFailed (with `reason`) | ValueError | SystemExit
    signal: str          send ourselves that signal (SIGSEGV, SIGKILL, ...)
    cycle: bool          leave a reference cycle behind as garbage (the result of a later job says
                         whether it is still alive)
    modules: list[str]   the result says which of these modules this process has imported
    """
    started_at = time.time()  # wall clock, comparable across processes: tests check overlaps
    if "print" in params:
        text = params["print"].encode()
        _libc.printf(b"%s", text)
        os.write(2, b"fd2:" + text + b"\n")
        print("python:" + params["print"])
    held = []
    for _ in range(int(params.get("allocate_mb", 0)) // ALLOCATION_CHUNK_MB):
        chunk = bytearray(ALLOCATION_CHUNK_MB << 20)
        chunk[::4096] = b"\x01" * len(range(0, len(chunk), 4096))  # touch every page: RSS, not just VSZ
        held.append(chunk)
    if params.get("child_allocate_mb"):
        hold_s = str(params.get("sleep_s", 0))
        subprocess.run([sys.executable, "-I", "-c", _CHILD_ALLOCATE, str(params["child_allocate_mb"]), hold_s],
                       check=True)
    elif params.get("sleep_s"):
        time.sleep(float(params["sleep_s"]))
    if "import_fbx" in params:
        import bpy

        bpy.ops.import_scene.fbx(filepath=params["import_fbx"])
    if "raise" in params:
        _raise_on_demand(params["raise"], params.get("reason", "selftest"), params.get("message", ""))
    if "signal" in params:
        os.kill(os.getpid(), signal.Signals[params["signal"]])
        time.sleep(5)  # a handled or ignored signal falls through to a timeout, never to "ok"
    if params.get("cycle"):
        garbage = _Cycle()
        garbage.self = garbage
        _CYCLES_LEFT.append(weakref.ref(garbage))
        del garbage
    import numpy  # the tests check which numpy.py this is

    return {"cycles_alive": sum(ref() is not None for ref in _CYCLES_LEFT), "frozen_objects": gc.get_freeze_count(),
            "cpus": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "pid": os.getpid(), "cwd": os.getcwd(), "isolated": bool(sys.flags.isolated),
            "numpy_file": numpy.__file__, "allocated_mb": len(held) * ALLOCATION_CHUNK_MB,
            "started_at": started_at, "ended_at": time.time(),
            "modules_imported": [name for name in params.get("modules", []) if name in sys.modules]}


class _Cycle:
    """An object that can be weakly referenced and hold itself."""


_CYCLES_LEFT: list = []  # weak references to the garbage that `cycle` jobs left


def _raise_on_demand(name: str, reason: str, message: str) -> None:
    from anymate_data.errors import AssetDropped, AssetFailed

    if name not in _SELFTEST_EXCEPTIONS:
        raise ValueError(f"selftest cannot raise {name!r}")
    if name == "AssetDropped":
        raise AssetDropped(reason, message)
    if name == "AssetFailed":
        raise AssetFailed(reason, message)
    if name == "SystemExit":
        sys.exit(3)
    raise ValueError(message or "selftest error")


if __name__ == "__main__":
    main()
