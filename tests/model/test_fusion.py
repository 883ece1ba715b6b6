"""The force fusion filter: consistency (NEES) on runs drawn from its stated models, vision
latency (fused at the capture time, as if it had come in order), occlusion and gating, and
the stream message against its schema."""

from __future__ import annotations

import json

import jsonschema
import numpy as np
import pytest

from model.errors import InvalidRequest
from model.fusion import (
    FORCE_MESSAGE_SCHEMA,
    CurrentsMeasurement,
    ForceBand,
    ForceFusion,
    ForceMessage,
    FusionOptions,
    VisionMeasurement,
    VisionReport,
    vision_measurement,
)

# d(servo torques)/d(force) of the default robot at q = (15, 30, 20) deg [m]
J = np.array([[0.0574, -0.0007, -0.0166], [-0.0252, 0.0444, -0.0242], [-0.0267, -0.0485, -0.0193]])
DT = 0.01
WHITE = (1.578 * 2.69e-3) ** 2 * (1 + 1 / 12)
FRICTION_SLIDE = 0.005**2
FRICTION_REST = 0.06**2
BIAS = 0.006**2
VISION_SD = 0.005


def simulate(rng, opts: FusionOptions, n: int = 400, vision_period: int = 10, latency: int = 20,
             drop: set[int] | None = None):
    """A run drawn from the filter's own process and measurement models; yields per step the
    measurement, the vision estimates arriving at that step and the true force."""
    f = rng.normal(0, opts.initial_force_sd, 3)
    r = rng.normal(0, np.sqrt(FRICTION_REST), 3)
    m = rng.normal(0, np.sqrt(BIAS), 3)
    moving = np.zeros(3, bool)
    direction = np.zeros(3, int)
    truth, pending = [], {}
    for k in range(n):
        t = 10.0 + k * DT
        # each servo switches between resting and moving (in a random direction) now and then
        reset = np.zeros(3, bool)
        for i in range(3):
            if rng.random() < 0.03:
                moving[i] = not moving[i]
                if moving[i]:
                    d = int(rng.choice([-1, 1]))
                    reset[i] = True
                    direction[i] = d
            elif moving[i] and rng.random() < 0.01:
                direction[i] = -direction[i]
                reset[i] = True
        speed = np.where(moving, 0.3, 0.0)
        dq = speed * DT
        w = rng.normal(0, opts.force_rate_sd * np.sqrt(DT), 3)
        f = f + w
        for i in range(3):
            if not moving[i]:
                r[i] += -J[i] @ w + rng.normal(0, opts.stuck_walk_sd * np.sqrt(DT))
            else:
                r[i] += rng.normal(0, opts.friction_walk_sd * np.sqrt(dq[i]))
            if reset[i]:
                r[i] = rng.normal(0, np.sqrt(FRICTION_SLIDE))
        m = m + rng.normal(0, np.sqrt(opts.mismatch_walk_sd**2 * dq + opts.mismatch_time_sd**2 * DT))
        noise_var = np.full(3, WHITE)  # (a resting servo's reading is not used by the filter)
        z = J @ f + r + m + rng.normal(0, np.sqrt(noise_var))
        meas = CurrentsMeasurement(t, z, J, np.full(3, WHITE), np.where(reset, FRICTION_SLIDE, FRICTION_REST) if k
                                   else np.full(3, FRICTION_REST), np.full(3, BIAS), moving.copy(), reset, speed)
        if k % vision_period == 0 and not (drop and k in drop):
            cov = VISION_SD**2 * np.eye(3)
            pending[k + latency] = VisionMeasurement(t, f + rng.normal(0, VISION_SD, 3), cov)
        truth.append(f.copy())
        yield meas, pending.pop(k, None), f.copy()


def test_nees_of_runs_drawn_from_the_models_is_chi_square() -> None:
    opts = FusionOptions(step_nis=1e9)  # the runs' force is a pure random walk: no step detection
    rng = np.random.default_rng(11)
    runs, n = 16, 250
    nees = np.zeros((runs, n))
    for j in range(runs):
        ff = ForceFusion(opts)
        for k, (meas, vis, f) in enumerate(simulate(rng, opts, n)):
            ff.update_currents(meas)
            if vis is not None:
                assert ff.add_vision(vis)
            est = ff.estimate()
            e = est.force - f
            nees[j, k] = e @ np.linalg.solve(est.covariance, e)
    mean = nees[:, 50:].mean()
    # 3 degrees of freedom; 16 runs x 200 correlated steps: the mean within about 12 %
    assert 2.6 < mean < 3.4, mean
    # and at any time the run average stays inside a two-sided 99 % band of chi2(48)/16
    per_time = nees[:, 50:].mean(axis=0)
    assert np.mean((per_time > 1.6) & (per_time < 4.8)) > 0.95


