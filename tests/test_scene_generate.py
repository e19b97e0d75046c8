"""Scene generation end to end: plan -> batched execution -> scene folder; CLI, demo, compile reuse."""


from pathlib import Path

import numpy as np
import orjson
import pytest

from chatdyn import cli
from chatdyn.errors import ChatDynError
from chatdyn.scene import execute as X
from chatdyn.scene.export import BODY_NAMES, BODY_PARENTS, read_scene
from chatdyn.scene.generate import generate, generate_scenes, write_results
from chatdyn.scene.sample import walking_bodies
from chatdyn.schema import ActorPlan, ScenePlan, Trajectory

MAP = "procedural:intersection"
DURATION = 4.0  # s: 41 frames, the 64-frame vehicle bucket
GOOD = ["a car turns left at the intersection while a pedestrian crosses the road",
        "a woman pats a man while a bus goes straight"]
BAD = "flibber the wug"


@pytest.fixture(scope="module")
def run():
    return generate([GOOD[0], BAD, GOOD[1]], MAP, duration=DURATION)


# ------------------------------------------------------------------------------------- results

def test_results_in_order_with_error_entry(run):
    res = run.results
    assert [r.instruction for r in res] == [GOOD[0], BAD, GOOD[1]]
    assert [r.ok for r in res] == [True, False, True]
    bad = res[1]
    assert bad.scene is None and bad.stage == "plan" and bad.error_kind == "PlanError"
    assert "flibber the wug" in bad.error and "\n" not in bad.error
    for r in (res[0], res[2]):
        kinds = {a.kind for a in r.scene.actors}
        assert kinds == {"vehicle", "pedestrian"}
        for a in r.scene.actors:
            if a.kind == "vehicle":  # executed on the bicycle model, one frame per planned frame
                assert a.frames is not None and len(a.frames["t"]) == len(a.trajectory) == 41
                assert a.extra["executor"]["kind"] == "vehicle"
                assert np.hypot(np.array(a.frames["x"]) - a.trajectory.x,
                                np.array(a.frames["y"]) - a.trajectory.y).max() < 2.0
        s = r.summary()
        assert s["vehicles_executed"] == s["vehicles"] >= 1
        assert r.scene.extra["timebase"]["vehicle_hz"] == 10.0


def test_pedestrians_executed_or_never_silent(run):
    scene = run.results[0].scene
    ped = next(a for a in scene.actors if a.kind == "pedestrian")
    if run.pedestrians_executed:  # a policy is shipped: 30 Hz pelvis frames and 15 bodies per frame
        assert ped.frames is not None and ped.extra["executor"]["kind"] == "pedestrian"
        n = len(ped.frames["t"])
        assert n == int(round((ped.trajectory.t[-1] - ped.trajectory.t[0]) * 30)) + 1
        assert np.allclose(np.diff(ped.frames["t"]), 1 / 30, atol=1e-3)
        assert np.asarray(ped.extra["body_pos"]).shape == (n, 15, 3)
        assert np.isfinite(np.asarray(ped.extra["body_pos"])).all()
        assert not any("NOT physically simulated" in n_ for n_ in scene.notes)
    else:
        assert ped.frames is None and ped.extra["executor"]["executed"] is False
        assert any("NOT physically simulated" in n_ and ped.id in n_ for n_ in scene.notes)
        assert run.pedestrian_reason


def test_labels_carried_and_flagged(run):
    scene = run.results[2].scene  # "a woman pats a man"
    labels = scene.extra["labels"]
    assert labels["physically_executed"] is False
    assert any(it["type"] == "pat" for it in labels["interactions"])
    assert any("not physically executed" in n for n in scene.notes)
    assert run.results[2].summary()["labels_not_executed"]
    # The interacting pair sits in one pedestrian group, in consecutive batch rows.
    peds = [a for a in scene.actors if a.kind == "pedestrian"]
    assert scene.extra["pedestrian_groups"] == [[p.id for p in peds]]
    rows = sorted(p.extra["batch"]["row"] for p in peds)
    assert rows == list(range(rows[0], rows[0] + len(peds)))


