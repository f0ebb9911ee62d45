"""How far PX4's velocity-estimate bias moves the true vehicle from a plan: the bias tube (pure).

PX4 regulates its estimate. Its velocity estimate is v + b (b the bias, |b| <= beta, taken
constant over the horizon; see "A varying bias" below); its position estimate is GPS-anchored, so it
follows the true position (the change of that error is the tube's rho, not this). The filter
plans in the estimate: its x0 velocity is v + b. In true coordinates the same loop is the
model with

* velocity-controlled, command v_sp: a_sp = K_v (v_sp - (v + b)) + ..., the model flying
  v_sp - b: the vehicle drifts by -b t from the plan (plus the drag the plan charges to the
  estimated speed instead of the true one, which the velocity P answers);
* under a position hold of p_h: v_sp = K_p (p_h - p) - b, the model holding p_h - b / K_p:
  the estimate settles b / K_p short of the point (K_p = MPC_XY_P = 0.95 1/s: 1.05 m for
  1 m/s), through the loop's own transient. The point itself is where the estimate is when
  the hold begins, so it carries the drift of the velocity-controlled steps before it.

So the true trajectory, in the estimate's frame, is the model's rollout from x0 with the
velocity (and the derivative filter) less b, the command less b, and the hold's point less
b / K_p (vertically K_p = MPC_Z_P). The deviation from the plan is linear in a small b:
dp(t) = Phi_pb(t) b. The bias is bounded apart horizontally and vertically, |b_h| <= beta_h
and |b_v| <= beta_v (PX4 SIH: 1.0 and 0.6 m/s at p99.9), so the deviation is bounded apart
too, by the blocks of Phi (h: the two horizontal axes, v: the vertical one):

    |dp_h| <= ||Phi_hh||_2 beta_h + ||Phi_hv|| beta_v = r_h,
    |dp_v| <= ||Phi_vh|| beta_h + |Phi_vv| beta_v = r_v,

a z-aligned cylinder around the plan's sample (``bias_radii``; the filter's distance to it
is ``_index_kernels.nearest_to_cylinder``). A sphere of the larger radius would make every
floor and ceiling as binding as a wall: 1.3 m where 0.7 m is the vertical figure.
:func:`velocity_bias_blocks` computes the four block norms, by central differences of the
model's own rollout (``_model_kernels.rollout``, every lag the model has), as two tables (m
per m/s of bias), each the running peak (a sample never gets less room than an earlier one
had) and the envelope over steady flight at 0, 2.5 and 5 m/s, kept or braked:

* g_vel(t_k): velocity-controlled up to sample k (~t_k; the drag term adds a few per cent);
* g_hold(t_k): the hold begun after s velocity-controlled steps, the envelope over every
  switch s the filter's plans use (0 .. latency + commit steps). s = 0 covers a hold that
  is already under way (its point fixed, the estimate somewhere up to b / K_p from it).

For the px4-v1.16 preset the horizontal block of g_hold peaks at ~1.3 m per m/s (the 1.05 m
offset, the 0.21 s of drift before the hold, the transient), the vertical one at ~1.2
(MPC_Z_P = 1), the cross terms at a few cm; 0 under a model without a hold or with
beta = 0. The test (tests/core/test_bias_tube.py) checks both against the nonlinear rollout
with biases of 0.3 and 1 m/s in every direction.

A varying bias: in the PX4 SIH recordings b decorrelates in 3-5 s, within px4-v1.16's 6 s
horizon (a bias predicted from the last 0.5 s, mean velocity estimate less the position
estimate's slope, is off by 0.43 m/s p99.9 at once but 0.9 m/s 2 s on). The loop is linear in
b, so a bias that varies within |b| <= beta moves the vehicle by at most beta x the total
variation of the response Phi to a bias step; where Phi does not turn back, that is its peak,
the constant bias's bound. px4-v1.16's hold answers monotonically (1.04 m per m/s with the
hold under way, 1.24 after the commit hold; the test checks the total variation).
"""

from __future__ import annotations

import numpy as np

from companion.core import _model_kernels as mk
from companion.core.integral_tube import cached_tables, steady_operating_points

__all__ = ["BLOCKS", "bias_radii", "biased_rollout", "velocity_bias_blocks"]

BLOCKS = ("hh", "hv", "vh", "vv")
"""The columns of a block table: ||Phi_hh||_2, ||Phi_hv||, ||Phi_vh||, |Phi_vv| (m per m/s)."""

# Central-difference step (m/s): small enough that no limit is touched, large enough that
# rounding stays far below 1e-6 m per m/s.
_DELTA_MPS = 1e-3


