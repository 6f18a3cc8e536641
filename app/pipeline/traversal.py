"""The registration survey: the route over airway ids, and the autonomous traversal controller.

Route (:func:`plan_route`): from the trachea, visit each registration landmark in turn (default
right: RMB, RUL, BronInt, RML, RLL; left: LMB, LUL, LLL), going back through the parents
between them. The landmarks are the main carina (the trachea's bifurcation) and the named
airways; one is *reached* when the scope has seen its distal bifurcation within ``reach_mm``.
At an airway whose next route step goes back (or that ends the route) the scope turns round.

Controller (:class:`TraversalController`), as the paper describes (section II-A, last
paragraph). Each tick it gets one :class:`~app.pipeline.perception.AirwayPrediction` and the
robot's own :class:`~app.devices.base.RobotState` (through a plain dataclass here: this module
knows no device) and returns a command:

- *advance* along the current airway at insertion velocity ``v`` toward its predicted reference
  point, steering the bending section's pitch and yaw onto it (proportional, rate-limited by
  the robot); slower when the reference point is far off the axis;
- *switch* to the next airway on the route when the current airway's distal bifurcation is
  visible and nearer than ``switch_mm`` (the paper's d, 40 mm) and the next airway is visible;
- *search*: when the current airway's reference point is lost, retract until it is seen again
  (when it is not seen again within ``max_search_mm`` of retraction or ``max_search_s``,
  e.g. with the scope already fully retracted, the airway is given up, see below; in the
  trachea the survey ends).
  After ``search_relax_after_mm`` of retraction the bend is relaxed: held, a bend from a
  turn that lost the airway keeps the camera on the wall all the way back.
  Seen and lost have two thresholds (hysteresis): an airway comes into view at
  ``visible_threshold`` and, while the scope advances in it, stays in view until its
  probability falls below ``lost_threshold`` for ``lost_after_s``, so a probability that
  wavers about one threshold does not make the scope retract and advance in turn. Lost with
  its reference point last seen at least ``coast_min_ahead_mm`` ahead near the axis, the
  scope first goes on blind, at the contact speed, for ``coast_mm``: a network can lose every
  airway for a few frames a few millimetres short of a bifurcation, and retracting then makes
  a cycle of losing and finding it that never gets through. Lost in
  mid-turn, the scope first holds still and finishes the bend last commanded (until it is
  within ``turn_settled_rad``, for at most ``turn_hold_s``) before it retracts;
- *go back*: to reach the next landmark through a parent, retract (bending relaxed) until the
  insertion depth is ``backtrack_margin_mm`` shallower than where the scope entered the airway
  it is leaving (the robot's own insertion reading), and the next airway is in view; or, in
  one hop, until the bifurcation to take is in view ahead with the way on, unless the
  insertion says the tip is still past that bifurcation (deeper than where it was reckoned
  to be when the scope switched out of that airway: a view of the way on from a deeper airway
  is a misreading, and taking it would put the scope on the wrong step);
- *wall contact* stops and backs off ``backoff_mm``; a stuck robot backs off further; after
  ``max_stuck`` stuck events the survey aborts;
- *give up* an airway that the scope cannot get on in: after ``max_contacts`` wall contacts
  in it, ``max_airway_s`` on one route step, or a search that does not find it again, the
  landmarks at and beyond it are left out
  (an event names them) and the scope goes back as if it had reached it, to the next landmark
  elsewhere; the survey ends when none is left. One hard airway so no longer costs the rest
  of the survey (the registration needs the others more than it needs that one).

The time limits (``lost_after_s``, ``max_search_s``, ``max_airway_s``) count driving time:
ticks' gaps, each counted up to half a second, so a pause or a manual takeover between ticks
does not run them down.

Steering uses only camera predictions and the robot's state: the EM pose is recorded, never
used to steer (the registration is not known yet). The controller is pure: no clock, no
threads; the caller owns timing, the watchdog and the emergency stop
(:mod:`app.autopilot`).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from app.pipeline.airway_tree import AirwayTree
from app.pipeline.perception import AirwayPrediction, steering_angles

__all__ = [
    "DEFAULT_LANDMARKS",
    "ControllerConfig",
    "ControllerOutput",
    "Mode",
    "Route",
    "RouteError",
    "RobotReading",
    "TraversalController",
    "plan_route",
]

_MAX_TICK_S = 0.5  # the most one tick adds to the driving-time clocks (a pause adds no more)
_AT_MM = 0.05  # a retraction target within this counts as reached (encoders and float sums
#               stop a hair short: at the insertion floor, 1e-13 mm above it)
_MAX_UNTIMED_TICKS = 20  # frames in a row without a valid time before the survey ends

DEFAULT_LANDMARKS = ("RMB", "RUL", "BronInt", "RML", "RLL", "LMB", "LUL", "LLL")


class RouteError(ValueError):
    """The route cannot be made (an unknown landmark name, or a tree without it)."""


@dataclass(frozen=True)
class Route:
    """Airway ids in driving order, and which positions in it are landmarks to reach."""

    ids: tuple[int, ...]
    landmark_steps: frozenset[int]
    names: dict[int, str]
    landmark_ids: frozenset[int] = frozenset()

    def landmark_name(self, airway: int) -> str:
        """How a reached landmark is reported: the main carina for the trachea's bifurcation."""
        return "Carina" if airway == self.ids[0] else self.names.get(airway, str(airway))

    def describe(self) -> str:
        return " -> ".join(self.names.get(i, str(i)) for i in self.ids)