def test_export_workers_write_the_same_files(run, tmp_path):
    # the process pool (spawned workers) writes byte-identical files, in the same folders, errors kept in place
    serial = write_results(run, tmp_path / "one", video=False, viewer=True, workers=1)
    pooled = write_results(run, tmp_path / "two", video=False, viewer=True, workers=2)
    assert [("error" in w, Path(w["dir"]).name) for w in serial] == [("error" in w, Path(w["dir"]).name) for w in pooled]
    for w1, w2 in zip(serial, pooled):
        if "error" in w1:
            continue
        assert sorted(w1["paths"]) == sorted(w2["paths"])
        for f in sorted(Path(w1["dir"]).iterdir()):
            assert f.read_bytes() == (Path(w2["dir"]) / f.name).read_bytes(), f.name


def test_scene_folder(run, tmp_path):
    written = write_results(run, tmp_path, video=True, viewer=True)
    assert [w["index"] for w in written] == [0, 1, 2]
    d0, d1 = tmp_path / "scene_000", tmp_path / "scene_001"
    for name in ("scene.json", "scene.npz", "vehicles.csv", "map.json", "index.html"):
        assert (d0 / name).stat().st_size > 0, name
    assert (d0 / "scene.mp4").exists() or (d0 / "scene.gif").exists()
    err = orjson.loads((d1 / "error.json").read_bytes())
    assert err["instruction"] == BAD and err["stage"] == "plan"
    data = orjson.loads((d0 / "scene.json").read_bytes())
    peds = [a for a in data["actors"] if a["kind"] == "pedestrian"]
    for a in peds:
        if a["executed"]:
            assert (d0 / f"{a['id']}.bvh").exists() and len(a["body_pos"]) == len(a["frames"]["t"])
        else:
            assert any("NOT physically simulated" in n for n in data["notes"])
    back = read_scene(d0)
    assert [a.id for a in back.actors] == [a.id for a in run.results[0].scene.actors]
    summary = orjson.loads((tmp_path / "summary.json").read_bytes())
    assert [s["ok"] for s in summary["scenes"]] == [True, False, True]


def test_compiles_are_reused_across_calls(run):
    from chatdyn.vehicle.executor import env_config, load_policy, rollout_fn

    fn = rollout_fn("td3", *env_config(load_policy()[1]))
    before = fn._cache_size()
    assert before >= 1  # the fixture compiled it
    # Different instruction counts (3 -> 1 and 4 scenes), vehicles and frames in the same padded class.
    generate_scenes(["a truck goes straight"], MAP, duration=DURATION, seed=5)
    generate_scenes(["a car turns right", "a van turns left", "a bus goes straight", "a taxi makes a U-turn"], MAP,
                    duration=6.0, seed=7)
    assert fn._cache_size() == before


def test_bad_calls_fail_clearly():
    with pytest.raises(ChatDynError, match="list of instructions"):
        generate_scenes("a car turns left", MAP)
    with pytest.raises(ChatDynError, match="duration"):
        generate_scenes(["a car turns left"], MAP, duration=0)
    with pytest.raises(ChatDynError, match="device 'tpu'"):
        generate_scenes(["a car turns left"], MAP, device="tpu")
    res = generate_scenes(["", 42], MAP, duration=DURATION)
    assert [r.stage for r in res] == ["input", "input"] and "empty" in res[0].error and "int" in res[1].error
    with pytest.raises(ChatDynError, match="ScenePlan"):
        X.execute_plans(["not a plan"])


# ---------------------------------------------------------------------- pedestrian batch layout

def _traj(x0, y0, n=41, dt=0.1, vx=1.0):
    t = np.arange(n) * dt
    return Trajectory(t=t, x=x0 + vx * t, y=np.full(n, y0), heading=np.zeros(n), speed=np.full(n, vx))


def _ped(aid, y, depend=None):
    return ActorPlan(id=aid, name=aid, kind="pedestrian", movement="walk_sidewalk", trajectory=_traj(0.0, y),
                     length=0.5, width=0.5, height=1.7, depend=depend or [None, "none"])


def _plan(actors, interactions=()):
    return ScenePlan(instruction="x", map=MAP, dt=0.1, actors=actors, interactions=list(interactions))


def test_interaction_groups_are_adjacent_rows():
    p0 = _plan([_ped("a", 0), _ped("b", 5), _ped("c", 10), _ped("d", 15, depend=["b", "trajectory"])],
               [{"type": "push", "actors": ["a", "c"]}])
    p1 = _plan([_ped("e", 0)])
    assert X.interaction_groups(p0) == [["a", "c"], ["b", "d"]]
    slots = X.pedestrian_layout([p0, p1])
    assert [(s.plan_index, s.actor_id, s.group, s.member) for s in slots] == [
        (0, "a", 0, 0), (0, "c", 0, 1), (0, "b", 1, 0), (0, "d", 1, 1), (1, "e", 2, 0)]
    assert [s.row for s in slots] == list(range(5))
    assert [s.group_size for s in slots] == [2, 2, 2, 2, 1]


