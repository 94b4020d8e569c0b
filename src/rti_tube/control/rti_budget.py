"""The time budget of a tick and the QP backend's work, as the real-time iteration accounts for them.

:class:`~rti_tube.control.rti_settings.BudgetSettings` caps a tick's QP iterations by the wall
time left (``tick``, ``feedback``) at a running estimate of the time per iteration, at least
``min_iter`` and at most ``iterations_per_factorization`` refactorizations' worth;
:class:`IterationBudget` keeps those estimates, fixes the ADMM step size at OSQP's own estimate
(``SolverSettings.rho_from_estimate``, at setup) and reads the backend's factorizations and wall
times, which every tick's record of :class:`~rti_tube.control.rti_log.RTILog` attributes to it.
"""

from __future__ import annotations

import math

from .rti_settings import BudgetSettings
from .rti_state import RTIState

__all__ = ["IterationBudget"]


class IterationBudget(RTIState):
    """The iteration cap of a budgeted solve, the ADMM step size and the backend's work (module docstring)."""

    def _iteration_cap(self, bud: BudgetSettings, left: float) -> int:
        """The iterations of a budgeted solve with ``left`` seconds: those that fit, at least ``min_iter``, at
        most ``iterations_per_factorization`` refactorizations' worth."""
        cap = max(bud.min_iter, int(left / self._t_iter)) if left > 0.0 else bud.min_iter
        if bud.iterations_per_factorization is not None and self._t_fact > 0.0:
            cap = min(cap, max(bud.min_iter, int(bud.iterations_per_factorization * self._t_fact / self._t_iter)))
        return cap

    def _calibrate_rho(self) -> None:
        """Fix the ADMM step size at OSQP's own estimate for this QP (``rho_from_estimate``; setup only).

        Solves the first QP (at the guess) up to ``osqp.max_iter`` iterations and replaces ``rho`` by
        the estimate OSQP computes from the ratio of its primal and dual residuals (the value its
        adaptive rule would move to), until the estimate agrees with ``rho`` within a factor 2
        (at most 6 rounds; each is one refactorization). ``osqp.rho`` is an upper bound: the
        estimate only lowers it (a QP that the guess already solves has vanishing residuals and
        an estimate without meaning, typically huge). The result of these solves is discarded.
        """
        b = self.engine.backend
        set_rho = getattr(b, "set_rho", None)
        if set_rho is None:
            return
        rho = top = float(self.settings.solver.osqp.rho)
        b.set_max_iter(self.settings.solver.osqp.max_iter)
        for _ in range(6):
            self.engine.solve(self._ybar)
            est = float(getattr(getattr(b, "last_info", None), "rho_estimate", math.nan))
            if not (math.isfinite(est) and est > 0.0):
                break
            est = min(max(est, 1e-6), top)
            if 0.5 <= est / rho <= 2.0:
                break
            rho = est
            set_rho(rho)
        self.rho = rho

    def work_counters(self) -> tuple[int, float, float]:
        """The backend's cumulative work: KKT factorizations, wall time [s] in matrix updates, in solves.

        Differences of two readings attribute that work to a window of the caller's (the fixed-rate
        runner's tick: a feedback and the preparation after it), whatever records the phases wrote.
        """
        b = self.engine.backend
        return int(getattr(b, "factorizations", 0)), float(getattr(b, "t_factor", 0.0)), float(getattr(b, "t_solve", 0.0))

    def _since_mark(self) -> tuple[int, float, float]:
        """Backend factorizations and wall times [s] (matrix updates, solves) since the last record; moves the mark."""
        now = self.work_counters()
        m = self._mark
        self._mark = now
        return now[0] - m[0], now[1] - m[1], now[2] - m[2]

    def _learn_iter_time(self, wall: float, iterations: int) -> None:
        """Running average of the wall time per QP iteration (the ``time_budget`` cap)."""
        if iterations > 0 and math.isfinite(wall) and wall > 0.0:
            self._t_iter += 0.3 * (wall / iterations - self._t_iter)

    @property
    def iteration_time(self) -> float:
        """The running estimate of the wall time of one QP iteration [s] used by ``time_budget``."""
        return self._t_iter
