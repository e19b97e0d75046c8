"""The `chatdyn` command. Thin: parses flags and calls the layers.

Each layer keeps its sub-command in its own `cli.py` with `register(subparsers)`; user mistakes
(ChatDynError, missing files) print one line and exit 2, `--debug` shows the traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .errors import ChatDynError

# Sub-command modules, in the order `--help` lists them.
COMMANDS = ["chatdyn.map.cli", "chatdyn.plan.cli", "chatdyn.scene.track_cli", "chatdyn.scene.generate_cli", "chatdyn.scene.view_cli",
            "chatdyn.demo"]


# Commands that compile JAX rollouts: they use the persistent compilation cache (compile_cache.py).
COMPILING = ("generate", "track", "demo")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="chatdyn",
        description="Turn language instructions into simulated street-scene dynamics.",
    )
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command in COMPILING:
        from .compile_cache import enable_compile_cache

        enable_compile_cache()
    try:
        return int(args.func(args) or 0)
    except (ChatDynError, FileNotFoundError, IsADirectoryError, PermissionError) as e:
        if args.debug:
            raise
        print(f"chatdyn {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
