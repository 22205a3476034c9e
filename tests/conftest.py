import contextlib
import io
import os
import subprocess

import pytest
import torch

# One thread per test process: `make test` runs one pytest worker per core, and torch's default of one thread
# per core on top of that oversubscribes them (a test then waits on spin-waiting threads, several times slower).
# Subprocesses the tests start inherit it through OMP_NUM_THREADS.
torch.set_num_threads(1)
os.environ.setdefault("OMP_NUM_THREADS", "1")


def run_main(args) -> subprocess.CompletedProcess:
    """``ucap ARGS`` through :func:`ucap.cli.main` in this process (much cheaper than a new interpreter)."""
    from ucap.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main([str(a) for a in args])
        except SystemExit as exit_:
            code = exit_.code
    return subprocess.CompletedProcess(args, code, out.getvalue(), err.getvalue())


def error_exit_code(line: str) -> int:
    """The exit status of a ``ucap: error:`` line: 2 for a bad command line (argparse's line points at
    ``--help``), 1 for an error while running."""
    return 2 if line.rstrip().endswith("--help')") else 1

from ucap.core.embodiments import PAPER_AGENTS


@pytest.fixture(params=PAPER_AGENTS, ids=lambda a: f"agent{a}")
def paper_agent(request):
    return request.param


@pytest.fixture
def fresh_registry(monkeypatch):
    """Only the built-in agents, as in a new process; the agents a test defines are gone after it. The
    fixture's value starts afresh again when called (a new session)."""
    from ucap.core import embodiments

    def reset():
        built_in = embodiments._BUILT_IN
        monkeypatch.setattr(embodiments, "_REGISTRY", {i: e for i, e in embodiments._REGISTRY.items() if i in built_in})
        monkeypatch.setattr(embodiments, "_ALIASES", {a: i for a, i in embodiments._ALIASES.items() if i in built_in})

    reset()
    return reset


@pytest.fixture(autouse=True, scope="session")
def _private_embedding_cache(tmp_path_factory):
    """Keep the tests' instruction-embedding cache out of the user's home directory."""

    previous = os.environ.get("UCAP_CACHE_DIR")
    os.environ["UCAP_CACHE_DIR"] = str(tmp_path_factory.mktemp("ucap-cache"))
    yield
    if previous is None:
        os.environ.pop("UCAP_CACHE_DIR", None)
    else:
        os.environ["UCAP_CACHE_DIR"] = previous


def pytest_collection_modifyitems(config, items):
    """Under ``pytest -n`` (``--dist loadgroup``), the tests that share a module-scoped fixture (a trained model,
    a pipeline's stage cache) run on one worker, so it is built once; every other test goes where there is room."""
    for item in items:
        definitions = getattr(item, "_fixtureinfo", None)
        if definitions is None:
            continue
        if any(defs and defs[-1].scope == "module" for defs in definitions.name2fixturedefs.values()):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
