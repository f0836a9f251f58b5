"""
The Float64MultiArray layouts of ``reference_preview``, ``estimate`` and ``truth``.

See docs/graph.md: the two padding elements that ``MultiArrayLayout.data_offset`` reserves
hold the sample index k and its time t_k, so that messages of one sample can be paired
exactly; the matrix follows (built and checked by common.to_multiarray / from_multiarray).
Parsers raise ValueError naming what is wrong.
"""

import math
from typing import Optional

import numpy as np
from std_msgs.msg import Float64MultiArray

from t3mpc_ros.nodes.common import from_multiarray, to_multiarray

PREVIEW_COLUMNS = 'r1,r2,r3,u1r,u2r'
ESTIMATE_LABEL = 'fhat,dfdz1,dfdz2,dfdz3'
TRUTH_LABEL = 'F_plus_d'
OFFSET = 2


def _sample(padding: np.ndarray):
    """Check and return (k, t_k) from the two padding elements."""
    k, t = padding
    if not (math.isfinite(k) and k >= 0 and k == int(k) and math.isfinite(t)):
        raise ValueError('bad sample index/time ({}, {})'.format(k, t))
    return int(k), float(t)


def preview_message(k: int, t: float, preview: np.ndarray,
                    inputs: Optional[np.ndarray]) -> Float64MultiArray:
    """
    Build ``reference_preview`` for sample k.

    :param preview: r_{k+1..k+n}, shape (n, 3).
    :param inputs: reference inputs u_r[k..k+n-1], shape (n, 2), or None (NaN is sent).
    """
    preview = np.asarray(preview, float)
    n = preview.shape[0]
    u = np.full((n, 2), math.nan) if inputs is None else np.asarray(inputs, float)
    return to_multiarray(np.hstack([preview, u]), ('sample', PREVIEW_COLUMNS), (k, t))


def parse_preview(msg: Float64MultiArray):
    """
    Parse ``reference_preview``.

    :returns: (k, t_k, preview (n, 3), inputs (n, 2) or None when they are NaN).
    """
    parsed = from_multiarray(msg, ('sample', PREVIEW_COLUMNS), (None, 5), OFFSET)
    k, t = _sample(parsed.padding)
    table = parsed.array
    inputs = table[:, 3:]
    return k, t, table[:, :3].copy(), (None if np.isnan(inputs).all() else inputs.copy())


def estimate_message(k: int, t: float, fhat: float, gradient: np.ndarray) -> Float64MultiArray:
    """Build ``estimate`` for sample k: fhat and its gradient (3,)."""
    return to_multiarray(np.concatenate([[fhat], np.asarray(gradient, float)]),
                         (ESTIMATE_LABEL,), (k, t))


def parse_estimate(msg: Float64MultiArray):
    """Parse ``estimate``: (k, t_k, fhat, gradient (3,))."""
    parsed = from_multiarray(msg, (ESTIMATE_LABEL,), (4,), OFFSET)
    k, t = _sample(parsed.padding)
    return k, t, float(parsed.array[0]), parsed.array[1:4].copy()


def truth_message(k: int, t: float, value: float) -> Float64MultiArray:
    """Build ``truth`` for sample k: the simulated F(z_k) + d(t_k)."""
    return to_multiarray(np.array([value]), (TRUTH_LABEL,), (k, t))


def parse_truth(msg: Float64MultiArray):
    """Parse ``truth``: (k, t_k, value)."""
    parsed = from_multiarray(msg, (TRUTH_LABEL,), (1,), OFFSET)
    k, t = _sample(parsed.padding)
    return k, t, float(parsed.array[0])
