"""
The median and the 99th percentile of measured samples, in one place.

The core's run metrics (compute time per step), the nodes' diagnostics (latencies), the
benchmarks (step times, ratios) and bringup's figures all summarize samples so; numpy's
``median`` (the mean of the two middle values for an even count) and ``percentile`` (linear
interpolation) are the definitions.
"""

import math
from typing import Iterable, Optional, Tuple

import numpy as np


def median(values: Iterable[Optional[float]]) -> Optional[float]:
    """Return the median of the values that are not None, or None when there are none."""
    kept = [v for v in values if v is not None]
    return float(np.median(np.asarray(kept, float))) if kept else None


def median_p99(values, scale: float = 1.0) -> Tuple[float, float]:
    """
    Return (median, 99th percentile) of the values, each times ``scale`` (a unit change).

    :param values: a sequence or array of numbers.
    :param scale: factor applied to both results (1e6: seconds to microseconds).
    :returns: two floats; NaN and NaN when there are no values.
    """
    a = np.asarray(values, float)
    if not a.size:
        return math.nan, math.nan
    return float(np.median(a)) * scale, float(np.percentile(a, 99)) * scale
