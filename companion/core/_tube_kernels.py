"""Numba kernels of the interval tube (issue 10 item 2, DESIGN §3.7, paper §III).

Private: call them through :mod:`companion.core.interval_tube`, which documents the method,
its assumptions and its defaults. Everything here is an enclosure of the prediction model's
flow (``_model_kernels``: eqs. (13)-(21) and PX4's loop, deviation 12) under the backup
setpoint, for every initial state in a box and every force in a box, rounded outward.

Why affine forms and not plain intervals. Evaluated in plain interval arithmetic the closed
loop blows up: the feedback -K x of an interval x widens it (x - K x has width (1 + K) w, the
dependency problem), and boxes of coupled states wrap (an oscillatory loop's box grows at
sqrt(K_p) per second whatever its damping). The paper avoids it by feeding the controller the
nominal trajectory; that encloses the plant driven by the nominal voltages, not the vehicle,
whose controller closes the loop on its own state (``FEEDBACK_NOMINAL`` keeps the paper's
choice for comparison). Here the error from the nominal, e = x - x_ref, is an affine form
c + G eps, eps in [-1, 1]^m (a zonotope): every elementary operation is linearised at its
argument's centre with a rigorous remainder (products exactly up to the quadratic term;
sqrt, 1/x, sin, cos, asin, atan by the second-order Taylor form f(c) + f'(c)(x - c) +
f''(X)(x - c)^2 / 2, f'' enclosed by ``_interval_kernels``), so the controller's feedback and
the plant share the same noise symbols and the loop's contraction survives, and the step maps
G by the linearised flow exactly instead of boxing it. Hand-written because no interval or
affine-arithmetic library runs inside numba kernels.

Layout. An affine scalar is a float64 array [centre, rad, g_0 .. g_{m-1}]: the value is
centre + sum_j g_j eps_j + r with |r| <= rad, eps_j shared between all scalars of one
evaluation and r private to the scalar (no cancellation is ever assumed for it). Rounding:
every operation adds to rad a relative 2^-50 of the magnitudes it combined (each coefficient
sees at most three roundings of 2^-53) and sums of magnitudes are scaled up by 1 + 2^-40 (a
sum of n terms rounds by at most (n - 1) 2^-53), all rounded up by ``nextafter``.

A validated step, over [t_k, t_k + h], with x_ref the straight line from the nominal
sample x_k to x_{k+1} (any fixed curve works as the reference; this one keeps e small):

1. A-priori enclosure (the Picard operator): a box B with E_k + [0, h] G(B) <= B, where E_k
   is e_k's interval hull and G(B) the interval range of f(x_ref([t_k, t_k+h]) + B, D) -
   (x_{k+1} - x_k) / h over the force box D. Found by iterating B <- E_k + [0, h] G(B) from
   the image, inflated. Then the true error stays in B over the step (the solution exists and
   cannot leave: Lohner's a-priori test), and x_ref + B encloses the path between the samples.
2. The step (``_mean_derivative``). x_ref(s) is written mid + tau (x_{k+1} - x_k) / 2 with
   tau = 2 s / h - 1 a symbol of its own; e_k keeps its generators; the error's change over
   the step, delta(s) in [0, h] G(B), gets symbols eta (one per state), tightened twice by
   [0, h] x the range of the resulting derivative form (_refine_delta); the force is one
   symbol per axis (its mean over the step), and the mixer's common inputs (collective
   voltage, attitude targets) keep their errors as shared symbols too (``_share3``: an
   independent error per motor would be a differential thrust the vehicle never feels). One
   evaluation E1 of f on that gives f in c + A eps + a_tau tau + C eta + F phi + rad for every
   s. The mean over the step of tau is 0; that of eta is affine in mean(delta) =
   (1/h) int (h - s) g(s) ds, itself affine in eps (h/2 (c0 + A eps) - h/6 a_tau, g = f -
   slope, the rest in rad). So e_{k+1} = e_k + h (mean f) - (x_{k+1} - x_k) with
   mean f = c + A eps + C (mean(delta) - d_mid) / d_half + F phi + [-rad, rad]: for f = A e
   the step (I + h A + h^2 A^2 / 2) e_k, its remainder of third order in h.
3. The initial box's generators are kept and mapped by every step (never merged: no
   wrapping of the initial uncertainty). Each step adds one generator per force axis and
   per shared input and one per state for the rad; beyond ``cfg[C_MAX_GEN]`` of them the
   ones a box costs least are merged into an axis box (Girard's score in units of each
   state's radius, ``_girard_reduce``). Lohner's QR basis for the merge (tried) wraps the
   attitude-motor loop every step and the tube grows without bound.

Limits (measured, paper preset, default bounds, h = 5 ms, 400 generators): the tube stops
(the a-priori test fails) once it has grown wide enough that the remainders, charged as a
fresh independent error every step, outgrow the loop's contraction: from hover at 1.05 s
for |F_i| <= 1 N, 2.7 s for 0.25 N; from 5 m/s at 0.61 s and 1.36 s; px4-v1.16 (its faster
derivative filter, its thrust-direction geometry) within 0.45 s, and at once with its
estimate's 1 m/s velocity box. Up to about 0.5 s the tube is within 1.1-1.5 times the hull
of the linearised loop's exact reachable set; then it grows faster than that hull. What
was measured about the cause: a smaller step does not help (2.5 ms stops where 5 ms does;
10 ms stops at 0.35 s), more generators do (1500: 1.4 s), merging the older generators
first instead of the newest is worse (0.63 s), boxing in the loop's modal coordinates (the
real Jordan basis of the Jacobian at rest, tried) is worse (0.59 s), Lohner's QR basis far
worse; the remainders grow like R^2.6 with the tube's radius R (the quadratic terms of the
thrust and torque of four uncertain motors, of the kinematics' angle-rate products, each
charged as a fresh error every step), so past a width the growth runs away. The cure is a
higher-order enclosure that keeps those terms correlated over time (Taylor models in time,
or quadratic forms in the symbols), not a smaller step or another merge.

``VALIDATED = 0`` drops the a-priori enclosure and the tau and eta symbols (the plain
first-order step of affine forms from the sample: what "interval Euler" would do); it does
not enclose the flow, which the tests show.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from companion.core import _interval_kernels as iv
from companion.core import _model_kernels as mk

# Packed configuration (cfg, float64): one array instead of a dozen positional arguments.
C_DT = 0  # s, the tube's step h
C_STEPS = 1  # number of steps
C_FORCE = 2  # 2..4: N, half-width of the force box on each world axis (z-up)
C_FEEDBACK = 5  # FEEDBACK_CLOSED or FEEDBACK_NOMINAL
C_VALIDATED = 6  # 1: the validated step; 0: plain first-order (does not enclose; for tests)
C_MAX_GEN = 7  # generators kept beyond the initial box's (more: tighter, slower)
CFG_DIM = 8

FEEDBACK_CLOSED = 0.0  # the controller acts on the uncertain state (the vehicle's loop)
FEEDBACK_NOMINAL = 1.0  # the paper's choice: the controller acts on the nominal (reference)

# Status codes returned with the number of valid steps.
OK = 0
FAIL_APRIORI = 1  # no a-priori box found (the step is too long for the uncertainty)
FAIL_DOMAIN = 2  # a form left the model's domain (|pitch| -> pi/2, a sqrt of <= 0, ...)

NX = mk.MODEL_DIM
_REL = 2.0**-50
_SUM_UP = 1.0 + 2.0**-40
_APRIORI_ITERATIONS = 12
_INFLATE = 0.1  # relative inflation of the a-priori box between iterations
# E1 evaluations that tighten the error's change over a step before the last (each bounds
# it by [0, h] x the range of the previous one's derivative form).
_DELTA_REFINEMENTS = 2
# Symbols of one step beyond the generators and tau: the force (3, one per axis) and the
# mixer inputs' shared errors (3): each becomes one generator after the step.
_N_SHARED = 6

_k = njit(cache=True, error_model="numpy")


@_k
def _up(x):
    return np.nextafter(x, np.inf)


@_k
def _down(x):
    return np.nextafter(x, -np.inf)


# ----------------------------------------------------------------------------- affine forms


@_k
def _const(v, n):
    a = np.zeros(n)
    a[0] = v
    return a


@_k
def _bad(n):
    a = np.zeros(n)
    a[0] = np.nan
    a[1] = np.nan
    return a


@_k
def _radius(a):
    """sum |g_j| + rad, rounded up: |value - centre| <= this."""
    s = a[1]
    for i in range(2, a.shape[0]):
        s += abs(a[i])
    return _up(s * _SUM_UP)


@_k
def _range(a):
    r = _radius(a)
    return (_down(a[0] - r), _up(a[0] + r))


@_k
def _rad_up(rad, mag):
    """rad plus the rounding allowance for operands of total magnitude mag, rounded up."""
    return _up((rad + _REL * mag) * _SUM_UP)


@_k
def _add(a, b):
    out = np.empty(a.shape[0])
    out[0] = a[0] + b[0]
    mag = abs(a[0]) + abs(b[0])
    for i in range(2, a.shape[0]):
        out[i] = a[i] + b[i]
        mag += abs(a[i]) + abs(b[i])
    out[1] = _rad_up(a[1] + b[1], mag)
    return out


@_k
def _sub(a, b):
    out = np.empty(a.shape[0])
    out[0] = a[0] - b[0]
    mag = abs(a[0]) + abs(b[0])
    for i in range(2, a.shape[0]):
        out[i] = a[i] - b[i]
        mag += abs(a[i]) + abs(b[i])
    out[1] = _rad_up(a[1] + b[1], mag)
    return out


@_k
def _neg(a):
    out = -a
    out[1] = a[1]
    return out


@_k
def _scale(a, s):
    """s a for a float s."""
    out = np.empty(a.shape[0])
    out[0] = s * a[0]
    mag = abs(out[0])
    for i in range(2, a.shape[0]):
        out[i] = s * a[i]
        mag += abs(out[i])
    out[1] = _rad_up(abs(s) * a[1], mag)
    return out


@_k
def _addc(a, s):
    """a + s for a float s."""
    out = a.copy()
    out[0] = a[0] + s
    out[1] = _rad_up(a[1], abs(a[0]) + abs(s))
    return out


@_k
def _mul(a, b):
    """a b: the centres' product, the linear terms, and the quadratic term (sum a_i eps_i +
    r_a)(sum b_j eps_j + r_b): its diagonal sum a_i b_i eps_i^2 is in [0, 1] x a_i b_i term
    by term (half of it a centre shift), the rest bounded by the product of the radii less
    the diagonal's magnitudes."""
    n = a.shape[0]
    out = np.empty(n)
    ca = a[0]
    cb = b[0]
    mag = abs(ca * cb)
    diag = 0.0
    diag_abs = 0.0
    for i in range(2, n):
        out[i] = ca * b[i] + cb * a[i]
        mag += abs(ca * b[i]) + abs(cb * a[i])
        ab = a[i] * b[i]
        diag += ab
        diag_abs += abs(ab)
    out[0] = ca * cb + 0.5 * diag
    mag += abs(diag)
    ra = _radius(a)
    rb = _radius(b)
    off = max(0.0, ra * rb - diag_abs)
    rad = abs(ca) * b[1] + abs(cb) * a[1] + 0.5 * diag_abs + off
    if not (math.isfinite(rad) and math.isfinite(out[0])):
        return _bad(n)
    out[1] = _rad_up(rad, mag + diag_abs)
    return out


