"""Running mean/variance of observations (pure: every update returns new statistics).

Parallel (Chan et al.) merge of batch moments, so a batch of any size updates the statistics
exactly as if its samples had been seen one by one. Brax's `acme.running_statistics` computes the
same moments (tests/test_rl_brax_reference.py checks it); ours keeps a float count and no derived
std field, which is the layout of every checkpoint and shipped weight file.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class RunningStats:
    count: jax.Array  # scalar float
    mean: jax.Array
    m2: jax.Array  # sum of squared deviations from the mean

    @property
    def var(self) -> jax.Array:
        return self.m2 / jnp.maximum(self.count, 1.0)

    @property
    def std(self) -> jax.Array:
        return jnp.sqrt(self.var)


def to_stored(stats: RunningStats) -> dict:
    """The form weight files keep: {"count", "mean", "m2"}."""
    return {"count": stats.count, "mean": stats.mean, "m2": stats.m2}


def from_stored(raw) -> RunningStats:
    """RunningStats from a weight file's {"count", "mean", "m2"} (RunningStats pass through)."""
    if isinstance(raw, RunningStats):
        return raw
    return RunningStats(jnp.asarray(raw["count"]), jnp.asarray(raw["mean"]), jnp.asarray(raw["m2"]))


def init(shape: int | tuple[int, ...], dtype=jnp.float32) -> RunningStats:
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    return RunningStats(count=jnp.zeros((), dtype), mean=jnp.zeros(shape, dtype), m2=jnp.zeros(shape, dtype))


def update(stats: RunningStats, batch: jax.Array, mask: jax.Array | None = None) -> RunningStats:
    """Merge a batch of shape (..., *stats.mean.shape); `mask` (leading dims) drops samples."""
    feat = stats.mean.shape
    x = jnp.reshape(batch, (-1, *feat)).astype(stats.mean.dtype)
    w = jnp.ones(x.shape[0], x.dtype) if mask is None else jnp.reshape(mask, (-1,)).astype(x.dtype)
    wb = jnp.reshape(w, (-1,) + (1,) * len(feat))
    n_b = jnp.sum(w)
    mean_b = jnp.sum(wb * x, axis=0) / jnp.maximum(n_b, 1.0)
    m2_b = jnp.sum(wb * (x - mean_b) ** 2, axis=0)
    n = stats.count + n_b
    delta = mean_b - stats.mean
    safe_n = jnp.maximum(n, 1.0)
    mean = stats.mean + delta * n_b / safe_n
    m2 = stats.m2 + m2_b + delta**2 * stats.count * n_b / safe_n
    return RunningStats(count=n, mean=mean, m2=m2)


def normalize(stats: RunningStats, x: jax.Array, clip: float = 10.0, eps: float = 1e-6) -> jax.Array:
    """(x - mean) / std, clipped; identity-like (std 1) until something was seen."""
    std = jnp.where(stats.count > 0, jnp.sqrt(stats.var + eps), 1.0)
    return jnp.clip((x - stats.mean) / std, -clip, clip)


def denormalize(stats: RunningStats, x: jax.Array, eps: float = 1e-6) -> jax.Array:
    std = jnp.where(stats.count > 0, jnp.sqrt(stats.var + eps), 1.0)
    return x * std + stats.mean
