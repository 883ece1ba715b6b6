"""Vision-corrected positioning: the loop against a mismatched robot, and the sphere locator."""

import numpy as np
import pytest

from model import DEFAULT_CONFIG, InvalidRequest, solve
from model.estimation import (
    corrected_goal,
    locate_sphere,
    measure_sphere,
    position_with_feedback,
)
from model.imaging.twin import make_twin, twin_equilibrium, twin_images

CFG = DEFAULT_CONFIG


class MismatchedRobot:
    """A stand-in robot: its sphere sits where a stiffer, shifted copy of the model puts it."""

    def __init__(self, bias, scale=0.03):
        self.true_cfg = CFG.replace(stiffness_scale=1.0 + scale, joint_offsets=(0.004, -0.003, 0.002))
        self.bias = np.asarray(bias, float)
        self.q = None
        self.moves = 0

    def move_to(self, q):
        self.q = np.array(q)
        self.moves += 1

    def true_position(self):
        return np.asarray(solve(self.true_cfg, self.q).require_converged().platform_position) + self.bias

    def observe(self):
        return self.true_position()  # an unbiased measurement


def test_the_loop_puts_the_mismatched_robot_on_the_target_within_three_corrections():
    robot = MismatchedRobot(bias=(0.2e-3, -0.1e-3, 0.15e-3))
    target = np.array([0.008, -0.004, 0.135])
    r = position_with_feedback(CFG, target, robot.move_to, robot.observe, tolerance=1e-6)
    assert r.success, r.message
    assert 1 <= r.corrections <= 3 and robot.moves == r.corrections + 1
    assert r.open_loop_error > 1e-4  # the model alone misses by more than the paper's resolution
    assert np.linalg.norm(robot.true_position() - target) <= 1e-6
    assert r.error == pytest.approx(np.linalg.norm(r.measured - target))
    # every move is the inverse kinematics of its goal: the model's sphere at q is that goal
    for s in r.steps:
        assert np.linalg.norm(solve(CFG, s.q).platform_position - s.goal) < 1e-9


def test_the_loop_stops_when_the_corrected_goal_leaves_the_workspace():
    robot = MismatchedRobot(bias=(0.0, 0.0, -1.0e-3))  # the real sphere sits 1 mm low
    top = np.asarray(solve(CFG, np.zeros(3)).platform_position)  # the highest point of the model
    r = position_with_feedback(CFG, top - [0.0, 0.0, 0.2e-3], robot.move_to, robot.observe)
    assert not r.success and "cannot be reached" in r.message and r.corrections == 0


def test_a_correction_larger_than_allowed_is_refused():
    robot = MismatchedRobot(bias=(4e-3, 0.0, 0.0))
    r = position_with_feedback(CFG, (0.0, 0.0, 0.13), robot.move_to, robot.observe, max_correction=2e-3)
    assert not r.success and "max_correction" in r.message and robot.moves == 1


def test_corrected_goal_and_input_checks():
    assert np.allclose(corrected_goal([1.0, 2.0, 3.0], [0.0, 0.0, 0.0], [0.5, 0.0, -0.5], gain=0.5),
                       [0.75, 2.0, 3.25])
    with pytest.raises(InvalidRequest, match="tolerance"):
        position_with_feedback(CFG, (0, 0, 0.13), lambda q: None, lambda: np.zeros(3), tolerance=0.0)
    with pytest.raises(InvalidRequest, match="observe"):
        position_with_feedback(CFG, (0, 0, 0.13), lambda q: None, lambda: np.array([np.nan, 0, 0]))


@pytest.fixture(scope="module")
def twin_view():
    twin = make_twin(3, perturb=False)  # true cameras = the given ones: the locator's own accuracy
    q, F = np.radians([20.0, 50.0, 35.0]), np.array([0.1, 0.0, -0.3])
    eq = twin_equilibrium(twin, q, F)
    return twin, eq, twin_images(twin, q, F, rng=5, equilibrium=eq)


def test_the_sphere_is_located_from_its_silhouette_to_hundredths_of_a_millimetre(twin_view):
    twin, eq, images = twin_view
    truth = np.asarray(eq.platform_position)
    guess_eq = solve(CFG, eq.q + np.radians([0.8, -0.6, 0.7]), eq.force)  # a model about a millimetre off
    assert np.linalg.norm(guess_eq.platform_position - truth) > 0.5e-3
    est = measure_sphere(images, twin.cameras, guess_eq)
    assert est.reliable, est.message
    assert np.linalg.norm(est.position - truth) < 0.03e-3
    assert min(est.n_edges) > 100
    assert np.all(np.abs(np.array(est.apparent_radius) - CFG.platform_radius) < 0.05e-3)


def test_no_sphere_in_the_images_is_reported_unreliable(twin_view):
    twin, eq, images = twin_view
    blank = [np.full_like(im, 7) for im in images]
    est = locate_sphere(blank, twin.cameras, CFG.platform_radius, eq.platform_position)
    assert not est.reliable and "too few" in est.message
    with pytest.raises(InvalidRequest, match="images"):
        locate_sphere(images[:1], twin.cameras, CFG.platform_radius, eq.platform_position)


# --- servo ticks and cameras registered by the board ------------------------------------------
TICK = 2 * np.pi / 4096  # an XM430's command resolution