@_k
def _unary(a, fc, d):
    """f(a) from fc, an interval holding f(centre), and d, one holding f' over a's range:
    f(x) = f(c) + alpha (x - c) + (f'(xi) - alpha)(x - c), alpha = mid(d) (mean-value form)."""
    n = a.shape[0]
    if not (
        math.isfinite(fc[0])
        and math.isfinite(fc[1])
        and math.isfinite(d[0])
        and math.isfinite(d[1])
    ):
        return _bad(n)
    alpha = 0.5 * (d[0] + d[1])
    dev = _up(max(_up(alpha - d[0]), _up(d[1] - alpha)))
    out = np.empty(n)
    c = 0.5 * (fc[0] + fc[1])
    half = _up(max(_up(fc[1] - c), _up(c - fc[0])))
    out[0] = c
    mag = abs(c)
    for i in range(2, n):
        out[i] = alpha * a[i]
        mag += abs(out[i])
    out[1] = _rad_up(abs(alpha) * a[1] + dev * _radius(a) + half, mag)
    return out


@_k
def _sqr(a):
    """a^2 = c^2 + 2 c (a - c) + (a - c)^2 with (a - c)^2 in [0, R^2]: half the quadratic
    term _mul(a, a) would charge, and never below 0 by more than rounding."""
    n = a.shape[0]
    c = a[0]
    r = _radius(a)
    q = _up(r * r)
    out = np.empty(n)
    out[0] = c * c + 0.5 * q
    mag = abs(c * c) + q
    for i in range(2, n):
        out[i] = 2.0 * c * a[i]
        mag += abs(out[i])
    rad = 2.0 * abs(c) * a[1] + 0.5 * q
    if not math.isfinite(rad):
        return _bad(n)
    out[1] = _rad_up(rad, mag)
    return out


@_k
def _sq_abs(a):
    """a |a| (the motor drag and thrust of deviation 9): a^2 where a >= 0."""
    lo, hi = _range(a)
    if lo >= 0.0:
        return _sqr(a)
    if hi <= 0.0:
        return _neg(_sqr(a))
    c = a[0]
    return _unary(a, iv.mul((c, c), (abs(c), abs(c))), (0.0, _up(2.0 * max(-lo, hi))))


