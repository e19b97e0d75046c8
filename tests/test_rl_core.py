"""rl/: MLP shapes, running statistics against numpy, checkpoint round trip and resume."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from chatdyn.rl import checkpoint, networks, normalize


def test_mlp_shapes_and_head_scale():
    net = networks.make_mlp((32, 16), 5, act="elu", out_scale=0.01)
    params = net.init(jax.random.PRNGKey(0), jnp.zeros((3, 7)))
    out = net.apply(params, jnp.ones((3, 7)))
    assert out.shape == (3, 5)
    assert networks.param_count(params) == 7 * 32 + 32 + 32 * 16 + 16 + 16 * 5 + 5
    assert float(jnp.abs(out).max()) < 0.1  # small head init keeps outputs near zero
    with pytest.raises(ValueError, match="unknown activation"):
        networks.make_mlp((4,), 1, act="nope")


def test_running_stats_match_numpy_over_batches():
    rng = np.random.default_rng(0)
    data = rng.normal(3.0, 2.0, size=(1000, 4)).astype(np.float32)
    stats = normalize.init(4)
    for chunk in np.array_split(data, 7):
        stats = normalize.update(stats, jnp.asarray(chunk))
    np.testing.assert_allclose(stats.mean, data.mean(0), rtol=1e-4)
    np.testing.assert_allclose(stats.var, data.var(0), rtol=1e-3)
    z = normalize.normalize(stats, jnp.asarray(data))
    np.testing.assert_allclose(np.asarray(z).mean(0), 0.0, atol=1e-3)
    np.testing.assert_allclose(normalize.denormalize(stats, z), data, rtol=1e-3, atol=1e-3)


def test_running_stats_mask_ignores_samples():
    stats = normalize.update(normalize.init(2), jnp.array([[1.0, 1.0], [100.0, 100.0]]), mask=jnp.array([1.0, 0.0]))
    assert float(stats.count) == 1.0
    np.testing.assert_allclose(stats.mean, [1.0, 1.0])


def test_checkpoint_roundtrip_resume_and_keep(tmp_path):
    net = networks.make_mlp((8,), 2)
    params = net.init(jax.random.PRNGKey(1), jnp.zeros((1, 3)))
    opt = optax.adam(1e-3)
    opt_state = opt.init(params)
    stats = normalize.update(normalize.init(3), jnp.ones((5, 3)))
    state = {"params": params, "opt": opt_state, "stats": stats}
    for step in (10, 20, 30, 40):
        checkpoint.save(tmp_path, step, state, config={"lr": 1e-3, "hidden": (8,)}, keep=2)
    assert checkpoint.list_steps(tmp_path) == [30, 40]
    template = {"params": net.init(jax.random.PRNGKey(9), jnp.zeros((1, 3))), "opt": opt_state,
                "stats": normalize.init(3)}
    got, step, config, _ = checkpoint.restore(tmp_path, template)
    assert step == 40 and config == {"lr": 1e-3, "hidden": [8]}
    for a, b in zip(jax.tree_util.tree_leaves(state), jax.tree_util.tree_leaves(got)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert isinstance(got["stats"], normalize.RunningStats)
    assert not list(tmp_path.glob(".tmp_*"))


def test_checkpoint_errors(tmp_path):
    with pytest.raises(checkpoint.CheckpointError, match="no checkpoint"):
        checkpoint.restore(tmp_path, {"a": jnp.zeros(2)})
    checkpoint.save(tmp_path, 1, {"a": jnp.zeros(2)})
    with pytest.raises(checkpoint.CheckpointError, match="shape"):
        checkpoint.restore(tmp_path, {"a": jnp.zeros(3)})
    (tmp_path / "ckpt_000000002.msgpack").write_bytes(b"garbage")
    with pytest.raises(checkpoint.CheckpointError, match="cannot read"):
        checkpoint.restore(tmp_path, {"a": jnp.zeros(2)})


def test_weight_file_roundtrip(tmp_path):
    net = networks.make_mlp((4,), 1)
    params = net.init(jax.random.PRNGKey(0), jnp.zeros((1, 2)))
    path = checkpoint.save_params(tmp_path / "w.msgpack", params, meta={"command": "train x"})
    got, meta = checkpoint.load_params(path, template=params)
    assert meta["command"] == "train x"
    np.testing.assert_array_equal(got["params"]["Dense_0"]["kernel"], params["params"]["Dense_0"]["kernel"])


def test_checkpoint_compact_stores_moments_in_bfloat16(tmp_path):
    net = networks.make_mlp((64,), 4)
    params = net.init(jax.random.PRNGKey(2), jnp.zeros((1, 32)))
    opt = optax.adam(1e-3)
    grads = jax.tree_util.tree_map(lambda p: 1e-4 * jnp.ones_like(p), params)  # nu ~ 1e-11: below float16
    _, opt_state = opt.update(grads, opt.init(params), params)
    state = {"params": params, "opt": opt_state}
    full = checkpoint.save(tmp_path / "full", 1, state)
    small = checkpoint.save(tmp_path / "small", 1, state, compact=lambda k: k.startswith("['opt']"))
    n_opt = networks.param_count(params) * 2
    assert full.stat().st_size - small.stat().st_size > 0.9 * 2 * n_opt  # 2 bytes saved per moment entry
    got, step, _, _ = checkpoint.restore(tmp_path / "small", state)
    assert step == 1
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(got["params"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # parameters exact
    nu, nu_got = opt_state[0].nu, got["opt"][0].nu
    for a, b in zip(jax.tree_util.tree_leaves(nu), jax.tree_util.tree_leaves(nu_got)):
        assert np.asarray(b).dtype == np.float32 and np.all(np.asarray(b) > 0)
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-2)


def test_read_header_tells_checkpoints_from_weight_files(tmp_path):
    state = {"w": jnp.ones((2, 3))}
    checkpoint.save(tmp_path / "ck", 7, state, config={"lr": 0.1}, extra={"obs_size": 5})
    ck = checkpoint.read_header(tmp_path / "ck" / "ckpt_000000007.msgpack")
    assert ck["checkpoint"] and ck["config"]["lr"] == 0.1 and ck["extra"] == {"obs_size": 5}
    w = checkpoint.save_params(tmp_path / "w.msgpack", state, meta={"format": "x"})
    assert checkpoint.read_header(w) == {"checkpoint": False, "config": {}, "meta": {"format": "x"}, "extra": {}}
    with pytest.raises(checkpoint.CheckpointError, match="no such policy file"):
        checkpoint.read_header(tmp_path / "none.msgpack", "policy file")
    (tmp_path / "junk.msgpack").write_bytes(b"\xc1 not msgpack")
    with pytest.raises(checkpoint.CheckpointError, match="junk.msgpack: not a msgpack policy file"):
        checkpoint.read_header(tmp_path / "junk.msgpack", "policy file")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class _Averaged:
    params: dict
    avg: dict | None = None


def test_restore_across_a_switched_optional_field(tmp_path):
    """A state's optional field (a weight average a run keeps or not) survives being switched between calls."""
    on = _Averaged({"w": jnp.arange(3.0)}, {"w": jnp.full(3, 7.0)})
    off = _Averaged({"w": jnp.zeros(3)})
    optional = ("avg", lambda s: s.params)
    checkpoint.save(tmp_path / "off", 1, _Averaged({"w": jnp.arange(3.0) + 1}))
    got, _, _, _ = checkpoint.restore(tmp_path / "off", on, optional=optional)  # switched on: starts at the weights
    np.testing.assert_array_equal(np.asarray(got.avg["w"]), [1.0, 2.0, 3.0])
    checkpoint.save(tmp_path / "on", 1, on)
    got, _, _, _ = checkpoint.restore(tmp_path / "on", off, optional=optional)  # switched off: dropped
    assert got.avg is None
    np.testing.assert_array_equal(np.asarray(got.params["w"]), [0.0, 1.0, 2.0])
    got, _, _, _ = checkpoint.restore(tmp_path / "on", _Averaged({"w": jnp.zeros(3)}, {"w": jnp.zeros(3)}),
                                      optional=optional)
    np.testing.assert_array_equal(np.asarray(got.avg["w"]), [7.0, 7.0, 7.0])  # kept as stored
    with pytest.raises(checkpoint.CheckpointError, match="shape"):  # any other mismatch is still refused
        checkpoint.restore(tmp_path / "on", _Averaged({"w": jnp.zeros(4)}), optional=optional)
    with pytest.raises(checkpoint.CheckpointError, match="arrays"):  # and without `optional`, so is this one
        checkpoint.restore(tmp_path / "off", on)
