"""Twin datasets and lab recordings as one kind of thing.

A dataset is samples (images of every camera, the joints they were taken at, a known load)
with the cameras' calibration. It is kept either as the folder ``trirod dataset make`` has
always written (``index.json``, ``cams.json``, ``NNN/<camera>.png``, ``twin.json``) or as a
recording's MCAP file: each sample one capture (``/captures`` with its ``sample`` record, the
frames as lossless PNG), the twin's truth on ``/truth``, the calibration and ``twin.json`` as
attachments. :func:`open_dataset` reads either, so ``trirod calibrate model`` and ``trirod
dataset show`` take both, and a lab recording is read as a dataset too (its samples are its
captures at the servos' joints, with no known load).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from model.errors import InvalidRequest

from . import messages as M
from . import topics as T


@dataclass(frozen=True, eq=False)
class Dataset:
    source: Path
    cameras: list
    cameras_extra: dict
    """The calibration file's other entries (``calibration``: how the cameras were calibrated)."""
    samples: list[dict]
    """What each sample's index says: ``q_rad`` (or ``q_deg``), ``force_n``, ``moment_nm``, and for a
    loaded sample ``mass_g`` and ``reference`` (the unloaded sample at the same joints)."""
    images: Callable[[int], list[np.ndarray]]
    """Sample ``k``'s images in the calibration's camera order (checked against its sizes)."""
    twin: dict | None = None


def open_dataset(path: str | Path, *, calib: str | Path | None = None) -> Dataset:
    """A dataset folder (``index.json``) or an MCAP file; ``calib`` replaces its calibration."""
    p = Path(path)
    if p.is_dir():
        return _folder(p, calib)
    if p.is_file():
        return _mcap(p, calib)
    raise InvalidRequest(f"--dataset: {p} is neither a dataset folder nor a recording")


def _check(images: list[np.ndarray], cams, where: str) -> list[np.ndarray]:
    if len(images) != len(cams):
        raise InvalidRequest(f"{where}: {len(images)} images but {len(cams)} cameras in the calibration")
    for img, cam in zip(images, cams):
        if img.shape[:2] != (cam.height, cam.width):
            raise InvalidRequest(f"{where}: image is {img.shape[1]}x{img.shape[0]}, camera {cam.name} of the "
                                 f"calibration is {cam.width}x{cam.height}")
    return images


