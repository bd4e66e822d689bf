"""The Blender worker supervisor against real worker processes (no mocks).

Misbehaviour comes from the worker's `selftest` kind (enabled by ANYMATE_WORKER_SELFTEST=1 in the
workers' env): sleeps, allocations, signals, C-level prints, exceptions, and Blender's own FBX importer
on a memory-bomb file. Most tests share one single-worker pool; tests that are about pool settings or
process lifetimes make their own.
"""

from __future__ import annotations

import importlib.util
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from anymate_data.workers.pool import (
    PRIVATE_DIR_PREFIX,
    WORKER_PID_FILE,
    WorkerClosed,
    WorkerConfig,
    WorkerPool,
    WorkerStartError,
)
from anymate_data.workers.processes import children_of, read_stat, session_members

SELFTEST_ENV = {"ANYMATE_WORKER_SELFTEST": "1"}
SHARED_FBX_BOMB = Path("/work/shared/assets/broken/fbx_magic_random_payload.fbx")
TIMEOUT_SLACK_S = 1.5


def selftest_config(**overrides) -> WorkerConfig:
    settings = {"timeout_s": 30, "memory_limit_mb": 1024, "startup_timeout_s": 60, "extra_env": SELFTEST_ENV}
    settings.update(overrides)
    return WorkerConfig(**settings)


@pytest.fixture(scope="module")
def pool():
    with WorkerPool(1, selftest_config()) as shared_pool:
        yield shared_pool


def is_gone(pid: int) -> bool:
    """Dead: no such process, or a zombie left for someone else (init) to reap."""
    stat = read_stat(pid)
    return stat is None or stat.state == "Z"


def live_session_members(session_id: int) -> list[int]:
    return [pid for pid in session_members(session_id) if not is_gone(pid)]


def wait_until(predicate, timeout_s: float, interval_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)
    return predicate()


def fbx_memory_bomb(tmp_path: Path) -> Path:
    """A valid binary-FBX header and random payload: Blender's FBX parser allocates gigabytes."""
    if SHARED_FBX_BOMB.exists():
        return SHARED_FBX_BOMB
    path = tmp_path / "fbx_magic_random_payload.fbx"
    header = b"Kaydara FBX Binary  \x00\x1a\x00" + (7400).to_bytes(4, "little")
    path.write_bytes(header + random.Random(0).randbytes(20000))
    return path


# -- jobs that end normally -----------------------------------------------------------------------------

@pytest.mark.blender
@pytest.mark.timeout(120)
def test_ping_reports_blender_version_and_worker_pid(pool):
    job = pool.run("ping", {})
    assert job.status == "ok" and job.reason is None and job.error is None
    assert job.result["blender"].startswith("4.5")
    assert job.result["pid"] == job.worker_pid
    assert pool.blender_version == job.result["blender"]


@pytest.mark.blender
@pytest.mark.timeout(120)
def test_handler_outcomes_become_statuses_and_the_worker_survives_them(pool):
    dropped = pool.run("selftest", {"raise": "AssetDropped", "reason": "too_few_bones", "message": "3 bones"})
    assert (dropped.status, dropped.reason, dropped.error) == ("dropped", "too_few_bones", "3 bones")

    failed = pool.run("selftest", {"raise": "AssetFailed", "reason": "import_error", "message": "bad chunk"})
    assert (failed.status, failed.reason, failed.error) == ("failed", "import_error", "bad chunk")

    bug = pool.run("selftest", {"raise": "ValueError", "message": "boom"})
    assert (bug.status, bug.reason, bug.error) == ("failed", "internal_error:ValueError", "boom")
    assert "Traceback" in bug.log_tail and "ValueError: boom" in bug.log_tail

    exits = pool.run("selftest", {"raise": "SystemExit"})
    assert (exits.status, exits.reason) == ("failed", "internal_error:SystemExit")

    unknown = pool.run("no_such_kind", {})
    assert (unknown.status, unknown.reason) == ("failed", "internal_error:UnknownJobKind")

    pids = {job.worker_pid for job in (dropped, failed, bug, exits, unknown)}
    assert len(pids) == 1 and pool.run("ping").worker_pid in pids


