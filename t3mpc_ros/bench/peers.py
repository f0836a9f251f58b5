"""The package against its peers: QP solvers, do-mpc on the same QP, pyit2fls on the same rules."""

import importlib
import time
from typing import Any, Dict, List, Optional
import warnings

import numpy as np

from t3mpc_ros.bench.cores import current_core, scenario_on
from t3mpc_ros.bench.stats import stats, time_solver


# ---------------------------------------------------------------------------- QP solvers
def record_paper_qps(ny: int, steps: int):
    """
    Return the paper-mode QPs of a constrained pulse-tracking run and the package's results.

    The package's results are its times and its statuses ({status: count}).

    |u| <= 2, |du| <= 0.5, ny = nu, the package's default tolerances; each QP as
    (P, q, A, l, u) dense, with the time of ``PaperMPC.solve`` (OSQP set up once, updated,
    warm started) on it.
    """
    from t3mpc_ros.core.mpc import discrete_model, PaperMPC, PaperMPCSettings
    s = PaperMPCSettings(ny=ny, nu=ny, u_min=(-2.0,) * 3, u_max=(2.0,) * 3,
                         du_min=(-0.5,) * 3, du_max=(0.5,) * 3)
    mpc = PaperMPC(s)
    Ad, Bd, _ = discrete_model(s)
    x = np.array([0.5, -0.5, 1.5])
    qps, times, active, statuses = [], [], 0, {}
    for k in range(steps):
        t = (k + 1 + np.arange(ny)) * s.T
        w = np.stack([np.sign(np.sin(0.8 * t + j)) for j in range(3)], axis=1)
        qps.append(mpc.qp(x, mpc.v_prev, w) + (mpc.v_prev.copy(),))
        start = time.perf_counter()
        result = mpc.solve(x, w)
        times.append(time.perf_counter() - start)
        qps[-1] += (np.asarray(result.plan if result.plan is not None else result.v),)
        active += result.active
        statuses[result.status] = statuses.get(result.status, 0) + 1
        x = Ad @ x + Bd @ result.v
    return mpc, qps, times, active / steps, statuses


def _inequalities(A, lo, hi):
    """Rows C z >= b of l <= A z <= u without the infinite sides."""
    up, down = hi < 1e29, lo > -1e29
    return np.vstack([-A[up], A[down]]), np.concatenate([-hi[up], lo[down]])


#: The peers measured side by side (pinned in requirements-test.txt; none is a dependency of
#: the package's nodes): the dense QP solvers, do-mpc with CasADi, and pyit2fls.
DENSE_SOLVERS = ('quadprog', 'daqp', 'clarabel', 'piqp', 'proxsuite')


PEERS = DENSE_SOLVERS + ('casadi', 'do_mpc', 'pyit2fls')


def require_peers() -> Dict[str, Any]:
    """
    Import every peer; return {name: module}.

    :raises RuntimeError: naming the first peer that does not import (a missing peer is an
        error, not a gap in the figures).
    """
    modules = {}
    for name in PEERS:
        try:
            with warnings.catch_warnings():
                # do-mpc warns at import about its optional extras (ONNX, opcua, PyTorch).
                warnings.simplefilter('ignore')
                modules[name] = importlib.import_module(name)
        except ImportError as err:
            raise RuntimeError('the peer {} does not import ({}): requirements-test.txt '
                               'pins it, and every peer is measured'.format(name, err)) from None
    return modules


