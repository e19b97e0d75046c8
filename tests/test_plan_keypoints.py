"""Keypoint tools on the lane graph and initial placement."""

from __future__ import annotations

import math

import numpy as np
import pytest

from chatdyn.errors import PlanError
from chatdyn.map import load_map
from chatdyn.plan import keypoints as kp

CAR = kp.Footprint("vehicle", 4.5, 1.8)
PED = kp.Footprint("pedestrian", 0.5, 0.5)


@pytest.fixture(scope="module")
def cross():
    return load_map("procedural:intersection")


@pytest.fixture(scope="module")
def road2():
    return load_map("procedural:straight?lanes=2&length=120")


def _end(res):
    return res.cursor.xy, res.cursor.heading


def test_type0_turns_follow_the_turning_connector(cross):
    start = kp.cursor_at(cross, "W_in_0", 20.0)  # heading east toward the junction
    for direction, dh in (("left", math.pi / 2), ("right", -math.pi / 2), ("straight", 0.0)):
        res = kp.resolve(cross, start, [{"type": 0, "position": "front", "line": "centerline", "direction": direction,
                                         "distance": 15}], "vehicle", CAR)
        _, h = _end(res)
        assert abs(math.remainder(h - start.heading - dh, 2 * math.pi)) < 0.05, direction
        # every waypoint lies on the drivable area
        assert cross.on_drivable(np.array([p for p, _ in res.points])).all()


def test_type0_left_position_reaches_the_neighbouring_lane(road2):
    start = kp.cursor_at(road2, "east_1", 10.0)
    res = kp.resolve(road2, start, [{"type": 0, "position": "left", "line": "centerline", "direction": "straight",
                                     "distance": 30}], "vehicle", CAR)
    assert res.cursor.lane == "east_0" and res.cursor.sign == 1
    # on a one-lane-per-direction road 'left' is the oncoming lane, driven against its direction
    road = load_map("procedural:straight")
    res = kp.resolve(road, kp.cursor_at(road, "east_0", 10.0), [{"type": 0, "position": "left", "line": "centerline",
                                                                 "direction": "straight", "distance": 20}], "vehicle", CAR)
    assert res.cursor.lane == "west_0" and res.cursor.sign == -1 and abs(res.cursor.heading) < 0.05


def test_type0_boundary_pulls_to_the_kerb(road2):
    start = kp.cursor_at(road2, "east_1", 10.0)
    res = kp.resolve(road2, start, [{"type": 0, "position": "front", "line": "boundary", "direction": "straight",
                                     "distance": 25, "stop": True}], "vehicle", CAR)
    s, d = road2.frenet("east_1", res.cursor.xy)
    half = road2.lanes["east_1"].width / 2
    assert res.stop and d < -0.3 and abs(d) + CAR.width / 2 <= half  # toward the kerb, still inside the lane


def test_type1_relations(cross, road2):
    lc = kp.resolve(road2, kp.cursor_at(road2, "east_1", 5.0), [{"type": 1, "relation": "same_direction_adjacent",
                                                                 "side": "left", "distance": 20}], "vehicle", CAR)
    assert lc.cursor.lane == "east_0"
    ut = kp.resolve(cross, kp.cursor_at(cross, "E_in_0", 10.0),
                    [{"type": 1, "relation": "opposite_direction_adjacent", "distance": 10}], "vehicle", CAR)
    assert ut.cursor.lane == "E_out_0" and ut.cursor.sign == 1  # turned round: travelling with the other lane
    left = kp.resolve(cross, kp.cursor_at(cross, "S_in_0", 30.0), [{"type": 1, "relation": "adjacent_left_turn",
                                                                    "distance": 5}], "vehicle", CAR)
    assert left.cursor.lane == "W_out_0"
    with pytest.raises(PlanError, match="same-direction lane to the left of lane east_0"):
        kp.resolve(road2, kp.cursor_at(road2, "east_0", 5.0), [{"type": 1, "relation": "same_direction_adjacent",
                                                                "side": "left"}], "vehicle", CAR, actor="car_0",
                   what="lane change left")


def test_crossing_from_a_crosswalk_end_lands_on_the_far_sidewalk(cross):
    ends = [e for e in kp.crosswalk_ends(cross) if e[0] == "xwalk_S"]
    lid, p, s, sign, h = ends[0]
    start = kp.Cursor(lid, s, sign, p, h, at_crosswalk=True)
    assert not cross.on_drivable(p)
    res = kp.resolve(cross, start, [{"type": 1, "relation": "opposite_boundary", "distance": 2.0}], "pedestrian", PED)
    end = res.cursor.xy
    assert not cross.on_drivable(end) and np.linalg.norm(end - p) > 7.0
    mid = np.array([pt for pt, _ in res.points])
    assert cross.on_drivable(mid).any()


