"""Route over airway ids and the traversal controller, on a small hand-made tree with
hand-made predictions (the controller is pure: no clock, no device)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from app.pipeline.airway_tree import AirwayTree, Branch
from app.pipeline.perception import AirwayPrediction, steering_angles
from app.pipeline.traversal import (
    ControllerConfig,
    Mode,
    RobotReading,
    RouteError,
    TraversalController,
    plan_route,
)

# id: (name, parent, start, end); breadth-first ids as the planner makes them
_LAYOUT = {
    0: ("Trachea", None, (0, 0, 0), (0, 0, -100)),
    1: ("RMB", 0, (0, 0, -100), (-15, 0, -115)),
    2: ("LMB", 0, (0, 0, -100), (25, 0, -130)),
    3: ("RUL", 1, (-15, 0, -115), (-30, 0, -105)),
    4: ("BronInt", 1, (-15, 0, -115), (-20, 0, -135)),
    5: ("LUL", 2, (25, 0, -130), (40, 0, -115)),
    6: ("LLL", 2, (25, 0, -130), (30, 0, -160)),
    7: ("RML", 4, (-20, 0, -135), (-30, 10, -145)),
    8: ("RLL", 4, (-20, 0, -135), (-22, 0, -165)),
}


def small_tree(layout: dict = _LAYOUT) -> AirwayTree:
    branches = []
    for bid, (name, parent, a, b) in layout.items():
        a, b = np.array(a, float), np.array(b, float)
        n = max(2, int(np.linalg.norm(b - a) / 0.5) + 1)
        pts = a + np.linspace(0, 1, n)[:, None] * (b - a)
        tan = np.repeat(((b - a) / np.linalg.norm(b - a))[None], n, axis=0)
        kids = tuple(k for k, v in layout.items() if v[1] == bid)
        gen, up = 0, parent
        while up is not None:
            gen, up = gen + 1, layout[up][1]
        branches.append(Branch(bid, parent, kids, gen, name, pts, tan, np.full(n, 4.0)))
    return AirwayTree(tuple(branches))


def prediction(t_s: float, seen: dict[int, tuple[float, float, float]],
               bifurcations: set[int] = frozenset(), a: int = 300) -> AirwayPrediction:
    """A prediction with airways ``seen`` at the given reference points (cam mm)."""
    p = np.zeros(a)
    sub = np.zeros(a)
    ref = np.zeros((a, 3))
    for i, xyz in seen.items():
        p[i] = 1.0
        ref[i] = xyz
    for i in bifurcations:
        sub[i] = 1.0
    d = np.zeros((a, 3))
    d[:, 2] = 1.0
    return AirwayPrediction(t_s, int(t_s * 15), p, sub, ref, d)


def reading(t_s: float, insertion: float, **kw) -> RobotReading:
    return RobotReading(t_s, insertion, kw.pop("pitch", 0.0), kw.pop("yaw", 0.0), **kw)


def test_route_visits_every_default_landmark_and_goes_back_through_parents():
    tree = small_tree()
    route = plan_route(tree)
    names = [route.names[i] for i in route.ids]
    assert names == ["Trachea", "RMB", "RUL", "RMB", "BronInt", "RML", "BronInt", "RLL",
                     "BronInt", "RMB", "Trachea", "LMB", "LUL", "LMB", "LLL"]
    for a, b in zip(route.ids, route.ids[1:], strict=False):  # every step is to a neighbour
        assert tree[b].parent_id == a or tree[a].parent_id == b
    turn_rounds = sorted(route.names[route.ids[k]] for k in route.landmark_steps)
    assert turn_rounds == ["LLL", "LUL", "RLL", "RML", "RUL"]
    assert route.landmark_name(0) == "Carina"


def test_route_with_a_chosen_set_and_an_unknown_name():
    tree = small_tree()
    assert [tree[i].name for i in plan_route(tree, ("LUL",)).ids] == ["Trachea", "LMB", "LUL"]
    with pytest.raises(RouteError, match="RB1"):
        plan_route(tree, ("RUL", "RB1"))


def test_a_route_that_ends_going_back_up_ends_at_its_turn_round():
    # the last landmark an ancestor of the one before: reached on the way down already;
    # the route ends where it turns round, not by driving back up into it
    tree = small_tree()
    route = plan_route(tree, ("RUL", "RMB"))
    assert [tree[i].name for i in route.ids] == ["Trachea", "RMB", "RUL"]
    assert [route.names[route.ids[k]] for k in route.landmark_steps] == ["RUL"]


def test_steering_angles_turn_toward_the_point():
    assert steering_angles(np.array([0.0, 0.0, 10.0])) == (0.0, 0.0)
    pitch, yaw = steering_angles(np.array([10.0, 0.0, 10.0]))  # right of centre
    assert yaw == pytest.approx(math.pi / 4) and pitch == 0.0
    pitch, yaw = steering_angles(np.array([0.0, 10.0, 10.0]))  # below centre: +y is down
    assert pitch == pytest.approx(-math.pi / 4) and yaw == 0.0


def test_advances_toward_the_reference_point_and_switches_near_the_bifurcation():
    tree = small_tree()
    c = TraversalController(tree, plan_route(tree))
    out = c.step(prediction(0.0, {0: (5.0, 0.0, 40.0)}), reading(0.0, 10.0))
    assert out.mode == Mode.ADVANCE and out.target_id == 0
    assert out.insertion_velocity_mm_s > 0 and out.yaw_rad > 0  # turning right toward it
    # the trachea's bifurcation seen 45 mm away: not yet (d = 40 mm)
    out = c.step(prediction(0.1, {0: (0, 0, 45.0), 1: (0, 0, 60.0)}, {0}), reading(0.1, 20.0))
    assert out.target_id == 0
    # within d but the next airway not seen: stay
    out = c.step(prediction(0.2, {0: (0, 0, 30.0)}, {0}), reading(0.2, 30.0))
    assert out.target_id == 0
    out = c.step(prediction(0.3, {0: (0, 0, 30.0), 1: (-8, 0, 45.0)}, {0}), reading(0.3, 31.0))
    assert out.target_id == 1 and ("switch", "into RMB") in out.events
    # the trachea's bifurcation is still ahead: steer through it first, not at RMB's point
    assert out.yaw_rad == pytest.approx(0.0)


def test_a_bifurcation_predicted_well_beyond_the_airway_itself_is_not_steered_at():
    """The way into an airway passes its parent's end first; a parent's end predicted more
    than the slack beyond the airway's own point (a main bronchus's end put far ahead while
    a side branch leaves steeply at the tip) would drive the tip into the spur. Within the
    slack the two are the same place to the network, and the bifurcation stays the aim."""
    tree = small_tree()
    c = TraversalController(tree, plan_route(tree))
    c.step(prediction(0.0, {0: (0, 0, 30.0), 1: (-8, 0, 45.0)}, {0}), reading(0.0, 70.0))
    assert c.current_id == 1
    # consistent: the trachea's end 10 mm ahead, RMB's point 25 mm off to the left
    out = c.step(prediction(0.1, {0: (0, 0, 10.0), 1: (-10, 0, 25.0)}, {0}), reading(0.1, 71.0))
    assert out.yaw_rad == pytest.approx(0.0)
    # inconsistent: the trachea's end 20 mm ahead, RMB's point only 12 mm away
    out = c.step(prediction(0.2, {0: (0, 0, 20.0), 1: (-6, 0, 10.0)}, {0}), reading(0.2, 72.0))
    assert out.yaw_rad == pytest.approx(ControllerConfig().steering_gain * math.atan2(-6, 10))
    # within the slack: the trachea's end 14 mm ahead, RMB's point 12.5 mm away (< 14 + 4)
    assert ControllerConfig().waypoint_slack_mm == pytest.approx(4.0)
    out = c.step(prediction(0.3, {0: (0, 0, 14.0), 1: (-6, 0, 11.0)}, {0}), reading(0.3, 73.0))
    assert out.yaw_rad == pytest.approx(0.0)
    # near the bifurcation (no more than 12 mm ahead) the turn has to begin: no slack there
    assert ControllerConfig().waypoint_slack_beyond_mm == pytest.approx(12.0)
    out = c.step(prediction(0.4, {0: (0, 0, 10.0), 1: (-6, 0, 6.0)}, {0}), reading(0.4, 74.0))
    assert out.yaw_rad == pytest.approx(ControllerConfig().steering_gain * math.atan2(-6, 6))
    # and the slack is a setting: without it that waypoint is a mis-estimate again
    c = TraversalController(tree, plan_route(tree), ControllerConfig(waypoint_slack_mm=0.0))
    c.step(prediction(0.0, {0: (0, 0, 30.0), 1: (-8, 0, 45.0)}, {0}), reading(0.0, 70.0))
    out = c.step(prediction(0.1, {0: (0, 0, 14.0), 1: (-6, 0, 11.0)}, {0}), reading(0.1, 71.0))
    assert out.yaw_rad == pytest.approx(ControllerConfig().steering_gain * math.atan2(-6, 11))


def test_a_long_search_relaxes_the_bend_it_holds():
    """A turn that lost the airway leaves the tip bent toward the wall; held all the way
    back, the camera sees only wall. After 10 mm of retraction the bend is relaxed."""
    tree = small_tree()
    c = TraversalController(tree, plan_route(tree),
                            ControllerConfig(lost_after_s=0.3, coast_mm=0.0))
    assert ControllerConfig().search_relax_after_mm == pytest.approx(10.0)
    c.step(prediction(0.0, {0: (0, 0, 40.0)}), reading(0.0, 50.0, pitch=0.4))
    c.step(prediction(0.1, {}), reading(0.1, 50.0, pitch=0.4))
    out = c.step(prediction(0.5, {}), reading(0.5, 50.0, pitch=0.4))
    assert out.mode == Mode.SEARCH and out.pitch_rad == pytest.approx(0.4)  # bend held
    out = c.step(prediction(1.5, {}), reading(1.5, 45.0, pitch=0.4))
    assert out.mode == Mode.SEARCH and out.pitch_rad == pytest.approx(0.4)  # 5 mm: held
    out = c.step(prediction(3.5, {}), reading(3.5, 39.0, pitch=0.4))
    assert out.mode == Mode.SEARCH and out.insertion_velocity_mm_s < 0
    assert (out.pitch_rad, out.yaw_rad) == (0.0, 0.0)  # 11 mm back: relaxed


def test_lost_airway_retracts_until_seen_again_then_aborts_after_max_search_not_counting_pauses():
    tree = small_tree()
    cfg = ControllerConfig(lost_after_s=0.3, max_search_mm=20.0, coast_mm=0.0)  # no coasting
    c = TraversalController(tree, plan_route(tree), cfg)
    c.step(prediction(0.0, {0: (0, 0, 40.0)}), reading(0.0, 30.0))
    out = c.step(prediction(0.1, {}), reading(0.1, 31.0))
    assert out.mode == Mode.ADVANCE and out.insertion_velocity_mm_s == 0.0  # hold a moment
    out = c.step(prediction(0.4, {}), reading(0.4, 31.0))
    assert out.mode == Mode.SEARCH and out.insertion_velocity_mm_s < 0
    out = c.step(prediction(0.5, {0: (0, 0, 40.0)}), reading(0.5, 29.0))
    assert out.mode == Mode.ADVANCE and out.insertion_velocity_mm_s > 0
    c.step(prediction(0.6, {}), reading(0.6, 29.0))
    c.step(prediction(1.0, {}), reading(1.0, 29.0))
    out = c.step(prediction(1.1, {}), reading(1.1, 8.0))  # 21 mm retracted, still lost
    assert out.mode == Mode.ABORTED and "lost" in out.events[-1][1]
    # at the start, nothing to retract: the search ends after max_search_s of driving instead
    c = TraversalController(tree, plan_route(tree), replace(cfg, max_search_s=5.0))
    c.step(prediction(0.0, {}), reading(0.0, 0.0))
    assert c.step(prediction(0.4, {}), reading(0.4, 0.0)).mode == Mode.SEARCH
    t = 0.4
    for _ in range(20):  # 4 s of searching...
        t += 0.2
        assert c.step(prediction(t, {}), reading(t, 0.0)).mode == Mode.SEARCH
    t += 60.0  # ...a one-minute pause counts as one tick at most (0.5 s)...
    assert c.step(prediction(t, {}), reading(t, 0.0)).mode == Mode.SEARCH
    for _ in range(2):  # ...0.4 s more: 4.9 s, still under 5 s
        t += 0.2
        assert c.step(prediction(t, {}), reading(t, 0.0)).mode == Mode.SEARCH
    t += 0.2
    out = c.step(prediction(t, {}), reading(t, 0.0))
    assert out.mode == Mode.ABORTED and "5 s of searching" in out.events[-1][1]


def test_an_airway_lost_with_its_lumen_seen_ahead_is_followed_blind_a_little_first():
    """Near a bifurcation the network can lose every airway for a few frames. Lost with its
    reference point last seen 20 mm ahead on the axis, the scope goes on at the contact
    speed for 4 mm before it calls the airway lost and retracts; with the point near (a
    side branch's mouth, the wall ahead) or off to the side, it does not."""
    tree = small_tree()
    cfg = ControllerConfig(lost_after_s=0.3)
    assert (cfg.coast_mm, cfg.coast_min_ahead_mm) == (4.0, 10.0)
    c = TraversalController(tree, plan_route(tree), cfg)
    c.step(prediction(0.0, {0: (0, 0, 20.0)}), reading(0.0, 50.0))
    for t, ins in ((0.1, 50.5), (0.4, 52.0), (0.7, 53.9)):  # past lost_after_s, still going
        out = c.step(prediction(t, {}), reading(t, ins))
        assert out.mode == Mode.ADVANCE
        assert out.insertion_velocity_mm_s == pytest.approx(
            cfg.velocity_mm_s * cfg.contact_velocity_fraction)
    out = c.step(prediction(0.8, {}), reading(0.8, 54.0))  # 4 mm on: lost
    assert out.mode == Mode.SEARCH and out.insertion_velocity_mm_s < 0
    # found again and lost with the point 7 mm ahead: it holds, then retracts
    c.step(prediction(0.9, {0: (0, 0, 7.0)}), reading(0.9, 53.0))
    assert c.step(prediction(1.0, {}), reading(1.0, 53.0)).insertion_velocity_mm_s == 0.0
    assert c.step(prediction(1.3, {}), reading(1.3, 53.0)).mode == Mode.SEARCH
    # seen 40 degrees off the axis: no blind advance, it holds and then retracts
    c = TraversalController(tree, plan_route(tree), cfg)
    off = c.step(prediction(0.0, {0: (16.8, 0, 20.0)}), reading(0.0, 50.0))
    held = reading(0.1, 50.0, yaw=off.yaw_rad)
    assert c.step(prediction(0.1, {}), held).insertion_velocity_mm_s == 0.0
    assert c.step(prediction(0.4, {}), replace(held, t_s=0.4)).mode == Mode.SEARCH
    # a wall met while going on blind ends the blind advance: back off, then hold
    c = TraversalController(tree, plan_route(tree), cfg)
    c.step(prediction(0.0, {0: (0, 0, 20.0)}), reading(0.0, 50.0))
    assert c.step(prediction(0.1, {}), reading(0.1, 51.0)).insertion_velocity_mm_s > 0
    hit = c.step(prediction(0.2, {}), reading(0.2, 51.5, contact=True, contact_force_n=0.2))
    assert hit.mode == Mode.BACKOFF
    out = c.step(prediction(0.3, {}), reading(0.3, 49.5))  # backed off 2 mm, still lost
    assert out.mode == Mode.SEARCH and out.insertion_velocity_mm_s < 0  # 0.3 s: lost


def test_lost_mid_turn_finishes_the_turn_before_retracting():
    """An airway that drops out of view while the tip turns toward it: the hold keeps
    commanding the last bend (not the bend reached so far), and the retraction waits until
    the bend has settled there, or until ``turn_hold_s`` has passed."""
    tree = small_tree()
    cfg = ControllerConfig(lost_after_s=0.3, turn_hold_s=1.0)
    c = TraversalController(tree, plan_route(tree), cfg)
    seen = {0: (20.0, 0, 20.0)}  # 45 degrees off to the right
    turn = c.step(prediction(0.0, seen), reading(0.0, 10.0))
    assert turn.yaw_rad > 0.3 and turn.insertion_velocity_mm_s > 0
    target = (turn.pitch_rad, turn.yaw_rad)
    # lost; the robot has turned only part of the way
    for t, yaw in ((0.1, 0.05), (0.3, 0.15), (0.5, 0.25)):
        out = c.step(prediction(t, {}), reading(t, 10.2, yaw=yaw))
        assert out.mode == Mode.ADVANCE and out.insertion_velocity_mm_s == 0.0
        assert (out.pitch_rad, out.yaw_rad) == pytest.approx(target)
    # settled at the commanded bend (0.6 s lost): now it retracts
    out = c.step(prediction(0.6, {}), reading(0.6, 10.2, yaw=target[1]))
    assert out.mode == Mode.SEARCH and out.insertion_velocity_mm_s < 0
    # a bend that never gets there (a wall in the way) stops the hold after turn_hold_s
    c = TraversalController(tree, plan_route(tree), cfg)
    c.step(prediction(0.0, seen), reading(0.0, 10.0))
    for t in (0.1, 0.4, 0.7, 0.9):
        assert c.step(prediction(t, {}), reading(t, 10.2, yaw=0.1)).mode == Mode.ADVANCE
    assert c.step(prediction(1.1, {}), reading(1.1, 10.2, yaw=0.1)).mode == Mode.SEARCH


def test_seen_and_lost_have_two_thresholds():
    """Advancing, the airway stays in view while its probability wavers above
    lost_threshold; once lost, it must climb back to visible_threshold to count as found."""
    tree = small_tree()
    cfg = ControllerConfig(visible_threshold=0.5, lost_threshold=0.3, lost_after_s=0.3,
                           coast_mm=0.0)
    c = TraversalController(tree, plan_route(tree), cfg)

    def wavering(t, p):
        pred = prediction(t, {0: (0, 0, 40.0)})
        pv = pred.p_visible.copy()
        pv[0] = p
        return replace(pred, p_visible=pv)

    c.step(wavering(0.0, 0.9), reading(0.0, 10.0))
    for k, p in enumerate((0.45, 0.35, 0.42, 0.33, 0.4, 0.36)):  # under 0.5 for 0.6 s
        out = c.step(wavering(0.1 * (k + 1), p), reading(0.1 * (k + 1), 11.0 + k))
        assert out.mode == Mode.ADVANCE and out.insertion_velocity_mm_s > 0
    c.step(wavering(0.8, 0.2), reading(0.8, 17.0))
    out = c.step(wavering(1.2, 0.2), reading(1.2, 17.0))
    assert out.mode == Mode.SEARCH and out.insertion_velocity_mm_s < 0
    out = c.step(wavering(1.3, 0.45), reading(1.3, 16.5))  # above lost, not yet found
    assert out.mode == Mode.SEARCH
    out = c.step(wavering(1.4, 0.55), reading(1.4, 16.0))
    assert out.mode == Mode.ADVANCE and out.insertion_velocity_mm_s > 0


def test_a_back_off_at_the_insertion_floor_ends_there():
    # a wall contact 1 mm in: the back-off stops at the floor (0 mm), which the robot reports
    # a hair above (1e-13 mm: float sums, an encoder); it resumes, not retracts for ever
    tree = small_tree()
    cfg = ControllerConfig(backoff_mm=2.0, backoff_force_n=0.12)
    c = TraversalController(tree, plan_route(tree), cfg)
    seen = {0: (0, 0, 40.0)}
    c.step(prediction(0.0, seen), reading(0.0, 1.0))
    out = c.step(prediction(0.1, seen), reading(0.1, 1.0, contact=True, contact_force_n=0.2))
    assert out.mode == Mode.BACKOFF
    out = c.step(prediction(0.2, seen), reading(0.2, 2e-13))
    assert out.mode == Mode.ADVANCE and out.insertion_velocity_mm_s > 0


def test_frames_without_a_valid_time_hold_then_end_the_survey():
    tree = small_tree()
    c = TraversalController(tree, plan_route(tree))
    seen = {0: (0, 0, 40.0)}
    c.step(prediction(0.0, seen), reading(0.0, 10.0))
    bad = replace(prediction(0.0, seen), t_s=math.nan)
    for _ in range(19):  # a broken frame clock: hold, time does not run on it
        out = c.step(bad, reading(0.1, 10.0))
        assert out.mode == Mode.ADVANCE and out.insertion_velocity_mm_s == 0.0
    out = c.step(bad, reading(0.1, 10.0))
    assert out.mode == Mode.ABORTED and "without a valid time" in out.events[-1][1]


def test_wall_contact_backs_off_then_resumes_and_grazing_only_slows():
    tree = small_tree()
    cfg = ControllerConfig(backoff_mm=2.0, backoff_force_n=0.12)
    c = TraversalController(tree, plan_route(tree), cfg)
    seen = {0: (0, 0, 40.0)}
    free = c.step(prediction(0.0, seen), reading(0.0, 50.0))
    graze = c.step(prediction(0.1, seen), reading(0.1, 50.5, contact=True, contact_force_n=0.05))
    assert graze.mode == Mode.ADVANCE
    assert 0 < graze.insertion_velocity_mm_s < free.insertion_velocity_mm_s
    out = c.step(prediction(0.2, seen), reading(0.2, 51.0, contact=True, contact_force_n=0.2))
    assert out.mode == Mode.BACKOFF and out.insertion_velocity_mm_s < 0
    assert out.events[0][0] == "contact"
    out = c.step(prediction(0.3, seen), reading(0.3, 49.5))
    assert out.mode == Mode.BACKOFF and out.insertion_velocity_mm_s < 0
    out = c.step(prediction(0.4, seen), reading(0.4, 48.9))  # 2 mm back: go on
    assert out.mode == Mode.ADVANCE and out.insertion_velocity_mm_s > 0


def test_repeated_stuck_aborts_the_survey():
    tree = small_tree()
    c = TraversalController(tree, plan_route(tree), ControllerConfig(max_stuck=2,
                                                                      stuck_backoff_mm=1.0))
    seen = {0: (0, 0, 40.0)}
    t, ins = 0.0, 50.0
    modes = []
    for _ in range(3):
        t += 0.1
        out = c.step(prediction(t, seen), reading(t, ins, contact=True, stuck=True,
                                                  contact_force_n=0.3))
        modes.append(out.mode)
        t += 0.1
        c.step(prediction(t, seen), reading(t, ins - 1.5))  # backed off
    assert modes[:2] == [Mode.BACKOFF, Mode.BACKOFF] and modes[2] == Mode.ABORTED


def _drive_to_rul(c: TraversalController) -> None:
    c.step(prediction(0.0, {0: (0, 0, 30.0), 1: (-5, 0, 40.0)}, {0}), reading(0.0, 70.0))
    c.step(prediction(0.1, {1: (0, 0, 20.0), 3: (-5, 0, 30.0)}, {1}), reading(0.1, 95.0))
    assert c.current_id == 3


def test_reaching_a_landmark_turns_round_and_backtracks_until_the_way_on_is_in_view():
    tree = small_tree()
    c = TraversalController(tree, plan_route(tree))
    _drive_to_rul(c)
    out = c.step(prediction(0.2, {3: (0, 0, 10.0)}, {3}), reading(0.2, 115.0))
    assert ("landmark", "reached RUL") in out.events and out.mode == Mode.BACKTRACK
    assert out.insertion_velocity_mm_s < 0 and (out.pitch_rad, out.yaw_rad) == (0.0, 0.0)
    # retracting, RMB's bifurcation too close to choose the way on
    out = c.step(prediction(0.3, {1: (0, 0, 5.0), 4: (5, 0, 20.0)}, {1}), reading(0.3, 110.0))
    assert out.mode == Mode.BACKTRACK
    # far enough: RMB's bifurcation 15 mm ahead with BronInt in view
    out = c.step(prediction(0.4, {1: (0, 0, 15.0), 4: (5, 0, 30.0)}, {1}), reading(0.4, 105.0))
    assert out.mode == Mode.ADVANCE and c.current_id == 4
    assert "RUL" in c.landmarks_reached


def test_a_view_of_the_way_on_from_past_its_bifurcation_is_not_taken():
    """Backing out of the RUL to go on into the LMB: a frame that shows the trachea's
    bifurcation and the LMB while the insertion puts the tip beyond the carina (reckoned at
    the switch into the RMB: 70 mm in, the carina 30 mm ahead) is a misreading; the scope
    keeps retracting, and the same view from in front of the carina is taken."""
    tree = small_tree()
    c = TraversalController(tree, plan_route(tree, ("RUL", "LUL")))
    _drive_to_rul(c)  # into the RMB at 70 mm, the carina predicted 30 mm ahead: at 100 mm
    out = c.step(prediction(0.2, {3: (0, 0, 10.0)}, {3}), reading(0.2, 115.0))
    assert out.mode == Mode.BACKTRACK
    way_on = prediction(0.3, {0: (0, 0, 15.0), 2: (8, 0, 30.0)}, {0})
    out = c.step(way_on, reading(0.3, 108.0))  # 8 mm past the carina by the insertion
    assert out.mode == Mode.BACKTRACK and out.insertion_velocity_mm_s < 0
    assert c.current_id == 3 and not any(k == "back" for k, _ in out.events)
    out = c.step(replace(way_on, t_s=0.4), reading(0.4, 99.0))  # in front of it
    assert out.events == (("back", "back in Trachea"), ("switch", "into LMB"))
    assert out.mode == Mode.ADVANCE and c.current_id == 2


def test_blocked_looking_down_a_landmark_airway_within_reach_counts_it_reached():
    """A bronchus leaving at a right angle: pressed into its mouth, the scope sees its end
    12 mm ahead but not the bifurcation round the bend; it has got as far as it goes."""
    tree = small_tree({**_LAYOUT, 9: ("RML-a", 7, (-30, 10, -145), (-35, 15, -150)),
                       10: ("RML-b", 7, (-30, 10, -145), (-35, 5, -150))})
    c = TraversalController(tree, plan_route(tree, ("RML",)))
    c.step(prediction(0.0, {0: (0, 0, 30.0), 1: (-5, 0, 40.0)}, {0}), reading(0.0, 70.0))
    c.step(prediction(0.1, {1: (0, 0, 20.0), 4: (-5, 0, 30.0)}, {1}), reading(0.1, 90.0))
    c.step(prediction(0.2, {4: (0, 0, 20.0), 7: (-5, 0, 30.0)}, {4}), reading(0.2, 105.0))
    assert c.current_id == 7
    # only the RML's mouth in view (3 mm): not in it yet, back off as usual
    out = c.step(prediction(0.3, {7: (1, 0, 3.0)}), reading(0.3, 120.0, contact=True,
                                                            contact_force_n=0.3))
    assert out.mode == Mode.BACKOFF and "RML" not in c.landmarks_reached
    c.step(prediction(0.4, {7: (1, 0, 14.0)}), reading(0.4, 117.0))
    # a grazing touch (below the back-off force): its bifurcation unseen, on it goes
    out = c.step(prediction(0.5, {7: (-1, 0, 12.0)}), reading(0.5, 119.0, contact=True,
                                                              contact_force_n=0.05))
    assert out.mode == Mode.ADVANCE and "RML" not in c.landmarks_reached
    # bent into it, its furthest visible point 12 mm ahead, the wall stops the scope
    out = c.step(prediction(0.6, {7: (-1, 0, 12.0)}), reading(0.6, 120.0, contact=True,
                                                              contact_force_n=0.3))
    assert out.mode == Mode.DONE and "RML" in c.landmarks_reached
    assert ("landmark", "reached RML (blocked 12 mm from its furthest visible point)") \
        in out.events


def test_an_airway_it_cannot_get_on_in_is_given_up_and_the_survey_goes_on():
    tree = small_tree()
    c = TraversalController(tree, plan_route(tree), ControllerConfig(max_contacts=2))
    _drive_to_rul(c)
    t = 0.1
    for _ in range(2):  # contact, back off, contact again...
        t += 0.1
        out = c.step(prediction(t, {3: (0, 0, 20.0)}), reading(t, 100.0, contact=True,
                                                               contact_force_n=0.3))
        assert out.mode == Mode.BACKOFF
        t += 0.1
        c.step(prediction(t, {3: (0, 0, 20.0)}), reading(t, 97.0))
    t += 0.1
    out = c.step(prediction(t, {3: (0, 0, 20.0)}), reading(t, 100.0, contact=True,
                                                           contact_force_n=0.3))
    assert out.mode == Mode.BACKTRACK and out.insertion_velocity_mm_s < 0
    assert out.events[-1][0] == "skip" and "not reached: RUL" in out.events[-1][1]
    assert c.landmarks_skipped == ["RUL"] and "RUL" not in c.landmarks_reached
    # back in RMB with its bifurcation and BronInt ahead: on to the next landmark
    out = c.step(prediction(t + 0.1, {1: (0, 0, 15.0), 4: (5, 0, 30.0)}, {1}),
                 reading(t + 0.1, 90.0))
    assert out.mode == Mode.ADVANCE and c.current_id == 4


def test_an_airway_lost_for_good_is_given_up_beyond_the_trachea():
    tree = small_tree()
    c = TraversalController(tree, plan_route(tree), ControllerConfig(max_search_mm=20.0))
    _drive_to_rul(c)
    c.step(prediction(0.2, {}), reading(0.2, 100.0))
    out = c.step(prediction(0.6, {}), reading(0.6, 100.0))
    assert out.mode == Mode.SEARCH
    out = c.step(prediction(0.7, {}), reading(0.7, 85.0))  # 15 mm back, still searching
    assert out.mode == Mode.SEARCH
    out = c.step(prediction(0.8, {}), reading(0.8, 79.0))  # 21 mm: give the RUL up
    assert out.mode == Mode.BACKTRACK and out.insertion_velocity_mm_s < 0
    assert out.events[-1][0] == "skip" and "lost for 20 mm of retraction" in out.events[-1][1]
    assert c.landmarks_skipped == ["RUL"]
    # the scope is already above where it entered the RUL: on to BronInt through the RMB
    out = c.step(prediction(0.9, {1: (0, 0, 15.0), 4: (5, 0, 30.0)}, {1}), reading(0.9, 78.0))
    assert out.mode == Mode.ADVANCE and c.current_id == 4


def test_too_long_on_one_step_gives_up_its_subtree_and_pauses_do_not_count():
    tree = small_tree()
    c = TraversalController(tree, plan_route(tree, ("RLL", "LUL")),
                            ControllerConfig(max_airway_s=5.0))
    c.step(prediction(0.0, {0: (0, 0, 30.0), 1: (-5, 0, 40.0)}, {0}), reading(0.0, 70.0))
    assert c.current_id == 1  # into RMB, on the way to BronInt and the RLL
    t = 0.0
    for _ in range(20):  # RMB's far end never comes into view: 4 s of driving...
        t += 0.2
        out = c.step(prediction(t, {1: (0, 0, 30.0)}), reading(t, 80.0))
    t += 120.0  # ...a two-minute pause...
    out = c.step(prediction(t, {1: (0, 0, 30.0)}), reading(t, 80.0))
    assert out.mode == Mode.ADVANCE and not c.landmarks_skipped
    events = []
    for _ in range(5):  # ...and 1 s more: over 5 s
        t += 0.2
        out = c.step(prediction(t, {1: (0, 0, 30.0)}), reading(t, 80.0))
        events += out.events
    assert out.mode == Mode.BACKTRACK and c.landmarks_skipped == ["RLL"]
    assert [k for k, _ in events] == ["skip"] and "5 s without getting through" in events[0][1]
    # out of the RMB (5 mm above where it entered): the route goes on to the left
    out = c.step(prediction(t + 0.1, {0: (0, 0, 20.0), 2: (5, 0, 30.0)}, {0}),
                 reading(t + 0.1, 64.0))
    assert out.mode == Mode.ADVANCE and c.current_id == 2


def test_giving_up_the_last_landmark_ends_the_route_and_in_the_trachea_aborts():
    tree = small_tree()
    c = TraversalController(tree, plan_route(tree, ("RUL",)), ControllerConfig(max_contacts=0))
    _drive_to_rul(c)
    out = c.step(prediction(0.2, {3: (0, 0, 20.0)}), reading(0.2, 100.0, contact=True,
                                                             contact_force_n=0.3))
    assert out.mode == Mode.DONE and out.insertion_velocity_mm_s == 0.0
    assert c.landmarks_skipped == ["RUL"] and "not reached: RUL" in out.events[-1][1]
    c = TraversalController(tree, plan_route(tree), ControllerConfig(max_contacts=0))
    out = c.step(prediction(0.0, {0: (0, 0, 40.0)}), reading(0.0, 50.0, contact=True,
                                                             contact_force_n=0.3))
    assert out.mode == Mode.ABORTED and "Trachea" in out.events[-1][1]


def test_giving_up_back_in_the_trachea_ends_the_route_and_names_the_airway_it_went_for():
    tree = small_tree()
    c = TraversalController(tree, plan_route(tree, ("RUL", "LUL")),
                            ControllerConfig(max_contacts=0))
    _drive_to_rul(c)
    out = c.step(prediction(0.2, {3: (0, 0, 10.0)}, {3}), reading(0.2, 115.0))
    assert ("landmark", "reached RUL") in out.events
    # out in the trachea with the carina and the LMB ahead: back in the trachea, going left
    out = c.step(prediction(0.3, {0: (0, 0, 50.0), 2: (5, 0, 65.0)}, {0}), reading(0.3, 50.0))
    assert out.mode == Mode.ADVANCE and c.current_id == 0
    out = c.step(prediction(0.4, {0: (0, 0, 50.0)}), reading(0.4, 52.0, contact=True,
                                                             contact_force_n=0.3))
    assert out.mode == Mode.DONE and c.landmarks_skipped == ["Carina", "LUL"]  # never near
    skip = next(text for kind, text in out.events if kind == "skip")
    assert skip.startswith("giving up Trachea on the way into LMB (1 wall contact)")


def test_the_route_ending_after_a_give_up_says_what_was_not_reached():
    tree = small_tree()
    c = TraversalController(tree, plan_route(tree, ("RUL", "LUL")),
                            ControllerConfig(max_contacts=0))
    _drive_to_rul(c)
    out = c.step(prediction(0.2, {3: (0, 0, 20.0)}), reading(0.2, 100.0, contact=True,
                                                             contact_force_n=0.3))
    assert out.mode == Mode.BACKTRACK and c.landmarks_skipped == ["RUL"]
    # out in the trachea, the carina and the LMB ahead; on into the LMB, then the LUL
    c.step(prediction(0.3, {0: (0, 0, 50.0), 2: (5, 0, 65.0)}, {0}), reading(0.3, 50.0))
    c.step(prediction(0.4, {0: (0, 0, 8.0), 2: (5, 0, 25.0)}, {0}), reading(0.4, 92.0))
    c.step(prediction(0.5, {2: (0, 0, 8.0), 5: (5, 0, 20.0)}, {2}), reading(0.5, 118.0))
    assert c.current_id == 5
    out = c.step(prediction(0.6, {5: (0, 0, 5.0)}), reading(0.6, 133.0))
    assert out.mode == Mode.DONE and "LUL" in c.landmarks_reached
    assert out.events[-1] == ("done", "route ended; not reached: RUL")


def test_the_last_landmark_ends_the_survey():
    tree = small_tree()
    c = TraversalController(tree, plan_route(tree, ("RUL",)))
    _drive_to_rul(c)
    out = c.step(prediction(0.2, {3: (0, 0, 10.0)}, {3}), reading(0.2, 115.0))
    assert out.mode == Mode.DONE and out.insertion_velocity_mm_s == 0.0
    assert c.landmarks_reached[-1] == "RUL" and c.progress == 1.0
    again = c.step(prediction(0.3, {3: (0, 0, 40.0)}), reading(0.3, 115.0))
    assert again.mode == Mode.DONE and again.insertion_velocity_mm_s == 0.0


def test_smoother_averages_holds_a_dropping_airway_and_restarts_after_a_gap():
    from app.pipeline.perception import PredictionSmoother

    sm = PredictionSmoother(0.5, max_gap_s=0.5)
    a = sm(prediction(0.0, {0: (0.0, 0.0, 40.0)}))
    assert a.p_visible[0] == 1.0
    b = sm(prediction(0.1, {0: (4.0, 0.0, 40.0), 1: (1.0, 1.0, 30.0)}))
    assert b.reference_cam_mm[0] == pytest.approx([2.0, 0.0, 40.0])  # averaged
    assert b.p_visible[1] == 0.5 and b.reference_cam_mm[1] == pytest.approx([1.0, 1.0, 30.0])
    c = sm(prediction(0.2, {1: (1.0, 1.0, 30.0)}))  # airway 0 flickers out for one frame
    assert c.p_visible[0] == 0.5 and c.visible(0)
    assert c.reference_cam_mm[0] == pytest.approx([2.0, 0.0, 40.0])  # held, not faded
    assert np.allclose(np.linalg.norm(c.direction_cam[:2], axis=1), 1.0)
    d = sm(prediction(1.0, {2: (0.0, 0.0, 10.0)}))  # 0.8 s later: afresh
    assert d.p_visible[0] == 0.0 and d.p_visible[2] == 1.0
    with pytest.raises(ValueError):
        PredictionSmoother(0.0)


def test_a_back_off_near_the_insertion_floor_ends_there_instead_of_retracting_forever():
    tree = small_tree()
    c = TraversalController(tree, plan_route(tree))
    c.step(prediction(0.0, {0: (0, 0, 40.0)}), reading(0.0, 1.0))
    out = c.step(prediction(0.1, {0: (0, 0, 40.0)}), reading(0.1, 1.0, stuck=True))
    assert out.mode == Mode.BACKOFF and out.insertion_velocity_mm_s < 0  # 6 mm: below 0
    out = c.step(prediction(0.2, {0: (0, 0, 40.0)}), reading(0.2, 0.0))  # at the floor
    assert out.mode == Mode.ADVANCE and out.insertion_velocity_mm_s > 0


def test_a_retraction_that_never_gets_back_aborts_holding_the_bend():
    tree = small_tree()
    cfg = ControllerConfig(max_retract_s=3.0)
    c = TraversalController(tree, plan_route(tree), cfg)
    c.step(prediction(0.0, {0: (0, 0, 40.0)}), reading(0.0, 50.0))
    c.step(prediction(0.1, {0: (0, 0, 40.0)}), reading(0.1, 50.0, stuck=True))
    t, out = 0.1, None
    for _ in range(40):  # the robot reports no retraction at all (stuck backing off)
        t += 0.1
        out = c.step(prediction(t, {0: (0, 0, 40.0)}), reading(t, 50.0, pitch=0.3, yaw=-0.2))
        if out.mode == Mode.ABORTED:
            break
    assert out.mode == Mode.ABORTED and "retracting" in out.events[-1][1]
    assert (out.pitch_rad, out.yaw_rad) == (0.3, -0.2) and out.insertion_velocity_mm_s == 0.0


def test_a_non_finite_prediction_reads_as_not_visible():
    pred = prediction(0.0, {0: (0, 0, 40.0), 1: (np.nan, 0.0, 10.0)})
    pred.p_sub_visible[2] = np.inf
    clean = AirwayPrediction(pred.t_s, pred.frame_index, pred.p_visible, pred.p_sub_visible,
                             pred.reference_cam_mm, pred.direction_cam)
    assert clean.visible(0) and not clean.visible(1) and not clean.sub_visible(2)
    assert np.all(np.isfinite(clean.reference_cam_mm)) and np.all(np.isfinite(clean.p_visible))
    tree = small_tree()
    out = TraversalController(tree, plan_route(tree)).step(clean, reading(0.0, 10.0))
    assert math.isfinite(out.pitch_rad) and math.isfinite(out.yaw_rad)


def test_a_route_of_another_tree_is_refused():
    tree = small_tree()
    route = plan_route(tree)
    with pytest.raises(RouteError, match=r"\[42\] are not in this tree of 9"):
        TraversalController(tree, replace(route, ids=(*route.ids, 42)))