def _solvers(settings) -> Dict[str, Any]:
    """Return {name: solve(P, q, A, l, u) -> (z or None, status)} for OSQP and the peers."""
    peers = require_peers()
    quadprog, daqp, clarabel, piqp = (peers[name] for name in DENSE_SOLVERS[:4])
    import osqp
    from proxsuite import proxqp
    from scipy import sparse

    def solve_quadprog(P, q, A, lo, hi):
        C, b = _inequalities(A, lo, hi)
        return quadprog.solve_qp(P, -q, C.T, b)[0], 'solved'

    def solve_osqp_fresh(P, q, A, lo, hi):
        fresh = osqp.OSQP()
        fresh.setup(P=sparse.triu(sparse.csc_matrix(P), format='csc'), q=q,
                    A=sparse.csc_matrix(A), l=lo, u=hi, eps_abs=settings.eps_abs,
                    eps_rel=settings.eps_rel, verbose=False)
        result = fresh.solve(raise_error=False)
        return result.x, str(result.info.status)

    def solve_daqp(P, q, A, lo, hi):
        z, _, flag, _ = daqp.solve(P, q, A, np.minimum(hi, 1e30), np.maximum(lo, -1e30))
        return z, 'solved' if flag >= 1 else 'exitflag_{}'.format(flag)

    def solve_clarabel(P, q, A, lo, hi):
        C, b = _inequalities(A, lo, hi)
        opts = clarabel.DefaultSettings()
        opts.verbose = False
        solver = clarabel.DefaultSolver(
            sparse.triu(sparse.csc_matrix(P), format='csc'), q, sparse.csc_matrix(-C),
            -b, [clarabel.NonnegativeConeT(b.size)], opts)
        result = solver.solve()
        return np.asarray(result.x), str(result.status)

    def solve_piqp(P, q, A, lo, hi):
        solver = piqp.DenseSolver()
        solver.settings.verbose = False
        solver.setup(P, q, None, None, A, np.maximum(lo, -1e30), np.minimum(hi, 1e30))
        status = solver.solve()
        return solver.result.x, str(status).split('.')[-1]

    def solve_proxsuite(P, q, A, lo, hi):
        result = proxqp.dense.solve(P, q, None, None, A, np.maximum(lo, -1e20),
                                    np.minimum(hi, 1e20), eps_abs=settings.eps_abs)
        return result.x, str(result.info.status).split('.')[-1]

    return {'quadprog': solve_quadprog, 'osqp_setup_each_step': solve_osqp_fresh,
            'daqp': solve_daqp, 'clarabel': solve_clarabel, 'piqp': solve_piqp,
            'proxsuite': solve_proxsuite}


def _compare_solvers(qps, solvers, n_first: int) -> Dict[str, Any]:
    """
    Solve each QP (P, q, A, l, u, the package's first move) with every solver in turn.

    :returns: {solver: times, statuses and the largest error of the first move (its first
        n_first entries) against quadprog's exact solution}, and 'package_error': the
        largest error of the package's first moves against it.
    """
    times = {name: [] for name in solvers}
    errors = {name: [] for name in solvers}
    statuses: Dict[str, Dict[str, int]] = {name: {} for name in solvers}
    exact = []
    for P, q, A, lo, hi, first in qps:
        ref = None
        for name, solve in solvers.items():
            start = time.perf_counter()
            try:
                z, status = solve(P, q, A, lo, hi)
            except Exception as err:          # a solver's own failure is a status here
                z, status = None, 'error_' + type(err).__name__
            times[name].append(time.perf_counter() - start)
            statuses[name][status] = statuses[name].get(status, 0) + 1
            if name == 'quadprog':
                ref = z
            if ref is not None and z is not None:
                errors[name].append(float(np.max(np.abs(np.asarray(z)[:n_first]
                                                        - ref[:n_first]))))
        if ref is not None and first is not None:
            exact.append(float(np.max(np.abs(first[:n_first] - ref[:n_first]))))
    out: Dict[str, Any] = {name: dict(stats(times[name]), statuses=statuses[name],
                                      max_error_vs_quadprog=max(errors[name], default=None))
                           for name in solvers}
    out['package_error'] = max(exact, default=None)
    return out


def solver_comparison(ny: int, steps: int) -> Dict[str, Any]:
    """Solve the same recorded paper-mode QPs with OSQP and every peer, interleaved."""
    mpc, qps, package_times, active, package_statuses = record_paper_qps(ny, steps)
    compared = _compare_solvers([qp[:5] + (qp[6],) for qp in qps], _solvers(mpc.settings), 3)
    out = {'variables': int(mpc.A_c.shape[1]), 'constraints': int(mpc.A_c.shape[0]),
           'active_constraint_fraction': active,
           'osqp_update_warm (package)': dict(
               stats(package_times), max_error_vs_quadprog=compared.pop('package_error'),
               statuses=package_statuses)}
    out.update(compared)
    return out