@_k
def _taylor2(a, fc, d1c, d2):
    """f(a) by the second-order Taylor form f(c) + f'(c) (x - c) + f''(xi) (x - c)^2 / 2,
    xi in a's range: fc, d1c intervals holding f(c) and f'(c), d2 one holding f'' over the
    range. (x - c)^2 is in [0, R^2], so the quadratic term is an interval of half-width
    ~ |f''| R^2 / 4 about its middle: 4 to 8 times tighter than the mean-value form's
    |f''| R^2 for the cosines near level flight (the hover compensation's tilt term, which
    the motors amplify)."""
    n = a.shape[0]
    ok = math.isfinite(fc[0]) and math.isfinite(fc[1]) and math.isfinite(d1c[0])
    if not (ok and math.isfinite(d1c[1]) and math.isfinite(d2[0]) and math.isfinite(d2[1])):
        return _bad(n)
    r = _radius(a)
    q = iv.mul(iv.mul((0.5, 0.5), d2), (0.0, _up(r * r)))
    lo = iv.add(fc, q)
    alpha = 0.5 * (d1c[0] + d1c[1])
    dev = _up(max(_up(alpha - d1c[0]), _up(d1c[1] - alpha)))
    c = 0.5 * (lo[0] + lo[1])
    half = _up(max(_up(lo[1] - c), _up(c - lo[0])))
    out = np.empty(n)
    out[0] = c
    mag = abs(c)
    for i in range(2, n):
        out[i] = alpha * a[i]
        mag += abs(out[i])
    out[1] = _rad_up(abs(alpha) * a[1] + dev * r + half, mag)
    return out


@_k
def _sqrt(a):
    lo, hi = _range(a)
    if not lo > 0.0:
        return _bad(a.shape[0])
    c = a[0]
    sc = iv.sqrt((c, c))
    d1 = iv.div((0.5, 0.5), sc)
    # f'' = -1 / (4 x^(3/2))
    x32 = iv.mul((lo, hi), iv.sqrt((lo, hi)))
    d2 = iv.neg(iv.div((0.25, 0.25), x32))
    return _taylor2(a, sc, d1, d2)


@_k
def _inv(a):
    lo, hi = _range(a)
    if lo <= 0.0 <= hi or not (math.isfinite(lo) and math.isfinite(hi)):
        return _bad(a.shape[0])
    c = a[0]
    fc = iv.div((1.0, 1.0), (c, c))
    d1 = iv.neg(iv.sqr(fc))
    d2 = iv.div((2.0, 2.0), iv.mul((lo, hi), iv.sqr((lo, hi))))  # 2 / x^3
    return _taylor2(a, fc, d1, d2)


@_k
def _sin(a):
    c = a[0]
    s = iv.sin((c, c))
    return _taylor2(a, s, iv.cos((c, c)), iv.neg(iv.sin(_range(a))))


@_k
def _cos(a):
    c = a[0]
    return _taylor2(a, iv.cos((c, c)), iv.neg(iv.sin((c, c))), iv.neg(iv.cos(_range(a))))


@_k
def _asin(a):
    lo, hi = _range(a)
    if not (lo > -1.0 and hi < 1.0):
        return _bad(a.shape[0])
    c = a[0]
    d1 = iv.div((1.0, 1.0), iv.sqrt(iv.sub((1.0, 1.0), iv.sqr((c, c)))))
    # f'' = x / (1 - x^2)^(3/2)
    one_m = iv.sub((1.0, 1.0), iv.sqr((lo, hi)))
    d2 = iv.div((lo, hi), iv.mul(one_m, iv.sqrt(one_m)))
    return _taylor2(a, iv.asin((c, c)), d1, d2)


@_k
def _atan(a):
    c = a[0]
    d1 = iv.div((1.0, 1.0), iv.add((1.0, 1.0), iv.sqr((c, c))))
    # f'' = -2 x / (1 + x^2)^2
    one_p = iv.add((1.0, 1.0), iv.sqr(_range(a)))
    d2 = iv.neg(iv.div(iv.mul((2.0, 2.0), _range(a)), iv.sqr(one_p)))
    return _taylor2(a, iv.atan((c, c)), d1, d2)


@_k
def _min_c(a, m):
    """min(a, m) for a float m: a, m, or across m the chord slope alpha over a's range with
    the remainder min(x, m) - alpha x bounded at its three corners (it is piecewise linear)."""
    lo, hi = _range(a)
    if hi <= m:
        return a.copy()
    if lo >= m:
        return _const(m, a.shape[0])
    alpha = (m - lo) / (hi - lo)
    # min(x, m) - alpha x at lo, m and hi, each enclosed.
    g0 = iv.sub((lo, lo), iv.mul((alpha, alpha), (lo, lo)))
    g1 = iv.sub((m, m), iv.mul((alpha, alpha), (m, m)))
    g2 = iv.sub((m, m), iv.mul((alpha, alpha), (hi, hi)))
    glo = min(g0[0], min(g1[0], g2[0]))
    ghi = max(g0[1], max(g1[1], g2[1]))
    out = _scale(a, alpha)
    mid = 0.5 * (glo + ghi)
    out[0] = out[0] + mid
    half = _up(max(_up(ghi - mid), _up(mid - glo)))
    out[1] = _rad_up(out[1] + half, abs(out[0]) + abs(mid))
    return out


@_k
def _max_c(a, m):
    return _neg(_min_c(_neg(a), -m))


@_k
def _clip(a, lo, hi):
    return _min_c(_max_c(a, lo), hi)


@_k
def _hull(a, b):
    """A form holding both a's and b's values (a branch that intervals cannot decide):
    a + [min(0, b - a), max(0, b - a)]."""
    dlo, dhi = _range(_sub(b, a))
    lo = min(0.0, dlo)
    hi = max(0.0, dhi)
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return _bad(a.shape[0])
    out = a.copy()
    mid = 0.5 * (lo + hi)
    out[0] = a[0] + mid
    half = _up(max(_up(hi - mid), _up(mid - lo)))
    out[1] = _rad_up(a[1] + half, abs(a[0]) + abs(mid))
    return out


@_k
def _share(a, col):
    """a with its rad moved to the fresh symbol col (col < 0: a unchanged): a quantity used
    by several others (the collective voltage, the attitude targets: all four motors) keeps
    one error for all of them instead of an independent one each, which the mixer would turn
    into differential thrust and a torque the vehicle does not feel."""
    if col < 0:
        return a
    out = a.copy()
    out[col] = a[1]
    out[1] = 0.0
    return out


# Three-valued comparisons of a form's range: 0 false, 1 true, 2 undecided.
_UNKNOWN = 2


@_k
def _gt(a, v):
    lo, hi = _range(a)
    if lo > v:
        return 1
    if hi <= v:
        return 0
    return _UNKNOWN


@_k
def _ge(a, v):
    lo, hi = _range(a)
    if lo >= v:
        return 1
    if hi < v:
        return 0
    return _UNKNOWN


@_k
def _and(p, q):
    if p == 0 or q == 0:
        return 0
    if p == 1 and q == 1:
        return 1
    return _UNKNOWN


@_k
def _or(p, q):
    if p == 1 or q == 1:
        return 1
    if p == 0 and q == 0:
        return 0
    return _UNKNOWN


