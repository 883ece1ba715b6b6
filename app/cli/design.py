"""``trirod design SPEC.toml``: a design study over geometry and materials (docs/design.md).

Scores every design of the spec (locally with a progress bar, or on a Dask cluster), keeps
finished designs in ``OUT/designs.sqlite`` (a rerun resumes), and writes the table of all
designs, the Pareto front, figures, the best design for the spec's task as a configuration
TOML that ``--config`` takes, and a direct evaluation of that design as its check.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import tomllib
from pathlib import Path
from typing import Any

from model.design import (
    SCORE_NAMES,
    DesignScores,
    DesignSpec,
    best_for_task,
    designs,
    pareto_front,
    score_config,
    spec_from_dict,
    task_failures,
)
from model.errors import InvalidRequest
from model.mechanics.config import load_config, save_config

from .design_runs import DesignStore, run_designs
from .progress import ProgressBar


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("design", help="design study: sweep geometry and materials, Pareto front, best design")
    p.add_argument("spec", help="the study (TOML: [design], [parameters], [cameras], [task])")
    p.add_argument("-o", "--out", default="out/design", help="output directory (designs.sqlite keeps finished designs)")
    p.add_argument("--workers", type=int, default=None, help="local worker processes (default: all cores; 1: serial)")
    p.add_argument("--scheduler", help="Dask scheduler address, e.g. tcp://HOST:8786 (needs the 'dask' extra)")
    p.add_argument("--fresh", action="store_true", help="forget finished designs of earlier runs")
    p.add_argument("--export", type=int, action="append", metavar="ID", default=[],
                   help="also write design ID as OUT/design_ID.toml (repeatable)")
    p.add_argument("--no-check", action="store_true", help="skip the direct evaluation of the best design")
    p.add_argument("--no-figures", action="store_true", help="write data files only")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the JSON summary on stdout")
    p.set_defaults(func=_design)


def read_spec(path: str | Path) -> DesignSpec:
    """The study in a SPEC.toml; ``design.base`` names a shipped configuration or a TOML
    file relative to the spec (default: the default robot)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InvalidRequest(f"spec file not found: {path}") from None
    except (UnicodeDecodeError, IsADirectoryError):
        raise InvalidRequest(f"{path}: not a TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise InvalidRequest(f"{path}: not valid TOML: {exc}") from None
    base_name = data.get("design", {}).get("base") if isinstance(data.get("design"), dict) else None
    if base_name is None or base_name == "default":
        base = load_config(None)
    else:
        candidate = path.parent / str(base_name)
        base = load_config(candidate if candidate.exists() else str(base_name))
    return spec_from_dict(data, base)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return str(v)


def _write_csv(path: Path, spec: DesignSpec, rows: list[DesignScores], front: set[int]) -> None:
    names = [p.name for p in spec.parameters]
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["design", *names, "valid", "on_front", "fulfils_task", *SCORE_NAMES, "failures", "seconds"])
        for pos, r in enumerate(rows):
            vals = dict(r.values)
            fails = task_failures(r, spec.task, spec.load)
            w.writerow([r.index, *[_fmt(vals[n]) for n in names], int(r.valid), int(pos in front), int(not fails),
                        *[_fmt(r.score(k)) for k in SCORE_NAMES], "; ".join(fails), f"{r.seconds:.3f}"])


def _check(spec: DesignSpec, row: DesignScores, toml_path: Path) -> dict[str, Any]:
    """Evaluate the exported TOML directly (in this process), and once more on a finer grid."""
    config = load_config(toml_path)
    direct = score_config(spec, config)
    finer_spec = dataclasses.replace(spec, resolution=spec.resolution + 4)
    finer = score_config(finer_spec, config)
    finer_row = dataclasses.replace(row, scores=tuple(finer.items()))
    same = all((direct[k] == row.score(k)) or (math.isnan(direct[k]) and math.isnan(row.score(k)))
               for k in SCORE_NAMES)
    return {"design": row.index, "config_file": toml_path.name, "identical_to_sweep": same,
            "direct": direct, "finer_grid_resolution": finer_spec.resolution, "finer": finer,
            "finer_fulfils_task": not task_failures(finer_row, spec.task, spec.load),
            "finer_failures": task_failures(finer_row, spec.task, spec.load)}


def _design(args: argparse.Namespace) -> int:
    spec = read_spec(args.spec)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ds = designs(spec)
    for i in args.export:
        if not 0 <= i < len(ds):
            raise InvalidRequest(f"--export: the study has designs 0 to {len(ds) - 1}, got {i}")
    store = DesignStore(out / "designs.sqlite")
    if args.fresh:
        store.clear()
    bar = None if args.quiet else ProgressBar(len(ds), "designs", unit="designs")
    try:
        rows = run_designs(spec, ds, store=store, workers=args.workers, scheduler=args.scheduler,
                           progress=None if bar is None else (lambda n, restored: bar.update(n, skipped=restored)))
    finally:
        if bar is not None:
            bar.close()
        store.close()
    front = pareto_front(rows, spec.objectives)
    _write_csv(out / "designs.csv", spec, rows, set(front))
    _write_csv(out / "front.csv", spec, [rows[i] for i in front], set(range(len(front))))
    for i in args.export:
        save_config(ds[i].config(spec.base), out / f"design_{i}.toml")
    best = best_for_task(rows, spec.task, spec.load)
    summary: dict[str, Any] = {
        "designs": len(rows), "valid": sum(r.valid for r in rows), "front": [rows[i].index for i in front],
        "objectives": list(spec.objectives), "task": dataclasses.asdict(spec.task),
        "fulfil_task": sum(not task_failures(r, spec.task, spec.load) for r in rows),
        "evaluation_seconds_sum": sum(r.seconds for r in rows),
        "best": None,
    }
    if best is not None:
        row = rows[best]
        save_config(ds[best].config(spec.base), out / "best.toml")
        summary["best"] = {"design": row.index, "values": dict(row.values), "scores": dict(row.scores),
                           "config_file": "best.toml"}
        if not args.no_check:
            check = _check(spec, row, out / "best.toml")
            (out / "best_check.json").write_text(json.dumps(check, indent=2) + "\n", encoding="utf-8")
            summary["best"]["check"] = {k: check[k] for k in ("identical_to_sweep", "finer_grid_resolution",
                                                              "finer_fulfils_task", "finer_failures")}
    if not args.no_figures:
        from .design_figures import figure_front, figure_materials

        figure_front(spec, rows, front, best, out / "front.png")
        figure_materials(spec, rows, out / "materials.png")
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n", encoding="utf-8")
    if args.json:
        print(json.dumps(summary, indent=2, default=float))
    else:
        b = summary["best"]
        print(f"{len(rows)} designs ({summary['valid']} valid), {len(front)} on the front, "
              f"{summary['fulfil_task']} fulfil the task; "
              + (f"best: design {b['design']} -> {out / 'best.toml'}" if b else "no design fulfils the task"))
        print(f"wrote {out}/ (designs.csv, front.csv, summary.json"
              + (", best.toml, best_check.json" if b and not args.no_check else "")
              + ("" if args.no_figures else ", front.png, materials.png") + ")")
    return 0
