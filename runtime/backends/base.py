"""The backend seam: one lifecycle for the MuJoCo twin, the mirror mock and hardware drivers.

Lifecycle (after ros2_control's hardware interface and LeRobot's robot class)::

    backend = make_backend(profile)          # nothing opened yet; features readable
    backend.connect()                        # open the sim / bus / link
    backend.activate(seed)                   # drives enabled, state reset
    state = backend.read(t, dt)              # measured state at time t
    applied = backend.write(t, dt, command)  # apply a command over [t, t + dt); returns it after clipping
    backend.deactivate(); backend.disconnect()

Time always comes from the caller (the control loop). A simulated backend advances its physics by
``dt`` inside ``write``; a hardware backend sends the set-point and returns.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field

import numpy as np

N_ARM_JOINTS = 6


@dataclass(frozen=True)
class Feature:
    shape: tuple[int, ...]
    unit: str
    doc: str = ""


@dataclass
class RobotState:
    """What ``read`` returns. ``objects`` holds perceived object positions (base frame, metres):
    ground truth in the twin, a perception module's estimate on hardware."""

    t: float
    joint_pos: np.ndarray  # [6] rad
    joint_vel: np.ndarray  # [6] rad/s
    gripper: float  # finger opening per finger [m], 0 = closed
    objects: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class JointCommand:
    joint_pos: np.ndarray  # [6] rad, position set-point at the end of the period
    gripper: float  # finger opening set-point [m]


def check_points(opts, names: tuple[str, ...], src: str) -> None:
    """Backend options that are positions: each must be 3 finite numbers (x, y, z), else a
    :class:`~vias.runtime.config.ProfileError` naming the file and the field."""
    from ..config import ProfileError

    for name in names:
        v = getattr(opts, name)
        if len(v) != 3 or not np.all(np.isfinite(np.asarray(v, float))):
            raise ProfileError(f"{src}: field 'backend.options.{name}' must list 3 finite numbers (x, y, z), got {v!r}")


class BackendError(RuntimeError):
    pass


class Backend(abc.ABC):
    """Base class. Subclasses register themselves with :func:`vias.runtime.backends.register`."""

    #: registry name, e.g. "mujoco"
    name: str = ""
    #: True if the backend owns simulated time (the loop then never reads the wall clock)
    simulated: bool = True

    def __init__(self, profile) -> None:
        self.profile = profile
        self._connected = False
        self._active = False
        self._activations = 0

    # -- features: readable while disconnected ------------------------------------------------
    @property
    def observation_features(self) -> dict[str, Feature]:
        return {
            "joint_pos": Feature((N_ARM_JOINTS,), "rad", "arm joint positions"),
            "joint_vel": Feature((N_ARM_JOINTS,), "rad/s", "arm joint velocities"),
            "gripper": Feature((1,), "m", "finger opening (per finger), 0 = closed"),
            "objects.block": Feature((3,), "m", "block position, base frame"),
            "objects.place_point": Feature((3,), "m", "placement point, base frame"),
        }

    @property
    def action_features(self) -> dict[str, Feature]:
        return {
            "joint_pos": Feature((N_ARM_JOINTS,), "rad", "arm position set-point"),
            "gripper": Feature((1,), "m", "finger opening set-point"),
        }

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def is_active(self) -> bool:
        return self._active

    @property
    def activations(self) -> int:
        """How many times the drives have been activated. A consumer that remembers a command it
        sent compares this to know the drives were (re)enabled since, holding whatever they read."""
        return self._activations

    # -- lifecycle ------------------------------------------------------------------------------
    def connect(self) -> None:
        if self._connected:
            raise BackendError(f"backend '{self.name}' is already connected")
        self._connect()
        self._connected = True

    def activate(self, seed: int | None = None) -> None:
        self._require(connected=True)
        try:
            self._activate(seed)
        except BaseException:
            # some drives may have been enabled before the failure: take them all back, best effort
            try:
                self._deactivate()
            except Exception:  # noqa: BLE001 - the activation's own error is the one to report
                pass
            raise
        self._active = True
        self._activations += 1

    def read(self, t: float, dt: float) -> RobotState:
        self._require(connected=True, active=True)
        return self._read(t, dt)

    def write(self, t: float, dt: float, command: JointCommand) -> JointCommand:
        """Apply ``command`` over the period; returns the command actually applied after clipping."""
        self._require(connected=True, active=True)
        return self._write(t, dt, command)

    def deactivate(self) -> None:
        try:
            if self._active:
                self._deactivate()
        finally:
            self._active = False

    def disconnect(self) -> None:
        """Deactivate if active, then close the link, even if deactivating failed or was interrupted."""
        try:
            if self._active:
                self.deactivate()
        finally:
            try:
                if self._connected:
                    self._disconnect()
            finally:
                self._connected = False

    def _require(self, connected: bool = False, active: bool = False) -> None:
        if connected and not self._connected:
            raise BackendError(f"backend '{self.name}' is not connected")
        if active and not self._active:
            raise BackendError(f"backend '{self.name}' is not active")

    # -- link figures (hardware backends) --------------------------------------------------------
    def diagnostics(self) -> dict[str, float]:
        """Figures of the last read/write exchange (e.g. a bus round trip), logged each tick under
        ``backend/``. Simulated backends have none."""
        return {}

    def link_summary(self) -> str | None:
        """One line on the link over the whole run, for the run summary (hardware backends)."""
        return None

    # -- to implement -------------------------------------------------------------------------
    @abc.abstractmethod
    def _connect(self) -> None: ...

    @abc.abstractmethod
    def _activate(self, seed: int | None) -> None: ...

    @abc.abstractmethod
    def _read(self, t: float, dt: float) -> RobotState: ...

    @abc.abstractmethod
    def _write(self, t: float, dt: float, command: JointCommand) -> JointCommand: ...

    def _deactivate(self) -> None:
        pass

    def _disconnect(self) -> None:
        pass
