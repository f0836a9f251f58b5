"""
The keyed patrol: a key and a patrol id select the chaotic route and re-seed its horizon.

:func:`keyed_initial_condition` draws the initial condition from :data:`KEY_BOX`;
:func:`segment_kick` is the keyed re-seed of x14 at every ``key_horizon`` (docs/patrol.md).
"""

import hashlib
import hmac
import numbers
from typing import Any

import numpy as np

from t3mpc_ros.core.references.chaotic import ATTRACTOR_RANGES

#: Box the keyed initial condition is drawn from.  Every one of 800 random starts in
#: [-20, 20]^4 stayed on the attractor (bounded, not decaying) over 30 s of RK4 at 2 ms; the
#: only equilibrium, the origin, is a saddle whose stable set has zero volume.
KEY_BOX = ((-20.0, 20.0), (-8.0, 8.0), (1.5, 8.7), (-40.0, 40.0))


#: Keyed horizon: largest key_kick; the keyed |change| of x14 at a re-seed is in
#: [key_kick, 2 key_kick] and x14's attractor range is [-83, 82], so one of the two signs
#: always keeps x14 inside it.
MAX_KICK = 40.0


#: Keyed horizon: keyed candidates tried per re-seed before the farthest-moving one is taken.
KICK_ATTEMPTS = 16
#: Keyed horizon: growth of the smallest |change| from one candidate to the next.
KICK_GROWTH = 1.25
#: Keyed horizon: a candidate is taken only if the route with it is no faster and no more
#: accelerated (largest first and second difference over the segment) than this times the
#: route without the re-seed.  Measured (docs/patrol.md): without the rule the re-seeds made
#: the robot-mode route exceed v_max 5.1 % of the time against 4.0 % without them, and its
#: x1 tracking error 1.4 x.
KEY_PACE = 1.0


def keyed_initial_condition(key: bytes, patrol_id: str) -> np.ndarray:
    """
    Derive the initial condition of (62) from a secret key and a patrol id.

    The 32 bytes of HMAC-SHA256(key, patrol_id as UTF-8) are read as four big-endian 64-bit
    integers u_i, and x0_i = lo_i + (u_i / 2^64) (hi_i - lo_i) in :data:`KEY_BOX`.  The
    reference's warm-up then carries the orbit onto the attractor, where sensitivity to the
    initial condition makes the route unpredictable without the key.

    :param key: secret key, non-empty bytes.
    :param patrol_id: patrol identifier (any string; different ids give different routes).
    :returns: x0, shape (4,).
    :raises ValueError: if key is not non-empty bytes or patrol_id is not a string.
    """
    _check_key(key, patrol_id, 'keyed_initial_condition')
    digest = hmac.new(bytes(key), patrol_id.encode('utf-8'), hashlib.sha256).digest()
    x0 = np.empty(4)
    for i, (lo, hi) in enumerate(KEY_BOX):
        u = int.from_bytes(digest[8 * i:8 * i + 8], 'big') / 2.0 ** 64
        x0[i] = lo + u * (hi - lo)
    return x0


def _check_key(key: Any, patrol_id: Any, where: str) -> None:
    if not isinstance(key, (bytes, bytearray)) or len(key) == 0:
        raise ValueError('{}: key must be non-empty bytes, got {}'.format(where, type(
            key).__name__ if not isinstance(key, (bytes, bytearray)) else 'empty bytes'))
    if not isinstance(patrol_id, str):
        raise ValueError('{}: patrol_id = {!r} must be a string'.format(where, patrol_id))


def segment_kick(key: bytes, patrol_id: str, segment: int, x14: float,
                 low: float = 20.0, attempt: int = 0) -> float:
    """
    Return the keyed change of x14 at the re-seed that starts segment ``segment``.

    The message is the patrol id (UTF-8), a zero byte, the ASCII tag ``segment``, the
    segment index as 8 big-endian bytes and the attempt as one byte, so that it never equals
    a bare patrol id (the initial condition's message).  Of HMAC-SHA256(key, message),
    bytes 0-7 give the magnitude ``low (1 + u)`` in [low, 2 low] (u uniform in [0, 1)) and
    the low bit of byte 8 the sign; the sign is flipped when it would carry x14 out of its
    attractor range (one of the two signs always stays inside, since |x14| <= 83 and the
    magnitude <= 2 :data:`MAX_KICK` = 80), so the re-seeded orbit starts inside the region
    the orbits visit.

    :param key: secret key, non-empty bytes.
    :param patrol_id: patrol identifier.
    :param segment: index j >= 1 of the segment (it starts at t = j key_horizon).
    :param x14: the state x14 at the re-seed.
    :param low: the smallest |change| (key_kick), in (0, MAX_KICK].
    :param attempt: candidate number, 0..255 (:class:`Reference` takes the first candidate
        that moves the route by key_spread).
    :returns: the change of x14.
    """
    _check_key(key, patrol_id, 'segment_kick')
    if isinstance(segment, bool) or not isinstance(segment, numbers.Integral) or segment < 1:
        raise ValueError('segment_kick: segment = {!r} must be an integer >= 1'.format(segment))
    if not 0.0 < low <= MAX_KICK:
        raise ValueError('segment_kick: low = {!r} must be in (0, {}]'.format(low, MAX_KICK))
    if not 0 <= attempt <= 255:
        raise ValueError('segment_kick: attempt = {!r} must be in 0..255'.format(attempt))
    message = patrol_id.encode('utf-8') + b'\x00segment' + int(segment).to_bytes(
        8, 'big') + bytes((attempt,))
    digest = hmac.new(bytes(key), message, hashlib.sha256).digest()
    kick = low * (1.0 + int.from_bytes(digest[:8], 'big') / 2.0 ** 64)
    if digest[8] & 1:
        kick = -kick
    x_lo, x_hi = ATTRACTOR_RANGES[3]
    if not x_lo <= x14 + kick <= x_hi:
        kick = -kick
    return kick
