"""Tests of the fidelity ladder (ladder/): each perturbation against its definition, the worlds, the real
detector and the rigid-body engine (their tests skip without the extras).  Conventions: test_uavtrack.py's.
"""

from __future__ import annotations

import dataclasses
import gc
import json
import math
import re
import sys
import types

import numpy as np
import pytest
import torch

import baselines
import ladder
from ladder import fidelity as fd
from ladder import ranges
import paper_tests
import quad_dynamics as qd
import scenarios as sc
import tag_camera as camera
import uavtrack as ut
from ladder import worlds
from ladder import engine
from experiments import (engine_study, pack)
from experiments import files

from test_uavtrack import G, HERE  # the shared helpers

torch.set_num_threads(1)


# =============================================================================
# ladder.engine (quad_dynamics' interface flown by a rigid-body engine; skipped without the extras)
# =============================================================================

def test_engine_missing_extra_names_the_install_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "PyFlyt", None)            # as if PyFlyt were not installed
    monkeypatch.setitem(sys.modules, "PyFlyt.core", None)
    with pytest.raises(ImportError, match=re.escape("pip install --no-deps -r requirements-real.txt")):
        engine.require_engine()


def test_engine_refuses_a_bad_setting_and_the_perturbed_world():
    with pytest.raises(ValueError, match="'exact'"):
        engine.Engine("exact")
    s = qd.QuadState.hover([[0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match="external_accel"):
        engine.Engine().step(s, np.zeros((1, 3)), np.zeros(1), 0.1, qd.QuadConfig(), external_accel=np.zeros((1, 3)))


def test_engine_hover_stays_put_in_both_settings():
    pytest.importorskip("PyFlyt")
    pos0 = np.array([[0.3, -1.2, 2.5], [0.0, 0.0, 1.0]])
    for setting in engine.SETTINGS:
        eng, s = engine.Engine(setting, seed=3), qd.QuadState.hover(pos0)
        for _ in range(10):                                      # 1 s at hover throttle, zero commands
            s = eng.step(s, np.zeros((2, 3)), np.zeros(2), 0.1, qd.QuadConfig())
        eng.close()
        np.testing.assert_allclose(s.pos, pos0, rtol=0, atol=1e-3, err_msg=setting)    # within 1 mm
        np.testing.assert_allclose(s.vel, 0.0, rtol=0, atol=1e-3, err_msg=setting)
        for ang in (s.roll, s.pitch, s.yaw):
            np.testing.assert_allclose(ang, 0.0, rtol=0, atol=1e-4, err_msg=setting)
        np.testing.assert_allclose(s.thrust, G, rtol=1e-3, err_msg=setting)          # hover thrust = g


def test_engine_matched_step_response_agrees_with_the_point_mass():
    # A 1 m/s^2 lateral-acceleration step from hover for 1.5 s, at the engine's 120 Hz control rate: the
    # roll follows the IK's set-point asin(-1 / sqrt(1 + g^2)) with a first-order lag of 0.15 s (QuadConfig,
    # the matched setting's), and y within the stated tolerance (10 % or 0.5 cm) of the point mass's.
    pytest.importorskip("PyFlyt")
    cfg, dt = qd.QuadConfig(), 1.0 / 120
    eng, s, p = engine.Engine("matched", seed=1), qd.QuadState.hover([[0.0, 0.0, 1.0]]), qd.QuadState.hover([[0.0, 0.0, 1.0]])
    a, roll = np.array([[0.0, 1.0, 0.0]]), []
    for k in range(180):
        s = eng.step(s, a, np.zeros(1), dt, cfg)
        roll.append(s.roll[0])
        if k % 12 == 11:
            p = qd.step(p, a, np.zeros(1), 0.1, cfg)
    eng.close()
    roll_sp = math.asin(-1.0 / math.sqrt(1.0 + G * G))
    t = dt * np.arange(1, 181)
    assert math.isclose(-0.15 * math.log(1 - roll[17] / roll_sp), 0.15, rel_tol=0.1)   # at t = 0.15 s: 1 - e^-1
    np.testing.assert_allclose(roll[-1], roll_sp, rtol=0.01)
    tau = engine_study.fit_lag(t, np.array(roll), roll_sp)
    assert math.isclose(tau, 0.15, rel_tol=0.1), tau
    assert abs(s.pos[0, 1] - p.pos[0, 1]) <= max(0.1 * abs(p.pos[0, 1]), 0.005), (s.pos[0, 1], p.pos[0, 1])
    assert abs(s.pos[0, 2] - p.pos[0, 2]) <= 0.005


def test_engine_study_fit_lag_recovers_a_known_time_constant():
    t = np.linspace(0.01, 1.5, 150)
    assert math.isclose(engine_study.fit_lag(t, 0.2 * (1 - np.exp(-t / 0.37)), 0.2), 0.37, rel_tol=1e-6)


def test_engine_study_rows_are_paper_tests_rows_of_the_scenarios_flown():
    pd = ut.pd_policy(ut.PDGains())
    mine = engine_study.score(pd, ("PD", "-", 0), 2, ("square",))
    assert mine == [r for r in paper_tests.score(pd, 2, "PD") if r["scenario"] == "square"]


def test_engine_is_deterministic_for_one_seed_and_flies_the_env_as_its_airframe():
    pytest.importorskip("PyFlyt")
    runs = []
    for _ in range(2):
        eng, s = engine.Engine("stock", seed=5), qd.QuadState.hover([[0.0, 0.2, 1.0]])
        for k in range(5):
            s = eng.step(s, np.array([[0.5, -1.0, 0.3 * k]]), np.array([0.2]), 0.1, qd.QuadConfig())
        eng.close()
        runs.append(s)
    for f in ("pos", "vel", "roll", "pitch", "yaw", "yaw_rate", "thrust"):
        np.testing.assert_array_equal(getattr(runs[0], f), getattr(runs[1], f), err_msg=f)
    assert runs[0].pos[0, 2] > 1.0 and runs[0].yaw[0] > 0.0          # it did fly: up and yawed left
    eng = engine.Engine("matched", seed=5)
    env = ut.TrackingEnv(1, sc.paper_test_episodes("fixed", 1, ut.EnvConfig()),
                         world=ladder.World(fd.NOMINAL, "engine", airframe=lambda: eng.step))
    env.reset(seed=0)
    env.step(np.zeros((1, 2)))
    assert eng.control_steps == 12                                   # one 0.1 s env step flown by the engine
    point_mass = ut.TrackingEnv(1, sc.paper_test_episodes("fixed", 1, ut.EnvConfig()))
    point_mass.reset(seed=0)
    point_mass.step(np.zeros((1, 2)))
    assert eng.control_steps == 12                                   # ... and no other env's
    eng.close()


# =============================================================================
# fidelity (each perturbation against its definition; nominal against today's committed rows)
# =============================================================================


def _open_loop_y(env: ut.TrackingEnv, step_at: int, steps: int, action_y: float) -> np.ndarray:
    """The UAVs' true y after each control step when the action jumps from 0 to (action_y, 0) at step_at."""
    env.reset(seed=0)
    ys = []
    for k in range(steps):
        a = np.zeros((env.n, 2))
        a[:, 0] = action_y if k >= step_at else 0.0
        env.step(a)
        ys.append(env.quad.pos[:, 1].copy())
    return np.array(ys)


def test_fidelity_nominal_is_todays_simulator():
    # the committed PD rows (results/paper's baselines, made before fidelity.py existed) are flown again
    committed = [r for r in pack.run_rows(HERE / "results/paper")["baselines"]
                 if r["agent"] == "PD" and r["scenario"] == "fixed"]
    eps = sc.paper_test_episodes("fixed", len(committed), ut.EnvConfig())
    res = ut.evaluate(ut.pd_policy(ut.PDGains()), eps, sc.TEST_STEPS["fixed"], seed=sc.TEST_SEEDS["fixed"],
                      world=ladder.world(fd.Fidelity()))
    assert [f"{e:.4f}" for e in res["E"][:, 0]] == [r["E_y"] for r in committed]
    assert [f"{e:.4f}" for e in res["E_meas"][:, 1]] == [r["E_z_meas"] for r in committed]
    # a rung draws from generators of its own: the camera's stream is consumed exactly as in the nominal world
    states = []
    for rung in ("nominal", "realistic"):
        env = ut.TrackingEnv(4, eps if len(eps) == 4 else sc.paper_test_episodes("fixed", 4, ut.EnvConfig()),
                             world=ladder.world(rung))
        env.reset(seed=1)
        for _ in range(10):
            env.step(np.zeros((4, 2)))
        states.append(env.rng.bit_generator.state["state"]["state"])
    assert states[0] == states[1]


@pytest.mark.parametrize("latency_s", [0.05, 0.15])
def test_fidelity_delay_shifts_the_response_to_a_command_step_by_exactly_d(latency_s):
    # open loop (x and yaw gains 0, the action a step), so the response is the airframe's alone; the reference
    # is the nominal quad flown substep by substep with the command switched d later
    gains = ut.PDGains(kp=(0.0, 1.0, 1.0), kd=(0.0, 1.0, 1.0), kp_yaw=0.0)
    eps = sc.paper_test_episodes("fixed", 3, ut.EnvConfig())
    env = ut.TrackingEnv(3, eps, pd_gains=gains, max_steps=10 ** 6, world=ladder.world(fd.Fidelity(fd.Perception(latency_s=latency_s))))
    y = _open_loop_y(env, step_at=5, steps=15, action_y=0.5)
    cfg, quad = qd.QuadConfig(), qd.QuadState.hover(eps.drone_start)
    switch = int(round((0.5 + latency_s) / 0.01))                       # substep at which the command arrives
    ref = []
    for i in range(150):
        cmd = np.zeros((3, 3))
        cmd[:, 1] = 1.0 if i >= switch else 0.0                          # 0.5 x 2 m/s^2
        quad = qd.step(quad, cmd, np.zeros(3), 0.01, cfg)
        if (i + 1) % 10 == 0:
            ref.append(quad.pos[:, 1].copy())
    np.testing.assert_allclose(y, np.array(ref), atol=1e-12)
    undelayed = _open_loop_y(ut.TrackingEnv(3, eps, pd_gains=gains, max_steps=10 ** 6), 5, 15, 0.5)
    assert np.abs(y - undelayed).max() > 1e-3                            # the delay is really there
    if latency_s > 0.1:                                                  # the queue: a whole step of it
        whole = _open_loop_y(ut.TrackingEnv(3, eps, pd_gains=gains, max_steps=10 ** 6,
                                            world=ladder.world(fd.Fidelity(fd.Perception(latency_s=0.1)))), 5, 15, 0.5)
        np.testing.assert_allclose(whole[1:], undelayed[:-1], atol=1e-12)


def test_fidelity_gust_has_its_stationary_sigma_and_correlation_time():
    fid = fd.Fidelity(wind=fd.Wind(gust_sigma_mps=1.0, gust_tau_s=0.5))
    p = worlds.Perturbations(fid, 4000, fd.generators((0,)), dt_s=0.1)
    w = []
    for _ in range(60):
        w.append(p.gust.copy())
        p.advance()
    w = np.array(w)                                                      # (T, N, 3)
    assert abs(w[..., 0].std() - 1.0) < 0.03 and abs(w[..., 1].std() - 1.0) < 0.03
    assert abs(w[..., 2].std() - 0.5) < 0.015                            # MIL-F-8785C vertical ratio
    lag = 5                                                              # 0.5 s = tau: correlation e^-1
    r = np.mean(w[:-lag, :, 0] * w[lag:, :, 0]) / np.mean(w[..., 0] ** 2)
    assert abs(r - np.exp(-1)) < 0.03
    assert np.allclose(p.wind_accel(qd.QuadConfig()), 0.2 * p.gust)    # through the drag, k_d / m = 0.2 /s


def test_fidelity_constant_wind_gives_the_pd_its_offset_a_over_kp_and_the_pid_removes_it():
    # wind 1.5 m/s along +y: a = (k_d/m) w = 0.2 x 1.5 = 0.3 m/s^2; at rest kp y + a = 0, so y = -a / kp
    fid = fd.Fidelity(wind=fd.Wind(mean_mps=1.5, direction_rad=np.pi / 2))
    eps = sc.paper_test_episodes("fixed", 16, ut.EnvConfig())
    offset = lambda policy: ut.evaluate(policy, eps, 300, seed=1, world=ladder.world(fid),
                                        record=True)["series"]["true_rel"][-50:, :, 0].mean()
    assert abs(offset(ut.pd_policy(ut.PDGains())) - (-0.3 / 1.0)) < 0.01
    assert abs(offset(ut.pd_policy(ut.PDGains(kp=(1, 16, 16), kd=(1, 8, 8)))) - (-0.3 / 16)) < 0.005
    pid = baselines.PIDPolicy(baselines.PIDGains(kp=(1.0, 1.0), ki=(0.5, 0.5), kd=(1.0, 1.0)))
    assert abs(offset(pid)) < 0.01


def test_fidelity_odometry_bias_is_a_random_walk_with_variance_proportional_to_t():
    walk = 0.02                                                          # m/s per sqrt(s)
    p = worlds.Perturbations(fd.Fidelity(odometry=fd.Odometry(bias_walk_mps_sqrt_s=walk)), 8000, fd.generators((0,)), dt_s=0.1)
    var = {}
    for k in range(1, 101):
        p.advance()
        var[k] = p.odometry_bias.var(axis=0).mean()
    for k in (10, 100):                                                  # t = 1 s, 10 s
        assert abs(var[k] / (walk ** 2 * 0.1 * k) - 1) < 0.05
    noisy = worlds.Perturbations(fd.Fidelity(odometry=fd.Odometry(noise_mps=0.1)), 8000, fd.generators((1,)), dt_s=0.1)
    assert abs((noisy.odometry(np.zeros((8000, 3))).std()) - 0.1) < 0.003


def test_fidelity_dropout_rises_with_body_rate_as_stated():
    fid, f_px = fd.Fidelity(dropout=fd.Dropout(flight=True)), camera.CameraConfig().focal_px   # blur = f rate exposure
    law = fid.dropout
    rate = np.array([0.5, 1.0, 3.0, 5.0, 10.0]) / (f_px * 0.01)        # blur 0.5 .. 10 px at 10 ms
    p = fd.flight_miss_probability(rate, 0.0, 1.5, law, f_px)
    np.testing.assert_allclose(p, [0.0, 0.0, 0.5, 1.0, 1.0], atol=1e-12)   # ramp from 1 px to 5 px
    assert fd.flight_miss_probability(0.0, np.deg2rad(57.5), 1.5, law, f_px) == pytest.approx(0.5)
    assert fd.flight_miss_probability(0.0, 0.0, 3.75, law, f_px) == pytest.approx(0.5)
    pert = worlds.Perturbations(fid, 20000, fd.generators((0,)), dt_s=0.1)
    miss = pert.flight_miss(np.full(20000, rate[2]), np.zeros(20000), np.full(20000, 1.5), f_px)
    assert abs(miss.mean() - 0.5) < 0.015


def test_fidelity_calibrated_dropout_is_the_detector_law_in_the_apparent_cell_and_the_blur_in_cells():
    fid, cfg = fd.RUNGS["dropout_calibrated"].dropout, camera.CameraConfig()
    f_px, L = cfg.focal_px, cfg.tag_side_m
    cell = lambda r, a=0.0: f_px * L / 8 / r * np.cos(a)                   # one of the 8 x 8 cells, px
    assert fd.apparent_cell_px(2.0, np.deg2rad(60), f_px, L) == pytest.approx(cell(2.0, np.deg2rad(60)))
    mid = 0.5 * (fid.cell_ok_px + fid.cell_fail_px)                      # half way down the ramp: p = 0.5
    r_mid = f_px * L / 8 / mid
    assert fd.flight_miss_probability(0.0, 0.0, r_mid, fid, f_px, L) == pytest.approx(0.5)
    assert fd.flight_miss_probability(0.0, 0.0, 0.9 * f_px * L / 8 / fid.cell_ok_px, fid, f_px, L) == 0.0
    assert fd.flight_miss_probability(0.0, 0.0, 1.1 * f_px * L / 8 / fid.cell_fail_px, fid, f_px, L) == 1.0
    a_mid = np.arccos(mid / cell(1.5))                                   # the view angle alone, at 1.5 m
    assert fd.flight_miss_probability(0.0, a_mid, 1.5, fid, f_px, L) == pytest.approx(0.5)
    # blur of 1.905 cells at 1.5 m (5.08 px a cell) is half way between 1.50 and 2.31 cells
    assert cell(1.5) == pytest.approx(5.085, abs=1e-3)
    rate = 0.5 * (fid.blur_ok_cells + fid.blur_fail_cells) * cell(1.5) / (f_px * fid.exposure_s)
    assert fd.flight_miss_probability(rate, 0.0, 1.5, fid, f_px, L) == pytest.approx(0.5)
    # the blur is over the cell head-on: 40 deg off-axis (a 3.9 px cell, above cell_ok_px) it is still half way
    assert fd.flight_miss_probability(rate, np.deg2rad(40), 1.5, fid, f_px, L) == pytest.approx(0.5)
    # at 3 m the cell is half as wide: the same body rate is twice the cells, missed for sure
    assert fd.flight_miss_probability(rate, 0.0, 3.0, fid, f_px, L) == 1.0
    # today's ramps are unchanged by the flag's default: 3 px blur is half way from 1 to 5 px
    assert fd.flight_miss_probability(3.0 / (f_px * 0.01), 0.0, 1.5, fd.RUNGS["dropout_flight"].dropout, f_px) == 0.5


def test_fidelity_calibrated_pose_error_is_the_fitted_std_in_the_camera_frame():
    rung = fd.RUNGS["tag_pose_calibrated"]
    fid = rung.tag_pose
    a, b, c = fid.std_depth_abc
    assert fd.pose_std(1.5, fid.std_depth_abc) == pytest.approx(a + 1.5 * b + 2.25 * c)
    # the fit's values the docs quote: depth 3.1 / 13.9 mm at 1.5 / 3 m, lateral 1.6 mm at 5 m
    assert fd.pose_std([1.5, 3.0], fid.std_depth_abc) == pytest.approx([3.10e-3, 1.392e-2], rel=1e-3)
    assert fd.pose_std(5.0, fid.std_lateral_abc) == pytest.approx(1.644e-3, rel=1e-3)
    n = 3
    R = qd.rotation_matrix(np.zeros(n), np.zeros(n), np.array([0.0, np.pi / 2, 0.3]))
    rel = np.einsum("nij,j->ni", R, [1.5, 0.0, 0.0])                       # the tag 1.5 m along each optical axis
    err = fd.calibrated_pose_error(np.tile([1.0, 0.0, 0.0], (n, 1)), np.full(n, 1.5), fid, R, R, rel)
    # a unit draw along x is one depth std along the optical axis, in the world
    np.testing.assert_allclose(err, np.einsum("nij,j->ni", R, [fd.pose_std(1.5, fid.std_depth_abc), 0, 0]),
                               atol=1e-15)
    err = fd.calibrated_pose_error(np.tile([0.0, 0.0, 1.0], (n, 1)), np.full(n, 3.0), fid, R, R, rel)
    np.testing.assert_allclose(err, np.einsum("nij,j->ni", R, [0, 0, fd.pose_std(3.0, fid.std_lateral_abc)]),
                               atol=1e-15)
    # a misaligned camera and no noise: the error is the misalignment's, as R5's solver-based error gives it
    pos, tag = np.zeros((n, 3)) + [0.0, 0.0, 1.0], rel + [0.0, 0.0, 1.0]
    z, yaw = np.zeros(n), np.array([0.0, np.pi / 2, 0.3])
    (r, pt, y), R_cam = fd.camera_attitude(z, z, yaw, np.tile(np.deg2rad([1.0, -0.5, 0.7]), (n, 1)))
    pixels, _ = camera.tag_corner_pixels(pos, r, pt, y, tag, camera.CameraConfig())
    c = camera.CameraConfig()
    solver = fd.tag_pose_error(pixels, np.zeros((n, 4, 2)), R, R_cam, rel, c.focal_px, 320.0, 240.0, c.tag_side_m)
    mine = fd.calibrated_pose_error(np.zeros((n, 3)), np.full(n, 1.5), fid, R, R_cam, rel)
    np.testing.assert_allclose(mine, solver, atol=1e-12)
    assert np.abs(mine).max() > 0.01                                       # 1 deg at 1.5 m: > 1 cm
    # in the world: the measured pose's error has the fitted stds (no model noise on top), depth along x head-on
    n, cam_cfg = 4000, camera.CameraConfig(dropout_rate=0.0)                 # no channel misses
    world = ladder.world(dataclasses.replace(rung, tag_pose=dataclasses.replace(fid, misalignment_rad=0.0))).build(n, fd.generators((3,)), 0.1, qd.QuadConfig())
    tag, yaw = np.array([0.0, 0.0, 1.0]), 0.7                           # facing the tag along heading x, yawed
    start = qd.QuadState.hover(np.tile(tag - 1.5 * np.array([np.cos(yaw), np.sin(yaw), 0.0]), (n, 1)))
    start.yaw[:] = yaw
    quad = world.fly(start, np.zeros((n, 3)), np.zeros(n))
    meas, detected = world.camera_frame(camera.TagDetector(n, cam_cfg, np.random.default_rng(0)), quad, tag, 1)
    assert detected.all()
    std = (meas - qd.to_heading(tag - quad.pos, quad.yaw)).std(axis=0)
    np.testing.assert_allclose(std, [fd.pose_std(1.5, fid.std_depth_abc)] + [fd.pose_std(1.5, fid.std_lateral_abc)] * 2,
                               rtol=0.05)


def test_fidelity_refuses_a_pose_model_the_calibrated_law_or_a_real_detector_would_ignore():
    build = lambda f: ladder.world(f).build(2, fd.generators((1,)), 0.1, qd.QuadConfig())
    with pytest.raises(ValueError, match="corner_noise_px=0.5"):
        fd.TagPose(calibrated=True, corner_noise_px=0.5)
    with pytest.raises(ValueError, match="flight=True"):
        fd.Dropout(calibrated=True)
    with pytest.raises(ValueError, match=r"a real detector replaces the tag pose model and the flight's misses: set "
                                         r"tag_pose.misalignment_rad=0.01"):
        ladder.World(fd.Fidelity(tag_pose=fd.TagPose(misalignment_rad=0.01)), "mine", detector=lambda *a: None)
    with pytest.raises(ValueError, match="another airframe flies without the model's wind and thrust error"):
        ladder.World(fd.RUNGS["wind_1.0"], "mine", airframe=lambda: qd.step)
    assert isinstance(build(fd.RUNGS["tag_pose_calibrated"]), worlds.PerturbedWorld)   # misalignment is the law's own


def test_fidelity_calibrated_constants_are_the_committed_fit_of_the_detector_grid():
    fit = json.loads((HERE / "results" / "realparts" / "detector_fit.json").read_text())
    pose, f = fd.TagPose(), fd.Dropout()
    np.testing.assert_allclose(pose.std_lateral_abc, fit["lateral_std_m_abc"], rtol=5e-3)
    np.testing.assert_allclose(pose.std_depth_abc, fit["depth_std_m_abc"], rtol=5e-3)
    np.testing.assert_allclose((f.cell_ok_px, f.cell_fail_px), fit["apparent_cell_ok_fail_px"], rtol=5e-3)
    np.testing.assert_allclose((f.blur_ok_cells, f.blur_fail_cells), fit["blur_ok_fail_cells_with_apparent_cell"],
                               rtol=5e-3)


def test_fidelity_new_rungs_leave_the_randomised_arm_and_the_old_rungs_as_committed():
    # the committed randomised arm drew from these 20 rungs; a rung added later must not join its draw
    old = [*fd.RANDOMISED.rungs, "realistic"]
    assert list(fd.RUNGS)[:21] == old
    new_fields = [("tag_pose", f) for f in ("calibrated", "std_lateral_abc", "std_depth_abc")] + \
        [("dropout", f) for f in ("calibrated", "cell_ok_px", "cell_fail_px", "blur_ok_cells", "blur_fail_cells")]
    value = lambda fid, family, f: getattr(getattr(fid, family), f)
    assert all(value(fd.RUNGS[r], *nf) == value(fd.NOMINAL, *nf) for r in old for nf in new_fields)
    assert fd.RANDOMISED.rungs == ("nominal", "latency_50ms", "latency_100ms", "latency_150ms", "rate_5hz", "rate_2hz",
                                   "odometry_0.01", "odometry_0.05", "odometry_0.1", "wind_0.5", "wind_1.0", "wind_1.5",
                                   "autopilot_0.1", "autopilot_0.2", "autopilot_0.3", "tag_pose_0.3", "tag_pose_0.5",
                                   "tag_pose_1.0", "dropout_flight", "dropout_flight_slow")
    assert fd.RUNGS["autopilot_0.5"] == fd.Fidelity(autopilot=fd.Autopilot(tau_attitude_s=0.5))   # the stock autopilot's lag alone
    lags = json.loads((HERE / "results" / "realparts" / "engine_lags.json").read_text())
    assert round(lags["roll_lag_s"]["stock"], 1) == fd.RUNGS["autopilot_0.5"].autopilot.tau_attitude_s   # as measured
    assert fd.LADDER["autopilot"][-1] == "autopilot_0.5"
    calibrated = fd.RUNGS["realistic_calibrated"]
    assert dataclasses.replace(calibrated, tag_pose=fd.REALISTIC.tag_pose,
                               dropout=dataclasses.replace(calibrated.dropout, calibrated=False)) == fd.RUNGS["realistic"]
    assert calibrated.tag_pose == fd.TagPose(misalignment_rad=fd.REALISTIC.tag_pose.misalignment_rad, calibrated=True)


def test_camera_another_detectors_frame_through_channel_and_hold_keeps_the_channel_misses():
    cfg = camera.CameraConfig()
    n, tag = 2000, np.array([0.0, 0.0, 1.0])
    pos = np.tile(tag - [1.5, 0.0, 0.0], (n, 1))
    z = np.zeros(n)
    solved = (np.tile([1.0, 2.0, 3.0], (n, 1)), np.arange(n) % 2 == 0)       # another detector: half its frames
    det = camera.TagDetector(n, cfg, np.random.default_rng(0))
    det.reset(np.arange(n), np.zeros((n, 3)))
    ok = det.channel()                                                       # measure's draws, in its order:
    det.frame(pos, z, z, z, tag)                                             # the channel's, then the noise's
    meas, detected = det.hold(solved[0], ok & solved[1])
    assert not detected[1::2].any()                                          # its misses are misses
    assert abs(detected[0::2].mean() - (1 - cfg.p_good_to_bad)) < 0.03       # and the channel's on top (first frame)
    u = np.random.default_rng(0).random(n)                                   # the channel's first draw, exactly
    np.testing.assert_array_equal(detected, (u >= cfg.p_good_to_bad) & solved[1])
    np.testing.assert_array_equal(meas[detected], np.tile([1.0, 2.0, 3.0], (int(detected.sum()), 1)))   # no noise added
    np.testing.assert_array_equal(meas[~detected], 0.0)                      # a miss holds the last fix
    again = camera.TagDetector(n, cfg, np.random.default_rng(0))
    again.reset(np.arange(n), np.zeros((n, 3)))
    m_again, d_again = again.measure(pos, z, z, z, tag)
    assert again.rng.random() == det.rng.random()                            # the same draws are made
    composed = camera.TagDetector(n, cfg, np.random.default_rng(0))          # measure is those three calls
    composed.reset(np.arange(n), np.zeros((n, 3)))
    ok = composed.channel()
    noisy, seen = composed.frame(pos, z, z, z, tag)
    np.testing.assert_array_equal(composed.hold(noisy, ok & seen)[0], m_again)
    np.testing.assert_array_equal(ok & seen, d_again)


@pytest.mark.parametrize("rung, period", [("rate_5hz", 2), ("rate_2hz", 5)])
def test_fidelity_detection_rate_gives_frames_every_2_or_5_steps(rung, period):
    env = ut.TrackingEnv(16, sc.paper_test_episodes("fixed", 16, ut.EnvConfig()), world=ladder.world(rung))
    env.reset(seed=1)
    detected = []
    for _ in range(20):
        detected.append(env.step(np.zeros((16, 2)))[4]["detected"])
    detected = np.array(detected)                                        # (steps 1..20, N)
    frames = np.arange(1, 21) % period == 0
    assert not detected[~frames].any() and detected[frames].mean() > 0.7


def test_fidelity_tag_pose_depth_error_grows_with_range_squared():
    cam = camera.CameraConfig()
    rng = np.random.default_rng(0)
    std = {}
    for depth in (1.5, 3.0):
        rel = np.tile([depth, 0.0, 0.0], (20000, 1))
        z = np.zeros(20000)
        px, _ = camera.tag_corner_pixels(np.zeros((20000, 3)), z, z, z, rel, cam)
        R = qd.rotation_matrix(z, z, z)
        err = fd.tag_pose_error(px, 0.5 * rng.standard_normal(px.shape), R, R, rel, cam.focal_px,
                                320.0, 240.0, cam.tag_side_m)
        std[depth] = err.std(axis=0)
    assert std[3.0][0] / std[1.5][0] == pytest.approx(4.0, rel=0.05)     # depth: range^2
    assert std[3.0][1] / std[1.5][1] == pytest.approx(2.0, rel=0.05)     # lateral: range


def test_fidelity_bad_rung_names_the_value_and_the_rungs():
    with pytest.raises(ValueError, match="'lat_100'.*latency_100ms"):
        paper_tests.score(lambda s, O: np.zeros((len(s), 2)), 2, fidelity="lat_100")
    with pytest.raises(ValueError, match="multiple of the 0.01 s"):
        ut.TrackingEnv(1, sc.paper_test_episodes("fixed", 1, ut.EnvConfig()),
                       world=ladder.world(fd.Fidelity(fd.Perception(latency_s=0.055)))).reset(seed=0)


def test_fidelity_world_is_the_nominal_one_when_the_rung_is_and_draws_nothing_for_it():
    cfg = qd.QuadConfig()
    assert isinstance(ladder.world(fd.NOMINAL).build(3, None, 0.1, cfg), ut.NominalWorld)     # no generators needed
    rngs, fresh = fd.generators((5,)), fd.generators((5,))
    assert isinstance(ladder.world(fd.Randomised(("nominal",))).build(3, rngs, 0.1, cfg), ut.NominalWorld)
    fresh["rung"].integers(1)                                            # the rung drawn is all it consumed
    assert all(rngs[k].bit_generator.state == fresh[k].bit_generator.state for k in fd.STREAMS)
    w = ladder.world(fd.Randomised(("wind_1.0",))).build(3, rngs, 0.1, cfg)
    assert isinstance(w, worlds.PerturbedWorld) and w.fid == fd.RUNGS["wind_1.0"] and w.plant_cfg == cfg


def test_fidelity_action_history_appends_the_last_actions_newest_first():
    cfg = ut.EnvConfig(action_history=2)
    env = ut.TrackingEnv(2, sc.paper_test_episodes("fixed", 2, cfg), env_cfg=cfg)
    s, _ = env.reset(seed=0)
    assert s.shape == (2, 8) and not s[:, 4:].any() and ut.state_dim(cfg) == 8
    a1, a2 = np.array([[0.1, 0.2], [0.3, 0.4]]), np.array([[-0.5, 0.6], [0.7, -0.8]])
    env.step(a1)
    s = env.step(a2)[0]
    np.testing.assert_allclose(s[:, 4:], np.c_[a2, a1], atol=1e-6)
    assert ut.TrackingEnv(2, sc.paper_test_episodes("fixed", 2, cfg)).reset(seed=0)[0].shape == (2, 4)


def test_ranges_draw_is_the_hand_computed_world_of_a_seeded_generator():
    u = np.random.default_rng(7).random(11)               # the 11 uniforms a draw takes, in the fields' order
    f = ranges.Ranges().draw(np.random.default_rng(7))
    ap, pe, wi, od = f.autopilot, f.perception, f.wind, f.odometry
    assert ap.tau_attitude_s == pytest.approx(0.15 + 0.35 * u[0]) and ap.tau_thrust_s == pytest.approx(0.05 + 0.05 * u[1])
    assert ap.hover_thrust_error == pytest.approx(0.1 * u[2])
    assert pe.latency_s == pytest.approx(round(15 * u[3]) * 0.01)          # whole 10 ms substeps, 0-150 ms
    assert pe.detection_rate_hz == (10.0 if u[4] < 0.5 else 5.0)
    assert (wi.mean_mps, wi.gust_sigma_mps) == pytest.approx((1.5 * u[5], 1.5 * u[6]))
    assert wi.gust_tau_s == pytest.approx(0.3 + 0.7 * u[7])
    assert (od.noise_mps, od.bias_walk_mps_sqrt_s) == pytest.approx((0.1 * u[8], 0.02 * u[9]))
    assert f.tag_pose.misalignment_rad == pytest.approx(np.deg2rad(1.0) * u[10])
    assert f.tag_pose.calibrated and f.dropout.flight and f.dropout.calibrated         # the calibrated laws on
    # a degenerate range draws its one value; the latency is a whole number of substeps
    one = ranges.Ranges(tau_attitude_s=(0.3, 0.3), latency_s=(0.03, 0.03), detection_rates_hz=(5.0,))
    g = one.draw(np.random.default_rng(1))
    assert (g.autopilot.tau_attitude_s, g.perception.latency_s, g.perception.detection_rate_hz) == (0.3, pytest.approx(0.03), 5.0)
    with pytest.raises(ValueError, match=r"Ranges.latency_s must be a \(low, high\) pair with 0 <= low <= high, got \(0.2, 0.1\)"):
        ranges.Ranges(latency_s=(0.2, 0.1))


def test_ranges_world_draws_one_world_per_episode_key_whoever_flies_beside_it():
    cfg = qd.QuadConfig()
    w = ladder.world("ranges")
    alone = w.build(4, fd.generators((3,)), 0.1, cfg).fidelities
    assert len(set(alone)) == 4                                            # each episode a world of its own
    tiled = w.build(12, fd.generators((3,)), 0.1, cfg, keys=np.tile(np.arange(4), 3)).fidelities
    assert tiled == alone * 3                                              # equal keys meet equal worlds
    assert w.build(4, fd.generators((4,)), 0.1, cfg).fidelities != alone   # another seed, other worlds
    assert w.validation is w and w.random                                  # selection validates in the range itself
    # flown side by side, each copy's trajectory is the one it flies alone, to rounding (worlds.MixedWorld)
    eps = sc.paper_test_episodes("fixed", 3, ut.EnvConfig())
    pd = ut.pd_policy(ut.PDGains())
    one = ut.evaluate(pd, eps, 40, seed=5, world=w, draw_keys=np.arange(3))["E"]
    two = ut.evaluate(pd, sc.concat_episodes([eps] * 2), 40, seed=5, world=w, draw_keys=np.tile(np.arange(3), 2))["E"]
    np.testing.assert_allclose(two, np.r_[one, one], rtol=1e-12)
    assert not np.allclose(one, ut.evaluate(pd, eps, 40, seed=5, draw_keys=np.arange(3))["E"])   # not the paper's
    # the range reaches its worlds: the attitude lag a draw gives is the lag the episode's airframe flies
    mixed = w.build(2, fd.generators((3,)), 0.1, cfg)
    assert [g.plant_cfg.tau_attitude_s for _, g in mixed.groups] == [f.autopilot.tau_attitude_s for f in mixed.fidelities]


PINNED = ranges.Ranges(tau_attitude_s=(0.3, 0.3), tau_thrust_s=(0.08, 0.08), hover_thrust_error=(0.05, 0.05),
                       latency_s=(0.1, 0.1), detection_rates_hz=(5.0,), wind_mean_mps=(1.0, 1.0),
                       gust_sigma_mps=(0.0, 0.0), odometry_noise_mps=(0.05, 0.05),
                       odometry_bias_walk_mps_sqrt_s=(0.0, 0.0), camera_misalignment_rad=(0.0, 0.0))


def test_ranges_privileged_is_the_drawn_world_over_the_top_of_each_range():
    # Every range pinned: each static value over its range's top is 1 (a range pinned at 0 stays 0), the thrust
    # error carries the episode's sign, and the wind (mean 1 m/s, no gusts, scale 1 + 0 m/s) is a unit vector
    # in the horizontal plane in the episode's direction.
    w = worlds.World(PINNED, "pinned")
    assert w.privileged_dim == len(worlds.PRIVILEGED) == 14 and ladder.world("latency_100ms").privileged_dim is None
    mixed = w.build(6, fd.generators((3,)), 0.1, qd.QuadConfig())
    p = mixed.privileged()
    gains = np.array([g.perturb.thrust_gain[0] for _, g in mixed.groups])
    np.testing.assert_allclose(p[:, [0, 1, 3, 4, 5]], 1.0, rtol=1e-12)
    np.testing.assert_allclose(p[:, 2], (gains - 1.0) / 0.05, rtol=1e-12)
    assert set(np.round(p[:, 2], 12)) == {-1.0, 1.0}                       # both signs among six episodes
    np.testing.assert_array_equal(p[:, [6, 7, 10, 11, 12, 13]], 0.0)
    np.testing.assert_allclose(np.hypot(p[:, 8], p[:, 9]), 1.0, rtol=1e-12)
    assert len(set(np.round(p[:, 8], 9))) == 6                             # a direction per episode


def test_training_privileged_critic_stores_the_world_beside_each_state_and_the_actor_never_sees_it(monkeypatch):
    import training as trn
    from td3 import TD3, TD3Config
    made = []

    class Kept(TD3):                                  # the run's agent, kept to read its replay buffer
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr(trn, "TD3", Kept)
    tc = trn.TrainConfig(total_steps=300, pd_explr_stps=100, validate_every=300, n_validation=1, fidelity="pinned",
                         privileged_critic=True)
    gusty = dataclasses.replace(PINNED, gust_sigma_mps=(0.5, 0.5), odometry_bias_walk_mps_sqrt_s=(0.01, 0.01))
    trn.train("C", "F", 0, tc, TD3Config(hidden=16, batch_size=32), world=worlds.World(gusty, "pinned"))
    agent = made[0]
    sd = ut.state_dim(ut.EnvConfig())
    assert agent.actor.sizes[0] == sd and agent.critic.sizes[0] == sd + 14 + 2
    rows = agent.buffer.rows[:agent.buffer.count].numpy()
    assert agent.buffer.count == 300
    state, next_state = rows[:, :sd], rows[:, -14 - sd:-14]
    extra, next_extra = rows[:, sd:sd + 14], rows[:, -14:]
    for e in (extra, next_extra):                     # the pinned world's static values at s and at s'
        np.testing.assert_allclose(e[:, [0, 1, 3, 4, 5, 6]], 1.0, rtol=1e-6)
        np.testing.assert_allclose(np.abs(e[:, 2]), 1.0, rtol=1e-6)
    # the wind and bias now: s' of a transition is s of the next one while the episode goes on, and so is its
    # extra; within a transition they move (gusts, bias walk)
    goes_on = np.all(next_state[:-1] == state[1:], axis=1)
    assert goes_on.sum() > 250
    np.testing.assert_array_equal(next_extra[:-1][goes_on], extra[1:][goes_on])
    assert np.all(np.abs(next_extra[:, 8:] - extra[:, 8:]).max(axis=1) > 0)
    with pytest.raises(ValueError, match="privileged_critic needs a world"):
        trn.train("C", "F", 0, dataclasses.replace(tc, fidelity="latency_100ms"), world=ladder.world("latency_100ms"))
    with pytest.raises(TypeError, match="privileged_critic must be True or False"):
        trn.TrainConfig(privileged_critic="yes")


# =============================================================================
# ladder.detector (the real AprilTag detector behind the camera; its extras may be absent)
# =============================================================================

def _tag_poses(n: int, seed: int = 0):
    """n UAV poses 0.7-3 m in front of the tag at (0, 0, 1), a little off its normal and tilted."""
    rng = np.random.default_rng(seed)
    tag = np.array([0.0, 0.0, 1.0])
    r, a = rng.uniform(0.7, 3.0, n), rng.uniform(-0.5, 0.5, n)
    pos = tag - np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(-0.2, 0.2, n)], -1)
    roll, pitch = rng.uniform(-0.1, 0.1, (2, n))
    return pos, roll, pitch, a + rng.uniform(-0.1, 0.1, n), np.broadcast_to(tag, (n, 3))


