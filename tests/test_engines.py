"""The sweep engines: the local pool and a real Ray cluster (a head started on 127.0.0.1 here).

Ray's results must equal the local engine's trial for trial (wall-time fields aside), and a Ray
worker killed with SIGKILL mid-sweep must cost nothing but a retry. The Ray tests are skipped
when Ray is not installed (the `cluster` extra).
"""

from __future__ import annotations

import csv
import json
import os
import random
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from cell.app.engines import MARKER_ENV, LocalEngine, Task, make_engine
from cell.base.errors import CellError

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config" / "sim.yaml"
WALL = {"wall_s", "cpu_s"}  # measured times: the only fields allowed to differ between engines


def _free_port() -> int:
    """A free TCP port outside Ray's default worker port range (10002-19999)."""
    for _ in range(100):
        port = random.randint(20000, 29999)
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free port")


def _ray_cli() -> str:
    path = shutil.which("ray") or str(Path(sys.executable).with_name("ray"))
    if not Path(path).exists():
        pytest.skip("the ray command is not installed")
    return path


@pytest.fixture(scope="module")
def ray_head(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path]]:
    """A Ray head with 2 CPUs on loopback: (its address, the folder its workers mark tasks in)."""
    pytest.importorskip("ray")
    ray = _ray_cli()
    markers = tmp_path_factory.mktemp("markers")
    port = _free_port()
    # Ray's token authentication: the head, its workers and every driver (this process and the
    # commands it starts) share one token, given through the environment.
    had_token = os.environ.get("RAY_AUTH_TOKEN")
    os.environ["RAY_AUTH_TOKEN"] = had_token or secrets.token_hex(32)
    env = {**os.environ, MARKER_ENV: str(markers), "RAY_USAGE_STATS_ENABLED": "0"}
    start = [
        ray,
        "start",
        "--head",
        "--node-ip-address",
        "127.0.0.1",
        "--port",
        str(port),
        "--num-cpus",
        "2",
        "--include-dashboard",
        "false",
        "--disable-usage-stats",
    ]
    try:
        subprocess.run(start, env=env, check=True, capture_output=True, timeout=120)
        yield f"127.0.0.1:{port}", markers
    finally:
        subprocess.run([ray, "stop", "--force"], capture_output=True, timeout=60, check=False)
        if had_token is None:
            os.environ.pop("RAY_AUTH_TOKEN", None)


# --- without Ray ----------------------------------------------------------------------------------


def test_local_engine_retries_once_then_records_the_error():
    outcomes = list(LocalEngine(1).run(Task(int), ["7", "x"]))
    assert [o.result for o in outcomes] == [7, None]
    assert outcomes[0].ok and outcomes[0].attempts == 1
    assert not outcomes[1].ok and outcomes[1].attempts == 2 and "ValueError" in outcomes[1].error


def _double_or_die(spec: tuple[int, str]) -> int:
    """A trial for the local pool's worker-death tests: "die" kills its worker every time, "once"
    the first time only (a marker file remembers), anything else doubles the value."""
    value, how = spec
    if how == "die" or (how.startswith("once:") and not Path(how[5:]).exists()):
        if how.startswith("once:"):
            Path(how[5:]).touch()
        os._exit(3)
    return 2 * value


def test_a_local_worker_that_dies_costs_its_trial_a_retry_and_nothing_else(tmp_path: Path):
    specs = [(1, ""), (2, f"once:{tmp_path / 'died'}"), (3, ""), (4, ""), (5, "")]
    outcomes = sorted(LocalEngine(2).run(Task(_double_or_die), specs), key=lambda o: o.index)
    assert [o.result for o in outcomes] == [2, 4, 6, 8, 10] and all(o.ok for o in outcomes)
    assert outcomes[1].attempts == 2  # the trial whose worker died ran once more


def test_a_trial_that_always_kills_its_worker_is_recorded_and_the_others_finish():
    specs = [(1, ""), (2, "die"), (3, ""), (4, ""), (5, ""), (6, "")]
    outcomes = sorted(LocalEngine(2).run(Task(_double_or_die), specs), key=lambda o: o.index)
    assert len(outcomes) == len(specs)  # every trial accounted for
    assert not outcomes[1].ok and "worker process died" in outcomes[1].error
    assert [o.result for o in outcomes if o.index != 1] == [2, 6, 8, 10, 12]


def test_ray_engine_errors_are_clear(monkeypatch: pytest.MonkeyPatch):
    with pytest.raises(CellError, match="--address is for --engine ray"):
        make_engine("local", address="127.0.0.1:1")
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    with pytest.raises(CellError, match=r"pip install -e '\.\[cluster\]'"):
        make_engine("ray")


