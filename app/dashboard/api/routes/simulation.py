"""The simulated world: the load on the sphere and a spring wall it can touch."""

from __future__ import annotations

from fastapi import APIRouter

from app.contracts.commands import SimulationLoad, SimulationPublic, SimulationWall
from model.mechanics.contact import SpringWall

from ..deps import CommandsRobotDep, HubDep, MotionDep, TokenDep
from ._common import await_service, errors

router = APIRouter(prefix="/api/simulation", tags=["simulation"])


def _public(hub, motion) -> SimulationPublic:
    total = hub.motion.sim_force
    load, wall = motion.sim_environment()
    return SimulationPublic(
        simulated=total is not None, force_n=None if total is None else [float(x) for x in total],
        load_n=None if load is None else [float(x) for x in load], wall=None if wall is None else _wall_public(wall))


def _wall_public(wall: SpringWall) -> SimulationWall:
    return SimulationWall(point_m=[float(x) for x in wall.point], normal=[float(x) for x in wall.normal],
                          stiffness_n_m=float(wall.stiffness))


@router.get("", response_model=SimulationPublic)
def get_simulation(hub: HubDep, motion: MotionDep) -> SimulationPublic:
    """Whether the robot is simulated; the true external force on its sphere [N] (the load set
    plus a spring wall's push), the load set, the wall."""
    return _public(hub, motion)


@router.put("/load", response_model=SimulationPublic,
            responses=errors(401, 409, 413, 422, 503, e409="the robot is not simulated"))
async def put_load(body: SimulationLoad, motion: MotionDep, hub: HubDep, _auth: TokenDep,
                   _robot: CommandsRobotDep) -> SimulationPublic:
    """Hang a load on the simulated sphere (e.g. ``[0, 0, -0.3]``: a 30.6 g mass): the servos and
    the twin's images follow it, the estimators do not know it (the paper's load experiment)."""
    force = await await_service(motion.set_sim_load(body.force_n))
    out = _public(hub, motion)
    return out.model_copy(update={"load_n": [float(x) for x in force]})


@router.put("/wall", response_model=SimulationPublic,
            responses=errors(401, 409, 413, 422, 503, e409="the robot is not simulated"))
async def put_wall(body: SimulationWall, motion: MotionDep, hub: HubDep, _auth: TokenDep,
                   _robot: CommandsRobotDep) -> SimulationPublic:
    """Put a spring wall in the simulated world: a plane through ``point_m`` whose side along
    ``normal`` is free; the sphere's centre beyond it by ``d`` is pushed back with
    ``stiffness_n_m * d`` (at most 3 N: the wall then gives way). Its force adds to the load;
    servos and images follow it. One wall at a time: this one replaces the last."""
    wall = SpringWall.make(body.point_m, body.normal, body.stiffness_n_m)
    await await_service(motion.set_sim_wall(wall))
    return _public(hub, motion).model_copy(update={"wall": _wall_public(wall)})


@router.delete("/wall", response_model=SimulationPublic,
               responses=errors(401, 409, 503, e409="the robot is not simulated"))
async def delete_wall(motion: MotionDep, hub: HubDep, _auth: TokenDep, _robot: CommandsRobotDep) -> SimulationPublic:
    """Take the spring wall away."""
    await await_service(motion.set_sim_wall(None))
    return _public(hub, motion).model_copy(update={"wall": None})
