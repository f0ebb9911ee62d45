"""A certified terminal set of the backup closed loop (issue 9, item 3; DESIGN §3.2; the
seed paper's backup set S_b of eqs. (5)-(9)).

What it is
----------
The backup policy ends at a hover: a position hold at the anchor (px4-v1.16's
``backup = "position_hold"``) or a zero-velocity command (the paper's). Around that hover we
build a quadratic Lyapunov function V(e) = e^T P e of the error e between the model's state
and the hover equilibrium, and a level c such that the *nonlinear* closed loop of the
prediction model (``_model_kernels.derivative``, eqs. (13)-(21) with deviations 12-13)
has dV/dt < 0 on {V <= c} minus a small ball around the hover. The set is
Omega_c = {x : V(e(x)) <= c}.

Proof obligation and what follows from it
-----------------------------------------
(O) dV/dt(e) < 0 for every e with c_min <= V(e) <= c (checked below), and the hover is
    exponentially stable inside {V <= c_min} (Lyapunov's indirect method: the linearisation
    A is Hurwitz and A^T P + P A = -Q, Q > 0, so the linear part -e^T Q e dominates the
    O(|e|^3) remainder of dV/dt near 0).
(I) Then {V <= v} is forward invariant for every v in (0, c]: on its boundary V cannot grow
    (a state that starts with V(e0) = v0 <= c keeps V(e(t)) <= v0 for all t >= 0).
(T) The position error is a linear image of e, p - centre = G e (G selects the position
    error for a hold; for the zero-velocity backup, see "Centre" below), so for all t >= 0
        |p(t) - centre| <= max {|G e| : e^T P e <= v0} = sqrt(v0 * lambda_max(G P^-1 G^T))
    (a quadratic form's maximum over an ellipsoid). ``travel_radius_m(v0)`` is that bound:
    the ball around the centre the vehicle can never leave once inside the set. For a hold,
    G selects the position block and lambda_max(G P^-1 G^T) = lambda_max((P^-1)_pp).

What is proven and what is validated
------------------------------------
Proven (exactly, up to rounding): P solves the Lyapunov equation of the *linearisation*
(residual checked), A is Hurwitz, and (I) => (T) for any c for which (O) holds.
Validated, not proven: (O) for the nonlinear loop. c is chosen by dense sampling: rays in
whitened coordinates (uniform directions on the ellipsoid), each evaluated on a geometric
grid of levels from C_MIN_FRACTION * c_cap up to VDOT_SEARCH_FACTOR * c_cap; the first level
at which any sample has dV/dt > -VDOT_MARGIN * e^T Q e (a margin: half the linear decay must
survive the nonlinear remainder) bounds c_vdot, and c = min(c_cap, LEVEL_MARGIN * c_vdot).
Sampling cannot exclude a thin bad region between rays; the margins (the decay must be at
least half the linear one, and c is 0.8 of the first failing level) and the independent
trajectory check (``validate_model``: V never above its start along >= 2000 nonlinear
rollouts from the set and its boundary) are what stand behind it. No bound on the
remainder (Taylor / interval) is computed: the model's kinks (tilt limit, thrust
saturation, anti-windup switching) make one loose; the physical cap keeps the set away from
most of them instead.

c_cap, the physical cap: the largest level on which, to first order, no limit of the loop
is reached: the motor voltages stay within [V_min, V_max], roll and pitch within the tilt
limit, and for PX4's loop the horizontal acceleration demand within g tan(tilt max) per axis
(/sqrt 2: the norm) and the thrust within [MPC_THR_MIN, 1] x the maximum; for the cascade
the velocity error within the tilt limit's K_v saturation. For a linear functional l^T e
with slack b, the largest level keeping it below is b^2 / (l^T P^-1 l).

Invariances (why some states are dropped)
-----------------------------------------
- Yaw psi: the backup commands zero yaw rate and nothing feeds psi back (eq. (21) is a rate
  damper), so psi is neutrally stable (a zero eigenvalue) and every psi is an equilibrium.
  The closed loop is equivariant under rotations about z (gravity along z, isotropic drag,
  PX4's loop and deviation 4 work in the heading frame), so the error is taken in the
  heading frame: the world-frame vectors (position error, velocity, PX4's integral and its
  filtered velocity) are rotated by Rz(-psi), and psi is dropped. V is then independent of
  psi exactly; dV/dt includes the rotation of the heading frame (-psi_dot z x w for each
  such w), which is second order at the hover.
- Anchor: the loop is translation invariant; the position error is p - anchor.
- The paper's zero-velocity backup has no position feedback: the position (3 zero
  eigenvalues) is dropped too, and so are PX4's integral and filtered velocity, which the
  cascade does not use (their derivatives are 0 under it).

Centre (where the travel ball sits). For the hold: the anchor. For the zero-velocity
backup the vehicle comes to rest where the velocity's integral takes it: with v = C e and
e' = A e, the point q = p - K e, K = C A^-1, has q' = C e - C A^-1 A e = 0 for the
linearisation, so q is the rest point and p - q = K e (G = K). In the nonlinear loop q
drifts by the remainder (second order); ``validate_model`` measures it against the ball.

What it will replace in the filter (the next step; not wired yet)
-----------------------------------------------------------------
Today the rollout runs to a fixed T and the end-set term h_b = (stop_speed - |v_T|) *
stop_barrier_time judges only the speed at T (assumption A5 in ``safety_filter``). With the
set: end the rollout at the first sample k* inside Omega_c (``packed()`` + ``packed_value``
in the kernel, one 21 x 21 quadratic form per sample), and replace h_b by one distance
query of the travel ball: the cloud's distance from the centre less travel_radius_m(V(x_k*))
less (vehicle radius + hard margin), tightened as the samples are. A sample inside the set
has its whole future in that ball, so the horizon no longer needs to be long enough to stop
(6 s for px4-v1.16): it ends when the set is reached.

Figures (this code; ``python -m companion.core.terminal_set``, seeds 1 and 4):

- px4-v1.16: e has 21 entries, slowest pole -0.26 1/s (PX4's integral against the position
  P), c = 0.226 (the cap: the horizontal acceleration demand; the sampled check first fails
  at 0.473), travel radius at c 0.39 m; the largest speed in the set is 0.53 m/s. 2000
  rollouts of 6 s and 2000 of 30 s: V at most 0.987 of its start after the first step,
  distance at most 0.78 of the radius. Shim (px4-v1.16 pairing, exact estimate): 200
  states over 6 s, 0.67 of the radius at worst; 40 over 20 s, 0.57.
- paper: e has 12 entries, slowest pole -3.7 1/s, c = 4.74 (the cap: the tilt limit; the
  check first fails at 9.92), travel radius 0.58 m. 2000 rollouts of 2 s and of 10 s: V at
  most 0.988 of its start, distance (from the rest point) at most 0.90 of the radius.
  Shim (paper pairing): 200 states over 2 s, 0.86 at worst.

When a backup reaches the set (what the wiring must weigh). Under the paper's backup the
rollout enters the set 0.6 s (3 m/s) to 0.8 s (5 m/s) into the brake, well before its 2 s
horizon. Under px4-v1.16's hold it enters only after 5.0 s (from 1 m/s), 9.3 s (3 m/s) and
11.2 s (5 m/s) of steady flight: the hold overshoots its anchor by ~2.5 m and comes back on
the slow pole, and the set reaches only 0.39 m from the anchor. Weighting the position less
in Q trades radius for entry time (position and velocity scales 5 m, 2 m/s and the
integral's 2 m/s^2: radius 0.89 m, entry 1.9 s / 8.0 s from 1 / 5 m/s), without reaching
today's 6 s horizon from 5 m/s. Ending px4-v1.16 rollouts at the set therefore needs a
larger certified set (the cap is first-order and conservative: the sampled check holds to
twice it; a set centred on the slow mode's rest point, as the paper's is, would follow the
overshoot) or keeps T with the ball check as the end-set term in place of h_b.

Assumptions left to others: the estimator tube (PX4 regulates its estimate, whose biased
velocity leaves the true vehicle b / MPC_XY_P off the point: bias_tube), external forces and
model error (A1, DESIGN §3.7's interval tubes), and the integration error of the rollout
(Rollout schedule): the ball bounds the *model's* flow from an exact state.

Why the Lyapunov equation is solved by hand: scipy is not a dependency of the project
(numpy only). The Kronecker form (I (x) A^T + A^T (x) I) vec(P) = -vec(Q) is a dense
n^2 x n^2 linear system, n <= 21 (441 unknowns), which numpy.linalg.solve handles in
milliseconds; it is exact up to rounding, unlike an iteration.

Run ``python -m companion.core.terminal_set --preset px4-v1.16 --samples 2000 [--json]`` to
build the set and validate it against the model; ``python -m
sitl_shim.harness.terminal_set_check`` flies sampled states in the shim.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
from dataclasses import dataclass

import numpy as np
from numba import njit

from companion.core import _model_kernels as mk
from companion.core.params import DEFAULT_PRESET, PRESETS, ModelParams, get_preset

# Central-difference step of the linearisation, in units of each state's scale (_SCALE):
# small enough that the O(h^2) truncation is negligible, large enough against rounding
# (the motor speeds are ~500 rad/s).
FD_STEP = 1e-5
# The Lyapunov weight Q = diag(1 / scale^2): every state's error measured in a typical size
# (position 1 m, velocity 1 m/s, roll/pitch 0.1 rad, body rates 1 rad/s, motors 20 rad/s,
# PX4's integral 1 m/s^2, its filtered velocity 1 m/s), so no unit dominates P.
_SCALE = np.array(
    [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.1, 0.1, 0.1, 1.0, 1.0, 1.0]
    + [20.0] * 4
    + [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
)
# Sampled check of dV/dt (module doc): the decay required, as a share of the linear one.
VDOT_MARGIN = 0.5
# c is this share of the first level where the sampled check fails.
LEVEL_MARGIN = 0.8
# The levels searched: C_MIN_FRACTION .. VDOT_SEARCH_FACTOR times the physical cap.
C_MIN_FRACTION = 1e-6
VDOT_SEARCH_FACTOR = 4.0
SEARCH_LEVELS = 48
SEARCH_DIRECTIONS = 3000
# The model checks: V along a rollout may exceed its start by this share (RK4 at 10 ms on
# a decreasing V is exact to far better; the slack is for rounding at tiny V).
V_RISE_TOL = 1e-6
# ... and the distance from the centre may exceed the travel radius by this share.
RADIUS_TOL = 1e-6

# Indices of the heading-frame error vectors' x, y among the model's state (module doc).
_WORLD_XY = ((0, 1), (3, 4), (16, 17), (19, 20))


def _kept_indices(hold: bool) -> np.ndarray:
    """The model state indices the error keeps (module doc, "Invariances")."""
    if hold:
        idx = [i for i in range(mk.MODEL_DIM) if i != 8]
    else:
        idx = list(range(3, 8)) + list(range(9, 16))
    return np.array(idx, dtype=np.int64)


def _hover_equilibrium(p: np.ndarray) -> np.ndarray:
    """The hover at the origin with yaw 0 (MODEL_DIM,): motors at hover speed, PX4's integral
    0 (no drag at rest, thrust exactly m g) and its filtered velocity 0."""
    x = np.zeros(mk.MODEL_DIM)
    x[mk.S_MOT : mk.S_MOT + 4] = math.sqrt(p[mk.P_HOVER_OMEGA2])
    return x


def _backup_setpoint(hold: bool) -> np.ndarray:
    """The backup's setpoint at anchor 0: a position hold there, or zero velocity."""
    sp = np.zeros(mk.SETPOINT_DIM)
    if hold:
        sp[7] = 1.0
    return sp


