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

import itertools
import math

import numpy as np

from t3mpc_ros.core.fuzzy.compiled import compiled_for, pairwise_sum, TINY
from t3mpc_ros.core.fuzzy.settings import FuzzySettings

JACOBIAN_STEP = 1.0e-6   # central-difference step, in *scaled* input units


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
        self._compiled, self._compiled_jacobian = compiled_for(self)
        self._jacobian_steps = (JACOBIAN_STEP * self._scale).tolist()
        self._jacobian_divisor = 2.0 * (JACOBIAN_STEP * self._scale)[:, None]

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
        coef = self.level_weights[:, None] / np.maximum(den, TINY)      # (L, k): w_a / D_a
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
            sums.append(pairwise_sum(fire))
        den = [0.0] * len(self._weight_list)
        for e, level in self._block_list:
            den[level] += sums[e]
        coef = [w / max(d, TINY) for w, d in zip(self._weight_list, den)]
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
        levels = numerators / np.maximum(denominators, TINY)      # l_under, l_bar (t3)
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
            h = JACOBIAN_STEP * self._scale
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
