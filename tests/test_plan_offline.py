"""Offline planner: instruction -> oracle answer, guide -> actor answer (same schemas as the LLM)."""

from __future__ import annotations

import numpy as np
import pytest

from chatdyn.errors import PlanError
from chatdyn.plan import agents
from chatdyn.plan.llm import validate_schema
from chatdyn.plan.offline import actor_answer, oracle_answer, tokenize


def _movements(text):
    ans, _ = oracle_answer(text)
    return {a["id"]: a["movement"] for a in ans["agents"]}, ans


# Paraphrases of one intent each: the lexicon must map all of them to the same movement.
PARAPHRASES = {
    "turn_left": ["A car turns left.", "The sedan takes a left at the junction.", "A car hangs a left.",
                  "A vehicle makes a left turn at the crossroads.", "A jeep swings left."],
    "turn_right": ["A car turns right.", "A taxi takes a right.", "A van bears right at the intersection."],
    "u_turn": ["A car makes a U-turn.", "A taxi turns around.", "A bus does a u turn.", "A car doubles back."],
    "lane_change_left": ["A car changes to the left lane.", "A car merges left.", "A truck moves into the left lane.",
                         "A car switches lanes to the left."],
    "lane_change": ["A car changes lanes.", "A truck switches lanes.", "A car makes a lane change."],
    "pull_over": ["A car pulls over.", "A taxi pulls up at the kerb.", "A van parks at the side of the road.",
                  "A car stops by the roadside."],
    "stop": ["A car stops.", "A truck comes to a halt.", "A bus brakes to a stop."],
    "static": ["A truck is parked.", "A parked car.", "There is a stationary bus."],
    "straight": ["A car drives straight through the intersection.", "A bus goes straight ahead.",
                 "A car continues along the road.", "A truck drives down the street.",
                 "A car drives towards the intersection."],
    "cross_road": ["A man crosses the road.", "A child runs across the street.", "A woman walks to the other side of the road.",
                   "A pedestrian jaywalks."],
    "walk_sidewalk": ["A woman walks along the sidewalk.", "A man strolls down the pavement.", "A jogger jogs."],
}


@pytest.mark.parametrize("movement, text", [(m, t) for m, ts in PARAPHRASES.items() for t in ts])
def test_paraphrases_map_to_one_movement(movement, text):
    moves, _ = _movements(text)
    assert list(moves.values())[0] == movement, (text, moves)


def test_compound_sentence_is_split_into_clauses_with_their_own_subjects():
    moves, ans = _movements("A red car turns left, then a truck goes straight, while a pedestrian crosses the road "
                            "and another pedestrian stands at the corner waving.")
    assert sorted(moves.values()) == ["cross_road", "static", "straight", "turn_left"]
    waving = [a for a in ans["agents"] if a["movement"] == "static"][0]
    assert "waving" in waving["guide"]


def test_interactions_dependencies_and_schedule():
    moves, ans = _movements("A taxi overtakes a slow truck.")
    by = {a["id"]: a for a in ans["agents"]}
    assert by["taxi_0"]["movement"] == "overtake" and by["truck_0"]["movement"] == "straight"
    assert by["truck_0"]["speed"] < by["taxi_0"]["speed"]
    assert by["taxi_0"]["start"] == {"relation": "behind", "of": "truck_0", "lane": "any"}
    assert ans["schedule"] == [["truck_0"], ["taxi_0"]]
    _, ans = _movements("Two friends walk along the sidewalk, one with an arm around the other's shoulder.")
    assert ans["interactions"] == [{"type": "arm_around_shoulder", "actors": ["ped_0", "ped_1"]}]
    _, ans = _movements("A man pushes a woman.")
    assert ans["interactions"][0]["type"] == "push" and ans["schedule"] == [["ped_1"], ["ped_0"]]


def test_mutual_placements_keep_one_and_contradictions_are_named():
    # each car is placed oncoming of the other: one placement says it all, and two would be a cycle
    moves, ans = _movements("A car drives towards the intersection while an oncoming truck turns left.")
    assert moves == {"car_0": "straight", "truck_0": "turn_left"}
    starts = {a["id"]: a["start"] for a in ans["agents"]}
    assert starts["car_0"]["relation"] == "none" and starts["truck_0"]["relation"] == "oncoming"
    assert starts["truck_0"]["of"] == "car_0" and ans["schedule"] == [["car_0"], ["truck_0"]]
    _, ans = _movements("Two cars approach the junction from opposite directions and one turns right.")
    assert [a["start"]["relation"] for a in ans["agents"]].count("oncoming") == 1
    with pytest.raises(PlanError, match="car_0 .* starts behind truck_0 and truck_0 .* starts behind car_0"):
        oracle_answer("A car is behind a truck and the truck is behind the car.")


