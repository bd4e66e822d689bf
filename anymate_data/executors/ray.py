"""The Ray executor: the same tasks as the local executor, as Ray tasks on a cluster.

Each Ray task runs `execute_task` unchanged, so records and outputs are the local executor's. Ray
reuses its worker processes, so a Blender worker opened by one task serves the next tasks of the same
Ray worker. A Ray worker that dies mid-task is retried by Ray (`max_retries`); the task's journal
keeps the assets it had finished, and an asset that keeps killing its worker ends `crashed:run`.
At most `2 x workers` tasks are in flight. The run directory must be on storage that every node sees
(a local path on one machine, or a shared network mount).
"""

from __future__ import annotations

from collections import Counter

from tqdm import tqdm

from anymate_data.config import Config
from anymate_data.errors import missing_extra
from anymate_data.run.layout import RunDir
from anymate_data.run.tasks import Task
from anymate_data.executors.local import keep_freed_memory
from anymate_data.run.engine import Stage, TaskSummary, execute_task

TASK_RETRIES = 3


def _ray():
    try:
        import ray
    except ImportError:
        raise missing_extra("ray", "ray") from None
    return ray


def connect(config: Config):
    """Join the cluster at `ray_address` or start a local one with `workers` CPUs."""
    ray = _ray()
    if not ray.is_initialized():
        if config.run.ray_address:
            ray.init(address=config.run.ray_address, log_to_driver=False)
        else:
            ray.init(num_cpus=config.run.workers, include_dashboard=False, log_to_driver=False)
    return ray


def _ray_task(stage: Stage, root: str, config: dict, task: Task) -> TaskSummary:
    keep_freed_memory()  # in the Ray worker process, as the local executor's pool processes do
    return execute_task(stage, root, config, task)


def run_tasks_ray(stage: Stage, run: RunDir, config: Config, tasks: list[Task], quiet: bool = False
                  ) -> list[TaskSummary]:
    ray = connect(config)
    remote_task = ray.remote(num_cpus=1, max_retries=TASK_RETRIES)(_ray_task)
    root = str(run.root.resolve())
    config_dict = config.to_dict()
    queue = list(tasks)
    in_flight: dict = {}
    summaries: list[TaskSummary] = []
    counts: Counter = Counter()
    max_in_flight = 2 * config.run.workers
    with tqdm(total=sum(len(t.items) for t in tasks), desc=f"{stage.name} (ray)", unit="asset",
              disable=quiet or not tasks, leave=False) as bar:
        while queue or in_flight:
            while queue and len(in_flight) < max_in_flight:
                task = queue.pop(0)
                in_flight[remote_task.remote(stage, root, config_dict, task)] = task
            ready, _ = ray.wait(list(in_flight), num_returns=1)
            for ref in ready:
                task = in_flight.pop(ref)
                summary = ray.get(ref)
                summaries.append(summary)
                counts.update(summary.counts)
                if not bar.disable:  # a hidden bar would still format its postfix
                    bar.set_postfix({k: counts[k] for k in ("ok", "dropped", "failed")}, refresh=False)
                bar.update(len(task.items))
    return summaries
