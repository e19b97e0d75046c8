"""The vehicle executor's tables: tracking error by initial speed for ours and every baseline, noise
robustness, ablations, feasibility, obstacles, throughput. Writes eval/results/vehicle.json + .md.

  python eval/vehicle_eval.py [--weights-dir DIR] [--ablation-dir DIR2 [DIR3 ...]] [--n 256] [--out eval/results]

DIR holds ours.msgpack (default: the shipped policy) and, when trained, xu / no_filter / direct /
no_history .msgpack; ours_beyond_grip.msgpack beside ours (the shipped pair by default) makes the
"ours" rows the executor's two-policy tracking: plans that ask for more than the grip go to it.
DIR2 (optional) holds one equal-budget set (ours and its variants trained side by side,
`train_vehicle.py --variants ...`): the ablation table then comes from it, and Xu et al. is judged
against the ours of the same budget. Several such sets (independent runs) give the table as the
mean over runs, each run's mean beside it: differences between variants smaller than the spread
between runs are not findings. Held-out references use seeds disjoint from training and tuning.
"""

from __future__ import annotations

import argparse
import json
import platform
import shlex
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from chatdyn.vehicle import dynamics as dyn
from chatdyn.vehicle import env as E
from chatdyn.vehicle import executor as X
from chatdyn.vehicle.metrics import feasibility, plan_grip_demand
from chatdyn.vehicle.references import Obstacles, add_noise, no_obstacles, random_obstacles, reference_set

SPEEDS = (0, 5, 10, 20)
PAPER = {  # (pos, vel) at 0 / 5 / 10 / 20 m/s, from the issue
    "ours": [(0.059, 0.037), (0.062, 0.041), (0.077, 0.054), (0.106, 0.088)],
    "xu": [(0.075, 0.054), None, None, (0.138, 0.114)],
    "pure_pursuit": [(0.129, 0.103), None, None, (0.231, 0.208)],
}
PAPER_NOISE = {0.0: (0.077, 0.054), 0.01: (0.079, 0.058), 0.03: (0.082, 0.060)}
HORIZON = 100
# Shares "over the lateral-acceleration limit" count steps above 1.05 x the limit: the position-based
# measure mixes two steps' speeds, a few per cent at most for a vehicle at the limit (tested in
# tests/test_vehicle_env.py); a plan's bends beyond grip exceed it by multiples.
LAT_TOL = 1.05


def share_over_lat_accel(f, limit: float) -> float:
    """Share of the judged steps of a `feasibility` result above LAT_TOL x the limit."""
    return float(np.mean(f["lat"][f["ok"]] > LAT_TOL * limit))
CLASSICAL = ("pure_pursuit", "stanley", "lqr", "ilqr", "mpc")
LEARNED = ("ours", "xu", "no_filter", "direct", "no_history", "v1_obs")
BEYOND = "ours_beyond_grip"


def load(weights_dir: Path | None, shipped_default: bool = True):
    """Policies by name from DIR/<name>.msgpack, "ours" defaulting to the shipped tracker. With
    "ours_beyond_grip" beside it (DIR's, or the shipped one beside the shipped tracker) "ours" is the
    executor's pair: plans beyond grip go to that policy, as chatdyn.vehicle.executor does."""
    pols = {}
    for name in (*LEARNED, BEYOND):
        path = (weights_dir / f"{name}.msgpack") if weights_dir else None
        if path is not None and path.exists():
            pols[name] = X.load_policy(path)
    if "ours" not in pols and shipped_default and X.WEIGHTS.exists():
        pols["ours"] = X.load_policy(X.WEIGHTS)
        if BEYOND not in pols and X.BEYOND_GRIP_WEIGHTS.exists():
            pols[BEYOND] = X.load_policy(X.BEYOND_GRIP_WEIGHTS)
    return pols


def beyond_grip_mask(refs) -> np.ndarray:
    """Which references ask for more lateral acceleration than the grip (the executor's test)."""
    xy, h, v, n = (np.asarray(a) for a in (refs.xy, refs.heading, refs.speed, refs.length))
    lim = E.EnvConfig().limits.max_lat_accel
    return np.array([plan_grip_demand(xy[i, :n[i], 0], xy[i, :n[i], 1], h[i, :n[i]], v[i, :n[i]]) > lim
                     for i in range(len(n))])


