"""The resumable outer loop the trainers share (ppo.Trainer.train, pulse.Distiller.train): run jit-compiled
iterations for a wall-clock budget or a count, log each one's metrics, stop at the first non-finite loss (the
last checkpoint is then the last good state) and checkpoint every few iterations and at the end."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np


def run_iterations(step: Callable[[Any], tuple[Any, dict]], carry, *, iteration_of: Callable[[Any], int],
                   save: Callable[[Any], None] | None, every: int, finite_keys: tuple[str, ...],
                   error: type[Exception], minutes: float | None = None, iterations: int | None = None,
                   log: Callable[[dict], None] | None = None, where: str | None = None):
    """step(carry) -> (carry, metrics) until `iterations` ran or `minutes` of wall clock passed (compile included).
    Each iteration's metrics (floats, plus "iteration" and "wall_s") go to `log`; a non-finite one of
    `finite_keys` raises `error` naming the checkpoint folder `where`; `save(carry)` (None: never) runs when the
    iteration count is a multiple of `every`, and once more at the end if iterations ran since. Returns
    (carry, the metrics of every iteration)."""
    start, done, history = time.time(), 0, []
    while (iterations is None or done < iterations) and (minutes is None or time.time() - start <= 60 * minutes):
        carry, metrics = step(carry)
        done += 1
        m = {k: float(v) for k, v in jax.device_get(metrics).items()}
        m["iteration"] = int(iteration_of(carry))
        m["wall_s"] = time.time() - start
        history.append(m)
        if log:
            log(m)
        bad = [k for k in finite_keys if k in m and not np.isfinite(m[k])]
        if bad:
            raise error(f"iteration {m['iteration']}: non-finite {', '.join(bad)}; the last checkpoint in {where} "
                        "is the last good state")
        if save and m["iteration"] % every == 0:
            save(carry)
    if save and done and int(iteration_of(carry)) % every:
        save(carry)
    return carry, history


class JsonLines:
    """A trainer's `log`: prints each iteration's metrics as one JSON line and appends it to `path` (if given)."""

    def __init__(self, path=None):
        if path is not None:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
        self._file = open(path, "a") if path is not None else None

    def __call__(self, metrics: dict) -> None:
        line = json.dumps(metrics)
        print(line, flush=True)
        if self._file:
            self._file.write(line + "\n")
            self._file.flush()

    def close(self) -> None:
        if self._file:
            self._file.close()