def record_robot_qps(steps: int, changes: Optional[Dict[str, Any]] = None):
    """
    Return the robot-mode QPs of a robot_perturbed run (N = 25), condensed, and the package's.

    Each step's QP (the sparse form the package gives OSQP: states, inputs and heading
    slacks) is recorded after the step and condensed onto the inputs and slacks, the form
    a dense solver takes: the dynamics rows E x = b - B w (E unit lower triangular)
    give x = E^-1 (b - B w), so z = Z w + z0 and the QP in w has H = Z' P Z,
    f = Z' (P z0 + q) and the remaining rows G = A_rest Z with bounds shifted by
    A_rest z0.  The package's figure is OSQP's part of the step (update of q, l, u and A
    with the refactorization it implies, and the solve), timed in the step.

    :param changes: robot_mpc settings changed from the scenario's (tests: tolerances).
    :returns: (the QPs as (H, f, G, l, u, the package's first move or None), the
        package's OSQP times, its statuses, the condensing times, variables, constraints).
    """
    from scipy.linalg import solve_triangular
    loop = current_core().scenario.ClosedLoop(scenario_on(
        current_core(), 'robot_perturbed', steps * 0.02 + 2.5, 'robot_mpc', changes or {}))
    mpc = loop.controller
    spent = time_solver(mpc)
    N = mpc.N
    nx = 3 * N
    upper = mpc._P.toarray()
    P = upper + np.triu(upper, 1).T
    pattern = mpc._A.copy()
    qps, times, statuses, condensing = [], [], {}, []
    for _ in range(steps):
        spent[0] = 0.0
        loop.step()
        times.append(spent[0])
        status = loop.trace.status[-1]
        statuses[status] = statuses.get(status, 0) + 1
        pattern.data = mpc._vals[mpc._perm]
        A, lo, hi = pattern.toarray(), mpc._l.copy(), mpc._u.copy()
        start = time.perf_counter()
        Ei_b = solve_triangular(A[:nx, :nx], lo[:nx], lower=True, unit_diagonal=True)
        Ei_B = solve_triangular(A[:nx, :nx], A[:nx, nx:], lower=True, unit_diagonal=True)
        Z = np.vstack([-Ei_B, np.eye(A.shape[1] - nx)])
        z0 = np.concatenate([Ei_b, np.zeros(A.shape[1] - nx)])
        H = Z.T @ P @ Z
        f = Z.T @ (P @ z0 + mpc._q)
        G = A[nx:] @ Z
        shift = A[nx:] @ z0
        condensing.append(time.perf_counter() - start)
        first = None if mpc._plan_u is None or mpc._plan_shift else mpc._plan_u[0].copy()
        qps.append((H, f, G, np.where(lo[nx:] > -1e29, lo[nx:] - shift, lo[nx:]),
                    np.where(hi[nx:] < 1e29, hi[nx:] - shift, hi[nx:]), first))
    return qps, times, statuses, condensing, int(H.shape[0]), int(G.shape[0])


def robot_solver_comparison(steps: int) -> Dict[str, Any]:
    """Solve the recorded robot-mode QPs (condensed) with every dense peer solver."""
    from t3mpc_ros.core.mpc import RobotMPCSettings
    qps, times, statuses, condensing, n, m = record_robot_qps(steps)
    solvers = _solvers(RobotMPCSettings())
    # OSQP set up anew on the dense condensed QP is no candidate (the package keeps the
    # sparse form); the dense active-set solvers are the ones that suit it.
    del solvers['osqp_setup_each_step']
    compared = _compare_solvers(qps, solvers, 2)
    out = {'variables': n, 'constraints': m,
           'osqp_update_warm (package, sparse form)': dict(
               stats(times), max_error_vs_quadprog=compared.pop('package_error'),
               statuses=statuses),
           'condensing (numpy, before a dense solver)': dict(
               stats(condensing), statuses={}, max_error_vs_quadprog=None)}
    out.update(compared)
    return out


def do_mpc_comparison(steps: int) -> Dict[str, Any]:
    """
    Return :func:`_do_mpc_comparison`, quietly.

    do-mpc warns about its optional extras and its unset rterm (du is its input here and is
    weighted in lterm), CasADi about numpy calls inside do-mpc; none concerns the figure.
    """
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        return _do_mpc_comparison(steps)


