"""A force tracking run's fits in a process of their own.

Why a process: the fit shares the server's interpreter lock with the teleoperation socket (a
master's samples at up to 1 kHz) and the 100 Hz control loop. Beside an engaged master, the
untared tracker's frames took 2 to 2.5 times as long in the server's run thread (2.0 to 2.3
estimates/s instead of 4.1 to 4.9), with two thirds of a core idle. The same frames in another
process slowed by a sixth (5.4 to 4.9/s). So the lock, not the cores, was the limit
(docs/teleop.md, "Vision beside a master"). Joint tracking stays in the run thread: beside a
recording or the browser it is the cores that are short, and a process did no better there
(docs/recording.md).

:class:`ForceTrackerProcess` wraps :class:`model.estimation.ForceTracker` (tared) or
:class:`model.estimation.UntaredForceTracker` in a child process that lives as long as its run.
The child is a :class:`FitChild`, started ahead (the runs service keeps one spare, warmed up on
the setup's cameras) or on demand.
Its ``update`` has the trackers' signature. The frames go to the child through a block of
shared memory: the parent writes them into it and the child copies them out, 10 MB each way.
Sent by pickle through the pipe, they had cost 25 ms of the parent's CPU and 18 ms of the
child's a frame set. The estimate comes back by pickle (25 kB). A cancelled run kills the
child, which is mid-frame and cannot be asked. A child that dies fails the run with its exit
code.
"""

from __future__ import annotations

import multiprocessing as mp
from multiprocessing import shared_memory
from typing import Any, Callable, Sequence

import numpy as np

from model import estimation

POLL_S = 0.02
"""How often a waiting update looks at the run's cancel flag [s]."""
START_TIMEOUT_S = 60.0
"""How long the child may take to import the estimators and build its tracker [s]."""


def _serve(conn, warm: tuple | None) -> None:  # pragma: no cover - runs in the child
    """The child: warm up (``warm``: cameras and config), wait for ``("init", kind, args,
    kwargs)`` and build that tracker, then answer ``("update", block, layout, q)`` until
    ``("close",)``."""
    if warm is not None:
        _warm_up(*warm)
    try:
        msg = conn.recv()
    except EOFError:
        return
    if msg[0] != "init":
        return
    _, kind, args, kwargs = msg
    try:
        cls = estimation.ForceTracker if kind == "tared" else estimation.UntaredForceTracker
        tracker = cls(*args, **kwargs)
    except Exception as exc:  # noqa: BLE001 - said to the parent
        conn.send(("error", _picklable(exc)))
        return
    conn.send(("ready", None))
    shm: shared_memory.SharedMemory | None = None
    try:
        while True:
            try:
                msg = conn.recv()
            except EOFError:
                return
            if msg[0] == "close":
                return
            _, name, layout, q = msg
            try:
                if shm is None or shm.name != name:
                    if shm is not None:
                        shm.close()
                    # a spawned child shares the parent's resource tracker: the block stays the parent's
                    shm = shared_memory.SharedMemory(name=name)
                # copied out: the tracker keeps the last frame's views, and the block is the next frame's
                images = [np.array(np.ndarray(shape, dtype=np.dtype(dtype), buffer=shm.buf, offset=offset))
                          for offset, shape, dtype in layout]
                est = tracker.update(images) if kind == "tared" else tracker.update(images, q)
                conn.send(("ok", est))
            except Exception as exc:  # noqa: BLE001 - said to the parent, which raises it
                conn.send(("error", _picklable(exc)))
    finally:
        if shm is not None:
            shm.close()


def _warm_up(cameras, config) -> None:  # pragma: no cover - runs in the child
    """One tared and one untared tracked frame on the twin's images of these cameras: the
    compiled kernels load from their caches and the lazy imports happen now, not in a run's
    first frame (1.0 s of it, against 0.12 s for the next)."""
    try:
        from model.imaging.twin import make_twin, twin_images

        twin = make_twin(0, perturb=False, nominal_cameras=list(cameras), nominal_config=config)
        q = np.full(3, 0.5 * (float(config.joint_min) + float(config.joint_max)))
        unloaded = twin_images(twin, q, rng=0)
        ref = estimation.estimate_joints(unloaded, list(cameras), config, q0=q)
        estimation.ForceTracker(list(cameras), config, ref).update(twin_images(twin, q, (0.0, 0.0, -0.2), rng=1))
        estimation.UntaredForceTracker(list(cameras), config).update(unloaded, q)
    except Exception:  # noqa: BLE001 - a warm-up that fails leaves a child that is merely cold
        pass


