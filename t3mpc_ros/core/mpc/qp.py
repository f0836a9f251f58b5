"""
OSQP with the per-step overhead of its Python wrapper removed, for the MPCs' hot loop.

A controller step updates the vectors (and in robot mode the values of A) of a QP whose
structure was set up once, solves it and reads the solution, status and iteration count.
The ``osqp.OSQP`` wrapper (1.x) spends on each of those calls more time in Python than
the solver needs for the small QPs here: ``update`` looks up OSQP_INFTY through the
extension's constants, clamps l and u and fills a cache kept for the solver's derivative
feature; ``solve`` copies all 18 fields of the solver's info into a fresh namespace.
:class:`FastOSQP` is a drop-in subclass: ``setup``, ``update_settings`` and
``warm_start`` are inherited unchanged, ``update`` does the same clamping and hands the
arrays to the same extension calls, and ``solve`` returns the same result fields (``x``,
``y``, ``info.status``, ``info.iter``, ...), the info fields read from the solver when
asked for.  Derivatives (``adjoint_derivative_*``) are not available on it; nothing here
uses them.
"""

import numpy as np
import osqp

#: OSQP's infinity (osqp 1.x: 1e30); bounds are clamped to it as the wrapper does.
OSQP_INFTY = 1.0e30


class _Info:
    """The solver's info after one solve; fields are read when accessed (like the wrapper's)."""

    __slots__ = ('status', 'iter', '_live')

    def __init__(self, live):
        self._live = live
        self.status = live.status
        self.iter = live.iter

    def __getattr__(self, name):
        return getattr(self._live, name)


class _Result:
    """x of one solve (read at once), y and the info as ``osqp.OSQP.solve`` returns them."""

    __slots__ = ('x', 'info', '_solution')

    def __init__(self, solution, info):
        self._solution = solution
        self.x = solution.x
        self.info = info

    @property
    def y(self):
        """Return the dual solution (read when asked for: the MPCs never use it)."""
        return self._solution.y


class FastOSQP(osqp.OSQP):
    """``osqp.OSQP`` with a lean ``update`` and ``solve`` (module docstring)."""

    def update(self, q=None, l=None, u=None, Px=None, Px_idx=None, Ax=None,  # noqa: E741
               Ax_idx=None):
        """Update q, l, u and/or the values of A (and P) as ``osqp.OSQP.update`` does."""
        if l is not None:
            l = np.maximum(l, -OSQP_INFTY)   # noqa: E741 (osqp's own keyword names)
        if u is not None:
            u = np.minimum(u, OSQP_INFTY)
        if q is not None or l is not None or u is not None:
            self._solver.update_data_vec(q=q, l=l, u=u)
        if Px is not None or Px_idx is not None or Ax is not None or Ax_idx is not None:
            self._solver.update_data_mat(P_x=Px, P_i=Px_idx, A_x=Ax, A_i=Ax_idx)

    def solve(self, raise_error=False):
        """Solve; return x, y and info (status, iter, ...) as ``osqp.OSQP.solve`` does."""
        solver = self._solver
        solver.solve()
        info = _Info(solver.info)
        if raise_error and info.status != 'solved':
            raise osqp.OSQPException(solver.info.status_val)
        return _Result(solver.solution, info)