def _do_mpc_controller(peers: Dict[str, Any], s, Ad: np.ndarray, Bd: np.ndarray, pulse,
                       now: Dict[str, int]):
    """
    Return do-mpc's controller of the delta-u augmented paper-mode model, set up.

    :param peers: the peer modules (:func:`require_peers`): ``casadi`` and ``do_mpc``.
    :param s: the PaperMPCSettings of the package's controller (horizon ny, period T).
    :param Ad: the discrete state matrix (3 x 3).
    :param Bd: the discrete input matrix (3 x 3).
    :param pulse: ``pulse(k)``, the reference (3,) at sample k.
    :param now: ``{'k': sample}``, read by the time-varying reference at each make_step.
    :returns: the do_mpc.controller.MPC, its x0 not yet set.
    """
    casadi, do_mpc = peers['casadi'], peers['do_mpc']
    ny = s.ny
    At = np.block([[Ad, Bd], [np.zeros((3, 3)), np.eye(3)]])
    Bt = np.vstack([Bd, np.eye(3)])
    model = do_mpc.model.Model('discrete')
    xi = model.set_variable('_x', 'xi', shape=(6, 1))
    du = model.set_variable('_u', 'du', shape=(3, 1))
    ref = model.set_variable('_tvp', 'r', shape=(3, 1))
    model.set_rhs('xi', At @ xi + Bt @ du)
    model.setup()
    dm = do_mpc.controller.MPC(model)
    dm.settings.n_horizon = ny
    dm.settings.t_step = s.T
    dm.settings.store_full_solution = False
    # The v bounds hold for every move, the last included: do-mpc bounds the terminal
    # state only with use_terminal_bounds (without it its last v went to 2.6 against 2).
    dm.settings.use_terminal_bounds = True
    dm.settings.nlpsol_opts = {'ipopt.print_level': 0, 'ipopt.sb': 'yes', 'print_time': 0}
    err = xi[:3] - ref
    dm.set_objective(lterm=100.0 * casadi.sumsqr(err) + 0.1 * casadi.sumsqr(du),
                     mterm=100.0 * casadi.sumsqr(err))
    dm.bounds['lower', '_u', 'du'] = -0.5
    dm.bounds['upper', '_u', 'du'] = 0.5
    dm.bounds['lower', '_x', 'xi'] = np.array([-1e20] * 3 + [-2.0] * 3)
    dm.bounds['upper', '_x', 'xi'] = np.array([1e20] * 3 + [2.0] * 3)
    template = dm.get_tvp_template()

    def tvp(t_now):
        for i in range(ny + 1):
            template['_tvp', i, 'r'] = pulse(now['k'] + i)
        return template
    dm.set_tvp_fun(tvp)
    dm.setup()
    return dm


def _do_mpc_comparison(steps: int) -> Dict[str, Any]:
    """
    Time do-mpc (CasADi + IPOPT) against the package on the paper-mode pulse run, ny = 10.

    do-mpc gets the same problem: the delta-u augmented model (32) as its discrete model
    with du as input, the weights 100 on y - r and 0.1 on du over the same horizon, |du|
    <= 0.5 as input bounds and |v| <= 2 as bounds on the state's v part; each step both
    solve from the same state (the package's closed loop drives it).  The first moves
    (the package's as applied) are checked against quadprog's exact solution of the
    package's QP, and the package is timed again alone on the same states.
    """
    peers = require_peers()
    from t3mpc_ros.core.mpc import discrete_model, PaperMPC, PaperMPCSettings
    ny = 10
    s = PaperMPCSettings(ny=ny, nu=ny, u_min=(-2.0,) * 3, u_max=(2.0,) * 3,
                         du_min=(-0.5,) * 3, du_max=(0.5,) * 3)
    mpc = PaperMPC(s)
    Ad, Bd, _ = discrete_model(s)
    now = {'k': 0}

    def pulse(k):
        t = k * s.T
        return np.array([np.sign(np.sin(0.8 * t + j)) for j in range(3)])

    dm = _do_mpc_controller(peers, s, Ad, Bd, pulse, now)
    x = np.array([0.5, -0.5, 1.5])
    dm.x0 = np.concatenate([x, np.zeros(3)])
    dm.set_initial_guess()
    times = {'do_mpc': [], 'package': [], 'package_back_to_back': []}
    diff, errors, visited = [], {'do_mpc': [], 'package': []}, []
    exact_solve = _solvers(s)['quadprog']
    for k in range(steps):
        now['k'] = k
        w = np.stack([pulse(k + 1 + i) for i in range(ny)])
        xi0 = np.concatenate([x, mpc.v_prev])
        # The exact first move of the package's QP (quadprog, active set), untimed.
        exact = exact_solve(*mpc.qp(x, mpc.v_prev, w))[0][:3]
        start = time.perf_counter()
        move = np.asarray(dm.make_step(xi0.reshape(-1, 1))).ravel()
        middle = time.perf_counter()
        result = mpc.solve(x, w)
        times['package'].append(time.perf_counter() - middle)
        times['do_mpc'].append(middle - start)
        diff.append(float(np.max(np.abs(result.v - xi0[3:] - move))))
        errors['do_mpc'].append(float(np.max(np.abs(move - exact))))
        errors['package'].append(float(np.max(np.abs(result.v - xi0[3:] - exact))))
        visited.append((x, w))
        x = Ad @ x + Bd @ result.v
    # The package alone on the same states, step after step: the caches are its own, not
    # those left by a do-mpc step (which slow the interleaved package step above).
    again = PaperMPC(s)
    for x, w in visited:
        start = time.perf_counter()
        again.solve(x, w)
        times['package_back_to_back'].append(time.perf_counter() - start)
    return {'do_mpc_make_step': stats(times['do_mpc']),
            'package_solve': stats(times['package']),
            'package_solve_back_to_back': stats(times['package_back_to_back']),
            'max_first_move_difference': max(diff),
            'max_first_move_error_vs_quadprog': {key: max(v) for key, v in errors.items()}}


