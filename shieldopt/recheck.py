"""Independent re-check of a certificate against highway-env's own vehicle models.

From a copy of the road, the certified plan (the executed action, then IDLE,
with the certified acceleration correction at each policy step) is simulated
by highway-env's `act`/`step` of every vehicle, the CasADi model playing no
part. The smallest gap to any vehicle or object that overlaps the ego
laterally (the model's definition: axis-aligned boxes, less one step's closing,
see `clearances`; to the obstacle, from the ego's own turned rectangle, see
`obstacle_gap`) is compared with the certificate's claimed margin. Collision
handling is left out of the copy (a collision shows as a negative gap).

Tolerances: the claim counts a gap while |Δy| < vehicle width + lateral margin.
A small lateral error of the model flips that test at its boundary, so the
re-check counts only pairs that overlap by LATERAL_TOLERANCE more, and calls a
certificate violated when the simulated gap falls short of the claim by more
than max(`tolerance`, RELATIVE_TOLERANCE × claim): model errors grow with the
distance to the vehicle that binds, and the small margins are the ones that matter.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from shieldopt import scenario

DEFAULT_TOLERANCE = 0.5  # [m] a certificate is violated when the simulated gap falls this far short,
RELATIVE_TOLERANCE = 0.05  # ... or this fraction of the claimed margin, whichever is larger
LATERAL_TOLERANCE = 0.25  # [m] ... counting only pairs that overlap laterally by this much more than the claim's rule


@dataclass
class RecheckResult:
    min_gap: float  # smallest simulated gap over the horizon [m] (inf if nothing overlapped)
    step: int | None  # simulation step where it occurred
    violated: bool  # certified, and min_gap < margin − tolerance


def copy_road(road):
    """A deep copy of the road and its vehicles that shares the (immutable) lane network."""
    return copy.deepcopy(road, memo={id(road.network): road.network})


def simulate_plan(env, action: int, correction=None, horizon: int = 1, braking=None):
    """Yield (step, road, ego) after each simulation step of a plan, run by highway-env's models.

    The plan: `action` at the first policy step, then IDLE with every target held,
    the ego's acceleration corrected by `correction[k]` at policy step k (and
    braking at `braking` during the first policy step, if given).
    """
    base = env.unwrapped
    road = copy_road(base.road)
    ego = road.vehicles[base.road.vehicles.index(base.vehicle)]
    c = base.config
    per = c["simulation_frequency"] // c["policy_frequency"]
    dt = 1.0 / c["simulation_frequency"]
    for k in range(horizon):
        ego.set_override(float(correction[k]) if correction is not None else 0.0, braking if k == 0 else None)
        for s in range(per):
            if k == 0 and s == 0:
                ego.act(scenario.ACTIONS[action])
            for v in road.vehicles:
                v.act()
            for v in road.vehicles:
                v.step(dt)
            yield k * per + s + 1, road, ego


def simulate_gaps(env, action: int, correction, horizon: int, lateral_margin: float, braking=None,
                  band_margin: float | None = None) -> np.ndarray:
    """Per simulation step, the smallest gap to an overlapping object, under highway-env's models.

    `band_margin` (default `lateral_margin`): the obstacle gap's band (`obstacle_gap`).
    """
    dt = 1.0 / env.unwrapped.config["simulation_frequency"]
    gaps = []
    for _, road, ego in simulate_plan(env, action, correction, horizon, braking):
        others = [v for v in road.vehicles if v is not ego] + list(road.objects)
        gaps.append(min((overlap_gap(ego, o, lateral_margin, dt, band_margin) for o in others), default=np.inf))
    return np.array(gaps)


def _extents(o) -> tuple[float, float]:
    c, s = abs(np.cos(o.heading)), abs(np.sin(o.heading))
    return o.LENGTH / 2 * c + o.WIDTH / 2 * s, o.LENGTH / 2 * s + o.WIDTH / 2 * c


def clearances(ego, o, dt: float, band_margin: float | None = None) -> tuple[float, float]:
    """Gap along x and lateral clearance between the axis-aligned boxes of the two turned rectangles.

    As in the model, each loses what one step of the relative velocity closes of it: highway-env
    declares a crash when the boxes moved on by one step's displacement would intersect. With
    `band_margin`, the gap to a static obstacle is the model's (`obstacle_gap`).
    """
    ex_e, ey_e = _extents(ego)
    ex, ey = _extents(o)
    v_rel = o.velocity - ego.velocity
    clear = _swept(o.position[1] - ego.position[1], v_rel[1], ey_e + ey, dt)
    if band_margin is not None and not isinstance(o, Vehicle):
        return obstacle_gap(ego, o, band_margin, dt), clear
    return _swept(o.position[0] - ego.position[0], v_rel[0], ex_e + ex, dt), clear


def overlap_gap(ego, o, lateral_margin: float, dt: float, band_margin: float | None = None) -> float:
    """The gap along x if the two overlap laterally (clearance below `lateral_margin`), else inf.

    To a static obstacle the gap is `obstacle_gap`'s, over a band of `band_margin` (default
    `lateral_margin`).
    """
    gap, clear = clearances(ego, o, dt, lateral_margin if band_margin is None else band_margin)
    return gap if clear < lateral_margin else np.inf


def rectangle_reach_in_band(x, y, psi, half_length, half_width, y_lo, y_hi) -> tuple[float, float]:
    """(frontmost x, rearmost x) of the rectangle turned by psi over its part within y_lo <= y <= y_hi,
    (-inf, inf) if none: the corners inside the band and the points where edges cross its lines."""
    c, s = np.cos(psi), np.sin(psi)
    corners = [(x + i * half_length * c - j * half_width * s, y + i * half_length * s + j * half_width * c)
               for i, j in ((1, 1), (1, -1), (-1, -1), (-1, 1))]
    xs = [cx for cx, cy in corners if y_lo <= cy <= y_hi]
    for (px, py), (qx, qy) in zip(corners, corners[1:] + corners[:1]):
        if abs(qy - py) > 1e-9:
            xs += [px + (line - py) / (qy - py) * (qx - px) for line in (y_lo, y_hi) if (line - py) * (line - qy) <= 0]
    return (max(xs), min(xs)) if xs else (-np.inf, np.inf)


def obstacle_gap(ego, o, band_margin: float, dt: float) -> float:
    """The model's obstacle gap (`shieldopt.model._obstacle_gap`): along x from the obstacle's box
    to the ego's own turned rectangle, over the part of it within `band_margin` (plus one step's
    y-motion) of the box's y-range, less one step's closing."""
    vx, vy = ego.velocity
    half_x, half_y = o.LENGTH / 2, o.WIDTH / 2
    reach = half_y + band_margin + abs(vy) * dt
    front, rear = rectangle_reach_in_band(*ego.position, ego.heading, ego.LENGTH / 2, ego.WIDTH / 2,
                                          o.position[1] - reach, o.position[1] + reach)
    if o.position[0] >= ego.position[0]:
        return (o.position[0] - half_x) - front - max(vx, 0.0) * dt
    return rear - (o.position[0] + half_x) - max(-vx, 0.0) * dt


def _swept(d: float, v_rel: float, half_extents: float, dt: float) -> float:
    closing = -v_rel if d >= 0 else v_rel
    return abs(d) - half_extents - max(closing, 0.0) * dt


def recheck(env, certificate: dict, lateral_margin: float, tolerance: float = DEFAULT_TOLERANCE) -> RecheckResult:
    """Re-check one certificate (as in info["shield"]) from the env's current, pre-step state."""
    gaps = simulate_gaps(env, certificate["executed"], certificate["correction"], certificate["horizon"],
                         lateral_margin - LATERAL_TOLERANCE, braking=certificate.get("braking"),
                         band_margin=lateral_margin)
    k = int(np.argmin(gaps)) if gaps.size else None
    min_gap = float(gaps[k]) if k is not None else np.inf
    claimed = certificate.get("margin")
    allowed = None if claimed is None else max(tolerance, RELATIVE_TOLERANCE * claimed)
    violated = bool(certificate["certified"] and claimed is not None and min_gap < claimed - allowed)
    return RecheckResult(min_gap, None if k is None else k + 1, violated)
