"""Predictor fidelity: the CasADi model against highway-env's own simulation.

From states sampled out of the environment (random policy), every action is
predicted by the model and simulated by highway-env (`recheck.simulate_plan`),
and the position errors of the ego and of each modelled neighbour are recorded
at each policy step of the horizon.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shieldopt import make_env
from shieldopt.predictor import Predictor
from shieldopt.recheck import simulate_plan


@dataclass
class Sample:
    mode: str
    action: int
    step: int  # policy steps ahead
    ego_error: float  # [m]
    neighbour_errors: list[float]  # [m], one per modelled neighbour
    lane_change: bool  # a modelled neighbour was changing lanes, or started to, in the simulation


def collect(modes=("easy", "medium", "hard"), states_per_mode: int = 70, horizon: int = 9, seed: int = 0,
            stride: int = 3) -> list[Sample]:
    predictor = Predictor(horizon)
    samples = []
    for mode in modes:
        env = make_env(mode, seed=seed)
        rng = np.random.default_rng(seed)
        env.reset()
        taken = t = 0
        while taken < states_per_mode:
            if t % stride == 0 and not env.unwrapped.vehicle.crashed:
                samples += _compare(env, predictor, mode)
                taken += 1
            _, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
            t += 1
            if terminated or truncated:
                env.reset()
    return samples


def _compare(env, predictor: Predictor, mode: str) -> list[Sample]:
    base = env.unwrapped
    snap = predictor.snapshot(env)
    per = predictor.spec.steps_per_action
    index = [base.road.vehicles.index(v) if v is not None else None for v in snap.neighbours]
    out = []
    for action, pred in zip(range(5), predictor.predict(snap, list(range(5)))):
        changing = any(v is not None and v.lane_index != v.target_lane_index for v in snap.neighbours)
        for m, road, ego in simulate_plan(env, action, None, predictor.horizon):
            sims = [road.vehicles[i] if i is not None else None for i in index]
            changing |= any(v is not None and v.lane_index != v.target_lane_index for v in sims)
            if ego.crashed:
                break
            if m % per == 0:
                errors = [float(np.linalg.norm(v.position - pred.traj[j + 1, :2, m]))
                          for j, v in enumerate(sims) if v is not None]
                out.append(Sample(mode, action, m // per, float(np.linalg.norm(ego.position - pred.traj[0, :2, m])),
                                  errors, changing))
    return out


def table(samples: list[Sample], steps=(1, 3, 7, 9)) -> list[dict]:
    """Error quantiles per horizon step, for the ego and the neighbours, all and without lane changes."""
    rows = []
    for k in steps:
        at = [s for s in samples if s.step == k]
        calm = [s for s in at if not s.lane_change]
        row = {"step": k, "samples": len(at), "samples_no_lane_change": len(calm)}
        for name, group in (("all", at), ("no_lane_change", calm)):
            ego = np.array([s.ego_error for s in group])
            nb = np.array([e for s in group for e in s.neighbour_errors])
            for who, arr in (("ego", ego), ("neighbour", nb)):
                for q in (50, 95, 100):
                    row[f"{who}_{name}_p{q}"] = float(np.percentile(arr, q)) if arr.size else None
        rows.append(row)
    return rows
