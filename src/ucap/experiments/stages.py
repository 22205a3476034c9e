"""Pipeline stages, cached by content.

A :class:`Stage` is one unit of work (build the datasets, train one IVD, train
one planner, evaluate one model...) described by its ``kind``, a JSON-able
``config`` (what its job reads) and the stages it reads (``inputs``). A stage
lives in ``ROOT/stages/<kind>-<key>/`` and is done when that directory holds
``stage.json``, written last.

**The key** names the exact recipe of a stage's result. It hashes:

* the **fully resolved configs** its job builds (:data:`ucap.experiments.jobs.RECIPES`):
  the ``TrainConfig`` after ``apply_preset``, the ``IVDTrainConfig``, the
  ``ILTrainConfig``, the ``InferenceConfig``, every ``GenerationConfig`` and
  the dataset sizes of a data stage, with every default filled in, so editing
  a default rebuilds the stages it reaches; paths are placeholders
  (``<data>/goto/pooled-train.zarr``, ``<out>``);
* a **code fingerprint**: the package version and a hash of the source files
  the kind runs (:func:`ucap.experiments.jobs.code`), so editing the trainer
  rebuilds the trained models and not the datasets;
* the keys of its inputs.

**The rule for settings**: a setting enters the key when it changes what the
stage computes, and stays out when it only says where the stage runs or how
much it reports (:data:`RUNTIME`: ``device``, ``log_every``, ``workers``). A
CPU and a GPU run the same computation, up to floating-point rounding, so
``auto``, ``cpu`` and ``cuda`` (or another machine) reuse the same stages; a
device would enter the key of a stage whose output it changed otherwise, and
none does today. ``precision`` is in the key as requested (``auto`` too, which
picks bf16 or fp32 per machine as ``auto`` picks the device); ``val_every``
and ``ckpt_every`` are, since they decide which weights ``best.pt`` keeps.
The JSON is dumped with sorted keys and no absolute path, so a key is the
same in every process and on every machine. Hence:

* running a pipeline again reuses every finished stage;
* changing one setting or one module changes the keys of the stages it reaches
  and of everything downstream of them, which are rebuilt; nothing else is;
* a stage whose inputs changed is never reused, because its key changed.

An interrupted stage has no ``stage.json``: training stages resume from their
last checkpoint, the others start again.

**Records** (:func:`export_records`, ``ucap cache export``): a stage's
``stage.json`` alone, without its files, marked :data:`RECORD_ONLY`. A record
is done for every result a pipeline writes (an evaluation's success, a
model's budget), so a run carried to another machine as records goes on
where it stopped; a record is rebuilt only when a stage that has to run reads
its files (:func:`ucap.experiments.executor.stages_to_run`).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from pathlib import Path

from ucap.core import __version__
from ucap.core.errors import UcapError
from ucap.experiments.jobs import RECIPES, code_of

#: The file that marks a stage directory holding only its record (``stage.json``), its other files left behind.
RECORD_ONLY = "record-only"
#: Settings that do not change a stage's result: never part of a key.
RUNTIME = frozenset({"device", "log_every", "workers"})
#: Recipe fields that hold paths (written with forward slashes, whatever the OS).
PATHS = frozenset({"data", "val_data", "out", "examples", "warm_start"})
PACKAGE = Path(__file__).resolve().parents[1]
#: The file that marks a results directory as ucap's (``reproduce --out``, ``cache import``): what lets a run
#: write into a directory that is not empty, never the folders it happens to hold.
RESULTS_MARKER = "ucap-reproduce.json"
RESULTS_FORMAT = "ucap-reproduce"


def check_results_dir(out: Path) -> None:
    """A pipeline writes into a new or empty directory or one marked as a results directory
    (:data:`RESULTS_MARKER`; one of before the marker: a ``stages/`` holding finished stages), never among the
    user's files (an empty ``stages/`` beside them is not a run)."""
    from ucap.core.digests import read_sealed_json
    from ucap.core.locks import check_output

    out = check_output(out, directory=True)
    if not out.is_dir() or not any(out.iterdir()):
        return
    if (out / RESULTS_MARKER).is_file():
        if read_sealed_json(out / RESULTS_MARKER, "results directory marker").get("format") == RESULTS_FORMAT:
            return
    elif any((out / "stages").glob("*/stage.json")):
        return  # a run from before the marker: its finished stages
    raise UcapError(f"--out {out} is not empty and is not a ucap reproduce directory (no {RESULTS_MARKER}); "
                    "choose a new or empty directory")


