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

from t3mpc_ros.nodes.messages import from_multiarray, MultiArrayBuffer, to_multiarray

PREVIEW_COLUMNS = 'r1,r2,r3,u1r,u2r'
ESTIMATE_LABEL = 'fhat,dfdz1,dfdz2,dfdz3'
TRUTH_LABEL = 'F_plus_d,applied1,applied2,applied3'
# The layout before the applied input was added (bags recorded then still read).
TRUTH_LABEL_V1 = 'F_plus_d'
OFFSET = 2
PREVIEW_LABELS = ('sample', PREVIEW_COLUMNS)
ESTIMATE_LABELS = (ESTIMATE_LABEL,)
TRUTH_LABELS = (TRUTH_LABEL,)


def _sample(padding: np.ndarray):
    """Check and return (k, t_k) from the two padding elements."""
    k, t = padding
    if not (math.isfinite(k) and k >= 0 and k == int(k) and math.isfinite(t)):
        raise ValueError('bad sample index/time ({}, {})'.format(k, t))
    return int(k), float(t)


def _build(labels, values, padding, out: Optional[MultiArrayBuffer]):
    if out is None:
        return to_multiarray(values, labels, padding)
    if out.labels != labels:
        raise ValueError('a buffer for {} cannot hold {}'.format(out.labels, labels))
    return out.fill(values, padding)


def preview_message(k: int, t: float, preview: np.ndarray, inputs: Optional[np.ndarray],
                    out: Optional[MultiArrayBuffer] = None) -> Float64MultiArray:
    """
    Build ``reference_preview`` for sample k.

    :param preview: r_{k+1..k+n}, shape (n, 3).
    :param inputs: reference inputs u_r[k..k+n-1], shape (n, 2), or None (NaN is sent).
    :param out: the publisher's buffer (:data:`PREVIEW_LABELS`) to refill, or None.
    """
    preview = np.asarray(preview, float)
    n = preview.shape[0]
    u = np.full((n, 2), math.nan) if inputs is None else np.asarray(inputs, float)
    return _build(PREVIEW_LABELS, np.hstack([preview, u]), (k, t), out)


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


def estimate_message(k: int, t: float, fhat: float, gradient: np.ndarray,
                     out: Optional[MultiArrayBuffer] = None) -> Float64MultiArray:
    """Build ``estimate`` for sample k: fhat and its gradient (3,) (``out``: as above)."""
    return _build(ESTIMATE_LABELS, np.concatenate([[fhat], np.asarray(gradient, float)]),
                  (k, t), out)


def parse_estimate(msg: Float64MultiArray):
    """Parse ``estimate``: (k, t_k, fhat, gradient (3,))."""
    parsed = from_multiarray(msg, (ESTIMATE_LABEL,), (4,), OFFSET)
    k, t = _sample(parsed.padding)
    return k, t, float(parsed.array[0]), parsed.array[1:4].copy()


def truth_message(k: int, t: float, value: float, applied=(0.0, 0.0, 0.0),
                  out: Optional[MultiArrayBuffer] = None) -> Float64MultiArray:
    """
    Build ``truth`` for sample k: F(z_k) + d(t_k) and the input that led to z_k.

    :param applied: the input the plant integrated over [t_{k-1}, t_k] (its own input
        vector: chained u1, u2 (u3), or the unicycle's v, omega; zero-padded to 3).  In real
        time this is what the robot got, which may differ from what the controller sent for
        state k-1 (a command that came late, a watchdog stop, the plant's own timeout).
    :param out: the publisher's buffer (:data:`TRUTH_LABELS`) to refill, or None.
    """
    values = np.zeros(4)
    values[0] = value
    applied = np.asarray(applied, float)
    values[1:1 + applied.size] = applied
    return _build(TRUTH_LABELS, values, (k, t), out)


def parse_truth(msg: Float64MultiArray):
    """
    Parse ``truth``: (k, t_k, value, applied (3,) or None).

    ``applied`` is None for the one-value layout of bags recorded before it was added.
    """
    labels = [d.label for d in msg.layout.dim]
    if labels == [TRUTH_LABEL_V1]:
        parsed = from_multiarray(msg, (TRUTH_LABEL_V1,), (1,), OFFSET)
        k, t = _sample(parsed.padding)
        return k, t, float(parsed.array[0]), None
    parsed = from_multiarray(msg, (TRUTH_LABEL,), (4,), OFFSET)
    k, t = _sample(parsed.padding)
    return k, t, float(parsed.array[0]), parsed.array[1:4].copy()
