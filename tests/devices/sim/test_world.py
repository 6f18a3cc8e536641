"""The simulated world: wall contact, EM statistics, breathing, and no hidden truth on the
traversal's side."""

from __future__ import annotations

import inspect

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.devices.base import Camera, Robot, RobotCommand, RobotState, Tracker, TrackerStatus
from app.devices.sim.patient import BreathingConfig
from app.devices.sim.tracker import EmNoiseConfig
from app.devices.sim.world import SimConfig, SimWorld, anatomy_from_phantom
from app.pipeline.phantom import PhantomConfig, build_phantom
from app.pipeline.render import CameraModel


@pytest.fixture(scope="module")
def anatomy():
    truth = build_phantom(PhantomConfig(seed=4, spacing_mm=(3.0, 3.0, 3.0))).truth
    return anatomy_from_phantom(truth, mesh_step_mm=1.0)


def test_devices_satisfy_the_protocols(anatomy):
    dev = SimWorld(anatomy, SimConfig(with_camera=False)).devices()
    assert isinstance(dev.camera, Camera)
    assert isinstance(dev.tracker, Tracker)
    assert isinstance(dev.robot, Robot)


def test_traversal_side_exposes_no_truth(anatomy):
    dev = SimWorld(anatomy, SimConfig(with_camera=False)).devices()
    allowed = {
        "camera": {"start", "read", "stop", "close"},
        "tracker": {"start", "read", "stop", "close"},
        "robot": {"start", "command", "state", "stop", "resume", "close", "limits"},
    }
    for name, members in allowed.items():
        obj = getattr(dev, name)
        public = {m for m in dir(obj) if not m.startswith("_")}
        assert public == members, (name, public - members)
        assert not any(isinstance(getattr(obj, m), SimWorld) for m in public)
    fields = set(inspect.signature(RobotState).parameters)
    assert not fields & {"pose", "ct_T_tip", "em_T_ct", "position"}


def test_driving_sideways_into_the_wall_stays_inside(anatomy):
    world = SimWorld(anatomy, SimConfig(with_camera=False))
    dev = world.devices()
    core = world._robot  # the test inspects the physics directly
    r_tip = core.model.tip_radius_mm
    dev.robot.command(RobotCommand(0.0, 0.0, np.radians(80), 0.0))  # bend sideways
    world.run_for(2.0)
    dev.robot.command(RobotCommand(10.0, 0.0, np.radians(80), 0.0))  # full speed at the wall
    worst, max_force, contact_steps = -np.inf, 0.0, 0
    for _ in range(400):
        world.step()
        worst = max(worst, float(anatomy.sdf(core.tip_position_ct[None])[0]) + r_tip)
        s = dev.robot.state()
        contact_steps += s.contact
        max_force = max(max_force, s.contact_force_n)
    assert worst <= 0.2  # the tip's surface never goes more than 0.2 mm into the wall
    assert contact_steps > 50 and max_force > 0


def _dead_end():
    """A straight closed tube of radius 3 mm from z=0 down to z=-40 (one branch)."""
    import trimesh

    from app.devices.sim.anatomy import Anatomy
    from app.pipeline.airway_tree import AirwayTree, Branch, polyline_tangents, resample_polyline
    from app.pipeline.sdf import RoundCone

    pts = resample_polyline(np.array([[0.0, 0, 0], [0.0, 0, -40]]), 0.5)
    tree = AirwayTree((Branch(0, None, (), 0, "Trachea", pts, polyline_tangents(pts),
                              np.full(len(pts), 3.0)),))
    mesh = trimesh.creation.capsule(height=40.0, radius=3.0, count=[32, 32])
    mesh.apply_translation([0, 0, -20.0])
    return Anatomy(mesh, tree, (RoundCone((0.0, 0, 0), (0.0, 0, -40), 3.0, 3.0),))


