"""
Type-3 fuzzy logic system (T3-FLS) of the paper, eqs. (3)-(16), with online learning.

The paper identifies the unknown part ``F(z) + d`` of the chained-form robot (1) with a
type-3 fuzzy system whose output is linear in the rule consequents, ``f = theta^T beta(x)``
(14).  This module implements that system, an interval type-2 and a type-1 variant that
share the code, and a recursive-least-squares estimator of the consequents (the paper gives
no learning law).  See ERRATA.md section 4 for what is wrong with the print.

Memberships, eqs. (3)-(6)
-------------------------
For input ``z_i`` (already divided by its scale and clipped, see :meth:`FuzzySystem.normalize`)
and the membership ``j`` with centre ``c_j``::

    r_ij = |z_i - c_j| / s     with s = spread_left if z_i <= c_j else spread_right
    upper grade at level a:  H_up(a) = 1 - r**a        (r < 1), 0 otherwise   (3), (4)
    lower grade at level a:  H_lo(a) = 1 - r**(1/a)    (r < 1), 0 otherwise   (5), (6)

Both are computed as ``1 - min(r, 1)**e``, which is 0 for r >= 1 and avoids a branch.  For
``a > 1`` the "upper" grade ``1 - r**a`` is >= the "lower" grade ``1 - r**(1/a)`` as the names
say.  For ``a < 1`` (the paper's alpha_lower = 0.5) the printed formulas give an "upper" grade
``1 - r**0.5`` that is *below* the "lower" grade ``1 - r**2``: the roles swap in value.  We keep
the paper's naming (upper = exponent a, lower = exponent 1/a) because the consequent layout
(15)-(16) is named after it; only the values swap, nothing else depends on the order.

Rules and firings, eqs. (7)-(10)
--------------------------------
Rule ``l`` picks one membership per input (all ``len(centers)**n_inputs`` combinations; with
Table 2's two centres, ``2**n_inputs``); its firing at a grade exponent ``e`` is the product of
the inputs' grades.  The rule index table is precomputed once, so a firing set is one
``take`` and one ``prod`` (no Python loop over rules).

Output, eqs. (11)-(13)
----------------------
At each alpha level ``a`` the level value is the Nie-Tan style average of upper and lower
firings, each with its *own* consequent (the print repeats the symbol theta-bar in both terms
of (12)-(13); (15)-(16) list separate lower theta and upper theta-bar, ``4 n_rules`` in all)::

    l(a) = sum_l (mu_up^l(a) theta_up[l, a] + mu_lo^l(a) theta_lo[l, a])
           / sum_l (mu_up^l(a) + mu_lo^l(a))                                  (12), (13)

(12) is the level at alpha_upper (``l_bar``), (13) the level at alpha_lower (``l_under``).
Eq. (11) as printed pairs each level value with the *other* alpha as its weight::

    f = (alpha_lower * l_bar + alpha_upper * l_under) / (alpha_lower + alpha_upper)    (11)

i.e. the level at alpha_upper = 2 gets weight 0.5 and the level at alpha_lower = 0.5 gets
weight 2.  We implement exactly that pairing.  (The garbled (19)-(20) pair alpha_upper with
the level alpha_upper, which contradicts (11); we derive beta from (11) instead.)

Basis, eqs. (14)-(16)
---------------------
Since every level value is linear in its consequents, with ``w_a`` the normalized weight of
level ``a`` and ``D_a = sum_l (mu_up^l(a) + mu_lo^l(a))``::

    beta_up[l, a] = w_a * mu_up^l(a) / D_a,     beta_lo[l, a] = w_a * mu_lo^l(a) / D_a

and ``f = theta @ beta`` holds exactly.  The layout follows (15)-(16): blocks of ``n_rules``
in the order [lower @ alpha_lower, lower @ alpha_upper, upper @ alpha_lower, upper @
alpha_upper] (the paper's theta without bar = lower, theta-bar = upper consequent).

Rank (ERRATA 4)
---------------
With exponents ``a`` and ``1/a`` and alpha_lower = 1/alpha_upper (Table 2: 0.5 and 2) the two
levels use the *same two* grade functions, ``1 - r**2`` and ``1 - r**0.5``, with the roles of
upper and lower swapped, and the same denominator ``D``.  So the 32 basis functions are only
the 16 distinct functions ``prod(1 - r**2)/D`` and ``prod(1 - r**0.5)/D`` (each appearing twice,
scaled by the two level weights): the rank is ``2 n_rules = 16`` for 3 inputs, whatever the
weights.  The rank drops to ``n_rules = 8`` only when upper and lower grades coincide, i.e.
``a = 1/a = 1`` (alpha_lower = alpha_upper = 1, which is also the case of equal level
weights that ERRATA describes; equal alphas of 2 keep rank 16).  Alphas that are not
reciprocal (e.g. 0.3 and 2) give four distinct grade functions and rank ``4 n_rules - 1``
(31): the betas of each level sum to that level's weight, one linear relation between the
two levels.
The estimator below is built to stay well-behaved in the unexcited directions.

Variants
--------
* ``it2``: one level ``a = alpha_upper``, upper/lower grades ``1 - r**a`` and ``1 - r**(1/a)``,
  the same Nie-Tan average; ``2 n_rules`` parameters, layout [lower, upper].
* ``t1``: triangular grades ``1 - r`` and normalized product firings; ``n_rules`` parameters.

Inputs beyond every support would make all firings zero and (12)-(13) 0/0.  The scaled
inputs are therefore clipped to ``[min(c) - s_left + m, max(c) + s_right - m]`` (m = clip
margin); with overlapping supports (checked in the settings) at least one membership per
input is then > 0, so every denominator is > 0.  The denominators are still guarded.
"""

