"""The `shieldopt` command line."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from shieldopt.scenario import MODES


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr and exit code 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="shieldopt", description=(
        "An optimisation-based safety shield for RL drivers on a highway on-ramp merge."))
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    demo = sub.add_parser("demo", help="render one episode of a built-in driver to a GIF",
                          description="Render one episode of the built-in rule-based driver "
                                      "to an animated GIF, headless.")
    demo.add_argument("--mode", choices=sorted(MODES), default="hard", help="traffic mode (default: hard)")
    demo.add_argument("--seed", type=_seed, default=0, help="episode seed (default: 0)")
    demo.add_argument("--out", type=Path, default=Path("results/demo.gif"),
                      help="output GIF (default: results/demo.gif)")
    demo.add_argument("--max-steps", type=_positive_int, default=300,
                      help="policy steps before the episode is cut (default: 300)")
    sub.add_parser("settings", help="list the environment's config keys with defaults and units",
                   description="List every config key of the merging environment, its default and meaning.")
    return parser


def _settings(args) -> int:
    from shieldopt.config import SETTINGS

    width = max(len(k) for k in SETTINGS)
    for key, setting in SETTINGS.items():
        print(f"{key:<{width}}  {setting.default!r}\n{'':<{width}}  {setting.help}")
    return 0


def _demo(args) -> int:
    from shieldopt.demo import render_episode

    result = render_episode(args.mode, args.seed, args.out, max_steps=args.max_steps)
    outcome = "crashed" if result["crashed"] else "merged and finished" if result["success"] else "truncated"
    print(f"wrote {result['out']}: {result['frames']} frames, {args.mode} mode, seed {args.seed}, {outcome}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return {"demo": _demo, "settings": _settings}[args.command](args)
    except (ValueError, OSError) as exc:
        print(f"shieldopt {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"shieldopt {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