def _replay(events):
    ff = ForceFusion()
    for kind, m in events:
        (ff.update_currents if kind == "c" else ff.add_vision)(m)
    return ff.estimate()


def test_a_late_vision_estimate_is_fused_at_its_capture_time() -> None:
    rng = np.random.default_rng(3)
    late, in_order = [], []
    for meas, vis, _ in simulate(rng, FusionOptions(), n=120, vision_period=10, latency=25):
        late.append(("c", meas))
        if vis is not None:
            late.append(("v", vis))
    # the same measurements, each vision estimate given right after the reading it was captured at
    cur = [m for k, m in late if k == "c"]
    vis = [m for k, m in late if k == "v"]
    for m in cur:
        in_order.append(("c", m))
        in_order.extend(("v", v) for v in vis if v.time == m.time)
    a, b = _replay(late), _replay(in_order)
    assert np.allclose(a.force, b.force, atol=1e-10) and np.allclose(a.covariance, b.covariance, atol=1e-12)
    # fusing on arrival instead (as if captured then) would differ
    arrival = [(k, m if k == "c" else VisionMeasurement(cur[min(i, len(cur) - 1)].time, m.force, m.covariance))
               for i, (k, m) in enumerate(late)]
    assert not np.allclose(_replay(arrival).force, a.force, atol=1e-6)


def test_a_load_hung_while_moving_is_followed_by_the_currents() -> None:
    """Sliding servos show a load change at once: the currents' innovations open the force's
    random walk, and the estimate follows within 0.1 s (no vision in this run)."""
    rng = np.random.default_rng(8)
    ff = ForceFusion()
    f_true = np.zeros(3)
    fz = []
    for k in range(300):
        t = k * DT
        if k == 150:
            f_true = np.array([0.0, 0.0, -0.5])
        z = J @ f_true + rng.normal(0, np.sqrt(WHITE), 3)
        fz.append(ff.update_currents(CurrentsMeasurement(t, z, J, np.full(3, WHITE), np.full(3, FRICTION_SLIDE),
                                                         np.full(3, BIAS), np.ones(3, bool), np.zeros(3, bool),
                                                         np.full(3, 0.2))).force[2])
    fz = np.asarray(fz)
    assert abs(fz[100:150].mean()) < 0.05
    assert fz[160] < -0.4  # seen within 0.1 s
    # most of the change goes to the force: without vision the channels' biases are known only
    # to their priors (5-6 mN m here), so a fifth of a 10-24 mN m change goes to them
    assert abs(fz[170:].mean() + 0.5) < 0.12 and np.all(np.abs(fz[170:] + 0.5) < 0.17)


def _static(ff: ForceFusion, t: float, z: np.ndarray, moving: bool = False):
    mv = np.full(3, moving)
    return ff.update_currents(CurrentsMeasurement(t, z, J, np.full(3, WHITE), np.full(3, FRICTION_REST), np.full(3, BIAS),
                                           mv, np.zeros(3, bool), np.zeros(3)))


def test_occlusion_keeps_the_estimate_and_says_vision_is_missing() -> None:
    f_true = np.array([0.0, 0.0, -0.4])
    z = J @ f_true + np.array([0.01, -0.02, 0.015])  # the stuck friction's offset
    ff = ForceFusion()
    t = 0.0
    rng = np.random.default_rng(5)
    errs = {"seen": [], "occluded": []}
    for k in range(600):
        t += DT
        out = _static(ff, t, z + rng.normal(0, np.sqrt(WHITE), 3))
        occluded = 200 <= k < 400  # 2 s
        if k % 10 == 0:
            v = VisionMeasurement(t, f_true + rng.normal(0, VISION_SD, 3), VISION_SD**2 * np.eye(3),
                                  reliable=not occluded, message="rod 2 seen at 10 % of its nodes" if occluded else "")
            ok = ff.add_vision(v)
            assert ok == (not occluded)
        est = ff.estimate()
        if k >= 100:
            errs["occluded" if occluded else "seen"].append(np.linalg.norm(est.force - f_true))
        # at rest the servos' currents are not used: the estimate rests on vision, and holds
        if occluded and k % 10 == 1:
            assert "unreliable" in est.vision_rejected and out.sources == ()
        if not occluded and k % 10 == 1 and k > 0:
            assert out.sources == ("vision",)
    assert max(errs["occluded"]) <= 2.0 * max(errs["seen"]) + 1e-3


