"""The teleoperation service: sessions of ``WS /api/teleop``, who holds control, the force back.

Each WebSocket is a :class:`Session`. At most one session holds control (:meth:`TeleopService.take`,
explicit: a session that connects watches; taking control from another needs ``take_over``, and
the other is told). A *master* holding control gets a :class:`~.teleop_control.TeleopController`,
opened as the motion service's stream (goals and paths are then refused); the *dashboard* page
may hold control without streaming (no master can move the robot meanwhile). Releasing, or a
holder's disconnection, closes the stream: the robot holds where it is.

Threads: the event loop receives samples (:meth:`on_sample` swaps the session's latest one),
handles control messages and sends each session's outbox; the control thread runs the
controller and, with every force-stream message (:meth:`_on_force`), hands the holder its force
message (watchers every tenth). A :class:`~.parts.TeleopPart` goes onto the hub on each change of
control and at most ten times a second while a master holds control (the page, the 3-D view).
"""

from __future__ import annotations

import asyncio
import functools
import itertools
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from app.contracts.teleop import (
    HolderPublic,
    MappingPublic,
    MappingSettings,
    TeleopError,
    TeleopStatus,
)
from model.errors import InvalidRequest
from model.teleop import PassivityOptions, TeleopMapping, handle_velocity, held_work, workspace_corners

from .hub import Hub
from .motion import MotionService, Refused
from .parts import TeleopPart
from .teleop_control import SILENT_AFTER_S, Sample, SessionMapping, TeleopController, load_line_kernels
from .teleop_stats import LinkStats

log = logging.getLogger("trirod.teleop")

OUTBOX_FORCE_MESSAGES = 32
"""Force messages a slow client may fall behind by before the oldest are dropped."""
WATCH_EVERY = 10
"""Watchers get every tenth force message (10 Hz at the control rate)."""
PART_PERIOD_S = 0.1
"""The teleoperation part goes onto the hub at most this often while a master holds control [s]."""
RETRY_OPEN_S = 0.5
"""A refused stream is asked for again, on the master's next engagement, at most this often [s]."""
SERVICE_TIMEOUT_S = 3.0
VELOCITY_SAMPLES = 48
"""Samples kept for the handle's velocity (its window, ``model.teleop.lead``, holds 20 at 1 kHz)."""


def mapping_of(settings: MappingSettings) -> SessionMapping:
    """The model's mapping of a message's settings (:class:`InvalidRequest` names a bad field)."""
    m = TeleopMapping.make(scale=settings.scale, rotation_vector=settings.rotation_vector_rad,
                           force_scale=settings.force_scale, force_limit=settings.force_limit_n,
                           workspace_lo=settings.workspace_lo_m, workspace_hi=settings.workspace_hi_m,
                           max_speed=settings.max_speed_m_s, lead_s=settings.lead_s)
    return SessionMapping(m, settings.passivity)


def mapping_public(sm: SessionMapping) -> MappingPublic:
    m = sm.mapping
    return MappingPublic(scale=m.scale, rotation_vector_rad=[float(x) for x in m.rotation_vector],
                         force_scale=m.force_scale, force_limit_n=m.force_limit,
                         workspace_lo_m=[float(x) for x in m.workspace_lo],
                         workspace_hi_m=[float(x) for x in m.workspace_hi], max_speed_m_s=m.max_speed,
                         lead_s=m.lead_s, passivity=sm.passivity)


class Outbox:
    """What goes out to one client, in order; force messages beyond a bound are dropped
    oldest first (a slow client gets the newest), control messages never. Event loop only."""

    def __init__(self) -> None:
        self.items: deque = deque()
        self.ready = asyncio.Event()
        self._forces = 0

    def put(self, text: str, *, force: bool = False, t_recv: float | None = None, stats: LinkStats | None = None,
            force_n: np.ndarray | None = None) -> None:
        if force:
            if self._forces >= OUTBOX_FORCE_MESSAGES:
                for i, item in enumerate(self.items):
                    if item[1]:
                        del self.items[i]
                        self._forces -= 1
                        if stats is not None:
                            stats.on_dropped()
                        break
            self._forces += 1
        self.items.append((text, force, t_recv, force_n))
        self.ready.set()

    def take(self) -> tuple[str, bool, float | None, np.ndarray | None] | None:
        if not self.items:
            self.ready.clear()
            return None
        item = self.items.popleft()
        if item[1]:
            self._forces -= 1
        return item


