"""Supervisor of Blender worker processes: per-job timeouts, a memory cap, crashes, recycling.

No bpy here. A `BlenderWorker` is one `python -I -m anymate_data.blender.worker` process (protocol:
anymate_data/blender/worker.py and docs/ARCHITECTURE.md, "Blender workers"). While a job runs, the
thread that called `run` watches three things: the reply pipe, the worker's exit, and the resident
memory of the worker's whole session (polled from /proc every ~50 ms). On a timeout or a memory breach
it SIGKILLs the session; a worker that died, or was killed, is reaped and never reused. An asset that
misbehaves therefore costs its own job (status `failed`, reason `timeout`, `memory_limit` or
`crashed:<SIGNAL>`) and one worker start, nothing else.

`WorkerPool` shares a few workers between threads: `run` blocks until a worker is free, starts
workers lazily, replaces dead ones and recycles each after `recycle_after` jobs. A worker that cannot
start is the pool's problem, not the asset's: `WorkerStartError` after one retry.

A worker killed outright together with its supervisor leaves its private directory behind (Ray's
raylet SIGKILLs its workers' children when Ray shuts down); the next worker started on the machine
removes it (`remove_stale_private_dirs`).

Not covered: a process that leaves the worker's session (setsid) escapes the cap and the kill; an
orphan of a killed worker is reaped by init, not by us.
"""

from __future__ import annotations

import contextlib
import fcntl
import itertools
import json
import math
import os
import selectors
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import threading
import time
import weakref
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Self

from anymate_data.config import ExtractSection
from anymate_data.workers.processes import SessionMemory, kill_session, read_stat

# The per-job limits' defaults are the configuration's (`[extract]`), defined there once.
_EXTRACT = ExtractSection()

WORKER_MODULE = "anymate_data.blender.worker"
# Names shared with anymate_data/blender/worker.py (not imported from there: only worker processes
# import anymate_data.blender).
PRIVATE_DIR_ENV = "ANYMATE_WORKER_DIR"
PRIVATE_DIR_PREFIX = "anymate-worker-"
CPU_ENV = "ANYMATE_WORKER_CPU"
PRELOAD_ENV = "ANYMATE_WORKER_PRELOAD"
WORKER_PID_FILE = "worker.pid"  # in the private dir: which process the dir belongs to
STATUSES = ("ok", "dropped", "failed")
LOG_TAIL_BYTES = 4096
START_ATTEMPTS = 2
# After the worker closes its reply pipe, how long it may take to exit on its own before we kill it
# (its real exit code is more useful in the record than our SIGKILL).
EXIT_GRACE_S = 1.0
STARTUP_LOG_TAIL_BYTES = 2000


@dataclass(frozen=True)
class WorkerConfig:
    """How workers are started and held to account."""

    timeout_s: float = _EXTRACT.timeout_s  # wall clock per job, from request to reply
    memory_limit_mb: int = _EXTRACT.memory_limit_mb  # resident memory of the worker and its children together
    recycle_after: int = _EXTRACT.recycle_after  # jobs per worker before it is replaced (bounds leaks in Blender)
    startup_timeout_s: float = 60.0  # process start + `import bpy` + the first ping
    python: str = field(default_factory=lambda: sys.executable)  # must have bpy and anymate_data
    extra_env: Mapping[str, str] = field(default_factory=dict)  # added to the worker's minimal env
    # A fixed seed for Python's str hash, for workers whose output must not depend on the process
    # (synth: the FBX exporter orders and names objects by hash()). None: randomized, as for assets.
    hash_seed: int | None = None
    crash_retries: int = 0  # pool only: rerun a job that crashed its worker on a fresh worker
    poll_interval_s: float = 0.05  # memory and liveness checks while a job runs
    # Pool only: each worker on a CPU that no other worker of this machine holds (`claim_free_cpu`),
    # unpinned when none is free. One process spreading Blender's threads over both cores of a
    # 2-core machine ran its jobs slower than when held to one core.
    pin_cpus: bool = False
    # Job kinds whose handlers each worker makes ready while it starts (imports, the importers' first
    # use), so that this is paid as start-up, while the supervisor still lists the work.
    preload: tuple[str, ...] = ()