_CACHE: dict = {}


def run_cached(name, pols, sets, v, tag="main"):
    """`run` on the held-out set of initial speed v, computed once (tables and feasibility share it)."""
    if (tag, name, v) not in _CACHE:
        _CACHE[tag, name, v] = jax.device_get(run(name, pols, sets[v]))
    return _CACHE[tag, name, v]


def run(name, pols, refs, obstacles=None, params=None):
    """Frames of one controller over a batch of references (car unless params given)."""
    n = refs.xy.shape[0]
    vp = jnp.broadcast_to(jnp.asarray(dyn.CAR, jnp.float32), (n, 4)) if params is None else params
    if obstacles is None:  # masked-out obstacles: one compiled rollout serves scenes with and without
        obstacles = jax.tree.map(lambda a: jnp.broadcast_to(a, (n, *a.shape)), no_obstacles(E.EnvConfig().n_obstacles))
    if name in CLASSICAL:
        fn = X.rollout_fn(name, E.EnvConfig(), ())
        return fn({}, refs, vp, obstacles, HORIZON - 1)
    def learned(key):
        params_, meta = pols[key]
        env_cfg, hidden = X.env_config(meta)
        return X.rollout_fn("td3", env_cfg, hidden)(params_, refs, vp, obstacles, HORIZON - 1)

    frames = learned(name)
    if name == "ours" and BEYOND in pols:
        wide = beyond_grip_mask(refs)
        if wide.any():  # as the executor does: those plans are tracked by the beyond-grip policy
            other = learned(BEYOND)
            frames = jax.tree.map(lambda a, b: jnp.where(wide.reshape((-1,) + (1,) * (a.ndim - 1)), b, a),
                                  frames, other)
    return frames


def errors(frames, refs=None):
    """Mean position / speed error over the executed steps (vs `refs` if given, else the env's)."""
    if refs is None:
        return float(jnp.mean(frames["pos_err"][:, 1:])), float(jnp.mean(frames["vel_err"][:, 1:]))
    xy = jnp.stack([frames["x"], frames["y"]], -1)
    return (float(jnp.mean(jnp.linalg.norm(xy - refs.xy, axis=-1)[:, 1:])),
            float(jnp.mean(jnp.abs(frames["speed"] - refs.speed)[:, 1:])))


def throughput(name, pols, refs, repeats=3):
    """Executed tracks (HORIZON frames) per second, batched, after compilation."""
    out = run(name, pols, refs)
    jax.block_until_ready(out)
    t = time.perf_counter()
    for _ in range(repeats):
        jax.block_until_ready(run(name, pols, refs))
    return refs.xy.shape[0] * repeats / (time.perf_counter() - t)


