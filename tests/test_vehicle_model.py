"""The ArduCopter response model and the reference integrator (flightgnn/vehicle_model.py, issue 13), and the
environment option that flies a policy through them.

The trace test replays the SITL traces of ../shared/sitl with the shipped fit (tools/fit_arducopter.py) and
holds every trace to the error the README states; it is skipped where the traces are not checked out.
"""

from __future__ import annotations

import numpy as np
import pytest

from flightgnn.dynamics import control_step
from flightgnn.env import BatchedEnv
from flightgnn.vehicle_model import (ACCEL, ARDUCOPTER_FIT, POS, VELACCEL, ArduCopterActuation, ArduCopterParams,
                                     ArduCopterResponse, ReferenceConfig, ReferenceIntegrator)
from firmware_bridge import safety

H, K, S = 0.01, 1.5, 5


def fly(model: ArduCopterResponse, pos, vel, seconds: float):
    """Integrate the drag-free body under the model; returns pos, vel and the accelerations (T, ..., 3)."""
    accels = []
    for _ in range(int(round(seconds / model.dt))):
        a = model.step(pos, vel)
        accels.append(a)
        vel = vel + model.dt * a
        pos = pos + model.dt * vel
    return pos, vel, np.array(accels)


# ----------------------------------------------------------------------------------------------- reference


def test_reference_is_the_numpy_model_and_reanchors_beyond_its_bounds():
    rng = np.random.default_rng(0)
    ref = ReferenceIntegrator((4,), H, K, S, ReferenceConfig(0.5, 1.0))
    pos0, vel0 = rng.uniform(-1, 1, (4, 3)), rng.uniform(-1, 1, (4, 3))
    ref.anchor(np.ones(4, bool), pos0, vel0)
    p, v = pos0.copy(), vel0.copy()
    for _ in range(30):  # measured == reference: never re-anchored; setpoint = now, then exactly control_step
        a = rng.uniform(-3, 3, (4, 3))
        p_sp, v_sp, a_sp, moved = ref.update(a, p, v)
        assert not moved.any()
        np.testing.assert_array_equal(p_sp, p)
        np.testing.assert_array_equal(v_sp, v)
        np.testing.assert_allclose(a_sp, a - K * v)  # the model's net acceleration
        p, v = control_step(p, v, a, H, K, S)
        np.testing.assert_array_equal(ref.pos_m, p)
        np.testing.assert_array_equal(ref.vel_m_s, v)
    meas_p, meas_v = p.copy(), v.copy()
    meas_p[1, 0] += 0.49  # inside the bound: kept
    meas_p[2, 1] += 0.51  # position drift: re-anchored
    meas_v[3, 2] += 1.01  # velocity drift: re-anchored
    a = np.zeros((4, 3))
    p_sp, v_sp, _, moved = ref.update(a, meas_p, meas_v)
    assert moved.tolist() == [False, False, True, True]
    start_p, start_v = np.where(moved[:, None], meas_p, p), np.where(moved[:, None], meas_v, v)
    np.testing.assert_allclose(p_sp, start_p)
    np.testing.assert_allclose(v_sp, start_v)
    want_p, want_v = control_step(start_p, start_v, a, H, K, S)
    np.testing.assert_allclose(ref.pos_m, want_p)
    np.testing.assert_allclose(ref.vel_m_s, want_v)


# ----------------------------------------------------------------------------------------------- response


def test_acceleration_setpoints_drive_a_drag_free_double_integrator_through_a_jerk_limit():
    m = ArduCopterResponse((1,), H, ARDUCOPTER_FIT)
    pos, vel = np.zeros((1, 3)), np.zeros((1, 3))
    m.reset(np.ones(1, bool), pos, vel)
    m.command(np.ones(1, bool), ACCEL, pos, vel, a_cmd=np.array([[1.5, 0.0, 0.0]]))
    shaped, accels = [], []
    for _ in range(400):
        pos, vel, a = fly(m, pos, vel, H)
        shaped.append(m.acc_d[0, 0])
        accels.append(a[0, 0, 0])
    assert vel[0, 0] > 4.0 * 1.5 - 1.5  # no terminal speed (the trained model would stop at 2 m/s)
    np.testing.assert_allclose(accels[-100:], 1.5, atol=0.03)  # steady: the setpoint, no drag
    assert np.abs(np.diff(shaped)).max() / H <= ARDUCOPTER_FIT.jerk_xy_m_s3 + 1e-9  # the jerk limit
    assert accels[int(0.3 / H)] < 0.5 * 1.5  # 0.3 s in: still less than half the step


