"""One format: twin datasets as MCAP files, read by the same code as folders and lab recordings."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from app.cli import main
from app.recording import reader as R
from app.recording import topics as T
from app.recording.dataset import open_dataset

MAKE = ["--seed", "3", "--q-deg", "10", "20", "30", "--q-deg", "25", "5", "15", "--mass-g", "40", "--scale", "0.25"]


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ds")
    assert main(["dataset", "make", "-o", str(tmp / "folder"), *MAKE]) == 0
    assert main(["dataset", "make", "-o", str(tmp / "ds.mcap"), *MAKE]) == 0
    assert main(["dataset", "convert", str(tmp / "folder"), "-o", str(tmp / "converted.mcap")]) == 0
    return tmp


def test_a_dataset_made_as_mcap_is_the_folder_dataset(made):
    folder = open_dataset(made / "folder")
    for name in ("ds.mcap", "converted.mcap"):
        ds = open_dataset(made / name)
        assert [c.name for c in ds.cameras] == [c.name for c in folder.cameras]
        assert np.allclose(ds.cameras[0].K, folder.cameras[0].K) and ds.twin == folder.twin
        assert len(ds.samples) == len(folder.samples) == 4
        for k, (a, b) in enumerate(zip(ds.samples, folder.samples)):
            for key in ("q_rad", "force_n", "moment_nm", "mass_g", "reference"):
                assert a.get(key) == b.get(key), (name, k, key)
            for x, y in zip(ds.images(k), folder.images(k)):  # lossless PNG both ways
                assert np.array_equal(x, y)
    info = R.summarize(made / "ds.mcap")
    assert info.complete and info.counts[T.CAPTURES] == info.counts[T.TRUTH] == 4
    assert {T.ATTACH_CALIBRATION, T.ATTACH_TWIN} <= set(info.attachments)
    assert info.metadata[T.METADATA_NAME]["kind"] == "dataset"


def test_a_dataset_file_is_estimated_and_shown_like_a_recording(made, tmp_path, capsys):
    out = tmp_path / "joints.csv"
    assert main(["estimate", "joints", "--recording", str(made / "ds.mcap"), "-o", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["captures"] == 4 and summary["truth"]["with_truth"] == 4
    with open(out, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["capture"]) for r in rows] == [0, 1, 2, 3]
    assert all(abs(float(r["q1_deg"]) - float(r["true_q1_deg"])) < 2.0 for r in rows)
    png = tmp_path / "show.png"
    assert main(["dataset", "show", str(made / "ds.mcap"), "--sample", "1", "-o", str(png)]) == 0
    assert png.stat().st_size > 1000


def test_dataset_errors_are_one_line(made, tmp_path, capsys):
    assert main(["dataset", "make", "-o", str(made / "ds.mcap"), "--q-deg", "1", "2", "3"]) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["dataset", "make", "-o", str(tmp_path / "x.mcap"), "--calibration-views", "3"]) == 2
    assert "folder only" in capsys.readouterr().err
    assert main(["dataset", "show", str(tmp_path / "missing.mcap"), "-o", str(tmp_path / "s.png")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "neither a dataset folder nor a recording" in err
