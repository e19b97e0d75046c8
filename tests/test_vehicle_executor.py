import argparse

import numpy as np
import orjson
import pytest

from chatdyn.errors import PlanError
from chatdyn.plan.curves import keypoints_to_trajectory, static_trajectory
from chatdyn.schema import ActorPlan, ScenePlan, save_json
from chatdyn.vehicle import cli as vcli
from chatdyn.vehicle import executor as X


def plan(n_frames=51, speed=8.0):
    car = ActorPlan(id="car_0", name="car", kind="vehicle", movement="turn_left",
                    trajectory=keypoints_to_trajectory([[0, 0], [20, 0], [30, 10], [30, 100]], speed, speed, (n_frames - 1) * 0.1))
    truck = ActorPlan(id="truck_0", name="truck", kind="vehicle", movement="straight", length=8.0, width=2.5,
                      trajectory=keypoints_to_trajectory([[0, 5], [60, 5]], 5.0, 5.0, 3.0))
    ped = ActorPlan(id="ped_0", name="ped", kind="pedestrian", movement="cross_road",
                    trajectory=static_trajectory([[5, 5], [6, 5]], 2.0), length=0.5, width=0.5)
    return ScenePlan(instruction="test", map="procedural", dt=0.1, actors=[car, truck, ped])


def test_track_plans_batched_mpc():
    plans = [plan(), plan(71, 12.0)]
    before = plans[0].to_dict()
    out = X.track_plans(plans, controller="mpc")
    assert plans[0].to_dict() == before  # inputs untouched
    for p, src in zip(out, plans):
        car = p.actor("car_0")
        assert set(car.frames) == {"t", "x", "y", "heading", "speed", "steer", "accel"}
        assert all(len(v) == len(car.trajectory) for v in car.frames.values())
        assert car.frames["x"][0] == pytest.approx(car.trajectory.x[0], abs=1e-3)
        err = np.hypot(np.array(car.frames["x"]) - car.trajectory.x, np.array(car.frames["y"]) - car.trajectory.y)
        assert err.mean() < 0.5
        assert len(p.actor("truck_0").frames["t"]) == 31
        assert p.actor("ped_0").frames is None  # pedestrians untouched ...
        assert any("ped_0" in n and "not executed" in n for n in p.notes)  # ... and said so
    d = orjson.loads(orjson.dumps(out[0].to_dict()))
    assert "frames" in d["actors"][0] and "trajectory" in d["actors"][0]


def test_bad_inputs_fail_clearly():
    p = plan()
    p.dt = 0.2
    with pytest.raises(PlanError, match="dt"):
        X.track_plans([p], controller="mpc")
    with pytest.raises(PlanError, match="unknown vehicle controller"):
        X.track_plans([plan()], controller="nope")


def test_cli_track(tmp_path, capsys):
    src = save_json(plan(), tmp_path / "plan.json")
    parser = argparse.ArgumentParser()
    vcli.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["track", str(src), "--out", str(tmp_path / "tracked.json"), "--controller", "mpc"])
    assert args.func(args) == 0
    data = orjson.loads((tmp_path / "tracked.json").read_bytes())
    kinds = {a["id"]: a for a in data["actors"]}
    assert "frames" in kinds["car_0"] and "frames" not in kinds["ped_0"]
    assert "not executed" in capsys.readouterr().out


@pytest.mark.skipif(not X.WEIGHTS.exists(), reason="no shipped TD3 weights")
def test_shipped_policy_tracks():
    params, meta = X.load_policy()
    assert "command" in meta and "config" in meta
    out = X.track_plans([plan()], params, "td3", meta)[0]
    car = out.actor("car_0")
    err = np.hypot(np.array(car.frames["x"]) - car.trajectory.x, np.array(car.frames["y"]) - car.trajectory.y)
    assert np.isfinite(err).all() and err.mean() < 2.0


BEND = [[0, 0], [25, 0], [35, 10], [35, 60]]


def _bend_plan():
    """The same bend taken at 6 m/s (within grip) by car_0 and at 20 m/s (v^2 / r far beyond 8 m/s^2) by car_1."""
    slow = ActorPlan(id="car_0", name="car", kind="vehicle", movement="turn_left",
                     trajectory=keypoints_to_trajectory(BEND, 6.0, 6.0, 10.0))
    fast = ActorPlan(id="car_1", name="car", kind="vehicle", movement="turn_left",
                     trajectory=keypoints_to_trajectory([[x, y + 20] for x, y in BEND], 20.0, 20.0, 4.0))
    return ScenePlan(instruction="test", map="procedural", dt=0.1, actors=[slow, fast])


def test_grip_test_tells_a_bend_beyond_grip():
    from chatdyn.vehicle.dynamics import Limits

    p = _bend_plan()
    assert not X.exceeds_grip(p.actor("car_0").trajectory, Limits())[0]
    wide, demand = X.exceeds_grip(p.actor("car_1").trajectory, Limits())
    assert wide and demand > 8.0
    assert not X.exceeds_grip(p.actor("car_1").trajectory, Limits(max_lat_accel=0.0))[0]  # grip off: no test


@pytest.mark.skipif(not (X.WEIGHTS.exists() and X.BEYOND_GRIP_WEIGHTS.exists()), reason="no shipped TD3 weights")
def test_plans_beyond_grip_go_to_the_beyond_grip_policy():
    p = _bend_plan()
    out = X.track_plans([p])[0]
    assert "policy" not in out.actor("car_0").extra["executor"]
    assert out.actor("car_1").extra["executor"]["policy"] == "beyond_grip"
    assert any(n.startswith("car_1:") and "beyond the tyres" in n for n in out.notes)
    assert not any(n.startswith("car_0:") for n in out.notes)
    # an explicitly given policy alone tracks everything (no hidden second policy)
    params, meta = X.load_policy(X.WEIGHTS)
    alone = X.track_plans([p], params, "td3", meta)[0]
    assert "policy" not in alone.actor("car_1").extra["executor"]
