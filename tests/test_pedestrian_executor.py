"""Pedestrian executor and evaluation on CPU with a freshly initialised tiny policy (no training).

Both tests roll out 64-frame paths at batch 4 with the same policy layout, so they share one compile.
"""

import json
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from chatdyn.errors import ChatDynError
from chatdyn.map import data_dir
from chatdyn.schema import ActorPlan, ScenePlan, Trajectory

HAVE_DATA = (data_dir() / "motions").exists()
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "eval"))


def _plan(seconds=2.0, dt=0.1):
    t = np.arange(0, seconds + 1e-9, dt)
    n = len(t)

    def actor(i, kind, x, y, heading, speed):
        return ActorPlan(id=f"{kind}_{i}", name=f"{kind} {i}", kind=kind, movement="walk",
                         trajectory=Trajectory(t=t, x=x, y=y, heading=np.full(n, heading), speed=np.full(n, speed)))

    walk = actor(0, "pedestrian", 1.0 + 1.2 * t, np.full(n, 2.0), 0.0, 1.2)
    stand = actor(1, "pedestrian", np.full(n, -3.0), 5.0 - 0.5 * t, -np.pi / 2, 0.5)
    car = actor(0, "vehicle", 10 + 8.0 * t, np.zeros(n), 0.0, 8.0)
    return ScenePlan(instruction="two people walk, a car passes", map="test", dt=dt, actors=[walk, car, stand])


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory):
    import dataclasses

    from chatdyn.pedestrian import executor, ppo
    from chatdyn.pedestrian import features as Fe
    from chatdyn.pedestrian import humanoid as H
    from chatdyn.rl import checkpoint

    cfg = ppo.TINY
    learner = ppo.init_learner(cfg, jax.random.PRNGKey(0), ppo.obs_size_of(cfg.env), H.NUM_JOINTS,
                               cfg.amp_window * Fe.AMP_FEATURE_SIZE)
    path = tmp_path_factory.mktemp("ped") / "policy.msgpack"
    st = learner.obs_stats
    checkpoint.save_params(path, {"policy": learner.policy, "obs_stats": {"count": st.count, "mean": st.mean, "m2": st.m2}},
                           meta={"command": "fresh init (test)", "iteration": 0, "config": dataclasses.asdict(cfg)})
    policy = executor.Policy(learner.policy, learner.obs_stats, cfg.env)
    return policy, path


def test_backend_choice():
    from chatdyn.pedestrian import executor

    cpu = tuple(jax.devices("cpu"))
    assert executor.backend_for("auto", cpu) == "native" and executor.backend_for("mjx", cpu) == "mjx"
    with pytest.raises(ChatDynError, match="pedestrian backend 'warp'"):
        executor.backend_for("warp", cpu)


def test_no_shipped_policy_is_a_clear_error(monkeypatch, tmp_path):
    from chatdyn.pedestrian import executor

    monkeypatch.setattr(executor, "WEIGHTS", tmp_path / "missing.msgpack")
    with pytest.raises(ChatDynError, match="no trained pedestrian policy is shipped"):
        executor.track_pedestrians([_plan()])
    # plans without pedestrians need no policy and come back unchanged
    plan = _plan()
    plan.actors = [a for a in plan.actors if a.kind == "vehicle"]
    out = executor.track_pedestrians([plan])
    assert out[0].to_dict() == plan.to_dict()
    with pytest.raises(ChatDynError, match="expected a Policy"):
        executor.track_pedestrians([_plan()], params={"mlp": {}})


def test_shipped_policies_hierarchical_default_and_direct_pd_teacher():
    """weights/policy.msgpack is the PULSE student (the executor's default), direct_pd.msgpack its teacher; both read
    the same observation layout, and the json beside each names its command and eval figures."""
    from chatdyn.pedestrian import executor

    default, teacher = executor.WEIGHTS, executor.WEIGHTS.parent / "direct_pd.msgpack"
    assert default.exists() and teacher.exists(), "both shipped weight files are in the package"
    hier, direct = executor.load_policy(default), executor.load_policy(teacher)
    assert hier.low_key is not None and hier.low_key[0] == "pulse" and direct.low_key is None
    assert hier.obs_stats.mean.shape == direct.obs_stats.mean.shape
    assert hier.meta["teacher"].endswith("weights/direct_pd.msgpack")
    for f in (default, teacher):
        card = json.loads(f.with_suffix(".json").read_text())
        assert card["eval"]["command"].startswith("python eval/pedestrian_eval.py") and card["eval"]["E_f_m"] < 0.1


