"""``trirod workspace`` and ``trirod stiffness``: the paper's Sec. II-C and II-D analyses.

Both sweep a joint grid (all local cores by default, or a Dask cluster with
``--scheduler``), checkpoint every finished chunk under ``OUT/checkpoints`` so a killed
run resumes where it stopped, and write NPZ, CSV, a JSON summary and PNG figures to OUT.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import shutil
import sys
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from model import RobotConfig, load_config
from model.analysis import JointGrid, SafeRegion, SweepResult, SweepSpec, summarize
from model.errors import InvalidRequest

from .analysis_files import save_csv, save_json, save_npz, save_safe_region
from .progress import ProgressBar
from .sweeps import EXECUTORS, Checkpoints, run_sweeps


def register(sub: argparse._SubParsersAction) -> None:
    w = sub.add_parser("workspace", help="free and constrained workspaces with stress, stability and the safe region")
    _common(w, out="out/workspace")
    w.add_argument("--load-n", type=float, default=0.5,
                   help="magnitude of the constrained workspaces' forces along +-X, +-Y, +-Z [N] (0: none)")
    w.add_argument("--force", type=float, nargs=3, action="append", metavar=("FX", "FY", "FZ"),
                   help="an extra constrained workspace under this force [N] (repeatable)")
    w.add_argument("--no-stability", action="store_true", help="skip the elastic stability test")
    w.add_argument("--no-critical-load", action="store_true",
                   help="skip the ramp of a compressive load that shows where stability is lost (free workspace)")
    w.add_argument("--critical-max-n", type=float, default=30.0, help="largest compressive load of that ramp [N]")
    w.set_defaults(func=_workspace)
    s = sub.add_parser("stiffness", help="stiffness maps K = |f|/delta (paper eq. 1) and the principal 3x3 stiffness")
    _common(s, out="out/stiffness")
    s.add_argument("--probe-n", type=float, default=0.1, help="probe force along each axis [N]")
    s.set_defaults(func=_stiffness)


def _common(p: argparse.ArgumentParser, out: str) -> None:
    p.add_argument("--resolution", type=int, default=8, help="grid points per joint (paper: 8)")
    p.add_argument("--q-min-deg", type=float, default=None, help="lower end of the joint grid [deg] (default: joint_min)")
    p.add_argument("--q-max-deg", type=float, default=None, help="upper end of the joint grid [deg] (default: joint_max)")
    p.add_argument("--config", help="robot configuration TOML")
    p.add_argument("-o", "--out", default=out, help="output directory")
    p.add_argument("--workers", type=int, default=None, help="local worker processes (default: all cores)")
    p.add_argument("--executor", choices=[e for e in EXECUTORS if e != "dask"], default="process",
                   help="local execution: processes on all cores (default), threads, or serial")
    p.add_argument("--scheduler", help="Dask scheduler address, e.g. tcp://HOST:8786 (needs the 'dask' extra)")
    p.add_argument("--chunk-size", type=int, default=128, help="grid points per task and checkpoint")
    p.add_argument("--fresh", action="store_true", help="ignore checkpoints of an earlier run")
    p.add_argument("--no-figures", action="store_true", help="write data files only")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the JSON summary on stdout")


def _setup(args: argparse.Namespace) -> tuple[RobotConfig, JointGrid, Path]:
    config = load_config(args.config)
    lo = config.joint_min if args.q_min_deg is None else math.radians(args.q_min_deg)
    hi = config.joint_max if args.q_max_deg is None else math.radians(args.q_max_deg)
    if lo < config.joint_min - 1e-9 or hi > config.joint_max + 1e-9:
        raise InvalidRequest(
            f"--q-min-deg/--q-max-deg: the grid must stay inside the joint box "
            f"[{math.degrees(config.joint_min):.1f}, {math.degrees(config.joint_max):.1f}] deg"
        )
    grid = JointGrid.uniform(args.resolution, max(lo, config.joint_min), min(hi, config.joint_max))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    return config, grid, out


def _run(args: argparse.Namespace, spec: SweepSpec, grid: JointGrid, out: Path, label: str) -> SweepResult:
    return _run_many(args, [(spec, label)], grid, out)[0]


def _run_many(args: argparse.Namespace, sweeps: list[tuple[SweepSpec, str]], grid: JointGrid,
              out: Path) -> list[SweepResult]:
    """Run the sweeps on one pool of workers (costliest first), write each one's NPZ and CSV."""
    label = sweeps[0][1] if len(sweeps) == 1 else f"{len(sweeps)} sweeps"
    bar = None if args.quiet else ProgressBar(grid.size * len(sweeps), label)
    ckpt = out / "checkpoints"
    if args.fresh:
        for spec, lab in sweeps:
            shutil.rmtree(Checkpoints(ckpt, spec, grid, args.chunk_size, lab).dir, ignore_errors=True)
    results = run_sweeps(
        sweeps, grid, chunk_size=args.chunk_size, executor=args.executor, workers=args.workers,
        scheduler=args.scheduler, checkpoint_dir=ckpt,
        progress=None if bar is None else (lambda n, restored: bar.update(n, skipped=restored)),
    )
    if bar is not None:
        bar.close()
    for result, (_, lab) in zip(results, sweeps):
        save_npz(result, out / f"{lab}.npz")
        save_csv(result, out / f"{lab}.csv")
    return results


