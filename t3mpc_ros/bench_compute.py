"""
Compute benchmark: controller steps, estimator, offline simulation, QP solvers, imports.

Usage::

    benchmark compute [--quick] [--json FILE] [--markdown FILE] [--against REV]

(also ``python -m t3mpc_ros.bench_compute``).  Every figure is a median and p99 over many
repetitions on real closed-loop data (the QPs have the active sets of a real run), with
a machine reference (a Python loop and a numpy matvec) so that figures from two machines
can be compared.  ``--against REV`` also runs the core of git revision REV (read with
``git show`` into a package of its own in this process) side by side, step by step
interleaved, so that machine noise hits both alike, and reports the ratio old / new;
it needs the git repository this file is in.  ``--quick`` (for CI) uses short runs; the
full mode (for docs/performance.md) runs the 25 s scenarios.

Figures: paper-mode step (estimate + QP + RLS update) at ny = 10 and 20; robot-mode step
with the estimate at N = 25 and 50 (and the OSQP part of each step); T3 / IT2 / T1 predict
+ update; offline simulation speed as x real time, of the interleaved closed loops and of
whole ``ClosedLoop.run`` calls (what ``simulate`` runs); the paper-mode QP with OSQP set up
once and updated (the package) against set up anew every step, and against DAQP, quadprog,
Clarabel, PIQP and proxsuite (the same QPs; the error of the first move, the one applied,
against quadprog's exact active-set solution, and status counts); the same for the
robot-mode QPs of robot_perturbed at N = 25, condensed for the dense solvers; the import
time of each node's module and whether it loads scipy, osqp or matplotlib; do-mpc (CasADi +
IPOPT) on the same paper-mode problem; pyit2fls's interval type-2 TSK inference on the
package's IT2 rule base against the package's IT2 and T3 predict.  The peers
(requirements-test.txt pins them) are measured in both modes: a peer that does not import
is an error.  Exit status 0, or 2 for bad arguments or a missing peer.
"""

import argparse
import importlib
import importlib.util
import json
from pathlib import Path
import subprocess
import sys
import time
import types
from typing import Any, Dict, List, Optional
import warnings

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
NODE_MODULES = ('reference', 'estimator', 'controller', 'plant')
_CORE_MODULES = ('settings', 'fuzzy', 'plants', 'references', 'qp', 'mpc_paper',
                 'robot_mpc', 'scenario')


def stats(seconds) -> Dict[str, float]:
    """Return median and p99 in microseconds of a list of durations in seconds."""
    a = np.asarray(seconds, float) * 1e6
    return {'median_us': float(np.median(a)), 'p99_us': float(np.percentile(a, 99)),
            'n': int(a.size)}


def machine_reference(repeats: int) -> Dict[str, float]:
    """Return the time of 10^6 Python additions [ms] and of a 32 x 32 matvec [us]."""
    loop, matvec = [], []
    m = np.random.default_rng(0).normal(size=(32, 32))
    v = np.ones(32)
    for _ in range(repeats):
        start = time.perf_counter()
        total = 0.0
        for i in range(1000000):
            total += i
        loop.append(time.perf_counter() - start)
        for _ in range(200):
            start = time.perf_counter()
            m @ v
            matvec.append(time.perf_counter() - start)
    return {'python_1e6_additions_ms': float(np.median(loop) * 1e3),
            'numpy_matvec_32_us': stats(matvec)['median_us']}


# ----------------------------------------------------------------- an older core, in-process
def core_at(rev: str):
    """
    Return the package ``t3mpc_ros.core`` of git revision rev, loaded under another name.

    Its modules import each other as ``t3mpc_ros.core.X``; the source is rewritten to the
    new package name, so the old and the current core live side by side in one process.
    """
    name = 'bench_core_' + ''.join(c if c.isalnum() else '_' for c in rev)
    if name in sys.modules:
        return sys.modules[name]
    listing = subprocess.run(['git', '-C', str(ROOT), 'ls-tree', '--name-only', rev,
                              't3mpc_ros/core/'], capture_output=True, text=True)
    if listing.returncode != 0:
        raise RuntimeError('--against {}: git ls-tree failed: {}'.format(
            rev, listing.stderr.strip()))
    sources = {}
    for path in listing.stdout.split():
        if path.endswith('.py'):
            text = subprocess.run(['git', '-C', str(ROOT), 'show', '{}:{}'.format(rev, path)],
                                  capture_output=True, text=True, check=True).stdout
            sources[path.rsplit('/', 1)[1][:-3]] = text.replace('t3mpc_ros.core.',
                                                                name + '.')

    class Loader:
        def create_module(self, spec):
            return None

        def exec_module(self, module):
            short = module.__name__[len(name) + 1:]
            exec(compile(sources[short], '<{}:{}>'.format(rev, short), 'exec'),
                 module.__dict__)

    class Finder:
        def find_spec(self, fullname, path=None, target=None):
            if fullname.startswith(name + '.') and fullname[len(name) + 1:] in sources:
                return importlib.util.spec_from_loader(fullname, Loader())
            return None

    package = types.ModuleType(name)
    package.__path__ = []
    sys.modules[name] = package
    sys.meta_path.insert(0, Finder())
    for short in _CORE_MODULES:
        if short in sources:
            setattr(package, short, importlib.import_module(name + '.' + short))
    return package


