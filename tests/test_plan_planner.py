"""Public planner API, plan JSON contract, placement consistency, collisions, CLI and plot."""

from __future__ import annotations

import math

import numpy as np
import orjson
import pytest

from chatdyn.cli import main
from chatdyn.errors import PlanError
from chatdyn.map import data_dir, load_map
from chatdyn.plan import collisions
from chatdyn.plan.offline import oracle_answer
from chatdyn.plan.planner import PlanFailure, plan_scene, plan_scenes
from chatdyn.schema import ScenePlan, load_plan

MAP = "procedural:intersection"
AV2_PIT = data_dir() / "maps" / "argoverse2" / "log_map_archive_3bffdcff-c3a7-38b6-a0f2-64196d130958____PIT_city_71109.json"  # no sidewalks; crosswalks over the junction
BATCH = [
    "A car turns left at the intersection while a pedestrian crosses the road.",
    "A taxi overtakes a slow truck.",
    "A car explodes.",
    "Two friends walk along the sidewalk, one with an arm around the other's shoulder.",
    "A red car turns right, a blue car turns left, and a truck goes straight.",
    "A car pulls over to pick up a woman waiting at the kerb.",
]


@pytest.fixture(scope="module")
def graph():
    return load_map(MAP)


@pytest.fixture(scope="module")
def batch():
    return plan_scenes(BATCH, MAP, seed=3)


def test_batch_keeps_order_and_reports_failures_in_place(batch):
    assert [getattr(p, "instruction") for p in batch] == BATCH
    assert isinstance(batch[2], PlanFailure) and "a car explodes" in batch[2].error
    assert all(isinstance(p, ScenePlan) for i, p in enumerate(batch) if i != 2)


def test_plan_json_contract(batch, tmp_path):
    plan = batch[0]
    d = orjson.loads(orjson.dumps(plan.to_dict(), option=orjson.OPT_SERIALIZE_NUMPY))
    for k in ("instruction", "map", "dt", "actors", "interactions"):
        assert k in d
    assert d["dt"] == pytest.approx(0.1)
    for a in d["actors"]:
        for k in ("id", "name", "kind", "movement", "behavior", "length", "width", "depend", "trajectory"):
            assert k in a
        tr = a["trajectory"]
        assert set(tr) >= {"t", "x", "y", "heading", "speed"}
        assert len(tr["t"]) == 121 and tr["t"][1] == pytest.approx(0.1)
        assert all(-math.pi - 1e-3 <= h <= math.pi + 1e-3 for h in tr["heading"])  # rounded to 4 places
    path = tmp_path / "p.json"
    path.write_bytes(orjson.dumps(d))
    assert load_plan(path).actors[0].id == plan.actors[0].id


def test_placement_fits_the_movement(batch, graph):
    turn = batch[0].actor("car_0")
    start_lane = turn.keypoints[0]["lane"]
    assert any(graph.lanes[s].turn == "left" for s in graph.lanes[start_lane].successors)
    ped = batch[0].actor("ped_0")
    assert not graph.on_drivable([ped.trajectory.x[0], ped.trajectory.y[0]])  # starts off the road
    taxi, truck = batch[1].actor("taxi_0"), batch[1].actor("truck_0")
    assert taxi.keypoints[0]["lane"] == truck.keypoints[0]["lane"]  # the overtaker starts behind, same lane
    h = truck.trajectory.heading[0]
    rel = (taxi.trajectory.x[0] - truck.trajectory.x[0]) * math.cos(h) + (taxi.trajectory.y[0] - truck.trajectory.y[0]) * math.sin(h)
    assert rel < -(taxi.length + truck.length) / 2
    arm = batch[3]
    a, b = (arm.actor(x) for x in arm.interactions[0]["actors"])
    assert np.max(np.hypot(a.trajectory.x - b.trajectory.x, a.trajectory.y - b.trajectory.y)) < 1.0


def test_nobody_spawns_overlapping_and_collisions_are_resolved(batch):
    for plan in [p for p in batch if isinstance(p, ScenePlan)]:
        exempt = {frozenset(it["actors"]) for it in plan.interactions}
        bodies = [collisions.Body(a.id, a.kind, a.length, a.width, a.trajectory) for a in plan.actors]
        assert collisions.detect(bodies, exempt, margin=0.0) == [], plan.instruction
        assert all(a.trajectory.speed.min() >= 0 for a in plan.actors)


