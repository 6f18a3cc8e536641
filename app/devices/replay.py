"""Devices that replay a recorded session through the Camera and Tracker protocols.

Samples and frames come back with their recorded timestamps and in their recorded order; none
is dropped. The camera's frames are the MJPG-decoded video (close to, not bit-equal to, what
the camera gave). Both devices of one :func:`replay_devices` call share a :class:`ReplayClock`:

* real time (``speed`` 1.0, or faster/slower): the session time is
  ``t_first + (wall - wall_start) * speed``; the tracker returns every sample due by now, and
  the camera waits (up to its timeout) for the next frame to fall due;
* as fast as possible (``speed=None``): time moves only as the devices are read. While the
  camera runs (started, frames left) it drives the clock: each ``Camera.read()`` moves it to the
  next frame's time, and ``Tracker.read()`` returns the samples up to that frame, as in a live
  procedure. Without a running camera, each ``Tracker.read()`` moves the clock to the next
  sample and returns that one.

The clock starts with the first ``start()`` of either device; :meth:`ReplayClock.pause` and
:meth:`ReplayClock.resume` hold it (real time).
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from app.devices.base import CameraFrame, DeviceError, TrackerSample

if TYPE_CHECKING:
    from app.sessions.reader import Session

__all__ = ["ReplayCamera", "ReplayClock", "ReplayDevices", "ReplayTracker", "replay_devices"]


class ReplayClock:
    """Session time for replay devices; see the module docstring.

    Parameters
    ----------
    t_first_s : float
        Session time at the start (the first recorded timestamp).
    speed : float or None
        Wall-clock multiple (1.0 = real time); None = as fast as the devices are read.
    clock, sleep : callable
        Wall clock and sleep (injectable for tests).
    """

    def __init__(self, t_first_s: float, *, speed: float | None = 1.0,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        if speed is not None and not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be > 0 or None (as fast as possible), got {speed}")
        self.speed = speed
        self._clock, self._sleep = clock, sleep
        self._lock = threading.Lock()
        self._t = float(t_first_s)  # session time when paused / as-fast-as-possible time
        self._wall0: float | None = None  # wall time at which session time was self._t
        self._started = False
        self.camera_driven = False  # as fast as possible: a running camera moves the clock

    @property
    def started(self) -> bool:
        return self._started

    @property
    def realtime(self) -> bool:
        return self.speed is not None

    def start(self) -> None:
        with self._lock:
            if not self._started:
                self._started = True
                if self.speed is not None:
                    self._wall0 = self._clock()

    def now(self) -> float:
        """Current session time (s)."""
        with self._lock:
            return self._now()

    def pause(self) -> None:
        with self._lock:
            if self._wall0 is not None:
                self._t, self._wall0 = self._now(), None

    def resume(self) -> None:
        with self._lock:
            if self._started and self.speed is not None and self._wall0 is None:
                self._wall0 = self._clock()

    def advance_to(self, t_s: float) -> None:
        """As fast as possible: move the clock forward to ``t_s`` (never back)."""
        if self.speed is not None:
            raise DeviceError("advance_to is for as-fast-as-possible replay; this one is timed")
        with self._lock:
            self._t = max(self._t, float(t_s))

    def wait_until(self, t_s: float, timeout_s: float) -> bool:
        """Real time: sleep until session time ``t_s`` if that is within ``timeout_s``."""
        with self._lock:
            due = None if self.speed is None or self._wall0 is None else (
                (t_s - self._now()) / self.speed)
        if due is None:
            if self.speed is not None and timeout_s > 0:
                self._sleep(timeout_s)  # paused: wait as asked, do not make the caller spin
            return False
        if due > timeout_s:
            if timeout_s > 0:
                self._sleep(timeout_s)
            return False
        if due > 0:
            self._sleep(due)
        return True

    def _now(self) -> float:
        if self.speed is None or self._wall0 is None:
            return self._t
        return self._t + (self._clock() - self._wall0) * self.speed


class _ReplayStream:
    """The cursor, run state and lock shared by the replay camera and tracker."""

    _name = "replay device"

    def __init__(self, clock: ReplayClock) -> None:
        self.clock = clock
        self._next = 0
        self._running = False
        self._closed = False
        self._lock = threading.Lock()

    def _start(self) -> None:
        if self._closed:
            raise DeviceError(f"{self._name} is closed")
        self._running = True

    def _check_running(self) -> None:
        if not self._running:
            raise DeviceError(f"{self._name} is not started")


class ReplayTracker(_ReplayStream):
    """A :class:`~app.devices.base.Tracker` over a session's EM samples."""

    _name = "ReplayTracker"

    def __init__(self, samples: list[TrackerSample], clock: ReplayClock) -> None:
        super().__init__(clock)
        self._samples = samples
        self._times = np.array([s.t_s for s in samples], dtype=np.float64)

    @property
    def eof(self) -> bool:
        """True once every sample has been returned."""
        return self._next >= len(self._samples)

    def start(self) -> None:
        self._start()
        self.clock.start()

    def read(self) -> list[TrackerSample]:
        """Every sample due by the replay clock, oldest first (see the module docstring)."""
        self._check_running()
        with self._lock:
            if self.eof:
                return []
            now = self.clock.now()
            end = int(np.searchsorted(self._times, now, side="right"))
            if end <= self._next and not self.clock.realtime and not self.clock.camera_driven:
                self.clock.advance_to(self._times[self._next])
                end = self._next + 1
            out = self._samples[self._next:max(end, self._next)]
            self._next = max(end, self._next)
            return out

    def stop(self) -> None:
        self._running = False

    def close(self) -> None:
        self._running = False
        self._closed = True


