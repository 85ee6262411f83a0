"""The plan a certified decision certifies, and the shield's memory of it (SPEC §6.2).

**The plan.** The executed action at the first policy step, then IDLE with every
target held; the acceleration correction u_k at each policy step k of the horizon;
and after the horizon the *continuation*: targets still held, the ego brakes with
total acceleration a_min at the start of every policy step (`continue_plan`)
until it stops, then holds still. Held targets mean a lane change in progress is
finished, never reversed (aborting one is a candidate action at a decision).

**What a certificate's terminal condition makes of the continuation**, under the
nominal IDM/MOBIL model (`Shield.terminal_slack`), at the end of the horizon, in
every cut-in branch, for the objects near the ego then (overlapping it, near its
target lane, or changing onto it):

* a leader, the merge lane's obstacle or a stopped car: the ego's continuation
  stops before the point the leader reaches braking at b_j (`leader_braking`);
  every uncrashed IDM driver of the model brakes at most ACC_MAX = 6 m/s² = b_j.
  The ego's stopping distance is the continuation's own (`stopping_distance`),
  not v²/(2·|a_min|): held over a policy step, the speed controller's output
  rises as the speed falls, so the continuation brakes at 0.9·|a_min| on average
  and stops 4.6 m later from 20 m/s. Against a static object the slack is then
  invariant along the continuation: the plan shifted by one step keeps it.
* a follower the ego has moved in front of: it has room to stop behind the ego
  if it brakes at b_f (`follower_braking`), the ego's travel taken as
  v²/(2·|a_min|), less than the continuation's;
* a stop on a lane line: the ego does not stop turned with a corner in a lane
  whose followers' IDM would not see it (`Shield.stops_unseen`);
* the unmodelled vehicles (`predictor.UnmodelledEnd`): the same two conditions, held on
  their lanes, each at the worst end of its reachable set.

So from a certified state the same plan, one step on, is again a candidate at
the next decision: the *backup*. The argument assumes what the model does not
guarantee, and each assumption is a way for the backup to fail:
* a follower brakes at b_f when it must (IDM brakes as its interaction term
  grows, not at once); followers already behind the ego on its lane at the
  start are left to IDM, and a crashed leader stops faster than b_j;
* nothing changes lanes towards the ego after the horizon: a possible cut-in
  whose MOBIL firing only the one-step-longer window reaches fails the backup
  (cause "cut_in"); with keeps-clear bounds no driver changes onto a lane where it
  would be alongside the ego, and with safe-entry bounds ("family-safe") a change still
  held back at the end starts only where braking can stop both cars in time
  (physics.refuses_unsafe_entry), so it asks no terminal condition while it waits;
* the bound on the unmodelled vehicles (any acceleration IDM can command) widens
  with every step of the window: a follower's highest speed rises by its largest
  acceleration each step (cause "unmodelled");
* with d_min > 0 the stop keeps gaps at or above 0, not d_min.
The shield therefore re-verifies the shifted plan at every use. Where it fails,
the decision is a *dead end*, recorded with its cause (`Shield._dead_end_cause`),
and the plan still runs, uncertified, holding the speed where it would accelerate
unless the model predicts a later collision for the plan as it is (Shield._without_candidate).
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from shieldopt.model import KP_A, ModelSpec, continue_plan

CONTINUATION = "brake at a_min at each policy step's start, targets held, until stopped; then hold still"


@dataclass
class Plan:
    """A certified plan as the shield remembers it; `to_dict()` is what the certificate keeps."""

    action: int  # executed at the decision the plan starts at
    correction: list[float]  # u per policy step of that decision's horizon [m/s²]
    braking: float  # the continuation's total acceleration at each policy step's start (a_min) [m/s²]
    certified_at: int  # the shield's step at which this plan was first certified
    shift: int = 0  # policy steps from certified_at to the decision this plan starts at
    followed: bool = True  # False once a decision has executed something else (a dead end's fallback)
    # For the memory only: where and when the plan starts, and what it predicted.
    road: object = field(default=None, repr=False, compare=False)  # weakref to the env's road
    sim_step: int = field(default=0, repr=False, compare=False)  # env.steps at the decision
    neighbours: list = field(default_factory=list, repr=False, compare=False)  # the modelled vehicles (the snapshot's list)
    rollout: object = field(default=None, repr=False, compare=False)  # its model.Prediction, branches included

    def to_dict(self) -> dict:
        return {"action": self.action, "correction": list(self.correction), "continuation": CONTINUATION,
                "braking": self.braking, "certified_at": self.certified_at, "shift": self.shift}

    def unfollowed(self) -> "Plan":
        """This plan, marked as not executed by the decision it starts at."""
        self.followed = False
        return self

    @classmethod
    def starting(cls, env, action, correction, braking, certified_at, shift, neighbours, rollout) -> "Plan":
        """The plan that starts at env's present decision."""
        base = env.unwrapped
        return cls(action, [float(x) for x in correction], braking, certified_at, shift, road=weakref.ref(base.road),
                   sim_step=int(base.steps), neighbours=neighbours, rollout=rollout)

    def steps_since(self, env, steps_per_action: int) -> int | None:
        """Policy steps from this plan's start to env's present state; None if env is not on this
        plan's road (another episode, or a copy) or not later on it."""
        base = env.unwrapped
        if self.road is None or self.road() is not base.road:
            return None
        elapsed = int(base.steps) - self.sim_step
        if elapsed <= 0 or elapsed % steps_per_action:
            return None
        return elapsed // steps_per_action

    def corrections_after(self, k: int, v0: float, target_speed: float, spec: ModelSpec) -> np.ndarray:
        """(T,): the plan k policy steps on, from the ego's speed `v0` now: its corrections from step k,
        then the continuation's."""
        return continue_plan(v0, target_speed, self.correction[k:], self.braking, spec)


def stopping_distance(v: float, a_total: float, spec: ModelSpec) -> tuple[float, float]:
    """(distance, d distance / d v): how far the continuation carries the ego from speed v until it
    stops, driving straight, and its derivative.

    The roll-out's discrete steps exactly (`continue_plan`): within a policy step the speeds are
    v_start + δ_i, the same offsets δ_i every step (the acceleration a_total + KP_A·(v_start − v)
    does not depend on v_start), until the step in which the speed reaches 0; each simulation step
    moves the car by the speed at its start times dt. The derivative is dt times the number of
    simulation steps the car moves in.
    """
    if not v > 0:
        return 0.0, 0.0
    n, dt, dv, extra = _step_constants(a_total, spec.steps_per_action, spec.dt)
    full = max(math.ceil(v / -dv) - 1, 0)  # policy steps that end with the car still moving
    while full > 0 and v + full * dv <= 0:  # rounding at the boundary
        full -= 1
    distance = full * (n * dt * v + extra) + n * dt * dv * full * (full - 1) / 2
    moving = n * full
    start = v + full * dv
    speed = start
    for _ in range(n):  # the last policy step, in which the car stops
        if speed <= 0:
            break
        distance += speed * dt
        moving += 1
        speed = max(speed + (a_total + KP_A * (start - speed)) * dt, 0.0)
    return distance, moving * dt


@lru_cache(maxsize=8)
def _step_constants(a_total: float, n: int, dt: float):
    """Of a braking policy step: its speed change and its distance beyond n·dt·v_start (from the speed offsets δ_i)."""
    deltas = [0.0]
    for _ in range(n):
        deltas.append(deltas[-1] + (a_total - KP_A * deltas[-1]) * dt)
    return n, dt, deltas[n], dt * sum(deltas[:n])
