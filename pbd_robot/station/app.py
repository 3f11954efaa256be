"""The station's web application: a JSON API (OpenAPI at ``/openapi.json``), three
WebSockets and the page, all behind :class:`~pbd_robot.station.auth.Guard`.

The API converts and calls :class:`~pbd_robot.station.service.Station`; it does not plan,
rehearse or stream itself. Long work (teach, plan, dry run, replay) starts a job and
answers at once (202) with its id; ``GET /api/jobs/{id}?wait_s=S`` waits for it, and
``/api/events`` streams its progress.

WebSockets:

- ``/api/events``: the station's messages as JSON (``status``, ``job``, ``teach`` with
  the new path points, ``replay`` progress, ``message``, ``override``); a client may send
  ``{"type": "keepalive"}`` on it; its closing during a replay on a real arm is a stop.
- ``/api/deadman``: keep-alives only, ``{"type": "keepalive"}`` at least every 200 ms
  during a replay on a real arm (the page sends them from a Web Worker every 50 ms); no
  keep-alive on any connection for 200 ms, or this connection closing, stops the arm.
- ``/api/live``: the live view while teaching: per frame a JSON text message (time, tip
  in the base frame [mm], tracking quality, reachability light, ...) and then the JPEG
  of both camera images with outlines and marker ids drawn, as a binary message; the
  client sends a text message (``next``) when it wants the next frame, and gets the
  newest one then (a slow client gets fewer frames, never a queue of old ones).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import time
from importlib import resources
from typing import Optional

from fastapi import FastAPI, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from ..errors import InputError, PbdError
from ..planning import PlanOptions
from .auth import Guard
from .service import UPLOAD_LIMITS, Busy, Station

API_VERSION = "1"


# ------------------------------------------------------------------ request bodies

class TeachBody(BaseModel):
    """Start a recording on the synthetic rig (the CLI's ``teach --source sim``)."""
    program: Optional[str] = Field(None, description="program name (default program-N)")
    mode: str = Field("continuous", description="continuous | waypoints (as teach --mode)")
    trigger: str = Field("none", description="none | dwell: holding still also marks (as teach --trigger)")
    fps: float = Field(30.0, description="frame rate of the synthetic rig [1/s] (as teach --fps)")
    seed: int = Field(0, description="seed of the scripted operator's tremor and the sensor noise")
    max_duration_s: Optional[float] = Field(None, description="stop after this much source time [s]")
    holes: Optional[int] = Field(None, description="holes the scripted operator touches (1..8, default all 8)")
    supersample: int = Field(2, description="the synthetic rig's rendering: 2 (default) or 1, 4x cheaper, edges "
                                            "slightly more aliased (a more fluid live view on a small computer)")
    every_pair: bool = Field(True, description="true (default): every pair of the rig is tracked and recorded, as "
                                               "teach --source sim (the rig renders at most 4 pairs ahead of the "
                                               "tracker; the live view shows them as they are rendered, so at the "
                                               "tracker's rate); false: the tracker takes the newest pair, as from "
                                               "cameras, the rig at most 2 ahead of it (the live view shows up to "
                                               "twice the tracker's rate; the pair skipped between two taken is "
                                               "counted: skipped_pairs in the live view, skipped_frames in the "
                                               "result; the recording is sparser and may miss the planner's path "
                                               "tolerance at quick turns)")


class ProcessBody(BaseModel):
    on: bool = Field(..., description="true: record process_on; false: process_off")


class PlanBody(BaseModel):
    """Plan a demonstration with the options of ``pbd-robot plan`` (same names and defaults)."""
    demonstration_id: int
    options: dict = Field(default_factory=dict,
                          description="PlanOptions fields: robot, mode, segments, speed, tcp_speed_mm_s, keep_timing, "
                                      "tool_tcp_mm, tool_tcp_rotvec_deg, q_start_rad, dwell_s, dwell_tolerance_mm, "
                                      "hold_s, no_stops")


class DryRunBody(BaseModel):
    trajectory_id: int
    tracking_tolerance_mm: float = Field(1.0, description="as dry-run --tracking-tolerance-mm")
    tcp_speed_mm_s: Optional[float] = Field(None, description="as dry-run --tcp-speed-mm-s (default: the trajectory's)")


class ReplayBody(BaseModel):
    trajectory_id: int
    robot: str = Field("sim", description="sim | ur://HOST")
    speed: float = Field(1.0, description="speed factor in (0, 1]: the trajectory slowed down (as replay --speed)")
    confirm: Optional[dict] = Field(None, description="ur:// only: {robot, trajectory_hash, approach: true}, as shown "
                                                      "by GET /api/replay/confirmation")
    stall_limit_ms: Optional[float] = Field(None, description="as replay --stall-limit-ms")
    watchdog_ms: float = Field(100.0, description="as replay --watchdog-ms (ur:// only)")
    tracking_tolerance_mm: float = 1.0
    tcp_speed_mm_s: Optional[float] = None


class OverrideBody(BaseModel):
    value: float = Field(..., description="speed override in 0.05..1")


# ------------------------------------------------------------------ the application

def create_app(station: Station, token: str, allow_remote: bool = False):
    """The ASGI application: the FastAPI app wrapped in the Guard. ``app.state.station``."""

    @contextlib.asynccontextmanager
    async def lifespan(app):
        yield
        await run_in_threadpool(station.close)      # Ctrl-C: stop any motion first

    app = FastAPI(title="pbd-robot station", version=API_VERSION, lifespan=lifespan, docs_url=None, redoc_url=None,
                  description="The operator's station of pbd-robot. Every route but /api/health needs the session "
                              "cookie or 'Authorization: Bearer <token>'.")
    app.state.station = station

    @app.exception_handler(PbdError)
    async def _pbd_error(request, exc: PbdError):
        status = 409 if isinstance(exc, Busy) else 413 if isinstance(exc, _TooLarge) else 400
        return JSONResponse({"detail": str(exc)}, status_code=status)

    @app.get("/api/health")
    def health() -> dict:
        """Liveness: needs no token, says nothing about the cell."""
        return {"ok": True, "service": "pbd-robot station", "api": API_VERSION}

    @app.get("/api/status")
    def status() -> dict:
        return station.status()

    @app.get("/api/cell")
    def cell() -> dict:
        return station.cell_view()

    @app.put("/api/cell/files/{kind}")
    async def upload_cell_file(kind: str, request: Request) -> dict:
        """Upload a new version of the cell's stereo, tool, handeye or cell file (raw body);
        read by the CLI's reader before it is kept."""
        limit = UPLOAD_LIMITS.get(kind)
        if limit is None:
            raise InputError(f"cell file kind must be stereo, tool, handeye or cell, got {kind!r}")
        data = await _read_limited(request, limit)
        return await run_in_threadpool(station.upload_cell_file, kind, data)

    @app.get("/api/programs")
    def programs() -> list:
        return station.store.query("SELECT * FROM programs ORDER BY id")

    @app.post("/api/programs", status_code=201)
    def new_program(name: Optional[str] = None) -> dict:
        return {"program_id": station.new_program(name)}

    @app.get("/api/programs/{pid}")
    def program(pid: int) -> dict:
        station.program_folder(pid)
        q = station.store.query
        return {"program": station.store.one("SELECT * FROM programs WHERE id = ?", (pid,)),
                "demonstrations": q("SELECT * FROM demonstrations WHERE program_id = ? ORDER BY id", (pid,)),
                "trajectories": q("SELECT * FROM trajectories WHERE program_id = ? ORDER BY id", (pid,)),
                "dry_runs": q("SELECT d.* FROM dry_runs d JOIN trajectories t ON d.trajectory_id = t.id "
                              "WHERE t.program_id = ? ORDER BY d.id", (pid,)),
                "runs": q("SELECT r.* FROM runs r JOIN trajectories t ON r.trajectory_id = t.id "
                          "WHERE t.program_id = ? ORDER BY r.id", (pid,))}

    @app.post("/api/programs/{pid}/demonstrations", status_code=201)
    async def upload_demonstration(pid: int, request: Request) -> dict:
        """Upload a demonstration (JSON Lines, raw body); read by the CLI's reader first."""
        data = await _read_limited(request, UPLOAD_LIMITS["demonstration"])
        return await run_in_threadpool(station.upload_demonstration, pid, data)

    @app.get("/api/programs/{pid}/files/{name}")
    def download(pid: int, name: str):
        """A file of the program (demonstration, trajectory, dry-run report, executed CSV)."""
        return FileResponse(station.file_of(pid, name), filename=name)

    @app.post("/api/teach/start", status_code=202)
    def teach_start(body: TeachBody) -> dict:
        return station.start_teach(**body.model_dump()).view()

    @app.post("/api/teach/mark")
    def teach_mark() -> dict:
        """Mark the current sample (a waypoint in waypoints mode, an event 'mark' otherwise)."""
        station.mark()
        return {"ok": True}

    @app.post("/api/teach/process")
    def teach_process(body: ProcessBody) -> dict:
        return {"event": station.process(body.on)}

    @app.post("/api/teach/stop")
    def teach_stop() -> dict:
        return station.stop("recording stopped on the station")

    @app.get("/api/teach/path")
    def teach_path() -> dict:
        """The tool-tip path of the recording so far, base frame [m]."""
        return {"points_m": station.teach_path()}

    @app.post("/api/plan", status_code=202)
    def plan(body: PlanBody) -> dict:
        # tcp_file names a file: over HTTP the TCP comes as text (tcp), never as a path
        fields = {f.name for f in dataclasses.fields(PlanOptions)} - {"tcp_file"}
        unknown = set(body.options) - fields
        if unknown:
            raise InputError(f"unknown plan option(s): {', '.join(sorted(unknown))}")
        try:
            options = PlanOptions(**body.options)
        except TypeError as e:
            raise InputError(f"plan options: {e}") from None
        return station.start_plan(body.demonstration_id, options).view()

    @app.post("/api/dry-run", status_code=202)
    def dry_run(body: DryRunBody) -> dict:
        return station.start_dry_run(body.trajectory_id, tracking_tolerance_mm=body.tracking_tolerance_mm,
                                     tcp_speed_mm_s=body.tcp_speed_mm_s).view()

    @app.get("/api/replay/confirmation")
    def replay_confirmation(trajectory_id: int, robot: str, speed: float = 1.0) -> dict:
        """What the operator confirms before a replay on a real arm: robot, trajectory, approach."""
        return station.replay_confirmation(trajectory_id, robot, speed)

    @app.post("/api/replay", status_code=202)
    def replay(body: ReplayBody) -> dict:
        return station.start_replay(body.trajectory_id, body.robot, body.speed, body.confirm, body.stall_limit_ms,
                                    body.watchdog_ms, tracking_tolerance_mm=body.tracking_tolerance_mm,
                                    tcp_speed_mm_s=body.tcp_speed_mm_s).view()

    @app.post("/api/stop")
    def stop() -> dict:
        """Stop: ends a recording; stops the arm within one control period."""
        return station.stop()

    @app.post("/api/keepalive")
    def keepalive() -> dict:
        """The dead-man for scripts: during a replay on a real arm, at least every 200 ms."""
        station.keepalive()
        return {"ok": True}

    @app.put("/api/override")
    def override(body: OverrideBody) -> dict:
        return {"value": station.set_override(body.value)}

    @app.get("/api/jobs/{jid}")
    async def job(jid: int, wait_s: float = 0.0) -> dict:
        """A job; with ``wait_s`` waits up to that long [s] for it to end."""
        j = station.job(jid)
        if wait_s > 0:
            await run_in_threadpool(j.done.wait, min(float(wait_s), 600.0))
        return j.view()

    @app.get("/api/trajectories/{tid}")
    def trajectory(tid: int) -> dict:
        return station.trajectory_view(tid)

    @app.get("/api/trajectories/{tid}/animation")
    def animation(tid: int, fps: float = 25.0) -> dict:
        return station.animation(tid, min(max(fps, 1.0), 60.0))

    @app.get("/api/dry-runs/{rid}")
    def dry_run_view(rid: int) -> dict:
        return station.dry_run_view(rid)

    @app.get("/api/runs/{rid}")
    def run_view(rid: int) -> dict:
        return station.run_view(rid)

    async def keepalives(ws: WebSocket) -> None:
        """Read a socket's messages until it closes; each ``{"type": "keepalive"}`` is one."""
        try:
            while True:
                msg = await ws.receive_json()
                if isinstance(msg, dict) and msg.get("type") == "keepalive":
                    station.keepalive()
        except (WebSocketDisconnect, RuntimeError, ValueError):
            pass

    @app.websocket("/api/events")
    async def events(ws: WebSocket):
        await ws.accept()
        queue: asyncio.Queue = asyncio.Queue(maxsize=2000)
        station.hub.subscribe(asyncio.get_running_loop(), queue)
        station.keepalive()
        await ws.send_json({"type": "status", "status": await run_in_threadpool(station.status)})

        async def pump():
            while True:
                await ws.send_json(await queue.get())

        sender = asyncio.create_task(pump())
        try:
            await keepalives(ws)
        finally:
            sender.cancel()
            station.hub.unsubscribe(queue)
            station.connection_lost()

    @app.websocket("/api/deadman")
    async def deadman(ws: WebSocket):
        """The page's dead-man, from a Web Worker of its own (a busy page does not miss a
        beat): ``{"type": "keepalive"}`` every 50 ms; its closing during a replay on a real
        arm is a stop. The station sends nothing on it."""
        await ws.accept()
        station.keepalive()
        try:
            await keepalives(ws)
        finally:
            station.connection_lost()

    @app.websocket("/api/live")
    async def live(ws: WebSocket):
        await ws.accept()
        last = 0
        try:
            while True:
                view = station.live
                if view is None or view.closed:
                    await asyncio.sleep(0.1)
                    continue
                frame = await run_in_threadpool(view.wait_frame, last, 0.5)
                if frame is None:
                    if station.live is not view:
                        last = 0
                    continue
                last, meta, jpeg = frame
                meta = dict(meta, sent_unix_s=time.time())
                await ws.send_json({"type": "frame", **meta})
                await ws.send_bytes(jpeg)
                await ws.receive_text()       # the page drew it and asks for the next (the newest then)
        except (WebSocketDisconnect, RuntimeError):
            pass

    index_html = (resources.files("pbd_robot.station") / "static" / "index.html")

    @app.get("/", include_in_schema=False)
    def index():
        return HTMLResponse(index_html.read_text(encoding="utf-8"), headers={"cache-control": "no-store"})

    app.mount("/static", StaticFiles(directory=str(resources.files("pbd_robot.station") / "static")), name="static")
    guarded = Guard(app, token, allow_remote=allow_remote)
    guarded.fastapi = app
    return guarded


async def _read_limited(request: Request, limit: int) -> bytes:
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise _TooLarge(limit)
    chunks, n = [], 0
    async for chunk in request.stream():
        n += len(chunk)
        if n > limit:
            raise _TooLarge(limit)
        chunks.append(chunk)
    return b"".join(chunks)


class _TooLarge(InputError):
    def __init__(self, limit: int):
        super().__init__(f"upload larger than the limit of {limit} bytes")