def velocity_bias_blocks(
    params, dt_s: float, n_steps: int, max_velocity_steps: int
) -> tuple[np.ndarray, np.ndarray]:
    """(g_vel, g_hold), each (n_steps + 1, 4) with the columns :data:`BLOCKS`: the peak
    deviation (m) of the true vehicle from the plan per m/s of velocity-estimate bias at each
    rollout sample, by block, while still velocity-controlled and once the hold has begun
    (see the module docstring). ``max_velocity_steps``: the most velocity-controlled steps
    before a hold begins (latency + commit steps). Without a hold backup g_hold = g_vel."""
    g_vel, g_hold = cached_tables(_sensitivity, params, dt_s, n_steps, max_velocity_steps)
    return g_vel.copy(), g_hold.copy()


def bias_radii(blocks, beta_h_mps: float, beta_v_mps: float) -> tuple[np.ndarray, np.ndarray]:
    """(r_h, r_v), m per sample: the horizontal radius and vertical half-height of the
    cylinder that holds the true vehicle's deviation for |b_h| <= beta_h_mps and
    |b_v| <= beta_v_mps, from a block table of :func:`velocity_bias_blocks`."""
    g = np.asarray(blocks, dtype=float)
    r_h = g[:, 0] * beta_h_mps + g[:, 1] * beta_v_mps
    r_v = g[:, 2] * beta_h_mps + g[:, 3] * beta_v_mps
    return r_h, r_v


def biased_rollout(p, x0, cmd, steps_vel, n_steps, dt_s, bias_mps, out):
    """The true trajectory (in the estimate's frame) of a plan ``cmd`` for steps_vel steps,
    then the hold (p[P_BACKUP_HOLD] = 1; else cmd throughout), when PX4's velocity estimate
    is off by bias_mps (3,): the model from x0 with velocity and derivative filter less the
    bias, the command less it, the hold's point less bias / K_p. out: (n_steps + 1, MODEL_DIM)."""
    b = np.asarray(bias_mps, dtype=float)
    x = np.array(x0, dtype=float)
    x[mk.S_VEL : mk.S_VEL + 3] -= b
    x[mk.S_VF : mk.S_VF + 3] -= b
    c = np.array(cmd, dtype=float)
    c[0:3] -= b
    hold = p[mk.P_BACKUP_HOLD] > 0.5
    s = min(steps_vel, n_steps) if hold else n_steps
    off = np.zeros(4)
    mk.rollout(x, c, s, c, 0, off, p, dt_s, 0, out, mk.UNIFORM, dt_s)
    if s == n_steps:
        return
    anchor = np.zeros(4)
    anchor[0:3] = out[s, 0:3] - b / np.array([p[mk.P_XY_P], p[mk.P_XY_P], p[mk.P_Z_P]])
    anchor[3] = 1.0
    mk.rollout(out[s].copy(), c, n_steps - s, c, 0, anchor, p, dt_s, 0, out[s:], mk.UNIFORM, dt_s)


def _deviation_blocks(p, x0, cmd, steps_vel, n, dt_s, plus, minus):
    """The block norms of Phi_pb(t_k) per sample k, (n + 1, 4) in :data:`BLOCKS` order
    (central differences, one column per axis)."""
    phi = np.zeros((n + 1, 3, 3))
    for j in range(3):
        e = np.zeros(3)
        e[j] = _DELTA_MPS
        biased_rollout(p, x0, cmd, steps_vel, n, dt_s, e, plus)
        biased_rollout(p, x0, cmd, steps_vel, n, dt_s, -e, minus)
        phi[:, :, j] = (plus[:, 0:3] - minus[:, 0:3]) / (2.0 * _DELTA_MPS)
    out = np.empty((n + 1, 4))
    out[:, 0] = np.linalg.norm(phi[:, 0:2, 0:2], ord=2, axis=(1, 2))
    out[:, 1] = np.linalg.norm(phi[:, 0:2, 2], axis=1)
    out[:, 2] = np.linalg.norm(phi[:, 2, 0:2], axis=1)
    out[:, 3] = np.abs(phi[:, 2, 2])
    return out


def _sensitivity(p: np.ndarray, dt_s: float, n: int, max_velocity_steps: int):
    g_vel = np.zeros((n + 1, 4))
    g_hold = np.zeros((n + 1, 4))
    hold = p[mk.P_BACKUP_HOLD] > 0.5
    plus = np.zeros((n + 1, mk.MODEL_DIM))
    minus = np.zeros((n + 1, mk.MODEL_DIM))
    for x0, cmd in steady_operating_points(p):
        dev = _deviation_blocks(p, x0, cmd, n, n, dt_s, plus, minus)
        np.maximum(g_vel, np.maximum.accumulate(dev, axis=0), out=g_vel)
        if not hold:
            continue
        for s in range(min(max_velocity_steps, n) + 1):
            dev = _deviation_blocks(p, x0, cmd, s, n, dt_s, plus, minus)
            np.maximum(g_hold, np.maximum.accumulate(dev, axis=0), out=g_hold)
    if not hold:
        g_hold[:] = g_vel
    return g_vel, g_hold