def test_driving_straight_into_a_dead_end_stops_at_the_wall_and_is_stuck():
    anatomy = _dead_end()
    world = SimWorld(anatomy, SimConfig(with_camera=False, breathing=BreathingConfig(False)))
    dev = world.devices()
    core = world._robot
    dev.robot.command(RobotCommand(10.0))
    worst, stuck_at = -np.inf, None
    for i in range(800):  # 8 s at 10 mm/s: far past the end 30 mm ahead
        world.step()
        worst = max(worst, float(anatomy.sdf(core.tip_position_ct[None])[0])
                    + core.model.tip_radius_mm)
        if stuck_at is None and dev.robot.state().stuck:
            stuck_at = i
    s = dev.robot.state()
    assert worst <= 0.2
    assert s.contact and s.contact_force_n > 0 and s.stuck
    # the end cap's pole is at z = -43; the tip's centre stops one tip radius before it
    assert core.tip_position_ct[2] == pytest.approx(-43.0 + core.model.tip_radius_mm, abs=0.3)
    assert stuck_at is not None and stuck_at * 0.01 > 3.0  # stuck only after ~1 s at the wall


def test_retraction_goes_back_along_the_path(anatomy):
    world = SimWorld(anatomy, SimConfig(with_camera=False))
    dev = world.devices()
    start = world._robot.tip_position_ct
    dev.robot.command(RobotCommand(5.0))
    world.run_for(4.0)
    assert dev.robot.state().insertion_mm == pytest.approx(20.0, abs=0.5)
    dev.robot.command(RobotCommand(-5.0))
    world.run_for(4.0)
    assert dev.robot.state().insertion_mm == pytest.approx(0.0, abs=0.5)
    assert np.linalg.norm(world._robot.tip_position_ct - start) < 0.5


def test_emergency_stop_refuses_commands_until_resumed(anatomy):
    world = SimWorld(anatomy, SimConfig(with_camera=False))
    dev = world.devices()
    dev.robot.command(RobotCommand(5.0))
    world.run_for(1.0)
    dev.robot.stop()
    before = dev.robot.state().insertion_mm
    world.run_for(1.0)
    assert dev.robot.state().insertion_mm == before and dev.robot.state().stopped
    from app.devices.base import DeviceError

    with pytest.raises(DeviceError, match="stopped"):
        dev.robot.command(RobotCommand(5.0))
    dev.robot.resume()
    dev.robot.command(RobotCommand(5.0))


def test_em_rate_and_noise_statistics(anatomy):
    cfg = SimConfig(seed=3, with_camera=False, breathing=BreathingConfig(enabled=False))
    world = SimWorld(anatomy, cfg)
    dev = world.devices()
    world.run_for(60.0)  # at rest: the true pose is constant
    samples = dev.tracker.read()
    t = np.array([s.t_s for s in samples])
    rate = (len(t) - 1) / (t[-1] - t[0])
    assert 19.5 <= rate <= 20.5
    truth = world.ground_truth()
    true_em = truth.em_T_ct @ world._robot.tip_pose_ct()
    pos = np.array([s.em_T_tip[:3, 3] for s in samples])
    std = (pos - true_em[:3, 3]).std(axis=0)
    assert np.all(np.abs(std - 0.5) <= 0.05), std
    rotvec = np.array([Rotation.from_matrix(true_em[:3, :3].T @ s.em_T_tip[:3, :3]).as_rotvec()
                       for s in samples])
    rot_std = rotvec.std(axis=0)
    assert np.all(np.abs(rot_std - np.radians(0.5)) <= 0.1 * np.radians(0.5)), np.degrees(rot_std)


def test_dropouts_are_flagged_and_never_nan(anatomy):
    em = EmNoiseConfig(dropout_probability=0.05, outlier_probability=0.02)
    world = SimWorld(anatomy, SimConfig(seed=5, with_camera=False, em=em))
    world.run_for(30.0)
    samples = world.devices().tracker.read()
    missing = [s for s in samples if not s.valid]
    assert len(missing) > 20
    assert all(s.em_T_tip is None and s.status == TrackerStatus.MISSING for s in missing)
    assert all(np.all(np.isfinite(s.em_T_tip)) for s in samples if s.valid)


