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

    def solve(self, gaps, jac_gaps, active, a_lin, jac_a, a_lo, a_hi, t_cap, slack, jac_slack, constrained,
              u_lin) -> QPResult:
        """Update the program at the linearisation point ū = `u_lin` and solve it."""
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
        values[:self._n_u_values] = u_rows.T.ravel()
        if not (np.all(np.isfinite(values)) and not np.any(np.isnan(lo)) and not np.any(np.isnan(hi))):
            return QPResult("non-finite problem data", np.zeros(T), -INF, 0, 0.0)
        start = time.perf_counter()
        # Straight to the extension: the wrapper's update() re-reads OSQP's infinity and keeps
        # data for derivatives, which this shield never asks for (pinned: osqp 1.1).
        inf = self._osqp_inf
        self.solver._solver.update_data_vec(q=None, l=np.maximum(lo, -inf), u=np.minimum(hi, inf))
        self.solver._solver.update_data_mat(P_x=None, P_i=None, A_x=values, A_i=None)
        result = self.solver.solve(raise_error=False)
        elapsed_ms = (time.perf_counter() - start) * 1e3
        info = result.info
        x = np.asarray(result.x if result.x is not None else np.full(self.nz, np.nan), dtype=float)
        status = info.status
        if status == "solved" and not np.all(np.isfinite(x)):
            status = "solved with non-finite solution"
        return QPResult(status=status, u=x[:T].copy(), t=float(x[T]), iterations=int(info.iter),
                        solve_ms=elapsed_ms)