def test_a_velocity_present_at_the_switch_to_accel_is_never_corrected():
    """SITL A4: climbing 0.06 m/s when accel-only began, it climbed on for the whole segment."""
    m = ArduCopterResponse((1,), H, ARDUCOPTER_FIT)
    pos, vel = np.zeros((1, 3)), np.array([[0.0, 0.0, 0.06]])
    m.reset(np.ones(1, bool), pos, vel)
    m.command(np.ones(1, bool), ACCEL, pos, vel, a_cmd=np.zeros((1, 3)))
    pos, vel, _ = fly(m, pos, vel, 5.0)
    assert vel[0, 2] == pytest.approx(0.06, abs=1e-3) and pos[0, 2] == pytest.approx(0.3, abs=0.01)


def test_holds_stop_at_the_measured_distances():
    """Zero-velocity holds from steady flight stop where SITL did (0.68 / 1.60 / 2.95 m from 1 / 2 / 3 m/s),
    and the bridge's stopping-distance law (safety) says the same."""
    measured = {1.0: 0.68, 2.0: 1.60, 3.0: 2.95}
    for v0, stop in measured.items():
        m = ArduCopterResponse((1,), H, ARDUCOPTER_FIT)
        pos, vel = np.zeros((1, 3)), np.array([[v0, 0.0, 0.0]])
        m.reset(np.ones(1, bool), pos, vel)
        m.command(np.ones(1, bool), VELACCEL, pos, vel, v_cmd=vel)
        pos, vel, _ = fly(m, pos, vel, 1.0)
        start = pos[0, 0]
        m.command(np.ones(1, bool), VELACCEL, pos, vel)
        travelled = 0.0
        for _ in range(600):
            pos, vel, _ = fly(m, pos, vel, H)
            if vel[0, 0] <= 0:
                travelled = pos[0, 0] - start
                break
        assert travelled == pytest.approx(stop, abs=0.15), (v0, travelled)
        assert float(safety.stopping_distance_m(v0, safety.SafetyConfig())) == pytest.approx(stop, abs=0.1)


def test_a_position_hold_from_speed_overshoots_and_comes_back():
    """SITL D2: a position hold at the switch point from 3 m/s overshot 2.92 m and settled within 0.2 m."""
    m = ArduCopterResponse((1,), H, ARDUCOPTER_FIT)
    pos, vel = np.zeros((1, 3)), np.array([[3.0, 0.0, 0.0]])
    m.reset(np.ones(1, bool), pos, vel)
    m.command(np.ones(1, bool), VELACCEL, pos, vel, v_cmd=vel)
    pos, vel, _ = fly(m, pos, vel, 1.0)
    switch = pos.copy()
    m.command(np.ones(1, bool), POS, pos, vel, p_cmd=switch)
    peak = 0.0
    for _ in range(800):
        pos, vel, _ = fly(m, pos, vel, H)
        peak = max(peak, pos[0, 0] - switch[0, 0])
    assert 2.2 < peak < 3.6 and abs(pos[0, 0] - switch[0, 0]) < 0.2


