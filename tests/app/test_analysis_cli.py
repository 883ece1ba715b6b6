"""`trirod workspace` and `trirod stiffness`: files other tools read, figures, errors."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from app.cli.analysis_files import load_npz, load_safe_region
from app.cli import main


@pytest.fixture(scope="module")
def workspace_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("ws")
    rc = main(["workspace", "--resolution", "4", "--chunk-size", "16", "--workers", "2", "--quiet", "-o", str(out)])
    assert rc == 0
    return out


def test_workspace_writes_every_point_and_a_summary(workspace_dir):
    summary = json.loads((workspace_dir / "summary.json").read_text())
    free = summary["free"]
    assert free["points"] == free["converged"] == 64
    for key in ("extents_m", "volume_m3", "stress_pa", "stiffness_n_per_m", "share_unsafe", "share_unstable"):
        assert key in free
    assert set(summary["constrained"]) == {f"{s}_{a}_0p5N" for s in ("plus", "minus") for a in "xyz"}
    with open(workspace_dir / "free.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 64
    res = load_npz(workspace_dir / "free.npz")
    assert np.allclose([float(rows[5][f"{a}_m"]) for a in "xyz"], res.position[5], rtol=1e-15)
    assert float(rows[5]["max_stress_pa"]) == res.max_stress[5]
    plus_x = load_npz(workspace_dir / "plus_x_0p5N.npz")
    assert plus_x.spec.force == (0.5, 0.0, 0.0)
    assert np.all(plus_x.position[:, 0] > res.position[:, 0])  # the workspace moves with the force
    region = load_safe_region(workspace_dir / "safe_region.npz")
    v = region.check(np.zeros(3))
    assert v.stress_estimate_pa == pytest.approx(res.max_stress[0]) and region.stress_limit == pytest.approx(3.0e9)
    # the default robot: below yield / 1.2 and stable everywhere unloaded (design.md revision 2)
    assert free["share_unsafe"] == 0.0 and free["share_unstable"] == 0.0
    assert v.safe and region.check(np.radians([90.0, 90.0, 90.0])).safe


FIGURES = ("fig3_workspace.png", "fig4_slices.png", "stability_margin.png", "critical_load.png")


def test_workspace_figures_are_drawn(workspace_dir):
    for name in FIGURES:
        data = (workspace_dir / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


def test_figures_drawn_in_worker_processes_are_those_drawn_here(workspace_dir, tmp_path):
    # the two-worker run above drew each figure in its own process; one process draws the same
    rc = main(["workspace", "--resolution", "4", "--chunk-size", "16", "--executor", "serial", "--quiet",
               "-o", str(tmp_path)])
    assert rc == 0
    for name in FIGURES:
        assert (tmp_path / name).read_bytes() == (workspace_dir / name).read_bytes(), name


def test_stiffness_command(tmp_path, capsys):
    rc = main(["stiffness", "--resolution", "3", "--workers", "1", "--quiet", "--json", "-o", str(tmp_path)])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)["stiffness"]
    assert summary["probe_force_n"] == 0.1
    lo, hi = summary["stiffness_n_per_m"]["probe_kz"]
    assert 100 < lo < hi < 5e3
    assert hi == pytest.approx(2600, rel=0.05)  # standstill, design.md: Kz about 2.6 kN/m
    for name in ("fig5_stiffness.png", "principal_stiffness.png", "stiffness.csv", "stiffness.npz"):
        assert (tmp_path / name).stat().st_size > 1000


def test_joint_range_outside_the_box_is_one_clear_error(tmp_path, capsys):
    rc = main(["workspace", "--q-max-deg", "120", "-o", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "joint box" in err
