"""The local executor: a stage's tasks on `run.workers` processes, or threads, with a progress bar.

A stage whose work happens in worker processes of its own (`Stage.waits_on_workers`: extract, whose
Blender workers handle the untrusted assets) runs its tasks on threads of this process, which only
supervise those workers: no process pool sits between the supervisor and Blender, and nothing has to
start before the first worker does. There are more threads than workers, so that a worker never waits
while its supervisor writes records. Other stages (numpy work: measure, shard) run on a process pool.
A pool process that dies anyway (the machine's OOM killer, a bug) breaks the pool: the executor starts
a new pool and resubmits the tasks that had not finished; their journals keep what they already did.
"""

from __future__ import annotations

import ctypes
import itertools
import multiprocessing
import multiprocessing.util
import signal
import threading
from collections import Counter, deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, ThreadPoolExecutor, as_completed, wait
from concurrent.futures.process import BrokenProcessPool

from tqdm import tqdm

from anymate_data.config import Config
from anymate_data.run.layout import RunDir
from anymate_data.run.tasks import Task
from anymate_data.run.engine import Stage, TaskSummary, close_open_resources, execute_task

POOL_RESTARTS = 2
# tqdm's monitor thread only re-tunes the refresh of a bar that stalls, and it outlives the bars: every
# pool started after a progress bar (objaverse's too) would then have to spawn instead of fork
# (`_map_context`). Off for every tqdm bar of the process.
tqdm.monitor_interval = 0
#: Supervising threads per worker of a stage that waits on workers (`_run_threads`).
SUPERVISORS_PER_WORKER = 2
#: Jobs in flight per process in `ordered_map`: enough to keep each busy, few enough to bound memory.
JOBS_IN_FLIGHT_PER_WORKER = 4


# glibc's malloc gives freed blocks above a threshold back to the kernel (munmap, or trimming the top
# of the heap), so numpy temporaries of a few MB allocated again and again fault in every page anew;
# on the export's voxel grids that cost a quarter of the time. Keep them instead (mallopt's params).
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD_BYTES = 32 << 20  # blocks below this come from the heap
TRIM_THRESHOLD_BYTES = 64 << 20  # free memory at the heap's top kept up to this much


def keep_freed_memory() -> None:
    """Tune this process's malloc for numpy work as above; nothing where the C library has no mallopt."""
    mallopt = getattr(ctypes.CDLL(None), "mallopt", None)
    if mallopt is not None:
        mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)
        mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)


def _pool_initializer() -> None:
    keep_freed_memory()
    # Pool processes leave through os._exit, which skips atexit; multiprocessing's finalizers do run.
    multiprocessing.util.Finalize(None, close_open_resources, exitpriority=10)
    # Ctrl-C reaches the whole process group; the parent alone decides what happens then (below).
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_tasks_local(stage: Stage, run: RunDir, config: Config, tasks: list[Task], quiet: bool = False
                    ) -> list[TaskSummary]:
    keep_freed_memory()  # for the tasks run in this process; pool processes run `_pool_initializer`
    total = sum(len(t.items) for t in tasks)
    counts: Counter = Counter()
    summaries: list[TaskSummary] = []
    with tqdm(total=total, desc=stage.name, unit="asset", disable=quiet or not tasks, leave=False) as bar:

        def done(summary: TaskSummary, task: Task) -> None:
            summaries.append(summary)
            counts.update(summary.counts)
            if not bar.disable:  # a hidden bar would still format its postfix
                bar.set_postfix({k: counts[k] for k in ("ok", "dropped", "failed")}, refresh=False)
            bar.update(len(task.items))

        if stage.waits_on_workers and len(tasks) > 1:
            _run_threads(stage, run, config, tasks, done)
            return summaries
        if config.run.workers == 1 or len(tasks) <= 1:
            config_dict = config.to_dict()
            try:
                for task in tasks:
                    done(execute_task(stage, str(run.root), config_dict, task), task)
            finally:
                close_open_resources()
            return summaries

        remaining = list(tasks)
        for _ in range(POOL_RESTARTS + 1):
            remaining = _run_pool(stage, run, config, remaining, done)
            if not remaining:
                return summaries
        raise RuntimeError(f"{stage.name}: the process pool broke {POOL_RESTARTS + 1} times; rerun to resume")
    return summaries


