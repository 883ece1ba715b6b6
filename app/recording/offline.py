"""The estimation run again over a recording's frames, offline (``trirod estimate --recording``).

Every capture of the file goes through the estimator as it went live: each live tracking run's
captures by a tracker of its own (a :class:`model.estimation.JointTracker` started at the
run's first servo joints, each frame's fit from the joints the servos read during its exposure,
recorded with the frames; tared forces by a :class:`model.estimation.ForceTracker` on the
unloaded reference the file holds, its frames estimated again first from the joints its live
estimate started at), a single estimate's capture by a single estimate, and the captures no
live run estimated by one more tracker. The
next frame set is decoded in another thread while the estimator works (both release the GIL).
A twin's recording holds the truth of each capture: :func:`score` compares.
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.contracts.estimates import Estimate
from model.errors import InvalidRequest

from . import reader as R
from . import topics as T


@dataclass(frozen=True, eq=False)
class OfflineEstimate:
    """One capture estimated again."""

    capture: int
    time: float
    """Unix time of its frames [s]."""
    estimate: Estimate
    truth: dict | None
    decode_s: float


def _references(path, cameras, config, method, options) -> list[tuple[float, Any, dict]]:
    """(time, joints estimate, record) of every unloaded reference in the file, oldest first."""
    from model.estimation import estimate_joints

    names = [c.name for c in cameras]
    out = []
    for fs in R.frame_sets(path, reference=True):
        if not fs.record.get("cameras"):
            continue
        est = estimate_joints(fs.images(names), cameras, config, q0=np.asarray(fs.record["q_at_capture_rad"]),
                              method=fs.record.get("method") or method, options=options)
        out.append((fs.time, est, fs.record))
    return out


@dataclass(eq=False)
class _LiveRun:
    """A live estimation run as the file holds it: its estimates' capture times and whether it
    tracked (one tracker for the whole run, as live)."""

    tracked: bool
    first: float
    last: float
    tracker: Any = None


def _live_runs(path, kind: str) -> tuple[dict[float, str], dict[str, _LiveRun]]:
    """(capture time -> run id of its live estimate, run id -> the run) of ``kind``'s estimates."""
    by_capture: dict[float, str] = {}
    runs: dict[str, _LiveRun] = {}
    for _, doc in R.read_json(path, [T.estimate_topic(kind)])[T.estimate_topic(kind)]:
        run_id, t = doc.get("run_id"), doc.get("captured_at")
        if run_id is None or t is None:
            continue
        by_capture[round(float(t), 6)] = run_id
        run = runs.get(run_id)
        if run is None:
            runs[run_id] = _LiveRun(doc.get("tracking") is not None, float(t), float(t))
        else:
            run.first, run.last = min(run.first, float(t)), max(run.last, float(t))
    return by_capture, runs


def _spanning(runs: dict[str, _LiveRun], t: float) -> _LiveRun | None:
    """The tracked live run whose estimates span ``t`` (a capture it skipped while busy)."""
    for run in runs.values():
        if run.tracked and run.first - 1e-6 <= t <= run.last + 1e-6:
            return run
    return None


def reestimate(path: str | Path, kind: str, *, method: str, cameras, config, options=None, z_only: bool = False,
               progress: Callable[[int], None] | None = None) -> Iterator[OfflineEstimate]:
    """The estimates of every capture of ``path`` in order (``kind`` 'joints' or 'force').

    The file's live runs are followed as they went: a capture a tracking run estimated is
    estimated again by that run's own tracker (started at the run's first capture), a capture
    of a single estimate by a single estimate, a capture a tracking run skipped while busy from
    that run's state without entering its history (so the run's later frames start where they
    started live), and the captures outside every run by one tracker of their own. A tracker's
    state (its last estimate, its blur, its servo offset) shapes each next fit to a few hundredths
    of a sigma, so the same history is what makes the offline estimates the live ones."""
    from model.estimation import ForceTracker, JointTracker, estimate_force, estimate_joints

    names = [c.name for c in cameras]
    refs = _references(path, cameras, config, method, options) if kind == "force" else []
    if kind == "force" and not refs:
        raise InvalidRequest(f"{path}: no unloaded reference with its frames ({T.REFERENCE}): a tared force is "
                             "measured against one (set it while recording, or before)")
    by_capture, runs = _live_runs(path, kind)
    sets = R.frame_sets(path)
    pool = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="trirod-decode")

    def decoded(fs: R.FrameSet):
        t0 = time.perf_counter()
        return fs, fs.images(names), time.perf_counter() - t0

    def next_job():
        fs = next(sets, None)
        return None if fs is None else pool.submit(decoded, fs)

    def joint_tracker(q_measured):
        return JointTracker(cameras, config, q0=q_measured, method=method, options=options)

    def force_tracker(ref):
        return ForceTracker(cameras, config, ref[1], method=method, z_only=z_only, options=options)

    outside = _LiveRun(True, -np.inf, np.inf)  # the captures no live run estimated
    try:
        job = next_job()
        n = 0
        while job is not None:
            fs, images, decode_s = job.result()
            job = next_job()  # the next set decodes while this one is fitted
            raw = fs.record.get("q_measured_rad")
            q_measured = None if raw is None else np.asarray(raw, dtype=float)
            context = {"captured_at": fs.time}
            run_id = by_capture.get(round(fs.time, 6))
            run = runs[run_id] if run_id is not None else _spanning(runs, fs.time)
            joined = run is not None and run_id is not None  # this capture is part of the run's history
            run = run if run is not None else outside
            if kind == "joints":
                if not run.tracked:
                    est = estimate_joints(images, cameras, config, q0=q_measured, method=method, options=options)
                else:
                    if run.tracker is None:
                        run.tracker = joint_tracker(q_measured)
                    tracker = run.tracker if (joined or run is outside) else run.tracker.fork()
                    est = tracker.update(images, measured=q_measured)
                record = Estimate.from_joints(est, **context)
            else:
                ref = _latest(refs, fs.time)
                if ref is None:
                    continue  # frames before the first reference: nothing to tare them on
                if not run.tracked:
                    est = estimate_force(images, cameras, config, ref[1].q, method=method, z_only=z_only,
                                         reference=ref[1], options=options)
                else:
                    if run.tracker is None or run.tracker.reference is not ref[1]:
                        run.tracker = force_tracker(ref)
                    tracker = run.tracker if (joined or run is outside) else run.tracker.fork()
                    est = tracker.update(images)
                record = Estimate.from_force(est, z_only=z_only, reference_run_id=ref[2]["run_id"], **context)
            yield OfflineEstimate(int(fs.record["capture"]), fs.time, record, fs.truth, decode_s)
            n += 1
            if progress is not None:
                progress(n)
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


