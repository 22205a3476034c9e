"""Executors: run independent stages in parallel, on local processes or a Ray cluster.

:func:`run_pipeline` walks the stage graph: every stage whose inputs are done
is submitted at once, and the next ones as soon as their inputs finish.
Finished stages (``stage.json`` present) are skipped: that is the cache.

* :class:`LocalExecutor` -- a pool of ``workers`` fresh processes (spawned, so
  each has its own torch), each capped at ``cores // workers`` threads.
* :class:`RayExecutor` -- ``ray.remote`` tasks on the cluster at ``address``
  (``auto``, ``ray://host:10001``, or ``local`` for a runtime started here).
  Every node must see the output directory (a shared file system) and have
  ucap installed. Install Ray with ``pip install 'ucap[ray]'``.
"""

from __future__ import annotations

import multiprocessing
import os
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Callable

from ucap.errors import UcapError
from ucap.experiments.stages import Stage, closure, run_stage


class LocalExecutor:
    def __init__(self, workers: int = 1, threads: int | None = None):
        self.workers = max(1, workers)
        self.threads = threads or max(1, (os.cpu_count() or 1) // self.workers)
        self.pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"))

    def submit(self, stage: Stage, root: Path):
        return self.pool.submit(run_stage, stage.kind, stage.config,
                                {k: str(v.path(root)) for k, v in stage.inputs.items()}, str(stage.path(root)),
                                self.threads)

    def wait_any(self, futures: list):
        done, _ = wait(futures, return_when=FIRST_COMPLETED)
        return list(done)

    @staticmethod
    def outcome(future):
        return future.result()

    def close(self) -> None:
        self.pool.shutdown(cancel_futures=True)


class RayExecutor:
    def __init__(self, address: str, threads: int = 1):
        try:
            import ray
        except ImportError:
            raise UcapError("--ray needs Ray: pip install 'ucap[ray]'") from None
        self.ray = ray
        if not ray.is_initialized():
            if address == "local":
                ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False)
            else:
                ray.init(address=address, log_to_driver=False)
        self.threads = threads
        self.task = ray.remote(num_cpus=threads)(run_stage)

    def submit(self, stage: Stage, root: Path):
        return self.task.remote(stage.kind, stage.config, {k: str(v.path(root)) for k, v in stage.inputs.items()},
                                str(stage.path(root)), self.threads)

    def wait_any(self, futures: list):
        done, _ = self.ray.wait(futures, num_returns=1)
        return done

    def outcome(self, future):
        return self.ray.get(future)

    def close(self) -> None:
        pass


def make_executor(ray: str | None = None, workers: int = 1):
    return RayExecutor(ray) if ray else LocalExecutor(workers)


#: Rough relative cost of a stage kind: ready stages are submitted longest first, so a long
#: training run does not wait behind a queue of short evaluations (executors start work in
#: submission order).
STAGE_COST = {"data": 5, "planner": 4, "finetune": 3, "il": 2, "ivd": 2, "evaluate": 1}


def run_pipeline(targets: list[Stage], root: str | Path, executor,
                 report: Callable[[str], None] = print) -> dict[str, dict]:
    """Run every stage ``targets`` need that is not done yet; results by stage key."""
    root = Path(root)
    stages = closure(targets)
    todo = [s for s in stages if not s.done(root)]
    report(f"{len(stages)} stages, {len(stages) - len(todo)} cached, {len(todo)} to run "
           f"({type(executor).__name__})")
    running: dict = {}
    finished = {s.key for s in stages if s.done(root)}
    started = time.perf_counter()
    try:
        while todo or running:
            ready = [s for s in todo if all(d.key in finished for d in s.inputs.values())]
            for stage in sorted(ready, key=lambda s: -STAGE_COST.get(s.kind, 0)):
                todo.remove(stage)
                running[executor.submit(stage, root)] = stage
                report(f"  queued {stage.label or stage.kind} [{stage.kind}-{stage.key}]")
            if not running:
                raise UcapError("the stage graph has stages whose inputs can never finish")
            for future in executor.wait_any(list(running)):
                stage = running.pop(future)
                try:
                    executor.outcome(future)
                except Exception as error:
                    raise UcapError(f"stage {stage.label or stage.kind} failed: {error} "
                                    f"(its directory: {stage.path(root)})") from error
                finished.add(stage.key)
                report(f"  done   {stage.label or stage.kind} (at {time.perf_counter() - started:.0f} s)")
    finally:
        executor.close()
    return {s.key: s.result(root) for s in stages}
