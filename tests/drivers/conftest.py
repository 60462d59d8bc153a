"""Fixtures for the driver contract tests: emulated devices on loopback, always torn down."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]


def emulated_device_file(path: Path, regulator_port: int, cameras: dict[str, dict], **extra: object) -> Path:
    """A device file for the real backends against the emulators on loopback: `ur_rtde` on the
    fake controller, `modbus_tcp` on the regulator emulator at `regulator_port`, and the given
    camera entries; `extra` top-level sections (e.g. `calibration`)."""
    data = {
        "include": str(REPO / "config" / "cell.yaml"),
        "parts_dir": str(REPO / "config" / "parts"),
        "devices": {
            "arm": {"backend": "ur_rtde", "host": "127.0.0.1", "connect_timeout_s": 2.0},
            "regulator": {
                "backend": "modbus_tcp",
                "host": "127.0.0.1",
                "port": regulator_port,
                "timeout_s": 0.3,
            },
            **cameras,
        },
        **extra,
    }
    path.write_text(yaml.safe_dump(data))
    return path


if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))  # so `tests.drivers.*` (the emulators) import as a package

FAKE_UR = Path(__file__).with_name("fake_ur_controller.py")
UR_PORTS = (30004, 29999, 30003)


def port_listening(port: int, host: str = "127.0.0.1") -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.5):
            return True
    except OSError:
        return False


def wait_until(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.05)


class FakeUR:
    """The fake controller subprocess; `kill()` simulates a pulled cable or a dead controller."""

    def __init__(self, log_path: Path) -> None:
        wait_until(lambda: not any(port_listening(p) for p in UR_PORTS), 15.0, "the UR ports to be free")
        self.log_path = log_path
        self._log = log_path.open("w")
        self.proc = subprocess.Popen(
            [sys.executable, str(FAKE_UR), "--verbose"], stdout=self._log, stderr=subprocess.STDOUT, cwd=REPO
        )

        def ready() -> bool:
            if self.proc.poll() is not None:
                raise RuntimeError(f"fake UR controller exited: {log_path.read_text()}")
            return all(port_listening(p) for p in UR_PORTS)

        wait_until(ready, 15.0, "the fake UR controller to listen")

    def dashboard(self, command: str) -> str:
        with socket.create_connection(("127.0.0.1", 29999), timeout=5.0) as sock:
            f = sock.makefile("r")
            f.readline()
            sock.sendall((command + "\n").encode())
            return f.readline().strip()

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        self._log.close()


@pytest.fixture
def fake_ur(tmp_path: Path) -> Iterator[FakeUR]:
    fake = FakeUR(tmp_path / "fake_ur.log")
    try:
        yield fake
    finally:
        fake.kill()
