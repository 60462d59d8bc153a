"""Where a sweep's tasks run: in this process, in a local process pool, or on a Ray cluster.

Every sweep (compare, singulation, faults, synthetic scenes) is a list of task specs and a `Task`:
a module-level function run once per spec, and an optional module-level initializer that builds
the per-process state the function uses (a sim cell, a renderer). An `Engine` runs the specs and
yields an `Outcome` per spec *as it finishes* (not in spec order; `Outcome.index` is the spec's
position), so the caller writes each result to its resumable files straight away.

`LocalEngine(jobs)` is the process pool the experiments always had: spawned workers that each run
the initializer once and end with their parent (`cell.app.workers.exit_with_parent`); with
`jobs` 1 everything runs in this process. `RayEngine(address)` submits one Ray task per spec; a
worker process runs the initializer before its first task and keeps the state for the tasks that
follow (keyed by the initializer and its arguments). Ray is imported only when a `RayEngine` is
made (the `cluster` extra).

Failures: a task that raises, or whose worker dies, is run once more; if that fails too its
`Outcome` carries the error text and the caller records the trial as failed. An initializer that
raises is a setup error (a bad config), not a trial's failure: the engine raises `CellError`.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import pickle
import shutil
import socket
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any, Generic, Protocol, TypeVar

from cell.base.errors import CellError

log = logging.getLogger(__name__)

S = TypeVar("S")


class EngineName(StrEnum):
    """The `--engine` choices."""

    local = "local"
    ray = "ray"


ENGINES = tuple(e.value for e in EngineName)
JOBS_HELP = "worker processes (default: this machine's cores); with --engine ray, a local Ray's CPUs"
ENGINE_HELP = "where the trials run: local processes, or a Ray cluster (the cluster extra)"
ADDRESS_HELP = "HOST:PORT of a Ray head node (--engine ray); none: start a local Ray for the sweep"
MARKER_ENV = "CELL_ENGINE_TASK_MARKERS"
"""When set (to a folder), a Ray worker writes an empty file named after its pid there as each task
starts: how a test finds a worker that is running a trial."""
RAY_MISSING = "--engine ray needs Ray: pip install -e '.[cluster]'"
REPO_ROOT = Path(__file__).resolve().parents[2]
SHIP_EXCLUDES = [
    ".git",
    "**/__pycache__",
    "*.egg-info",
    ".pytest_cache",
    ".ruff_cache",
    ".venv",
    "/runs",
    "/data",
    "/results",
    "/build",
]
"""What the Ray working_dir leaves behind: caches and the (large, driver-side) output folders."""


def default_jobs() -> int:
    """Worker processes when none are asked for: one per core of this machine."""
    return os.cpu_count() or 1


@dataclass(frozen=True)
class Task:
    """What a worker runs: `fn(spec)` after `init(*init_args)` once per process (all picklable,
    functions at module level)."""

    fn: Callable[[Any], Any]
    init: Callable[..., None] | None = None
    init_args: tuple[Any, ...] = ()


@dataclass
class Outcome(Generic[S]):
    """One spec's end: its `result`, or the `error` text of its last attempt (`attempts` counts
    the local engine's tries; Ray retries on its own and reports 2 only for a failure)."""

    index: int
    spec: S
    result: Any = None
    error: str = ""
    attempts: int = 1
    started: bool = field(default=False, repr=False)  # a worker began it (the local pool tracks this)

    @property
    def ok(self) -> bool:
        return not self.error


class Engine(Protocol):
    name: str
    shared_filesystem: bool  # whether workers write to the driver's disk

    def run(self, task: Task, specs: Sequence[S]) -> Iterator[Outcome[S]]: ...


class WorkerInitError(RuntimeError):
    """The initializer failed in a worker (raised there, turned into `CellError` on the driver)."""


def _error_text(exc: BaseException) -> str:
    return "".join(traceback.format_exception_only(exc)).strip()


# --- local --------------------------------------------------------------------------------------


