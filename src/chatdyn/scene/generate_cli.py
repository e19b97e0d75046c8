"""`chatdyn generate "INSTRUCTION" --map SPEC --out DIR`: plan, execute and export scenes, with a
progress bar over the stages and a summary table at the end.

A file of instructions (`--file F`, or a single argument ending in .txt), one per line (blank lines
and lines starting with # are skipped), runs as one batch into DIR/scene_000, DIR/scene_001, ...
"""

from __future__ import annotations

from pathlib import Path

from ..errors import ChatDynError, PlanError
from ..plan.cli import add_llm_options, llm_from_args
from .track_cli import add_pedestrian_weights_option, pedestrian_params_from

STAGES = (("plan", "planning"), ("vehicles", "vehicle rollout"), ("pedestrians", "pedestrian rollout"),
          ("export", "export"))


def register(sub):
    p = sub.add_parser(
        "generate", help="instructions in, executed scene files out (scene.json/npz, BVH, CSV, video, viewer)",
        description="Plan each instruction on the map, execute all vehicles (and pedestrians, when a pedestrian "
                    "policy is shipped) in batched rollouts, and write the scene files, a bird's-eye video and "
                    "an offline browser viewer. A .txt file of instructions (one per line) runs as a batch "
                    "into DIR/scene_000, DIR/scene_001, ...")
    p.add_argument("instruction", nargs="*", help="the instruction (several words or one quoted string), "
                                                  "or a .txt file with one instruction per line")
    p.add_argument("--file", default=None, help="a text file of instructions, one per line (a batch)")
    p.add_argument("--map", default="procedural:intersection", help="map spec (default procedural:intersection)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--seed", type=int, default=0, help="seed of the first scene (scene i uses seed + i)")
    add_llm_options(p)
    p.add_argument("--device", default=None, help="JAX device for the rollouts: cpu or gpu (default: JAX's choice)")
    p.add_argument("--no-video", action="store_true", help="skip the bird's-eye video (the slowest export)")
    p.add_argument("--no-viewer", action="store_true", help="skip index.html")
    p.add_argument("--video-fps", type=float, default=10.0, help="video frame rate (default 10)")
    add_pedestrian_weights_option(p)
    p.set_defaults(func=run)


def read_instructions(path: str | Path) -> list[str]:
    """Instructions from a text file: one per line; blank lines and '#' comments skipped."""
    path = Path(path)
    if not path.is_file():
        raise ChatDynError(f"{path}: no such instruction file")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ChatDynError(f"{path}: not a UTF-8 text file of instructions") from None
    lines = [ln.strip() for ln in text.splitlines()]
    out = [ln for ln in lines if ln and not ln.startswith("#")]
    if not out:
        raise ChatDynError(f"{path}: no instructions in it (one per line; lines starting with # are comments)")
    return out


def _inputs(args) -> tuple[list[str], bool]:
    """(instructions, is_batch) from the arguments."""
    words = list(args.instruction)
    if args.file and words:
        raise ChatDynError("give either an instruction or --file, not both")
    if args.file:
        return read_instructions(args.file), True
    if len(words) == 1 and words[0].lower().endswith(".txt"):
        return read_instructions(words[0]), True
    if not words:
        raise ChatDynError('no instruction: chatdyn generate "a car turns left" --out DIR (or --file instructions.txt)')
    return [" ".join(words)], False


class _Bar:
    """rich progress over the four stages; a callable(stage, done, total) for generate/write_results."""

    def __init__(self, console):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.progress = Progress(TextColumn("{task.description:<20}"), BarColumn(), MofNCompleteColumn(),
                                 TimeElapsedColumn(), console=console, transient=False)
        self.tasks = {}

    def __enter__(self):
        self.progress.__enter__()
        for stage, label in STAGES:
            self.tasks[stage] = self.progress.add_task(label, total=None, start=False)
        return self

    def __exit__(self, *exc):
        return self.progress.__exit__(*exc)

    def __call__(self, stage: str, done: int, total: int):
        task = self.tasks.get(stage)
        if task is None:
            return
        if not self.progress.tasks[task].started:
            self.progress.start_task(task)
        self.progress.update(task, completed=done, total=total)


def _short(text: str, n: int) -> str:
    return text if len(text) <= n else text[: n - 3].rstrip() + "..."