# ------------------------------------------------------------------------------ pyit2fls
def _pyit2fls_grade(x, params):
    """
    Grade ``1 - min(r, 1)**e`` of the package's memberships (eqs. 3-6) as a pyit2fls MF.

    :param x: one input (float), unscaled: the rule base compared has unit input scales.
    :param params: [centre, left spread, right spread, exponent e].
    """
    c, left, right, e = params
    return 1.0 - min(abs(x - c) / (left if x <= c else right), 1.0) ** e


def _nie_tan(intervals):
    """
    Return pyit2fls's Nie-Tan reduction as the (l, r) pair its IT2TSK.evaluate takes.

    IT2TSK.evaluate passes the reducer's result to crisp(), the midpoint of (l, r); Nie-Tan
    gives one number, so it is returned as (y, y) (whose midpoint is y exactly).
    """
    import pyit2fls
    y = pyit2fls.NT_algorithm(intervals)
    return y, y


def pyit2fls_rule_base(settings, consequents):
    """
    Return pyit2fls's IT2 TSK system with the rule base of the package's IT2 FLS.

    The same: the inputs (x1, x2, ...), per input one interval type-2 set per centre with
    the package's upper grade ``1 - r**a`` and lower ``1 - r**(1/a)`` (a = alpha_upper,
    the side's spread; pyit2fls's MF library has no such shape, so the grade is passed as
    its MF callable), every combination as a rule in the package's rule table order, the
    product t-norm, and a constant consequent per rule.  Not the same: the package's IT2
    gives the upper and the lower firing a consequent each, pyit2fls's TSK one per rule
    (so the package's theta compared is [c, c]); the package scales and clips its inputs,
    pyit2fls takes them as they come (so the inputs compared lie in the clip range, with
    unit scales); pyit2fls's type reducer is set on ``algorithm`` (EIASC by default).

    :param settings: FuzzySettings of kind 'it2' without input scales.
    :param consequents: c, one per rule (shape (n_rules,)).
    :raises ValueError: for another kind, input scales, or a wrong number of consequents.
    """
    import pyit2fls
    from t3mpc_ros.core.fuzzy import FuzzySystem
    if settings.kind != 'it2' or settings.input_scale != ():
        raise ValueError('pyit2fls_rule_base: an it2 rule base with unit input scales is '
                         'compared, got kind {!r}, input_scale {}'.format(
                             settings.kind, settings.input_scale))
    table = FuzzySystem(settings).rule_table
    if len(consequents) != table.shape[0]:
        raise ValueError('pyit2fls_rule_base: {} consequents for {} rules'.format(
            len(consequents), table.shape[0]))
    a = settings.alpha_upper
    sets = [pyit2fls.IT2FS(np.array(settings.centers), _pyit2fls_grade,
                           [c, settings.spread_left, settings.spread_right, a],
                           _pyit2fls_grade, [c, settings.spread_left, settings.spread_right,
                                             1.0 / a]) for c in settings.centers]
    names = ['x{}'.format(i + 1) for i in range(settings.n_inputs)]
    system = pyit2fls.IT2TSK(pyit2fls.product_t_norm, pyit2fls.max_s_norm)
    for name in names:
        system.add_input_variable(name)
    system.add_output_variable('f')
    for row, c in zip(table, consequents):
        # The consequent polynomial const + sum_i k_i x_i, with every k_i = 0.
        system.add_rule([(names[i], sets[j]) for i, j in enumerate(row)],
                        [('f', dict(dict.fromkeys(names, 0.0), const=float(c)))])
    return system