@dataclass
class LocalEngine:
    """This machine: `jobs` spawned worker processes, or this process when `jobs` is 1."""

    jobs: int = field(default_factory=default_jobs)
    name: str = "local"
    shared_filesystem: bool = True

    def run(self, task: Task, specs: Sequence[S]) -> Iterator[Outcome[S]]:
        workers = max(1, min(self.jobs, len(specs)))
        if not specs:
            return
        if workers == 1:
            yield from self._in_process(task, specs)
            return
        yield from self._pool(task, specs, workers)

    @staticmethod
    def _in_process(task: Task, specs: Sequence[S]) -> Iterator[Outcome[S]]:
        if task.init is not None:
            task.init(*task.init_args)
        for i, spec in enumerate(specs):
            out = Outcome(i, spec)
            for attempt in (1, 2):
                out.attempts = attempt
                try:
                    out.result, out.error = task.fn(spec), ""
                    break
                except Exception as exc:  # noqa: BLE001 - a trial's failure is recorded, not raised
                    out.error = _error_text(exc)
                    log.warning("trial %s failed (attempt %d): %s", spec, attempt, out.error)
            yield out

    @staticmethod
    def _pool(task: Task, specs: Sequence[S], workers: int) -> Iterator[Outcome[S]]:
        """Trials on a spawned pool. A trial that raises is retried once. A worker that dies takes
        its pool with it: the trials that had started then run again one at a time, each alone in
        a pool of its own, so the one that kills its worker is found (and recorded as failed)
        without costing the others; those still queued go on in a new pool as if new."""
        todo = [Outcome(i, spec) for i, spec in enumerate(specs)]
        while todo:
            left: list[Outcome[S]] = []
            yield from LocalEngine._pool_once(task, todo, workers, left)
            suspects = [out for out in left if out.started]
            todo = [out for out in left if not out.started]
            if left and not suspects:
                raise CellError(
                    "worker processes die before starting any trial (does their set-up fail?); "
                    "rerun to resume"
                )
            if suspects:
                log.warning("a worker process died: %d trial(s) run again, each alone", len(suspects))
            for out in suspects:
                out.attempts += 1
                alone: list[Outcome[S]] = []
                yield from LocalEngine._pool_once(task, [out], 1, alone)
                if alone:
                    out.error = "its worker process died, the second time running alone"
                    log.error("trial %s: %s; recorded as failed", out.spec, out.error)
                    yield out

    @staticmethod
    def _pool_once(
        task: Task, todo: list[Outcome[S]], workers: int, left: list[Outcome[S]]
    ) -> Iterator[Outcome[S]]:
        """One pool over `todo`: yields what finishes, and puts what a dead worker left undone in
        `left` (each marked `started` or not)."""
        ctx = multiprocessing.get_context("spawn")
        starts = Path(tempfile.mkdtemp(prefix="cell-pool-"))  # a marker per trial a worker started
        with (
            contextlib.ExitStack() as stack,
            ProcessPoolExecutor(
                max_workers=min(workers, len(todo)),
                mp_context=ctx,
                initializer=task.init,
                initargs=task.init_args,
            ) as ex,
        ):
            stack.callback(shutil.rmtree, starts, ignore_errors=True)

            def submit(out: Outcome[S]) -> Future:
                out.started = False
                (starts / str(out.index)).unlink(missing_ok=True)
                return ex.submit(_marked_call, task.fn, str(starts / str(out.index)), out.spec)

            pending: dict[Future, Outcome[S]] = {submit(out): out for out in todo}
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                broken = False
                for fut in done:
                    if isinstance(fut.exception(), BrokenProcessPool):
                        broken = True
                        continue
                    out = pending.pop(fut)
                    try:
                        out.result, out.error = fut.result(), ""
                    except Exception as exc:  # noqa: BLE001 - recorded, or retried once
                        out.error = _error_text(exc)
                        log.warning("trial %s failed (attempt %d): %s", out.spec, out.attempts, out.error)
                        if out.attempts < 2:
                            out.attempts += 1
                            pending[submit(out)] = out
                            continue
                    yield out
                if broken:
                    for out in pending.values():
                        out.started = (starts / str(out.index)).exists()
                    left.extend(pending.values())
                    return


def _marked_call(fn: Callable[[Any], Any], marker: str, spec: Any) -> Any:
    """In a pool worker: mark the trial as started (a file), then run it."""
    Path(marker).touch()
    return fn(spec)


# --- Ray ----------------------------------------------------------------------------------------

_worker_state_key: bytes | None = None


def _ray_call(task: Task, key: bytes, spec: Any) -> Any:
    """In a Ray worker: run the initializer if this process has not yet (for this task), then the task."""
    global _worker_state_key
    markers = os.environ.get(MARKER_ENV)
    if markers:
        Path(markers, str(os.getpid())).touch()
    if task.init is not None and _worker_state_key != key:
        try:
            task.init(*task.init_args)
        except Exception as exc:
            raise WorkerInitError(_error_text(exc)) from exc
        _worker_state_key = key
    return task.fn(spec)


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """A clear error before `ray.init` (which otherwise waits long) when host:port does not answer."""
    if address == "auto" or "://" in address:
        return
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise CellError(f"--address {address!r}: expected HOST:PORT of a Ray head node (its GCS port)")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            pass
    except OSError as exc:
        raise CellError(
            f"--address {address}: no Ray head answers there ({exc}); start one with "
            f"`ray start --head --port {port}` or check the address"
        ) from None