@pytest.mark.blender
@pytest.mark.timeout(120)
def test_c_level_prints_land_in_the_job_log_not_in_the_protocol(pool, tmp_path):
    # A line that looks like a reply: if fd 1 still were the protocol pipe, the supervisor would choke.
    fake_reply = '{"job": "x", "status": "ok"}\nC_LEVEL_MARKER'
    log = tmp_path / "logs" / "asset.log"
    job = pool.run("selftest", {"print": fake_reply}, log)
    assert job.status == "ok", job
    for marker in ("C_LEVEL_MARKER", "fd2:" + fake_reply, "python:" + fake_reply):
        assert marker in job.log_tail
        assert marker in log.read_text()

    # The next job's log gets only the next job's output (nothing left buffered from the last one).
    next_log = tmp_path / "next.log"
    assert pool.run("selftest", {}, next_log).ok
    assert "C_LEVEL_MARKER" not in next_log.read_text()
    assert "C_LEVEL_MARKER" not in pool.run("selftest", {}).log_tail


# -- jobs that take their worker down ---------------------------------------------------------------------

@pytest.mark.blender
@pytest.mark.timeout(120)
def test_worker_killed_mid_job_is_a_crash_and_the_next_job_gets_a_fresh_worker(pool):
    pid = pool.run("ping").worker_pid
    killer = threading.Timer(0.5, os.kill, (pid, signal.SIGKILL))
    killer.start()
    job = pool.run("selftest", {"sleep_s": 20})
    killer.join()
    assert (job.status, job.reason, job.worker_pid) == ("failed", "crashed:SIGKILL", pid)
    assert job.seconds < 10
    assert is_gone(pid)
    after = pool.run("ping")
    assert after.ok and after.worker_pid != pid


@pytest.mark.blender
@pytest.mark.timeout(120)
def test_hang_times_out_within_the_timeout_plus_slack(pool):
    job = pool.run("selftest", {"sleep_s": 60}, timeout_s=1.0)
    assert (job.status, job.reason) == ("failed", "timeout")
    assert 1.0 <= job.seconds < 1.0 + TIMEOUT_SLACK_S
    assert is_gone(job.worker_pid)
    after = pool.run("ping")
    assert after.ok and after.worker_pid != job.worker_pid


@pytest.mark.blender
@pytest.mark.timeout(120)
def test_memory_bomb_is_stopped_at_the_cap(pool):
    job = pool.run("selftest", {"allocate_mb": 3000, "sleep_s": 20})  # cap: 1024 MB
    assert (job.status, job.reason) == ("failed", "memory_limit")
    assert job.seconds < 10
    assert is_gone(job.worker_pid)
    assert pool.run("ping").ok


@pytest.mark.blender
@pytest.mark.timeout(120)
def test_memory_of_the_workers_children_counts_and_they_die_with_it(pool):
    job = pool.run("selftest", {"child_allocate_mb": 1500, "sleep_s": 30})
    assert (job.status, job.reason) == ("failed", "memory_limit")
    assert job.seconds < 10
    assert wait_until(lambda: not live_session_members(job.worker_pid), 2.0)
    assert pool.run("ping").ok


@pytest.mark.blender
@pytest.mark.timeout(120)
def test_segfault_is_a_crash_and_its_last_output_is_kept(pool):
    job = pool.run("selftest", {"print": "BEFORE_CRASH\n", "signal": "SIGSEGV"})
    assert (job.status, job.reason) == ("failed", "crashed:SIGSEGV")
    lines = job.log_tail.splitlines()
    assert "fd2:BEFORE_CRASH" in lines and "python:BEFORE_CRASH" in lines
    assert "BEFORE_CRASH" in lines  # C's printf: its stdout is line-buffered, so a crash loses no line
    after = pool.run("ping")
    assert after.ok and after.worker_pid != job.worker_pid


@pytest.mark.blender
@pytest.mark.timeout(120)
def test_crash_retries_rerun_a_crashed_job_once_on_a_fresh_worker():
    with WorkerPool(1, selftest_config(crash_retries=1)) as pool:
        first = pool.run("ping").worker_pid
        job = pool.run("selftest", {"signal": "SIGSEGV"})
        assert (job.status, job.reason) == ("failed", "crashed:SIGSEGV")
        # The retry ran on a second, fresh worker, which crashed too; a third one serves the next job.
        assert job.worker_pid != first and is_gone(first) and is_gone(job.worker_pid)
        assert pool.run("ping").worker_pid not in (first, job.worker_pid)