def test_crossing_from_a_sidewalk_without_crosswalk():
    road = load_map("procedural:straight?crosswalks=0")
    start = kp.cursor_at(road, "sidewalk_south", 30.0, 1, 0.0)
    res = kp.resolve(road, start, [{"type": 1, "relation": "opposite_boundary", "distance": 1.5}], "pedestrian", PED)
    assert res.cursor.xy[1] > 3.5  # across both lanes, on the north side


def test_type2_points_are_taken_from_the_dependency(road2):
    dep = kp.Dependency("truck_0", "vehicle", np.array([0.0, -5.25]), 0.0, np.array([30.0, -5.25]), 0.0)
    start = kp.cursor_at(road2, "east_1", 20.0)
    res = kp.resolve(road2, start, [{"type": 0, "position": "left", "line": "centerline", "direction": "straight",
                                     "distance": 10}, {"type": 2, "point": "end", "ahead": 12, "lateral": 0}],
                     "vehicle", CAR, dep)
    assert res.cursor.lane == "east_1" and res.cursor.xy[0] == pytest.approx(42.0, abs=0.5)
    # it stays in the passing lane until it is beside the target point, then changes back
    xs = [p[0] for p, _ in res.points if abs(p[1] - (-1.75)) < 0.2]
    assert max(xs) > 25.0
    with pytest.raises(PlanError, match="depends on no agent"):
        kp.resolve(road2, start, [{"type": 2, "point": "end"}], "vehicle", CAR, None, "car_0", "overtake")


def test_impossible_turn_names_actor_and_missing_feature():
    road = load_map("procedural:straight")
    with pytest.raises(PlanError, match=r"actor car_0 \(turn left\): no left-turn successor ahead of lane east_0"):
        kp.resolve(road, kp.cursor_at(road, "east_0", 10.0), [{"type": 0, "position": "front", "line": "centerline",
                                                               "direction": "left"}], "vehicle", CAR, None, "car_0",
                   "turn left")


def test_candidates_and_structural_filter(cross):
    cands = kp.vehicle_candidates(cross)
    assert cands and all(not cross.lanes[c.lane].is_intersection for c in cands)
    cache = {}
    left = [c for c in cands if kp.lane_supports(cross, c, [{"type": 0, "direction": "left", "position": "front"}],
                                                 "vehicle", cache)]
    assert left and all(kp._turn_route(cross, c.lane, "left", "vehicle") for c in left)
    peds = kp.pedestrian_candidates(cross)
    assert all(cross.lanes[c.lane].kind in ("sidewalk", "crosswalk") for c in peds)
    assert not any(cross.on_drivable(c.xy) for c in peds if not c.at_crosswalk)


def test_shift_along_goes_back_through_predecessors(cross):
    c = kp.cursor_at(cross, "S_out_0", 5.0)
    back = kp.shift_along(cross, c, -20.0, "vehicle")
    assert back is not None and back.lane != "S_out_0" and back.sign == 1
    assert np.linalg.norm(back.xy - c.xy) > 12.0


def test_a_stop_moves_off_junction_lanes_and_crosswalks():
    g = load_map("procedural:intersection")
    lane = "N_in_0"  # runs south into the junction; its crosswalk (3 m wide) lies across its last metres
    (a, b), = g.crosswalk_bands(lane)
    assert b - a == pytest.approx(3.0, abs=0.05) and b < g.lanes[lane].length
    on = (a + b) / 2
    lane2, s2 = kp.clear_stop(g, lane, on, 4.5)
    assert lane2 == lane and (s2 + 2.25 <= a or s2 - 2.25 >= b) and abs(s2 - on) < 5.0
    assert kp.clear_stop(g, lane, 20.0, 4.5) == (lane, 20.0)  # nothing in the way: unchanged
    jl = next(x for x in g.lanes if g.lanes[x].is_intersection)
    lane3, s3 = kp.clear_stop(g, jl, 1.0, 4.5)
    assert not g.lanes[lane3].is_intersection


def test_a_pick_up_on_the_corner_stops_clear_of_the_crosswalk():
    from chatdyn.plan.planner import plan_scene

    plan = plan_scene("a taxi pulls over to pick up the woman waving on the corner while a truck turns left",
                      "procedural:intersection", seed=0)
    g = load_map("procedural:intersection")
    taxi, woman = plan.actor("taxi_0"), plan.actor("ped_0")
    end = taxi.keypoints[-1]
    assert not g.lanes[end["lane"]].is_intersection
    s = g.frenet(end["lane"], [end["x"], end["y"]])[0]
    assert all(s + taxi.length / 2 <= a or s - taxi.length / 2 >= b for a, b in g.crosswalk_bands(end["lane"]))
    gap = np.hypot(taxi.trajectory.x[-1] - woman.trajectory.x[-1], taxi.trajectory.y[-1] - woman.trajectory.y[-1])
    assert gap < 6.0