def plan_route(tree: AirwayTree, landmarks: tuple[str, ...] = DEFAULT_LANDMARKS) -> Route:
    """The airway-id sequence from the trachea through every named landmark in order.

    Raises :class:`RouteError` naming a landmark the tree does not have.
    """
    names = tree.names
    missing = [n for n in landmarks if n not in names]
    if missing:
        raise RouteError(f"the plan's airway tree has no {', '.join(missing)} (named: "
                         f"{', '.join(sorted(names)) or 'none'}); choose other landmarks")
    ids = [0]
    for name in landmarks:
        target = names[name]
        ids.extend(tree.path(ids[-1], target)[1:])
    # a route that ends going back up (the last landmarks are ancestors of an earlier one)
    # ends where it turns round: those landmarks were reached on the way down
    while len(ids) > 1 and ids[-1] == tree[ids[-2]].parent_id:
        ids.pop()
    # a turn-round step: entered from its parent, left backwards (or the route ends there)
    steps = set()
    for k in range(1, len(ids)):
        bid, nxt = ids[k], ids[k + 1] if k + 1 < len(ids) else None
        if tree[bid].parent_id == ids[k - 1] and (nxt is None or nxt == tree[bid].parent_id):
            steps.add(k)
    marks = frozenset([0, *(names[n] for n in landmarks)])
    return Route(tuple(ids), frozenset(steps), {v: k for k, v in names.items()}, marks)


class Mode(enum.Enum):
    ADVANCE = "advance"
    SEARCH = "search"
    BACKTRACK = "backtrack"
    BACKOFF = "backoff"
    DONE = "done"
    ABORTED = "aborted"


@dataclass(frozen=True)
class RobotReading:
    """The robot state the controller uses (a subset of ``devices.base.RobotState``)."""

    t_s: float
    insertion_mm: float
    pitch_rad: float
    yaw_rad: float
    contact: bool = False
    stuck: bool = False
    contact_force_n: float = 0.0


