"""Tests of the prediction model (eqs. (13)-(21)) against a reference and against physics."""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core import _model_kernels as mk
from companion.core.filter_config import FilterConfig
from companion.core.model import PredictionModel
from companion.core.params import (
    DEFAULT_PRESET,
    PRESETS,
    Airframe,
    ModelParams,
    VelocityControllerGains,
    describe,
    get_preset,
)
from tests.core._reference_model import ReferenceModel

DT_S = 0.01
PRESET_NAMES = sorted(PRESETS)


@pytest.fixture(scope="module", params=PRESET_NAMES)
def model(request) -> PredictionModel:
    return PredictionModel(get_preset(request.param))


def _t63(t_s: np.ndarray, v: np.ndarray, target: float) -> float:
    idx = np.nonzero(v >= 0.632 * target)[0]
    return float(t_s[idx[0]]) if idx.size else math.inf


# --- reference integrator -------------------------------------------------------------------


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_rk4_rollout_matches_plain_python_reference(name):
    # GIVEN a tilted, turning, moving initial state and a command that saturates the tilt
    params = get_preset(name)
    m = PredictionModel(params)
    ref = ReferenceModel(params)
    x0 = m.state_from_kinematics(
        [1.0, -2.0, 3.0], [2.0, -1.0, 0.5], [0.1, -0.2, 0.7], [0.3, -0.2, 0.1]
    )
    cmd = np.array([-4.0, 3.0, 1.0, 0.5])
    n, hold = 200, 120
    # WHEN both integrate 2 s (hold the command, then the backup)
    traj = m.rollout(x0, cmd, hold * DT_S, n * DT_S, DT_S)
    expected = np.array(ref.rollout(x0.tolist(), cmd.tolist(), hold, DT_S, n))
    # THEN they agree to 1e-9 (relative to each state's scale) at every step
    scale = np.maximum(1.0, np.abs(expected))
    assert traj.shape == (n + 1, 16)
    assert np.max(np.abs(traj - expected) / scale) < 1e-9


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_derivative_matches_reference_with_external_force(name):
    # GIVEN an arbitrary state, command and external force
    params = get_preset(name)
    m = PredictionModel(params)
    ref = ReferenceModel(params)
    x = m.state_from_kinematics([0, 0, 0], [1.0, 2.0, -1.0], [0.2, 0.1, -1.0], [0.5, 0.4, -0.3])
    x[12:16] += [30.0, -20.0, 10.0, 0.0]
    x = m.model_state(x, [0.4, -0.2, 0.1])  # with PX4's loop states (an integral)
    cmd = np.array([0.5, -0.5, 0.2, -0.3])
    force = np.array([1.0, -0.5, 0.25])
    # WHEN the kernel and the reference evaluate dx/dt
    got = m.derivative(x, cmd, force)
    want = np.array(ref.derivative(x.tolist(), cmd.tolist(), force.tolist()))
    # THEN they agree, and the force shows up as force / mass in the acceleration
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)
    no_force = m.derivative(x, cmd)
    np.testing.assert_allclose(got[3:6] - no_force[3:6], force / params.airframe.mass_kg)


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_kernels_run_without_jit(name):
    # GIVEN NUMBA_DISABLE_JIT=1 (plain Python semantics, used for coverage runs)
    code = (
        "import numpy as np\n"
        "from companion.core.model import PredictionModel\n"
        "from companion.core.params import get_preset\n"
        f"m = PredictionModel(get_preset({name!r}))\n"
        "x = m.hover_state([0, 0, 0]); x[3] = 3.0\n"
        "t = m.rollout(x, np.array([1.0, 0, 0, 0]), 0.1, 0.3, 0.01)\n"
        "assert np.all(np.isfinite(t)) and t.shape == (31, 16)\n"
        "print('ok')\n"
    )
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    # WHEN a short rollout runs
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    # THEN it works
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


# --- physics ---------------------------------------------------------------------------------