def test_resample_30hz():
    from chatdyn.pedestrian.executor import resample_30hz

    t = np.array([1.0, 1.5, 2.0])
    tt, xy = resample_30hz(t, np.array([0.0, 1.0, 2.0]), np.array([0.0, 0.0, 1.0]))
    assert len(tt) == 31 and tt[0] == 1.0 and abs(tt[-1] - 2.0) < 1e-9
    np.testing.assert_allclose(np.diff(tt), 1 / 30)
    np.testing.assert_allclose(xy[15], [1.0, 0.0], atol=1e-9)


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_DATA, reason="shared motion data not present")
@pytest.mark.parametrize("backend", ["mjx", "native"])
def test_track_pedestrians_batched_rollout(tiny_policy, backend):
    from chatdyn.pedestrian import executor
    from chatdyn.pedestrian import humanoid as H

    policy, _ = tiny_policy
    plan = _plan()
    before = plan.to_dict()
    lead = {"mjx": 0, "native": executor.LEAD_IN_FRAMES}[backend]
    out = executor.track_pedestrians([plan], params=policy, key=jax.random.PRNGKey(1), backend=backend, lead=lead)
    assert plan.to_dict() == before  # inputs untouched
    car = out[0].actor("vehicle_0")
    assert car.frames is None and car.to_dict() == plan.actor("vehicle_0").to_dict()
    for pid in ("pedestrian_0", "pedestrian_1"):
        a = out[0].actor(pid)
        f = a.frames
        assert set(f) == {"t", "x", "y", "heading", "speed"}
        n = len(f["t"])
        assert n == 61  # 2 s at 30 Hz, frame 0 included
        np.testing.assert_allclose(np.diff(f["t"]), 1 / 30, atol=1e-4)
        assert all(len(f[k]) == n for k in f)
        body_pos, body_rot = np.asarray(a.extra["body_pos"]), np.asarray(a.extra["body_rot"])
        assert body_pos.shape == (n, 15, 3) and body_rot.shape == (n, 15, 4)
        assert np.asarray(a.extra["joint_angles"]).shape == (n, 28)
        assert a.extra["bodies"] == list(H.BODY_NAMES)
        for arr in (body_pos, body_rot, *(np.asarray(f[k]) for k in f)):
            assert np.isfinite(arr).all()
        np.testing.assert_array_equal(body_pos[:, 0, 0], f["x"])
        np.testing.assert_array_equal(body_pos[:, 0, 1], f["y"])
        np.testing.assert_allclose(np.linalg.norm(body_rot, axis=-1), 1.0, atol=1e-3)
        if backend == "native":  # frame 0 comes after the run-up (an untrained policy does not follow it)
            assert np.isfinite(a.extra["executor"]["mean_follow_err"])
        else:  # without one, the start is on the planned path; an untrained policy does not follow it after that
            np.testing.assert_allclose([f["x"][0], f["y"][0]], [a.trajectory.x[0], a.trajectory.y[0]], atol=1e-3)
            assert body_pos[0, :, 2].min() > -0.01  # standing on, not in, the floor
        assert a.extra["executor"]["kind"] == "pedestrian" and a.extra["executor"]["lead_in_frames"] == lead
        assert a.extra["executor"]["physics"] == {"mjx": "mjx", "native": "mujoco"}[backend]
    d = out[0].to_dict()
    assert "body_pos" in d["actors"][0] and "frames" in d["actors"][0] and "trajectory" in d["actors"][0]


def test_retry_falls_picks_by_per_path_try_keys(monkeypatch):
    from chatdyn.pedestrian import executor

    def fake_rollout(policy, paths, key, devices=None, backend="auto", n_frames=None, min_batch=4, lead=0):
        keys = np.asarray(key)
        keys = np.asarray(jax.random.split(keys, len(paths))) if keys.shape == (2,) else keys
        fell = np.zeros((len(paths), n_frames or 64), bool)
        fell[:, 30] = keys[:, 1] % 2 == 0  # a key's own coin says whether its simulation falls
        fell[:, 50] = True  # and every one falls past the paths' 40 frames, which does not count
        return {"tag": keys[:, 1].astype(np.int64), "fell": fell}

    monkeypatch.setattr(executor, "rollout", fake_rollout)
    paths, key = [np.zeros((40, 2))] * 16, jax.random.PRNGKey(3)
    rec = fake_rollout(None, paths, key)
    out, kept = executor.retry_falls(None, paths, key, rec, retries=2)
    first = rec["fell"][:, :40].any(axis=1)
    tries = [np.asarray(jax.random.split(jax.random.fold_in(key, t), 16))[:, 1] for t in (1, 2)]
    for i in range(16):
        upright = [not first[i]] + [tries[t][i] % 2 == 1 for t in (0, 1)]
        want = upright.index(True) if any(upright) else 0
        assert kept[i] == want and out["tag"][i] == (rec["tag"][i] if want == 0 else tries[want - 1][i])
        assert out["fell"][i, :40].any() == (not any(upright))
    assert (kept == 1).any() and (kept == 2).any() and (first & (kept == 0)).any()  # every case occurs