def test_detector_homography_puts_the_corners_where_tag_camera_projects_them():
    from ladder import detector as real
    pos, roll, pitch, yaw, tag = _tag_poses(50)
    H = real.tag_homographies(qd.rotation_matrix(roll, pitch, yaw), tag - pos, camera.CameraConfig())
    unit = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)            # tag_camera's corner order
    mine = np.stack([real._apply(h, unit) for h in H])
    theirs, _ = camera.tag_corner_pixels(pos, roll, pitch, yaw, tag, camera.CameraConfig())
    assert np.abs(mine - theirs).max() < 0.01


def test_detector_blur_is_focal_times_rate_times_exposure_and_sets_the_sub_frames():
    from ladder import detector as real
    cfg, sensor = camera.CameraConfig(), real.Sensor()
    tag = np.array([0.0, 0.0, 1.0])
    Hs, blur = real._sub_frames(tag - [1.5, 0, 0], 0.0, 0.0, 0.0, tag, np.array([0, 0, 2.0]), np.zeros(3), cfg, sensor)
    # a yaw rate w sweeps a corner at angle t off the axis by f w T / cos^2 t; tan t = 0.08 / 1.5
    assert blur == pytest.approx(cfg.focal_px * 2.0 * sensor.exposure_s / np.cos(np.arctan(0.08 / 1.5)) ** 2, rel=1e-3)
    assert len(Hs) == math.ceil(blur / sensor.subframe_px)
    assert len(real._sub_frames(tag - [1.5, 0, 0], 0.0, 0.0, 0.0, tag, np.zeros(3), np.zeros(3), cfg, sensor)[0]) == 1