@_k
def _select(cond, a_true, a_false):
    if cond == 1:
        return a_true
    if cond == 0:
        return a_false
    return _hull(a_false, a_true)


# ----------------------------------------------------------------------------- the model


@_k
def _steady_voltage(p, omega):
    """Eq. (16)'s steady voltage for motor speed omega (as mk.steady_voltage)."""
    return _add(_scale(omega, p[mk.P_INV_KV]), _scale(_sq_abs(omega), p[mk.P_V_DRAG]))


@_k
def _attitude_mix(x, p, phi_des, theta_des, r_cmd, u_z):
    """(19)-(21) and the mixer (17), clipped (mk._attitude_mix)."""
    u_phi = _sub(_scale(_sub(phi_des, x[6]), p[mk.P_K_PHI]), _scale(x[9], p[mk.P_KD_PHI]))
    u_theta = _sub(_scale(_sub(theta_des, x[7]), p[mk.P_K_THETA]), _scale(x[10], p[mk.P_KD_THETA]))
    r_max = p[mk.P_MAX_YAW_RATE]
    r_des = min(max(r_cmd, -r_max), r_max)
    u_psi = _scale(_addc(_neg(x[11]), r_des), p[mk.P_KD_PSI])
    vmin = p[mk.P_VMIN]
    vmax = p[mk.P_VMAX]
    v1 = _clip(_sub(_sub(_sub(u_z, u_phi), u_theta), u_psi), vmin, vmax)
    v2 = _clip(_add(_add(_sub(u_z, u_phi), u_theta), u_psi), vmin, vmax)
    v3 = _clip(_sub(_add(_add(u_z, u_phi), u_theta), u_psi), vmin, vmax)
    v4 = _clip(_add(_sub(_add(u_z, u_phi), u_theta), u_psi), vmin, vmax)
    return v1, v2, v3, v4


@_k
def _velocity_setpoint(x, sp, p):
    """The velocity setpoint with the position P of deviation 13 (mk._control_t)."""
    n = x.shape[1]
    if sp[7] > 0.5:
        kxy = p[mk.P_XY_P]
        kz = p[mk.P_Z_P]
        vx = _addc(_scale(x[0], -kxy), sp[0] + kxy * sp[4])
        vy = _addc(_scale(x[1], -kxy), sp[1] + kxy * sp[5])
        vz = _addc(_scale(x[2], -kz), sp[2] + kz * sp[6])
        return vx, vy, vz
    return _const(sp[0], n), _const(sp[1], n), _const(sp[2], n)


@_k
def _cascade(x, sp, p, cphi, cth, cpsi, spsi, scol):
    """The paper's cascade (18)-(20) (mk._cascade_t). The tilt limit's branch is written as
    one formula, K_v e limited to max_tilt = max_tilt e / sqrt(max(|e|^2, (max_tilt/K_v)^2)),
    equal to the model's two branches in the reals."""
    n = x.shape[1]
    vx, vy, vz = _velocity_setpoint(x, sp, p)
    ex = _sub(vx, x[3])
    ey = _sub(vy, x[4])
    ehx = _add(_mul(cpsi, ex), _mul(spsi, ey))
    ehy = _sub(_mul(cpsi, ey), _mul(spsi, ex))
    kv = p[mk.P_K_V]
    max_tilt = p[mk.P_MAX_TILT]
    if kv > 0.0:
        e2 = _add(_sqr(ehx), _sqr(ehy))
        thr = (max_tilt / kv) * (max_tilt / kv)
        scale = _scale(_inv(_sqrt(_max_c(e2, thr))), max_tilt)
        theta_des = _mul(scale, ehx)
        phi_des = _neg(_mul(scale, ehy))
    else:
        theta_des = _const(0.0, n)
        phi_des = _const(0.0, n)
    cos_tilt = _max_c(_mul(cphi, cth), mk.MIN_TILT_COS)
    omega_h = _sqrt(_scale(_inv(cos_tilt), p[mk.P_HOVER_OMEGA2]))
    u_z = _add(_scale(_sub(vz, x[5]), p[mk.P_K_VZ]), _steady_voltage(p, omega_h))
    u_z, phi_des, theta_des = _share3(u_z, phi_des, theta_des, scol)
    v1, v2, v3, v4 = _attitude_mix(x, p, phi_des, theta_des, sp[3], u_z)
    z = _const(0.0, n)
    return v1, v2, v3, v4, z, z, z, z, z, z


@_k
def _px4(x, sp, p, cpsi, spsi, scol):
    """PX4 v1.16's velocity PID and thrust/attitude target (mk._px4_t, deviation 12). The
    tilt limit as one formula (as in _cascade); the anti-windup branches, where the ranges
    cannot decide them, as the hull of both."""
    n = x.shape[1]
    vx, vy, vz = _velocity_setpoint(x, sp, p)
    g = p[mk.P_GRAVITY]
    wc = p[mk.P_VELD_WC]
    dfx = _scale(_sub(x[3], x[19]), wc)
    dfy = _scale(_sub(x[4], x[20]), wc)
    dfz = _scale(_sub(x[5], x[21]), wc)
    ex = _sub(vx, x[3])
    ey = _sub(vy, x[4])
    ez = _sub(vz, x[5])
    kp = p[mk.P_XY_VP]
    kd = p[mk.P_XY_VD]
    ax = _sub(_add(_scale(ex, kp), x[16]), _scale(dfx, kd))
    ay = _sub(_add(_scale(ey, kp), x[17]), _scale(dfy, kd))
    az = _sub(_add(_scale(ez, p[mk.P_Z_VP]), x[18]), _scale(dfz, p[mk.P_Z_VD]))
    h2 = _add(_sqr(ax), _sqr(ay))
    h_max = g * p[mk.P_TAN_TILT]
    f = _scale(_inv(_sqrt(_max_c(h2, h_max * h_max))), h_max)
    hx = _mul(ax, f)
    hy = _mul(ay, f)
    inv_n = _inv(_sqrt(_addc(_add(_sqr(hx), _sqr(hy)), g * g)))
    bx = _mul(hx, inv_n)
    by = _mul(hy, inv_n)
    bz = _scale(inv_n, g)
    t_max = p[mk.P_T_MAX]
    t_min = p[mk.P_THR_MIN] * t_max
    thrust_raw = _scale(_mul(_addc(az, g), _inv(bz)), p[mk.P_MASS])
    thrust = _clip(thrust_raw, t_min, t_max)
    sat_hi = _ge(thrust_raw, t_max)
    sat_lo = _ge(_neg(thrust_raw), -t_min)
    z = _const(0.0, n)
    freeze_z = _or(_and(sat_hi, _gt(ez, 0.0)), _and(sat_lo, _gt(_neg(ez), 0.0)))
    ez_used = _select(freeze_z, z, ez)
    acc = _scale(thrust, p[mk.P_INV_MASS])
    prod_x = _mul(acc, bx)
    prod_y = _mul(acc, by)
    arw = 2.0 / kp
    clipped = _gt(_sub(h2, _add(_sqr(prod_x), _sqr(prod_y))), 0.0)
    ex_used = _select(clipped, _sub(ex, _scale(_sub(ax, prod_x), arw)), ex)
    ey_used = _select(clipped, _sub(ey, _scale(_sub(ay, prod_y), arw)), ey)
    di_x = _scale(ex_used, p[mk.P_XY_VI])
    di_y = _scale(ey_used, p[mk.P_XY_VI])
    di_z = _scale(ez_used, p[mk.P_Z_VI])
    stop_z = _or(
        _and(_ge(x[18], g), _gt(di_z, 0.0)), _and(_ge(_neg(x[18]), g), _gt(_neg(di_z), 0.0))
    )
    di_z = _select(stop_z, z, di_z)
    bxh = _add(_mul(cpsi, bx), _mul(spsi, by))
    byh = _sub(_mul(cpsi, by), _mul(spsi, bx))
    phi_des = _neg(_asin(_clip(byh, -1.0, 1.0)))
    theta_des = _atan(_mul(bxh, _inv(bz)))  # atan2(bxh, bz) with bz > 0
    omega = _sqrt(_scale(thrust, 1.0 / (4.0 * p[mk.P_KF])))
    u_z, phi_des, theta_des = _share3(_steady_voltage(p, omega), phi_des, theta_des, scol)
    v1, v2, v3, v4 = _attitude_mix(x, p, phi_des, theta_des, sp[3], u_z)
    return v1, v2, v3, v4, di_x, di_y, di_z, dfx, dfy, dfz


