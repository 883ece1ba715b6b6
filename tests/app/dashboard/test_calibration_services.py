"""The pieces behind calibration from the dashboard, on their own: the motion service takes a
new robot configuration, the saved calibrated configuration is the one a server starts with."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.dashboard.motion import MotionService, Refused
from app.dashboard.settings import Settings
from app.dashboard.setup import load_robot_config
from model import DEFAULT_CONFIG, save_config, solve

from ..conftest_helpers import wait_for
from .fakes import FakeRobot, make_hub, started_motion

D = math.radians


def test_a_new_configuration_is_what_the_motion_service_checks_and_solves():
    robot = FakeRobot(speed=D(200))
    hub, motion = started_motion(robot)
    try:
        goal = np.radians([90.0, 0.0, 0.0])  # safe on the default robot (stress under 3.0 GPa)
        assert np.allclose(motion.move_joints(goal).result(10), goal)
        wait_for(lambda: hub.motion.settled, 10, what="the goal")
        assert motion.move_joints(np.radians([0.0, 0.0, 0.0])).result(10) is not None
        wait_for(lambda: hub.motion.settled and np.allclose(hub.motion.q_present, 0, atol=D(0.2)), 10)
        strict = DEFAULT_CONFIG.replace(safety_factor=1.8, joint_offsets=(D(0.5), D(-0.3), D(0.4)))  # 2.0 GPa
        assert motion.set_config(strict).result(5) is strict
        assert "new robot configuration" in hub.motion.message
        with pytest.raises(Refused) as info:
            motion.move_joints(goal).result(10)
        assert "exceeds the safe limit 2.00 GPa" in info.value.reason
        # the model the state shows is the new one's at the present joints
        m = wait_for(lambda: (m := hub.motion).model.converged and m, 5)
        eq = solve(strict, m.q_present)
        assert np.max(np.abs(m.model.platform_position - eq.platform_position)) < 1e-6
        assert np.linalg.norm(solve(DEFAULT_CONFIG, m.q_present).platform_position - eq.platform_position) > 1e-4
    finally:
        motion.close()


def test_the_saved_calibrated_configuration_is_loaded_unless_a_file_is_given(tmp_path):
    settings = Settings(data_dir=tmp_path)
    assert load_robot_config(settings) == (DEFAULT_CONFIG, "design.md defaults")
    calibrated = DEFAULT_CONFIG.replace(joint_offsets=(0.01, -0.005, 0.008), stiffness_scale=1.02)
    save_config(calibrated, settings.saved_config_path)
    config, source = load_robot_config(settings)
    assert config == calibrated and config.calibrated and source == str(settings.saved_config_path)
    given = tmp_path / "given.toml"
    save_config(DEFAULT_CONFIG.replace(safety_factor=1.5), given)
    config, source = load_robot_config(settings.replace(config_file=given))
    assert config.safety_factor == 1.5 and source == str(given)


def test_on_real_cameras_a_session_just_grabs_and_keeps_the_live_previews_fresh(tmp_path):
    import time

    from app.contracts.calibration import CameraSessionCreate
    from app.dashboard.calibration import CalibrationService
    from app.dashboard.camera_session import CameraCalibrationService
    from app.dashboard.previews import PreviewService

    from .fakes import FakeCameras

    from app.dashboard.parts import RunsPart

    hub = make_hub()
    motion = MotionService(hub, FakeRobot(simulated=False), rate_hz=100.0)
    hub.publish(motion.initial_part())
    hub.publish(RunsPart(0, None, None, None, None, None, (), "", 0.0, None))  # no runs service here
    cams = FakeCameras()
    previews = PreviewService(hub, cams, rate_hz=0.2)
    motion.start()
    previews.start()
    sessions = CameraCalibrationService(hub, previews, CalibrationService(hub, previews, tmp_path / "c.json"),
                                        report_path=tmp_path / "r.json", holder=None)
    try:
        wait_for(lambda: hub.frames is not None, 5)
        time.sleep(0.5)
        idle = hub.frames.seq
        time.sleep(1.0)
        assert hub.frames.seq == idle  # nothing changes, no new preview
        s = sessions.create(CameraSessionCreate())
        assert not s.simulated_holder and "simulated" not in s.message
        time.sleep(1.0)
        assert hub.frames.seq >= idle + 2  # the person places the board by the live images
        grabs = cams.grabs
        s = sessions.capture().result(10)
        assert cams.grabs == grabs + 1
        (view,) = s.views
        assert view.reference and [c.found for c in view.cameras] == [False, False]
        assert all("no marker" in c.message for c in view.cameras)  # the fake cameras show no board
        sessions.discard()
        time.sleep(0.5)
        after = hub.frames.seq
        time.sleep(1.0)
        assert hub.frames.seq == after
    finally:
        sessions.close()
        previews.close()
        motion.close()


def test_a_saved_model_uncertainty_is_used_only_with_its_calibration_and_a_bad_one_is_ignored(tmp_path, caplog):
    import json

    from app.dashboard.settings import Settings
    from app.dashboard.setup import load_model_uncertainty
    from model.estimation.uncertainty import design_uncertainty, uncertainty_to_dict

    settings = Settings(data_dir=tmp_path, enable_scene=False)
    assert load_model_uncertainty(settings, 2) is None  # none saved: the design spread
    settings.saved_uncertainty_path.write_text(json.dumps(uncertainty_to_dict(design_uncertainty(2))))
    assert load_model_uncertainty(settings, 2) is not None
    other = Settings(data_dir=tmp_path, enable_scene=False, config_file=tmp_path / "other.toml")
    assert load_model_uncertainty(other, 2) is None  # another configuration: not its calibration
    settings.saved_uncertainty_path.write_text("{not json")
    assert load_model_uncertainty(settings, 2) is None
    assert "ignoring the saved model uncertainty" in caplog.text


def test_a_saved_model_calibration_record_is_shown_only_with_its_configuration(tmp_path, caplog):
    """The record a model calibration saves beside its configuration (when, which run, the residuals)
    is what the calibration card shows after a restart; with another configuration it is not."""
    import json

    from app.dashboard.calibration_in_use import calibration_in_use
    from app.dashboard.parts import SetupPart
    from app.dashboard.setup import load_model_record
    from model.imaging.camera import default_cameras

    settings = Settings(data_dir=tmp_path, enable_scene=False)
    record = {"made_at": 1_700_000_000.0, "run_id": "abc123", "mass_g": 50.0, "poses": 3,
              "joint_error_rms_deg_before": 0.41, "joint_error_rms_deg_after": 0.06, "fit_rms_px": 0.12}
    settings.saved_model_record_path.write_text(json.dumps(record))
    assert load_model_record(settings) is None  # a record without its configuration
    calibrated = DEFAULT_CONFIG.replace(joint_offsets=(0.01, -0.005, 0.008))
    save_config(calibrated, settings.saved_config_path)
    assert load_model_record(settings) == record
    assert load_model_record(settings.replace(config_file=tmp_path / "other.toml")) is None
    setup = SetupPart(calibrated, str(settings.saved_config_path), True, tuple(default_cameras()),
                      "nominal cameras of the simulated setup", model_record=record)
    model = calibration_in_use(setup).model
    assert model.calibrated and model.made_at == record["made_at"] and model.run_id == "abc123"
    assert model.joint_error_rms_deg_after == 0.06 and model.held_out_error_max_deg_after is None
    assert model.joint_offsets_deg == pytest.approx([math.degrees(v) for v in calibrated.joint_offsets], abs=1e-4)
    nominal = calibration_in_use(SetupPart(DEFAULT_CONFIG, "design.md defaults", False, tuple(default_cameras()),
                                           "nominal cameras of the simulated setup", model_record=record)).model
    assert not nominal.calibrated and nominal.made_at is None  # a nominal model has no calibration to tell
    settings.saved_model_record_path.write_text("{not json")
    assert load_model_record(settings) is None and "ignoring the saved model calibration record" in caplog.text