def test_detector_missing_extra_names_the_install_command(monkeypatch):
    from ladder import detector as real
    monkeypatch.setitem(sys.modules, "cv2", types.ModuleType("cv2"))        # whether OpenCV is installed or not
    monkeypatch.setitem(sys.modules, "pupil_apriltags", None)               # as if not installed
    with pytest.raises(ImportError, match=re.escape("pip install --no-deps -r requirements-real.txt")) as e:
        real.extras()
    assert "pupil_apriltags" in str(e.value)


def test_detector_tag_pattern_is_opencv_apriltag_36h11_id_0():
    cv2 = pytest.importorskip("cv2")
    from ladder import detector as real
    marker = cv2.aruco.generateImageMarker(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11), 0, 8,
                                           borderBits=1)
    assert np.array_equal(marker > 0, real.TAG_CELLS[1:9, 1:9])


def test_detector_is_freed_before_its_tag_family():
    # The C library's order (its destruction reads the family): pupil-apriltags' own __del__ frees the
    # family first, a use-after-free that aborts a later free ("corrupted size vs. prev_size").
    pytest.importorskip("pupil_apriltags")
    from ladder import detector as real
    det, calls = real._detector_class()(families="tag36h11", nthreads=1), []

    def recorded(fn):                     # the library's destructor, each call recorded by name
        def call(ptr):
            calls.append(fn.__name__)
            return fn(ptr)
        return call

    det._destroy = [(recorded(fn), ptr) for fn, ptr in det._destroy]
    del det
    gc.collect()
    assert calls == ["apriltag_detector_destroy", "tag36h11_destroy"]