def test_hover_is_an_equilibrium(model):
    # GIVEN a level hover with motors at hover speed
    x0 = model.hover_state([1.0, 2.0, 3.0], yaw_rad=0.4)
    # WHEN the zero command is held for 10 s
    traj = model.simulate(x0, np.zeros(4), 10.0, DT_S)
    # THEN the vehicle drifts less than 1 mm and keeps its attitude
    assert np.max(np.linalg.norm(traj[:, 0:3] - x0[0:3], axis=1)) < 1e-3
    assert np.max(np.abs(traj[:, 6:9] - x0[6:9])) < 1e-6
    # AND the hover voltage is the steady state of (16) for m g / 4 per motor
    af = model.params.airframe
    thrust_per_motor = af.k_f * x0[12] ** 2
    assert thrust_per_motor == pytest.approx(af.mass_kg * model.params.gravity_mps2 / 4.0)


@pytest.mark.parametrize("axis", [0, 1])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_horizontal_velocity_step_goes_the_right_way_and_settles(model, axis, sign):
    # GIVEN hover and a 5 m/s step along +-x or +-y
    x0 = model.hover_state([0, 0, 0])
    cmd = np.zeros(4)
    cmd[axis] = 5.0 * sign
    # WHEN the model flies it for 12 s
    traj = model.simulate(x0, cmd, 12.0, DT_S)
    t = np.arange(len(traj)) * DT_S
    v = traj[:, 3 + axis] * sign
    other = traj[:, 3 + (1 - axis)]
    # THEN it accelerates the commanded way, reaches 63 % within 1.2 s, settles near 5 m/s
    assert np.all(v[t >= 0.2] > 0.0)
    assert _t63(t, v, 5.0) < 1.2
    assert v[-1] == pytest.approx(5.0, abs=0.5)
    assert np.max(v) < 5.5
    # AND it does not wander sideways or vertically: PX4's loop raises the collective thrust
    # for the target tilt before the vehicle has tilted (the PX4 v1.16 SIH recording's
    # estimate climbs 0.29-0.35 m/s in its 5 m/s steps, data/px4_sih_v1.16_velocity_v2.csv)
    assert np.max(np.abs(other)) < 1e-6
    vertical_bound = 0.5 if model.params.loop == "px4" else 0.15
    assert np.max(np.abs(traj[:, 5])) < vertical_bound


def test_paper_preset_settles_tightly():
    # GIVEN the paper preset and a 5 m/s step along x
    m = PredictionModel(get_preset("paper"))
    traj = m.simulate(m.hover_state([0, 0, 0]), [5.0, 0, 0, 0], 4.0, DT_S)
    # THEN it overshoots by less than 5 % and is within 2 % after 2 s
    v = traj[:, 3]
    assert np.max(v) < 5.25
    assert np.all(np.abs(v[200:] - 5.0) < 0.1)


@pytest.mark.parametrize("vz", [5.0, -5.0, 2.0, -2.0])
def test_vertical_step(model, vz):
    # GIVEN hover and a climb or descent command
    x0 = model.hover_state([0, 0, 10.0])
    # PX4's PI loop against the SIH drag (1 s^-1) has a slow pole: s^2 + (P + c) s + I with
    # MPC_Z_VEL_P/I_ACC 4, 2 gives -0.44 1/s (2.3 s), so it needs ~10 s to be within 2 %.
    duration_s = 12.0 if model.params.loop == "px4" else 5.0
    traj = model.simulate(x0, [0, 0, vz, 0], duration_s, DT_S)
    t = np.arange(len(traj)) * DT_S
    # THEN the vertical speed goes the commanded way, 63 % within 1 s, settled by 5 s
    # (within 2 %: the px4 preset's drag leaves a small proportional-loop offset)
    v = traj[:, 5] * np.sign(vz)
    assert np.all(v[t >= 0.05] > 0.0)
    assert _t63(t, v, abs(vz)) < 1.0
    assert v[-1] == pytest.approx(abs(vz), rel=0.02)
    assert np.max(v) < 1.05 * abs(vz)
    assert np.max(np.abs(traj[:, 3:5])) < 1e-9


