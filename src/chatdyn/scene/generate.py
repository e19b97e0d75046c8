"""Sentences in, executed street scenes out: plan every instruction, execute all actors batched, export.

    >>> from chatdyn.scene.generate import generate_scenes
    >>> results = generate_scenes(["a car turns left", "a taxi picks up a pedestrian"], "procedural:intersection")
    >>> [r.ok for r in results], results[0].scene.actors[0].frames["x"][:3]

Stages, and what they share:
1. plan: `chatdyn.plan.planner.plan_scenes_async` on one loaded map; scene i uses seed + i. With an
   LLM server the instructions are asked concurrently (the client bounds requests in flight); the
   offline planner is local CPU work, run in small chunks so progress can be reported. A bad
   instruction becomes an error result in its place, with the planner's one-line reason.
2. execute (chatdyn.scene.execute): all vehicles of all scenes in ONE jit-compiled batched rollout,
   all pedestrians in batched MJX rollouts when a pedestrian policy is shipped (else they keep their
   planned path, marked "executed": false, and the notes say why).
3. export (`write_results`): one folder per scene (scene.json, scene.npz, vehicles.csv, one BVH per
   pedestrian, map.json, scene.mp4 or .gif, index.html).

Time base: one clock per scene, t = 0 at the plan's first frame. Vehicles: 10 Hz (frame k at
k * 0.1 s, the plan's dt). Executed pedestrians: 30 Hz (frame j at j / 30 s), so vehicle frame k is
pedestrian frame 3k; pedestrians that were not executed keep the 10 Hz plan. Every actor's frames
carry their own `t`; scene.json's "fps" is the highest actor rate (each actor also has its own "fps"), and
`plan.timebase` lists every actor's rate. Collisions are resolved by the planner (re-timing) before
execution; the executed tracks are checked again and new contacts become notes.

Compile reuse: the vehicle rollout is padded to a power-of-two vehicle count (>= 8) and frames to
64/128/256/... (so 6 s and 12 s scenes, or 3 and 7 vehicles, share a compile); the pedestrian
batch to a power of two (>= 4). Calls with instruction counts in the same padded class reuse the
compiled rollouts.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import orjson

from ..errors import ChatDynError
from ..plan.planner import run_sync
from ..schema import ScenePlan, save_json
from .execute import device_context, execute_plans

OFFLINE_CHUNK = 8  # offline planning is local CPU work: small chunks let the progress bar move
LLM_CHUNK = 64  # instructions in flight together when a server answers

Progress = Callable[[str, int, int], None]  # (stage, done, total)


@dataclass
class SceneResult:
    """One instruction's outcome: an executed scene, or the one-line reason it has none."""

    index: int
    instruction: str
    scene: ScenePlan | None = None
    error: str | None = None
    error_kind: str = ""
    stage: str = ""  # where it failed: "input", "plan" or "execute"

    @property
    def ok(self) -> bool:
        return self.scene is not None and self.error is None

    def summary(self) -> dict:
        out = {"index": self.index, "instruction": self.instruction, "ok": self.ok}
        if not self.ok:
            return {**out, "error": self.error, "error_kind": self.error_kind, "stage": self.stage}
        actors = self.scene.actors
        veh = [a for a in actors if a.kind == "vehicle"]
        ped = [a for a in actors if a.kind == "pedestrian"]
        labels = self.scene.extra.get("labels") or {}
        return {**out, "actors": len(actors), "vehicles": len(veh),
                "vehicles_executed": sum(a.frames is not None for a in veh), "pedestrians": len(ped),
                "pedestrians_executed": sum(a.frames is not None for a in ped),
                # executor records: fell in every try / kept a retry (executor.retry_falls)
                "pedestrians_fallen": sum(bool(a.extra.get("executor", {}).get("fell")) for a in ped),
                "pedestrians_retried": sum(bool(a.extra.get("executor", {}).get("try")) for a in ped),
                "labels_not_executed": [f"{k}: {v}" for k, v in (labels.get("behaviors") or {}).items()]
                + [f"{it.get('type')} ({', '.join(map(str, it.get('actors') or []))})"
                   for it in labels.get("interactions") or []],
                "duration": round(self.scene.duration, 3), "notes": list(self.scene.notes)}

    def to_dict(self) -> dict:
        return self.summary()


