"""The operator station's HTTP API (FastAPI): the page, read-only status and stream, and control.

`create_app(session, token=...)` builds the app over a running `Session`. An ASGI guard in front
of every route enforces, before any route code runs:
- the control token (`Authorization: Bearer TOKEN`) on every request that is not a GET/HEAD/
  OPTIONS (401 without one, 403 with a wrong one); also on the read-only `/api/` routes when
  `reads_need_token` (a server listening beyond loopback) and the client is not on loopback;
- the body limit: a body over `MAX_BODY` bytes is refused with 413 without reaching a route.

Bodies are validated by pydantic models that forbid unknown fields (422). A start while running
is refused with 409 (the session decides under its lock, so two racing starts cannot both run).
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
import logging
import secrets
from pathlib import Path
from typing import Annotated, Any, Literal
from urllib.parse import parse_qs

import swagger_ui_bundle
from fastapi import Depends, FastAPI, HTTPException, Query, Request
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response, StreamingResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, StrictInt

from cell.app.station.overlays import Overlays
from cell.app.station.replay import RunNotFound, Runs
from cell.app.station.session import Busy, Session
from cell.base.errors import CellError

logger = logging.getLogger(__name__)

MAX_BODY = 4096
STATIC_DIR = Path(__file__).parent / "static"
KEEPALIVE_S = 15.0
_BEARER = HTTPBearer(auto_error=False, description="the control token")


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class StartBody(BaseModel):
    """Start cycles: `cycles` (1…10000, or null to run until stopped) and an optional `seed`."""

    model_config = ConfigDict(extra="forbid")
    cycles: Annotated[StrictInt, Field(ge=1, le=10000)] | None = Field(
        description="cycles to run; null: until stopped"
    )
    seed: Annotated[StrictInt, Field(ge=0, le=2**32 - 1)] | None = Field(
        default=None, description="seed of every random choice (default: the server's --seed)"
    )


class StopBody(BaseModel):
    """`after_cycle`: end once the cycle in flight is done; `now`: stop the tree and run SafeState."""

    model_config = ConfigDict(extra="forbid")
    mode: Literal["after_cycle", "now"]


class RecoverBody(BaseModel):
    """Protective-stop recovery: the operator confirms the cause is cleared."""

    model_config = ConfigDict(extra="forbid")
    confirm: Literal[True]


class OperatorBody(BaseModel):
    """The operator's answer to the cell's request (`status.operator_request`): done, or cannot."""

    model_config = ConfigDict(extra="forbid")
    done: bool = Field(strict=True)


async def _reply(send: Any, status: int, detail: str, headers: list[tuple[bytes, bytes]] = ()) -> None:  # type: ignore[assignment]
    body = json.dumps({"detail": detail}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                *headers,
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


def check_token(authorization: str | None, token: str) -> tuple[int, str] | None:
    """None when `authorization` carries the token; else the status and reason to refuse with."""
    if not authorization or not authorization.lower().startswith("bearer "):
        return 401, "the control token is required: send 'Authorization: Bearer TOKEN'"
    given = authorization[7:].strip()
    if not secrets.compare_digest(given.encode(), token.encode()):
        return 403, "wrong control token"
    return None


class Guard:
    """ASGI middleware: the control token and the body limit, ahead of every route."""

    def __init__(self, app: Any, *, token: str, max_body: int, reads_need_token: bool) -> None:
        self.app = app
        self.token = token
        self.max_body = max_body
        self.reads_need_token = reads_need_token

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {k.lower(): v for k, v in scope.get("headers", [])}
        method = scope["method"]
        control = method not in ("GET", "HEAD", "OPTIONS")
        client = (scope.get("client") or ("", 0))[0]
        guarded_read = self.reads_need_token and scope["path"].startswith("/api/") and not is_loopback(client)
        if control or guarded_read:
            auth = headers.get(b"authorization", b"").decode("latin-1") or None
            if auth is None and guarded_read:
                query = parse_qs(scope.get("query_string", b"").decode("latin-1"))
                auth = f"Bearer {query['token'][0]}" if "token" in query else None
            refused = check_token(auth, self.token)
            if refused is not None:
                extra = [(b"www-authenticate", b"Bearer")] if refused[0] == 401 else []
                await _reply(send, *refused, extra)
                return
        length = headers.get(b"content-length")
        if length is not None:
            try:
                too_big = int(length) > self.max_body
            except ValueError:
                await _reply(send, 400, "bad Content-Length")
                return
            if too_big:
                await _reply(send, 413, f"request body over {self.max_body} bytes")
                return
        body = b""
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            body += message.get("body", b"")
            if len(body) > self.max_body:
                await _reply(send, 413, f"request body over {self.max_body} bytes")
                return
            if not message.get("more_body", False):
                break
        replayed = False

        async def replay() -> Any:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)


_PLACEHOLDER = """<!doctype html><html><head><meta charset="utf-8"><title>cell station</title></head>
<body><h1>cell station</h1><p>The page is not installed (cell/app/station/static/index.html).
The API is documented at <a href="/docs">/docs</a>.</p></body></html>"""


def create_app(
    session: Session,
    *,
    token: str,
    runs_dir: Path = Path("runs"),
    reads_need_token: bool = False,
    max_body: int = MAX_BODY,
) -> Any:
    """The ASGI app (FastAPI behind the Guard) over an opened `session`."""
    app = FastAPI(
        title="Cell operator station",
        description=(
            "Status, stream and control of the bin-picking cell. Control calls (POST) need "
            "`Authorization: Bearer TOKEN` (the token `cell serve` printed, or CELL_TOKEN)."
        ),
        version="1",
        docs_url=None,  # served below from the package's own Swagger UI files: the cell is offline
        redoc_url=None,
    )
    runs = Runs(runs_dir)
    overlays = Overlays()
    app.state.session = session

    def control(creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_BEARER)]) -> None:
        # The Guard refused a request without the token already; this also documents it.
        auth = f"Bearer {creds.credentials}" if creds is not None else None
        refused = check_token(auth, token)
        if refused is not None:
            raise HTTPException(status_code=refused[0], detail=refused[1])

    @app.exception_handler(Busy)
    async def _busy(_: Request, exc: Busy) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=409)

    @app.exception_handler(RunNotFound)
    async def _no_run(_: Request, exc: RunNotFound) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=404)

    @app.get("/", include_in_schema=False)
    def page() -> Response:
        index = STATIC_DIR / "index.html"
        return FileResponse(index) if index.exists() else HTMLResponse(_PLACEHOLDER)

    app.mount("/static", StaticFiles(directory=STATIC_DIR, check_dir=False), name="static")
    app.mount("/docs-assets", StaticFiles(directory=swagger_ui_bundle.swagger_ui_path), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    def docs() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=f"{app.title}: API",
            swagger_js_url="/docs-assets/swagger-ui-bundle.js",
            swagger_css_url="/docs-assets/swagger-ui.css",
            swagger_favicon_url="/docs-assets/favicon-32x32.png",
        )

    @app.get("/api/status", tags=["read"])
    def status() -> dict[str, Any]:
        """State, current stage and cycle, counters, last fault and safe stop, config and backends."""
        return session.status()

    @app.get("/api/tree", tags=["read"])
    def tree() -> dict[str, Any]:
        """The tree's nodes (name, type, parent, children) with their blackboard reads and writes."""
        return session.tree_info

    @app.get("/api/cycles", tags=["read"])
    def cycles(last: Annotated[int | None, Query(ge=1, le=100000)] = None) -> list[dict[str, Any]]:
        """The cycle records of this server's run (the last `last` of them), as in cycles.jsonl."""
        return session.cycle_dicts(last)

    @app.get("/api/stream", tags=["read"], response_class=StreamingResponse)
    async def stream(
        request: Request, limit: Annotated[int | None, Query(ge=1, le=1_000_000)] = None
    ) -> StreamingResponse:
        """Server-sent events: `tick` (full tree snapshot, at most ~20 per second), `cycle` (a cycle
        record) and `status` (the /api/status object). It opens with a status and the latest tick.
        `limit`: end the stream after that many events (for scripts and tests)."""
        loop = asyncio.get_running_loop()
        sub = session.snapshots.subscribe(loop)

        async def events() -> Any:
            sent = 0
            try:
                first = [("status", json.dumps(session.status()))]
                latest = session.snapshots.latest
                if latest is not None:
                    first.append(("tick", json.dumps(latest, separators=(",", ":"))))
                pending: list[tuple[str, str]] = first
                while True:
                    for event, data in pending:
                        yield f"event: {event}\ndata: {data}\n\n"
                        sent += 1
                        if limit is not None and sent >= limit:
                            return
                    pending = await sub.next_events(KEEPALIVE_S)
                    if not pending:
                        yield ": keep-alive\n\n"
            finally:
                session.snapshots.unsubscribe(sub)

        return StreamingResponse(
            events(),
            media_type="text/event-stream",
            headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
        )

    @app.get(
        "/api/camera/{camera}.png",
        tags=["read"],
        response_class=Response,
        responses={200: {"content": {"image/png": {}}}, 404: {"description": "no frame yet"}},
    )
    def camera(camera: str) -> Response:
        """The camera's (bin or tray) latest frame with perception's overlay."""
        if camera not in ("bin", "tray"):
            raise HTTPException(404, f"no camera '{camera}': bin or tray")
        runner = session.runner
        views = runner.ctx.views if runner is not None else {}
        data = overlays.png(camera, session.perception, views)
        if data is None:
            raise HTTPException(404, f"no {camera} frame yet: start a cycle")
        return Response(data, media_type="image/png", headers={"Cache-Control": "no-store"})

    @app.get("/api/runs", tags=["replay"])
    def list_runs() -> list[dict[str, Any]]:
        """The run folders under --runs-dir, with their cycle and tick counts."""
        return runs.list()

    @app.get("/api/runs/{name}/tree", tags=["replay"])
    def run_tree(name: str) -> dict[str, Any]:
        return runs.tree(name)

    @app.get("/api/runs/{name}/ticks", tags=["replay"])
    def run_ticks(
        name: str,
        start: Annotated[int, Query(ge=0)] = 0,
        count: Annotated[int, Query(ge=1, le=2000)] = 100,
    ) -> list[dict[str, Any]]:
        """Ticks `start`… of the run, each with the FULL status and feedback accumulated up to it."""
        return runs.ticks(name, start, count)

    @app.get("/api/runs/{name}/cycles", tags=["replay"])
    def run_cycles(name: str) -> list[dict[str, Any]]:
        return runs.cycles(name)

    @app.post("/api/start", tags=["control"], status_code=202, dependencies=[Depends(control)])
    def start(body: StartBody) -> dict[str, Any]:
        """Start `cycles` cycles (null: until stopped). 409 while the cell runs (never queued)."""
        return session.start(body.cycles, body.seed)

    @app.post("/api/stop", tags=["control"], status_code=202, dependencies=[Depends(control)])
    def stop(body: StopBody) -> dict[str, Any]:
        """Stop after the cycle in flight, or now: stop the tree and run SafeState (vent, retreat)."""
        return session.stop(body.mode)

    @app.post("/api/operator", tags=["control"], status_code=202, dependencies=[Depends(control)])
    def operator(body: OperatorBody) -> dict[str, Any]:
        """Answer what the cell asks the operator (`status.operator_request`, e.g. refill the bin):
        `done` lets the cycle go on; `false` (cannot) safe-stops it. 409 when nothing is asked."""
        return session.answer_operator(body.done)

    @app.post("/api/recover", tags=["control"], dependencies=[Depends(control)])
    def recover(body: RecoverBody) -> dict[str, Any]:
        """Protective-stop recovery through the arm backend's recover(). 409 while running."""
        try:
            return session.recover()
        except Busy:
            raise
        except CellError as exc:
            raise HTTPException(409, f"recovery failed: {exc}") from None
        except TimeoutError:
            raise HTTPException(504, "recovery did not finish in time") from None

    return Guard(app, token=token, max_body=max_body, reads_need_token=reads_need_token)