from collections import OrderedDict
from dataclasses import dataclass, replace
import itertools
import math
from typing import Optional

import numpy as np

from t3mpc_ros.core.settings import bounded, fail, require_choice, require_finite, require_ranges

KINDS = ('t3', 'it2', 't1')
INPUT_NAMES = ('x1', 'x2', 'x3', 'u1', 'u2', 'u3')
_TINY = 1.0e-300          # denominator guard: a zero denominator means all firings are zero
_JACOBIAN_STEP = 1.0e-6   # central-difference step, in *scaled* input units


def _require_scale_tuple(obj, field: str, value, length: int) -> None:
    """Fail unless value is () or a tuple of ``length`` finite numbers > 0."""
    if not isinstance(value, tuple):
        fail(obj, field, value, 'a tuple (empty for all 1.0)')
    if value == ():
        return
    if len(value) != length:
        fail(obj, field, value, 'empty or of length {}'.format(length))
    for v in value:
        if (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
                or v <= 0.0):
            fail(obj, field, value, 'a tuple of finite numbers > 0')


@dataclass(frozen=True)
class FuzzySettings:
    """
    Structure of the fuzzy system (defaults: Table 2 of the paper).

    :param n_inputs: number of inputs n (rules: ``len(centers)**n_inputs``), in [1, 8].
    :param kind: 't3' (type-3, eqs. 3-16), 'it2' (interval type-2) or 't1' (type-1).
    :param centers: membership centres, strictly increasing, in scaled input units
        (Table 2: -1 and +1, i.e. two memberships per input).
    :param spread_left: left spread s of every membership (Table 2: 2), in [1e-3, 1e3].
    :param spread_right: right spread s-bar of every membership (Table 2: 2), in [1e-3, 1e3].
        Consecutive supports must overlap: ``c[j+1] - c[j] < spread_left + spread_right``.
    :param alpha_lower: lower alpha level (Table 2: 0.5), in [0.01, 100] and <= alpha_upper.
    :param alpha_upper: upper alpha level (Table 2: 2), in [0.01, 100].
    :param input_scale: per-input divisor applied before the memberships (physical units
        per scaled unit); () means all 1.0; otherwise n_inputs numbers > 0.
    :param clip_margin: scaled inputs are clipped to
        ``[min(c) - spread_left + m, max(c) + spread_right - m]`` so that at least one
        membership is > 0; in [1e-6, 10] and < min(spread_left, spread_right).
    """

    # Ranges: 8 inputs are already 2**8 = 256 rules (1024 t3 consequents) with two centres;
    # spreads and alphas span decades either side of Table 2's values.
    n_inputs: int = bounded(3, 1, 8)
    kind: str = 't3'
    centers: tuple = (-1.0, 1.0)
    spread_left: float = bounded(2.0, 1.0e-3, 1.0e3)
    spread_right: float = bounded(2.0, 1.0e-3, 1.0e3)
    alpha_lower: float = bounded(0.5, 1.0e-2, 1.0e2)
    alpha_upper: float = bounded(2.0, 1.0e-2, 1.0e2)
    input_scale: tuple = ()
    clip_margin: float = bounded(0.05, 1.0e-6, 10.0)

    def __post_init__(self):
        """Validate every field once."""
        require_ranges(self)
        require_choice(self, 'kind', self.kind, KINDS)
        if not isinstance(self.centers, tuple) or len(self.centers) < 1:
            fail(self, 'centers', self.centers, 'a non-empty tuple of numbers')
        for c in self.centers:
            require_finite(self, 'centers', c)
        for a, b in zip(self.centers[:-1], self.centers[1:]):
            if not b > a:
                fail(self, 'centers', self.centers, 'strictly increasing')
            if b - a >= self.spread_left + self.spread_right:
                fail(self, 'centers', self.centers,
                     'spaced by less than spread_left + spread_right = {} (overlapping '
                     'supports, so that some membership is > 0 everywhere)'.format(
                         self.spread_left + self.spread_right))
        if self.alpha_lower > self.alpha_upper:
            fail(self, 'alpha_lower', self.alpha_lower,
                 '<= alpha_upper = {}'.format(self.alpha_upper))
        _require_scale_tuple(self, 'input_scale', self.input_scale, self.n_inputs)
        if not self.clip_margin < min(self.spread_left, self.spread_right):
            fail(self, 'clip_margin', self.clip_margin, '< min(spread_left, spread_right) = '
                 '{}'.format(min(self.spread_left, self.spread_right)))


def _pairwise_sum(values) -> float:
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
    return _pairwise_sum(values[:half]) + _pairwise_sum(values[half:])


def _pairwise_expr(names) -> str:
    """Return the sum of the named floats as an expression in :func:`_pairwise_sum`'s order."""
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


