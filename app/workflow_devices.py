"""Real devices for the workflow: an OpenIGTLink EM tracker and a video source, no robot.

:class:`DeviceBackend` is the :class:`~app.workflow_backend.Backend` of ``spreg serve
--devices igtl``: the tracker is :class:`app.devices.igtl.IgtlTracker` (e.g. PLUS or Slicer
relaying the EM sensor), the endoscope video :class:`app.devices.video.VideoCamera` (a camera
index or a video file). **No robot is connected**, so the Drive step is a *manual recording*
(:class:`ManualRecording`): while the physician drives the scope by hand, the EM samples and
the video are recorded into the session; Start, Pause, Resume, Stop and the emergency stop
work (the stop only marks the recording, there is nothing to stop), while Take over,
teleoperation and Hand back are refused with that explanation. Registration is the same
DA-ICP as in simulation.
"""

from __future__ import annotations

import argparse
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.devices.base import TrackerSample
from app.workflow_backend import DeviceSet

__all__ = ["DeviceBackend", "ManualRecording", "ManualStatus", "add_device_options",
           "backend_from_args"]

#: a running recording says so after this long without a valid EM sample
EM_SILENCE_NOTE_S = 2.0

NO_ROBOT = ("no robot is connected: the scope is driven by hand and this drive only records "
            "the EM tracker and the video")


class ManualStatus:
    """What :meth:`ManualRecording.status` reports (the autopilot status fields the page
    reads)."""

    def __init__(self, **values: Any) -> None:
        self.__dict__.update(values)


