"""Running a sweep: chunks of the snake path in local processes, threads or on Dask,
with one checkpoint file per finished chunk so a killed sweep resumes where it stopped.

Each chunk is :func:`model.analysis.evaluate_path` on a fixed piece of the path, so the
result does not depend on the executor, the number of workers or the order of chunks.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import sys
from collections.abc import Callable
from concurrent.futures import (
    Executor,
    ProcessPoolExecutor,
    ThreadPoolExecutor,
    as_completed,
)
from pathlib import Path
from typing import Any

import numpy as np

from model import solve
from model.analysis import (
    JointGrid,
    SweepResult,
    SweepSpec,
    assemble,
    chunk_paths,
    evaluate_path,
)
from model.analysis.workspace import COLUMNS, RESULT_VERSION

Progress = Callable[[int, bool], None]
EXECUTORS = ("process", "thread", "serial", "dask")


def sweep_key(spec: SweepSpec, grid: JointGrid, chunk_size: int) -> str:
    """Identity of a sweep for its checkpoints (12 hex digits)."""
    text = repr((RESULT_VERSION, spec, grid.axes, chunk_size))
    return hashlib.sha256(text.encode()).hexdigest()[:12]


class Checkpoints:
    """Finished chunks of one sweep as ``chunk_NNNNN.npz`` in a directory keyed by the sweep."""

    def __init__(self, root: Path, spec: SweepSpec, grid: JointGrid, chunk_size: int, label: str = "sweep") -> None:
        self.key = sweep_key(spec, grid, chunk_size)
        self.dir = Path(root) / f"{label}-{self.key}"
        self.dir.mkdir(parents=True, exist_ok=True)
        manifest = self.dir / "manifest.json"
        if not manifest.exists():
            info = {"key": self.key, "label": label, "grid_shape": list(grid.shape), "chunk_size": chunk_size,
                    "force_n": list(spec.force), "moment_nm": list(spec.moment), "spec": repr(spec)}
            _atomic_write(manifest, json.dumps(info, indent=1).encode())

    def path(self, chunk: int) -> Path:
        return self.dir / f"chunk_{chunk:05d}.npz"

    def load(self, chunk: int, index: np.ndarray) -> dict[str, np.ndarray] | None:
        """The stored chunk, or None when absent or unreadable (a write cut short)."""
        p = self.path(chunk)
        if not p.exists():
            return None
        try:
            with np.load(p) as f:
                if not np.array_equal(f["index"], index):
                    return None
                return {k: f[k] for k in COLUMNS}
        except (OSError, ValueError, KeyError):
            return None

    def save(self, chunk: int, index: np.ndarray, cols: dict[str, np.ndarray]) -> None:
        import io

        buf = io.BytesIO()
        np.savez(buf, index=index, **cols)
        _atomic_write(self.path(chunk), buf.getvalue())


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _warm_up(spec: SweepSpec) -> None:
    """Compile/load the kernels and build the cold-start seed before forking workers."""
    solve(spec.config, np.full(3, spec.config.joint_min), options=spec.options)


def _local_executor(kind: str, workers: int) -> Executor:
    if kind == "thread":
        return ThreadPoolExecutor(max_workers=workers)
    ctx = multiprocessing.get_context("fork") if sys.platform.startswith("linux") else None
    return ProcessPoolExecutor(max_workers=workers, mp_context=ctx)


def run_sweep(
    spec: SweepSpec,
    grid: JointGrid,
    *,
    chunk_size: int = 128,
    executor: str = "process",
    workers: int | None = None,
    scheduler: str | None = None,
    client: Any = None,
    checkpoint_dir: str | Path | None = None,
    label: str = "sweep",
    progress: Progress | None = None,
) -> SweepResult:
    """Sweep ``grid`` under ``spec`` with all local cores (default), threads, serially, or on
    a Dask cluster (``scheduler`` address such as ``tcp://HOST:8786``, or a ``client``).

    With ``checkpoint_dir`` every finished chunk is stored at once and chunks already
    stored by an earlier (killed) run of the same sweep are reused.
    ``progress(n_points, restored)`` is called after each chunk.
    """
    return run_sweeps([(spec, label)], grid, chunk_size=chunk_size, executor=executor, workers=workers,
                      scheduler=scheduler, client=client, checkpoint_dir=checkpoint_dir, progress=progress)[0]


def run_sweeps(
    sweeps: list[tuple[SweepSpec, str]],
    grid: JointGrid,
    *,
    chunk_size: int = 128,
    executor: str = "process",
    workers: int | None = None,
    scheduler: str | None = None,
    client: Any = None,
    checkpoint_dir: str | Path | None = None,
    progress: Progress | None = None,
) -> list[SweepResult]:
    """Several sweeps ``(spec, label)`` of one grid at once: the chunks of all of them share one
    pool of workers (submitted in the order given: put the costliest first), so a light sweep
    fills the cores a heavy one leaves idle. Each result is the one :func:`run_sweep` gives."""
    if scheduler is not None or client is not None:
        executor = "dask"
    if executor not in EXECUTORS:
        raise ValueError(f"executor: expected one of {', '.join(EXECUTORS)}, got {executor!r}")
    chunks = chunk_paths(grid, chunk_size)
    points = grid.points()
    stores = [Checkpoints(Path(checkpoint_dir), spec, grid, chunk_size, label) if checkpoint_dir else None
              for spec, label in sweeps]
    parts: list[dict[int, tuple[np.ndarray, dict[str, np.ndarray]]]] = [{} for _ in sweeps]
    for k, store in enumerate(stores):
        if store is None:
            continue
        for c, idx in enumerate(chunks):
            cols = store.load(c, idx)
            if cols is not None:
                parts[k][c] = (idx, cols)
        if parts[k] and progress:
            progress(sum(len(p[0]) for p in parts[k].values()), True)
    todo = [(k, c) for k in range(len(sweeps)) for c in range(len(chunks)) if c not in parts[k]]

    def finish(task: tuple[int, int], cols: dict[str, np.ndarray]) -> None:
        k, c = task
        parts[k][c] = (chunks[c], cols)
        store = stores[k]
        if store is not None:
            store.save(c, chunks[c], cols)
        if progress:
            progress(len(chunks[c]), False)

    jobs = [((k, c), sweeps[k][0], points[chunks[c]]) for k, c in todo]
    if jobs:
        if executor == "dask":
            run_on_dask(evaluate_path, [(task, (spec, path)) for task, spec, path in jobs], finish, scheduler, client)
        elif executor == "serial" or (workers == 1 and executor == "process"):
            for task, spec, path in jobs:
                finish(task, evaluate_path(spec, path))
        else:
            n = workers or os.cpu_count() or 1
            if executor == "process":
                for spec, _ in sweeps:
                    _warm_up(spec)
            pool = _local_executor(executor, n)
            try:
                futures = {pool.submit(evaluate_path, spec, path): task for task, spec, path in jobs}
                for fut in as_completed(futures):
                    finish(futures[fut], fut.result())
            finally:
                pool.shutdown(wait=True, cancel_futures=True)
    return [assemble(spec, grid, chunk_size, [parts[k][c] for c in sorted(parts[k])])
            for k, (spec, _) in enumerate(sweeps)]


def run_on_dask(fn: Callable[..., Any], jobs: list[tuple[Any, tuple]], finish: Callable[[Any, Any], None],
                scheduler: str | None, client: Any) -> None:
    """``fn(*args)`` of every ``(key, args)`` on a Dask cluster (the ``client``, or one on
    ``scheduler`` opened and closed here), ``finish(key, result)`` as each completes."""
    try:
        from distributed import Client
        from distributed import as_completed as dask_completed
    except ImportError:  # pragma: no cover - optional extra
        raise ValueError("a Dask scheduler needs the optional extra: pip install 'trirod[dask]'") from None
    own = client is None
    if own:
        client = Client(scheduler)
    try:
        futures = {client.submit(fn, *args, pure=False): key for key, args in jobs}
        for fut in dask_completed(list(futures)):
            finish(futures[fut], fut.result())
    finally:
        if own:
            client.close()
