"""``trirod dataset make|show`` and ``trirod calibrate cameras|board`` end to end."""

from __future__ import annotations

import json
import math
import shutil

import cv2
import numpy as np
import pytest

from app.cli import main
from model.imaging.board_render import render_board_view, session_poses
from model.imaging.boards import Chessboard
from model.imaging.calibration import DEFAULT_FIXTURE, FixturePose
from model.imaging.camera import camera_from_dict, load_cameras, ring_cameras
from model.imaging.twin import Optics, perturb_camera


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "set"
    rc = main(["dataset", "make", "-o", str(out), "--seed", "5", "--q-deg", "10", "20", "30",
               "--calibration-views", "10", "--scale", "0.25"])
    assert rc == 0
    return out


def test_dataset_folder_is_complete_and_browsable(dataset):
    index = json.loads((dataset / "index.json").read_text())
    assert index["cameras"] == ["left", "right"]
    sample = index["samples"][0]
    np.testing.assert_allclose(sample["q_deg"], [10, 20, 30])
    for name in sample["images"]:
        img = cv2.imread(str(dataset / name), cv2.IMREAD_UNCHANGED)
        assert img.shape == (480, 640) and img.dtype == np.uint8
    truth = json.loads((dataset / "000" / "truth.json").read_text())
    assert len(truth["rods_m"]) == 3 and truth["force_n"] == [0.0, 0.0, 0.0]
    twin = json.loads((dataset / "twin.json").read_text())
    assert twin["seed"] == 5 and "true_config" in twin and len(twin["true_cameras"]) == 2
    cams = load_cameras(dataset / "cams.json")
    assert [c.size for c in cams] == [(640, 480)] * 2
    assert len(list((dataset / "calibration" / "left").glob("*.png"))) == 10


