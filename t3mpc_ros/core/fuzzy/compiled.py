"""
The fuzzy systems' basis written out as straight-line Python per rule base (compiled once).

Small rule bases are compiled into code that evaluates the basis and its Jacobian without
numpy's per-call overhead; the code performs the same operations in the same order as the
vectorised basis, so both give the same floats.
"""

from collections import OrderedDict
import math
from typing import Any


def pairwise_sum(values) -> float:
    """
    Sum a list of floats in the order of numpy's pairwise summation (``np.sum``).

    numpy adds fewer than 8 numbers one by one, up to 128 in 8 interleaved partial sums
    combined as ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7)), and more by halves (a
    multiple of 8 first).  Summing in that order gives the same last bit as the batched
    basis (:meth:`FuzzySystem._basis_scaled`), so the single-point basis equals it exactly.
    """
    n = len(values)
    if n < 8:
        total = 0.0
        for v in values:
            total += v
        return total
    if n <= 128:
        r = values[:8]
        i = 8
        while i < n - n % 8:
            r = [a + b for a, b in zip(r, values[i:i + 8])]
            i += 8
        total = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
        for v in values[i:]:
            total += v
        return total
    half = n // 2
    half -= half % 8
    return pairwise_sum(values[:half]) + pairwise_sum(values[half:])


def _pairwise_expr(names) -> str:
    """Return the sum of the named floats as an expression in :func:`pairwise_sum`'s order."""
    n = len(names)
    if n < 8:
        total = '0.0'
        for name in names:
            total = '({} + {})'.format(total, name)
        return total
    if n <= 128:
        r = list(names[:8])
        i = 8
        while i < n - n % 8:
            r = ['({} + {})'.format(a, b) for a, b in zip(r, names[i:i + 8])]
            i += 8
        total = '((({} + {}) + ({} + {})) + (({} + {}) + ({} + {})))'.format(*r)
        for name in names[i:]:
            total = '({} + {})'.format(total, name)
        return total
    half = n // 2
    half -= half % 8
    return '({} + {})'.format(_pairwise_expr(names[:half]), _pairwise_expr(names[half:]))


#: Largest rule base whose single-point basis is compiled (3 inputs: 8 rules, compiled in
#: about 1 ms; 8 inputs with two centres: 256, about 40 ms), and whose 2 n Jacobian points
#: are (5 inputs: 32 rules, about 25 ms).
_COMPILE_MAX_RULES = 256


_COMPILE_MAX_JACOBIAN_RULES = 32


#: Compiled functions per FuzzySettings (a settings value always gives the same code), so
#: that a new estimator on the same rule base (OnlineEstimator.with_settings, at a sample
#: boundary of the estimator node) compiles nothing.  Bounded: the oldest entry goes.
_COMPILED: 'OrderedDict' = OrderedDict()


_COMPILED_ENTRIES = 16


def compiled_for(system: Any):
    """Return (point basis, Jacobian points) compiled for the system, or None for each."""
    key = system.settings
    entry = _COMPILED.get(key)
    if entry is None:
        rules = system.n_rules
        # The Jacobian only where every grade takes numpy's power fast path (r * r, sqrt,
        # r): another exponent's pow() may differ from numpy's in the last bit, which the
        # central difference would magnify by 1 / (2 h).
        exact = set(system._exponent_list) <= {2.0, 0.5, 1.0}
        entry = (_compile_point_basis(system) if rules <= _COMPILE_MAX_RULES else None,
                 _compile_jacobian_points(system)
                 if exact and rules <= _COMPILE_MAX_JACOBIAN_RULES else None)
        _COMPILED[key] = entry
        if len(_COMPILED) > _COMPILED_ENTRIES:
            _COMPILED.popitem(last=False)
    return entry