@pytest.mark.parametrize("rate", [1.0, -1.0])
def test_yaw_rate_step(model, rate):
    # GIVEN hover and a yaw-rate command
    x0 = model.hover_state([0, 0, 0])
    traj = model.simulate(x0, [0, 0, 0, rate], 4.0, DT_S)
    t = np.arange(len(traj)) * DT_S
    # THEN psi turns the commanded way and the body rate settles at the command
    assert traj[-1, 8] * rate > 3.0
    assert _t63(t, traj[:, 11] * rate, 1.0) < 0.5
    assert traj[-1, 11] == pytest.approx(rate, abs=0.02)
    # AND it turns on the spot; it climbs a little (spreading the rotor speeds for yaw torque
    # raises the sum of Omega^2, and the vertical loop is proportional only)
    assert np.max(np.linalg.norm(traj[:, 0:2], axis=1)) < 1e-6
    assert np.max(np.abs(traj[:, 2])) < 0.1


def test_velocity_command_is_world_frame_at_any_heading(model):
    # GIVEN hover with the nose pointing west (psi = +90 deg)
    x0 = model.hover_state([0, 0, 0], yaw_rad=math.pi / 2)
    # WHEN 2 m/s north is commanded (20 s: the px4 preset's slow creep below its knee speed)
    traj = model.simulate(x0, [2.0, 0, 0, 0], 20.0, DT_S)
    # THEN the vehicle flies north, not along its nose
    assert traj[-1, 3] == pytest.approx(2.0, abs=0.25)
    assert abs(traj[-1, 4]) < 0.05


def test_tilt_signs_follow_the_rotation_convention(model):
    # GIVEN the open-loop plant at hover thrust
    m = model
    volts = np.full(4, m.voltages(m.hover_state([0, 0, 0]), np.zeros(4))[0])
    p = m.param_vector
    out = np.empty(16)
    # WHEN the body is pitched by +0.2 rad, THEN thrust accelerates it towards +x
    x = m.hover_state([0, 0, 0])
    x[7] = 0.2
    mk.plant_derivative(x, volts, p, np.zeros(3), out)
    assert out[3] > 1.0
    assert abs(out[4]) < 1e-12
    # WHEN rolled by +0.2 rad, THEN towards -y
    x = m.hover_state([0, 0, 0])
    x[6] = 0.2
    mk.plant_derivative(x, volts, p, np.zeros(3), out)
    assert out[4] < -1.0
    assert abs(out[3]) < 1e-12


def test_mixing_produces_the_torque_each_loop_asks_for(model):
    # GIVEN level hover, at rest, and velocity errors that ask for +pitch, +roll, +yaw rate
    m = model
    x = m.hover_state([0, 0, 0])
    # WHEN +x velocity is wanted: theta_des > 0, rear motors (2, 3) speed up
    v = m.voltages(x, [1.0, 0, 0, 0])
    assert v[1] > v[0]
    assert v[2] > v[3]
    # WHEN -y velocity is wanted: phi_des > 0, left motors (3, 4) speed up
    v = m.voltages(x, [0, -1.0, 0, 0])
    assert v[2] > v[1]
    assert v[3] > v[0]
    # WHEN a +z yaw rate is wanted: motors 2, 4 (positive reaction torque) speed up
    v = m.voltages(x, [0, 0, 0, 1.0])
    assert v[1] > v[0]
    assert v[3] > v[2]


def test_stopping_from_5mps_fits_each_presets_horizon(model):
    # GIVEN level flight at 5 m/s along x
    horizon = model.recommended_horizon_s
    # WHEN the backup (zero velocity) runs
    t_stop = model.stopping_time_s(5.0)
    d_stop = model.stopping_distance_m(5.0)
    # THEN it stops (speed < 0.1 m/s) within the preset's recommended horizon, with margin
    assert t_stop < 0.9 * horizon
    assert 0.5 < d_stop < 5.0 * horizon
    x0 = model.hover_state([0, 0, 0])
    x0[3] = 5.0
    traj = model.rollout(x0, np.zeros(4), 0.0, horizon, DT_S)
    assert np.linalg.norm(traj[-1, 3:6]) < 0.1
    if model.params.backup == "position_hold":
        # AND a hold comes back to its point no faster than the position P's setpoint at the
        # farthest point (MPC_XY_P x the stopping distance)
        assert np.min(traj[:, 3]) > -model.params.px4_loop.MPC_XY_P * d_stop
    else:
        # AND it overshoots the stop by less than 5 % of the initial speed
        assert np.min(traj[:, 3]) > -0.25