def claim_results_dir(out: Path) -> None:
    """Mark ``out`` as a results directory (after :func:`check_results_dir`)."""
    from ucap.core.digests import write_json_atomic

    out = Path(out)
    if not (out / RESULTS_MARKER).is_file():
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out / RESULTS_MARKER, {"format": RESULTS_FORMAT, "ucap_version": __version__})


def read_record(path: Path) -> dict:
    """A stage's ``stage.json``, its digest checked (one from before digests: with one note)."""
    from ucap.core.digests import read_sealed_json

    record = read_sealed_json(path, "stage record")
    if not isinstance(record.get("result"), (dict, type(None))):
        raise UcapError(f"{path} is damaged: its result is not what ucap writes; remove the stage to run it again")
    return record


@lru_cache(maxsize=None)
def source_digest(relative: str) -> str:
    """sha256 of one source file under the package (line endings normalised: the same on every OS)."""
    return hashlib.sha256((PACKAGE / relative).read_bytes().replace(b"\r\n", b"\n")).hexdigest()


@lru_cache(maxsize=None)
def source_files(entries: tuple[str, ...]) -> tuple[str, ...]:
    """The ``.py`` files of ``entries`` (files, or folders ending in ``/``), sorted, relative to the package."""
    files = set()
    for entry in entries:
        if entry.endswith("/"):
            files.update(p.relative_to(PACKAGE).as_posix() for p in (PACKAGE / entry).rglob("*.py"))
        elif (PACKAGE / entry).is_file():
            files.add(entry)
        else:
            raise UcapError(f"the code of a stage kind names {entry}, which is not in the ucap package")
    return tuple(sorted(files))


def code_fingerprint(entries: tuple[str, ...]) -> str:
    """The package version and the content of the source files ``entries`` name."""
    digest = hashlib.sha256(__version__.encode())
    for name in source_files(tuple(entries)):
        digest.update(f"{name}:{source_digest(name)}\n".encode())
    return digest.hexdigest()[:16]


def _result_settings(value):
    """``value`` without the :data:`RUNTIME` settings, at any depth, and with portable paths."""
    if isinstance(value, dict):
        return {k: (Path(v).as_posix() if k in PATHS and isinstance(v, str) else _result_settings(v))
                for k, v in value.items() if k not in RUNTIME}
    if isinstance(value, (list, tuple)):
        return [_result_settings(v) for v in value]
    return value


def recipe(kind: str, config: dict, inputs) -> dict:
    """The resolved configs a stage's job builds, minus :data:`RUNTIME`, with placeholder paths."""
    if kind not in RECIPES:
        raise UcapError(f"unknown stage kind {kind!r}")
    try:
        resolved = RECIPES[kind](config, {name: Path(f"<{name}>") for name in inputs}, Path("<out>"))
    except (KeyError, TypeError) as error:
        raise UcapError(f"the config of a {kind} stage does not resolve ({type(error).__name__}: {error})") from None
    return _result_settings(resolved)


@dataclass(frozen=True, eq=False)
class Stage:
    kind: str
    config: dict
    inputs: dict[str, "Stage"] = field(default_factory=dict)
    label: str = ""  # for progress messages only (not part of the key)

    @cached_property
    def key(self) -> str:
        """See the module docstring (computed once: a stage's config and inputs do not change)."""
        content = {"kind": self.kind, "recipe": recipe(self.kind, self.config, self.inputs),
                   "code": code_fingerprint(code_of(self.kind, self.config)),
                   "inputs": {name: stage.key for name, stage in sorted(self.inputs.items())}}
        return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()[:16]

    def path(self, root: str | Path) -> Path:
        return Path(root) / "stages" / f"{self.kind}-{self.key}"

    def done(self, root: str | Path) -> bool:
        return (self.path(root) / "stage.json").exists()

    def result(self, root: str | Path) -> dict:
        return read_record(self.path(root) / "stage.json")["result"] or {}

    def record_only(self, root: str | Path) -> bool:
        """Done, but its files are not here (a record: :func:`export_records`)."""
        return (self.path(root) / RECORD_ONLY).exists()


