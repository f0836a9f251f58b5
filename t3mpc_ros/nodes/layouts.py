"""
The Float64MultiArray layouts of ``reference_preview``, ``estimate`` and ``truth``.

See docs/graph.md: the two padding elements that ``MultiArrayLayout.data_offset`` reserves
hold the sample index k and its time t_k, so that messages of one sample can be paired
exactly; the matrix follows.  Parsers raise ValueError naming what is wrong.
"""

import math
from typing import Optional, Tuple

import numpy as np
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, MultiArrayLayout

PREVIEW_COLUMNS = 'r1,r2,r3,u1r,u2r'
ESTIMATE_LABEL = 'fhat,dfdz1,dfdz2,dfdz3'
TRUTH_LABEL = 'F_plus_d'
OFFSET = 2


def _message(k: int, t: float, dims, values: np.ndarray) -> Float64MultiArray:
    msg = Float64MultiArray()
    msg.layout = MultiArrayLayout(
        dim=[MultiArrayDimension(label=label, size=size, stride=stride)
             for label, size, stride in dims],
        data_offset=OFFSET)
    msg.data = [float(k), float(t)] + [float(v) for v in np.asarray(values, float).ravel()]
    return msg


def _header(msg: Float64MultiArray, labels, sizes=None) -> Tuple[int, float, np.ndarray]:
    layout = msg.layout
    got = [d.label for d in layout.dim]
    if got != list(labels):
        raise ValueError('layout dims {} are not {}'.format(got, list(labels)))
    if layout.data_offset != OFFSET:
        raise ValueError('layout.data_offset is {}, expected {}'.format(
            layout.data_offset, OFFSET))
    data = np.asarray(msg.data, float)
    expected = OFFSET + int(np.prod([d.size for d in layout.dim]))
    if data.size != expected:
        raise ValueError('data has {} elements, the layout needs {}'.format(data.size, expected))
    if sizes is not None:
        for d, size in zip(layout.dim, sizes):
            if size is not None and d.size != size:
                raise ValueError('dim {} has size {}, expected {}'.format(d.label, d.size, size))
    k, t = data[0], data[1]
    if not (math.isfinite(k) and k >= 0 and k == int(k) and math.isfinite(t)):
        raise ValueError('bad sample index/time ({}, {})'.format(k, t))
    return int(k), float(t), data[OFFSET:]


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
    return _message(k, t, [('sample', n, 5 * n), (PREVIEW_COLUMNS, 5, 5)],
                    np.hstack([preview, u]))


def parse_preview(msg: Float64MultiArray):
    """
    Parse ``reference_preview``.

    :returns: (k, t_k, preview (n, 3), inputs (n, 2) or None when they are NaN).
    """
    k, t, body = _header(msg, ('sample', PREVIEW_COLUMNS), (None, 5))
    table = body.reshape(-1, 5)
    inputs = table[:, 3:]
    return k, t, table[:, :3].copy(), (None if np.isnan(inputs).all() else inputs.copy())


def estimate_message(k: int, t: float, fhat: float, gradient: np.ndarray) -> Float64MultiArray:
    """Build ``estimate`` for sample k: fhat and its gradient (3,)."""
    return _message(k, t, [(ESTIMATE_LABEL, 4, 4)],
                    np.concatenate([[fhat], np.asarray(gradient, float)]))


def parse_estimate(msg: Float64MultiArray):
    """Parse ``estimate``: (k, t_k, fhat, gradient (3,))."""
    k, t, body = _header(msg, (ESTIMATE_LABEL,), (4,))
    return k, t, float(body[0]), body[1:4].copy()


def truth_message(k: int, t: float, value: float) -> Float64MultiArray:
    """Build ``truth`` for sample k: the simulated F(z_k) + d(t_k)."""
    return _message(k, t, [(TRUTH_LABEL, 1, 1)], np.array([value]))


def parse_truth(msg: Float64MultiArray):
    """Parse ``truth``: (k, t_k, value)."""
    k, t, body = _header(msg, (TRUTH_LABEL,), (1,))
    return k, t, float(body[0])
