"""
The two-input chained kinematics and its map to and from the unicycle command (v, omega).

The discrete map and the change of inputs are derived in :mod:`t3mpc_ros.core.mpc.robot`.
"""

import math

import numpy as np


# ------------------------------------------------------------------------------ kinematics
def chained_step(x, u, T: float, f: float = 0.0) -> np.ndarray:
    """
    Exact discrete chained kinematics over one held sample, with f frozen (module docstring).

    :param x: chained state, shape (3,).
    :param u: chained inputs (u1, u2), shape (2,).
    :param T: sample time [s].
    :param f: the unknown term F + d (or its estimate), held over the sample.
    :returns: the next state, shape (3,).
    """
    x1, x2, x3 = (float(v) for v in x)
    u1, u2 = (float(v) for v in u)
    return np.array([x1 + T * u1, x2 + T * u2,
                     x3 + T * f + T * x2 * u1 + 0.5 * T * T * u1 * u2])


def chained_to_command(x2: float, u) -> np.ndarray:
    """
    Unicycle command (v, omega) realizing chained inputs u at heading tan(theta) = x2.

    :param x2: chained state x2 = tan(theta).
    :param u: chained inputs (u1, u2).
    :returns: (v, omega) = (u1 sqrt(1 + x2^2), u2 / (1 + x2^2)).
    """
    c2 = 1.0 + float(x2) * float(x2)
    return np.array([float(u[0]) * math.sqrt(c2), float(u[1]) / c2])


def command_to_chained(x2: float, cmd) -> np.ndarray:
    """
    Chained inputs (u1, u2) of a unicycle command (v, omega) at tan(theta) = x2.

    :param x2: chained state x2 = tan(theta).
    :param cmd: (v, omega).
    :returns: (u1, u2) = (v / sqrt(1 + x2^2), omega (1 + x2^2)).
    """
    c2 = 1.0 + float(x2) * float(x2)
    return np.array([float(cmd[0]) / math.sqrt(c2), float(cmd[1]) * c2])


def reference_inputs(ref_preview: np.ndarray, T: float) -> np.ndarray:
    """
    Estimate the reference inputs of a preview by finite differences.

    :param ref_preview: r_{k+1}..r_{k+N}, shape (N, 3), N >= 2.
    :param T: sample time [s].
    :returns: (u1r, u2r) for the stages 0..N-1, shape (N, 2): stage i >= 1 uses
        (r_{i+1} - r_i) / T, stage 0 (which would need r_k) repeats stage 1.
    """
    d = np.diff(ref_preview[:, :2], axis=0) / T
    return np.vstack([d[:1], d])


def kinematic_residual(ref_preview: np.ndarray, T: float) -> float:
    """
    Largest kinematic residual of a reference preview [m/s].

    For the sampled chained kinematics with x2 linear within a sample, r3 changes by
    (r2_i + r2_{i+1}) / 2 (r1_{i+1} - r1_i) exactly; the residual is the rest, divided by T.
    It is zero (to round-off) for a feasible reference and about jump / T at a step of r3.

    :param ref_preview: shape (N, 3).
    :param T: sample time [s].
    """
    r = ref_preview
    # a[1:] - a[:-1] is np.diff(a) (without its wrapper).
    res = (r[1:, 2] - r[:-1, 2]) - 0.5 * (r[1:, 1] + r[:-1, 1]) * (r[1:, 0] - r[:-1, 0])
    return float(np.maximum.reduce(np.abs(res)) / T) if res.size else 0.0
