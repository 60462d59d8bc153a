"""`cell serve` (the operator station: the cell and its web server in one process) and `cell bench
station` (the cost of a stream client on the run loop)."""

from __future__ import annotations

import errno
import json
import logging
import os
import resource
import secrets
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from cell.app.cli import app, bench_app, console
from cell.app.commands.run import Rough, Strategy, run_options
from cell.app.runner import RunOptions
from cell.base.config import LoadedConfig
from cell.base.errors import CellError
from cell.runtime.config_loading import load_config

logger = logging.getLogger(__name__)

ConfigOpt = Annotated[Path, typer.Option("--config", "-c", help="cell config YAML (e.g. config/sim.yaml)")]


def resolve_token(token_file: Path | None) -> tuple[str, str]:
    """The control token and where it came from: env CELL_TOKEN, else the file, else generated."""
    env = os.environ.get("CELL_TOKEN", "").strip()
    if env:
        return env, "CELL_TOKEN"
    if token_file is not None:
        try:
            text = token_file.read_text(encoding="utf-8").strip()
        except OSError as exc:
            raise CellError(f"--token-file {token_file}: {exc.strerror}; write the token into it") from None
        if not text:
            raise CellError(f"--token-file {token_file} is empty; write the token into it")
        return text, str(token_file)
    return secrets.token_urlsafe(24), "generated"


def bind_socket(host: str, port: int) -> socket.socket:
    """A socket bound to host:port (listening is uvicorn's), or a CellError that names the fix."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise CellError(
                f"port {port} on {host} is already in use (another `cell serve`?): stop that server "
                "or choose a free port with --port"
            ) from None
        raise CellError(
            f"cannot listen on {host}:{port}: {exc.strerror}; check --host (e.g. 127.0.0.1)"
        ) from None
    return sock


def _uvicorn_server(asgi: Any) -> Any:
    import uvicorn

    config = uvicorn.Config(
        asgi, log_level="warning", lifespan="off", timeout_graceful_shutdown=2, access_log=False
    )
    return uvicorn.Server(config)


@app.command()
def serve(
    config: ConfigOpt = Path("config/sim.yaml"),
    host: Annotated[str, typer.Option(help="address to listen on (loopback by default)")] = "127.0.0.1",
    port: Annotated[int, typer.Option(min=0, max=65535, help="TCP port")] = 8080,
    runs_dir: Annotated[Path, typer.Option(help="run folders the page can replay")] = Path("runs"),
    token_file: Annotated[
        Path | None, typer.Option(help="file holding the control token (env CELL_TOKEN wins)")
    ] = None,
    log_dir: Annotated[
        Path | None, typer.Option(help="write this server's ticks.jsonl and cycles.jsonl here (a new folder)")
    ] = None,
    seed: Annotated[int, typer.Option(help="seed of the pile and of every random choice")] = 0,
    strategy: Annotated[Strategy, typer.Option(help="two-stage or one-stage")] = Strategy.two_stage,
    part: Annotated[str | None, typer.Option(help="part type in the bin (default: sim.bin_part)")] = None,
    bin_count: Annotated[
        int | None, typer.Option(min=0, max=400, help="parts in the bin (default: sim.bin_count)")
    ] = None,
    speed: Annotated[float, typer.Option(min=0.01, max=1.0, help="robot speed fraction")] = 1.0,
    rough: Annotated[Rough, typer.Option(help="rough-grasp estimator")] = Rough.auto,
) -> None:
    """The operator station: the cell and a web server (page, REST API at /docs, event stream).

    Cycles start and stop through the API (POST needs the control token); Ctrl-C stops the server,
    stops the tree and runs SafeState if a cycle is running, then closes the cell."""
    from cell.app.station.server import create_app, is_loopback
    from cell.app.station.session import Session

    token, token_from = resolve_token(token_file)
    sock = bind_socket(host, port)  # before the cell is built: a port in use fails at once
    try:
        loaded = load_config(config)
        session = Session(loaded, run_options(strategy, 1, seed, part, bin_count, speed, rough, log_dir))
        session.open()
    except BaseException:
        sock.close()
        raise
    bound_port = sock.getsockname()[1]
    asgi = create_app(session, token=token, runs_dir=runs_dir, reads_need_token=not is_loopback(host))
    server = _uvicorn_server(asgi)
    url = f"http://{host if ':' not in host else f'[{host}]'}:{bound_port}/"
    console.print(
        f"[bold]cell station[/] on {url} (API: {url}docs), backends {session.status()['backends']}",
        highlight=False,
        soft_wrap=True,
    )
    if token_from == "generated":
        console.print(
            f"control token: [bold]{token}[/]  (send 'Authorization: Bearer TOKEN')", highlight=False
        )
        console.print(f"open [bold]{url}#token={token}[/] to watch and control the cell", soft_wrap=True)
    else:
        console.print(f"control token from {token_from}", highlight=False)
    if not is_loopback(host):
        console.print(
            "[yellow]listening beyond loopback: read-only calls from other hosts need the token too[/]"
        )

    def _terminate(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        server.run(sockets=[sock])
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        console.print("stopping: the cell stops (SafeState if a cycle runs) and closes")
        session.close()
        sock.close()
    console.print(f"stopped after {session.counters()['cycles']} cycle(s)")


# --- cell bench station ----------------------------------------------------------------------


_CLIENT = """
import json, sys, time
import httpx
seen_running, ticks, event = False, 0, ""
with httpx.stream("GET", sys.argv[1], timeout=httpx.Timeout(30.0, read=120.0)) as response:
    for line in response.iter_lines():
        if line.startswith("event: "):
            event = line[7:]
        elif line.startswith("data: "):
            if event == "tick" and seen_running:
                ticks += 1
            elif event == "status":
                state = json.loads(line[6:])["state"]
                if state in ("running", "stopping"):
                    seen_running = True
                elif seen_running:
                    break