def test_detector_noise_free_frames_give_tag_camera_corners_and_the_true_pose():
    pytest.importorskip("cv2")
    pytest.importorskip("pupil_apriltags")
    from ladder import detector as real
    cfg, sensor = camera.CameraConfig(), real.Sensor(noise_dn=0.0, defocus_sigma_px=0.0)
    pos, roll, pitch, yaw, tag = _tag_poses(3, seed=1)
    rng = np.random.default_rng(0)
    truth_px, _ = camera.tag_corner_pixels(pos, roll, pitch, yaw, tag, cfg)
    for i in range(3):
        f = real.frame(pos[i], roll[i], pitch[i], yaw[i], tag[i], rng, cfg, sensor)
        hits = real.apriltag_detector(sensor.quad_decimate, sensor.quad_sigma, sensor.refine_edges).detect(f["image"])
        assert [(h.tag_id, h.hamming) for h in hits] == [(0, 0)]              # the pattern decodes as id 0, no bit error
        assert np.abs(f["corners"] - truth_px[i]).max() < 0.3                 # order and half-pixel convention right
    meas, detected = real.measure(pos, roll, pitch, yaw, tag, rng, cfg, sensor)
    rel = tag - pos                                                          # TagDetector.measure's frame: heading
    heading = np.stack([np.cos(yaw) * rel[:, 0] + np.sin(yaw) * rel[:, 1],
                        -np.sin(yaw) * rel[:, 0] + np.cos(yaw) * rel[:, 1], rel[:, 2]], -1)
    assert detected.all() and (np.abs(meas - heading) < 0.01 * np.linalg.norm(rel, axis=1)[:, None]).all()   # 1 %