def summary_table(run, written: list[dict]):
    from rich.table import Table

    table = Table(title=f"{len(run.results)} scene(s) on {run.map}", show_lines=False)
    for col, just, width in (("#", "right", None), ("instruction", "left", 36), ("actors", "right", None),
                             ("veh. run", "right", None), ("ped. run", "right", None), ("labels only", "left", 24),
                             ("result", "left", 40)):
        table.add_column(col, justify=just, overflow="fold", max_width=width)
    for r, w in zip(run.results, written):
        s = r.summary()
        text = _short(r.instruction, 72)
        if not r.ok:
            table.add_row(str(r.index), text, "-", "-", "-", "-", f"[red]error[/red]: {_short(r.error, 80)}")
            continue
        labels = _short(", ".join(s["labels_not_executed"]), 48) or "-"
        result = Path(w["dir"]).name if len(run.results) > 1 else "ok"
        ped = f"{s['pedestrians_executed']}/{s['pedestrians']}" + (f", {s['pedestrians_fallen']} fell"
                                                                    if s["pedestrians_fallen"] else "")
        table.add_row(str(r.index), text, str(s["actors"]), f"{s['vehicles_executed']}/{s['vehicles']}", ped, labels,
                      f"[green]{result}[/green]")
    return table


MAX_NOTES_SHOWN = 8  # every note stays in scene.json and summary.json


def _print_notes(console, result) -> None:
    """What the planner and executors could not do as asked (words not read, starts moved,
    unresolved contacts, ...), scene by scene, so that no such note goes by unseen."""
    from .execute import is_batch_note  # those are printed once for the batch, above

    notes = [(r.index, n) for r in result.results if r.ok for n in r.scene.notes if not is_batch_note(n)]
    if not notes:
        return
    console.print("notes (as in summary.json):")
    for i, n in notes[:MAX_NOTES_SHOWN]:
        console.print(f"  #{i}: {n}", markup=False)
    if len(notes) > MAX_NOTES_SHOWN:
        console.print(f"  ... and {len(notes) - MAX_NOTES_SHOWN} more in summary.json")


def run(args) -> int:
    from rich.console import Console

    from .generate import generate, write_results

    instructions, batch = _inputs(args)
    if args.video_fps <= 0:
        raise ChatDynError(f"--video-fps must be positive, got {args.video_fps:g}")
    pedestrian_params = pedestrian_params_from(args)
    console = Console(stderr=False)
    with _Bar(console) as bar:
        result = generate(instructions, args.map, seed=args.seed, llm=llm_from_args(args), device=args.device,
                          duration=args.duration, pedestrian_params=pedestrian_params, progress=bar)
        if not batch and not result.results[0].ok:
            r = result.results[0]
            raise PlanError(f"'{r.instruction}': {r.error}")
        written = write_results(result, args.out, video=not args.no_video, viewer=not args.no_viewer, batch=batch,
                                video_fps=args.video_fps, progress=bar)
    console.print(summary_table(result, written))
    sec = result.seconds
    console.print(f"time: planning {sec['planning']:.1f} s, vehicle rollout {sec['vehicles']:.1f} s, "
                  f"pedestrian rollout {sec['pedestrians']:.1f} s (first calls include compiling)")
    if result.results and not result.pedestrians_executed and any(
            r.ok and any(a.kind == "pedestrian" for a in r.scene.actors) for r in result.results):
        console.print(f"[yellow]pedestrians were not physically simulated[/yellow]: {result.pedestrian_reason}; "
                      "they follow their planned paths (\"executed\": false in scene.json).")
    if any(r.ok and r.scene.extra.get("labels") for r in result.results):
        console.print("behaviours and interactions are labels from the plan (shown in the video and viewer), "
                      "not physically executed.")
    _print_notes(console, result)
    out = Path(args.out)
    ok = [(r, w) for r, w in zip(result.results, written) if r.ok]
    if ok:
        first = ok[0][1]
        d = Path(first["dir"])
        where = "in each scene folder" if batch else "in"
        console.print(f"scene files {where} {out if batch else d}: scene.json, scene.npz, vehicles.csv, map.json"
                      + (", one .bvh per pedestrian" if first["paths"]["bvh"] else ""))
        if "video" in first["paths"]:
            console.print(f"video:  {first['paths']['video']}")
        if "viewer" in first["paths"]:
            console.print(f"viewer: {first['paths']['viewer']}  (open it in a browser; works offline)")
    console.print(f"summary: {out / 'summary.json'}")
    failed = sum(not r.ok for r in result.results)
    if failed:
        console.print(f"[red]{failed} of {len(result.results)} scene(s) failed[/red] (error.json in their folders)")
        return 2 if failed == len(result.results) else 1
    return 0
