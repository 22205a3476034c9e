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
