"""Run independent tasks in sequence here or as Ray tasks on a cluster; write what they made.

A :class:`Task` is a key (the artefact's inputs hash or file stem), a label, a picklable
module-level function and its arguments. The function is called as ``fn(folder, *args)``
with ``folder`` a fresh temporary folder on whichever machine runs it (holding the task's
``inputs``: file bytes it needs, under their relative paths); every file it leaves there
travels back to the driver as bytes, with its return value, and the driver writes the files
atomically under its own destination folder. A cluster so needs no shared file system; the
callers leave out a task whose artefact the destination already holds.

A task that raises comes back as its key and error text; the others finish, and
:meth:`Outcome.raise_failures` names every failed key. Ctrl-C on the driver cancels the
outstanding Ray tasks and shuts down a Ray it started. ``ray`` is imported only by the Ray
executor.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import tempfile
import time
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import EcoAccError
from .fileio import write_atomic
from .progress import progress_bar

_log = logging.getLogger(__name__)

EXECUTORS = ("local", "ray")
#: environment of every Ray worker: a task holds one core, so one BLAS/OpenMP/numba thread
WORKER_ENV = {
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "NUMBA_NUM_THREADS": "1",
    "RAY_DISABLE_USAGE_STATS": "1",
}


@dataclass(frozen=True)
class ExecutorOptions:
    """``local``: the tasks one after another in this process. ``ray``: Ray tasks, on a
    local Ray started on this machine's cores (``address`` None) or on the cluster at
    ``address`` (``auto``: the one this machine's ``ray start`` joined)."""

    kind: str = "local"
    address: str | None = None
    num_cpus: int | None = None  # a local Ray's cores (default: all of this machine's)

    def __post_init__(self) -> None:
        if self.kind not in EXECUTORS:
            raise EcoAccError(f"unknown executor '{self.kind}' (known: {', '.join(EXECUTORS)})")
        if self.address is not None and self.kind != "ray":
            raise EcoAccError("--ray-address needs --executor ray")


LOCAL = ExecutorOptions()


@dataclass(frozen=True)
class Task:
    key: str
    label: str
    fn: Callable[..., Any]
    args: tuple[Any, ...] = ()
    inputs: dict[str, bytes] = field(default_factory=dict)


@dataclass(frozen=True)
class TaskOutput:
    """What a task sends back: its files (relative path -> bytes), its return value, the
    error text if it failed, and how long the function ran, where."""

    files: dict[str, bytes]
    value: Any
    error: str | None
    seconds: float
    host: str
    pid: int
    folder: str  # the temporary folder it ran in (removed)


@dataclass
class Outcome:
    """Every task's output by key (completed ones) and the failed ones' error text."""

    outputs: dict[str, TaskOutput] = field(default_factory=dict)
    failed: dict[str, str] = field(default_factory=dict)
    written: list[Path] = field(default_factory=list)

    def value(self, key: str) -> Any:
        return self.outputs[key].value

    def raise_failures(self) -> None:
        if self.failed:
            lines = [f"{key}: {_last_line(error)}" for key, error in self.failed.items()]
            done = len(self.outputs)
            raise EcoAccError(
                f"{len(self.failed)} of {done + len(self.failed)} tasks failed "
                "(the others completed):\n  " + "\n  ".join(lines)
            )


def run_task(fn: Callable[..., Any], args: tuple[Any, ...], inputs: dict[str, bytes]) -> TaskOutput:
    """``fn(folder, *args)`` in a fresh temporary folder holding ``inputs``; the files it
    wrote there (inputs left as they were excluded) and its value, or its error text."""
    folder = Path(tempfile.mkdtemp(prefix="ecoacc-task-"))
    start = time.perf_counter()
    try:
        for name, data in inputs.items():
            path = folder / name
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data)
        try:
            value, error = fn(folder, *args), None
        except Exception:
            value, error = None, traceback.format_exc()
        files = {}
        if error is None:
            for path in sorted(p for p in folder.rglob("*") if p.is_file()):
                name = path.relative_to(folder).as_posix()
                data = path.read_bytes()
                if inputs.get(name) != data:
                    files[name] = data
        seconds = time.perf_counter() - start
        return TaskOutput(
            files, value, error, seconds, os.uname().nodename, os.getpid(), str(folder)
        )
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def run_tasks(
    tasks: Sequence[Task],
    dest: str | Path | Mapping[str, Path],
    options: ExecutorOptions = LOCAL,
    progress: bool = True,
    desc: str = "tasks",
) -> Outcome:
    """Run every task (see the module's docstring), write their files under ``dest`` (a
    mapping: each file under the folder its path's first part names, that part dropped)."""
    keys = [t.key for t in tasks]
    if len(set(keys)) != len(keys):
        raise EcoAccError(f"duplicate task keys: {sorted(k for k in keys if keys.count(k) > 1)}")
    outcome = Outcome()
    if not tasks:
        return outcome
    bar = progress_bar(total=len(tasks), desc=desc, unit="task", disable=not progress)
    try:
        if options.kind == "local":
            for task in tasks:
                bar.set_postfix_str(task.label, refresh=True)
                _collect(task, run_task(task.fn, task.args, task.inputs), dest, outcome)
                bar.update(1)
        else:
            _run_on_ray(tasks, dest, options, outcome, bar)
    finally:
        bar.close()
    return outcome