def _current_core():
    from t3mpc_ros.core import fuzzy, scenario
    return types.SimpleNamespace(fuzzy=fuzzy, scenario=scenario)


# ------------------------------------------------------------------------- closed loops
def _scenario_mapping(name: str, duration: float) -> Dict[str, Any]:
    from t3mpc_ros.cli.files import load_scenario_mapping
    data = load_scenario_mapping(name)
    data['duration'] = duration
    return data


def _scenario(core, name: str, duration: float, section: str, changes: Dict[str, Any]):
    data = _scenario_mapping(name, duration)
    if changes:
        data[section] = dict(data.get(section) or {}, **changes)
    return core.scenario.scenario_from_mapping(data, name)


def _time_solver(controller) -> List[float]:
    """
    Time the QP solver's update and solve calls of a controller; return the running list.

    The instance's ``update`` and ``solve`` are wrapped (the class is untouched); each
    sample's OSQP time (vector and matrix updates, the KKT refactorization an update of A
    implies, and the solve) is appended by :func:`closed_loop` after every step.
    """
    solver = controller._solver
    spent = [0.0]
    for name in ('update', 'solve'):
        inner = getattr(solver, name)

        def timed(*args, _inner=inner, **kwargs):
            start = time.perf_counter()
            try:
                return _inner(*args, **kwargs)
            finally:
                spent[0] += time.perf_counter() - start
        setattr(solver, name, timed)
    return spent


def closed_loop(name: str, steps: int, section: str, changes: Dict[str, Any],
                old=None) -> Dict[str, Any]:
    """
    Run a scenario's closed loop (and the old core's, step by step interleaved).

    :returns: the controller step (estimate + command + update, as ``simulate`` reports it)
        and the whole sample (plant and reference included), x real time, and for the
        current core the OSQP part of each step (``osqp``: update + solve, from the
        solver's calls; ``osqp_share``: its median over the step's median).
    """
    cores = {'new': _current_core()}
    if old is not None:
        cores['old'] = old
    loops, wall, cpu = {}, {}, {}
    for key, core in cores.items():
        scenario = _scenario(core, name, steps * 0.02 + 2.5, section, changes)
        loops[key] = core.scenario.ClosedLoop(scenario)
        wall[key], cpu[key] = [], []
    order = list(loops)
    spent, osqp = _time_solver(loops['new'].controller), []
    for k in range(steps):
        for key in (order if k % 2 == 0 else order[::-1]):
            start, start_cpu = time.perf_counter(), time.thread_time()
            loops[key].step()
            wall[key].append(time.perf_counter() - start)
            cpu[key].append(time.thread_time() - start_cpu)
        osqp.append(spent[0])
        spent[0] = 0.0
    T = loops['new'].scenario.plant.T
    out = {}
    for key, loop in loops.items():
        # x real time on the wall clock, and on this thread's CPU time (what the run would
        # take on this machine without the other processes sharing its cores).
        out[key] = {'step': stats(loop.trace.compute), 'sample': stats(wall[key]),
                    'sample_cpu': stats(cpu[key]),
                    'x_real_time': float(steps * T / np.sum(wall[key])),
                    'x_real_time_cpu': float(steps * T / np.sum(cpu[key]))}
    out['new']['osqp'] = stats(osqp)
    out['new']['osqp_share'] = out['new']['osqp']['median_us'] / out['new']['step']['median_us']
    if old is not None:
        a, b = np.asarray(loops['old'].trace.z), np.asarray(loops['new'].trace.z)
        out['max_state_difference'] = float(np.max(np.abs(a - b)))
    return out


