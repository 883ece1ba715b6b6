"""``trirod bench recording``: what recording costs tracking, and what the file holds.

Starts ``trirod serve`` (the simulated robot, two full-resolution twin cameras) as a subprocess
on a loopback port, then, in the same run:

1. a baseline: joint tracking at camera rate for ``T`` s without recording (the rate is the
   run's estimates over its duration, and the server's CPU seconds per estimate, its processes
   together: on a machine shared with other work the rate follows the others' load, the CPU
   an estimate costs much less so);
2. the same tracking with a recording of it (``POST /api/recordings``, JPEG): the tracking
   rate again (target >= 90 % of the baseline), then the file read with the mcap reader:
   every topic present, frame sets against the captures the run made and servo readings
   against the readings the control loop made (the force stream's counter, one a reading),
   both within 2 %, what the writer dropped;
3. a second baseline (the machine is shared: the mean of the two is the reference), then
   short segments without and with a recording alternated (4 x 15 s each), whose ratios the
   others' changing load disturbs less;
4. offline: every capture of the file estimated again (the server stopped, 2 cores): its rate
   against the recorded camera rate, and each estimate against the live one of the same
   frames, in units of the live estimate's sigma (target < 0.1);
5. a recording cut by ``kill -9`` of the server: how much of it reads back.

``T`` is 60 s (``--quick``: 10 s). Loopback only, bounded in time.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from .common import machine_info
from .serve import ServeProcess, free_port

INTERLEAVED = 4
SEGMENT_S = 15.0
"""Short segments without and with a recording, alternated: the others' load on a shared machine
changes over minutes, so neighbours see about the same."""
PORTS = range(8281, 8290)


def _track(server: ServeProcess, seconds: float) -> dict[str, Any]:
    """A tracking run of ``seconds``: its estimates per second over its own duration."""
    cpu0 = server.cpu_s()
    run = server.ok("POST", "/api/estimations", {"kind": "joints", "options": {"track": True,
                                                                                 "duration_s": seconds}})
    deadline = time.monotonic() + seconds + 120
    while True:
        r = server.ok("GET", f"/api/estimations/{run['id']}")
        if r["status"] in ("done", "failed", "cancelled"):
            break
        if time.monotonic() > deadline:
            raise RuntimeError("the tracking run did not end")
        time.sleep(0.5)
    if r["status"] != "done":
        raise RuntimeError(f"tracking run {r['id']} {r['status']}: {r['message']}")
    total = r["timings"]["total_s"]
    cpu = server.cpu_s() - cpu0
    return {"run_id": r["id"], "estimates": r["iterations"], "duration_s": total,
            "rate_hz": r["iterations"] / total, "fit_s_per_estimate": r["timings"]["fit_s"] / r["iterations"],
            "server_cpu_s": cpu, "server_cpu_s_per_estimate": cpu / r["iterations"],
            "load_average_1min_at_end": os.getloadavg()[0]}


def _read_file(path: Path, live_iterations: int) -> dict[str, Any]:
    from app.recording import reader as R
    from app.recording import topics as T

    info = R.summarize(path)
    docs = R.read_json(path, [T.SERVOS, T.FORCE, T.CAPTURES])
    servos = docs[T.SERVOS]
    seqs = [d["seq"] for _, d in docs[T.FORCE]]
    readings_made = seqs[-1] - seqs[0] + 1 if seqs else 0
    servo_in_span = sum(1 for t, _ in servos if docs[T.FORCE][0][0] <= t <= docs[T.FORCE][-1][0]) if seqs else 0
    ts = np.array([d["t_monotonic"] for _, d in servos])
    cap_t = np.array([d["time"] for _, d in docs[T.CAPTURES]])
    expected = [T.SERVOS, T.FORCE, T.CAPTURES, T.TRUTH, T.ESTIMATE_JOINTS, T.EVENTS, T.TF, T.SCENE,
                T.image_topic("left"), T.image_topic("right"), T.calibration_topic("left"),
                T.calibration_topic("right")]
    return {
        "bytes": path.stat().st_size, "complete": info.complete, "counts": dict(info.counts),
        "missing_topics": [t for t in expected if info.counts.get(t, 0) == 0],
        "frame_sets": info.counts.get(T.CAPTURES, 0),
        "captures_by_the_run": live_iterations,
        "frames_over_captures": info.counts.get(T.CAPTURES, 0) / max(live_iterations, 1),
        "camera_rate_hz_in_file": (len(cap_t) - 1) / float(cap_t[-1] - cap_t[0]) if len(cap_t) > 1 else None,
        "servo_readings": len(servos),
        "servo_rate_hz_in_file": (len(ts) - 1) / float(ts[-1] - ts[0]) if len(ts) > 1 else None,
        "readings_made_by_the_control_loop": readings_made,
        "servo_readings_over_readings_made": servo_in_span / max(readings_made, 1),
    }


def _offline(path: Path) -> dict[str, Any]:
    """Every capture estimated again; each compared with the live estimate of its frames."""
    from app.recording import reader as R
    from app.recording import topics as T
    from app.recording.offline import reestimate, score

    info = R.summarize(path)
    config, cams, _ = R.recording_setup(info)
    live = {round(d["captured_at"], 6): d for _, d in R.read_json(path, [T.ESTIMATE_JOINTS])[T.ESTIMATE_JOINTS]}
    t0 = time.perf_counter()
    results = list(reestimate(path, "joints", method="geom-lm", cameras=cams, config=config))
    elapsed = time.perf_counter() - t0
    sig = []
    for r in results:
        e = live.get(round(r.time, 6))
        if e is not None and e.get("q_std_deg"):
            sig.append(np.abs(np.subtract(r.estimate.q_deg, e["q_deg"])) / np.asarray(e["q_std_deg"]))
    sig = np.array(sig) if sig else np.zeros((0, 3))
    times = [r.time for r in results]
    return {"captures": len(results), "time_s": elapsed, "rate_hz": len(results) / elapsed,
            "recorded_camera_rate_hz": (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 else None,
            "decode_s_median": float(np.median([r.decode_s for r in results])) if results else None,
            "compared_with_live": int(len(sig)),
            "max_diff_sigma": float(sig.max()) if len(sig) else None,
            "median_diff_sigma": float(np.median(sig)) if len(sig) else None,
            "truth": score(results, "joints")}


def _killed(data: Path) -> dict[str, Any]:
    from app.recording import reader as R
    from app.recording import topics as T

    server = ServeProcess(data_dir=data, port=free_port(PORTS))
    try:
        rec = server.ok("POST", "/api/recordings", {"duration_s": 120.0})
        server.ok("POST", "/api/estimations", {"kind": "joints", "options": {"track": True}})
        deadline = time.monotonic() + 120
        while server.ok("GET", f"/api/recordings/{rec['id']}")["messages"].get(T.image_topic("left"), 0) < 20:
            if time.monotonic() > deadline:
                raise RuntimeError("no frames recorded")
            time.sleep(0.2)
        written = server.ok("GET", f"/api/recordings/{rec['id']}")
    finally:
        server.kill()
    path = data / "recordings" / rec["file"]
    info = R.Scan()
    sets = list(R.frame_sets(path, info=info))
    return {"bytes": path.stat().st_size, "complete": info.complete, "cut": info.cut,
            "frame_sets_read": len(sets), "frame_sets_written_before_the_kill": written["messages"].get(T.CAPTURES, 0),
            "servo_readings_read": info.counts.get(T.SERVOS, 0)}


def run(args) -> dict[str, Any]:
    quick = bool(getattr(args, "quick", False))
    seconds = 10.0 if quick else 60.0

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    out: dict[str, Any] = {"benchmark": "recording", "quick": quick, "seconds": seconds, "machine": machine_info(),
                           "load_average_at_start": list(os.getloadavg())}
    with tempfile.TemporaryDirectory(prefix="trirod-bench-rec-") as tmp:
        data = Path(tmp)
        server = ServeProcess(data_dir=data, port=free_port(PORTS))
        try:
            log("warming up (the estimators' table, the first tracked frames) ...")
            _track(server, 5.0)
            log(f"baseline: {seconds:g} s of tracking without recording ...")
            base1 = _track(server, seconds)
            log(f"  {base1['rate_hz']:.2f} estimates/s; now with a recording ...")
            rec = server.ok("POST", "/api/recordings", {"duration_s": seconds + 30.0})
            recorded = _track(server, seconds)
            final = server.ok("DELETE", f"/api/recordings/{rec['id']}")
            log(f"  {recorded['rate_hz']:.2f} estimates/s; a second baseline ...")
            base2 = _track(server, seconds)
            log(f"  {base2['rate_hz']:.2f} estimates/s")
            log(f"interleaved: {INTERLEAVED} x ({SEGMENT_S:g} s without, {SEGMENT_S:g} s with a recording) ...")
            pairs = []
            for _ in range(INTERLEAVED if not quick else 1):
                without = _track(server, SEGMENT_S)
                seg = server.ok("POST", "/api/recordings", {"duration_s": SEGMENT_S + 30.0})
                with_rec = _track(server, SEGMENT_S)
                server.ok("DELETE", f"/api/recordings/{seg['id']}")
                pairs.append((without["rate_hz"], with_rec["rate_hz"]))
                log(f"  {without['rate_hz']:.2f} / {with_rec['rate_hz']:.2f} estimates/s")
        finally:
            server.close()
        path = data / "recordings" / final["file"]
        baseline = 0.5 * (base1["rate_hz"] + base2["rate_hz"])
        cpu_base = 0.5 * (base1["server_cpu_s_per_estimate"] + base2["server_cpu_s_per_estimate"])
        out["tracking"] = {"baseline_1": base1, "recorded": recorded, "baseline_2": base2,
                           "baseline_rate_hz": baseline, "recorded_over_baseline": recorded["rate_hz"] / baseline,
                           # the work a recording adds to each estimate, much less sensitive to the other
                           # processes on a shared machine than the rate (the server's CPU per estimate)
                           "server_cpu_s_per_estimate_baseline": cpu_base,
                           "server_cpu_s_per_estimate_recorded": recorded["server_cpu_s_per_estimate"],
                           "cpu_bound_rate_ratio": cpu_base / recorded["server_cpu_s_per_estimate"]}
        ratios = [b / a for a, b in pairs]
        out["interleaved"] = {"segment_s": SEGMENT_S, "pairs_hz": pairs, "ratios": ratios,
                              "median_ratio": float(np.median(ratios)),
                              "ratio_of_sums": sum(b for _, b in pairs) / sum(a for a, _ in pairs)}
        out["recording"] = {"record": final, **_read_file(path, recorded["estimates"]),
                            "writer_cpu_s_per_s": final["writer_cpu_s"] / final["elapsed_s"],
                            "writer_cpu_s_per_estimate": final["writer_cpu_s"] / max(recorded["estimates"], 1)}
        log("offline re-estimation of the file ...")
        out["offline"] = _offline(path)
        log("a recording cut by kill -9 ...")
        out["killed"] = _killed(data)
    out["load_average_at_end"] = list(os.getloadavg())
    out["targets"] = {"recorded_over_baseline": 0.9, "interleaved_median_ratio": 0.9, "frames_over_captures": [0.98, 1.02],
                      "servo_readings_over_readings_made": [0.98, 1.02], "offline_rate_over_camera_rate": 1.0,
                      "max_diff_sigma": 0.1}
    log(json.dumps({"recorded_over_baseline": out["tracking"]["recorded_over_baseline"],
                    "interleaved_median_ratio": out["interleaved"]["median_ratio"],
                    "cpu_bound_rate_ratio": out["tracking"]["cpu_bound_rate_ratio"],
                    "frames_over_captures": out["recording"]["frames_over_captures"],
                    "servo_readings_over_readings_made": out["recording"]["servo_readings_over_readings_made"],
                    "offline_rate_hz": out["offline"]["rate_hz"],
                    "max_diff_sigma": out["offline"]["max_diff_sigma"]}))
    return out