def test_hidden_placement_and_breathing(anatomy):
    a = SimWorld(anatomy, SimConfig(seed=1, with_camera=False)).ground_truth().em_T_ct
    b = SimWorld(anatomy, SimConfig(seed=2, with_camera=False)).ground_truth().em_T_ct
    assert not np.allclose(a, b)
    assert np.linalg.norm(a[:3, 3]) <= 100.0
    world = SimWorld(anatomy, SimConfig(seed=1, with_camera=False))
    p = world._patient
    assert 0.2 <= p.rate_hz <= 0.3 and 3.0 <= p.amplitude_mm <= 5.0
    tree = anatomy.tree
    top, deep = tree[0].points[:1], tree.all_points()[[np.argmin(tree.all_points()[:, 2])]]
    ts = np.linspace(0, 1 / p.rate_hz, 50)
    top_amp = max(np.linalg.norm(p.displacement_ct(top, t)) for t in ts)
    deep_amp = max(np.linalg.norm(p.displacement_ct(deep, t)) for t in ts)
    assert top_amp < 0.1 and deep_amp > 0.5 * p.amplitude_mm


def test_camera_frames_at_30_hz_differ_from_the_renderer(anatomy):
    from app.pipeline.render import EndoscopeRenderer

    world = SimWorld(anatomy, SimConfig(seed=1))
    dev = world.devices()
    world.run_for(1.0)
    frame = dev.camera.read()
    assert frame is not None and frame.image.shape == (224, 224, 3)
    # frames are due at k / 30 s: k = 0..30 within the first second; then nothing new
    assert frame.index == 30 and dev.camera.read() is None
    r = EndoscopeRenderer(anatomy.mesh.vertices, anatomy.mesh.faces,
                          camera=world.config.camera)
    virtual = r.render(world._robot.tip_pose_ct()).rgb.astype(float)
    real = frame.image.astype(float)
    # the same scene, but another appearance: the images correlate only loosely
    corr = np.corrcoef(virtual.mean(axis=2).ravel(), real.mean(axis=2).ravel())[0, 1]
    assert 0.2 < corr < 0.95
    assert abs(real[..., 0].mean() / max(real[..., 1].mean(), 1) - 1) > 0.3  # redder mucosa


def test_a_planned_surface_bounds_the_scope_too():
    """For a real CT the simulated lumen is the planned surface (signed distance from the mesh)."""
    from app.devices.sim.world import anatomy_from_plan
    from app.pipeline.plan import make_plan

    ph = build_phantom(PhantomConfig(seed=2, spacing_mm=(1.5, 1.5, 2.0)))
    anatomy = anatomy_from_plan(make_plan(ph.ct))
    assert not anatomy.cones
    world = SimWorld(anatomy, SimConfig(with_camera=False))
    dev = world.devices()
    core = world._robot
    start = anatomy.sdf(core.tip_position_ct[None])[0]
    assert start < -core.model.tip_radius_mm  # starts inside the planned trachea
    dev.robot.command(RobotCommand(10.0, 0.0, np.radians(80), 0.0))
    worst = -np.inf
    for _ in range(300):
        world.step()
        worst = max(worst, float(anatomy.sdf(core.tip_position_ct[None])[0])
                    + core.model.tip_radius_mm)
    assert worst <= 0.2 and dev.robot.state().insertion_mm > 5.0


def test_real_time_driver_paces_the_clock(anatomy):
    from app.devices.sim.world import RealTimeDriver

    world = SimWorld(anatomy, SimConfig(with_camera=False))
    now = [100.0]
    slept = []
    driver = RealTimeDriver(world, clock=lambda: now[0], sleep=slept.append)
    driver.tick(100.0, 0.0)  # no wall time has passed: nothing to do, a short sleep
    assert world.t_s == 0.0 and slept
    now[0] = 100.2
    driver.tick(100.0, 0.0)  # 0.2 s of wall time: 20 steps of 10 ms
    assert world.t_s == pytest.approx(0.2)
    now[0] = 101.2  # a 1 s stall: catch up by at most 0.25 s, count the rest as dropped
    driver.tick(100.0, 0.0)
    assert world.t_s == pytest.approx(0.45) and driver.dropped_s == pytest.approx(0.75)
    fast = RealTimeDriver(SimWorld(anatomy, SimConfig(with_camera=False)), speed=2.0,
                          clock=lambda: now[0], sleep=slept.append)
    fast.tick(101.1, 0.0)  # 0.1 s of wall time at 2x: 0.2 s simulated
    assert fast.world.t_s == pytest.approx(0.2)
    with pytest.raises(ValueError, match="speed"):
        RealTimeDriver(world, speed=0.0)