print(json.dumps({"ticks": ticks}))
"""


def _start_stream_client(url: str) -> subprocess.Popen[str]:
    """A stream client in its own process, as a browser is: it counts the tick events it receives
    while the cell runs and ends when the run does."""
    return subprocess.Popen(
        [sys.executable, "-c", _CLIENT, url], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _bench_once(loaded: LoadedConfig, options: RunOptions, cycles: int, with_client: bool) -> dict[str, Any]:
    import httpx

    from cell.app.station.server import create_app
    from cell.app.station.session import Session

    token = secrets.token_urlsafe(16)
    session = Session(loaded, options).open()
    sock = bind_socket("127.0.0.1", 0)
    port = sock.getsockname()[1]
    server = _uvicorn_server(create_app(session, token=token))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    client = None
    try:
        deadline = time.monotonic() + 30
        while not server.started and time.monotonic() < deadline:
            time.sleep(0.02)
        base = f"http://127.0.0.1:{port}"
        if with_client:
            client = _start_stream_client(f"{base}/api/stream")
            deadline = time.monotonic() + 60
            while session.snapshots.subscribers == 0 and time.monotonic() < deadline:
                time.sleep(0.02)
        t0, cpu0 = time.perf_counter(), time.process_time()
        answer = httpx.post(
            f"{base}/api/start", json={"cycles": cycles}, headers={"Authorization": f"Bearer {token}"}
        )
        if answer.status_code != 202:
            raise CellError(f"bench: start refused: {answer.status_code} {answer.text}")
        session.wait_for(("running", "stopping"), 5)
        if not session.wait_for(("idle", "safe-stopped", "error"), 3600):
            raise CellError("bench: the cycles did not finish within an hour")
        wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
        client_ticks, client_error, client_cpu = 0, "", 0.0
        if client is not None:
            children0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            out, err = client.communicate(timeout=30)
            children = resource.getrusage(resource.RUSAGE_CHILDREN)
            client_cpu = children.ru_utime + children.ru_stime - children0.ru_utime - children0.ru_stime
            try:
                client_ticks = int(json.loads(out.strip().splitlines()[-1])["ticks"])
            except (ValueError, IndexError, KeyError):
                client_error = err.strip()[-300:] or "no output"
        records = list(session.records)
        return {
            "with_client": with_client,
            "wall_s": wall,
            "cpu_s": cpu,
            "cycle_wall_s": [r.wall_s for r in records],
            "outcomes": [r.outcome for r in records],
            "sim_s": [r.sim_s for r in records],
            "tree_ticks": session.snapshots.ticks,
            "client_ticks": client_ticks,
            "client_cpu_s": client_cpu,
            "client_error": client_error,
        }
    finally:
        if client is not None and client.poll() is None:
            client.kill()
            client.wait(10)
        server.should_exit = True
        thread.join(10)
        session.close()
        sock.close()


@bench_app.command("station")
def bench_station(
    config: ConfigOpt = Path("config/sim.yaml"),
    cycles: Annotated[int, typer.Option(min=1, help="cycles per run")] = 3,
    seed: Annotated[int, typer.Option(help="seed of every run")] = 0,
    bin_count: Annotated[int | None, typer.Option(min=0, max=400, help="parts in the bin")] = None,
    repeat: Annotated[
        int, typer.Option(min=1, max=50, help="pairs of runs, interleaved (without/with, then with/without)")
    ] = 1,
    warmup: Annotated[
        bool, typer.Option(help="one uncounted cycle first (model loading, first inference)")
    ] = True,
    as_json: Annotated[bool, typer.Option("--json", help="one JSON object on stdout")] = False,
) -> None:
    """The same seeded cycles through the station's server, without a stream client and with one
    consuming /api/stream (in its own process, as a browser), `--repeat` pairs interleaved so that
    a change in the machine's load hits both alike. Prints the median wall time per cycle of each,
    the server process's CPU time per cycle (which other processes' load does not inflate), the
    growth of both, and the tick-event rate the client received."""
    loaded = load_config(config)

    def options() -> RunOptions:
        return run_options(Strategy.two_stage, 1, seed, None, bin_count, 1.0, Rough.auto, None)

    if warmup:
        console.print("[dim]warm-up cycle…[/]")
        _bench_once(loaded, options(), 1, False)
    runs = []
    for r in range(repeat):
        for with_client in (False, True) if r % 2 == 0 else (True, False):
            console.print(
                f"[dim]pair {r + 1}/{repeat}: {cycles} cycle(s) {'with' if with_client else 'without'} "
                "a stream client…[/]"
            )
            runs.append(_bench_once(loaded, options(), cycles, with_client))
    by_mode = {mode: [run for run in runs if run["with_client"] is mode] for mode in (False, True)}
    wall = {m: statistics.median(run["wall_s"] / cycles for run in rs) for m, rs in by_mode.items()}
    cpu = {m: statistics.median(run["cpu_s"] / cycles for run in rs) for m, rs in by_mode.items()}

    def growth(x: dict[bool, float]) -> float:
        return 100.0 * (x[True] - x[False]) / x[False] if x[False] > 0 else 0.0

    streamed = by_mode[True]
    hz = statistics.median(run["client_ticks"] / run["wall_s"] for run in streamed if run["wall_s"] > 0)
    tree_hz = statistics.median(run["tree_ticks"] / run["wall_s"] for run in streamed if run["wall_s"] > 0)
    first = runs[0]
    same = all(run["outcomes"] == first["outcomes"] and run["sim_s"] == first["sim_s"] for run in runs)
    errors = sorted({run["client_error"] for run in streamed if run["client_error"]})
    client_cpu = statistics.median(run["client_cpu_s"] / cycles for run in streamed)
    summary = {
        "cycles": cycles,
        "seed": seed,
        "repeat": repeat,
        "wall_per_cycle_s": {"no_client": wall[False], "stream_client": wall[True]},
        "cpu_per_cycle_s": {"no_client": cpu[False], "stream_client": cpu[True]},
        "growth_percent": growth(wall),
        "cpu_growth_percent": growth(cpu),
        "client_tick_hz": hz,
        "client_cpu_per_cycle_s": client_cpu,
        "tree_tick_hz": tree_hz,
        "same_cycles": same,
        "load_average": os.getloadavg()[0],
        "runs": runs,
    }
    if as_json:
        sys.stdout.write(json.dumps(summary) + "\n")
        return
    console.print(
        f"wall per cycle (median of {repeat}): {wall[False]:.3f} s without a stream client, "
        f"{wall[True]:.3f} s with one ({growth(wall):+.1f} %)",
        highlight=False,
    )
    console.print(
        f"server CPU per cycle (median of {repeat}): {cpu[False]:.3f} s without, {cpu[True]:.3f} s with "
        f"({growth(cpu):+.1f} %)",
        highlight=False,
    )
    console.print(
        f"the stream client's own CPU per cycle: {client_cpu:.3f} s (on the same cores here)", highlight=False
    )
    console.print(
        f"stream client: {hz:.1f} tick events per second (the tree ticked at {tree_hz:.1f} Hz); "
        f"load average {summary['load_average']:.2f} on {os.cpu_count()} cores",
        highlight=False,
    )
    console.print(
        f"cycles identical in every run (outcomes, sim seconds): {'yes' if same else 'no'}"
        + (f"; client errors: {'; '.join(errors)}" if errors else ""),
        highlight=False,
    )
