"""``create_app(settings) -> FastAPI``: the dashboard server, composed.

At startup (the lifespan) it opens the run store, builds the setup (robot, cameras,
calibration), puts the hub between the three services (motion, previews, runs) and the
calibration service, starts them, then viser's server on a loopback port and the scene
view. Routes: ``/`` the dashboard page (``static/``), ``/api/...`` the REST API
(``/docs``), ``/viser/`` the 3-D view proxied to viser.
"""

from __future__ import annotations

import asyncio
import gc
import logging
import sys
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline
from starlette.exceptions import HTTPException as StarletteHTTPException

from model.errors import InvalidRequest, TriRodError

from app.version import package_version

from . import tare_maps, viser_proxy
from .access import SAFE_METHODS, AccessGuard, AccessRule
from .api.routes import calibration, cameras, estimations, force, health, joints, platform, simulation, state, stop
from .api.routes import asyncapi, camera_calibration, model_calibration, recordings, replay, tare_map, teleop
from .calibration import CalibrationService
from .calibration_sessions import CalibrationSessions
from .force import ForceStream
from .hub import Hub
from .interfaces import Unavailable
from .limits import BodyLimit
from .motion import MotionService
from .parts import SetupPart
from .previews import PreviewService
from .recorder import RecorderService
from .runs import RunService
from .settings import Settings
from .setup import Setup, build_setup
from .store import RunStore
from .teleop import TeleopService

log = logging.getLogger("trirod.app")

STATIC_DIR = Path(__file__).resolve().parents[2] / "static"
MAX_BODY_BYTES = 256 * 1024
"""Largest request body (a calibration of 8 cameras is a few kB): more is answered 413."""