def _compiled_for(system: 'FuzzySystem'):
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


def _basis_code(system: 'FuzzySystem', points, pairwise: bool, by_point: bool) -> str:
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
                level, number, f(weight), den, f(_TINY)))
        results.append(['{} * c{}_{}'.format(firing(e_index, rule), level, number)
                        for e_index, level in system._block_list for rule in rules])
    values = ([v for point in results for v in point] if by_point else
              [point[p] for p in range(system.n_params) for point in results])
    lines.append('    return ({},)'.format(', '.join(values)))
    return '\n'.join(lines)


def _compile(system: 'FuzzySystem', arguments, body: str, name: str):
    """Compile ``def basis(arguments): body`` and return the function."""
    source = 'def basis({}, _min=min, _max=max, _abs=abs, _sqrt=_math_sqrt):\n{}'.format(
        ', '.join(arguments), body)
    namespace = {'_math_sqrt': math.sqrt}
    where = '<fuzzy {} {} x {}>'.format(
        name, system.settings.n_inputs, len(system._center_list))
    exec(compile(source, where, 'exec'), namespace)
    return namespace['basis']


def _compile_point_basis(system: 'FuzzySystem'):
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


def _compile_jacobian_points(system: 'FuzzySystem'):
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


def membership_grades(z, centers, spread_left: float, spread_right: float,
                      exponent: float) -> np.ndarray:
    """
    Grades ``1 - r**exponent`` (0 outside the support) of eqs. (3)-(6).

    :param z: scaled inputs, shape (..., n).
    :param centers: membership centres, shape (m,).
    :param spread_left: spread used when ``z <= c``.
    :param spread_right: spread used when ``z > c``.
    :param exponent: a (upper grade) or 1/a (lower grade); 1 gives the type-1 triangle.
    :returns: grades in [0, 1], shape (..., n, m).
    """
    z = np.asarray(z, dtype=float)[..., None]
    c = np.asarray(centers, dtype=float)
    r = np.abs(z - c) / np.where(z <= c, spread_left, spread_right)
    # min(r, 1)**e is 1 at and beyond the support edge, so the grade is exactly 0 there.
    return 1.0 - np.minimum(r, 1.0) ** exponent