@pytest.mark.skipif(not HAVE_DATA, reason="shared motion data not present")
def test_retry_falls_keeps_the_first_upright_try(tiny_policy):
    from chatdyn.pedestrian import executor

    policy, _ = tiny_policy
    t = np.arange(50)[:, None] / 30.0
    paths = [np.hstack([v * t, 0 * t]) for v in (0.0, 0.5, 1.0, 1.5, 2.0, 2.5)]
    key = jax.random.PRNGKey(3)
    rec = executor.rollout(policy, paths, key, backend="native")
    fell = rec["fell"][:, :50].any(axis=1)  # within the paths: past them is padding
    assert fell.any()  # an untrained policy falls: there is something to retry
    same, kept0 = executor.retry_falls(policy, paths, key, rec, retries=0, backend="native")
    assert same is rec and not kept0.any()
    out, kept = executor.retry_falls(policy, paths, key, rec, retries=2, backend="native")
    assert not kept[~fell].any()
    for k in rec:  # an upright first try is left alone
        np.testing.assert_array_equal(out[k][~fell], rec[k][~fell])
    # each fallen path's tries, one at a time: try t draws with split(fold_in(key, t), N)[i] whatever else fell
    for i in np.flatnonzero(fell):
        tries = [executor.rollout(policy, [paths[i]], np.asarray(jax.random.split(jax.random.fold_in(key, t),
                                                                                   len(paths)))[i:i + 1],
                                  backend="native", n_frames=rec["fell"].shape[1]) for t in (1, 2)]
        upright = [not r["fell"][0, :50].any() for r in tries]
        want = 1 + upright.index(True) if any(upright) else 0
        assert kept[i] == want
        ref = tries[want - 1] if want else {k: v[i:i + 1] for k, v in rec.items()}
        for k in rec:
            np.testing.assert_allclose(out[k][i], ref[k][0], atol=1e-5)
    with pytest.raises(ChatDynError, match="retries must be >= 0"):
        executor.retry_falls(policy, paths, key, rec, retries=-1, backend="native")
    with pytest.raises(ChatDynError, match="n_frames 32 must be a multiple of 64"):
        executor.rollout(policy, paths, key, backend="native", n_frames=32)
    with pytest.raises(ChatDynError, match="key must be one PRNG key or 6 of them"):
        executor.rollout(policy, paths, np.zeros((3, 2), np.uint32), backend="native")


def test_lead_in_runs_up_into_the_path_at_its_start_speed():
    from chatdyn.pedestrian import executor as ex

    t = np.arange(90, dtype=np.float64)[:, None] / 30.0
    heading = np.array([[0.6, 0.8]])
    for speed in (3.0, 1.2):
        path = np.array([2.0, -1.0]) + speed * t * heading
        run = ex.lead_in(path, 64)
        assert run.shape == (64, 2)
        steps = np.diff(np.concatenate([run, path[:1]]), axis=0)
        np.testing.assert_allclose(steps / np.linalg.norm(steps, axis=1, keepdims=True), np.repeat(heading, 64, 0),
                                   atol=1e-9)  # a straight line into the start, along the path's direction
        v = np.linalg.norm(steps, axis=1) * 30.0
        assert np.all(np.diff(v) >= -1e-9)  # speeding up, never slowing
        np.testing.assert_allclose(v[0], min(speed, ex.LEAD_IN_FROM))
        settle = int(ex.LEAD_IN_SETTLE_S * 30)
        np.testing.assert_allclose(v[-settle:], speed)  # at the path's own speed for the last 0.7 s
        if speed > ex.LEAD_IN_FROM:  # the ramp between is at LEAD_IN_ACCEL
            ramp = np.diff(v)[(v[:-1] > ex.LEAD_IN_FROM + 1e-6) & (v[1:] < speed - 1e-6)]
            assert len(ramp) and np.allclose(ramp * 30.0, ex.LEAD_IN_ACCEL)
    standing = np.repeat([[1.0, 2.0]], 40, 0)
    np.testing.assert_array_equal(ex.lead_in(standing, 64), np.repeat(standing[:1], 64, 0))


@pytest.mark.skipif(not HAVE_DATA, reason="shared motion data not present")
def test_rollout_cuts_its_run_up_and_keeps_its_falls(tiny_policy):
    from chatdyn.pedestrian import executor

    policy, _ = tiny_policy
    t = np.arange(50)[:, None] / 30.0
    paths = [np.hstack([v * t, 0 * t]) for v in (0.0, 1.0, 2.5, 3.0)]
    key = jax.random.PRNGKey(5)
    rec = executor.rollout(policy, paths, key, backend="native", lead=64)
    whole = executor.rollout(policy, [np.concatenate([executor.lead_in(p, 64), p]) for p in paths], key,
                             backend="native", n_frames=128, lead=0)  # the same simulation, run-up kept
    assert rec["fell"].shape == (4, 64)
    for k in ("qpos", "qvel", "xpos", "xquat"):
        np.testing.assert_array_equal(rec[k], whole[k][:, 64:])
    np.testing.assert_array_equal(rec["fell"][:, 1:], whole["fell"][:, 65:])
    np.testing.assert_array_equal(rec["fell"][:, 0], whole["fell"][:, :65].any(axis=1))
    assert rec["fell"][:, 0].any()  # an untrained policy falls in its run-up: that fall is kept, at frame 0
    with pytest.raises(ChatDynError, match="lead-in must be >= 0"):
        executor.rollout(policy, paths, key, backend="native", lead=-1)