@_k
def _share3(u_z, phi_des, theta_des, scol):
    """The mixer's three common inputs with their errors as the symbols scol .. scol + 2."""
    if scol < 0:
        return u_z, phi_des, theta_des
    return _share(u_z, scol), _share(phi_des, scol + 1), _share(theta_des, scol + 2)


@_k
def _controller(x, sp, p, scol):
    """The selected loop on x (rows: affine forms of the state)."""
    cphi = _cos(x[6])
    cth = _cos(x[7])
    spsi = _sin(x[8])
    cpsi = _cos(x[8])
    if p[mk.P_LOOP] > 0.5:
        return _px4(x, sp, p, cpsi, spsi, scol)
    return _cascade(x, sp, p, cphi, cth, cpsi, spsi, scol)


@_k
def _diff_sq(a, b):
    """a^2 - b^2 = (a - b)(a + b)."""
    return _mul(_sub(a, b), _add(a, b))


@_k
def _torques_of_squares(s1, s2, s3, s4, l_kf, kt):
    """(15b) from the four squares (motors whose ranges reach below 0)."""
    tau_x = _scale(_sub(_add(s3, s4), _add(s1, s2)), l_kf)
    tau_y = _scale(_sub(_add(s2, s3), _add(s1, s4)), l_kf)
    tau_z = _scale(_sub(_add(s2, s4), _add(s1, s3)), kt)
    return tau_x, tau_y, tau_z


@_k
def _closed_loop(x, xc, sp, p, force_n, fcol, out):
    """dx/dt (rows of out) of the closed loop, the controller acting on xc (x itself, or
    the reference for the paper's nominal feedback), the plant (13)-(16) on x, with a force
    in the box |F_i| <= force_n[i] (mk._plant_t): the symbols fcol .. fcol + 2 of the forms
    (one per axis, so the force's effects on every state stay correlated), or their rad
    (fcol < 0); fcol + 3 .. fcol + 5 are the mixer inputs' shared errors (_share3)."""
    c = _controller(xc, sp, p, fcol + 3 if fcol >= 0 else -1)
    v1, v2, v3, v4 = c[0], c[1], c[2], c[3]
    sphi = _sin(x[6])
    cphi = _cos(x[6])
    sth = _sin(x[7])
    cth = _cos(x[7])
    spsi = _sin(x[8])
    cpsi = _cos(x[8])
    wx = x[9]
    wy = x[10]
    wz = x[11]
    s1 = _sq_abs(x[12])
    s2 = _sq_abs(x[13])
    s3 = _sq_abs(x[14])
    s4 = _sq_abs(x[15])
    kf = p[mk.P_KF]
    kt = p[mk.P_KT]
    arm = p[mk.P_ARM]
    inv_m = p[mk.P_INV_MASS]
    f_z = _scale(_add(_add(s1, s2), _add(s3, s4)), kf)  # (15a)
    # (15b) as sums of (W_a - W_b)(W_a + W_b): the common-mode motor deviation cancels in
    # each difference, where s_a - s_b would charge it twice as its square (a spurious
    # torque that the attitude loop then amplifies). Needs W >= 0 (ESCs do not reverse).
    if _range(x[12])[0] >= 0.0 and _range(x[13])[0] >= 0.0 and _range(x[14])[0] >= 0.0:
        if _range(x[15])[0] >= 0.0:
            d31 = _diff_sq(x[14], x[12])
            d42 = _diff_sq(x[15], x[13])
            d21 = _diff_sq(x[13], x[12])
            d34 = _diff_sq(x[14], x[15])
            d43 = _diff_sq(x[15], x[14])
            tau_x = _scale(_add(d31, d42), arm * kf)
            tau_y = _scale(_add(d21, d34), arm * kf)
            tau_z = _scale(_add(d21, d43), kt)
        else:
            tau_x, tau_y, tau_z = _torques_of_squares(s1, s2, s3, s4, arm * kf, kt)
    else:
        tau_x, tau_y, tau_z = _torques_of_squares(s1, s2, s3, s4, arm * kf, kt)
    # (13a): R e3 for R = Rz Ry Rx.
    sth_cphi = _mul(sth, cphi)
    bx = _add(_mul(cpsi, sth_cphi), _mul(spsi, sphi))
    by = _sub(_mul(spsi, sth_cphi), _mul(cpsi, sphi))
    bz = _mul(cth, cphi)
    drag = p[mk.P_DRAG]
    n = x.shape[1]
    for axis in range(3):
        b = bx if axis == 0 else (by if axis == 1 else bz)
        f = _const(0.0, n)
        if fcol >= 0:
            f[fcol + axis] = force_n[axis]  # a symbol per axis: one force for every row
        else:
            f[1] = force_n[axis]
        a = _scale(_add(_sub(_mul(f_z, b), _scale(x[3 + axis], drag)), f), inv_m)
        if axis == 2:
            a = _addc(a, -p[mk.P_GRAVITY])
        out[3 + axis] = a
    out[0] = x[3]
    out[1] = x[4]
    out[2] = x[5]
    # (13b), (14)
    sec = _inv(cth)
    tth = _mul(sth, sec)
    out[6] = _add(wx, _mul(tth, _add(_mul(sphi, wy), _mul(cphi, wz))))
    out[7] = _sub(_mul(cphi, wy), _mul(sphi, wz))
    out[8] = _mul(sec, _add(_mul(sphi, wy), _mul(cphi, wz)))
    # (13c) with diagonal J: w x (J w) = (wy wz (Izz - Iyy), wz wx (Ixx - Izz), wx wy (Iyy - Ixx))
    ixx = p[mk.P_IXX]
    iyy = p[mk.P_IYY]
    izz = p[mk.P_IZZ]
    out[9] = _scale(_sub(tau_x, _scale(_mul(wy, wz), izz - iyy)), p[mk.P_INV_IXX])
    out[10] = _scale(_sub(tau_y, _scale(_mul(wz, wx), ixx - izz)), p[mk.P_INV_IYY])
    out[11] = _scale(_sub(tau_z, _scale(_mul(wx, wy), iyy - ixx)), p[mk.P_INV_IZZ])
    # (16)
    inv_kv = p[mk.P_INV_KV]
    inv_kvr = p[mk.P_INV_KVR]
    inv_j = p[mk.P_INV_JROT]
    volts = (v1, v2, v3, v4)
    squares = (s1, s2, s3, s4)
    for i in range(4):
        back_emf = _sub(volts[i], _scale(x[12 + i], inv_kv))
        out[12 + i] = _scale(_sub(_scale(back_emf, inv_kvr), _scale(squares[i], kt)), inv_j)
    for i in range(6):
        out[16 + i] = c[4 + i]