def test_an_outlier_is_gated_and_a_confirmed_step_is_taken() -> None:
    ff = ForceFusion()
    t = 0.0
    for k in range(100):
        t += DT
        _static(ff, t, np.zeros(3))
        if k % 10 == 0:
            ff.add_vision(VisionMeasurement(t, np.zeros(3), VISION_SD**2 * np.eye(3)))
    t += DT
    _static(ff, t, np.zeros(3))
    # 3 N off 10 ms after a frame: the force's random walk (0.5 N/sqrt(s)) cannot explain it
    assert not ff.add_vision(VisionMeasurement(t, np.array([3.0, 0, 0]), VISION_SD**2 * np.eye(3)))
    assert "gate" in ff.estimate().vision_rejected
    assert abs(ff.estimate().force[0]) < 0.01
    assert ff.estimate().std[0] > 1.5  # until the next estimate decides, the 2-sigma band covers the candidate too
    t += DT
    _static(ff, t, np.zeros(3))
    assert ff.add_vision(VisionMeasurement(t, np.array([0.0, 0, 0.002]), VISION_SD**2 * np.eye(3)))  # back to normal
    assert ff.estimate().std[0] < 0.02  # an outlier after all: the band narrows again
    # a real step: two estimates in a row agree on it
    for _ in range(2):
        t += DT
        _static(ff, t, np.zeros(3))
        ff.add_vision(VisionMeasurement(t, np.array([0.0, 0.0, -3.0]), VISION_SD**2 * np.eye(3)))
    assert ff.counts["vision_steps"] == 1
    assert abs(ff.estimate().force[2] + 3.0) < 0.02


def test_readings_must_come_in_order() -> None:
    ff = ForceFusion()
    _static(ff, 1.0, np.zeros(3))
    with pytest.raises(InvalidRequest, match="in order"):
        _static(ff, 1.0, np.zeros(3))
    assert not ff.add_vision(VisionMeasurement(-5.0, np.zeros(3), np.eye(3)))
    assert "too old" in ff.estimate().vision_rejected


def test_message_json_follows_its_schema_and_round_trips() -> None:
    band = ForceBand(np.array([0.01, -0.02, -0.3]), np.diag([1e-4, 2e-4, 3e-4]))
    vis = VisionReport(band, 99.8, (2,), True, False, "outside the gate")
    for cur, v in ((band, vis), (None, None)):
        msg = ForceMessage(7, 100.0, 1.7e9, band, cur, (True, False, True) if cur else None, v, ("currents",), 0.2,
                           np.radians([10.0, 20, 30]))
        d = json.loads(msg.to_json())
        jsonschema.validate(d, FORCE_MESSAGE_SCHEMA)
        back = ForceMessage.from_dict(d)
        assert back.seq == 7 and np.allclose(back.fused.force, band.force) and back.sources == ("currents",)
        assert np.allclose(d["fused"]["sd_n"], np.sqrt([1e-4, 2e-4, 3e-4]))
    d["extra"] = 1
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(d, FORCE_MESSAGE_SCHEMA)


def test_the_documented_schema_is_the_code_s() -> None:
    """docs/force_message.schema.json is FORCE_MESSAGE_SCHEMA (regenerate it when the message changes)."""
    from pathlib import Path

    doc = Path(__file__).resolve().parents[2] / "docs" / "force_message.schema.json"
    assert json.loads(doc.read_text()) == FORCE_MESSAGE_SCHEMA


def test_untared_vision_at_one_pose_is_not_averaged_below_its_model_mismatch() -> None:
    """An untared estimate carries the model's static mismatch (the same at one pose): a hundred
    of them at rest leave the band at that mismatch, while tared ones narrow it to theirs."""
    opts = FusionOptions()
    for tared, at_least, at_most in ((False, 0.9 * opts.vision_floor_untared, 1.1 * opts.vision_floor_untared),
                                     (True, 0.0, 0.01)):
        ff = ForceFusion(opts)
        t = 0.0
        for k in range(1000):
            t += DT
            _static(ff, t, np.zeros(3))
            if k % 10 == 0:
                ff.add_vision(VisionMeasurement(t, np.array([0.0, 0.0, -0.3]), VISION_SD**2 * np.eye(3), tared=tared))
        sd = ff.estimate().std
        assert np.all(sd >= at_least) and np.all(sd <= at_most), (tared, sd)