# Sentences a user writes that once failed or lost a participant: each must plan these movements
# and starts (relation, of) - the roles of agents named only as a place, positions that make a
# second agent, sides that are not turns.
SCENES = [
    ("A car drives next to a truck.", {"car_0": ("straight", "beside", "truck_0"), "truck_0": ("straight", "none", None)}),
    ("A man stands next to a car.", {"ped_0": ("static", "beside", "car_0"), "car_0": ("static", "none", None)}),
    ("A man walks beside a woman.", {"ped_0": ("walk_sidewalk", "beside", "ped_1"),
                                     "ped_1": ("walk_sidewalk", "none", None)}),
    ("A car goes straight and a truck coming from the left turns right.",
     {"car_0": ("straight", "none", None), "truck_0": ("turn_right", "crossing", "car_0")}),
    ("The car in front stops suddenly and the car behind brakes.",
     {"car_0": ("stop", "none", None), "car_1": ("yield", "behind", "car_0")}),
    ("A car stops and the car behind it brakes.", {"car_0": ("stop", "none", None), "car_1": ("yield", "behind", "car_0")}),
    ("The truck stops and the car behind it overtakes.",
     {"truck_0": ("stop", "none", None), "car_0": ("overtake", "behind", "truck_0")}),
    ("A car turns left in front of an oncoming truck.",
     {"car_0": ("turn_left", "none", None), "truck_0": ("straight", "oncoming", "car_0")}),
    ("A child runs across the street in front of a car.",
     {"ped_0": ("cross_road", "ahead", "car_0"), "car_0": ("straight", "none", None)}),
    ("A police car overtakes two cars.", {"car_0": ("overtake", "behind", "car_1"), "car_1": ("straight", "none", None),
                                          "car_2": ("straight", "none", None)}),
]


@pytest.mark.parametrize("text, want", SCENES)
def test_roles_positions_and_sides(text, want):
    _, ans = _movements(text)
    got = {a["id"]: (a["movement"], a["start"]["relation"], a["start"]["of"]) for a in ans["agents"]}
    assert got == want


def test_crossing_in_front_of_a_car_starts_on_the_kerb_ahead_of_it():
    from chatdyn.map import load_map
    from chatdyn.plan.planner import plan_scene

    plan = plan_scene("A boy runs across the road in front of a car that brakes hard.", load_map("procedural:intersection"),
                      seed=0)
    boy, car = ({a.id: a for a in plan.actors}[k].trajectory for k in ("ped_0", "car_0"))
    fwd = np.array([np.cos(car.heading[0]), np.sin(car.heading[0])])
    ahead = float(np.dot([boy.x[0] - car.x[0], boy.y[0] - car.y[0]], fwd))
    assert 10.0 < ahead < 40.0  # in front of the car, with room to brake
    assert np.min(np.hypot(boy.x - car.x, boy.y - car.y)) > 2.0  # and it does not run him over


def test_lane_change_without_a_side_takes_the_lane_the_road_has():
    from chatdyn.map import load_map
    from chatdyn.plan.planner import plan_scene

    g = load_map("procedural:straight?lanes=2")
    plan = plan_scene("A truck follows a car that changes lanes.", g, seed=0)
    car = {a.id: a for a in plan.actors}["car_0"]
    assert car.movement == "lane_change"  # the relative clause is the car's movement
    lanes = [k["lane"] for k in car.keypoints if "lane" in k]
    start, later = g.lanes[lanes[0]], [g.lanes[x] for x in lanes[1:]]
    assert any(x.id != start.id for x in later)  # it ends in another lane
    with pytest.raises(PlanError, match="same-direction lane beside it"):  # one lane each way: say so
        plan_scene("A car changes lanes.", load_map("procedural:intersection"), seed=0)