def test_vehicles_stay_on_the_road_and_turns_are_slowed(batch, graph):
    plan = batch[4]
    for a in plan.actors:
        assert graph.on_drivable(a.trajectory.xy).all(), a.id
    turner = next(a for a in plan.actors if a.movement == "turn_left")
    assert turner.trajectory.speed.min() < turner.trajectory.speed.max() - 1.0  # eased off in the corner


def test_same_seed_same_plan_and_seed_changes_placement():
    a = plan_scene("A car turns left.", MAP, seed=1)
    b = plan_scene("A car turns left.", MAP, seed=1)
    np.testing.assert_array_equal(a.actors[0].trajectory.x, b.actors[0].trajectory.x)
    starts = {tuple(np.round(plan_scene("A car turns left.", MAP, seed=s).actors[0].trajectory.xy[0], 1)) for s in range(5)}
    assert len(starts) > 1


def test_impossible_request_names_actor_and_missing_feature():
    with pytest.raises(PlanError, match=r"actor car_0 \(turn left\).*no lane on procedural:straight has a left-turn"):
        plan_scene("A car turns left.", "procedural:straight")
    with pytest.raises(PlanError, match=r"car_0 \(lane change left\).*same-direction lane to its left"):
        plan_scene("A car changes to the left lane.", "procedural:straight")


def test_cli_writes_plan_and_plot(tmp_path, capsys):
    out, png = tmp_path / "plan.json", tmp_path / "plan.png"
    rc = main(["plan", "A bus turns right while a child runs across the road", "--map", MAP, "--out", str(out),
               "--plot", str(png), "--seed", "2", "--llm", "offline"])
    assert rc == 0 and out.exists() and png.stat().st_size > 10_000
    plan = load_plan(out)
    assert sorted(a.movement for a in plan.actors) == ["cross_road", "turn_right"]
    assert "wrote" in capsys.readouterr().out
    rc = main(["plan", "A car turns left", "--map", "procedural:straight", "--out", str(tmp_path / "x.json")])
    err = capsys.readouterr().err
    assert rc == 2 and "left-turn" in err and len(err.strip().splitlines()) == 1


def test_crowded_scene_redraws_start_poses():
    # At seed 10 the first draw leaves the overtaking car no free start behind the slow truck.
    from chatdyn.plan.planner import PlanConfig

    text = "a taxi picks up a pedestrian while a car overtakes a slow truck"
    with pytest.raises(PlanError, match=r"car_0 .*overlaps another actor \(1 draw of the start poses tried\)"):
        plan_scene(text, "procedural:intersection", seed=10, config=PlanConfig(duration=20.0, placement_retries=0))
    plan = plan_scene(text, "procedural:intersection", seed=10, duration=20.0)
    assert {a.id for a in plan.actors} == {"taxi_0", "ped_0", "car_0", "truck_0"}
    assert plan.notes[0].startswith("start poses drawn 2 times") and "car_0" in plan.notes[0]


def test_a_start_that_cannot_be_where_it_was_asked_is_named_in_the_notes():
    # the intersection's approach holds three of a queue: the fourth car starts elsewhere, and says so
    plan = plan_scene("Four cars wait in a queue.", "procedural:intersection", seed=0)
    moved = [n for n in plan.notes if n.startswith("car_3: no start behind car_2")]
    assert len(moved) == 1 and "nearest start" in moved[0]
    assert not any("no start behind" in n for n in plan_scene("Three cars wait in a queue.", "procedural:intersection",
                                                               seed=0).notes)