def _fake_track_pedestrians(seen):
    """Stands in for the MJX executor: 30 Hz frames along the plan with a kinematic gait."""

    def track(plans, params=None, key=None, weights=None, timings=None):
        out = []
        for p in plans:
            seen.append([a.id for a in p.actors])
            q = ScenePlan(p.instruction, p.map, p.dt, [], p.interactions)
            for a in p.actors:
                tr = a.trajectory
                t = np.arange(int(round(tr.t[-1] * 30)) + 1) / 30.0
                x, y = np.interp(t, tr.t, tr.x), np.interp(t, tr.t, tr.y)
                h, v = np.interp(t, tr.t, tr.heading), np.interp(t, tr.t, tr.speed)
                pos, rot = walking_bodies(x, y, h, v, t)
                b = ActorPlan(a.id, a.name, a.kind, a.movement, tr, frames={"t": t, "x": x, "y": y, "heading": h,
                                                                             "speed": v},
                              extra={"bodies": list(BODY_NAMES), "body_parents": list(BODY_PARENTS),
                                     "body_pos": pos, "body_rot": rot})
                q.actors.append(b)
            out.append(q)
        return out

    return track


def test_executed_pedestrians_merge_on_one_clock(monkeypatch, tmp_path):
    import chatdyn.pedestrian.executor as P

    seen = []
    monkeypatch.setattr(P, "track_pedestrians", _fake_track_pedestrians(seen), raising=False)
    car = ActorPlan(id="car", name="car", kind="vehicle", movement="straight", trajectory=_traj(0, -20, vx=5.0))
    plans = [_plan([car, _ped("a", 0), _ped("b", 5), _ped("c", 10)], [{"type": "pat", "actors": ["a", "c"]}])]
    report = {}
    (scene,) = X.execute_plans(plans, report=report)
    assert seen == [["a", "c", "b"]]  # the interacting pair in adjacent rows, vehicles not sent
    assert report["execute"].pedestrians_executed
    a = scene.actor("a")
    assert len(a.frames["t"]) == 121 and a.extra["batch"]["group"] == 0
    assert scene.extra["timebase"]["actor_hz"]["a"] == 30.0
    assert not any("NOT physically" in n for n in scene.notes)
    assert len(scene.actor("car").frames["t"]) == 41  # vehicles at 10 Hz on the same clock
    from chatdyn.scene.export import write_scene

    paths = write_scene(scene, None, tmp_path)
    assert set(paths["bvh"]) == {"a", "b", "c"}
    assert "Xposition" in paths["bvh"]["a"].read_text()


def test_fallen_pedestrians_are_noted_and_counted(monkeypatch):
    import chatdyn.pedestrian.executor as P
    from chatdyn.scene.generate import SceneResult

    fake = _fake_track_pedestrians([])

    def track(plans, params=None, key=None, weights=None, timings=None):
        out = fake(plans)
        for q in out:  # a fell in all its tries, b stayed up on its first retry, c on its first simulation
            records = ({"fell": True, "try": 0}, {"fell": False, "try": 1}, {"fell": False, "try": 0})
            for a, rec in zip(q.actors, records):
                a.extra["executor"] = {"kind": "pedestrian", **rec}
        return out

    monkeypatch.setattr(P, "track_pedestrians", track, raising=False)
    (scene,) = X.execute_plans([_plan([_ped("a", 0), _ped("b", 5), _ped("c", 10)])])
    assert [n for n in scene.notes if X.FELL_NOTE in n] == [f"pedestrians a {X.FELL_NOTE}"]
    summary = SceneResult(0, "three people walk", scene).summary()
    assert summary["pedestrians_fallen"] == 1 and summary["pedestrians_retried"] == 1


def test_pedestrian_executor_without_policy_is_noted(monkeypatch):
    import chatdyn.pedestrian.executor as P

    def refuse(plans, params=None, key=None, weights=None, timings=None):
        raise ChatDynError("no trained pedestrian policy is shipped")

    monkeypatch.setattr(P, "track_pedestrians", refuse, raising=False)
    (scene,) = X.execute_plans([_plan([_ped("a", 0)])])
    assert scene.actor("a").frames is None
    assert any("no trained pedestrian policy is shipped" in n for n in scene.notes)