# ----------------------------------------------------------------------------- the tube


@_k
def _interval_derivative(box_lo, box_hi, sp, p, force_n, feedback, ref_lo, ref_hi, g_lo, g_hi):
    """The interval range of dx/dt over the box (no generators: affine forms of length 2
    are intervals); with nominal feedback the controller sees the reference box."""
    x = np.zeros((NX, 2))
    xc = np.zeros((NX, 2))
    for i in range(NX):
        x[i, 0] = 0.5 * (box_lo[i] + box_hi[i])
        x[i, 1] = _up(max(_up(box_hi[i] - x[i, 0]), _up(x[i, 0] - box_lo[i])))
        xc[i, 0] = 0.5 * (ref_lo[i] + ref_hi[i])
        xc[i, 1] = _up(max(_up(ref_hi[i] - xc[i, 0]), _up(xc[i, 0] - ref_lo[i])))
    out = np.zeros((NX, 2))
    _closed_loop(x, xc if feedback == FEEDBACK_NOMINAL else x, sp, p, force_n, -1, out)
    for i in range(NX):
        lo, hi = _range(out[i])
        if not (math.isfinite(lo) and math.isfinite(hi)):
            return False
        g_lo[i] = lo
        g_hi[i] = hi
    return True


@_k
def _a_priori(e_lo, e_hi, x_a, x_b, dt_s, sp, p, force_n, feedback, b_lo, b_hi, g_lo, g_hi):
    """A box B (b_lo, b_hi) with E + [0, h] G(B) <= B, G(B) the range of the error's
    derivative f(x_ref + B) - (x_b - x_a) / h (g_lo, g_hi on return). False if none found."""
    ref_lo = np.minimum(x_a, x_b)
    ref_hi = np.maximum(x_a, x_b)
    slope_lo = np.empty(NX)
    slope_hi = np.empty(NX)
    for i in range(NX):
        s = iv.div(iv.sub((x_b[i], x_b[i]), (x_a[i], x_a[i])), (dt_s, dt_s))
        slope_lo[i] = s[0]
        slope_hi[i] = s[1]
    box_lo = np.empty(NX)
    box_hi = np.empty(NX)
    new_lo = np.empty(NX)
    new_hi = np.empty(NX)
    b_lo[:] = e_lo
    b_hi[:] = e_hi
    for _ in range(_APRIORI_ITERATIONS):
        for i in range(NX):
            box_lo[i] = _down(ref_lo[i] + b_lo[i])
            box_hi[i] = _up(ref_hi[i] + b_hi[i])
        if not _interval_derivative(
            box_lo, box_hi, sp, p, force_n, feedback, ref_lo, ref_hi, g_lo, g_hi
        ):
            return False
        inside = True
        for i in range(NX):
            d = iv.sub((g_lo[i], g_hi[i]), (slope_lo[i], slope_hi[i]))
            g_lo[i] = d[0]
            g_hi[i] = d[1]
            step = iv.mul((0.0, dt_s), d)
            new_lo[i] = _down(e_lo[i] + step[0])
            new_hi[i] = _up(e_hi[i] + step[1])
            if new_lo[i] < b_lo[i] or new_hi[i] > b_hi[i]:
                inside = False
        if inside:
            return True  # B holds its image: the error stays in B, and G(B) bounds its rate
        # The next candidate: the image, inflated (inflating B itself instead chases its own
        # growth through the motor -> rate -> attitude -> voltage chain).
        for i in range(NX):
            w = _INFLATE * (new_hi[i] - new_lo[i]) + 1e-9 * (1.0 + abs(new_lo[i]) + abs(new_hi[i]))
            b_lo[i] = new_lo[i] - w
            b_hi[i] = new_hi[i] + w
    return False


@_k
def _girard_reduce(gen, n0, n_gen, max_gen):
    """Keep at most max_gen generators after the initial box's n0: box the ones a box costs
    least (Girard's score, 1-norm less max-norm, each state in units of its radius) into NX
    axis-aligned generators. Only those small directions wrap; a smarter basis for the box
    (Lohner's QR of the held set) wraps the attitude-motor loop every step and blows the
    tube up, and boxing every step's errors into the axes (no generators kept) does too.
    Returns the new count."""
    held = n_gen - n0
    if held <= max_gen:
        return n_gen
    scale = np.zeros(NX)
    for i in range(NX):
        for j in range(n_gen):
            scale[i] += abs(gen[i, j])
        scale[i] += 1e-300
    score = np.empty(held)
    for q in range(held):
        s1 = 0.0
        smax = 0.0
        for i in range(NX):
            v = abs(gen[i, n0 + q]) / scale[i]
            s1 += v
            smax = max(smax, v)
        score[q] = s1 - smax
    order = np.argsort(score)
    n_merge = held - max_gen + NX
    box = np.zeros(NX)
    merged = np.zeros(held, dtype=np.bool_)
    for r in range(n_merge):
        q = order[r]
        merged[q] = True
        for i in range(NX):
            box[i] += abs(gen[i, n0 + q])
    keep = n0
    for q in range(held):
        if not merged[q]:
            if keep != n0 + q:
                for i in range(NX):
                    gen[i, keep] = gen[i, n0 + q]
            keep += 1
    for i in range(NX):
        for j in range(keep, n_gen):
            gen[i, j] = 0.0
    for i in range(NX):
        if box[i] > 0.0:
            gen[i, keep] = _up(box[i] * _SUM_UP)
            keep += 1
    return keep


@_k
def _error_hull(centre, gen, n_gen, lo, hi):
    for i in range(NX):
        r = 0.0
        for j in range(n_gen):
            r += abs(gen[i, j])
        r = _up(r * _SUM_UP)
        lo[i] = _down(centre[i] - r)
        hi[i] = _up(centre[i] + r)


