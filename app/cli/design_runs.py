"""Running a design study: designs in local processes or on a Dask cluster, each finished one
kept at once in an SQLite file, so a killed study resumes where it stopped.

Each design is :func:`model.design.evaluate_design`, pure and deterministic: the scores do
not depend on the executor, the number of workers or the order in which designs finish.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import multiprocessing
import os
import sqlite3
import sys
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np

from model.design import SCORING_VERSION, Design, DesignScores, DesignSpec, evaluate_design
from model.mechanics.solver import solve

from .sweeps import run_on_dask


def design_key(spec: DesignSpec, design: Design) -> str:
    """What a design's scores depend on (the task and the front's objectives do not count)."""
    scored = dataclasses.replace(spec, task=None, objectives=(), samples=None, seed=0, levels=2, parameters=())
    text = repr((SCORING_VERSION, scored, design.values))
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _to_json(r: DesignScores) -> str:
    def num(v: float) -> Any:
        return v if math.isfinite(v) else repr(v)
    return json.dumps({"index": r.index, "values": [list(v) for v in r.values], "valid": r.valid,
                       "reason": r.reason, "scores": [[k, num(v)] for k, v in r.scores], "seconds": r.seconds})


def _from_json(text: str, index: int) -> DesignScores:
    d = json.loads(text)
    return DesignScores(index, tuple(tuple(v) for v in d["values"]), d["valid"], d["reason"],  # type: ignore[arg-type]
                        tuple((k, float(v)) for k, v in d["scores"]), d["seconds"])


class DesignStore:
    """Finished designs of any study, one row each, keyed by :func:`design_key`."""

    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.db = sqlite3.connect(path)
        self.db.execute("CREATE TABLE IF NOT EXISTS designs (key TEXT PRIMARY KEY, record TEXT NOT NULL)")
        self.db.commit()

    def load(self, keys: Iterable[str]) -> dict[str, str]:
        keys = list(keys)
        out: dict[str, str] = {}
        for i in range(0, len(keys), 500):
            part = keys[i : i + 500]
            q = f"SELECT key, record FROM designs WHERE key IN ({','.join('?' * len(part))})"
            out.update(dict(self.db.execute(q, part).fetchall()))
        return out

    def save(self, key: str, r: DesignScores) -> None:
        self.db.execute("INSERT OR REPLACE INTO designs (key, record) VALUES (?, ?)", (key, _to_json(r)))
        self.db.commit()

    def clear(self) -> None:
        self.db.execute("DELETE FROM designs")
        self.db.commit()

    def close(self) -> None:
        self.db.close()


def _warm_up(spec: DesignSpec) -> None:
    """Compile/load the kernels in this process before forking workers."""
    solve(spec.base, np.zeros(3))


def run_designs(
    spec: DesignSpec,
    designs: list[Design],
    *,
    store: DesignStore | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    client: Any = None,
    progress: Callable[[int, bool], None] | None = None,
) -> list[DesignScores]:
    """Scores of ``designs`` (in their order): stored ones reused, the others evaluated on
    ``workers`` local processes (default: all cores; 1: in this process) or on a Dask cluster
    (``scheduler`` such as ``tcp://HOST:8786``, or a ``client``). ``progress(n, restored)``
    is called as designs finish."""
    keys = [design_key(spec, d) for d in designs]
    done: dict[int, DesignScores] = {}
    if store is not None:
        stored = store.load(keys)
        for i, (d, k) in enumerate(zip(designs, keys)):
            if k in stored:
                done[i] = _from_json(stored[k], d.index)
        if done and progress:
            progress(len(done), True)
    todo = [i for i in range(len(designs)) if i not in done]

    def finish(i: int, r: DesignScores) -> None:
        done[i] = r
        if store is not None:
            store.save(keys[i], r)
        if progress:
            progress(1, False)

    if todo:
        if scheduler is not None or client is not None:
            run_on_dask(evaluate_design, [(i, (spec, designs[i])) for i in todo], finish, scheduler, client)
        elif (workers or os.cpu_count() or 1) == 1:
            for i in todo:
                finish(i, evaluate_design(spec, designs[i]))
        else:
            _warm_up(spec)
            ctx = multiprocessing.get_context("fork") if sys.platform.startswith("linux") else None
            with ProcessPoolExecutor(max_workers=workers or os.cpu_count(), mp_context=ctx) as pool:
                futures = {pool.submit(evaluate_design, spec, designs[i]): i for i in todo}
                for fut in as_completed(futures):
                    finish(futures[fut], fut.result())
    return [done[i] for i in range(len(designs))]