def test_executed_contact_is_reported():
    car = ActorPlan(id="car", name="car", kind="vehicle", movement="straight", trajectory=_traj(0, 0, vx=5.0))
    ped = ActorPlan(id="p", name="p", kind="pedestrian", movement="static", trajectory=_traj(10, 4, vx=0.0),
                    length=0.5, width=0.5)
    scene = _plan([car, ped])
    assert X.executed_collisions(scene) == []  # the plan passes 4 m apart
    f = car.trajectory.to_dict()
    f["y"] = list(np.minimum(np.linspace(0, 8, 41), 4.0))  # the executed car drifts into the pedestrian
    car.frames = f
    hits = X.executed_collisions(scene)
    assert hits and hits[0]["actors"] == ["car", "p"]


# -------------------------------------------------------------------------------- CLI and demo

def test_cli_batch_file(tmp_path, capsys):
    f = tmp_path / "instructions.txt"
    f.write_text(f"# two scenes\n{GOOD[0]} and frobnicates\n\n{BAD}\n")
    out = tmp_path / "out"
    rc = cli.main(["generate", str(f), "--out", str(out), "--duration", str(DURATION), "--no-video", "--no-viewer"])
    text = capsys.readouterr().out
    assert rc == 1 and "1 of 2 scene(s) failed" in text
    assert "#0: not read (not in the offline vocabulary): 'frobnicates'" in text  # the plan's notes are shown
    assert (out / "scene_000" / "scene.json").exists() and (out / "scene_001" / "error.json").exists()
    assert not (out / "scene_000" / "index.html").exists()


def test_cli_single_bad_instruction_is_one_line(tmp_path, capsys):
    rc = cli.main(["generate", BAD, "--out", str(tmp_path / "o"), "--no-video"])
    err = capsys.readouterr().err
    assert rc == 2 and "flibber the wug" in err and err.count("\n") == 1


def test_cli_bad_pedestrian_weights_is_one_line(tmp_path, capsys):
    bad = tmp_path / "policy.msgpack"
    bad.write_bytes(b"not a weight file")
    rc = cli.main(["generate", GOOD[0], "--out", str(tmp_path / "o"), "--no-video", "--pedestrian-weights", str(bad)])
    err = capsys.readouterr().err
    assert rc != 0 and str(bad) in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()  # refused before planning or writing anything


def test_demo_runs(tmp_path, capsys):
    rc = cli.main(["demo", "--out", str(tmp_path), "--duration", str(DURATION), "--no-video"])
    text = capsys.readouterr().out
    assert rc == 0 and "viewer" in text and (tmp_path / "index.html").exists() and (tmp_path / "scene.json").exists()


@pytest.mark.slow
def test_demo_with_video(tmp_path, capsys):
    rc = cli.main(["demo", "--out", str(tmp_path)])
    text = capsys.readouterr().out
    assert rc == 0 and "video" in text
    assert (tmp_path / "scene.mp4").exists() or (tmp_path / "scene.gif").exists()


def test_offline_planning_in_worker_processes_gives_the_same_plans():
    """Large offline batches are planned in spawned processes; every scene keeps seed + its index."""
    from chatdyn.map import load_map
    from chatdyn.scene import generate as G

    texts = ["a car turns left", "a truck goes straight while a man crosses the road", "a taxi makes a U-turn",
             "two people walk along the sidewalk"] * 5
    idx = list(range(12)) + list(range(13, 21))  # a gap, as an empty instruction at index 12 leaves
    graph = load_map("procedural:intersection")
    serial = G.plan_batch(texts, "procedural:intersection", graph, 5, "offline", 6.0, None, lambda *_: None, idx,
                         workers=1)
    seen = []
    pooled = G.plan_batch(texts, "procedural:intersection", graph, 5, "offline", 6.0, None,
                         lambda stage, done, total: seen.append(done), idx, workers=2)
    assert len(serial) == len(pooled) == len(texts)
    from chatdyn.schema import dumps

    def content(p):  # everything but the wall-clock planning time
        return dumps({k: v for k, v in p.to_dict().items() if k != "planning_seconds"})

    assert all(hasattr(p, "actors") for p in serial)
    assert [content(a) for a in serial] == [content(b) for b in pooled]
    assert seen[0] == 0 and seen[-1] == len(texts) and seen == sorted(seen)
    assert G.plan_workers(8) == 1 and G.plan_workers(64) >= 1
    assert G.export_workers(8) == G.export_workers(31) == 1 and 1 <= G.export_workers(4096) <= 16
