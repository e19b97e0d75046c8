"""Checkpoints: any pytree of arrays (params, optimizer state, statistics) + step + config.

Stored as one msgpack file per step (flax.serialization, no pickle), written to a temporary file
and renamed, so a command killed mid-write never leaves a broken latest checkpoint. Leaves are
stored flat in tree order, so any pytree works (flax params, optax states, registered dataclasses);
`restore` needs a template pytree of the same structure (what a fresh `init` gives) and fills it in,
casting every leaf back to the template's dtype.

`save(..., compact=pred)` stores the float32 leaves whose key path `pred` accepts as bfloat16
(e.g. Adam moments: half the bytes, float32's exponent range, so tiny second moments do not
flush to zero as they would in float16); parameters stay float32 so a resume starts exactly there.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import tempfile
from pathlib import Path
from typing import Any, Callable

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from chatdyn.errors import ChatDynError

_NAME = re.compile(r"^ckpt_(\d{9})\.msgpack$")


class CheckpointError(ChatDynError):
    """A checkpoint that is missing, corrupt or does not match what the trainer expects."""


def _config_dict(config: Any) -> dict:
    if config is None:
        return {}
    if dataclasses.is_dataclass(config):
        config = dataclasses.asdict(config)
    # JSON round trip: the file must not depend on Python classes (tuples become lists).
    return json.loads(json.dumps(config, default=str))


def save(directory: str | os.PathLike, step: int, state: Any, config: Any = None, keep: int = 3,
         extra: dict | None = None, compact: Callable[[str], bool] | None = None) -> Path:
    """Write `state` (a pytree) at `step`; keep only the newest `keep` checkpoints.

    `compact(keypath) -> bool` picks float32 leaves to store as bfloat16 (see the module doc)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    host_state = jax.device_get(state)
    payload = {
        "step": int(step),
        "config": json.dumps(_config_dict(config)),
        "extra": json.dumps(extra or {}, default=str),
        "state": _flat(host_state, compact),
    }
    data = flax.serialization.msgpack_serialize(payload)
    path = directory / f"ckpt_{int(step):09d}.msgpack"
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".tmp_ckpt_")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    for old in list_steps(directory)[:-keep] if keep > 0 else []:
        (directory / f"ckpt_{old:09d}.msgpack").unlink(missing_ok=True)
    return path


def list_steps(directory: str | os.PathLike) -> list[int]:
    directory = Path(directory)
    if not directory.is_dir():
        return []
    return sorted(int(m.group(1)) for p in directory.iterdir() if (m := _NAME.match(p.name)))


def latest_step(directory: str | os.PathLike) -> int | None:
    steps = list_steps(directory)
    return steps[-1] if steps else None


def _flat(tree: Any, compact: Callable[[str], bool] | None = None) -> dict:
    with_paths, treedef = jax.tree_util.tree_flatten_with_path(tree)
    out = {}
    for i, (kp, x) in enumerate(with_paths):
        x = np.asarray(x)
        if compact is not None and x.dtype == np.float32 and compact(jax.tree_util.keystr(kp)):
            x = x.astype(jnp.bfloat16)
        out[f"{i:06d}"] = x
    return {"treedef": str(treedef), "n": len(with_paths), "leaves": out}


def _unflat(template: Any, stored: dict, path: Path) -> Any:
    t_leaves, t_def = jax.tree_util.tree_flatten(template)
    if int(stored["n"]) != len(t_leaves):
        raise CheckpointError(f"{path}: checkpoint has {stored['n']} arrays, the trainer's state has {len(t_leaves)}")
    leaves = [stored["leaves"][f"{i:06d}"] for i in range(len(t_leaves))]
    for i, (a, b) in enumerate(zip(t_leaves, leaves)):
        if np.shape(a) != np.shape(b):
            raise CheckpointError(f"{path}: array {i} has shape {np.shape(b)}, expected {np.shape(a)}")
    leaves = [np.asarray(b, dtype=np.asarray(a).dtype) for a, b in zip(t_leaves, leaves)]
    return jax.tree_util.tree_unflatten(t_def, leaves)


def _check_shapes(template: Any, restored: Any, path: Path) -> None:
    t_leaves, t_def = jax.tree_util.tree_flatten(template)
    r_leaves, r_def = jax.tree_util.tree_flatten(restored)
    if t_def != r_def:
        raise CheckpointError(f"{path}: checkpoint structure does not match the trainer's state")
    for i, (a, b) in enumerate(zip(t_leaves, r_leaves)):
        if np.shape(a) != np.shape(b):
            raise CheckpointError(f"{path}: leaf {i} has shape {np.shape(b)}, expected {np.shape(a)}")


