"""The operator station's run loop: one thread that owns a `CellRun` and runs its cycles on request.

Everything that touches the cell (building it, connecting, ticking, SafeState, recovery, closing)
happens on this one thread, so device links and the simulator's renderers stay on the thread that
made them. The server's threads only queue commands, set flags and read what the loop publishes:
the state, the counters, the cycle records, the tick snapshots (`snapshots.Snapshots`) and the
latest perception results on the blackboard (for `overlays`).

States: "idle" (ready for a start), "running", "stopping" (a stop was asked for), "safe-stopped"
(the last cycle safe-stopped on a device fault: its message says what to check; a start or a
recovery clears it), "error" (the run loop caught an unexpected error; SafeState ran).
"""

from __future__ import annotations

import concurrent.futures
import logging
import queue
import threading
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import py_trees

from cell.app.runner import CellRun, CycleRecord, RunOptions, StopRequested
from cell.app.station.snapshots import Snapshots, tree_description
from cell.base.config import LoadedConfig
from cell.base.errors import CellError
from trees import keys

logger = logging.getLogger(__name__)

PERCEPTION_KEYS = (
    keys.BIN_FRAME,
    keys.ROUGH_CANDIDATES,
    keys.ROUGH_ATTEMPT,
    keys.TRAY_FRAME,
    keys.TRAY_SEGMENTATION,
    keys.GRASPS,
    keys.SELECTED_GRASP,
    keys.PUSH_PLAN,
)


class Busy(CellError):
    """The cell is running (or busy with a command): the request is refused, not queued."""


@dataclass(frozen=True)
class Start:
    cycles: int | None  # None: until stopped
    seed: int | None