def create_app(settings: Settings, *, setup: Setup | None = None) -> FastAPI:
    """The app; nothing starts until its lifespan runs (uvicorn, or ``with TestClient(app)``).

    ``setup``: inject the robot and cameras (tests); default: from ``settings``."""
    proxy = viser_proxy.make_router()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if app.state.started:  # a second server on the same app (a test harness) shares the first's services
            yield
            return
        app.state.started = True
        # the I/O threads (event loops, scene) hand the GIL on sooner than the default 5 ms:
        # commands and scene updates cross four threads on their way to the browser
        previous_switch = sys.getswitchinterval()
        sys.setswitchinterval(min(previous_switch, 0.001))
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        store = RunStore(settings.db_path)
        if store.interrupted_at_open:
            log.warning("%d run(s) of a previous server were cut short; marked failed", store.interrupted_at_open)
        built = setup if setup is not None else await asyncio.to_thread(build_setup, settings)
        hub = Hub(SetupPart(built.config, built.config_source, built.config.calibrated, tuple(built.calibration),
                            built.calibration_source, model_uncertainty=built.model_uncertainty,
                            calibration_entry=built.calibration_entry, model_record=built.model_record),
                  camera_count=0 if isinstance(built.cameras, Unavailable) else built.cameras.count,
                  cameras_unavailable=None)
        motion = MotionService(hub, built.robot, rate_hz=settings.control_rate_hz,
                               max_joint_speed=settings.max_joint_speed, path_step=settings.path_check_step,
                               stream_joint_speed=settings.stream_joint_speed)
        hub.publish(motion.initial_part())
        force_stream = ForceStream(hub, built.config, _servo_calibration(settings),
                                   control_rate_hz=settings.control_rate_hz)
        motion.on_reading.append(force_stream.on_reading)
        teleop_service = TeleopService(hub, motion, force_stream)
        hub.publish(teleop_service.initial_part())
        previews = PreviewService(hub, built.cameras, rate_hz=settings.camera_rate_hz,
                                  preview_width=settings.preview_width)
        hub.set_cameras_unavailable(previews.unavailable)
        runs = RunService(hub, store, previews, motion=motion, force=force_stream,
                          estimators_unavailable=built.estimators_unavailable, fit_process=settings.fit_process)
        hub.publish(runs.initial_part())
        recorder = RecorderService(hub, settings.recordings_dir, motion=motion, previews=previews, force=force_stream,
                                   truth=built.truth, live=_live_sink(settings), replay=built.replay is not None)
        # every reading at the control rate while a force stream client, a recording or a master wants them
        motion.full_rate_wanted = lambda: (force_stream.has_subscribers() or recorder.recording()
                                           or teleop_service.holds_master())
        for service in (motion, previews, runs):
            service.start()
        app.state.settings = settings
        app.state.store = store
        app.state.hub = hub
        app.state.motion = motion
        app.state.previews = previews
        app.state.runs = runs
        app.state.force = force_stream
        app.state.tare_map = tare_maps.load(settings.data_dir)  # the map a survey left, if any
        if app.state.tare_map is not None:
            force_stream.set_tare_map(app.state.tare_map.map)
        app.state.teleop = teleop_service
        app.state.recorder = recorder
        app.state.calibration = CalibrationService(hub, previews, settings.saved_calibration_path,
                                                   settings.saved_uncertainty_path)
        app.state.calibration_sessions = CalibrationSessions.build(
            hub, motion, previews, app.state.calibration, settings, board_holder=built.board_holder,
            estimators_unavailable=built.estimators_unavailable)
        app.state.setup_description = built.description
        app.state.replay = built.replay
        replay_watch = None
        if built.replay is not None:  # new previews whenever the replay's clock reaches other frames
            import threading

            replay_watch = threading.Event()
            threading.Thread(target=built.replay.watch, args=(previews.refresh, replay_watch),
                             name="trirod-replay", daemon=True).start()
        app.state.shutdown = asyncio.Event()
        app.state.viser_port = None
        app.state.view_running = False
        server = scene = None
        if settings.enable_scene:
            server, scene = await asyncio.to_thread(_start_scene, settings, hub)
            app.state.viser_port = server.get_port()
            app.state.view_running = True
        app.state.scene = scene
        _freeze_startup_objects()
        try:
            yield
        finally:
            app.state.shutdown.set()
            if replay_watch is not None:
                replay_watch.set()
            if scene is not None:
                scene.close()
            if server is not None:
                await asyncio.to_thread(server.stop)
            await proxy.aclose()  # type: ignore[attr-defined]
            await asyncio.to_thread(recorder.close)  # the file in progress is finished
            await asyncio.to_thread(app.state.calibration_sessions.close)
            await asyncio.to_thread(runs.close)
            await asyncio.to_thread(previews.close)
            teleop_service.close()
            await asyncio.to_thread(motion.close)
            hub.close()
            store.close()
            sys.setswitchinterval(previous_switch)
            gc.unfreeze()  # what the start kept is collectable again (a test process starts many apps)
            app.state.started = False

    # the Swagger UI at /docs is served from the package's own copy (fastapi-offline): the
    # lab tablet may have no internet access, and FastAPI's default loads it from a CDN
    app = FastAPIOffline(
        title="TriRod dashboard API",
        version=package_version(),
        summary="Joints, state, estimations, cameras and calibration of a TriRod (SI units).",
        description="The WebSockets (the state, the force stream, the 3-D view) are described in AsyncAPI at "
                    "[/asyncapi.json](/asyncapi.json).",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.access = access = AccessRule.from_settings(settings)
    app.state.viser_port = None
    app.state.started = False
    app.state.replay = None
    app.state.tare_map = None
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=list(settings.cors_origins),
            allow_methods=["GET", "PUT", "POST", "DELETE"],
            allow_headers=["Authorization", "Content-Type"],
        )
    app.add_middleware(BodyLimit, max_bytes=MAX_BODY_BYTES)
    app.add_middleware(AccessGuard, rule=access)  # outermost: nothing runs for a refused request
    _publish_what_is_enforced(app, settings)
    _install_error_handlers(app)
    for module in (health, state, joints, platform, estimations, cameras, calibration, stop, simulation, force):
        app.include_router(module.router)
    for module in (camera_calibration, model_calibration, recordings, replay, asyncapi, teleop, tare_map):
        app.include_router(module.router)
    app.include_router(proxy)

    @app.get("/", include_in_schema=False)
    async def page() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-cache"})

    # the page's files under /static only: a mount at / would answer every path (405 "GET, HEAD"
    # for OPTIONS on an API route, a static 404 for a mistyped one)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    return app


