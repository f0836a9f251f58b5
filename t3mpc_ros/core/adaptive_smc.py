"""
Adaptive fuzzy sliding-mode control as the literature builds it: the cited baselines.

The paper compares with a "type-1 fuzzy based SMC [17]" and a "type-2 fuzzy based SMC [16]";
the text of the paper available to the package has no reference list, so the two papers
cannot be identified.  The controllers here follow the standard construction those
controllers belong to:

* type 1: L.-X. Wang, "Stable adaptive fuzzy control of nonlinear systems", IEEE Trans.
  Fuzzy Systems 1(2), 1993 (fuzzy approximation of the unknown dynamics, adaptive law from a
  Lyapunov function), with the sliding surface and boundary layer of B. Yoo and W. Ham,
  "Adaptive fuzzy sliding mode control of nonlinear system", IEEE Trans. Fuzzy Systems
  6(2), 1998, and J.-J. E. Slotine and W. Li, "Applied Nonlinear Control", 1991, ch. 7
  (robust term k sat(s / phi));
* interval type 2: the same law on an interval type-2 rule base, as in T.-C. Lin, H.-L. Liu
  and M.-J. Kuo, "Direct adaptive interval type-2 fuzzy control of multivariable nonlinear
  systems", Engineering Applications of Artificial Intelligence 22(3), 2009, with the
  Nie-Tan closed-form type reduction (M. Nie and W. W. Tan, FUZZ-IEEE 2008) so that the
  output stays linear in the consequents.

Approximator.  fhat(z) = theta^T xi(z): 27 rules over the three chained states, normalised
and clipped by the scenario's fuzzy input scale (:meth:`FuzzySystem.normalize`), three
triangular memberships per input centred at -1, 0, +1 (spread 1), product t-norm,
normalised firings.  Type 1: xi_j = w_j / sum w.  Interval type 2: upper grades 1 - r**a
and lower grades 1 - r**(1/a) (a = ``alpha_it2``), xi_j = (w_up_j + w_lo_j) /
sum (w_up + w_lo) (Nie-Tan).

Adaptive law.  On the x3 channel, s3' = (F + d - fhat) - (eta s3 + k psi(s3 / phi)) with the
surface and reaching law of :mod:`t3mpc_ros.core.baselines`.  With F + d = theta*^T xi + eps
and theta~ = theta* - theta, the Lyapunov function V = s3^2 / 2 + theta~^T theta~ / (2 gamma)
has V' = s3 (theta~^T xi + eps) - s3 reach(s3) - theta~^T theta' / gamma, and the law

    theta' = gamma s3 xi

cancels the theta~ term, leaving V' = s3 eps - s3 reach(s3) <= 0 outside the layer when the
robust gain k exceeds |eps| (Wang 1993, Yoo and Ham 1998).  theta is projected onto the box
|theta_j| <= theta_max (a projection onto a convex set containing theta* keeps V' from
increasing).  Discrete: theta += T gamma s3 xi once per sample, after the command.  The
robust term is the boundary-layer saturation (``kind`` t1 of the switching map) in both,
so the two differ only in the rule base.
"""

from dataclasses import dataclass
import itertools

import numpy as np

from t3mpc_ros.core.fuzzy import FuzzySettings, FuzzySystem, membership_grades
from t3mpc_ros.core.settings import bounded, require_choice, require_ranges

APPROXIMATOR_KINDS = ('t1', 'it2')
_CENTRES = (-1.0, 0.0, 1.0)
#: Rule r fires membership _RULES[r][i] of input i (27 rules, every combination).
_RULES = np.array(list(itertools.product(range(3), repeat=3)), dtype=np.intp)


@dataclass(frozen=True)
class AdaptiveSettings:
    """
    Settings of the adaptive fuzzy approximator (module docstring for the law).

    :param kind: 't1' or 'it2' rule base.
    :param gamma: adaptation gain gamma (> 0).
    :param theta_max: projection bound on every consequent (units of F + d).
    :param alpha_it2: exponent a of the interval type-2 footprint (>= 1).
    """

    kind: str = 't1'
    gamma: float = bounded(5.0, 1.0e-6, 1.0e6)
    theta_max: float = bounded(20.0, 1.0e-6, 1.0e6)
    alpha_it2: float = bounded(2.0, 1.0, 100.0)

    def __post_init__(self):
        """Validate every field."""
        require_ranges(self)
        require_choice(self, 'kind', self.kind, APPROXIMATOR_KINDS)


class AdaptiveFuzzyApproximator:
    """
    fhat = theta^T xi(z), adapted by theta += T gamma s3 xi(z) (module docstring).

    :param settings: :class:`AdaptiveSettings`.
    :param fuzzy: the scenario's fuzzy settings (only its input scaling is used).
    """

    def __init__(self, settings: AdaptiveSettings, fuzzy: FuzzySettings):
        self.settings = settings
        self._system = FuzzySystem(fuzzy)
        self.theta = np.zeros(len(_RULES))

    def basis(self, z) -> np.ndarray:
        """
        Return xi(z), shape (27,), non-negative and summing to 1.

        :param z: chained state, shape (3,), physical units (normalised and clipped here).
        """
        x = np.clip(self._system.normalize(np.asarray(z, float)), -1.0, 1.0)
        st = self.settings
        if st.kind == 't1':
            grades = membership_grades(x, _CENTRES, 1.0, 1.0, 1.0)
            firing = np.prod(grades[np.arange(3), _RULES], axis=1)
        else:
            upper = membership_grades(x, _CENTRES, 1.0, 1.0, st.alpha_it2)
            lower = membership_grades(x, _CENTRES, 1.0, 1.0, 1.0 / st.alpha_it2)
            firing = (np.prod(upper[np.arange(3), _RULES], axis=1)
                      + np.prod(lower[np.arange(3), _RULES], axis=1))
        # Adjacent triangles overlap on all of [-1, 1]: some rule always fires.
        return firing / firing.sum()

    def predict(self, z) -> float:
        """Return fhat(z) = theta^T xi(z) (0.0 for a non-finite z)."""
        z = np.asarray(z, float)
        if not np.all(np.isfinite(z)):
            return 0.0
        return float(self.theta @ self.basis(z))

    def update(self, z, s3: float, T: float) -> None:
        """
        Apply theta += T gamma s3 xi(z), then the projection |theta_j| <= theta_max.

        A non-finite z or s3 leaves theta unchanged (NaN never enters the consequents).
        """
        z = np.asarray(z, float)
        if not (np.all(np.isfinite(z)) and np.isfinite(s3)):
            return
        st = self.settings
        self.theta = np.clip(self.theta + T * st.gamma * float(s3) * self.basis(z),
                             -st.theta_max, st.theta_max)


__all__ = ('APPROXIMATOR_KINDS', 'AdaptiveFuzzyApproximator', 'AdaptiveSettings')