def _load_label(force: np.ndarray) -> str:
    nz = np.flatnonzero(force)
    if nz.size == 1:
        i = int(nz[0])
        return f"{'plus' if force[i] > 0 else 'minus'}_{'xyz'[i]}_{abs(force[i]):g}N".replace(".", "p")
    return "force_" + "_".join(f"{v:g}" for v in force).replace(".", "p").replace("-", "m")


def _workspace(args: argparse.Namespace) -> int:
    config, grid, out = _setup(args)
    stability = not args.no_stability
    forces: list[np.ndarray] = []
    if args.load_n:
        forces += [s * args.load_n * np.eye(3)[i] for i in range(3) for s in (1.0, -1.0)]
    forces += [np.asarray(f, dtype=float) for f in (args.force or [])]
    critical = None if (args.no_critical_load or not stability) else (0.0, 0.0, -1.0)
    sweeps = [(SweepSpec(config, stability=stability, critical_direction=critical, critical_max=args.critical_max_n),
               "free")]
    sweeps += [(SweepSpec(config, force=tuple(f), stability=stability), _load_label(f)) for f in forces]
    free, *loaded = _run_many(args, sweeps, grid, out)
    summary: dict[str, Any] = {"free": summarize(free), "constrained": {}}
    for r, (_, label) in zip(loaded, sweeps[1:]):
        summary["constrained"][label] = summarize(r)
    files = {"free": "free.npz"}
    if stability and grid.is_uniform:
        region = SafeRegion.from_sweep(free)
        save_safe_region(region, out / "safe_region.npz")
        summary["safe_region"] = {"file": "safe_region.npz", "safe_cell_share": region.safe_share,
                                  "stress_limit_pa": region.stress_limit}
    if not args.no_figures:
        from .analysis_figures import (
            figure_critical,
            figure_slices,
            figure_stability,
            figure_workspace,
        )

        jobs: list[tuple[Callable[..., None], tuple]] = []  # the longest first: the two workers end together
        if loaded:
            axis_loads = [r for r in loaded if np.count_nonzero(r.spec.force) == 1]
            jobs.append((figure_slices, (free, axis_loads or loaded, out / "fig4_slices.png")))
        if stability:
            jobs.append((figure_stability, (free, out / "stability_margin.png")))
        if critical is not None:
            jobs.append((figure_critical, (free, out / "critical_load.png")))
        jobs.append((figure_workspace, (free, out / "fig3_workspace.png")))
        _draw(args, jobs)
        files["figures"] = sorted(p.name for p in out.glob("*.png"))
    summary["files"] = files
    save_json(summary, out / "summary.json")
    _report(args, summary, out)
    return 0


def _stiffness(args: argparse.Namespace) -> int:
    config, grid, out = _setup(args)
    res = _run(args, SweepSpec(config, stability=False, probe_force=args.probe_n), grid, out, "stiffness")
    summary = {"stiffness": summarize(res)}
    if not args.no_figures:
        from .analysis_figures import figure_principal, figure_stiffness

        _draw(args, [(figure_stiffness, (res, out / "fig5_stiffness.png")),
                     (figure_principal, (res, out / "principal_stiffness.png"))])
    save_json(summary, out / "summary.json")
    _report(args, summary, out)
    return 0


def _draw(args: argparse.Namespace, jobs: list[tuple[Callable[..., None], tuple]]) -> None:
    """Draw the figures, each in its own process on the sweep's cores (matplotlib draws on one
    core; the four of ``trirod workspace`` took 4.4 s one after the other); in this process for
    ``--executor serial``, one worker, or a Dask cluster (its client's threads live on in this
    process, and a fork copies whatever lock one of them holds)."""
    workers = min(len(jobs), args.workers or os.cpu_count() or 1)
    if (workers <= 1 or args.executor == "serial" or getattr(args, "scheduler", None)
            or not sys.platform.startswith("linux")):
        for fn, fn_args in jobs:
            fn(*fn_args)
        return
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("fork")) as pool:
        for done in [pool.submit(fn, *fn_args) for fn, fn_args in jobs]:
            done.result()


def _report(args: argparse.Namespace, summary: dict[str, Any], out: Path) -> None:
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"wrote {out}/ (summary.json, NPZ, CSV{'' if args.no_figures else ', PNG'})")
    sys.stdout.flush()
