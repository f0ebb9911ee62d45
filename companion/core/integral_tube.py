"""How far an error in PX4's velocity integral moves the vehicle: the integral tube (pure).

The filter starts every rollout from PX4's velocity integral I (the observed one, or the
steady prior drag/mass x v), known only to a half-width ``b`` (m/s^2, per axis). The rollout
is linear in a small initial-integral error near hover: PX4's loop is a velocity PID
(a_sp = P e + I - D dv_f/dt, dI/dt = K_i e) flying the attitude and motor loops, and under
the position-hold backup a position P in front of it (v_sp = K_p (p_hold - p)). An error
dI in I is an acceleration the loop has not asked for; the velocity P answers it at once,
the integral then winds it out, and the position moves by

    dp(t) = Phi_pI(t) dI,    |dp(t)| <= b * sum_j |Phi_pI[:, j](t)|

(``dI`` in the box of half-width ``b``: the triangle inequality over the three axes).
:func:`integral_sensitivity_m_per_mps2` computes g(t_k) = max over s <= t_k of
sum_j |Phi_pI[:, j](s)| (m per m/s^2: the peak up to t_k, so a sample never gets less room
than an earlier one had) once per filter, by central differences of the model's own rollout
(``_model_kernels.rollout``, the kernel the filter plans with): the linearised PX4 loop
with every lag the model has (derivative low-pass, attitude and motor loops), linearised
about hover and about steady flight at 2.5 and 5 m/s (kept, or braked by the plan), and the
envelope taken. Under the hold the switch time matters (the hold point is where the hold begins,
itself moved by dI), so g is the envelope over every switch step the filter's plans use
(0 .. latency + commit steps). A loop without an integral state (the paper's cascade) gives
g = 0.

For the px4-v1.16 preset (dt 0.01 s, 6 s horizon) the hold's response peaks near 2 s at
~0.38 m per m/s^2 per horizontal axis; velocity-controlled it would keep growing (the
integral winds the error out at K_i / (P + drag) ~ 0.14 1/s), which only the backup's
first (latency + commit) steps are.

The test (tests/core/test_integral_tube.py) checks g against the nonlinear rollout from
hover and from forward flight with perturbed initial integrals of 0.1 .. 2 m/s^2.
"""

from __future__ import annotations

import math

import numpy as np

from companion.core import _model_kernels as mk

__all__ = [
    "anti_windup_bound_mps2",
    "anti_windup_bounds_mps2",
    "cached_tables",
    "integral_sensitivity_m_per_mps2",
    "integral_sensitivity_per_axis",
    "steady_operating_points",
]

# Central-difference step (m/s^2): small enough that no limit (tilt, thrust) is touched from
# hover, large enough that float64 rounding stays below 1e-9 m per m/s^2.
_DELTA_MPS2 = 1e-3


def anti_windup_bound_mps2(params) -> float:
    """The half-width that always contains PX4's integral (the filter's fallback when the
    stream says nothing): horizontally the tilt limit's acceleration g tan(tilt_max) (PX4's
    tracking anti-windup keeps the integral where the tilt can fly it), vertically g (PX4
    clamps I_z to +-g). The larger of the two, for the one scalar half-width the filter
    carries."""
    g = float(params.gravity_mps2)
    return max(g * math.tan(float(params.gains.max_tilt_rad)), g)


def anti_windup_bounds_mps2(params) -> tuple[float, float]:
    """(horizontal, vertical) half-widths that always contain PX4's integral: g tan(tilt
    max) (the tracking anti-windup) and g (PX4's clamp of I_z)."""
    g = float(params.gravity_mps2)
    return g * math.tan(float(params.gains.max_tilt_rad)), g


def integral_sensitivity_m_per_mps2(
    params, dt_s: float, n_steps: int, max_velocity_steps: int
) -> np.ndarray:
    """g (n_steps + 1,): the peak position deviation (m) per m/s^2 of initial-integral
    half-width at each rollout sample, over every plan the filter rolls out (see the
    module docstring). ``max_velocity_steps``: the most velocity-controlled steps before a
    position-hold backup begins (latency + commit steps); ignored for a zero-velocity
    backup (every step velocity-controlled)."""
    return _cached(params, dt_s, n_steps, max_velocity_steps)[0].copy()


