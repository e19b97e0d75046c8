"""Data parallelism (chatdyn.parallel): one code path for 1 and N devices.

The pytest process has one CPU device, so the multi-device checks run in subprocesses with 4
forced host devices (XLA_FLAGS=--xla_force_host_platform_device_count=4); each subprocess prints
one JSON line of measurements that the tests assert on.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from chatdyn import parallel as par
from chatdyn.map import data_dir

ROOT = Path(__file__).resolve().parents[1]
HAVE_MOTIONS = (data_dir() / "motions").exists()


def run_forced(script: str, devices: int = 4, timeout: int = 2400) -> dict:
    # keeps the suite's XLA flags (conftest.py) and adds the forced device count
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}".strip()
    env = {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _loss(w, x, y):
    return jnp.mean((jnp.tanh(x @ w["a"]) + w["b"] - y) ** 2)


def test_helpers_on_one_device():
    mesh = par.make_mesh()
    assert par.size(mesh) == len(jax.devices()) == 1
    x = jax.random.normal(jax.random.PRNGKey(0), (12, 3))
    y = jax.random.normal(jax.random.PRNGKey(1), (12, 2))
    w = {"a": jax.random.normal(jax.random.PRNGKey(2), (3, 2)), "b": jnp.ones(2)}
    step = par.data_parallel(lambda w, x, y: par.pmean(jax.grad(_loss)(w, x, y)), mesh,
                             (par.P(), par.P(par.DATA), par.P(par.DATA)), par.P())
    g = jax.jit(step)(par.replicate(w, mesh), par.shard(x, mesh), par.shard(y, mesh))
    ref = jax.grad(_loss)(w, x, y)
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(ref)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    padded = par.pad_batch({"x": np.arange(5.0)}, par.padded_size(5, 4, minimum=4))
    assert padded["x"].tolist() == [0, 1, 2, 3, 4, 0, 0, 0]
    with pytest.raises(par.DeviceCountError, match="asked for 3 devices, 1 are visible"):
        par.devices(3)
    with pytest.raises(par.DeviceCountError, match=r"num_envs \(6\) must be a multiple of the device count \(4\)"):
        par.check_divisible("num_envs", 6, par.make_mesh(jax.devices() * 4))
    assert not par.init_distributed(False)  # only when asked


_FOUR_DEVICES = r"""
import dataclasses, json, sys
import jax, jax.numpy as jnp, numpy as np
sys.path.insert(0, "tests")
from chatdyn import parallel as par
from chatdyn.rl import normalize
from chatdyn.vehicle import executor as X, td3
from test_vehicle_executor import plan

out = {"devices": len(jax.devices())}
mesh = par.make_mesh()

def loss(w, x, y):
    return jnp.mean((jnp.tanh(x @ w["a"]) + w["b"] - y) ** 2)

# data-parallel gradient and statistics vs the full batch
x = jax.random.normal(jax.random.PRNGKey(0), (16, 3)); y = jax.random.normal(jax.random.PRNGKey(1), (16, 2))
w = {"a": jax.random.normal(jax.random.PRNGKey(2), (3, 2)), "b": jnp.ones(2)}
def local(w, x, y):
    return par.pmean(jax.grad(loss)(w, x, y)), par.update_stats(normalize.init(3), x), jnp.sum(x)[None]
g, st, parts = jax.jit(par.data_parallel(local, mesh, (par.P(), par.P(par.DATA), par.P(par.DATA)),
                                         (par.P(), par.P(), par.P(par.DATA))))(*[par.shard(a, mesh) if i else par.replicate(a, mesh) for i, a in enumerate((w, x, y))])
ref = jax.grad(loss)(w, x, y); full = normalize.update(normalize.init(3), x)
out["grad_err"] = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(ref)))
out["grad_scale"] = max(float(jnp.max(jnp.abs(a))) for a in jax.tree.leaves(ref))
out["stats_err"] = max(float(jnp.max(jnp.abs(st.mean - full.mean))), float(jnp.max(jnp.abs(st.var - full.var))))
out["shard_sums"] = np.asarray(parts).tolist()

# tiny TD3: two chunks on 4 devices
cfg = dataclasses.replace(td3.CONFIGS["tiny"], iterations=20)
params, res = td3.make_train(cfg, log=lambda *_: None)(jax.random.PRNGKey(0))
ts = res["state"]
def same_everywhere(tree):
    return all(all(np.array_equal(np.asarray(s.data), np.asarray(a.addressable_shards[0].data)) for s in a.addressable_shards)
               and len(a.addressable_shards) == 4 for a in jax.tree.leaves(tree))