def _basis_code(system: Any, points, pairwise: bool, by_point: bool) -> str:
    """
    Return the body of a function computing the basis at several points, straight-line.

    :param points: per point, per input, (expression of the physical input, tag); inputs
        of equal tag share their grades and the firing prefixes made of them only.
    :param pairwise: sum the firings in numpy's pairwise order (else one by one).
    :param by_point: return the values point after point (else value index after value
        index, i.e. the (points, n_params) array in column-major order).
    """
    s = system.settings
    n, m = s.n_inputs, len(system._center_list)
    f = repr                                       # repr of a float reads back exactly
    rules = [tuple(row) for row in system.rule_table.tolist()]
    lines, grades, prefixes, results = [], set(), set(), []
    for number, point in enumerate(points):
        for i, (expr, tag) in enumerate(point):
            if (i, tag) in grades:
                continue
            grades.add((i, tag))
            scale = system._scale_list[i]
            value = expr if scale == 1.0 else '({} / {})'.format(expr, f(scale))
            lines.append('    z{}{} = _min(_max({}, {}), {})'.format(
                i, tag, value, f(system._low), f(system._high)))
            for j, c in enumerate(system._center_list):
                spread = (f(s.spread_left) if system._equal_spreads else
                          '({} if z{}{} <= {} else {})'.format(
                              f(s.spread_left), i, tag, f(c), f(s.spread_right)))
                lines.append('    r{}{}_{} = _min(_abs(z{}{} - {}) / {}, 1.0)'.format(
                    i, tag, j, i, tag, f(c), spread))
            for e_index, e in enumerate(system._exponent_list):
                for j in range(m):
                    r = 'r{}{}_{}'.format(i, tag, j)
                    grade = {2.0: '{0} * {0}', 0.5: '_sqrt({0})', 1.0: '{0}'}.get(
                        e, '{0} ** ' + f(e)).format(r)
                    lines.append('    g{}_{}{}_{} = 1.0 - {}'.format(e_index, i, tag, j, grade))
        tags = [tag for _, tag in point]

        def firing(e_index, prefix):
            return 'f{}_{}_{}'.format(e_index, ''.join(tags[:len(prefix)]),
                                      '_'.join(str(j) for j in prefix))

        sums = []
        for e_index in range(len(system._exponent_list)):
            # Prefix products in rule-table order: firing of (j0 .. jk) times g_k+1.
            for k in range(1, n + 1):
                for prefix in sorted({rule[:k] for rule in rules}):
                    name = firing(e_index, prefix)
                    if name in prefixes:
                        continue
                    prefixes.add(name)
                    grade = 'g{}_{}{}_{}'.format(e_index, k - 1, tags[k - 1], prefix[-1])
                    lines.append('    {} = {}'.format(name, grade if k == 1 else '{} * {}'.format(
                        firing(e_index, prefix[:-1]), grade)))
            names = [firing(e_index, rule) for rule in rules]
            sums.append(_pairwise_expr(names) if pairwise else ' + '.join(names))
        for e_index, total in enumerate(sums):
            lines.append('    s{}_{} = {}'.format(e_index, number, total))
        for level, weight in enumerate(system._weight_list):
            den = '0.0'
            for e_index, lv in system._block_list:
                if lv == level:
                    den = '({} + s{}_{})'.format(den, e_index, number)
            lines.append('    c{}_{} = {} / _max({}, {})'.format(
                level, number, f(weight), den, f(TINY)))
        results.append(['{} * c{}_{}'.format(firing(e_index, rule), level, number)
                        for e_index, level in system._block_list for rule in rules])
    values = ([v for point in results for v in point] if by_point else
              [point[p] for p in range(system.n_params) for point in results])
    lines.append('    return ({},)'.format(', '.join(values)))
    return '\n'.join(lines)


def _compile(system: Any, arguments, body: str, name: str):
    """Compile ``def basis(arguments): body`` and return the function."""
    source = 'def basis({}, _min=min, _max=max, _abs=abs, _sqrt=_math_sqrt):\n{}'.format(
        ', '.join(arguments), body)
    namespace = {'_math_sqrt': math.sqrt}
    where = '<fuzzy {} {} x {}>'.format(
        name, system.settings.n_inputs, len(system._center_list))
    exec(compile(source, where, 'exec'), namespace)
    return namespace['basis']


def _compile_point_basis(system: Any):
    """
    Return :meth:`FuzzySystem._point_basis` written out as straight-line code for one system.

    The generated function takes the n_inputs floats (physical units) and returns the basis
    as a tuple: the same operations on the same floats in the same order as
    :meth:`~FuzzySystem._point_basis` (scaling, clipping with min/max, the distances, the
    grades with numpy's power fast paths, the firings as products in rule-table order with
    shared prefixes, the sums in numpy's pairwise order, the guarded denominators), so the
    same values to the last bit (a test checks it), without the loops, lists and calls.
    A division by a scale of 1.0 is left out (x / 1.0 is x, bit for bit).
    """
    n = system.settings.n_inputs
    arguments = ['x{}'.format(i) for i in range(n)]
    point = [(x, '') for x in arguments]
    return _compile(system, arguments, _basis_code(system, [point], True, True), 'basis')


def _compile_jacobian_points(system: Any):
    """
    Return the basis at the 2 n points x +- h_i e_i of the central difference, compiled.

    The generated function takes x (n floats) and h (n floats) and returns the (2 n,
    n_params) array of :meth:`FuzzySystem.basis_jacobian`'s batched form in column-major
    order (its memory layout) as a flat tuple: the points x + h_i e_i, then x - h_i e_i, the
    inputs off the diagonal x_j + 0.0 and x_j - 0.0 as the batched form adds them (their
    grades are those of x_j + 0.0: a signed zero changes neither |z - c| nor z <= c, so
    they are computed once and shared, as are the firing prefixes made of them), the
    firings summed one by one from the first (the order numpy takes when it reduces several
    points at once).  The same values to the last bit (a test checks it).
    """
    n = system.settings.n_inputs
    arguments = ['x{}'.format(i) for i in range(n)] + ['h{}'.format(i) for i in range(n)]
    points = []
    for sign, tag in (('+', 'p'), ('-', 'm')):
        for i in range(n):
            points.append([('(x{} {} h{})'.format(j, sign, j), '{}{}'.format(tag, j)) if j == i
                           else ('(x{} + 0.0)'.format(j), 'b') for j in range(n)])
    return _compile(system, arguments, _basis_code(system, points, False, False), 'jacobian')


TINY = 1.0e-300          # denominator guard: a zero denominator means all firings are zero