class FuzzySystem:
    """
    Fuzzy system with output linear in its consequents: ``f(x) = theta @ basis(x)``.

    :param settings: the structure (see :class:`FuzzySettings`).
    """

    def __init__(self, settings: FuzzySettings):
        self.settings = settings
        n = settings.n_inputs
        m = len(settings.centers)
        self._centers = np.asarray(settings.centers, dtype=float)
        self._scale = (np.ones(n) if settings.input_scale == ()
                       else np.asarray(settings.input_scale, dtype=float))
        self._low = (min(settings.centers) - settings.spread_left + settings.clip_margin)
        self._high = (max(settings.centers) + settings.spread_right - settings.clip_margin)
        # Rule table: row l lists the membership index of each input (itertools.product
        # order: the last input varies fastest).  Flattened into indices of the (n, m)
        # grade array so that all firings are grades.reshape(..., n*m)[..., flat].prod(-1).
        table = np.array(list(itertools.product(range(m), repeat=n)), dtype=np.intp)
        self.rule_table = table
        self._flat = (np.arange(n) * m)[None, :] + table
        self.n_rules = table.shape[0]

        # Levels and parameter blocks.  Each block of n_rules consequents pairs with the
        # firings at one grade exponent, inside one level; levels are averaged with weights.
        a_lo, a_up = settings.alpha_lower, settings.alpha_upper
        if settings.kind == 't3':
            # Level 0 = alpha_lower (its value is l_under, (13)), level 1 = alpha_upper
            # (l_bar, (12)).  (11): l_bar is weighted by alpha_lower, l_under by alpha_upper.
            weights = [a_up, a_lo]
            # (15)-(16) order: lower@a_lo, lower@a_up, upper@a_lo, upper@a_up.
            blocks = [(1.0 / a_lo, 0), (1.0 / a_up, 1), (a_lo, 0), (a_up, 1)]
        elif settings.kind == 'it2':
            weights = [1.0]
            blocks = [(1.0 / a_up, 0), (a_up, 0)]       # [lower, upper]
        else:
            weights = [1.0]
            blocks = [(1.0, 0)]
        exponents = sorted({e for e, _ in blocks})
        self._exponents = np.asarray(exponents)
        self._block_exp = np.array([exponents.index(e) for e, _ in blocks], dtype=np.intp)
        self._block_level = np.array([lv for _, lv in blocks], dtype=np.intp)
        self.level_weights = np.asarray(weights, dtype=float) / sum(weights)
        self.n_levels = len(weights)
        # member[level, block] = 1 if the block belongs to the level: sums blocks per level.
        self._member = (self._block_level[None, :] == np.arange(self.n_levels)[:, None])
        self._member = self._member.astype(float)
        self.n_blocks = len(blocks)
        self.n_params = self.n_blocks * self.n_rules
        # The same structure as Python lists, for the single-point basis (:meth:`_point_basis`):
        # at 3 inputs a loop over 12 grades and 16 firings on floats costs a third of the
        # ~20 numpy calls of the batched form, whose time is call overhead, not arithmetic.
        self._scale_list = self._scale.tolist()
        self._center_list = self._centers.tolist()
        self._exponent_list = exponents
        self._block_list = list(zip(self._block_exp.tolist(), self._block_level.tolist()))
        self._weight_list = self.level_weights.tolist()
        self._equal_spreads = settings.spread_left == settings.spread_right
        # _point_basis and the Jacobian's 2 n points written out for this rule base
        # (:func:`_compile_point_basis`, :func:`_compile_jacobian_points`); None where the
        # rule base is too large to write out (or, for the Jacobian, not exact).
        self._compiled, self._compiled_jacobian = _compiled_for(self)
        self._jacobian_steps = (_JACOBIAN_STEP * self._scale).tolist()
        self._jacobian_divisor = 2.0 * (_JACOBIAN_STEP * self._scale)[:, None]

    # -- inputs ------------------------------------------------------------------------
    def normalize(self, x) -> np.ndarray:
        """
        Scale and clip the inputs.

        :param x: inputs in physical units, shape (n_inputs,) (or (k, n_inputs)).
        :returns: ``clip(x / input_scale, low, high)``, same shape; NaN stays NaN.
        """
        x = np.asarray(x, dtype=float)
        if x.shape[-1:] != (self.settings.n_inputs,):
            raise ValueError('FuzzySystem: expected inputs of shape ({},), got {}'.format(
                self.settings.n_inputs, x.shape))
        # minimum(maximum()) is np.clip's own definition (NaN propagates), without its wrapper.
        return np.minimum(np.maximum(x / self._scale, self._low), self._high)

    # -- firings -----------------------------------------------------------------------
    def _firings(self, z: np.ndarray) -> np.ndarray:
        """Return the firings of every rule at each grade exponent: z (k, n) -> (E, k, R)."""
        s = self.settings
        if self._equal_spreads:
            # membership_grades with one spread: the same operations without the where().
            r = np.abs(z[..., None] - self._centers)
            r /= s.spread_left
            np.minimum(r, 1.0, out=r)
            grades = 1.0 - r ** self._exponents[:, None, None, None]            # (E, k, n, m)
        else:
            grades = membership_grades(z, self._centers, s.spread_left, s.spread_right,
                                       self._exponents[:, None, None, None])
        flat = grades.reshape(grades.shape[0], grades.shape[1], -1)
        return flat[:, :, self._flat].prod(axis=-1)

    def _blocks(self, z: np.ndarray):
        """Return the firings per parameter block (B, k, R) and level denominators (L, k)."""
        blocks = self._firings(z)[self._block_exp]
        return blocks, self._member @ blocks.sum(axis=-1)

    def denominators(self, x) -> np.ndarray:
        """
        Return the firing denominators of (12)-(13) per level (before the guard).

        :param x: inputs in physical units, shape (n_inputs,).
        :returns: shape (n_levels,) (t3: [level alpha_lower, level alpha_upper]).
        """
        return self._blocks(self.normalize(x).reshape(1, -1))[1][:, 0]

    # -- basis and output --------------------------------------------------------------
    def _basis_scaled(self, z: np.ndarray) -> np.ndarray:
        """Basis for scaled, clipped inputs z of shape (k, n): (k, n_params)."""
        blocks, den = self._blocks(z)
        coef = self.level_weights[:, None] / np.maximum(den, _TINY)      # (L, k): w_a / D_a
        blocks = blocks * coef[self._block_level][:, :, None]            # (B, k, R)
        return blocks.transpose(1, 0, 2).reshape(z.shape[0], self.n_params)

    def _point_basis(self, x) -> np.ndarray:
        """
        Basis at one point given as a sequence of n_inputs floats (physical units).

        The single-point form of :meth:`_basis_scaled` on Python floats: the same grades,
        products, sums (in numpy's order) and weights, so the same values to the last bit
        (a test checks it); without the ~20 numpy calls, whose time is call overhead.
        """
        low, high, m = self._low, self._high, len(self._center_list)
        left, right = self.settings.spread_left, self.settings.spread_right
        z = [min(max(v / s, low), high) for v, s in zip(x, self._scale_list)]
        # Distances r_ij = |z_i - c_j| / s (the spread by side), capped at 1 as in (3)-(6).
        r = [min(abs(zi - c) / (left if zi <= c else right), 1.0)
             for zi in z for c in self._center_list]
        firings, sums = [], []
        for e in self._exponent_list:
            # numpy's power with one exponent for the whole array takes r * r for 2, sqrt(r)
            # for 0.5 and r for 1 (the batched form does); pow() may differ in the last bit.
            if e == 2.0:
                grades = [1.0 - ri * ri for ri in r]
            elif e == 0.5:
                grades = [1.0 - math.sqrt(ri) for ri in r]
            elif e == 1.0:
                grades = [1.0 - ri for ri in r]
            else:
                grades = [1.0 - ri ** e for ri in r]
            # Products over the inputs in itertools.product order (last input fastest).
            fire = grades[:m]
            for i in range(m, len(grades), m):
                row = grades[i:i + m]
                fire = [f * g for f in fire for g in row]
            firings.append(fire)
            sums.append(_pairwise_sum(fire))
        den = [0.0] * len(self._weight_list)
        for e, level in self._block_list:
            den[level] += sums[e]
        coef = [w / max(d, _TINY) for w, d in zip(self._weight_list, den)]
        return np.array([f * coef[level] for e, level in self._block_list
                         for f in firings[e]])

    def basis(self, x) -> np.ndarray:
        """
        Regressor beta(x) with ``f(x) = theta @ beta(x)`` (14), layout of (15).

        :param x: inputs in physical units, shape (n_inputs,).
        :returns: shape (n_params,), entries in [0, 1] summing to 1 (NaN if x has NaN).
        """
        x = np.asarray(x, dtype=float)
        if x.shape != (self.settings.n_inputs,):
            raise ValueError('FuzzySystem: expected inputs of shape ({},), got {}'.format(
                self.settings.n_inputs, x.shape))
        return self._basis_list(x.tolist())

    def _basis_list(self, z) -> np.ndarray:
        """Return the basis at a sequence of n_inputs floats (compiled when it is)."""
        if self._compiled is None:
            return self._point_basis(z)
        return np.array(self._compiled(*z))

    def output(self, x, theta) -> float:
        """
        Output f computed directly from (11)-(13) (level values, then their weighted mean).

        :param x: inputs in physical units, shape (n_inputs,).
        :param theta: consequents, shape (n_params,), layout of (16).
        :returns: f (same units as theta).
        """
        theta = np.asarray(theta, dtype=float).reshape(self.n_blocks, self.n_rules)
        blocks = self._firings(self.normalize(x).reshape(1, -1))[self._block_exp][:, 0]  # (B, R)
        # Numerators of (12)-(13): sum_l mu_up theta_up + mu_lo theta_lo, per level.
        numerators = self._member @ np.sum(blocks * theta, axis=1)
        denominators = self._member @ blocks.sum(axis=1)
        levels = numerators / np.maximum(denominators, _TINY)      # l_under, l_bar (t3)
        # (11): sum of weight * level value / sum of weights (weights pre-normalized).
        return float(self.level_weights @ levels)

    def basis_jacobian(self, x) -> np.ndarray:
        """
        Jacobian d beta / d x by central finite differences.

        The step is 1e-6 in scaled units (1e-6 * input_scale_i in physical units): the
        truncation error is O(h^2) and the round-off O(1e-16 / h) = O(1e-10).  The clipping is
        differentiated too (zero columns where x is clipped).  At a membership centre the
        lower grade 1 - sqrt(r) has a cusp; there the difference is the mean of both slopes.

        :param x: inputs in physical units, shape (n_inputs,).
        :returns: shape (n_params, n_inputs).
        """
        x = np.asarray(x, dtype=float)
        n = self.settings.n_inputs
        if x.shape != (n,):
            raise ValueError('FuzzySystem: expected inputs of shape ({},), got {}'.format(
                n, x.shape))
        if self._compiled_jacobian is None:
            h = _JACOBIAN_STEP * self._scale
            steps = np.diag(h)
            both = np.concatenate([x + steps, x - steps])          # (2n, n)
            beta = self._basis_scaled(self.normalize(both))        # (2n, P)
            return ((beta[:n] - beta[n:]) / (2.0 * h[:, None])).T
        # The basis at the 2n points x +- h_i e_i, in the batched form's summation order and
        # memory layout (column-major): its values to the last bit (a test checks it), and
        # theta @ J then takes the same BLAS path (another layout sums in another order).
        flat = self._compiled_jacobian(*x.tolist(), *self._jacobian_steps)
        beta = np.array(flat).reshape(self.n_params, 2 * n).T
        return ((beta[:n] - beta[n:]) / self._jacobian_divisor).T