def test_detector_measure_is_deterministic_and_misses_a_tag_out_of_reach():
    pytest.importorskip("cv2")
    pytest.importorskip("pupil_apriltags")
    from ladder import detector as real
    tag = np.array([[0.0, 0.0, 1.0]] * 2)
    pos = np.array([[-1.5, 0.01, 0.98], [-20.0, 0.0, 1.0]])                # the second: 3 px wide, no decode
    z = np.zeros(2)
    runs = [real.measure(pos, z, z, z, tag, np.random.default_rng(5), body_rates_radps=[[0, 0.3, 0.5]] * 2)
            for _ in range(2)]
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    assert runs[0][1].tolist() == [True, False] and np.isnan(runs[0][0][1]).all()
    other = real.measure(pos, z, z, z, tag, np.random.default_rng(6), body_rates_radps=[[0, 0.3, 0.5]] * 2)[0]
    assert not np.array_equal(other[0], runs[0][0][0])                      # the pixel noise does enter


def test_detector_rung_without_the_extras_stops_the_study_naming_the_install_command(monkeypatch, capsys, tmp_path):
    from ladder import detector as real
    from experiments import fidelity as study
    monkeypatch.setitem(sys.modules, "cv2", None)                        # as if not installed
    with pytest.raises(ImportError, match=re.escape(real.INSTALL)):
        ladder.world(real.RUNG_NAME)                                     # the name gives the one error
    with pytest.raises(ImportError, match=re.escape(real.INSTALL)):
        paper_tests.score(lambda s, O: np.zeros((len(s), 2)), 1, fidelity=real.RUNG_NAME)
    with pytest.raises(files.UsageError, match=re.escape(real.INSTALL)):
        study.spec(real.RUNG_NAME)
    (tmp_path / "grid" / "runs").mkdir(parents=True)                     # a grid with no actors: nothing to fly
    out = tmp_path / "out"
    assert study.main(["--grid", str(tmp_path / "grid"), "--rungs", "nominal", real.RUNG_NAME, "--out", str(out)]) == 2
    assert real.INSTALL in capsys.readouterr().err                       # the extras are named first ...
    assert not out.exists()                                              # ... before any rung is flown or written
    assert study.spec("tag_pose_calibrated").fidelity is fd.RUNGS["tag_pose_calibrated"]