def test_a_paced_driver_waits_for_the_traversal_to_take_its_frames(anatomy):
    from app.devices.sim.world import RealTimeDriver

    world = SimWorld(anatomy, SimConfig(camera_rate_hz=25.0, camera=CameraModel(32, 32)))
    camera = world.devices().camera
    now = [0.0]
    driver = RealTimeDriver(world, pace_hz=10.0, clock=lambda: now[0], sleep=lambda s: None)

    def tick(wall: float) -> None:  # as start()'s thread does: wall start 0 + what it held back
        now[0] = wall
        driver.tick(driver.dropped_s + driver.waited_s, 0.0)

    for wall in (0.05, 0.1, 0.2, 0.5, 2.0):  # nothing takes a frame: the world stops 0.1 s in
        tick(wall)
    assert world.t_s == pytest.approx(0.1) and world.frame_read_t_s == 0.0
    assert driver.dropped_s + driver.waited_s == pytest.approx(1.9)
    assert driver.real_time_factor is None  # measured from the first frame taken
    frame = camera.read()  # the traversal takes the newest frame: the world may go on
    assert frame.t_s == pytest.approx(0.08) and world.frame_read_t_s == pytest.approx(0.1)
    tick(2.05)
    assert world.t_s == pytest.approx(0.15)  # 50 ms of wall time, within its 0.1 s of room
    tick(3.0)
    assert world.t_s == pytest.approx(0.2)  # held 0.1 s past the moment it took the frame
    assert driver.real_time_factor == pytest.approx(0.1 / 0.95)
    for _ in range(3):  # a traversal taking a frame every 0.1 s of wall time keeps real time
        camera.read()
        tick(now[0] + 0.1)
    assert world.t_s == pytest.approx(0.5)
    unpaced = RealTimeDriver(SimWorld(anatomy, SimConfig(with_camera=False)),
                             clock=lambda: now[0], sleep=lambda s: None)
    unpaced.tick(now[0] - 0.2, 0.0)  # without pace_hz only the catch-up limit holds it
    assert unpaced.world.t_s == pytest.approx(0.2) and unpaced.real_time_factor is None


def test_a_stalled_traversal_does_not_hold_the_world(anatomy):
    from app.devices.sim.world import RealTimeDriver

    world = SimWorld(anatomy, SimConfig(camera_rate_hz=25.0, camera=CameraModel(32, 32)))
    now = [0.0]
    driver = RealTimeDriver(world, pace_hz=10.0, max_wait_s=1.0, clock=lambda: now[0],
                            sleep=lambda s: None)
    for wall in (0.0, 0.5, 0.9):  # held: 0.1 s in, nothing taken for up to 0.9 s
        now[0] = wall
        driver.tick(driver.dropped_s + driver.waited_s, 0.0)
    assert world.t_s == pytest.approx(0.1)
    now[0] = 1.2  # nothing for more than max_wait_s: stalled, the world runs on
    driver.tick(driver.dropped_s + driver.waited_s, 0.0)
    assert world.t_s == pytest.approx(0.35)  # 0.25 s at once, the catch-up limit


def test_a_restarted_driver_does_not_hold_the_world_for_time_dropped_before(anatomy):
    import time as _time

    from app.devices.sim.world import RealTimeDriver

    world = SimWorld(anatomy, SimConfig(with_camera=False))
    now = [0.0]
    driver = RealTimeDriver(world, clock=lambda: now[0], sleep=lambda s: _time.sleep(0.001))

    def until(t_s: float) -> None:
        deadline = _time.monotonic() + 5.0
        while abs(world.t_s - t_s) > 1e-6 and _time.monotonic() < deadline:
            _time.sleep(0.005)
        assert world.t_s == pytest.approx(t_s)

    driver.start()
    now[0] = 2.0  # a 2 s stall: 0.25 s caught up, 1.75 s dropped
    until(0.25)
    driver.stop()
    assert driver.dropped_s == pytest.approx(1.75)
    driver.start()  # from the world's 0.25 s at wall 2.0
    now[0] = 2.2
    until(0.45)  # runs on in real time, not frozen for the 1.75 s dropped before
    driver.stop()