def fmt(pe):
    return f"{pe[0]:.3f}/{pe[1]:.3f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights-dir", type=Path, default=None)
    ap.add_argument("--ablation-dir", type=Path, nargs="+", default=None,
                    help="equal-budget sets (one per independent run) for the ablation table")
    ap.add_argument("--n", type=int, default=256, help="held-out references per initial speed")
    ap.add_argument("--throughput-n", type=int, default=4096)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    ap.add_argument("--skip", default="", help="comma list of controllers to leave out (e.g. ilqr on slow CPUs)")
    args = ap.parse_args(argv)
    t_start = time.time()
    pols = load(args.weights_dir)
    abl_runs = [load(d, shipped_default=False) for d in args.ablation_dir or []]
    abl_pols = abl_runs[0] if abl_runs else None
    if abl_pols and "xu" in abl_pols and "xu" not in pols:  # the baseline row: DIR's xu, else DIR2's
        pols["xu"] = abl_pols["xu"]
    skip = set(filter(None, args.skip.split(",")))
    names = [n for n in ("ours", "xu", *CLASSICAL) if (n in pols or n in CLASSICAL) and n not in skip]
    res = {"command": "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv or sys.argv[1:])]),
           "machine": {"host": platform.node(), "device": str(jax.devices()[0].device_kind),
                       "backend": jax.default_backend(), "jax": jax.__version__},
           "n_per_speed": args.n, "horizon_frames": HORIZON, "vehicle": "car (2.7, 1.8, 0.9, 0.9)",
           "policies": {k: {kk: m.get(kk) for kk in ("command", "variant", "iterations", "wall_s", "device")}
                        for k, (_, m) in pols.items()}}
    if abl_pols:
        meta = lambda run: {k: {kk: m.get(kk) for kk in ("command", "variant", "trained_with", "iterations", "wall_s",
                                                          "device", "selected")} for k, (_, m) in run.items()}
        res["ablation_policies"] = meta(abl_pols)
        res["ablation_runs"] = [{"dir": str(d), "policies": meta(r)} for d, r in zip(args.ablation_dir, abl_runs)]
        if "ours" in abl_pols and "ours" in pols:  # is the ablation's ours the tracker of the main table?
            same = jax.tree.map(lambda x, y: bool(np.array_equal(np.asarray(x), np.asarray(y))),
                                abl_pols["ours"][0], pols["ours"][0])
            res["ablation_ours_is_main"] = all(jax.tree.leaves(same))
    sets = {v: reference_set(90_000 + v, args.n, HORIZON, v0=float(v), min_len=HORIZON) for v in SPEEDS}

    # 1. error by initial speed
    table = {}
    for name in names:
        table[name] = [errors(run_cached(name, pols, sets, v)) for v in SPEEDS]
        print(f"{name:14s} " + "  ".join(fmt(e) for e in table[name]), flush=True)
    res["by_speed"] = {k: {str(v): {"pos": e[0], "vel": e[1]} for v, e in zip(SPEEDS, rows)} for k, rows in table.items()}

    # 2. noise on the planned path (v0 = 10): error vs the noisy plan given, and vs the clean plan
    noise = {}
    for name in [n for n in ("ours", "xu", "mpc", "ilqr", "pure_pursuit") if n in names]:
        noise[name] = {}
        for i, sigma in enumerate((0.0, 0.01, 0.03)):
            noisy = add_noise(sets[10], jax.random.PRNGKey(17 + i), sigma)
            fr = run(name, pols, noisy)
            noise[name][str(sigma)] = {"vs_given": errors(fr), "vs_clean": errors(fr, sets[10])}
    res["noise"] = noise

    # 3. ablations (all speeds); with several runs, the mean over them of the variants every run has
    def ablation_table(src, tag):
        out = {}
        for name in [n for n in LEARNED if n in src]:
            rows = (table.get(name) if tag == "main" else None) or [errors(run_cached(name, src, sets, v, tag))
                                                                     for v in SPEEDS]
            out[name] = {str(v): {"pos": e[0], "vel": e[1]} for v, e in zip(SPEEDS, rows)}
            out[name]["mean"] = {"pos": float(np.mean([e[0] for e in rows])), "vel": float(np.mean([e[1] for e in rows]))}
        return out

    per_run = [ablation_table(r, f"ablation{i}") for i, r in enumerate(abl_runs)] or [ablation_table(pols, "main")]
    shared = [n for n in per_run[0] if all(n in t for t in per_run)]
    abl = {n: {k: {q: float(np.mean([t[n][k][q] for t in per_run])) for q in ("pos", "vel")} for k in per_run[0][n]}
           for n in shared}
    res["ablation"] = abl
    if len(abl_runs) > 1:
        for r, t in zip(res["ablation_runs"], per_run):
            r["table"] = t

    # 4. feasibility of the output vs the raw plan (all speeds pooled)
    lim = dyn.Limits()
    params = np.asarray(dyn.CAR)
    beta_max = float(np.arctan(params[3] / (params[2] + params[3]) * np.tan(lim.max_steer)))
    kappa_max = float(np.sin(beta_max) / params[3])
    feas = {"limits": {"max_curvature": kappa_max, "max_lat_accel": lim.max_lat_accel, "max_slip": beta_max}}
    allref = {k: np.concatenate([np.asarray(getattr(sets[v], k)) for v in SPEEDS]) for k in ("xy", "heading", "speed")}
    plan_f = feasibility(allref["xy"][..., 0], allref["xy"][..., 1], allref["heading"], allref["speed"])
    outs = {"plan": plan_f}
    for name in [n for n in ("ours", "mpc", "xu") if n in names]:
        frs = [run_cached(name, pols, sets, v) for v in SPEEDS]
        cat = {k: np.concatenate([np.asarray(f[k]) for f in frs]) for k in ("x", "y", "heading", "speed")}
        outs[name] = feasibility(cat["x"], cat["y"], cat["heading"], cat["speed"])
    for k, f in outs.items():
        feas[k] = {m: f[m] for m in ("max_curvature", "p99_curvature", "max_lat_accel", "p99_lat_accel", "max_slip")}
        feas[k]["share_over_curvature"] = float(np.mean(f["curv"][f["ok"]] > kappa_max * 1.01))
        feas[k]["share_over_lat_accel"] = share_over_lat_accel(f, lim.max_lat_accel)
    res["feasibility"] = feas

    # 4b. beyond grip: plans whose speeds ignore the bends (no curve speed cap), v0 = 10 and 20
    stress = {"plan": {}}
    for v in (10, 20):
        refs_u = reference_set(92_000 + v, args.n, HORIZON, v0=float(v), min_len=HORIZON, uncapped_share=1.0)
        pf = feasibility(np.asarray(refs_u.xy[..., 0]), np.asarray(refs_u.xy[..., 1]), np.asarray(refs_u.heading),
                         np.asarray(refs_u.speed))
        stress["plan"][str(v)] = {"p99_lat_accel": pf["p99_lat_accel"],
                                  "share_over_lat_accel": share_over_lat_accel(pf, lim.max_lat_accel)}
        for name in [n for n in ("ours", "mpc", "pure_pursuit") if n in names]:
            fr = jax.device_get(run(name, pols, refs_u))
            ff = feasibility(fr["x"], fr["y"], fr["heading"], fr["speed"])
            pos, vel = errors(fr)
            stress.setdefault(name, {})[str(v)] = {
                "pos": pos, "vel": vel, "p99_lat_accel": ff["p99_lat_accel"],
                "share_over_lat_accel": share_over_lat_accel(ff, lim.max_lat_accel)}
    res["beyond_grip"] = stress
    if BEYOND in pols:  # how many plans the executor's grip test hands to the beyond-grip policy
        res["ours_pair"] = {
            "held_out": {str(v): float(beyond_grip_mask(sets[v]).mean()) for v in SPEEDS},
            "beyond_grip_sets": {str(v): float(beyond_grip_mask(reference_set(92_000 + v, args.n, HORIZON, v0=float(v),
                                                                               min_len=HORIZON, uncapped_share=1.0)).mean())
                                 for v in (10, 20)}}

    # 5. obstacles beside the path (v0 = 10): tracking error and min clearance, with / without the obstacles
    refs = sets[10]
    obst = jax.vmap(lambda k, r: random_obstacles(k, r, 4, 4))(jax.random.split(jax.random.PRNGKey(5), args.n), refs)
    obst = Obstacles(obst.xy, obst.radius, jnp.ones_like(obst.mask))
    obs_res = {}
    for name in [n for n in ("ours", "mpc") if n in names]:
        with_o = run(name, pols, refs, obst)
        without = run(name, pols, refs)
        xy = jnp.stack([without["x"], without["y"]], -1)
        d = jnp.linalg.norm(xy[:, :, None] - obst.xy[:, None], axis=-1) - obst.radius[:, None] - 0.5 * dyn.CAR[1]
        obs_res[name] = {"with": {"pos": errors(with_o)[0], "min_clearance": float(jnp.min(with_o["clearance"])),
                                  "mean_min_clearance": float(jnp.mean(jnp.min(with_o["clearance"], axis=1)))},
                         "without": {"pos": errors(without)[0], "min_clearance": float(jnp.min(d)),
                                     "mean_min_clearance": float(jnp.mean(jnp.min(d, axis=(1, 2))))}}
    res["obstacles"] = obs_res

    # 6. throughput: executed 10 s tracks per second, batched
    big = reference_set(91_000, args.throughput_n, HORIZON, v0=10.0, min_len=HORIZON)
    res["throughput_tracks_per_s"] = {n: throughput(n, pols, big) for n in ("ours", "mpc", "ilqr") if n in names}

    # targets from the issue
    tg = {}
    if "ours" in table:
        ours = table["ours"]
        tg["ours <= 0.8 x paper (every cell)"] = all(o[0] <= 0.8 * p[0] and o[1] <= 0.8 * p[1]
                                                    for o, p in zip(ours, PAPER["ours"]))
        tg["ours <= 0.8 x paper (position, every speed)"] = all(o[0] <= 0.8 * p[0] for o, p in zip(ours, PAPER["ours"]))
        tg["ours <= 0.8 x paper (speed, every speed)"] = all(o[1] <= 0.8 * p[1] for o, p in zip(ours, PAPER["ours"]))
        others = [n for n in table if n not in ("ours", "mpc")]
        tg["better than every baseline but MPC (pos, every speed)"] = all(
            ours[i][0] < table[n][i][0] for n in others for i in range(len(SPEEDS)))
        if "mpc" in table:
            tg["within 1.5 x MPC (pos, every speed)"] = all(ours[i][0] <= 1.5 * table["mpc"][i][0] for i in range(len(SPEEDS)))
            thr = res["throughput_tracks_per_s"]
            res["throughput_ratio_ours_over_mpc"] = thr.get("ours", 0) / thr.get("mpc", np.inf)
            tg["throughput >= 1000 x MPC"] = thr.get("ours", 0) >= 1000 * thr.get("mpc", np.inf)
            tg["noise 0.03: better than MPC"] = noise["ours"]["0.03"]["vs_given"][0] < noise["mpc"]["0.03"]["vs_given"][0]
    if abl_pols and "ours" in abl and "xu" in abl:  # in every run, not only on average
        tg["better than Xu et al. at equal budget (ablation table, pos, every speed)"] = all(
            t["ours"][str(v)]["pos"] < t["xu"][str(v)]["pos"] for t in per_run for v in SPEEDS)
    res["targets"] = tg
    res["wall_s"] = round(time.time() - t_start, 1)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "vehicle.json").write_text(json.dumps(res, indent=2))
    md = render(res, table)
    (args.out / "vehicle.md").write_text(md)
    print(md)
    return 0