def test_with_nothing_measured_the_band_opens_back_to_the_prior() -> None:
    """A held estimate does not keep its narrow band: a second after the last measurement the
    force's random walk opens (a load may be hung at any moment), up to the prior's sd."""
    opts = FusionOptions()
    ff = ForceFusion(opts)
    t = 0.0
    for k in range(100):
        t += DT
        _static(ff, t, np.zeros(3))
        if k % 10 == 0:
            ff.add_vision(VisionMeasurement(t, np.array([0.0, 0.0, -0.3]), VISION_SD**2 * np.eye(3)))
    narrow = ff.estimate().std
    assert np.all(narrow < 0.01)
    sds = []
    for _ in range(500):  # 5 s without vision, the servos at rest
        t += DT
        sds.append(_static(ff, t, np.zeros(3)).std.max())
    assert sds[int(0.5 / DT)] < 0.02  # within the first second: the slow random walk only
    assert sds[-1] == pytest.approx(opts.initial_force_sd, rel=0.01)  # then back to the prior, not beyond
    assert np.all(np.diff(sds) >= -1e-12)


@pytest.mark.parametrize("white, opens", [(WHITE, False), (1.0, True)])
def test_currents_that_say_nothing_of_the_force_do_not_keep_a_vision_estimate_narrow(white, opens) -> None:
    """While the servos move the currents count as observing the force only where they resolve
    it: sliding servos' currents (mN m noise) do, and the band stays narrow; a streamed
    motion's (each goal's acceleration burst in them, here sd 1 N m) do not, and a second after
    the last vision estimate its band opens as if nothing were measured (it did not: a held
    0.3 N kept a 5 mN band for as long as the robot moved)."""
    ff = ForceFusion()
    t, f = 0.0, np.array([0.0, 0.0, -0.3])
    for k in range(100):
        t += DT
        _static(ff, t, J @ f)
        if k % 10 == 0:
            ff.add_vision(VisionMeasurement(t, f, VISION_SD**2 * np.eye(3)))
    assert np.all(ff.estimate().std < 0.01)
    rng = np.random.default_rng(3)
    for _ in range(300):  # 3 s of motion without vision
        t += DT
        z = J @ f + rng.normal(0, np.sqrt(white), 3)
        out = ff.update_currents(CurrentsMeasurement(t, z, J, np.full(3, white), np.full(3, FRICTION_SLIDE + white),
                                                     np.full(3, BIAS), np.ones(3, bool), np.zeros(3, bool),
                                                     np.full(3, 0.2)))
    if opens:
        assert out.std.max() > 0.3  # the 2-sd band is wider than the 0.3 N it held: no claim
    else:
        assert out.std.max() < 0.05 and abs(out.force[2] + 0.3) < 0.05


def _untared(force, q, sd=0.1):
    """An untared vision estimate as the estimator gives it (its covariance holding the mismatch)."""
    from types import SimpleNamespace

    return SimpleNamespace(force=np.asarray(force, float), covariance=sd**2 * np.eye(3), tared=False, converged=True,
                           reliable=True, message="", q=np.asarray(q, float))


def test_the_tare_map_tares_untared_vision_where_it_covers_the_joints() -> None:
    """An untared estimate reads f + b(q): with a map of b the filter takes off b(q) and
    measures f to the map's band there and 3 % of the force (the contact felt away from any
    reference); off the map
    the estimate stays untared, its mismatch the filter's bias state."""
    from model.estimation.tare_map import fit_tare_map, survey_joints

    q = survey_joints(np.radians([20.0] * 3), np.radians([40.0] * 3), 3)
    bias = np.array([0.07, -0.15, -0.02]) + 0.02 * np.sin(3 * q)  # smooth, tens of mN about 0.1 N
    tmap = fit_tare_map(q, bias + 0.001 * np.random.default_rng(0).standard_normal(q.shape))
    at = np.radians([31.0, 26.0, 35.0])
    b_at = np.array([0.07, -0.15, -0.02]) + 0.02 * np.sin(3 * at)
    f_true = np.array([-0.9, 0.0, 0.0])
    v = vision_measurement(_untared(f_true + b_at, at), 1.0, tare_map=tmap)
    assert v.tare == "map" and v.tared
    assert np.allclose(v.force, f_true, atol=0.01)
    # the map's band and 3 % of the force (what grows with the load), not the estimate's 0.1 N
    sd = np.sqrt(np.diag(v.covariance))
    assert np.all(sd < 0.04) and np.all(sd >= FusionOptions().vision_map_scale_sd * 0.9)
    ff = ForceFusion()
    t = 0.0
    for k in range(200):
        t += DT
        _static(ff, t, np.zeros(3))
        if k % 20 == 0:
            assert ff.add_vision(vision_measurement(_untared(f_true + b_at, at), t, tare_map=tmap))
    est = ff.estimate()
    assert np.allclose(est.force, f_true, atol=0.01) and np.all(est.std < 0.04)
    far = vision_measurement(_untared(f_true + b_at, np.radians([80.0, 80.0, 80.0])), 1.0, tare_map=tmap)
    assert far.tare == "none" and not far.tared and np.allclose(far.force, f_true + b_at)
