"""``trirod record``: record an experiment on a running dashboard and download its MCAP file.

The client starts a recording through the API (``POST /api/recordings``), shows its elapsed
time and size until it ends (its duration, its size limit, or Ctrl-C, which stops it), then
downloads the finished file. Why not stream it: the server writes the file next to the robot
whatever the network does (a dropped connection loses nothing), and only a finished file has
MCAP's summary (the indexes Foxglove seeks with); the download is that file, byte for byte.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from app.contracts.recordings import DEFAULT_JPEG_QUALITY
from model.errors import InvalidRequest, TriRodError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("record", help="record an experiment on a running dashboard (MCAP) and download it",
                       description="Start a recording through the dashboard's API, wait for it to end "
                                   "(--duration, --max-mb or Ctrl-C) and download the MCAP file.")
    p.add_argument("--url", default="http://127.0.0.1:8080", help="the dashboard (default http://127.0.0.1:8080)")
    p.add_argument("-o", "--output", required=True, help="MCAP file to write")
    p.add_argument("--duration", type=float, default=60.0, metavar="S", help="seconds to record (default 60)")
    p.add_argument("--max-mb", type=float, default=None, metavar="MB",
                   help="end before the file grows past this [MB] (default: the server's, 4 GiB)")
    p.add_argument("--encoding", choices=("jpeg", "png"), default="jpeg", help="camera frames (default jpeg)")
    p.add_argument("--jpeg-quality", type=int, default=None, help=f"JPEG quality 50..100 (default {DEFAULT_JPEG_QUALITY}: "
                        "offline estimates within about 0.06 to 0.08 sigma of the live ones; png: the same bit "
                        "for bit)")
    p.add_argument("--token", default=None, help="the server's token (or $TRIROD_TOKEN)")
    p.add_argument("--keep-on-server", action=argparse.BooleanOptionalAction, default=True,
                   help="keep the file in the server's data directory too (default); --no-keep-on-server removes "
                        "it after the download")
    p.set_defaults(func=_run)


class ApiClient:
    """The dashboard's REST API for the command-line clients: one error sentence for a failed call."""

    def __init__(self, url: str, token: str | None, *, client=None) -> None:
        """``client``: an ``httpx.Client`` to use instead of a new one (a test's app client)."""
        import httpx

        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.client = client if client is not None else httpx.Client(base_url=url.rstrip("/"), headers=headers,
                                                                      timeout=30.0)
        self.httpx = httpx

    def call(self, method: str, path: str, **kw):
        try:
            r = self.client.request(method, path, **kw)
        except self.httpx.HTTPError as exc:
            raise TriRodError(f"{self.client.base_url}: {exc}") from None
        if r.status_code >= 400:
            try:
                detail = r.json().get("detail", r.text)
            except ValueError:
                detail = r.text
            raise TriRodError(f"{method} {path}: HTTP {r.status_code}: {detail}")
        return r


def _run(args: argparse.Namespace) -> int:
    out = Path(args.output)
    if out.exists():
        raise InvalidRequest(f"-o: {out} exists")
    if not (args.duration > 0):
        raise InvalidRequest(f"--duration: must be > 0 [s], got {args.duration}")
    body: dict = {"duration_s": float(args.duration), "image_encoding": args.encoding}
    if args.max_mb is not None:
        body["max_bytes"] = int(args.max_mb * 1024 * 1024)
    if args.jpeg_quality is not None:
        body["jpeg_quality"] = int(args.jpeg_quality)
    api = ApiClient(args.url, args.token or os.environ.get("TRIROD_TOKEN"))
    rec = api.call("POST", "/api/recordings", json=body).json()
    rid = rec["id"]
    print(f"trirod record: recording {rid} on {args.url} ({args.duration:g} s at most; Ctrl-C stops it)",
          file=sys.stderr, flush=True)
    try:
        while rec["status"] == "recording":
            time.sleep(0.5)
            rec = api.call("GET", f"/api/recordings/{rid}").json()
            print(f"\r  {rec['elapsed_s']:6.1f} s  {rec['bytes'] / 1e6:8.1f} MB", end="", file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        rec = api.call("DELETE", f"/api/recordings/{rid}").json()
    print(file=sys.stderr)
    tmp = out.with_name(out.name + ".part")
    with api.client.stream("GET", f"/api/recordings/{rid}/file") as r:
        if r.status_code >= 400:
            raise TriRodError(f"downloading recording {rid}: HTTP {r.status_code}")
        with open(tmp, "wb") as fh:
            for chunk in r.iter_bytes(1 << 20):
                fh.write(chunk)
    tmp.replace(out)
    if not args.keep_on_server:
        api.call("DELETE", f"/api/recordings/{rid}")
    counts = rec.get("messages", {})
    frames = sum(v for k, v in counts.items() if k.startswith("/cameras/") and k.endswith("/image"))
    dropped = sum(rec.get("dropped", {}).values())
    print(f"wrote {out}: {rec['elapsed_s']:.1f} s, {out.stat().st_size / 1e6:.1f} MB, {frames} frames, "
          f"{counts.get('/servos', 0)} servo readings, {dropped} dropped ({rec['stop_reason']})")
    return 0
