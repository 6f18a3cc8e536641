"""A scripted backend for workflow tests: the survey replayed along the plan's own route.

:class:`ScriptedAutopilot` has :class:`app.autopilot.Autopilot`'s interface and emits EM
samples along the route's centerline, placed in ``em`` by a known ``em_T_ct``, faster than
real time. Registration is the real DA-ICP (:func:`app.pipeline.registration.da_icp`) on those
samples, so the workflow tests run a real registration of a real plan.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from app.devices.base import CameraFrame, TrackerSample
from app.pipeline.registration import da_icp
from app.pipeline.transforms import make_transform, rotation_about_axis
from app.workflow_backend import DeviceSet

EM_T_CT = make_transform(rotation_about_axis([0.2, 0.3, 1.0], 0.6), [40.0, -25.0, 70.0])


def pose_on_route(point_ct: np.ndarray, tangent_ct: np.ndarray) -> np.ndarray:
    """``ct_T_tip`` at a centerline point, the scope axis (+z) along the tangent."""
    z = tangent_ct
    x = np.cross(z, [0.0, 0.0, 1.0] if abs(z[2]) < 0.9 else [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    ct_T_tip = np.eye(4)
    ct_T_tip[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    ct_T_tip[:3, 3] = point_ct
    return ct_T_tip


def route_walk(tree, route) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Points and tangents (every 4th, ``ct``) along the route, coming back up reversed, and
    the airway name of each leg."""
    pts, tans, names = [], [], []
    for k, bid in enumerate(route.ids):
        br = tree[bid]
        back = k > 0 and tree[route.ids[k - 1]].parent_id == bid  # coming back up
        p, t = (br.points[::-1], -br.tangents[::-1]) if back else (br.points, br.tangents)
        pts.append(p[::4])
        tans.append(t[::4])
        names.append(route.names.get(bid, str(bid)))
    return np.concatenate(pts), np.concatenate(tans), names


@dataclass
class FakeStatus:
    state: str = "idle"
    mode: str = "advance"
    target_name: str = "Trachea"
    landmarks_reached: tuple[str, ...] = ()
    landmarks_skipped: tuple[str, ...] = ()
    progress: float = 0.0
    elapsed_s: float = 0.0
    reason: str | None = None
    n_em_samples: int = 0
    last_frame: CameraFrame | None = None
    last_prediction: object = None


class _Robot:
    def __init__(self) -> None:
        self.stops = 0

    def stop(self) -> None:
        self.stops += 1


