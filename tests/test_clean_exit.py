"""A pipeline that ends normally ends without warnings: its local workers exit on their own."""

import os
import subprocess
import sys
import textwrap


def test_local_workers_that_generated_data_exit_without_leaking_semaphores(tmp_path):
    (tmp_path / "job.py").write_text(textwrap.dedent("""
        def generate(out):  # a data stage's work: generation with its own pool of 2 processes
            from ucap.data.generate import GenerationConfig, generate
            return str(generate(GenerationConfig(level="goto", agent="standard", episodes=20, block_size=10), out,
                                workers=2))
    """))
    (tmp_path / "main.py").write_text(textwrap.dedent(f"""
        import job
        from ucap.experiments.executor import LocalExecutor

        if __name__ == "__main__":
            executor = LocalExecutor(2)
            futures = [executor.pool.submit(job.generate, r"{tmp_path}/d%d.zarr" % i) for i in range(2)]
            print([f.result() for f in futures])
            executor.close()
    """))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), *sys.path])}
    done = subprocess.run([sys.executable, str(tmp_path / "main.py")], capture_output=True, text=True, env=env,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    assert "leaked" not in done.stderr and "Warning" not in done.stderr, done.stderr


def test_a_pipeline_stopped_by_sigterm_leaves_no_lock_no_worker_and_no_warning(tmp_path):
    """SIGTERM of `ucap reproduce` while a stage generates data in a worker: the stage unwinds (its lock
    released, its generation processes stopped), the worker leaves, and nothing is printed after the one line
    (it used to print two resource-tracker warnings and leave the stage locks of dead workers)."""
    import glob
    import signal
    import time

    (tmp_path / "main.py").write_text(textwrap.dedent(f"""
        import sys
        from ucap.cli import Terminated, _sigterm_as_interrupt
        from ucap.experiments.executor import LocalExecutor, run_pipeline
        from ucap.experiments.graph import Builder
        from ucap.experiments.presets import get_preset

        if __name__ == "__main__":
            with _sigterm_as_interrupt():
                try:
                    run_pipeline([Builder("goto", get_preset("demo")).data], r"{tmp_path}/run", LocalExecutor(1),
                                 report=lambda line: None)
                except Terminated:
                    print("ucap: terminated", file=sys.stderr)
                    sys.exit(143)
    """))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.Popen([sys.executable, str(tmp_path / "main.py")], stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True)
    deadline = time.monotonic() + 240  # a safety net against a hang, not a timing requirement
    while not glob.glob(f"{tmp_path}/run/stages/*/**/block-*.npz", recursive=True) and proc.poll() is None:
        assert time.monotonic() < deadline, "the data stage never wrote a block"
        time.sleep(0.05)
    assert glob.glob(f"{tmp_path}/run/stages/*.lock")  # the stage is running, under its lock
    proc.send_signal(signal.SIGTERM)
    err = proc.communicate(timeout=120)[1]
    assert proc.returncode == 143 and err == "ucap: terminated\n", err[-3000:]
    assert not glob.glob(f"{tmp_path}/run/**/*.lock", recursive=True)
    deadline = time.monotonic() + 60  # the fork server and the resource tracker leave once the pipeline has gone
    while (left := subprocess.run(["ps", "-o", "pid=,cmd=", "-g", str(proc.pid)], capture_output=True,
                                  text=True).stdout.strip()) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert left == ""


def test_a_stage_cut_short_inside_a_coroutine_leaves_quietly(tmp_path):
    """SIGTERM while a stage is inside a coroutine's first steps (zarr opening a group): the worker exits 143
    and prints nothing, not "coroutine ... was never awaited" or a failed event loop's ``__del__`` (both were
    printed after `ucap: terminated`)."""
    (tmp_path / "main.py").write_text(textwrap.dedent("""
        from ucap.experiments import executor

        async def open_group():
            return None

        class HalfBuiltLoop:  # asyncio's event loop when the signal came inside its constructor
            def __del__(self):
                raise AttributeError("'_UnixSelectorEventLoop' object has no attribute '_ssock'")

        def stage(*args):
            pending, loop = open_group(), HalfBuiltLoop()  # the signal arrives before either is done
            raise executor._WorkerTerminated

        executor.run_stage = stage
        executor._run_stage_in_worker()
    """))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    done = subprocess.run([sys.executable, str(tmp_path / "main.py")], capture_output=True, text=True, env=env,
                          timeout=120)
    assert done.returncode == 143 and done.stderr == "", done.stderr