@dataclass(eq=False)
class Session:
    """One WebSocket of ``/api/teleop``."""

    id: str
    address: str
    loop: asyncio.AbstractEventLoop
    name: str = "master"
    role: str = "master"
    mapping: SessionMapping = field(default_factory=lambda: SessionMapping(TeleopMapping()))
    latest: Sample | None = None
    """The newest sample (swapped whole by the event loop, read by the control thread)."""
    outbox: Outbox = field(default_factory=Outbox)
    stats: LinkStats = None  # type: ignore[assignment]
    commanding: bool = False
    """The last sample held the deadman without the clutch (for the engagement edge)."""
    last_open_try: float = 0.0
    work_total: float = 0.0
    """Work the handle's rendered force has done on the handle since the session began [J]
    (:func:`model.teleop.held_work` summed): the master's reports (``work_j``), else the last
    force sent held over the handle's motion between two samples (an estimate: the server does
    not know when the master rendered it)."""
    work_reported: bool = False
    """The latest sample reported its work."""
    force_sent: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """The force of the latest force message sent to this session (master frame) [N]."""
    recent_t: np.ndarray = field(default_factory=lambda: np.empty(VELOCITY_SAMPLES))
    """The holder's last samples' master times [s], oldest first (``recent_n`` of them), for
    the handle's velocity (the event loop only)."""
    recent_x: np.ndarray = field(default_factory=lambda: np.empty((VELOCITY_SAMPLES, 3)))
    """Their positions [m]."""
    recent_n: int = 0

    def __post_init__(self) -> None:
        if self.stats is None:
            self.stats = LinkStats(self.id)

    def velocity_after(self, t: float, x: np.ndarray) -> np.ndarray:
        """The handle's velocity [m/s] with the sample at ``t`` [s, the master's clock], ``x`` [m]
        added to the history (a clock that went back, a master restarted, starts it again)."""
        n = self.recent_n
        if n and t <= self.recent_t[n - 1]:
            n = 0
        if n == VELOCITY_SAMPLES:  # full: keep the newer half (24 samples: the window holds 20 at 1 kHz)
            half = VELOCITY_SAMPLES // 2
            self.recent_t[:half] = self.recent_t[half:]
            self.recent_x[:half] = self.recent_x[half:]
            n = half
        self.recent_t[n], self.recent_x[n] = t, x
        self.recent_n = n + 1
        return handle_velocity(self.recent_t[:n + 1], self.recent_x[:n + 1])