def destination(dest: str | Path | Mapping[str, Path], name: str) -> Path:
    """Where the driver writes a task's file ``name`` (see :func:`run_tasks`)."""
    if not isinstance(dest, Mapping):
        return Path(dest) / name
    top, _, rest = name.partition("/")
    if top not in dest or not rest:
        raise EcoAccError(f"a task wrote '{name}', outside the folders {sorted(dest)}")
    return Path(dest[top]) / rest


def _collect(task: Task, output: TaskOutput, dest: Any, outcome: Outcome) -> None:
    if output.error is not None:
        outcome.failed[task.key] = output.error
        _log.warning("task %s (%s) failed: %s", task.key, task.label, _last_line(output.error))
        return
    for name, data in output.files.items():
        outcome.written.append(
            write_atomic(destination(dest, name), lambda tmp, d=data: tmp.write_bytes(d))
        )
    outcome.outputs[task.key] = output


@contextlib.contextmanager
def session(options: ExecutorOptions) -> Iterator[None]:
    """Several :func:`run_tasks` calls on one Ray: started (or joined) here unless Ray is
    already up, shut down (or left) at the end; nothing for the local executor."""
    if options.kind != "ray":
        yield
        return
    # deferred: ray (seconds to import), loaded only by the Ray executor
    import ray

    started = not ray.is_initialized()
    if started:
        os.environ.setdefault("RAY_DISABLE_USAGE_STATS", "1")
        ray.init(
            address=options.address,
            num_cpus=options.num_cpus if options.address is None else None,
            include_dashboard=False if options.address is None else None,
            runtime_env={"env_vars": WORKER_ENV},
            log_to_driver=False,
            logging_level=logging.WARNING,
        )
    try:
        yield
    finally:
        if started:
            ray.shutdown()


def _run_on_ray(
    tasks: Sequence[Task], dest: Any, options: ExecutorOptions, outcome: Outcome, bar: Any
) -> None:
    # deferred: ray (seconds to import), loaded only by the Ray executor
    import ray

    with session(options):
        remote = ray.remote(num_cpus=1, max_retries=0)(run_task)
        pending = {remote.remote(t.fn, t.args, t.inputs): t for t in tasks}
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    task = pending.pop(ref)
                    try:
                        output = ray.get(ref)
                    except Exception as exc:  # the worker died, or the task was not run
                        error = f"{type(exc).__name__}: {exc}"
                        output = TaskOutput({}, None, error, 0.0, "", 0, "")
                    _collect(task, output, dest, outcome)
                    bar.set_postfix_str(task.label, refresh=False)
                    bar.update(1)
        except KeyboardInterrupt:
            for ref in pending:
                ray.cancel(ref, force=True)
            _log.warning("interrupted: %d Ray tasks cancelled", len(pending))
            raise


def _last_line(error: str) -> str:
    lines = [line for line in error.strip().splitlines() if line.strip()]
    return lines[-1] if lines else error
