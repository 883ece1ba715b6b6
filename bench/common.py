"""Timing helpers shared by the benchmarks."""

from __future__ import annotations

import contextlib
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from collections.abc import Callable
from typing import Any


def machine_info() -> dict[str, Any]:
    """What the figures were measured on."""
    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
    }


def time_calls(fn: Callable[[], Any], *, repeats: int, warmup: int = 1) -> list[float]:
    """Wall-clock seconds of ``repeats`` calls of ``fn`` after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def summary(times: list[float]) -> dict[str, float]:
    """Median, p95, min and max of a list of durations, in seconds."""
    ordered = sorted(times)
    p95 = ordered[min(len(ordered) - 1, int(round(0.95 * (len(ordered) - 1))))]
    return {
        "median_s": statistics.median(ordered),
        "p95_s": p95,
        "min_s": ordered[0],
        "max_s": ordered[-1],
        "n": len(ordered),
    }


@contextlib.contextmanager
def local_dask_cluster(n_workers: int, *, port: int = 8790, timeout: float = 120.0):
    """A real ``dask scheduler`` and ``n_workers`` single-threaded ``dask worker`` processes on
    127.0.0.1 (scheduler at ``port``, its dashboard at ``port + 1``, workers from ``port + 2``);
    yields the scheduler address and stops the processes it started, by their ids."""
    exe = Path(sys.executable).with_name("dask")
    if not exe.exists():
        raise RuntimeError("the 'dask' command is missing: pip install 'trirod[dask]'")
    addr = f"tcp://127.0.0.1:{port}"
    procs: list[subprocess.Popen] = []
    log = tempfile.TemporaryFile()
    try:
        procs.append(subprocess.Popen([str(exe), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                       "--dashboard-address", f"127.0.0.1:{port + 1}"], stdout=log, stderr=log))
        for _ in range(n_workers):
            procs.append(subprocess.Popen(
                [str(exe), "worker", addr, "--host", "127.0.0.1", "--nthreads", "1", "--no-nanny",
                 "--no-dashboard", "--worker-port", f"{port + 2}:{port + 9}"], stdout=log, stderr=log))
        from distributed import Client

        with Client(addr, timeout=timeout) as client:
            client.wait_for_workers(n_workers, timeout=timeout)
        yield addr
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
        log.close()
