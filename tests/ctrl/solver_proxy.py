"""OSQP's solver as a controller drives it, reporting another status and/or solution (fault tests)."""

from __future__ import annotations

from types import SimpleNamespace


class SolverProxy:
    """Wraps an ``osqp.OSQP`` solver; ``status`` replaces ``info.status_val``, ``x`` the solution's x."""

    def __init__(self, qp, status=None, x=None):
        self._qp, self._status, self._x = qp, status, x

    def __getattr__(self, name):
        return getattr(self._qp, name)

    @property
    def info(self):
        info = self._qp.info
        if self._status is None:
            return info
        return SimpleNamespace(status_val=self._status, iter=info.iter, solve_time=info.solve_time)

    @property
    def solution(self):
        sol = self._qp.solution
        return sol if self._x is None else SimpleNamespace(x=self._x, y=sol.y)