@dataclass
class ScriptedAutopilot:
    """Walks the route's centerline at ``rate`` samples per second (wall time)."""

    points_ct: np.ndarray
    tangents_ct: np.ndarray
    names: list[str]
    robot: object = None
    rate: float = 4000.0
    hold_at: int | None = None  # stay running at this sample until stopped
    status_: FakeStatus = field(default_factory=FakeStatus)
    samples: list[TrackerSample] = field(default_factory=list)
    starts: int = 0
    manual_commands: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self._lock = threading.Lock()
        self._done = threading.Event()
        self._stop: tuple[str, str] | None = None
        self._paused = threading.Event()

    def start(self) -> None:
        self.starts += 1
        if self.status_.state != "stopped":  # as the real one: stopped before, starts stopped
            self.status_.state = "running"
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        t0 = time.monotonic()
        n = len(self.points_ct)
        k = 0
        while k < n or self.hold_at is not None:
            if self._stop is not None:
                break
            if self._paused.is_set() or (self.hold_at is not None and k >= self.hold_at):
                time.sleep(0.01)
                continue
            ct_T_tip = pose_on_route(self.points_ct[min(k, n - 1)], self.tangents_ct[min(k, n - 1)])
            s = TrackerSample(k / 20.0, EM_T_CT @ ct_T_tip, True)
            frame = CameraFrame(k / 20.0, np.full((32, 32, 3), k % 255, np.uint8), k)
            with self._lock:
                self.samples.append(s)
                st = self.status_
                st.n_em_samples, st.progress = len(self.samples), min(1.0, k / n)
                st.elapsed_s, st.last_frame = time.monotonic() - t0, frame
                st.target_name = self.names[min(k * len(self.names) // n, len(self.names) - 1)]
            k += 1
            if k % 50 == 0:
                time.sleep(50 / self.rate)
        with self._lock:
            if self._stop is None:
                self.status_.state, self.status_.landmarks_reached = "done", ("RMB", "LMB")
            else:
                self.status_.state, self.status_.reason = self._stop
        self._done.set()

    def pause(self) -> None:
        self._paused.set()
        self.status_.state = "paused"

    def resume(self) -> None:
        if self.status_.state not in ("paused", "stopped"):
            raise RuntimeError(f"cannot resume while {self.status_.state}")
        self._paused.clear()
        self.status_.state, self.status_.reason = "running", None

    def stop(self, reason: str) -> None:
        """As the real autopilot: an operator stop ends the survey as aborted."""
        self._stop = ("aborted", reason)

    def emergency_stop(self, reason: str) -> None:
        """As the real autopilot: robot stopped, waiting for resume or stop."""
        self.robot.stop()
        self._paused.set()
        self.status_.state, self.status_.reason = "stopped", reason

    def take_over(self) -> None:
        self.status_.state = "manual"

    def teleop(self, cmd) -> None:
        self.manual_commands.append(cmd)

    def hand_back(self) -> None:
        self.status_.state = "running"

    def status(self) -> FakeStatus:
        with self._lock:
            return FakeStatus(**vars(self.status_))

    def wait(self, timeout_s: float) -> bool:
        return self._done.wait(timeout_s)

    def trajectory(self) -> list[TrackerSample]:
        with self._lock:
            return list(self.samples)


class ScriptedBackend:
    """Backend of :class:`ScriptedAutopilot`; counts what it was asked to do."""

    name = "scripted"

    def __init__(self, *, hold_at: int | None = None, open_delay_s: float = 0.0,
                 fail_open: bool = False) -> None:
        self.hold_at = hold_at
        self.open_delay_s = open_delay_s
        self.fail_open = fail_open
        self.autopilots: list[ScriptedAutopilot] = []
        self.robots: list[_Robot] = []

    def model_choices(self) -> tuple[str, ...]:
        return ("oracle",)

    def model_note(self, kind: str) -> str:
        return "scripted survey (test)"

    def prepare_model(self, kind, plan, progress, **options):
        progress(0.5, "nothing to load")
        return None

    def open_devices(self, plan, *, seed: int, speed: float) -> DeviceSet:
        time.sleep(self.open_delay_s)
        if self.fail_open:
            raise RuntimeError("simulated device failure")
        robot = _Robot()
        self.robots.append(robot)
        return DeviceSet(None, None, robot, np.eye(4), truth_em_T_ct=lambda: EM_T_CT,
                         ground_truth=self._ground_truth,
                         truth_tip_path=lambda: self._tip_path()[:2])

    def _tip_path(self):
        ap = self.autopilots[-1]
        n = len(ap.samples)
        return np.arange(n) / 20.0, ap.points_ct[np.minimum(np.arange(n), len(ap.points_ct) - 1)]

    def _ground_truth(self) -> dict:
        """As the simulator writes it: the true ``ct_T_em`` and tip path (the route walked)."""
        t, pts = self._tip_path()
        return {"ct_T_em": np.linalg.inv(EM_T_CT).tolist(), "targets_ct": {},
                "tip_path": {"t_s": t.tolist(), "position_ct": pts.tolist()}}

    def make_perceiver(self, kind, prepared, plan, devices):
        return None

    def make_autopilot(self, devices, plan, route, perceiver, recorder):
        pts, tans, names = route_walk(plan.tree, route)
        ap = ScriptedAutopilot(pts, tans, names, robot=devices.robot, hold_at=self.hold_at)
        self.autopilots.append(ap)
        return ap

    def register(self, samples, plan):
        pos = np.array([s.em_T_tip[:3, 3] for s in samples if s.valid])
        if len(pos) < 30:
            from app.pipeline.registration import RegistrationError

            raise RegistrationError(f"only {len(pos)} valid EM samples; at least 30 are needed")
        z = np.array([s.em_T_tip[:3, 2] for s in samples if s.valid])
        tree = plan.tree
        cl = np.concatenate([b.points for b in tree.branches])
        d = np.concatenate([b.tangents for b in tree.branches])
        return da_icp(pos, cl, d, trajectory_directions=z, trachea_ct=tree[0].points)