@pytest.mark.blender
@pytest.mark.timeout(120)
def test_blenders_fbx_importer_on_a_memory_bomb_is_stopped_at_the_cap(tmp_path):
    bomb = fbx_memory_bomb(tmp_path)
    with WorkerPool(1, selftest_config(memory_limit_mb=1536)) as pool:
        job = pool.run("selftest", {"import_fbx": str(bomb)})
        assert (job.status, job.reason) == ("failed", "memory_limit"), job
        assert pool.run("ping").ok


@pytest.mark.blender
@pytest.mark.timeout(120)
@pytest.mark.skipif(importlib.util.find_spec("anymate_data.blender.extract") is None,
                    reason="anymate_data.blender.extract is not written yet")
def test_extract_of_an_fbx_memory_bomb_fails_without_taking_the_pool_down(tmp_path):
    bomb = fbx_memory_bomb(tmp_path)
    params = {"path": str(bomb), "asset_root": str(bomb.parent), "out": str(tmp_path / "rig.npz")}
    with WorkerPool(1, WorkerConfig(timeout_s=60, memory_limit_mb=1536)) as pool:
        job = pool.run("extract", params, tmp_path / "extract.log")
        # Either Blender's parser hits the cap, or the handler rejects the file before Blender
        # parses it; never a crash, a hang, an internal error or an ok.
        assert job.status == "failed", job
        assert job.reason == "memory_limit" or not job.reason.startswith(("crashed", "timeout", "internal_error"))
        assert pool.run("ping").ok


# -- isolation and pool behaviour ----------------------------------------------------------------------

PLANTED_NUMPY = """
import pathlib
pathlib.Path({marker!r}).write_text("planted numpy.py was imported")
raise ImportError("planted numpy.py")
"""


@pytest.mark.blender
@pytest.mark.timeout(120)
def test_numpy_planted_in_the_launch_directory_is_not_imported(tmp_path, monkeypatch):
    marker = tmp_path / "planted_numpy_ran"
    (tmp_path / "numpy.py").write_text(PLANTED_NUMPY.format(marker=str(marker)))
    monkeypatch.chdir(tmp_path)
    with WorkerPool(1, selftest_config()) as pool:
        job = pool.run("selftest", {})
    assert job.ok, job
    assert job.result["isolated"] is True
    assert Path(job.result["cwd"]).resolve() != tmp_path.resolve()
    assert "site-packages" in job.result["numpy_file"]
    assert not marker.exists()


@pytest.mark.blender
@pytest.mark.timeout(120)
def test_workers_are_recycled_after_k_jobs():
    with WorkerPool(1, selftest_config(recycle_after=2)) as pool:
        pids = [pool.run("ping").worker_pid for _ in range(5)]
    assert pids[0] == pids[1] and pids[2] == pids[3]
    assert len({pids[0], pids[2], pids[4]}) == 3
    assert all(is_gone(pid) for pid in pids)


@pytest.mark.blender
@pytest.mark.timeout(120)
def test_two_threads_share_two_workers_and_a_segfault_harms_only_its_own_job():
    calm_jobs: list = []
    crashy_jobs: list = []
    crashed_at: list[float] = []

    def calm(pool):
        for _ in range(3):
            calm_jobs.append(pool.run("selftest", {"sleep_s": 1.5}))

    def crashy(pool):
        time.sleep(0.5)  # the calm thread's first job is running on the other worker by now
        crashy_jobs.append(pool.run("selftest", {"signal": "SIGSEGV"}))
        crashed_at.append(time.time())
        for _ in range(2):
            crashy_jobs.append(pool.run("selftest", {"sleep_s": 0.5}))

    def run_together(*targets):
        threads = [threading.Thread(target=target, args=(pool,)) for target in targets]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(60)

    with WorkerPool(2, selftest_config()) as pool:
        warm: list = []
        run_together(*[lambda pool: warm.append(pool.run("selftest", {"sleep_s": 0.3}))] * 2)
        assert len({job.worker_pid for job in warm}) == 2  # both workers started
        run_together(calm, crashy)

    assert [job.reason for job in crashy_jobs] == ["crashed:SIGSEGV", None, None]
    assert all(job.ok for job in calm_jobs + crashy_jobs[1:])
    # The crash happened while a job of the other thread ran on the other worker, and did not touch it.
    assert any(job.result["started_at"] < crashed_at[0] < job.result["ended_at"] for job in calm_jobs)
    assert crashy_jobs[0].worker_pid not in {job.worker_pid for job in calm_jobs}
    assert len({job.worker_pid for job in calm_jobs + crashy_jobs}) == 3  # 2 workers + 1 replacement