@dataclass(frozen=True)
class EstimatorSettings:
    """
    Recursive least squares on the fuzzy consequents.

    :param forgetting: forgetting factor lambda, in [0.5, 1] (the cheap covariance bound
        used here needs lambda >= 0.5; practical values are 0.95-1).
    :param p0: initial covariance P = p0 I, in [1e-6, 1e8] and <= p_max.
    :param p_max: bound on the covariance eigenvalues, in [1e-6, 1e8].
    :param output_cap: |fhat| <= output_cap (targets are clipped to it for learning), in
        [1e-3, 1e6].
    :param theta_cap: |theta_i| <= theta_cap, in [1e-3, 1e9].
    :param inputs: FLS inputs, distinct names among x1 x2 x3 (state at the sample) and
        u1 u2 u3 (input applied over the previous sample).
    :param input_scale: per-input divisors (as FuzzySettings.input_scale), used when the
        FuzzySettings has none; () or one number > 0 per input.
    """

    # Ranges: decades either side of the defaults (finite, so that a node can declare them).
    forgetting: float = bounded(0.995, 0.5, 1.0)
    p0: float = bounded(100.0, 1.0e-6, 1.0e8)
    p_max: float = bounded(1.0e4, 1.0e-6, 1.0e8)
    output_cap: float = bounded(50.0, 1.0e-3, 1.0e6)
    theta_cap: float = bounded(1.0e3, 1.0e-3, 1.0e9)
    inputs: tuple = ('x1', 'x2', 'x3')
    input_scale: tuple = ()

    def __post_init__(self):
        """Validate every field once."""
        require_ranges(self)
        if self.p0 > self.p_max:
            fail(self, 'p0', self.p0, '<= p_max = {}'.format(self.p_max))
        if (not isinstance(self.inputs, tuple) or len(self.inputs) == 0
                or any(name not in INPUT_NAMES for name in self.inputs)
                or len(set(self.inputs)) != len(self.inputs)):
            fail(self, 'inputs', self.inputs,
                 'a non-empty tuple of distinct names among {}'.format(', '.join(INPUT_NAMES)))
        _require_scale_tuple(self, 'input_scale', self.input_scale, len(self.inputs))


