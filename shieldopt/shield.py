"""The two shields of SPEC §3 behind one interface.

    shield = Shield(kind="optimisation", horizon=7)
    decision = shield.certify_action(env, proposed_action)

* "heuristic" (the paper's): predict the proposed action; if no gap falls
  below d_min, keep it; otherwise take the action whose predicted minimum gap
  is largest (Eq. 9).
* "optimisation" (this project's): the proposed action is kept, unchanged, if
  its nominal roll-out is certified. Otherwise each candidate action gets a
  small QP over an acceleration correction u that maximises its minimum gap,
  under acceleration bounds and a terminal safe-stop constraint, linearised
  from the CasADi model and re-checked on the nonlinear model (a few SQP
  iterations, none more once the QP's optimum falls below d_min). The proposed
  action is kept if certified; else the certified action with the largest
  margin; else the plan that brakes at a_min. A certified decision certifies a
  whole plan, continuation included (shieldopt.plan), and the shield remembers
  it. Where no candidate is certified, the remembered plan one step on (the
  *backup*) is re-verified and, if certified, executed. Else the decision is a
  dead end, recorded with its cause, and the plan still runs, uncertified. With
  no plan to fall back on, the fallback runs: the candidate whose predicted
  collision comes latest (then the largest gap), braking at a_min, uncertified.
  The shield never raises on a bad state.

Both shields work out each distinct candidate once: an action whose targets
(speed and lane) equal another's, such as LANE_LEFT on the upper lane, takes
a copy of that one's result (`CandidateResult.same_as`).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from shieldopt import scenario
from shieldopt.certificate import CandidateResult, Certificate
from shieldopt.model import (KP_A, LATERAL_MARGIN, N_NEIGHBOURS, VEHICLE_WIDTH, Prediction, braking_plan,
                             ego_final_speed, terminal_offset, terminal_offsets, terminal_speed)
from shieldopt.physics import DriverBounds
from shieldopt.plan import Plan, stopping_distance
from shieldopt.predictor import IDLE, Predictor, StateError, half_extents
from shieldopt.qp import CompactMarginQP
from shieldopt.traffic import DRIVER_FAMILY

KINDS = ("heuristic", "optimisation")
HEURISTIC_NEIGHBOURS = 5  # N of the heuristic shield (the optimisation shield's: model.N_NEIGHBOURS)
# The shield's `drivers` setting: the box of driver parameters its predictions bound (None: read each HDV's own).
DRIVER_BOUNDS = {"family": DriverBounds.of(DRIVER_FAMILY),
                 "family-clear": replace(DriverBounds.of(DRIVER_FAMILY), keeps_clear=True),
                 "family-safe": replace(DriverBounds.of(DRIVER_FAMILY), keeps_clear=True, safe_entries=True),
                 "nominal": None}
assert tuple(DRIVER_BOUNDS) == scenario.BOUND_KINDS
ACTIONS = tuple(scenario.ACTIONS)
# [m] A dead end's vehicle whose position differs from every branch of the plan's prediction by
# more than this was mispredicted (the model follows highway-env's to about 1e-9 m otherwise).
PREDICTION_TOLERANCE = 0.05


@dataclass(frozen=True)
class ShieldSettings:
    """Settings of both shields. Units in brackets."""

    horizon: int = 7  # T_n [policy steps]
    n_neighbours: int = N_NEIGHBOURS  # N modelled neighbours, the nearest (Predictor.neighbours); Shield sets it per kind
    d_min: float = 0.0  # a gap below this is a predicted collision [m]
    lateral_margin: float = LATERAL_MARGIN  # gaps count while the boxes' lateral clearance < this [m]
    t_cap: float = 30.0  # cap on the optimised minimum gap, keeps the QP bounded [m]
    epsilon: float = 0.05  # weight of (1/2)·||u||² against the minimum gap [m/(m/s²)²]
    a_min: float = -6.0  # lowest total ego acceleration; also the fallback braking [m/s²]
    a_max: float = 3.0  # highest total ego acceleration a correction may ask for [m/s²]
    leader_braking: float = 6.0  # braking a leader is assumed capable of, b_j [m/s²]
    follower_braking: float = 6.0  # braking a follower the ego moves in front of is assumed capable of [m/s²]
    sqp_iterations: int = 2  # QP solves per candidate, each re-linearised at the last solution
    backoff: float = 0.2  # the QP asks this much more than the re-check needs, for linearisation error [m]
    tie_tolerance: float = 1e-3  # margins this close count as a tie, broken by preference [m]
    # A QP that needs more than a few hundred iterations rarely solves at all; the cap bounds the
    # slowest decisions (results/benchmarks/qp.json has the iteration counts).
    osqp_max_iter: int = 400
    osqp_eps: float = 1e-3  # OSQP's absolute and relative tolerances
    # The human drivers a certificate holds for (SPEC §6.3): "family", every driver whose IDM/MOBIL
    # parameters lie in traffic.DRIVER_FAMILY's box, no HDV's own parameters read; "family-clear",
    # those of them that also keep clear (physics.refuses_change); "family-safe" (the default), those
    # that also enter a lane only where braking can stop every car in time; or "nominal",
    # highway-env's default driver, each HDV's own parameters read.
    drivers: str = scenario.DEFAULT_BOUNDS

    def __post_init__(self) -> None:
        checks = {
            "horizon": self.horizon >= 1, "n_neighbours": self.n_neighbours >= 0,
            "d_min": math.isfinite(self.d_min), "lateral_margin": self.lateral_margin >= 0,
            "t_cap": self.t_cap > self.d_min, "epsilon": self.epsilon > 0,
            "a_min": self.a_min < 0, "a_max": self.a_max > 0, "leader_braking": self.leader_braking > 0,
            "follower_braking": self.follower_braking > 0,
            "sqp_iterations": self.sqp_iterations >= 1, "backoff": self.backoff >= 0, "tie_tolerance": self.tie_tolerance >= 0,
            "osqp_max_iter": self.osqp_max_iter >= 1, "osqp_eps": self.osqp_eps > 0,
            "drivers": self.drivers in DRIVER_BOUNDS,
        }
        for name, ok in checks.items():
            value = getattr(self, name)
            if not ok or (isinstance(value, float) and not math.isfinite(value)):
                raise ValueError(f"bad value for shield setting {name!r}: {value!r}")

    def osqp_settings(self) -> dict:
        """OSQP's settings for the margin QPs.

        α = 1 and a check every 10 iterations: half the iterations of OSQP's defaults here (qp.py).
        A fixed rho: an adapted one carries over to the next solve, so a decision would depend
        on the ones before it (qp.py).
        """
        return dict(verbose=False, warm_starting=True, polishing=True, adaptive_rho=False, max_iter=self.osqp_max_iter,
                    eps_abs=self.osqp_eps, eps_rel=self.osqp_eps, alpha=1.0, check_termination=10)

    @classmethod
    def create(cls, **settings) -> "ShieldSettings":
        known = {f.name: f.type for f in fields(cls)}
        unknown = sorted(set(settings) - set(known))
        if unknown:
            raise ValueError(f"unknown shield setting(s) {unknown}; known: {sorted(known)}")
        for name, value in settings.items():
            if known[name] == "str":
                if not isinstance(value, str):
                    raise ValueError(f"bad value for shield setting {name!r}: {value!r}")
                continue
            expected = int if known[name] == "int" else float
            if isinstance(value, bool) or not isinstance(value, (int, float)) or (
                    expected is int and not float(value).is_integer()):
                raise ValueError(f"bad value for shield setting {name!r}: {value!r}")
            settings[name] = expected(value)
        return cls(**settings)


@dataclass
class Decision:
    action: int  # the action to execute
    correction: float  # acceleration correction for this policy step [m/s²]; 0 for none
    braking: float | None  # fallback braking acceleration [m/s²], or None
    certificate: Certificate


@dataclass
class _Assessment:
    margin: float
    binding: list[int] | None
    first_violation: int | None
    terminal_ok: bool
    overlap: np.ndarray
    constrained: np.ndarray  # the objects the terminal condition applies to
    slack: np.ndarray
    gaps: np.ndarray  # per object and step, the worst over the branches [m]
    jac_gaps: np.ndarray | None  # their Jacobians with respect to u (the same in every branch)
    unmodelled_slack: float = math.inf  # the terminal slack of the worst unmodelled vehicle (object N + 1) [m]

    def collision_free(self, d_min: float) -> bool:
        """No predicted gap below d_min (the heuristic shield's test)."""
        return self.first_violation is None and self.margin >= d_min

    def certifies(self, d_min: float) -> bool:
        """Collision-free, with a safe stop in reach at the end (the optimisation shield's test)."""
        return self.collision_free(d_min) and self.terminal_ok


class Shield:
    """A shield of the given kind; one per environment (it keeps warm-started solvers)."""

    def __init__(self, kind: str = "optimisation", horizon: int = 7, **settings) -> None:
        if kind not in KINDS:
            raise ValueError(f"unknown shield kind {kind!r}; expected one of {list(KINDS)}")
        self.kind = kind
        # The heuristic shield is the paper's baseline: it models the observation's 5 vehicles (SPEC §2).
        settings.setdefault("n_neighbours", HEURISTIC_NEIGHBOURS if kind == "heuristic" else N_NEIGHBOURS)
        self.settings = ShieldSettings.create(horizon=horizon, **settings)
        # The paper's heuristic shield looks at the modelled vehicles alone.
        self.predictor = Predictor(self.settings.horizon, self.settings.n_neighbours, -self.settings.a_min,
                                   bound_unmodelled=kind == "optimisation",
                                   lateral_margin=self.settings.lateral_margin,
                                   bounds=DRIVER_BOUNDS[self.settings.drivers])
        self._qps: dict[int, CompactMarginQP] | None = None
        self._safe_entries = self.predictor.bounds is not None and self.predictor.bounds.safe_entries
        self.steps = 0
        self._plan: Plan | None = None  # the last certified plan (optimisation shield)
        self._rollouts: dict[int, Prediction] = {}  # this decision's roll-out of each candidate's result

    # ------------------------------------------------------------- interface
    def reset(self) -> None:
        """A new episode: the step count restarts and the remembered plan is forgotten."""
        self.steps = 0
        self._plan = None

    def certify_action(self, env, proposed, preference=None) -> Decision:
        """Decide what to execute instead of (or as) `proposed`; never raises on a bad state.

        `preference`, optional, orders the actions from most to least preferred
        (for example by policy probability); it breaks ties between margins.
        """
        self.predictor.bind(env)  # builds the model on first use, outside the timed decision
        if self.kind == "optimisation":
            self._qp(IDLE)  # and sets up the QPs (about 20 ms)
        start = time.perf_counter()
        proposed = _as_action(proposed)
        order = _preference_order(proposed, preference)
        step = self.steps
        self.steps += 1
        try:
            snap = self.predictor.snapshot(env)
        except StateError as exc:
            return self._fallback_without_prediction(env, step, proposed, str(exc), start)
        if self.kind == "heuristic":
            chosen, candidates = self._heuristic(snap, proposed, order)
            return self._decide(step, snap, proposed, chosen, candidates, start)
        self._rollouts = {}
        chosen, candidates = self._optimisation(snap, proposed, order)
        if not chosen.certified:
            return self._without_candidate(env, step, snap, proposed, chosen, candidates, start)
        rollout = self._rollouts.get(chosen.action if chosen.same_as is None else chosen.same_as)
        self._plan = Plan.starting(env, chosen.action, chosen.correction, self.settings.a_min, step, 0,
                                   snap.neighbours, rollout)
        return self._decide(step, snap, proposed, chosen, candidates, start, plan=self._plan)

    # ------------------------------------------------------------ assessment
    def assess(self, pred: Prediction) -> _Assessment:
        """Minimum gap, its binding pair, the first violation and the terminal condition of a roll-out.

        With cut-in branches, the worst of all branches counts, gap by gap; with driver bounds, the
        two worlds of each branch are taken together (`_versions`).
        """
        s = self.settings
        # The ego's roll-out, so its stopping distance, is the same in every branch.
        stop_lead = stopping_distance(float(ego_final_speed(pred.terminal)), s.a_min, self.predictor.spec)[0]
        turned = self._ego_reaches_past_its_lane(pred)  # the ego's roll-out is the same in every branch
        gaps = overlap = slack = constrained = None
        stops_unseen = False
        main_lane_y = pred.lane_y
        for worlds in self._versions(pred):
            w_overlaps = [w.dy < s.lateral_margin for w in worlds]
            v_gaps, v_overlap = worlds[0].gaps, w_overlaps[0]
            if len(worlds) == 2:
                (lo, up), (lo_overlap, up_overlap) = worlds, w_overlaps
                use_up = np.where(up_overlap, up.gaps, np.inf) < np.where(lo_overlap, lo.gaps, np.inf)
                v_gaps, v_overlap = np.where(use_up, up.gaps, lo.gaps), lo_overlap | up_overlap
                # An object whose lane this cut-in version leaves as it is (all of them in the main
                # version) moves sideways only as its lane change already under way paces it. For a
                # driver between the bounds it is then between the worlds in x and in y, but not
                # jointly: pulling out of a queue towards the ego's lane, it can be as near as the
                # lower world has it and as far across as the upper one has it. So its gap counts
                # where either world's boxes overlap, and is the smaller of the two. An object that
                # the version sends to another lane stays per world: there the worlds' MOBIL gates
                # differ, and mixing them would put a car across the ego's lane while MOBIL holds it back.
                paced = np.abs(lo.lane_y - main_lane_y) < 1e-6
                v_gaps = np.where(paced[:, None], np.minimum(lo.gaps, up.gaps), v_gaps)
                w_overlaps = [np.where(paced[:, None], v_overlap, o) for o in w_overlaps]
            if gaps is None:
                gaps, overlap = v_gaps, v_overlap
            else:
                use_v = np.where(v_overlap, v_gaps, np.inf) < np.where(overlap, gaps, np.inf)
                gaps = np.where(use_v, v_gaps, gaps)
                overlap = overlap | v_overlap
            for w, w_overlap in zip(worlds, w_overlaps):
                # The terminal slack in plain floats, per object, merged over the branches (as in terminal_slack).
                w_slack, w_constrained = self._terminal_slack(w, w_overlap, stop_lead, behind_too=w is pred)
                if slack is None:
                    slack, constrained = w_slack, w_constrained
                else:
                    # np.where(constrained & w_constrained, np.minimum(slack, w_slack),
                    #          np.where(w_constrained, w_slack, slack)):
                    slack = [(_np_minimum(x, y) if c else y) if wc else x
                             for x, y, c, wc in zip(slack, w_slack, constrained, w_constrained)]
                    constrained = [c or wc for c, wc in zip(constrained, w_constrained)]
                stops_unseen = stops_unseen or (turned and bool(self.stops_unseen(w).any()))
        # The unmodelled vehicles' bound joins as one more object, index N + 1, always overlapping.
        masked = np.full((gaps.shape[0] + 1, gaps.shape[1]), np.inf)
        np.copyto(masked[:-1], gaps, where=overlap)
        if pred.unmodelled_gap is not None:
            masked[-1] = pred.unmodelled_gap
        flat = int(np.argmin(masked))
        j, m = divmod(flat, masked.shape[1])
        worst = float(masked[j, m])
        margin = min(worst, s.t_cap)
        binding = [j, m + 1] if math.isfinite(worst) else None
        first = None
        if not worst >= s.d_min:  # some step has a violation (or a NaN)
            violations = np.flatnonzero((masked < s.d_min).any(axis=0))
            first = int(violations[0]) + 1 if violations.size else None
        unmodelled = self._unmodelled_slack(pred, stop_lead)
        terminal_ok = (not stops_unseen and unmodelled >= -1e-6
                       and not any(c and not x >= -1e-6 for x, c in zip(slack, constrained)))  # NaN fails
        slack, constrained = np.array(slack), np.array(constrained, dtype=bool)
        return _Assessment(margin, binding, first, terminal_ok, overlap, constrained, slack, gaps, pred.jac_gaps,
                           unmodelled)

    def _versions(self, pred: Prediction) -> list[tuple[Prediction, ...]]:
        """The roll-outs of a candidate grouped by cut-in version (the main one first): with driver
        bounds each version's lower- and upper-world roll-outs (Snapshot.branches lists the lower
        worlds, then the upper ones in the same order), else each roll-out alone."""
        rollouts = [pred, *pred.branches]
        if self.predictor.bounds is None or len(rollouts) == 1:
            return [(r,) for r in rollouts]
        half, odd = divmod(len(rollouts), 2)
        if odd:
            raise ValueError(f"{len(rollouts)} roll-outs with driver bounds: expected a lower and an upper world each")
        return list(zip(rollouts[:half], rollouts[half:]))

    def _unmodelled_slack(self, pred: Prediction, stop_lead: float) -> float:
        """The terminal condition on the unmodelled vehicles (predictor.UnmodelledEnd), as on the modelled
        ones: the worst slack over them, each at its worst end of the envelope. Not a row of the QP
        (nor is their gap bound): a candidate that fails it is left uncertified."""
        end = pred.unmodelled_end
        if end is None:
            return math.inf
        s = self.settings
        stop_e = float(ego_final_speed(pred.terminal)) ** 2 / (2 * -s.a_min)
        lead = end.gap_ahead - (stop_lead - end.v_lo ** 2 / (2 * s.leader_braking))
        follow = end.gap_behind - (end.v_hi ** 2 / (2 * s.follower_braking) - stop_e)
        worst = float(np.min(np.minimum(lead, follow)))
        return worst if worst == worst else -math.inf  # NaN fails

    def terminal_slack(self, pred: Prediction, overlap: np.ndarray, stop_lead: float | None = None,
                       behind_too: bool = True):
        """RSS-style slack per object at the end of the horizon, and which objects it constrains.

        Objects near the ego at the end (still overlapping it laterally, on its target lane, or
        changing lanes onto it: a car that starts its change late in the horizon is not there yet):
        * a leader (ahead) must leave the ego room to stop behind it on the plan's continuation:
          gap_T − (D(v_e) − v_j²/2b_j), D the continuation's stopping distance (plan.stopping_distance);
        * a follower that the ego has moved in front of (behind, and not overlapping at the
          start) must have room to stop behind the ego braking hard: gap_T − (v_j²/2b_f − v_e²/2b_e),
          v_e²/2b_e less than the continuation's travel. With b_f ≤ b_e (the defaults are equal)
          the gap is smallest at the start or the end, so the end's slack is exact.
        * with `behind_too`, so must one already behind on the ego's lane: its IDM brakes no harder
          than b_f either, and a plan that ends braking in front of a much faster follower is
          rear-ended on its continuation (hard 2193789665498817013, always-FASTER, nominal drivers).
          `assess` asks it of the main roll-out only (with driver bounds the lower world, each
          IDM at its lowest acceleration over the box): asked of every branch, the box's fastest
          followers, which IDM slows in time, made the ego drive at 8 rather than 15 m/s.
        `stop_lead`, optional: D(v_e), if already worked out.
        """
        if stop_lead is None:
            stop_lead = stopping_distance(float(ego_final_speed(pred.terminal)), self.settings.a_min, self.predictor.spec)[0]
        slack, constrained = self._terminal_slack(pred, overlap, stop_lead, behind_too)
        return np.array(slack), np.array(constrained, dtype=bool)

    def _terminal_slack(self, pred: Prediction, overlap: np.ndarray, stop_lead: float,
                        behind_too: bool = True) -> tuple[list, list]:
        """terminal_slack's (slack, constrained), as lists of plain floats and bools."""
        s = self.settings
        terminal = pred.terminal.tolist()
        v_e = ego_final_speed(terminal)
        stop_e = v_e ** 2 / (2 * -s.a_min)
        near_y = VEHICLE_WIDTH + s.lateral_margin
        heading = pred.heading_to_ego_route.tolist() if pred.heading_to_ego_route is not None else None
        # Objects near the lane the ego ends on: its target lane, which the continuation steers it onto.
        # An ego that ends standing never moves again (nor turns: its heading changes only as it moves),
        # so it ends on the lane where it stands, however it was turned, and a car passing on its target
        # lane cannot reach it (hard 1443022666294150772, Safe SACD: standing at the merge lane's end,
        # LANE_LEFT pending, 22 dead ends on the cars passing on the lane beside).
        near_dy = pred.dy_target.tolist()
        if not v_e > 0:
            y_e, psi_e = float(pred.traj[0, 1, -1]), float(pred.traj[0, 2, -1])
            shift = pred.ego_lane_y - y_e  # dy_target is measured from the target lane's centre
            widened = half_extents(psi_e)[1] - VEHICLE_WIDTH / 2  # its turned box reaches this much further
            near_dy = [max(abs(dy + shift) - widened, 0.0) for dy in near_dy]
        if heading is not None and pred.waiting is not None and self._safe_entries:
            # A change that the rule still holds back starts only where braking can stop both cars in
            # time (physics.refuses_unsafe_entry): the stop is then safe when it comes, as for a car
            # still on its own lane.
            heading = [h and not w for h, w in zip(heading, pred.waiting.tolist())]
        # Per object in plain floats: with N + 1 objects, each numpy call costs more than its arithmetic.
        slack, constrained = [], []
        for j, (dy_t, at_end, at_start, gap_t) in enumerate(zip(near_dy, overlap[:, -1].tolist(),
                                                                 overlap[:, 0].tolist(), pred.gaps[:, -1].tolist())):
            v_j, dx = terminal_speed(terminal, j), terminal_offset(terminal, j)
            near = at_end or abs(dy_t) < near_y or (heading is not None and heading[j])
            ahead = dx > 0
            constrained.append(near and (ahead or (dx < 0 and (behind_too or not at_start))))
            v_j2 = v_j * v_j
            slack.append(gap_t - (stop_lead - v_j2 / (2 * s.leader_braking)) if ahead
                         else gap_t - (v_j2 / (2 * s.follower_braking) - stop_e))
        return slack, constrained

    def stops_unseen(self, pred: Prediction) -> np.ndarray:
        """(N+1,): the followers in whose way the ego would stop, unseen, braking after the horizon.

        highway-env's IDM brakes for a leader whose centre is on its lane (within a metre of
        it), so a turned ego stopped with its centre just past a lane line has a corner in the
        next lane that the traffic there does not see. Such a follower will not brake for
        the ego, so no stopping distance makes the stop safe: the terminal condition fails.
        Typically a slow lane change, turned hard, stopped short of a queue with a corner in
        the lane it left. The ego's stop: braking at a_min, moving in
        y along its final heading (no further than its target lane's centre), keeping its
        turned extent; the follower: on its target lane's centre. Not a row of the QP: no
        acceleration correction turns the ego, but other actions can.
        """
        if not self._ego_reaches_past_its_lane(pred):
            return np.zeros(pred.gaps.shape[0], dtype=bool)
        _, y_e, psi, v_e = pred.traj[0, :, -1]
        half_e = half_extents(psi)[1]
        reach = self.predictor.geometry.on_lane_reach
        travel = v_e ** 2 / (2 * -self.settings.a_min) * math.sin(psi)
        to_centre = pred.ego_lane_y - y_e
        if travel * to_centre > 0 and abs(travel) > abs(to_centre):
            travel = to_centre
        offset = np.abs(y_e + travel - pred.lane_y)  # from each follower's lane centre
        in_the_way = offset - half_e - VEHICLE_WIDTH / 2 < self.settings.lateral_margin
        return pred.moving & (terminal_offsets(pred.terminal) < 0) & (offset > reach) & in_the_way

    def _ego_reaches_past_its_lane(self, pred: Prediction) -> bool:
        """Whether the ego ends the roll-out turned so far that it may stop in a follower's way
        (stops_unseen): only a turned ego (about 0.2 rad and more) reaches that far past its centre."""
        psi = pred.traj[0, 2, -1]
        half_e = half_extents(psi)[1]
        return (pred.moving is not None
                and half_e + VEHICLE_WIDTH / 2 + self.settings.lateral_margin > self.predictor.geometry.on_lane_reach)

    def _candidate(self, action, nominal: _Assessment, status: str) -> CandidateResult:
        return CandidateResult(action=action, nominal_margin=nominal.margin, margin=nominal.margin,
                               terminal_ok=nominal.terminal_ok, status=status, binding=nominal.binding,
                               first_violation_step=nominal.first_violation,
                               correction=[0.0] * self.settings.horizon)

    # -------------------------------------------------------------- heuristic
    def _heuristic(self, snap, proposed, order):
        d_min = self.settings.d_min
        first = self.assess(self.predictor.predict(snap, [proposed])[0])
        cand = self._candidate(proposed, first, "heuristic")
        cand.certified = first.collision_free(d_min)
        if cand.certified:
            return cand, [cand]

        def judge(actions):
            for a, pred in zip(actions, self.predictor.predict(snap, actions)):
                assessment = self.assess(pred)
                c = self._candidate(a, assessment, "heuristic")
                c.certified = assessment.collision_free(d_min)
                yield c

        results = [cand] + _each_distinct(snap, cand, [a for a in ACTIONS if a != proposed], judge)
        return _best(results, order, self.settings.tie_tolerance, certified_only=False), results

    # ----------------------------------------------------------- optimisation
    def _optimisation(self, snap, proposed, order):
        s = self.settings
        nominal = self.predictor.predict(snap, [proposed])
        first = self.assess(nominal[0])
        self._rollouts[proposed] = nominal[0]
        if first.certifies(s.d_min):
            cand = self._candidate(proposed, first, "nominal")
            cand.certified = True
            return cand, [cand]
        # Minimal intervention: try to certify the proposed action with a correction first.
        results = self._solve(snap, [proposed], nominal, [first])
        if results[0].certified:
            return results[0], results
        results += _each_distinct(snap, results[0], [a for a in ACTIONS if a != proposed],
                                  lambda actions: self._solve(snap, actions))
        chosen = _best(results, order, s.tie_tolerance, certified_only=True)
        if chosen is None:  # last resort before the fallback: brake throughout
            self._try_braking(snap, results, order)
            chosen = _best(results, order, s.tie_tolerance, certified_only=True)
        if chosen is None:  # fallback: latest predicted collision, then largest gap
            chosen = _best(results, order, s.tie_tolerance, certified_only=False)
        return chosen, results

    def _qp(self, action: int) -> CompactMarginQP:
        if self._qps is None:
            s = self.settings
            self._qps = {a: CompactMarginQP(s.horizon, s.n_neighbours + 1, s.horizon, s.epsilon, s.osqp_settings())
                         for a in ACTIONS}
        return self._qps[action]

    def _solve(self, snap, actions: list[int], rollouts=None, assessed=None) -> list[CandidateResult]:
        """SQP over the correction u for each of `actions`, batched through the model.

        `rollouts`, optional: the actions' roll-outs at u = 0, already made, and `assessed` their assessments.
        """
        s = self.settings
        T, k = s.horizon, len(actions)
        u_lin = np.zeros((T, k))
        if rollouts is None:
            preds = self.predictor.predict(snap, actions, u_lin, jacobians=True)
        else:
            preds = list(rollouts)
            self.predictor.add_jacobians(snap, preds, actions, u_lin)
        if assessed is None:
            nominal = [self.assess(p) for p in preds]
        else:  # the same assessments, with the Jacobians just attached
            nominal = [replace(a, jac_gaps=p.jac_gaps) for p, a in zip(preds, assessed)]
        a_lo = [np.minimum(s.a_min, p.a_ego) for p in preds]  # u = 0 is always admissible
        a_hi = [np.maximum(s.a_max, p.a_ego) for p in preds]
        results = []
        for a, n, p in zip(actions, nominal, preds):
            r = self._candidate(a, n, "not solved")
            r.certified = n.certifies(s.d_min)
            results.append(r)
            self._rollouts[a] = p
        current = list(nominal)
        live = list(range(k))
        for it in range(s.sqp_iterations):
            u_new = u_lin.copy()
            solved = []
            for c in live:
                qp = self._solve_qp(actions[c], preds[c], current[c], a_lo[c], a_hi[c], u_lin[:, c], fresh=it == 0)
                r = results[c]
                r.iterations += qp.iterations
                r.solve_ms += qp.solve_ms
                r.status = qp.status
                if qp.status != "solved":
                    continue
                r.optimised_t = qp.t
                if qp.t < s.d_min:
                    # Not even the linearised problem reaches d_min: the candidate's SQP ends here,
                    # without a re-check. Replayed on 400 benchmark states, 1 in 183 such
                    # candidates was certified by the next iteration.
                    continue
                u_new[:, c] = qp.u
                solved.append((c, qp))
            if not solved:
                break
            cols = [c for c, _ in solved]
            rechecked = self.predictor.predict(snap, [actions[c] for c in cols], u_new[:, cols])
            for (c, qp), pred in zip(solved, rechecked):
                check = self.assess(pred)
                r = results[c]
                ok = check.certifies(s.d_min)
                if (ok and not r.certified) or (ok == r.certified and check.margin > r.margin):
                    r.certified = ok
                    r.margin, r.terminal_ok, r.binding = check.margin, check.terminal_ok, check.binding
                    r.first_violation_step = check.first_violation
                    r.correction = [float(x) for x in qp.u]
                    self._rollouts[actions[c]] = pred
                preds[c], current[c] = pred, check
            u_lin = u_new
            live = [c for c in cols if not results[c].certified]  # iterate only where it can still help
            if not live or it == s.sqp_iterations - 1:
                break
            # The next iteration's Jacobians, for the candidates it is for only.
            self.predictor.add_jacobians(snap, [preds[c] for c in live], [actions[c] for c in live], u_lin[:, live])
            for c in live:
                current[c] = replace(current[c], jac_gaps=preds[c].jac_gaps)
        return results

    def _solve_qp(self, action, p: Prediction, a: _Assessment, a_lo, a_hi, u_lin, fresh: bool):
        """One SQP iteration's QP for a candidate, linearised at `u_lin` (see MarginQP)."""
        s = self.settings
        per = self.predictor.spec.steps_per_action
        # Terminal slack (terminal_slack), the others held on their paths: the ego's stopping
        # distance enters with a minus sign for a leader, a plus sign for a follower.
        side = np.sign(terminal_offsets(p.terminal))[:, None]
        v_e = float(ego_final_speed(p.terminal))
        d_stop = np.where(side > 0, stopping_distance(v_e, s.a_min, self.predictor.spec)[1], v_e / -s.a_min)
        jac_slack = a.jac_gaps[:, -1, :] - side * d_stop * p.jac_v_ego[None, :]
        # The QP sees the gaps at the end of each policy step and the acceleration at its
        # start; the nonlinear re-check covers every simulation step.
        ends, starts = slice(per - 1, None, per), slice(0, None, per)
        return self._qp(action).solve(
            gaps=a.gaps[:, ends], jac_gaps=a.jac_gaps[:, ends], active=a.overlap[:, ends],
            a_lin=p.a_ego[starts], jac_a=p.jac_a[starts], a_lo=a_lo[starts], a_hi=a_hi[starts],
            t_cap=s.t_cap, slack=a.slack - s.backoff, jac_slack=jac_slack, constrained=a.constrained,
            u_lin=u_lin, fresh=fresh)

    def _try_braking(self, snap, results: list[CandidateResult], order: list[int]) -> None:
        """Certify, where the SQP did not, the plan that brakes at a_min at the start of every step.

        The ε-penalty keeps the QP away from large corrections, but a stopped ego can hold
        still only with u ≈ −KP_A·v_target (about −17 m/s²). The plan is the correction that
        takes the speed controller's output to a_min (`braking_plan`). Under it the ego's speeds
        no longer depend on its target speed, so the actions that keep its lane (IDLE, FASTER,
        SLOWER) drive the same roll-out: only the most preferred of them is tried, as a tie
        between them would go to it.
        """
        s = self.settings
        tried: dict = {}  # (route, lane) -> the candidate tried for it
        for c in sorted((c for c, r in enumerate(results) if not r.certified and r.same_as is None),
                        key=lambda c: order.index(results[c].action)):
            tried.setdefault(snap.ego_targets[results[c].action][1:], c)
        if not tried:
            return
        cols = list(tried.values())
        actions = [results[c].action for c in cols]
        spec, v0 = self.predictor.spec, float(snap.z0[3])
        u = np.array([braking_plan(v0, snap.ego_targets[a][0], s.a_min, spec) for a in actions]).T
        plans = self.predictor.predict(snap, actions, u)
        for j, (c, plan) in enumerate(zip(cols, plans)):
            check = self.assess(plan)
            if check.certifies(s.d_min):
                r = results[c]
                r.certified, r.status = True, "braking plan"
                r.margin, r.terminal_ok, r.binding = check.margin, check.terminal_ok, check.binding
                r.first_violation_step = None
                r.correction = [float(x) for x in u[:, j]]
                self._rollouts[r.action] = plan
        made = {r.action: r for r in results if r.same_as is None}
        for c, r in enumerate(results):
            if r.same_as is not None and made[r.same_as].status == "braking plan":
                results[c] = made[r.same_as].copied_for(r.action)

    # --------------------------------------------------------------- decision
    def _decide(self, step, snap, proposed, chosen: CandidateResult, candidates, start, outcome=None,
                plan: Plan | None = None, backup: CandidateResult | None = None, dead_end: dict | None = None,
                reason: str | None = None) -> Decision:
        s = self.settings
        certified = chosen.certified
        runs = certified or outcome == "dead_end"  # chosen's own corrections run (a dead end's: the plan's)
        braking = None if runs else s.a_min
        correction = chosen.correction[0] if runs and chosen.correction else 0.0
        if reason is None:
            reason = "" if certified else "no candidate is certified; braking at a_min"
        if self.kind == "heuristic":
            braking, correction = None, 0.0  # the paper's shield substitutes actions only
            reason = "" if certified else "no candidate keeps every predicted gap above d_min"
        cert = Certificate(
            step=step, state_digest=snap.digest, shield=self.kind, horizon=s.horizon, d_min=s.d_min,
            proposed=proposed, executed=chosen.action,
            intervened=chosen.action != proposed or braking is not None or abs(correction) > 1e-9,
            certified=certified, margin=chosen.margin if certified else None,
            correction=list(chosen.correction) if runs else [0.0] * s.horizon, braking=braking,
            candidates=candidates, solve_ms=(time.perf_counter() - start) * 1e3, reason=reason,
            outcome=outcome or ("certified" if certified else "uncertified"),
            plan=plan.to_dict() if plan is not None else None, backup=backup, dead_end=dead_end, drivers=s.drivers,
            branches=snap.branch_record(chosen.action))
        return Decision(chosen.action, correction, braking, cert)

    # ------------------------------------------------------------ the backup
    def _without_candidate(self, env, step, snap, proposed, fallback: CandidateResult, candidates, start) -> Decision:
        """No candidate is certified: the remembered plan, shifted to now and re-verified, runs; certified,
        it is a backup, else a dead end. Without a plan, the fallback (`fallback`) runs, braking at a_min."""
        s, spec = self.settings, self.predictor.spec
        plan = self._plan
        shift = plan.steps_since(env, spec.steps_per_action) if plan is not None else None
        if shift is None:  # nothing to fall back on: the episode's first decision, or another road
            return self._decide(step, snap, proposed, fallback, candidates, start,
                                reason="no candidate is certified and no plan is remembered; braking at a_min")
        v, target = float(snap.z0[3]), snap.ego_targets[IDLE][0]

        def remember(u):
            """The shifted plan with corrections u: its roll-out and assessment, remembered either way
            (re-verified at every use, it costs nothing to keep)."""
            (pred,) = self.predictor.predict(snap, [IDLE], u[:, None])
            self._plan = Plan.starting(env, IDLE, u, s.a_min, plan.certified_at, plan.shift + shift, snap.neighbours,
                                       pred)
            return pred, self.assess(pred)

        u = plan.corrections_after(shift, v, target, spec)
        pred, check = remember(u)
        idle = next((r for r in candidates if r.action == IDLE), None)
        backup = CandidateResult(action=IDLE, nominal_margin=idle.nominal_margin if idle else check.margin,
                                 margin=check.margin, terminal_ok=check.terminal_ok, status="backup",
                                 binding=check.binding, first_violation_step=check.first_violation,
                                 correction=[float(x) for x in u], certified=check.certifies(s.d_min))
        if backup.certified:
            return self._decide(step, snap, proposed, backup, candidates, start, outcome="backup",
                                plan=self._plan, backup=backup)
        # A dead end: the plan is still executed, uncertified. It is what the last certificate's
        # continuation argument rests on, where a switch to another action braking at a_min (the
        # fallback without a plan) is a move that nothing predicted.
        cause = self._dead_end_cause(env, snap, plan, shift, pred, check)
        if KP_A * (target - v) + u[0] > 0:
            # An uncertified plan speeds up only where the model predicts its first violation later than
            # holding the speed's, or, neither violating, a larger gap (past a violation the gaps of
            # overlapping boxes rank nothing); a tie holds.
            # Holding: a plan whose first steps carry no correction drove its speed controller from 2
            # to 9 m/s through a dead end into a car creeping off the merge-lane queue (hard
            # 1379436248322278097, random policy). Speeding up: a plan that crosses the through lane
            # in front of a faster car, held at 7.6 m/s half-way, was side-swiped (hard
            # 6263587088982152794, Safe SACD in training, agents.crashes).
            held = u.copy()
            held[0] = -KP_A * (target - v)
            as_it_is = self._plan
            _, held_check = remember(held)
            if not _speeding_up_is_better(check, held_check):
                u, check = held, held_check
                backup = replace(backup, margin=check.margin, terminal_ok=check.terminal_ok, binding=check.binding,
                                 first_violation_step=check.first_violation, correction=[float(x) for x in u])
                cause = {**cause, "held_speed": True}
            else:
                self._plan = as_it_is  # the plan as it is, speeding up, remembered above
                cause = {**cause, "held_speed": False}
        return self._decide(step, snap, proposed, backup, candidates, start, outcome="dead_end", plan=self._plan,
                            backup=backup, dead_end=cause,
                            reason="no candidate is certified, nor the remembered plan; the plan runs uncertified")

    def _dead_end_cause(self, env, snap, plan: Plan, shift: int, pred: Prediction, check: _Assessment) -> dict:
        """Why the remembered plan failed: the object it fails on, and whether the plan's prediction of
        the vehicles was wrong.

        Causes, in this order: "not_followed" (the decisions since the plan started did not all
        execute it: a state that could not be predicted was met with braking instead); "unmodelled" (it fails on the bound on the
        unmodelled vehicles, or on a vehicle the plan did not model); "untraced" (the plan's
        roll-out does not reach the present); "prediction" (a vehicle is where no branch of the
        plan's roll-out put it, nor between its worlds' bounds: the failing one if it is, else the
        one off by most); and, where
        every prediction held, yet the plan one step on fails, so that the terminal condition did
        not carry it over: "cut_in" (it fails in a cut-in branch only, a lane change that only
        the longer window admits) or "not_invariant" (the main roll-out fails).
        """
        n = self.settings.n_neighbours
        obj, why, in_branch = self._failure(pred, check)
        errors = {}  # vehicle id -> (its smallest distance to a branch's prediction [m], its name)
        m = shift * self.predictor.spec.steps_per_action
        trajs = [] if plan.rollout is None else [plan.rollout.traj] + [b.traj for b in plan.rollout.branches]
        if trajs and m < trajs[0].shape[2]:
            base = env.unwrapped
            alive = {id(v) for v in base.road.vehicles}
            named = [(0, base.vehicle, "the ego")] + [(1 + j, v, f"vehicle {j} of the plan")
                                                     for j, v in enumerate(plan.neighbours) if v is not None]
            # With driver bounds the worlds' roll-outs bound each vehicle's x: anywhere between is predicted.
            bounded = snap.upper_rows is not None
            for row, v, name in named:
                if id(v) not in alive:
                    continue
                x, y = float(v.position[0]), float(v.position[1])
                if bounded:
                    xs = [t[row, 0, m] for t in trajs]
                    dx = max(min(xs) - x, x - max(xs), 0.0)
                    errors[id(v)] = (math.hypot(dx, min(abs(y - t[row, 1, m]) for t in trajs)), name)
                else:
                    errors[id(v)] = (min(math.hypot(x - t[row, 0, m], y - t[row, 1, m]) for t in trajs), name)
        failing = snap.neighbours[obj] if obj is not None and obj < n else None
        worst = max(errors.values(), key=lambda e: e[0]) if errors else None
        result = {"object": obj, "vehicle_error": None if worst is None else worst[0]}
        if not plan.followed:
            return {"cause": "not_followed", "detail": f"{why}; the plan was not executed throughout", **result}
        if obj == n + 1 or (failing is not None and errors and id(failing) not in errors):
            what = "the bound on the unmodelled vehicles" if obj == n + 1 else f"vehicle {obj}, not modelled by the plan"
            return {"cause": "unmodelled", "detail": f"{why} ({what})", **result}
        if not errors:
            return {"cause": "untraced", "detail": why, **result}
        if failing is not None and errors[id(failing)][0] > PREDICTION_TOLERANCE:
            worst = errors[id(failing)]
        if worst[0] > PREDICTION_TOLERANCE:
            return {"cause": "prediction", "detail": f"{why}; {worst[1]} is {worst[0]:.2f} m from where the plan "
                                                     f"predicted it {shift} step(s) ago", **result}
        return {"cause": "cut_in" if in_branch else "not_invariant",
                "detail": f"{why}; every vehicle within {PREDICTION_TOLERANCE} m of the plan's prediction", **result}

    def _failure(self, pred: Prediction, check: _Assessment) -> tuple[int | None, str, bool]:
        """The object (as in `binding`) on which an uncertified roll-out fails, how, and whether in
        a cut-in branch only (the main roll-out alone would pass)."""
        alone = self.assess(replace(pred, branches=[])) if pred.branches else check
        in_branch = alone.certifies(self.settings.d_min)
        if check.first_violation is not None:
            obj = check.binding[0] if check.binding is not None else None
            return obj, (f"gap {check.margin:.2f} m below d_min at simulation step {check.binding[1]}, "
                         f"object {obj}"), in_branch
        short = np.flatnonzero(check.constrained & ~(check.slack >= -1e-6))
        if short.size:
            obj = int(short[np.argmin(check.slack[short])])
            return obj, f"terminal condition short by {-check.slack[obj]:.2f} m, object {obj}", in_branch
        if not check.unmodelled_slack >= -1e-6:
            return (self.settings.n_neighbours + 1,
                    f"terminal condition short by {-check.unmodelled_slack:.2f} m, the bound on the unmodelled vehicles",
                    in_branch)
        unseen = [int(j) for p in [pred, *pred.branches] for j in np.flatnonzero(self.stops_unseen(p))]
        if unseen:
            return unseen[0], f"the ego would stop unseen in the way of object {unseen[0]}", in_branch
        return None, "not certified", in_branch

    def _fallback_without_prediction(self, env, step, proposed, reason, start) -> Decision:
        """The state cannot be predicted: brake (optimisation) or keep the proposal (heuristic),
        uncertified; with a remembered plan (which cannot be re-verified), a dead end."""
        s = self.settings
        braking = s.a_min if self.kind == "optimisation" else None
        action = IDLE if self.kind == "optimisation" else proposed
        plan = self._plan
        remembered = plan is not None and plan.steps_since(env, env.unwrapped.config["simulation_frequency"]
                                                           // env.unwrapped.config["policy_frequency"]) is not None
        dead_end = {"cause": "bad_state", "detail": reason, "object": None, "vehicle_error": None} if remembered else None
        if remembered:
            plan.unfollowed()  # braking now, not the plan
        cert = Certificate(step=step, state_digest="", shield=self.kind, horizon=s.horizon, d_min=s.d_min,
                           proposed=proposed, executed=action, intervened=braking is not None or action != proposed,
                           certified=False, margin=None, correction=[0.0] * s.horizon, braking=braking,
                           candidates=[], solve_ms=(time.perf_counter() - start) * 1e3, reason=reason,
                           outcome="dead_end" if remembered else "uncertified", dead_end=dead_end,
                           drivers=s.drivers)
        return Decision(action, 0.0, braking, cert)

    def describe(self) -> dict:
        bounds = DRIVER_BOUNDS[self.settings.drivers]
        return {"kind": self.kind, **asdict(self.settings), "driver_bounds": None if bounds is None else bounds.to_dict()}


def _np_minimum(x: float, y: float) -> float:
    """np.minimum on two floats: the smaller, x on a tie, NaN if either is NaN."""
    if x <= y or x != x:
        return x
    return y


def _each_distinct(snap, done: CandidateResult, actions: list[int], work) -> list[CandidateResult]:
    """The results for `actions`, from `work(distinct actions)` on those whose targets (speed and
    lane) differ from `done`'s and from each other's: an action with the same targets as another,
    say LANE_LEFT on the upper lane (IDLE's), has the same roll-outs and QPs, and takes a copy of
    that one's result."""
    first = {snap.ego_targets[done.action]: done.action}
    twin = {a: first.setdefault(snap.ego_targets[a], a) for a in actions}
    made = {done.action: done}
    distinct = [a for a in actions if twin[a] == a]
    if distinct:
        made.update((r.action, r) for r in work(distinct))
    return [made[a] if twin[a] == a else made[twin[a]].copied_for(a) for a in actions]


def _as_action(action) -> int:
    if isinstance(action, np.ndarray) and action.size == 1:
        action = action.reshape(()).item()
    try:
        value = int(action)
    except (TypeError, ValueError):
        raise ValueError(f"action must be an integer in 0..{len(ACTIONS) - 1}, got {action!r}") from None
    if value != action or value not in ACTIONS:
        raise ValueError(f"action must be an integer in 0..{len(ACTIONS) - 1}, got {action!r}")
    return value


def _preference_order(proposed: int, preference) -> list[int]:
    order = [proposed]
    for a in list(preference or []) + list(ACTIONS):
        a = int(a)
        if a not in order and a in ACTIONS:
            order.append(a)
    return order


def _speeding_up_is_better(plan: _Assessment, held: _Assessment) -> bool:
    """Whether a dead end's plan as it is beats it holding the speed: a later first violation, or,
    neither violating, a larger gap."""
    if plan.first_violation is None and held.first_violation is None:
        return plan.margin > held.margin
    return (math.inf if plan.first_violation is None else plan.first_violation) > (
        math.inf if held.first_violation is None else held.first_violation)


def _best(results: list[CandidateResult], order: list[int], tie: float, certified_only: bool):
    """The best candidate: certified first, then latest first violation, then largest margin, then preference."""
    pool = [r for r in results if r.certified] if certified_only else list(results)
    if not pool:
        return None

    def key(r: CandidateResult):
        latest = math.inf if r.first_violation_step is None else r.first_violation_step
        return (r.certified, latest, r.margin)

    top = max(key(r) for r in pool)
    tied = [r for r in pool if key(r)[:2] == top[:2] and key(r)[2] >= top[2] - tie]
    return min(tied, key=lambda r: order.index(r.action))