def test_a_queue_and_a_convoy_line_up_one_behind_another():
    from chatdyn.map import load_map
    from chatdyn.plan.planner import plan_scene

    g = load_map("procedural:intersection")
    plan = plan_scene("Three cars wait in a queue at the intersection.", g, seed=0)
    by = {a.id: a for a in plan.actors}
    assert [by[k].movement for k in ("car_0", "car_1", "car_2")] == ["stop"] * 3  # in the lane, not parked
    lanes = {by[k].keypoints[0]["lane"] for k in by}
    assert len(lanes) == 1  # one lane
    ends = [np.array([by[k].trajectory.x[-1], by[k].trajectory.y[-1]]) for k in ("car_0", "car_1", "car_2")]
    h = by["car_0"].trajectory.heading[-1]
    along = [float(np.dot(e - ends[0], [np.cos(h), np.sin(h)])) for e in ends]
    assert along[0] == 0 and along[2] < along[1] < -5.0  # each stops behind the one before it
    convoy = {a.id: a for a in plan_scene("Two cars follow a bus.", g, seed=0).actors}
    _, ans = _movements("Two cars follow a bus.")
    starts = {a["id"]: a["start"] for a in ans["agents"]}
    assert starts["car_0"]["of"] == "bus_0" and starts["car_1"]["of"] == "car_0"
    gap = np.hypot(convoy["car_0"].trajectory.x - convoy["car_1"].trajectory.x,
                   convoy["car_0"].trajectory.y - convoy["car_1"].trajectory.y)
    assert gap.min() > 4.0  # not on one spot
    with pytest.raises(PlanError, match="queue needs two"):
        oracle_answer("A car waits in line.")


def test_greetings_we_cannot_simulate_are_carried_as_behaviour_labels():
    _, ans = _movements("Two pedestrians walk towards each other and shake hands.")
    assert [a["movement"] for a in ans["agents"]] == ["walk_sidewalk"] * 2
    assert all("shaking hands" in a["guide"] for a in ans["agents"])  # a label, not dropped


def test_walking_beside_someone_stays_beside_them():
    from chatdyn.map import load_map
    from chatdyn.plan.planner import plan_scene

    plan = plan_scene("A man walks beside a woman.", load_map("procedural:intersection"), seed=0)
    man, woman = ({a.id: a for a in plan.actors}[k].trajectory for k in ("ped_0", "ped_1"))
    gap = np.hypot(man.x - woman.x, man.y - woman.y)
    assert 0.4 < gap.min() and gap.max() < 1.2  # side by side all the way, not two walks that part


def test_passive_voice_and_pronouns():
    moves, ans = _movements("A truck is overtaken by a car.")
    assert moves == {"truck_0": "straight", "car_0": "overtake"}
    moves, _ = _movements("A man crosses the road while talking on the phone, and a car stops for him.")
    assert moves["ped_0"] == "cross_road" and moves["car_0"] == "yield"


def test_every_offline_answer_is_valid_against_the_shared_schemas():
    texts = ["A car pulls over to pick up a woman who is waving at the kerb.", "A boy chases a girl.",
             "A car changes to the left lane and then turns left.", "A bus drives straight, followed by a car."]
    for text in texts:
        ans, _ = oracle_answer(text)
        validate_schema(ans, agents.oracle_schema())
        agents.validate_oracle(ans)
        planned = {}
        for stage in ans["schedule"]:
            for aid in stage:
                rec = next(a for a in ans["agents"] if a["id"] == aid)
                act = actor_answer(agents.agent_record(rec), rec["guide"], dict(planned))
                validate_schema(act, agents.actor_schema())
                agents.make_actor_validator(rec, planned)(act)
            for aid in stage:
                rec = next(a for a in ans["agents"] if a["id"] == aid)
                planned[aid] = {"type": rec["type"], "movement": rec["movement"]}


def test_actor_reads_the_guide_into_keypoints():
    ans = actor_answer({"id": "car_0", "type": "vehicle", "category": "car", "movement": "turn_left", "speed": 8.0,
                        "start": {"relation": "none", "of": None, "lane": "any"}},
                       "You are car_0, a car. Change to the left lane. Then turn left at the next junction.", {})
    kinds = [(k["type"], k.get("relation") or k.get("direction")) for k in ans["keypoints"]]
    assert kinds == [(1, "same_direction_adjacent"), (0, "left")]
    ans = actor_answer({"id": "ped_0", "type": "pedestrian", "category": "adult", "movement": "walk_sidewalk",
                        "speed": 1.3, "start": {"relation": "beside", "of": "ped_1", "lane": "any"}},
                       "You are ped_0, a man. Walk with your arm around ped_1's shoulder.",
                       {"ped_1": {"type": "pedestrian", "movement": "walk_sidewalk"}})
    assert ans["depend"] == ["ped_1", "trajectory"]
    assert ans["keypoints"][0]["type"] == 2 and ans["keypoints"][0]["point"] == "trajectory"