def test_engine_worlds_without_the_extras_name_the_install_command(monkeypatch):
    from ladder import engine
    monkeypatch.delitem(sys.modules, "PyFlyt", raising=False)
    monkeypatch.delitem(sys.modules, "PyFlyt.core", raising=False)
    monkeypatch.setitem(sys.modules, "PyFlyt", None)                     # as if not installed
    for name in ladder.ENGINES:
        with pytest.raises(ImportError, match=re.escape(engine.INSTALL)):
            ladder.world(name)


def test_realparts_counts_what_a_calibrated_rung_does_to_each_verdict(monkeypatch):
    from experiments import fidelity as study
    from experiments import realparts
    table = {"a": ("holds", "holds"), "b": ("inconclusive", "holds"), "c": ("does not hold", "inconclusive"),
             "d": ("holds", "does not hold"), "e": ("equivalent", "holds"), "f": ("n/a", "holds"),
             "g": ("does not hold", "does not hold")}
    monkeypatch.setattr(study, "verdict_of", lambda cells, claim: table[claim][cells])
    got = realparts.changes({"old": 0, "new": 1}, "old", "new", list(table))
    assert got == {"claims": 6, "same": 2, "decided": 1, "lost": 1, "reversed": 1, "other": 1}


def test_detector_window_finds_what_the_whole_image_finds():
    pytest.importorskip("cv2")
    pytest.importorskip("pupil_apriltags")
    from ladder import detector as real
    cfg = camera.CameraConfig()
    whole, win = real.Sensor(noise_dn=0.0), dataclasses.replace(real.RUNG_SENSOR, noise_dn=0.0)
    pos, roll, pitch, yaw, tag = _tag_poses(4, seed=2)
    for i in range(4):
        a, b = (real.frame(pos[i], roll[i], pitch[i], yaw[i], tag[i], np.random.default_rng(0), cfg, s, (0.2, 0.3, 0.4))
                for s in (whole, win))
        u0, v0, u1, v1 = real.window(real._sub_frames(pos[i], roll[i], pitch[i], yaw[i], tag[i], np.array([0.2, 0.3, 0.4]),
                                                      np.zeros(3), cfg, win)[0], cfg, win)
        assert u0 % 8 == v0 % 8 == 0 and b["image"].shape == (v1 - v0, u1 - u0)
        np.testing.assert_array_equal(a["image"][v0:v1, u0:u1], b["image"])   # the same pixels in the window
        # AprilTag's quad fit is not exactly translation-invariant: corners agree to its own noise (0.12 px)
        assert a["corners"] is not None and np.abs(a["corners"] - b["corners"]).max() < 0.2