@pytest.mark.blender
@pytest.mark.timeout(120)
def test_closing_the_pool_kills_running_jobs_and_leaves_no_child_processes():
    before = {child.pid for child in children_of(os.getpid())}
    pool = WorkerPool(2, selftest_config())
    errors = []

    def long_job():
        try:
            pool.run("selftest", {"sleep_s": 60})
        except WorkerClosed as exc:
            errors.append(exc)

    threads = [threading.Thread(target=long_job) for _ in range(2)]
    for thread in threads:
        thread.start()

    def new_children():
        return [child for child in children_of(os.getpid()) if child.pid not in before]

    assert wait_until(lambda: len(new_children()) == 2, 60)
    workers = [child.pid for child in new_children()]
    time.sleep(1.0)  # both workers are in their sleep job now (start is ~0.5-3 s, ping included)
    closed_at = time.monotonic()
    pool.close()
    for thread in threads:
        thread.join(10)
    assert time.monotonic() - closed_at < 5
    assert len(errors) == 2
    assert new_children() == []  # neither running nor zombie
    assert all(not live_session_members(pid) for pid in workers)
    with pytest.raises(WorkerClosed):
        pool.run("ping")


# What a first extract job would otherwise load: our handler, Blender's importer modules.
EXTRACT_MODULES = ["anymate_data.blender.extract", "io_scene_fbx.import_fbx", "io_scene_gltf2.blender.imp.blender_gltf"]


@pytest.mark.blender
@pytest.mark.timeout(120)
def test_a_worker_that_preloads_extract_has_its_handler_and_the_importers_ready_before_its_first_job():
    with WorkerPool(1, selftest_config(preload=("extract",))) as warm:
        first = warm.run("selftest", {"modules": EXTRACT_MODULES})
    assert first.ok, first
    assert first.result["modules_imported"] == EXTRACT_MODULES
    assert first.result["frozen_objects"] > 10_000  # what it loaded is out of the collector's way


@pytest.mark.blender
@pytest.mark.timeout(120)
def test_a_worker_that_preloads_nothing_loads_no_handler_before_its_first_job():
    with WorkerPool(1, selftest_config()) as cold:
        first = cold.run("selftest", {"modules": EXTRACT_MODULES})
    assert first.ok and first.result["modules_imported"] == []


@pytest.mark.blender
@pytest.mark.timeout(120)
def test_a_handler_that_cannot_be_preloaded_fails_its_own_jobs_and_nothing_else():
    with WorkerPool(1, selftest_config(preload=("no_such_kind", "extract"))) as warm:
        assert warm.run("selftest", {}).ok
        unknown = warm.run("no_such_kind", {})
        assert unknown.status == "failed" and unknown.reason == "internal_error:UnknownJobKind"
        assert warm.run("selftest", {"modules": EXTRACT_MODULES}).result["modules_imported"] == EXTRACT_MODULES


@pytest.mark.blender
@pytest.mark.timeout(120)
def test_a_jobs_cyclic_garbage_is_collected_after_it_and_what_survives_is_frozen(pool):
    pool.run("selftest", {"cycle": True})
    later = pool.run("selftest", {})
    assert later.ok and later.worker_pid == pool.run("ping", {}).worker_pid
    assert later.result["cycles_alive"] == 0  # collected before anything was frozen
    assert later.result["frozen_objects"] > 10_000  # bpy's modules, not traversed by later collections