@dataclass
class GenerateRun:
    """generate()'s full answer: the results in order, the loaded map and where the time went."""

    results: list[SceneResult]
    map: str
    graph: object
    seconds: dict = field(default_factory=dict)  # planning, vehicles, pedestrians, check, total
    pedestrians_executed: bool = False
    pedestrian_reason: str | None = None


# -------------------------------------------------------------------------------------- planning

def _uses_server(llm) -> bool:
    if llm == "offline":
        return False
    if llm is None or llm in ("auto", "openai"):
        from ..plan.llm import LLMConfig

        return llm == "openai" or LLMConfig.from_env().configured
    return True  # an LLMConfig or a client object: let it see many requests at once


def _cores() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _in_processes(n_workers: int, initializer, initargs: tuple, calls: list[tuple], on_result) -> None:
    """Run calls [(fn, *args)] in n_workers spawned processes (never a fork of the JAX process);
    on_result(k, result) as each finishes, k its index in calls."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(n_workers, mp_context=mp.get_context("spawn"), initializer=initializer,
                             initargs=initargs) as pool:
        futs = {pool.submit(*call): k for k, call in enumerate(calls)}
        for f in as_completed(futs):
            on_result(futs[f], f.result())


def plan_workers(n_instructions: int) -> int:
    """Processes for offline planning: one below 32 instructions (a worker costs ~1-2 s to start), else
    one per core up to 16 (the offline planner is ~0.2-0.4 s of single-threaded Python per scene)."""
    return 1 if n_instructions < 32 else max(1, min(16, _cores()))


def _plan_chunk(part: list[str], idx: list[int], map_spec: str, graph, seed: int, llm, duration: float,
                config) -> list:
    """Plan one chunk; scene i always gets the seed seed + i (plan_scenes' numbering)."""
    from ..plan.planner import plan_scenes_async

    if idx == list(range(idx[0], idx[0] + len(idx))):
        return run_sync(plan_scenes_async(part, map_spec, seed=seed + idx[0], llm=llm, duration=duration,
                                          config=config, graph=graph))
    out = []  # skipped (bad) entries in between: one call per instruction keeps each its own seed
    for i, text in zip(idx, part):
        out += run_sync(plan_scenes_async([text], map_spec, seed=seed + i, llm=llm, duration=duration,
                                          config=config, graph=graph))
    return out


_PLANNER: dict = {}


def _init_planner(graph) -> None:
    _PLANNER["graph"] = graph


def _plan_chunk_in_worker(part, idx, map_spec, seed, duration, config) -> list:
    return _plan_chunk(part, idx, map_spec, _PLANNER["graph"], seed, "offline", duration, config)


def plan_batch(texts: list[str], map_spec: str, graph, seed: int, llm, duration: float, config=None,
               progress: Progress | None = None, indices: list[int] | None = None, workers: int | None = None) -> list:
    """Plans in order; text k gets the seed seed + indices[k] (default indices 0..n-1). Offline planning
    of large batches runs in `workers` spawned processes (default `plan_workers(n)`): the same plans
    as in one process, since each scene's seed is its index."""
    progress = progress or (lambda *_: None)
    indices = list(range(len(texts))) if indices is None else indices
    server = _uses_server(llm)
    chunk = LLM_CHUNK if server else OFFLINE_CHUNK
    parts = [(texts[a:a + chunk], indices[a:a + chunk]) for a in range(0, len(texts), chunk)]
    n_workers = 1 if server else (plan_workers(len(texts)) if workers is None else max(1, int(workers)))
    progress("plan", 0, len(texts))
    if n_workers == 1 or len(parts) == 1:
        out = []
        for part, idx in parts:
            out += _plan_chunk(part, idx, map_spec, graph, seed, llm, duration, config)
            progress("plan", len(out), len(texts))
        return out
    done: list = [None] * len(parts)

    def finished(k, plans):
        done[k] = plans
        progress("plan", sum(len(d) for d in done if d is not None), len(texts))

    _in_processes(min(n_workers, len(parts)), _init_planner, (graph,),
                  [(_plan_chunk_in_worker, part, idx, map_spec, seed, duration, config) for part, idx in parts],
                  finished)
    return [p for part in done for p in part]


# ------------------------------------------------------------------------------------ public API

def generate(instructions: list[str], map: str, *, seed: int = 0, llm=None, device=None, duration: float | None = None,
             config=None, graph=None, vehicle_params=None, pedestrian_params=None, key=None,
             progress: Progress | None = None, plan_workers: int | None = None) -> GenerateRun:
    """generate_scenes with the loaded map and the stage timings (for the CLI and the benchmark)."""
    from ..map import load_map
    from ..plan.planner import DEFAULT_DURATION, PlanFailure

    if isinstance(instructions, str):
        raise ChatDynError("generate_scenes takes a list of instructions (wrap one instruction in a list)")
    instructions = list(instructions)
    duration = float(DEFAULT_DURATION if duration is None else duration)
    if not 0 < duration <= 120:
        raise ChatDynError(f"duration must be in (0, 120] seconds, got {duration:g}")
    device_context(device)  # an unknown device fails now, not after planning
    progress = progress or (lambda *_: None)
    seconds = {"load_map": 0.0, "planning": 0.0, "vehicles": 0.0, "pedestrians": 0.0, "check": 0.0}
    t_all = time.perf_counter()
    t0 = time.perf_counter()
    graph = graph if graph is not None else load_map(map)
    seconds["load_map"] = time.perf_counter() - t0

    results = [SceneResult(i, text if isinstance(text, str) else repr(text)) for i, text in enumerate(instructions)]
    todo = []
    for r, text in zip(results, instructions):
        if not isinstance(text, str):
            r.error = f"instruction {r.index} is a {type(text).__name__}, not text"
            r.error_kind, r.stage = "ChatDynError", "input"
        elif not text.strip():
            r.error, r.error_kind, r.stage = f"instruction {r.index} is empty", "PlanError", "input"
        else:
            todo.append(r)

    t0 = time.perf_counter()
    planned = plan_batch([r.instruction.strip() for r in todo], map, graph, seed, llm, duration, config, progress,
                        [r.index for r in todo], plan_workers) if todo else []
    seconds["planning"] = time.perf_counter() - t0
    ok = []
    for r, p in zip(todo, planned):
        if isinstance(p, PlanFailure):
            r.error, r.error_kind, r.stage = p.error, p.kind, "plan"
        else:
            ok.append((r, p))

    report: dict = {}
    if ok:
        scenes = execute_plans([p for _, p in ok], device=device, vehicle_params=vehicle_params,
                               pedestrian_params=pedestrian_params, key=key, progress=progress, report=report)
        rep = report["execute"]
        for k in ("vehicles", "pedestrians", "check"):
            seconds[k] = rep.seconds[k]
        for j, ((r, _), scene) in enumerate(zip(ok, scenes)):
            if j in rep.errors:
                r.error, r.error_kind, r.stage = rep.errors[j], "PlanError", "execute"
            else:
                r.scene = scene
    else:
        progress("vehicles", 1, 1)
        progress("pedestrians", 1, 1)
    seconds["total"] = time.perf_counter() - t_all
    rep = report.get("execute")
    return GenerateRun(results, map, graph, seconds, pedestrians_executed=bool(rep and rep.pedestrians_executed),
                       pedestrian_reason=rep.pedestrian_reason if rep else None)


def generate_scenes(instructions: list[str], map: str, *, seed: int = 0, llm=None, device=None,
                    duration: float | None = None, **kwargs) -> list[SceneResult]:
    """Plan all instructions on one map (concurrently), execute all their actors batched, and return one
    SceneResult per instruction, in order: `.scene` (an executed ScenePlan) or `.error` (one line).

    map: a map spec ('procedural:intersection', a file path). llm: None (a configured server, else the
    offline planner), 'offline', 'openai', an LLMConfig or a client. device: None, 'cpu', 'gpu' or a
    jax.Device. duration: seconds per scene (default the planner's 12 s). Further keywords
    (vehicle_params, pedestrian_params, key, config, graph, progress, plan_workers: processes for
    offline planning, default one per core from 32 instructions on) go to `generate`."""
    return generate(instructions, map, seed=seed, llm=llm, device=device, duration=duration, **kwargs).results


# ---------------------------------------------------------------------------------------- export

def scene_dirname(index: int, total: int) -> str:
    return f"scene_{index:0{max(3, len(str(max(total - 1, 0))))}d}"


_WORKER: dict = {}


def _init_writer(map_bytes: bytes, graph, video: bool, viewer: bool, video_fps: float) -> None:
    _WORKER.update(map_bytes=map_bytes, graph=graph, video=video, viewer=viewer, video_fps=video_fps)


def _write_one(scene, d: Path) -> dict:
    """Every file of one executed scene into d (in this process or an export worker)."""
    from .export import write_scene

    w = _WORKER
    paths = write_scene(scene, None, d)  # the map bytes are serialised once for the whole batch
    (d / "map.json").write_bytes(w["map_bytes"])
    paths["map"] = d / "map.json"
    if w["video"]:
        from .video import render_video

        paths["video"] = render_video(scene, w["graph"], d / "scene.mp4", fps=w["video_fps"])
    if w["viewer"]:
        from .viewer import write_viewer

        paths["viewer"] = write_viewer(d)
    return paths


def export_workers(n_scenes: int) -> int:
    """Processes for writing n scenes: one per 32 scenes, up to one per core and 16. A spawned worker
    costs seconds to start (it imports the caller's modules; with 16 at once on the H100 host 64
    scenes took 18 s to write, 1024 took 27 s) and a scene with pedestrians ~0.1-0.4 s to write."""
    return max(1, min(16, _cores(), n_scenes // 32))


def write_results(run: GenerateRun, out_dir: str | Path, *, video: bool = True, viewer: bool = True,
                  batch: bool | None = None, video_fps: float = 10.0, progress: Progress | None = None,
                  workers: int | None = None) -> list[dict]:
    """Write every result: one instruction into out_dir itself, a batch into out_dir/scene_000, ...
    (an error result gets error.json there). Also out_dir/summary.json. Returns per result
    {"index", "dir", "paths" | "error"} in order. Large batches are written by `workers` processes
    (default `export_workers(n)`; started with 'spawn', never by forking the JAX process)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    batch = len(run.results) != 1 if batch is None else batch
    progress = progress or (lambda *_: None)
    map_bytes = orjson.dumps(run.graph.to_dict(), option=orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_INDENT_2)
    written: list[dict | None] = [None] * len(run.results)
    jobs = []
    for k, r in enumerate(run.results):
        d = out / scene_dirname(r.index, len(run.results)) if batch else out
        d.mkdir(parents=True, exist_ok=True)
        if not r.ok:
            save_json({"instruction": r.instruction, "error": r.error, "kind": r.error_kind, "stage": r.stage},
                      d / "error.json")
            written[k] = {"index": r.index, "dir": str(d), "error": r.error}
        else:
            jobs.append((k, r, d))
    n_workers = export_workers(len(jobs)) if workers is None else max(1, int(workers))
    init = (map_bytes, run.graph if video else None, video, viewer, video_fps)
    done = len(run.results) - len(jobs)
    progress("export", done, len(run.results))
    count = [done]

    def finished(j, paths):
        k, r, d = jobs[j]
        written[k] = {"index": r.index, "dir": str(d), "paths": paths}
        count[0] += 1
        progress("export", count[0], len(run.results))

    if n_workers == 1:
        _init_writer(*init)
        for j, (_, r, d) in enumerate(jobs):
            finished(j, _write_one(r.scene, d))
    else:
        _in_processes(n_workers, _init_writer, init, [(_write_one, r.scene, d) for _, r, d in jobs], finished)
    save_json({"map": run.map, "scenes": [dict(r.summary(), dir=w["dir"]) for r, w in zip(run.results, written)],
               "pedestrians_executed": run.pedestrians_executed, "pedestrian_reason": run.pedestrian_reason,
               "seconds": {k: round(v, 4) for k, v in run.seconds.items()}}, out / "summary.json")
    return written