@dataclass(frozen=True)
class JobResult:
    status: str  # ok | dropped | failed
    reason: str | None  # a reason code, e.g. too_few_bones, timeout, memory_limit, crashed:SIGSEGV
    error: str | None  # a human message
    result: dict  # the handler's return value ({} unless ok)
    seconds: float  # wall clock seen by the supervisor, request to reply (or to the kill)
    log_tail: str  # the last ~4 KB the job wrote to its log (fd 1 and 2 of the worker)
    worker_pid: int

    @property
    def ok(self) -> bool:
        return self.status == "ok"


class WorkerError(RuntimeError):
    """A problem of the worker machinery itself, not of an asset."""


class WorkerStartError(WorkerError):
    """A Blender worker could not be started (wrong python, bpy missing, import crash, too slow)."""


class WorkerClosed(WorkerError):
    """The worker or its pool was closed, possibly while a job was running."""


class _JobLost(Exception):
    """The worker ended (or was ended) before replying; the job fails with this reason."""

    def __init__(self, reason: str, error: str):
        super().__init__(f"{reason}: {error}")
        self.reason = reason
        self.error = error


def worker_command(config: WorkerConfig) -> list[str]:
    """Isolated mode (-I: no PYTHON* variables, no user site, no script folder on the path). -I
    would also ignore PYTHONHASHSEED, so a fixed hash seed runs with -s -P instead: the same but for
    reading the environment, which `worker_env` builds from nothing anyway."""
    if config.hash_seed is None:
        return [config.python, "-I", "-m", WORKER_MODULE]
    return [config.python, "-s", "-P", "-m", WORKER_MODULE]


def worker_env(private_dir: Path, extra_env: Mapping[str, str], hash_seed: int | None = None,
               cpu: int | None = None, preload: tuple[str, ...] = ()) -> dict[str, str]:
    """A minimal environment: nothing of the caller's leaks in (HOME points at the private dir, so no
    user Blender config or startup scripts are read either)."""
    env = {
        "PATH": "/usr/local/bin:/usr/bin:/bin",
        "HOME": str(private_dir),
        "TMPDIR": str(private_dir),
        "LANG": "C.UTF-8",
        "LC_ALL": "C.UTF-8",
        # One worker per core: BLAS threads would only fight Blender's (a 4x4 LAPACK call took ~1 ms).
        "OPENBLAS_NUM_THREADS": "1",
        "OMP_NUM_THREADS": "1",
        PRIVATE_DIR_ENV: str(private_dir),
    }
    env.update(extra_env)
    if hash_seed is not None:
        env["PYTHONHASHSEED"] = str(hash_seed)
    if cpu is not None:
        env[CPU_ENV] = str(cpu)  # the worker binds itself to it before it starts a thread
    if preload:
        env[PRELOAD_ENV] = ",".join(preload)
    return env


_OWN_PRIVATE_DIRS: set[str] = set()  # the private dirs of this process's workers, until released


def remove_stale_private_dirs() -> None:
    """Remove the private directories (in the temp dir) of workers that no longer run. Only ours: our
    prefix, our uid, and a recorded worker pid that is not a live process. Kept: a directory without
    its pid file (its worker is starting right now) and the directories of this process's own workers
    (a killed one's supervisor may still read its log)."""
    try:
        entries = list(os.scandir(tempfile.gettempdir()))
    except OSError:
        return
    for entry in entries:
        if not entry.name.startswith(PRIVATE_DIR_PREFIX) or entry.path in _OWN_PRIVATE_DIRS:
            continue
        try:
            if not entry.is_dir(follow_symlinks=False) or entry.stat(follow_symlinks=False).st_uid != os.getuid():
                continue
            pid = int(Path(entry.path, WORKER_PID_FILE).read_text())
        except (OSError, ValueError):
            continue
        if not _process_runs(pid):
            shutil.rmtree(entry.path, ignore_errors=True)


def _process_runs(pid: int) -> bool:
    """Alive and not a zombie (a dead worker whose new parent has not reaped it yet)."""
    stat = read_stat(pid)
    return stat is not None and stat.state != "Z"