def test_recommended_horizons():
    # GIVEN the presets THEN paper stops from 5 m/s within its 2 s horizon
    assert PredictionModel(get_preset("paper")).stopping_time_s(5.0) <= 2.0
    assert get_preset("paper").recommended_horizon_s == 2.0
    # AND px4-v1.16's hold, from steady 5 m/s with PX4's integral charged with the drag it
    # carries (drag / mass x v), is slower than the stop-speed barrier's threshold by T
    # (h_b >= 0 needs |v_T| <= stop_speed_mps), so the filter can certify it
    v116 = get_preset("px4-v1.16")
    m = PredictionModel(v116)
    carried = v116.airframe.drag_coeff_kgps / v116.airframe.mass_kg * 5.0
    x = m.model_state(m.hover_state([0, 0, 0]), [carried, 0.0, 0.0])
    x[3] = 5.0
    traj = m.rollout(x, np.zeros(4), 0.0, v116.recommended_horizon_s, DT_S)
    assert np.linalg.norm(traj[-1, 3:6]) < FilterConfig().stop_speed_mps


def test_rollout_holds_then_backs_up(model):
    # GIVEN hover and a 3 m/s command held for 1 s of a 3 s horizon
    x0 = model.hover_state([0, 0, 0])
    cmd = np.array([3.0, 0, 0, 0])
    traj = model.rollout(x0, cmd, 1.0, 3.0, DT_S)
    held = model.simulate(x0, cmd, 1.0, DT_S)
    # THEN traj[0] is x0, the first 1 s equals a constant-command simulation
    np.testing.assert_array_equal(traj[0], x0)
    np.testing.assert_array_equal(traj[: len(held)], held)
    # AND afterwards the backup decelerates the vehicle
    assert traj[-1, 3] < traj[len(held) - 1, 3]


def test_rollout_kernel_writes_into_caller_buffers(model):
    # GIVEN caller-owned work and trajectory buffers
    m = model
    p = m.param_vector
    x0 = m.hover_state([0, 0, 0])
    x0 = m.model_state(x0)
    traj = np.full((51, mk.MODEL_DIM), np.nan)
    # WHEN the kernel rolls out 50 steps with no hold
    cmd = np.array([9.0, 9.0, 9.0, 9.0])
    mk.rollout(x0, cmd, 0, cmd, 0, np.zeros(4), p, DT_S, 50, traj, mk.UNIFORM, DT_S)
    # THEN every row is written and the hold command was never used (still at hover)
    assert np.all(np.isfinite(traj))
    assert np.max(np.abs(traj[:, 0:6])) < 1e-9


def test_voltages_stay_within_limits(model):
    # GIVEN an absurd command and a violently tumbling state
    m = model
    af = m.params.airframe
    x = m.state_from_kinematics([0, 0, 0], [30, -30, 10], [1.0, -1.2, 3.0], [20, -20, 10])
    for cmd in ([1e6, -1e6, 1e6, 1e6], [-1e6, 1e6, -1e6, -1e6], [0, 0, 0, 0]):
        v = m.voltages(x, cmd)
        # THEN every voltage is inside [V_min, V_max]
        assert np.all(v >= af.voltage_min_v)
        assert np.all(v <= af.voltage_max_v)
    # AND under a saturating command the motors never exceed the speed V_max can hold
    traj = m.simulate(m.hover_state([0, 0, 0]), [0, 0, 50.0, 0], 3.0, DT_S)
    kv, r, kt = af.motor_kv, af.motor_resistance_ohm, af.k_t
    a, b = kv * r * kt, 1.0 / kv
    omega_max = (-b + math.sqrt(b * b + 4 * a * af.voltage_max_v)) / (2 * a)
    assert np.max(traj[:, 12:16]) <= omega_max + 1e-6
    assert np.max(traj[:, 12:16]) > 0.99 * omega_max  # it did saturate