@pytest.mark.blender
@pytest.mark.timeout(120)
def test_a_worker_whose_requests_end_exits_by_itself_after_its_jobs(tmp_path):
    # The path a worker takes when its supervisor closes the pipe instead of killing it. With objects
    # still frozen, Blender's exit hangs once a class has been defined (the extract handler's modules).
    from anymate_data.workers.pool import worker_command, worker_env

    config = selftest_config()
    worker = subprocess.Popen(worker_command(config), cwd=tmp_path, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              stderr=subprocess.DEVNULL, env=worker_env(tmp_path, config.extra_env),
                              start_new_session=True)
    try:
        missing = str(tmp_path / "missing.glb")
        for number, kind in enumerate(["ping", "extract", "selftest"]):
            params = {"path": missing, "asset_root": str(tmp_path), "out": str(tmp_path / "rig.npz")}
            request = {"job": str(number), "kind": kind, "params": params if kind == "extract" else {}}
            worker.stdin.write(json.dumps(request).encode() + b"\n")
            worker.stdin.flush()
            reply = json.loads(worker.stdout.readline())
            assert reply["job"] == str(number) and reply["status"] == ("failed" if kind == "extract" else "ok")
        worker.stdin.close()
        assert worker.wait(timeout=30) == 0
    finally:
        if worker.poll() is None:
            os.killpg(worker.pid, signal.SIGKILL)
            worker.wait()
        worker.stdout.close()


