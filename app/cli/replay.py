"""``trirod replay FILE``: the dashboard served from a recording.

The servos and cameras are those of the recording, at their recorded times, on a clock the
page plays, pauses, seeks and speeds up (``/api/replay``); estimation runs work on the
replayed frames; nothing can command a robot (the motion routes answer 409). The run store
of a replay lives in a temporary data directory unless ``--data-dir`` says otherwise, so a
replay never touches the lab's saved calibration.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import tempfile
from pathlib import Path

from app.dashboard.settings import DEFAULT_HOST, DEFAULT_PORT, Settings


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="serve the dashboard from a recording (MCAP): nothing commands a robot",
                       description="The dashboard, its API and 3-D view on a recording's servos and frames.")
    p.add_argument("file", help="a recording (trirod record, POST /api/recordings)")
    p.add_argument("--host", default=None, help=f"address to bind (default {DEFAULT_HOST}; others need a token)")
    p.add_argument("--port", type=int, default=None, help=f"port (default {DEFAULT_PORT})")
    p.add_argument("--token", default=None, help="token (off loopback; or $TRIROD_TOKEN)")
    p.add_argument("--data-dir", type=Path, default=None,
                   help="keep the replay's estimation runs here (default: a temporary folder, removed at exit)")
    p.add_argument("--speed", type=float, default=1.0, help="replay speed (default 1)")
    p.add_argument("--paused", action="store_true", help="start paused at the beginning")
    p.add_argument("--log-level", default="warning", choices=("debug", "info", "warning", "error"))
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from app.dashboard.main import create_app
    from app.dashboard.replay import build_replay_setup

    from .serve import run_uvicorn

    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    setup = build_replay_setup(args.file)
    setup.replay.control(playing=not args.paused, speed=args.speed)
    temp = None if args.data_dir is not None else Path(tempfile.mkdtemp(prefix="trirod-replay-"))
    try:
        settings = Settings.from_env(host=args.host, port=args.port, token=args.token,
                                     data_dir=args.data_dir if temp is None else temp)
        shown = "127.0.0.1" if settings.host in ("0.0.0.0", "::") else settings.host
        print(f"trirod replay: {setup.description}", flush=True)
        print(f"trirod replay: dashboard http://{shown}:{settings.port}", flush=True)
        run_uvicorn(create_app(settings, setup=setup), settings, args.log_level)
    finally:
        if temp is not None:
            shutil.rmtree(temp, ignore_errors=True)
    return 0