def test_parameter_sets_broadcast_over_the_batch():
    """The fit evaluates many parameter sets at once: each row of a batch equals its own scalar model."""
    lags = np.array([0.1, 0.3])
    batch = ArduCopterResponse((2, 1), H, ARDUCOPTER_FIT.replace(lag_xy_s=lags[:, None]))
    singles = [ArduCopterResponse((1,), H, ARDUCOPTER_FIT.replace(lag_xy_s=float(x))) for x in lags]
    pos, vel = np.zeros((2, 1, 3)), np.zeros((2, 1, 3))
    batch.reset(np.ones((2, 1), bool), pos, vel)
    batch.command(np.ones((2, 1), bool), ACCEL, pos, vel, a_cmd=np.array([1.0, -0.5, 0.3]))
    _, vb, _ = fly(batch, pos, vel, 1.0)
    for q, single in enumerate(singles):
        p1, v1 = np.zeros((1, 3)), np.zeros((1, 3))
        single.reset(np.ones(1, bool), p1, v1)
        single.command(np.ones(1, bool), ACCEL, p1, v1, a_cmd=np.array([1.0, -0.5, 0.3]))
        _, vs, _ = fly(single, p1, v1, 1.0)
        np.testing.assert_allclose(vb[q], vs, atol=1e-12)


def test_the_fit_reproduces_the_sitl_traces(load_tool):
    """Every trace replayed open loop with the shipped fit, within the errors the README states."""
    fit = load_tool("fit_arducopter")
    if not (fit.DEFAULT_TRACES / "arducopter_sysid_setpoints.csv").exists():
        pytest.skip(f"SITL traces not found in {fit.DEFAULT_TRACES}")
    rows = {r["trace"]: r for r in fit.errors(fit.load_sysid(fit.DEFAULT_TRACES) + fit.load_flights(fit.DEFAULT_TRACES),
                                             ARDUCOPTER_FIT)}
    sysid = [r for r in rows.values() if r["kind"] == "sysid"]
    assert len(sysid) == 23 and len(rows) == 29
    assert np.median([r["vel_rms_m_s"] for r in sysid]) < 0.10
    assert max(r["vel_rms_m_s"] for r in sysid) < 0.45  # A4 (8.5 m/s, saturated) is the worst
    for name in ("A1", "A2", "A3", "B1", "B2", "B3", "B4", "C1", "D1", "D2"):  # the designed steps
        assert rows[name]["vel_rms_m_s"] < 0.22, rows[name]
    flights = [r for r in rows.values() if r["kind"] == "flight"]  # never seen by the fit
    assert max(r["vel_rms_m_s"] for r in flights) < 1.2
    # and it is a fit: ArduCopter's defaults do worse on the sysid set
    default = fit.errors(fit.load_sysid(fit.DEFAULT_TRACES), ArduCopterParams())
    assert np.median([r["vel_rms_m_s"] for r in default]) > np.median([r["vel_rms_m_s"] for r in sysid])


# ----------------------------------------------------------------------------------------------- env option


def _one_uav_env(make_scene, hand_env, **kw):
    scene = make_scene([[-2.0, 0.0, 2.0]], [[3.0, 0.0, 2.0]])
    env = BatchedEnv("easy", num_envs=1, num_uavs=1, num_obstacles=0, nthread=1, **kw)
    from conftest import FixedScenes

    env.scenes = FixedScenes([scene])
    env.reset()
    return env


def test_default_env_is_unchanged_and_the_option_applies_the_response(make_scene, hand_env):
    envs = {vm: _one_uav_env(make_scene, hand_env, **kw) for vm, kw in
            (("default", {}), ("ideal", {"vehicle_model": "ideal"}), ("arducopter", {"vehicle_model": "arducopter"}))}
    fast = ARDUCOPTER_FIT.replace(jerk_xy_m_s3=1e3, jerk_z_m_s3=1e3, accel_xy_m_s2=100.0, accel_z_m_s2=100.0,
                                  lag_xy_s=1e-3, lag_z_s=1e-3, kp_pos_xy_1_s=3.0, kp_vel_xy_1_s=10.0,
                                  kp_pos_z_1_s=3.0, kp_vel_z_1_s=10.0, accel_limit_xy_m_s2=100.0)
    envs["fast"] = _one_uav_env(make_scene, hand_env, vehicle_model="arducopter", vehicle_params=fast)
    p, v = envs["default"].pos.copy(), envs["default"].vel.copy()
    try:
        for k in range(30):
            u = np.array([[[1.0 if k < 15 else -0.5, 0.2, 0.0]]])
            for env in envs.values():
                env.step(u)
            p, v = control_step(p, v, 3.0 * u, H, K, S)
            np.testing.assert_array_equal(envs["ideal"].pos, envs["default"].pos)  # bit for bit
            np.testing.assert_allclose(envs["default"].pos, p, atol=1e-9)
            np.testing.assert_allclose(envs["fast"].vel, v, atol=0.03)  # a perfect autopilot flies the model
            if k == 4:  # 0.25 s in, the fitted ArduCopter has barely moved (SITL: ~0.4 s of "dead" time)
                assert envs["arducopter"].vel[0, 0, 0] < 0.3 * v[0, 0, 0]
    finally:
        for env in envs.values():
            env.close()


