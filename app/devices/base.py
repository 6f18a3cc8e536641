"""Device protocols: camera, EM tracker, robot; and the timestamped samples they produce.

Every sample carries ``t_s``, a monotonic timestamp from its source (seconds). Poses are 4x4
float64 ``a_T_b`` matrices in mm. A device never passes on a NaN pose: a sample that has no
valid pose has ``valid=False`` and ``em_T_tip=None``.

All devices follow the same life cycle: ``start()``, then reads/commands, ``stop()`` (may be
restarted), ``close()`` (final). ``Robot.stop()`` is an emergency stop that any thread may call.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "Camera",
    "CameraFrame",
    "DeviceError",
    "Robot",
    "RobotCommand",
    "RobotLimits",
    "RobotState",
    "Tracker",
    "TrackerSample",
    "TrackerStatus",
    "is_rigid_pose",
]

#: how far a tracker's rotation block may be from a rotation (largest entry of R^T R - I, and
#: |det R - 1|) and its last row from (0, 0, 0, 1): float32 on the wire and a source's own
#: rounding stay orders of magnitude inside it; a scaled, sheared or zero matrix does not
RIGID_TOLERANCE = 1e-2


class DeviceError(RuntimeError):
    """A device is disconnected, faulted or used out of its life cycle."""


class TrackerStatus:
    """Why a tracker sample is (in)valid (strings, to keep recordings readable)."""

    OK = "ok"
    MISSING = "missing"  # the sensor was not seen (dropout)
    OUT_OF_VIEW = "out_of_view"  # outside the field generator's volume
    INVALID = "invalid"  # the source flagged the transform invalid
    DISTORTED = "distorted"  # the source reports a poor quality (e.g. field distortion)


def is_rigid_pose(matrix: NDArray, tolerance: float = RIGID_TOLERANCE) -> bool:
    """Whether ``matrix`` is a finite 4x4 rigid transform (a proper rotation and a
    translation), within ``tolerance``. Trackers mark any other pose invalid: a registration
    or a recording cannot use it."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        return False
    r = m[:3, :3]
    return bool(np.max(np.abs(r.T @ r - np.eye(3))) <= tolerance
                and abs(np.linalg.det(r) - 1.0) <= tolerance
                and np.max(np.abs(m[3] - (0.0, 0.0, 0.0, 1.0))) <= tolerance)


@dataclass(frozen=True, eq=False)
class TrackerSample:
    """One 6-DoF sample of the EM sensor at the tip.

    Attributes
    ----------
    t_s : float
        Source timestamp (monotonic seconds).
    em_T_tip : (4, 4) float64 or None
        Pose of the sensor in the field generator's frame (mm); None when not valid.
    valid : bool
    status : str
        One of :class:`TrackerStatus`.
    quality : float
        Source quality indicator in [0, 1] (1 = best), or NaN if the source has none.
    """

    t_s: float
    em_T_tip: NDArray[np.float64] | None
    valid: bool
    status: str = TrackerStatus.OK
    quality: float = float("nan")

    def __post_init__(self) -> None:
        if self.valid:
            m = None if self.em_T_tip is None else np.asarray(self.em_T_tip, dtype=np.float64)
            if m is None or m.shape != (4, 4) or not np.all(np.isfinite(m)):
                raise ValueError("a valid tracker sample needs a finite (4, 4) em_T_tip")
            object.__setattr__(self, "em_T_tip", m)
        elif self.em_T_tip is not None:
            object.__setattr__(self, "em_T_tip", None)


@dataclass(frozen=True, eq=False)
class CameraFrame:
    """One endoscope video frame: (H, W, 3) uint8 RGB, its source timestamp and index."""

    t_s: float
    image: NDArray[np.uint8]
    index: int


@dataclass(frozen=True)
class RobotLimits:
    """What the robot can do; commands beyond these are clipped."""

    max_insertion_velocity_mm_s: float = 10.0
    max_roll_rate_rad_s: float = 1.0
    max_bend_rad: float = np.radians(90.0)
    max_bend_rate_rad_s: float = np.radians(60.0)
    insertion_range_mm: tuple[float, float] = (0.0, 400.0)


@dataclass(frozen=True)
class RobotCommand:
    """Velocity and bending set-points (the robot clips them to its limits).

    ``pitch_rad`` and ``yaw_rad`` are the bending section's target angles about the tip's x and
    y axes; ``roll_rate_rad_s`` turns the whole scope about its axis.
    """

    insertion_velocity_mm_s: float = 0.0
    roll_rate_rad_s: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        values = (self.insertion_velocity_mm_s, self.roll_rate_rad_s, self.pitch_rad,
                  self.yaw_rad)
        if not all(np.isfinite(v) for v in values):
            raise ValueError(f"robot command values must be finite, got {values}")


@dataclass(frozen=True)
class RobotState:
    """What the robot reports about itself (no patient truth)."""

    t_s: float
    insertion_mm: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    contact: bool = False
    contact_force_n: float = 0.0
    stuck: bool = False
    stopped: bool = False
    fault: str | None = None


@runtime_checkable
class Camera(Protocol):
    def start(self) -> None: ...
    def read(self, timeout_s: float = 1.0) -> CameraFrame | None:
        """The next frame, or None if none came within ``timeout_s``."""
    def stop(self) -> None: ...
    def close(self) -> None: ...


@runtime_checkable
class Tracker(Protocol):
    def start(self) -> None: ...
    def read(self) -> list[TrackerSample]:
        """Every sample received since the last call, oldest first (none dropped)."""
    def stop(self) -> None: ...
    def close(self) -> None: ...


@runtime_checkable
class Robot(Protocol):
    limits: RobotLimits

    def start(self) -> None: ...
    def command(self, cmd: RobotCommand) -> None:
        """Set the current set-points; raises DeviceError while stopped or faulted."""
    def state(self) -> RobotState: ...
    def stop(self) -> None:
        """Emergency stop: zero velocities now; safe from any thread."""
    def resume(self) -> None:
        """Leave the stopped state (after an emergency stop) if no fault is active."""
    def close(self) -> None: ...
