"""The optimisation shield's quadratic program, set up once and updated in place.

For one candidate action, with z = [u_0 .. u_{T-1}, t]:

    minimise    (ε/2)·||u||² − t
    subject to  t − ∇g_{j,m}·u ≤ g_{j,m}(ū) − ∇g_{j,m}·ū     gap rows, one per object j and step m
                lo_m ≤ a_m(ū) + ∇a_m·(u − ū) ≤ hi_m          acceleration rows, one per step m
                t ≤ t_cap
                ∇s_j·u ≥ ∇s_j·ū − s_j(ū)                     terminal safe-stop rows, one per object

linearised at ū. Rows that do not apply (no lateral overlap, no terminal condition)
are switched off through infinite bounds, so the sparsity pattern never
changes: OSQP is set up once and then only `update`d and warm-started.

Warm start. A first solve at a new state starts from a guess built from the
data, not from whatever this instance solved last: u = ū, t = the smallest
active gap (or t_cap), and a unit dual on that row, which is the exact optimum
when nothing else binds. A re-solve in the same SQP starts from OSQP's last
iterate. Replayed on 675 QPs captured from the shield, this with α = 1 and a
termination check every 10 iterations (instead of 1.6 and 25) halves OSQP's
iterations: 118 against 237 on first solves, 71 against 115 on re-solves, in the
mean. With rho held fixed (`adaptive_rho` off: an adapted rho carries over from one solve to
the next; fixing it took 1% fewer iterations on 400 benchmark states), it also makes a
decision independent of the ones before it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp

INF = np.inf


@dataclass
class QPResult:
    status: str  # OSQP's status string; only "solved" counts
    u: np.ndarray  # (T,) correction [m/s²]
    t: float  # optimal minimum gap of the linearised problem [m]
    iterations: int
    solve_ms: float


class MarginQP:
    """One OSQP instance for a fixed (T_n, number of objects, number of steps)."""

    def __init__(self, horizon: int, n_objects: int, n_steps: int, epsilon: float, settings: dict) -> None:
        """`n_steps`: the instants at which gaps and accelerations are constrained."""
        self.T, self.J, self.M = horizon, n_objects, n_steps
        nz = horizon + 1
        n_gap, n_acc, n_term = n_objects * n_steps, n_steps, n_objects
        self.rows = {"gap": slice(0, n_gap), "acc": slice(n_gap, n_gap + n_acc),
                     "cap": slice(n_gap + n_acc, n_gap + n_acc + 1),
                     "term": slice(n_gap + n_acc + 1, n_gap + n_acc + 1 + n_term)}
        n_rows = n_gap + n_acc + 1 + n_term
        # Fixed pattern: gap rows use every u and t; acceleration and terminal rows every u; cap row t.
        pattern = np.zeros((n_rows, nz), dtype=bool)
        pattern[self.rows["gap"], :] = True
        pattern[self.rows["acc"], :horizon] = True
        pattern[self.rows["term"], :horizon] = True
        pattern[self.rows["cap"], horizon] = True
        cols, rows = np.nonzero(pattern.T)  # column by column, rows ascending: CSC data order
        indptr = np.r_[0, np.cumsum(pattern.sum(axis=0))]
        A = sp.csc_matrix((np.ones(len(rows)), rows, indptr), shape=(n_rows, nz))
        P = sp.csc_matrix(sp.diags(np.r_[np.full(horizon, epsilon), 0.0]))
        P = sp.triu(P, format="csc")
        q = np.r_[np.zeros(horizon), -1.0]
        self.n_rows, self.nz = n_rows, nz
        self.solver = osqp.OSQP()
        self.solver.setup(P, q, A, -np.full(n_rows, INF), np.full(n_rows, INF), **settings)
        # In CSC order each u column holds the gap, acceleration and terminal rows, in that order
        # (the cap row uses t only); the t column, ones on the gap rows and the cap row.
        self._u_rows = np.zeros((n_gap + n_acc + n_term, horizon))
        self._values = np.ones(len(rows))
        self._n_u_values = horizon * len(self._u_rows)
        self._lo = np.full(n_rows, -INF)
        self._hi = np.full(n_rows, INF)
        self._hi[self.rows["cap"]] = 0.0  # set to t_cap at each solve
        # OSQP's update() clips infinite bounds to its own infinity on every call; do it once here.
        self._osqp_inf = float(self.solver.constant("OSQP_INFTY"))
        self._x0, self._y0 = np.zeros(nz), np.zeros(n_rows)

    def _guess(self, gap_hi: np.ndarray, t_cap: float, u_lin: np.ndarray) -> None:
        """x0 = [ū, smallest gap or t_cap], y0 = a unit dual on the row that gives it."""
        k = int(np.argmin(gap_hi))
        x0, y0 = self._x0, self._y0
        x0[:self.T] = u_lin
        y0[:] = 0.0
        if gap_hi[k] < t_cap:
            x0[self.T] = gap_hi[k]
            y0[k] = 1.0
        else:
            x0[self.T] = t_cap
            y0[self.rows["cap"].start] = 1.0

    def solve(self, gaps, jac_gaps, active, a_lin, jac_a, a_lo, a_hi, t_cap, slack, jac_slack, constrained,
              u_lin, fresh: bool = True) -> QPResult:
        """Update the program at the linearisation point ū = `u_lin` and solve it.

        `fresh`: start from the guess (see the module's doc) rather than from the last solve.
        """
        T, n_gap, n_acc = self.T, self.J * self.M, self.M
        lo, hi = self._lo, self._hi
        # Rows that do not apply keep their coefficients and get infinite bounds: zeroing them
        # would change the numerics of the factorisation from one update to the next.
        jg = jac_gaps.reshape(-1, T)  # (J·M, T), object-major
        u_rows = self._u_rows
        np.negative(jg, out=u_rows[:n_gap])
        u_rows[n_gap:n_gap + n_acc] = jac_a
        u_rows[n_gap + n_acc:] = jac_slack
        hi[self.rows["gap"]] = np.where(active.reshape(-1), gaps.reshape(-1) - jg @ u_lin, INF)
        offset = a_lin - jac_a @ u_lin
        acc = self.rows["acc"]
        lo[acc], hi[acc] = a_lo - offset, a_hi - offset
        hi[self.rows["cap"]] = t_cap
        lo[self.rows["term"]] = np.where(constrained, jac_slack @ u_lin - slack, -INF)

        values = self._values
        values[:self._n_u_values].reshape(T, -1)[...] = u_rows.T
        if not (np.isfinite(values).all() and not np.isnan(lo).any() and not np.isnan(hi).any()):
            return QPResult("non-finite problem data", np.zeros(T), -INF, 0, 0.0)
        start = time.perf_counter()
        # Straight to the extension: the wrapper's update() re-reads OSQP's infinity and keeps
        # data for derivatives, and its solve() copies every info field; this shield needs
        # none of that (pinned: osqp 1.1).
        inf = self._osqp_inf
        ext = self.solver._solver
        ext.update_data_vec(q=None, l=np.maximum(lo, -inf), u=np.minimum(hi, inf))
        ext.update_data_mat(P_x=None, P_i=None, A_x=values, A_i=None)
        if fresh:
            self._guess(hi[self.rows["gap"]], t_cap, u_lin)
            ext.warm_start(self._x0, self._y0)
        ext.solve()
        elapsed_ms = (time.perf_counter() - start) * 1e3
        info = ext.info
        status = info.status
        x = np.array(ext.solution.x, dtype=float)
        if status == "solved" and not np.isfinite(x).all():
            status = "solved with non-finite solution"
        return QPResult(status=status, u=x[:T].copy(), t=float(x[T]), iterations=int(info.iter),
                        solve_ms=elapsed_ms)


class CompactMarginQP:
    """A MarginQP over only the objects that some row applies to: one instance per number of objects.

    An object without lateral overlap at any step and without a terminal condition has only
    switched-off rows, which OSQP still carries through every iteration. Dropping them took
    OSQP from 0.153 to 0.111 ms in the mean, with the same iterations (benchmarks/bench_qp.py);
    each instance keeps its sparsity pattern.
    """

    def __init__(self, horizon: int, n_objects: int, n_steps: int, epsilon: float, settings: dict) -> None:
        self.instances = {k: MarginQP(horizon, k, n_steps, epsilon, settings) for k in range(1, n_objects + 1)}
        self._last_kept: tuple | None = None

    def solve(self, gaps, jac_gaps, active, a_lin, jac_a, a_lo, a_hi, t_cap, slack, jac_slack, constrained,
              u_lin, fresh: bool = True) -> QPResult:
        """MarginQP.solve on the objects with an active gap row or a terminal condition (at least one)."""
        kept = np.flatnonzero(active.any(axis=1) | constrained)
        if kept.size == 0:
            kept = np.zeros(1, dtype=int)  # its rows are all off: t = t_cap within the bounds
        key = tuple(kept.tolist())
        # OSQP's last iterate is a warm start only for the same rows.
        fresh = fresh or key != self._last_kept
        self._last_kept = key
        return self.instances[len(key)].solve(
            gaps=gaps[kept], jac_gaps=jac_gaps[kept], active=active[kept], a_lin=a_lin, jac_a=jac_a, a_lo=a_lo,
            a_hi=a_hi, t_cap=t_cap, slack=slack[kept], jac_slack=jac_slack[kept], constrained=constrained[kept],
            u_lin=u_lin, fresh=fresh)
