"""TriRod model: pure computation on arrays (no I/O beyond its own config files, no threads).

The public names are re-exported here; the code lives in small modules.
"""

from .mechanics.config import DEFAULT_CONFIG as DEFAULT_CONFIG
from .mechanics.config import RobotConfig as RobotConfig
from .mechanics.config import load_config as load_config
from .mechanics.config import save_config as save_config
from .errors import ConfigError as ConfigError
from .errors import InvalidRequest as InvalidRequest
from .errors import NotConverged as NotConverged
from .errors import TriRodError as TriRodError
from .mechanics.geometry import arm_geometry as arm_geometry
from .mechanics.solver import Equilibrium as Equilibrium
from .mechanics.solver import SolverOptions as SolverOptions
from .mechanics.solver import solve as solve
from .mechanics.sensitivity import Sensitivities as Sensitivities
from .mechanics.sensitivity import sensitivities as sensitivities
from .mechanics.safety import Safety as Safety
from .mechanics.safety import assess_safety as assess_safety
from .mechanics.stability import Stability as Stability
from .mechanics.stability import assess_stability as assess_stability

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the names below, for readers and type checkers
    from .mechanics.cartesian import CartesianPath as CartesianPath
    from .mechanics.cartesian import jog_target as jog_target
    from .mechanics.cartesian import plan_line as plan_line
    from .mechanics.ik import IKOptions as IKOptions
    from .mechanics.ik import IKResult as IKResult
    from .mechanics.ik import IKSolution as IKSolution
    from .mechanics.ik import solve_ik as solve_ik
    from .mechanics.ik import workspace_box as workspace_box

# The inverse kinematics and the Cartesian paths (and SciPy's optimisers under them, 0.3 s)
# load when first named: a sweep or a figure that needs neither starts sooner.
_LAZY = {
    "IKOptions": ".mechanics.ik", "IKResult": ".mechanics.ik", "IKSolution": ".mechanics.ik",
    "solve_ik": ".mechanics.ik", "workspace_box": ".mechanics.ik",
    "CartesianPath": ".mechanics.cartesian", "jog_target": ".mechanics.cartesian", "plan_line": ".mechanics.cartesian",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