class FitChild:
    """A started child process, not yet given its tracker: ``warm`` (cameras, config) makes it
    warm up while it waits (:func:`_warm_up`). The runs service keeps one ready, so that a
    force tracking run's first estimate does not wait for a process to start (1 s) and its
    first frame (1 s more)."""

    def __init__(self, warm: tuple | None = None) -> None:
        ctx = mp.get_context("spawn")  # a fork would copy the server's threads' locks
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_serve, args=(child, warm), daemon=True, name="trirod-fit")
        self.proc.start()
        child.close()

    @property
    def alive(self) -> bool:
        return self.proc.is_alive()

    def close(self, *, kill: bool = False) -> None:
        """End the child: asked (it finishes its frame), or killed (``kill``)."""
        if self.proc.is_alive() and not kill:
            try:
                self.conn.send(("close",))
            except (OSError, ValueError):
                pass
            self.proc.join(2.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(2.0)
        self.conn.close()


def _picklable(exc: Exception) -> Exception:
    import pickle

    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # noqa: BLE001
        return RuntimeError(f"{type(exc).__name__}: {exc}")


class ForceTrackerProcess:
    """A force tracker in a child process (module docstring): ``kind`` "tared" (with
    ``reference``) or "untared"; ``config`` and ``z_only`` as the tracker's, for the callers'
    checks; ``reference`` is the caller's own object (identity checks work as with a tracker)."""

    def __init__(self, kind: str, cameras: Sequence[Any], config: Any, *, method: str, z_only: bool,
                 options: Any = None, reference: Any = None, child: FitChild | None = None) -> None:
        if kind not in ("tared", "untared"):
            raise ValueError(f"kind: 'tared' or 'untared', not {kind!r}")
        if kind == "tared" and reference is None:
            raise ValueError("a tared tracker needs its reference")
        self.kind = kind
        self.config = config
        self.z_only = bool(z_only)
        self.reference = reference
        args: tuple = (list(cameras), config) + ((reference,) if kind == "tared" else ())
        kwargs = {"method": method, "z_only": bool(z_only), "options": options}
        self._child = child if child is not None and child.alive else FitChild()
        self._conn, self._proc = self._child.conn, self._child.proc
        self._conn.send(("init", kind, args, kwargs))
        self._started = False
        self._shm: shared_memory.SharedMemory | None = None

    def _wait(self, should_stop: Callable[[], bool] | None, timeout: float | None = None) -> tuple[str, Any]:
        waited = 0.0
        while not self._conn.poll(POLL_S):
            waited += POLL_S
            if should_stop is not None and should_stop():
                self.close(kill=True)
                raise estimation.Cancelled("force estimation stopped on request")
            if not self._proc.is_alive() and not self._conn.poll(0):
                raise RuntimeError(f"the force fit's process ended (exit code {self._proc.exitcode})")
            if timeout is not None and waited > timeout:
                self.close(kill=True)
                raise RuntimeError(f"the force fit's process did not start in {timeout:.0f} s")
        try:
            return self._conn.recv()
        except EOFError:
            raise RuntimeError(f"the force fit's process ended (exit code {self._proc.exitcode})") from None

    def update(self, images: Sequence[np.ndarray], q: np.ndarray | None = None, *, progress=None,
               should_stop: Callable[[], bool] | None = None):
        """The next frame's estimate, as the wrapped tracker's ``update`` gives it (``q``: the
        joints, for the untared tracker)."""
        if not self._started:
            kind, value = self._wait(should_stop, START_TIMEOUT_S)
            if kind == "error":
                self.close(kill=True)
                raise value
            self._started = True
        if self._proc.exitcode is not None:
            raise RuntimeError(f"the force fit's process ended (exit code {self._proc.exitcode})")
        self._conn.send(("update", *self._put(images), None if q is None else np.asarray(q, float)))
        kind, value = self._wait(should_stop)
        if kind == "error":
            raise value
        return value

    def _put(self, images: Sequence[np.ndarray]) -> tuple[str, list]:
        """The images written into the shared block (made larger when they outgrow it): its name
        and each image's (offset, shape, dtype)."""
        arrays = [np.ascontiguousarray(im) for im in images]
        layout, offset = [], 0
        for a in arrays:
            layout.append((offset, a.shape, a.dtype.str))
            offset += (a.nbytes + 63) // 64 * 64
        if self._shm is None or self._shm.size < offset:
            self._release()
            self._shm = shared_memory.SharedMemory(create=True, size=max(offset, 1))
        for a, (start, _, _) in zip(arrays, layout):
            np.ndarray(a.shape, dtype=a.dtype, buffer=self._shm.buf, offset=start)[...] = a
        return self._shm.name, layout

    def _release(self) -> None:
        if self._shm is not None:
            self._shm.close()
            self._shm.unlink()
            self._shm = None

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    def close(self, *, kill: bool = False) -> None:
        """End the child: asked (it finishes its frame), or killed (``kill``)."""
        self._child.close(kill=kill)
        self._release()