@pytest.mark.blender
@pytest.mark.timeout(180)
def test_pinned_workers_each_hold_to_a_cpu_of_their_own():
    allowed = sorted(os.sched_getaffinity(0))
    size = min(2, len(allowed))
    with WorkerPool(size, selftest_config(pin_cpus=True)) as pinned:
        barrier = threading.Barrier(size)
        results = []

        def job():
            barrier.wait()  # both jobs at once: two workers
            results.append(pinned.run("selftest", {"sleep_s": 1.0}))

        threads = [threading.Thread(target=job) for _ in range(size)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
    assert len({job.worker_pid for job in results}) == size
    held = [job.result["cpus"] for job in results]
    assert all(len(cpus) == 1 and cpus[0] in allowed for cpus in held)
    assert len({cpus[0] for cpus in held}) == size
    with WorkerPool(1, selftest_config()) as free:
        assert free.run("selftest", {}).result["cpus"] == allowed  # not pinned unless asked


def test_cpu_claims_are_exclusive_across_processes_and_released_when_their_holder_dies():
    from anymate_data.workers.pool import claim_free_cpu

    allowed = sorted(os.sched_getaffinity(0))
    claims = [claim_free_cpu() for _ in allowed]
    try:
        assert sorted(c.cpu for c in claims) == allowed  # each CPU once
        assert claim_free_cpu() is None  # all held: the next worker runs unpinned
        # Another process sees them held too, and gets one once this process lets it go.
        probe = ("import sys; from anymate_data.workers.pool import claim_free_cpu; "
                 "claim = claim_free_cpu(); print(-1 if claim is None else claim.cpu)")

        def other() -> str:
            return subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True,
                                  timeout=60).stdout.strip()

        assert other() == "-1"
        claims[0].release()
        assert other() == str(claims[0].cpu)
    finally:
        for claim in claims:
            claim.release()
    holder = subprocess.Popen([sys.executable, "-c", "import time; from anymate_data.workers.pool import "
                               "claim_free_cpu; claims = [claim_free_cpu() for _ in range(64)]; print('held', "
                               "flush=True); time.sleep(60)"], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert claim_free_cpu() is None
        holder.kill()
        holder.wait()
        mine = claim_free_cpu()
        assert mine is not None and mine.cpu == allowed[0]  # the kernel dropped the dead holder's locks
        mine.release()
    finally:
        holder.kill()
        holder.wait()
        holder.stdout.close()


ORPHANING_SUPERVISOR = """
import sys, time
from anymate_data.workers.pool import WorkerConfig, WorkerPool
pool = WorkerPool(1, WorkerConfig(extra_env={"ANYMATE_WORKER_SELFTEST": "1"}))
job = pool.run("selftest", {})
print(job.worker_pid, job.result["cwd"], flush=True)
if sys.argv[1] == "mid_job":
    pool.run("selftest", {"sleep_s": 120})
else:
    time.sleep(120)
"""


@pytest.mark.blender
@pytest.mark.timeout(120)
@pytest.mark.parametrize("when", ["mid_job", "idle"])
def test_a_worker_whose_supervisor_is_killed_ends_itself_and_removes_its_folder(when):
    supervisor = subprocess.Popen([sys.executable, "-c", ORPHANING_SUPERVISOR, when],
                                  stdout=subprocess.PIPE, text=True)
    try:
        pid_text, private_dir = supervisor.stdout.readline().split()
        worker_pid = int(pid_text)
        time.sleep(0.5)  # the sleep job (if any) is running
        supervisor.kill()
        supervisor.wait()
        assert wait_until(lambda: is_gone(worker_pid), 5)
        assert wait_until(lambda: not Path(private_dir).exists(), 2)
    finally:
        supervisor.kill()
        supervisor.wait()
        supervisor.stdout.close()


@pytest.mark.blender
@pytest.mark.timeout(120)
def test_the_folder_of_a_worker_killed_with_its_supervisor_is_removed_by_the_next_worker_start():
    # As Ray's raylet does at shutdown: the worker is SIGKILLed (no chance to clean up), then its
    # supervisor. Decoys that must survive the sweep: a folder without a pid file (a worker starting
    # right now) and one whose recorded pid is alive.
    supervisor = subprocess.Popen([sys.executable, "-c", ORPHANING_SUPERVISOR, "idle"],
                                  stdout=subprocess.PIPE, text=True)
    starting = Path(tempfile.mkdtemp(prefix=PRIVATE_DIR_PREFIX))
    alive = Path(tempfile.mkdtemp(prefix=PRIVATE_DIR_PREFIX))
    (alive / WORKER_PID_FILE).write_text(str(os.getpid()))
    try:
        pid_text, private_dir = supervisor.stdout.readline().split()
        os.killpg(int(pid_text), signal.SIGKILL)
        supervisor.kill()
        supervisor.wait()
        assert wait_until(lambda: is_gone(int(pid_text)), 5)
        assert Path(private_dir, WORKER_PID_FILE).read_text() == pid_text  # left behind

        with WorkerPool(1, selftest_config()) as fresh_pool:
            assert fresh_pool.run("ping").ok
            assert not Path(private_dir).exists()
            assert starting.is_dir() and alive.is_dir()
    finally:
        supervisor.kill()
        supervisor.wait()
        supervisor.stdout.close()
        shutil.rmtree(starting, ignore_errors=True)
        shutil.rmtree(alive, ignore_errors=True)


def test_a_worker_that_cannot_start_is_an_error_of_the_pool():
    with (WorkerPool(1, WorkerConfig(python="/bin/false", startup_timeout_s=10)) as pool,
          pytest.raises(WorkerStartError, match="2 attempts")):
        pool.run("ping")
    with (WorkerPool(1, WorkerConfig(python="/no/such/python")) as pool,
          pytest.raises(WorkerStartError, match="cannot run")):
        pool.run("ping")


def test_a_worker_slower_to_start_than_its_startup_timeout_is_an_error_of_the_pool():
    before = {child.pid for child in children_of(os.getpid())}
    with (WorkerPool(1, WorkerConfig(startup_timeout_s=0.05)) as pool,
          pytest.raises(WorkerStartError, match="timeout")):
        pool.run("ping")
    assert [child for child in children_of(os.getpid()) if child.pid not in before] == []


def _live_children() -> set[int]:
    return {c.pid for c in children_of(os.getpid()) if c.state != "Z"}


def test_a_prestarted_worker_runs_before_any_job_and_serves_the_first_one():
    before = _live_children()
    with WorkerPool(1, selftest_config()) as warm:
        warm.prestart()
        assert wait_until(lambda: _live_children() - before, timeout_s=60)  # with no job asked for
        started = _live_children() - before
        job = warm.run("selftest", {})
        assert job.ok and {job.worker_pid} == started
        assert _live_children() - before == started  # no second worker


def test_closing_a_pool_while_its_worker_prestarts_kills_it_and_later_jobs_are_refused():
    before = _live_children()
    warm = WorkerPool(1, selftest_config())
    warm.prestart()
    assert wait_until(lambda: _live_children() - before, timeout_s=60)
    started = _live_children() - before
    warm.close()  # most likely still importing bpy
    assert wait_until(lambda: all(is_gone(pid) for pid in started), timeout_s=30)
    with pytest.raises(WorkerClosed):
        warm.run("selftest", {})