@dataclass(frozen=True)
class ControllerConfig:
    """Controller parameters (mm, mm/s, radians, seconds)."""

    velocity_mm_s: float = 10.0
    min_velocity_fraction: float = 0.1
    slow_angle_rad: float = math.radians(35.0)
    steering_gain: float = 0.8
    switch_mm: float = 40.0
    reach_mm: float = 14.0
    blocked_view_mm: float = 7.0  # blocked on a landmark's step: the least of it seen ahead
    visible_threshold: float = 0.5
    lost_threshold: float = 0.3
    lost_after_s: float = 0.3
    turn_hold_s: float = 1.0  # lost mid-turn: the most the hold waits for the bend to settle
    turn_settled_rad: float = math.radians(2.0)
    search_velocity_mm_s: float = 5.0
    backtrack_velocity_mm_s: float = 10.0
    backtrack_margin_mm: float = 5.0
    backtrack_view_mm: float = 12.0
    backoff_mm: float = 2.0
    stuck_backoff_mm: float = 6.0
    max_stuck: int = 5
    max_search_mm: float = 60.0
    max_search_s: float = 20.0
    waypoint_depth: int = 2
    # a bifurcation seen nearer is passed: networks put it 2-3 mm too far, and held to 3 mm
    # such a waypoint at the carina carries the tip on past the main bronchus to enter
    waypoint_pass_mm: float = 6.0
    # a bifurcation predicted up to this much beyond the next airway's own point is still
    # aimed at: the two estimates are that close within their errors (2-3 mm each), and
    # aiming at the side branch's point from far back cuts the corner onto the parent's wall
    waypoint_slack_mm: float = 4.0
    # ... while the bifurcation is still this far ahead; nearer, the turn into the side
    # branch has to begin, so there the side branch's own point wins again
    waypoint_slack_beyond_mm: float = 12.0
    # a search that has retracted this far without finding the airway relaxes the bend: the
    # bend held from a turn that lost it points the camera at the wall all the way back
    search_relax_after_mm: float = 10.0
    # the airway followed drops out of view while advancing toward a reference point seen
    # well ahead (at least coast_min_ahead_mm) and near the axis: go on blind at the contact
    # speed for coast_mm before calling it lost; near a bifurcation a network can lose every
    # airway for a few frames while the lumen it saw is plainly still there (a point seen
    # nearer may be a side branch's mouth, with the wall straight ahead)
    coast_mm: float = 4.0
    coast_min_ahead_mm: float = 10.0
    coast_max_angle_rad: float = math.radians(25.0)
    max_contacts: int = 12
    max_airway_s: float = 30.0
    # one back-off or one backtrack hop that takes longer is stuck (or aims below the floor)
    max_retract_s: float = 30.0
    min_insertion_mm: float = 0.0  # the robot's insertion floor: no retraction aims below it
    backoff_force_n: float = 0.12
    contact_velocity_fraction: float = 0.4


@dataclass(frozen=True)
class ControllerOutput:
    """A tick's command (velocity mm/s, bending targets rad) and what happened."""

    insertion_velocity_mm_s: float
    pitch_rad: float
    yaw_rad: float
    mode: Mode
    target_id: int
    events: tuple[tuple[str, str], ...] = ()


@dataclass
class _State:
    step: int = 0
    mode: Mode = Mode.ADVANCE
    entry_mm: dict[int, float] = field(default_factory=dict)
    # per airway entered: the insertion at which the tip reaches its parent's bifurcation, as
    # reckoned at the switch (insertion then plus the bifurcation's predicted distance)
    junction_mm: dict[int, float] = field(default_factory=dict)
    last_seen_s: float = 0.0
    coast_until_mm: float = -math.inf  # lost while advancing: go on blind up to this insertion
    resume_mode: Mode = Mode.ADVANCE
    backoff_to_mm: float = 0.0
    retract_since_s: float = 0.0  # driven_s when the current backoff or backtrack began
    search_from_mm: float = 0.0
    search_since_s: float = 0.0
    stuck_count: int = 0
    contact_count: int = 0
    reached: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    driven_s: float = 0.0  # driving time since the start (pauses excluded): the timers' clock
    step_since_s: float = 0.0  # driven_s when the current route step began
    last_tick_s: float | None = None
    bend_target: tuple[float, float] | None = None  # the last steering command (advancing)
    untimed_ticks: int = 0  # frames in a row whose time is not finite