class Session:
    """The cell's run loop in its own thread, driven by `start`, `stop` and `recover`."""

    def __init__(self, loaded: LoadedConfig, options: RunOptions, *, max_hz: float = 20.0) -> None:
        self.loaded = loaded
        self.options = options
        self.snapshots = Snapshots(max_hz)
        self.records: list[CycleRecord] = []
        self.runner: CellRun | None = None
        self.tree_info: dict[str, Any] = {"root": "", "nodes": []}
        self.perception: dict[str, Any] = {}
        self._cond = threading.Condition(threading.RLock())
        self._commands: queue.Queue[Any] = queue.Queue()
        self._thread = threading.Thread(target=self._main, name="cell-run-loop", daemon=True)
        self._ready = threading.Event()
        self._startup_error: BaseException | None = None
        self._stop_after_cycle = threading.Event()
        self._stop_now = threading.Event()
        self._busy = False
        self.operator_request = ""  # what the tree asks the operator to do, while it waits
        self._operator_answer: bool | None = None
        self.state = "idle"
        self.stage = "start"
        self.cycle: int | None = None
        self.cycles_requested: int | None = None
        self.seed = options.seed
        self.fault = ""
        self.safe_stop = ""
        self.last_stop = ""
        self._next_cycle = 0
        self._last_grabs = 0
        self._pending_grab: tuple[int, Any] | None = None
        self._grab_parts = 0
        self._grab_count = 0

    # --- lifecycle -------------------------------------------------------------------------

    def open(self, timeout_s: float = 600.0) -> Session:
        """Start the run loop: build, connect and activate the cell; raise what that raised."""
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise CellError(f"the cell was not ready after {timeout_s:.0f} s")
        if self._startup_error is not None:
            raise self._startup_error
        return self

    def close(self, timeout_s: float = 120.0) -> None:
        """Stop now (SafeState) if running, then close the cell; waits for the run loop to end."""
        if not self._thread.is_alive():
            return
        with self._cond:
            if self.state in ("running", "stopping"):
                self._request_stop_now()
        self._commands.put(None)
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            logger.error("the run loop did not end within %.0f s", timeout_s)

    # --- requests (any thread) -------------------------------------------------------------

    def start(self, cycles: int | None, seed: int | None = None) -> dict[str, Any]:
        with self._cond:
            if self.state in ("running", "stopping") or self._busy:
                raise Busy(f"the cell is {self.state if not self._busy else 'busy'}: stop it first")
            self._stop_after_cycle.clear()
            self._stop_now.clear()
            self.cycles_requested = cycles
            self._set_state("running")
            self._commands.put(Start(cycles, seed))
        return {"state": "running"}

    def stop(self, mode: str) -> dict[str, Any]:
        """ "after_cycle": end once the cycle in flight is done; "now": stop the tree, run SafeState."""
        with self._cond:
            if self.state not in ("running", "stopping"):
                return {"state": self.state}
            if mode == "now":
                self._request_stop_now()
            else:
                self._stop_after_cycle.set()
            self._set_state("stopping")
            return {"state": self.state, "mode": mode}

    def recover(self, timeout_s: float = 120.0) -> dict[str, Any]:
        """Protective-stop recovery through the arm backend's `recover()` (on the run loop)."""
        future: concurrent.futures.Future[str] = concurrent.futures.Future()
        with self._cond:
            if self.state in ("running", "stopping") or self._busy:
                raise Busy(f"the cell is {self.state if not self._busy else 'busy'}: stop it first")
            self._busy = True
            self._commands.put(future)
        try:
            message = future.result(timeout_s)
        finally:
            with self._cond:
                self._busy = False
        return {"state": self.state, "message": message}

    def answer_operator(self, done: bool) -> dict[str, Any]:
        """The operator's answer to the tree's request (e.g. refill the bin): done, or cannot."""
        with self._cond:
            if not self.operator_request:
                raise Busy("the cell is asking the operator nothing")
            self._operator_answer = done
            self._cond.notify_all()
        return {"state": self.state, "answered": "done" if done else "cannot"}

    def _ask_operator(self, request: str) -> bool:
        """The run loop's `on_operator`: show the request and wait for the answer (or a stop). The
        tree stands still meanwhile, as the CLI's prompt does."""
        with self._cond:
            self.operator_request, self._operator_answer = request, None
        self.snapshots.publish("status", self.status())
        with self._cond:
            self._cond.wait_for(lambda: self._operator_answer is not None or self._stop_now.is_set())
            done = bool(self._operator_answer)
            self.operator_request, self._operator_answer = "", None
        self.snapshots.publish("status", self.status())
        return done

    def _request_stop_now(self) -> None:
        with self._cond:
            self._stop_now.set()
            self._cond.notify_all()  # an operator prompt stops waiting
        if self.runner is not None:
            self.runner.request_stop()

    def wait_for(self, states: tuple[str, ...], timeout_s: float) -> bool:
        """Wait until the state is one of `states` (True) or `timeout_s` passed (False)."""
        with self._cond:
            return self._cond.wait_for(lambda: self.state in states, timeout_s)

    def _set_state(self, state: str) -> None:
        with self._cond:
            self.state = state
            self._cond.notify_all()
        self.snapshots.publish("status", self.status())

    # --- what the server reads -------------------------------------------------------------

    def counters(self) -> dict[str, Any]:
        with self._cond:
            recs = list(self.records)
        n = len(recs)
        good = sum(r.outcome == "success" for r in recs)
        sim_total = sum(r.sim_s for r in recs)
        stage_s: dict[str, float] = {}
        for r in recs:
            for stage, s in r.stage_s.items():
                stage_s[stage] = round(stage_s.get(stage, 0.0) + s, 3)
        return {
            "cycles": n,
            "success": good,
            "success_rate": good / n if n else 0.0,
            "picks_per_hour": 3600.0 * good / sim_total if sim_total > 0 else 0.0,
            "mean_cycle_s": sim_total / n if n else 0.0,
            "parts_per_rough_grab": self._grab_parts / self._grab_count if self._grab_count else None,
            "stage_s": stage_s,
        }

    def status(self) -> dict[str, Any]:
        runner = self.runner
        live_fault = ""
        if self.state in ("running", "stopping"):
            live_fault = str(py_trees.blackboard.Blackboard.storage.get(keys.FAULT, "") or "")
        return {
            "state": self.state,
            "stage": self.stage,
            "cycle": self.cycle,
            "cycles_requested": self.cycles_requested,
            "counters": self.counters(),
            "fault": live_fault or self.fault,
            "safe_stop": self.safe_stop,
            "config": str(self.loaded.path),
            "backends": dict(runner.cell.backends) if runner is not None else {},
            "strategy": self.options.strategy,
            "tick_hz": round(self.snapshots.tick_hz(), 2),
            # additions to the contract
            "seed": self.seed,
            "last_stop": self.last_stop,
            "part": runner.ctx.part.name if runner is not None else "",
            "log_dir": str(self.options.log_dir) if self.options.log_dir is not None else None,
            "stream_clients": self.snapshots.subscribers,
            "operator_request": self.operator_request,
        }

    def cycle_dicts(self, last: int | None = None) -> list[dict[str, Any]]:
        with self._cond:
            recs = self.records[-last:] if last else list(self.records)
        return [asdict(r) for r in recs]

    # --- the run loop (its own thread) -----------------------------------------------------

    def _main(self) -> None:
        try:
            self.runner = CellRun(self.loaded, self.options)
            self.runner.cell.connect()
            self.runner.cell.activate()
            self.runner.tree.setup(ctx=self.runner.ctx)
            self.runner.on_operator = self._ask_operator
            self.tree_info = tree_description(self.runner.root)
            self.snapshots.publish_snapshot(self.runner.root, cycle=None, stage=self.stage)
        except BaseException as exc:  # noqa: BLE001 - handed to open()'s caller
            self._startup_error = exc
            if self.runner is not None:
                self.runner.close()
            self._ready.set()
            return
        self._ready.set()
        try:
            while True:
                cmd = self._commands.get()
                if cmd is None:
                    break
                if isinstance(cmd, Start):
                    self._run_cycles(cmd)
                elif isinstance(cmd, concurrent.futures.Future):
                    self._recover(cmd)
        finally:
            self.runner.close()

    def _recover(self, future: concurrent.futures.Future[str]) -> None:
        assert self.runner is not None
        arm: Any = self.runner.cell.arm
        while getattr(type(arm), "recover", None) is None and hasattr(arm, "inner"):
            arm = arm.inner
        if getattr(type(arm), "recover", None) is None:
            future.set_result(f"the '{self.runner.cell.backends.get('arm', '?')}' arm has no protective stop")
            return
        try:
            answer = arm.recover()
        except CellError as exc:
            future.set_exception(exc)
            return
        with self._cond:
            self.safe_stop = ""
            self.fault = ""
        self._set_state("idle")
        future.set_result(f"arm: {answer or 'no protective stop was active'}; control script restarted")

    def _run_cycles(self, cmd: Start) -> None:
        runner = self.runner
        assert runner is not None
        seed = self.options.seed if cmd.seed is None else cmd.seed
        self.seed = seed
        runner.options.seed = seed
        final = "idle"
        done = 0
        with self._cond:
            self.safe_stop = ""
            self.last_stop = ""
        try:
            while cmd.cycles is None or done < cmd.cycles:
                if self._stop_after_cycle.is_set() or self._stop_now.is_set():
                    break
                cycle = self._next_cycle
                self.cycle = cycle
                runner.ctx.rng = np.random.default_rng([seed, cycle])
                record = runner.run_cycle(cycle, self._on_tick)
                self._next_cycle += 1
                done += 1
                with self._cond:
                    self.records.append(record)
                    if record.fault:
                        self.fault = record.fault
                self.snapshots.publish_snapshot(runner.root, cycle=cycle, stage=self.stage)
                self.snapshots.publish("cycle", asdict(record))
                if record.outcome == "safe-stopped":
                    final = "safe-stopped"
                    with self._cond:
                        self.safe_stop = record.message
                    break
                self.snapshots.publish("status", self.status())
            if self._stop_now.is_set():
                raise StopRequested
            if self._stop_after_cycle.is_set():
                self.last_stop = "after_cycle: stopped at the end of a cycle"
        except StopRequested:
            runner.safe_state()
            self.last_stop = "now: the tree was stopped and SafeState ran (gripper vented, arm retreated)"
            self.snapshots.publish_snapshot(runner.root, cycle=self.cycle, stage=self.stage)
        except Exception as exc:  # noqa: BLE001 - the loop must outlive a bug in one cycle
            logger.exception("the run loop caught an error")
            final = "error"
            with self._cond:
                self.fault = f"{type(exc).__name__}: {exc}"
            try:
                runner.safe_state()
            except Exception:  # noqa: BLE001
                logger.exception("SafeState after the error failed too")
        finally:
            runner.stop_requested.clear()
            self._stop_now.clear()
            self._stop_after_cycle.clear()
            self._set_state(final)

    def _on_tick(self, stage: str, cycle: int) -> None:
        """After every tree tick (run loop): stage, perception results, grab counts, snapshot."""
        assert self.runner is not None
        self.stage = stage
        storage = py_trees.blackboard.Blackboard.storage
        perception = {key: storage.get(key) for key in PERCEPTION_KEYS}
        perception["density"] = getattr(self.runner.ctx.rough, "last_result", None)
        perception["time"] = time.perf_counter()
        self.perception = perception
        self._count_grab(storage)
        self.snapshots.tick(self.runner.root, cycle=cycle, stage=stage)

    def _count_grab(self, storage: dict[str, Any]) -> None:
        """Parts per rough grab: the tray camera's instance count after a grab less the count
        before it, taken at the first new segmentation after the grab."""
        grabs = int(storage.get(keys.ROUGH_GRABS, 0) or 0)
        seg = storage.get(keys.TRAY_SEGMENTATION)
        n_seg = len(seg.instances) if seg is not None else 0
        if grabs > self._last_grabs:
            if self._pending_grab is not None:  # a grab that brought nothing onto the tray
                self._grab_count += 1
            self._pending_grab = (n_seg, seg)
        self._last_grabs = grabs
        if self._pending_grab is not None and seg is not None and seg is not self._pending_grab[1]:
            self._grab_parts += max(0, n_seg - self._pending_grab[0])
            self._grab_count += 1
            self._pending_grab = None
