"""`shieldopt verify`: run a policy under a shield and check every margin certificate.

Each decision's certificate is re-checked against an independent roll-out of
highway-env's own vehicle models from a copy of the state (`shieldopt.recheck`).
Writes `certificates.jsonl` (one object per decision) and `summary.json`.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shieldopt import make_env, seeds
from shieldopt.claim import outside_claim
from shieldopt.collisions import classify_collision, lane_changer, rear_ended_by_a_late_braker
from shieldopt.drivers import POLICIES, Policy
from shieldopt.io import atomic_write_json, publish
from shieldopt.policy import MLPPolicy
from shieldopt.provenance import provenance
from shieldopt.recheck import DEFAULT_TOLERANCE, LATERAL_TOLERANCE, RELATIVE_TOLERANCE, recheck
from shieldopt.scenario import BOUND_KINDS, DEFAULT_BOUNDS, DRIVER_KINDS, MODES
from shieldopt.shield import Shield
from shieldopt.stats import wilson_interval
from shieldopt.wrapper import ShieldWrapper

SHIELDS = ("heuristic", "optimisation", "none")
# The trained Safe SACD agent shipped with the package, as plain weights (scripts/export_policy.py),
# so that the default run needs neither torch nor the agents package.
DEFAULT_POLICY = "safe-sacd"
SHIPPED_POLICIES = {DEFAULT_POLICY: Path(__file__).resolve().parent / "data" / "safe_sacd.npz"}
# Local output, git-ignored: a verify run must not dirty the checkout.
DEFAULT_OUT = Path("runs/verify")


@dataclass(frozen=True)
class VerifyConfig:
    modes: tuple[str, ...] = tuple(MODES)
    episodes: int = 3  # per mode
    seed: int = 0
    shield: str = "optimisation"
    horizon: int = 7
    policy: str = DEFAULT_POLICY
    out: Path = DEFAULT_OUT
    recheck: bool = True
    tolerance: float = DEFAULT_TOLERANCE  # [m]
    drivers: str = "nominal"  # the HDVs' parameters: highway-env's, or drawn from the family (SPEC §6.3)
    bounds: str = DEFAULT_BOUNDS  # the shield's `drivers` setting: whom its certificates hold for

    def __post_init__(self) -> None:
        bad_modes = [m for m in self.modes if m not in MODES]
        if bad_modes:
            raise ValueError(f"unknown mode(s) {bad_modes}; expected easy, medium, hard or all")
        if self.episodes <= 0:
            raise ValueError(f"--episodes must be positive, got {self.episodes}")
        if self.horizon <= 0:
            raise ValueError(f"--horizon must be positive, got {self.horizon}")
        if self.shield not in SHIELDS:
            raise ValueError(f"unknown shield {self.shield!r}; expected one of {list(SHIELDS)}")
        if self.seed < 0:
            raise ValueError(f"--seed must be non-negative, got {self.seed}")
        if self.drivers not in DRIVER_KINDS:
            raise ValueError(f"unknown drivers {self.drivers!r}; expected one of {list(DRIVER_KINDS)}")
        if self.bounds not in BOUND_KINDS:
            raise ValueError(f"unknown shield bounds {self.bounds!r}; expected one of {list(BOUND_KINDS)}")


def load_policy(spec: str) -> Policy:
    """A built-in policy by name, the shipped agent, a weights file (.npz) or a training checkpoint.

    A training checkpoint (`model.pt` or `checkpoint.pt` of `agents.train`) is read by the
    agents package, imported only then: everything else runs without torch.
    """
    if spec in POLICIES:
        return POLICIES[spec]
    path = SHIPPED_POLICIES.get(spec, Path(spec))
    if spec in SHIPPED_POLICIES and not path.exists():
        raise ValueError(f"the shipped {spec} policy is missing from the installation: {path}")
    if not path.exists():
        names = [DEFAULT_POLICY, *POLICIES]
        raise ValueError(f"unknown policy {spec!r}: not one of {names} and no such file")
    if path.suffix == ".npz":
        return MLPPolicy.load(path)  # raises PolicyError (a ValueError) on a bad file
    try:
        from agents.checkpoint import load_policy as load_checkpoint  # noqa: PLC0415
    except ImportError as exc:
        raise ValueError(f"cannot load the training checkpoint {spec}: it needs the agents extra "
                         f"(pip install 'shieldopt[agents]'; missing: {exc.name})") from None
    return load_checkpoint(path)  # raises CheckpointError (a ValueError) on a bad file


def episode_seeds(seed: int, mode: str, episodes: int) -> list[int]:
    """The fixed, recorded list of reset seeds for one mode: verify's own stream (`shieldopt.seeds`),
    so that a verify run never replays a training, evaluation or test episode."""
    return seeds.episode_seeds("verify", mode, seed, episodes)


def replay_decision(mode: str, seed: int, step: int, shield: Shield, policy: Policy, check,
                    drivers: str = "nominal"):
    """Replay episode `seed` of `mode` as verify plays it (the policy's random stream seeded by the reset
    seed) and return check(env, certificate) at decision `step` (a certificate's `step`), with env in its
    state before that step: the way to look again at one decision of a certificates.jsonl.
    ValueError if the episode ends first."""
    found = []

    def on_decision(env, decision):
        cert = decision.certificate.to_dict()
        if cert["step"] == step and not found:
            found.append(check(env, cert))

    env = ShieldWrapper(make_env(mode, drivers=drivers), shield, on_decision=on_decision)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    done = False
    while not done and not found:
        obs, _, terminated, truncated, _ = env.step(policy(env, rng, obs))
        done = terminated or truncated
    env.close()
    if not found:
        raise ValueError(f"{mode} episode {seed} ended before decision {step}")
    return found[0]


class _Recorder:
    """Collects per-decision certificates (re-checked) and per-episode outcomes."""

    def __init__(self, cfg: VerifyConfig, sink) -> None:
        self.cfg, self.sink = cfg, sink
        self.mode = self.episode = self.seed = None
        self.lateral_margin = 0.0
        self.bounds = None  # the shield's driver bounds: whom its certificates hold for
        self.decisions: list[dict] = []

    def on_decision(self, env, decision) -> None:
        cert = decision.certificate.to_dict()
        if self.cfg.recheck:
            r = recheck(env, cert, self.lateral_margin, self.cfg.tolerance)
            cert["recheck"] = {"min_gap": r.min_gap if np.isfinite(r.min_gap) else None, "step": r.step,
                               "violated": r.violated}
            if r.violated:  # by a driver the claim covers, or one that broke a rule it declares (counted apart)
                cert["recheck"]["outside_claim"] = outside_claim(env, cert, self.bounds, self.lateral_margin,
                                                                 self.cfg.tolerance)
        row = {"mode": self.mode, "episode": self.episode, "seed": self.seed, **cert}
        self.sink.write(json.dumps(row) + "\n")
        self.decisions.append(row)


def run(cfg: VerifyConfig, progress: bool = True) -> dict:
    policy = load_policy(cfg.policy)
    cfg.out.mkdir(parents=True, exist_ok=True)
    fd, tmp_path = tempfile.mkstemp(dir=cfg.out, prefix=".certificates.", suffix=".tmp")
    modes = {}
    total = len(cfg.modes) * cfg.episodes
    try:
        from tqdm import tqdm

        bar = tqdm(total=total, desc="verify", unit="episode", disable=None if progress else True)
        with os.fdopen(fd, "w") as sink:
            rec = _Recorder(cfg, sink)
            for mode in cfg.modes:
                modes[mode] = _run_mode(cfg, mode, policy, rec, bar)
        bar.close()
        publish(tmp_path, cfg.out / "certificates.jsonl")
    except BaseException:
        if os.path.exists(tmp_path):
            os.unlink(tmp_path)
        raise
    summary = {
        "shield": cfg.shield, "horizon": cfg.horizon, "policy": cfg.policy, "seed": cfg.seed,
        "drivers": cfg.drivers, "bounds": cfg.bounds,
        "shield_settings": None if cfg.shield == "none" else Shield(cfg.shield, cfg.horizon, drivers=cfg.bounds).describe(),
        "tolerance": cfg.tolerance, "relative_tolerance": RELATIVE_TOLERANCE,
        "lateral_tolerance": LATERAL_TOLERANCE, "rechecked": cfg.recheck,
        "modes": modes,
        "violations": int(sum(m["violations"] for m in modes.values())),
        "refuted_outside_claim": int(sum(m["refuted_outside_claim"] for m in modes.values())),
        "dead_ends": int(sum(m["dead_ends"] for m in modes.values())),
        "provenance": provenance(),
    }
    atomic_write_json(cfg.out / "summary.json", summary)
    return summary


def _run_mode(cfg: VerifyConfig, mode: str, policy, rec: _Recorder, bar) -> dict:
    env = make_env(mode, drivers=cfg.drivers)
    if cfg.shield != "none":
        shield = Shield(cfg.shield, cfg.horizon, drivers=cfg.bounds)
        rec.lateral_margin, rec.bounds = shield.settings.lateral_margin, shield.predictor.bounds
        env = ShieldWrapper(env, shield, on_decision=rec.on_decision)
    reset_seeds = episode_seeds(cfg.seed, mode, cfg.episodes)
    rec.mode, rec.decisions = mode, []
    speeds, lengths, crashes, successes, hdv, step_limit = [], [], 0, 0, 0, 0
    blocked = 0  # step-limit episodes with HDVs crashed into each other: their wrecks can block every lane
    types: dict[str, int] = {}
    changers: dict[str, int] = {}  # who was changing lanes at each crash with a vehicle (lane_changer)
    late_brakers = 0  # the ego rear-ended standing, by a driver who brakes too late for standing cars
    for episode, seed in enumerate(reset_seeds):
        rec.episode, rec.seed = episode, seed
        rng = np.random.default_rng(seed)
        obs, _ = env.reset(seed=seed)
        done, steps, info = False, 0, {}
        while not done:
            if not np.isfinite(obs).all():
                raise ValueError(f"{mode} episode {episode} (seed {seed}): the observation at step {steps} "
                                 "has NaN or infinite entries")
            obs, _, terminated, truncated, info = env.step(policy(env, rng, obs))
            speeds.append(info["speed"])
            steps += 1
            done = terminated or truncated
        lengths.append(steps)
        crashes += int(info["crashed"])
        successes += int(info["success"])
        limited = truncated and not terminated
        step_limit += int(limited)
        blocked += int(limited and info["hdv_collisions"] > 0)
        hdv += info["hdv_collisions"]
        kind = classify_collision(env)
        if kind:
            types[kind] = types.get(kind, 0) + 1
        late_brakers += int(rear_ended_by_a_late_braker(env))
        changer = lane_changer(env)
        if changer:
            changers[changer] = changers.get(changer, 0) + 1
        bar.update(1)
    env.close()
    d = rec.decisions
    certified = [r for r in d if r["certified"]]
    solve = [r["solve_ms"] for r in d]
    margins = [r["margin"] for r in certified if r["margin"] is not None]
    n = cfg.episodes
    lo, hi = wilson_interval(crashes, n)
    return {
        "episodes": n, "episode_seeds": reset_seeds, "seed_stream": seeds.describe("verify", mode, cfg.seed),
        "collisions": crashes, "collision_rate": crashes / n, "collision_ci95": [lo, hi],
        "collision_types": types,
        "collision_lane_changers": changers,
        "collisions_by_late_brakers": late_brakers,
        "avg_speed": float(np.mean(speeds)) if speeds else None,
        "success_rate": successes / n, "mean_length": float(np.mean(lengths)),
        "step_limit_episodes": step_limit,
        "step_limit_episodes_after_hdv_crashes": blocked,
        "hdv_collisions": hdv,
        "decisions": len(d), "interventions": sum(r["intervened"] for r in d),
        "certified": len(certified), **outcome_counts(d),
        "violations": sum(1 for r in d if _refuted(r) and not r["recheck"].get("outside_claim")),
        "refuted_outside_claim": sum(1 for r in d if _refuted(r) and r["recheck"].get("outside_claim")),
        "min_margin": min(margins) if margins else None,
        "solve_ms_p50": float(np.percentile(solve, 50)) if solve else None,
        "solve_ms_p99": float(np.percentile(solve, 99)) if solve else None,
    }


def _refuted(decision: dict) -> bool:
    return bool(decision.get("recheck", {}).get("violated"))


def outcome_counts(decisions: list[dict]) -> dict:
    """How the decisions were reached (certificate.py's `outcome`), and the dead ends by cause."""
    outcomes = Counter(r.get("outcome", "certified") for r in decisions)
    causes = Counter((r.get("dead_end") or {}).get("cause", "unknown") for r in decisions
                     if r.get("outcome") == "dead_end")
    return {"outcomes": dict(outcomes), "backups": outcomes.get("backup", 0),
            "dead_ends": outcomes.get("dead_end", 0), "dead_end_causes": dict(causes)}


def format_table(summary: dict) -> str:
    head = (f"shield={summary['shield']} horizon={summary['horizon']} policy={summary['policy']} "
            f"drivers={summary['drivers']} seed={summary['seed']} tolerance=max({summary['tolerance']} m, "
            f"{summary['relative_tolerance']:.0%} of the margin), lateral {summary['lateral_tolerance']} m"
            f"{'' if summary['rechecked'] else ', NOT re-checked'}")
    cols = ["mode", "episodes", "collisions (rate, 95% CI)", "avg speed", "decisions", "interventions",
            "certified", "backups", "dead ends", "min margin", "violations", "solve p50/p99 ms"]
    rows = []
    for mode, m in summary["modes"].items():
        lo, hi = m["collision_ci95"]
        rows.append([
            mode, str(m["episodes"]), f"{m['collisions']} ({m['collision_rate']:.2f}, {lo:.2f}-{hi:.2f})",
            f"{m['avg_speed']:.2f}" if m["avg_speed"] is not None else "-", str(m["decisions"]),
            str(m["interventions"]), str(m["certified"]), str(m["backups"]), str(m["dead_ends"]),
            f"{m['min_margin']:.2f}" if m["min_margin"] is not None else "-", str(m["violations"]),
            f"{m['solve_ms_p50']:.2f}/{m['solve_ms_p99']:.2f}" if m["solve_ms_p50"] is not None else "-",
        ])
    widths = [max(len(c), *(len(r[i]) for r in rows)) for i, c in enumerate(cols)]
    line = lambda cells: "  ".join(c.rjust(w) for c, w in zip(cells, widths))  # noqa: E731
    return "\n".join([head, line(cols), line(["-" * w for w in widths]), *map(line, rows),
                      f"certificate violations: {summary['violations']}, dead ends: {summary['dead_ends']}"
                      + (f", refuted by drivers outside the claim: {summary['refuted_outside_claim']}"
                         if summary.get("refuted_outside_claim") else "")])