def test_tilt_limit_respected_in_flight(model):
    # GIVEN a large diagonal velocity step
    traj = model.simulate(model.hover_state([0, 0, 0]), [20.0, -20.0, 0, 0], 3.0, DT_S)
    tilt = np.arccos(np.cos(traj[:, 6]) * np.cos(traj[:, 7]))
    # THEN the tilt stays near the limit (overshoot of the attitude loop only)
    assert np.max(tilt) < model.params.gains.max_tilt_rad * 1.25


@settings(max_examples=40, deadline=None)
@given(
    cmd=st.lists(st.floats(-8.0, 8.0), min_size=4, max_size=4),
    vel=st.lists(st.floats(-6.0, 6.0), min_size=3, max_size=3),
    att=st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3),
    hold_s=st.floats(0.0, 2.0),
    name=st.sampled_from(PRESET_NAMES),
)
def test_random_bounded_commands_keep_states_finite(cmd, vel, att, hold_s, name):
    # GIVEN a random bounded command and initial state
    m = PredictionModel(get_preset(name))
    x0 = m.state_from_kinematics([0, 0, 0], vel, att, [0, 0, 0])
    # WHEN it is held and then the backup runs
    traj = m.rollout(x0, np.array(cmd), hold_s, 3.0, 0.02)
    # THEN every state is finite, roll and pitch stay clear of the x-y-z Euler singularity at
    # +-90 deg (where eq. (14) and the model stop being valid; the filter's state check
    # refuses states beyond it), motors within their physical range. (The bound was 1.2 rad,
    # a margin without a source: hypothesis found 1.2155 rad from pitch 0.5 with a 5 m/s climb
    # and a 4 rad/s yaw-rate command on the paper preset, which an aggressive cascade can do.)
    assert np.all(np.isfinite(traj))
    assert np.max(np.abs(traj[:, 6:8])) < 0.5 * math.pi - 1e-3
    assert np.min(traj[:, 12:16]) >= 0.0


# --- wrappers reject bad input ---------------------------------------------------------------


@pytest.mark.parametrize(
    "bad",
    [np.full(16, np.nan), np.full(16, np.inf), np.zeros(15), np.zeros((2, 16)), np.zeros(0)],
)
def test_bad_state_raises(bad):
    m = PredictionModel(get_preset("paper"))
    with pytest.raises(ValueError, match="x"):
        m.step(bad, np.zeros(4), DT_S)
    with pytest.raises(ValueError, match="x"):
        m.rollout(bad, np.zeros(4), 0.0, 1.0, DT_S)


@pytest.mark.parametrize("bad", [[np.nan, 0, 0, 0], [0, np.inf, 0, 0], [0, 0, 0], "abcd"])
def test_bad_command_raises(bad):
    m = PredictionModel(get_preset("paper"))
    with pytest.raises(ValueError, match="cmd"):
        m.step(m.hover_state([0, 0, 0]), bad, DT_S)


@pytest.mark.parametrize("dt", [0.0, -0.01, np.nan, 1.0, "x"])
def test_bad_step_raises(dt):
    m = PredictionModel(get_preset("paper"))
    with pytest.raises(ValueError, match="dt_s"):
        m.step(m.hover_state([0, 0, 0]), np.zeros(4), dt)


