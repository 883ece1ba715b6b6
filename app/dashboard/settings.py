"""Settings of ``trirod serve``: one frozen dataclass, filled from CLI flags or environment.

Every field has a default that runs the simulated robot and the twin's cameras on loopback.
Environment variables (``TRIROD_TOKEN``, ``TRIROD_DATA_DIR``, ...) are read by
:meth:`Settings.from_env`; CLI flags override them.
"""

from __future__ import annotations

import ipaddress
import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8080


def default_data_dir() -> Path:
    """``$TRIROD_DATA_DIR``, else ``$XDG_DATA_HOME/trirod``, else ``~/.local/share/trirod``."""
    env = os.environ.get("TRIROD_DATA_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_DATA_HOME") or os.path.join(os.path.expanduser("~"), ".local", "share")
    return Path(base) / "trirod"


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and 'localhost'; everything else (0.0.0.0 too) is not."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def uncertainty_path(config_path: Path) -> Path:
    """Where a model calibration's uncertainty is kept beside its robot configuration."""
    return Path(config_path).with_suffix(".uncertainty.json")


def model_record_path(config_path: Path) -> Path:
    """Where a model calibration's record (when, which run, what quality) is kept beside its robot
    configuration (:func:`app.dashboard.calibration.model_record`)."""
    return Path(config_path).with_suffix(".calibration.json")