@njit(cache=True, inline="always")
def _to_heading(full, s, c):
    """Rotate the world-frame vectors of full (MODEL_DIM,) by Rz(-psi) (s, c: sin, cos psi)."""
    for a, b in ((0, 1), (3, 4), (16, 17), (19, 20)):
        wx = full[a]
        wy = full[b]
        full[a] = c * wx + s * wy
        full[b] = -s * wx + c * wy


@njit(cache=True)
def _heading_error(x, anchor, index, eq, out_full, out):
    """The heading-frame error of x (MODEL_DIM,) about the hover at anchor (3,): world
    vectors rotated by Rz(-psi), the position relative to the anchor; out (len(index),) gets
    the kept entries, out_full (MODEL_DIM,) is scratch."""
    for i in range(mk.MODEL_DIM):
        out_full[i] = x[i] - eq[i]
    for i in range(3):
        out_full[i] = x[i] - anchor[i]
    _to_heading(out_full, math.sin(x[8]), math.cos(x[8]))
    for j in range(index.shape[0]):
        out[j] = out_full[index[j]]


@njit(cache=True)
def _error_rate(e, index, eq, sp, p, x, dx, out):
    """d e / dt (len(index),) of the nonlinear closed loop at heading-frame error e, taken at
    yaw 0 and anchor 0 (equivariance: module doc); x, dx (MODEL_DIM,) scratch."""
    for i in range(mk.MODEL_DIM):
        x[i] = eq[i]
    for j in range(index.shape[0]):
        x[index[j]] += e[j]
    zero = np.zeros(3)
    mk.derivative(x, sp, p, zero, dx)
    # The heading frame turns at psi_dot: d/dt Rz(-psi) w = w' - psi_dot z x w at psi = 0.
    r = dx[8]
    for a, b in ((0, 1), (3, 4), (16, 17), (19, 20)):
        wa = x[a] - eq[a]
        wb = x[b] - eq[b]
        dx[a] += r * wb
        dx[b] -= r * wa
    for j in range(index.shape[0]):
        out[j] = dx[index[j]]


