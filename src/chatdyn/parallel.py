"""Data parallelism over the devices of a host (and, with `jax.distributed`, of several hosts).

One code path for 1 and N devices: a 1-D mesh with the axis "data" (a mesh of one on a single
device), batches sharded along their leading axis, parameters replicated, and the per-device
work written as a function of its shard that `data_parallel` maps over the mesh (`jax.shard_map`).
Inside such a function, `pmean` / `psum` reduce across devices and `device_key` gives each device
its own random stream.

Several hosts: each host runs the same command; `init_distributed()` calls
`jax.distributed.initialize()` only when asked (argument `enable=True`, or the environment variable
CHATDYN_DISTRIBUTED=1). Coordinator address, process count and id come from CHATDYN_COORDINATOR
(host:port), CHATDYN_NUM_PROCESSES and CHATDYN_PROCESS_ID when set, else from JAX's own cluster
detection (SLURM, Open MPI, Cloud TPU, ...). After it, `jax.devices()` lists every host's devices
and the mesh spans them all.
"""

from __future__ import annotations

import os
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from chatdyn.errors import ChatDynError
from chatdyn.rl import normalize

DATA = "data"
ENV_DISTRIBUTED = "CHATDYN_DISTRIBUTED"
_initialized = False


class DeviceCountError(ChatDynError, ValueError):
    """A batch or device count that does not fit the devices asked for."""


def init_distributed(enable: bool | None = None) -> bool:
    """Join a multi-host run (jax.distributed.initialize) when asked; True when this process did."""
    global _initialized
    if enable is None:
        enable = os.environ.get(ENV_DISTRIBUTED, "").strip().lower() in ("1", "true", "yes", "on")
    if not enable or _initialized:
        return _initialized
    kwargs = {}
    if os.environ.get("CHATDYN_COORDINATOR"):
        kwargs["coordinator_address"] = os.environ["CHATDYN_COORDINATOR"]
    for env, name in (("CHATDYN_NUM_PROCESSES", "num_processes"), ("CHATDYN_PROCESS_ID", "process_id")):
        if os.environ.get(env):
            kwargs[name] = int(os.environ[env])
    jax.distributed.initialize(**kwargs)
    _initialized = True
    return True


def default_devices() -> list:
    """The devices data parallelism uses by default: the one of an active `jax.default_device`
    context, else every device of the default backend (all hosts' after init_distributed)."""
    dev = jax.config.jax_default_device
    if dev is not None:
        if isinstance(dev, str):
            return jax.devices(dev)[:1]
        return [dev]
    return list(jax.devices())


def devices(n: int | None = None) -> list:
    """The first `n` default devices (all when n is None or 0)."""
    devs = default_devices()
    if not n:
        return devs
    if n < 0 or n > len(devs):
        raise DeviceCountError(f"asked for {n} devices, {len(devs)} are visible ({devs[0].platform})")
    return devs[:n]


def make_mesh(n: int | Sequence | Mesh | None = None) -> Mesh:
    """A 1-D ("data",) mesh over `n` devices (a count, a device list, or a Mesh passed through)."""
    if isinstance(n, Mesh):
        return n
    devs = list(n) if isinstance(n, (list, tuple)) else devices(n)
    return Mesh(np.array(devs, dtype=object), (DATA,))


def size(mesh: Mesh) -> int:
    return int(mesh.shape[DATA])


def check_divisible(what: str, value: int, mesh: Mesh) -> int:
    """value // devices, or a one-line DeviceCountError naming `what`."""
    n = size(mesh)
    if value % n:
        raise DeviceCountError(f"{what} ({value}) must be a multiple of the device count ({n}); "
                               f"use a multiple of {n} or --devices with a divisor of {value}")
    return value // n


