"""Plain-socket clients for the parts of a UR controller that must never hang the cell.

`ur_rtde`'s constructors block forever on a peer that accepts and stays silent, and they hold
the GIL while they do, so no Python-side timeout can rescue them. These small clients speak
the RTDE handshake and the dashboard protocol with socket timeouts, so the driver can find a
dead or mute controller (and read its versions) before it hands the host to `ur_rtde`.
"""

from __future__ import annotations

import socket
import struct
from dataclasses import dataclass

from cell.base.errors import DeviceNotConnectedError, DeviceTimeoutError

RTDE_PORT = 30004
DASHBOARD_PORT = 29999
RTDE_PROTOCOL_VERSION = 2


def _connect(host: str, port: int, timeout_s: float, device: str, what: str) -> socket.socket:
    try:
        return socket.create_connection((host, port), timeout=timeout_s)
    except TimeoutError:
        raise DeviceTimeoutError(
            f"{what} at {host}:{port} did not accept a connection within {timeout_s} s "
            "(check the cable, the IP address and that the controller is on)",
            device=device,
        ) from None
    except OSError as exc:
        raise DeviceNotConnectedError(
            f"cannot connect to the {what} at {host}:{port} ({exc.strerror or exc}); "
            "is the controller on and the IP address right?",
            device=device,
        ) from None


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = b""
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("the peer closed the connection")
        buf += chunk
    return buf


def _rtde_request(sock: socket.socket, kind: str, payload: bytes = b"") -> bytes:
    sock.sendall(struct.pack(">HB", 3 + len(payload), ord(kind)) + payload)
    while True:
        size, got = struct.unpack(">HB", _recv_exact(sock, 3))
        body = _recv_exact(sock, size - 3)
        if chr(got) == kind:
            return body  # text messages ('M') a controller may interleave are skipped


def probe_rtde(host: str, timeout_s: float, device: str) -> tuple[int, int, int, int]:
    """Negotiate the RTDE protocol and read the controller version, or fail within `timeout_s`.

    Returns:
        (major, minor, bugfix, build) of the controller software.
    Raises:
        DeviceTimeoutError: the peer accepts but does not answer (this is what hangs ur_rtde).
        DeviceNotConnectedError: nothing listens, or the peer is not an RTDE server.
    """
    with _connect(host, RTDE_PORT, timeout_s, device, "RTDE interface") as sock:
        try:
            accepted = _rtde_request(sock, "V", struct.pack(">H", RTDE_PROTOCOL_VERSION))
            if not accepted or accepted[0] != 1:
                raise DeviceNotConnectedError(
                    f"the RTDE server at {host}:{RTDE_PORT} refused protocol version {RTDE_PROTOCOL_VERSION}",
                    device=device,
                )
            version = _rtde_request(sock, "v")
        except TimeoutError:
            raise DeviceTimeoutError(
                f"the RTDE server at {host}:{RTDE_PORT} accepted the connection but did not answer "
                f"the protocol handshake within {timeout_s} s",
                device=device,
            ) from None
        except (ConnectionError, OSError, struct.error) as exc:
            raise DeviceNotConnectedError(
                f"the RTDE handshake with {host}:{RTDE_PORT} failed ({exc})", device=device
            ) from None
    if len(version) < 16:
        raise DeviceNotConnectedError(f"malformed controller version from {host}:{RTDE_PORT}", device=device)
    major, minor, bugfix, build = struct.unpack(">IIII", version[:16])
    return major, minor, bugfix, build


@dataclass
class Dashboard:
    """A short-lived dashboard-server session (port 29999), one command per line, with timeouts."""

    host: str
    timeout_s: float
    device: str = "arm"

    def __post_init__(self) -> None:
        self._sock = _connect(self.host, DASHBOARD_PORT, self.timeout_s, self.device, "dashboard server")
        self._file = self._sock.makefile("r", encoding="utf-8", errors="replace")
        greeting = self._readline("the greeting")
        if "Dashboard" not in greeting:
            self.close()
            raise DeviceNotConnectedError(
                f"{self.host}:{DASHBOARD_PORT} is not a UR dashboard server (greeting {greeting!r})",
                device=self.device,
            )

    def _readline(self, what: str) -> str:
        try:
            line = self._file.readline()
        except TimeoutError:
            raise DeviceTimeoutError(
                f"the dashboard server at {self.host} did not send {what} within {self.timeout_s} s",
                device=self.device,
            ) from None
        except OSError as exc:
            raise DeviceNotConnectedError(f"dashboard connection lost ({exc})", device=self.device) from None
        if not line:
            raise DeviceNotConnectedError("the dashboard server closed the connection", device=self.device)
        return line.strip()

    def command(self, text: str) -> str:
        """Send one dashboard command; return its one-line answer."""
        try:
            self._sock.sendall((text + "\n").encode())
        except OSError as exc:
            raise DeviceNotConnectedError(f"dashboard connection lost ({exc})", device=self.device) from None
        return self._readline(f"an answer to '{text}'")

    def close(self) -> None:
        try:
            self._file.close()
        finally:
            self._sock.close()

    def __enter__(self) -> Dashboard:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
