"""Executors: run independent stages in parallel, on local processes or a Ray cluster.

:func:`run_pipeline` walks the stage graph: every stage whose inputs are done
is submitted at once, and the next ones as soon as their inputs finish.
Finished stages (``stage.json`` present) are skipped: that is the cache. A
finished stage kept as a record alone (``ucap cache export``) is rebuilt
only when a stage that runs reads it (:func:`stages_to_run`).

* :class:`LocalExecutor` -- a pool of ``workers`` fresh processes (each with its
  own torch: forked from a fork server that only imported it, or spawned off
  Linux: :func:`worker_context`), each capped at ``cores // workers`` threads. On a
  machine with several GPUs, worker ``k`` sees only GPU ``k mod count``
  (``CUDA_VISIBLE_DEVICES``, set before its torch touches CUDA), so parallel
  stages spread over the GPUs instead of all landing on the first.
* :class:`RayExecutor` -- ``ray.remote`` tasks on the cluster at ``address``
  (``auto``, ``ray://host:10001``, or ``local`` for a runtime started here).
  Every node must see the output directory (a shared file system) and have
  ucap installed. Install Ray with ``pip install 'ucap[ray]'``. A network
  stage (one with a ``device``) asks Ray for one GPU when its device is cuda,
  or ``auto`` on a cluster that has GPUs (:func:`gpus_for`); Ray then places
  it on a GPU node and makes that GPU the task's ``cuda``. Data stages never
  take a GPU.

Both send each stage the agents defined in this process
(:func:`ucap.core.embodiments.user_embodiments`): their workers start without them.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import select
import shutil
import signal
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Callable

from ucap.core.embodiments import user_embodiments
from ucap.core.errors import UcapError
from ucap.experiments.stages import Stage, closure, run_stage


def visible_gpus() -> list[str]:
    """This machine's GPUs as ``CUDA_VISIBLE_DEVICES`` names them (what a child process may be given)."""
    import torch

    count = torch.cuda.device_count()
    listed = [d.strip() for d in os.environ.get("CUDA_VISIBLE_DEVICES", "").split(",") if d.strip()]
    return listed[:count] if listed else [str(i) for i in range(count)]


def gpu_of_worker(worker: int, gpus: list[str]) -> str | None:
    """The GPU worker ``worker`` gets: ``gpus[worker mod count]``, or None (leave it be) with fewer than two."""
    return gpus[worker % len(gpus)] if len(gpus) > 1 else None


#: How long a worker whose pipeline died may take to unwind its stage before it is ended outright.
UNWIND_SECONDS = 5.0


def _die_with(pipeline: int) -> None:
    """On Linux, end this worker (SIGTERM) when the pipeline's process dies, even by SIGKILL: an orphaned worker
    would go on training a stage nobody waits for, holding its lock and the cores. A forked worker's parent is
    the fork server, which lives as long as its workers do, so a thread waits on the pipeline's own process
    (a pidfd); where there is none (an old kernel), the kernel's parent-death signal of a spawned worker."""
    if not sys.platform.startswith("linux"):
        return
    try:
        handle = os.pidfd_open(pipeline)
    except (AttributeError, OSError):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG: the parent's death
        return

    def wait_for_the_pipeline() -> None:
        select.select([handle], [], [])
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(UNWIND_SECONDS)  # the stage unwinds and the worker leaves; one that did not (a signal caught
        os._exit(128 + signal.SIGTERM)  # between two calls, or in code that swallows it) is ended here

    threading.Thread(target=wait_for_the_pipeline, name="ucap-die-with-pipeline", daemon=True).start()


class _WorkerTerminated(BaseException):
    """SIGTERM in a stage worker (the pipeline stopping it, or dying): raised where the stage is, so that it
    unwinds (its lock released, its generation workers stopped) before the worker leaves."""


def _terminated(signum, frame) -> None:
    raise _WorkerTerminated


def _start_worker(counter, gpus: list[str], pipeline: int) -> None:
    """First thing in each worker process, before any stage imports torch: SIGTERM unwinds the stage, die with
    the pipeline, and take the next worker number's GPU. A SIGTERM before it is done ends the worker at once:
    no stage has started, and raised here it would print concurrent.futures' ``Exception in initializer``."""
    signal.signal(signal.SIGTERM, _leave)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the pipeline stops the stages
    _die_with(pipeline)
    _take_gpu(counter, gpus)
    _unnamed_locks()
    signal.signal(signal.SIGTERM, _terminated)


def _leave(signum, frame) -> None:
    os._exit(128 + signum)