def pyit2fls_comparison(points: int) -> Dict[str, Any]:
    """
    Time pyit2fls's IT2 TSK inference against the package's IT2 and T3 predict, interleaved.

    Table 2's rule base (3 inputs, 2 centres, 8 rules, alpha 2 for the IT2), random
    consequents c in [-1, 1] (the package's theta [c, c], and [c, c, c, c] for the T3:
    with alpha_lower = 1 / alpha_upper its two levels use the IT2's two grade functions, so
    it gives the IT2's output), random inputs in the clip range, each point through every
    inference in alternating order.  pyit2fls with Nie-Tan (the package's type reduction),
    with EIASC (its IT2TSK default) and with Karnik-Mendel; the largest difference of each
    output from the package's IT2 predict.
    """
    import pyit2fls
    from t3mpc_ros.core import fuzzy
    require_peers()
    settings = fuzzy.FuzzySettings(kind='it2')
    rng = np.random.default_rng(1)
    c = rng.uniform(-1.0, 1.0, fuzzy.FuzzySystem(settings).n_rules)
    tsk = pyit2fls_rule_base(settings, c)
    reducers = {'Nie-Tan': _nie_tan, 'EIASC (its IT2TSK default)': tsk.algorithm,
                'Karnik-Mendel': pyit2fls.KM_algorithm}
    calls = {}
    for kind, copies in (('it2', 2), ('t3', 4)):
        est = fuzzy.OnlineEstimator(fuzzy.FuzzySettings(kind=kind), fuzzy.EstimatorSettings())
        est._theta = np.tile(c, copies)     # the rule base's consequents, not learnt ones
        calls['package {} predict'.format(kind.upper())] = (
            lambda x, _d, _est=est: _est.predict(x))
    for name, reducer in reducers.items():
        def evaluate(x, d, _reducer=reducer):
            tsk.algorithm = _reducer
            return tsk.evaluate(d)['f']
        calls['pyit2fls IT2TSK, ' + name] = evaluate
    low = min(settings.centers) - settings.spread_left + settings.clip_margin
    high = max(settings.centers) + settings.spread_right - settings.clip_margin
    times = {name: [] for name in calls}
    values = {name: [] for name in calls}
    order = list(calls)
    for k in range(points):
        x = rng.uniform(low, high, settings.n_inputs)
        d = {'x{}'.format(i + 1): v for i, v in enumerate(x.tolist())}
        for name in (order if k % 2 == 0 else order[::-1]):
            start = time.perf_counter()
            value = calls[name](x, d)
            times[name].append(time.perf_counter() - start)
            values[name].append(value)
    reference = np.asarray(values['package IT2 predict'])
    base = stats(times['package IT2 predict'])['median_us']
    out: Dict[str, Any] = {'rules': int(c.size), 'inputs': settings.n_inputs}
    for name in calls:
        figure = stats(times[name])
        out[name] = dict(figure, ratio_to_package_it2=figure['median_us'] / base,
                         max_difference_vs_package_it2=float(np.max(np.abs(
                             np.asarray(values[name]) - reference))))
    return out


def pyit2fls_table(res: Dict[str, Any]) -> List[str]:
    """Return the Markdown lines of :func:`pyit2fls_comparison`'s result."""
    lines = ['', '| IT2 inference, {} inputs, {} rules, the same rule base | median [us] | '
             'p99 [us] | / package IT2 | max difference vs package IT2 |'.format(
                 res['inputs'], res['rules']), '|---|---|---|---|---|']
    for name, value in res.items():
        if isinstance(value, dict):
            lines.append('| {} | {:.1f} | {:.1f} | {:.1f} | {:.1e} |'.format(
                name, value['median_us'], value['p99_us'], value['ratio_to_package_it2'],
                value['max_difference_vs_package_it2']))
    return lines