def test_other_bad_inputs_raise():
    m = PredictionModel(get_preset("paper"))
    x = m.hover_state([0, 0, 0])
    with pytest.raises(ValueError, match="force_w"):
        m.step(x, np.zeros(4), DT_S, force_w=[np.nan, 0, 0])
    with pytest.raises(ValueError, match="horizon_s"):
        m.rollout(x, np.zeros(4), 0.0, -1.0, DT_S)
    with pytest.raises(ValueError, match="position_m"):
        m.hover_state([0, 0])
    with pytest.raises(ValueError, match="pitch"):
        m.state_from_kinematics([0, 0, 0], [0, 0, 0], [0, math.pi / 2, 0], [0, 0, 0])
    with pytest.raises(ValueError, match="motor_speeds_radps"):
        m.state_from_kinematics([0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [1, 2, 3, -4])
    with pytest.raises(ValueError, match="speed_mps"):
        m.stopping_time_s(np.nan)
    with pytest.raises(ValueError, match="ModelParams"):
        PredictionModel({"mass_kg": 1.0})


def test_step_does_not_modify_its_input(model):
    m = model
    x = m.hover_state([0, 0, 0])
    before = x.copy()
    new = m.step(x, [1.0, 0, 0, 0], DT_S)
    np.testing.assert_array_equal(x, before)
    assert not np.array_equal(new, before)


def test_state_from_kinematics_defaults_motors_to_hover_for_the_tilt(model):
    # GIVEN a tilted attitude and no motor speeds (the daemon only knows ODOMETRY)
    m = model
    x = m.state_from_kinematics([1, 2, 3], [0.5, 0, 0], [0.2, 0.1, 0.0], [0, 0, 0])
    af = m.params.airframe
    # THEN total thrust times cos(phi) cos(theta) equals the weight
    f_z = 4 * af.k_f * x[12] ** 2
    weight_n = af.mass_kg * m.params.gravity_mps2
    assert f_z * math.cos(0.2) * math.cos(0.1) == pytest.approx(weight_n)


# --- parameters ------------------------------------------------------------------------------


def test_param_vector_layout():
    params = get_preset("paper")
    p = params.as_array()
    assert p.shape == (mk.PARAM_DIM,)
    assert p.dtype == np.float64
    assert p[mk.P_MASS] == params.airframe.mass_kg
    assert p[mk.P_ARM] == pytest.approx(0.5 / (2 * math.sqrt(2)))
    assert p[mk.P_VMAX] == params.airframe.voltage_max_v
    assert PredictionModel(params).param_vector.flags.writeable is False


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"airframe": Airframe(mass_kg=-1.0)}, "airframe.mass_kg"),
        ({"airframe": Airframe(inertia_kgm2=(0.01, float("nan"), 0.02))}, "airframe.inertia"),
        ({"airframe": Airframe(voltage_max_v=3.0)}, "thrust"),
        ({"gains": VelocityControllerGains(max_tilt_rad=2.0)}, "gains.max_tilt_rad"),
        ({"gravity_mps2": 0.0}, "gravity_mps2"),
    ],
)
def test_validate_names_field_value_and_range(change, field):
    params = dataclasses.replace(get_preset("paper"), **change)
    with pytest.raises(ValueError, match=field) as err:
        params.validate()
    assert "accepted" in str(err.value)


def test_presets_and_lookup():
    assert set(PRESETS) >= {"paper", "px4-v1.16"}
    assert DEFAULT_PRESET in PRESETS
    for name, params in PRESETS.items():
        assert params.name == name
        params.validate()
        assert "airframe.k_f" in describe(params)
    with pytest.raises(ValueError, match="paper"):
        get_preset("nope")
    assert isinstance(get_preset("px4-v1.16"), ModelParams)
    with pytest.raises(ValueError, match="px4-v1.16"):
        get_preset("px4")  # the old cascade-with-a-knee preset is gone


def test_default_airframe_is_a_realistic_500mm_quad():
    af = get_preset("paper").airframe
    m = PredictionModel(get_preset("paper"))
    hover_v = m.voltages(m.hover_state([0, 0, 0]), np.zeros(4))[0]
    # hover between 35 % and 65 % of the battery voltage; 10 in props at ~4000-6000 rpm
    assert 0.35 < hover_v / af.voltage_max_v < 0.65
    assert 4000 < m.hover_motor_speed_radps() * 30 / math.pi < 6000
    assert af.frame_diameter_m == 0.5
    assert af.vehicle_radius_m == 0.25
