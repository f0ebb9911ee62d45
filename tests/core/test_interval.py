"""Interval arithmetic (``companion.core._interval_kernels``): every operation encloses the
exact result at every point of its arguments (checked against long double evaluation), and is
tight where the exact range is known."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core import _interval_kernels as iv

LD = np.longdouble
assert np.finfo(LD).nmant > np.finfo(np.float64).nmant, "needs an extended long double"

_finite = st.floats(-60.0, 60.0, allow_nan=False, allow_infinity=False)


@st.composite
def intervals(draw):
    """Random intervals, weighted towards the cases that break interval code: spanning 0,
    holding or just missing a multiple of π/2 (sin's extrema, tan's and sec's poles),
    degenerate and one ulp wide."""
    kind = draw(st.sampled_from(["any", "zero", "half_pi", "near_half_pi", "point", "ulp"]))
    if kind == "any":
        lo, hi = sorted((draw(_finite), draw(_finite)))
    elif kind == "zero":
        lo, hi = -draw(st.floats(1e-9, 30.0)), draw(st.floats(1e-9, 30.0))
    elif kind == "half_pi":
        c = draw(st.integers(-12, 12)) * 0.5 * math.pi
        lo, hi = c - draw(st.floats(0.0, 0.6)), c + draw(st.floats(0.0, 0.6))
    elif kind == "near_half_pi":  # one side of a multiple of π/2, very close to it
        c = draw(st.integers(-12, 12)) * 0.5 * math.pi
        gap = draw(st.floats(1e-12, 1e-3))
        width = draw(st.floats(0.0, 0.5))
        if draw(st.booleans()):
            lo, hi = c + gap, c + gap + width
        else:
            lo, hi = c - gap - width, c - gap
    elif kind == "point":
        lo = hi = draw(_finite)
    else:
        lo = draw(_finite)
        hi = float(np.nextafter(lo, np.inf))
    return (float(lo), float(hi))


def _points(a, rng, n=40):
    lo, hi = a
    inside = rng.uniform(lo, hi, size=n) if hi > lo else np.full(n, lo)
    return np.concatenate([[lo, hi], np.clip(inside, lo, hi)])


def _encloses(result, exact):
    lo, hi = LD(result[0]), LD(result[1])
    return bool(np.all((lo <= exact) & (exact <= hi)))


UNARY = {
    "sqr": (iv.sqr, lambda x: x * x),
    "sin": (iv.sin, np.sin),
    "cos": (iv.cos, np.cos),
    "tan": (iv.tan, np.tan),
    "sec": (iv.sec, lambda x: LD(1) / np.cos(x)),
    "neg": (iv.neg, lambda x: -x),
    "atan": (iv.atan, np.arctan),
}
BINARY = {
    "add": (iv.add, lambda x, y: x + y),
    "sub": (iv.sub, lambda x, y: x - y),
    "mul": (iv.mul, lambda x, y: x * y),
    "div": (iv.div, lambda x, y: x / y),
    "imin": (iv.imin, np.minimum),
    "imax": (iv.imax, np.maximum),
}


@pytest.mark.parametrize("name", sorted(UNARY))
@settings(max_examples=300, deadline=None)
@given(a=intervals(), seed=st.integers(0, 2**32 - 1))
def test_a_unary_operation_encloses_its_exact_result(name, a, seed):
    # GIVEN an interval and points sampled inside it (its ends too)
    op, exact = UNARY[name]
    x = _points(a, np.random.default_rng(seed)).astype(LD)
    # WHEN the operation is applied to the interval
    r = op(a)
    # THEN the result holds the exact value at every point
    assert r[0] <= r[1], r
    assert _encloses(r, exact(x)), (a, r)


@pytest.mark.parametrize("name", sorted(BINARY))
@settings(max_examples=300, deadline=None)
@given(a=intervals(), b=intervals(), seed=st.integers(0, 2**32 - 1))
def test_a_binary_operation_encloses_its_exact_result(name, a, b, seed):
    op, exact = BINARY[name]
    rng = np.random.default_rng(seed)
    x = _points(a, rng).astype(LD)
    y = rng.permutation(_points(b, rng)).astype(LD)
    if name == "div" and b[0] <= 0.0 <= b[1]:
        y = y[y != 0.0]  # the quotient is defined off 0
        x = x[: y.shape[0]]
    r = op(a, b)
    assert r[0] <= r[1], r
    assert _encloses(r, exact(x, y)), (a, b, r)


@settings(max_examples=300, deadline=None)
@given(a=intervals(), seed=st.integers(0, 2**32 - 1))
def test_sqrt_encloses_its_domain_and_is_empty_off_it(a, seed):
    x = _points(a, np.random.default_rng(seed)).astype(LD)
    r = iv.sqrt(a)
    if a[1] < 0.0:
        # a negative interval is outside the domain: empty
        assert math.isnan(r[0])
        assert math.isnan(r[1])
        return
    # the part of the interval in the domain is enclosed
    assert 0.0 <= r[0] <= r[1]
    assert _encloses(r, np.sqrt(x[x >= 0.0]))


@st.composite
def unit_intervals(draw):
    """Intervals about asin's domain [-1, 1]: inside it, across its ends, at its ends and
    around 0."""
    kind = draw(st.sampled_from(["inside", "across", "end", "zero"]))
    if kind == "inside":
        lo, hi = sorted((draw(st.floats(-1.0, 1.0)), draw(st.floats(-1.0, 1.0))))
    elif kind == "across":
        lo, hi = sorted((draw(st.floats(-1.5, 1.5)), draw(st.floats(-1.5, 1.5))))
    elif kind == "end":
        e = draw(st.sampled_from([-1.0, 1.0]))
        w = draw(st.floats(0.0, 0.3))
        lo, hi = (e, e + w) if e < 0 else (e - w, e)
    else:
        lo, hi = -draw(st.floats(0.0, 0.5)), draw(st.floats(0.0, 0.5))
    return (float(lo), float(hi))


@settings(max_examples=300, deadline=None)
@given(a=unit_intervals(), seed=st.integers(0, 2**32 - 1))
def test_asin_encloses_its_domain_and_is_empty_off_it(a, seed):
    x = _points(a, np.random.default_rng(seed)).astype(LD)
    r = iv.asin(a)
    if a[1] < -1.0 or a[0] > 1.0:
        assert math.isnan(r[0])
        assert math.isnan(r[1])
        return
    # the part of the interval in the domain is enclosed, within asin's range
    assert -math.pi / 2 - 1e-15 <= r[0] <= r[1] <= math.pi / 2 + 1e-15
    assert _encloses(r, np.arcsin(x[(x >= -1.0) & (x <= 1.0)]))


def _ulps(x, y):
    return abs(int(np.float64(x).view(np.int64)) - int(np.float64(y).view(np.int64)))


def test_results_are_tight_where_the_exact_range_is_known():
    # outward rounding costs an ulp or two, not more
    r = iv.mul((-1.0, 2.0), (-3.0, 4.0))
    assert _ulps(r[0], -6.0) <= 1
    assert _ulps(r[1], 8.0) <= 1
    r = iv.add((0.1, 0.2), (0.3, 0.4))
    assert r[0] <= 0.4 <= 0.6 <= r[1]
    assert r[1] - r[0] < 0.2 + 1e-15
    r = iv.sin((0.0, math.pi / 4))
    assert r[0] <= 0.0 <= r[0] + 1e-300
    assert _ulps(r[1], math.sin(math.pi / 4)) <= 2
    # an extremum inside: exactly 1, not the ends' values
    assert iv.sin((1.0, 2.0))[1] == 1.0
    assert iv.cos((-0.5, 0.5))[1] == 1.0
    assert iv.cos((3.0, 3.3))[0] == -1.0
    # a whole period or more: the whole range
    assert iv.sin((0.0, 7.0)) == (-1.0, 1.0)
    # monotone pieces: the ends, within two ulps
    lo, hi = iv.tan((-1.0, 1.0))
    assert _ulps(lo, math.tan(-1.0)) <= 2
    assert _ulps(hi, math.tan(1.0)) <= 2
    lo, hi = iv.sec((0.1, 0.5))
    assert lo == pytest.approx(1 / math.cos(0.1), rel=1e-14)
    assert hi == pytest.approx(1 / math.cos(0.5), rel=1e-14)
    # a pole inside: unbounded
    assert iv.tan((1.5, 1.6)) == (-math.inf, math.inf)
    assert iv.sec((-1.6, -1.5)) == (-math.inf, math.inf)
    assert iv.div((1.0, 2.0), (-1.0, 1.0)) == (-math.inf, math.inf)
    # 0 x inf is 0: the reals inside an interval are finite
    assert iv.mul((0.0, 0.0), (-math.inf, math.inf)) == (0.0, 0.0)
    # squares of a sign change start at 0; square roots drop the negative part
    assert iv.sqr((-2.0, 1.0))[0] == 0.0
    lo, hi = iv.sqrt((-1.0, 4.0))
    assert lo == 0.0
    assert _ulps(hi, 2.0) <= 1
    assert iv.imin((1.0, 5.0), (2.0, 3.0)) == (1.0, 3.0)
    assert iv.imax((1.0, 5.0), (2.0, 3.0)) == (2.0, 5.0)
    assert iv.point(2.5) == (2.5, 2.5)
    lo, hi = iv.asin((-0.5, 0.5))
    assert _ulps(lo, math.asin(-0.5)) <= 2
    assert _ulps(hi, math.asin(0.5)) <= 2
    assert iv.asin((0.9, 3.0))[1] >= math.pi / 2  # the end of the domain: asin(1)
    lo, hi = iv.atan((-1.0, 1e300))
    assert _ulps(lo, math.atan(-1.0)) <= 2
    assert hi >= math.pi / 2
