"""``trirod calibrate model`` end to end: a perturbed-twin dataset made with the CLI (half
resolution, a 50 g hanging mass at every pose), calibrated, then used by ``trirod estimate``.

The offsets the fit recovers are the model's best ones, not exactly the twin's: they also
absorb its other mismatches (rod lengths, attachments), ~0.2-0.3 deg on one joint whatever
the resolution; the library's own test allows 0.35 deg. What matters is checked too: the
joints (within 0.15 deg, as in the library's test) and the tared fz (3 % of the 50 g load:
at half resolution ~2 %, 9 mN) at a configuration not used for calibration.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.cli import main
from model import load_config
from model.imaging.camera import default_cameras, load_cameras, save_cameras

SEED = 0
SCALE = "0.5"
POSES = (("0", "0", "0"), ("25", "5", "15"), ("10", "30", "20"))
TEST_Q_DEG = (35.0, 20.0, 10.0)


def _make(out, poses, *extra):
    args = ["dataset", "make", "-o", str(out), "--seed", str(SEED), "--scale", SCALE, "--mass-g", "50", *extra]
    for p in poses:
        args += ["--q-deg", *p]
    assert main(args) == 0
    return out


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    root = tmp_path_factory.mktemp("calmodel")
    ds = _make(root / "cal", POSES)
    test = _make(root / "test", [tuple(map(str, TEST_Q_DEG))])
    return root, ds, test


def _run_json(capsys, argv):
    capsys.readouterr()
    rc = main(argv)
    out = capsys.readouterr().out
    return rc, json.loads(out.strip().splitlines()[-1])


def test_calibrate_model_from_a_dataset(calibrated, capsys):
    root, ds, test = calibrated
    index = json.loads((ds / "index.json").read_text())
    assert [s.get("mass_g") for s in index["samples"]] == [None, 50.0] * 3
    assert index["samples"][1]["reference"] == 0 and index["samples"][1]["force_n"][2] == pytest.approx(-0.4905)

    out = root / "robot.toml"
    rc, res = _run_json(capsys, ["calibrate", "model", "--dataset", str(ds), "-o", str(out), "--json"])
    assert rc == 0
    assert res["n_unloaded"] == 3 and res["n_loaded"] == 3 and res["stiffness_calibrated"]
    assert res["refined_cameras"] is True and res["cameras_registered"] is False  # nominal poses: fitted too
    cfg = load_config(out)
    cams = load_cameras(root / "robot.cams.json")
    assert res["cameras_output"] == str(root / "robot.cams.json") and [c.size for c in cams] == [(round(2560 * float(SCALE)), round(1920 * float(SCALE)))] * 2
    true_offsets = np.degrees(json.loads((ds / "twin.json").read_text())["true_config"]["joint_offsets"])
    err = np.asarray(res["joint_offsets_deg"]) - true_offsets
    report = []
    report.append(("offsets [deg]", res["joint_offsets_deg"], "true", true_offsets, "error", err,
          "EI scale", res["stiffness_scale"], "RMS px", res["rms_px"]))
    np.testing.assert_allclose(np.degrees(cfg.joint_offsets), res["joint_offsets_deg"], atol=1e-9)
    assert cfg.stiffness_scale == pytest.approx(res["stiffness_scale"])
    assert np.max(np.abs(err)) < 0.35 and res["rms_px"] < float(SCALE)
    assert 0.95 < cfg.stiffness_scale < 1.05

    # the calibrated files at a configuration the calibration did not see
    tidx = json.loads((test / "index.json").read_text())["samples"]
    images = [str(test / n) for n in tidx[0]["images"]]
    loaded = [str(test / n) for n in tidx[1]["images"]]
    q0 = [str(v + 1.0) for v in TEST_Q_DEG]
    nominal = ["--calib", str(test / "cams.json")]
    calib = ["--calib", str(root / "robot.cams.json"), "--config", str(out)]
    assert res["uncertainty_output"] == str(root / "robot.uncertainty.json")
    with_u = [*calib, "--uncertainty", res["uncertainty_output"]]
    errs, sds = {}, {}
    for name, files in (("nominal", nominal), ("calibrated", calib), ("calibrated, its uncertainty", with_u)):
        rc, est = _run_json(capsys, ["estimate", "joints", "--images", *images, *files, "--q0-deg", *q0, "--json"])
        assert rc == 0
        errs[name] = np.max(np.abs(np.asarray(est["q_deg"]) - TEST_Q_DEG))
        sds[name] = np.max(est["q_std_deg"])
    report.append(("held-out joints, max error [deg]:", errs, "max sd [deg]:", sds))
    assert errs["calibrated"] < 0.15 and errs["calibrated"] < errs["nominal"]
    # with what the calibration left of the model's errors, the sd narrows and still covers
    assert sds["calibrated, its uncertainty"] < 0.5 * sds["calibrated"]
    assert errs["calibrated, its uncertainty"] < 3 * sds["calibrated, its uncertainty"]
    rc, f = _run_json(capsys, ["estimate", "force", "--images", *loaded, "--reference-images", *images, *calib,
                               "--q-deg", *map(str, TEST_Q_DEG), "--z-only", "--json"])
    report.append(("held-out fz [N]:", f["force_n"][2], "true", tidx[1]["force_n"][2]))
    with capsys.disabled():
        for line in report:
            print(*line)
    assert rc == 0 and abs(f["force_n"][2] - tidx[1]["force_n"][2]) < 0.03 * 0.4905

    capsys.readouterr()
    assert main(["calibrate", "model", "--dataset", str(ds), "-o", str(root / "r2.toml"),
                 "--cameras-out", str(root / "c2.json")]) == 0
    text = capsys.readouterr().out
    assert "joint offsets" in text and "EI scale" in text and "residual RMS" in text
    assert (root / "r2.toml").is_file() and (root / "c2.json").is_file()


def test_registered_camera_poses_are_kept_unless_asked(calibrated, tmp_path, capsys):
    """A calibration file from `trirod calibrate cameras` (its entry names the board's fixture):
    the poses are the robot frame's own, kept by default and written out with the entry."""
    _, ds, _ = calibrated
    data = json.loads((ds / "cams.json").read_text())
    data["calibration"] = {"board": {"type": "charuco"},
                           "fixture": {"center_m": [0.0, 0.0, 0.08], "rotation_vector": [0.0, 0.0, 0.0]}}
    reg = tmp_path / "registered.json"
    reg.write_text(json.dumps(data))
    rc, res = _run_json(capsys, ["calibrate", "model", "--dataset", str(ds), "--calib", str(reg),
                                 "-o", str(tmp_path / "r.toml"), "--json"])
    assert rc == 0 and res["refined_cameras"] is False and res["cameras_registered"] is True
    assert res["camera_rotation_deg"] == [[0.0] * 3] * 2 and res["camera_translation_mm"] == [[0.0] * 3] * 2
    out = json.loads((tmp_path / "r.cams.json").read_text())
    assert out["calibration"] == data["calibration"]
    assert [c["rvec"] for c in out["cameras"]] == [c["rvec"] for c in data["cameras"]]
    capsys.readouterr()
    assert main(["calibrate", "model", "--dataset", str(ds), "--calib", str(reg), "-o", str(tmp_path / "r3.toml")]) == 0
    assert "camera poses kept (registered to the robot by the board on its fixture)" in capsys.readouterr().out
    rc, res = _run_json(capsys, ["calibrate", "model", "--dataset", str(ds), "--calib", str(reg),
                                 "-o", str(tmp_path / "r2.toml"), "--refine-cameras", "--json"])
    assert rc == 0 and res["refined_cameras"] is True
    assert "calibration" not in json.loads((tmp_path / "r2.cams.json").read_text())  # no longer the fixture's


def test_calibrate_model_errors_are_one_line(calibrated, tmp_path, capsys):
    _, ds, _ = calibrated
    out = str(tmp_path / "r.toml")
    cases = []
    cases.append(["--dataset", str(tmp_path / "nothing")])  # no index.json
    few = tmp_path / "few"
    few.mkdir()
    index = json.loads((ds / "index.json").read_text())
    (few / "index.json").write_text(json.dumps({**index, "samples": index["samples"][:2]}))
    (few / "cams.json").write_text((ds / "cams.json").read_text())
    cases.append(["--dataset", str(few)])  # one unloaded sample only
    small = tmp_path / "small.json"
    save_cameras(default_cameras(width=640, height=480), small)
    cases.append(["--dataset", str(ds), "--calib", str(small)])  # wrong image size
    cases.append(["--dataset", str(ds), "--calib", str(tmp_path / "missing.json")])
    for extra in cases:
        capsys.readouterr()
        rc = main(["calibrate", "model", *extra, "-o", out])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2, extra
        assert len(err) == 1 and err[0].startswith("trirod: invalid input:") and "Traceback" not in err[0], err
    assert not (tmp_path / "r.toml").exists()


def test_a_bad_model_uncertainty_file_is_a_one_line_error(calibrated, tmp_path, capsys):
    root, ds, test = calibrated
    images = [str(test / n) for n in json.loads((test / "index.json").read_text())["samples"][0]["images"]]
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"parameters": ["x"], "covariance": [[1.0]], "source": "elsewhere"}))
    for path, needle in ((tmp_path / "missing.json", "cannot read"), (bad, "not valid JSON"),
                         (other, "not those of 2 cameras")):
        capsys.readouterr()
        rc = main(["estimate", "joints", "--images", *images, "--calib", str(test / "cams.json"),
                   "--uncertainty", str(path)])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and needle in err[0] and "Traceback" not in err[0], err
    rc = main(["estimate", "joints", "--images", *images, "--calib", str(test / "cams.json"), "--method", "mi-nm",
               "--uncertainty", str(other)])
    assert rc == 2 and "only geom-lm" in capsys.readouterr().err