class TeleopService:
    """Owns the sessions and control; publishes :class:`TeleopPart`."""

    def __init__(self, hub: Hub, motion: MotionService, force_stream, *,
                 options: PassivityOptions | None = None, silent_after: float = SILENT_AFTER_S) -> None:
        self.hub = hub
        self.motion = motion
        self.options = options or PassivityOptions()
        self.silent_after = float(silent_after)
        self._lock = threading.Lock()
        self._sessions: dict[str, Session] = {}
        self._holder: Session | None = None
        self._holder_since = 0.0
        self._controller: TeleopController | None = None
        self._ids = itertools.count(1)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._count = 0
        self._t_part = 0.0
        self._t_stats = 0.0
        self._part_lock = threading.Lock()
        self._part = TeleopPart(seq=0)
        self._last_session = None
        self._failing = ""
        force_stream.on_message.append(self._on_force)

    def initial_part(self) -> TeleopPart:
        return self._part

    def holds_master(self) -> bool:
        """A master holds control (the motion service then reads at the control rate at rest)."""
        return self._controller is not None

    # ------------------------------------------------------------------ sessions (event loop)
    def connect(self, loop: asyncio.AbstractEventLoop, address: str) -> Session:
        self._loop = loop
        session = Session(f"t{next(self._ids)}", address, loop)
        with self._lock:
            self._sessions[session.id] = session
        self._send_status(session, "connected: you watch; send take to hold control")
        self._publish(sessions_changed=True)
        return session

    async def disconnect(self, session: Session) -> None:
        with self._lock:
            self._sessions.pop(session.id, None)
            was_holder = self._holder is session
        stats = session.stats.message()
        if session.role == "master" and stats.samples_received:
            log.info("teleop session %s (%s, %s) ended: %s", session.id, session.name, session.address,
                     stats.model_dump_json())
            self._last_session = stats
        if was_holder:
            await self._let_go(session, f"{session.name} ({session.address}) disconnected: the robot holds")
        else:
            self._publish(sessions_changed=True)

    def on_sample(self, session: Session, msg, t_recv: float) -> None:
        """A sample (the event loop, up to 1 kHz): kept as the latest if it is the holder's."""
        session.stats.on_sample(msg.seq, t_recv, msg.rtt_s)
        if self._holder is not session:
            if session.latest is None:  # once: say why the robot does not follow
                self._error(session, "this session does not hold control: send take first (samples are ignored)")
            session.latest = Sample(msg.seq, msg.t, np.asarray(msg.position_m, dtype=float), msg.enable, msg.clutch,
                                    t_recv)
            return
        prev = session.latest
        if prev is not None and msg.seq <= prev.seq:
            return  # late or repeated: the newest wins
        x = np.asarray(msg.position_m, dtype=float)
        if msg.work_j is not None:
            session.work_total += msg.work_j
        elif prev is not None:
            session.work_total += held_work(session.force_sent, x - prev.x)  # as if held since the last sample
        session.work_reported = msg.work_j is not None
        session.latest = Sample(msg.seq, msg.t, x, msg.enable, msg.clutch, t_recv, session.velocity_after(msg.t, x))
        commanding = msg.enable and not msg.clutch
        rising = commanding and not session.commanding
        session.commanding = commanding
        controller = self._controller
        if (rising and controller is not None and not controller.streaming
                and t_recv - session.last_open_try >= RETRY_OPEN_S):
            session.last_open_try = t_recv
            asyncio.get_running_loop().create_task(self._open(controller))

    async def handle(self, session: Session, msg) -> None:
        """A control message (hello, mapping, take, release)."""
        try:
            if msg.type == "hello":
                if self._holder is session and msg.role != session.role:
                    raise InvalidRequest("role: release control before changing role")
                session.name, session.role = msg.name, msg.role
                if msg.mapping is not None:
                    session.mapping = mapping_of(msg.mapping)
                self._send_status(session, f"hello, {session.name}")
            elif msg.type == "mapping":
                session.mapping = mapping_of(msg.mapping)
                self._send_status(session, "mapping set" + (" (the target re-centred)" if self._holder is session else ""))
                if self._holder is session:
                    self._publish(force=True)
            elif msg.type == "take":
                await self.take(session, take_over=msg.take_over)
            elif msg.type == "release":
                await self.release(session)
        except InvalidRequest as exc:
            self._error(session, str(exc))

    async def take(self, session: Session, *, take_over: bool = False) -> None:
        with self._lock:
            holder = self._holder
            if holder is session:
                self._send_status(session, "you already hold control")
                return
            if holder is not None and not take_over:
                self._error(session, f"control is held by {holder.name} ({holder.address}) since "
                                     f"{time.strftime('%H:%M:%S', time.localtime(self._holder_since))}: ask it to "
                                     "release, or send take with take_over")
                return
            previous = self._controller
            self._holder, self._holder_since = session, time.time()
            self._controller = (TeleopController(session, lambda: self.hub.setup.config, options=self.options,
                                                 silent_after=self.silent_after, on_state=self._state_changed)
                                if session.role == "master" else None)
            controller = self._controller
        session.commanding = False
        if previous is not None:
            await self._close(previous)
        if holder is not None:
            self._send_status(holder, f"control taken over by {session.name} ({session.address})")
            log.warning("teleop: %s took control over from %s", session.name, holder.name)
        log.info("teleop: %s (%s, %s) holds control", session.name, session.role, session.address)
        if controller is not None:
            await asyncio.get_running_loop().run_in_executor(None, load_line_kernels, self.hub.setup.config)
            if self._controller is controller:  # not let go while the kernels loaded
                await self._open(controller)
        self._broadcast(f"{session.name} holds control")
        self._publish(force=True)

    async def release(self, session: Session) -> None:
        if self._holder is not session:
            self._error(session, "this session does not hold control")
            return
        await self._let_go(session, f"{session.name} released control: the robot holds")

    async def _let_go(self, session: Session, why: str) -> None:
        """Nobody holds control any more; the stream's close is asked for before the first
        ``await`` (a handler cancelled while it waits has let go all the same)."""
        with self._lock:
            if self._holder is not session:
                return
            controller, self._holder, self._controller = self._controller, None, None
        closing = None if controller is None else self.motion.close_stream(controller)
        log.info("teleop: %s", why)
        self._broadcast(why)
        self._publish(force=True)
        if closing is not None:
            await self._wait_closed(closing, controller)

    async def _open(self, controller: TeleopController) -> None:
        controller.refusal = ""
        try:
            await asyncio.wait_for(asyncio.wrap_future(self.motion.open_stream(controller)), SERVICE_TIMEOUT_S)
        except Refused as exc:
            controller.refusal = f"the robot does not take the stream: {exc.reason}"
        except asyncio.TimeoutError:
            controller.refusal = "the robot's control loop did not answer in time"
        if controller.refusal and self._controller is controller:
            self._send_status(controller.session, controller.refusal)

    async def _close(self, controller: TeleopController) -> None:
        await self._wait_closed(self.motion.close_stream(controller), controller)

    async def _wait_closed(self, closing, controller: TeleopController) -> None:
        try:
            await asyncio.wait_for(asyncio.wrap_future(closing), SERVICE_TIMEOUT_S)
        except asyncio.TimeoutError:
            log.error("teleop: the control loop did not close %s's stream in time", controller.name)

    # ------------------------------------------------------------------ messages out (event loop)
    def _status(self, session: Session, reason: str) -> TeleopStatus:
        holder = self._holder
        controller = self._controller
        state, why = ("idle", "") if controller is None else controller.state
        if holder is not None and holder.role == "dashboard":
            state, why = "idle", "the dashboard page holds control"
        return TeleopStatus(
            session=session.id, holder=None if holder is None else self._holder_public(holder),
            you_hold_control=holder is session, state=state, reason=reason or why,
            mapping=mapping_public(session.mapping), sessions=len(self._sessions),
        )

    def _holder_public(self, holder: Session) -> HolderPublic:
        return HolderPublic(session=holder.id, name=holder.name, role=holder.role, since=self._holder_since,
                            address=holder.address)

    def _send_status(self, session: Session, reason: str = "") -> None:
        session.outbox.put(self._status(session, reason).model_dump_json())

    def _broadcast(self, reason: str = "") -> None:
        with self._lock:
            sessions = list(self._sessions.values())
        for s in sessions:
            self._send_status(s, reason)

    def _error(self, session: Session, detail: str) -> None:
        session.outbox.put(TeleopError(detail=detail).model_dump_json())

    def error_text(self, detail: str, errors: list | None = None) -> str:
        return TeleopError(detail=detail, errors=errors or []).model_dump_json()

    # ------------------------------------------------------------------ control thread
    def _state_changed(self, state: str, reason: str) -> None:
        loop = self._loop
        if loop is not None:
            loop.call_soon_threadsafe(self._broadcast, reason)
        self._publish(force=True)

    def _on_force(self, msg) -> None:
        """Every force-stream message (control thread): the holder's force message."""
        controller = self._controller
        if controller is None:
            return
        try:
            self._force_message(controller, msg)
        except Exception as exc:  # noqa: BLE001 - the force channel must not stop the control loop
            if str(exc) != self._failing:
                log.exception("teleop force channel")
                self._failing = str(exc)

    def _force_message(self, controller: TeleopController, msg) -> None:
        out, t_recv = controller.on_force(msg)
        text = out.model_dump_json()
        self._count += 1
        holder = controller.session
        with self._lock:
            watchers = [s for s in self._sessions.values() if s is not holder] if self._count % WATCH_EVERY == 0 else []
        loop = holder.loop
        loop.call_soon_threadsafe(functools.partial(holder.outbox.put, text, force=True, t_recv=t_recv,
                                                    stats=holder.stats, force_n=np.asarray(out.force_n)))
        for s in watchers:
            loop.call_soon_threadsafe(functools.partial(s.outbox.put, text, force=True, stats=s.stats))
        self._publish()

    # ------------------------------------------------------------------ the part (any thread)
    def _publish(self, *, force: bool = False, sessions_changed: bool = False) -> None:
        now = time.monotonic()
        if not (force or sessions_changed) and now - self._t_part < PART_PERIOD_S:
            return
        with self._part_lock:
            self._t_part = now
            with self._lock:
                holder, controller, n = self._holder, self._controller, len(self._sessions)
            part = self._part
            if holder is None:
                new = TeleopPart(seq=part.seq + 1, sessions=n, last_session=self._last_session)
            else:
                stats = part.stats
                if force or stats is None or stats.session != holder.id or now - self._t_stats >= 1.0:
                    stats, self._t_stats = holder.stats.message(), now
                state, reason = ("idle", "the dashboard page holds control") if controller is None else controller.state
                offset = None if controller is None else controller.offset
                new = TeleopPart(
                    seq=part.seq + 1, holder=self._holder_public(holder), state=state, reason=reason,
                    mapping=mapping_public(holder.mapping),
                    workspace_corners=None if offset is None else workspace_corners(holder.mapping.mapping, offset),
                    target=None if controller is None else controller.target,
                    passivity=None if controller is None else controller.passivity_public(),
                    stats=stats, sessions=n,
                    last_session=self._last_session)
            self._part = new
            self.hub.publish(new)

    # ------------------------------------------------------------------ per-session tick (event loop)
    def stats_text(self, session: Session) -> str:
        return session.stats.message().model_dump_json()

    def close(self) -> None:
        """Stop streaming (the app's shutdown): the motion service is closed next."""
        with self._lock:
            controller, self._holder, self._controller = self._controller, None, None
        if controller is not None:
            self.motion.close_stream(controller)