def test_actuation_reproduces_the_response_on_a_body_with_drag():
    """The constant thrust per control step brings MuJoCo's drag body to the response's velocity."""
    act = ArduCopterActuation((1, 1), H, K, S)
    ref = ArduCopterResponse((1, 1), H, ARDUCOPTER_FIT)
    pos, vel = np.zeros((1, 1, 3)), np.zeros((1, 1, 3))
    act.reset(np.ones((1, 1), bool), pos, vel)
    thrust = act.thrust(np.full((1, 1, 3), 2.0), pos, vel)
    v_body = vel.copy()
    for _ in range(S):
        v_body = (v_body + H * thrust) / (1 + H * K)
    ref.reset(np.ones((1, 1), bool), pos, vel)
    p_model, v_model = pos, vel
    a = np.full((1, 1, 3), 2.0)
    ref.command(np.ones((1, 1), bool), 4, pos, vel, pos, vel, a - K * vel)  # the reference starts here
    _, v_model, _ = fly(ref, p_model, v_model, S * H)
    np.testing.assert_allclose(v_body, v_model, atol=1e-12)


def test_unknown_vehicle_model_is_refused():
    from flightgnn.config import ConfigError

    with pytest.raises(ConfigError, match="vehicle_model"):
        BatchedEnv("easy", num_envs=1, vehicle_model="px4")
    with pytest.raises(ConfigError, match="mujoco"):
        BatchedEnv("easy", num_envs=1, backend="pybullet", vehicle_model="arducopter")


def test_vehicle_spread_redraws_each_vehicle_around_the_fit_from_its_scene_seed():
    from flightgnn.config import ConfigError

    def drawn(env):
        p = env._actuation.response._p
        shape = env.pos.shape[:2] + (1,)
        return {k: np.array(np.broadcast_to(p[k], shape)[..., 0])
                for k in ("lag_xy_s", "kp_vel_xy_1_s", "jerk_z_m_s3", "delay_xy_s")}

    with BatchedEnv("easy", num_envs=3, vehicle_model="arducopter", vehicle_spread=0.3, nthread=1) as env, \
            BatchedEnv("easy", num_envs=3, vehicle_model="arducopter", vehicle_spread=0.3, nthread=1) as again:
        env.reset(seed=77)
        again.reset(seed=77)
        first = drawn(env)
        for k, v in first.items():
            np.testing.assert_array_equal(v, drawn(again)[k])  # the same scenes draw the same vehicles
            ratio = v / getattr(ARDUCOPTER_FIT, k)
            if k.startswith("delay"):
                np.testing.assert_array_equal(ratio, 1.0)  # delays stay at the fit
            else:
                assert ratio.min() >= 1 / 1.3 - 1e-12 and ratio.max() <= 1.3 + 1e-12
                assert len(np.unique(ratio)) == ratio.size  # every vehicle its own draw
        env.reset(seed=78)
        assert not np.array_equal(drawn(env)["lag_xy_s"], first["lag_xy_s"])
    with pytest.raises(ConfigError, match="vehicle_spread"):
        BatchedEnv("easy", num_envs=1, vehicle_spread=0.2)  # the ideal model has nothing to spread
    with pytest.raises(ConfigError, match="vehicle_spread"):
        BatchedEnv("easy", num_envs=1, vehicle_model="arducopter", vehicle_spread=-0.1)