def _latest(refs, t: float):
    best = None
    for ref in refs:
        if ref[0] <= t + 1e-6:
            best = ref
    return best


def score(results: list[OfflineEstimate], kind: str) -> dict[str, Any]:
    """Errors against a twin recording's truth (None without truth)."""
    rows = [r for r in results if r.truth is not None]
    if not rows:
        return {"with_truth": 0}
    if kind == "joints":
        err = np.array([np.degrees(np.abs(np.asarray(r.estimate.q_rad) - np.asarray(r.truth["q_rad"]))) for r in rows])
        return {"with_truth": len(rows), "mean_abs_deg": float(err.mean()), "max_abs_deg": float(err.max()),
                "mean_abs_deg_per_joint": err.mean(axis=0).tolist(),
                "reliable_share": float(np.mean([r.estimate.reliable for r in rows]))}
    # a tared force measures the load hung since the reference: the truth's force minus the reference's
    err = np.array([np.abs(np.asarray(r.estimate.force_n) - np.asarray(r.truth["force_n"])) for r in rows])
    return {"with_truth": len(rows), "mean_abs_n": float(err.mean()), "max_abs_n": float(err.max()),
            "mean_abs_fz_n": float(err[:, 2].mean()),
            "reliable_share": float(np.mean([r.estimate.reliable for r in rows]))}


CSV_FIELDS = ("capture", "time", "reliable", "q1_deg", "q2_deg", "q3_deg", "q1_std_deg", "q2_std_deg", "q3_std_deg",
              "fx_n", "fy_n", "fz_n", "fx_std_n", "fy_std_n", "fz_std_n", "rms_px", "time_s",
              "true_q1_deg", "true_q2_deg", "true_q3_deg", "true_fx_n", "true_fy_n", "true_fz_n")


def _row(r: OfflineEstimate) -> list[Any]:
    e = r.estimate
    three = lambda v: list(v) if v is not None else [""] * 3  # noqa: E731
    tq = np.degrees(r.truth["q_rad"]).tolist() if r.truth else [""] * 3
    tf = list(r.truth["force_n"]) if r.truth else [""] * 3
    return [r.capture, f"{r.time:.6f}", int(e.reliable), *three(e.q_deg), *three(e.q_std_deg), *three(e.force_n),
            *three(e.force_std_n), "" if e.rms_px is None else e.rms_px, e.time_s, *tq, *tf]


class Output:
    """Where the estimates go: CSV (one row per capture) or MCAP (``/estimates/<kind>``)."""

    def __init__(self, path: str | Path, kind: str) -> None:
        self.path = Path(path)
        self.kind = kind
        if self.path.exists():
            raise InvalidRequest(f"-o: {self.path} exists")
        if self.path.suffix.lower() == ".csv":
            self._fh = open(self.path, "x", newline="", encoding="utf-8")
            self._csv = csv.writer(self._fh)
            self._csv.writerow(CSV_FIELDS)
            self._mcap = None
        elif self.path.suffix.lower() == ".mcap":
            from .container import McapFile

            self._mcap = McapFile(self.path)
            self._csv = None
        else:
            raise InvalidRequest(f"-o: {self.path}: expected a .csv or .mcap file")

    def add(self, r: OfflineEstimate) -> None:
        if self._csv is not None:
            self._csv.writerow(_row(r))
        else:
            t = int(round(r.time * 1e9))
            self._mcap.write(T.estimate_topic(self.kind), t, r.estimate.model_dump_json().encode())
            if r.truth is not None:
                self._mcap.write(T.TRUTH, t, T.json_bytes(r.truth))

    def close(self) -> None:
        if self._csv is not None:
            self._fh.close()
        else:
            self._mcap.close()