@pytest.mark.skipif(not HAVE_DATA, reason="shared motion data not present")
def test_bench_retries_tiny(tiny_policy, tmp_path):
    import bench_retries

    _, weights = tiny_policy
    out = tmp_path / "retries.json"
    assert bench_retries.main(["--weights", str(weights), "--sizes", "4", "--seconds", "2", "--backend", "native",
                               "--out", str(out)]) == 0
    (row,) = json.loads(out.read_text())["rows"]
    assert row["paths"] == 4 and row["retry_tries"] == 2 * row["falls_first"] > 0  # an untrained policy falls
    assert row["falls_after"] == row["falls_first"] - row["upright_on_retry"] >= 0
    assert np.isfinite([row["E_f_first"], row["E_f_after"], row["rollout_warm_s"], row["retry_warm_s"]]).all()


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_DATA, reason="shared motion data not present")
def test_pedestrian_eval_tiny(tiny_policy, tmp_path):
    import pedestrian_eval

    _, weights = tiny_policy
    out = tmp_path / "ped"
    # no run-up: an untrained policy falls in one, leaving no upright frame to measure (and 64 frames keep the
    # compiled shape of the other MJX tests)
    assert pedestrian_eval.main(["--weights", str(weights), "--paths", "2", "--plan-paths", "3", "--seconds", "2",
                                 "--lead-in", "0", "--out", str(out)]) == 0
    res = json.loads(out.with_suffix(".json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    assert res["lead_in_frames"] == 0
    ours = res["methods"]["ours (PPO + AMP)"]
    assert res["methods"]["PPO without AMP"] is None
    for k in ("E_f", "E_path", "fall_rate"):
        assert np.isfinite(ours[k]), k
    for k in ("FID", "Div"):  # over upright windows only: undefined (null) when every path fell within one
        assert (ours[k] is None) == (ours["windows"] < 2), (k, ours["windows"])
    assert ours["E_f"] >= ours["E_path"] - 1e-9 and 0 <= ours["fall_rate"] <= 1
    assert ours["paths"] == 2 and ours["frames"] == 61
    assert res["reference"]["windows"] > 100 and res["reference"]["low_windows"] > 10
    assert 0 < res["reference"]["foot"]["contact_share"] < 1 and 0 <= ours["foot"]["contact_share"] <= 1
    md = out.with_suffix(".md").read_text()
    assert "foot sliding" in md and "| reference clips | 1." in md  # the clips' walks: 1-2 steps/s
    walk = res["reference"]["gait"][0]
    assert walk["windows"] > 10 and 1.0 < walk["cadence"] < 2.5 and 0.2 < walk["step_length"] < 1.0
    assert all(np.isfinite(v) for v in ours["FID_by_group"].values())
    assert sum(r["paths"] for r in ours["by_speed"]) == 2
    assert sum(r["falls"] for r in ours["by_speed"]) == round(2 * ours["fall_rate"])
    planned = ours["planner"]
    assert planned["paths"] == 3 and planned["frames"] == 61 and 0 <= planned["fall_rate"] <= 1
    assert planned["E_f"] >= planned["E_path"] - 1e-9
    md = out.with_suffix(".md").read_text()
    assert "| Method | E_f (m)" in md and "not trained" in md and "by their mean speed" in md
    assert "Where E_f comes from" in md and "| start 1-2 m/s |" in md and "Planner's pedestrian paths: 3" in md
    assert f"Control: ours (PPO + AMP): direct PD targets (`{weights}`)." in md
    lo, hi = ours["ci95"]["E_f"]
    assert lo <= ours["E_f"] + 1e-9 and ours["E_f"] <= hi + 1e-9 and "95 % intervals" in md
    # the executor's figures: fallen paths simulated again (executor.RETRIES times by default)
    again = ours["retried"]
    assert again["retries"] == 2 and again["first_falls"] == round(2 * ours["fall_rate"])
    assert again["fall_rate"] <= ours["fall_rate"] and again["upright_on_retry"] <= again["first_falls"]
    assert again["fall_rate"] == pytest.approx((again["first_falls"] - again["upright_on_retry"]) / 2)
    assert "retried" in planned and "The executor's figures" in md


def test_track_split_on_a_trailing_walker():
    import pedestrian_eval as pe

    T = 300
    t = np.arange(T) / pe.FPS
    path = np.stack([1.2 * t, np.zeros(T)], -1)  # 1.2 m/s along x
    root = path + np.array([-0.24, 0.1])  # 0.2 s behind, 0.1 m to the side
    along = pe.along_track(root, path)
    np.testing.assert_allclose(along[6:], -0.24, atol=1e-9)
    np.testing.assert_allclose(along[:6], -np.arange(6) * 0.04, atol=1e-9)  # no path behind its start
    ef, ep = np.linalg.norm(root - path, axis=-1)[None], pe.path_distance(root, path)[None]
    bins = pe.track_split(root[None], path[None], np.ones((1, T), bool), ef, ep)
    walk = bins[pe.TRACK_BINS.index(1.0)]
    assert walk["frames"] == T and walk["lag_s"] == pytest.approx(0.2, abs=0.01)
    assert walk["cross_m"] == pytest.approx(0.1, abs=0.01)
    assert walk["E_f"] == pytest.approx(np.hypot(0.24, 0.1), abs=1e-6)
    assert all(b["frames"] == 0 for b in bins if b is not walk)
    # out and back along the same line: within the window the walker is matched to its own pass, not the other one
    back = np.concatenate([path[:150], path[149::-1]])
    lead = back[np.minimum(np.arange(T) + 6, T - 1)]  # 0.2 s ahead of the timed point
    a = pe.along_track(lead, back, window=30)
    assert np.all(a[170:290] > 0.2)
    # only upright frames count
    ok = np.zeros((1, T), bool)
    ok[0, :30] = True
    assert sum(b["frames"] for b in pe.track_split(root[None], path[None], ok, ef, ep)) == 30


def test_realism_windows_end_before_a_fall():
    import pedestrian_eval as pe

    t = np.arange(90)[:, None, None] / 30.0
    walking = np.broadcast_to(np.concatenate([1.2 * t, 0 * t, 0.9 + 0 * t], -1), (90, 15, 3)).copy()
    lying = np.zeros((90, 15, 3))
    upright = np.ones((3, 90), bool)
    upright[1, 40:] = False  # falls at frame 40
    upright[2, :] = False  # fell in its run-up: frame 0 already
    feats = pe.upright_features(np.stack([walking, walking, lying]), upright)
    want = len(pe.windows(walking)) + len(pe.windows(walking[:40]))
    assert feats.shape == (want, 45) and want > len(pe.windows(walking))
    np.testing.assert_allclose(feats[:, :15], 0.5 * 1.2 ** 2, rtol=1e-6)  # every window is of the walk
    assert pe.upright_features(lying[None], upright[2:]).shape == (0, 45)
    assert np.isnan(pe.realism(np.zeros((0, 45)), feats)["FID"])  # no upright window: undefined


def test_eval_metrics_on_known_inputs():
    import pedestrian_eval as pe

    path = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    pts = np.array([[0.5, 0.3], [2.5, 0.0], [1.0, -0.2]])
    np.testing.assert_allclose(pe.path_distance(pts, path), [0.3, 0.5, 0.2])
    rng = np.random.default_rng(0)
    a = rng.normal(size=(500, 3))
    assert pe.frechet_distance(a, a) < 1e-6
    assert abs(pe.frechet_distance(a, a + np.array([2.0, 0, 0])) - 4.0) < 1e-6
    # a window moving at 1 m/s along x: horizontal KE 0.5 per unit mass, no vertical KE, no acceleration
    w = np.zeros((30, 15, 3))
    w[:, :, 0] = np.arange(30)[:, None] / 30.0
    f = pe.kinetic_features(w)
    np.testing.assert_allclose(f[:15], 0.5, atol=1e-9)
    np.testing.assert_allclose(f[15:], 0.0, atol=1e-9)
    p1 = pe.heldout_paths(3, 2.0, seed=5)
    assert p1.shape == (3, 61, 2) and np.array_equal(p1, pe.heldout_paths(3, 2.0, seed=5))
    low = pe.heldout_paths(8, 4.0, seed=5, max_speed=1.0)
    assert (np.linalg.norm(np.diff(low, axis=1), axis=-1) * 30).max() <= 1.0 + 1e-6
    # by_speed: a path at 0.6 m/s and two at 1.8 m/s (one fell), bins by mean speed
    t = np.arange(31)[:, None] / 30.0
    paths = np.stack([np.hstack([0.6 * t, 0 * t]), np.hstack([1.8 * t, 0 * t]), np.hstack([0 * t, 1.8 * t])])
    rows = pe.by_speed(paths, np.array([[0.1] * 31, [0.2] * 31, [0.4] * 31]), np.array([False, True, False]))
    assert [(r["lo"], r["paths"], r["falls"]) for r in rows] == [(0.0, 1, 0), (1.0, 0, 0), (1.5, 2, 1), (2.0, 0, 0),
                                                                 (2.5, 0, 0)]
    assert rows[0]["E_f"] == pytest.approx(0.1) and rows[2]["E_f"] == pytest.approx(0.3) and rows[1]["E_f"] is None
    # error_budget on 4 s paths: two start at 0.6 m/s (one fell), one at 2.4 m/s and lags 0.5 m for its first 3 s
    t = np.arange(121)[:, None] / 30.0
    paths = np.stack([np.hstack([0.6 * t, 0 * t]), np.hstack([0.6 * t, 0 * t]), np.hstack([2.4 * t, 0 * t])])
    ef = np.full((3, 121), 0.1)
    ef[1] = 2.0
    ef[2, :90] = 0.5
    b = pe.error_budget(paths, ef, np.array([False, True, False]))
    total = 0.1 * 121 + 2.0 * 121 + 0.5 * 90 + 0.1 * 31
    assert b["fallen_share"] == pytest.approx(2.0 * 121 / total) and b["fast_start_share"] == pytest.approx(45 / total)
    assert b["E_f_upright_after_start"] == pytest.approx(0.1) and b["start_s"] == pytest.approx(3.0)
    slow, _, fast, top = b["by_start_speed"]
    assert (slow["paths"], slow["falls"], fast["paths"], fast["falls"], top["paths"]) == (2, 1, 1, 0, 0)
    assert slow["E_f_start"] == pytest.approx(0.1) and fast["E_f_start"] == pytest.approx(0.5)
    assert fast["E_f_after"] == pytest.approx(0.1) and top["E_f_start"] is None


def test_gait_and_feature_groups_on_known_motion():
    import pedestrian_eval as pe
    from chatdyn.pedestrian import humanoid as H

    rf, lf = H.BODY_NAMES.index("right_foot"), H.BODY_NAMES.index("left_foot")
    t = np.arange(pe.GAIT_WINDOW) / pe.FPS
    walk = np.zeros((1, len(t), 15, 3))
    walk[0, :, :, 0] = 1.0 * t[:, None]  # 1 m/s along x
    gap = 0.4 * np.sin(2 * np.pi * t + 0.3)  # the feet swap 6 times in the 3 s window: 2 steps/s
    walk[0, :, rf, 0] += gap / 2
    walk[0, :, lf, 0] -= gap / 2
    rows = pe.gait_samples(walk)
    np.testing.assert_allclose(rows, [[1.0, 2.0]], rtol=1e-6)
    shuffle = walk.copy()  # foot jitter inside the hysteresis band is no step
    shuffle[0, :, rf, 0] = t + 0.01 * np.sin(2 * np.pi * 6 * t)
    shuffle[0, :, lf, 0] = t
    assert pe.gait_samples(shuffle)[0, 1] == 0.0
    standing = np.zeros_like(walk)
    assert pe.gait_samples(standing).shape == (0, 2)  # below GAIT_MIN_SPEED: no gait to count
    ok = np.ones((1, len(t)), bool)
    ok[0, -1] = False  # a window with a frame after a fall is left out
    assert pe.gait_samples(walk, ok).shape == (0, 2)
    summary = pe.gait_summary(rows)
    assert summary[1]["windows"] == 1 and summary[1]["cadence"] == pytest.approx(2.0)
    assert summary[1]["step_length"] == pytest.approx(0.5) and summary[0]["cadence"] is None
    slid = pe.gait_summary(np.array([[1.2, 2.0], [1.2, 0.0]]))[1]  # a window sliding without a step
    assert slid["cadence"] == pytest.approx(1.0) and slid["step_length"] == pytest.approx(0.6)
    rng = np.random.default_rng(0)
    ref = rng.normal(size=(400, 45))
    moved = ref.copy()
    moved[:, 30:] += 1.0  # only the acceleration features differ
    g = pe.realism_by_group(moved, ref)
    assert g["kinetic_h"] < 1e-6 and g["kinetic_v"] < 1e-6 and g["acceleration"] == pytest.approx(15.0, rel=0.05)


def test_intervals_cover_the_mean_and_widen_with_fewer_paths():
    import pedestrian_eval as pe

    rng = np.random.default_rng(3)
    ef = rng.gamma(2.0, 0.05, size=1024)  # per-path E_f, mean 0.1
    fell = np.zeros(1024, bool)
    fell[:16] = True  # 1.6 %
    ci = pe.intervals(ef, fell)
    lo, hi = ci["E_f"]
    assert lo < ef.mean() < hi and hi - lo < 0.02
    # Wilson's interval for 16 of 1024: about 0.99-2.5 %, so a 2 % target sits inside it
    f0, f1 = ci["fall_rate"]
    assert 0.008 < f0 < 0.0125 and 0.022 < f1 < 0.028
    small = pe.intervals(ef[::16], fell[::16])  # 64 paths, 1 fall: the same rate, wider intervals
    assert small["E_f"][1] - small["E_f"][0] > hi - lo and small["fall_rate"][1] - small["fall_rate"][0] > f1 - f0
    # no falls: the lower bound is 0, the upper one not
    none = pe.intervals(ef, np.zeros(1024, bool))["fall_rate"]
    assert none[0] == pytest.approx(0.0, abs=1e-12) and 0 < none[1] < 0.005
    assert pe.intervals(ef[:1], fell[:1])["E_f"] is None  # one path: nothing to resample


def test_posture_reads_a_turned_pelvis_and_the_shoulders():
    import pedestrian_eval as pe
    from chatdyn.pedestrian import humanoid as H

    T = 40
    q = np.zeros((1, T, 7 + H.NUM_JOINTS))
    q[0, :, 0] = 2.2 * np.arange(T) / pe.FPS  # 2.2 m/s along +x
    yaw = np.radians(20.0)  # the pelvis turned 20 degrees left (counter-clockwise) of where it goes
    q[0, :, 3], q[0, :, 6] = np.cos(yaw / 2), np.sin(yaw / 2)
    q[0, :, 7 + H.JOINT_NAMES.index("right_shoulder_x")] = np.radians(-50.0)
    q[0, :, 7 + H.JOINT_NAMES.index("left_shoulder_x")] = np.radians(40.0)
    rows = pe.posture_samples(q)
    assert len(rows) == T - 2 * pe.POSTURE_HALF  # frames near the ends have no centred travel direction
    np.testing.assert_allclose(rows[0], [2.2, -20.0, -2.2 * np.sin(yaw), -50.0, 40.0], rtol=1e-6, atol=1e-9)
    b = pe.posture_summary(rows)
    fast = b[pe.POSTURE_BINS.index(2.0)]
    assert fast["frames"] == len(rows) and fast["offset_deg"] == pytest.approx(-20.0)
    assert fast["abs_offset_deg"] == pytest.approx(20.0) and b[0]["frames"] == 0 and b[0]["offset_deg"] is None
    mirrored = q.copy()  # the mirror gait: turned right, arms swapped
    mirrored[0, :, 6] *= -1
    mirrored[0, :, 7 + H.JOINT_NAMES.index("right_shoulder_x")] = np.radians(-40.0)
    mirrored[0, :, 7 + H.JOINT_NAMES.index("left_shoulder_x")] = np.radians(50.0)
    both = pe.posture_summary(np.concatenate([rows, pe.posture_samples(mirrored)]))[pe.POSTURE_BINS.index(2.0)]
    assert both["offset_deg"] == pytest.approx(0.0, abs=1e-6) and both["lateral_m_s"] == pytest.approx(0.0, abs=1e-9)
    assert both["abs_offset_deg"] == pytest.approx(20.0) and both["shoulder_x_right_deg"] == pytest.approx(-45.0)
    ok = np.ones((1, T), bool)
    ok[0, 20:] = False  # frames after a fall are left out
    assert len(pe.posture_samples(q, ok)) == 20 - pe.POSTURE_HALF
    assert pe.posture_samples(np.zeros((1, T, q.shape[-1]))).shape == (0, 5)  # standing: no travel direction


def test_foot_contact_on_known_motion():
    import pedestrian_eval as pe
    from chatdyn.pedestrian import humanoid as H

    ids, local = pe.sole_corners()
    sole = -local[0, :, 2].min()  # foot origin height above its sole when flat
    T = 4
    xpos = np.zeros((1, T, 15, 3))
    xquat = np.zeros((1, T, 15, 4))
    xquat[..., 0] = 1.0
    r, lft = H.BODY_NAMES.index("right_foot"), H.BODY_NAMES.index("left_foot")
    xpos[0, :, r, 2] = sole - 0.003  # flat, 3 mm into the floor, sliding 0.01 m a frame along x
    xpos[0, :, r, 0] = 0.01 * np.arange(T)
    xpos[0, :, lft, 2] = 0.2  # swinging
    ok = np.ones((1, T), bool)
    f = pe.foot_contact_summary([pe.foot_contact_samples(xpos, xquat, ok)])
    assert ids == [r, lft]
    assert f["contact_share"] == 0.5
    np.testing.assert_allclose(f["foot_slide"], 0.01 * pe.FPS, rtol=1e-9)
    np.testing.assert_allclose([f["penetration_mm"], f["penetration_p99_mm"]], 3.0, rtol=1e-6)
    ok[0, 2:] = False  # frames after a fall do not count
    f2 = pe.foot_contact_summary([pe.foot_contact_samples(xpos, xquat, ok)])
    assert f2["contact_share"] == 0.5 and np.isfinite(f2["foot_slide"])
    # rolled 90 degrees about x: the sole box stands on its side, its lowest edge 0.045 m (half width) below the origin
    xquat[0, :, r] = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0]
    xpos[0, :, r, 2] = 0.045 - 0.001
    f3 = pe.foot_contact_summary([pe.foot_contact_samples(xpos, xquat, np.ones((1, T), bool))])
    np.testing.assert_allclose(f3["penetration_mm"], 1.0, rtol=1e-6)


def test_extend_path_walks_on_at_the_end_velocity_and_holds_a_stop():
    from chatdyn.pedestrian.executor import END_VELOCITY_FRAMES, extend_path

    t = np.arange(31, dtype=np.float32)[:, None]
    walking = np.concatenate([t * 0.05, t * 0.0], axis=1)  # 1.5 m/s along x at 30 Hz
    out = extend_path(walking, 40)
    assert out.shape == (40, 2) and out.dtype == np.float32 and np.array_equal(out[:31], walking)
    np.testing.assert_allclose(out[31:, 0], 0.05 * np.arange(31, 40), atol=1e-5)  # on at 1.5 m/s, straight
    np.testing.assert_allclose(out[31:, 1], 0.0)
    stopped = np.concatenate([walking[:20], np.repeat(walking[19:20], 11, 0)])  # stands for its last 11 frames
    assert END_VELOCITY_FRAMES < 11
    np.testing.assert_allclose(extend_path(stopped, 40)[31:], np.repeat(stopped[-1:], 9, 0))
    assert extend_path(walking, 31) is walking and extend_path(walking, 10) is walking  # long enough: untouched
    two = np.array([[0.0, 0.0], [0.0, 0.1]], np.float32)  # shorter than the velocity window: its one step
    np.testing.assert_allclose(extend_path(two, 4)[2:], [[0.0, 0.2], [0.0, 0.3]], atol=1e-6)


def test_disc_probe_arm_mask_covers_exactly_the_arms_features():
    import pedestrian_disc_probe as probe

    from chatdyn.pedestrian import features as Fe
    from chatdyn.pedestrian import humanoid as H
    from chatdyn.pedestrian.motion.format import forward_kinematics

    mask = probe.arm_feature_mask()
    assert mask.shape == (Fe.AMP_FEATURE_SIZE,) and mask.sum() == 8 + 6  # 4 hinges per arm, 2 hands' positions
    qpos = np.zeros((2, 35))
    qpos[:, 2], qpos[:, 3] = 0.95, 1.0
    qpos[1, 7 + H.JOINT_NAMES.index("left_elbow")] = -0.8  # bend one elbow: only arm features move
    xpos, _ = forward_kinematics(qpos)
    f = np.stack([np.asarray(Fe.amp_features(q, np.zeros(34), x)) for q, x in zip(qpos, xpos)])
    moved = np.abs(f[1] - f[0]) > 1e-6
    assert moved.any() and not (moved & ~mask).any()


def test_fall_contexts_name_what_the_path_asked_before_each_fall():
    import pedestrian_eval as pe

    T = 300
    t = np.arange(T) / pe.FPS

    def along_x(speed):  # (T,) m/s -> (T, 2) path
        return np.stack([np.concatenate([[0.0], np.cumsum(speed[1:]) / pe.FPS]), np.zeros(T)], -1)

    walk = along_x(np.full(T, 1.2))
    brake = along_x(np.where(t < 6.5, 2.0, np.maximum(2.0 - 3.0 * (t - 6.5), 0.0)))  # 3 m/s^2 to a stop
    run = along_x(np.full(T, 2.6))
    ang = np.where(t < 6.5, 0.0, np.radians(120.0) * (t - 6.5))  # 120 deg/s at 1 m/s
    turn = np.stack([np.concatenate([[0.0], np.cumsum(np.cos(ang[1:]))]), np.concatenate([[0.0], np.cumsum(np.sin(ang[1:]))])], -1) / pe.FPS
    paths = np.stack([walk, brake, run, turn, walk, walk])
    fell = np.zeros((6, T), bool)
    for i, f in enumerate([240, 210, 240, 210, 45, -1]):  # the last path does not fall
        if f >= 0:
            fell[i, f:] = True
    c = pe.fall_contexts(paths, fell)
    assert [r["context"] for r in c["falls"]] == ["walking", "speed change", "fast", "turn", "start"]
    assert [r["path"] for r in c["falls"]] == [0, 1, 2, 3, 4] and c["falls"][1]["frame"] == 210
    assert c["counts"] == {"start": 1, "speed change": 1, "turn": 1, "fast": 1, "walking": 1}
    assert c["falls"][1]["accel"] == pytest.approx(3.0, rel=1e-6) and c["falls"][3]["turn_deg_s"] == pytest.approx(120.0, rel=1e-3)
    assert c["falls"][0]["speed"] == pytest.approx(1.2) and c["falls_not_listed"] == 0
    many = pe.fall_contexts(np.repeat(walk[None], pe.FALL_ROWS + 3, 0), np.ones((pe.FALL_ROWS + 3, T), bool))
    assert many["counts"]["start"] == pe.FALL_ROWS + 3 and len(many["falls"]) == pe.FALL_ROWS
    assert many["falls_not_listed"] == 3  # a fall at frame 0 is a start, and none goes uncounted
