"""results/shield/guarantee.md from the runs of scripts/shield_guarantee.sh.

    python scripts/guarantee_table.py [--dir results/shield/guarantee] [--out results/shield/guarantee.md]
                                      [--headline REV ...]

With --headline, the table opens with the runs made at those code revisions alone (commits
whose shieldopt/ is the same), one row per mode, drivers, policy and shield, its seeds'
episodes added up: the shield as it stands, apart from the history below it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

COLUMNS = ("drivers", "policy", "shield (bounds)", "episodes (verify seed)", "collisions", "refuted / certified", "dead ends (causes)", "backups",
           "merge success", "step-limit episodes", "avg speed [m/s]", "interventions / decisions", "code (git)")


def shield_label(summary: dict) -> str:
    """The shield and the bounds it certified for, as the tables name them."""
    return summary["shield"] if summary["shield"] == "none" else f"{summary['shield']} ({summary.get('bounds', 'nominal')})"


def row(summary: dict) -> list[str]:
    (mode, m), = summary["modes"].items()
    causes = ", ".join(f"{k} {v}" for k, v in sorted(m.get("dead_end_causes", {}).items())) or "-"
    shield = shield_label(summary)
    # who was changing lanes at each crash with a vehicle (runs before this count have none)
    changers = ", ".join(f"{k} {v}" for k, v in sorted(m.get("collision_lane_changers", {}).items()))
    notes = [f"lane changer: {changers}"] if changers else []
    if m.get("collisions_by_late_brakers"):  # outside the claim: scripts/standing_car.py
        notes.append(f"{m['collisions_by_late_brakers']} rear-ended standing by a late braker")
    collisions = f"{m['collisions']} ({'; '.join(notes)})" if notes else str(m["collisions"])
    return [summary.get("drivers", "nominal"), summary["policy"], shield, f"{m['episodes']} {mode}, seed {summary['seed']}", collisions,
            _refuted(summary, m), f"{m.get('dead_ends', 0)} ({causes})", str(m.get("backups", 0)),
            f"{m['success_rate']:.2f}", _step_limits(m), f"{m['avg_speed']:.2f}",
            f"{m['interventions']} / {m['decisions']}", summary["provenance"]["git"]]


def _refuted(summary: dict, m: dict) -> str:
    """Refuted of certified, or that a RECHECK=0 run did not re-check."""
    if not summary.get("rechecked", True):
        return f"not re-checked / {m['certified']}"
    outside = m.get("refuted_outside_claim")  # by a driver who broke a rule the bounds declare (shieldopt.claim)
    return f"{m['violations']} / {m['certified']}" + (f" (and {outside} outside the claim)" if outside else "")


def _step_limits(m: dict) -> str:
    """Step-limit episodes, with how many followed HDV-HDV crashes (runs before that count say nothing)."""
    n = m.get("step_limit_episodes")
    if n is None:
        return "-"
    after = m.get("step_limit_episodes_after_hdv_crashes")
    return f"{n} ({after} after HDV crashes)" if n and after is not None else str(n)


def _grouped(summaries: list[dict], key) -> dict[tuple, list[tuple[dict, dict]]]:
    """(summary, its one mode's figures with `rechecked`) per key(summary, mode), in the summaries' order."""
    groups: dict[tuple, list[tuple[dict, dict]]] = {}
    for summary in summaries:
        (mode, m), = summary["modes"].items()
        groups.setdefault(key(summary, mode), []).append((summary, dict(m, rechecked=summary.get("rechecked", True))))
    return groups


def _refuted_total(ms: list[dict]) -> str:
    """Refuted of certified, added up over the re-checked runs."""
    return (f"{sum(m['violations'] for m in ms if m['rechecked'])} / {sum(m['certified'] for m in ms if m['rechecked'])}"
            + _outside_total(ms))


def totals(summaries: list[dict]) -> list[str]:
    """One line per mode, kind of driver, shield and code revision: the runs' episodes and outcomes added up."""
    groups = _grouped(summaries, lambda s, mode: (mode, s.get("drivers", "nominal"), shield_label(s), s["provenance"]["git"]))
    head = ("mode", "drivers", "shield (bounds)", "code (git)", "episodes", "collisions (by late brakers)", "episodes re-checked",
            "refuted / certified (re-checked runs)",
            "dead ends", "step-limit episodes")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (mode, drivers, shield, git), runs in groups.items():
        ms = [m for _, m in runs]
        lines.append("| " + " | ".join([mode, drivers, shield, git, str(sum(m["episodes"] for m in ms)),
                                        _collisions_total(ms),
                                        str(sum(m["episodes"] for m in ms if m["rechecked"])),
                                        _refuted_total(ms),
                                        str(sum(m.get("dead_ends", 0) for m in ms)),
                                        str(sum(m.get("step_limit_episodes", 0) for m in ms))]) + " |")
    return lines


def headline(summaries: list[dict], revisions: list[str]) -> list[str]:
    """The runs at `revisions`, added up per mode, drivers, policy and shield."""
    groups = _grouped([s for s in summaries if s["provenance"]["git"] in revisions],
                      lambda s, mode: (mode, s.get("drivers", "nominal"), s["policy"], shield_label(s)))
    head = ("mode", "drivers", "policy", "shield (bounds)", "episodes (seeds)", "collisions (by late brakers)",
            "episodes re-checked", "refuted / certified", "dead ends", "merge success", "step-limit episodes",
            "avg speed [m/s]", "interventions / decisions")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (mode, drivers, policy, shield), runs in groups.items():
        ms = [m for _, m in runs]
        episodes = sum(m["episodes"] for m in ms)
        steps = sum(m["decisions"] for m in ms)
        # speeds are per step: weight each run by its steps (without a shield there are no decisions to count)
        weights = [m["decisions"] or m["mean_length"] * m["episodes"] for m in ms]
        speed = sum(m["avg_speed"] * w for m, w in zip(ms, weights)) / sum(weights)
        seeds = ", ".join(str(s["seed"]) for s, _ in runs)
        lines.append("| " + " | ".join([
            mode, drivers, policy, shield, f"{episodes} ({seeds})", _collisions_total(ms),
            str(sum(m["episodes"] for m in ms if m["rechecked"])), _refuted_total(ms),
            str(sum(m.get("dead_ends", 0) for m in ms)),
            f"{round(sum(m['success_rate'] * m['episodes'] for m in ms))} / {episodes}",
            _step_limits_total(ms), f"{speed:.2f}",
            f"{sum(m['interventions'] for m in ms)} / {steps}"]) + " |")
    return lines


def _step_limits_total(ms: list[dict]) -> str:
    """Step-limit episodes added up, with how many followed HDV-HDV crashes where every run counted them."""
    n = sum(m.get("step_limit_episodes", 0) for m in ms)
    after = [m.get("step_limit_episodes_after_hdv_crashes") for m in ms]
    return f"{n} ({sum(after)} after HDV crashes)" if n and None not in after else str(n)


def _outside_total(ms: list[dict]) -> str:
    outside = sum(m.get("refuted_outside_claim", 0) for m in ms if m["rechecked"])
    return f" (and {outside} outside the claim)" if outside else ""


def _collisions_total(ms: list[dict]) -> str:
    """The collisions added up, with those outside the claim (by late brakers) where runs counted them."""
    total = sum(m["collisions"] for m in ms)
    counted = [m["collisions_by_late_brakers"] for m in ms if "collisions_by_late_brakers" in m]
    return f"{total} ({sum(counted)})" if counted and len(counted) == len(ms) else str(total)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dir", type=Path, default=Path("results/shield/guarantee"))
    parser.add_argument("--out", type=Path, default=Path("results/shield/guarantee.md"))
    parser.add_argument("--headline", nargs="+", metavar="REV",
                        help="code revisions of the shield as it stands: their runs open the table, added up")
    args = parser.parse_args(argv)
    summaries = [json.loads(p.read_text()) for p in args.dir.glob("*/*/summary.json")]
    order = ["hard", "medium", "easy"]
    summaries.sort(key=lambda s: (order.index(next(iter(s["modes"]))), s.get("drivers", "nominal"), s["policy"],
                                  s["shield"] != "optimisation",
                                  s["shield"], s.get("bounds", "nominal"), s["seed"]))
    if not summaries:
        print(f"no summary.json under {args.dir}", file=sys.stderr)
        return 2
    lines = ["# The certificate as a guarantee: T_n = 7",
             "",
             "The shield's bounds say whom its certificates hold for: `family-safe` (the default since the "
             "safe-entry rule, after 5f1bd92), every driver in SPEC §6.3's box whose MOBIL keeps clear of the ego and "
             "enters a lane only where braking can stop every car in time; `family-clear` (the default "
             "before), those that keep clear; `family`, the whole box; or "
             "`nominal`, highway-env's default driver (the shield before issue 17). No claim covers a "
             "driver whose own IDM rear-ends a standing car (`scripts/standing_car.py`): the collisions "
             "with such a driver behind the standing ego are counted apart, as by late brakers, where a "
             "run counted them (code from 4164c15 on). Unless a row says not re-checked (a `RECHECK=0` run), every certificate is re-checked against highway-env's vehicle logic from a copy of the state "
             "(with family drivers, the copy keeps each HDV's sampled parameters). Made by "
             "`bash scripts/shield_guarantee.sh && python scripts/guarantee_table.py`; each run's command "
             "is in its summary.json.",
             ""]
    if args.headline:
        lines += [f"## The shield as it stands ({', '.join(args.headline)})", "",
                  "Each row adds up its runs' seeds (verify's stream); the per-run rows are under \"Each run\".", ""]
        lines += headline(summaries, args.headline) + [""]
    lines += ["## Totals by code revision", ""] + totals(summaries) + ["", "## Each run", "",
             "| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(row(s)) + " |" for s in summaries]
    args.out.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out} ({len(summaries)} runs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
