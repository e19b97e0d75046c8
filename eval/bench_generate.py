"""Scene generation throughput: scenes/s and where the time goes, for 1, 64 and 1024 scenes.

    python eval/bench_generate.py [--sizes 1,64,1024] [--duration 20] [--max-plan 64] [--device cpu]

Scenes cycle through eight instructions of 1 to 8 actors on procedural:intersection (scene i uses
seed i), planned by the offline planner. For each size the stages are timed separately:

- planning: generate's plan_batch (offline planner; worker processes from 32 instructions on) on
  min(size, --max-plan) instructions. Above --max-plan the planned scenes are repeated to fill the
  batch (execution and export cost the same for a repeat) and the table says how many were planned;
  --max-plan 0 plans every scene.
- vehicle rollout / pedestrian rollout / check: execute_plans twice on the same batch; the first
  (cold) call includes jit compiling, the second (warm) does not; compile = cold - warm.
- export: scene.json, scene.npz, vehicles.csv, BVHs, map.json and index.html for every scene (no
  video); one scene's bird's-eye video is timed apart at size 1.

Wall seconds and this process's CPU seconds are both written: the CPU machines are shared, so the
ratio shows contention. Also measured: one scene end to end in a fresh process (`chatdyn generate`,
8 actors, import + plan + compile + rollout + export), with and without the video.
Writes eval/results/generate_bench.json and .md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax

from chatdyn.map import load_map
from chatdyn.scene.execute import execute_plans
from chatdyn.scene.generate import GenerateRun, SceneResult, plan_batch, write_results

MAP = "procedural:intersection"
INSTRUCTIONS = [
    "a car turns left at the intersection while a truck goes straight, a bus turns right, a taxi makes a U-turn, "
    "a van is parked, a pedestrian crosses the road, a man walks along the sidewalk while waving and a woman "
    "stands talking on the phone",  # 8 actors
    "a car turns right, a motorcycle goes straight, a truck turns left, a woman pushes a man, a child crosses the road",
    "a taxi picks up a pedestrian while a car overtakes a slow truck",
    "a bus goes straight and a car follows it while two people cross the road, one pats the other",
    "a car yields to a pedestrian crossing the road while a van turns left",
    "a man walks with his arm around a woman's shoulder along the sidewalk while a car slows down",
    "a car turns left",
    "a truck stops before the intersection while a cyclist goes straight and a car turns right and a bus turns left",
]


class Clock:
    """Wall and process-CPU seconds of a block."""

    def __enter__(self):
        self.w, self.c = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall, self.cpu = time.perf_counter() - self.w, time.process_time() - self.c


def bench_size(n: int, graph, duration: float, max_plan: int, device, out_root: Path, with_video: bool = True) -> dict:
    n_plan = n if max_plan <= 0 else min(n, max_plan)
    texts = [INSTRUCTIONS[i % len(INSTRUCTIONS)] for i in range(n_plan)]
    with Clock() as plan_clock:
        planned = plan_batch(texts, MAP, graph, 0, "offline", duration)
    plans = [p for p in planned if hasattr(p, "actors")]
    failed = n_plan - len(plans)
    plans = [plans[i % len(plans)] for i in range(n)]
    actors = sum(len(p.actors) for p in plans)
    vehicles = sum(a.kind == "vehicle" for p in plans for a in p.actors)
    pedestrians = actors - vehicles

    runs = []
    for _ in range(2):  # cold (compiles), then warm
        report: dict = {}
        with Clock() as c:
            scenes = execute_plans(plans, device=device, report=report)
        rep = report["execute"]
        runs.append({"wall": c.wall, "cpu": c.cpu, **{k: v for k, v in rep.seconds.items()}})
    results = [SceneResult(i, p.instruction, s) for i, (p, s) in enumerate(zip(plans, scenes))]
    run = GenerateRun(results, MAP, graph)
    with tempfile.TemporaryDirectory(dir=out_root) as tmp:
        with Clock() as export_clock:
            write_results(run, tmp, video=False, viewer=True, batch=True)
        video = None
        if n == 1 and with_video:
            from chatdyn.scene.video import render_video

            with Clock() as vc:
                path = render_video(scenes[0], graph, Path(tmp) / "scene.mp4")
            video = {"wall": round(vc.wall, 3), "cpu": round(vc.cpu, 3), "file": path.suffix}
    cold, warm = runs
    warm_total = warm["vehicles"] + warm["pedestrians"] + warm["check"] + export_clock.wall
    return {
        "scenes": n, "planned": n_plan, "plan_failures": failed, "actors": actors, "vehicles": vehicles,
        "pedestrians": pedestrians, "pedestrians_executed": bool(rep.pedestrians_executed),
        "pedestrian_reason": rep.pedestrian_reason,
        "planning": {"wall": round(plan_clock.wall, 3), "cpu": round(plan_clock.cpu, 3),
                     "per_scene": round(plan_clock.wall / n_plan, 4)},
        "cold": {k: round(v, 3) for k, v in cold.items()}, "warm": {k: round(v, 3) for k, v in warm.items()},
        "compile": {k: round(max(cold[k] - warm[k], 0.0), 3) for k in ("vehicles", "pedestrians")},
        "export": {"wall": round(export_clock.wall, 3), "cpu": round(export_clock.cpu, 3)},
        "video_one_scene": video,
        "scenes_per_s_warm_excl_planning": round(n / warm_total, 2),
        "scenes_per_s_incl_planning": round(n / (warm_total + plan_clock.wall), 2) if n_plan == n else None,
    }


def end_to_end(duration: float, video: bool, out_root: Path) -> dict:
    """One 8-actor scene through `chatdyn generate` in a fresh process: what a newcomer waits for."""
    with tempfile.TemporaryDirectory(dir=out_root) as tmp:
        cmd = [sys.executable, "-m", "chatdyn.cli", "generate", INSTRUCTIONS[0], "--out", tmp, "--llm", "offline",
               "--duration", str(duration)] + ([] if video else ["--no-video"])
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "COLUMNS": "120"})
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        if proc.returncode != 0:
            raise SystemExit(f"chatdyn generate failed ({proc.returncode}): {proc.stderr[-800:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"video": video, "duration": duration, "wall": round(wall, 2), "cpu": round(cpu, 2)}


def table(rows: list[dict], e2e: list[dict], meta: dict) -> str:
    lines = [f"# Scene generation benchmark ({meta['device']}, {meta['host']}, {meta['cpus']} CPU cores, "
             f"jax {meta['jax']})", "",
             f"Scenes of up to 8 actors, {meta['duration']:g} s at 10 Hz on {MAP}, offline planner. "
             "Seconds are wall time (process CPU time in brackets; the machine is shared).", "",
             "| scenes | planned | actors (veh/ped) | planning | vehicle rollout warm | compile veh "
             "| pedestrians [rollout] | check | export | scenes/s (excl. planning) | scenes/s (incl. planning) |",
             "|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        w = r["warm"]
        lines.append(
            f"| {r['scenes']} | {r['planned']} | {r['actors']} ({r['vehicles']}/{r['pedestrians']}) "
            f"| {r['planning']['wall']:.2f} ({r['planning']['cpu']:.2f}) | {w['vehicles']:.2f} "
            f"| {r['compile']['vehicles']:.2f} "
            f"| {w['pedestrians']:.2f} [{w.get('pedestrian_rollout', float('nan')):.2f}] | {w['check']:.2f} | {r['export']['wall']:.2f} ({r['export']['cpu']:.2f}) "
            f"| {r['scenes_per_s_warm_excl_planning']} | {r['scenes_per_s_incl_planning'] or '-'} |")
    lines.append("")
    lines.append("The pedestrian column is the executor's whole call; in square brackets its batched rollout (physics + "
                 "policy, results copied to the host), the rest is laying frames out per pedestrian.")
    ped = rows[0]
    if not ped["pedestrians_executed"]:
        lines.append(f"Pedestrians were not executed ({ped['pedestrian_reason']}): the pedestrian column is the "
                     "cost of finding that out, not of an MJX rollout.")
    for r in rows:
        if r["video_one_scene"]:
            v = r["video_one_scene"]
            lines.append(f"Bird's-eye video of one scene ({v['file']}): {v['wall']:.1f} s wall ({v['cpu']:.1f} s CPU).")
        if r["planned"] < r["scenes"]:
            lines.append(f"{r['scenes']} scenes: {r['planned']} planned, repeated to fill the batch (planning time is "
                         f"for the {r['planned']}).")
        if r["plan_failures"]:
            lines.append(f"{r['scenes']} scenes: {r['plan_failures']} of {r['planned']} instructions failed to plan "
                         "(error results); planned scenes were repeated in their place for the execution stages.")
    lines.append("")
    lines.append("One scene end to end in a fresh process (`chatdyn generate`, 8 actors: import, plan, compile, "
                 "rollout, files):")
    lines.append("")
    for e in e2e:
        lines.append(f"- {'with' if e['video'] else 'without'} video: {e['wall']:.1f} s wall ({e['cpu']:.1f} s CPU), "
                     f"{e['duration']:g} s scene")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="1,64,1024")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--max-plan", type=int, default=64, help="plan at most this many scenes (0: all)")
    ap.add_argument("--device", default=None)
    ap.add_argument("--no-e2e", action="store_true", help="skip the fresh-process single-scene runs")
    ap.add_argument("--no-video", action="store_true", help="skip timing one scene's video (no matplotlib needed)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    graph = load_map(MAP)
    sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    meta = {"host": platform.node(), "device": str(jax.devices()[0].platform if args.device is None else args.device),
            "cpus": os.cpu_count(), "jax": jax.__version__, "duration": args.duration,
            "load_average": [round(x, 2) for x in os.getloadavg()],
            "command": "python eval/bench_generate.py " + " ".join(argv if argv is not None else sys.argv[1:])}
    rows = []
    for n in sizes:
        r = bench_size(n, graph, args.duration, args.max_plan, args.device, out, with_video=not args.no_video)
        rows.append(r)
        print(json.dumps(r), flush=True)
    e2e = [] if args.no_e2e else [end_to_end(args.duration, False, out), end_to_end(args.duration, True, out)]
    for e in e2e:
        print(json.dumps(e), flush=True)
    meta["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    md = table(rows, e2e, meta)
    print(md)
    (out / "generate_bench.json").write_text(json.dumps({"machine": meta, "sizes": rows, "end_to_end": e2e}, indent=2))
    (out / "generate_bench.md").write_text(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