@dataclass(frozen=True)
class Settings:
    """Everything ``create_app`` needs (SI units, seconds)."""

    host: str = DEFAULT_HOST
    """Address uvicorn binds; anything but loopback requires ``token``."""
    port: int = DEFAULT_PORT
    data_dir: Path = field(default_factory=default_data_dir)
    """Holds ``runs.sqlite3`` (WAL) and ``calibration.json``."""
    token: str | None = None
    """Bearer token for requests that move the robot or change state (required off loopback)."""
    cors_origins: tuple[str, ...] = ()
    """Origins allowed by CORS; empty: CORS middleware not installed."""
    allowed_hosts: tuple[str, ...] = ()
    """Host names the server answers to besides its loopback names and bound address (a DNS
    name of the lab's, a reverse proxy's); any other ``Host`` is refused (DNS rebinding)."""
    anonymous_read: bool = False
    """With a token: let requests without it read the state, streams, cameras and 3-D view
    (viewers); without this, reads need the token too."""

    # --- the setup -------------------------------------------------------------------
    serial_port: str | None = None
    """Servo bus of a real robot (e.g. /dev/ttyUSB0); None: simulated robot."""
    camera_devices: tuple[str, ...] = ()
    """Real cameras (OpenCV device indices or URLs); empty: the twin's simulated cameras."""
    calibration_file: Path | None = None
    """Camera calibration JSON (design.md section 5); None: data_dir/calibration.json or defaults."""
    config_file: Path | None = None
    """Robot configuration TOML; None: the default configuration."""
    servo_calibration_file: Path | None = None
    """Servo calibration JSON (``trirod calibrate servos``); None: the datasheet's constants."""
    twin_seed: int = 0
    """Seed of the synthetic twin (simulated setup only)."""
    twin_scene: str = "clean"
    """What the simulated cameras see: "clean" (the twin on black velvet) or "lab" (a lab's
    room, light and optics: :mod:`model.imaging.lab`)."""
    sim_force: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """External force on the simulated robot's sphere [N] (a hanging mass: (0, 0, -m g))."""

    # --- rates and limits --------------------------------------------------------------
    control_rate_hz: float = 100.0
    """Control loop: read joints, advance the setpoint, solve the model, publish."""
    camera_rate_hz: float = 3.0
    """Live camera previews (only while something changes)."""
    preview_width: int = 480
    """Width of the live camera previews [px]."""
    preview_process: bool = True
    """Render the simulated cameras' previews in a child process of lower priority."""
    fit_process: bool = True
    """Fit force tracking runs in a child process (:mod:`app.dashboard.fit_process`), out of
    the interpreter lock that the control loop and a teleoperation master share."""
    max_joint_speed: float = math.radians(60.0)
    """Setpoint speed towards a goal [rad/s]."""
    stream_joint_speed: float = math.radians(80.0)
    """A teleoperation master's stream moves the joints at most this fast [rad/s] (the servo
    layer refuses goals faster than 90 deg/s)."""
    path_check_step: float = math.radians(1.0)
    """Spacing of the safety checks along the straight joint path to a goal [rad]."""
    viser_port: int = 0
    """Loopback port of viser's own server behind the proxy; 0: any free port."""
    enable_scene: bool = True
    """Start the viser scene (tests of the bare API switch it off)."""
    foxglove_port: int | None = None
    """Loopback port of a live Foxglove WebSocket (foxglove-sdk) with the recording's topics;
    None: none."""

    def __post_init__(self) -> None:
        if not (0 <= int(self.port) <= 65535):
            raise ValueError(f"port: expected 0..65535, got {self.port!r}")
        if self.token is not None and (len(self.token) < 8 or self.token != self.token.strip()):
            raise ValueError("token: use at least 8 characters, without spaces at either end "
                             "(a header value loses them, so such a token could never match)")
        if not is_loopback(self.host) and not self.token:
            raise ValueError(
                f"host {self.host!r} is not a loopback address: a token is required "
                "(--token or TRIROD_TOKEN) for requests that move the robot or change state"
            )
        for name in ("control_rate_hz", "camera_rate_hz", "max_joint_speed", "stream_joint_speed", "path_check_step"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be a positive number, got {v!r}")
        if self.twin_scene not in ("clean", "lab"):
            raise ValueError(f"twin_scene: expected 'clean' or 'lab', got {self.twin_scene!r}")
        if self.foxglove_port is not None and not (0 <= int(self.foxglove_port) <= 65535):
            raise ValueError(f"foxglove_port: expected 0..65535, got {self.foxglove_port!r}")
        for h in self.allowed_hosts:
            if not h or any(c in h for c in "/@ ") or h.startswith("*"):
                raise ValueError(f"allowed_hosts: {h!r} is not a host name (a name or address, no port, no wildcard)")
        object.__setattr__(self, "data_dir", Path(self.data_dir))

    @property
    def simulated(self) -> bool:
        """True when the robot is simulated (no serial port)."""
        return self.serial_port is None

    @property
    def auth_required(self) -> bool:
        """Requests that move the robot or change state need the token."""
        return self.token is not None

    @property
    def read_requires_token(self) -> bool:
        """Reads (state, streams, cameras, 3-D view) need the token too."""
        return self.token is not None and not self.anonymous_read

    @property
    def db_path(self) -> Path:
        return self.data_dir / "runs.sqlite3"

    @property
    def recordings_dir(self) -> Path:
        """Where recordings are kept (``ID.mcap`` and ``ID.json``)."""
        return self.data_dir / "recordings"

    @property
    def saved_calibration_path(self) -> Path:
        return self.data_dir / "calibration.json"

    @property
    def saved_config_path(self) -> Path:
        """The robot configuration a confirmed model calibration saved (used when no ``config_file``)."""
        return self.data_dir / "robot.toml"

    @property
    def saved_uncertainty_path(self) -> Path:
        """What that model calibration left of the model's parameter errors (JSON,
        :func:`model.estimation.uncertainty_to_dict`): the estimates' model covariance."""
        return uncertainty_path(self.saved_config_path)

    @property
    def saved_model_record_path(self) -> Path:
        """When and how well that model calibration was made (JSON)."""
        return model_record_path(self.saved_config_path)

    @classmethod
    def from_env(cls, **overrides: object) -> Settings:
        """Defaults, then ``TRIROD_*`` environment variables, then ``overrides`` (not None)."""
        values: dict[str, object] = {}
        env = os.environ
        if env.get("TRIROD_TOKEN"):
            values["token"] = env["TRIROD_TOKEN"]
        if env.get("TRIROD_HOST"):
            values["host"] = env["TRIROD_HOST"]
        if env.get("TRIROD_PORT"):
            values["port"] = int(env["TRIROD_PORT"])
        if env.get("TRIROD_ALLOWED_HOSTS"):
            values["allowed_hosts"] = tuple(h.strip() for h in env["TRIROD_ALLOWED_HOSTS"].split(",") if h.strip())
        if env.get("TRIROD_CORS_ORIGINS"):
            values["cors_origins"] = tuple(o.strip() for o in env["TRIROD_CORS_ORIGINS"].split(",") if o.strip())
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)  # type: ignore[arg-type]

    def replace(self, **changes: object) -> Settings:
        return replace(self, **changes)  # type: ignore[arg-type]
