"""Teleoperation (pure): the master-to-robot mapping and the force channel's passivity.

:class:`TeleopMapping` and its functions (:mod:`.mapping`) turn a master's handle positions
into sphere targets and the sphere's force into the force the handle renders;
:func:`passivity_step` (:mod:`.passivity`) is Hannaford & Ryu's time-domain passivity
observer and controller on that force, run by a master at its own rate, on the one energy
:func:`held_work` (the work of the force held over the master's period); :func:`observe`,
:func:`active`, :func:`guard_gain` and :func:`generated` are the server's observer and guard of the same energy; :func:`fade` ramps the force
in and out; :func:`handle_velocity` and :func:`led` carry the handle ahead over the position
channel's lag (:mod:`.lead`).
"""

from .fade import FADE_S as FADE_S
from .fade import fade as fade
from .lead import DEFAULT_LEAD_S as DEFAULT_LEAD_S
from .lead import MAX_LEAD_S as MAX_LEAD_S
from .lead import handle_velocity as handle_velocity
from .lead import led as led
from .mapping import TeleopMapping as TeleopMapping
from .mapping import force_to_master as force_to_master
from .mapping import offset_for as offset_for
from .mapping import saturate as saturate
from .mapping import target_of as target_of
from .mapping import toward as toward
from .mapping import workspace_corners as workspace_corners
from .passivity import PassivityOptions as PassivityOptions
from .passivity import active as active
from .passivity import held_work as held_work
from .passivity import generated as generated
from .passivity import guard_gain as guard_gain
from .passivity import GUARD_FROM as GUARD_FROM
from .passivity import GUARD_TO as GUARD_TO
from .passivity import observe as observe
from .passivity import PassivityState as PassivityState
from .passivity import passivity_step as passivity_step
