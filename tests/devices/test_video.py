"""VideoCamera against a short MJPG file written with OpenCV."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.devices.base import Camera, DeviceError
from app.devices.video import VideoCamera

# RGB colours of the 10 frames
COLOURS = [(255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 255), (0, 0, 0)] * 2
H, W = 48, 64


@pytest.fixture(autouse=True)
def no_leaked_threads() -> Iterator[None]:
    yield
    alive = [t.name for t in threading.enumerate() if t.name.startswith("spreg-video")]
    assert not alive, f"threads leaked: {alive}"


@pytest.fixture
def video(tmp_path: Path) -> Path:
    path = tmp_path / "colours.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 10.0, (W, H))
    assert writer.isOpened()
    for rgb in COLOURS:
        frame = np.empty((H, W, 3), np.uint8)
        frame[:] = rgb[::-1]  # OpenCV writes BGR
        writer.write(frame)
    writer.release()
    return path


def test_reads_every_frame_as_rgb_then_none(video: Path) -> None:
    cam = VideoCamera(str(video))
    assert isinstance(cam, Camera)
    cam.start()
    try:
        frames = []
        while (f := cam.read(timeout_s=2.0)) is not None:
            frames.append(f)
        assert cam.eof
        assert cam.read(timeout_s=0.1) is None
    finally:
        cam.close()
    assert len(frames) == len(COLOURS)
    assert [f.index for f in frames] == list(range(len(COLOURS)))
    assert all(np.diff([f.t_s for f in frames]) > 0)
    for f, rgb in zip(frames, COLOURS, strict=True):
        assert f.image.shape == (H, W, 3) and f.image.dtype == np.uint8
        mean = f.image.reshape(-1, 3).mean(axis=0)
        np.testing.assert_allclose(mean, rgb, atol=25)
    red = frames[0].image[H // 2, W // 2]
    assert red[0] > 200 and red[1] < 50 and red[2] < 50


def test_fps_paces_a_file(video: Path) -> None:
    with VideoCamera(video, fps=50.0) as cam:  # a Path works too
        t0 = time.monotonic()
        n = 0
        while cam.read(timeout_s=2.0) is not None:
            n += 1
        elapsed = time.monotonic() - t0
    assert n == len(COLOURS)
    assert elapsed >= 0.9 * (n - 1) / 50.0


def test_stop_and_restart_loses_no_frame(video: Path) -> None:
    cam = VideoCamera(str(video))
    cam.start()
    try:
        first = [cam.read(timeout_s=2.0) for _ in range(3)]
        cam.stop()
        cam.start()
        rest = []
        while (f := cam.read(timeout_s=2.0)) is not None:
            rest.append(f)
    finally:
        cam.close()
    assert [f.index for f in first + rest] == list(range(len(COLOURS)))


def test_missing_file_names_it(tmp_path: Path) -> None:
    missing = tmp_path / "nope.avi"
    cam = VideoCamera(str(missing))
    with pytest.raises(DeviceError, match="nope.avi"):
        cam.start()
    cam.close()


def test_unreadable_file_names_it(tmp_path: Path) -> None:
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"not a video at all" * 10)
    with pytest.raises(DeviceError, match="junk.avi"):
        VideoCamera(str(junk)).start()


def test_read_before_start_raises(video: Path) -> None:
    with pytest.raises(DeviceError, match="not started"):
        VideoCamera(str(video)).read()


class _FailingCapture:
    """A live camera (stand-in for cv2.VideoCapture) that gives two frames, then fails as
    ``how`` says: an exception from the driver, a 2-channel (raw YUYV) frame, or a failed read."""

    def __init__(self, how: str) -> None:
        self.how, self.n = how, 0

    def isOpened(self) -> bool:  # noqa: N802 - OpenCV's name
        return True

    def set(self, *_: object) -> bool:
        return True

    def read(self):
        self.n += 1
        time.sleep(0.005)
        if self.n <= 2:
            return True, np.zeros((H, W, 3), np.uint8)
        if self.how == "raise":
            raise cv2.error("driver failed")
        if self.how == "yuyv":
            return True, np.zeros((H, W, 2), np.uint8)
        return False, None

    def release(self) -> None:
        pass


@pytest.mark.parametrize("how", ["raise", "yuyv", "fail"])
def test_a_failing_camera_raises_on_every_later_read(how: str,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    import app.devices.video as video_module

    monkeypatch.setattr(video_module.cv2, "VideoCapture", lambda _source: _FailingCapture(how))
    cam = VideoCamera(0)
    cam.start()
    try:
        assert cam.read(timeout_s=2.0) is not None and cam.read(timeout_s=2.0) is not None
        for _ in range(3):  # not once and then None, as if the camera were only slow
            with pytest.raises(DeviceError):
                cam.read(timeout_s=2.0)
    finally:
        cam.close()
