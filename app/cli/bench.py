"""``trirod bench NAME``: run one benchmark of ``bench/`` and print its JSON."""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import sys

import bench
from model.errors import InvalidRequest

HELPERS = frozenset({"common", "serve", "estimation_lab"})
"""Modules of ``bench/`` that the benchmarks use (``serve``: the ``trirod serve`` subprocess;
``estimation_lab``: ``trirod bench estimation --case lab``)."""
BENCHMARKS = tuple(sorted(m.name for m in pkgutil.iter_modules(bench.__path__) if m.name not in HELPERS))
"""Every other module of ``bench/`` is a benchmark with a ``run(args) -> dict``."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="run a benchmark and print its figures as JSON")
    p.add_argument("name", choices=BENCHMARKS, help="which benchmark")
    p.add_argument("--quick", action="store_true", help="fewer repeats (smoke run)")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("-o", "--output", help="also write the JSON to this file")
    p.add_argument("--recording", metavar="FILE.mcap",
                   help="estimation: score the estimators on a recording of the twin (every capture estimated "
                        "again offline against its recorded truth) instead of the rendered cases")
    p.add_argument("--case", action="append", metavar="CASE",
                   help="run only this case of the benchmark (repeatable; for benchmarks with cases, "
                        "listed in their module's CASES); default: all")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    try:
        module = importlib.import_module(f"bench.{args.name}")
    except ModuleNotFoundError as exc:
        raise InvalidRequest(f"benchmark {args.name!r} is not available: {exc}") from None
    cases = tuple(getattr(module, "CASES", ()))
    for case in args.case or ():
        if case not in cases:
            known = f"one of {', '.join(cases)}" if cases else "none (it has no cases)"
            raise InvalidRequest(f"--case: benchmark {args.name!r} has no case {case!r}; known: {known}")
    if args.recording is not None and args.name != "estimation":
        raise InvalidRequest(f"--recording: only for the estimation benchmark, not {args.name!r}")
    result = module.run(args)
    text = json.dumps(result, indent=2)
    print(text)
    if args.output:
        with open(args.output, "w", encoding="utf-8") as fh:
            fh.write(text + "\n")
    sys.stdout.flush()
    return 0
