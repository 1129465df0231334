"""Chi-square quantiles for the innovation gates, without scipy.stats (whose import is 0.4 s of the
service's start, issue 16).

The survival function of a chi-square variable with k = 1, 2 or 3 degrees of freedom has a closed form
(Abramowitz and Stegun 26.4.4-26.4.5):

    Q_1(x) = erfc(sqrt(x / 2))
    Q_2(x) = exp(-x / 2)
    Q_3(x) = erfc(sqrt(x / 2)) + sqrt(2 x / pi) exp(-x / 2)

and the quantile x_p with Q_k(x_p) = 1 - p is found by bisection on log Q (monotone). Written as the
survival function, 1 - p keeps its digits for p near 1 (the gates' 0.9999 and 0.99999): within 1e-13 of
scipy's for p in [0.01, 1 - 1e-9] (tests/test_lean_service.py); for p much below 0.01, log Q near 0 loses
relative digits (2e-13 at p = 1e-4, 2e-11 at 1e-6).
"""

from __future__ import annotations

import math


def chi2_survival(x: float, dof: int) -> float:
    """Q_k(x) = P(X > x) for X chi-square with ``dof`` in (1, 2, 3) (module docstring)."""
    if x <= 0.0:
        return 1.0
    if dof == 1:
        return math.erfc(math.sqrt(0.5 * x))
    if dof == 2:
        return math.exp(-0.5 * x)
    if dof == 3:
        return math.erfc(math.sqrt(0.5 * x)) + math.sqrt(2.0 * x / math.pi) * math.exp(-0.5 * x)
    raise ValueError(f"chi-square with {dof} degrees of freedom: 1, 2 or 3 here")


def chi2_quantile(p: float, dof: int) -> float:
    """x with P(X <= x) = p, for p in (0, 1): bisection on log Q_k until the bracket stops shrinking."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"probability in (0, 1), got {p}")
    target = math.log1p(-p)
    lo, hi = 0.0, 1.0
    while math.log(chi2_survival(hi, dof)) > target:
        lo, hi = hi, 2.0 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if math.log(chi2_survival(mid, dof)) > target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)
