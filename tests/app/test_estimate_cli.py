"""The ``trirod estimate joints|force`` contract of design.md section 7."""

import json
import subprocess
from pathlib import Path
import sys

import cv2
import numpy as np
import pytest

from app.cli import main
from model.imaging.camera import default_cameras, save_cameras
from model.imaging.twin import make_twin, twin_images

Q_DEG = (20.0, 25.0, 15.0)
FZ = -0.35


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("estimate")
    cams = default_cameras(width=1280, height=960)
    twin = make_twin(3, perturb=False, nominal_cameras=cams)
    q = np.radians(Q_DEG)
    paths = {}
    for name, force, seed in (("unloaded", (0, 0, 0), 1), ("loaded", (0, 0, FZ), 2)):
        paths[name] = []
        for i, im in enumerate(twin_images(twin, q, force, rng=seed)):
            p = d / f"{name}{i}.png"
            cv2.imwrite(str(p), im)
            paths[name].append(str(p))
    save_cameras(cams, d / "cams.json")
    paths["calib"] = str(d / "cams.json")
    cv2.imwrite(str(d / "black.png"), np.zeros((960, 1280), np.uint8))
    cv2.imwrite(str(d / "small.png"), np.zeros((480, 640), np.uint8))
    (d / "broken.png").write_bytes(b"not a png")
    (d / "bad.json").write_text('{"cameras": [{"name": "left"}]}')
    paths["dir"] = d
    return paths


