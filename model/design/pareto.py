"""The Pareto front of a study and the best design for its task (pure, on score tables)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .scoring import DesignScores
from .spec import Task


def _signed(rows: Sequence[DesignScores], objectives: Sequence[str]) -> np.ndarray:
    """(n, k) objective values oriented so larger is better (NaN: worst)."""
    out = np.empty((len(rows), len(objectives)))
    for j, obj in enumerate(objectives):
        sign = 1.0 if obj[0] == "+" else -1.0
        out[:, j] = [sign * r.score(obj[1:]) if r.valid else -math.inf for r in rows]
    return np.nan_to_num(out, nan=-math.inf)


def pareto_front(rows: Sequence[DesignScores], objectives: Sequence[str]) -> list[int]:
    """Positions (into ``rows``) of the valid designs no other valid design dominates."""
    v = _signed(rows, objectives)
    front = []
    for i in range(len(rows)):
        if not rows[i].valid or not np.all(np.isfinite(v[i]) | (v[i] == math.inf)):
            continue
        dominated = np.all(v >= v[i], axis=1) & np.any(v > v[i], axis=1)
        if not dominated.any():
            front.append(i)
    return front


def task_failures(row: DesignScores, task: Task, load: float) -> list[str]:
    """The task's requirements ``row`` does not meet (empty: it fulfils the task)."""
    if not row.valid:
        return [row.reason]
    s = dict(row.scores)
    out = []
    if not s["lateral_reach"] >= task.min_lateral_reach:
        out.append(f"lateral reach {s['lateral_reach'] * 1e3:.1f} mm < {task.min_lateral_reach * 1e3:.1f} mm")
    if not s["force_resolution"] <= task.max_force_resolution:
        out.append(f"force resolution {s['force_resolution'] * 1e3:.2f} mN > {task.max_force_resolution * 1e3:.2f} mN")
    if not s["safe_fraction"] >= task.min_safe_fraction:
        out.append(f"safe share of the joint box {s['safe_fraction']:.0%} < {task.min_safe_fraction:.0%}")
    if not s["stiffness_min"] >= task.min_stiffness:
        out.append(f"stiffness {s['stiffness_min']:.0f} N/m < {task.min_stiffness:.0f} N/m")
    if not s["servo_margin"] >= task.min_servo_margin:
        out.append(f"servo torque margin {s['servo_margin']:.2f} < {task.min_servo_margin:.2f}")
    if task.min_load > 0:
        if load < task.min_load:
            out.append(f"the spec's loads ({load:g} N) are smaller than the task's {task.min_load:g} N")
        elif not s["loaded_safe_fraction"] >= task.min_safe_fraction:
            out.append(f"safe share under {load:g} N {s['loaded_safe_fraction']:.0%} < {task.min_safe_fraction:.0%}")
        if not s["critical_load"] >= task.min_load:
            out.append(f"critical load {s['critical_load']:.2f} N < {task.min_load:g} N")
    return out


def best_for_task(rows: Sequence[DesignScores], task: Task, load: float) -> int | None:
    """Position of the design that fulfils the task and is best by ``task.prefer`` (None: none)."""
    ok = [i for i, r in enumerate(rows) if not task_failures(r, task, load)]
    if not ok:
        return None
    sign = 1.0 if task.prefer[0] == "+" else -1.0
    return max(ok, key=lambda i: (sign * rows[i].score(task.prefer[1:]), -rows[i].index))
