"""``trirod bench design``: the design study's speed, locally and on a real Dask cluster.

A fixed study (the worked example of docs/design.md, ``docs/examples/design_task.toml``: free
workspace on 8^3 with the safe region, six 1 N workspaces on 4^3, stiffness, critical load
and force resolution at 5 poses) of ``n`` designs is scored

- ``local``: in this process (1 worker) and on 2 local processes;
- ``dask``: on a real ``dask scheduler`` with 2 and with 4 ``dask worker`` processes started
  here (ports 8790 to 8799), each worker warmed up (kernels loaded) before the clock starts;

every run's scores are compared with the 1-worker run's (they must be identical). The
same-run baseline is one free-workspace sweep (8^3, stability) of the default robot. The
per-design time, extrapolated to 500 designs on 2 workers, is set against the 15 min target.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path

import numpy as np

from model import DEFAULT_CONFIG
from model.analysis import SweepSpec, sweep
from model.analysis.grid import JointGrid
from model.design import designs

from .common import local_dask_cluster, machine_info

CASES = ("local", "dask")
SPEC = Path(__file__).resolve().parent.parent / "docs" / "examples" / "design_task.toml"


def _same(a, b) -> bool:
    return all(x.index == y.index and x.valid == y.valid and
               all((u == v) or (np.isnan(u) and np.isnan(v)) for (_, u), (_, v) in zip(x.scores, y.scores))
               for x, y in zip(a, b))


def _warm_worker() -> bool:
    from model.mechanics.solver import solve
    from model.mechanics.sensitivity import linearize

    linearize(solve(DEFAULT_CONFIG, np.full(3, 0.3)))
    return True


def run(args: argparse.Namespace) -> dict:
    from app.cli.design import read_spec
    from app.cli.design_runs import run_designs

    cases = list(getattr(args, "case", None) or CASES)
    n = 4 if args.quick else 24
    spec = dataclasses.replace(read_spec(SPEC), samples=n, seed=args.seed + 1)
    ds = designs(spec)
    out: dict = {"benchmark": "design", "machine": machine_info(), "load_average": list(os.getloadavg()),
                 "spec": str(SPEC.relative_to(SPEC.parent.parent.parent)), "designs": n}
    _warm_worker()
    t0 = time.perf_counter()
    sweep(SweepSpec(DEFAULT_CONFIG, stability=True), JointGrid.for_config(DEFAULT_CONFIG, 8), chunk_size=512)
    out["baseline_free_sweep_8cubed_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    ref = run_designs(spec, ds, workers=1)
    t1 = time.perf_counter() - t0
    runs = {"local_1": {"wall_s": t1, "per_design_s": t1 / n, "identical": True}}
    per_design = [r.seconds for r in ref]
    out["per_design_evaluation_s"] = {"median": float(np.median(per_design)), "max": float(np.max(per_design))}
    if "local" in cases:
        t0 = time.perf_counter()
        res = run_designs(spec, ds, workers=2)
        t = time.perf_counter() - t0
        runs["local_2"] = {"wall_s": t, "speedup": t1 / t, "identical": _same(ref, res)}
    if "dask" in cases:
        from distributed import Client

        for k in (2, 4):
            with local_dask_cluster(k) as addr, Client(addr) as client:
                client.run(_warm_worker)
                t0 = time.perf_counter()
                res = run_designs(spec, ds, client=client)
                t = time.perf_counter() - t0
            runs[f"dask_{k}_workers"] = {"wall_s": t, "speedup": t1 / t, "identical": _same(ref, res)}
    out["runs"] = runs
    best2 = min(v["wall_s"] for k, v in runs.items() if k in ("local_2", "dask_2_workers")) if len(runs) > 1 else t1
    out["extrapolated_500_designs_2_workers_s"] = best2 / n * 500
    out["target_500_designs_s"] = 900.0
    out["load_average_end"] = list(os.getloadavg())
    return out
