"""Optional NDI Aurora EM tracker through ``scikit-surgerynditracker`` (not a hard dependency).

``sksurgerynditracker`` polls the tracker: each :meth:`NdiAuroraTracker.read` asks for one frame
and returns one sample for the chosen tool. Missing sensors come back from the library as
matrices of NaN; they become ``valid=False`` samples with status ``MISSING``, and a matrix that
is not rigid (:func:`~app.devices.base.is_rigid_pose`) one with status ``INVALID``. Polled faster
than the Aurora measures (about 40 Hz), the library hands back the same frame again; a frame
number already returned gives no sample.

Frames and units: ``em_T_tip`` is the sensor in the Aurora field generator's frame, in mm.
``t_s`` is ``time.monotonic()`` when the frame arrived (the library's own timestamps are
wall-clock). The Aurora quality value is an RMS error rather than a [0, 1] score, so
``quality`` is left NaN and the raw value is kept in :attr:`NdiAuroraTracker.last_rms_error`.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from app.devices.base import DeviceError, TrackerSample, TrackerStatus, is_rigid_pose

__all__ = ["NdiAuroraTracker"]

logger = logging.getLogger(__name__)

_INSTALL_HINT = "pip install scikit-surgerynditracker"


class NdiAuroraTracker:
    """NDI Aurora tracker (satisfies :class:`~app.devices.base.Tracker`).

    Parameters
    ----------
    serial_port : str, optional
        E.g. ``"/dev/ttyUSB0"``; None lets the library probe ports.
    tool_index : int
        Which of the tracked tools (in the library's port-handle order) is the tip sensor.
    ports_to_probe : int
        How many serial ports the library probes when ``serial_port`` is None.
    settings : dict, optional
        Extra ``NDITracker`` settings, merged over the defaults.

    Raises
    ------
    DeviceError
        If ``scikit-surgerynditracker`` is not installed.
    """

    def __init__(self, serial_port: str | None = None, *, tool_index: int = 0,
                 ports_to_probe: int = 20, settings: dict[str, Any] | None = None) -> None:
        try:
            from sksurgerynditracker.nditracker import NDITracker
        except ImportError as exc:
            raise DeviceError("the NDI Aurora tracker needs scikit-surgerynditracker: "
                              f"{_INSTALL_HINT}") from exc
        if tool_index < 0:
            raise ValueError(f"tool_index must be >= 0, got {tool_index}")
        self._tracker_cls = NDITracker
        self.tool_index = int(tool_index)
        self._settings: dict[str, Any] = {"tracker type": "aurora",
                                          "ports to probe": int(ports_to_probe),
                                          "verbose": False}
        if serial_port is not None:
            self._settings["serial port"] = serial_port
        self._settings.update(settings or {})
        self._tracker: Any = None
        self._tracking = False
        self.last_rms_error = float("nan")
        self._last_frame_number: Any = None

    def start(self) -> None:
        """Connect (first time) and start tracking.

        Raises
        ------
        DeviceError
            If the tracker cannot be opened or started.
        """
        try:
            if self._tracker is None:
                self._tracker = self._tracker_cls(self._settings)
            if not self._tracking:
                self._tracker.start_tracking()
                self._tracking = True
        except Exception as exc:
            raise DeviceError(f"cannot start the NDI Aurora tracker: {exc}") from exc

    def read(self) -> list[TrackerSample]:
        """The chosen tool's sample of a new Aurora frame: one, or none when the tracker has
        not measured since the last call (the tracker is polled).

        Raises
        ------
        DeviceError
            If not started, or the tracker fails.
        """
        if not self._tracking:
            raise DeviceError("NdiAuroraTracker is not started")
        try:
            _handles, _stamps, frames, tracking, quality = self._tracker.get_frame()
        except Exception as exc:
            raise DeviceError(f"NDI Aurora read failed: {exc}") from exc
        t_s = time.monotonic()
        if self.tool_index >= len(tracking):
            raise DeviceError(f"NDI Aurora reports {len(tracking)} tools, "
                              f"tool_index={self.tool_index}")
        number = frames[self.tool_index] if len(frames) > self.tool_index else None
        if number is not None and number == self._last_frame_number:
            return []  # the same measurement again
        self._last_frame_number = number
        self.last_rms_error = float(quality[self.tool_index]) if len(quality) > \
            self.tool_index else float("nan")
        return [self._to_sample(tracking[self.tool_index], t_s)]

    def stop(self) -> None:
        """Stop tracking (the serial connection stays open)."""
        if self._tracking and self._tracker is not None:
            try:
                self._tracker.stop_tracking()
            except Exception as exc:  # stopping must not raise over a dead device
                logger.warning("NDI stop_tracking failed: %s", exc)
        self._tracking = False

    def close(self) -> None:
        """Stop and close the serial connection."""
        self.stop()
        if self._tracker is not None:
            try:
                self._tracker.close()
            except Exception as exc:
                logger.warning("NDI close failed: %s", exc)
            self._tracker = None

    @staticmethod
    def _to_sample(raw: Any, t_s: float) -> TrackerSample:
        m = np.asarray(raw, dtype=np.float64)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            return TrackerSample(t_s=t_s, em_T_tip=None, valid=False,
                                 status=TrackerStatus.MISSING)
        if not is_rigid_pose(m):
            logger.warning("NDI Aurora: a pose that is not rigid, sample marked invalid")
            return TrackerSample(t_s=t_s, em_T_tip=None, valid=False,
                                 status=TrackerStatus.INVALID)
        return TrackerSample(t_s=t_s, em_T_tip=m, valid=True, status=TrackerStatus.OK)
