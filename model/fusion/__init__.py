"""Force fusion (pure): servo currents and vision in one Kalman filter, and the stream message.

:class:`ForceFusion` (state and noise models in its module and ``docs/fusion.md``),
:class:`ForceMessage` (the wire format of the force stream, one definition) and
:class:`ForcePublisher` (what a control loop calls each period).
"""

from .kalman import CurrentsMeasurement as CurrentsMeasurement
from .kalman import ForceFusion as ForceFusion
from .kalman import FusedForce as FusedForce
from .kalman import FusionOptions as FusionOptions
from .kalman import VisionMeasurement as VisionMeasurement
from .kalman import vision_measurement as vision_measurement
from .messages import FORCE_MESSAGE_SCHEMA as FORCE_MESSAGE_SCHEMA
from .messages import ForceBand as ForceBand
from .messages import ForceMessage as ForceMessage
from .messages import ForceVerdict as ForceVerdict
from .messages import ServoModel as ServoModel
from .messages import force_verdict as force_verdict
from .messages import VisionReport as VisionReport
from .publisher import ForcePublisher as ForcePublisher