class ReplayCamera(_ReplayStream):
    """A :class:`~app.devices.base.Camera` over a session's video and frames.csv."""

    _name = "ReplayCamera"

    def __init__(self, session: Session, clock: ReplayClock) -> None:
        super().__init__(clock)
        self._session = session

    @property
    def eof(self) -> bool:
        """True once every recorded frame has been returned."""
        return self._next >= len(self._session.frames)

    def start(self) -> None:
        self._start()
        self.clock.camera_driven = not self.eof
        self.clock.start()

    def read(self, timeout_s: float = 1.0) -> CameraFrame | None:
        """The next recorded frame when it falls due; None at the end or after ``timeout_s``.

        Raises
        ------
        DeviceError
            If not started, or a recorded frame cannot be decoded from the video.
        """
        self._check_running()
        with self._lock:
            if self.eof:
                return None
            k = self._next
            t = float(self._session.frames.t_s[k])
            if self.clock.realtime:
                if not self.clock.wait_until(t, timeout_s):
                    return None
            else:
                self.clock.advance_to(t)
            frame = self._session.frame(k)
            if frame is None:
                raise DeviceError(f"frame {k} of session {self._session.folder} cannot be "
                                  "decoded from its video")
            self._next = k + 1
            if self.eof:
                self.clock.camera_driven = False  # the tracker plays out the rest
            return frame

    def stop(self) -> None:
        self._running = False
        self.clock.camera_driven = False

    def close(self) -> None:
        self.stop()
        self._closed = True


@dataclass(frozen=True)
class ReplayDevices:
    camera: ReplayCamera
    tracker: ReplayTracker
    clock: ReplayClock
    session: Session


def replay_devices(session: Session | str | os.PathLike, *, speed: float | None = 1.0,
                   clock: Callable[[], float] = time.monotonic,
                   sleep: Callable[[float], None] = time.sleep) -> ReplayDevices:
    """A camera and a tracker replaying ``session`` (a loaded Session or its folder) on one
    clock; ``speed`` None replays as fast as possible."""
    if not hasattr(session, "frames"):
        from app.sessions.reader import load_session

        session = load_session(session)  # type: ignore[arg-type]
    firsts = [a[0] for a in (session.em.t_s, session.frames.t_s) if len(a)]
    t_first = float(min(firsts)) if firsts else 0.0
    replay_clock = ReplayClock(t_first, speed=speed, clock=clock, sleep=sleep)
    return ReplayDevices(ReplayCamera(session, replay_clock),
                         ReplayTracker(session.em.samples(), replay_clock),
                         replay_clock, session)
