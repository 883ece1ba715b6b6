#!/usr/bin/env python3
"""Minimal master of TriRod's teleoperation channel (``WS /api/teleop``, docs/teleop.md).

    python docs/teleop_client.py                                     # ws://127.0.0.1:8080/api/teleop
    python docs/teleop_client.py ws://robot.lab:8080/api/teleop --token "$TRIROD_TOKEN"
    python docs/teleop_client.py --amplitude-mm 5 --duration 6 --json

A stand-in for a haptic device's driver: it takes control, moves a virtual handle on a 1 Hz
sinusoid along x at ``--rate`` samples a second, renders the force it gets back through the
passivity observer and controller of Hannaford & Ryu (2002) at its own rate (the handle's
damper must act on a velocity known now, so the master runs it), reports the work of that
force with every sample, fades the force out itself when the server falls silent, releases
control and prints the round trip (sample sent -> the force message of the control period that
sent its servo goal) and what it rendered. A real driver replaces ``handle_position`` and
``render`` with its device's.

Needs the ``websockets`` package (``pip install websockets``); nothing of TriRod.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import threading
import time

SILENT_S = 0.1  # no force message for this long: fade the force out (the link is gone)
FADE_S = 0.2
ALPHA_MAX = 100.0  # N s/m, the largest damping: below your device's handle mass / period (0.15 kg at 1 kHz: 150)
MIN_SPEED = 1e-4  # m/s


def handle_position(t: float, amplitude: float) -> list[float]:
    """The device's handle [m], its own frame (here: a 1 Hz sinusoid along x, eased in)."""
    return [amplitude * min(1.0, t) * math.sin(2 * math.pi * t), 0.0, 0.0]


def render(force: list[float]) -> None:
    """Send ``force`` [N] to the device's motors (here: nothing)."""


def held_work(force: list[float], dx: list[float]) -> float:
    """The work [J] of a force held over one period while the handle moved by dx: F . dx (the
    channel's one energy, model.teleop.held_work; the server sums what you report)."""
    return sum(f * d for f, d in zip(force, dx))


class Passivity:
    """Hannaford & Ryu's one-port observer and series damper on the held force's work, one step
    per sample (model.teleop.passivity_step)."""

    def __init__(self) -> None:
        self.energy = 0.0  # J the operator put into the channel
        self.minimum = 0.0

    def step(self, applied: list[float], dx: list[float], dt: float, desired: list[float]) -> list[float]:
        self.energy -= held_work(applied, dx)  # the work the force held over the last period did on the handle
        self.minimum = min(self.minimum, self.energy)
        d2 = sum(c * c for c in dx)
        if dt <= 0 or d2 <= (MIN_SPEED * dt) ** 2:
            return list(desired)
        predicted = self.energy - held_work(desired, dx)  # after the next period if it moves as the last
        if predicted >= 0:
            return list(desired)
        alpha = min(ALPHA_MAX, -predicted * dt / d2)  # the damper's held work over dx: the deficit
        return [f - alpha * d / dt for f, d in zip(desired, dx)]


