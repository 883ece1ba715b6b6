"""``trirod calibrate servos``: current offsets, torque constants and friction of the servos.

On the simulated robot by default (the twin's rods, realistic servo units, run on a virtual
clock: the ~45 s of motion take a few seconds); on a real bus with ``--serial-port``, where
the operator hangs each known mass when asked. Writes the servo calibration file (JSON, SI,
:mod:`model.servo.calibration`) that the force-from-currents estimator reads.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import sys

from model.errors import InvalidRequest


def add_parser(cal_sub: argparse._SubParsersAction) -> None:
    p = cal_sub.add_parser("servos", help="servo current offsets, torque constants and friction "
                                          "(unloaded and with known hanging masses)")
    p.add_argument("-o", "--output", required=True, metavar="SERVOS.json", help="servo calibration file to write")
    p.add_argument("--serial-port", metavar="PORT", help="real servo bus (device or pyserial URL); default: the "
                                                         "simulated robot")
    p.add_argument("--baud", type=int, default=1_000_000, help="bus baud rate (default 1000000)")
    p.add_argument("--config", metavar="ROBOT.toml", help="robot configuration (default: nominal)")
    p.add_argument("--masses-g", type=float, nargs="+", default=[50.0, 200.0], metavar="G",
                   help="known hanging masses [g] (default 50 200)")
    p.add_argument("--poses-deg", type=float, nargs="+", metavar="Q",
                   help="poses as joint triples [deg] (default: three poses spanning the rods' torques)")
    p.add_argument("--quick", action="store_true", help="two poses, one mass, one speed (a smoke run)")
    p.add_argument("--twin-seed", type=int, default=0, help="simulated robot: twin and servo units (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_calibrate_servos)


def _plan(args: argparse.Namespace):
    from hardware.servo_calibration import CalibrationPlan

    kw = {}
    if args.poses_deg:
        if len(args.poses_deg) % 3:
            raise InvalidRequest("--poses-deg: give joint angles in triples (Q1 Q2 Q3 ...)")
        kw["poses"] = tuple(tuple(math.radians(x) for x in args.poses_deg[i:i + 3])
                            for i in range(0, len(args.poses_deg), 3))
    masses = [m / 1000.0 for m in args.masses_g]
    if args.quick:
        kw.setdefault("poses", CalibrationPlan().poses[::2])
        masses = masses[-1:]
        kw["speeds"] = (math.radians(12.0),)
        kw["hold_s"] = 0.4
    return CalibrationPlan(masses_kg=tuple(masses), **kw)


def _calibrate_servos(args: argparse.Namespace) -> int:
    import time

    from hardware import make_simulated_robot, open_robot
    from hardware.virtual_clock import VirtualClock
    from hardware.servo_calibration import (
        operator_hanger,
        run_servo_calibration,
        simulated_hanger,
    )
    from model import DEFAULT_CONFIG, load_config
    from model.servo.calibration import save_servo_calibration

    config = load_config(args.config) if args.config else DEFAULT_CONFIG
    plan = _plan(args)
    created = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    say = (lambda m: print(m, file=sys.stderr, flush=True)) if not args.json else (lambda m: None)
    if args.serial_port:
        robot = open_robot(args.serial_port, config=config)
        clock, sleep = time.monotonic, time.sleep

        def ask(what: str) -> None:
            print(f"{what}, then press Enter", file=sys.stderr, flush=True)
            sys.stdin.readline()

        hang = operator_hanger(ask)
        source = f"serial:{args.serial_port}"
    else:
        vc = VirtualClock(1000.0)
        robot = make_simulated_robot(config, cameras=False, twin_seed=args.twin_seed, clock=vc, safe_region=None)
        clock, sleep = vc, vc.sleep
        hang = simulated_hanger(robot, config, settle=lambda: vc.sleep(0.2))
        source = "simulated"
    say(f"servo calibration on {source}: {len(plan.poses)} poses, masses "
        f"{[round(m * 1e3, 3) for m in plan.masses_kg]} g, about {plan.duration_s:.0f} s of motion")
    t0 = time.perf_counter()
    try:
        cal = run_servo_calibration(robot, config, plan, hang=hang, source=source, created=created,
                                    clock=clock, sleep=sleep, progress=say)
        truth = None
        if robot.simulator is not None and robot.simulator.simulator is not None:
            truth = [{"current_offset_a": u.current_offset, "torque_constant_nm_per_a": u.torque_constant,
                      "coulomb_nm": u.coulomb, "viscous_nm_s_per_rad": u.viscous}
                     for u in robot.simulator.simulator.servo_params]
    finally:
        robot.close()
    save_servo_calibration(cal, args.output)
    if args.json:
        out = {"output": args.output, "time_s": time.perf_counter() - t0, **cal.to_dict()}
        if truth is not None:
            out["simulation_truth"] = truth
        print(json.dumps(out, indent=2))
        return 0
    print(f"wrote {args.output} ({source}, {time.perf_counter() - t0:.1f} s)")
    print("servo   offset [mA]   kt [N m/A]   Coulomb [mN m]   friction sd [mN m]   noise [mA]")
    for i, s in enumerate(cal.servos):
        print(f"  {i + 1}     {s.current_offset * 1e3:8.2f}      {s.torque_constant:7.3f}       "
              f"{s.coulomb * 1e3:7.1f}            {s.friction_sd * 1e3:6.1f}            {s.current_noise * 1e3:5.2f}")
    return 0