def export_records(root: str | Path, dest: str | Path) -> int:
    """Copy the record (``stage.json``) of every finished stage under ``root`` into ``dest`` (a results
    directory of records alone: kilobytes, where the stages' models and datasets are megabytes); how many."""
    count = 0
    check_results_dir(Path(dest))
    for record in sorted(Path(root).glob("stages/*/stage.json")):
        read_record(record)  # an edited record is not carried on
        claim_results_dir(Path(dest))
        target = Path(dest) / "stages" / record.parent.name
        target.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(record, target / "stage.json")
        (target / RECORD_ONLY).touch()
        count += 1
    if not count:
        raise UcapError(f"{root} holds no finished stage (no stages/*/stage.json)")
    return count


def import_records(source: str | Path, root: str | Path) -> int:
    """Copy into the results directory ``root`` every record of ``source`` (:func:`export_records`) whose stage
    ``root`` has not finished (a half-done stage there gives way to the finished record); how many."""
    records = sorted(Path(source).glob("stages/*/stage.json"))
    if not records:
        raise UcapError(f"{source} holds no stage record (no stages/*/stage.json)")
    count = 0
    check_results_dir(Path(root))
    for record in records:
        read_record(record)
    claim_results_dir(Path(root))
    for record in records:
        target = Path(root) / "stages" / record.parent.name
        if (target / "stage.json").exists():
            continue
        shutil.rmtree(target, ignore_errors=True)
        target.mkdir(parents=True)
        shutil.copyfile(record, target / "stage.json")
        (target / RECORD_ONLY).touch()
        count += 1
    return count


def run_stage(kind: str, config: dict, inputs: dict[str, str], out: str, threads: int = 0,
              embodiments: list[dict] = ()) -> dict:
    """Run one stage in this process (what executors call); returns its result.

    ``inputs`` maps input names to their stage directories. ``threads`` caps
    torch's intra-op threads so parallel jobs do not oversubscribe the cores.
    ``embodiments``: the driver's own agents (:func:`ucap.core.embodiments.user_embodiments`),
    which a spawned or Ray worker does not have.
    """
    import torch

    from ucap.core.embodiments import register_definitions

    register_definitions(embodiments)
    if threads:
        torch.set_num_threads(threads)
    from ucap.experiments.jobs import JOBS, RESUMABLE

    if kind not in JOBS:
        raise UcapError(f"unknown stage kind {kind!r}")
    from ucap.core.digests import write_json_atomic
    from ucap.core.locks import output_lock

    out_path = Path(out)
    with output_lock(out_path):  # two pipelines sharing one --out never run the same stage at once
        if out_path.exists() and kind not in RESUMABLE:
            shutil.rmtree(out_path)  # a half-done non-resumable stage starts again
        out_path.mkdir(parents=True, exist_ok=True)
        started = time.perf_counter()
        result = JOBS[kind](config, {k: Path(v) for k, v in inputs.items()}, out_path) or {}
        record = {"kind": kind, "config": config, "inputs": inputs, "result": result,
                  "seconds": time.perf_counter() - started, "finished": time.strftime("%Y-%m-%d %H:%M:%S")}
        write_json_atomic(out_path / "stage.json", record, indent=2)
    return result


def closure(stages: list[Stage]) -> list[Stage]:
    """Every stage needed by ``stages``, each once (by key), inputs before the stages that read them."""
    order: list[Stage] = []
    seen: set[str] = set()

    def visit(stage: Stage) -> None:
        if stage.key in seen:
            return
        for dep in stage.inputs.values():
            visit(dep)
        seen.add(stage.key)
        order.append(stage)

    for stage in stages:
        visit(stage)
    return order