def test_a_goal_between_ticks_goes_to_the_lattice_corner_the_model_puts_nearest_it():
    from model import solve_ik
    from model.estimation.positioning import nearest_lattice_joints

    origin = np.array([0.3, 0.0, 0.7]) * TICK
    rng = np.random.default_rng(4)
    better = 0
    for _ in range(6):
        goal = np.asarray(solve(CFG, np.radians(rng.uniform(10, 70, 3))).platform_position) + rng.normal(0, 3e-5, 3)
        ik = solve_ik(CFG, goal)
        q, p_q = nearest_lattice_joints(CFG, ik, goal, TICK, origin, force=np.zeros(3), moment=np.zeros(3))
        assert np.allclose(p_q, solve(CFG, q).platform_position, atol=1e-9)
        k = (q - origin) / TICK
        assert np.allclose(k, np.round(k), atol=1e-9)  # whole ticks
        assert np.all(np.abs(q - ik.q) <= TICK + 1e-12)  # a corner of the IK solution's cell
        d = np.linalg.norm(solve(CFG, q).platform_position - goal)
        corners = [origin + np.where([(c >> j) & 1 for j in range(3)], np.ceil(k0), np.floor(k0)) * TICK
                   for k0 in [(ik.q - origin) / TICK] for c in range(8)]
        assert d <= min(np.linalg.norm(solve(CFG, c).platform_position - goal) for c in corners) + 1e-12
        rounded = origin + np.round((ik.q - origin) / TICK) * TICK  # what the servos would do alone
        better += d < np.linalg.norm(solve(CFG, rounded).platform_position - goal) - 1e-9
    assert better >= 1


def test_the_loop_commands_whole_ticks_when_given_the_servo_resolution():
    robot = MismatchedRobot(bias=(0.2e-3, -0.1e-3, 0.15e-3))
    target = np.array([0.008, -0.004, 0.135])
    r = position_with_feedback(CFG, target, robot.move_to, robot.observe, joint_step=TICK)
    assert r.success, r.message
    for s in r.steps:
        assert np.allclose(s.q / TICK, np.round(s.q / TICK), atol=1e-9)
    # one tick moves the sphere 0.06 to 0.1 mm: the best corner lands within half the paper's 0.1 mm
    assert np.linalg.norm(robot.true_position() - target) <= 0.05e-3
    with pytest.raises(InvalidRequest, match="joint_step"):
        position_with_feedback(CFG, target, robot.move_to, robot.observe, joint_step=-1.0)


def test_cameras_registered_by_the_board_on_its_fixture_put_the_real_sphere_within_0_1_mm():
    """The twin's cameras calibrated from rendered board views whose reference is on the fixture
    (what `trirod calibrate cameras` does), the model calibrated with those poses kept: the
    loop, with the servos' ticks, puts the twin's real sphere within the paper's 0.1 mm
    (with the nominal cameras it stays 0.2 to 0.4 mm off: docs/ik.md)."""
    import math

    import cv2

    from model.estimation import calibrate_model
    from model.imaging.board_render import render_board_view, session_poses
    from model.imaging.boards import CharucoBoard, detect_board
    from model.imaging.calibration import DEFAULT_FIXTURE, calibrate_from_detections
    from model.imaging.twin import Optics

    twin = make_twin(1)
    rng = np.random.default_rng(17)
    board = CharucoBoard()
    poses = session_poses(list(twin.cameras), board, 16, rng, partial_edges=True,
                          first=(DEFAULT_FIXTURE.R_world_board, DEFAULT_FIXTURE.t_world_board(board)))
    dets = [[detect_board(render_board_view(cam, board, R, t, optics=Optics(blur_sigma=1.0), rng=rng), board)
             for R, t in poses] for cam in twin.cameras]
    cams, _ = calibrate_from_detections(dets, board, DEFAULT_FIXTURE, names=[c.name for c in twin.cameras])
    for g, c in zip(cams, twin.cameras):
        rv, _ = cv2.Rodrigues(g.R_cam_world @ c.R_cam_world.T)
        assert math.degrees(np.linalg.norm(rv)) < 0.03 and np.linalg.norm(g.center_world - c.center_world) < 0.1e-3
    frames = [(twin_images(twin, np.radians(q), rng=10 + i), np.radians(q))
              for i, q in enumerate(((0, 0, 0), (25, 5, 15), (10, 30, 20)))]
    cal = calibrate_model(frames, [], cams, CFG, refine_cameras=False)
    for a, b in zip(cal.cameras, cams):  # the registered poses are kept
        assert np.array_equal(a.tvec, b.tvec) and np.array_equal(a.rvec, b.rvec)

    state = {}

    def move_to(q):
        state["q"] = np.round(np.asarray(q) / TICK) * TICK  # the servos' own rounding of any goal
        state["eq"] = twin_equilibrium(twin, state["q"])

    def observe():
        ims = twin_images(twin, state["q"], rng=99, equilibrium=state["eq"])
        est = measure_sphere(ims, cams, solve(cal.config, state["q"]))
        assert est.reliable, est.message
        return est.position

    target = np.asarray(solve(CFG, np.radians([30.0, 45.0, 20.0])).platform_position)
    r = position_with_feedback(cal.config, target, move_to, observe, joint_step=TICK)
    assert r.success, r.message
    assert r.corrections <= 3
    assert np.linalg.norm(state["eq"].platform_position - target) <= 0.1e-3