@dataclass(frozen=True)
class EstimatorStep:
    """
    Result of one :meth:`OnlineEstimator.update`.

    :param accepted: False if the features or the target were non-finite (theta untouched).
    :param target: the target as given.
    :param prediction: fhat before the update (capped; 0.0 for non-finite features).
    :param error: target - prediction (nan if not accepted).
    :param status: 'updated', 'target_clipped' (|target| > output_cap: learned on the
        clipped value), 'covariance_reset' (P lost finiteness/positivity and was reset to
        p0 I) or 'rejected_nonfinite'.
    """

    accepted: bool
    target: float
    prediction: float
    error: float
    status: str


class OnlineEstimator:
    """
    Online identification of ``F + d`` by RLS on the consequents of a fuzzy system.

    Learning law (the paper gives none).  f is linear in theta, so recursive least squares
    with exponential forgetting minimizes sum_k lambda^(N-k) (y_k - theta^T b_k)^2::

        e = y - theta^T b,  K = P b / (lambda + b^T P b),  theta += K e
        P' = (P - K b^T P) / lambda

    Covariance bound.  In directions the data never excite (half of them for the t3 basis,
    whose rank is 16 of 32, and all but one for a constant input), P' grows by 1/lambda each
    step without limit.  Clipping eigenvalues needs an eigendecomposition (about 75 us for
    32 x 32 here, as much as the whole step budget), and trace rescaling bounds the mean
    eigenvalue only.  We use the -delta P^2 term of Salgado, Goodwin and Middleton's EFRA
    (exponential forgetting and resetting, 1988)::

        P = P' - delta P'^2,   delta = lambda (1 - lambda) / p_max

    P' and P share eigenvectors; an eigenvalue q of P' becomes h(q) = q - delta q^2.  h is
    increasing on [0, 1/(2 delta)], and the measurement update never increases eigenvalues,
    so if lambda_max(P) <= p_max then lambda_max(P') <= p_max / lambda <= 1/(2 delta) (this is
    where lambda >= 1/2 is needed) and lambda_max(P_next) <= h(p_max / lambda) = p_max
    exactly.  Also h(q) >= q/2 > 0, so P stays positive definite.  In excited directions
    (q << p_max) the term changes q by the relative amount delta q ~ 5e-7 q: negligible.
    Cost: one 32 x 32 matrix product.  P is then symmetrized, (P + P^T) / 2.  If P ever
    loses finiteness or a positive diagonal (round-off), it is reset to p0 I and the step
    reports 'covariance_reset'.

    :param fuzzy: structure of the fuzzy system (None: Table 2 defaults); its n_inputs must
        equal ``len(settings.inputs)``.
    :param settings: estimator settings (None: defaults).
    """

    def __init__(self, fuzzy: Optional[FuzzySettings] = None,
                 settings: Optional[EstimatorSettings] = None):
        fuzzy = FuzzySettings() if fuzzy is None else fuzzy
        settings = EstimatorSettings() if settings is None else settings
        if fuzzy.n_inputs != len(settings.inputs):
            fail(settings, 'inputs', settings.inputs,
                 'of length FuzzySettings.n_inputs = {}'.format(fuzzy.n_inputs))
        if fuzzy.input_scale == () and settings.input_scale != ():
            fuzzy = replace(fuzzy, input_scale=settings.input_scale)
        self.settings = settings
        self.system = FuzzySystem(fuzzy)
        # Feature picking: index into concatenate([x (3), u_prev padded to 3]).
        self._pick = np.array([INPUT_NAMES.index(name) for name in settings.inputs],
                              dtype=np.intp)
        self._needs_u = max(0, int(self._pick.max()) - 2)   # how many u entries are needed
        self._delta = settings.forgetting * (1.0 - settings.forgetting) / settings.p_max
        self._identity_pick = self._pick.tolist() == [0, 1, 2]
        # (feature index, state index) of the features that are states (x1, x2, x3).
        self._state_features = [(k, idx) for k, idx in enumerate(self._pick.tolist()) if idx < 3]
        self.reset()

    # -- state -------------------------------------------------------------------------
    def with_settings(self, settings: EstimatorSettings) -> 'OnlineEstimator':
        """
        Return an estimator with new learning settings that keeps what this one has learnt.

        theta, P (clipped to the new p_max) and the counters carry over; the inputs must not
        change, since theta belongs to the rule base they define.  Used by the estimator
        node to apply a parameter change at a sample boundary without forgetting.
        """
        if tuple(settings.inputs) != tuple(self.settings.inputs):
            fail(settings, 'inputs', settings.inputs,
                 'unchanged at run time ({})'.format(self.settings.inputs))
        other = OnlineEstimator(self.system.settings, settings)
        other._theta = np.clip(self._theta, -settings.theta_cap, settings.theta_cap)
        scale = max(1.0, float(np.max(np.abs(np.linalg.eigvalsh(self._p)))) / settings.p_max)
        other._p = self._p / scale
        other.n_updates, other.n_rejected = self.n_updates, self.n_rejected
        return other

    def reset(self) -> None:
        """Set theta = 0, P = p0 I and the update/rejection counters to 0."""
        n = self.system.n_params
        self._theta = np.zeros(n)
        self._p = self.settings.p0 * np.eye(n)
        self.n_updates = 0
        self.n_rejected = 0
        # Work arrays of the RLS step (it writes into them instead of allocating), and the
        # basis at the last features seen: predict, gradient and update at one sample share
        # it (the closed loop predicts and then updates at z_k; the estimator node updates at
        # z_k-1, which it predicted at one sample before).  A pure function of the features,
        # so the cache changes no value.
        self._work = (np.empty((n, n)), np.empty((n, n)))
        self._cache_key = None
        self._cache_basis = None

    @property
    def theta(self) -> np.ndarray:
        """Copy of the consequents, shape (n_params,)."""
        return self._theta.copy()

    @property
    def covariance(self) -> np.ndarray:
        """Copy of the RLS covariance P, shape (n_params, n_params)."""
        return self._p.copy()

    # -- features ----------------------------------------------------------------------
    def _feature_tuple(self, x, u_prev):
        """Return the features as a tuple of floats, or None if one is not finite."""
        if self._identity_pick:
            x = np.asarray(x, dtype=float)
            if x.shape != (3,):
                raise ValueError('OnlineEstimator: x must have shape (3,), got {}'.format(
                    x.shape))
            z = tuple(x.tolist())
        else:
            z = tuple(self.features(x, u_prev).tolist())
        for v in z:
            if not math.isfinite(v):
                return None
        return z

    def _basis_at(self, z) -> np.ndarray:
        """Return the basis at the feature tuple z (finite), from the one-entry cache."""
        if z != self._cache_key:
            self._cache_basis = self.system._basis_list(z)
            self._cache_key = z
        return self._cache_basis

    def features(self, x, u_prev) -> np.ndarray:
        """
        Pick the FLS inputs named in settings.inputs.

        :param x: state at the sample, shape (3,).
        :param u_prev: input applied over the previous sample, shape (2,) or (3,); may be
            None when no u-input is used.
        :returns: shape (n_inputs,), physical units.
        :raises ValueError: on wrong shapes, or u_prev too short / None when needed.
        """
        x = np.asarray(x, dtype=float)
        if x.shape != (3,):
            raise ValueError('OnlineEstimator: x must have shape (3,), got {}'.format(x.shape))
        if self._needs_u == 0:
            return x[self._pick]
        if u_prev is None:
            raise ValueError('OnlineEstimator: inputs {} need u_prev'.format(
                self.settings.inputs))
        u = np.asarray(u_prev, dtype=float)
        if u.shape not in ((2,), (3,)) or u.shape[0] < self._needs_u:
            raise ValueError('OnlineEstimator: u_prev must have shape (2,) or (3,) and at '
                             'least {} entries for inputs {}, got {}'.format(
                                 self._needs_u, self.settings.inputs, u.shape))
        return np.concatenate([x, u, np.zeros(3 - u.shape[0])])[self._pick]

    def _cap(self, value: float) -> float:
        cap = self.settings.output_cap
        return min(max(value, -cap), cap)

    # -- use ---------------------------------------------------------------------------
    def predict(self, x, u_prev=None) -> float:
        """
        Estimate fhat of F + d at (x, u_prev).

        :param x: state, shape (3,).
        :param u_prev: previous input, shape (2,) or (3,), or None if unused.
        :returns: fhat, capped to +-output_cap; 0.0 if the features are non-finite.
        """
        z = self._feature_tuple(x, u_prev)
        if z is None:
            return 0.0
        return self._cap(float(self._theta @ self._basis_at(z)))

    def gradient(self, x, u_prev=None) -> np.ndarray:
        """
        Gradient of :meth:`predict` with respect to the state x only.

        :param x: state, shape (3,).
        :param u_prev: previous input, shape (2,) or (3,), or None if unused.
        :returns: d fhat / d x, shape (3,); zero for states not used as inputs, where the
            output cap is active, and for non-finite features.
        """
        z = self._feature_tuple(x, u_prev)
        grad = np.zeros(3)
        if z is None:
            return grad
        f = float(self._theta @ self._basis_at(z))
        if abs(f) >= self.settings.output_cap:
            return grad
        g = (self._theta @ self.system.basis_jacobian(np.array(z))).tolist()   # d f / d z
        # grad[idx] += g[k] for the features that are states, on floats (0.0 + g as above).
        out = [0.0, 0.0, 0.0]
        for k, idx in self._state_features:
            out[idx] += g[k]
        return np.array(out)

    def update(self, x, u_prev, target: float) -> EstimatorStep:
        """
        One RLS step on (features(x, u_prev), target).

        :param x: state at the sample, shape (3,).
        :param u_prev: previous input, shape (2,) or (3,), or None if unused.
        :param target: measured F + d (see :func:`identification_target`).
        :returns: the step result; theta and P are untouched unless accepted.
        """
        z = self._feature_tuple(x, u_prev)
        target = float(target)
        if z is None or not math.isfinite(target):
            self.n_rejected += 1
            prediction = self.predict(x, u_prev)
            return EstimatorStep(False, target, prediction, math.nan, 'rejected_nonfinite')
        s = self.settings
        b = self._basis_at(z)
        raw = float(self._theta @ b)
        prediction = self._cap(raw)
        status = 'updated'
        learn = target
        if abs(target) > s.output_cap:
            learn = self._cap(target)
            status = 'target_clipped'
        lam = s.forgetting
        p = self._p
        pb = p @ b
        k = pb / (lam + b @ pb)
        theta = self._theta + k * (learn - raw)
        # np.clip(theta, -cap, cap) is minimum(maximum()), here without its Python wrapper.
        np.minimum(np.maximum(theta, -s.theta_cap, out=theta), s.theta_cap, out=theta)
        # The operations of  p = (p - outer(k, pb)) / lam;  p -= delta (p @ p);
        # p = (p + p.T) / 2, in place in the work arrays (the same values, no allocation).
        work, square = self._work
        # k[:, None] * pb is np.outer's product (the ufunc's outer method costs more); it is
        # written into the square's array, which the matmul overwrites after the subtraction
        # has used it (three 32 x 32 arrays in play instead of four: fewer cache misses).
        outer = np.multiply(k[:, None], pb, out=square)
        np.subtract(p, outer, out=work)
        work /= lam
        np.matmul(work, work, out=square)
        square *= self._delta
        work -= square
        # One symmetrization per step: the asymmetry of the two lines above is round-off
        # only (P is symmetric on entry), and without removing it it accumulates (ERRATA 4).
        np.add(work, work.T, out=square)
        square *= 0.5
        new_p = square
        # A non-finite entry P_ij reaches the diagonal through the P^2 term ((P^2)_ii sums
        # P_ik^2), so checking the diagonal catches any loss of finiteness or positivity.
        # min > 0 and max < inf through the ufuncs' reductions (what ndarray.min and max
        # call, without their Python wrappers; a NaN propagates and fails both).
        diag = new_p.diagonal()
        if np.minimum.reduce(diag) > 0.0 and np.maximum.reduce(diag) < math.inf:
            self._work = (work, p)              # the old P is the next step's work array
        else:
            new_p = s.p0 * np.eye(self.system.n_params)
            status = 'covariance_reset'
        self._theta = theta
        self._p = new_p
        self.n_updates += 1
        return EstimatorStep(True, target, prediction, target - prediction, status)