def test_unreachable_address_is_a_clear_error():
    pytest.importorskip("ray")
    with pytest.raises(CellError, match="no Ray head answers"):
        make_engine("ray", address=f"127.0.0.1:{_free_port()}")


# --- on a Ray cluster -----------------------------------------------------------------------------


def _compare_records(out: Path) -> list[dict]:
    rows = [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]
    rows = [{k: v for k, v in r.items() if k not in WALL} for r in rows]
    return sorted(rows, key=lambda r: (r["part"], r["trial"], r["strategy"]))


def test_compare_on_ray_matches_local(ray_head: tuple[str, Path], tmp_path: Path):
    from cell.app.experiments.compare import QUICK_BIN_COUNT_RANGE, Protocol, run_experiment

    protocol = Protocol(
        parts=("m5_nut",),
        trials=1,
        speed=1.0,
        seed=0,
        bin_count_range=QUICK_BIN_COUNT_RANGE,
        rough="depth",
        config=str(CONFIG),
        quick=True,
    )
    run_experiment(protocol, tmp_path / "local", engine=LocalEngine(1))
    engine = make_engine("ray", address=ray_head[0])
    records = run_experiment(protocol, tmp_path / "ray", engine=engine)
    assert sorted(r.strategy for r in records) == ["one-stage", "two-stage"]
    assert all(r.outcome != "error" for r in records)
    assert _compare_records(tmp_path / "ray") == _compare_records(tmp_path / "local")
    # resume: a second run finds every trial done and adds nothing
    again = run_experiment(protocol, tmp_path / "ray", engine=engine)
    assert len(again) == len(records)
    assert len((tmp_path / "ray" / "trials.jsonl").read_text().splitlines()) == len(records)


def test_synth_on_ray_writes_the_same_files(ray_head: tuple[str, Path], tmp_path: Path):
    from cell.app.synth.run import generate
    from cell.app.synth.scenes import SynthSettings
    from cell.base.parts import load_library

    library = load_library(REPO / "config" / "parts")
    settings = SynthSettings(parts=("m5_nut",), random_fraction=0.34, count_range=(20, 30), settle_s=0.3)
    generate(tmp_path / "local", 3, 5, settings, library, engine=LocalEngine(1))
    generate(tmp_path / "ray", 3, 5, settings, library, engine=make_engine("ray", address=ray_head[0]))
    local = sorted(p.name for p in (tmp_path / "local").iterdir())
    assert sorted(p.name for p in (tmp_path / "ray").iterdir()) == local
    assert len([n for n in local if n.endswith(".npz")]) == 3
    for name in local:
        assert (tmp_path / "ray" / name).read_bytes() == (tmp_path / "local" / name).read_bytes(), name


def _rows(path: Path) -> list[dict]:
    with path.open(newline="") as fh:
        return [{k: v for k, v in r.items() if k not in WALL} for r in csv.DictReader(fh)]


def test_killed_ray_worker_is_retried(ray_head: tuple[str, Path], tmp_path: Path):
    """SIGKILL the worker running a trial: the sweep still ends with every trial, none failed, and
    the results equal the local engine's."""
    address, markers = ray_head
    for old in markers.iterdir():
        old.unlink()
    args = ["experiment", "singulation", "--sizes", "3", "--trials", "2", "--methods", "algorithm1"]
    args += ["--seed", "4", "--config", str(CONFIG), "--json"]
    cell = [sys.executable, "-c", "from cell.app.cli import main; main()"]
    driver = subprocess.Popen(
        [*cell, *args, "--engine", "ray", "--address", address, "--out", str(tmp_path / "ray")],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    killed = None
    try:
        deadline = time.monotonic() + 120
        while killed is None and time.monotonic() < deadline and driver.poll() is None:
            pids = [int(p.name) for p in markers.iterdir()]
            if pids:
                time.sleep(1.0)  # well into the trial (or the worker's set-up)
                killed = pids[0]
                os.kill(killed, signal.SIGKILL)
            time.sleep(0.1)
        out, err = driver.communicate(timeout=240)
    finally:
        if driver.poll() is None:
            driver.kill()
    assert killed is not None, "no Ray worker marked a task"
    assert driver.returncode == 0, err[-3000:]
    json.loads(out)
    assert len(list(markers.iterdir())) >= 2  # the retry ran on another worker
    ray_rows = _rows(tmp_path / "ray" / "trials.csv")
    assert len(ray_rows) == 2 and not any(r["stuck"].startswith("error") for r in ray_rows)
    local = subprocess.run(
        [*cell, *args, "--engine", "local", "--jobs", "1", "--out", str(tmp_path / "local")],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert local.returncode == 0, local.stderr[-3000:]
    assert ray_rows == _rows(tmp_path / "local" / "trials.csv")