def integral_sensitivity_per_axis(
    params, dt_s: float, n_steps: int, max_velocity_steps: int
) -> tuple[np.ndarray, np.ndarray]:
    """(g_xy, g_z), each (n_steps + 1,): the peak position deviation (m) per m/s^2 of
    horizontal (per horizontal axis, both summed) and of vertical initial-integral
    half-width, so that |dp(t_k)| <= b_xy g_xy(t_k) + b_z g_z(t_k) for dI in the box
    [-b_xy, b_xy]^2 x [-b_z, b_z]: the triangle inequality over the columns of Phi_pI,
    |Phi dI| <= sum_j |dI_j| |Phi[:, j]|, each group's peak taken on its own (>= the peak of
    the sum). Per column rather than Euclidean (|Phi dI| <= ||Phi||_2 |dI|_2) because the
    half-widths differ by axis: the Euclidean bound would charge the vertical one to every
    direction the horizontal columns move."""
    _, g_xy, g_z = _cached(params, dt_s, n_steps, max_velocity_steps)
    return g_xy.copy(), g_z.copy()


def _cached(params, dt_s, n_steps, max_velocity_steps):
    return cached_tables(_sensitivity, params, dt_s, n_steps, max_velocity_steps)


def cached_tables(compute, params, dt_s: float, n_steps: int, max_velocity_steps: int):
    """compute(p, dt_s, n_steps, max_velocity_steps) -> tuple of arrays, computed once per
    (function, parameters, grid) and returned read-only (filters are built per flight and
    per test; the tables take ~1 s). Shared with ``bias_tube``."""
    p = params.as_array()
    key = (compute, p.tobytes(), float(dt_s), int(n_steps), int(max_velocity_steps))
    if key not in _CACHE:
        out = compute(p, float(dt_s), int(n_steps), int(max_velocity_steps))
        for a in out:
            a.setflags(write=False)
        _CACHE[key] = out
    return _CACHE[key]


_CACHE: dict[tuple, tuple[np.ndarray, ...]] = {}
# Operating points the envelope is taken over: steady level flight at these speeds (m/s)
# along x, commanded to keep it or to stop. Linearised at hover alone, a 5 m/s plan moves up
# to 1.6x further per m/s^2 in its first half second (the braking tilts harder, and thrust
# along a tilted body turns an integral error into more horizontal acceleration).
_SPEEDS_MPS = (0.0, 2.5, 5.0)


def steady_operating_points(p: np.ndarray):
    """(x0, cmd) pairs the tubes' envelopes are taken over: steady level flight along x at
    each of _SPEEDS_MPS (integral carrying the drag, derivative filter at the speed),
    commanded to keep it or to stop. Shared with ``bias_tube``."""
    drag_per_mass = p[mk.P_DRAG] * p[mk.P_INV_MASS]
    for speed in _SPEEDS_MPS:
        x0 = np.zeros(mk.MODEL_DIM)
        x0[mk.S_MOT : mk.S_MOT + 4] = mk.hover_motor_speed(p, 1.0)
        x0[mk.S_VEL] = speed
        x0[mk.S_INT] = drag_per_mass * speed  # the steady integral carries the drag
        x0[mk.S_VF] = speed
        for cmd_speed in sorted({0.0, speed}):
            yield x0, np.array([cmd_speed, 0.0, 0.0, 0.0])


def _sensitivity(p: np.ndarray, dt_s: float, n: int, max_velocity_steps: int):
    """(g, g_xy, g_z): the envelopes of the column-norm sum, of its horizontal columns and
    of its vertical one."""
    g = np.zeros(n + 1)
    g_xy = np.zeros(n + 1)
    g_z = np.zeros(n + 1)
    if p[mk.P_LOOP] < 0.5:
        return g, g_xy, g_z  # no integral in the model: its error moves nothing
    hold = p[mk.P_BACKUP_HOLD] > 0.5
    switches = range(min(max_velocity_steps, n) + 1) if hold else (n,)
    anchor = np.zeros(4)
    plus = np.zeros((n + 1, mk.MODEL_DIM))
    minus = np.zeros((n + 1, mk.MODEL_DIM))
    for x0, cmd in steady_operating_points(p):
        for s in switches:
            cols = []
            for j in range(3):
                xp = x0.copy()
                xm = x0.copy()
                xp[mk.S_INT + j] += _DELTA_MPS2
                xm[mk.S_INT + j] -= _DELTA_MPS2
                mk.rollout(xp, cmd, s, cmd, 0, anchor, p, dt_s, n - s, plus, mk.UNIFORM, dt_s)
                mk.rollout(xm, cmd, s, cmd, 0, anchor, p, dt_s, n - s, minus, mk.UNIFORM, dt_s)
                dp = (plus[:, 0:3] - minus[:, 0:3]) / (2.0 * _DELTA_MPS2)
                cols.append(np.sqrt(np.sum(dp * dp, axis=1)))
            np.maximum(g, np.maximum.accumulate(cols[0] + cols[1] + cols[2]), out=g)
            np.maximum(g_xy, np.maximum.accumulate(cols[0] + cols[1]), out=g_xy)
            np.maximum(g_z, np.maximum.accumulate(cols[2]), out=g_z)
    return g, g_xy, g_z