@pytest.mark.parametrize("text, clause", [
    ("A car explodes.", "a car explodes"),
    ("A car turns left and then a truck teleports.", "a truck teleports"),
    ("The weather is nice.", "the weather is nice"),
])
def test_unknown_clause_is_named_never_guessed(text, clause):
    with pytest.raises(PlanError) as e:
        oracle_answer(text)
    msg = str(e.value)
    assert clause in msg and "I understand" in msg and "\n" not in msg


def test_unknown_participant_and_contradiction_are_refused():
    with pytest.raises(PlanError, match="cannot understand 'hovercraft'"):
        oracle_answer("A car overtakes a hovercraft.")
    with pytest.raises(PlanError, match="ambiguous"):
        oracle_answer("A car turns left and right.")


def test_negation_and_empty_input_are_refused():
    with pytest.raises(PlanError, match="negated"):
        oracle_answer("A car does not turn left.")
    with pytest.raises(PlanError, match="empty"):
        oracle_answer("   ")


def test_typos_are_read_and_reported():
    ans, notes = oracle_answer("A pedestrain crosess the raod.")
    assert ans["agents"][0]["movement"] == "cross_road"
    assert any("pedestrain" in n for n in notes)


def test_tokenizer_keeps_places_apart_from_people():
    lem = [t.lemma for t in tokenize("A car stops at the pedestrian crossing near a bus stop.")]
    assert "crosswalk" in lem and "busstop" in lem and "pedestrian" not in lem


def test_deterministic():
    a = oracle_answer("A taxi picks up a man waiting at the kerb while a bus turns right.")
    b = oracle_answer("A taxi picks up a man waiting at the kerb while a bus turns right.")
    assert a == b


def test_unknown_words_beside_a_known_movement_are_named_in_the_notes():
    ans, notes = oracle_answer("A man walks along the sidewalk and frobnicates.")
    assert [(a["type"], a["movement"]) for a in ans["agents"]] == [("pedestrian", "walk_sidewalk")]
    assert any(n.startswith("not read") and "'frobnicates'" in n for n in notes)
    # openers, single letters ('T-junction') and the vocabulary's own words raise no such note
    _, notes = oracle_answer("A lorry turns left at the T-junction; meanwhile a woman crosses the street.")
    assert not any(n.startswith("not read") for n in notes)


def test_waiting_at_a_place_is_a_start_relation():
    for text, rel in (("A car waits at the traffic light.", "at_junction"), ("A cyclist waits at the red light.", "at_junction"),
                      ("A man stands on the corner waving.", "at_junction"), ("A woman waits at the crosswalk.", "at_crosswalk")):
        ans, notes = oracle_answer(text)
        (agent,) = ans["agents"]
        assert (agent["movement"], agent["start"]["relation"], agent["start"]["of"]) == ("static", rel, None), text
        assert not any(n.startswith("not read") for n in notes), text
    # a moving agent keeps no place relation: 'turns left at the intersection' still starts anywhere it can turn
    ans, _ = oracle_answer("A car turns left at the intersection.")
    assert ans["agents"][0]["start"]["relation"] == "none"


def test_a_drop_off_is_a_stop_beside_the_passenger_and_says_what_is_not_simulated():
    for text in ("A taxi drops off a woman.", "A man gets out of the taxi."):
        ans, notes = oracle_answer(text)
        veh = next(a for a in ans["agents"] if a["type"] == "vehicle")
        ped = next(a for a in ans["agents"] if a["type"] == "pedestrian")
        assert veh["movement"] == "pull_over" and f"Let {ped['id']} out at the kerb." in veh["guide"], text
        assert any("drops off" in n and "not simulated" in n for n in notes), text
    ans, notes = oracle_answer("A taxi picks up a woman.")
    assert "Pick up ped_0 at the kerb." in ans["agents"][0]["guide"] and not any("drops off" in n for n in notes)
    assert any("picks up ped_0" in n and "getting in is not simulated" in n for n in notes)
    # a place compound the plan does not use is named as written
    _, notes = oracle_answer("A bus stops at the bus stop.")
    assert "not read (not in the offline vocabulary): 'bus stop'" in notes
