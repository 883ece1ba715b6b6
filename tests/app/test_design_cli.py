"""``trirod design``: the files it writes, the exported design, resuming, and a real Dask cluster."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from app.cli import main
from app.cli.design import read_spec
from app.cli.design_runs import DesignStore, run_designs
from model.design import designs
from model.mechanics.config import load_config

SPEC_TEXT = """
[design]
samples = 3
seed = 5
resolution = 3
loaded_resolution = 2
poses = 2
load = 0.5

[parameters]
rod_diameter = [0.0009, 0.0011]
arm_length = [0.045, 0.055]

[task]
min_lateral_reach = 0.04
min_load = 0.5
min_safe_fraction = 0.5
prefer = "-force_resolution"
"""


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    root = tmp_path_factory.mktemp("design")
    spec_path = root / "spec.toml"
    spec_path.write_text(SPEC_TEXT, encoding="utf-8")
    out = root / "out"
    assert main(["design", str(spec_path), "-o", str(out), "--workers", "1", "--quiet", "--export", "2"]) == 0
    return spec_path, out


def test_the_study_writes_its_table_front_figures_and_best_design(study):
    spec_path, out = study
    rows = list(csv.DictReader((out / "designs.csv").open(encoding="utf-8")))
    assert [int(r["design"]) for r in rows] == [0, 1, 2] and all(r["valid"] == "1" for r in rows)
    front = list(csv.DictReader((out / "front.csv").open(encoding="utf-8")))
    assert 1 <= len(front) <= 3 and {r["design"] for r in front} <= {r["design"] for r in rows}
    assert all((out / f).stat().st_size > 0 for f in ("front.png", "materials.png", "design_2.toml"))
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    best = summary["best"]
    assert best is not None and best["check"]["identical_to_sweep"] is True
    check = json.loads((out / "best_check.json").read_text(encoding="utf-8"))
    assert check["finer_grid_resolution"] == 7
    # the exported design is a configuration the other commands take unchanged
    cfg = load_config(out / "best.toml")
    assert cfg.rod_diameter == pytest.approx(best["values"]["rod_diameter"])
    run = subprocess.run([sys.executable, "-m", "app.cli", "solve", "--q-deg", "10", "20", "30", "--config",
                          str(out / "best.toml"), "--json"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0 and json.loads(run.stdout)["converged"] is True


def test_a_rerun_resumes_from_the_store(study):
    spec_path, out = study
    spec = read_spec(spec_path)
    seen = []
    store = DesignStore(out / "designs.sqlite")
    try:
        again = run_designs(spec, designs(spec), store=store, workers=1, progress=lambda n, r: seen.append((n, r)))
    finally:
        store.close()
    assert seen == [(3, True)]
    rows = list(csv.DictReader((out / "designs.csv").open(encoding="utf-8")))
    assert [repr(r.score("free_volume")) for r in again] == [row["free_volume"] for row in rows]


def test_a_real_dask_scheduler_and_two_workers_give_the_local_scores(study):
    pytest.importorskip("distributed")
    from bench.common import local_dask_cluster

    spec_path, out = study
    spec = read_spec(spec_path)
    ds = designs(spec)
    store = DesignStore(out / "designs.sqlite")  # the local (1-worker) run's scores
    try:
        local = run_designs(spec, ds, store=store)
    finally:
        store.close()
    with local_dask_cluster(2, port=8790) as addr:
        remote = run_designs(spec, ds, scheduler=addr)
    assert [r.scores for r in remote] == [r.scores for r in local]


def test_a_bad_spec_is_one_line_and_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[parameters]\nrod_diameter = [0.002, 0.001]\n", encoding="utf-8")
    assert main(["design", str(bad), "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "parameters.rod_diameter" in err
