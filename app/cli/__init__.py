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

# Command modules, in the order they appear in --help, with the commands each registers.
COMMANDS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("app.cli.solve", ("solve",)),
    ("app.cli.ik", ("ik",)),
    ("app.cli.estimate", ("estimate",)),
    ("app.cli.bench", ("bench",)),
    ("app.cli.analysis", ("workspace", "stiffness")),
    ("app.cli.design", ("design",)),
    ("app.cli.serve", ("serve",)),
    ("app.cli.record", ("record",)),
    ("app.cli.tare_map", ("tare-map",)),
    ("app.cli.replay", ("replay",)),
    ("app.cli.hardware", ("sim-servos", "servo")),
    ("app.cli.vision", ("calibrate", "dataset")),
)
COMMAND_MODULES = tuple(module for module, _ in COMMANDS)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The whole command tree, or only the module that registers ``command`` (a run of one
    command does not import the others': the inverse kinematics' and the estimators' modules
    took 0.66 s of a ``trirod workspace`` run's start)."""
    parser = Parser(
        prog="trirod",
        description="TriRod parallel continuum robot: model, estimation, hardware, dashboard.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    modules = [m for m, names in COMMANDS if command in names] or list(COMMAND_MODULES)
    for name in modules:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:  # a command whose module is absent is skipped
            if exc.name == name:
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    words = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(words[0] if words else None)  # "--help" or a typo: every command
    args = parser.parse_args(words)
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