def offline_runs(duration: float, old=None) -> Dict[str, Any]:
    """
    Time ``ClosedLoop.run`` (what ``simulate`` runs) on chaotic and robot_perturbed.

    One whole run per core and scenario, the cores in alternating order; x real time is the
    simulated duration over the run's wall time (set-up excluded).
    """
    cores = {'new': _current_core()}
    if old is not None:
        cores['old'] = old
    out: Dict[str, Any] = {}
    for n, name in enumerate(('chaotic', 'robot_perturbed')):
        order = list(cores) if n % 2 == 0 else list(cores)[::-1]
        for key in order:
            core = cores[key]
            data = _scenario_mapping(name, duration)
            loop = core.scenario.ClosedLoop(core.scenario.scenario_from_mapping(data, name))
            start = time.perf_counter()
            loop.run()
            wall = time.perf_counter() - start
            out.setdefault(key, {})[name] = {'x_real_time': float(duration / wall),
                                             'steps': len(loop.trace.t)}
    return out


def fls(steps: int, old=None) -> Dict[str, Any]:
    """Predict + RLS update of the T3, IT2 and T1 estimators, interleaved (and the old)."""
    cores = {'new': _current_core()}
    if old is not None:
        cores['old'] = old
    rng = np.random.default_rng(0)
    ests, times = {}, {}
    for key, core in cores.items():
        for kind in ('t3', 'it2', 't1'):
            ests[key, kind] = core.fuzzy.OnlineEstimator(core.fuzzy.FuzzySettings(kind=kind),
                                                         core.fuzzy.EstimatorSettings())
            times[key, kind] = []
    order = list(ests)
    for k in range(steps):
        x = np.array([np.sin(0.01 * k), np.cos(0.013 * k), np.sin(0.007 * k + 1)])
        target = 0.5 * np.sin(x[0]) * x[2] + 0.2 * x[1] ** 2 + 0.01 * rng.normal()
        for item in (order if k % 2 == 0 else order[::-1]):
            est = ests[item]
            start = time.perf_counter()
            est.predict(x, None)
            est.update(x, None, target)
            times[item].append(time.perf_counter() - start)
    out = {}
    for (key, kind), samples in times.items():
        out.setdefault(key, {})[kind] = stats(samples)
    return out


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
    loop = _current_core().scenario.ClosedLoop(_scenario(
        _current_core(), 'robot_perturbed', steps * 0.02 + 2.5, 'robot_mpc', changes or {}))
    mpc = loop.controller
    spent = _time_solver(mpc)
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
    casadi, do_mpc = peers['casadi'], peers['do_mpc']
    from t3mpc_ros.core.mpc import discrete_model, PaperMPC, PaperMPCSettings
    ny = 10
    s = PaperMPCSettings(ny=ny, nu=ny, u_min=(-2.0,) * 3, u_max=(2.0,) * 3,
                         du_min=(-0.5,) * 3, du_max=(0.5,) * 3)
    mpc = PaperMPC(s)
    Ad, Bd, _ = discrete_model(s)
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
    now = {'k': 0}

    def pulse(k):
        t = k * s.T
        return np.array([np.sign(np.sin(0.8 * t + j)) for j in range(3)])

    def tvp(t_now):
        for i in range(ny + 1):
            template['_tvp', i, 'r'] = pulse(now['k'] + i)
        return template
    dm.set_tvp_fun(tvp)
    dm.setup()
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


# ------------------------------------------------------------------------------- imports
def imports(repeats: int) -> Dict[str, Any]:
    """Import time of each node module in a fresh interpreter, and what it loads."""
    probe = ('import sys, time; t = time.perf_counter(); import t3mpc_ros.nodes.{}; '
             'print(time.perf_counter() - t, *(m in sys.modules for m in '
             '("scipy.sparse", "osqp", "matplotlib")))')
    out = {}
    # What the lazy imports spare the nodes that set up no QP.
    probe_solver = ('import time; t = time.perf_counter(); import scipy.sparse, osqp; '
                    'print(time.perf_counter() - t)')
    samples = [float(subprocess.run([sys.executable, '-c', probe_solver], capture_output=True,
                                    text=True, check=True).stdout) for _ in range(repeats)]
    out['scipy.sparse + osqp alone'] = {'import_ms': float(np.median(samples) * 1e3),
                                        'loads': {'scipy.sparse': True, 'osqp': True,
                                                  'matplotlib': False}}
    for node in NODE_MODULES:
        samples, loads = [], None
        for _ in range(repeats):
            result = subprocess.run([sys.executable, '-c', probe.format(node)],
                                    capture_output=True, text=True, cwd=str(ROOT))
            if result.returncode != 0:
                out[node] = {'error': result.stderr.strip().splitlines()[-1:]}
                break
            fields = result.stdout.split()
            samples.append(float(fields[0]))
            loads = dict(zip(('scipy.sparse', 'osqp', 'matplotlib'),
                             (f == 'True' for f in fields[1:])))
        else:
            out[node] = {'import_ms': float(np.median(samples) * 1e3), 'loads': loads}
    return out