def _run_threads(stage, run, config, tasks, done) -> None:
    """Run tasks on threads sharing the stage's resources (its pool of `run.workers` workers).

    Twice as many threads as workers: while one thread writes the records of the asset its worker
    just finished, or pre-screens its next file, another's job keeps that worker busy.
    """
    threads = SUPERVISORS_PER_WORKER * config.run.workers
    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix=stage.name) as pool:
        config_dict = config.to_dict()
        futures = {pool.submit(execute_task, stage, str(run.root), config_dict, t): t for t in tasks}
        try:
            for future in as_completed(futures):
                done(future.result(), futures[future])
        except BaseException:
            # Ctrl-C: no queued task starts, and closing the resources ends the running jobs at once
            # (their workers are killed; journals keep what finished before).
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        finally:
            close_open_resources()


def _run_pool(stage, run, config, tasks, done) -> list[Task]:
    """Run tasks on one pool; return those that did not finish because the pool broke."""
    context = multiprocessing.get_context("spawn")
    unfinished: list[Task] = []
    others = set(multiprocessing.active_children())
    with ProcessPoolExecutor(max_workers=config.run.workers, mp_context=context,
                             initializer=_pool_initializer) as pool:
        futures = {pool.submit(execute_task, stage, str(run.root), config.to_dict(), t): t for t in tasks}
        pending = set(futures)
        try:
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in finished:
                    try:
                        done(future.result(), futures[future])
                    except BrokenProcessPool:
                        unfinished.append(futures[future])
        except BaseException:
            # Ctrl-C: without this the pool would work through every queued task before exiting. Its
            # processes stop mid-task as a kill would stop them; their journals keep what they finished.
            pool.shutdown(wait=False, cancel_futures=True)
            for process in set(multiprocessing.active_children()) - others:
                process.terminate()
            raise
    return unfinished


def ordered_map(function: Callable, jobs: Iterable, workers: int) -> Iterator:
    """``map(function, jobs)`` on `workers` processes: results in the order of `jobs`, with only a few
    jobs in flight at a time (unlike `ProcessPoolExecutor.map`, which submits them all at once).
    `function` must be importable by name; one worker runs everything here, in this process.

    The processes start, and the first jobs are handed out, before this returns: a thread the caller
    starts afterwards cannot exist when they are forked (see `_map_context`).
    """
    keep_freed_memory()  # here, and so in forked workers; spawned ones run the initializer
    if workers <= 1:
        return map(function, jobs)
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=_map_context(), initializer=keep_freed_memory)
    jobs = iter(jobs)
    pending = deque(pool.submit(function, job) for job in itertools.islice(jobs, workers * JOBS_IN_FLIGHT_PER_WORKER))
    return _drain(pool, function, jobs, pending)


def _drain(pool: ProcessPoolExecutor, function: Callable, jobs: Iterator, pending: deque) -> Iterator:
    with pool:
        try:
            while pending:
                result = pending.popleft().result()
                pending.extend(pool.submit(function, job) for job in itertools.islice(jobs, 1))
                yield result
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise


def _map_context():
    """Fork while this process runs no other Python thread, spawn otherwise.

    A forked child starts at once with every module its parent imported, where a spawned one imports
    them all again. It keeps only the forking thread, so a lock another thread held at
    that moment would stay held in the child forever; with no other thread there is none. The C
    libraries' own threads (the BLAS pool, Arrow's) are remade in the child by their fork handlers.
    """
    alone = threading.active_count() == 1 and "fork" in multiprocessing.get_all_start_methods()
    return multiprocessing.get_context("fork" if alone else "spawn")