def test_detector_rung_is_bit_identical_on_a_rerun_and_beside_another_policy():
    pytest.importorskip("cv2")
    pytest.importorskip("pupil_apriltags")
    rung = ladder.world("detector_apriltag")
    assert rung.detector is not None and rung.fidelity == fd.NOMINAL
    eps = sc.paper_test_episodes("square", 2, ut.EnvConfig())

    def fly(gains, world=rung):                  # one copy of the 2 episodes per gain, side by side (score_batch)
        k = len(gains)
        env = ut.TrackingEnv(2 * k, sc.concat_episodes([eps] * k), world=ladder.world(world), draw_keys=np.tile(np.arange(2), k))
        env.reset(seed=7)
        out = []
        for j in range(12):
            out.append(env.step(np.repeat(gains, 2)[:, None] * np.array([[0.3, -0.2]]) * (j % 3 - 1))[0].copy())
        return np.stack(out)
    one = fly([1.0])
    np.testing.assert_array_equal(one, fly([1.0]))
    assert not np.array_equal(one, fly([1.0], fd.NOMINAL))   # the detector is in the loop, not the camera model
    two = fly([1.0, 2.0, 1.0])
    np.testing.assert_array_equal(one, two[:, :2])     # an episode's frames do not depend on who flies beside it ...
    np.testing.assert_array_equal(one, two[:, 4:])     # ... nor on its place in the batch (seeded by its key)
    assert not np.array_equal(one, two[:, 2:4])