class CpuClaim:
    """One CPU of this machine held for one worker: an exclusive lock on a file of that CPU's, which
    the kernel releases when the holder's process dies, whatever kills it."""

    def __init__(self, cpu: int, fd: int):
        self.cpu = cpu
        self._fd: int | None = fd

    def release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)  # closing the only descriptor drops its lock


CPU_CLAIMS_DIR_PREFIX = "anymate-cpu-claims-"


def claim_free_cpu() -> CpuClaim | None:
    """The first CPU this process may run on that no worker of this user on this machine holds, or
    None when every one is held. One rule for every supervisor: the local executor's threads, each Ray
    worker process, two runs at once."""
    if not hasattr(os, "sched_getaffinity"):
        return None
    folder = Path(tempfile.gettempdir()) / f"{CPU_CLAIMS_DIR_PREFIX}{os.getuid()}"
    try:
        folder.mkdir(mode=0o700, exist_ok=True)
        found = os.lstat(folder)
    except OSError:
        return None
    if not stat.S_ISDIR(found.st_mode) or found.st_uid != os.getuid():  # a link, or someone else's
        return None
    for cpu in sorted(os.sched_getaffinity(0)):
        try:
            fd = os.open(folder / f"{cpu}.lock", os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW, 0o600)
        except OSError:
            return None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # held by another worker
            os.close(fd)
            continue
        return CpuClaim(cpu, fd)
    return None