# ------------------------------------------------------------------------------- reports
def run(quick: bool, against: Optional[str]) -> Dict[str, Any]:
    """Measure every figure; return the results as a JSON-ready mapping."""
    require_peers()
    old = core_at(against) if against else None
    steps_paper, steps_robot, steps_fls, steps_qp = ((40, 20, 200, 40) if quick else
                                                     (1250, 1250, 3000, 2000))
    results: Dict[str, Any] = {
        'mode': 'quick' if quick else 'full', 'against': against,
        'machine': machine_reference(1 if quick else 5)}
    results['paper_step'] = {'ny={}'.format(ny): closed_loop(
        'chaotic', steps_paper, 'mpc', {'ny': ny, 'nu': ny}, old) for ny in (10, 20)}
    results['robot_step'] = {'N={}'.format(n): closed_loop(
        'robot_perturbed', steps_robot, 'robot_mpc', {'horizon': n}, old) for n in (25, 50)}
    results['offline_run'] = offline_runs(3.0 if quick else 25.0, old)
    results['fls_predict_update'] = fls(steps_fls, old)
    results['paper_qp_solvers'] = {'ny={}'.format(ny): solver_comparison(ny, steps_qp)
                                   for ny in (10, 20)}
    results['robot_qp_solvers'] = robot_solver_comparison(steps_robot)
    results['do_mpc'] = do_mpc_comparison(20 if quick else 300)
    results['pyit2fls'] = pyit2fls_comparison(50 if quick else 3000)
    results['node_imports'] = imports(1 if quick else 5)
    return results


def _ratio(old: Optional[dict], new: dict) -> str:
    if not old:
        return ''
    return '{:.2f}'.format(old['median_us'] / new['median_us'])


