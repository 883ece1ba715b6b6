"""The ``trirod`` command line: a thin front end that validates and dispatches.

Each command group lives in ``app/cli/<name>.py`` and exposes
``register(subparsers)``; it sets ``func`` on its parser. Errors the project raises on
purpose (and bad files) become one line on stderr and a non-zero exit, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from model.errors import InvalidRequest, NotConverged, TriRodError

from .parser import Parser

# Command modules, in the order they appear in --help.
COMMAND_MODULES = (
    "app.cli.solve",
    "app.cli.ik",
    "app.cli.estimate",
    "app.cli.bench",
    "app.cli.analysis",
    "app.cli.design",
    "app.cli.serve",
    "app.cli.record",
    "app.cli.replay",
    "app.cli.hardware",
    "app.cli.vision",
)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="trirod",
        description="TriRod parallel continuum robot: model, estimation, hardware, dashboard.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:  # a command whose module is absent is skipped
            if exc.name == name:
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.func(args)
    except KeyboardInterrupt:
        print("trirod: interrupted", file=sys.stderr)
        return 130
    except InvalidRequest as exc:
        print(f"trirod: invalid input: {exc}", file=sys.stderr)
        return 2
    except NotConverged as exc:
        print(f"trirod: not converged: {exc}", file=sys.stderr)
        return 3
    except TriRodError as exc:
        print(f"trirod: {exc}", file=sys.stderr)
        return 1
    except (OSError, ValueError) as exc:
        print(f"trirod: {exc}", file=sys.stderr)
        return 1
    return int(result or 0)