@_k
def _refine_delta(f, x_a, x_b, dt_s, m, d_lo, d_hi):
    """Intersect [d_lo, d_hi] with [0, h] x range(g), g = E1's form f less the reference's
    slope, every symbol free (eta too): where the error's change delta(s) = int_0^s g lies."""
    for i in range(NX):
        slope = iv.div(iv.sub((x_b[i], x_b[i]), (x_a[i], x_a[i])), (dt_s, dt_s))
        g = iv.sub(_range(f[i]), slope)
        d = iv.mul((0.0, dt_s), g)
        d_lo[i] = max(d_lo[i], d[0])
        d_hi[i] = min(d_hi[i], d[1])
        if d_lo[i] > d_hi[i]:  # cannot happen but for rounding: keep a point
            d_lo[i] = d_hi[i] = 0.5 * (d_lo[i] + d_hi[i])


@_k
def _mean_derivative(f, d_mid, d_half, x_a, x_b, dt_s, n_gen, tau):
    """The mean of dx/dt over the step, (1/h) int f(x(t_k + s)) ds, as a form in the error's
    generators and the force's three symbols (NX, n_gen + 6; its tau column 0), from E1's
    form f (NX, n_gen + 6 + NX) of f(x_ref(tau) + e_k + delta), delta = d_mid + d_half eta
    (eta: f's last NX columns). The force's symbols stand for its mean over the step.

    E1 holds for every point: f in c + A eps + a_tau tau + C eta + [-rad1, rad1], and eta is
    affine in delta, eta_j = (delta_j - d_mid_j) / d_half_j. So the mean of f over the step is
    c + A eps + C (mean(delta) - d_mid) / d_half + [-rad1, rad1] (the mean of tau is 0). And
    mean(delta) = (1/h) int_0^h (h - s) g(s) ds with g = f - slope in (c - slope) + A eps +
    a_tau tau + [-rho, rho], rho = rad1 + sum |C| (eta unknown): the weight (h - s) / h
    integrates to h / 2 and against tau(s) = 2 s / h - 1 to -h / 6, so mean(delta) =
    h/2 (c0 + A eps) - h/6 a_tau + [-h/2 rho, h/2 rho]: affine in eps, no product of symbols.
    For f = A e this is the step (I + h A + h^2 A^2 / 2) e_k; the remainder, h/2 |C / d_half|
    rho, is of third order in h per step."""
    m = n_gen + 3 + _N_SHARED
    fcol = tau + 1
    out = np.zeros((NX, m))
    c0 = np.empty(NX)
    rho = np.empty(NX)
    d_mean_c = np.empty(NX)
    for i in range(NX):
        if not (math.isfinite(f[i, 0]) and math.isfinite(f[i, 1])):
            out[0, 0] = np.nan
            return out
        slope = iv.div(iv.sub((x_b[i], x_b[i]), (x_a[i], x_a[i])), (dt_s, dt_s))
        s_mid = 0.5 * (slope[0] + slope[1])
        c0[i] = f[i, 0] - s_mid
        sum_c = 0.0
        for j in range(NX):
            sum_c += abs(f[i, m + j])
        for a in range(_N_SHARED):  # their mean over [0, s] is not the one over the step
            sum_c += abs(f[i, fcol + a])
        rho[i] = _rad_up(f[i, 1] + sum_c + _up(slope[1] - s_mid), abs(f[i, 0]) + abs(s_mid))
        d_mean_c[i] = 0.5 * dt_s * c0[i] - dt_s / 6.0 * f[i, tau]
    # The slopes C / d_half (NX, NX): 0 where a state's error cannot change (d_half = 0).
    slope_c = np.zeros((NX, NX))
    for j in range(NX):
        if d_half[j] > 0.0:
            for i in range(NX):
                slope_c[i, j] = f[i, m + j] / d_half[j]
    h2 = 0.5 * dt_s
    for i in range(NX):
        centre = f[i, 0]
        mag = abs(centre)
        rad = f[i, 1]
        for j in range(NX):
            sc = slope_c[i, j]
            if sc == 0.0:
                continue
            t = sc * (d_mean_c[j] - d_mid[j])
            centre += t
            mag += abs(t) + abs(sc) * (abs(d_mean_c[j]) + abs(d_mid[j]))
            rad += abs(sc) * h2 * rho[j]
        out[i, 0] = centre
        for q in range(n_gen):
            g = f[i, 2 + q]
            for j in range(NX):
                sc = slope_c[i, j]
                if sc != 0.0:
                    g += sc * h2 * f[j, 2 + q]
            out[i, 2 + q] = g
            mag += abs(g)
        for a in range(_N_SHARED):
            out[i, fcol + a] = f[i, fcol + a]
            mag += abs(f[i, fcol + a])
        out[i, 1] = _rad_up(rad, 8.0 * mag)
    return out


@_k
def _controller_input(x, x_a, x_b, tau, feedback):
    """What the controller sees: x, or with the paper's nominal feedback the reference
    alone (x_a, or the line to x_b with tau >= 0 its symbol), no error symbols."""
    if feedback != FEEDBACK_NOMINAL:
        return x
    xc = np.zeros(x.shape)
    for i in range(NX):
        xc[i, 0] = 0.5 * (x_a[i] + x_b[i]) if tau >= 0 else x_a[i]
        xc[i, 1] = _rad_up(0.0, abs(x_a[i]) + abs(x_b[i]))
        if tau >= 0:
            xc[i, tau] = 0.5 * (x_b[i] - x_a[i])
    return xc