def _install_error_handlers(app: FastAPI) -> None:
    """Every error answer has the one body of :class:`app.contracts.commands.ErrorPublic`."""

    @app.exception_handler(InvalidRequest)
    async def _invalid(_request: Request, exc: InvalidRequest) -> JSONResponse:
        return JSONResponse({"detail": str(exc), "errors": []}, status_code=422)

    @app.exception_handler(TriRodError)
    async def _trirod(_request: Request, exc: TriRodError) -> JSONResponse:
        return JSONResponse({"detail": str(exc), "errors": []}, status_code=409)

    @app.exception_handler(RequestValidationError)
    async def _validation(_request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [{"loc": [p if isinstance(p, (str, int)) else str(p) for p in e.get("loc", ())],
                   "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))} for e in exc.errors()]
        reason = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in errors) or "invalid request"
        return JSONResponse({"detail": reason, "errors": errors}, status_code=422)

    @app.exception_handler(Exception)
    async def _bug(request: Request, exc: Exception) -> JSONResponse:
        log.error("%s %s failed", request.method, request.url.path, exc_info=exc)
        return JSONResponse({"detail": f"internal error: {type(exc).__name__}: {exc}", "errors": []}, status_code=500)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        extra = {}
        if isinstance(exc.detail, dict) and isinstance(exc.detail.get("detail"), str):  # a refusal naming a point
            extra = {"nearest_m": exc.detail["nearest_m"]} if "nearest_m" in exc.detail else {}
            detail = exc.detail["detail"]
        else:
            detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        headers = dict(exc.headers or {})
        if exc.status_code == 400:  # a body FastAPI could not parse (not JSON, not UTF-8): invalid input
            return JSONResponse({"detail": f"the request body is not valid JSON ({detail})", "errors": []},
                                status_code=422)
        if exc.status_code == 405:  # every method of the path (Starlette names the first route's only)
            headers["Allow"] = ", ".join(_allowed_methods(request))
        return JSONResponse({"detail": detail, "errors": [], **extra}, status_code=exc.status_code, headers=headers)


def _publish_what_is_enforced(app: FastAPI, settings: Settings) -> None:
    """The OpenAPI names the bearer token exactly where the access guard checks it: on
    loopback without a token nowhere; with a token on every state-changing operation, and on
    the reads too unless anonymous reads are allowed."""
    build = app.openapi
    rule: AccessRule = app.state.access

    def openapi() -> dict:
        if app.openapi_schema is not None:
            return app.openapi_schema
        spec = build()
        schemes = spec.setdefault("components", {}).setdefault("securitySchemes", {})
        for path, ops in spec.get("paths", {}).items():
            for method, op in ops.items():
                responses = op.setdefault("responses", {})
                if rule.needs_token(path, changes_state=method.upper() not in SAFE_METHODS):
                    op["security"] = [{"HTTPBearer": []}]
                    responses.setdefault("401", {"description": "the token is missing or wrong",
                                                 "content": {"application/json": {
                                                     "schema": {"$ref": "#/components/schemas/ErrorPublic"}}}})
                else:
                    op.pop("security", None)
                    responses.pop("401", None)
        if not settings.auth_required:
            schemes.pop("HTTPBearer", None)
        if not schemes:
            spec["components"].pop("securitySchemes", None)
        app.openapi_schema = spec
        return spec

    app.openapi = openapi  # type: ignore[method-assign]


def _allowed_methods(request: Request) -> list[str]:
    """The methods the published API has for the request's path (from the OpenAPI paths)."""
    from starlette.routing import compile_path

    paths = request.app.openapi()["paths"]
    path = request.url.path
    if path in paths:  # a fixed path wins over a template that also matches it (/api/estimations/methods)
        return sorted(m.upper() for m in paths[path])
    methods: set[str] = set()
    for template, ops in paths.items():
        regex, _, _ = compile_path(template)
        if regex.match(path):
            methods |= {m.upper() for m in ops}
    return sorted(methods)


def _freeze_startup_objects() -> None:
    """Keep the objects the start made (the libraries, the services, the tables) out of every
    later full garbage collection: with numpy, scipy, numba, viser and FastAPI loaded one took 0.1
    to 0.17 s, every thread stopped meanwhile (the control loop, the teleoperation link, the
    cameras). What is made from now on is collected as before."""
    gc.collect()
    gc.freeze()
    log.info("%d objects of the start kept out of garbage collection", gc.get_freeze_count())


def _servo_calibration(settings: Settings):
    """The servos' calibration (``trirod calibrate servos``), else the datasheet's constants."""
    from model.servo.calibration import load_servo_calibration

    return None if settings.servo_calibration_file is None else load_servo_calibration(settings.servo_calibration_file)


def _live_sink(settings: Settings):
    """Foxglove's live WebSocket on loopback (``--foxglove-port``), else None."""
    if settings.foxglove_port is None:
        return None
    from app.recording.live import FoxgloveLive

    return FoxgloveLive(settings.foxglove_port)


def _start_scene(settings: Settings, hub: Hub):
    import viser

    from .scene import SceneView

    server = viser.ViserServer(host="127.0.0.1", port=settings.viser_port, verbose=False)
    scene = SceneView(server, hub)
    scene.start()
    return server, scene
