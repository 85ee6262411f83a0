"""The `shieldopt` command line."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from shieldopt.scenario import BOUND_KINDS, DEFAULT_BOUNDS, DRIVER_KINDS, MODES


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

    demo = sub.add_parser("demo", help="render one episode of an agent under the shield to a GIF",
                          description="Render one episode to an animated GIF, headless: by default the shipped "
                                      "Safe SACD agent under the optimisation shield, with every candidate's "
                                      "predicted roll-out, the certified margin and the shield's interventions.")
    demo.add_argument("--mode", choices=sorted(MODES), default="hard", help="traffic mode (default: hard)")
    demo.add_argument("--seed", type=_seed, default=0, help="episode seed (default: 0)")
    demo.add_argument("--policy", default="safe-sacd", metavar="safe-sacd|rule|idle|random|faster|PATH",
                      help="the driver: the shipped agent, the rule-based driver, a scripted policy or a "
                           "weights or checkpoint file (default: safe-sacd)")
    demo.add_argument("--shield", choices=["heuristic", "optimisation", "none"], default="optimisation",
                      help="shield to run (default: optimisation)")
    demo.add_argument("--out", type=Path, default=Path("runs/demo.gif"),
                      help="output GIF (default: runs/demo.gif, git-ignored)")
    demo.add_argument("--max-steps", type=_positive_int, default=300,
                      help="policy steps before the episode is cut (default: 300)")
    verify = sub.add_parser(
        "verify", help="run a policy under a shield and check every margin certificate",
        description="Run episodes of a policy under a shield, re-check every decision's margin "
                    "certificate against highway-env's own simulation, print a table per mode and write "
                    "certificates.jsonl and summary.json. Exit status: 0 no certificate violated, "
                    "1 some certificate violated, 2 bad input.")
    verify.add_argument("--mode", choices=[*sorted(MODES), "all"], default="all",
                        help="traffic mode, or all three (default: all)")
    verify.add_argument("--episodes", type=_positive_int, default=3, help="episodes per mode (default: 3)")
    verify.add_argument("--seed", type=_seed, default=0, help="base seed of verify's own episode seed stream (default: 0)")
    verify.add_argument("--shield", choices=["heuristic", "optimisation", "none"], default="optimisation",
                        help="shield to run (default: optimisation)")
    verify.add_argument("--horizon", type=_positive_int, default=7, help="prediction horizon T_n (default: 7)")
    verify.add_argument("--drivers", choices=list(DRIVER_KINDS), default="nominal",
                        help="the HDVs' parameters: highway-env's (nominal) or drawn per vehicle from the "
                             "family of SPEC §6.3, whose MOBIL also keeps clear (family-clear) or also enters "
                             "only where braking can stop every car in time (family-safe) (default: nominal)")
    verify.add_argument("--bounds", choices=list(BOUND_KINDS), default=DEFAULT_BOUNDS,
                        help="whom the shield's certificates hold for: family-clear (every driver in the family's "
                             "box whose MOBIL keeps clear of the ego), family-safe (those of them that also enter "
                             "only where braking can stop every car in time), family (the whole box) or nominal "
                             f"(highway-env's driver) (default: {DEFAULT_BOUNDS})")
    verify.add_argument("--policy", default="safe-sacd", metavar="safe-sacd|rule|idle|random|faster|PATH",
                        help="the shipped trained Safe SACD agent, the rule-based driver, a scripted policy, a weights file (.npz) "
                             "or a training checkpoint (model.pt, needs the agents extra) (default: safe-sacd)")
    verify.add_argument("--out", type=Path, default=None,
                        help="folder for certificates.jsonl and summary.json (default: runs/verify, git-ignored)")
    verify.add_argument("--tolerance", type=float, default=0.5,
                        help="a certificate is violated when the re-check falls short of it by more than this [m], "
                             "or 5%% of the margin if larger (default: 0.5)")
    verify.add_argument("--no-recheck", action="store_true",
                        help="skip the simulator re-check (faster; no violations are counted)")
    verify.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")

    sub.add_parser("settings", help="list the environment's config keys with defaults and units",
                   description="List every config key of the merging environment, its default and meaning.")
    return parser


def _settings(args) -> int:
    from shieldopt.config import SETTINGS

    width = max(len(k) for k in SETTINGS)
    for key, setting in SETTINGS.items():
        print(f"{key:<{width}}  {setting.default!r}\n{'':<{width}}  {setting.help}")
    return 0


def _verify(args) -> int:
    import json
    import math

    from shieldopt.verify import DEFAULT_OUT, VerifyConfig, format_table, run

    if not math.isfinite(args.tolerance) or args.tolerance < 0:
        raise ValueError(f"--tolerance must be a non-negative number, got {args.tolerance}")
    out = args.out or DEFAULT_OUT
    modes = tuple(sorted(MODES, key=["easy", "medium", "hard"].index)) if args.mode == "all" else (args.mode,)
    cfg = VerifyConfig(modes=modes, episodes=args.episodes, seed=args.seed, shield=args.shield,
                       horizon=args.horizon, policy=args.policy, out=out, recheck=not args.no_recheck,
                       tolerance=args.tolerance, drivers=args.drivers, bounds=args.bounds)
    summary = run(cfg)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_table(summary))
        print(f"wrote {out / 'certificates.jsonl'} and {out / 'summary.json'}")
    return 1 if summary["violations"] else 0


def _demo(args) -> int:
    from shieldopt.demo import render_episode

    result = render_episode(args.mode, args.seed, args.out, max_steps=args.max_steps, policy=args.policy,
                            shield=args.shield)
    outcome = "crashed" if result["crashed"] else "merged and finished" if result["success"] else "truncated"
    shielded = f", {result['interventions']} of {result['decisions']} decisions changed by the shield" \
        if args.shield != "none" else ""
    print(f"wrote {result['out']}: {result['frames']} frames, {args.mode} mode, seed {args.seed}, {outcome}{shielded}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run one command; returns the exit status (never raises SystemExit, so tests can call it in-process)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, or a usage error already printed on one line
        return int(exc.code or 0)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return {"demo": _demo, "settings": _settings, "verify": _verify}[args.command](args)
    except (ValueError, OSError) as exc:
        print(f"shieldopt {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"shieldopt {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