class ManualRecording:
    """Records a hand-driven survey: EM samples and camera frames into ``recorder``.

    Satisfies :class:`~app.workflow_backend.AutopilotLike`; see the module docstring.
    """

    def __init__(self, camera: Any, tracker: Any, recorder: Any = None, *,
                 poll_s: float = 0.02) -> None:
        self.camera, self.tracker, self.recorder = camera, tracker, recorder
        self.poll_s = float(poll_s)
        self._lock = threading.Lock()
        self._state = "idle"
        self._reason: str | None = None
        self._samples: list[TrackerSample] = []
        self._last_frame = None
        self._t0 = 0.0
        self._last_valid = 0.0  # monotonic time of the last valid EM sample (or the start)
        self._done = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        with self._lock:
            if self._state != "idle":
                raise RuntimeError(f"cannot start while {self._state}")
            self._state, self._t0 = "running", time.monotonic()
            self._last_valid = self._t0
        self._event("start", "manual recording started (no robot)")
        self._thread = threading.Thread(target=self._loop, name="spreg-manual", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        try:
            while not self._stop.is_set():
                self._poll()
        except Exception as e:  # a lost device or a failed write ends the recording
            reason = f"device error: {e}"
            with self._lock:
                self._state, self._reason = "aborted", reason
            try:
                self._event("aborted", reason)
            except Exception:  # the recorder may be what failed
                pass
        finally:
            self._done.set()  # the workflow waits on this: it must always come

    def _poll(self) -> None:
        samples = self.tracker.read()
        frame = self.camera.read(timeout_s=self.poll_s) if self.camera else None
        with self._lock:
            recording = self._state == "running"
            if recording:
                self._samples.extend(samples)
            if any(s.valid for s in samples):
                self._last_valid = time.monotonic()
            if frame is not None:
                self._last_frame = frame
        if recording and self.recorder is not None:
            for s in samples:
                self.recorder.record_em(s)
            if frame is not None:
                self.recorder.record_frame(frame)
        if frame is None:
            time.sleep(self.poll_s)

    def _event(self, kind: str, message: str) -> None:
        if self.recorder is not None and not getattr(self.recorder, "closed", False):
            self.recorder.record_event(kind, message)

    def _set(self, allowed: tuple[str, ...], state: str, action: str,
             reason: str | None = None) -> None:
        with self._lock:
            if self._state not in allowed:
                raise RuntimeError(f"cannot {action} while {self._state}")
            self._state, self._reason = state, reason
        self._event(action, reason or state)

    def pause(self) -> None:
        self._set(("running",), "paused", "pause")

    def resume(self) -> None:
        self._set(("paused", "stopped"), "running", "resume")

    def emergency_stop(self, reason: str = "emergency stop") -> None:
        """Marks the recording stopped (no robot to stop); Resume or Stop after it."""
        with self._lock:
            if self._state in ("done", "aborted"):
                return
            self._state, self._reason = "stopped", f"{reason}; {NO_ROBOT}"
        self._event("estop", reason)

    def stop(self, reason: str = "recording ended by the operator") -> None:
        with self._lock:
            if self._state in ("done", "aborted"):
                return
            self._state, self._reason = "done", reason
        self._event("stop", reason)
        self._stop.set()

    def take_over(self) -> None:
        raise RuntimeError(NO_ROBOT)

    def teleop(self, cmd: Any) -> None:
        raise RuntimeError(NO_ROBOT)

    def hand_back(self) -> None:
        raise RuntimeError(NO_ROBOT)

    def wait(self, timeout_s: float | None = None) -> bool:
        return self._done.wait(timeout_s)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def trajectory(self) -> list[TrackerSample]:
        with self._lock:
            return list(self._samples)

    def status(self) -> ManualStatus:
        """The page's status fields. While running, ``reason`` says when no valid EM sample
        has come for :data:`EM_SILENCE_NOTE_S` (sensor out of the field, or the tracker's
        server has stopped sending)."""
        now = time.monotonic()
        with self._lock:
            reason = self._reason
            silent = now - self._last_valid
            if reason is None and self._state == "running" and silent >= EM_SILENCE_NOTE_S:
                reason = (f"no valid EM sample for {silent:.0f} s: is the sensor in the field "
                          "and the tracker's server sending?")
            return ManualStatus(
                state=self._state, mode="manual recording", target_name="-",
                landmarks_reached=(), landmarks_skipped=(), progress=0.0,
                elapsed_s=now - self._t0 if self._t0 else 0.0,
                n_em_samples=len(self._samples), reason=reason,
                last_frame=self._last_frame, last_prediction=None, target_id=None)


class DeviceBackend:
    """OpenIGTLink tracker + video source, no robot (see the module docstring).

    ``tip_T_cam`` is the camera's calibration on the sensor (identity if not known: the
    virtual view is then drawn from the sensor's pose).
    """

    name = "OpenIGTLink tracker + video (no robot)"

    def __init__(self, *, igtl_host: str = "127.0.0.1", igtl_port: int = 18944,
                 device_name: str = "ToolToReference", video_source: int | str = 0,
                 video_fps: float | None = None,
                 tip_T_cam: NDArray[np.float64] | None = None) -> None:
        self.igtl_host, self.igtl_port, self.device_name = igtl_host, int(igtl_port), device_name
        self.video_source, self.video_fps = video_source, video_fps
        self.tip_T_cam = np.eye(4) if tip_T_cam is None else np.asarray(tip_T_cam, float)

    def model_choices(self) -> tuple[str, ...]:
        return ("none",)

    def model_note(self, kind: str) -> str:
        return (f"Real devices: EM tracker over OpenIGTLink ({self.igtl_host}:{self.igtl_port}, "
                f"{self.device_name}) and video {self.video_source!r}. No robot is connected, "
                "so Drive records a manual survey: drive the scope by hand through the main "
                "airways, then Stop and Register.")

    def prepare_model(self, kind: str, plan: Any, progress, *,
                      train_minutes: float | None = None) -> None:
        if kind != "none":
            raise ValueError(f"model {kind!r} is not available with real devices (no robot)")
        progress(1.0, "manual recording: no perception model needed")

    def open_devices(self, plan: Any, *, seed: int, speed: float) -> DeviceSet:
        from app.devices.igtl import IgtlTracker
        from app.devices.video import VideoCamera

        tracker = IgtlTracker(self.igtl_host, self.igtl_port, self.device_name)
        camera = VideoCamera(self.video_source, fps=self.video_fps)
        tracker.start()  # raises DeviceError, shown on the page, if nothing listens
        try:
            camera.start()
        except Exception:
            tracker.close()
            raise

        def close() -> None:
            camera.close()
            tracker.close()

        return DeviceSet(camera, tracker, None, self.tip_T_cam, close=close)

    def make_perceiver(self, kind: str, prepared: Any, plan: Any, devices: DeviceSet) -> None:
        return None

    def make_autopilot(self, devices: DeviceSet, plan: Any, route: Any, perceiver: Any,
                       recorder: Any) -> ManualRecording:
        return ManualRecording(devices.camera, devices.tracker, recorder)

    def register(self, samples: Sequence[TrackerSample], plan: Any):
        from app.survey import register_samples

        return register_samples(list(samples), plan)


def add_device_options(p: argparse.ArgumentParser) -> None:
    """``--devices sim|igtl`` and the real devices' options (for ``spreg serve``)."""
    p.add_argument("--devices", choices=("sim", "igtl"), default="sim",
                   help="sim: simulated robot, EM tracker and endoscope; igtl: an OpenIGTLink "
                        "EM tracker plus a video source, no robot (Drive records a manual "
                        "survey)")
    p.add_argument("--igtl", default="127.0.0.1:18944", metavar="HOST:PORT",
                   help="OpenIGTLink server streaming the EM sensor (igtl; default "
                        "127.0.0.1:18944, PlusServer's port)")
    p.add_argument("--igtl-device", default="ToolToReference", metavar="NAME",
                   help="TRANSFORM device name of the tip sensor (igtl; PLUS: <From>To<To>)")
    p.add_argument("--video", default="0", metavar="SOURCE",
                   help="endoscope video (igtl): a camera index (0) or a video file")


def backend_from_args(args: argparse.Namespace) -> DeviceBackend | None:
    """The backend the options ask for: None for the simulator (the default)."""
    if getattr(args, "devices", "sim") != "igtl":
        return None
    host, _, port = str(args.igtl).rpartition(":")
    if not host or not port.isdigit():
        raise SystemExit(f"--igtl must be HOST:PORT, got {args.igtl!r}")
    video = int(args.video) if str(args.video).isdigit() else str(args.video)
    return DeviceBackend(igtl_host=host, igtl_port=int(port), device_name=args.igtl_device,
                         video_source=video)