@_k
def propagate(x0, e0_lo, e0_hi, p, cfg, nominal, lo, hi, seg_lo, seg_hi, status):
    """The tube of the backup from x0 (MODEL_DIM,): initial states x0 + [e0_lo, e0_hi]
    (MODEL_DIM, each), forces in the box cfg[C_FORCE:C_FORCE+3], cfg[C_STEPS] steps of
    cfg[C_DT] s (the method: module docstring).

    Writes the nominal rollout (the model's own RK4, mk.rollout under the preset's backup
    from x0, zero force) into nominal (n + 1, MODEL_DIM); the tube's box at each sample into
    lo, hi (n + 1, MODEL_DIM); the box over each step (the path between samples k and k + 1)
    into seg_lo, seg_hi (n, MODEL_DIM); status[0] the status code (OK, FAIL_*). Returns the
    number of valid steps (n unless a step failed; rows past it are nan).
    """
    dt_s = cfg[C_DT]
    n = int(cfg[C_STEPS])
    force_n = cfg[C_FORCE : C_FORCE + 3].copy()
    feedback = cfg[C_FEEDBACK]
    validated = cfg[C_VALIDATED] > 0.5
    zero4 = np.zeros(4)
    mk.rollout(x0, zero4, 0, zero4, 0, zero4, p, dt_s, n, nominal, mk.UNIFORM, dt_s)
    # The backup setpoint, as rollout makes it: zero velocity, or a hold of x0's position.
    sp = np.zeros(mk.SETPOINT_DIM)
    if p[mk.P_BACKUP_HOLD] > 0.5:
        sp[4] = x0[0]
        sp[5] = x0[1]
        sp[6] = x0[2]
        sp[7] = 1.0
    lo[:] = np.nan
    hi[:] = np.nan
    seg_lo[:] = np.nan
    seg_hi[:] = np.nan
    status[0] = OK
    # The error e = x - x_ref as centre + gen eps: the initial box's generators (n0 of
    # them, mapped by the dynamics and never merged), then up to max_gen more that collect
    # every step's new errors (rad: the force, the remainders, rounding).
    max_gen = max(int(cfg[C_MAX_GEN]), 2 * NX)
    centre = np.zeros(NX)
    gen = np.zeros((NX, NX + max_gen + NX + _N_SHARED))
    n0 = 0
    for i in range(NX):
        c = 0.5 * (e0_lo[i] + e0_hi[i])
        w = _up(max(_up(e0_hi[i] - c), _up(c - e0_lo[i])))
        centre[i] = c
        if e0_hi[i] > e0_lo[i]:
            gen[i, n0] = w
            n0 += 1
    n_gen = n0
    e_lo = np.empty(NX)
    e_hi = np.empty(NX)
    b_lo = np.empty(NX)
    b_hi = np.empty(NX)
    g_lo = np.empty(NX)
    g_hi = np.empty(NX)
    diag = np.empty(NX)
    d_mid = np.empty(NX)
    d_half = np.empty(NX)
    d_lo = np.empty(NX)
    d_hi = np.empty(NX)
    _error_hull(centre, gen, n_gen, e_lo, e_hi)
    for i in range(NX):
        lo[0, i] = _down(x0[i] + e_lo[i])
        hi[0, i] = _up(x0[i] + e_hi[i])
    for k in range(n):
        x_a = nominal[k]
        x_b = nominal[k + 1]
        # The forms: centre, rad, n_gen generators, tau, the force (3), the shared errors (3).
        m = n_gen + 3 + _N_SHARED
        tau = 2 + n_gen
        fcol = 3 + n_gen
        if validated:
            if not _a_priori(
                e_lo, e_hi, x_a, x_b, dt_s, sp, p, force_n, feedback, b_lo, b_hi, g_lo, g_hi
            ):
                status[0] = FAIL_APRIORI
                return k
            for i in range(NX):
                seg_lo[k, i] = _down(min(x_a[i], x_b[i]) + b_lo[i])
                seg_hi[k, i] = _up(max(x_a[i], x_b[i]) + b_hi[i])
            # E1: the derivative with the error's change over the step, delta in
            # [0, h] G(B), as symbols eta of its own (one per state).
            for i in range(NX):
                d_lo[i], d_hi[i] = iv.mul((0.0, dt_s), (g_lo[i], g_hi[i]))
            x = np.zeros((NX, m + NX))
            f = np.zeros((NX, m + NX))
            for refine in range(_DELTA_REFINEMENTS + 1):
                for i in range(NX):
                    d_mid[i] = 0.5 * (d_lo[i] + d_hi[i])
                    d_half[i] = _up(max(_up(d_hi[i] - d_mid[i]), _up(d_mid[i] - d_lo[i])))
                    x[i, 0] = 0.5 * (x_a[i] + x_b[i]) + centre[i] + d_mid[i]
                    mag = abs(x_a[i]) + abs(x_b[i]) + abs(centre[i]) + abs(d_mid[i])
                    x[i, 1] = _rad_up(0.0, 4.0 * mag)
                    for j in range(n_gen):
                        x[i, 2 + j] = gen[i, j]
                    x[i, tau] = 0.5 * (x_b[i] - x_a[i])
                    x[i, m + i] = d_half[i]
                f[:] = 0.0
                xc = _controller_input(x, x_a, x_b, tau, feedback)
                _closed_loop(x, xc, sp, p, force_n, fcol, f)
                if refine < _DELTA_REFINEMENTS:
                    # delta(s) = int_0^s g lies in [0, h] x the range of E1's form of g (eta
                    # unknown), tighter than the a-priori box's: keep the intersection.
                    _refine_delta(f, x_a, x_b, dt_s, m, d_lo, d_hi)
            f = _mean_derivative(f, d_mid, d_half, x_a, x_b, dt_s, n_gen, tau)
            if not math.isfinite(f[0, 0]):
                status[0] = FAIL_DOMAIN
                return k
        else:
            # Plain first-order step from the sample (no a-priori box, no tau): for tests.
            x = np.zeros((NX, m))
            for i in range(NX):
                x[i, 0] = x_a[i] + centre[i]
                x[i, 1] = _rad_up(0.0, abs(x_a[i]) + abs(centre[i]))
                for j in range(n_gen):
                    x[i, 2 + j] = gen[i, j]
                seg_lo[k, i] = min(lo[k, i], _down(x_b[i] + e_lo[i]))
                seg_hi[k, i] = max(hi[k, i], _up(x_b[i] + e_hi[i]))
            f = np.zeros((NX, m))
            _closed_loop(x, _controller_input(x, x_a, x_b, -1, feedback), sp, p, force_n, fcol, f)
        # e_{k+1} = e_k + h (c + A eps) - (x_b - x_a) + h [-rad, rad] (f: the mean derivative).
        for i in range(NX):
            if not (math.isfinite(f[i, 0]) and math.isfinite(f[i, 1])):
                status[0] = FAIL_DOMAIN
                return k
            step = iv.sub(
                iv.mul((dt_s, dt_s), (f[i, 0], f[i, 0])), iv.sub((x_b[i], x_b[i]), (x_a[i], x_a[i]))
            )
            c = iv.add((centre[i], centre[i]), step)
            new_c = 0.5 * (c[0] + c[1])
            half = _up(max(_up(c[1] - new_c), _up(new_c - c[0])))
            mag = 0.0
            for j in range(n_gen):
                gen[i, j] = gen[i, j] + dt_s * f[i, 2 + j]
                mag += abs(gen[i, j])
            centre[i] = new_c
            diag[i] = _rad_up(_up(dt_s * f[i, 1]) + half, mag)
        # The force's mean over the step, one symbol per axis: a generator each, shared by
        # every state it moved; the rest (rad) one generator per state.
        for a in range(_N_SHARED):
            for i in range(NX):
                gen[i, n_gen] = dt_s * f[i, fcol + a]
                diag[i] = _rad_up(diag[i], abs(gen[i, n_gen]))
            n_gen += 1
        for i in range(NX):
            if diag[i] > 0.0:
                gen[i, n_gen] = diag[i]
                n_gen += 1
        n_gen = _girard_reduce(gen, n0, n_gen, max_gen)
        _error_hull(centre, gen, n_gen, e_lo, e_hi)
        for i in range(NX):
            lo[k + 1, i] = _down(x_b[i] + e_lo[i])
            hi[k + 1, i] = _up(x_b[i] + e_hi[i])
            if not (math.isfinite(lo[k + 1, i]) and math.isfinite(hi[k + 1, i])):
                status[0] = FAIL_DOMAIN
                return k
    return n