def markdown(results: Dict[str, Any]) -> str:
    """Format the results as Markdown tables (medians / p99 in microseconds)."""
    m = results['machine']
    lines = ['Machine reference: 10^6 Python additions {:.1f} ms, numpy 32 x 32 matvec '
             '{:.2f} us. Mode: {}.'.format(m['python_1e6_additions_ms'],
                                           m['numpy_matvec_32_us'], results['mode']), '']
    against = results['against']
    head = '| figure | median [us] | p99 [us] |'
    rule = '|---|---|---|'
    if against:
        head += ' {} median [us] | ratio {} / now |'.format(against, against)
        rule += '---|---|'
    lines += [head, rule]

    def row(label, new, old=None):
        text = '| {} | {:.1f} | {:.1f} |'.format(label, new['median_us'], new['p99_us'])
        if against:
            text += ' {} | {} |'.format('{:.1f}'.format(old['median_us']) if old else '',
                                        _ratio(old, new))
        lines.append(text)

    for group, label in (('paper_step', 'paper-mode step'), ('robot_step', 'robot-mode step')):
        for size, res in results[group].items():
            row('{}, {} (estimate + MPC + RLS update)'.format(label, size), res['new']['step'],
                res.get('old', {}).get('step'))
            row('{}, {}: whole sample (plant, reference)'.format(label, size),
                res['new']['sample'], res.get('old', {}).get('sample'))
            row('{}, {}: whole sample, thread CPU time'.format(label, size),
                res['new']['sample_cpu'], res.get('old', {}).get('sample_cpu'))
            row('{}, {}: of the step, OSQP (update + solve, {:.0f} %)'.format(
                label, size, 100 * res['new']['osqp_share']), res['new']['osqp'])
    for kind, res in results['fls_predict_update']['new'].items():
        row('{} FLS predict + RLS update'.format(kind.upper()), res,
            results['fls_predict_update'].get('old', {}).get(kind))
    lines += ['', '| offline closed loop | x real time (wall) | x real time (CPU) | {} |'.format(
        'at {}: wall / CPU'.format(against) if against else ''), '|---|---|---|---|']
    for group in ('paper_step', 'robot_step'):
        for size, res in results[group].items():
            new = res['new']
            lines.append('| {} {} | {:.0f} | {:.0f} | {} |'.format(
                group.split('_')[0], size, new['x_real_time'], new['x_real_time_cpu'],
                '{:.0f} / {:.0f}'.format(res['old']['x_real_time'], res['old']['x_real_time_cpu'])
                if 'old' in res else ''))
    runs = results['offline_run']
    lines += ['', '| ClosedLoop.run (as simulate runs it), whole scenario | x real time | '
              '{} |'.format('at {}'.format(against) if against else ''), '|---|---|---|']
    for name, res in runs['new'].items():
        lines.append('| {} ({} samples) | {:.0f} | {} |'.format(
            name, res['steps'], res['x_real_time'],
            '{:.0f}'.format(runs['old'][name]['x_real_time']) if 'old' in runs else ''))

    def solver_table(caption, res):
        lines.extend(['', caption, '',
                      '| solver | median [us] | p99 [us] | first move: max error vs quadprog '
                      '| statuses |',
                      '|---|---|---|---|---|'])
        for name, value in res.items():
            if isinstance(value, dict):
                err = value['max_error_vs_quadprog']
                lines.append('| {} | {:.1f} | {:.1f} | {} | {} |'.format(
                    name, value['median_us'], value['p99_us'],
                    '' if err is None else '{:.1e}'.format(err),
                    ', '.join('{} {}'.format(k, v) for k, v in value['statuses'].items())))

    for size, res in results['paper_qp_solvers'].items():
        solver_table('Paper-mode QP, {}: {} variables, {} constraints, {:.0f} % of steps with '
                     'an active bound at the first move.'.format(
                         size, res['variables'], res['constraints'],
                         100 * res['active_constraint_fraction']), res)
    res = results['robot_qp_solvers']
    solver_table('Robot-mode QP, N = 25, robot_perturbed: condensed onto the inputs and heading '
                 'slacks for the dense solvers, {} variables, {} constraints (the package '
                 'solves the sparse form).'.format(res['variables'], res['constraints']), res)
    dm = results['do_mpc']
    lines += ['', '| paper-mode QP, ny = 10, pulse run | median [us] | p99 [us] |',
              '|---|---|---|',
              '| do-mpc make_step (CasADi + IPOPT) | {:.0f} | {:.0f} |'.format(
                  dm['do_mpc_make_step']['median_us'], dm['do_mpc_make_step']['p99_us']),
              '| the package (OSQP updated, warm start), after each do-mpc step | {:.0f} | '
              '{:.0f} |'.format(dm['package_solve']['median_us'], dm['package_solve']['p99_us']),
              '| the package on the same states, back to back | {:.0f} | {:.0f} |'.format(
                  dm['package_solve_back_to_back']['median_us'],
                  dm['package_solve_back_to_back']['p99_us']), '',
              'do-mpc / package: {:.0f} x interleaved, {:.0f} x back to back ({} steps); '
              'largest difference of the first moves {:.1e}; against the exact solution of '
              'the package QP (quadprog): do-mpc {:.1e}, the package {:.1e}.'.format(
                  dm['do_mpc_make_step']['median_us'] / dm['package_solve']['median_us'],
                  dm['do_mpc_make_step']['median_us']
                  / dm['package_solve_back_to_back']['median_us'],
                  dm['do_mpc_make_step']['n'], dm['max_first_move_difference'],
                  dm['max_first_move_error_vs_quadprog']['do_mpc'],
                  dm['max_first_move_error_vs_quadprog']['package'])]
    lines += pyit2fls_table(results['pyit2fls'])
    lines += ['', '| node module | import [ms] | loads scipy.sparse / osqp / matplotlib |',
              '|---|---|---|']
    for node, res in results['node_imports'].items():
        if 'error' in res:
            lines.append('| {} | error: {} | |'.format(node, ' '.join(res['error'])))
        else:
            lines.append('| {} | {:.0f} | {} |'.format(node, res['import_ms'], ' / '.join(
                'yes' if v else 'no' for v in res['loads'].values())))
    return '\n'.join(lines) + '\n'


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point of ``benchmark compute``; returns the exit status."""
    parser = argparse.ArgumentParser(prog='benchmark compute',
                                     description=__doc__.split('\n\n')[0])
    parser.add_argument('--quick', action='store_true', help='short runs (CI)')
    parser.add_argument('--json', help='write the results to this JSON file')
    parser.add_argument('--markdown', help='write the tables to this Markdown file')
    parser.add_argument('--against', metavar='REV',
                        help='also time the core of this git revision, side by side')
    args = parser.parse_args(argv)
    try:
        results = run(args.quick, args.against)
    except RuntimeError as err:
        print('benchmark compute: {}'.format(err), file=sys.stderr)
        return 2
    text = markdown(results)
    print(text, end='')
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + '\n')
    if args.markdown:
        Path(args.markdown).write_text(text)
    return 0


if __name__ == '__main__':
    sys.exit(main())