class TraversalController:
    """See the module docstring. ``step`` once per camera prediction."""

    def __init__(self, tree: AirwayTree, route: Route, config: ControllerConfig | None = None
                 ) -> None:
        bad = sorted({int(i) for i in (*route.ids, *route.landmark_ids)
                      if not 0 <= int(i) < len(tree)})
        if bad:
            raise RouteError(f"route airway id(s) {bad} are not in this tree of {len(tree)} "
                             "branches (a route of another plan?)")
        self.tree = tree
        self.route = route
        self.config = config or ControllerConfig()
        self._s = _State()
        self._s.entry_mm[route.ids[0]] = 0.0
        self._robot: RobotReading | None = None  # the last reading: an abort holds its bend

    @property
    def mode(self) -> Mode:
        return self._s.mode

    @property
    def current_id(self) -> int:
        return self.route.ids[min(self._s.step, len(self.route.ids) - 1)]

    @property
    def landmarks_reached(self) -> list[str]:
        return list(self._s.reached)

    @property
    def landmarks_skipped(self) -> list[str]:
        """Landmarks given up (see the module docstring), in route order."""
        return list(self._s.skipped)

    @property
    def progress(self) -> float:
        """Fraction of the route's steps done (0..1)."""
        return min(1.0, self._s.step / max(1, len(self.route.ids) - 1))

    def abort(self, reason: str) -> ControllerOutput:
        """End the survey: zero velocity, the bend held where it is."""
        self._s.mode = Mode.ABORTED
        return self._out(0.0, None, (("aborted", reason),), self._robot)

    def _back_off(self, robot: RobotReading, mm: float) -> None:
        s = self._s
        s.resume_mode, s.mode = s.mode, Mode.BACKOFF
        # never below the insertion floor: a target it cannot reach would retract forever
        s.backoff_to_mm = max(robot.insertion_mm - mm, self.config.min_insertion_mm)
        s.retract_since_s = s.driven_s
        s.coast_until_mm = -math.inf  # what stopped it is there: no blind advance back into it

    def _give_up(self, reason: str, events: list) -> ControllerOutput:
        """Leave out the landmarks in the current airway's subtree and go back to its parent
        (to the step where the route leaves the subtree); end the survey when the route never
        leaves it. At the route's first step (the trachea, nothing reached yet) there is
        nothing to go back to: the survey aborts. Back in the trachea later on, the rest of
        the route lies in its subtree, so the route ends as done with the rest not reached."""
        s, ids = self._s, self.route.ids
        cur = self.current_id
        if s.step == 0:
            return self.abort(f"{reason} in {self._name(cur)}")
        inside = {cur}
        for k in range(s.step + 1, len(ids)):
            if self.tree[ids[k]].parent_id in inside:
                inside.add(ids[k])
        leave = next((k for k in range(s.step + 1, len(ids)) if ids[k] not in inside), None)
        later = ids[s.step:] if leave is None else ids[s.step:leave]
        lost = [n for n in dict.fromkeys(self.route.landmark_name(b) for b in later
                                         if b in self.route.landmark_ids)
                if n not in s.reached]
        s.skipped.extend(n for n in lost if n not in s.skipped)
        what = self._name(cur)
        nxt = self._next_id()
        if cur in ids[:s.step] and nxt is not None and self.tree[nxt].parent_id == cur:
            what += f" on the way into {self._name(nxt)}"  # back in a parent, going on down
        events.append(("skip", f"giving up {what} ({reason}); not reached: "
                               f"{', '.join(lost) or 'none'}"))
        s.contact_count = 0
        s.step_since_s = s.driven_s
        if leave is None:
            s.mode = Mode.DONE
            events.append(("done", self._end_message()))
            return self._out(0.0, (0.0, 0.0), events)
        s.step = leave - 1  # the route's last step in the subtree: ``cur`` itself
        s.mode, s.retract_since_s = Mode.BACKTRACK, s.driven_s
        return self._out(-self.config.backtrack_velocity_mm_s, (0.0, 0.0), events)

    def _blocked_at_landmark(self, pred: AirwayPrediction, events: list) -> bool:
        """A hard contact on a landmark's step with the landmark airway in view and its
        reference point (its furthest visible point) ahead, within ``reach_mm`` but no nearer
        than ``blocked_view_mm`` (looking down the airway, not at its mouth from the parent):
        the scope is as far in as it goes and sees the airway's end within reach, round a bend
        that may hide the bifurcation itself (a short upper-lobe bronchus leaving at a right
        angle). The landmark counts as reached instead of backing off into the same contact
        again."""
        cfg, s, cur = self.config, self._s, self.current_id
        if s.step not in self.route.landmark_steps or \
                not pred.visible(cur, cfg.visible_threshold):
            return False
        ref = pred.reference_cam_mm[cur]
        ref_mm = float(np.linalg.norm(ref))
        if not (ref[2] > 0 and cfg.blocked_view_mm <= ref_mm < cfg.reach_mm):
            return False  # beyond reach, or only its mouth in view: not in it yet
        name = self.route.landmark_name(cur)
        if name not in s.reached:
            s.reached.append(name)
            events.append(("landmark", f"reached {name} (blocked {ref_mm:.0f} mm from its "
                                       "furthest visible point)"))
        return True

    def _end_message(self) -> str:
        skipped = self._s.skipped
        return ("route ended; not reached: " + ", ".join(skipped) if skipped
                else "every landmark reached")

    def _turn_round(self, events: list, robot: RobotReading) -> ControllerOutput:
        """A landmark's step is done: end the route if it is the last, else go back."""
        s = self._s
        if self._next_id() is None:
            s.mode = Mode.DONE
            events.append(("done", self._end_message()))
            return self._out(0.0, None, events, robot)
        s.mode, s.retract_since_s = Mode.BACKTRACK, s.driven_s
        return self._out(-self.config.backtrack_velocity_mm_s, (0.0, 0.0), events)

    def _note_passed(self, pred: AirwayPrediction, airway: int, events: list) -> None:
        """Mark landmarks on the way whose bifurcation comes within ``reach_mm``."""
        cfg, s = self.config, self._s
        bid: int | None = airway
        for _ in range(cfg.waypoint_depth + 1):
            if bid is None or bid < 0:
                break
            name = self.route.landmark_name(bid)
            if bid in self.route.landmark_ids and name not in s.reached \
                    and self.tree[bid].child_ids and pred.sub_visible(bid, cfg.visible_threshold):
                p = pred.reference_cam_mm[bid]
                if float(np.linalg.norm(p)) < cfg.reach_mm:
                    s.reached.append(name)
                    events.append(("landmark", f"reached {name}"))
            bid = self.tree[bid].parent_id

    def _next_descent(self) -> int | None:
        """Index of the next route step that goes down into a child (the way on), or None."""
        ids = self.route.ids
        for k in range(self._s.step + 1, len(ids)):
            if self.tree[ids[k]].parent_id == ids[k - 1]:
                return k
        return None

    def _junction_in_view(self, pred: AirwayPrediction, junction: int, way_on: int) -> bool:
        """Retracted far enough: the bifurcation to take is seen ahead (at least
        ``backtrack_view_mm``) with the airway to take next."""
        cfg = self.config
        if not (pred.sub_visible(junction, cfg.visible_threshold)
                and pred.visible(way_on, cfg.visible_threshold)):
            return False
        p = pred.reference_cam_mm[junction]
        return p[2] > 0 and float(np.linalg.norm(p)) >= cfg.backtrack_view_mm

    def _past_junction(self, junction: int, robot: RobotReading) -> bool:
        """The robot's insertion puts the tip beyond ``junction``'s bifurcation: deeper than
        where it was reckoned, at the switch out of ``junction``, to reach it (the network
        judges that distance well from far away; near it, or from inside another airway, a
        view of the way on can be wrong)."""
        child = self.current_id
        while child is not None and self.tree[child].parent_id != junction:
            child = self.tree[child].parent_id
        at = self._s.junction_mm.get(child) if child is not None else None
        return at is not None and robot.insertion_mm > at + _AT_MM

    def _name(self, airway: int) -> str:
        return self.route.names.get(airway, str(airway))

    def _next_id(self) -> int | None:
        k = self._s.step + 1
        return self.route.ids[k] if k < len(self.route.ids) else None

    def _out(self, v: float, bend: tuple[float, float] | None, events=(),
             robot: RobotReading | None = None) -> ControllerOutput:
        if bend is None:
            bend = (0.0, 0.0) if robot is None else (robot.pitch_rad, robot.yaw_rad)
        return ControllerOutput(v, bend[0], bend[1], self._s.mode, self.current_id,
                                tuple(events))

    def _aim(self, pred: AirwayPrediction, airway: int) -> np.ndarray:
        """The point to steer at: the nearest-in-route bifurcation still ahead, else the
        airway's reference point.

        After a switch (up to ``d`` before the bifurcation) the straight line to the new
        airway's reference point cuts the corner; the airway's ancestors (their distal
        bifurcation, when still seen more than ``waypoint_pass_mm`` ahead) come first, so the
        tip follows the centerline polyline through the bifurcations. A bifurcation predicted
        more than ``waypoint_slack_mm`` beyond the airway's own reference point is not aimed
        at: the way into an airway passes its parent's end before any of its own lumen, so
        such a waypoint is a mis-estimate (a network tends to place a bronchus's end too far
        ahead when a side branch leaves steeply near the tip, and aiming there drives the tip
        into the spur). Within the slack the two points are the same place as far as the
        network can tell, and the bifurcation is the safer aim: steering at a side branch's
        point from 20-30 mm back presses the tip onto the parent's wall on that side, where
        the view is wall and the branch is lost at its mouth. The slack holds while the
        bifurcation is more than ``waypoint_slack_beyond_mm`` ahead; nearer, the turn into
        the side branch has to begin.
        """
        cfg = self.config
        target = pred.reference_cam_mm[airway]
        target_mm = float(np.linalg.norm(target))
        chain: list[int] = []
        parent = self.tree[airway].parent_id
        while parent is not None and parent >= 0 and len(chain) < cfg.waypoint_depth:
            chain.append(parent)
            parent = self.tree[parent].parent_id
        for bid in reversed(chain):  # the oldest first: it is the nearest along the path
            if pred.visible(bid, cfg.visible_threshold) and \
                    pred.sub_visible(bid, cfg.visible_threshold):
                p = pred.reference_cam_mm[bid]
                p_mm = float(np.linalg.norm(p))
                slack = cfg.waypoint_slack_mm if p_mm > cfg.waypoint_slack_beyond_mm else 0.0
                if p[2] > 0 and cfg.waypoint_pass_mm < p_mm < target_mm + slack:
                    return p
        return target

    def _steer(self, pred: AirwayPrediction, airway: int, robot: RobotReading
               ) -> tuple[float, tuple[float, float]]:
        cfg = self.config
        dp, dy = steering_angles(self._aim(pred, airway))
        off = math.hypot(dp, dy)
        frac = max(cfg.min_velocity_fraction, 1.0 - off / cfg.slow_angle_rad)
        bend = (robot.pitch_rad + cfg.steering_gain * dp, robot.yaw_rad + cfg.steering_gain * dy)
        return cfg.velocity_mm_s * min(1.0, frac), bend

    def _near_end(self, pred: AirwayPrediction, airway: int) -> bool:
        """The airway's distal end is in view: its bifurcation, or for a terminal airway of
        the plan, its last centerline point (the reference point is then its end)."""
        cfg = self.config
        if self.tree[airway].child_ids:
            return pred.sub_visible(airway, cfg.visible_threshold)
        return float(np.linalg.norm(pred.reference_cam_mm[airway])) < cfg.reach_mm

    def step(self, pred: AirwayPrediction, robot: RobotReading) -> ControllerOutput:
        """One control tick; returns the command and the events of this tick."""
        s, cfg = self._s, self.config
        if s.mode in (Mode.DONE, Mode.ABORTED):
            return self._out(0.0, None, robot=robot)
        events: list[tuple[str, str]] = []
        self._robot = robot
        if not math.isfinite(pred.t_s):  # a frame without a time: nothing can be timed by it
            s.untimed_ticks += 1
            if s.untimed_ticks >= _MAX_UNTIMED_TICKS:
                return self.abort(f"{s.untimed_ticks} camera frames in a row without a valid "
                                  "time: the camera's clock is broken")
            return self._out(0.0, None, robot=robot)  # hold where it is meanwhile
        s.untimed_ticks = 0
        # the last tick's steering command lives on only through an advance or a hold
        held, s.bend_target = s.bend_target, None
        if s.last_tick_s is not None:  # a pause or a takeover between ticks does not count
            s.driven_s += min(max(0.0, pred.t_s - s.last_tick_s), _MAX_TICK_S)
        s.last_tick_s = pred.t_s
        now = s.driven_s
        # --- safety first: contact and stuck ------------------------------------------------
        if robot.stuck and s.mode != Mode.BACKOFF:
            s.stuck_count += 1
            if s.stuck_count > cfg.max_stuck:
                return self.abort(f"stuck {s.stuck_count} times in {self._name(self.current_id)}")
            self._back_off(robot, cfg.stuck_backoff_mm)
            events.append(("stuck", f"backing off {cfg.stuck_backoff_mm:g} mm"))
        elif robot.contact and s.mode == Mode.ADVANCE \
                and robot.contact_force_n >= cfg.backoff_force_n:
            if self._blocked_at_landmark(pred, events):
                return self._turn_round(events, robot)
            s.contact_count += 1
            if s.contact_count > cfg.max_contacts:
                n = s.contact_count
                return self._give_up(f"{n} wall contact{'s' * (n != 1)}", events)
            self._back_off(robot, cfg.backoff_mm)
            events.append(("contact", f"wall contact: backing off {cfg.backoff_mm:g} mm"))
        if s.mode in (Mode.BACKOFF, Mode.BACKTRACK) and \
                now - s.retract_since_s > cfg.max_retract_s:  # stuck, or a floor not reached
            return self.abort(f"{cfg.max_retract_s:g} s retracting without getting back "
                              f"({s.mode.value} in {self._name(self.current_id)})")
        if s.mode == Mode.BACKOFF:
            if robot.insertion_mm > s.backoff_to_mm + _AT_MM:
                # retract, still turning toward the aim point when it is seen
                bend = None
                if pred.visible(self.current_id, cfg.visible_threshold):
                    bend = self._steer(pred, self.current_id, robot)[1]
                return self._out(-cfg.search_velocity_mm_s, bend, events, robot)
            s.mode = s.resume_mode if s.resume_mode != Mode.BACKOFF else Mode.ADVANCE
        if s.mode in (Mode.ADVANCE, Mode.SEARCH) and now - s.step_since_s > cfg.max_airway_s:
            return self._give_up(f"{cfg.max_airway_s:g} s without getting through", events)
        cur = self.current_id
        nxt = self._next_id()
        # hysteresis: advancing in an airway, it stays in view down to lost_threshold
        seen = pred.visible(cur, cfg.visible_threshold if s.mode != Mode.ADVANCE
                            else min(cfg.visible_threshold, cfg.lost_threshold))
        if seen:
            s.last_seen_s = now
        # --- going back towards a parent ----------------------------------------------------
        if s.mode == Mode.BACKTRACK:
            fwd_k = self._next_descent()
            junction = self.route.ids[fwd_k - 1] if fwd_k is not None else None
            if junction is not None and self._junction_in_view(pred, junction,
                                                               self.route.ids[fwd_k]) \
                    and not self._past_junction(junction, robot):
                s.step = fwd_k - 1  # out far enough: the way on is in view
            else:
                leave_at = max(s.entry_mm.get(cur, 0.0) - cfg.backtrack_margin_mm,
                               cfg.min_insertion_mm)
                if robot.insertion_mm > leave_at + _AT_MM:
                    return self._out(-cfg.backtrack_velocity_mm_s, (0.0, 0.0), events)
                s.step += 1
            s.mode = Mode.ADVANCE
            s.contact_count = 0
            s.step_since_s = s.driven_s
            events.append(("back", f"back in {self._name(self.current_id)}"))
            cur, nxt = self.current_id, self._next_id()
            if nxt is not None and nxt == self.tree[cur].parent_id:
                s.mode, s.retract_since_s = Mode.BACKTRACK, s.driven_s
                return self._out(-cfg.backtrack_velocity_mm_s, (0.0, 0.0), events)
            seen = pred.visible(cur, cfg.visible_threshold)
            if seen:
                s.last_seen_s = now
        # --- lost: retract until the airway is seen again -----------------------------------
        if s.mode == Mode.SEARCH:
            if seen:
                s.mode = Mode.ADVANCE
                events.append(("found", f"{self.route.names.get(cur, cur)} in view again"))
            elif s.search_from_mm - robot.insertion_mm > cfg.max_search_mm:
                return self._give_up(f"lost for {cfg.max_search_mm:g} mm of retraction", events)
            elif now - s.search_since_s > cfg.max_search_s:  # e.g. fully retracted
                return self._give_up(f"lost for {cfg.max_search_s:g} s of searching", events)
            elif s.search_from_mm - robot.insertion_mm > cfg.search_relax_after_mm:
                return self._out(-cfg.search_velocity_mm_s, (0.0, 0.0), events, robot)
            else:
                return self._out(-cfg.search_velocity_mm_s, None, events, robot)
        if not seen:
            turning = self._turning(held, robot, now)
            coasting = not turning and robot.insertion_mm < s.coast_until_mm - _AT_MM
            if coasting:  # the lumen seen ahead is still there: go on toward it, slowly
                s.bend_target = held
                return self._out(cfg.velocity_mm_s * cfg.contact_velocity_fraction, held,
                                 events, robot)
            if now - s.last_seen_s >= cfg.lost_after_s and not turning:
                s.coast_until_mm = -math.inf
                s.mode = Mode.SEARCH
                s.search_from_mm = robot.insertion_mm
                s.search_since_s = now
                events.append(("lost", f"{self.route.names.get(cur, cur)} out of view: "
                                       "retracting"))
                return self._out(-cfg.search_velocity_mm_s, None, events, robot)
            # hold a moment, finishing the turn last commanded: the view turns on toward
            # where the airway was seen instead of freezing half-way into a side branch
            s.bend_target = held
            return self._out(0.0, held, events, robot)
        # --- advance ------------------------------------------------------------------------
        self._note_passed(pred, cur, events)
        ref_mm = float(np.linalg.norm(pred.reference_cam_mm[cur]))
        near_end = self._near_end(pred, cur)
        if s.step in self.route.landmark_steps:
            if near_end and ref_mm < cfg.reach_mm:
                name = self.route.landmark_name(cur)
                if name not in s.reached:
                    s.reached.append(name)
                    events.append(("landmark", f"reached {name}"))
                return self._turn_round(events, robot)
        elif nxt is not None and near_end and ref_mm < cfg.switch_mm \
                and pred.visible(nxt, cfg.visible_threshold):
            s.step += 1
            s.contact_count = 0
            s.entry_mm[nxt] = robot.insertion_mm
            s.junction_mm[nxt] = robot.insertion_mm + ref_mm
            s.step_since_s = s.driven_s
            s.last_seen_s = now
            events.append(("switch", f"into {self.route.names.get(nxt, nxt)}"))
            cur = nxt
        v, bend = self._steer(pred, cur, robot)
        s.coast_until_mm = self._coast_limit(pred, cur, robot)
        if robot.contact:  # sliding along the wall: slow down, keep turning
            v *= cfg.contact_velocity_fraction
        s.bend_target = bend
        return self._out(v, bend, events)

    def _coast_limit(self, pred: AirwayPrediction, airway: int, robot: RobotReading) -> float:
        """The insertion up to which the scope may go on blind should ``airway`` drop out of
        view next: ``coast_mm`` on, if its reference point is well ahead near the axis."""
        cfg = self.config
        p = np.asarray(pred.reference_cam_mm[airway], dtype=np.float64)
        dist = float(np.linalg.norm(p))
        if not (dist >= cfg.coast_min_ahead_mm and p[2] > 0) \
                or math.acos(min(1.0, p[2] / dist)) > cfg.coast_max_angle_rad:
            return -math.inf
        return robot.insertion_mm + cfg.coast_mm

    def _turning(self, target: tuple[float, float] | None, robot: RobotReading,
                 now: float) -> bool:
        """While the airway is out of view: the bend is still on its way to ``target``, the
        last steering command (for at most ``turn_hold_s`` since the airway was last seen).
        A side branch leaving at a steep angle often drops out of view mid-turn, the scope
        at its mouth looking at its wall; retracting then throws the turn away, finishing it
        shows the lumen again."""
        s, cfg = self._s, self.config
        if target is None or now - s.last_seen_s >= cfg.turn_hold_s:
            return False
        gap = max(abs(target[0] - robot.pitch_rad), abs(target[1] - robot.yaw_rad))
        return gap > cfg.turn_settled_rad