out["td3_losses"] = [[m["critic_loss"], m["actor_loss"]] for m in res["history"]]
out["td3_replicated"] = same_everywhere((ts.actor, ts.critic, ts.target_actor, ts.critic_opt, ts.stats))
out["td3_env_spec"] = str(ts.env.obs.sharding.spec)
out["td3_stats_count"] = float(ts.stats.count)
out["td3_buffer_size"] = int(ts.buffer.size)
init, _, _ = td3.make_fns(cfg, mesh=1)
p0 = jax.jit(init)(jax.random.PRNGKey(0), td3.make_pool(cfg)).actor
out["td3_moved"] = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) for a, b in zip(jax.tree.leaves(p0), jax.tree.leaves(params["actor"])))
try:
    td3.make_train(dataclasses.replace(cfg, num_envs=6), log=lambda *_: None)
    out["bad_envs"] = None
except par.DeviceCountError as e:
    out["bad_envs"] = str(e)

# vehicle executor: 3 plans (6 vehicles) on 1 and on 4 devices
meta = {"config": dataclasses.asdict(cfg)}
plans = [plan(), plan(71, 12.0), plan(41, 5.0)]
one = X.track_plans(plans, params, "td3", meta, devices=1)
four = X.track_plans(plans, params, "td3", meta, devices=4)
out["track_diff"] = max(float(np.max(np.abs(np.array(a.frames[k]) - np.array(b.frames[k]))))
                        for p, q in zip(one, four) for a, b in zip(p.actors, q.actors) if a.frames for k in a.frames)
out["tracked"] = sum(a.frames is not None for p in four for a in p.actors)
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def four_devices():
    return run_forced(_FOUR_DEVICES)


@pytest.mark.slow
def test_gradients_and_statistics_match_the_full_batch(four_devices):
    r = four_devices
    assert r["devices"] == 4
    assert r["grad_err"] < 1e-6 * max(1.0, r["grad_scale"])
    assert r["stats_err"] < 1e-5
    assert len(set(r["shard_sums"])) == 4  # each device really saw a different shard


@pytest.mark.slow
def test_td3_trains_data_parallel_with_identical_replicas(four_devices):
    r = four_devices
    assert len(r["td3_losses"]) == 2 and np.isfinite(r["td3_losses"]).all()
    assert r["td3_losses"][-1][0] > 0  # learning happened after the warm-up
    assert r["td3_moved"] > 0
    assert r["td3_replicated"]  # parameters, optimizer state and statistics identical on every device
    assert r["td3_env_spec"] == "P('data',)"
    assert r["td3_stats_count"] == 20 * 8  # every device's observations merged
    assert r["td3_buffer_size"] == 20 * 8
    assert r["bad_envs"] == ("num_envs (6) must be a multiple of the device count (4); "
                             "use a multiple of 4 or --devices with a divisor of 6")


@pytest.mark.slow
def test_track_plans_on_four_devices_equals_one(four_devices):
    assert four_devices["tracked"] == 6
    assert four_devices["track_diff"] <= 2e-4  # frames are rounded to 1e-4


def test_cli_rejects_more_devices_than_visible():
    sys.path.insert(0, str(ROOT / "train"))
    import train_vehicle

    with pytest.raises(SystemExit, match=r"--devices: asked for 2 devices, 1 are visible"):
        train_vehicle.main(["--config", "tiny", "--devices", "2", "--iterations", "10"])


_PPO_FOUR = r"""
import json, jax, numpy as np
from chatdyn.pedestrian import ppo
from chatdyn import parallel as par
out = {}
trainer = ppo.make_train(ppo.TINY)  # 4 envs: one per device
learner, hist = trainer.train(jax.random.PRNGKey(0), iterations=2)
leaves = jax.tree.leaves(learner)
out["replicated"] = all(len(a.addressable_shards) == 4 and all(np.array_equal(np.asarray(s.data), np.asarray(a.addressable_shards[0].data))
                         for s in a.addressable_shards) for a in leaves)
out["losses"] = [[m[k] for k in ppo.LOSS_KEYS] for m in hist]
out["count"] = float(learner.obs_stats.count)
init = trainer.init(jax.random.PRNGKey(0))
out["moved"] = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) for a, b in zip(jax.tree.leaves(init.policy), jax.tree.leaves(learner.policy)))
try:
    ppo.make_train(ppo.TINY, devices=3)
    out["bad"] = None
except par.DeviceCountError as e:
    out["bad"] = str(e)
print(json.dumps(out))
"""


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_MOTIONS, reason="shared motion data not present")
def test_tiny_ppo_amp_trains_on_four_devices():
    r = run_forced(_PPO_FOUR)
    assert len(r["losses"]) == 2 and np.isfinite(r["losses"]).all()
    assert r["replicated"]  # the whole Learner (params, Adam moments, statistics, key) identical everywhere
    assert r["moved"] > 0
    assert r["count"] == 4 * 4 * 2  # envs x rollout x iterations, from every device
    assert r["bad"].startswith("num_envs (4) must be a multiple of the device count (3)")
