#!/usr/bin/env python3
"""Example client of the TriRod force stream: prints the stream, its rate and its latency.

    python docs/force_stream_client.py                                   # ws://127.0.0.1:8080/api/force/ws
    python docs/force_stream_client.py ws://robot.lab:8080/api/force/ws --token "$TRIROD_TOKEN"
    python docs/force_stream_client.py --duration 10 --quiet --json      # a summary only, as JSON

Each message is one servo reading of the robot (the control rate, 100 Hz): the fused force
with its band, the force from the currents alone and the latest vision estimate (format and
JSON schema: docs/fusion.md). Latency is the receipt time minus the message's time of the servo
read: ``wall_time`` (Unix time; needs the two machines' clocks synchronised, e.g. by NTP or
PTP) or, with ``--clock monotonic`` on the robot's own machine, ``t`` (CLOCK_MONOTONIC is
shared by the processes of one machine).

Needs the ``websockets`` package (``pip install websockets``); nothing of TriRod.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time


def _pct(xs: list[float], p: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(round(p / 100 * (len(s) - 1))))]


def _fmt(band: dict | None) -> str:
    if band is None:
        return "         -          "
    f, sd = band["force_n"], band["sd_n"]
    return f"{f[2]:+7.3f} +-{sd[2]:5.3f}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("url", nargs="?", default="ws://127.0.0.1:8080/api/force/ws", help="stream URL")
    p.add_argument("--token", help="access token (needed off loopback); sent as an Authorization: Bearer header")
    p.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: until Ctrl-C)")
    p.add_argument("--clock", choices=("wall", "monotonic"), default="wall",
                   help="latency against wall_time (default) or against t (same machine only)")
    p.add_argument("--quiet", action="store_true", help="no line per message")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    args = p.parse_args(argv)
    try:
        from websockets.exceptions import ConnectionClosed, ConnectionClosedOK
        from websockets.sync.client import connect
    except ImportError:
        print("force_stream_client: needs the websockets package (pip install websockets)", file=sys.stderr)
        return 1
    now = time.time if args.clock == "wall" else time.monotonic
    key = "wall_time" if args.clock == "wall" else "t"
    headers = {"Authorization": f"Bearer {args.token}"} if args.token else None
    received: list[float] = []
    latency_ms: list[float] = []
    gaps = 0
    last_seq = None
    t_stop = time.monotonic() + args.duration if args.duration > 0 else float("inf")
    rc = 0
    try:
        with connect(args.url, additional_headers=headers, open_timeout=5,
                     max_size=2**20, compression=None) as ws:
            t_print = time.monotonic()
            while time.monotonic() < t_stop:
                try:
                    raw = ws.recv(timeout=max(0.05, min(1.0, t_stop - time.monotonic())))
                except TimeoutError:
                    continue
                except ConnectionClosed as exc:  # the server ended the stream
                    if not isinstance(exc, ConnectionClosedOK):
                        print(f"force_stream_client: stream closed: {exc}", file=sys.stderr)
                        rc = 1
                    break
                t_rx = now()
                msg = json.loads(raw)
                received.append(time.monotonic())
                if msg.get(key) is not None:
                    latency_ms.append(1e3 * (t_rx - float(msg[key])))
                seq = int(msg["seq"])
                gaps += 0 if last_seq is None or seq == last_seq + 1 else 1
                last_seq = seq
                if not args.quiet:
                    vis = msg["vision"]
                    cur = msg["currents"] if msg["currents"] and msg["currents"]["informative"] else None
                    fused = _fmt(msg["fused"]) if msg["information"]["force"] else "  no force information"
                    print(f"{seq:7d}  fz fused {fused}  currents {_fmt(cur)}  "
                          f"vision {_fmt(vis)}{'' if vis is None or vis['accepted'] else ' (not fused)'}  "
                          f"[{','.join(msg['sources'])}]  {latency_ms[-1] if latency_ms else float('nan'):5.1f} ms")
                if not args.quiet and time.monotonic() - t_print >= 1.0 and len(received) > 1:
                    recent = [t for t in received if t > received[-1] - 1.0]
                    print(f"# {len(recent)} messages in the last second", file=sys.stderr)
                    t_print = time.monotonic()
    except KeyboardInterrupt:
        pass
    except OSError as exc:
        print(f"force_stream_client: cannot connect to {args.url}: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:  # noqa: BLE001 - a refused handshake (401/403/404), a closed stream
        print(f"force_stream_client: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    n = len(received)
    summary = {
        "messages": n,
        "rate_hz": (n - 1) / (received[-1] - received[0]) if n > 1 and received[-1] > received[0] else 0.0,
        "latency_ms": ({"median": statistics.median(latency_ms), "p95": _pct(latency_ms, 95), "max": max(latency_ms)}
                       if latency_ms else None),
        "sequence_gaps": gaps,
        "clock": args.clock,
    }
    if args.json:
        print(json.dumps(summary))
    else:
        lat = summary["latency_ms"]
        print(f"{n} messages, {summary['rate_hz']:.1f} Hz, latency "
              + (f"median {lat['median']:.1f} ms, p95 {lat['p95']:.1f} ms, max {lat['max']:.1f} ms" if lat else "-")
              + f", {gaps} sequence gaps", file=sys.stderr)
    return rc


if __name__ == "__main__":
    sys.exit(main())