def _unnamed_locks() -> None:
    """Make this worker's default multiprocessing context fork's, whose locks have no name: libraries make theirs
    lazily from the default context (tqdm's write lock, numcodecs' Blosc mutex), which here would be named
    semaphores of the forkserver context that a worker stopped by SIGTERM (``os._exit``) never unlinks, and the
    resource tracker would print a warning after ``ucap: terminated``. Stage code starts its own processes from
    an explicit context (data generation: fork)."""
    if sys.platform.startswith("linux"):
        multiprocessing.set_start_method("fork", force=True)


def _run_stage_in_worker(*args) -> dict:
    """:func:`run_stage` in a worker: stopped by SIGTERM, the stage unwinds, then the worker leaves at once
    (no result to send: the pipeline is ending)."""
    import gc
    import warnings

    with warnings.catch_warnings():  # the filters as they were, after every stage
        try:
            return run_stage(*args)
        except _WorkerTerminated:
            # What the signal cut short half-way (zarr opening a group: a coroutine never awaited, an event
            # loop half built whose __del__ fails) complains as the stage's frames go. The pipeline is ending,
            # this worker exits next, and nothing but "ucap: terminated" is printed
            warnings.simplefilter("ignore", RuntimeWarning)
            sys.unraisablehook = lambda unraisable: None
        gc.collect()  # the stage's frames, gone with the exception: their semaphores are released, not leaked
    sys.stderr.flush()
    os._exit(143)


def _take_gpu(counter, gpus: list[str]) -> None:
    """Make the next worker number's GPU this process's only one (``CUDA_VISIBLE_DEVICES``)."""
    with counter.get_lock():
        worker = counter.value
        counter.value += 1
    gpu = gpu_of_worker(worker, gpus)
    if gpu is not None:
        os.environ["CUDA_VISIBLE_DEVICES"] = gpu


#: What a Linux stage worker starts with: imported once in the fork server, not in every worker.
PRELOAD = ["torch", "torch._dynamo", "numpy", "ucap.experiments.stages", "ucap.train.loop", "ucap.eval.evaluate"]


def worker_context():
    """How stage workers start. On Linux, forked from a fork server that imported torch and the stage code once
    (:data:`PRELOAD`: a worker is ready in a fraction of a second, not the seconds an import of torch takes) and
    has done nothing else, so no thread or CUDA state is copied into a worker; elsewhere, spawned. A fork
    server keeps the environment it started with: a worker gets what differs (its GPU, the agents) explicitly."""
    if not sys.platform.startswith("linux"):
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(PRELOAD)
    return context