def test_calibrate_cameras_reports_rms_per_camera(dataset, tmp_path, capsys):
    out = tmp_path / "cams.json"
    rc = main(["calibrate", "cameras", "--images", str(dataset / "calibration"), "-o", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "left: RMS" in text and "right: RMS" in text and "coverage" in text
    cams = load_cameras(out)
    truth = json.loads((dataset / "twin.json").read_text())["true_cameras"]
    for cam, t in zip(cams, truth):
        assert abs(cam.fx / t["K"][0][0] - 1) < 3e-3  # quarter resolution: looser than the model test
    data = json.loads(out.read_text())
    assert len(data["calibration"]["rms_px"]) == 2
    # the entry names the reference fixture: the poses are registered to the robot's frame
    from model.imaging.camera import load_camera_file, registered_to_robot

    assert data["calibration"]["report"] == "cams.report.json" and registered_to_robot(data)
    assert registered_to_robot(load_camera_file(out)[1])
    assert not registered_to_robot(json.loads((dataset / "cams.json").read_text()))  # the nominal cameras


def test_dataset_show_draws_the_model_over_the_images(dataset, tmp_path, capsys):
    png = tmp_path / "overlay.png"
    assert main(["dataset", "show", str(dataset), "-o", str(png)]) == 0
    img = cv2.imread(str(png))
    assert img.shape[0] == 480 and img.shape[1] == 2 * 640 + 16
    colourful = np.abs(img[..., 2].astype(int) - img[..., 1]) > 60
    assert colourful.sum() > 500  # the coloured model outlines are there


def test_cli_errors_are_one_line_without_traceback(dataset, tmp_path, capsys):
    assert main(["dataset", "show", str(tmp_path), "-o", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a dataset folder" in err and "Traceback" not in err
    assert main(["dataset", "show", str(dataset), "--sample", "9", "-o", str(tmp_path / "x.png")]) == 2
    assert "--sample" in capsys.readouterr().err
    assert main(["calibrate", "cameras", "--images", str(tmp_path / "none"), "-o", str(tmp_path / "c.json")]) == 2
    assert "not a folder" in capsys.readouterr().err
    assert main(["dataset", "make", "-o", str(dataset)]) == 2
    assert "not empty" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text('{"cameras": [{"name": "a"}]}')
    assert main(["dataset", "show", str(dataset), "--calib", str(bad), "-o", str(tmp_path / "x.png")]) != 0
    assert "cameras[0]" in capsys.readouterr().err


# --- cameras at 20 and 110 deg azimuth, half resolution, the printed chessboard -----------------


@pytest.fixture(scope="module")
def placed_session(tmp_path_factory):
    """12 views by two cameras at 20 and 110 deg azimuth (1280 x 960, perturbed as the
    twin's), the reference on a fixture facing 65 deg; and a second set whose reference
    view shows the board on the default fixture (facing +x: the right camera is behind it)."""
    root = tmp_path_factory.mktemp("placed")
    rng = np.random.default_rng(7)
    nominal = ring_cameras((math.radians(20), math.radians(110)), ("left", "right"), width=1280, height=960,
                           focal_px=1750.0)
    cams = [perturb_camera(c, rng) for c in nominal]
    board = Chessboard()
    fixture = FixturePose.facing((0.0, 0.0, 0.080), math.radians(65))
    poses = session_poses(cams, board, 12, rng, first=(fixture.R_world_board, fixture.t_world_board(board)))
    for cam in cams:
        optics = Optics(blur_sigma=float(rng.uniform(0.8, 1.3)))
        for folder, views in (("calib", poses), ("behind", poses[:6])):
            d = root / folder / cam.name
            d.mkdir(parents=True)
            for v, (R, t) in enumerate(views):
                if folder == "behind" and v == 0:
                    R, t = DEFAULT_FIXTURE.R_world_board, DEFAULT_FIXTURE.t_world_board(board)
                elif folder == "behind":
                    shutil.copy(root / "calib" / cam.name / f"{v:03d}.png", d / f"{v:03d}.png")
                    continue
                cv2.imwrite(str(d / f"{v:03d}.png"), render_board_view(cam, board, R, t, optics=optics, rng=rng))
    return root, cams


def test_calibrate_cameras_at_20_and_110_deg_meets_the_acceptance_figures(placed_session, tmp_path, capsys):
    root, truth = placed_session
    out = tmp_path / "cams.json"
    rc = main(["calibrate", "cameras", "--images", str(root / "calib"), "--fixture-azimuth-deg", "65",
               "-o", str(out), "--json"])
    assert rc == 0
    result = json.loads(capsys.readouterr().out)
    for data, true in zip(result["cameras"], truth):
        cam = camera_from_dict(data)
        assert abs(cam.fx / true.fx - 1) < 5e-4 and abs(cam.fy / true.fy - 1) < 5e-4
        rv, _ = cv2.Rodrigues(cam.R_cam_world @ true.R_cam_world.T)
        assert 1e3 * np.linalg.norm(cam.center_world - true.center_world) < 0.2
        assert math.degrees(np.linalg.norm(rv)) < 0.05
    report = result["report"]
    assert report["board"] == {"type": "chessboard", "cols": 9, "rows": 6, "square_m": 0.02}
    np.testing.assert_allclose(report["fixture"]["face_normal_world"], [math.cos(math.radians(65)),
                                                                        math.sin(math.radians(65)), 0], atol=1e-12)
    for c in report["cameras"]:
        assert len(c["views"]) == 12 and c["reference"]["seen"] and 0 < c["coverage"] < 1
        assert all(v["used"] == (v["rms_px"] is not None) for v in c["views"])
    assert report["stereo"][0]["epipolar_rms_px"] < 0.15
    # the calibration file keeps design.md's format; the report is a file of its own
    assert [c.name for c in load_cameras(out)] == ["left", "right"]
    saved = json.loads(out.read_text())
    assert set(saved) == {"cameras", "calibration"} and saved["calibration"]["report"] == "cams.report.json"
    assert json.loads((tmp_path / "cams.report.json").read_text()) == report


def test_a_camera_behind_the_reference_board_is_one_line_on_stderr(placed_session, tmp_path, capsys):
    root, _ = placed_session
    rc = main(["calibrate", "cameras", "--images", str(root / "behind" / "left"), str(root / "behind" / "right"),
               "-o", str(tmp_path / "c.json")])
    assert rc == 1
    err = capsys.readouterr().err
    assert err == "trirod: camera right sees the reference board from behind\n"
    assert not (tmp_path / "c.json").exists()


def test_fixture_and_board_errors_are_one_line(placed_session, tmp_path, capsys):
    root, _ = placed_session
    base = ["calibrate", "cameras", "--images", str(root / "calib"), "-o", str(tmp_path / "c.json")]
    fx = tmp_path / "fixture.json"
    fx.write_text(json.dumps({"center_m": [0, 0, 0.08], "azimuth_rad": 1.13}))
    assert main(base + ["--fixture", str(fx), "--fixture-tilt-deg", "5"]) == 2
    assert "not both" in capsys.readouterr().err
    fx.write_text(json.dumps({"centre_m": [0, 0, 0.08]}))
    assert main(base + ["--fixture", str(fx)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "centre_m: unknown field" in err
    assert main(base + ["--board", "9x7"]) == 2
    assert "ambiguous" in capsys.readouterr().err
    assert main(base + ["--marker-mm", "15"]) == 2
    assert "--marker-mm" in capsys.readouterr().err


def test_calibrate_board_draws_the_board_to_print(tmp_path, capsys):
    png = tmp_path / "board.png"
    assert main(["calibrate", "board", "--board-type", "charuco", "--px-per-mm", "2", "-o", str(png)]) == 0
    img = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    assert img.shape == ((140 + 20) * 2, (200 + 20) * 2)  # 10 x 7 squares of 20 mm, 10 mm margins
    assert img[20 + 20, 20 + 20] == 0  # the origin's square is black
    assert "200 x 140 mm" in capsys.readouterr().out
