"""`chatdyn track plan.json --out tracked.json`: execute a plan's vehicles and pedestrians.

It lives above both executors (they never import each other): the vehicle executor's flags, plus the
pedestrian policy; execution is `scene.execute.execute_plans`, the same path `chatdyn generate` takes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import ChatDynError
from ..schema import load_plan, save_json


def register(sub) -> None:
    from ..vehicle import cli as vehicle_cli

    vehicle_cli.register(sub)  # the `track` parser with the vehicle flags
    p = sub.choices["track"]
    p.description = ("Execute a plan JSON: every vehicle with the TD3 policy (or a classical controller) on the "
                     "bicycle model, every pedestrian with the MJX humanoid policy when one is available; write "
                     "the plan with executed `frames` added.")
    add_pedestrian_weights_option(p)
    p.set_defaults(func=run)


def add_pedestrian_weights_option(p: argparse.ArgumentParser) -> None:
    """--pedestrian-weights, shared by `track` and `generate`."""
    p.add_argument("--pedestrian-weights", type=Path, default=None,
                   help="a pedestrian policy file or training checkpoint (default: the shipped hierarchical one; "
                        "src/chatdyn/pedestrian/weights/direct_pd.msgpack is its direct-PD teacher)")


def pedestrian_params_from(args: argparse.Namespace):
    """The policy --pedestrian-weights names, read now (a bad file fails before any planning), or None."""
    if args.pedestrian_weights is None:
        return None
    from ..pedestrian.executor import load_policy

    return load_policy(args.pedestrian_weights)


def run(args: argparse.Namespace) -> int:
    from ..vehicle.executor import load_policy as load_vehicle_policy
    from .execute import execute_plans

    plan = load_plan(args.plan)
    if args.out.resolve() == args.plan.resolve():
        raise ChatDynError(f"--out {args.out} would overwrite the input plan")
    vehicle_params = args.controller
    if args.controller == "td3":
        vehicle_params = load_vehicle_policy(args.weights) if args.weights is not None else None
    pedestrian_params = pedestrian_params_from(args)
    report: dict = {}
    (tracked,) = execute_plans([plan], vehicle_params=vehicle_params, pedestrian_params=pedestrian_params,
                               report=report)
    save_json(tracked, args.out)
    for a in tracked.actors:
        if a.kind == "vehicle" and a.frames is not None and "executor" in a.extra:
            e = a.extra["executor"]
            print(f"{a.id}: {len(a.frames['t'])} frames, mean position error {e['mean_pos_err']:.3f} m, "
                  f"speed error {e['mean_vel_err']:.3f} m/s")
        elif a.kind == "pedestrian":
            done = a.extra.get("executed", a.frames is not None and "body_pos" in a.extra)
            e = a.extra.get("executor", {})
            how = "".join([f", mean following error {e['mean_follow_err']:.3f} m" if "mean_follow_err" in e else "",
                           ", fell" if e.get("fell") else "", f", upright on retry {e['try']}" if e.get("try") else ""])
            print(f"{a.id}: " + (f"{len(a.frames['t'])} frames at 30 Hz{how}" if done else "not executed"))
    for note in tracked.notes:
        print(f"note: {note}")
    print(f"wrote {args.out}")
    return 0