def test_pacing_needs_a_camera_at_least_as_fast(anatomy):
    from app.devices.sim.world import RealTimeDriver

    with pytest.raises(ValueError, match="pace_hz"):
        RealTimeDriver(SimWorld(anatomy, SimConfig(camera_rate_hz=25.0)), pace_hz=0.0)
    with pytest.raises(ValueError, match="camera rendering at least that often"):
        RealTimeDriver(SimWorld(anatomy, SimConfig(camera_rate_hz=10.0)), pace_hz=15.0)
    with pytest.raises(ValueError, match="none"):
        RealTimeDriver(SimWorld(anatomy, SimConfig(with_camera=False)), pace_hz=15.0)
    with pytest.raises(ValueError, match="at least that often"):  # 1/15 s is not on the 10 ms grid
        RealTimeDriver(SimWorld(anatomy, SimConfig(camera_rate_hz=15.0)), pace_hz=15.0)
    RealTimeDriver(SimWorld(anatomy, SimConfig(camera_rate_hz=20.0)), pace_hz=15.0)


def test_divergence_warps_distally_and_statically(anatomy):
    from app.devices.sim.patient import SimPatient

    p = SimPatient(anatomy, np.random.default_rng(0), divergence_mm=4.0,
                   breathing=BreathingConfig(enabled=False))
    tree = anatomy.tree
    top = tree[0].points[:1]
    deep = tree.all_points()[np.linalg.norm(tree.all_points() - top, axis=1).argsort()[-200:]]
    assert np.linalg.norm(p.displacement_ct(top, 0.0)) < 1e-9
    d0, d5 = p.displacement_ct(deep, 0.0), p.displacement_ct(deep, 5.0)
    np.testing.assert_allclose(d0, d5)  # static
    mags = np.linalg.norm(d0, axis=1)
    assert 0.5 < mags.max() <= 4.0 + 1e-9


def test_a_batch_renders_only_its_newest_frame(anatomy):
    """Catching up (many steps at once) renders the last frame due, not every one."""
    world = SimWorld(anatomy, SimConfig(seed=1, camera_rate_hz=30.0))
    calls = []
    render = world._camera.render
    world._camera.render = lambda *a, **k: calls.append(a[1]) or render(*a, **k)
    world.step(30)  # 0.3 s: ten frames fall due (0.01 .. 0.30 s); only the last is rendered
    assert len(calls) == 1 and calls[0] == pytest.approx(0.30)
    frame = world.devices().camera.read()
    assert frame.index == 9 and frame.t_s == pytest.approx(calls[0])
    for _ in range(10):
        world.step()  # one step at a time: every frame due is rendered
    assert len(calls) == 1 + 3


def test_a_failed_driver_makes_the_devices_raise_instead_of_freezing(anatomy, monkeypatch):
    import time as _time

    from app.devices.base import DeviceError
    from app.devices.sim.world import RealTimeDriver

    world = SimWorld(anatomy, SimConfig(with_camera=False))
    dev = world.devices()
    dev.tracker.read()  # alive: reads work

    def broken_step(n: int = 1) -> None:
        raise FloatingPointError("contact solver diverged")

    monkeypatch.setattr(world, "step", broken_step)
    driver = RealTimeDriver(world, sleep=lambda s: _time.sleep(0.001))
    driver.start()
    deadline = _time.monotonic() + 5.0
    while world.failure is None and _time.monotonic() < deadline:
        _time.sleep(0.005)
    driver.stop()
    assert world.failure is not None and "contact solver diverged" in world.failure
    for read in (dev.tracker.read, dev.robot.state):
        with pytest.raises(DeviceError, match="the simulator stopped: .*contact solver"):
            read()
    dev.robot.stop()  # stopping still works


def test_tracker_noise_does_not_depend_on_which_frames_are_rendered(anatomy):
    """Each device has its own random stream: stepping one at a time (every frame rendered)
    or in batches (most frames dropped) gives the same tracker samples, and the same patient."""
    runs = []
    for batch in (1, 10):
        world = SimWorld(anatomy, SimConfig(seed=3, camera_rate_hz=30.0))
        for _ in range(200 // batch):
            world.step(batch)
        poses = [(s.t_s, s.valid, None if s.em_T_tip is None else s.em_T_tip.tobytes())
                 for s in world.devices().tracker.read()]
        runs.append((poses, world.ground_truth().em_T_ct))
    (one, truth_one), (batched, truth_batched) = runs
    assert len(one) == 41  # 0.01 s, then every 0.05 s up to 2 s
    assert one == batched
    assert np.array_equal(truth_one, truth_batched)