def test_joints_json_has_the_contract_keys(files, capsys):
    rc = main(["estimate", "joints", "--images", *files["unloaded"], "--calib", files["calib"],
               "--q0-deg", "17", "22", "12", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    for key in ("q_rad", "q_deg", "converged", "time_s", "reliable", "q_std_deg", "method", "reasons"):
        assert key in out
    assert out["converged"] is True and out["method"] == "geom-lm"
    assert np.allclose(out["q_deg"], Q_DEG, atol=0.4)
    assert np.allclose(np.degrees(out["q_rad"]), out["q_deg"])


def test_force_json_has_the_contract_keys_z_only_and_tared(files, capsys):
    rc = main(["estimate", "force", "--images", *files["loaded"], "--calib", files["calib"], "--q-deg", *map(str, Q_DEG),
               "--reference-images", *files["unloaded"], "--z-only", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    for key in ("force_n", "converged", "time_s", "tared", "z_only", "force_std_n", "reasons"):
        assert key in out
    assert out["force_n"][:2] == [0.0, 0.0] and out["tared"] and out["z_only"]
    assert out["force_n"][2] == pytest.approx(FZ, abs=0.01)


def test_force_without_reference_is_absolute_and_says_it_is_not_reliable(files, capsys):
    args = ["estimate", "force", "--images", *files["loaded"], "--calib", files["calib"], "--q-deg", *map(str, Q_DEG),
            "--json"]
    rc = main(args)
    captured = capsys.readouterr()
    out = json.loads(captured.out)
    assert rc == 4 and out["tared"] is False and len(out["force_n"]) == 3 and out["reliable"] is False
    assert "untared" in out["reasons"][0] and "--reference-images" in captured.err
    assert main([*args, "--no-require-reliable"]) == 0  # printed all the same, exit 0 when asked


@pytest.mark.parametrize(
    "args, code, text",
    [
        (["--images", "{dir}/black.png", "{u1}"], 2, "no bright rods"),
        (["--images", "{dir}/small.png", "{u1}"], 2, "does not match camera"),
        (["--images", "{dir}/missing.png", "{u1}"], 2, "image not found"),
        (["--images", "{dir}/broken.png", "{u1}"], 2, "cannot read image"),
        (["--images", "{u1}"], 2, "calibration has 2 cameras"),
    ],
)
def test_errors_exit_non_zero_with_one_line(files, capsys, args, code, text):
    fill = {"dir": files["dir"], "u1": files["unloaded"][1]}
    argv = ["estimate", "joints", *[a.format(**fill) for a in args], "--calib", files["calib"], "--json"]
    assert main(argv) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and text in err[0] and "Traceback" not in err[0]


def test_bad_calibration_file_and_bad_numbers(files, capsys):
    assert main(["estimate", "joints", "--images", *files["unloaded"], "--calib", str(files["dir"] / "bad.json")]) == 2  # ConfigError is an InvalidRequest
    assert "cameras[0]" in capsys.readouterr().err
    assert main(["estimate", "force", "--images", *files["loaded"], "--calib", files["calib"],
                 "--q-deg", "nan", "0", "0"]) == 2
    assert "finite" in capsys.readouterr().err
    assert main(["estimate", "force", "--images", *files["loaded"], "--calib", files["calib"],
                 "--q-deg", "120", "0", "0"]) == 2
    assert "joint box" in capsys.readouterr().err


def test_a_calibration_that_does_not_see_the_robot_is_one_line(files, capsys):
    data = json.loads(Path(files["calib"]).read_text())
    data["cameras"][1]["tvec"] = [0.0, 0.0, 1e9]
    bad = files["dir"] / "far.json"
    bad.write_text(json.dumps(data))
    assert main(["estimate", "joints", "--images", *files["unloaded"], "--calib", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "does not see the robot" in err and f"camera {data['cameras'][1]['name']}" in err
    assert err.count("\n") == 1


def test_an_unreliable_estimate_exits_4(files, capsys):
    # the unloaded images with the middle of every rod blacked out in one camera
    d = files["dir"]
    im = cv2.imread(files["unloaded"][0], cv2.IMREAD_GRAYSCALE)
    im[200:760, :] = 0
    cv2.imwrite(str(d / "hidden0.png"), im)
    im = cv2.imread(files["unloaded"][1], cv2.IMREAD_GRAYSCALE)
    im[200:760, :] = 0
    cv2.imwrite(str(d / "hidden1.png"), im)
    rc = main(["estimate", "joints", "--images", str(d / "hidden0.png"), str(d / "hidden1.png"), "--calib", files["calib"],
               "--q0-deg", *map(str, Q_DEG), "--json"])
    captured = capsys.readouterr()
    assert rc == 4
    assert json.loads(captured.out)["reliable"] is False
    assert captured.err.startswith("trirod: estimate unreliable:")


def test_runs_as_a_program_without_traceback(files):
    r = subprocess.run([sys.executable, "-m", "app.cli", "estimate", "joints", "--images", str(files["dir"] / "black.png"),
                        files["unloaded"][1], "--calib", files["calib"]], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr and r.stderr.count("\n") == 1


def test_joints_need_no_initial_guess(files, capsys):
    rc = main(["estimate", "joints", "--images", *files["unloaded"], "--calib", files["calib"], "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["reliable"] and out["reasons"] == []
    assert out["search"]["ran"] is True and len(out["search"]["candidates_deg"]) >= 1
    assert np.allclose(out["q_deg"], Q_DEG, atol=0.4)


def test_require_reliable_sets_the_exit_code(files, capsys):
    d = files["dir"]
    paths = []
    for i, p in enumerate(files["unloaded"]):  # the middle of every rod blacked out in both views
        im = cv2.imread(p, cv2.IMREAD_GRAYSCALE)
        im[200:760, :] = 0
        cv2.imwrite(str(d / f"blind{i}.png"), im)
        paths.append(str(d / f"blind{i}.png"))
    base = ["estimate", "joints", "--images", *paths, "--calib", files["calib"], "--q0-deg", *map(str, Q_DEG), "--json"]
    assert main(base + ["--require-reliable"]) == 4
    out = json.loads(capsys.readouterr().out)
    assert out["reliable"] is False and out["reasons"]
    assert main(base + ["--no-require-reliable"]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["reliable"] is False and "unreliable" in captured.err


def test_force_at_joints_the_images_contradict_is_unreliable(files, capsys):
    q = np.array(Q_DEG) + [3.0, 0.0, 0.0]
    rc = main(["estimate", "force", "--images", *files["loaded"], "--calib", files["calib"], "--q-deg", *map(str, q),
               "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 4 and out["reliable"] is False and out["reasons"]


def test_a_damaged_image_is_one_line_with_nothing_stray(files, tmp_path):
    truncated = tmp_path / "cut.png"
    truncated.write_bytes(Path(files["unloaded"][0]).read_bytes()[:4000])
    r = subprocess.run([sys.executable, "-m", "app.cli", "estimate", "joints", "--images", str(truncated),
                        files["unloaded"][1], "--calib", files["calib"]], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot read image" in lines[0] and "libpng" not in r.stderr.split(lines[0])[0]