def render(res, table) -> str:
    L = ["# Vehicle executor evaluation", "", f"Command: `{res['command']}`", "",
         f"Machine: {res['machine']}", "",
         f"Held-out: {res['n_per_speed']} planner-interpolated random keypoint paths per initial speed, "
         f"{res['horizon_frames']} frames at 0.1 s, {res['vehicle']}; cells are mean position error (m) / "
         "mean speed error (m/s) over all steps.", "",
         "## Tracking error by initial speed", "", "| method | 0 m/s | 5 m/s | 10 m/s | 20 m/s |", "|---|---|---|---|---|"]
    for name, rows in table.items():
        L.append(f"| {name} | " + " | ".join(fmt(e) for e in rows) + " |")
    for name, rows in PAPER.items():
        L.append(f"| paper: {name} | " + " | ".join(fmt(e) if e else "–" for e in rows) + " |")
    if "ours_pair" in res:
        pair = res["ours_pair"]
        L += ["", "`ours` is the executor's pair of policies: plans that ask for more lateral acceleration than the "
              "grip go to the beyond-grip policy (share of plans: held-out " +
              ", ".join(f"{100 * x:.0f} %" for x in pair["held_out"].values()) + "; beyond-grip sets " +
              ", ".join(f"{100 * x:.0f} %" for x in pair["beyond_grip_sets"].values()) + "), the rest to the tracker."]
    L += ["", "## Noise on the planned path (v0 = 10 m/s)", "",
          "| method | σ=0 | σ=0.01 | σ=0.03 | σ=0.03 vs clean plan |", "|---|---|---|---|---|"]
    for name, d in res["noise"].items():
        L.append(f"| {name} | " + " | ".join(fmt(d[s]["vs_given"]) for s in ("0.0", "0.01", "0.03"))
                 + f" | {fmt(d['0.03']['vs_clean'])} |")
    L.append("| paper: ours | " + " | ".join(fmt(v) for v in PAPER_NOISE.values()) + " | – |")
    L += ["", "## Ablations (pos/vel)", ""]
    runs = res.get("ablation_runs", [])
    for i, r in enumerate(runs):
        p = next(iter(r["policies"].values()))
        first = "the tracker of the tables above" if res.get("ablation_ours_is_main") else "not the tracker above"
        L += [f"{'Run ' + str(i + 1) + ': e' if len(runs) > 1 else 'E'}qual budget: all rows trained side by side in one "
              f"vmapped run (`{p['command']}`), {p['iterations']} iterations each on {p['device']}"
              + (f"; its `ours` is {first}." if i == 0 else ".")]
    if runs:
        L += [""]
    if len(runs) > 1:
        L += [f"Mean over the {len(runs)} runs; the last columns are each run's mean over speeds.", ""]
    head = " | ".join(f"run {i + 1}" for i in range(len(runs))) if len(runs) > 1 else ""
    L += ["| variant | 0 | 5 | 10 | 20 | mean |" + (f" {head} |" if head else ""),
          "|---|---|---|---|---|---|" + "---|" * (len(runs) if head else 0)]
    for name, d in res["ablation"].items():
        row = f"| {name} | " + " | ".join(f"{d[k]['pos']:.3f}/{d[k]['vel']:.3f}" for k in ("0", "5", "10", "20", "mean"))
        if head:
            row += " | " + " | ".join(f"{r['table'][name]['mean']['pos']:.3f}/{r['table'][name]['mean']['vel']:.3f}"
                                      for r in runs)
        L.append(row + " |")
    f = res["feasibility"]
    L += ["", "## Feasibility (all speeds pooled)", "",
          f"Limits: curvature {f['limits']['max_curvature']:.3f} 1/m, lateral acceleration {f['limits']['max_lat_accel']} m/s², "
          f"slip {f['limits']['max_slip']:.3f} rad.", "",
          "| track | max κ | p99 κ | share κ>limit | max a_lat | p99 a_lat | share a_lat>1.05 limit | max slip |", "|---|---|---|---|---|---|---|---|"]
    for k, d in f.items():
        if k == "limits":
            continue
        L.append(f"| {k} | {d['max_curvature']:.3f} | {d['p99_curvature']:.3f} | {d['share_over_curvature']:.4f} | "
                 f"{d['max_lat_accel']:.2f} | {d['p99_lat_accel']:.2f} | {d['share_over_lat_accel']:.4f} | {d['max_slip']:.3f} |")
    if "beyond_grip" in res:
        g = res["beyond_grip"]
        L += ["", "## Beyond grip: plans whose speeds ignore the bends", "",
              "The same kind of keypoint paths timed without the planner's curve speed cap, so their bends "
              "ask for more lateral acceleration than the tyres give; cells: pos/vel error, p99 lateral "
              "acceleration (m/s²), share of steps over 1.05 x the limit.", "",
              "| track | v0 = 10 m/s | v0 = 20 m/s |", "|---|---|---|"]
        for k, d in g.items():
            cell = lambda e: (f"{e['pos']:.3f}/{e['vel']:.3f}, " if "pos" in e else "") + \
                f"{e['p99_lat_accel']:.1f}, {e['share_over_lat_accel']:.3f}"  # noqa: E731
            L.append(f"| {k} | {cell(d['10'])} | {cell(d['20'])} |")
    L += ["", "## Obstacles beside the path (4 per scene, v0 = 10 m/s)", "",
          "| method | pos err with | min clearance with | mean min clearance with | pos err without | min clearance without | mean min clearance without |",
          "|---|---|---|---|---|---|---|"]
    for k, d in res["obstacles"].items():
        L.append(f"| {k} | {d['with']['pos']:.3f} | {d['with']['min_clearance']:.2f} | {d['with']['mean_min_clearance']:.2f} | "
                 f"{d['without']['pos']:.3f} | {d['without']['min_clearance']:.2f} | {d['without']['mean_min_clearance']:.2f} |")
    L += ["", "## Throughput (10 s tracks per second, batched)", ""]
    L += [f"- {k}: {v:,.0f}" for k, v in res["throughput_tracks_per_s"].items()]
    if "throughput_ratio_ours_over_mpc" in res:
        L += [f"- ours / mpc: {res['throughput_ratio_ours_over_mpc']:.1f} x"]
    L += ["", "## Targets (issue 4)", ""] + [f"- {'PASS' if v else 'FAIL'}: {k}" for k, v in res["targets"].items()]
    L += ["", f"Evaluation wall time {res['wall_s']} s."]
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    sys.exit(main())
