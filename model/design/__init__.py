"""Design studies: sweep geometry and materials, score each design, find the Pareto front
(``trirod design``; docs/design.md)."""

from .materials import MATERIALS, Material, material, with_material
from .pareto import best_for_task, pareto_front, task_failures
from .resolution import force_information, tared_force_covariance
from .scoring import SCORE_NAMES, SCORING_VERSION, DesignScores, evaluate_design, score_config
from .spec import CameraSetup, Design, DesignSpec, Parameter, Task, check_design, designs, spec_from_dict

__all__ = [
    "MATERIALS", "Material", "material", "with_material", "best_for_task", "pareto_front", "task_failures",
    "force_information", "tared_force_covariance", "SCORE_NAMES", "SCORING_VERSION", "DesignScores",
    "evaluate_design", "score_config", "CameraSetup", "Design", "DesignSpec", "Parameter", "Task",
    "check_design", "designs", "spec_from_dict",
]