def restore(directory: str | os.PathLike, template: Any, step: int | None = None,
            optional: tuple[str, Callable[[Any], Any]] | None = None) -> tuple[Any, int, dict, dict]:
    """Load (state, step, config, extra); the newest checkpoint unless `step` is given (`optional`: restore_file)."""
    directory = Path(directory)
    step = latest_step(directory) if step is None else int(step)
    if step is None:
        raise CheckpointError(f"{directory}: no checkpoint found")
    return restore_file(directory / f"ckpt_{step:09d}.msgpack", template, optional)


def read_header(path: str | os.PathLike, what: str = "weight file") -> dict:
    """The JSON parts of a training checkpoint or a weight file, its arrays left as stored: {"checkpoint": True
    for a `save` file (it has "state"), "config", "meta", "extra"}; a missing or non-msgpack file names `what`."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such {what}")
    try:
        payload = flax.serialization.msgpack_restore(path.read_bytes())
    except Exception as e:
        raise CheckpointError(f"{path}: not a msgpack {what} ({type(e).__name__})") from None
    if not isinstance(payload, dict):
        raise CheckpointError(f"{path}: not a {what}")

    def part(key: str) -> dict:
        try:
            d = json.loads(payload.get(key, "{}"))
        except (TypeError, ValueError):
            return {}
        return d if isinstance(d, dict) else {}

    return {"checkpoint": "state" in payload, "config": part("config"), "meta": part("meta"), "extra": part("extra")}


def read_config(path: str | os.PathLike) -> tuple[dict, int]:
    """(config, step) stored in one checkpoint file, without a template."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        payload = flax.serialization.msgpack_restore(path.read_bytes())
        return json.loads(payload.get("config", "{}")), int(payload["step"])
    except Exception as e:
        raise CheckpointError(f"{path}: cannot read checkpoint ({type(e).__name__}: {e})") from None


def restore_file(path: str | os.PathLike, template: Any,
                 optional: tuple[str, Callable[[Any], Any]] | None = None) -> tuple[Any, int, dict, dict]:
    """Load (state, step, config, extra) from one checkpoint file.

    optional = (field, fill): the template is a dataclass whose `field` may be off (None, no arrays), such as a
    moving average of the weights that a run keeps or not; a file written with it on, restored into a template with
    it off, drops it, and one written with it off, restored into a template with it on, gets fill(state)."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        payload = flax.serialization.msgpack_restore(path.read_bytes())
        stored = payload["state"]
        switched = None
        if optional is not None:  # the file holds the other layout when its array count says so
            field, fill = optional
            on = getattr(template, field) is not None
            other = dataclasses.replace(template, **{field: None if on else fill(template)})
            count = lambda t: len(jax.tree_util.tree_leaves(t))  # noqa: E731
            if int(stored["n"]) != count(template) and int(stored["n"]) == count(other):
                template, switched = other, (field, fill, on)
        state = _unflat(template, stored, path)
        config = json.loads(payload.get("config", "{}"))
        extra = json.loads(payload.get("extra", "{}"))
    except CheckpointError:
        raise
    except Exception as e:  # corrupt bytes or a different pytree layout
        raise CheckpointError(f"{path}: cannot read checkpoint ({type(e).__name__}: {e})") from None
    if switched:
        field, fill, on = switched
        state = dataclasses.replace(state, **{field: fill(state) if on else None})
    return state, int(payload["step"]), config, extra


def save_params(path: str | os.PathLike, params: Any, meta: dict | None = None) -> Path:
    """A small weight file to ship (params + metadata such as the training command), atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = flax.serialization.msgpack_serialize({
        "meta": json.dumps(meta or {}, default=str),
        "params": flax.serialization.to_state_dict(jax.device_get(params)),
    })
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp_w_")
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)
    return path


def load_params(path: str | os.PathLike, template: Any = None) -> tuple[Any, dict]:
    """(params, meta); with a template the params come back in its structure (and are checked)."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such weight file")
    try:
        payload = flax.serialization.msgpack_restore(path.read_bytes())
        meta = json.loads(payload.get("meta", "{}"))
        params = payload["params"]
        if template is not None:
            params = flax.serialization.from_state_dict(template, params)
    except Exception as e:
        raise CheckpointError(f"{path}: cannot read weights ({type(e).__name__}: {e})") from None
    if template is not None:
        _check_shapes(template, params, path)
    return params, meta
