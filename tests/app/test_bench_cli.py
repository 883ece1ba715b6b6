"""``trirod bench NAME --case CASE``: the case selector is checked before anything runs."""

import importlib

from app.cli import main
from app.cli.bench import BENCHMARKS


def test_an_unknown_case_is_refused_with_the_known_ones(capsys):
    assert main(["bench", "estimation", "--case", "nope"]) == 2
    err = capsys.readouterr().err
    assert "--case" in err and "global" in err and "failures" in err and err.count("\n") == 1


def test_a_benchmark_without_cases_refuses_a_case(capsys):
    assert main(["bench", "analysis", "--case", "global"]) == 2
    assert "has no cases" in capsys.readouterr().err


def test_every_benchmark_the_cli_offers_has_a_run_function():
    """The names ``trirod bench`` accepts are benchmarks, not the helpers beside them."""
    assert "serve" not in BENCHMARKS and "common" not in BENCHMARKS and "browser_cpu" in BENCHMARKS
    for name in BENCHMARKS:
        assert callable(getattr(importlib.import_module(f"bench.{name}"), "run", None)), name
