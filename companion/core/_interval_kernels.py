"""Interval arithmetic for numba kernels (issue 10's tube propagation, DESIGN §3.7).

Hand-written because no interval library runs inside numba's nopython mode: mpmath's ``iv``
and python-flint's ``arb`` are Python objects, and PyInterval is pure Python. The tube
propagation that needs these runs inside numba kernels.

An interval is a ``(lo, hi)`` tuple of float64 with ``lo <= hi``. Infinite bounds are allowed,
e.g. ``(-inf, inf)`` across a pole. An empty interval, the result of a domain error such as the
square root of a negative interval, is ``(nan, nan)``.

Enclosure: every operation returns an interval that contains the exact real result of the
operation applied to every real number in its arguments.
- The arithmetic operations and the square root are computed in round-to-nearest, then widened
  outward by one ulp (``np.nextafter``). That encloses the exact value, because a correctly
  rounded result is within half an ulp of it.
- ``sin``, ``cos``, ``tan``, ``asin`` and ``atan`` come from the C library, which is not
  correctly rounded (glibc stays below one ulp), so they are widened by
  ``TRANSCENDENTAL_ULPS``.
- Extrema inside an interval (sin's and cos's ±1), and poles (tan's and sec's), are found
  with a slack, so a critical point within rounding of an end counts as inside. That only
  loosens the result.
- 0 × ±inf is taken as 0, since the reals inside an interval are finite.
- Outward rounding is done by ``nextafter`` on nearest-rounded results, not by switching the
  FPU's rounding mode, which numba does not expose.

Every function is a numba kernel on tuples, allocation-free. ``tests/core/test_interval.py``
checks each one by containment against extended-precision (long double) evaluation at
points sampled inside random intervals, including intervals that span 0, π/2 and sign
changes.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = [
    "TRANSCENDENTAL_ULPS",
    "add",
    "asin",
    "atan",
    "cos",
    "div",
    "imax",
    "imin",
    "mul",
    "neg",
    "point",
    "sec",
    "sin",
    "sqr",
    "sqrt",
    "sub",
    "tan",
]

TRANSCENDENTAL_ULPS = 2
"""Ulps by which sin, cos, tan, asin and atan are widened (glibc's error is below one ulp)."""

_TWO_PI = 2.0 * math.pi
_HALF_PI = 0.5 * math.pi
# Beyond this |x| (rad) a critical-point search in float64 is not trusted: the whole range.
_LARGE_ANGLE = 1.0e6
# Relative slack of the critical-point search, in periods (the reduction's rounding is
# ~|x| 1e-16 / period, far below this up to _LARGE_ANGLE).
_SLACK = 1.0e-9


@njit(cache=True, inline="always")
def _down(x):
    return np.nextafter(x, -np.inf)


@njit(cache=True, inline="always")
def _up(x):
    return np.nextafter(x, np.inf)


@njit(cache=True, inline="always")
def _down_n(x, n):
    for _ in range(n):
        x = np.nextafter(x, -np.inf)
    return x


@njit(cache=True, inline="always")
def _up_n(x, n):
    for _ in range(n):
        x = np.nextafter(x, np.inf)
    return x


@njit(cache=True)
def point(x):
    """The degenerate interval [x, x]."""
    return (x, x)


@njit(cache=True)
def neg(a):
    """-a (exact)."""
    return (-a[1], -a[0])


@njit(cache=True)
def add(a, b):
    """a + b."""
    return (_down(a[0] + b[0]), _up(a[1] + b[1]))


@njit(cache=True)
def sub(a, b):
    """a - b."""
    return (_down(a[0] - b[1]), _up(a[1] - b[0]))


@njit(cache=True, inline="always")
def _product_bounds(x, y):
    """(lower, upper) bounds of the real x y: 0 exactly when a factor is 0 (also 0 x inf: a
    bound of inf stands for arbitrarily large finite reals), else the rounded product
    widened by an ulp each way."""
    if x == 0.0 or y == 0.0:
        return 0.0, 0.0
    p = x * y
    return _down(p), _up(p)


@njit(cache=True)
def mul(a, b):
    """a x b: the hull of the four end products' bounds."""
    l0, h0 = _product_bounds(a[0], b[0])
    l1, h1 = _product_bounds(a[0], b[1])
    l2, h2 = _product_bounds(a[1], b[0])
    l3, h3 = _product_bounds(a[1], b[1])
    return (min(min(l0, l1), min(l2, l3)), max(max(h0, h1), max(h2, h3)))


@njit(cache=True)
def div(a, b):
    """a / b; (-inf, inf) when b contains 0 (the quotient is unbounded there)."""
    if b[0] <= 0.0 <= b[1]:
        return (-np.inf, np.inf)
    lo = np.inf
    hi = -np.inf
    for x in (a[0], a[1]):
        for y in (b[0], b[1]):
            if math.isinf(x) and math.isinf(y):
                continue  # inf / inf: the other ends bound it (b does not contain 0)
            q = 0.0 if x == 0.0 else x / y
            lo = min(lo, q)
            hi = max(hi, q)
    if lo > hi:  # every pair was inf / inf: both unbounded
        return (-np.inf, np.inf)
    return (_down(lo), _up(hi))


@njit(cache=True)
def sqr(a):
    """a²: 0 is the minimum where a spans it."""
    if a[0] >= 0.0:
        return (_down(a[0] * a[0]), _up(a[1] * a[1]))
    if a[1] <= 0.0:
        return (_down(a[1] * a[1]), _up(a[0] * a[0]))
    return (0.0, _up(max(a[0] * a[0], a[1] * a[1])))


@njit(cache=True)
def sqrt(a):
    """√a over a's part in the domain (a >= 0); empty (nan, nan) if a < 0 throughout."""
    if a[1] < 0.0 or math.isnan(a[0]) or math.isnan(a[1]):
        return (np.nan, np.nan)
    lo = 0.0 if a[0] <= 0.0 else max(0.0, _down(math.sqrt(a[0])))
    return (lo, _up(math.sqrt(a[1])))


@njit(cache=True, inline="always")
def _holds_point(a, c, period):
    """True if c + k period lies in a (with a slack of _SLACK periods) for some integer k."""
    t0 = (a[0] - c) / period
    t1 = (a[1] - c) / period
    return math.floor(t1 + _SLACK) >= math.ceil(t0 - _SLACK)


@njit(cache=True, inline="always")
def _whole_turn(a):
    """True if a is too wide, too far out or not finite for the critical-point search."""
    if not (math.isfinite(a[0]) and math.isfinite(a[1])):
        return True
    if max(abs(a[0]), abs(a[1])) > _LARGE_ANGLE:
        return True
    return a[1] - a[0] >= _TWO_PI


@njit(cache=True, inline="always")
def _periodic(a, f0, f1, c_max, c_min):
    """The range of sin or cos over a, from its end values f0, f1 and the positions of its
    maximum (c_max) and minimum (c_min) in the period."""
    if _whole_turn(a):
        return (-1.0, 1.0)
    n = TRANSCENDENTAL_ULPS
    lo = -1.0 if _holds_point(a, c_min, _TWO_PI) else max(-1.0, _down_n(min(f0, f1), n))
    hi = 1.0 if _holds_point(a, c_max, _TWO_PI) else min(1.0, _up_n(max(f0, f1), n))
    return (lo, hi)


@njit(cache=True)
def sin(a):
    """sin a: ±1 where a holds π/2 + 2kπ or -π/2 + 2kπ, else the ends' values."""
    return _periodic(a, math.sin(a[0]), math.sin(a[1]), _HALF_PI, -_HALF_PI)


@njit(cache=True)
def cos(a):
    """cos a: ±1 where a holds 2kπ or π + 2kπ, else the ends' values."""
    return _periodic(a, math.cos(a[0]), math.cos(a[1]), 0.0, math.pi)


@njit(cache=True)
def tan(a):
    """tan a: (-inf, inf) where a holds a pole π/2 + kπ, else increasing between the ends."""
    if _whole_turn(a) or a[1] - a[0] >= math.pi or _holds_point(a, _HALF_PI, math.pi):
        return (-np.inf, np.inf)
    n = TRANSCENDENTAL_ULPS
    return (_down_n(math.tan(a[0]), n), _up_n(math.tan(a[1]), n))


@njit(cache=True)
def sec(a):
    """sec a = 1 / cos a: (-inf, inf) where a holds a pole π/2 + kπ."""
    if _whole_turn(a) or _holds_point(a, _HALF_PI, math.pi):
        return (-np.inf, np.inf)
    return div((1.0, 1.0), cos(a))


@njit(cache=True)
def imin(a, b):
    """min(a, b), elementwise over the reals in each (exact)."""
    return (min(a[0], b[0]), min(a[1], b[1]))


@njit(cache=True)
def imax(a, b):
    """max(a, b), elementwise over the reals in each (exact)."""
    return (max(a[0], b[0]), max(a[1], b[1]))


@njit(cache=True)
def asin(a):
    """asin a over a's part in the domain [-1, 1] (increasing there); empty (nan, nan) if a
    misses it. The ends are clamped to +-pi/2 rounded outward, asin's exact range."""
    if a[1] < -1.0 or a[0] > 1.0 or math.isnan(a[0]) or math.isnan(a[1]):
        return (np.nan, np.nan)
    n = TRANSCENDENTAL_ULPS
    half_pi_up = _up(_HALF_PI)  # pi/2 rounds down in float64: one ulp above it holds it
    lo = -half_pi_up if a[0] <= -1.0 else max(-half_pi_up, _down_n(math.asin(a[0]), n))
    hi = half_pi_up if a[1] >= 1.0 else min(half_pi_up, _up_n(math.asin(a[1]), n))
    return (lo, hi)


@njit(cache=True)
def atan(a):
    """atan a: increasing, within (-pi/2, pi/2) (the ends rounded outward)."""
    n = TRANSCENDENTAL_ULPS
    half_pi_up = _up(_HALF_PI)
    return (
        max(-half_pi_up, _down_n(math.atan(a[0]), n)),
        min(half_pi_up, _up_n(math.atan(a[1]), n)),
    )