def padded_size(n: int, mesh_or_count, minimum: int = 1) -> int:
    """max(n, minimum) rounded up to a multiple of the device count."""
    d = mesh_or_count if isinstance(mesh_or_count, int) else size(mesh_or_count)
    m = max(n, minimum)
    return -(-m // d) * d


def pad_batch(tree: Any, n: int) -> Any:
    """Every leaf's leading axis padded to length n by repeating its first row (padding rows are
    real inputs, so they compute finite values; callers drop them)."""
    def pad(x):
        x = np.asarray(x) if not isinstance(x, jax.Array) else x
        extra = n - x.shape[0]
        if extra < 0:
            raise DeviceCountError(f"cannot pad a batch of {x.shape[0]} down to {n}")
        if extra == 0:
            return x
        mod = jnp if isinstance(x, jax.Array) else np
        return mod.concatenate([x, mod.repeat(x[:1], extra, axis=0)], axis=0)

    return jax.tree.map(pad, tree)


def sharding(mesh: Mesh, spec: P = P(DATA)) -> NamedSharding:
    return NamedSharding(mesh, spec)


def _put(x, sh: NamedSharding):
    if jax.process_count() == 1:
        return jax.device_put(x, sh)
    # several hosts: every process holds the whole (identical) array; each places its own shards
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sh, lambda idx: x[idx])


def _is_spec(x) -> bool:
    return isinstance(x, P)


def place(tree: Any, mesh: Mesh, specs: Any) -> Any:
    """Put `tree` on the mesh; `specs` is a pytree prefix of `tree` with PartitionSpec leaves."""
    return jax.tree.map(lambda spec, sub: jax.tree.map(lambda x: _put(x, NamedSharding(mesh, spec)), sub),
                        specs, tree, is_leaf=_is_spec)


def shard(tree: Any, mesh: Mesh, axis: int = 0) -> Any:
    """Split every leaf along `axis` over the devices (the axis must divide by the device count)."""
    return place(tree, mesh, P(*([None] * axis), DATA))


def replicate(tree: Any, mesh: Mesh) -> Any:
    """A full copy of every leaf on every device (parameters, optimizer state, statistics)."""
    return place(tree, mesh, P())


def to_host(tree: Any) -> Any:
    """Numpy copies of (possibly sharded) arrays; gathers across hosts in a multi-host run."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.device_get(tree)


def data_parallel(fn: Callable, mesh: Mesh, in_specs: Any, out_specs: Any) -> Callable:
    """`fn` written for one device's shard, run on every device of the mesh.

    Specs are pytree prefixes of the arguments / results: P(DATA) for batch-sharded parts, P() for
    replicated ones. Replicated results must be made equal by the function itself (pmean of
    gradients), which `tests/test_parallel.py` checks; JAX's replication checker is off because the
    simulation code inside (MJX, lax.cond/switch) does not carry its annotations."""
    return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)


# -------------------------------------------------------------- inside a data_parallel function

def axis_size() -> int:
    return jax.lax.axis_size(DATA)


def pmean(tree: Any) -> Any:
    """Average across devices (gradients of per-device mean losses over equal shards)."""
    return jax.lax.pmean(tree, DATA)


def psum(tree: Any) -> Any:
    return jax.lax.psum(tree, DATA)


def device_key(key: jax.Array) -> jax.Array:
    """This device's random key; unchanged on a single device so 1-device results stay as before."""
    if axis_size() == 1:
        return key
    return jax.random.fold_in(key, jax.lax.axis_index(DATA))


def update_stats(stats: normalize.RunningStats, batch: jax.Array,
                 mask: jax.Array | None = None) -> normalize.RunningStats:
    """normalize.update with the batch spread over the devices: the merged statistics of all
    shards (identical on every device), computed from psum'd moments."""
    feat = stats.mean.shape
    x = jnp.reshape(batch, (-1, *feat)).astype(stats.mean.dtype)
    w = jnp.ones(x.shape[0], x.dtype) if mask is None else jnp.reshape(mask, (-1,)).astype(x.dtype)
    wb = jnp.reshape(w, (-1,) + (1,) * len(feat))
    n_b = psum(jnp.sum(w))
    mean_b = psum(jnp.sum(wb * x, axis=0)) / jnp.maximum(n_b, 1.0)
    m2_b = psum(jnp.sum(wb * (x - mean_b) ** 2, axis=0))
    n = stats.count + n_b
    delta = mean_b - stats.mean
    safe_n = jnp.maximum(n, 1.0)
    return normalize.RunningStats(count=n, mean=stats.mean + delta * n_b / safe_n,
                                  m2=stats.m2 + m2_b + delta**2 * stats.count * n_b / safe_n)


__all__ = ["DATA", "DeviceCountError", "init_distributed", "default_devices", "devices", "make_mesh", "size",
           "check_divisible", "padded_size", "pad_batch", "sharding", "place", "shard", "replicate", "to_host",
           "data_parallel", "axis_size", "pmean", "psum", "device_key", "update_stats", "P"]
