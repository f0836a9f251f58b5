"""
OSQP's per-solve time limit, as both MPCs set it (no import of osqp: it acts on a solver).

Both MPCs bound each solve with it in real time (their ``set_time_limit``).
"""

#: OSQP's own "no time limit" (osqp_api_constants.h: OSQP_TIME_LIMIT = 1e10 s); 0 is refused.
NO_TIME_LIMIT = 1.0e10


def osqp_time_limit(solver, seconds: float) -> None:
    """
    Bound OSQP's run time per solve to ``seconds`` (wall); 0 or less removes the bound.

    A solve stopped by the bound returns the status 'run time limit reached', which the MPCs
    treat like any other unsolved QP: the bounded fallback, counted.  OSQP checks the time
    once per iteration, so a solve ends within one iteration (a few us here) of the bound.
    """
    solver.update_settings(time_limit=float(seconds) if seconds > 0.0 else NO_TIME_LIMIT)