@njit(cache=True)
def _vdot_batch(errors, index, eq, sp, p, pm, qm, out_vdot, out_lin):
    """For each row e of errors: dV/dt = 2 e^T P e' of the nonlinear loop (out_vdot) and the
    linear decay e^T Q e (out_lin)."""
    n = index.shape[0]
    x = np.empty(mk.MODEL_DIM)
    dx = np.empty(mk.MODEL_DIM)
    de = np.empty(n)
    for k in range(errors.shape[0]):
        e = errors[k]
        _error_rate(e, index, eq, sp, p, x, dx, de)
        vd = 0.0
        lin = 0.0
        for i in range(n):
            pe = 0.0
            qe = 0.0
            for j in range(n):
                pe += pm[i, j] * e[j]
                qe += qm[i, j] * e[j]
            vd += 2.0 * de[i] * pe
            lin += e[i] * qe
        out_vdot[k] = vd
        out_lin[k] = lin


def linearise(params: ModelParams) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A (n, n): central differences of the backup closed loop's error rate at the hover;
    with the kept indices, the equilibrium and the backup setpoint."""
    p = params.as_array()
    hold = params.backup == "position_hold"
    index = _kept_indices(hold)
    eq = _hover_equilibrium(p)
    sp = _backup_setpoint(hold)
    n = index.shape[0]
    a = np.empty((n, n))
    x, dx = np.empty(mk.MODEL_DIM), np.empty(mk.MODEL_DIM)
    fp, fm = np.empty(n), np.empty(n)
    for j in range(n):
        h = FD_STEP * _SCALE[index[j]]
        e = np.zeros(n)
        e[j] = h
        _error_rate(e, index, eq, sp, p, x, dx, fp)
        e[j] = -h
        _error_rate(e, index, eq, sp, p, x, dx, fm)
        a[:, j] = (fp - fm) / (2.0 * h)
    return a, index, eq, sp


def solve_lyapunov(a: np.ndarray, q: np.ndarray) -> np.ndarray:
    """P with A^T P + P A = -Q, by the Kronecker form (module doc: no scipy).

    Row-major vec: vec(A^T P) = (A^T (x) I) vec(P), vec(P A) = (I (x) A^T) vec(P).
    """
    n = a.shape[0]
    eye = np.eye(n)
    k = np.kron(a.T, eye) + np.kron(eye, a.T)
    pm = np.linalg.solve(k, -q.reshape(-1)).reshape(n, n)
    return 0.5 * (pm + pm.T)


# Layout of TerminalSet.packed(): header, then the arrays, flat (float64 throughout; the
# indices are small integers, exact in float64).
PK_N = 0  # n, the error's length
PK_LEVEL = 1  # c
PK_RADIUS_FACTOR = 2  # sqrt(lambda_max(G P^-1 G^T)), m per sqrt(V)
PK_HOLD = 3  # 1: centre = anchor; 0: centre = p - Rz(psi) G e (the rest point)
PK_INDEX = 4  # n entries, then MODEL_DIM (eq), n*n (P, row-major), 3*n (G, row-major)


@dataclass(frozen=True, eq=False)
class TerminalSet:
    """{x : V(e(x)) <= level} for a preset's backup closed loop (module doc).

    e(x) is the heading-frame error about the hover at the anchor (``error``); V = e^T P e.
    """

    preset: str
    hold: bool  # the backup holds the anchor (else: zero velocity, centre the rest point)
    index: np.ndarray  # (n,) model state indices of e
    equilibrium: np.ndarray  # (MODEL_DIM,) the hover at the origin, yaw 0
    a_matrix: np.ndarray  # (n, n) the linearisation
    q_matrix: np.ndarray  # (n, n) the Lyapunov weight
    p_matrix: np.ndarray  # (n, n) A^T P + P A = -Q
    pos_map: np.ndarray  # (3, n) G: p - centre = G e (heading frame)
    level: float  # c
    level_cap: float  # the physical cap c_cap
    level_vdot: float  # the first level where the sampled dV/dt check failed (inf: none)
    radius_factor_m: float  # sqrt(lambda_max(G P^-1 G^T))

    @property
    def n(self) -> int:
        return int(self.index.shape[0])

    def error(self, x, anchor_m=None) -> np.ndarray:
        """The heading-frame error e (n,) of a model state x (MODEL_DIM,) about the hover at
        anchor_m (3,; ignored by a zero-velocity backup, whose error has no position)."""
        xs = np.asarray(x, dtype=np.float64).reshape(mk.MODEL_DIM)
        anc = np.zeros(3) if anchor_m is None else np.asarray(anchor_m, float).reshape(3)
        out = np.empty(self.n)
        _heading_error(xs, anc, self.index, self.equilibrium, np.empty(mk.MODEL_DIM), out)
        return out

    def value(self, x, anchor_m=None) -> float:
        """V(e(x)) = e^T P e (dimensionless: e is weighted by Q's scales)."""
        e = self.error(x, anchor_m)
        return float(e @ self.p_matrix @ e)

    def contains(self, x, anchor_m=None) -> bool:
        return self.value(x, anchor_m) <= self.level

    def travel_radius_m(self, v: float) -> float:
        """max |G e| over {e^T P e <= v}: the farthest the vehicle gets from the centre, for
        ever, from a state with V <= v <= level (module doc, (T))."""
        return math.sqrt(max(float(v), 0.0)) * self.radius_factor_m

    def centre_m(self, x, anchor_m=None) -> np.ndarray:
        """The travel ball's centre (3,) world frame: the anchor for a hold, else the rest
        point p - Rz(psi) G e."""
        if self.hold:
            return np.asarray(anchor_m, dtype=np.float64).reshape(3).copy()
        xs = np.asarray(x, dtype=np.float64).reshape(mk.MODEL_DIM)
        d = self.pos_map @ self.error(xs)
        s, c = math.sin(xs[8]), math.cos(xs[8])
        return xs[0:3] - np.array([c * d[0] - s * d[1], s * d[0] + c * d[1], d[2]])

    def packed(self) -> np.ndarray:
        """The set as one float64 array for numba kernels (layout PK_*; ``packed_value``)."""
        n = self.n
        head = np.array([n, self.level, self.radius_factor_m, 1.0 if self.hold else 0.0])
        return np.concatenate(
            [
                head,
                self.index.astype(np.float64),
                self.equilibrium,
                self.p_matrix.reshape(-1),
                self.pos_map.reshape(-1),
            ]
        )


@njit(cache=True)
def packed_value(x, anchor, pk, centre_out):
    """V(e(x)) from a packed set (TerminalSet.packed), and the travel ball's centre into
    centre_out (3,); allocation-free but for two small scratch arrays. For the rollout kernel:
    a sample is in the set iff the value <= pk[PK_LEVEL], and its future stays within
    sqrt(value) * pk[PK_RADIUS_FACTOR] of centre_out."""
    n = int(pk[PK_N])
    o_eq = PK_INDEX + n
    o_p = o_eq + mk.MODEL_DIM
    o_g = o_p + n * n
    full = np.empty(mk.MODEL_DIM)
    e = np.empty(n)
    for i in range(mk.MODEL_DIM):
        full[i] = x[i] - pk[o_eq + i]
    for i in range(3):
        full[i] = x[i] - anchor[i]
    s = math.sin(x[8])
    c = math.cos(x[8])
    _to_heading(full, s, c)
    for j in range(n):
        e[j] = full[int(pk[PK_INDEX + j])]
    v = 0.0
    for i in range(n):
        pe = 0.0
        for j in range(n):
            pe += pk[o_p + i * n + j] * e[j]
        v += e[i] * pe
    if pk[PK_HOLD] > 0.5:
        for i in range(3):
            centre_out[i] = anchor[i]
    else:
        d0 = 0.0
        d1 = 0.0
        d2 = 0.0
        for j in range(n):
            d0 += pk[o_g + j] * e[j]
            d1 += pk[o_g + n + j] * e[j]
            d2 += pk[o_g + 2 * n + j] * e[j]
        centre_out[0] = x[0] - (c * d0 - s * d1)
        centre_out[1] = x[1] - (s * d0 + c * d1)
        centre_out[2] = x[2] - d2
    return v


def _limit_functionals(params: ModelParams, index, eq, sp):
    """The loop's limits as (l (n,), slack_lo, slack_hi) of linear functionals of e, to first
    order (module doc, "c_cap"): gradients by central differences."""
    p = params.as_array()
    n = index.shape[0]
    g = p[mk.P_GRAVITY]
    tilt = p[mk.P_MAX_TILT]

    def quantities(e):
        x = eq.copy()
        x[index] += e
        v = np.array(mk._voltages(x, sp, p))
        out = [v[0], v[1], v[2], v[3], x[6], x[7]]
        if p[mk.P_LOOP] > 0.5:
            # PX4's velocity PID at the hold (deviation 12): a = P e_v + I - D w_c (v - v_f).
            wc = p[mk.P_VELD_WC]
            vsp = [-p[mk.P_XY_P] * x[0], -p[mk.P_XY_P] * x[1], -p[mk.P_Z_P] * x[2]]
            if sp[7] < 0.5:
                vsp = [0.0, 0.0, 0.0]
            ax = p[mk.P_XY_VP] * (vsp[0] - x[3]) + x[16] - p[mk.P_XY_VD] * wc * (x[3] - x[19])
            ay = p[mk.P_XY_VP] * (vsp[1] - x[4]) + x[17] - p[mk.P_XY_VD] * wc * (x[4] - x[20])
            az = p[mk.P_Z_VP] * (vsp[2] - x[5]) + x[18] - p[mk.P_Z_VD] * wc * (x[5] - x[21])
            out += [ax, ay, p[mk.P_MASS] * (g + az)]
        else:
            out += [-x[3], -x[4]]  # the cascade's velocity error at zero command
        return np.array(out)

    q0 = quantities(np.zeros(n))
    grads = np.empty((q0.shape[0], n))
    for j in range(n):
        h = FD_STEP * _SCALE[index[j]]
        e = np.zeros(n)
        e[j] = h
        qp = quantities(e)
        e[j] = -h
        qm = quantities(e)
        grads[:, j] = (qp - qm) / (2.0 * h)
    lo = [p[mk.P_VMIN]] * 4 + [-tilt, -tilt]
    hi = [p[mk.P_VMAX]] * 4 + [tilt, tilt]
    if p[mk.P_LOOP] > 0.5:
        a_max = g * p[mk.P_TAN_TILT] / math.sqrt(2.0)
        lo += [-a_max, -a_max, p[mk.P_THR_MIN] * p[mk.P_T_MAX]]
        hi += [a_max, a_max, p[mk.P_T_MAX]]
    else:
        e_max = tilt / p[mk.P_K_V] / math.sqrt(2.0)
        lo += [-e_max, -e_max]
        hi += [e_max, e_max]
    return grads, q0 - np.array(lo), np.array(hi) - q0


def _level_cap(params, index, eq, sp, p_inv) -> float:
    grads, slack_lo, slack_hi = _limit_functionals(params, index, eq, sp)
    cap = math.inf
    for l_row, s_lo, s_hi in zip(grads, slack_lo, slack_hi, strict=True):
        w = float(l_row @ p_inv @ l_row)
        if w > 0.0:
            cap = min(cap, min(s_lo, s_hi) ** 2 / w)
    return cap


def _unit_directions(n: int, count: int, rng: np.random.Generator) -> np.ndarray:
    u = rng.standard_normal((count, n))
    return u / np.linalg.norm(u, axis=1, keepdims=True)


def sample_errors(ts: TerminalSet, levels, rng: np.random.Generator) -> np.ndarray:
    """Errors e with e^T P e = levels[k], uniform in direction (whitened): e = sqrt(v) L^-T u
    for P = L L^T."""
    levels = np.asarray(levels, dtype=np.float64).reshape(-1)
    chol = np.linalg.cholesky(ts.p_matrix)
    u = _unit_directions(ts.n, levels.shape[0], rng)
    return np.sqrt(levels)[:, None] * np.linalg.solve(chol.T, u.T).T


def _first_failing_level(a_set, p_params, sp, levels, directions, chol) -> float:
    """The lowest of levels at which a sampled e has dV/dt > -VDOT_MARGIN e^T Q e."""
    p = p_params
    base = np.linalg.solve(chol.T, directions.T).T  # e^T P e = 1
    vd = np.empty(base.shape[0])
    lin = np.empty(base.shape[0])
    for v in levels:
        errors = math.sqrt(v) * base
        _vdot_batch(
            errors, a_set.index, a_set.equilibrium, sp, p, a_set.p_matrix, a_set.q_matrix, vd, lin
        )
        if np.any(~np.isfinite(vd)) or np.any(vd > -VDOT_MARGIN * lin):
            return float(v)
    return math.inf


def vdot_ratio(
    ts: TerminalSet, params: ModelParams, level: float, directions: int = 2000, seed: int = 5
) -> float:
    """max over sampled e with V(e) = level of dV/dt / (e^T Q e) for the nonlinear loop; the
    sampled check (module doc) passes there iff it is <= -VDOT_MARGIN (the linearisation
    alone gives -1)."""
    rng = np.random.default_rng(seed)
    errors = sample_errors(ts, np.full(directions, float(level)), rng)
    vd = np.empty(directions)
    lin = np.empty(directions)
    sp = _backup_setpoint(ts.hold)
    _vdot_batch(
        errors, ts.index, ts.equilibrium, sp, params.as_array(), ts.p_matrix, ts.q_matrix, vd, lin
    )
    return float(np.max(vd / lin))


def build(params: ModelParams, directions: int = SEARCH_DIRECTIONS, seed: int = 0) -> TerminalSet:
    """Linearise, solve the Lyapunov equation, cap by the limits, search c (module doc)."""
    a, index, eq, sp = linearise(params)
    eig = np.linalg.eigvals(a)
    if not np.all(eig.real < 0.0):
        raise ValueError(
            f"preset {params.name}: the backup's linearisation is not Hurwitz "
            f"(max Re eig = {eig.real.max():.3g})"
        )
    hold = params.backup == "position_hold"
    q = np.diag(1.0 / _SCALE[index] ** 2)
    pm = solve_lyapunov(a, q)
    p_inv = np.linalg.inv(pm)
    n = index.shape[0]
    if hold:
        g_map = np.zeros((3, n))
        for r in range(3):
            g_map[r, r] = 1.0  # positions are the first three kept entries
    else:
        c_v = np.zeros((3, n))
        for r in range(3):
            c_v[r, r] = 1.0  # velocities are the first three kept entries
        g_map = c_v @ np.linalg.inv(a)
    radius_factor = math.sqrt(float(np.linalg.eigvalsh(g_map @ p_inv @ g_map.T).max()))
    cap = float(_level_cap(params, index, eq, sp, p_inv))
    draft = TerminalSet(
        params.name, hold, index, eq, a, q, pm, g_map, cap, cap, math.inf, radius_factor
    )
    rng = np.random.default_rng(seed)
    levels = np.geomspace(C_MIN_FRACTION * cap, VDOT_SEARCH_FACTOR * cap, SEARCH_LEVELS)
    chol = np.linalg.cholesky(pm)
    p_vec = params.as_array()
    c_vdot = _first_failing_level(
        draft, p_vec, sp, levels, _unit_directions(n, directions, rng), chol
    )
    level = float(min(cap, LEVEL_MARGIN * c_vdot))
    return TerminalSet(
        params.name, hold, index, eq, a, q, pm, g_map, level, cap, c_vdot, radius_factor
    )


@functools.lru_cache(maxsize=8)
def for_preset(name: str) -> TerminalSet:
    """The terminal set of a named preset (built once per process)."""
    return build(get_preset(name))


# ----------------------------------------------------------------------------- validation


def state_from_error(ts: TerminalSet, e, anchor_m, yaw_rad: float) -> np.ndarray:
    """The model state (MODEL_DIM,) with heading-frame error e about the hover at anchor_m
    and yaw yaw_rad (the inverse of ``TerminalSet.error``; for a zero-velocity backup the
    position is anchor_m itself)."""
    full = np.zeros(mk.MODEL_DIM)
    full[ts.index] = e
    s, c = math.sin(yaw_rad), math.cos(yaw_rad)
    for a, b in _WORLD_XY:
        wx, wy = full[a], full[b]
        full[a] = c * wx - s * wy
        full[b] = s * wx + c * wy
    x = ts.equilibrium + full
    x[0:3] += np.asarray(anchor_m, dtype=np.float64).reshape(3)
    x[8] = yaw_rad
    return x


def sample_states(ts: TerminalSet, count: int, rng: np.random.Generator, boundary_share=0.25):
    """count states in the set: boundary_share of them on its boundary V = c, the rest with
    V uniform in (0, c]; random direction (whitened), yaw and anchor. Returns (states
    (count, MODEL_DIM), anchors (count, 3), V (count,))."""
    n_edge = int(round(boundary_share * count))
    v = np.concatenate(
        [np.full(n_edge, ts.level), ts.level * rng.uniform(0.0, 1.0, count - n_edge)]
    )
    v = np.maximum(v, 1e-12 * ts.level)
    errors = sample_errors(ts, v, rng)
    anchors = rng.uniform(-50.0, 50.0, (count, 3))
    yaws = rng.uniform(-math.pi, math.pi, count)
    states = np.array([state_from_error(ts, errors[k], anchors[k], yaws[k]) for k in range(count)])
    return states, anchors, v


@njit(cache=True)
def _values_along(traj, anchor, pk, out_v, out_dist):
    """V of every row of traj and its distance from the travel ball's centre at row 0."""
    centre = np.empty(3)
    scratch = np.empty(3)
    out_v[0] = packed_value(traj[0], anchor, pk, centre)
    for k in range(traj.shape[0]):
        if k > 0:
            out_v[k] = packed_value(traj[k], anchor, pk, scratch)
        d = 0.0
        for i in range(3):
            d += (traj[k, i] - centre[i]) ** 2
        out_dist[k] = math.sqrt(d)


@dataclass(frozen=True)
class ModelCheck:
    """validate_model's result: worst ratios over all samples and steps."""

    samples: int
    horizon_s: float
    worst_v_ratio: float  # max over k >= 1 of V(x_k) / V(x_0)
    worst_step_rise: float  # max over k of (V(x_{k+1}) - V(x_k)) / V(x_0)
    worst_distance_ratio: float  # max over k of |p_k - centre| / travel_radius(V(x_0))
    v_failures: int  # samples with V above V(x_0) (1 + V_RISE_TOL)
    radius_failures: int  # samples outside the travel ball (1 + RADIUS_TOL)
    non_finite: int


def validate_model(
    ts: TerminalSet,
    params: ModelParams,
    samples: int = 2000,
    seed: int = 1,
    horizon_s: float | None = None,
    dt_s: float = 0.01,
) -> ModelCheck:
    """Roll the nonlinear model's backup from states sampled in the set (``sample_states``)
    and check V never rises above its start and the position stays in the travel ball."""
    rng = np.random.default_rng(seed)
    states, anchors, v0 = sample_states(ts, samples, rng)
    p = params.as_array()
    horizon = params.recommended_horizon_s if horizon_s is None else float(horizon_s)
    n_steps = int(round(horizon / dt_s))
    traj = np.empty((n_steps + 1, mk.MODEL_DIM))
    zero4 = np.zeros(4)
    pk = ts.packed()
    vs = np.empty(n_steps + 1)
    dist = np.empty(n_steps + 1)
    worst_v = worst_d = 0.0
    worst_rise = -math.inf
    v_fail = r_fail = bad = 0
    for k in range(samples):
        anchor = np.array([anchors[k, 0], anchors[k, 1], anchors[k, 2], 1.0])
        # A hold under way at the anchor (anchor[3] = 1): the whole rollout is the backup.
        mk.rollout(states[k], zero4, 0, zero4, 0, anchor, p, dt_s, n_steps, traj, mk.UNIFORM, dt_s)
        if not np.all(np.isfinite(traj)):
            bad += 1
            continue
        _values_along(traj, anchor, pk, vs, dist)
        radius = ts.travel_radius_m(vs[0])
        ratio_v = float(vs[1:].max() / vs[0])
        rise = float(np.max(np.diff(vs)) / vs[0])
        ratio_d = float(dist.max() / radius)
        worst_v = max(worst_v, ratio_v)
        worst_rise = max(worst_rise, rise)
        worst_d = max(worst_d, ratio_d)
        v_fail += ratio_v > 1.0 + V_RISE_TOL
        r_fail += ratio_d > 1.0 + RADIUS_TOL
    return ModelCheck(samples, horizon, worst_v, worst_rise, worst_d, v_fail, r_fail, bad)


def summary(ts: TerminalSet) -> dict:
    eig = np.linalg.eigvals(ts.a_matrix)
    residual = ts.a_matrix.T @ ts.p_matrix + ts.p_matrix @ ts.a_matrix + ts.q_matrix
    return {
        "preset": ts.preset,
        "backup": "position_hold" if ts.hold else "zero_velocity",
        "error_dim": ts.n,
        "slowest_pole_per_s": float(eig.real.max()),
        "lyapunov_residual": float(np.abs(residual).max() / np.abs(ts.q_matrix).max()),
        "level": ts.level,
        "level_cap": ts.level_cap,
        "level_vdot": ts.level_vdot,
        "travel_radius_at_level_m": ts.travel_radius_m(ts.level),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m companion.core.terminal_set", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--preset", default=DEFAULT_PRESET, choices=sorted(PRESETS))
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--horizon-s", type=float, default=None, help="default: the preset's")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    params = get_preset(args.preset)
    ts = build(params)
    out = summary(ts)
    check = validate_model(
        ts, params, samples=args.samples, seed=args.seed, horizon_s=args.horizon_s
    )
    out["model_check"] = check.__dict__
    if args.json:
        print(json.dumps(out))
    else:
        for key, value in out.items():
            if key != "model_check":
                print(f"{key:28s} {value}")
        for key, value in check.__dict__.items():
            print(f"  model {key:22s} {value}")
    ok = check.v_failures == 0 and check.radius_failures == 0 and check.non_finite == 0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