class LocalExecutor:
    def __init__(self, workers: int = 1, threads: int | None = None):
        self.workers = self.capacity = max(1, workers)  # stages handed out at once: the next is chosen when one ends
        self.threads = threads or max(1, (os.cpu_count() or 1) // self.workers)
        self.gpus = visible_gpus() if self.workers > 1 else []  # one worker keeps every GPU (cuda:N works)
        context = worker_context()
        self.pool = ProcessPoolExecutor(self.workers, mp_context=context, initializer=_start_worker,
                                        initargs=(context.Value("i", 0), self.gpus, os.getpid()))

    def submit(self, stage: Stage, root: Path):
        with _signals_deferred():  # a worker started half-way would outlive the pipeline and fail at its exit
            return self.pool.submit(_run_stage_in_worker, stage.kind, stage.config,
                                    {k: str(v.path(root)) for k, v in stage.inputs.items()}, str(stage.path(root)),
                                    self.threads, user_embodiments())

    def wait_any(self, futures: list):
        done, _ = wait(futures, return_when=FIRST_COMPLETED)
        return list(done)

    @staticmethod
    def outcome(future):
        return future.result()

    def close(self) -> None:
        """Idle workers exit on their own; workers still running a stage are stopped now (a failed stage or
        Ctrl-C ends the pipeline without waiting for the others; training stages resume from their checkpoints
        next time). Terminating an idle worker would skip its exit handlers, leaking the semaphores its data
        generation workers shared (Python then warns at exit)."""
        if all(item.future.done() for item in self.pool._pending_work_items.values()):
            self.pool.shutdown(wait=True)
            return
        processes = list((self.pool._processes or {}).values())
        manager = self.pool._executor_manager_thread
        self.pool.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            if process.is_alive():
                process.terminate()
        for process in processes:
            process.join(timeout=10)
        if manager is not None:  # it closes its wake-up pipe as it ends: Python 3.11's exit hook, writing to that
            manager.join(timeout=10)  # pipe while it closes, printed "Bad file descriptor" after the pipeline


@contextlib.contextmanager
def _signals_deferred():
    """SIGTERM and Ctrl-C held until the block is done, then raised: one arriving while the pool starts a
    worker (inside ``Process.start``) left a process the pool did not know of, which started after the pipeline
    had gone and printed a traceback (its semaphores unlinked). Signals reach Python handlers in the main thread
    only; elsewhere, and for a signal ignored, nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held: list[int] = []
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for number, handler in previous.items():
        if handler not in (signal.SIG_IGN, None):
            signal.signal(number, lambda signum, frame: held.append(signum))
    try:
        yield
    finally:
        for number, handler in previous.items():
            if handler not in (signal.SIG_IGN, None):
                signal.signal(number, handler)
        if held:
            signal.raise_signal(held[0])


class RayExecutor:
    capacity = None  # every ready stage at once: the cluster's scheduler places them

    def __init__(self, address: str, threads: int = 1):
        try:
            import ray
        except ImportError:
            raise UcapError("--ray needs Ray: pip install 'ucap[ray]'") from None
        self.ray = ray
        if not ray.is_initialized():
            try:
                if address == "local":
                    ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False)
                else:
                    ray.init(address=address, log_to_driver=False)
            except (ConnectionError, RuntimeError, ValueError) as error:  # a bad or unreachable address
                reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
                raise UcapError(f"--ray {address}: cannot connect to a Ray cluster ({reason}); use 'auto', "
                                "'ray://host:10001' or 'local'") from None
        self.threads = threads
        self.cluster_gpus = ray.cluster_resources().get("GPU", 0)
        self.task = ray.remote(num_cpus=threads)(run_stage)

    def submit(self, stage: Stage, root: Path):
        task = self.task.options(num_gpus=gpus_for(stage, self.cluster_gpus))
        return task.remote(stage.kind, stage.config, {k: str(v.path(root)) for k, v in stage.inputs.items()},
                           str(stage.path(root)), self.threads, user_embodiments())

    def wait_any(self, futures: list):
        done, _ = self.ray.wait(futures, num_returns=1)
        return done

    def outcome(self, future):
        return self.ray.get(future)

    def close(self) -> None:
        pass


def gpus_for(stage: Stage, cluster_gpus: float) -> int:
    """GPUs a Ray task of ``stage`` asks for: one for a network stage on cuda, or on ``auto`` when the
    cluster has GPUs (``auto`` means cuda wherever one is, and the driver cannot see the nodes' devices
    otherwise); none for ``cpu`` and for stages without a device (datasets)."""
    device = stage.config.get("device")
    if device in (None, "cpu"):
        return 0
    if device == "auto":
        return 1 if cluster_gpus else 0
    if not cluster_gpus:
        raise UcapError(f"stage {stage.label or stage.kind} asks for --device {device}, but the Ray cluster has "
                        "no GPU (use --device auto or cpu)")
    return 1


def make_executor(ray: str | None = None, workers: int = 1):
    return RayExecutor(ray) if ray else LocalExecutor(workers)


#: Rough relative cost of a stage kind: ready stages are submitted longest first, so a long
#: training run does not wait behind a queue of short evaluations (executors start work in
#: submission order). A view of the data (``subset``) takes seconds but is what every model of a
#: smaller data size waits for, so it goes first.
STAGE_COST = {"subset": 6, "data": 5, "planner": 4, "finetune": 3, "distill": 3, "il": 2, "ivd": 2, "dynamics": 2, "evaluate": 1,
              "fewshot-data": 3, "fewshot-finetune": 3, "fewshot-ivd": 2}


def progress_line(done: int, total: int, elapsed: float, width: int = 20) -> str:
    """``[#####-----] 5/20 stages, 3 min so far, about 9 min left``: the time left is the mean time of the stages
    done so far times the stages left (stages differ in cost, so it is a rough guide)."""
    filled = width * done // total if total else width
    left = elapsed / done * (total - done) if done else None
    estimate = f", about {_minutes(left)} left" if left is not None and done < total else ""
    return f"[{'#' * filled}{'-' * (width - filled)}] {done}/{total} stages, {_minutes(elapsed)} so far{estimate}"


def _minutes(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 60 else f"{seconds / 60:.0f} min"


def stages_to_run(stages: list[Stage], root: Path) -> list[Stage]:
    """The stages of ``stages`` (a :func:`closure`) that are not done, and the records among the inputs of those
    (:data:`ucap.experiments.stages.RECORD_ONLY`: a stage that runs reads its inputs' files, which a record
    lacks), in the order of ``stages``."""
    run = {s.key for s in stages if not s.done(root)}
    for stage in reversed(stages):  # a stage's consumers come after it in a closure
        if stage.key in run:
            run.update(d.key for d in stage.inputs.values() if d.record_only(root))
    return [s for s in stages if s.key in run]


def phase_ranks(phases: list[list[Stage]]) -> dict[str, int]:
    """Each stage's first phase (the index of the first target list that needs it)."""
    ranks: dict[str, int] = {}
    for rank, phase in enumerate(phases):
        for stage in closure(phase):
            ranks.setdefault(stage.key, rank)
    return ranks


def run_pipeline(targets: list[Stage], root: str | Path, executor,
                 report: Callable[[str], None] = print, phases: list[list[Stage]] | None = None,
                 on_phase: Callable[[int], None] | None = None) -> dict[str, dict]:
    """Run every stage ``targets`` need that is not done yet; results by stage key. ``report`` gets a line per
    stage queued and per stage done, the latter with the progress over the stages to run (:func:`progress_line`).

    Ready stages go longest first (:data:`STAGE_COST`). ``phases`` (lists of targets) put the stages of an earlier
    phase before those of a later one, so an interrupted run leaves whole results behind (every model of the
    first phases and their evaluations) rather than many half-trained models; targets in no phase go last.
    ``on_phase(i)`` is called once phase ``i``'s targets are all done (at the start for those already done), so a
    pipeline can write the results it has while later phases still run.

    A failed stage is reported when it fails; the stages that need it are dropped, and every other stage goes on
    (hours of independent training are not thrown away for one bad stage). The run then ends with an error that
    names each failed stage and its directory."""
    root = Path(root)
    stages = closure(targets)
    todo = stages_to_run(stages, root)
    report(f"{len(stages)} stages, {len(stages) - len(todo)} cached, {len(todo)} to run "
           f"({type(executor).__name__})")
    ranks, last = phase_ranks(phases or []), len(phases or [])

    def urgency(stage: Stage) -> tuple[int, int]:
        return ranks.get(stage.key, last), -STAGE_COST.get(stage.kind, 0)

    running: dict = {}
    rebuilt = {s.key for s in todo}  # records among them stay done on disk until their stage is handed out
    finished = {s.key for s in stages if s.done(root) and s.key not in rebuilt}
    waiting = list(range(len(phases or [])))

    def phases_done() -> None:
        for i in [i for i in waiting if all(s.key in finished for s in phases[i])]:
            waiting.remove(i)
            if on_phase:
                on_phase(i)

    phases_done()
    started, total, ran = time.perf_counter(), len(todo), 0
    failed, dropped = [], 0
    capacity = getattr(executor, "capacity", None)  # stages it takes at once; None: every ready one
    try:
        while todo or running:
            ready = [s for s in todo if all(d.key in finished for d in s.inputs.values())]
            free = len(ready) if capacity is None else capacity - len(running)
            for stage in sorted(ready, key=urgency)[:max(0, free)]:
                todo.remove(stage)
                if stage.record_only(root):  # rebuilt (a stage that runs reads its files); its record kept till now,
                    shutil.rmtree(stage.path(root))  # so an interrupted run leaves every unstarted record behind
                running[executor.submit(stage, root)] = stage
                report(f"  queued {stage.label or stage.kind} [{stage.kind}-{stage.key}]")
            if not running:
                raise UcapError("the stage graph has stages whose inputs can never finish")
            for future in executor.wait_any(list(running)):
                stage = running.pop(future)
                try:
                    executor.outcome(future)
                except Exception as error:
                    failed.append(f"stage {stage.label or stage.kind} failed: {error} (its directory: "
                                  f"{stage.path(root)})")
                    needing = [s for s in todo if any(d.key == stage.key for d in closure([s]))]
                    todo = [s for s in todo if s not in needing]
                    dropped += len(needing)
                    report(f"  FAILED {failed[-1]}; {len(needing)} stages that need it dropped, the others go on")
                    continue
                finished.add(stage.key)
                ran += 1
                report(f"  done   {stage.label or stage.kind}  "
                       f"{progress_line(ran, total, time.perf_counter() - started)}")
                phases_done()
    finally:
        executor.close()
    if failed:
        raise UcapError("; ".join(failed) + (f"; {dropped} stages that need them did not run" if dropped else ""))
    return {s.key: s.result(root) for s in stages}