def _pct(xs: list[float], p: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(round(p / 100 * (len(s) - 1))))]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("url", nargs="?", default="ws://127.0.0.1:8080/api/teleop")
    p.add_argument("--token", help="the server's token (needed off loopback), sent as Authorization: Bearer")
    p.add_argument("--rate", type=float, default=1000.0, help="samples a second (up to 1000)")
    p.add_argument("--duration", type=float, default=5.0, help="seconds of motion")
    p.add_argument("--amplitude-mm", type=float, default=5.0, help="the sinusoid's amplitude [mm]")
    p.add_argument("--scale", type=float, default=1.0, help="sphere metres per handle metre")
    p.add_argument("--take-over", action="store_true", help="take control even if another session holds it")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    args = p.parse_args(argv)
    try:
        from websockets.sync.client import connect
    except ImportError:
        print("teleop_client: needs the websockets package (pip install websockets)", file=sys.stderr)
        return 1
    headers = {"Authorization": f"Bearer {args.token}"} if args.token else None
    desired = [0.0, 0.0, 0.0]  # the server's force to render [N]
    last_force_at = [time.monotonic()]
    rtt: list[float] = []
    states: dict[str, int] = {}
    targets: list[list[float]] = []  # the sphere's target of the engaged periods [m]
    limited: list[str] = []  # why the target was not where the handle maps it, when it was not
    status: list[dict] = []
    errors: list[str] = []
    got_status = threading.Event()

    def receive(ws) -> None:
        try:
            for raw in ws:
                m = json.loads(raw)
                if m["type"] == "force":
                    desired[:] = m["force_n"]
                    last_force_at[0] = time.monotonic()
                    states[m["state"]] = states.get(m["state"], 0) + 1
                    if m["state"] == "engaged" and m["echo"] is not None:
                        rtt.append(time.monotonic() - m["echo"]["t"])  # same clock: our own
                        if m["target_m"] is not None:
                            targets.append(m["target_m"])
                        if m["limited"]:
                            limited[:] = [m["limited"]]
                elif m["type"] == "status":
                    status.append(m)
                    got_status.set()
                elif m["type"] == "error":
                    errors.append(m["detail"])
                    got_status.set()
        except Exception:  # noqa: BLE001 - the socket closed
            pass

    try:
        with connect(args.url, additional_headers=headers, open_timeout=5, compression=None, max_size=2**20) as ws:
            threading.Thread(target=receive, args=(ws,), daemon=True).start()
            ws.send(json.dumps({"type": "hello", "name": "teleop_client.py", "mapping": {"scale": args.scale}}))
            ws.send(json.dumps({"type": "take", "take_over": args.take_over}))
            deadline = time.monotonic() + 5.0
            while not any(s["you_hold_control"] for s in status):
                got_status.wait(0.2)
                got_status.clear()
                if errors or time.monotonic() > deadline:
                    print(f"teleop_client: {errors[-1] if errors else 'no answer to take'}", file=sys.stderr)
                    return 2
            po = Passivity()
            applied, x_prev, t_prev = [0.0, 0.0, 0.0], None, None
            gain, seq = 0.0, 0
            t0 = time.monotonic()
            period = 1.0 / min(args.rate, 1000.0)
            next_t = t0
            while (now := time.monotonic()) - t0 < args.duration:
                x = handle_position(now - t0, args.amplitude_mm * 1e-3)
                dt = 0.0 if t_prev is None else now - t_prev
                dx = [0.0, 0.0, 0.0] if x_prev is None else [a - b for a, b in zip(x, x_prev)]
                work = held_work(applied, dx)
                # the link's side of the rule: a silent server fades the force out here
                gain = max(0.0, gain - dt / FADE_S) if now - last_force_at[0] > SILENT_S else min(1.0, gain + dt / FADE_S)
                applied = po.step(applied, dx, dt, [gain * f for f in desired])
                render(applied)
                seq += 1
                msg = {"type": "sample", "seq": seq, "t": now, "position_m": x, "enable": True, "work_j": work}
                if rtt:
                    msg["rtt_s"] = rtt[-1]
                ws.send(json.dumps(msg))
                x_prev, t_prev = x, now
                next_t += period
                time.sleep(max(0.0, next_t - time.monotonic()))
            ws.send(json.dumps({"type": "release"}))
            time.sleep(0.2)
    except OSError as exc:
        print(f"teleop_client: cannot connect to {args.url}: {exc}", file=sys.stderr)
        return 1
    except Exception as exc:  # noqa: BLE001 - a refused handshake (401/403), a closed channel
        print(f"teleop_client: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    travel = (max(t[0] for t in targets) - min(t[0] for t in targets)) if targets else 0.0
    summary = {"samples": seq, "force_messages": sum(states.values()), "states": states,
               "target_travel_x_mm": 1e3 * travel, "last_limited": limited[0] if limited else "",
               "rtt_ms": {"p50": 1e3 * statistics.median(rtt), "p95": 1e3 * _pct(rtt, 95)} if rtt else None,
               "energy_min_j": po.minimum, "errors": errors}
    if args.json:
        print(json.dumps(summary))
    else:
        r = summary["rtt_ms"]
        print(f"{seq} samples, {summary['force_messages']} force messages {states}; round trip "
              + (f"p50 {r['p50']:.1f} ms, p95 {r['p95']:.1f} ms" if r else "-")
              + f"; passivity energy min {po.minimum * 1e3:.3f} mJ; the sphere's target travelled "
              f"{summary['target_travel_x_mm']:.2f} mm in x", file=sys.stderr)
        if summary["last_limited"]:
            print(f"limited: {summary['last_limited']}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
