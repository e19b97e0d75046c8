"""`chatdyn plan "INSTRUCTION" --map SPEC --out plan.json [--plot plan.png] [--seed N] [--llm offline|openai]`."""

from __future__ import annotations

import time


def register(sub):
    p = sub.add_parser(
        "plan", help="plan an instruction: agents, keypoints and timed trajectories (plan JSON)",
        description="Turn a language instruction into a plan: every participant with its movement, behaviour, "
                    "dependency and a 10 Hz trajectory (metres, seconds, radians, map frame). Without an LLM "
                    "server (CHATDYN_LLM_BASE_URL) the offline planner answers.")
    p.add_argument("instruction", nargs="+", help="the instruction (several words or one quoted string)")
    p.add_argument("--map", default="procedural:intersection", help="map spec (default procedural:intersection)")
    p.add_argument("--out", required=True, help="output plan .json")
    p.add_argument("--plot", default=None, help="also draw the plan (.png, .svg, .pdf)")
    p.add_argument("--seed", type=int, default=0)
    add_llm_options(p)
    p.set_defaults(func=_plan)


def add_llm_options(p) -> None:
    """--llm, --llm-base-url, --llm-model and --duration, shared by `plan` and `generate`."""
    p.add_argument("--llm", choices=["auto", "offline", "openai"], default="auto",
                   help="offline planner, an OpenAI-compatible server (CHATDYN_LLM_* variables), or auto "
                        "(the server when one is configured)")
    p.add_argument("--llm-base-url", default=None, help="server URL, e.g. http://localhost:8000/v1 (overrides the env)")
    p.add_argument("--llm-model", default=None, help="model name (overrides CHATDYN_LLM_MODEL)")
    p.add_argument("--duration", type=float, default=None, help="scene length in seconds (default 12)")


def llm_from_args(args):
    """The `llm=` argument of the planner for the options of `add_llm_options`."""
    llm = None if args.llm == "auto" else args.llm
    if (args.llm_base_url or args.llm_model) and args.llm != "offline":
        from .llm import LLMConfig

        llm = LLMConfig.from_env(base_url=args.llm_base_url, model=args.llm_model)
    return llm


def _plan(args):
    from ..schema import save_json
    from .planner import DEFAULT_DURATION, plan_scene

    instruction = " ".join(args.instruction)
    t0 = time.perf_counter()
    plan = plan_scene(instruction, args.map, seed=args.seed, llm=llm_from_args(args),
                      duration=args.duration or DEFAULT_DURATION)
    seconds = time.perf_counter() - t0
    out = save_json(plan, args.out)
    parts = [f"{a.id} {a.movement.replace('_', ' ')}" for a in plan.actors]
    print(f"wrote {out}: {len(plan.actors)} actor(s) ({', '.join(parts)}), {plan.duration:.1f} s at dt {plan.dt}, "
          f"planned in {seconds:.2f} s by {plan.extra.get('planner')}")
    for note in plan.notes:
        print(f"note: {note}")
    if args.plot:
        from .draw import draw_plan

        print(f"wrote {draw_plan(plan, args.plot)}")
    return 0
