"""Figures of a design study (matplotlib, Agg): the Pareto front and the materials' trade-off."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model.design import DesignScores, DesignSpec


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _plain_log_ticks(axis) -> None:
    """Log axis labelled with plain numbers, no minor labels (they overlap)."""
    from matplotlib import ticker

    axis.set_major_locator(ticker.LogLocator(base=10.0, subs=(1.0, 2.0, 5.0)))
    axis.set_major_formatter(ticker.FormatStrFormatter("%g"))
    axis.set_minor_formatter(ticker.NullFormatter())


def figure_front(spec: DesignSpec, rows: list[DesignScores], front: list[int], best: int | None, path: Path) -> None:
    """Lateral reach against force resolution, coloured by critical load; the front and the best design marked."""
    plt = _plt()
    ok = [i for i, r in enumerate(rows) if r.valid]
    reach = np.array([rows[i].score("lateral_reach") * 1e3 for i in ok])
    res = np.array([rows[i].score("force_resolution") * 1e3 for i in ok])
    crit = np.array([rows[i].score("critical_load") for i in ok])
    fig, ax = plt.subplots(figsize=(7.5, 5.0), dpi=120)
    sc = ax.scatter(res, reach, c=crit, s=14, cmap="viridis", alpha=0.8)
    fig.colorbar(sc, ax=ax, label="critical compressive load [N] (worst pose)")
    f = [i for i in front if rows[i].valid]
    ax.scatter([rows[i].score("force_resolution") * 1e3 for i in f], [rows[i].score("lateral_reach") * 1e3 for i in f],
               s=40, facecolors="none", edgecolors="k", label=f"Pareto front ({', '.join(spec.objectives)})")
    if best is not None:
        ax.scatter([rows[best].score("force_resolution") * 1e3], [rows[best].score("lateral_reach") * 1e3],
                   marker="*", s=220, c="red", edgecolors="k", label=f"best for the task: design {rows[best].index}")
    t = spec.task
    if t.max_force_resolution < np.inf:
        ax.axvline(t.max_force_resolution * 1e3, color="r", lw=0.8, ls="--")
    if t.min_lateral_reach > 0:
        ax.axhline(t.min_lateral_reach * 1e3, color="r", lw=0.8, ls="--")
    ax.set_xscale("log")
    _plain_log_ticks(ax.xaxis)
    ax.set_xlabel("force resolution [mN] (Cramer-Rao bound of a tared force, worst direction and pose)")
    ax.set_ylabel("lateral reach [mm] (free workspace)")
    ax.set_title(f"{len(ok)} designs")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def figure_materials(spec: DesignSpec, rows: list[DesignScores], path: Path) -> None:
    """Per material: critical load and force resolution against rod diameter."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10.0, 4.2), dpi=120)
    mats = sorted({str(dict(r.values).get("material", "base")) for r in rows})
    for m in mats:
        sel = [r for r in rows if r.valid and str(dict(r.values).get("material", "base")) == m]
        if not sel:
            continue
        d = [float(dict(r.values).get("rod_diameter", spec.base.rod_diameter)) * 1e3 for r in sel]
        axes[0].scatter(d, [r.score("critical_load") for r in sel], s=10, label=m)
        axes[1].scatter(d, [r.score("force_resolution") * 1e3 for r in sel], s=10, label=m)
    axes[0].set_ylabel("critical compressive load [N]")
    axes[1].set_ylabel("force resolution [mN]")
    axes[1].set_yscale("log")
    _plain_log_ticks(axes[1].yaxis)
    for ax in axes:
        ax.set_xlabel("rod diameter [mm]")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
