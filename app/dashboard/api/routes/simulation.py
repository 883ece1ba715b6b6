from __future__ import annotations

from fastapi import APIRouter

from app.contracts.commands import SimulationLoad, SimulationPublic

from ..deps import CommandsRobotDep, HubDep, MotionDep, TokenDep
from ._common import await_service, errors

router = APIRouter(prefix="/api/simulation", tags=["simulation"])


@router.get("", response_model=SimulationPublic)
def get_simulation(hub: HubDep) -> SimulationPublic:
    """Whether the robot is simulated, and the external force on its sphere [N]."""
    load = hub.motion.sim_force
    return SimulationPublic(simulated=load is not None, force_n=None if load is None else [float(x) for x in load])


@router.put("/load", response_model=SimulationPublic,
            responses=errors(401, 409, 413, 422, 503, e409="the robot is not simulated"))
async def put_load(body: SimulationLoad, motion: MotionDep, _auth: TokenDep,
                   _robot: CommandsRobotDep) -> SimulationPublic:
    """Hang a load on the simulated sphere (e.g. ``[0, 0, -0.3]``: a 30.6 g mass): the servos and
    the twin's images follow it, the estimators do not know it (the paper's load experiment)."""
    force = await await_service(motion.set_sim_load(body.force_n))
    return SimulationPublic(simulated=True, force_n=[float(x) for x in force])
