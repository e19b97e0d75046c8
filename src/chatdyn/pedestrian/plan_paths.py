"""Training paths taken from the planner's pedestrian plans (issue 5: besides the random smooth paths).

`planner_paths(n, path_len)` plans pedestrian instructions on the procedural maps with the offline
planner (deterministic: scene i uses seed + i), resamples every planned pedestrian trajectory to the
30 Hz control rate and puts it in the env's local path frame: starting at the origin with the
pedestrian's planned initial heading along +x (the env rotates a path to the start pose's yaw).
Shorter plans are held at their last point (the pedestrian stops), longer ones are cut. The pool is
a plain (n, path_len, 2) float32 array the env samples from with probability
`EnvConfig.plan_path_prob`, so resuming a run rebuilds the same pool from the same arguments.
"""

from __future__ import annotations

import numpy as np

from chatdyn.errors import ChatDynError

MAPS = ("procedural:intersection", "procedural:t_junction", "procedural:straight?lanes=2&length=120")
INSTRUCTIONS = (
    "a man crosses the road",
    "a woman walks along the sidewalk",
    "a pedestrian crosses the road while a car turns left",
    "a child runs across the road",
    "two people walk along the sidewalk",
    "a man walks along the sidewalk and stops at the corner",
    "a woman crosses the road while a truck waits",
    "a jogger runs along the sidewalk",
    "a pedestrian waits at the crossing and then crosses",
    "an old man walks slowly along the sidewalk",
)


def to_local(t: np.ndarray, x: np.ndarray, y: np.ndarray, heading0: float, path_len: int) -> np.ndarray:
    """A planned trajectory as a (path_len, 2) path at 30 Hz from the origin, initial heading along +x."""
    from chatdyn.pedestrian.executor import resample_30hz  # the executor's own resampling of plans

    xy = resample_30hz(np.asarray(t, np.float64), x, y)[1][:path_len] - np.array([x[0], y[0]])
    c, s = np.cos(-heading0), np.sin(-heading0)
    xy = xy @ np.array([[c, s], [-s, c]])
    if len(xy) < path_len:
        xy = np.concatenate([xy, np.repeat(xy[-1:], path_len - len(xy), axis=0)])
    return xy.astype(np.float32)


def planner_paths(n: int, path_len: int, seed: int = 0, duration: float = 12.0, workers: int | None = None,
                  jobs: list[tuple[str, list[str]]] | None = None) -> np.ndarray:
    """(n, path_len, 2) pedestrian paths from offline plans (deterministic): of `jobs`, (map spec,
    instructions) pairs, by default INSTRUCTIONS on each of MAPS (the training pool). Instructions the
    planner refuses on a map (it says why in a PlanFailure) add no path; rounds with new seeds
    continue until n paths are collected."""
    from chatdyn.map import load_map
    from chatdyn.plan.planner import PlanFailure
    from chatdyn.scene.generate import plan_batch

    if n < 1 or path_len < 2:
        raise ChatDynError(f"planner_paths: need n >= 1 and path_len >= 2, got {n}, {path_len}")
    jobs = [(spec, list(INSTRUCTIONS)) for spec in MAPS] if jobs is None else [(m, list(t)) for m, t in jobs]
    out: list[np.ndarray] = []
    rounds = 0
    while len(out) < n:
        for m, (spec, texts) in enumerate(jobs):
            base = seed + 1000 * (rounds * len(jobs) + m)
            plans = plan_batch(texts, spec, load_map(spec), base, "offline", duration, workers=workers)
            for p in plans:
                if isinstance(p, PlanFailure):
                    continue
                for a in p.actors:
                    tr = a.trajectory
                    if a.kind != "pedestrian" or len(tr) < 2 or np.any(np.diff(tr.t) <= 0):
                        continue
                    out.append(to_local(tr.t, tr.x, tr.y, float(tr.heading[0]), path_len))
            if len(out) >= n:
                break
        rounds += 1
        if rounds > 50 and not out:
            raise ChatDynError("planner_paths: the planner produced no pedestrian trajectories")
    return np.stack(out[:n])


__all__ = ["planner_paths", "to_local", "MAPS", "INSTRUCTIONS"]