def _folder(folder: Path, calib) -> Dataset:
    from model.imaging.boards import to_gray
    from model.imaging.camera import load_camera_file

    from app.cli.images import read_image

    index_path = folder / "index.json"
    if not index_path.is_file():
        raise InvalidRequest(f"--dataset: {folder} is not a dataset folder (no index.json)")
    try:
        index = json.loads(index_path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise InvalidRequest(f"{index_path}: not valid JSON: {exc}") from None
    samples = index.get("samples") if isinstance(index, dict) else None
    if not isinstance(samples, list):
        raise InvalidRequest(f"{index_path}: no list of samples")
    cams, extra = load_camera_file(calib or folder / index.get("calibration", "cams.json"))

    def images(k: int) -> list[np.ndarray]:
        names = samples[k].get("images") or []
        where = f"{index_path.name}: samples[{k}]"
        out = []
        for name in names:
            f = folder / name
            if not f.is_file():
                raise InvalidRequest(f"{where}: image not found: {f}")
            out.append(to_gray(read_image(f)))
        return _check(out, cams, where)

    twin_path = folder / index.get("truth", "twin.json")
    twin = json.loads(twin_path.read_text(encoding="utf-8")) if twin_path.is_file() else None
    return Dataset(folder, cams, extra, samples, images, twin)


def _mcap(path: Path, calib) -> Dataset:
    from . import reader as R

    info = R.Scan()
    sets = list(R.frame_sets(path, info=info))
    if not sets:
        raise InvalidRequest(f"{path}: no captures: not a dataset")
    _, cams, extra = R.recording_setup(info, calib=calib)
    names = [c.name for c in cams]
    samples = []
    for fs in sets:
        s = fs.record.get("sample")
        if s is None:  # a lab recording: its captures at the servos' joints, the load unknown
            q = fs.record.get("q_measured_rad")
            s = {"q_rad": q} if q is not None else {}
        samples.append(dict(s))

    def images(k: int) -> list[np.ndarray]:
        return _check(sets[k].images(names), cams, f"{path.name}: capture {k}")

    twin = json.loads(info.attachments[T.ATTACH_TWIN]) if T.ATTACH_TWIN in info.attachments else None
    return Dataset(path, list(cams), extra, samples, images, twin)


class DatasetWriter:
    """A dataset as an MCAP file (lossless PNG frames), sample by sample."""

    def __init__(self, path: str | Path, cameras, *, twin: dict | None = None, config=None) -> None:
        from model.imaging.camera import cameras_to_dict
        from model.mechanics.config import config_to_toml

        from .container import McapFile

        self.path = Path(path)
        if self.path.exists():
            raise InvalidRequest(f"--output: {self.path} exists")
        self.cameras = list(cameras)
        self._file = McapFile(self.path)
        self._t0 = time.time()
        t = M.ns(self._t0)
        self._file.attach(T.ATTACH_CALIBRATION, "application/json",
                          json.dumps(cameras_to_dict(self.cameras), indent=1).encode(), t)
        if twin is not None:
            self._file.attach(T.ATTACH_TWIN, "application/json", json.dumps(twin, indent=1).encode(), t)
        if config is not None:
            self._file.attach(T.ATTACH_CONFIG, "application/toml", config_to_toml(config).encode(), t)
        self._file.metadata(T.METADATA_NAME, {"format_version": T.FORMAT_VERSION, "kind": "dataset",
                                              "cameras": ",".join(c.name for c in self.cameras),
                                              "image_encoding": "png", "truth": twin is not None})
        for c in self.cameras:
            self._file.write(T.calibration_topic(c.name), t, M.calibration_message(c, self._t0))
        self.count = 0

    def add(self, images: Iterable[np.ndarray], sample: dict[str, Any], truth: dict[str, Any] | None = None) -> None:
        """One sample: its images (calibration order), its index record and the twin's truth."""
        k = self.count
        t_unix = self._t0 + 0.1 * k  # samples a tenth of a second apart: a dataset has no clock
        t = M.ns(t_unix)
        names = [c.name for c in self.cameras]
        q = sample.get("q_rad")
        self._file.write(T.CAPTURES, t, T.json_bytes(M.capture_record(k, t_unix, None, names, q, "png", sample)))
        if truth is not None:
            self._file.write(T.TRUTH, t, T.json_bytes({"capture": k, **truth}))
        for name, img in zip(names, images):
            self._file.write(T.image_topic(name), t, M.image_message(name, M.encode_image(img, "png"), t_unix, "png"))
        self.count += 1

    def close(self) -> None:
        self._file.close()


def convert_folder(folder: str | Path, out: str | Path) -> int:
    """A dataset folder written again as an MCAP file; the number of samples."""
    ds = open_dataset(folder)
    writer = DatasetWriter(out, ds.cameras, twin=ds.twin)
    try:
        for k, sample in enumerate(ds.samples):
            truth_file = Path(folder) / f"{k:03d}" / "truth.json"
            truth = None
            if truth_file.is_file():
                doc = json.loads(truth_file.read_text(encoding="utf-8"))
                truth = {key: doc[key] for key in ("q_rad", "force_n", "moment_nm", "platform_position_m",
                                                   "platform_rotation_vector", "rods_m") if key in doc}
            record = {key: sample[key] for key in ("q_rad", "q_deg", "force_n", "moment_nm", "mass_g", "reference")
                      if key in sample}
            writer.add(ds.images(k), record, truth)
    finally:
        writer.close()
    return writer.count