@dataclass
class RayEngine:
    """A Ray cluster: the one at `address` (HOST:PORT of its head), or a local one started for the
    sweep with `jobs` CPUs when `address` is None. The checkout is shipped to the workers as the
    job's working_dir, so they run the driver's code, and relative paths (config/, models/)
    resolve as on the driver."""

    address: str | None = None
    jobs: int | None = None
    ship_code: bool = True
    name: str = "ray"
    shared_filesystem: bool = False
    _held: bool = field(default=False, init=False, repr=False)

    def __post_init__(self) -> None:
        try:
            import ray  # noqa: F401
        except ImportError:
            raise CellError(RAY_MISSING) from None
        if self.address:
            _check_reachable(self.address)

    def connect(self) -> None:
        """Connect now (or start the local instance) and stay connected until `close`: several
        sweeps then share one connection, and a benchmark can time a sweep without the start."""
        self._init()
        self._held = True

    def close(self) -> None:
        import ray

        self._held = False
        ray.shutdown()

    def _init(self) -> bool:
        """Connect (or start a local instance); True when this call did, so `run` disconnects."""
        import ray

        if ray.is_initialized():
            return False
        kwargs: dict[str, Any] = {"log_to_driver": False, "configure_logging": False}
        if self.ship_code:
            kwargs["runtime_env"] = {"working_dir": str(REPO_ROOT), "excludes": SHIP_EXCLUDES}
        if self.address:
            kwargs["address"] = self.address
        else:
            kwargs.update(num_cpus=self.jobs or default_jobs(), include_dashboard=False)
        try:
            ray.init(**kwargs)
        except Exception as exc:  # noqa: BLE001 - ray raises several kinds; all mean "no cluster"
            where = self.address or "a local instance"
            raise CellError(f"could not connect to Ray at {where}: {exc}") from exc
        return True

    def run(self, task: Task, specs: Sequence[S]) -> Iterator[Outcome[S]]:
        if not specs:
            return
        import ray
        from ray.exceptions import RayError, RayTaskError

        # Ray prints the cluster's error messages (a worker died, ...) on stdout, which carries the
        # commands' --json output: they go to stderr while the sweep runs.
        with contextlib.redirect_stdout(sys.stderr):
            started = self._init()
            try:
                key = pickle.dumps((task.init, task.init_args))
                task_ref, key_ref = ray.put(task), ray.put(key)
                remote = ray.remote(_ray_call).options(num_cpus=1, max_retries=1, retry_exceptions=True)
                pending = {
                    remote.remote(task_ref, key_ref, spec): Outcome(i, spec) for i, spec in enumerate(specs)
                }
                while pending:
                    done, _ = ray.wait(list(pending), num_returns=1)
                    for ref in done:
                        out = pending.pop(ref)
                        try:
                            out.result = ray.get(ref)
                        except RayTaskError as exc:
                            if isinstance(exc.cause, WorkerInitError):
                                raise CellError(
                                    f"a Ray worker could not set up the sweep: {exc.cause}"
                                ) from None
                            out.error = _error_text(exc.cause) if exc.cause is not None else str(exc)
                        except RayError as exc:  # the worker died twice (or the node went away)
                            out.error = _error_text(exc).splitlines()[0]
                        if out.error:
                            out.attempts = 2
                            log.warning("trial %s failed after a retry: %s", out.spec, out.error)
                        yield out
            finally:
                if started and not self._held:
                    ray.shutdown()


def _noop(spec: Any) -> Any:
    return spec


def task_overhead_ms(engine: Engine, tasks: int = 200) -> float:
    """Wall milliseconds per no-op task on `engine` (after one warm-up round): what the engine
    itself costs a task, submission to result."""
    list(engine.run(Task(_noop), list(range(tasks // 4))))
    t0 = time.perf_counter()
    list(engine.run(Task(_noop), list(range(tasks))))
    return 1000 * (time.perf_counter() - t0) / tasks


def make_engine(engine: str, *, jobs: int | None = None, address: str | None = None) -> Engine:
    """The engine a command's `--engine`, `--jobs` and `--address` name."""
    if engine == "local":
        if address:
            raise CellError("--address is for --engine ray")
        return LocalEngine(jobs or default_jobs())
    if engine == "ray":
        return RayEngine(address=address, jobs=jobs)
    raise CellError(f"--engine {engine!r}: choose from {', '.join(ENGINES)}")
