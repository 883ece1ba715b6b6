"""``trirod serve``: the dashboard, REST API and 3-D view on one port (uvicorn).

Without arguments: the simulated robot and the twin's cameras, data in the default data
directory (printed at start), http://127.0.0.1:8080.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from app.dashboard.settings import DEFAULT_HOST, DEFAULT_PORT, Settings, is_loopback


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve",
        help="run the dashboard and REST API (simulated robot unless --serial-port)",
        description="Dashboard page, REST API (/docs) and 3-D view (/viser/) on one port.",
    )
    p.add_argument("--host", default=None, help=f"address to bind (default {DEFAULT_HOST}; others need a token)")
    p.add_argument("--port", type=int, default=None, help=f"port (default {DEFAULT_PORT})")
    p.add_argument("--data-dir", type=Path, default=None, help="run store and saved calibration (default: $TRIROD_DATA_DIR or ~/.local/share/trirod)")
    p.add_argument("--token", default=None, help="token for requests that move the robot or change state (or $TRIROD_TOKEN)")
    p.add_argument("--allowed-host", action="append", default=None, metavar="NAME",
                   help="a host name the server answers to besides its own names (repeatable; e.g. a lab DNS "
                        "name or a reverse proxy's): any other Host is refused against DNS rebinding")
    p.add_argument("--allow-anonymous-read", action="store_true", default=None,
                   help="with a token: let viewers without it read the state, cameras and 3-D view "
                        "(default: reads need the token too)")
    p.add_argument("--cors-origin", action="append", default=None, metavar="ORIGIN", help="allow this origin by CORS (repeatable; default: CORS off)")
    p.add_argument("--serial-port", default=None, help="servo bus of a real robot (e.g. /dev/ttyUSB0); default: simulated")
    p.add_argument("--camera", action="append", default=None, metavar="DEVICE", help="a real camera (repeatable, calibration order)")
    p.add_argument("--calibration", type=Path, default=None, help="camera calibration JSON")
    p.add_argument("--config", type=Path, default=None, help="robot configuration TOML (or a shipped name)")
    p.add_argument("--servo-calibration", type=Path, default=None,
                   help="servo calibration JSON (trirod calibrate servos) for the force from the currents")
    p.add_argument("--twin-seed", type=int, default=None, help="seed of the simulated twin (default 0)")
    p.add_argument("--twin-scene", choices=("clean", "lab"), default=None,
                   help="what the simulated cameras see: the clean twin (default) or a lab's room, light and optics")
    p.add_argument("--sim-force", type=float, nargs=3, default=None, metavar=("FX", "FY", "FZ"), help="force on the simulated sphere [N], e.g. 0 0 -0.3 for a 30.6 g mass")
    p.add_argument("--camera-rate", type=float, default=None, metavar="HZ", help="live camera previews per second at most (default 3)")
    p.add_argument("--viser-port", type=int, default=None, help="loopback port of viser behind the proxy (default: any free port)")
    p.add_argument("--foxglove-port", type=int, default=None, metavar="N",
                   help="also stream the recording's topics live to Foxglove on 127.0.0.1:N (foxglove-sdk; "
                        "default: off)")
    p.add_argument("--log-level", default="warning", choices=("debug", "info", "warning", "error"))
    p.set_defaults(func=_run)


def settings_from_args(args: argparse.Namespace) -> Settings:
    return Settings.from_env(
        host=args.host,
        port=args.port,
        data_dir=args.data_dir,
        token=args.token,
        cors_origins=tuple(args.cors_origin) if args.cors_origin else None,
        allowed_hosts=tuple(args.allowed_host) if args.allowed_host else None,
        anonymous_read=args.allow_anonymous_read,
        serial_port=args.serial_port,
        camera_devices=tuple(args.camera) if args.camera else None,
        calibration_file=args.calibration,
        config_file=args.config,
        servo_calibration_file=args.servo_calibration,
        twin_seed=args.twin_seed,
        twin_scene=args.twin_scene,
        sim_force=tuple(args.sim_force) if args.sim_force else None,
        viser_port=args.viser_port,
        camera_rate_hz=args.camera_rate,
        foxglove_port=args.foxglove_port,
    )


def _run(args: argparse.Namespace) -> int:
    from app.dashboard.setup import build_setup, check_store

    settings = settings_from_args(args)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    check_store(settings)
    setup = build_setup(settings)  # here, not in the server's start-up: a bad file or device is one line
    shown = "127.0.0.1" if settings.host in ("0.0.0.0", "::") else settings.host
    print(f"trirod serve: data directory {settings.data_dir}", flush=True)
    print(f"trirod serve: {'simulated robot' if settings.simulated else 'robot on ' + str(settings.serial_port)}", flush=True)
    print(f"trirod serve: dashboard http://{shown}:{settings.port}  (API docs /docs, 3-D view /viser/)", flush=True)
    if settings.foxglove_port is not None:
        print(f"trirod serve: Foxglove live ws://127.0.0.1:{settings.foxglove_port}", flush=True)
    if not is_loopback(settings.host):
        reads = "state-changing requests need the token" if settings.anonymous_read else \
            "every request but the page and /api/health needs the token"
        print(f"trirod serve: not on loopback: {reads}", flush=True)
    from app.dashboard.main import create_app  # the web stack only once the setup is good

    run_uvicorn(create_app(settings, setup=setup), settings, args.log_level)
    return 0


def run_uvicorn(app, settings: Settings, log_level: str) -> None:
    """Serve ``app`` until stopped (the dashboard's one port: page, API and the 3-D view)."""
    import uvicorn

    uvicorn.run(
        app,
        host=settings.host,
        port=settings.port,
        log_level=log_level,
        ws_max_size=64 * 1024 * 1024,
        ws_per_message_deflate=False,
        timeout_graceful_shutdown=3,
    )
    sys.stdout.flush()
