"""Margin certificates (SPEC §3): what each shield decision claims, as JSON-ready data.

A certified decision claims: for every human driver the shield's `drivers`
setting declares (`drivers`: "family-safe", the default, every IDM/MOBIL
parameter vector in the box of SPEC §6.3, `Shield.describe()["driver_bounds"]`,
whose MOBIL keeps clear and enters a lane only where braking can stop every car in time
(physics.refuses_unsafe_entry); "family-clear", those that keep clear; "family", the whole box; "nominal", highway-env's
default driver; in the box, only the drivers whose own IDM stops at least
LATE_BRAKER_GAP short of a standing car, shieldopt.collisions and
docs/shield.md), executing the chosen action (then IDLE, every target held)
with the certified acceleration correction keeps every gap to the modelled
neighbours and the obstacle at or above `margin` over the horizon, and its
terminal condition keeps the plan's continuation in reach (`shieldopt.plan`). `shieldopt.recheck` tests the claim
over the horizon against highway-env's own simulation.

`outcome` says how the decision was reached:
* "certified": a candidate action was certified; `plan` is its plan.
* "backup": no candidate was, and the optimisation shield executes the last
  certified plan one (or more) policy steps on, re-verified here: `backup` holds
  that check, `plan` the shifted plan, `certified` and `margin` its result.
* "dead_end": neither a candidate nor the remembered plan is certified (`backup`
  holds the failed check); `dead_end` says why, by cause (Shield._dead_end_cause).
  The plan still runs, uncertified: `plan` and `correction` are what is executed.
* "uncertified": no candidate is certified and there is no plan to fall back on
  (the first decision of an episode, or the heuristic shield, which keeps none).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field, fields, replace


@dataclass
class CandidateResult:
    """How one candidate action fared."""

    action: int
    nominal_margin: float  # minimum gap with u = 0 [m], capped at t_cap
    margin: float  # re-checked minimum gap with the certified correction [m]
    terminal_ok: bool  # the terminal safe-stop condition holds in the re-check
    status: str  # "nominal" (no QP needed), "heuristic", "braking plan", or OSQP's status of the best solve
    optimised_t: float | None = None  # t* of the QP [m]
    iterations: int = 0  # OSQP iterations, summed over the SQP iterations
    solve_ms: float = 0.0  # OSQP time, summed [ms]
    binding: list[int] | None = None  # [object, simulation step] of the minimum gap; object N is the obstacle,
    # N + 1 the bound on every unmodelled vehicle
    first_violation_step: int | None = None  # first simulation step with a gap below d_min
    correction: list[float] = field(default_factory=list)  # u* per policy step [m/s²]
    certified: bool = False
    # The action with the same targets (target speed and lane) whose roll-outs and QPs this result
    # is a copy of; its iterations and solve_ms count there. None: worked out for this action.
    same_as: int | None = None

    def copied_for(self, action: int) -> "CandidateResult":
        """This result, for another action with the same targets (see `same_as`)."""
        return replace(self, action=action, iterations=0, solve_ms=0.0, same_as=self.action,
                       binding=None if self.binding is None else list(self.binding), correction=list(self.correction))


@dataclass
class Certificate:
    """One per decision. `to_dict()` is what `info["shield"]` holds."""

    step: int
    state_digest: str
    shield: str
    horizon: int
    d_min: float
    proposed: int
    executed: int
    intervened: bool  # the executed action differs from the proposed one, or is braked
    certified: bool
    margin: float | None  # the certified minimum gap [m]; None when uncertified
    correction: list[float]  # the executed plan's correction per policy step [m/s²]
    braking: float | None  # fallback braking acceleration [m/s²], if any
    candidates: list[CandidateResult]
    solve_ms: float  # wall time of the whole decision [ms]
    reason: str = ""  # why a decision is uncertified, when it is
    outcome: str = "certified"  # "certified", "backup", "dead_end" or "uncertified" (see the module's doc)
    plan: dict | None = None  # the plan executed (shieldopt.plan.Plan.to_dict); None in a fallback without one
    backup: CandidateResult | None = None  # the remembered plan re-verified, when no candidate was certified
    dead_end: dict | None = None  # {"cause", "detail", "object", "vehicle_error"} of a dead end
    drivers: str = "nominal"  # whom the claim holds for (ShieldSettings.drivers; the box: Shield.describe())
    # What the executed action's roll-out was checked on besides its main branch: the worlds, and each
    # cut-in branch's lane changes with the rule that made them (Snapshot.branch_record). None without a snapshot.
    branches: dict | None = None

    def to_dict(self) -> dict:
        """dataclasses.asdict with inf and NaN mapped to None, built directly: asdict deep-copies
        every value through its generic recursion, which took about 1 ms of a 4 ms decision."""
        return _plain(self)


def _plain(obj):
    """`_finite(dataclasses.asdict(obj))` for a certificate's values, fast on the plain types.

    Dispatch on the exact type: numbers, strings and None as they are (floats checked), lists
    and dicts rebuilt, the two result dataclasses field by field; anything else (a numpy scalar,
    a tuple) takes asdict's own route, a deep copy, then `_finite`.
    """
    kind = type(obj)
    if kind is float:
        return obj if math.isfinite(obj) else None
    if kind in _AS_IS:
        return obj
    if kind is list:
        return [_plain(v) for v in obj]
    if kind is dict:
        return {k: _plain(v) for k, v in obj.items()}
    names = _FIELDS.get(kind)
    if names is not None:
        return {name: _plain(getattr(obj, name)) for name in names}
    return _finite(copy.deepcopy(obj))


def _finite(obj):
    """JSON has no inf or NaN: map them to None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    return obj


_AS_IS = (int, bool, str, type(None))
# The dataclasses a certificate holds, with their field names in declaration order (asdict's).
_FIELDS = {cls: tuple(f.name for f in fields(cls)) for cls in (Certificate, CandidateResult)}
