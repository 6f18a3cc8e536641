"""Endoscope video from OpenCV: a capture device (camera index) or a video file.

:class:`VideoCamera` grabs frames on a background thread, so :meth:`VideoCamera.read` can honour
its timeout even when the driver blocks. Frames are converted from OpenCV's BGR to RGB.

* A video file is read completely (no frame dropped; the grabber waits for the reader), as fast
  as it is consumed, or paced to ``fps`` frames per second when ``fps`` is given. At the end of
  the file :meth:`VideoCamera.read` returns None (and :attr:`VideoCamera.eof` is True).
* A live camera keeps only the freshest frames (older unread frames are dropped, visible as
  gaps in ``index``); ``fps`` is requested from the driver.

``t_s`` is ``time.monotonic()`` when the frame was grabbed; ``index`` counts grabbed frames
from 0.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from app.devices.base import CameraFrame, DeviceError

__all__ = ["VideoCamera"]

logger = logging.getLogger(__name__)

_EOF = object()  # end-of-stream marker in the frame queue
_LIVE_QUEUE = 2  # frames kept for a live camera
_FILE_QUEUE = 8  # read-ahead for a file


class VideoCamera:
    """A :class:`~app.devices.base.Camera` over ``cv2.VideoCapture``.

    Parameters
    ----------
    source : int or str
        Camera index (``0`` = first device) or a video file path (anything OpenCV's
        FFmpeg/MJPEG backends read).
    fps : float, optional
        Live camera: frame rate requested from the driver. File: playback pace in frames per
        second (real time); None reads as fast as frames are consumed.
    """

    def __init__(self, source: int | str, *, fps: float | None = None) -> None:
        if fps is not None and not (np.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be > 0, got {fps}")
        if isinstance(source, bool) or not isinstance(source, int | str | Path):
            raise TypeError(f"source must be a camera index or a file path, got {source!r}")
        self.source: int | str = source if isinstance(source, int) else str(source)
        self.fps = fps
        self._is_file = isinstance(self.source, str)
        self._cap: cv2.VideoCapture | None = None
        self._queue: queue.Queue[object] = queue.Queue(
            maxsize=_FILE_QUEUE if self._is_file else _LIVE_QUEUE)
        self._pending: CameraFrame | None = None  # grabbed but not queued when stopped
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: str | None = None
        self._eof = False
        self._index = 0
        self._closed = False

    # ------------------------------------------------------------------ life cycle
    def start(self) -> None:
        """Open the source (if needed) and start grabbing.

        Raises
        ------
        DeviceError
            If the camera or file cannot be opened, or the camera is closed.
        """
        if self._closed:
            raise DeviceError("VideoCamera is closed")
        if self._thread is not None and self._thread.is_alive():
            return
        if self._cap is None:
            self._cap = self._open()
        self._stop.clear()
        self._thread = threading.Thread(target=self._grab_loop, args=(self._cap, self._queue),
                                        name=f"spreg-video-{self.source}", daemon=True)
        self._thread.start()

    def read(self, timeout_s: float = 1.0) -> CameraFrame | None:
        """The next frame, or None at the end of a file or if none came within ``timeout_s``.

        Raises
        ------
        DeviceError
            If not started, or the camera failed (a live camera that stops delivering).
        """
        if self._thread is None:
            raise DeviceError("VideoCamera is not started")
        if self._error is not None and self._eof:  # a failure is raised on every read
            raise DeviceError(self._error)
        if self._eof:
            return None
        try:
            item = self._queue.get(timeout=max(0.0, timeout_s))
        except queue.Empty:
            if self._error is not None:
                raise DeviceError(self._error) from None
            return None
        if item is _EOF:
            self._eof = True
            if self._error is not None:
                raise DeviceError(self._error)
            return None
        if not isinstance(item, CameraFrame):  # pragma: no cover - only frames are queued
            raise DeviceError(f"unexpected queue item {item!r}")
        return item

    def stop(self) -> None:
        """Stop grabbing; a later :meth:`start` resumes (a file where it stopped)."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=5.0)
            if thread.is_alive():  # pragma: no cover - a driver hung in read()
                logger.warning("video grab thread for %r did not stop", self.source)

    def close(self) -> None:
        """Stop and release the capture device."""
        self.stop()
        self._closed = True
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    @property
    def eof(self) -> bool:
        """True once a file's last frame has been read."""
        return self._eof

    def __enter__(self) -> VideoCamera:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ internals
    def _open(self) -> cv2.VideoCapture:
        if self._is_file:
            path = Path(str(self.source))
            if not path.is_file():
                raise DeviceError(f"video file not found: {path}")
            cap = cv2.VideoCapture(str(path))
            if not cap.isOpened():
                cap.release()
                raise DeviceError(f"cannot open video file {path} (unsupported format?)")
        else:
            cap = cv2.VideoCapture(int(self.source))
            if not cap.isOpened():
                cap.release()
                raise DeviceError(f"cannot open camera {self.source}")
            if self.fps is not None and not cap.set(cv2.CAP_PROP_FPS, float(self.fps)):
                logger.warning("camera %s refused fps=%g", self.source, self.fps)
        logger.info("opened video source %r", self.source)
        return cap

    def _put(self, q: queue.Queue[object], item: object) -> bool:
        """Queue an item; False if stopped meanwhile. A live camera drops its oldest frame."""
        while not self._stop.is_set():
            try:
                q.put(item, timeout=0.05)
                return True
            except queue.Full:
                if not self._is_file:
                    try:
                        q.get_nowait()
                    except queue.Empty:
                        pass
        return False

    def _grab_loop(self, cap: cv2.VideoCapture, q: queue.Queue[object]) -> None:
        try:
            self._grab(cap, q)
        except Exception as exc:  # a driver or conversion failure must not end the thread silently
            self._error = f"video source {self.source!r} failed: {exc!r}"
            logger.exception(self._error)
            self._put(q, _EOF)

    def _grab(self, cap: cv2.VideoCapture, q: queue.Queue[object]) -> None:
        period = None if (self.fps is None or not self._is_file) else 1.0 / self.fps
        t_next = time.monotonic()
        if self._pending is not None:
            if not self._put(q, self._pending):
                return
            self._pending = None
        while not self._stop.is_set():
            if period is not None:
                delay = t_next - time.monotonic()
                if delay > 0 and self._stop.wait(delay):
                    break
                t_next = max(t_next + period, time.monotonic() - period)
            ok, bgr = cap.read()
            t_s = time.monotonic()
            if not ok or bgr is None:
                if not self._is_file:
                    self._error = f"camera {self.source} stopped delivering frames"
                    logger.error(self._error)
                self._put(q, _EOF)
                break
            if bgr.ndim == 2:
                rgb = cv2.cvtColor(bgr, cv2.COLOR_GRAY2RGB)
            elif bgr.shape[2] == 4:
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGRA2RGB)
            elif bgr.shape[2] == 3:
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            else:
                raise DeviceError(f"frames of {bgr.shape[2]} channels are not colour images "
                                  "(raw YUYV? let OpenCV convert them to BGR)")
            frame = CameraFrame(t_s=t_s, image=np.ascontiguousarray(rgb, dtype=np.uint8),
                                index=self._index)
            self._index += 1
            if not self._put(q, frame):
                self._pending = frame  # stopped: queue it on restart
                break
