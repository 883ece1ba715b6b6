"""The recording format alone: the MCAP container, the reader (a cut file too), the writer thread."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest

from app.recording import messages as M
from app.recording import reader as R
from app.recording import topics as T
from app.recording.container import McapFile
from app.recording.writer import Limits, RecordingWriter
from model.errors import InvalidRequest
from model.imaging.camera import default_cameras

from .conftest_helpers import wait_for

CAMS = [c.scaled(0.05) for c in default_cameras()]  # 128 x 96: cheap frames
NAMES = [c.name for c in CAMS]


def _frames(k: int) -> list[np.ndarray]:
    rng = np.random.default_rng(k)
    return [rng.integers(0, 255, (c.height, c.width), dtype=np.uint8) for c in CAMS]


def _write_capture(f: McapFile, k: int, images, encoding: str = "png") -> float:
    t = 1_700_000_000.0 + 0.1 * k
    f.write(T.CAPTURES, M.ns(t), T.json_bytes(M.capture_record(k, t, 10.0 + k, NAMES, [0.1, 0.2, 0.3], encoding)))
    f.write(T.TRUTH, M.ns(t), T.json_bytes(M.truth_record(k, [0.1, 0.2, 0.3], [0, 0, -0.3], [0, 0, 0])))
    for name, img in zip(NAMES, images):
        f.write(T.image_topic(name), M.ns(t), M.image_message(name, M.encode_image(img, encoding), t, encoding))
    return t


def test_a_file_reads_back_with_its_topics_schemas_frames_and_attachments(tmp_path):
    path = tmp_path / "a.mcap"
    f = McapFile(path)
    f.attach(T.ATTACH_CONFIG, "application/toml", b"[robot]\n", 1)
    f.metadata(T.METADATA_NAME, {"format_version": T.FORMAT_VERSION})
    sent = [_frames(k) for k in range(3)]
    times = [_write_capture(f, k, imgs) for k, imgs in enumerate(sent)]
    for k in range(5):
        f.write(T.SERVOS, M.ns(1_700_000_000 + 0.01 * k), T.json_bytes({"k": k}))
    f.close()
    info = R.summarize(path)
    assert info.complete and not info.cut
    assert info.counts[T.CAPTURES] == 3 and info.counts[T.SERVOS] == 5
    assert info.counts[T.image_topic("left")] == 3
    assert info.schemas[T.image_topic("left")] == "foxglove.CompressedImage"
    assert info.schemas[T.CAPTURES] == "trirod.Capture"
    assert info.attachments[T.ATTACH_CONFIG] == b"[robot]\n"
    assert info.metadata[T.METADATA_NAME]["format_version"] == str(T.FORMAT_VERSION)
    sets = list(R.frame_sets(path))
    assert [s.record["capture"] for s in sets] == [0, 1, 2]
    for s, imgs, t in zip(sets, sent, times):
        assert s.log_time == M.ns(t) and s.truth["force_n"] == [0, 0, -0.3]
        for got, want in zip(s.images(NAMES), imgs):  # PNG: lossless
            assert np.array_equal(got, want)


def test_a_file_cut_mid_chunk_reads_back_to_its_last_chunk(tmp_path):
    path = tmp_path / "cut.mcap"
    f = McapFile(path, flush_period_s=1e9)
    for k in range(4):
        _write_capture(f, k, _frames(k))
        f.flush()  # one chunk per capture
    size_after_4 = path.stat().st_size
    _write_capture(f, 4, _frames(4))
    f.flush()
    data = path.read_bytes()
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(data[: size_after_4 + (len(data) - size_after_4) // 2])  # the fifth chunk half written
    info = R.Scan()
    sets = list(R.frame_sets(cut, info=info))
    assert info.cut and not info.complete
    assert [s.record["capture"] for s in sets] == [0, 1, 2, 3]


def test_a_file_that_is_not_mcap_is_one_clear_error(tmp_path):
    bad = tmp_path / "x.mcap"
    bad.write_text("not a recording")
    with pytest.raises(InvalidRequest, match="not an MCAP file"):
        R.summarize(bad)
    with pytest.raises(InvalidRequest, match="not found"):
        R.summarize(tmp_path / "missing.mcap")


def test_the_writer_drops_and_counts_rather_than_waiting(tmp_path):
    gate = threading.Event()
    writer = RecordingWriter(queue_limit=2, frame_queue_limit=1)
    f = McapFile(tmp_path / "w.mcap")
    ended = []
    writer.open(f, Limits(time.monotonic() + 60, 1 << 30), ended.append)

    def slow():
        gate.wait(10)
        return [(T.SERVOS, 1, b"{}")]

    assert writer.offer("servos", slow)  # the thread takes it and waits at the gate
    wait_for(lambda: len(writer._items) == 0, 5)
    results = [writer.offer("servos", lambda: [(T.SERVOS, 2, b"{}")]) for _ in range(4)]
    frames = [writer.offer("frames", lambda: [], frame=True) for _ in range(3)]
    assert results == [True, True, False, False] and frames == [True, False, False]
    assert writer.dropped == {"servos": 2, "frames": 2}
    gate.set()
    writer.finish("test over")
    wait_for(lambda: len(ended) > 0, 5)
    assert ended == ["test over"] and R.summarize(f.path).counts[T.SERVOS] == 3
    writer.close()


def test_the_writer_ends_a_file_at_its_size_limit_and_at_its_duration(tmp_path):
    writer = RecordingWriter()
    ended = []
    f = McapFile(tmp_path / "size.mcap")
    writer.open(f, Limits(time.monotonic() + 60, 20_000), ended.append)
    for k in range(200):
        writer.offer("servos", lambda k=k: [(T.SERVOS, k, os.urandom(400))])  # incompressible
    wait_for(lambda: len(ended) > 0, 5)
    assert ended == ["the size limit was reached"]
    assert 18_000 < f.path.stat().st_size <= 20_000 and R.summarize(f.path).complete
    f2 = McapFile(tmp_path / "time.mcap")
    writer.open(f2, Limits(time.monotonic() + 0.3, 1 << 30), ended.append)
    wait_for(lambda: len(ended) == 2, 5)
    assert ended[1] == "the duration was reached" and R.summarize(f2.path).complete
    writer.close()
