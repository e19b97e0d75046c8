"""Device-resident uniform replay buffer: a dict of fixed-capacity arrays written circularly.

Pure functions on a pytree, so it lives inside jitted, scanned training loops (and checkpoints).
Brax's UniformSamplingQueue is the same ring over one flattened array; this one keeps named columns
and plain row pointers, which TD3 divides over a device mesh (td3.local_buffer) and vmaps over
ablation variants.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Replay:
    data: dict  # name -> (capacity, ...) array
    ptr: jax.Array  # next write position
    size: jax.Array  # number of valid rows

    @property
    def capacity(self) -> int:
        return next(iter(self.data.values())).shape[0]


def init(capacity: int, example: dict) -> Replay:
    """Empty buffer whose rows look like `example` (a dict of per-row arrays or shapes' examples)."""
    if capacity <= 0:
        raise ValueError(f"replay capacity must be positive, not {capacity}")
    data = {k: jnp.zeros((capacity, *jnp.shape(v)), jnp.asarray(v).dtype) for k, v in example.items()}
    return Replay(data, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def insert(buf: Replay, batch: dict) -> Replay:
    """Append a batch (leading axis n <= capacity), overwriting the oldest rows when full."""
    cap = buf.capacity
    n = next(iter(batch.values())).shape[0]
    idx = (buf.ptr + jnp.arange(n)) % cap
    data = {k: buf.data[k].at[idx].set(batch[k].astype(buf.data[k].dtype)) for k in buf.data}
    return Replay(data, (buf.ptr + n) % cap, jnp.minimum(buf.size + n, cap))


def sample(buf: Replay, key, n: int) -> dict:
    """n rows uniformly from the valid ones (with replacement)."""
    idx = jax.random.randint(key, (n,), 0, jnp.maximum(buf.size, 1))
    return {k: v[idx] for k, v in buf.data.items()}
