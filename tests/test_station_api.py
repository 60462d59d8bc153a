"""The operator station (`cell serve`): its API over a real sim cell, and a real uvicorn server.

One sim session (a small bin) serves the in-process tests through FastAPI's TestClient; two tests
start `cell serve` as a subprocess on a free loopback port. Every server binds 127.0.0.1 and is
stopped by the test (or by its own timeout)."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cell.app.runner import RunOptions
from cell.app.station.server import create_app
from cell.app.station.session import Session
from cell.base.hal import ArmMode
from cell.runtime.config_loading import load_config

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config" / "sim.yaml"
TOKEN = "test-token-123"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
DONE = ("idle", "safe-stopped", "error")


@pytest.fixture(scope="module")
def station(tmp_path_factory: pytest.TempPathFactory):
    tmp = tmp_path_factory.mktemp("station")
    session = Session(load_config(CONFIG), RunOptions(bin_count=30, seed=0, log_dir=tmp / "served")).open()
    client = TestClient(create_app(session, token=TOKEN, runs_dir=tmp / "runs"))
    yield session, client, tmp
    session.close()


@pytest.fixture(scope="module")
def two_cycles(station):
    """Two cycles started through the API; the states seen on the way."""
    session, client, _ = station
    answer = client.post("/api/start", json={"cycles": 2, "seed": 0}, headers=AUTH)
    states = [answer.json()["state"], client.get("/api/status").json()["state"]]
    assert session.wait_for(DONE, 120)
    states.append(client.get("/api/status").json()["state"])
    return answer, states


def _wait_until(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return False


def test_start_two_cycles_runs_then_idles_and_counts_match_the_log(station, two_cycles):
    session, client, tmp = station
    answer, states = two_cycles
    assert answer.status_code == 202
    assert states[:2] == ["running", "running"] and states[2] == "idle"
    status = client.get("/api/status").json()
    cycles = client.get("/api/cycles").json()
    assert status["counters"]["cycles"] == len(cycles) == 2
    assert status["counters"]["success"] == sum(c["outcome"] == "success" for c in cycles)
    assert status["cycles_requested"] == 2 and status["backends"]["arm"] == "sim"
    logged = [json.loads(line) for line in (tmp / "served" / "cycles.jsonl").read_text().splitlines()]
    assert [{k: v for k, v in rec.items() if k != "type"} for rec in logged] == cycles
    assert client.get("/api/cycles?last=1").json() == cycles[-1:]


def test_control_without_or_with_a_wrong_token_is_refused_and_starts_nothing(station, two_cycles):
    session, client, _ = station
    before = client.get("/api/status").json()["counters"]["cycles"]
    for path, body in (("/api/start", {"cycles": 1}), ("/api/stop", {"mode": "now"}), ("/api/recover", {})):
        assert client.post(path, json=body).status_code == 401
        assert client.post(path, json=body, headers={"Authorization": "Bearer nope"}).status_code == 403
        assert client.post(path, json=body, headers={"Authorization": TOKEN}).status_code == 401
    time.sleep(0.2)
    status = client.get("/api/status").json()
    assert status["state"] == "idle" and status["counters"]["cycles"] == before


def test_second_start_is_refused_and_stop_now_runs_safe_state(station, two_cycles):
    session, client, _ = station
    cell = session.runner.cell
    assert client.post("/api/start", json={"cycles": None}, headers=AUTH).status_code == 202
    # into a cycle, past its first leaves (the gripper is pressurised by the grab)
    assert _wait_until(lambda: session.stage not in ("start", "sense bin", "estimate rough grasp"), 60)
    assert client.post("/api/start", json={"cycles": 1}, headers=AUTH).status_code == 409
    answer = client.post("/api/stop", json={"mode": "now"}, headers=AUTH)
    assert answer.status_code == 202 and answer.json()["state"] == "stopping"
    assert session.wait_for(DONE, 60)
    status = client.get("/api/status").json()
    assert status["state"] in ("idle", "safe-stopped")
    assert "SafeState ran" in status["last_stop"]
    assert cell.regulator.status().setpoint_kpa == 0.0  # vented
    assert cell.arm.status().mode is not ArmMode.MOVING
    assert session.runner.root.status.value == "INVALID"  # the tree was stopped


def test_stop_after_cycle_ends_at_the_end_of_the_cycle_in_flight(station, two_cycles):
    session, client, _ = station
    before, ticks = session.counters()["cycles"], session.snapshots.ticks
    assert client.post("/api/start", json={"cycles": None}, headers=AUTH).status_code == 202
    assert _wait_until(lambda: session.snapshots.ticks > ticks + 5, 60)  # the cycle is under way
    assert client.post("/api/stop", json={"mode": "after_cycle"}, headers=AUTH).json()["state"] == "stopping"
    assert session.wait_for(DONE, 90)
    status = client.get("/api/status").json()
    assert status["state"] == "idle" and status["last_stop"].startswith("after_cycle")
    assert status["counters"]["cycles"] == before + 1


def test_a_body_over_4_kib_gets_413(station, two_cycles):
    session, client, _ = station
    before = session.counters()["cycles"]
    body = json.dumps({"cycles": 1, "pad": "x" * 5120})
    answer = client.post("/api/start", content=body, headers={**AUTH, "Content-Type": "application/json"})
    assert answer.status_code == 413
    assert session.state == "idle" and session.counters()["cycles"] == before


_bad_cycles = st.one_of(
    st.integers(max_value=0),
    st.integers(min_value=10001),
    st.floats(allow_nan=False),
    st.booleans(),
    st.text(max_size=8),
    st.lists(st.integers(), max_size=3),
)
_bad_json = st.one_of(
    st.fixed_dictionaries({"cycles": _bad_cycles}).map(json.dumps),
    st.fixed_dictionaries(
        {"cycles": st.integers(1, 3), "seed": st.one_of(st.integers(max_value=-1), st.text())}
    ).map(json.dumps),
    st.dictionaries(
        st.text(min_size=1, max_size=8).filter(lambda k: k not in ("cycles", "seed")),
        st.integers(),
        min_size=1,
        max_size=3,
    ).map(lambda d: json.dumps({"cycles": 1, **d})),  # fmt: skip
    st.one_of(st.integers(), st.text(max_size=20), st.lists(st.integers(), max_size=3), st.none()).map(
        json.dumps
    ),
    st.binary(max_size=200).map(lambda b: b"\xff" + b),
    st.text(max_size=50).map(lambda t: "{" + t),
)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(body=_bad_json, path=st.sampled_from(["/api/start", "/api/stop", "/api/recover"]))
def test_malformed_bodies_get_a_4xx_and_change_nothing(station, two_cycles, body, path):
    session, client, _ = station
    before = session.counters()["cycles"]
    answer = client.post(path, content=body, headers={**AUTH, "Content-Type": "application/json"})
    assert 400 <= answer.status_code < 500, (path, body, answer.status_code)
    assert session.state in ("idle", "safe-stopped")
    assert session.counters()["cycles"] == before
    assert client.get("/api/status").status_code == 200


def _events(text: str) -> list[tuple[str, dict]]:
    out = []
    for block in text.strip().split("\n\n"):
        lines = dict(line.split(": ", 1) for line in block.splitlines() if not line.startswith(":"))
        if "event" in lines:
            out.append((lines["event"], json.loads(lines["data"])))
    return out


def test_stream_tick_event_has_a_status_for_every_node_of_the_tree(station, two_cycles):
    _, client, _ = station
    tree = client.get("/api/tree").json()
    names = {n["name"] for n in tree["nodes"]}
    assert tree["root"] in names and all("reads" in n and "writes" in n for n in tree["nodes"])
    with client.stream("GET", "/api/stream?limit=2") as response:
        assert response.headers["content-type"].startswith("text/event-stream")
        events = _events(response.read().decode())
    kinds = [e for e, _ in events]
    assert kinds == ["status", "tick"]
    tick = events[1][1]
    assert set(tick["status"]) == names
    assert set(tick["status"].values()) <= {"SUCCESS", "FAILURE", "RUNNING", "INVALID"}
    assert {"tick", "cycle", "stage", "feedback", "running"} <= set(tick)


def test_camera_pngs_after_a_cycle(station, two_cycles):
    _, client, _ = station
    for camera in ("tray", "bin"):
        answer = client.get(f"/api/camera/{camera}.png")
        assert answer.status_code == 200 and answer.headers["content-type"] == "image/png"
        assert answer.content[:8] == b"\x89PNG\r\n\x1a\n"
    assert client.get("/api/camera/floor.png").status_code == 404


def test_replay_of_a_cell_run_log_dir_gives_full_snapshots(station, two_cycles):
    from typer.testing import CliRunner

    from cell.app.cli import _register_commands, app

    _, client, tmp = station
    _register_commands()
    log_dir = tmp / "runs" / "recorded"
    result = CliRunner().invoke(
        app, ["run", "--config", str(CONFIG), "--cycles", "1", "--bin-count", "20", "--log-dir", str(log_dir)]
    )
    assert result.exit_code == 0, result.output
    runs = client.get("/api/runs").json()
    listed = next(r for r in runs if r["name"] == "recorded")
    assert listed["cycles"] == 1 and listed["ticks"] > 10
    names = {n["name"] for n in client.get("/api/runs/recorded/tree").json()["nodes"]}
    last = listed["ticks"] - 1
    ticks = client.get(f"/api/runs/recorded/ticks?start={last - 3}&count=10").json()
    assert [t["tick"] for t in ticks] == list(range(last - 3, last + 1))
    for t in ticks:
        assert set(t["status"]) == names and {"cycle", "time_s", "feedback", "visited"} <= set(t)
    # the full snapshot is every change up to the tick (a node untouched by that tick keeps its status)
    raw = [json.loads(line) for line in (log_dir / "ticks.jsonl").read_text().splitlines()]
    changes = [r for r in raw if r["type"] == "tick"][: last + 1]
    expected: dict[str, str] = {}
    for r in changes:
        expected.update(r["status"])
    assert {k: ticks[-1]["status"][k] for k in expected} == expected
    assert client.get("/api/runs/recorded/cycles").json()[0]["cycle"] == 0
    assert client.get("/api/runs/..%2Fetc/ticks").status_code == 404
    assert client.get("/api/runs/nothing-here/tree").status_code == 404


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve(*args: str, env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "cell", "serve", "--config", str(CONFIG), "--host", "127.0.0.1", *args],
        cwd=ROOT,
        env={**os.environ, **(env or {})},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_cell_serve_runs_a_real_server_that_survives_a_disconnecting_stream(tmp_path):
    port = _free_port()
    proc = _serve(
        "--port", str(port), "--bin-count", "20", "--runs-dir", str(tmp_path), env={"CELL_TOKEN": TOKEN}
    )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        status = None
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                status = httpx.get(f"{base}/api/status", timeout=2).json()
                break
            except httpx.TransportError:
                time.sleep(0.3)
        assert status is not None, proc.stderr.read() if proc.poll() is not None else "no answer"
        assert status["state"] == "idle"
        assert httpx.post(f"{base}/api/start", json={"cycles": 1}, timeout=5).status_code == 401
        assert httpx.post(f"{base}/api/start", json={"cycles": 1}, headers=AUTH, timeout=5).status_code == 202
        # a browser that disconnects mid-stream: read a few events, drop the connection
        with httpx.stream("GET", f"{base}/api/stream", timeout=10) as response:
            for n, _ in enumerate(response.iter_lines()):
                if n > 6:
                    break
        while time.monotonic() < deadline:
            status = httpx.get(f"{base}/api/status", timeout=2).json()
            if status["state"] in DONE:
                break
            time.sleep(0.2)
        assert status["state"] == "idle" and status["counters"]["cycles"] == 1
        docs = httpx.get(f"{base}/docs", timeout=5)
        assert docs.status_code == 200 and "/docs-assets/swagger-ui-bundle.js" in docs.text
        assert "cdn" not in docs.text.lower()  # the cell has no internet: the API page is served locally
        assert httpx.get(f"{base}/docs-assets/swagger-ui-bundle.js", timeout=5).status_code == 200
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0, proc.stderr.read()


def test_port_in_use_and_a_bad_config_give_a_clear_message(tmp_path):
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen(1)
        port = held.getsockname()[1]
        proc = _serve("--port", str(port))
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert "already in use" in err and "--port" in err
    bad = tmp_path / "bad.yaml"
    bad.write_text("include: " + str(ROOT / "config" / "cell.yaml") + "\ndevices:\n  arm: {backend: nope}\n")
    proc = subprocess.run(
        [sys.executable, "-m", "cell", "serve", "--config", str(bad), "--port", "0"],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2
    assert "bad.yaml" in proc.stderr


def test_a_camera_that_stops_delivering_safe_stops_the_cycle_and_the_server_keeps_answering(tmp_path) -> None:
    loaded = load_config(CONFIG)
    data = loaded.config.model_dump(mode="json")
    data["sim"]["faults"] = {"seed": 0, "camera_timeout": {"at": [0], "repeat": 1000}}
    faulty = dataclasses.replace(loaded, config=type(loaded.config).model_validate(data))
    session = Session(faulty, RunOptions(bin_count=10, seed=0)).open()
    try:
        client = TestClient(create_app(session, token=TOKEN, runs_dir=tmp_path))
        assert client.post("/api/start", json={"cycles": 3}, headers=AUTH).status_code == 202
        assert session.wait_for(DONE, 120)
        status = client.get("/api/status").json()
        # the cycle stopped safely and says which device to check; it did not run on blind
        assert status["state"] == "safe-stopped" and "camera" in status["safe_stop"].lower()
        assert status["counters"]["cycles"] == 1
        assert client.get("/api/camera/bin.png").status_code in (200, 404)
        assert client.get("/api/tree").status_code == 200
        assert session.runner is not None and session.runner.cell.arm.status().mode is not ArmMode.MOVING
    finally:
        session.close()


def test_the_operator_answers_the_cells_request_and_the_cycle_goes_on(tmp_path) -> None:
    loaded = load_config(CONFIG)
    data = loaded.config.model_dump(mode="json")
    data["sim"]["faults"] = {"seed": 0, "empty_bin": {"at": [0]}}
    empty_bin = dataclasses.replace(loaded, config=type(loaded.config).model_validate(data))
    session = Session(empty_bin, RunOptions(bin_count=10, seed=0)).open()
    try:
        client = TestClient(create_app(session, token=TOKEN, runs_dir=tmp_path))
        assert client.post("/api/operator", json={"done": True}, headers=AUTH).status_code == 409
        assert client.post("/api/start", json={"cycles": 1}, headers=AUTH).status_code == 202
        assert _wait_until(lambda: client.get("/api/status").json()["operator_request"], 120)
        request = client.get("/api/status").json()["operator_request"]
        assert "bin" in request.lower()  # the tree says what to do
        assert client.post("/api/operator", json={"done": True}).status_code == 401
        assert client.post("/api/operator", json={"done": "yes"}, headers=AUTH).status_code == 422
        assert client.get("/api/status").json()["state"] == "running"  # still waiting for the answer
        assert client.post("/api/operator", json={"done": True}, headers=AUTH).status_code == 202
        assert session.wait_for(DONE, 120)
        status = client.get("/api/status").json()
        assert status["operator_request"] == "" and status["state"] == "idle"
        (record,) = client.get("/api/cycles").json()
        assert record["outcome"] == "success"  # the refilled bin was picked from
    finally:
        session.close()