def test_waiting_at_a_place_starts_there():
    g = load_map("procedural:intersection")
    plan = plan_scene("A car waits at the traffic light and a woman waits at the crosswalk.", "procedural:intersection",
                      seed=0)
    car, woman = plan.actors
    assert [a["start"]["relation"] for a in oracle_answer(plan.instruction)[0]["agents"]] == ["at_junction",
                                                                                             "at_crosswalk"]
    start = car.keypoints[0]
    lane = g.lanes[start["lane"]]
    assert lane.kind == "driving" and any(g.lanes[x].is_intersection for x in lane.successors)
    # facing the junction, stopped with its front before the crosswalk that crosses its lane
    xw = [g.lanes[x] for x in g.kind_ids("crosswalk")]
    s_car = g.frenet(start["lane"], [start["x"], start["y"]])[0]
    front = s_car + car.length / 2
    s_xw = min((g.frenet(start["lane"], np.mean(x.centerline, axis=0))[0] for x in xw), key=lambda v: abs(v - front))
    assert 0.0 < (s_xw - 1.5) - front < 1.5
    assert float(np.ptp(car.trajectory.x)) == 0.0 and float(car.trajectory.speed.max()) == 0.0
    w = woman.keypoints[0]
    assert w["lane"].startswith("xwalk") or min(np.linalg.norm(np.asarray(x.centerline) - [w["x"], w["y"]], axis=-1).min()
                                                for x in xw) < 2.0
    with pytest.raises(PlanError, match="no junction on procedural:straight for a vehicle"):
        plan_scene("A car waits at the junction.", "procedural:straight", seed=0)


@pytest.mark.skipif(not AV2_PIT.exists(), reason=f"shared AV2 map not found: {AV2_PIT}")
def test_waiting_at_a_crosswalk_drawn_inside_the_junction():
    # Argoverse 2 draws its crosswalks over the junction lanes: the bus stops at the end of the lane
    # before one, its front short of the crosswalk
    plan = plan_scene("A bus waits at the crosswalk.", str(AV2_PIT), seed=0)
    g = load_map(str(AV2_PIT))
    (bus,) = plan.actors
    start = bus.keypoints[0]
    lane = g.lanes[start["lane"]]
    front = g.frenet(start["lane"], [start["x"], start["y"]])[0] + bus.length / 2
    nxt = [x for x in lane.successors if g.lanes[x].is_intersection and g.crosswalk_bands(x)]
    assert not lane.is_intersection and nxt and lane.length - 1.5 < front <= lane.length


@pytest.mark.skipif(not AV2_PIT.exists(), reason=f"shared AV2 map not found: {AV2_PIT}")
def test_a_standing_pedestrian_on_a_map_without_sidewalks_waits_at_a_crossing():
    g = load_map(str(AV2_PIT))
    assert not g.kind_ids("sidewalk") and g.kind_ids("crosswalk")
    (man,) = plan_scene("A man stands.", str(AV2_PIT), seed=0).actors  # was: 'no free place'
    assert g.lanes[man.keypoints[0]["lane"]].kind == "crosswalk"


def test_waiting_at_the_light_then_turning_starts_at_the_stop_line_at_rest():
    g = load_map("procedural:intersection")
    plan = plan_scene("A car waits at the traffic light and then turns left.", "procedural:intersection", seed=0)
    (car,) = plan.actors
    start = car.keypoints[0]
    lane = g.lanes[start["lane"]]
    assert any(g.lanes[x].is_intersection for x in lane.successors)
    front = g.frenet(start["lane"], [start["x"], start["y"]])[0] + car.length / 2
    (a, _), = g.crosswalk_bands(start["lane"])
    assert 0.0 < a - front < 1.5  # at the stop line, before the crosswalk
    assert float(car.trajectory.speed[0]) == 0.0 and float(car.trajectory.speed.max()) > 5.0  # then it goes


def test_a_pedestrian_walking_back_to_someone_turns_first_instead_of_a_hairpin():
    # the pusher is placed beside the woman and walks back to her: its start faces the way it walks
    checked = 0
    for text in ("A man pushes a woman.", "A woman taps a man on the back."):
        plan = plan_scene(text, "procedural:intersection", seed=0)
        for a in plan.actors:
            tr = a.trajectory
            d = np.diff(np.stack([tr.x, tr.y], 1), axis=0)
            moving = np.linalg.norm(d, axis=1) > 1e-3
            if a.kind != "pedestrian" or moving.sum() < 5:
                continue
            h = np.arctan2(d[moving, 1], d[moving, 0])
            turn = np.abs(np.angle(np.exp(1j * (h[:5] - tr.heading[0]))))
            assert turn.max() < math.pi / 2, (text, a.id, turn.round(2))
            checked += 1
    assert checked >= 2  # the walking pedestrians of both scenes were looked at
