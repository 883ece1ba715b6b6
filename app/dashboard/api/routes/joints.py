from __future__ import annotations

import math

from fastapi import APIRouter

from app.contracts.commands import JointsAccepted, JointsCommand

from ..deps import CommandsRobotDep, MotionDep, TokenDep
from ._common import await_service, errors

router = APIRouter(prefix="/api/joints", tags=["joints"])


@router.put("", response_model=JointsAccepted,
            responses=errors(401, 409, 413, 422, 503, e409="refused: unsafe path (the limit is named), stopped, "
                                                          "bus lost"))
async def put_joints(body: JointsCommand, motion: MotionDep, _auth: TokenDep,
                     _robot: CommandsRobotDep) -> JointsAccepted:
    """Move to a joint goal. Checked first (finite, inside the joint box, the straight path
    from the present joints inside the model's safe region: stress below yield / safety
    factor and a stable equilibrium); a refusal leaves the robot where it is and names how
    far it could go. The robot then moves at a bounded speed: follow it with GET /api/state
    (``joints.moving`` turns false once it is within the goal's tolerance)."""
    q = await await_service(motion.move_joints(body.radians()))
    return JointsAccepted(q_rad=[float(x) for x in q], q_deg=[math.degrees(float(x)) for x in q],
                          max_joint_speed_rad_s=motion.max_joint_speed)
