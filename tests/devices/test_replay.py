"""Replay devices: the recorded samples and frames come back in order with their timestamps."""

from __future__ import annotations

import numpy as np
import pytest

from app.devices.base import Camera, DeviceError, Tracker
from app.devices.replay import ReplayClock, replay_devices
from app.sessions import load_session
from tests.sessions.synthetic import assert_same_image, record_synthetic


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory):
    folder = tmp_path_factory.mktemp("replay") / "s"
    _, want = record_synthetic(folder, seconds=1.0, t0_s=50.0)
    return want


def _same_sample(a, b) -> bool:
    if (a.t_s, a.valid, a.status) != (b.t_s, b.valid, b.status):
        return False
    if not np.array_equal(a.quality, b.quality, equal_nan=True):
        return False
    return a.em_T_tip is None if not b.valid else np.allclose(a.em_T_tip, b.em_T_tip,
                                                               atol=1e-12)


def test_tracker_alone_as_fast_as_possible(recorded) -> None:
    dev = replay_devices(recorded.folder, speed=None)
    assert isinstance(dev.tracker, Tracker) and isinstance(dev.camera, Camera)
    with pytest.raises(DeviceError, match="not started"):
        dev.tracker.read()
    dev.tracker.start()
    got = []
    while not dev.tracker.eof:
        batch = dev.tracker.read()
        assert len(batch) == 1  # nothing else moves the clock: one sample per read
        got += batch
    assert dev.tracker.read() == []
    assert len(got) == len(recorded.em)
    assert all(_same_sample(g, w) for g, w in zip(got, recorded.em, strict=True))
    dev.tracker.close()
    with pytest.raises(DeviceError, match="closed"):
        dev.tracker.start()


def test_camera_paces_tracker_as_fast_as_possible(recorded) -> None:
    dev = replay_devices(load_session(recorded.folder), speed=None)
    dev.camera.start()
    dev.tracker.start()
    frames, samples = [], []
    while (f := dev.camera.read(timeout_s=0.0)) is not None:
        batch = dev.tracker.read()
        assert all(s.t_s <= f.t_s for s in batch)  # the EM up to this frame
        frames.append(f)
        samples += batch
    samples += dev.tracker.read()
    assert dev.camera.eof and dev.camera.read() is None
    assert [f.index for f in frames] == [f.index for f in recorded.frames]
    assert [f.t_s for f in frames] == [f.t_s for f in recorded.frames]
    for f, w in zip(frames, recorded.frames, strict=True):
        assert_same_image(f.image, w.image)
    assert all(_same_sample(g, w) for g, w in zip(samples, recorded.em, strict=True))
    assert len(samples) == len(recorded.em)
    dev.session.close()


class FakeWall:
    def __init__(self) -> None:
        self.t = 1000.0
        self.sleeps: list[float] = []

    def clock(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.sleeps.append(dt)
        self.t += dt


def test_real_time_follows_the_wall_clock(recorded) -> None:
    wall = FakeWall()
    dev = replay_devices(recorded.folder, speed=2.0, clock=wall.clock, sleep=wall.sleep)
    dev.tracker.start()
    dev.camera.start()
    assert dev.clock.now() == 50.0  # the first timestamp
    first = dev.camera.read(timeout_s=1.0)  # due now: no wait
    assert first.index == 0 and wall.sleeps == []
    assert [s.t_s for s in dev.tracker.read()] == [50.0]
    second = dev.camera.read(timeout_s=1.0)  # 1/30 s of session time at speed 2
    assert second.index == 1 and wall.sleeps == [pytest.approx(1 / 60)]
    wall.t += 0.5 / 2.0  # half a second of session time later
    due = [s.t_s for s in dev.tracker.read()]
    assert due == [s.t_s for s in recorded.em[1:11]]  # 50.05 ... 50.5: every sample due
    assert dev.camera.read(timeout_s=0.0).index == 2  # overdue frames come, none dropped
    dev.clock.pause()
    t_paused = dev.clock.now()
    wall.t += 10.0
    assert dev.clock.now() == t_paused and dev.tracker.read() == []
    n_sleeps = len(wall.sleeps)
    assert dev.camera.read(timeout_s=0.25) is None  # paused: it waits, it does not spin
    assert wall.sleeps[n_sleeps:] == [pytest.approx(0.25)]
    dev.clock.resume()
    wall.t += 0.05 / 2.0
    assert [s.t_s for s in dev.tracker.read()] == [recorded.em[11].t_s]
    dev.camera.stop()
    with pytest.raises(DeviceError, match="not started"):
        dev.camera.read()


def test_clock_arguments() -> None:
    with pytest.raises(ValueError, match="speed"):
        ReplayClock(0.0, speed=0.0)
    c = ReplayClock(5.0, speed=1.0)
    with pytest.raises(DeviceError, match="as-fast-as-possible"):
        c.advance_to(6.0)


def test_simulated_procedure_recorded_and_replayed(tmp_path) -> None:
    """The simulator's own devices, recorded as a workflow would, replay the same data."""
    from app.devices.base import RobotCommand
    from app.devices.sim.world import SimConfig, SimWorld, anatomy_from_phantom
    from app.pipeline.phantom import PhantomConfig, build_phantom
    from app.pipeline.render import CameraModel
    from app.sessions import SessionMeta, SessionRecorder

    truth = build_phantom(PhantomConfig(seed=4, spacing_mm=(3.0, 3.0, 3.0))).truth
    world = SimWorld(anatomy_from_phantom(truth, mesh_step_mm=1.0),
                     SimConfig(camera=CameraModel(64, 64)))
    live = world.devices()
    live.camera.start()
    live.tracker.start()
    cmd = RobotCommand(5.0, 0.0, 0.05, 0.0)
    live.robot.command(cmd)
    em, frames, states = [], [], []
    with SessionRecorder(tmp_path / "sim", SessionMeta("phantom-4")) as rec:
        for i in range(100):  # 1 s
            world.step()
            batch = live.tracker.read()
            rec.record_em_samples(batch)
            em += batch
            if (f := live.camera.read(timeout_s=0.0)) is not None:
                rec.record_frame(f)
                frames.append(f)
            if i % 10 == 0:
                states.append(live.robot.state())
                rec.record_robot_state(states[-1])
                rec.record_robot_command(world.t_s, cmd)
    assert len(em) == 21 and len(frames) == 31
    dev = replay_devices(tmp_path / "sim", speed=None)
    assert dev.session.notes == [] and dev.session.robot.states() == states
    dev.camera.start()
    dev.tracker.start()
    got_frames, got_em = [], []
    while (f := dev.camera.read()) is not None:
        got_frames.append(f)
        got_em += dev.tracker.read()
    got_em += dev.tracker.read()
    assert all(_same_sample(g, w) for g, w in zip(got_em, em, strict=True))
    assert len(got_em) == len(em)
    assert [(f.index, f.t_s) for f in got_frames] == [(f.index, f.t_s) for f in frames]
    for g, w in zip(got_frames, frames, strict=True):
        assert_same_image(g.image, w.image, atol=8.0)
    dev.session.close()
