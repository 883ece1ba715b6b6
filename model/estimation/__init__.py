"""Shape-based estimation of joints and external force from camera images (paper Sec. III).

``estimate_joints`` / ``estimate_force`` / ``JointTracker`` with ``method="geom-lm"``
(default: geometric residuals, robust LM on the analytic sensitivities, covariance) or
``method="mi-nm"`` (the paper: mutual information and Nelder-Mead), from a hint ``q0`` or
from no prior (the global stage of :mod:`.search`); ``calibrate_model``
for the joint offsets, camera poses and EI scale from images.
"""

from .api import DEFAULT_METHOD as DEFAULT_METHOD
from .api import METHODS as METHODS
from .api import Method as Method
from .geom_lm import GeomOptions as GeomOptions
from .results import Cancelled as Cancelled
from .results import ForceEstimate as ForceEstimate
from .results import JointEstimate as JointEstimate
from .api import ForceTracker as ForceTracker
from .api import UntaredForceTracker as UntaredForceTracker
from .uncertainty import ModelUncertainty as ModelUncertainty
from .uncertainty import uncertainty_from_dict as uncertainty_from_dict
from .uncertainty import uncertainty_to_dict as uncertainty_to_dict
from .api import JointTracker as JointTracker
from .api import ESTIMATION_JOINT_MARGIN as ESTIMATION_JOINT_MARGIN
from .api import estimate_force as estimate_force
from .api import estimation_config as estimation_config
from .api import warm_reference as warm_reference
from .api import estimate_joints as estimate_joints
from .calibrate import ModelCalibration as ModelCalibration
from .calibrate import calibrate_model as calibrate_model
from .calibrate import calibrate_offsets as calibrate_offsets
from .calibrate import calibrate_stiffness as calibrate_stiffness
from .mi import MIOptions as MIOptions
from .observe import Observation as Observation
from .observe import prepare as prepare_images
from .sphere import SphereEstimate as SphereEstimate
from .sphere import SphereOptions as SphereOptions
from .sphere import locate_sphere as locate_sphere
from .positioning import PositioningResult as PositioningResult
from .positioning import PositioningStep as PositioningStep
from .positioning import corrected_goal as corrected_goal
from .positioning import measure_sphere as measure_sphere
from .positioning import position_with_feedback as position_with_feedback
from .search import SearchOptions as SearchOptions
from .search import SilhouetteTable as SilhouetteTable
from .search import silhouette_table as silhouette_table
from .search import table_for as table_for