class BlenderWorker:
    """One worker process. `run` serves one job at a time; `close` may be called from any thread."""

    def __init__(self, config: WorkerConfig | None = None, cpu_claim: CpuClaim | None = None):
        self.config = config or WorkerConfig()
        self._cpu_claim = cpu_claim
        self.cpu = cpu_claim.cpu if cpu_claim else None  # the CPU the process holds itself to; None: any
        self.pid: int | None = None
        self.blender_version: str | None = None
        self.start_seconds: float | None = None
        self.jobs_done = 0
        self._process: subprocess.Popen | None = None
        self._private_dir: Path | None = None
        self._memory: SessionMemory | None = None
        self._pending = bytearray()  # reply bytes read but not yet a full line
        self._job_numbers = itertools.count(1)
        self._lock = threading.Lock()
        self._closing = False
        self._busy = False
        self._released = False

    def __repr__(self) -> str:
        return f"BlenderWorker(pid={self.pid}, jobs_done={self.jobs_done}, alive={self.alive})"

    @property
    def alive(self) -> bool:
        """Started, not closed, and not dead (also notices a worker killed while idle)."""
        return (self._process is not None and self._process.returncode is None and not self._closing
                and not self._has_exited())

    def start(self) -> BlenderWorker:
        """Start the process and wait for its first ping; raise WorkerStartError if it does not answer."""
        started = time.monotonic()
        with self._lock:
            if self._closing:
                raise WorkerClosed("worker closed before it started")
            remove_stale_private_dirs()
            self._private_dir = Path(tempfile.mkdtemp(prefix=PRIVATE_DIR_PREFIX))
            _OWN_PRIVATE_DIRS.add(str(self._private_dir))
            startup_log = self._private_dir / "startup.log"
            try:
                with open(startup_log, "wb") as stderr:
                    self._process = subprocess.Popen(
                        worker_command(self.config),
                        cwd=self._private_dir,  # never the caller's folder: it may hold planted modules
                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=stderr,
                        start_new_session=True,  # its own process group and session: killed as a unit
                        env=worker_env(self._private_dir, self.config.extra_env, self.config.hash_seed, self.cpu,
                                       self.config.preload),
                    )
            except OSError as exc:
                self._remove_private_dir()
                raise WorkerStartError(f"cannot run {self.config.python}: {exc}") from exc
            self.pid = self._process.pid
            (self._private_dir / WORKER_PID_FILE).write_text(str(self.pid))
            self._memory = SessionMemory(self.pid)
        try:
            ping = self._job("ping", {}, startup_log, self.config.startup_timeout_s)
            if not ping.ok:
                raise WorkerStartError(
                    f"Blender worker ({' '.join(worker_command(self.config))}) did not start: "
                    f"{ping.reason}: {ping.error}; its output ends with: {ping.log_tail[-STARTUP_LOG_TAIL_BYTES:]!r}")
        except BaseException:
            self.close()
            raise
        self.blender_version = ping.result.get("blender")
        self.start_seconds = time.monotonic() - started
        return self

    def run(self, kind: str, params: dict | None = None, log_path: str | os.PathLike | None = None,
            timeout_s: float | None = None) -> JobResult:
        """Run one job. Its log (fd 1 and 2 of the worker) is appended to `log_path`, or to a scratch
        file when None; `timeout_s` overrides the config's for this job."""
        if not self.alive:
            raise WorkerClosed(f"worker {self.pid} is not running; start a new one")
        result = self._job(kind, params or {}, log_path, timeout_s or self.config.timeout_s)
        self.jobs_done += 1
        return result

    def close(self) -> None:
        """Kill the worker's session and reap it; free its pipes and private directory. Idempotent."""
        with self._lock:
            self._closing = True
            busy = self._busy
        self._kill()
        if not busy:  # else the thread running the job frees them when it sees the worker gone
            self._release_resources()

    # -- one job -------------------------------------------------------------------------------------

    def _job(self, kind: str, params: dict, log_path, timeout_s: float) -> JobResult:
        job_id = f"{self.pid}-{next(self._job_numbers)}"
        log = self._prepare_log(log_path)
        log_offset = _file_size(log)
        # os.fspath: Path values are fine in params, anything else that JSON cannot hold is a TypeError.
        request = {"job": job_id, "kind": kind, "params": params, "log": str(log)}
        line = (json.dumps(request, default=os.fspath) + "\n").encode()
        with self._lock:
            if self._closing:
                raise WorkerClosed(f"worker {self.pid} is closed")
            if self._busy:
                raise WorkerError(f"worker {self.pid} is already running a job")
            self._busy = True
        started = time.monotonic()
        try:
            try:
                reply = self._exchange(line, job_id, timeout_s)
                status, reason, error = reply["status"], reply.get("reason"), reply.get("error")
                result = reply.get("result") or {}
            except _JobLost as lost:
                status, reason, error, result = "failed", lost.reason, lost.error, {}
            except BaseException:
                # Interrupted while the job may still run (KeyboardInterrupt...): its reply would
                # reach the next job, so this worker is done.
                self._kill()
                raise
            seconds = time.monotonic() - started
            log_tail = _read_tail(log, log_offset, LOG_TAIL_BYTES)
        finally:
            self._end_job()
        return JobResult(status, reason, error, result, seconds, log_tail, self.pid)

    def _prepare_log(self, log_path) -> Path:
        if log_path is None:
            scratch = self._private_dir / "job.log"
            scratch.unlink(missing_ok=True)
            return scratch
        # Absolute: the worker's working directory is not ours.
        log = Path(log_path).absolute()
        log.parent.mkdir(parents=True, exist_ok=True)
        return log

    def _exchange(self, line: bytes, job_id: str, timeout_s: float) -> dict:
        """Send one request and wait for its reply while enforcing the timeout and the memory cap."""
        deadline = time.monotonic() + timeout_s
        memory_limit = self.config.memory_limit_mb << 20
        try:
            self._process.stdin.write(line)
            self._process.stdin.flush()
        except (BrokenPipeError, ValueError):  # ValueError: pipe already closed by close()
            raise self._lost_after_exit() from None
        reply_fd = self._process.stdout.fileno()
        with selectors.DefaultSelector() as selector:
            selector.register(reply_fd, selectors.EVENT_READ)
            while True:
                reply = self._take_line()
                if reply is not None:
                    return self._parse_reply(reply, job_id)
                if self._closing:
                    raise WorkerClosed(f"worker {self.pid} was closed while a job ran")
                if self._has_exited():
                    raise self._lost_after_exit()
                rss = self._memory.rss_bytes()
                if rss > memory_limit:
                    self._kill()
                    raise _JobLost("memory_limit", f"worker used {math.ceil(rss / 2**20)} MB of memory, "
                                                   f"over the {self.config.memory_limit_mb} MB cap")
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    self._kill()
                    raise _JobLost("timeout", f"no reply within {timeout_s:g} s")
                if selector.select(min(self.config.poll_interval_s, remaining)):
                    chunk = os.read(reply_fd, 1 << 16)
                    if not chunk:  # the worker closed its end: it is exiting or gone
                        self._wait_for_exit(EXIT_GRACE_S)
                        raise self._lost_after_exit()
                    self._pending += chunk

    def _take_line(self) -> bytes | None:
        end = self._pending.find(b"\n")
        if end < 0:
            return None
        line = bytes(self._pending[:end])
        del self._pending[:end + 1]
        return line

    def _parse_reply(self, line: bytes, job_id: str) -> dict:
        try:
            reply = json.loads(line)
        except ValueError:
            reply = None
        if not isinstance(reply, dict) or reply.get("job") != job_id or reply.get("status") not in STATUSES:
            # Nothing but our worker loop writes to this pipe: the worker cannot be trusted any more.
            self._kill()
            raise _JobLost("crashed:protocol", f"unexpected reply from the worker: {line[:300]!r}")
        return reply

    # -- process lifetime ------------------------------------------------------------------------------

    def _has_exited(self) -> bool:
        """Whether the worker has exited, without reaping it (its pid must stay ours until we kill the
        rest of its session)."""
        try:
            return os.waitid(os.P_PID, self.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None
        except ChildProcessError:  # already reaped by close() in another thread
            return True

    def _wait_for_exit(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while not self._has_exited() and time.monotonic() < deadline:
            time.sleep(0.01)

    def _lost_after_exit(self) -> Exception:
        """The exception for a worker that died on its own: kill what is left of its session, reap it."""
        self._kill()
        if self._closing:
            return WorkerClosed(f"worker {self.pid} was closed while a job ran")
        code = self._process.returncode
        if code < 0:
            try:
                name = signal.Signals(-code).name
            except ValueError:
                name = f"signal{-code}"
            return _JobLost(f"crashed:{name}", f"the worker was killed by {name}")
        return _JobLost(f"crashed:exit{code}", f"the worker exited with code {code}")

    def signal_kill(self) -> None:
        """Begin `close`: mark the worker closed (so that a job running on it raises WorkerClosed
        rather than reporting a crash) and SIGKILL its process group without waiting for it to die, so
        that several workers die at once; `close` then kills the rest of the session and reaps it."""
        with self._lock:
            self._closing = True
            if self._process is not None and self._process.returncode is None:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(self.pid, signal.SIGKILL)  # unreaped: the pid still names our worker

    def _kill(self) -> None:
        """SIGKILL the worker's whole session, then reap the worker. Idempotent."""
        with self._lock:
            if self._process is None or self._process.returncode is not None:
                return
            kill_session(self.pid)  # before the reap, while the session id cannot be reused
            self._process.wait()

    def _end_job(self) -> None:
        with self._lock:
            self._busy = False
            finished = self._closing or self._process.returncode is not None
        if finished:
            self._release_resources()

    def _release_resources(self) -> None:
        with self._lock:
            if self._released:
                return
            self._released = True
        if self._process is not None:
            for pipe in (self._process.stdin, self._process.stdout):
                try:
                    pipe.close()
                except OSError:  # a request still buffered for a dead worker
                    pass
        if self._private_dir is not None:
            self._remove_private_dir()
        if self._cpu_claim is not None:
            self._cpu_claim.release()

    def _remove_private_dir(self) -> None:
        shutil.rmtree(self._private_dir, ignore_errors=True)
        _OWN_PRIVATE_DIRS.discard(str(self._private_dir))


class WorkerPool:
    """Up to `size` Blender workers shared by any number of threads.

    `run` blocks until a worker is free. Workers start on first need (one may start ahead: `prestart`);
    one that died (crash, timeout, memory cap) or served `recycle_after` jobs is dropped and a fresh
    one starts for a later job.
    Closing the pool (or leaving its `with` block, or the interpreter exiting) kills every worker;
    jobs running at that moment raise WorkerClosed.
    """

    def __init__(self, size: int = 1, config: WorkerConfig | None = None):
        if size < 1:
            raise ValueError("a worker pool needs at least one worker")
        self.size = size
        self.config = config or WorkerConfig()
        self._condition = threading.Condition()
        self._idle: list[BlenderWorker] = []
        self._workers: set[BlenderWorker] = set()  # every worker not yet closed: starting, busy, idle
        self._slots_taken = 0  # workers counted against `size`, starting ones included
        self._closed = False
        self._blender_version: str | None = None
        self._close_all = weakref.finalize(self, _close_workers, self._workers)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    @property
    def blender_version(self) -> str:
        """Blender's version string (starts a worker if none ran yet)."""
        if self._blender_version is None:
            self._release(self._acquire())
        return self._blender_version

    def run(self, kind: str, params: dict | None = None, log_path: str | os.PathLike | None = None,
            timeout_s: float | None = None) -> JobResult:
        """Run one job on a free worker; see BlenderWorker.run."""
        for _ in range(self.config.crash_retries + 1):
            worker = self._acquire()
            try:
                result = worker.run(kind, params, log_path, timeout_s)
            finally:
                self._release(worker)
            if not (result.reason or "").startswith("crashed:"):
                break
        return result

    def prestart(self) -> None:
        """Start one worker in the background, so that the first job finds it ready; the others
        start when jobs need them. A worker that cannot start is the error of the job that needs it."""
        threading.Thread(target=self._start_one, name="worker-prestart", daemon=True).start()

    def _start_one(self) -> None:
        try:
            worker = self._acquire()
        except WorkerError:  # cannot start, or the pool closed meanwhile
            return
        self._release(worker)

    def close(self) -> None:
        with self._condition:
            self._closed = True
            self._idle.clear()
            self._condition.notify_all()
        self._close_all()

    def _acquire(self) -> BlenderWorker:
        died_while_idle = []
        try:
            with self._condition:
                while True:
                    if self._closed:
                        raise WorkerClosed("the worker pool is closed")
                    while self._idle:
                        worker = self._idle.pop()
                        if worker.alive:
                            return worker
                        # Killed from outside (OOM killer, an operator): not the next asset's fault.
                        died_while_idle.append(worker)
                        self._workers.discard(worker)
                        self._slots_taken -= 1
                    if self._slots_taken < self.size:
                        self._slots_taken += 1
                        break
                    self._condition.wait()
        finally:
            for worker in died_while_idle:
                worker.close()
        try:
            return self._start_worker()
        except BaseException:
            with self._condition:
                self._slots_taken -= 1
                self._condition.notify()
            raise

    def _start_worker(self) -> BlenderWorker:
        failures = []
        for _ in range(START_ATTEMPTS):
            with self._condition:
                if self._closed:
                    raise WorkerClosed("the worker pool is closed")
                worker = BlenderWorker(self.config, claim_free_cpu() if self.config.pin_cpus else None)
                self._workers.add(worker)
            try:
                worker.start()
            except WorkerStartError as exc:
                failures.append(str(exc))
                self._forget(worker)
                continue
            except BaseException:
                self._forget(worker)
                raise
            with self._condition:
                self._blender_version = self._blender_version or worker.blender_version
            return worker
        raise WorkerStartError(f"could not start a Blender worker in {START_ATTEMPTS} attempts: "
                               + " | ".join(failures))

    def _release(self, worker: BlenderWorker) -> None:
        reusable = worker.alive and worker.jobs_done < self.config.recycle_after
        with self._condition:
            if reusable and not self._closed:
                self._idle.append(worker)
                self._condition.notify()
                return
        worker.close()  # first: the worker that replaces it may then take its CPU
        with self._condition:
            self._slots_taken -= 1
            self._workers.discard(worker)
            self._condition.notify()

    def _forget(self, worker: BlenderWorker) -> None:
        with self._condition:
            self._workers.discard(worker)
        worker.close()


def _close_workers(workers: set[BlenderWorker]) -> None:
    # A module-level function holding only the set: weakref.finalize must not keep the pool alive.
    for worker in list(workers):
        worker.signal_kill()
    for worker in list(workers):
        worker.close()
    workers.clear()


def _file_size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


def _read_tail(path: Path, start: int, max_bytes: int) -> str:
    """The last `max_bytes` of what was written to `path` after offset `start`."""
    try:
        with open(path, "rb") as handle:
            size = handle.seek(0, os.SEEK_END)
            handle.seek(max(min(start, size), size - max_bytes))
            data = handle.read()
    except OSError:
        return ""
    return data.decode("utf-8", errors="replace")
