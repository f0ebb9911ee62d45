"""The terminal set's travel ball against the shim's true closed loop (issue 9, item 3).

    python -m sitl_shim.harness.terminal_set_check [--pairing px4-v1.16] [--samples 200]
        [--seed 2] [--json]

``companion.core.terminal_set`` certifies, for the prediction model, that a state with
V(e) = v0 <= c never leaves the ball of radius travel_radius_m(v0) around the centre (the
anchor of a position hold; the rest point of the zero-velocity backup). This flies states
sampled in the set (a quarter on its boundary) in the shim's matching pairing with an exact
estimate, under the backup (a position-only setpoint at the anchor for px4-v1.16, zero
velocity for paper), and measures the true distance from the centre against that radius.

How a model state becomes a shim state (frames as ``crosscheck``: core (x, y, z) = (n, -e,
-d), Euler (phi, -theta, -psi), body rates (p, -q, -r)): position, velocity, attitude and
rates map directly; the motor speeds keep their deviation from hover (each airframe's own
hover speed: the shim's is 1.4 kg, the model's 1.5 kg); PX4's velocity integral keeps its
deviation from each loop's hover integral (the model's is 0; the shim's carries the
mismatch between MPC_THR_HOVER and the true hover thrust), and PX4's filtered derivative is
the model's w_c (v - v_f). Errors are relative to each side's equilibrium: the set is a
statement about the error, and an integral offset at hover is model error (A1), not part
of it. The shim runs as ``Simulation`` does: physics and the attitude loop at 1 kHz
(voltages held over each step), PX4's position controller at 250 Hz on the truth.

Harness code: it imports both ``sitl_shim`` and ``companion`` on purpose.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass

import numpy as np

from companion.core import _model_kernels as mk
from companion.core import terminal_set as tset
from companion.core.params import get_preset
from sitl_shim import px4_position_control as ppc
from sitl_shim.autopilot import ParamStore, TrajectorySetpoint
from sitl_shim.control import VelocityController, thrust_voltage_v
from sitl_shim.harness.crosscheck import core_to_shim_state
from sitl_shim.pairings import pairing
from sitl_shim.physics import QuadrotorPhysics

PHYSICS_DT_S = 0.001
AUTOPILOT_EVERY = 4  # 250 Hz
_FLIP3 = np.array([1.0, -1.0, -1.0])


def _shim_hover_integral_ned(store: ParamStore, airframe) -> np.ndarray:
    """PX4's vertical integral at a level hover in the shim: the acceleration demand a_z that
    makes the collective thrust 4 SIH_T_MAX MPC_THR_HOVER (1 - a_z / g) (NED, px4 module
    step 3) equal the weight."""
    thrust_hover_n = 4.0 * store["SIH_T_MAX"] * store["MPC_THR_HOVER"]
    weight_n = airframe.mass_kg * airframe.gravity_mps2
    return np.array([0.0, 0.0, ppc.GRAVITY_MPS2 * (1.0 - weight_n / thrust_hover_n)])


@dataclass(frozen=True)
class ShimCheck:
    pairing: str
    samples: int
    horizon_s: float
    level: float
    travel_radius_at_level_m: float
    worst_distance_ratio: float  # max over samples and time of |p - centre| / radius(V0)
    worst_distance_m: float
    failures: int  # samples that left their ball
    margin_needed_m: float  # the largest excess over a sample's radius (0: none)
    hover_integral_z_mps2: float  # the shim's hover integral (NED z; 0 for the cascade)


def _fly_px4(ts, p, x_core, anchor_core, horizon_s, air, gains, store, i_hover):
    phys_state = core_to_shim_state(x_core[:16])
    phys_state[12:16] += air.hover_motor_speed_radps() - math.sqrt(p[mk.P_HOVER_OMEGA2])
    phys = QuadrotorPhysics(air, state=phys_state)
    ctl = ppc.Px4PositionControl(store)
    wc = p[mk.P_VELD_WC]
    mem = ctl._memory  # PX4's integral and derivative filter at the sampled state
    mem[ppc._M_INT : ppc._M_INT + 3] = x_core[16:19] * _FLIP3 + i_hover
    mem[ppc._M_LAST : ppc._M_LAST + 3] = phys_state[3:6]
    mem[ppc._M_DOT : ppc._M_DOT + 3] = wc * (x_core[3:6] - x_core[19:22]) * _FLIP3
    mem[ppc._M_HAS_LAST] = 1.0
    att = VelocityController(air, gains)
    nan3 = np.full(3, np.nan)
    sp = TrajectorySetpoint(anchor_core * _FLIP3, nan3, nan3.copy())
    anchor_ned = anchor_core * _FLIP3
    worst = 0.0
    roll = pitch = u_z = 0.0
    for k in range(int(round(horizon_s / PHYSICS_DT_S))):
        x = phys.state_view
        if k % AUTOPILOT_EVERY == 0:
            out = ctl.update(AUTOPILOT_EVERY * PHYSICS_DT_S, x[0:3], x[3:6], float(x[8]), sp)
            roll, pitch = out.roll_rad, out.pitch_rad
            u_z = thrust_voltage_v(air, out.collective_thrust * 4.0 * store["SIH_T_MAX"])
        volts = att.attitude_voltages_unchecked(phys._x, roll, pitch, 0.0, u_z)
        phys.step(PHYSICS_DT_S, volts)
        worst = max(worst, float(np.linalg.norm(phys.state_view[0:3] - anchor_ned)))
    return worst


def _fly_cascade(ts, p, x_core, centre_core, horizon_s, air, gains):
    phys_state = core_to_shim_state(x_core[:16])
    phys_state[12:16] += air.hover_motor_speed_radps() - math.sqrt(p[mk.P_HOVER_OMEGA2])
    phys = QuadrotorPhysics(air, state=phys_state)
    ctl = VelocityController(air, gains)
    zero = np.zeros(3)
    centre_ned = centre_core * _FLIP3
    worst = 0.0
    for _ in range(int(round(horizon_s / PHYSICS_DT_S))):
        phys.step(PHYSICS_DT_S, ctl.voltages(phys.state_view, zero, 0.0))
        worst = max(worst, float(np.linalg.norm(phys.state_view[0:3] - centre_ned)))
    return worst


def check(name: str = "px4-v1.16", samples: int = 200, seed: int = 2, horizon_s=None):
    """Fly ``samples`` states of the preset's terminal set in the matching shim pairing."""
    params = get_preset(name)
    ts = tset.for_preset(name)
    p = params.as_array()
    pr = pairing(name)
    air = pr.airframe.validate()
    horizon = params.recommended_horizon_s if horizon_s is None else float(horizon_s)
    rng = np.random.default_rng(seed)
    states, anchors, v0 = tset.sample_states(ts, samples, rng)
    # Lifted high above the shim's ground plane (z = 0), state and anchor together (the set
    # is translation invariant).
    lift = np.array([0.0, 0.0, 200.0])
    anchors += lift
    states[:, 0:3] += lift
    store = None
    i_hover = np.zeros(3)
    if pr.position_control == "px4-v1.16":
        store = ParamStore(None, ppc.POSITION_CONTROL_SPECS + ppc.airframe_specs(air))
        i_hover = _shim_hover_integral_ned(store, air)
    worst_ratio = worst_m = margin = 0.0
    failures = 0
    for k in range(samples):
        x = states[k]
        centre = ts.centre_m(x, anchors[k])
        radius = ts.travel_radius_m(ts.value(x, anchors[k]))
        if store is not None:
            dist = _fly_px4(ts, p, x, anchors[k], horizon, air, pr.gains, store, i_hover)
        else:
            dist = _fly_cascade(ts, p, x, centre, horizon, air, pr.gains)
        worst_ratio = max(worst_ratio, dist / radius)
        worst_m = max(worst_m, dist)
        if dist > radius * (1.0 + tset.RADIUS_TOL):
            failures += 1
            margin = max(margin, dist - radius)
    return ShimCheck(
        name,
        samples,
        horizon,
        ts.level,
        ts.travel_radius_m(ts.level),
        worst_ratio,
        worst_m,
        failures,
        margin,
        float(i_hover[2]),
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sitl_shim.harness.terminal_set_check")
    ap.add_argument("--pairing", default="px4-v1.16", choices=("px4-v1.16", "paper"))
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--horizon-s", type=float, default=None, help="default: the preset's")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    result = check(args.pairing, args.samples, args.seed, args.horizon_s)
    if args.json:
        print(json.dumps(asdict(result)))
    else:
        for key, value in asdict(result).items():
            print(f"{key:28s} {value}")
    return 0 if result.failures == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