def identification_target(x, u, x_next, T: float, model: str = 'chained') -> float:
    """
    Measured value of F + d over one sample, the RLS target.

    'chained' (plant x1' = u1, x2' = u2, x3' = F + x2 u1 + d, u = (u1, u2) held over the
    step): x2 is linear in t during the step, so the integral of x2 u1 over it is exactly
    u1 T (x2 + x2_next) / 2 and::

        target = (x3_next - x3) / T - u1 (x2 + x2_next) / 2

    'paper' (three-input model x3' = F + d + u3 of (23)-(27), u = (u1, u2, u3))::

        target = (x3_next - x3) / T - u3

    Either way the target is the mean of F + d over the step (exact if F + d is constant).

    :param x: state at the start of the step, shape (3,).
    :param u: input held over the step, shape (2,) or (3,) ('paper': (3,)).
    :param x_next: state at the end of the step, shape (3,).
    :param T: sample time in s, > 0.
    :param model: 'chained' or 'paper'.
    :returns: the target (non-finite if the data are).
    :raises ValueError: for an unknown model, T <= 0 or wrong shapes.
    """
    if model not in ('chained', 'paper'):
        raise ValueError("identification_target: model must be 'chained' or 'paper', "
                         'got {!r}'.format(model))
    if not (isinstance(T, (int, float)) and math.isfinite(T) and T > 0.0):
        raise ValueError('identification_target: T must be finite and > 0, got {!r}'.format(T))
    x = np.asarray(x, dtype=float)
    x_next = np.asarray(x_next, dtype=float)
    u = np.asarray(u, dtype=float)
    if x.shape != (3,) or x_next.shape != (3,):
        raise ValueError('identification_target: x and x_next must have shape (3,)')
    if model == 'chained':
        if u.shape not in ((2,), (3,)):
            raise ValueError('identification_target: chained u must have shape (2,) or (3,)')
    elif u.shape != (3,):
        raise ValueError('identification_target: paper u must have shape (3,)')
    # On Python floats: the same IEEE operations as on numpy's scalars, without their cost.
    (_, x2, x3), (_, x2n, x3n), u = x.tolist(), x_next.tolist(), u.tolist()
    rate = (x3n - x3) / T
    if model == 'chained':
        return float(rate - u[0] * 0.5 * (x2 + x2n))
    return float(rate - u[2])


__all__ = ('FuzzySettings', 'FuzzySystem', 'EstimatorSettings', 'EstimatorStep',
           'OnlineEstimator', 'identification_target', 'membership_grades')
