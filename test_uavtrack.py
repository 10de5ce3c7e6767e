"""Tests for uavtrack: `pytest test_uavtrack.py`.

Every expected value below comes from somewhere other than the code under
test: numbers worked out by hand (shown in the comments), closed-form
responses (first-order lags, free fall, pinhole geometry, Markov-chain
statistics), simulations of a known truth (a true tie for the verdicts), or an
explicit second computation written out here (autograd for the hand-written
gradients).  No test re-computes a value by calling the same function it checks.

One file, as the layout fixes it, in sections that follow the modules in the
order of their layers (the world, the learner, training, the public faces, the
experiments package, the command line, and last the layers of the import graph
themselves); each test is named test_<module>_<behaviour>.  Shared functions and
the tiny training configuration TINY are at the top (the training section adds
SMALL_RUN, whose stage boundaries its tests read).
"""

from __future__ import annotations

import ast
import copy
import csv
import dataclasses
import hashlib
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import types
import warnings
from pathlib import Path
from statistics import NormalDist

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings, strategies as st

import baselines
import checkpoints
import fidelity as fd
import paper_tests
import protocols as pr
import quad_dynamics as qd
import rewards as rw
import run_experiments as rx
import scenarios as sc
import tag_camera as camera
import td3 as td3_module
import training as trn
import uavtrack as ut
import uavtrack_gym as ug
import worlds
from experiments import (benchmark, budget, calibration, claims, design, engine, engine_study, provenance, report,
                         pack, protocol_search, reproduce, sensitivity, stability, store, verdict_checks,
                         verdicts)
from experiments.reference_td3 import ReferenceTD3, load_stacked
from nets import Adam, StackedMLP
from td3 import ReplayBuffer, TD3, TD3Config

HERE = Path(__file__).resolve().parent


torch.set_num_threads(1)


G = 9.81  # m/s^2, written out independently of qd.GRAVITY_MPS2


def make_env(drone_start, moving=False, agent="MLAE", max_steps=200, **kw):
    cfg = ut.EnvConfig()
    start = np.atleast_2d(np.asarray(drone_start, float))
    eps = sc.fixed_episodes(start, cfg)
    eps.moving = moving
    env = ut.TrackingEnv(len(start), eps, rw.AGENTS[agent], max_steps=max_steps, **kw)
    return env


def run_cli(*args, cwd=None):
    return subprocess.run([sys.executable, str(HERE / "run_experiments.py"), *args], cwd=cwd,
                          capture_output=True, text=True, timeout=600)


TINY = trn.TrainConfig(total_steps=400, pd_explr_stps=150, validate_every=200, n_validation=4)


def synthetic_rows(errors: dict, n_episodes=20, seeds=(0, 1, 2)):
    """Rows of results.csv with E_y = E_z = the given value (+ small per-episode spread) per agent."""
    rng = np.random.default_rng(0)
    rows = []
    for agent, e in errors.items():
        trainings = ("-",) if agent in ("PD", "PD-tuned") else ("F", "FM")
        for t in trainings:
            for s in ((0,) if t == "-" else seeds):
                for sc in ("fixed", "square", "blinking"):
                    for i in range(n_episodes):
                        v = e + 0.1 * rng.standard_normal()
                        rows.append({"agent": agent, "training": t, "seed": s, "scenario": sc,
                                     "episode": i, "E_y": v, "E_z": v})
    return rows


def less_claim(a, b):
    return claims.Claim("t", "s", "less", ((a, "F", "fixed", "mean"), (b, "F", "fixed", "mean")))


# =============================================================================
# quad_dynamics
# =============================================================================

def test_quad_dynamics_hover_equilibrium_stays_put_for_5s():
    pos0 = np.array([[0.3, -1.2, 2.5], [0.0, 0.0, 1.0]])
    s = qd.QuadState.hover(pos0)
    cfg = qd.QuadConfig()
    zero_cmd = np.zeros((2, 3))
    for _ in range(50):                       # 50 control steps of 0.1 s = 5 s
        s = qd.step(s, zero_cmd, np.zeros(2), 0.1, cfg)
    np.testing.assert_allclose(s.pos, pos0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(s.vel, 0.0, rtol=0, atol=1e-9)
    for ang in (s.roll, s.pitch, s.yaw, s.yaw_rate):
        np.testing.assert_allclose(ang, 0.0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(s.thrust, G, rtol=0, atol=1e-9)   # hover thrust = g


def test_quad_dynamics_step_does_not_modify_input_state():
    s = qd.QuadState.hover([[0.0, 0.0, 1.0]])
    before = copy.deepcopy(s)
    qd.step(s, np.array([[1.0, -1.0, 0.5]]), np.array([0.3]), 0.5, qd.QuadConfig())
    for f in ("pos", "vel", "roll", "pitch", "yaw", "yaw_rate", "thrust"):
        np.testing.assert_array_equal(getattr(s, f), getattr(before, f))


def test_quad_dynamics_unrolled_substeps_equal_the_substep_loop():
    # qd.step computes its K substeps in closed form; here they are written as the plain loop:
    # exact first-order lags per substep, then semi-implicit Euler (velocity first, then position).
    cfg = qd.QuadConfig()
    rng = np.random.default_rng(0)
    n, dt, k_sub = 4, cfg.physics_dt_s, 10
    s0 = qd.QuadState(rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), 0.2 * rng.normal(size=n),
                      0.2 * rng.normal(size=n), rng.normal(size=n), rng.normal(size=n), 9.0 + rng.normal(size=n))
    cmd, yaw_cmd, wind = 3 * rng.normal(size=(n, 3)), rng.normal(size=n), 0.1 * rng.normal(size=(n, 3))
    thrust_sp, roll_sp, pitch_sp = qd.inverse_kinematics(cmd, cfg)
    pos, vel, roll, pitch = s0.pos.copy(), s0.vel.copy(), s0.roll.copy(), s0.pitch.copy()
    yaw, yaw_rate, thrust = s0.yaw.copy(), s0.yaw_rate.copy(), s0.thrust.copy()
    lag = lambda x, sp, tau: sp + (x - sp) * math.exp(-dt / tau)
    for _ in range(k_sub):
        roll, pitch = lag(roll, roll_sp, cfg.tau_attitude_s), lag(pitch, pitch_sp, cfg.tau_attitude_s)
        thrust, yaw_rate = lag(thrust, thrust_sp, cfg.tau_thrust_s), lag(yaw_rate, yaw_cmd, cfg.tau_yaw_rate_s)
        yaw = yaw + yaw_rate * dt
        body_z = np.stack([np.cos(yaw) * np.sin(pitch) * np.cos(roll) + np.sin(yaw) * np.sin(roll),
                           np.sin(yaw) * np.sin(pitch) * np.cos(roll) - np.cos(yaw) * np.sin(roll),
                           np.cos(pitch) * np.cos(roll)], axis=1)
        acc = body_z * thrust[:, None] - cfg.drag_coeff_kgps / cfg.mass_kg * vel + wind
        acc[:, 2] -= G
        vel = vel + acc * dt
        pos = pos + vel * dt
    s1 = qd.step(s0, cmd, yaw_cmd, k_sub * dt, cfg, wind_accel=wind)
    for got, want in ((s1.pos, pos), (s1.vel, vel), (s1.roll, roll), (s1.pitch, pitch), (s1.yaw, yaw),
                      (s1.yaw_rate, yaw_rate), (s1.thrust, thrust)):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_quad_dynamics_attitude_first_order_step_response():
    cfg = qd.QuadConfig()
    assert cfg.tau_attitude_s == 0.15 and cfg.physics_dt_s == 0.01
    a_x, a_y = 0.8, 1.0
    # f = (a_x, a_y, g) = (0.8, 1.0, 9.81), |f| = sqrt(0.64 + 1 + 96.2361) = 9.89323
    # tilt = atan(sqrt(1.64)/9.81) = 7.4 deg, well below the 25 deg limit.
    norm_f = math.sqrt(a_x ** 2 + a_y ** 2 + G ** 2)
    roll_sp = math.asin(-a_y / norm_f)        # = asin(-0.101079) = -0.101252 rad
    pitch_sp = math.atan2(a_x, G)             # = atan(0.081549)  =  0.081369 rad
    assert abs(roll_sp - (-0.101252)) < 1e-5 and abs(pitch_sp - 0.081369) < 1e-5
    s = qd.QuadState.hover([[0.0, 0.0, 1.0]])
    cmd = np.array([[a_x, a_y, 0.0]])
    s1 = qd.step(s, cmd, np.zeros(1), 0.15, cfg)           # exactly one tau (15 substeps)
    frac1 = 1.0 - math.exp(-1.0)                           # 0.6321206
    assert s1.roll[0] == pytest.approx(frac1 * roll_sp, rel=1e-6)
    assert s1.pitch[0] == pytest.approx(frac1 * pitch_sp, rel=1e-6)
    s2 = qd.step(s1, cmd, np.zeros(1), 0.15, cfg)          # two tau: 1 - e^-2 = 0.8646647
    assert s2.roll[0] == pytest.approx((1.0 - math.exp(-2.0)) * roll_sp, rel=1e-6)
    assert s2.pitch[0] == pytest.approx((1.0 - math.exp(-2.0)) * pitch_sp, rel=1e-6)


def test_quad_dynamics_thrust_and_yaw_rate_first_order_lags():
    cfg = qd.QuadConfig()
    assert cfg.tau_thrust_s == 0.05 and cfg.tau_yaw_rate_s == 0.05
    s = qd.QuadState.hover([[0.0, 0.0, 1.0]])
    # Vertical command +2 m/s^2: thrust set-point g + 2 = 11.81, hover thrust g.
    yaw_rate_cmd = 0.4
    s1 = qd.step(s, np.array([[0.0, 0.0, 2.0]]), np.array([yaw_rate_cmd]), 0.05, cfg)  # 5 substeps
    frac = 1.0 - math.exp(-1.0)
    # thrust = 9.81 + 2 * 0.6321206 = 11.074241
    assert s1.thrust[0] == pytest.approx(G + 2.0 * frac, rel=1e-9)
    assert s1.thrust[0] == pytest.approx(11.074241, abs=1e-6)
    assert s1.yaw_rate[0] == pytest.approx(yaw_rate_cmd * frac, rel=1e-9)
    # yaw integrates the lagged rate (rate first, then angle):
    # yaw_n = dt * cmd * sum_{k=1..n} (1 - q^k) = dt*cmd*(n - q (1 - q^n)/(1 - q)), q = e^{-dt/tau}
    q, n, dt = math.exp(-0.2), 5, 0.01
    yaw_expected = dt * yaw_rate_cmd * (n - q * (1 - q ** n) / (1 - q))
    assert s1.yaw[0] == pytest.approx(yaw_expected, rel=1e-9)
    # attitude untouched by a purely vertical command
    assert s1.roll[0] == 0.0 and s1.pitch[0] == 0.0


def test_quad_dynamics_free_fall_semi_implicit_euler():
    # thrust_max 0: whatever the IK asks, no thrust; no drag.
    cfg = qd.QuadConfig(drag_coeff_kgps=0.0, thrust_max_mps2=0.0)
    z0 = 100.0
    s = qd.QuadState.hover([[1.0, 2.0, z0]])
    s.thrust[:] = 0.0
    cmd = np.array([[0.0, 0.0, -G]])
    dt = cfg.physics_dt_s
    n = 0
    for _ in range(50):                               # 50 x 0.1 s = 5 s
        s = qd.step(s, cmd, np.zeros(1), 0.1, cfg)
        n += 10
        t = n * dt
        # v_n = -g dt n ; z_n = z0 - g dt^2 (1 + 2 + ... + n) = z0 - g dt^2 n(n+1)/2
        z_n = z0 - G * dt ** 2 * n * (n + 1) / 2
        assert s.pos[0, 2] == pytest.approx(z_n, abs=1e-9)
        assert s.vel[0, 2] == pytest.approx(-G * dt * n, abs=1e-9)
        # against the continuous z0 - g t^2/2 the error is exactly g dt t / 2
        err = abs(s.pos[0, 2] - (z0 - G * t ** 2 / 2))
        assert err <= G * dt * t / 2 + 1e-9
        assert err == pytest.approx(G * dt * t / 2, abs=1e-9)
    # n = 500: z = 100 - 9.81e-4 * 500*501/2 = 100 - 9.81e-4 * 125250 = 100 - 122.87025 = -22.87025
    assert s.pos[0, 2] == pytest.approx(-22.87025, abs=1e-9)
    np.testing.assert_allclose(s.pos[0, :2], [1.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(s.vel[0, :2], 0.0, atol=1e-12)


def test_quad_dynamics_ik_never_commands_downward_thrust():
    # accel z = -5 g asks for f_z = -4 g: the IK clamps to a tiny positive thrust, level.
    thrust, roll, pitch = qd.inverse_kinematics(np.array([[0.0, 0.0, -5 * G]]), qd.QuadConfig())
    assert 0.0 <= thrust[0] <= 1e-5
    assert roll[0] == 0.0 and pitch[0] == 0.0


def test_quad_dynamics_tilt_limit_on_huge_horizontal_command():
    cfg = qd.QuadConfig()
    cmds = np.array([[100.0, 0.0, 0.0], [0.0, -100.0, 0.0], [300.0, 400.0, 0.0], [-50.0, 50.0, 0.0]])
    thrust, roll, pitch = qd.inverse_kinematics(cmds, cfg)
    # body z in the heading frame (ZYX, yaw 0): (sin p cos r, -sin r, cos p cos r)
    bz = np.stack([np.sin(pitch) * np.cos(roll), -np.sin(roll), np.cos(pitch) * np.cos(roll)], 1)
    tilt = np.arccos(bz[:, 2])
    np.testing.assert_allclose(tilt, np.deg2rad(25.0), rtol=0, atol=1e-12)
    # horizontal thrust points along the command
    direction = bz[:, :2] / np.linalg.norm(bz[:, :2], axis=1, keepdims=True)
    np.testing.assert_allclose(direction, cmds[:, :2] / np.linalg.norm(cmds[:, :2], axis=1, keepdims=True),
                               atol=1e-12)
    # the vertical part stays g: thrust = g / cos 25 deg = 10.824137
    np.testing.assert_allclose(thrust, 10.824137, atol=1e-6)


def test_quad_dynamics_thrust_limit_on_huge_upward_command():
    cfg = qd.QuadConfig()
    thrust, roll, pitch = qd.inverse_kinematics(np.array([[0.0, 0.0, 100.0], [20.0, 0.0, 100.0]]), cfg)
    np.testing.assert_array_equal(thrust, [cfg.thrust_max_mps2, cfg.thrust_max_mps2])
    assert cfg.thrust_max_mps2 == pytest.approx(2 * G)           # 19.62
    assert roll[0] == 0.0 and pitch[0] == 0.0
    assert pitch[1] == pytest.approx(math.atan2(20.0, 109.81))   # 10.3 deg: below the tilt limit, kept


def test_quad_dynamics_heading_frame_command_accelerates_along_heading():
    # No drag.  A 1 m/s^2 command in the heading frame, held 3 s.  Once the lags have settled the
    # thrust vector is (1, 0, g) in the heading frame, so the horizontal acceleration is 1 along the
    # commanded heading axis.  The pitch lag (tau 0.15 s) costs about tau of the ramp:
    # speed ~ 1 * (3 - 0.15) = 2.85 m/s (the 0.05 s thrust lag only changes T by 0.5 %).
    cfg = qd.QuadConfig(drag_coeff_kgps=0.0)
    cases = [  # yaw, heading-frame command, world direction expected
        (0.0, (1.0, 0.0), (1.0, 0.0)),
        (0.0, (0.0, 1.0), (0.0, 1.0)),                    # a_y left -> world +y
        (math.pi / 2, (1.0, 0.0), (0.0, 1.0)),            # facing +y: forward is world +y
        (math.pi / 2, (0.0, 1.0), (-1.0, 0.0)),           # facing +y: left is world -x
        (math.pi / 4, (1.0, 0.0), (math.sqrt(0.5), math.sqrt(0.5))),
    ]
    for yaw, (ax, ay), (ex, ey) in cases:
        s = qd.QuadState.hover([[0.0, 0.0, 1.0]])
        s.yaw[:] = yaw
        s = qd.step(s, np.array([[ax, ay, 0.0]]), np.zeros(1), 3.0, cfg)
        np.testing.assert_allclose(s.vel[0, :2], [2.85 * ex, 2.85 * ey], atol=0.03, err_msg=str(yaw))
        assert abs(s.vel[0, 2]) < 0.05          # the vertical part of the thrust still balances g
        assert s.yaw[0] == pytest.approx(yaw, abs=1e-12)


def test_quad_dynamics_one_vehicle_equals_row_of_1000_vehicle_batch():
    rng = np.random.default_rng(42)
    n = 1000
    cfg = qd.QuadConfig()
    s = qd.QuadState(
        pos=rng.normal(size=(n, 3)), vel=rng.normal(size=(n, 3)),
        roll=rng.uniform(-0.3, 0.3, n), pitch=rng.uniform(-0.3, 0.3, n),
        yaw=rng.uniform(-np.pi, np.pi, n), yaw_rate=rng.normal(size=n),
        thrust=rng.uniform(5, 15, n))
    singles = [s.index(np.array([i])) for i in range(n)]
    for _ in range(2):
        cmd = rng.uniform(-6, 6, (n, 3))
        yaw_cmd = rng.uniform(-1, 1, n)
        wind = rng.normal(scale=0.5, size=(n, 3))
        s = qd.step(s, cmd, yaw_cmd, 0.1, cfg, wind_accel=wind)
        singles = [qd.step(singles[i], cmd[i:i + 1], yaw_cmd[i:i + 1], 0.1, cfg,
                           wind_accel=wind[i:i + 1]) for i in range(n)]
    for f in ("pos", "vel", "roll", "pitch", "yaw", "yaw_rate", "thrust"):
        stacked = np.concatenate([getattr(x, f) for x in singles], axis=0)
        np.testing.assert_allclose(stacked, getattr(s, f), rtol=0, atol=1e-12, err_msg=f)


# =============================================================================
# experiments.engine (quad_dynamics' interface flown by a rigid-body engine; skipped without the extras)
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
    with pytest.raises(ValueError, match="wind_accel"):
        engine.Engine().step(s, np.zeros((1, 3)), np.zeros(1), 0.1, qd.QuadConfig(), wind_accel=np.zeros((1, 3)))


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
    env = ut.TrackingEnv(1, sc.paper_test_episodes("fixed", 1, ut.EnvConfig()), airframe=eng.step)
    env.reset(seed=0)
    env.step(np.zeros((1, 2)))
    assert eng.control_steps == 12                                   # one 0.1 s env step flown by the engine
    point_mass = ut.TrackingEnv(1, sc.paper_test_episodes("fixed", 1, ut.EnvConfig()))
    point_mass.reset(seed=0)
    point_mass.step(np.zeros((1, 2)))
    assert eng.control_steps == 12                                   # ... and no other env's
    eng.close()


# =============================================================================
# tag_camera
# =============================================================================

F_PX = 381.3611496          # 320 / tan(40 deg) = 320 / 0.8390996 px


def _vis(tag, drone=(0.0, 0.0, 0.0), roll=0.0, pitch=0.0, yaw=0.0, cfg=camera.CameraConfig()):
    return bool(camera.tag_visible(np.array([drone], float), np.array([roll]), np.array([pitch]),
                               np.array([yaw]), np.array([tag], float), cfg)[0])


def _run_detector(cfg, n, steps, dist=1.5, seed=0, yaw=0.0):
    rng = np.random.default_rng(seed)
    det = camera.TagDetector(n, cfg, rng)
    drone = np.zeros((n, 3))
    tag = np.tile([dist * math.cos(yaw), dist * math.sin(yaw), 0.0], (n, 1))
    z, yaw_arr = np.zeros(n), np.full(n, yaw)
    assert camera.tag_visible(drone, z, z, yaw_arr, tag, cfg).all()     # always geometrically visible
    det.reset(np.arange(n), np.tile([dist, 0.0, 0.0], (n, 1)))
    meas = np.empty((steps, n, 3))
    hit = np.empty((steps, n), bool)
    for t in range(steps):
        meas[t], hit[t] = det.measure(drone, z, z, yaw_arr, tag)
    return meas, hit


def test_tag_camera_focal_length_by_hand():
    assert camera.CameraConfig().focal_px == pytest.approx(F_PX, rel=1e-9)


def test_tag_camera_pinhole_projection_by_hand():
    uv = camera.project(np.array([[1.5, 0.3, 0.2], [2.0, -0.5, -0.4]]), camera.CameraConfig())
    # u = 320 - 381.36115 * 0.3/1.5 = 320 - 76.27223 = 243.72777
    # v = 240 - 381.36115 * 0.2/1.5 = 240 - 50.84815 = 189.15185
    np.testing.assert_allclose(uv[0], [243.72777, 189.15185], atol=1e-4)
    # right of and below the axis: u = 320 + 381.36115*0.25 = 415.34029, v = 240 + 381.36115*0.2 = 316.27223
    np.testing.assert_allclose(uv[1], [415.34029, 316.27223], atol=1e-4)


def test_tag_camera_tag_visible_straight_ahead():
    # level drone at origin, tag 1.5 m ahead: apparent side 381.36*0.16/1.5 = 40.7 px
    assert _vis((1.5, 0.0, 0.0))


def test_tag_camera_tag_outside_horizontal_fov_not_visible():
    # half hfov 40 deg.  y = 1.0: far corner at atan(1.08/1.5) = 35.8 deg -> u = 320-274.6 = 45 px: visible.
    assert _vis((1.5, 1.0, 0.0))
    assert _vis((1.5, -1.0, 0.0))
    # y = 1.5: 45 deg off axis -> outside.
    assert not _vis((1.5, 1.5, 0.0))
    assert not _vis((1.5, -1.5, 0.0))


def test_tag_camera_tag_outside_vertical_fov_not_visible():
    # level drone, tag 1.5 m ahead at height z: its top corners at z + 0.08 project to
    # v = 240 - 381.36115 (z + 0.08) / 1.5, inside the image while v >= 0, i.e. z <= 240 * 1.5 / 381.36115 - 0.08
    # = 0.94399 - 0.08 = 0.86399 m; the bottom edge is the mirror image (v <= 480 while z >= -0.86399 m).
    assert _vis((1.5, 0.0, 0.86)) and _vis((1.5, 0.0, -0.86))
    assert not _vis((1.5, 0.0, 0.87)) and not _vis((1.5, 0.0, -0.87))
    # a positive (nose-down) pitch turns the view down, so the tag leaves through the top sooner;
    # pitching the nose up by 5 deg brings the tag at 0.87 m back inside.
    assert _vis((1.5, 0.0, 0.87), pitch=-np.deg2rad(5.0))
    assert not _vis((1.5, 0.0, 0.80), pitch=np.deg2rad(5.0))


def test_tag_camera_tag_range_limits():
    cfg = camera.CameraConfig(min_tag_px=1.0)          # isolate range from apparent size
    assert _vis((5.9, 0.0, 0.0), cfg=cfg)
    assert not _vis((6.1, 0.0, 0.0), cfg=cfg)      # range_max 6 m
    # 0.25 m ahead: corners at 381.36*0.08/0.25 = 122 px from centre (inside the image), but < range_min 0.3 m
    assert not _vis((0.25, 0.0, 0.0), cfg=cfg)
    assert _vis((0.35, 0.0, 0.0), cfg=cfg)


def test_tag_camera_tag_too_small_in_image_not_visible():
    # at 1.5 m the 0.16 m tag spans 381.36115 * 0.16 / 1.5 = 40.68 px
    assert _vis((1.5, 0.0, 0.0), cfg=camera.CameraConfig(min_tag_px=40.0))
    assert not _vis((1.5, 0.0, 0.0), cfg=camera.CameraConfig(min_tag_px=41.0))
    # a 0.02 m tag spans 5.08 px < 10 px default
    assert not _vis((1.5, 0.0, 0.0), cfg=camera.CameraConfig(tag_side_m=0.02))


def test_tag_camera_tag_behind_camera_not_visible_and_yaw_turns_camera():
    assert not _vis((-1.5, 0.0, 0.0))
    # tag at (1.0, 1.2, 0): bearing atan2(1.2, 1.0) = 50.2 deg > 40 deg half-FOV at yaw 0 ...
    assert not _vis((1.0, 1.2, 0.0))
    # ... but centred once the camera is yawed to 50.2 deg (the tag, facing -x, is seen at 50 deg
    # incidence: horizontal side ~ 381*0.16*cos(50.2 deg)/1.56 = 25 px >= 10 px)
    assert _vis((1.0, 1.2, 0.0), yaw=math.atan2(1.2, 1.0))
    # the tag faces -x: looking along +y at it, it is edge-on (zero apparent width): not detectable
    assert not _vis((0.0, 1.5, 0.0), yaw=math.pi / 2)


def test_tag_camera_pitch_moves_tag_out_of_image():
    tag = (1.5, 0.0, 0.6)
    # level: top corner z = 0.68 -> v = 240 - 381.36*0.68/1.5 = 67 px: visible
    assert _vis(tag)
    # pitch +15 deg (nose down; ZYX: body x = (cos p, 0, -sin p)).  Body coords of the
    # top corner (1.5, ., 0.68): x_b = 1.5 cos15 - 0.68 sin15 = 1.2729,
    # z_b = 1.5 sin15 + 0.68 cos15 = 1.0450 -> v = 240 - 381.36*1.045/1.2729 = -73 px: out.
    assert not _vis(tag, pitch=np.deg2rad(15.0))
    # pitch -15 deg (nose up): z_b = -0.3882 + 0.6568 = 0.2686, x_b = 1.6249 -> v = 177 px: in.
    assert _vis(tag, pitch=np.deg2rad(-15.0))


def test_tag_camera_roll_moves_off_centre_tag_out_of_image():
    tag = (1.5, 0.7, 0.5)          # up and to the left; corners y in [0.62, 0.78], z in [0.42, 0.58]
    # level: worst corners u = 320 - 381.36*0.78/1.5 = 121.7, v = 240 - 381.36*0.58/1.5 = 92.5: visible
    assert _vis(tag)
    # roll -45 deg: body (y, z) = 0.7071 (y - z, y + z); corner (0.78, 0.58) has z_b = 0.9617
    # -> v = 240 - 381.36*0.9617/1.5 = -4.5 px: out of the image.
    assert not _vis(tag, roll=np.deg2rad(-45.0))
    # roll +45 deg: body (y, z) = 0.7071 (y + z, z - y): y_b <= 0.9617 -> u >= 75.5 px,
    # z_b in [-0.255, -0.028] -> v in [244.7, 304.7]: visible.
    assert _vis(tag, roll=np.deg2rad(45.0))


def test_tag_camera_tag_visible_is_vectorised():
    tags = np.array([[1.5, 0, 0], [1.5, 1.5, 0], [-1.5, 0, 0], [1.5, 0.7, 0.5]], float)
    z = np.zeros(4)
    roll = np.array([0.0, 0.0, 0.0, np.deg2rad(-45.0)])
    vis = camera.tag_visible(np.zeros((4, 3)), roll, z, z, tags, camera.CameraConfig())
    np.testing.assert_array_equal(vis, [True, False, False, False])


@pytest.mark.parametrize("rate,burst", [(0.10, 3.0), (0.25, 5.0)])
def test_tag_camera_detector_dropout_rate_and_burst_length(rate, burst):
    cfg = camera.CameraConfig(dropout_rate=rate, dropout_mean_burst=burst)
    n, steps, burn = 2000, 300, 30
    _, hit = _run_detector(cfg, n, steps)
    miss = ~hit[burn:]                       # drop the start-up transient (chain starts Good)
    # stationary miss rate of the Gilbert-Elliott chain = rate
    assert miss.mean() == pytest.approx(rate, rel=0.04)
    # burst = run of consecutive misses; count only runs that start and end inside the window
    pad = np.pad(miss.T.astype(np.int8), ((0, 0), (1, 1)))
    d = np.diff(pad, axis=1)
    starts, ends = np.argwhere(d == 1), np.argwhere(d == -1)   # row-major: they pair up
    assert (starts[:, 0] == ends[:, 0]).all()
    lengths = ends[:, 1] - starts[:, 1]
    complete = (starts[:, 1] > 0) & (ends[:, 1] < miss.shape[0])
    assert complete.sum() > 5000
    assert lengths[complete].mean() == pytest.approx(burst, rel=0.04)
    # bursts are geometric in length: P(length = 1) = 1/burst
    assert np.mean(lengths[complete] == 1) == pytest.approx(1.0 / burst, rel=0.06)


def test_tag_camera_detector_holds_last_measurement_on_miss():
    cfg = camera.CameraConfig(dropout_rate=0.3, dropout_mean_burst=2.0)
    meas, hit = _run_detector(cfg, 50, 200, seed=3)
    prev = np.concatenate([np.tile([[[1.5, 0.0, 0.0]]], (1, 50, 1)), meas[:-1]])  # reset value first
    assert (~hit).sum() > 1000 and hit.sum() > 1000
    np.testing.assert_array_equal(meas[~hit], prev[~hit])       # held exactly on a miss
    assert np.all(np.any(meas[hit] != prev[hit], axis=1))       # fresh noisy fix on a hit


def test_tag_camera_detector_noise_grows_with_distance():
    cfg = camera.CameraConfig(dropout_rate=0.0)                   # never drops
    for dist, sigma in [(1.5, 0.002 + 0.002 * 1.5), (4.0, 0.002 + 0.002 * 4.0)]:   # 0.005, 0.010 m
        meas, hit = _run_detector(cfg, 2000, 40, dist=dist, seed=5)
        assert hit.all()
        err = meas - np.array([dist, 0.0, 0.0])
        np.testing.assert_allclose(err.reshape(-1, 3).mean(axis=0), 0.0, atol=0.1 * sigma)
        np.testing.assert_allclose(err.reshape(-1, 3).std(axis=0), sigma, rtol=0.03)


def test_tag_camera_detector_measurement_is_in_heading_frame():
    # drone yawed 0.6 rad (34.4 deg) looking at a tag 2 m away along that bearing, at world
    # (2 cos 0.6, 2 sin 0.6, 0) = (1.6507, 1.1293, 0): heading-frame relative position (2, 0, 0)
    cfg = camera.CameraConfig(dropout_rate=0.0)
    meas, hit = _run_detector(cfg, 500, 4, dist=2.0, seed=7, yaw=0.6)
    assert hit.all()
    np.testing.assert_allclose(meas.reshape(-1, 3).mean(axis=0), [2.0, 0.0, 0.0], atol=1e-3)


# =============================================================================
# rewards
# =============================================================================

# An explicit config so the normalisers are obvious:
#   R_p = 1^2 + 1^2 = 2, R_v = 2 * 1^2 = 2, R_a = 2 * 2^2 = 8.
RCFG = rw.RewardConfig(w_p=1.0, w0_v=0.5, w0_a=0.25, max_rel_pos_m=(1.0, 1.0),
                       max_rel_vel_mps=1.0, max_rel_acc_mps2=2.0,
                       frame_half_widths_m=(0.4, 0.2, 0.1, 0.05, 0.025),
                       frame_bonuses=(20.0, 40.0, 60.0, 80.0, 100.0))


P = np.array([[0.5, 0.5]])     # r_p = 0.5 / 2 = 0.25


V = np.array([[0.6, 0.8]])     # |v| = 1, r_v = 1 / 2 = 0.5


A = np.array([[1.2, 1.6]])     # |a| = 2, r_a = 4 / 8 = 0.5


def test_rewards_normalisers():
    assert (RCFG.R_p, RCFG.R_v, RCFG.R_a) == (2.0, 2.0, 8.0)


def test_rewards_normalised_terms_eq2_to_4_and_clipping():
    r_p, r_v, r_a = rw.normalised_terms(P, V, A, RCFG)
    np.testing.assert_allclose([r_p[0], r_v[0], r_a[0]], [0.25, 0.5, 0.5], rtol=1e-12)
    # beyond the maxima: (2, 0) -> 4/2 = 2 -> 1; (0, 3) vel -> 9/2 -> 1; (0, 4) acc -> 16/8 = 2 -> 1
    r_p, r_v, r_a = rw.normalised_terms(np.array([[2.0, 0.0], [1.0, 1.0]]),
                                        np.array([[0.0, 3.0], [1.0, 1.0]]),
                                        np.array([[0.0, 4.0], [2.0, 2.0]]), RCFG)
    np.testing.assert_array_equal(r_p, [1.0, 1.0])     # (1, 1) is exactly the maximum: 2/2 = 1
    np.testing.assert_array_equal(r_v, [1.0, 1.0])
    np.testing.assert_array_equal(r_a, [1.0, 1.0])


def test_rewards_eq1_classical_reward_C():
    # r = -(1 * 0.25 + 0.5 * 0.5 + 0.25 * 0.5) = -(0.25 + 0.25 + 0.125) = -0.625
    r = rw.reward(P, V, A, rw.AGENTS["C"], 1, RCFG)
    assert r[0] == pytest.approx(-0.625, rel=1e-12)


def test_rewards_eq5_6_exponential_weights_E():
    w_v, w_a = rw.weights(V, A, True, RCFG)
    # w_v = 0.5 e^{-|v|} = 0.5 e^{-1} = 0.18393972 ; w_a = 0.25 e^{-|a|} = 0.25 e^{-2} = 0.03383382
    assert w_v[0] == pytest.approx(0.18393972, rel=1e-7)
    assert w_a[0] == pytest.approx(0.03383382, rel=1e-7)
    w_v, w_a = rw.weights(V, A, False, RCFG)
    assert (w_v[0], w_a[0]) == (0.5, 0.25)
    # CE: r = -(0.25 + 0.18393972*0.5 + 0.03383382*0.5) = -(0.25 + 0.09196986 + 0.01691691) = -0.35888677
    r = rw.reward(P, V, A, rw.AGENTS["CE"], 1, RCFG)
    assert r[0] == pytest.approx(-0.35888677, rel=1e-7)
    assert r[0] == pytest.approx(-(0.25 + 0.5 * math.exp(-1) * 0.5 + 0.25 * math.exp(-2) * 0.5), rel=1e-12)
    # the norm is Euclidean over (y, z): v = (0.3, 0.4) -> |v| = 0.5 -> w_v = 0.5 e^{-0.5} = 0.30326533
    w_v, _ = rw.weights(np.array([[0.3, -0.4]]), A, True, RCFG)
    assert w_v[0] == pytest.approx(0.30326533, rel=1e-7)


@pytest.mark.parametrize("y,z,bonus", [
    (0.0, 0.0, 100.0),        # centre: innermost frame f_5
    (0.01, -0.02, 100.0),     # |.| <= 0.025
    (0.04, 0.04, 80.0),       # inside f_4 (0.05), outside f_5
    (0.0, 0.07, 60.0),        # f_3 (0.1)
    (-0.15, 0.15, 40.0),      # f_2 (0.2)
    (0.3, 0.0, 20.0),         # f_1 (0.4)
    (0.35, 0.35, 20.0),       # square frames: max(|y|,|z|) = 0.35 <= 0.4 although the radius is 0.49
    (0.2, 0.0, 40.0),         # on the edge of f_2 counts as inside
    (0.0, -0.4, 20.0),        # on the edge of f_1
    (0.025, 0.025, 100.0),    # corner of f_5
    (0.41, 0.0, 0.0),         # outside all frames
    (0.3, 0.5, 0.0),
])
def test_rewards_eq7_achievement_bonus(y, z, bonus):
    assert rw.achievement_bonus(np.array([[y, z]]), RCFG)[0] == bonus


def test_rewards_eq7_bonus_added_for_A_agents():
    p = np.array([[0.04, 0.04]])                    # r_p = 0.0032/2 = 0.0016, bonus 80
    v = np.zeros((1, 2))
    a = np.zeros((1, 2))
    assert rw.reward(p, v, a, rw.AGENTS["CA"], 1, RCFG)[0] == pytest.approx(80.0 - 0.0016, rel=1e-12)
    assert rw.reward(p, v, a, rw.AGENTS["C"], 1, RCFG)[0] == pytest.approx(-0.0016, rel=1e-12)
    # vectorised: three points, three bonuses
    pts = np.array([[0.0, 0.0], [0.3, 0.0], [0.9, 0.0]])
    np.testing.assert_array_equal(rw.achievement_bonus(pts, RCFG), [100.0, 20.0, 0.0])


def test_rewards_table4_labels():
    expected = {  # label: (multistage, achievement, exponential)
        "C": (False, False, False), "CE": (False, False, True),
        "CA": (False, True, False), "CAE": (False, True, True),
        "ML": (True, False, False), "MLE": (True, False, True),
        "MLA": (True, True, False), "MLAE": (True, True, True),
    }
    assert set(rw.AGENTS) == set(expected)
    for label, flags in expected.items():
        a = rw.AGENTS[label]
        assert a.label == label
        assert (a.multistage, a.achievement, a.exponential) == flags, label


@pytest.mark.parametrize("progress,stage", [(0.0, 1), (0.2, 1), (0.33, 1), (1 / 3, 2), (0.34, 2), (0.5, 2),
                                            (0.66, 2), (2 / 3, 3), (0.67, 3), (0.9, 3), (1.0, 3)])
def test_rewards_stage_at_boundaries(progress, stage):
    assert rw.stage_at(progress, trn.TrainConfig().stage_fractions) == stage


def test_rewards_stage_mask_cumulative_and_alternative():
    cum = rw.RewardConfig(cumulative_stages=True)
    assert rw.stage_mask(1, cum) == (True, False, False)
    assert rw.stage_mask(2, cum) == (True, True, False)
    assert rw.stage_mask(3, cum) == (True, True, True)
    alt = rw.RewardConfig(cumulative_stages=False)
    assert rw.stage_mask(1, alt) == (True, False, False)
    assert rw.stage_mask(2, alt) == (False, True, False)
    assert rw.stage_mask(3, alt) == (False, False, True)
    with pytest.raises(ValueError):
        rw.stage_mask(0, cum)
    with pytest.raises(ValueError):
        rw.stage_mask(4, cum)


def test_rewards_multistage_agent_uses_only_its_stage_terms():
    ml = rw.AGENTS["ML"]
    # terms: p 1*0.25, v 0.5*0.5 = 0.25, a 0.25*0.5 = 0.125
    assert rw.reward(P, V, A, ml, 1, RCFG)[0] == pytest.approx(-0.25, rel=1e-12)
    assert rw.reward(P, V, A, ml, 2, RCFG)[0] == pytest.approx(-0.5, rel=1e-12)
    assert rw.reward(P, V, A, ml, 3, RCFG)[0] == pytest.approx(-0.625, rel=1e-12)
    # stage 1 ignores velocity and acceleration entirely, even huge ones
    big = np.array([[50.0, -50.0]])
    assert rw.reward(P, big, big, ml, 1, RCFG)[0] == pytest.approx(-0.25, rel=1e-12)
    # non-cumulative alternative: stage 2 is velocity only, stage 3 acceleration only
    alt = dataclasses.replace(RCFG, cumulative_stages=False)
    assert rw.reward(P, V, A, ml, 2, alt)[0] == pytest.approx(-0.25, rel=1e-12)
    assert rw.reward(P, V, A, ml, 3, alt)[0] == pytest.approx(-0.125, rel=1e-12)
    # MLE stage 2: -(0.25 + 0.5 e^{-1} * 0.5) = -(0.25 + 0.09196986) = -0.34196986
    assert rw.reward(P, V, A, rw.AGENTS["MLE"], 2, RCFG)[0] == pytest.approx(-0.34196986, rel=1e-7)


def test_rewards_combined_agent_ignores_stage():
    for stage in (1, 2, 3):
        assert rw.reward(P, V, A, rw.AGENTS["C"], stage, RCFG)[0] == pytest.approx(-0.625, rel=1e-12)


def test_rewards_reward_bounds():
    # worst = -(1 + 0.5 + 0.25) = -1.75 for every agent; best = 100 (max bonus) for A agents, else 0
    for label, agent in rw.AGENTS.items():
        worst, best = rw.reward_bounds(agent, RCFG)
        assert worst == -1.75
        assert best == (100.0 if label in {"CA", "CAE", "MLA", "MLAE"} else 0.0)
    assert rw.reward_bounds(rw.AGENTS["MLAE"], RCFG)[1] == 100.0
    assert rw.reward_bounds(rw.AGENTS["MLE"], RCFG)[1] == 0.0
    # the worst is attained at/after every maximum, and no reward is ever below it or above best
    rng = np.random.default_rng(0)
    n = 5000
    p = rng.normal(scale=2.0, size=(n, 2))
    v = rng.normal(scale=3.0, size=(n, 2))
    a = rng.normal(scale=5.0, size=(n, 2))
    p[:10], v[:10], a[:10] = 0.0, 0.0, 0.0
    p[10:20], v[10:20], a[10:20] = 1e3, 1e3, 1e3
    for agent in rw.AGENTS.values():
        worst, best = rw.reward_bounds(agent, RCFG)
        for stage in (1, 2, 3):
            r = rw.reward(p, v, a, agent, stage, RCFG)
            assert r.min() >= worst - 1e-12
            assert r.max() <= best + 1e-12
    # the worst is reached by a C agent far outside every limit, the best by an A agent at rest on target
    assert rw.reward(p[10:11], v[10:11], a[10:11], rw.AGENTS["C"], 1, RCFG)[0] == -1.75
    assert rw.reward(p[:1], v[:1], a[:1], rw.AGENTS["CA"], 1, RCFG)[0] == 100.0


# =============================================================================
# scenarios
# =============================================================================

def test_scenarios_square_target_path_hand_computed():
    # Side 1 m at 0.2 m/s from (y, z) = (-0.5, -0.5), clockwise as seen from the UAV (y points left):
    # t = 0 s at (-0.5, -0.5), t = 2.5 s half-way along the bottom edge (0, -0.5),
    # t = 5 s at (0.5, -0.5), t = 7.5 s at (0.5, 0), t = 20 s back at the start.
    cfg = ut.EnvConfig()
    tg = sc.make_targets(sc.SQUARE, sc.nominal_center(cfg, 1), side_m=1.0, speed_mps=0.2)
    for t, (y, z) in [(0, (-0.5, -0.5)), (2.5, (0, -0.5)), (5, (0.5, -0.5)), (7.5, (0.5, 0)), (20, (-0.5, -0.5))]:
        np.testing.assert_allclose(tg.position(t)[0], [1.5, y, 1.0 + z], atol=1e-9)


def test_scenarios_blinking_target_jumps_each_period():
    cfg = ut.EnvConfig()
    jumps = np.array([[[0.0, 0.0], [0.3, -0.2], [-0.1, 0.1]]])
    tg = sc.make_targets(sc.BLINKING, sc.nominal_center(cfg, 1), jumps=jumps)
    np.testing.assert_allclose(tg.position(2.9)[0], [1.5, 0.0, 1.0])
    np.testing.assert_allclose(tg.position(3.0)[0], [1.5, 0.3, 0.8])
    np.testing.assert_allclose(tg.position(6.5)[0], [1.5, -0.1, 1.1])


def test_scenarios_rp_starts_are_the_papers_nine_positions():
    rp = sc.rp_starts()
    assert rp.shape == (9, 3)
    assert {tuple(p) for p in rp} == {(0, y, z) for y in (0.15, 0.5, -0.5) for z in (0.5, 1.15, 1.5)}


# =============================================================================
# uavtrack
# =============================================================================

def test_uavtrack_env_gymnasium_contract():
    env = make_env([[0, 0.3, 0.8], [0, -0.2, 1.2]])
    s, info = env.reset(seed=0)
    assert s.shape == (2, 4) and s.dtype == np.float32 and info["O"].shape == (2, 9)
    # the state vector is (y_rel, z_rel, vy_rel, vz_rel): the first start sees the tag 0.3 m to
    # its right (y_rel = -0.3) and 0.2 m above (z_rel = +0.2)
    np.testing.assert_allclose(s[0, :2], np.array([-0.3, 0.2]), atol=1e-6)
    s, r, terminated, truncated, info = env.step(np.zeros((2, 2)))
    assert r.shape == terminated.shape == truncated.shape == (2,)
    assert terminated.dtype == bool and truncated.dtype == bool


def test_uavtrack_endings_area_exit_is_terminal_and_pays_worst_return():
    env = make_env([0, 0.95, 1.0], agent="C")            # 5 cm inside the y bound of 1 m
    env.reset(seed=0)
    for _ in range(20):
        s, r, terminated, truncated, info = env.step(np.array([[1.0, 0.0]]))   # fly away from the tag
        if terminated[0]:
            break
    assert terminated[0] and not truncated[0] and info["area_exceeded"][0]
    g, rc = env.cfg.discount, env.reward_cfg
    worst = -(rc.w_p + rc.w0_v + rc.w0_a)
    np.testing.assert_allclose(r[0], rc.reward_scale * worst / (1 - g), rtol=1e-6)


def test_uavtrack_endings_step_limit_is_truncation():
    env = make_env([0, 0.2, 1.0], max_steps=5)
    env.reset(seed=0)
    for k in range(5):
        s, r, terminated, truncated, info = env.step(np.zeros((1, 2)))
    assert truncated[0] and not terminated[0]


def test_uavtrack_endings_success_only_for_fixed_targets_and_pays_hovering_value():
    # Start on the tag at rest: Algorithm 3 line 6 holds at once for a fixed target.
    for moving in (False, True):
        env = make_env([0, 0.0, 1.0], moving=moving, agent="MLAE",
                       camera_cfg=camera.CameraConfig(noise_base_m=0, noise_per_m=0))
        env.reset(seed=0)
        s, r, terminated, truncated, info = env.step(np.zeros((1, 2)))
        assert bool(terminated[0]) == (not moving) and info["success"][0] == (not moving)
        if not moving:
            g, rc = env.cfg.discount, env.reward_cfg
            # inside the innermost frame: r = c_5 = 100 (penalties ~0), plus gamma * 100 / (1 - gamma)
            np.testing.assert_allclose(r[0], rc.reward_scale * (100 + g * 100 / (1 - g)), rtol=1e-3)


def test_uavtrack_pd_closes_the_loop_on_a_fixed_target():
    cfg = ut.EnvConfig()
    eps = sc.fixed_episodes(np.array([[0, 0.4, 0.6], [0, -0.4, 1.4]]), cfg)
    res = ut.evaluate(ut.pd_policy(ut.PDGains()), eps, 200, seed=0, record=True)
    final = res["series"]["true_rel"][-20:]
    assert np.all(np.abs(final) < 0.05), final.max()
    assert not res["exited"].any()


def test_uavtrack_an_exit_counts_both_axes_at_the_area_bound():
    # One UAV tracks a fixed tag with the PD; another starts near the y bound and flies away from the tag.
    cfg = ut.EnvConfig()
    eps = sc.fixed_episodes(np.array([[0, 0.3, 1.0], [0, 0.95, 1.0]]), cfg)
    pd = ut.pd_policy(ut.PDGains())
    policy = lambda s, O: np.r_[pd(s, O)[:1], [[1.0, 0.0]]]          # the second UAV flies +y, away
    res = ut.evaluate(policy, eps, 100, seed=0, record=True)
    assert list(res["exited"]) == [False, True]
    counted = res["series"]["scored"][:, 1]                          # (steps, 2): what E_y, E_z count
    k = int(np.argmax(np.all(counted == [1.0, 0.8], axis=1)))         # the exit step
    assert 0 < k < 20 and np.all(counted[k:] == [1.0, 0.8])
    # the z axis never left (the tag is level with the UAV), yet it counts at its bound from the exit on
    assert np.all(np.abs(counted[:k, 1]) < 0.1)
    np.testing.assert_allclose(res["E"][1], 100 * np.sqrt(np.mean(counted ** 2, axis=0)))
    # losing the target never scores better than tracking it, on either axis
    assert np.all(res["E"][1] > res["E"][0])


def test_uavtrack_an_exit_counts_for_the_rest_of_the_episode_even_if_the_uav_flies_back_in():
    # The UAV starts 0.95 m to the side of the tag, is pushed out past the 1.0 m bound for 10 steps,
    # then the PD flies it back: from the exit step on, every step counts at the bound (1.0 m, 0.8 m).
    cfg = ut.EnvConfig()
    eps = sc.fixed_episodes(np.array([[0, 0.95, 1.0]]), cfg)
    pd = ut.pd_policy(ut.PDGains(kp=(1.0, 4.0, 4.0), kd=(1.0, 4.0, 4.0)))
    calls = iter(range(10 ** 6))
    policy = lambda s, O: np.array([[1.0, 0.0]]) if next(calls) < 10 else pd(s, O)
    res = ut.evaluate(policy, eps, 150, seed=0, record=True)
    true_y = res["series"]["true_rel"][:, 0, 0]
    exit_k = int(np.argmax(np.abs(true_y) > 1.0))
    assert exit_k > 0 and np.abs(true_y[-1]) < 0.2                # it left, and it came back to the tag
    assert res["exited"][0]
    np.testing.assert_array_equal(res["series"]["scored"][exit_k:, 0], [[1.0, 0.8]] * (150 - exit_k))
    np.testing.assert_allclose(res["E"][0], 100 * np.sqrt(np.mean(res["series"]["scored"][:, 0] ** 2, axis=0)))


def test_uavtrack_tracking_env_refuses_non_finite_and_wrong_shape_actions():
    env = ut.TrackingEnv(2, sc.scenario_episodes("fixed", 2, 0, ut.EnvConfig()))
    env.reset(seed=0)
    for bad, word in ((np.array([[0.1, np.nan], [0.0, 0.0]]), "nan"), (np.array([[np.inf, 0.0], [0.0, 0.0]]), "inf"),
                      (np.zeros(3), r"shape \(3,\)"), (np.zeros(4), r"shape \(4,\)"), (np.zeros((2, 2, 1)), "shape")):
        with pytest.raises(ValueError, match=word):
            env.step(bad)
    s, *_ = env.step(np.zeros((2, 2)))                     # nothing was flown on the bad actions
    assert env.steps == 1 and np.isfinite(s).all()


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1),
       actions=st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5)), min_size=1, max_size=60))
def test_uavtrack_env_property_random_actions_keep_the_contract(seed, actions):
    env = make_env([[0, 0.3, 0.8], [0, -0.5, 1.5], [0, 0.0, 1.0]], agent="MLAE", max_steps=40)
    s, info = env.reset(seed=seed)
    for a in actions:
        s, r, terminated, truncated, info = env.step(np.tile(a, (3, 1)))    # out-of-range actions are clipped
        assert s.shape == (3, 4) and s.dtype == np.float32 and np.all(np.isfinite(s))
        assert r.shape == (3,) and np.all(np.isfinite(r))
        assert terminated.dtype == bool and truncated.dtype == bool
        assert np.all(np.abs(env.quad.pos) < 50) and np.all(np.abs(env.quad.vel) < 20)
        assert np.all(np.abs(env.quad.roll) <= np.deg2rad(25) + 1e-9)
        assert np.all(np.isfinite(info["O"]))


def test_uavtrack_estimator_tracks_a_constant_velocity_and_coasts_through_misses():
    """Noise-free camera, UAV drifting at a constant 0.3 m/s in y past a fixed tag: the relative
    velocity estimate converges to -0.3 m/s, and during forced misses the estimate keeps
    following the true relative position (own-motion prediction), where a held state would not."""
    cam = camera.CameraConfig(noise_base_m=0, noise_per_m=0, dropout_rate=1e-12)
    env = make_env([0, 0.0, 1.0], moving=True, camera_cfg=cam, max_steps=1000,
                   quad_cfg=qd.QuadConfig(drag_coeff_kgps=0.0))
    env.reset(seed=0)
    env.quad.vel[:] = [0.0, 0.3, 0.0]
    env.prev_drone_vel = env.quad.vel.copy()
    for _ in range(30):
        env.step(np.zeros((1, 2)))
    np.testing.assert_allclose(env.rel_vel[0, 1], -0.3, atol=2e-3)
    env.camera.channel_bad[:] = True                         # a burst of misses starts now
    p_bg = env.camera_cfg.p_bad_to_good
    env.camera_cfg = dataclasses.replace(cam, dropout_mean_burst=1e9)   # ... and never ends
    env.camera.cfg = env.camera_cfg
    held = env.camera.held.copy()
    for _ in range(10):
        s, r, te, tr, info = env.step(np.zeros((1, 2)))
        assert not info["detected"][0]
    true_y = info["true_rel"][0, 1]
    assert abs(true_y - held[0, 1]) > 0.25                  # the held camera value is 30 cm stale
    np.testing.assert_allclose(env.rel_pos[0, 1], true_y, atol=5e-3)   # the estimate is not
    assert p_bg > 0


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
                      fidelity=fd.Fidelity())
    assert [f"{e:.4f}" for e in res["E"][:, 0]] == [r["E_y"] for r in committed]
    assert [f"{e:.4f}" for e in res["E_meas"][:, 1]] == [r["E_z_meas"] for r in committed]
    # a rung draws from generators of its own: the camera's stream is consumed exactly as in the nominal world
    states = []
    for rung in ("nominal", "realistic"):
        env = ut.TrackingEnv(4, eps if len(eps) == 4 else sc.paper_test_episodes("fixed", 4, ut.EnvConfig()),
                             fidelity=rung)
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
    env = ut.TrackingEnv(3, eps, pd_gains=gains, max_steps=10 ** 6, fidelity=fd.Fidelity(latency_s=latency_s))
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
                                            fidelity=fd.Fidelity(latency_s=0.1)), 5, 15, 0.5)
        np.testing.assert_allclose(whole[1:], undelayed[:-1], atol=1e-12)


def test_fidelity_gust_has_its_stationary_sigma_and_correlation_time():
    fid = fd.Fidelity(gust_sigma_mps=1.0, gust_tau_s=0.5)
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
    fid = fd.Fidelity(wind_mean_mps=1.5, wind_direction_rad=np.pi / 2)
    eps = sc.paper_test_episodes("fixed", 16, ut.EnvConfig())
    offset = lambda policy: ut.evaluate(policy, eps, 300, seed=1, fidelity=fid,
                                        record=True)["series"]["true_rel"][-50:, :, 0].mean()
    assert abs(offset(ut.pd_policy(ut.PDGains())) - (-0.3 / 1.0)) < 0.01
    assert abs(offset(ut.pd_policy(ut.PDGains(kp=(1, 16, 16), kd=(1, 8, 8)))) - (-0.3 / 16)) < 0.005
    pid = baselines.PIDPolicy(baselines.PIDGains(kp=(1.0, 1.0), ki=(0.5, 0.5), kd=(1.0, 1.0)))
    assert abs(offset(pid)) < 0.01


def test_fidelity_odometry_bias_is_a_random_walk_with_variance_proportional_to_t():
    walk = 0.02                                                          # m/s per sqrt(s)
    p = worlds.Perturbations(fd.Fidelity(odometry_bias_walk_mps_sqrt_s=walk), 8000, fd.generators((0,)), dt_s=0.1)
    var = {}
    for k in range(1, 101):
        p.advance()
        var[k] = p.odometry_bias.var(axis=0).mean()
    for k in (10, 100):                                                  # t = 1 s, 10 s
        assert abs(var[k] / (walk ** 2 * 0.1 * k) - 1) < 0.05
    noisy = worlds.Perturbations(fd.Fidelity(odometry_noise_mps=0.1), 8000, fd.generators((1,)), dt_s=0.1)
    assert abs((noisy.odometry(np.zeros((8000, 3))).std()) - 0.1) < 0.003


def test_fidelity_dropout_rises_with_body_rate_as_stated():
    fid, f_px = fd.Fidelity(flight_dropout=True), camera.CameraConfig().focal_px      # blur = f rate exposure
    rate = np.array([0.5, 1.0, 3.0, 5.0, 10.0]) / (f_px * 0.01)        # blur 0.5 .. 10 px at 10 ms
    p = fd.flight_miss_probability(rate, 0.0, 1.5, fid, f_px)
    np.testing.assert_allclose(p, [0.0, 0.0, 0.5, 1.0, 1.0], atol=1e-12)   # ramp from 1 px to 5 px
    assert fd.flight_miss_probability(0.0, np.deg2rad(57.5), 1.5, fid, f_px) == pytest.approx(0.5)
    assert fd.flight_miss_probability(0.0, 0.0, 3.75, fid, f_px) == pytest.approx(0.5)
    pert = worlds.Perturbations(fid, 20000, fd.generators((0,)), dt_s=0.1)
    miss = pert.flight_miss(np.full(20000, rate[2]), np.zeros(20000), np.full(20000, 1.5), f_px)
    assert abs(miss.mean() - 0.5) < 0.015


def test_fidelity_calibrated_dropout_is_the_detector_law_in_the_apparent_cell_and_the_blur_in_cells():
    fid, cfg = fd.RUNGS["dropout_calibrated"], camera.CameraConfig()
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
    assert fd.flight_miss_probability(3.0 / (f_px * 0.01), 0.0, 1.5, fd.RUNGS["dropout_flight"], f_px) == 0.5


def test_fidelity_calibrated_pose_error_is_the_fitted_std_in_the_camera_frame():
    fid = fd.RUNGS["tag_pose_calibrated"]
    a, b, c = fid.pose_std_depth_abc
    assert fd.pose_std(1.5, fid.pose_std_depth_abc) == pytest.approx(a + 1.5 * b + 2.25 * c)
    # the fit's values the docs quote: depth 3.1 / 13.9 mm at 1.5 / 3 m, lateral 1.6 mm at 5 m
    assert fd.pose_std([1.5, 3.0], fid.pose_std_depth_abc) == pytest.approx([3.10e-3, 1.392e-2], rel=1e-3)
    assert fd.pose_std(5.0, fid.pose_std_lateral_abc) == pytest.approx(1.644e-3, rel=1e-3)
    n = 3
    R = qd.rotation_matrix(np.zeros(n), np.zeros(n), np.array([0.0, np.pi / 2, 0.3]))
    rel = np.einsum("nij,j->ni", R, [1.5, 0.0, 0.0])                       # the tag 1.5 m along each optical axis
    err = fd.calibrated_pose_error(np.tile([1.0, 0.0, 0.0], (n, 1)), np.full(n, 1.5), fid, R, R, rel)
    # a unit draw along x is one depth std along the optical axis, in the world
    np.testing.assert_allclose(err, np.einsum("nij,j->ni", R, [fd.pose_std(1.5, fid.pose_std_depth_abc), 0, 0]),
                               atol=1e-15)
    err = fd.calibrated_pose_error(np.tile([0.0, 0.0, 1.0], (n, 1)), np.full(n, 3.0), fid, R, R, rel)
    np.testing.assert_allclose(err, np.einsum("nij,j->ni", R, [0, 0, fd.pose_std(3.0, fid.pose_std_lateral_abc)]),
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
    world = worlds.world(dataclasses.replace(fid, camera_misalignment_rad=0.0), n, fd.generators((3,)), 0.1, qd.QuadConfig())
    tag, yaw = np.array([0.0, 0.0, 1.0]), 0.7                           # facing the tag along heading x, yawed
    start = qd.QuadState.hover(np.tile(tag - 1.5 * np.array([np.cos(yaw), np.sin(yaw), 0.0]), (n, 1)))
    start.yaw[:] = yaw
    quad = world.fly(start, np.zeros((n, 3)), np.zeros(n))
    meas, detected = world.camera_frame(camera.TagDetector(n, cam_cfg, np.random.default_rng(0)), quad, tag, 1)
    assert detected.all()
    std = (meas - qd.to_heading(tag - quad.pos, quad.yaw)).std(axis=0)
    np.testing.assert_allclose(std, [fd.pose_std(1.5, fid.pose_std_depth_abc)] + [fd.pose_std(1.5, fid.pose_std_lateral_abc)] * 2,
                               rtol=0.05)


def test_fidelity_refuses_a_pose_model_the_calibrated_law_or_a_real_detector_would_ignore():
    build = lambda f: worlds.world(f, 2, fd.generators((1,)), 0.1, qd.QuadConfig())
    with pytest.raises(ValueError, match="corner_noise_px=0.5"):
        build(fd.Fidelity(pose_noise_calibrated=True, corner_noise_px=0.5))
    with pytest.raises(ValueError, match="flight_dropout=True"):
        build(fd.Fidelity(dropout_calibrated=True))
    with pytest.raises(ValueError, match=r"a real detector replaces R5's pose model \(a real detector R6's misses too\): set camera_misalignment_rad"):
        build(fd.Fidelity(real_detector=lambda *a: None, camera_misalignment_rad=0.01))
    assert isinstance(build(fd.RUNGS["tag_pose_calibrated"]), worlds.PerturbedWorld)   # misalignment is the law's own


def test_fidelity_calibrated_constants_are_the_committed_fit_of_the_detector_grid():
    fit = json.loads((HERE / "results" / "realparts" / "detector_fit.json").read_text())
    f = fd.Fidelity()
    np.testing.assert_allclose(f.pose_std_lateral_abc, fit["lateral_std_m_abc"], rtol=5e-3)
    np.testing.assert_allclose(f.pose_std_depth_abc, fit["depth_std_m_abc"], rtol=5e-3)
    np.testing.assert_allclose((f.cell_ok_px, f.cell_fail_px), fit["apparent_cell_ok_fail_px"], rtol=5e-3)
    np.testing.assert_allclose((f.blur_ok_cells, f.blur_fail_cells), fit["blur_ok_fail_cells_with_apparent_cell"],
                               rtol=5e-3)


def test_fidelity_new_rungs_leave_the_randomised_arm_and_the_old_rungs_as_committed():
    # the committed randomised arm drew from these 20 rungs; a rung added later must not join its draw
    old = [*fd.RANDOMISED.rungs, "realistic"]
    assert list(fd.RUNGS)[:21] == old
    new_fields = [f.name for f in dataclasses.fields(fd.Fidelity) if f.name.endswith("_calibrated")
                  or f.name in ("pose_std_lateral_abc", "pose_std_depth_abc", "cell_ok_px", "cell_fail_px",
                                "blur_ok_cells", "blur_fail_cells", "real_detector")]
    assert len(new_fields) == 9 and all(getattr(fd.RUNGS[r], f) == getattr(fd.NOMINAL, f) for r in old for f in new_fields)
    assert fd.RANDOMISED.rungs == ("nominal", "latency_50ms", "latency_100ms", "latency_150ms", "rate_5hz", "rate_2hz",
                                   "odometry_0.01", "odometry_0.05", "odometry_0.1", "wind_0.5", "wind_1.0", "wind_1.5",
                                   "autopilot_0.1", "autopilot_0.2", "autopilot_0.3", "tag_pose_0.3", "tag_pose_0.5",
                                   "tag_pose_1.0", "dropout_flight", "dropout_flight_slow")
    assert fd.RUNGS["autopilot_0.5"] == fd.Fidelity(tau_attitude_s=0.5)   # the stock autopilot's lag alone
    lags = json.loads((HERE / "results" / "realparts" / "engine_lags.json").read_text())
    assert round(lags["roll_lag_s"]["stock"], 1) == fd.RUNGS["autopilot_0.5"].tau_attitude_s   # as measured
    assert fd.LADDER["autopilot"][-1] == "autopilot_0.5"
    calibrated = fd.RUNGS["realistic_calibrated"]
    assert dataclasses.replace(calibrated, pose_noise_calibrated=False, dropout_calibrated=False,
                               corner_noise_px=fd.MIDDLE["corner_noise_px"]) == fd.RUNGS["realistic"]


def test_camera_measure_takes_another_detectors_frame_and_keeps_the_channel_misses():
    cfg = camera.CameraConfig()
    n, tag = 2000, np.array([0.0, 0.0, 1.0])
    pos = np.tile(tag - [1.5, 0.0, 0.0], (n, 1))
    z = np.zeros(n)
    solved = (np.tile([1.0, 2.0, 3.0], (n, 1)), np.arange(n) % 2 == 0)       # another detector: half its frames
    det = camera.TagDetector(n, cfg, np.random.default_rng(0))
    det.reset(np.arange(n), np.zeros((n, 3)))
    meas, detected = det.measure(pos, z, z, z, tag, solved=solved)
    assert not detected[1::2].any()                                          # its misses are misses
    assert abs(detected[0::2].mean() - (1 - cfg.p_good_to_bad)) < 0.03       # and the channel's on top (first frame)
    u = np.random.default_rng(0).random(n)                                   # the channel's first draw, exactly
    np.testing.assert_array_equal(detected, (u >= cfg.p_good_to_bad) & solved[1])
    away = camera.TagDetector(n, cfg, np.random.default_rng(0))
    away.reset(np.arange(n), np.zeros((n, 3)))
    # facing away from the tag: the geometry is not asked, the other detector's frames stand
    np.testing.assert_array_equal(away.measure(pos, z, z, z + np.pi, tag, solved=solved)[1], detected)
    np.testing.assert_array_equal(meas[detected], np.tile([1.0, 2.0, 3.0], (int(detected.sum()), 1)))   # no noise added
    np.testing.assert_array_equal(meas[~detected], 0.0)                      # a miss holds the last fix
    again = camera.TagDetector(n, cfg, np.random.default_rng(0))
    again.reset(np.arange(n), np.zeros((n, 3)))
    again.measure(pos, z, z, z, tag)
    assert again.rng.random() == det.rng.random()                            # the same draws are made


@pytest.mark.parametrize("rung, period", [("rate_5hz", 2), ("rate_2hz", 5)])
def test_fidelity_detection_rate_gives_frames_every_2_or_5_steps(rung, period):
    env = ut.TrackingEnv(16, sc.paper_test_episodes("fixed", 16, ut.EnvConfig()), fidelity=rung)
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
                       fidelity=fd.Fidelity(latency_s=0.055)).reset(seed=0)


def test_fidelity_world_is_the_nominal_one_when_the_rung_is_and_draws_nothing_for_it():
    cfg = qd.QuadConfig()
    assert isinstance(worlds.world(fd.NOMINAL, 3, None, 0.1, cfg), worlds.NominalWorld)     # no generators needed
    rngs, fresh = fd.generators((5,)), fd.generators((5,))
    assert isinstance(worlds.world(fd.Randomised(("nominal",)), 3, rngs, 0.1, cfg), worlds.NominalWorld)
    fresh["rung"].integers(1)                                            # the rung drawn is all it consumed
    assert all(rngs[k].bit_generator.state == fresh[k].bit_generator.state for k in fd.STREAMS)
    w = worlds.world(fd.Randomised(("wind_1.0",)), 3, rngs, 0.1, cfg)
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


# =============================================================================
# experiments.detector (the real AprilTag detector behind the camera; its extras may be absent)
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
    from experiments import detector as real
    pos, roll, pitch, yaw, tag = _tag_poses(50)
    H = real.tag_homographies(qd.rotation_matrix(roll, pitch, yaw), tag - pos, camera.CameraConfig())
    unit = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)            # tag_camera's corner order
    mine = np.stack([real._apply(h, unit) for h in H])
    theirs, _ = camera.tag_corner_pixels(pos, roll, pitch, yaw, tag, camera.CameraConfig())
    assert np.abs(mine - theirs).max() < 0.01


def test_detector_blur_is_focal_times_rate_times_exposure_and_sets_the_sub_frames():
    from experiments import detector as real
    cfg, sensor = camera.CameraConfig(), real.Sensor()
    tag = np.array([0.0, 0.0, 1.0])
    Hs, blur = real._sub_frames(tag - [1.5, 0, 0], 0.0, 0.0, 0.0, tag, np.array([0, 0, 2.0]), np.zeros(3), cfg, sensor)
    # a yaw rate w sweeps a corner at angle t off the axis by f w T / cos^2 t; tan t = 0.08 / 1.5
    assert blur == pytest.approx(cfg.focal_px * 2.0 * sensor.exposure_s / np.cos(np.arctan(0.08 / 1.5)) ** 2, rel=1e-3)
    assert len(Hs) == math.ceil(blur / sensor.subframe_px)
    assert len(real._sub_frames(tag - [1.5, 0, 0], 0.0, 0.0, 0.0, tag, np.zeros(3), np.zeros(3), cfg, sensor)[0]) == 1


def test_detector_missing_extra_names_the_install_command(monkeypatch):
    from experiments import detector as real
    monkeypatch.setitem(sys.modules, "cv2", types.ModuleType("cv2"))        # whether OpenCV is installed or not
    monkeypatch.setitem(sys.modules, "pupil_apriltags", None)               # as if not installed
    with pytest.raises(ImportError, match=re.escape("pip install --no-deps -r requirements-real.txt")) as e:
        real.extras()
    assert "pupil_apriltags" in str(e.value)


def test_detector_tag_pattern_is_opencv_apriltag_36h11_id_0():
    cv2 = pytest.importorskip("cv2")
    from experiments import detector as real
    marker = cv2.aruco.generateImageMarker(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11), 0, 8,
                                           borderBits=1)
    assert np.array_equal(marker > 0, real.TAG_CELLS[1:9, 1:9])


def test_detector_noise_free_frames_give_tag_camera_corners_and_the_true_pose():
    pytest.importorskip("cv2")
    pytest.importorskip("pupil_apriltags")
    from experiments import detector as real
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
    from experiments import detector as real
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
    from experiments import detector as real
    from experiments import fidelity as study
    real.rung.cache_clear()
    monkeypatch.setitem(sys.modules, "cv2", None)                        # as if not installed
    with pytest.raises(store.UsageError, match=re.escape(real.INSTALL)):
        study.spec(real.RUNG_NAME)
    (tmp_path / "grid" / "runs").mkdir(parents=True)                     # a grid with no actors: nothing to fly
    out = tmp_path / "out"
    assert study.main(["--grid", str(tmp_path / "grid"), "--rungs", "nominal", real.RUNG_NAME, "--out", str(out)]) == 2
    assert real.INSTALL in capsys.readouterr().err                       # the extras are named first ...
    assert not out.exists()                                              # ... before any rung is flown or written
    real.rung.cache_clear()
    assert study.spec("tag_pose_calibrated") is fd.RUNGS["tag_pose_calibrated"]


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
    from experiments import detector as real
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
    from experiments import detector as real
    rung = real.rung()
    assert rung.real_detector is not None and dataclasses.replace(rung, real_detector=None) == fd.NOMINAL
    eps = sc.paper_test_episodes("square", 2, ut.EnvConfig())

    def fly(gains, world=rung):                  # one copy of the 2 episodes per gain, side by side (score_batch)
        k = len(gains)
        env = ut.TrackingEnv(2 * k, sc.concat_episodes([eps] * k), fidelity=world, draw_keys=np.tile(np.arange(2), k))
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


# =============================================================================
# baselines
# =============================================================================

def test_baselines_pid_resets_with_each_evaluation_and_is_bounded():
    pid = baselines.PIDPolicy(baselines.PIDGains(kp=(1.0, 1.0), ki=(2.0, 2.0), kd=(1.0, 1.0), integral_max_mps2=0.5))
    eps = sc.paper_test_episodes("fixed", 4, ut.EnvConfig())
    first = ut.evaluate(pid, eps, 50, seed=1)["E"]
    assert np.all(np.abs(pid.ki * pid.integral) <= 0.5 + 1e-12)
    np.testing.assert_array_equal(ut.evaluate(pid, eps, 50, seed=1)["E"], first)   # reset: the same again


def pid_observation(e: list, de: list) -> np.ndarray:
    """O (N, 9) with the relative position error e (N, 2: y, z, m) and its rate de (m/s); the rest zero."""
    O = np.zeros((len(e), 9))
    O[:, 1:3], O[:, 4:6] = e, de
    return O


def test_baselines_pid_does_not_integrate_while_saturated_in_the_errors_direction():
    # kp = ki = kd = 1, a clamp far away (|I| <= 10 m s); dt 0.1 s, a_max 2 m/s^2; five calls, constant O.
    pid = baselines.PIDPolicy(baselines.PIDGains(kp=(1.0, 1.0), ki=(1.0, 1.0), kd=(1.0, 1.0), integral_max_mps2=10.0))
    # UAV 0: y error 3 m (u = 3 >= 2, saturated towards the error: not integrated), z error 0.5 m (u < 2:
    # integrated, 0.05 m s a call).  UAV 1: y error -0.2 m closing at 5 m/s (u = 4.8, saturated against
    # the error: integrated, -0.02 a call), z at rest (integrates 0).
    O = pid_observation([[3.0, 0.5], [-0.2, 0.0]], [[0.0, 0.0], [5.0, 0.0]])
    commands = [pid(None, O) for _ in range(5)]
    np.testing.assert_allclose(pid.integral, [[0.0, 0.25], [-0.1, 0.0]], atol=1e-12)
    # z of UAV 0: u / a_max = (0.5 + 0.05 k) / 2 on call k; both y commands saturated at +1
    np.testing.assert_allclose([c[0, 1] for c in commands], [0.25, 0.275, 0.3, 0.325, 0.35], atol=1e-12)
    assert all(c[0, 0] == 1.0 and c[1, 0] == 1.0 for c in commands)
    # the error reverses to -0.5 m: no wound-up integral holds the command positive (it would be
    # (-0.5 + 1.5) / 2 = +0.5 had the five saturated calls been integrated)
    np.testing.assert_allclose(pid(None, pid_observation([[-0.5, 0.5]] * 2, [[0.0, 0.0]] * 2))[0, 0], -0.25,
                               atol=1e-12)


def test_baselines_pid_clamps_the_integral_term():
    # ki 4, clamp |ki I| <= 0.2 m/s^2, so |I| <= 0.05 m s; kp 1, kd 0; errors +-0.3 m never saturate
    # (u <= 0.3 + 0.2 = 0.5 < 2), so only the clamp bounds the integral: 0.03, then 0.05 from the second call.
    pid = baselines.PIDPolicy(baselines.PIDGains(kp=(1.0, 1.0), ki=(4.0, 4.0), kd=(0.0, 0.0), integral_max_mps2=0.2))
    O = pid_observation([[0.3, -0.3]], [[0.0, 0.0]])
    y = [pid(None, O)[0, 0] for _ in range(11)]
    np.testing.assert_allclose(pid.integral, [[0.05, -0.05]], atol=1e-12)
    # u / 2 = (0.3 + 4 I) / 2 with I = 0, 0.03, then 0.05: 0.15, 0.21, then 0.25 (unclamped, the 11th
    # would be (0.3 + 4 * 0.3) / 2 = 0.75)
    np.testing.assert_allclose(y, [0.15, 0.21] + [0.25] * 9, atol=1e-12)


def test_baselines_tune_pd_returns_the_gains_that_flew_best():
    # Re-fly the returned gains and their grid neighbours on the RP starts, one evaluate per gain set:
    # the returned set must score no worse than any neighbour (re-flown here, one gain set at a time).
    kp_grid, kd_grid = (2.0, 4.0, 8.0, 16.0, 32.0), (2.0, 4.0, 8.0, 16.0)
    best = baselines.tune_pd(kp_grid=kp_grid, kd_grid=kd_grid)
    starts, cfg = sc.rp_starts(), ut.EnvConfig()

    def flown(kp, kd):
        g = ut.PDGains(kp=(1.0, kp, kp), kd=(1.0, kd, kd))
        return float(ut.evaluate(ut.pd_policy(g), sc.fixed_episodes(starts, cfg), cfg.max_epsd_stps, 0)["E"].mean())

    kp, kd = best.kp[1], best.kd[1]
    assert best.kp[1] == best.kp[2] and best.kd[1] == best.kd[2] and best.kp[0] == best.kd[0] == 1.0
    i, j = kp_grid.index(kp), kd_grid.index(kd)
    neighbours = [(kp_grid[a], kd_grid[b]) for a, b in ((i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1))
                  if 0 <= a < len(kp_grid) and 0 <= b < len(kd_grid)]
    assert neighbours
    mine = flown(kp, kd)
    assert all(mine <= flown(a, b) for a, b in neighbours)


# =============================================================================
# nets
# =============================================================================

def _autograd_mlp(params, x, n_layers):
    """The same stacked MLP written with autograd: weights then biases, ReLU between layers."""
    h = x
    for l in range(n_layers):
        h = torch.baddbmm(params[n_layers + l], h, params[l])
        if l < n_layers - 1:
            h = torch.relu(h)
    return h


@pytest.mark.parametrize("nets", [2, 1])
def test_nets_hand_written_backward_matches_autograd(nets):
    net = StackedMLP([6, 32, 16, 3], 2, torch.Generator().manual_seed(0))
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(nets, 11, 6, generator=gen)
    grad_out = torch.randn(nets, 11, 3, generator=gen)
    net.grad.zero_()
    out = net.forward(x, nets=nets)
    grad_x = net.backward(out, grad_out, input_grad=True)
    ref_params = [p[:nets].clone().requires_grad_() for p in net.parameters()]
    ref_x = x.clone().requires_grad_()
    ref_out = _autograd_mlp(ref_params, ref_x, 3)
    (ref_out * grad_out).sum().backward()
    torch.testing.assert_close(out, ref_out.detach(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(grad_x, ref_x.grad, rtol=1e-5, atol=1e-6)
    for mine, ref in zip(net.grad_weights + net.grad_biases, ref_params):
        torch.testing.assert_close(mine[:nets], ref.grad, rtol=1e-5, atol=1e-6)
        if nets == 1:
            assert torch.count_nonzero(mine[1]) == 0          # the network not run gets no gradient
    # param_grads=False leaves the gradients alone and still returns d loss / d input
    before = net.grad.clone()
    again = net.forward(x, nets=nets)
    torch.testing.assert_close(net.backward(again, grad_out, param_grads=False, input_grad=True), ref_x.grad)
    assert torch.equal(net.grad, before)


def test_nets_bf16_hidden_layers_stay_close_to_fp32():
    # The opt-in bfloat16 path rounds the hidden matmul to 8 mantissa bits: outputs agree with fp32 to
    # ~0.2 % and the whole gradient vector to 2-4 % (measured over 8 seeds); bounds with a 2x margin.
    fp32 = StackedMLP([6, 64, 64, 1], 2, torch.Generator().manual_seed(0))
    bf16 = StackedMLP([6, 64, 64, 1], 2, torch.Generator().manual_seed(0), bf16_hidden=True)
    assert torch.equal(fp32.flat, bf16.flat)
    gen = torch.Generator().manual_seed(0)
    x, g = torch.randn(2, 256, 6, generator=gen), torch.randn(2, 256, 1, generator=gen)
    out32, out16 = fp32.forward(x), bf16.forward(x)
    fp32.backward(out32, g)
    bf16.backward(out16, g)
    rel = lambda a, b: float((a - b).norm() / b.norm())
    assert rel(out16, out32) < 5e-3 and rel(bf16.grad, fp32.grad) < 8e-2
    assert not torch.equal(out16, out32)                          # it really ran in bf16
    assert bf16._inputs[1].dtype == torch.float32                 # activations between layers stay fp32


def test_nets_flat_adam_matches_torch_optim_adam():
    rng = torch.Generator().manual_seed(0)
    p_mine = torch.randn(50, generator=rng)
    p_ref = p_mine.clone().requires_grad_()
    start = p_mine.clone()
    grad = torch.zeros(50)
    mine, ref = Adam(p_mine, grad, lr=1e-2), torch.optim.Adam([p_ref], lr=1e-2)
    for _ in range(20):
        g = torch.randn(50, generator=rng) * 10 ** torch.randn(50, generator=rng)   # gradients of mixed scales
        grad.copy_(g)
        p_ref.grad = g.clone()
        mine.step()
        ref.step()
    torch.testing.assert_close(p_mine, p_ref.detach(), rtol=1e-6, atol=1e-7)
    assert (p_mine - start).abs().min() > 1e-3                  # every coordinate moved


def test_nets_backward_after_another_forward_raises():
    # forward A, forward B, backward of A: the activations kept are B's, so A's gradients cannot be had.
    net = StackedMLP([6, 32, 16, 3], 2, torch.Generator().manual_seed(0))
    gen = torch.Generator().manual_seed(2)
    x, y, g = torch.randn(2, 11, 6, generator=gen), torch.randn(2, 11, 6, generator=gen), torch.ones(2, 11, 3)
    with pytest.raises(RuntimeError, match="another forward of the same network ran in between"):
        net.backward(torch.zeros(2, 11, 3), g)                                # no forward at all
    out_x = net.forward(x)
    net.forward(y)
    with pytest.raises(RuntimeError, match="another forward of the same network ran in between"):
        net.backward(out_x, g)
    with pytest.raises(RuntimeError, match="another forward"):
        net.backward(out_x[:1], g[:1])                                        # a view of the stale output
    # the last forward's output, or a view of it, is accepted: B's gradient equals a fresh B pass's
    out_y = net.forward(y)
    net.backward(out_y, g)
    fresh = net.grad.clone()
    net.forward(x)
    net.backward(net.forward(y), g)
    assert torch.equal(net.grad, fresh)
    net.backward(net.forward(y[:1], nets=1)[0][None], g[:1])          # a view of it (as TwinCritic.q1 returns)


# =============================================================================
# td3
# =============================================================================

SMALL = TD3Config(hidden=32, batch_size=64, buffer_size=10_000)


def _fill(agent, n=1000, seed=0, terminated_frac=0.1):
    rng = np.random.default_rng(seed)
    agent.buffer.add(rng.normal(size=(n, 4)), rng.uniform(-1, 1, (n, 2)), rng.normal(size=(n, 4)),
                     rng.normal(size=n), rng.random(n) < terminated_frac)


def _params(module):
    return [p.detach().clone() for p in module.parameters()]


def _changed(before, module):
    return any(not torch.equal(b, p) for b, p in zip(before, module.parameters()))


def _q_after_training(terminated: float, steps: int = 300) -> float:
    cfg = TD3Config(hidden=32, batch_size=64, buffer_size=10_000, critic_lr=3e-3, actor_lr=3e-4, tau=0.1)
    agent = TD3(4, 2, cfg=cfg, seed=3)
    rng = np.random.default_rng(3)
    n = 2000
    states = rng.normal(size=(n, 4))
    actions = rng.uniform(-1, 1, (n, 2))
    agent.buffer.add(states, actions, rng.normal(size=(n, 4)), np.full(n, 1.0), np.full(n, terminated))
    for _ in range(steps):
        agent.train()
    with torch.no_grad():
        q = agent.critic(torch.tensor(states[:500], dtype=torch.float32),
                         torch.tensor(actions[:500], dtype=torch.float32))
    return q.mean().item()


def _twin_agents():
    a = TD3(4, 2, cfg=SMALL, seed=0)
    _fill(a, seed=4)
    for _ in range(5):
        a.train()
    b = TD3(4, 2, cfg=SMALL, seed=99)          # different initialisation and generator
    _fill(b, seed=4)                           # the buffer is not part of the state_dict
    return a, b


def _assert_same_future(a, b, calls=4):
    s = np.random.default_rng(5).normal(size=(16, 4))
    np.testing.assert_array_equal(a.select_action(s), b.select_action(s))
    np.testing.assert_array_equal(a.select_action(s[0]), b.select_action(s[0]))
    assert a.total_it == b.total_it
    for _ in range(calls):                      # 5 train calls so far: the next one is an actor update
        assert a.train() == b.train()
    np.testing.assert_array_equal(a.select_action(s), b.select_action(s))


class DoubleIntegrator:
    """1-D double integrator to the set-point 0, Gymnasium-style (a tiny stand-in env)."""

    def __init__(self, rng):
        self.rng, self.dt = rng, 0.1

    def reset(self):
        self.x = np.array([self.rng.uniform(-1, 1), 0.0])
        self.t = 0
        return self.x.copy()

    def step(self, a):
        self.x = self.x + self.dt * np.array([self.x[1], float(a[0])])
        self.t += 1
        r = -(self.x[0] ** 2 + 0.1 * self.x[1] ** 2)
        return self.x.copy(), r, False, self.t >= 50


def test_td3_delayed_actor_updates_every_policy_delay_calls():
    agent = TD3(4, 2, cfg=TD3Config(hidden=32, batch_size=64, buffer_size=10_000, policy_delay=3), seed=0)
    _fill(agent)
    for call in range(1, 10):
        a0, c0 = _params(agent.actor), _params(agent.critic)
        at0, ct0 = _params(agent.actor_target), _params(agent.critic_target)
        out = agent.train()
        due = call % 3 == 0
        assert _changed(c0, agent.critic), call                 # critic: every call
        assert _changed(a0, agent.actor) == due, call           # actor: calls 3, 6, 9
        assert _changed(at0, agent.actor_target) == due, call   # targets move with the actor
        assert _changed(ct0, agent.critic_target) == due, call
        assert ("actor_loss" in out) == due


def test_td3_soft_target_update_moves_by_exactly_tau():
    tau = 0.3
    agent = TD3(4, 2, cfg=TD3Config(hidden=32, batch_size=64, buffer_size=10_000, tau=tau), seed=1)
    _fill(agent)
    # targets start as exact copies
    for t, o in [(agent.actor_target, agent.actor), (agent.critic_target, agent.critic)]:
        for pt, po in zip(t.parameters(), o.parameters()):
            assert torch.equal(pt, po)
    agent.train()                                   # call 1: critic only
    at_old, ct_old = _params(agent.actor_target), _params(agent.critic_target)
    agent.train()                                   # call 2: actor + targets
    for old, target, online in [(at_old, agent.actor_target, agent.actor),
                                (ct_old, agent.critic_target, agent.critic)]:
        moved = False
        for o, pt, po in zip(old, target.parameters(), online.parameters()):
            expected = (1 - tau) * o + tau * po.detach()
            torch.testing.assert_close(pt, expected, rtol=0, atol=1e-6)
            moved |= bool((pt - o).abs().max() > 1e-5)
        assert moved


def test_td3_twin_critic_heads_independent_and_shape():
    agent = TD3(4, 2, cfg=SMALL, seed=0)
    c = agent.critic
    for w, b in zip(c.weights, c.biases):
        assert w.shape[0] == 2 and b.shape[0] == 2
        assert not torch.allclose(w[0], w[1])
    gen = torch.Generator().manual_seed(1)
    s, a = torch.randn(7, 4, generator=gen), torch.rand(7, 2, generator=gen) * 2 - 1
    q = c(s, a)
    assert q.shape == (2, 7, 1)
    assert not torch.allclose(q[0], q[1])
    torch.testing.assert_close(c.q1(s, a), q[0])
    # each head is an ordinary 3-layer MLP on [s, a] with its own weights (x @ W + b, ReLU between)
    x = torch.cat([s, a], 1)
    for k in range(2):
        h = torch.relu(x @ c.weights[0][k] + c.biases[0][k])
        h = torch.relu(h @ c.weights[1][k] + c.biases[1][k])
        torch.testing.assert_close(h @ c.weights[2][k] + c.biases[2][k], q[k])
    # no cross-talk: back-propagating Q1 alone writes gradients into head 1's slices only
    c.grad.fill_(7.0)
    c.backward(c.q1(s, a), torch.full((1, 7, 1), 0.3))
    for g in c.grad_weights + c.grad_biases:
        assert torch.all(g[1] == 7.0)
        assert torch.count_nonzero(g[0] - 7.0) > 0


def test_td3_actor_backward_after_another_call_raises():
    agent = TD3(4, 2, 1.0, SMALL, seed=0)
    s = torch.randn(5, 4, generator=torch.Generator().manual_seed(0))
    pi = agent.actor(s)
    agent.select_action(np.zeros(4))                  # action selection between the forward and its backward
    with pytest.raises(RuntimeError, match="the actor ran again in between"):
        agent.actor.backward_from_action(pi, torch.ones(5, 2))
    pi = agent.actor(s)
    agent.actor.forward(s)                            # a bare forward of the MLP is caught too
    with pytest.raises(RuntimeError, match="another forward of the same network ran in between"):
        agent.actor.backward_from_action(pi, torch.ones(5, 2))
    # target networks are separate objects: their forwards do not disturb the online networks
    pi = agent.actor(s)
    agent.actor_target(s)
    agent.actor.backward_from_action(pi, torch.ones(5, 2))


def test_td3_replay_buffer_minibatch_fields_are_the_added_transition():
    s, a, s2 = np.array([1, 2, 3, 4.]), np.array([-0.5, 0.25]), np.array([5, 6, 7, 8.])
    buffer = ReplayBuffer(4, 2, 10)
    buffer.add(s, a, s2, 1.5, True)
    b = buffer.sample(3, torch.Generator().manual_seed(0))
    for got, want in [(b.state, s), (b.action, a), (b.next_state, s2), (b.reward, [1.5]), (b.not_done, [0.0]),
                      (b.state_action, np.concatenate([s, a]))]:
        np.testing.assert_array_equal(got.numpy(), np.tile(np.asarray(want, np.float32), (3, 1)))
    buffer.add(s2, -a, s, -0.5, False)
    np.testing.assert_array_equal(buffer.rewards(), [1.5, -0.5])
    buffer.set_rewards(np.array([-1.0, 2.0]))
    np.testing.assert_array_equal(buffer.rewards(), [-1.0, 2.0])
    np.testing.assert_array_equal(buffer.rows[1].numpy(), np.concatenate([s2, -a, [2.0, 1.0], s]))


def test_td3_train_matches_the_autograd_reference():
    # td3.TD3.train (gradients by hand, flat Adam, one-vector soft updates) against experiments/reference_td3.py
    # (torch.nn, autograd, torch.optim.Adam) started from the same weights, sharing the replay buffer, with a
    # copy of the agent's generator: the same minibatches and target noise.  Six iterations at policy_delay 2:
    # three critic-only steps and three with the delayed actor step and the soft target updates.
    cfg = TD3Config(hidden=32, batch_size=64, buffer_size=10_000, discount=0.9, tau=0.05, policy_noise=0.3,
                    noise_clip=0.4, actor_lr=1e-3, critic_lr=2e-3)   # not the defaults: each is read from cfg
    agent = TD3(4, 2, 2.0, cfg, seed=0)                               # max_action 2: the noise scales with it
    _fill(agent)
    ref = ReferenceTD3(agent)
    for it in range(1, 7):
        mine, theirs = agent.train(), ref.train()
        assert set(mine) == set(theirs) == ({"critic_loss", "actor_loss"} if it % 2 == 0 else {"critic_loss"})
        for k in mine:
            assert mine[k] == pytest.approx(theirs[k], rel=1e-6), (it, k)
    for name in ("actor", "critic", "actor_target", "critic_target"):
        expected = copy.deepcopy(getattr(ref, name))
        load_stacked(expected, getattr(agent, name))                # the agent's weights in nn.Linear layout
        for p, q in zip(expected.parameters(), getattr(ref, name).parameters()):
            torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-7, msg=name)
        moved = copy.deepcopy(expected)
        load_stacked(moved, getattr(TD3(4, 2, 2.0, cfg, seed=0), name))  # and they did move from the start
        assert not all(torch.equal(p, q) for p, q in zip(moved.parameters(), expected.parameters())), name


def test_td3_bellman_target_terminated_vs_bootstrapped_first_loss():
    # One transition copied through the whole buffer, so every minibatch is that transition and the
    # first critic loss is sum_k (Q_k(s, a) - y)^2 with the critic as it was before the step.
    s = np.array([0.1, -0.2, 0.3, 0.05], np.float32)
    a = np.array([0.4, -0.6], np.float32)
    s2 = np.array([-0.3, 0.2, 0.0, 0.1], np.float32)
    r = 1.7
    cfg = TD3Config(hidden=32, batch_size=64, buffer_size=1000, policy_noise=0.0)
    for terminated in (1.0, 0.0):
        agent = TD3(4, 2, cfg=cfg, seed=2)
        agent.buffer.add(np.tile(s, (100, 1)), np.tile(a, (100, 1)), np.tile(s2, (100, 1)),
                         np.full(100, r), np.full(100, terminated))
        with torch.no_grad():
            q = agent.critic(torch.tensor(s[None]), torch.tensor(a[None]))[:, 0, 0]
            a2 = agent.actor_target(torch.tensor(s2[None]))
            q2 = agent.critic_target(torch.tensor(s2[None]), a2)[:, 0, 0]
        y = r if terminated else r + 0.99 * min(q2[0].item(), q2[1].item())   # clipped double Q
        expected = (q[0].item() - y) ** 2 + (q[1].item() - y) ** 2
        assert agent.train()["critic_loss"] == pytest.approx(expected, rel=1e-4)


def test_td3_terminated_transitions_not_bootstrapped():
    # r = 1 everywhere.  Terminal: Q -> r = 1.  Not terminal, Q climbs towards r/(1-gamma) = 100.
    q_term = _q_after_training(terminated=1.0)
    assert q_term == pytest.approx(1.0, abs=0.05)
    q_boot = _q_after_training(terminated=0.0)
    assert q_boot > 3.0                       # control: the same run with bootstrapping goes well past r


def test_td3_state_dict_round_trip_via_file(tmp_path):
    a, b = _twin_agents()
    s = np.random.default_rng(5).normal(size=(16, 4))
    assert not np.array_equal(a.select_action(s), b.select_action(s))   # really different before
    a.save(str(tmp_path / "agent.pt"))
    b.load(str(tmp_path / "agent.pt"))
    _assert_same_future(a, b)


def test_td3_state_dict_round_trip_in_process():
    a, b = _twin_agents()
    b.load_state_dict(a.state_dict())
    _assert_same_future(a, b)


def test_td3_learns_double_integrator():
    # Deterministic for a seed (training is bit-reproducible).  At this budget TD3 reaches a near-optimal
    # policy on 6 of 8 seeds (measured for seeds 0-7; seeds 6 and 7 are still oscillating), so one seed
    # that learns is fixed here: a broken update fails it, an unlucky seed cannot make it flaky.
    rng = np.random.default_rng(3)
    env = DoubleIntegrator(rng)
    agent = TD3(2, 1, 1.0, TD3Config(hidden=64), seed=3)
    s = env.reset()
    for step in range(5000):
        a = rng.uniform(-1, 1, 1) if step < 1000 else agent.explore(s, rng)
        s2, r, terminated, truncated = env.step(a)
        agent.buffer.add(s, a, s2, r, terminated)
        s = env.reset() if truncated else s2
        if step >= 1000:
            agent.train()
    # From rest at x0 (inside the training starts) the learned policy must bring the mass near 0 and keep
    # it there at well under half the cost of doing nothing (50 x0^2; bang-bang to rest costs ~0.2 of that).
    for x0 in (0.8, -0.8, 0.4):
        env.x, cost = np.array([x0, 0.0]), 0.0
        for _ in range(50):
            env.x = env.x + env.dt * np.array([env.x[1], float(agent.select_action(env.x)[0])])
            cost += env.x[0] ** 2 + 0.1 * env.x[1] ** 2
        assert abs(env.x[0]) < 0.25 and cost < 0.5 * 50 * x0 ** 2, (x0, env.x, cost)


# =============================================================================
# training
# =============================================================================

SMALL_RUN = trn.TrainConfig(total_steps=900, pd_explr_stps=300, validate_every=300, n_validation=4)


def spy_training(monkeypatch):
    """Record, for every step of the training env, the estimate the reward is computed from, the
    ending and the stage; and keep a handle on the training run's replay buffer."""
    seen = {"steps": [], "buffer": None, "episode_start": []}
    real_step, real_add, real_reset = ut.TrackingEnv.step, td3_module.ReplayBuffer.add, ut.TrackingEnv.reset

    def reset(env, *args, **kwargs):
        start = env.env_steps
        out = real_reset(env, *args, **kwargs)
        if isinstance(env.source, trn.Curriculum):
            seen["episode_start"].append(start)
        return out

    def step(env, action):
        out = real_step(env, action)
        if isinstance(env.source, trn.Curriculum):         # the training env (validation envs fly an EpisodeSet)
            info = out[4]
            seen["steps"].append((env.rel_pos[0, 1:].copy(), env.rel_vel[0, 1:].copy(), env.rel_acc[0, 1:].copy(),
                                  bool(info["success"][0]), bool(info["area_exceeded"][0]), env.stage))
        return out

    def add(buffer, *args):
        seen["buffer"] = buffer
        return real_add(buffer, *args)
    monkeypatch.setattr(ut.TrackingEnv, "step", step)
    monkeypatch.setattr(ut.TrackingEnv, "reset", reset)
    monkeypatch.setattr(td3_module.ReplayBuffer, "add", add)
    return seen


def priced_by_hand(steps, agent, stage=None, cfg=rw.RewardConfig(), g=0.99):
    """Rewards recomputed from Eq. (1)-(7) and the README's ending prices, in `stage` (or each step's own)."""
    out = []
    worst, best = -(cfg.w_p + cfg.w0_v + cfg.w0_a), (100.0 if agent.achievement else 0.0)
    for p, v, a, success, exited, own_stage in steps:
        r = rw.reward(p[None], v[None], a[None], agent, stage or own_stage, cfg)[0]
        r = worst / (1 - g) if exited else r + g * best / (1 - g) if success else r
        out.append(cfg.reward_scale * r)
    return np.array(out, np.float32)


def test_training_curriculum_stage_clock_runs_over_the_td3_phase():
    c = trn.Curriculum("F", trn.TrainConfig(total_steps=20_000, pd_explr_stps=5_000))
    # the PD exploration steps are all stage 1; the 15 000 TD3 steps split 5 000 / 5 000 / 5 000
    assert [c.stage(s) for s in (0, 4_999, 5_000, 9_999, 10_000, 14_999, 15_000, 19_999)] == [1, 1, 1, 1, 2, 2, 3, 3]
    for total, pd in ((3_000, 600), (60_000, 5_000)):             # at any budget
        c = trn.Curriculum("F", trn.TrainConfig(total_steps=total, pd_explr_stps=pd))
        stages = np.array([c.stage(s) for s in range(pd, total)])
        np.testing.assert_allclose(np.bincount(stages)[1:] / (total - pd), [1 / 3] * 3, atol=1e-3)
    fm = trn.Curriculum("FM", trn.TrainConfig(total_steps=20_000, pd_explr_stps=5_000))
    assert fm.moving_from == 10_000 and not fm.moving(9_999) and fm.moving(10_000)
    assert not any(trn.Curriculum("F", trn.TrainConfig()).moving(s) for s in (0, 10_000, 19_999))
    with pytest.raises(ValueError, match="F or FM"):
        trn.Curriculum("M")


@pytest.mark.parametrize("relabel", [True, False])
def test_training_multistage_buffer_relabelled_and_stage_shares_of_td3_updates(monkeypatch, relabel):
    seen = spy_training(monkeypatch)
    res = trn.train("ML", "F", 0, dataclasses.replace(SMALL_RUN, relabel_buffer=relabel))
    agent, stored = rw.AGENTS["ML"], seen["buffer"].rewards()
    assert len(stored) == len(seen["steps"]) == SMALL_RUN.total_steps
    final_stage = seen["steps"][-1][-1]
    assert final_stage == 3 and {s[-1] for s in seen["steps"]} == {1, 2, 3}
    fresh_final, fresh_own = priced_by_hand(seen["steps"], agent, 3), priced_by_hand(seen["steps"], agent)
    # relabelled: every stored transition carries the reward stage 3 gives it; stale: the reward of its own stage
    np.testing.assert_allclose(stored, fresh_final if relabel else fresh_own, rtol=1e-5, atol=1e-9)
    assert np.abs(fresh_final - fresh_own).max() > 1e-5          # the two readings do differ on this run
    # The stage clock: every step is in the stage the TD3-phase clock gives its episode's start (a third
    # of the TD3 steps each: stage 2 from env step 500, stage 3 from 700), and the updates are counted so.
    clock = trn.Curriculum("F", SMALL_RUN)
    starts = seen["episode_start"]
    episode_of = np.searchsorted(starts, np.arange(SMALL_RUN.total_steps), side="right") - 1
    expected = np.array([clock.stage(starts[e]) for e in episode_of])
    np.testing.assert_array_equal([st[-1] for st in seen["steps"]], expected)
    td3_phase = expected[SMALL_RUN.pd_explr_stps:]
    assert res.updates_per_stage == [int(np.sum(td3_phase == k)) for k in (1, 2, 3)]
    n_td3 = SMALL_RUN.total_steps - SMALL_RUN.pd_explr_stps
    assert all(abs(n - n_td3 / 3) <= 200 for n in res.updates_per_stage), res.updates_per_stage


def test_training_fm_selects_only_an_actor_that_has_flown_moving_targets(monkeypatch):
    # A validation stand-in under which the fixed-phase actors look best: FM must still keep a moving-phase one.
    real = trn.evaluate

    def fake_validation(policy, episodes, steps, seed, **kw):
        res = real(policy, episodes, 2, seed, **kw)               # 2 steps: only the shape matters here
        calls.append(1)
        res["E"][:] = 1.0 if len(calls) == 1 else 50.0             # the first validation (step 300) is best
        return res
    for training in ("F", "FM"):
        calls = []
        monkeypatch.setattr(trn, "evaluate", fake_validation)
        res = trn.train("C", training, 0, SMALL_RUN)
        monkeypatch.setattr(trn, "evaluate", real)
        phase = {step: ph for step, ph, _, _ in res.curve}
        if training == "F":
            assert res.best_step == res.curve[0][0] and res.best_score == 1.0
        else:
            assert phase[res.best_step] == "M" and res.best_score == 50.0
            assert res.best_step > SMALL_RUN.total_steps * SMALL_RUN.fm_fixed_fraction


def test_training_validation_flies_with_the_runs_own_reward_config(monkeypatch):
    seen = []
    real = ut.evaluate
    monkeypatch.setattr(trn, "evaluate", lambda *a, **k: seen.append(k.get("reward_cfg")) or real(*a, **k))
    rc = dataclasses.replace(rw.RewardConfig(), max_rel_pos_m=(1.2, 0.9))
    trn.train("C", "F", 0, TINY, reward_cfg=rc)
    assert seen and all(r is rc for r in seen)


def test_training_is_bit_identical_for_a_seed_and_differs_across_seeds():
    a, b, c = (trn.train("MLAE", "F", seed, TINY) for seed in (0, 0, 1))
    assert a.curve == b.curve
    assert torch.equal(a.actor_state["flat"], b.actor_state["flat"])
    assert not torch.equal(a.actor_state["flat"], c.actor_state["flat"])


def test_training_non_finite_observation_is_caught_at_its_step(monkeypatch):
    real_step = ut.TrackingEnv.step
    calls = {"n": 0}

    def poisoned(self, action):
        s, r, te, tr, info = real_step(self, action)
        calls["n"] += 1
        if calls["n"] == 37:
            s = s.copy()
            s[0, 2] = np.nan
        return s, r, te, tr, info

    monkeypatch.setattr(ut.TrackingEnv, "step", poisoned)
    with pytest.raises(FloatingPointError, match=r"run MLAE-F-s0: non-finite observation at env step 37"):
        trn.train("MLAE", "F", 0, TINY)


def test_training_non_finite_loss_is_caught(monkeypatch):
    real_train = TD3.train
    monkeypatch.setattr(TD3, "train", lambda self: {**real_train(self), "critic_loss": float("inf")})
    with pytest.raises(FloatingPointError, match=r"non-finite critic_loss at env step 151"):
        trn.train("C", "F", 0, TINY)


# =============================================================================
# protocols (each reading of the paper's test against a hand-computed case)
# =============================================================================

def test_protocols_nominal_scores_the_rms_of_uavtrack_evaluate_bit_for_bit():
    # The nominal protocol is the test before it was configurable: evaluate's own RMS on the
    # scenarios' test episodes, TEST_STEPS long, the camera seeded by TEST_SEEDS.
    pd = ut.pd_policy(ut.PDGains())
    rows = paper_tests.score(pd, 4, "PD", protocol="nominal")
    for scenario in sc.SCENARIOS:
        res = ut.evaluate(pd, sc.paper_test_episodes(scenario, 4, ut.EnvConfig()), sc.TEST_STEPS[scenario],
                          seed=sc.TEST_SEEDS[scenario])
        got = [r for r in rows if r["scenario"] == scenario]
        assert [r["E_y"] for r in got] == [f"{v:.4f}" for v in res["E"][:, 0]]
        assert [r["E_z_meas"] for r in got] == [f"{v:.4f}" for v in res["E_meas"][:, 1]]


def test_protocols_accumulated_metrics_against_hand_computed_sums():
    # y errors 1, 2, 2 cm and z errors 3, 0, 4 cm over three steps of 0.1 s
    err = np.array([[[0.01, 0.03]], [[0.02, 0.0]], [[0.02, 0.04]]])            # (steps, N=1, 2), m
    want = {"rms": (math.sqrt(9 / 3), math.sqrt(25 / 3)), "root_sum_sq": (3.0, 5.0), "sum_abs": (5.0, 7.0),
            "sum_abs_dt": (0.5, 0.7)}
    for metric, (y, z) in want.items():
        assert np.allclose(pr.accumulated(err, None, metric, 0.1), [[y, z]]), metric
    # an episode that ends after its 2nd step counts 1, 2 cm and 3, 0 cm only
    want2 = {"rms": (math.sqrt(5 / 2), math.sqrt(9 / 2)), "root_sum_sq": (math.sqrt(5), 3.0), "sum_abs": (3.0, 3.0),
             "sum_abs_dt": (0.3, 0.3)}
    for metric, (y, z) in want2.items():
        assert np.allclose(pr.accumulated(err, np.array([2]), metric, 0.1), [[y, z]]), metric
    with pytest.raises(ValueError, match="'mean_abs'"):
        pr.accumulated(err, None, "mean_abs", 0.1)


def test_protocols_fixed_test_may_end_at_algorithm_3s_terminal_state():
    # A UAV that starts on the tag, at rest, is in the terminal state after its first step: evaluate
    # records step 1, and a protocol ending fixed episodes on success counts that step alone.
    cfg = ut.EnvConfig()
    on_tag = sc.fixed_episodes(np.array([[cfg.x_tag_m - cfg.d_ref_m, 0.0, cfg.tag_center_z_m],
                                         [0.0, 0.5, 0.5]]), cfg)
    res = ut.evaluate(ut.pd_policy(ut.PDGains()), on_tag, 50, seed=0)
    assert res["success_step"][0] == 1
    assert res["success_step"][1] > 1                              # from 0.5 m away it takes longer
    ended = pr.Protocol(fixed_ends_on_success=True, metric="root_sum_sq").score(res, "fixed", cfg.dt_s)[0]
    assert np.allclose(ended[0], 100 * np.abs(res["err"][0, 0]))   # one step: sqrt(e1^2) = |e1|
    k = res["success_step"][1]
    assert np.allclose(ended[1], 100 * np.sqrt(np.sum(res["err"][:k, 1] ** 2, axis=0)))
    moving = ut.evaluate(ut.pd_policy(ut.PDGains()), sc.paper_test_episodes("square", 2, cfg), 20, seed=2)
    assert (moving["success_step"] == 0).all()                     # moving targets never end on success


def test_protocols_rp_starts_are_the_nine_rp_positions_in_turn():
    cfg = ut.EnvConfig()
    eps = pr.Protocol(fixed_starts="rp").episodes("fixed", 11, cfg)
    assert np.allclose(eps.drone_start[0], (0, 0.15, 0.5)) and np.allclose(eps.drone_start[8], (0, -0.5, 1.5))
    assert np.allclose(eps.drone_start[9], (0, 0.15, 0.5)) and np.allclose(eps.drone_start[10], (0, 0.15, 1.15))
    sq = pr.Protocol(square_starts="rp").episodes("square", 3, cfg)
    assert np.allclose(sq.drone_start[2], (0, 0.15, 1.5))
    assert np.allclose(sq.targets.position(0.0), pr.NOMINAL.episodes("square", 3, cfg).targets.position(0.0))


def test_protocols_square_of_another_side_and_speed():
    # side 0.5 m at 0.4 m/s: the tag starts at the centre + (-0.25, -0.25) and after 1.25 s (one side)
    # is at (+0.25, -0.25), after 2.5 s at (+0.25, +0.25)
    cfg = ut.EnvConfig()
    eps = pr.Protocol(square_side_m=0.5, square_speed_mps=0.4).episodes("square", 2, cfg)
    centre = np.array([cfg.x_tag_m, 0.0, cfg.tag_center_z_m])
    for t, (y, z) in ((0.0, (-0.25, -0.25)), (1.25, (0.25, -0.25)), (2.5, (0.25, 0.25)), (0.625, (0.0, -0.25))):
        assert np.allclose(eps.targets.position(t), centre + (0, y, z)), t


def test_protocols_blinking_jumps_their_size_and_period():
    cfg = ut.EnvConfig()
    p = pr.Protocol(blink_jump_m=(0.1, 0.075), blink_period_s=1.5, blinking_steps=200)
    eps = p.episodes("blinking", 64, cfg)
    j = eps.targets.jumps
    assert j.shape[1] == math.ceil(200 * 0.1 / 1.5) + 1                 # periods drawn for 20 s
    assert np.abs(j[:, :, 0]).max() <= 0.1 and np.abs(j[:, :, 1]).max() <= 0.075 and (j[:, 0] == 0).all()
    assert np.abs(j[:, 1:, 0]).max() > 0.09                            # uniform: it does reach near the bound
    centre = np.array([cfg.x_tag_m, 0.0, cfg.tag_center_z_m])
    assert np.allclose(eps.targets.position(1.49), centre)
    assert np.allclose(eps.targets.position(1.5)[:, 1:], centre[1:] + j[:, 1])
    assert np.allclose(eps.targets.position(3.0)[:, 1:], centre[1:] + j[:, 2])
    still = pr.Protocol(blink_jump_m=(0.0, 0.0), blink_camera_off_s=1.0).episodes("blinking", 4, cfg)
    assert np.allclose(still.targets.position(7.7), centre)


def test_protocols_blinking_camera_is_blind_on_its_schedule():
    # period 1.5 s, blind 1 s, at 10 Hz: blind at steps 0-9, sees at 10-14, blind at 15-24 ...
    assert [fd.blind(k, 1.5, 1.0, 0.1) for k in (0, 9, 10, 14, 15, 24, 25)] == [True, True, False, False, True,
                                                                                  True, False]
    with pytest.raises(ValueError, match="blink_off_s=0.05"):
        fd.blind(3, 1.5, 0.05, 0.1)
    cfg = ut.EnvConfig()
    p = pr.Protocol(blink_jump_m=(0.0, 0.0), blink_period_s=1.5, blink_camera_off_s=1.0)
    res = ut.evaluate(ut.pd_policy(ut.PDGains()), p.episodes("blinking", 3, cfg), 45, seed=3, record=True,
                      fidelity=p.fidelity("blinking", "nominal"))
    detected = res["series"]["detected"]                            # (steps, N): row k is step k + 1
    blind = np.array([(k + 1) % 15 < 10 for k in range(45)])
    assert not detected[blind].any() and detected[~blind].mean() > 0.8
    assert p.fidelity("fixed", "nominal") == fd.NOMINAL              # the other tests see as always
    with pytest.raises(ValueError, match="randomised"):
        p.fidelity("blinking", "randomised")


def test_protocols_measured_error_and_the_pds_gains():
    cfg = ut.EnvConfig()
    res = ut.evaluate(ut.pd_policy(ut.PDGains()), sc.paper_test_episodes("fixed", 3, cfg), 30, seed=1)
    E, E_meas = pr.Protocol(error="measured").score(res, "fixed", cfg.dt_s)
    assert np.array_equal(E, E_meas) and np.allclose(E, res["E_meas"])
    g = pr.Protocol(pd_kp=0.5, pd_kd=2.0).pd_gains()
    assert g.kp == (1.0, 0.5, 0.5) and g.kd == (1.0, 2.0, 2.0) and g.kp_yaw == ut.PDGains().kp_yaw


def test_protocols_episode_lengths_are_the_steps_flown_and_scored():
    # A fixed test one step long, scored by sum |e|: each episode's E is its error after that one step,
    # which a 1-step evaluate of the same episodes gives; 3 steps give the sum of three.
    cfg = ut.EnvConfig()
    pd = ut.pd_policy(ut.PDGains())
    for steps in (1, 3):
        p = pr.Protocol(fixed_steps=steps, metric="sum_abs")
        assert p.steps("fixed") == steps and p.steps("square") == sc.TEST_STEPS["square"]
        rows = [r for r in paper_tests.score(pd, 2, "PD", protocol=p) if r["scenario"] == "fixed"]
        res = ut.evaluate(pd, sc.paper_test_episodes("fixed", 2, cfg), steps, seed=sc.TEST_SEEDS["fixed"])
        want = 100 * np.abs(res["err"]).sum(axis=0)                     # (N, 2), cm
        assert [float(r["E_y"]) for r in rows] == pytest.approx(want[:, 0], abs=1e-4)
        assert [float(r["E_z"]) for r in rows] == pytest.approx(want[:, 1], abs=1e-4)


def test_protocols_refuse_unknown_readings_naming_them():
    with pytest.raises(ValueError, match="'bogus'.*nominal"):
        pr.resolve("bogus")
    with pytest.raises(ValueError, match="'bogus'.*nominal"):
        paper_tests.score(ut.pd_policy(ut.PDGains()), 2, protocol="bogus")
    for bad, match in ((dict(metric="mean"), "'mean'"), (dict(fixed_starts="far"), "'far'"),
                       (dict(square_steps=0), "square_steps"), (dict(blink_camera_off_s=4.0), "blink_camera_off_s"),
                       (dict(square_side_m=float("nan")), "square_side_m"), (dict(blink_jump_m=(0.1,)), "blink_jump_m")):
        with pytest.raises(ValueError, match=match):
            pr.Protocol(**bad)


# =============================================================================
# paper_tests
# =============================================================================

def test_paper_tests_score_refuses_a_policy_that_returns_nan_or_the_wrong_shape():
    with pytest.raises(ValueError, match="nan"):
        paper_tests.score(lambda s, O: np.full((len(s), 2), np.nan), 2)
    with pytest.raises(ValueError, match=r"shape \(2, 3\)"):
        paper_tests.score(lambda s, O: np.zeros((len(s), 3)), 2)
    for n in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="n_episodes must be a positive integer"):
            paper_tests.score(lambda s, O: np.zeros((len(s), 2)), n)


def test_paper_tests_give_the_rows_of_results_csv():
    pd = ut.pd_policy(ut.PDGains())
    rows = paper_tests.score(pd, 4, "PD", "-", 0)
    assert list(rows[0]) == store.RESULT_FIELDS == paper_tests.FIELDS
    # the call sequence run_experiments used before the tests were public, seeds written out
    for scenario, seed in (("fixed", 1), ("square", 2), ("blinking", 3)):
        eps = sc.scenario_episodes(scenario, 4, seed, ut.EnvConfig())
        res = ut.evaluate(pd, eps, sc.TEST_STEPS[scenario], seed=seed)
        mine = [r for r in rows if r["scenario"] == scenario]
        assert [r["E_y"] for r in mine] == [f"{e:.4f}" for e in res["E"][:, 0]]
        assert [r["E_z_meas"] for r in mine] == [f"{e:.4f}" for e in res["E_meas"][:, 1]]
    # and the values it gave (PD, 4 episodes) before the change
    assert [(r["E_y"], r["E_z"]) for r in rows[::4]] == [("0.2936", "9.7904"), ("8.2927", "7.0572"),
                                                         ("13.7461", "12.0484")]
    assert paper_tests.episodes("blinking", 4).drone_start.tobytes() == eps.drone_start.tobytes()


@pytest.mark.parametrize("rung", ["nominal", "realistic"])
def test_paper_tests_score_batch_gives_each_policy_the_rows_it_gets_alone(rung):
    # three different policies, one of them stateful (the PID's integrator), flown side by side
    policies = [ut.pd_policy(ut.PDGains()), baselines.PIDPolicy(baselines.PIDGains()),
                lambda s, O: np.tanh(3.0 * s[:, :2] - 0.5 * s[:, 2:4])]
    labels = [("PD", "-", 0), ("PID", "-", 0), ("P", "F", 7)]
    batch = paper_tests.score_batch(policies, labels, 3, fidelity=rung)
    assert batch == [paper_tests.score(p, 3, *label, fidelity=rung) for p, label in zip(policies, labels)]
    assert batch[0] != batch[2]                     # the copies did fly different policies
    with pytest.raises(ValueError, match=r"policy of \('bad', 'F', 1\).*shape \(3, 3\)"):
        paper_tests.score_batch([policies[0], lambda s, O: np.zeros((len(s), 3))],
                                [("PD", "-", 0), ("bad", "F", 1)], 3)


# =============================================================================
# checkpoints
# =============================================================================

def numpy_actor(state: dict, s: np.ndarray) -> np.ndarray:
    """mu(s) written out from a checkpoint's flat parameters (nets.StackedMLP's layout: per layer W (in, out)
    then b (out), stack 1; ReLU between layers, tanh on the last, max action 1)."""
    flat, sizes, at, x = state["flat"].double().numpy(), state["sizes"], 0, s
    for l, (i, o) in enumerate(zip(sizes[:-1], sizes[1:])):
        w, b = flat[at:at + i * o].reshape(i, o), flat[at + i * o:at + i * o + o]
        at += i * o + o
        x = x @ w + b
        x = np.maximum(x, 0) if l < len(sizes) - 2 else np.tanh(x)
    assert at == len(flat)
    return x


def test_checkpoints_load_agent_makes_a_committed_actor_a_policy():
    run = HERE / "results" / "paper20" / "runs" / "MLAE-F-s14"
    agent = checkpoints.load_agent(run)
    assert (agent.agent, agent.training, agent.seed, agent.path) == ("MLAE", "F", 14, run / "actor.pt")
    assert agent.labels == {"agent": "MLAE", "training": "F", "seed": 14} and agent.env_cfg == ut.EnvConfig()
    s = np.random.default_rng(0).uniform(-1, 1, (5, 4))
    state = torch.load(run / "actor.pt", weights_only=True)["actor"]
    np.testing.assert_allclose(agent.policy(s, np.zeros((5, 9))), numpy_actor(state, s), atol=1e-5)
    same = checkpoints.load_agent(run / "actor.pt")                 # the file itself: the same agent
    np.testing.assert_array_equal(same.policy(s, None), agent.policy(s, None))
    # an arm trained under 100 ms of delay with the last 2 actions in its state: labelled, and given 4 + 2 * 2 values
    arm = checkpoints.load_agent(HERE / "results/fidelity/arms/latency_100ms_h2/runs/C-F-s0")
    assert arm.agent == "C@latency_100ms+h2" and arm.env_cfg.action_history == 2
    assert arm.policy(np.zeros((3, 8)), None).shape == (3, 2)


def test_checkpoints_load_agent_refuses_bad_input_naming_the_path(tmp_path):
    corrupt = tmp_path / "corrupt" / "actor.pt"
    corrupt.parent.mkdir()
    corrupt.write_bytes((HERE / "results/paper20/runs/MLAE-F-s14/actor.pt").read_bytes()[:100])
    foreign = tmp_path / "foreign.pt"
    torch.save({"something": torch.zeros(1)}, foreign)
    old = tmp_path / "old.pt"
    torch.save({"actor": {}, "agent": "C", "training": "F", "seed": 0}, old)
    for path, why in ((tmp_path / "nowhere", "does not exist"), (tmp_path, "is not a run folder"),
                      (corrupt.parent, "cannot be read"), (corrupt, "cannot be read"),
                      (foreign, "not a uavtrack checkpoint"), (old, "checkpoint format 1, expected 3")):
        with pytest.raises(checkpoints.CheckpointError) as e:
            checkpoints.load_agent(path)
        assert str(path) in str(e.value) and why in str(e.value) and "\n" not in str(e.value)


def test_checkpoints_readme_snippet_loads_and_scores_a_committed_agent():
    readme = (HERE / "README.md").read_text()
    code = next(b for b in re.findall(r"```python\n(.*?)```", readme, re.S) if "checkpoints.load_agent(" in b)
    p = subprocess.run([sys.executable, "-c", code], cwd=HERE, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    median = float(re.fullmatch(r"median E_y, cm: (\S+)\n", p.stdout).group(1))
    assert 0 < median < 100                                           # an error in cm, below the area bound


# =============================================================================
# uavtrack_gym
# =============================================================================

def rollout(reset, step, actions):
    """Fly a fixed action sequence, resetting after each ending; every value each call returned."""
    out = [reset()]
    for a in actions:
        out.append(step(a))
        if np.any(out[-1][2]) or np.any(out[-1][3]):
            out.append(reset())
    return out


def test_uavtrack_gym_env_passes_gymnasiums_checker_without_a_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error")                        # check_env warns on e.g. infinite bounds
        for training in ("F", "FM"):
            env = gymnasium.make("UAVTrack-v0", agent="MLAE", training=training)
            assert isinstance(env.unwrapped, ug.UAVTrackEnv)
            check_env(env.unwrapped)
            s, info = env.reset(seed=0)
            s, r, terminated, truncated, info = env.step(env.action_space.sample())
            assert s.shape == (4,) and type(r) is float and type(terminated) is bool and type(truncated) is bool
            assert info["O"].shape == (9,)


def test_uavtrack_gym_rollout_is_bit_identical_to_tracking_env_through_the_curriculum():
    # FM, 600 steps: the switch to moving squares at env step 300, Algorithm 2's stage 2 from 300
    # (150 PD steps, then thirds of the 450 TD3 steps), stage 3 from 450; episodes end by exits too.
    seed, agent = 5, "MLAE"
    actions = 0.5 * np.random.default_rng(0).uniform(-1, 1, (600, 2))
    env = ug.UAVTrackEnv(agent, "FM", total_steps=600, pd_explr_stps=150)
    tc_ = dataclasses.replace(trn.TrainConfig(), total_steps=600, pd_explr_stps=150)
    assert env.curriculum == trn.Curriculum("FM", tc_)        # train's own schedule
    native = ut.TrackingEnv(1, trn.Curriculum("FM", tc_), rw.AGENTS[agent], seed=seed)
    seeded = iter([seed])

    def native_reset():
        s, info = native.reset()
        return s, {**info, "stage": native.stage, "moving": native.episodes.moving}

    gym_calls = rollout(lambda: env.reset(seed=next(seeded, None)), env.step, actions)
    nat_calls = rollout(native_reset, native.step, actions)
    assert len(gym_calls) == len(nat_calls) > 610                               # over ten episodes
    stages, moving = set(), set()
    for g, n in zip(gym_calls, nat_calls):
        assert g[0].tobytes() == n[0][0].tobytes()                              # observation, bit for bit
        assert g[-1]["O"].tobytes() == n[-1]["O"][0].tobytes()
        if len(g) == 5:
            assert np.float32(g[1]) == n[1][0] and (g[2], g[3]) == (n[2][0], n[3][0])
            assert g[4]["reward_terms"].tobytes() == n[4]["reward_terms"][0].tobytes()
        else:                                                                   # a reset: the curriculum's choice
            assert (g[1]["stage"], g[1]["moving"]) == (n[1]["stage"], n[1]["moving"])
            stages.add(g[1]["stage"]), moving.add(g[1]["moving"])
    assert stages == {1, 2, 3} and moving == {False, True}


def test_uavtrack_gym_pd_boosted_exploration_stores_the_same_transitions_as_train(monkeypatch):
    agents = []

    class Recording(TD3):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            agents.append(self)

    monkeypatch.setattr(trn, "TD3", Recording)
    seed, steps = 3, 400                           # PD exploration only; FM switches to squares at step 200
    trn.train("MLAE", "FM", seed, trn.TrainConfig(total_steps=steps, pd_explr_stps=steps, validate_every=10 ** 9,
                                                n_validation=1))
    env = ug.UAVTrackEnv("MLAE", "FM", total_steps=steps, pd_explr_stps=steps)
    rng, buffer = np.random.default_rng([seed, 1]), ReplayBuffer(4, 2, steps)     # train's noise stream
    s, info = env.reset(seed=seed)
    moving = set()
    while buffer.count < steps:
        assert env.exploring
        a = env.pd_explore(info["O"], rng)                       # Algorithm 1: the PD plus noise
        s2, r, terminated, truncated, info = env.step(a)
        buffer.add(s, a, s2, r, terminated)
        moving.add(info["moving"])
        s = s2
        if terminated or truncated:
            s, info = env.reset()
    assert not env.exploring and moving == {False, True}
    assert agents[0].buffer.count == steps
    assert torch.equal(buffer.rows[:steps], agents[0].buffer.rows[:steps])


def test_uavtrack_gym_observation_bounds_hold_random_and_pd_episodes_including_exits():
    """200 UAVs with held random actions (most exit, fast) and 400 with the PD plus noise (the
    exploration's 0.3, and 1.0, which exits), half on RP starts, half on squares; a clipped
    observation warns, and the warning is an error here, so the unclipped estimates are checked."""
    rng = np.random.default_rng(0)
    peak, exits = np.zeros(4), 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for policy in ("random", "pd 0.3", "pd 1.0"):
            batch = ug.UAVTrackBatch(100, "C", "FM", total_steps=2, pd_explr_stps=0)    # squares from step 1
            for _ in range(2):                                   # the first batch fixed targets, then squares
                s, info = batch.reset(seed=int(rng.integers(1000)))
                held = rng.choice([-1.0, 1.0], (100, 2))
                while not batch.done:
                    if policy == "random":
                        change = rng.random(100) < 0.1
                        held[change] = rng.uniform(-1, 1, (change.sum(), 2))
                        a = held
                    else:
                        a = np.clip(batch.pd_action(info["O"]) + rng.normal(0, float(policy[3:]), (100, 2)), -1, 1)
                    s, r, terminated, truncated, info = batch.step(a)
                    assert s in batch.observation_space
                    peak = np.maximum(peak, np.abs(s[info["active"]]).max(axis=0))
                    exits += int(info["area_exceeded"][info["active"]].sum())
    assert exits > 250 and peak[0] > 1.0                  # the exit steps, past the area, were among them
    assert np.all(peak < ug.observation_high())


def test_uavtrack_gym_batch_samples_n_training_episodes_and_matches_tracking_env():
    tc_ = trn.TrainConfig()
    batch = ug.UAVTrackBatch(6, "MLA", "F")
    native = ut.TrackingEnv(6, trn.Curriculum("F", tc_), rw.AGENTS["MLA"], seed=4)
    actions = 0.3 * np.random.default_rng(1).uniform(-1, 1, (250, 6, 2))
    (sg, ig), (sn, inn) = batch.reset(seed=4), native.reset()
    assert len({tuple(p) for p in native.episodes.drone_start}) == 6                 # n episodes, not one
    assert sg.tobytes() == sn.tobytes() and ig["O"].tobytes() == inn["O"].tobytes()
    k, stored = 0, 0
    while not batch.done:
        g, n = batch.step(actions[k]), native.step(actions[k])
        act = g[4]["active"]
        assert g[0][act].tobytes() == n[0][act].tobytes()         # ended UAVs fly on, clipped to the bounds
        assert np.array_equal(g[0], np.clip(n[0], -ug.observation_high(), ug.observation_high()))
        assert np.array_equal(g[1][act], n[1][act]) and np.all(g[1][~act] == 0)
        assert np.array_equal(g[2], n[2] & act) and np.array_equal(g[3], n[3] & act)
        stored, k = stored + int(act.sum()), k + 1
    assert 0 < stored < 6 * k <= 6 * 200 and batch.env_steps == stored           # the clock counts transitions
    with pytest.raises(RuntimeError, match="call reset"):
        batch.step(actions[0])


def test_uavtrack_gym_vector_env_gives_the_new_episodes_O_after_an_auto_reset():
    envs = gymnasium.make_vec("UAVTrack-v0", num_envs=2, vectorization_mode="sync", agent="C")
    s, info = envs.reset(seed=0)
    resets, ended = 0, np.zeros(2, bool)
    for a in np.random.default_rng(2).choice([-1.0, 1.0], (80, 2, 2)):     # full thrust: exits within ~2 s
        s, r, terminated, truncated, info = envs.step(a)       # an ended sub-env is reset by this step
        # the observation is O's (y, z, v_y, v_z) on every step, auto-reset steps included (a missing
        # info["O"] would read as zeros there)
        np.testing.assert_array_equal(s, info["O"][:, [1, 2, 4, 5]].astype(np.float32))
        resets, ended = resets + int(ended.sum()), terminated | truncated
    assert resets >= 4


def test_uavtrack_gym_discount_and_reward_scale_price_the_endings_and_a_wrong_discount_is_refused():
    rc = rw.RewardConfig()
    worst = -(rc.w_p + rc.w0_v + rc.w0_a)
    for discount, scale in ((0.99, 0.01), (0.9, 1.0)):
        env = ug.UAVTrackEnv("C", "F", discount=discount, reward_scale=scale)
        env.reset(seed=0)
        for _ in range(100):
            s, r, terminated, truncated, info = env.step(np.array([1.0, 1.0]))     # straight out of the area
            if terminated:
                break
        assert info["area_exceeded"] and env.discount == discount and env.reward_scale == scale
        np.testing.assert_allclose(r, scale * worst / (1 - discount), rtol=1e-6)    # Algorithm 3, README 13
    env.check_discount(0.9)
    with pytest.raises(ValueError, match=r"discount 0\.9 .* with 0\.99: make both the same"):
        env.check_discount(0.99)


@pytest.mark.parametrize("kwargs, word", [({"total_steps": -5}, "total_steps must be a positive"),
                                          ({"total_steps": 0}, "total_steps must be a positive"),
                                          ({"pd_explr_stps": -1}, "pd_explr_stps must be a non-negative"),
                                          ({"discount": 1.0}, r"discount must be in \(0, 1\)"),
                                          ({"reward_scale": float("nan")}, "reward_scale must be positive"),
                                          ({"agent": "XY"}, "unknown agent 'XY'"),
                                          ({"render_mode": "ansi"}, "render_mode must be None or one of"),
                                          ({"flight": 1}, "unexpected keyword argument 'flight'")])
def test_uavtrack_gym_make_refuses_bad_arguments_naming_the_value(kwargs, word):
    with pytest.raises((ValueError, TypeError), match=word):
        gymnasium.make("UAVTrack-v0", **kwargs)


def test_uavtrack_gym_step_refuses_a_nan_action_and_never_flies_on_it():
    env = gymnasium.make("UAVTrack-v0").unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="nan"):
        env.step(np.array([np.nan, 0.0], np.float32))
    s, r, *_ = env.step(np.zeros(2, np.float32))
    assert np.isfinite(s).all() and np.isfinite(r)


def test_uavtrack_gym_render_rgb_array_shows_the_tag_where_the_camera_sees_it():
    env = gymnasium.make("UAVTrack-v0", render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    env.reset(seed=3)
    img = env.render()
    assert img.shape == (ug.CAMERA_PANEL_PX[0], ug.CAMERA_PANEL_PX[1] + ug.VIEW_PANEL_PX, 3) and img.dtype == np.uint8
    # the tag's dark pixels in the camera panel lie where tag_camera projects its corners (half resolution)
    te = env.unwrapped.tracking_env
    q, tag = te.quad, te.episodes.targets.position(te.t_s)
    uv, front = camera.tag_corner_pixels(q.pos, q.roll, q.pitch, q.yaw, tag, te.camera_cfg)
    assert front.all()
    cam = img[:, :ug.CAMERA_PANEL_PX[1]]
    rows, cols = np.nonzero((cam == ug.TAG).all(axis=2))
    lo, hi = uv[0].min(axis=0) / 2, uv[0].max(axis=0) / 2
    assert len(rows) > 50 and lo[0] - 1 <= cols.min() and cols.max() <= hi[0] + 1
    assert lo[1] - 1 <= rows.min() and rows.max() <= hi[1] + 1
    assert (cam[6:20, 6:20] == ug.SEEN).all()              # the first fix is a detection
    plain = gymnasium.make("UAVTrack-v0")
    plain.reset(seed=3)
    assert plain.render() is None                          # no render_mode: nothing drawn


# =============================================================================
# experiments.store
# =============================================================================

def test_store_merge_refuses_a_test_episode_twice():
    row = {"agent": "C", "training": "F", "seed": "0", "scenario": "fixed", "episode": "3"}
    store.check_unique_episodes([row, {**row, "episode": "4"}], "x")
    with pytest.raises(store.UsageError, match="C/F/0/fixed/3 .* appears twice"):
        store.check_unique_episodes([row, {**row, "E_y": "1"}, row], "results.csv")


# =============================================================================
# experiments.claims
# =============================================================================

def test_claims_verdicts_follow_the_data():
    errors = {a: 20.0 for a in rw.AGENTS}
    errors.update(MLAE=5.0, CE=40.0, PD=60.0, **{"PD-tuned": 20.0})
    cells = verdicts.Cells(synthetic_rows(errors))
    by_text = {c.text: verdicts.judge(cells, c).verdict for c in claims.paper_claims()}
    assert by_text["MLAE-F has the least Y error of the F agents on the fixed target"] == "holds"
    assert by_text["CE-F has the largest upper errors (90th percentile over test episodes) of the F agents on the "
                   "fixed target"] == "holds"
    assert by_text["PD has the most error on the square target (vs every F agent)"] == "holds"
    assert by_text["MLA has the least error of the FM agents on the fixed target"] == "does not hold"
    assert by_text["MLAE-F is not the best F agent on the blinking target"] == "does not hold"
    assert by_text["MLA-FM is not the best FM agent on the blinking target"] == "holds"       # MLAE-FM is better
    assert by_text["CA-F beats C on the fixed target"] == "equivalent"         # equal by construction
    assert by_text["MLAE-F beats the tuned PD on the fixed target"] == "holds"


def test_claims_cite_the_numbers_of_the_papers_tables():
    # every "Table N: ... a / b" pair a claim quotes is a cell of PAPER_TABLES (rounded as quoted)
    cells = {f"{v:.1f}" for pair in claims.PAPER_TABLES.values() for v in pair}
    quoted = re.findall(r"(\d+\.\d) / (\d+\.\d)", " ".join(c.source for c in claims.paper_claims()))
    assert len(quoted) >= 10 and all(a in cells and b in cells for a, b in quoted), quoted
    assert claims.PAPER_TABLES[("MLAE", "F", "fixed")] == (39.536, 51.4315)            # Table 5, as printed
    assert claims.PAPER_TABLES[("PD", "FM", "blinking")] == (63.443, 74.056)           # Table 7, the PD row
    assert len(claims.PAPER_TABLES) == 3 * 9 * 2


def test_claims_counted_once_cited_and_as_the_paper_states_them():
    all_claims = claims.paper_claims()
    texts = [c.text for c in all_claims]
    assert len(texts) == len(set(texts))
    assert sum("CA-F beats C" in t or "CA-F beats classical C-F on the fixed" in t for t in texts) == 1
    assert all(c.source.startswith("—") == c.ours for c in all_claims)      # every paper claim cites its source
    multistage = [c for c in all_claims if c.text.startswith("multistage")]
    assert {c.text.split()[1] for c in multistage if not c.ours} == {"MLA-F", "MLA-FM"}   # Sec. IV.E names MLA only
    by_text = {c.text: c for c in all_claims}
    # Sec. IV.D's "not the best on blinking" names MLAE (the best F agent) and MLA (the best FM agent)
    assert {(c.args[0], c.args[1]) for c in all_claims if c.kind == "not_best"} == {("MLAE", "F"), ("MLA", "FM")}
    # Table 7 has CA-F ahead of MLA-F on blinking (64.7 vs 75.7): stated that way round
    assert "multistage MLA-F beats combined CA-F on the blinking target" not in by_text
    assert by_text["combined CA-F beats multistage MLA-F on the blinking target"].args[0][0] == "CA"
    for sc in ("fixed", "square", "blinking"):                                # Sec. IV.E's pairs for FM too
        assert f"achievement CA-FM beats classical C-FM on the {sc} target" in by_text
    for sc in ("fixed", "square"):
        assert f"multistage MLA-FM beats combined CA-FM on the {sc} target" in by_text
    # Table 7 FM: CA (66.527 + 71.640) / 2 = 69.08 < MLA (61.153 + 77.516) / 2 = 69.33: CA-FM ahead, as for F
    assert "multistage MLA-FM beats combined CA-FM on the blinking target" not in by_text
    ca_fm = by_text["combined CA-FM beats multistage MLA-FM on the blinking target"]
    assert ca_fm.args[0][:2] == ("CA", "FM") and "mean 69.1" in ca_fm.source and "mean 69.3" in ca_fm.source
    fm_square = next(c for c in all_claims if c.kind == "group_less")
    assert "geometric mean" in fm_square.text and len(fm_square.args[0]) == len(fm_square.args[1]) == 8
    worst_ce = next(c for c in all_claims if c.kind == "worst" and c.args[:2] == ("CE", "F"))
    assert worst_ce.stat == 90 and "box maxima" in worst_ce.source           # the paper's evidence: box tops
    assert any(c.args == (("C", "F", "fixed", "mean"), ("CE", "F", "fixed", "mean")) for c in all_claims)
    assert any(c.args[:2] == ("CAE", "FM") and c.kind == "best" and c.args[3] == "mean" for c in all_claims)


# =============================================================================
# experiments.verdicts
# =============================================================================

def tie_rows(rng, n_agents=4, n_seeds=5, n_episodes=16):
    """Agents drawn from one distribution: seed effects and episode noise, the test episodes shared."""
    episode = rng.gamma(4, 1, n_episodes)                         # each test episode's difficulty, all agents
    rows = []
    for a in range(n_agents):
        for s in range(n_seeds):
            e = episode * np.exp(0.2 * rng.standard_normal()) + 0.5 * rng.standard_normal(n_episodes) ** 2
            rows += [{"agent": f"X{a}", "training": "F", "seed": s, "scenario": "fixed", "episode": i,
                      "E_y": v, "E_z": v} for i, v in enumerate(e)]
    return rows


def test_verdicts_equivalent_only_inside_the_margin_and_inconclusive_otherwise():
    cells = verdicts.Cells(synthetic_rows({"CA": 10.0, "C": 10.2, "CE": 10.0}, n_episodes=32, seeds=range(6)))
    v = verdicts.judge(cells, less_claim("C", "CE"))          # 2 % apart, well resolved: a real difference
    assert v.verdict == "does not hold" and v.interval[0] > 0
    assert v.p_value <= 0.05 and v.p_value == v.p_values[1]
    same = verdicts.judge(cells, less_claim("CA", "CE"))                      # same mean, other episode noise
    assert same.verdict == "equivalent" and same.p_value <= 0.05
    rows = synthetic_rows({"CA": 10.0}, n_episodes=32, seeds=range(6))
    twin = verdicts.Cells(rows + [{**r, "agent": "CE"} for r in rows])      # identical cells: ties count half
    v = verdicts.judge(twin, less_claim("CA", "CE"))
    assert abs(v.p - 0.5) < 0.05 and v.verdict == "equivalent" and v.interval[0] <= 0 <= v.interval[1]
    one_seed = synthetic_rows({"CA": 10.0}, n_episodes=32, seeds=(0,))                 # no seed resampling:
    twin = verdicts.Cells(one_seed + [{**r, "agent": "CE"} for r in one_seed])           # every replicate ties
    v = verdicts.judge(twin, less_claim("CA", "CE"))
    assert (v.p, v.interval, v.verdict) == (0.5, (0.0, 0.0), "equivalent")
    assert verdicts.judge(cells, less_claim("CA", "CE"), margin=0.001).verdict == "inconclusive"
    assert verdicts.verdict((-0.05, 0.08)) == "equivalent" and verdicts.verdict((-0.05, 0.12)) == "inconclusive"
    assert verdicts.verdict((-0.02, -0.01)) == "holds" and verdicts.verdict((0.01, 0.5)) == "does not hold"


def test_verdicts_one_level_holds_only_when_the_95_interval_excludes_zero():
    # Replicates of rel placed by hand: 4000, of which 100 (2.5 %) are >= 0 -> holds, 101 -> not.
    for n_ge0, expected in ((100, "holds"), (101, "inconclusive")):
        r = np.concatenate([np.full(4000 - n_ge0, -0.5), np.full(n_ge0, 0.3)])
        lo, hi = verdicts.order_stat(r, 0.025, False), verdicts.order_stat(r, 0.025, True)
        assert verdicts.verdict((lo, hi)) == expected
        assert (2 * np.mean(r >= 0) <= 0.05) == (expected == "holds")            # its p-value, same level


def test_verdicts_resampled_percentiles_equal_a_materialised_resample():
    rng = np.random.default_rng(3)
    rows = [{"agent": "A", "training": "F", "seed": s, "scenario": "fixed", "episode": i,
             "E_y": v, "E_z": v + 1} for s in range(3) for i, v in enumerate(rng.exponential(3, 128))]
    cells = verdicts.Cells(rows, n_boot=200)
    key = ("A", "F", "fixed", "y")
    counts = cells._episode_counts("fixed", 128).T                          # (replicates, episodes)
    for q in (50, 25, 90):
        by_hand = np.array([[np.percentile(np.repeat(cells.data[key][s], counts[b]), q) for s in range(3)]
                            for b in range(200)])
        assert np.array_equal(cells.per_seed(key, q), by_hand)


def test_verdicts_best_of_a_true_tie_errs_at_most_at_the_level():
    # A true four-way tie: "X0 is best" must neither hold nor fail more often than the level allows.
    rng = np.random.default_rng(11)
    agents = tuple(f"X{a}" for a in range(4))
    best = claims.Claim("X0 best", "s", "best", ("X0", "F", "fixed", "mean", agents))
    not_best = claims.Claim("X0 not best", "s", "not_best", ("X0", "F", "fixed", "mean", agents))
    n_rep, wrong, wrong_not = 300, 0, 0
    for i in range(n_rep):
        cells = verdicts.Cells(tie_rows(rng), seed=i, n_boot=400)
        v = verdicts.judge(cells, best)
        wrong += v.verdict in ("holds", "does not hold")
        w = verdicts.judge(cells, not_best)
        wrong_not += w.verdict in ("holds", "does not hold")
        assert (w.verdict, v.verdict) in {("holds", "does not hold"), ("does not hold", "holds")} or \
            w.verdict == v.verdict                                  # "not the best" mirrors "best"
    slack = 2.5 * (0.05 * 0.95 / n_rep) ** 0.5                      # Monte-Carlo slack of the simulation
    assert wrong / n_rep <= 0.05 + slack and wrong_not / n_rep <= 0.05 + slack


def test_verdicts_best_holds_when_x_beats_each_rival_and_fails_when_one_beats_x():
    rows = synthetic_rows({"A": 5.0, "B": 8.0, "C": 9.0}, n_episodes=32, seeds=range(5))
    cells = verdicts.Cells(rows)
    group = ("A", "B", "C")
    claim = lambda x, kind="best": claims.Claim("c", "s", kind, (x, "F", "fixed", "mean", group))
    assert verdicts.judge(cells, claim("A")).verdict == "holds"
    v = verdicts.judge(cells, claim("B"))
    assert v.verdict == "does not hold" and "vs A" in v.versus
    # theta = B against the best of the others (A at 5): (8 - 5) / 5 = +60 %, inside the interval
    assert v.interval[0] < 0.6 < v.interval[1]
    assert verdicts.judge(cells, claim("C", "worst")).verdict == "holds"
    assert verdicts.judge(cells, claim("B", "not_best")).verdict == "holds"


def test_verdicts_holm_rejects_in_step_down_order():
    # m = 4: thresholds 0.0125, 0.0167, 0.025, 0.05 for the sorted p-values
    assert verdicts.holm([0.01, 0.04, 0.015, None, 0.2]) == [True, False, True, None, False]
    assert verdicts.holm([0.02, 0.001]) == [True, True]          # 0.001 <= 0.025, then 0.02 <= 0.05
    assert verdicts.holm([0.03, 0.03]) == [False, False]         # 0.03 > 0.025 stops the procedure


def test_verdicts_spread_is_per_seed_not_pooled():
    # Agent W: each seed's episodes tight (spread 0.2) but the seeds far apart; agent N: every seed spread 2.
    rows = []
    for agent, seed_offsets, width in (("W", (0, 10, 20, 30), 0.2), ("N", (0, 0, 0, 0), 2.0)):
        for s, off in enumerate(seed_offsets):
            for i in range(20):
                v = 5 + off + width * (i / 19 - 0.5) * 2
                rows.append({"agent": agent, "training": "F", "seed": s, "scenario": "fixed", "episode": i,
                             "E_y": v, "E_z": v})
    cells = verdicts.Cells(rows)
    w, n = ("W", "F", "fixed", "y"), ("N", "F", "fixed", "y")
    assert cells.spread(w) < 0.25 < 1.5 < cells.spread(n)               # per seed: W is the narrow one
    assert cells.between_seed_spread(w) > 10 > cells.between_seed_spread(n) == 0
    pooled_iqr = lambda k: np.subtract(*np.percentile(cells.data[k], [75, 25]))
    assert pooled_iqr(w) > pooled_iqr(n)                               # pooling would say the opposite
    claim = claims.Claim("W narrower", "s", "narrower", ([w], [n]))
    assert verdicts.judge(cells, claim).verdict == "holds"


def per_seed_rows(values: dict, n_episodes: int = 4) -> list:
    """Rows whose every test episode of a seed has the seed's value: {agent: [value of seed 0, 1, ...]}."""
    return [{"agent": agent, "training": "F", "seed": s, "scenario": "fixed", "episode": i, "E_y": v, "E_z": v}
            for agent, vs in values.items() for s, v in enumerate(vs) for i in range(n_episodes)]


def test_verdicts_paired_seeds_resample_the_same_seeds_for_every_agent():
    # B is A doubled seed by seed: paired, every replicate has rel(A, B) = (A - 2A) / A = -1 exactly;
    # unpaired, the medians of two seeds drawn with replacement are 1, 2, 3 (A) and 2, 4, 6 (B) with
    # probabilities 1/4, 1/2, 1/4, and rel >= 0 iff A >= B: P = 1/2 * 1/4 + 1/4 * 1/4 = 3/16.
    rows = per_seed_rows({"A": [1.0, 3.0], "B": [2.0, 6.0]})
    claim = less_claim("A", "B")
    paired = verdicts.judge(verdicts.Cells(rows, paired=True), claim)
    assert paired.interval == (-1.0, -1.0) and paired.verdict == "holds"
    unpaired = verdicts.Cells(rows, paired=False)
    r = verdicts.rel(unpaired.boot(("A", "F", "fixed", "mean")), unpaired.boot(("B", "F", "fixed", "mean")))
    assert abs(np.mean(r >= 0) - 3 / 16) < 0.03 and verdicts.judge(unpaired, claim).verdict == "inconclusive"
    # An agent lacking a seed draws on its own: its comparisons are unpaired
    cells = verdicts.Cells(per_seed_rows({"A": [1.0, 3.0, 2.0], "B": [2.0, 6.0, 4.0], "C": [1.0, 3.0]}))
    pick = lambda a, k: cells._seed_pick((a, "F", "fixed", "mean"), k)
    assert pick("A", 3) is pick("B", 3) and cells.seed_groups() == {("A", "F"): (0, 1, 2), ("B", "F"): (0, 1, 2),
                                                                    ("C", "F"): (0, 1)}
    assert np.array_equal(cells.boot(("B", "F", "fixed", "y")), 2 * cells.boot(("A", "F", "fixed", "y")))
    assert "2 different sets of training seeds" in verdict_checks.same_seeds(cells)      # what tables.md says of it


def test_verdicts_group_less_compares_per_agent_ratios():
    # F cells 2 and 10 cm, FM cells 4 and 10: per-agent FM/F ratios 2 and 1, geometric mean sqrt 2, so
    # rel(F, FM) = 1 - sqrt 2 = -0.414; a mean of cm (6 vs 7) would give -1/6 and let the 10 cm agent dominate.
    rows = [{**r, "training": t} for t, vals in (("F", {"A": [2.0] * 3, "B": [10.0] * 3}),
                                                 ("FM", {"A": [4.0] * 3, "B": [10.0] * 3})) for r in per_seed_rows(vals)]
    cells = verdicts.Cells(rows)
    claim = claims.Claim("F < FM", "s", "group_less", ([("A", "F", "fixed", "mean"), ("B", "F", "fixed", "mean")],
                                                       [("A", "FM", "fixed", "mean"), ("B", "FM", "fixed", "mean")]))
    v = verdicts.judge(cells, claim)
    assert np.allclose(v.interval, 1 - np.sqrt(2)) and v.verdict == "holds"
    assert "geometric mean 1.41 (1.00-2.00 across the 2)" in v.numbers
    with pytest.raises(ValueError, match="2 against 1"):
        verdicts.judge(cells, claims.Claim("x", "s", "group_less", (claim.args[0], claim.args[1][:1])))


# =============================================================================
# experiments.stability
# =============================================================================

def quantile_grid(n_seeds, means=(10.0, 12.0), seed_sd=2.0, episode_sd=0.3, n_episodes=32):
    """Agents A and B whose seeds and test episodes sit at normal quantiles: every grid size has the
    same centre and spread, so a projection made on a few seeds can be checked on more."""
    z = lambda n: np.array([NormalDist().inv_cdf((k + 0.5) / n) for k in range(n)])
    rows = []
    for i, (agent, mean) in enumerate(zip("ABCDEF", means)):
        order = 1 if i % 2 == 0 else -1
        for s, zs in enumerate(z(n_seeds)[::order]):
            values = mean + seed_sd * zs + episode_sd * z(n_episodes)[::order]
            rows += [{"agent": agent, "training": "F", "seed": s, "scenario": "fixed", "episode": i,
                      "E_y": v, "E_z": v} for i, v in enumerate(values)]
    return rows


def test_stability_projection_splits_the_noises_and_predicts_a_larger_grid():
    claim = claims.Claim("A beats B", "s", "less", (("A", "F", "fixed", "mean"), ("B", "F", "fixed", "mean")))
    key = ("A", "F", "fixed", "y")
    views = stability.noise_views(quantile_grid(4))
    assert np.ptp(views["seeds"].boot(key)) > 5 * np.ptp(views["episodes"].boot(key)) > 0
    assert np.ptp(stability.noise_views(quantile_grid(4, seed_sd=0))["seeds"].boot(key)) == 0
    assert verdicts.judge(views["both"], claim).verdict == "inconclusive"     # 20 % apart, 4 seeds of sd 2 cm
    p = [stability.decide_probability(views, claim, 4, n) for n in (4, 8, 40, 400)]
    assert p[0] < 0.05 and p[0] < p[1] < p[2] < p[3]            # today: undecided; more seeds: more likely
    assert p[3] > 0.8 and verdicts.judge(verdicts.Cells(quantile_grid(40)), claim).verdict == "holds"
    # Test-episode noise alone in the way: seeds do not help, more test episodes do.
    noisy = stability.noise_views(quantile_grid(4, means=(50.0, 60.0), seed_sd=0.0, episode_sd=40.0))
    assert stability.decide_probability(noisy, claim, 4, 400) < 0.05
    assert stability.decide_probability(noisy, claim, 4, 4, episode_factor=16) > 0.3
    # The report's table projects to 40 seeds while there are fewer, and to twice and four times today's.
    header = lambda n: verdict_checks.projection_table(views, n, 32, [claim]).splitlines()[4]
    assert [int(w) for w in re.findall(r"P\(decided\), (\d+) seeds", header(34))] == [40, 68, 136]
    assert [int(w) for w in re.findall(r"P\(decided\), (\d+) seeds", header(4))] == [20, 40]
    assert [int(w) for w in re.findall(r"P\(decided\), (\d+) seeds", header(50))] == [100, 200]
    with pytest.raises(ValueError):
        verdicts.Cells([], resample=("runs",))


def test_stability_fresh_seeds_count_reversals_and_confirmations():
    # A beats B on seeds 0-3, B beats A on seeds 4-7 (a reversal on fresh seeds); C = D throughout.
    rows = []
    for s in range(8):
        for agent, e in (("A", 5.0 if s < 4 else 9.0), ("B", 7.0), ("C", 6.0), ("D", 6.0)):
            rows += [{"agent": agent, "training": "F", "seed": s, "scenario": "fixed", "episode": i,
                      "E_y": e + 0.01 * i, "E_z": e + 0.01 * i} for i in range(16)]
    cs = [less_claim("A", "B"), claims.Claim("C<D", "s", "less", (("C", "F", "fixed", "mean"), ("D", "F", "fixed", "mean")))]
    got = stability.fresh_seeds(rows, cs, set(range(4)))
    assert got["claims"]["t"]["first"] == "holds" and got["claims"]["t"]["second"] == "does not hold"
    assert got["reversals"] == ["t"] and got["decided_first"] == 2 and got["confirmed"] == 1     # C = D confirmed
    assert got["seeds"] == (4, 4)
    same = stability.seed_bootstrap(verdicts.Cells(rows), cs, n_resamples=10)
    assert same["C<D"] == 1.0                                     # identical agents: equivalent in every resample
    table = verdict_checks.fresh_seeds_table(got)
    assert "Confirmation rate: of the 2 verdicts the first seeds decide, the fresh seeds confirm 1 (50 %)" in table
    assert "Reversals between holds and does not hold: 1, where at most 0.00 would be expected" in table
    assert stability.expected_null_reversals(54) == pytest.approx(54 * 2 * 0.025 ** 2)       # 0.0675
    # Another grid's seeds 4-7 as the independent check of a grid of seeds 0-3 (its seeds 0-3 left out)
    low, high = stability.split_by_seed(rows, set(range(4)))
    check = stability.independent_check(low, rows, cs, verdicts.Cells(low))
    assert check["seeds"] == [4, 5, 6, 7] and check["reversals"] == ["t"]
    assert (check["decided"], check["confirmed"]) == (2, 1) and check["n_test"] == 0      # no baselines in these rows
    with pytest.raises(ValueError, match="no training seeds that this grid lacks"):
        stability.independent_check(rows, low, cs, verdicts.Cells(rows))


def test_stability_seed_correlations_are_spearmans_with_a_seed_bootstrap_interval():
    # x = 1..5, y = 2 1 4 3 5: rank differences -1 1 -1 1 0, rho = 1 - 6 * 4 / (5 * 24) = 0.8
    cells = verdicts.Cells(per_seed_rows({"X": [1.0, 2, 3, 4, 5], "Y": [2.0, 1, 4, 3, 5], "Z": [10.0, 20, 30, 40, 50]}))
    key = lambda a: (a, "F", "fixed", "mean")
    got = stability.seed_correlations(cells, [(key("X"), key("Y")), (key("X"), key("Z"))], n_boot=400)
    r, lo, hi, _ = got[(key("X"), key("Y"))]
    assert r == pytest.approx(0.8) and lo < 0.8 < hi
    assert got[(key("X"), key("Z"))][:3] == (1.0, 1.0, 1.0)     # monotone: 1 in every resample (ties share ranks)
    assert stability.mean_correlation(got, list(got))[0] == pytest.approx(0.9)
    assert stability.spearman(np.array([3.0, 1, 2]), np.array([30.0, 10, 20])) == pytest.approx(1.0)


# =============================================================================
# experiments.report
# =============================================================================

def test_report_error_reduction_rate_and_cell_medians():
    # best RL agent at ~4 cm against a PD at ~10 cm: the paper's error reduction rate is 60 %
    md, cells = report.tables_markdown(synthetic_rows({"MLAE": 4.0, "PD": 10.0, "PD-tuned": 3.0}),
                                       ["MLAE"], ["F", "FM"], 3, 20, "cmd", 60.0)
    assert abs(cells.point(("MLAE", "F", "fixed", "y")) - 4.0) < 0.1
    lo, hi = cells.interval(("MLAE", "F", "fixed", "y"))
    assert lo < 4.0 < hi and hi - lo < 0.3
    assert "| Error reduction rate (best RL vs PD) | 60 % | 60 % | 60 % | 60 % |" in md


def test_report_lists_only_the_verdicts_that_pass_every_check():
    # CA beats C on seeds 0-2 and on the fresh seeds 3-5; CAE beats C only on 0-2 (fresh: C wins)
    first = synthetic_rows({"C": 10.0, "CA": 4.0, "CAE": 4.0, "PD": 6.0, "PD-tuned": 3.0}, 12, seeds=(0, 1, 2))
    fresh = synthetic_rows({"C": 8.0, "CA": 3.0, "CAE": 12.0}, 12, seeds=(3, 4, 5))
    md, _ = report.tables_markdown(first + fresh, ["C", "CA", "CAE"], ["F", "FM"], 6, 12, "cmd", None,
                                   fresh_from=3, mc_seeds=1)
    robust = md.split("### Verdicts that pass every check")[1].split("###")[0]
    assert "| CA-F beats C on the fixed target | holds |" in robust
    assert "CAE-F beats C on the fixed target" not in robust          # the fresh seeds reverse it
    assert "CAE-F beats C on the fixed target | inconclusive | holds | does not hold **(reversed)**" in md


def test_report_no_verdict_contradicts_its_printed_interval():
    errors = {a: 10.0 + i for i, a in enumerate(rw.AGENTS)}
    errors.update(PD=14.0, **{"PD-tuned": 10.5})
    md = report.claims_table(verdicts.Cells(synthetic_rows(errors, n_episodes=24, seeds=range(4))), 4)
    table = md.split("\n\n")[1].splitlines()[2:]
    seen = set()
    for line in table:
        cols = [c.strip() for c in line.strip("|").split("|")]
        lo, hi = (float(x.replace("%", "")) for x in cols[3].split(","))
        v = cols[4]
        seen.add(v)
        assert {"holds": hi < 0, "does not hold": lo > 0, "equivalent": -10 < lo and hi < 10,
                "inconclusive": lo <= 0 <= hi and not (-10 < lo and hi < 10)}[v], line
        assert (float(cols[5]) <= 0.05) == (v != "inconclusive"), line             # its p-value, same level
    assert {"holds", "does not hold"} <= seen
    assert report.pct(-0.004) == "-0.4 %" and report.pct(0.0996) == "+9.96 %" and report.pct(0.25) == "+25 %"


def test_report_margin_table_counts_the_verdicts_at_each_margin_and_at_the_sensing_cm():
    # Paired seeds: A = 1.0, 1.1 cm and B = 1.1, 1.0 give rel -0.1 (1/4), 0 (1/2), +0.1 (1/4): the interval
    # is [-10 %, +10 %], equivalent only at a margin above 10 %; the sensing margin's 0.5 cm over the better cell
    # (1.05 cm) is +-48 %: equivalent.
    cells = verdicts.Cells(per_seed_rows({"A": [1.0, 1.1], "B": [1.1, 1.0]}))
    claim = less_claim("A", "B")
    assert verdicts.judge(cells, claim).interval == pytest.approx((-0.1 / 1.0, 0.1 / 1.0), abs=1e-9)
    assert verdict_checks.better_cell(cells, claim) == pytest.approx(1.05)
    table = verdict_checks.margin_table(cells, [claim])
    assert "| ±5 % | 0 | 0 | 0 | 1 |" in table and "| ±10 % (the rule) | 0 | 0 | 0 | 1 |" in table
    assert "| ±15 % | 0 | 0 | 1 | 0 |" in table and "| ±0.5 cm (sensing) | 0 | 0 | 1 | 0 |" in table
    worst = claims.Claim("w", "s", "worst", ("A", "F", "fixed", "mean", ("A", "B")))
    assert verdict_checks.better_cell(verdicts.Cells(per_seed_rows({"A": [9.0], "B": [3.0], "C": [5.0]})),
                              claims.Claim("w", "s", "worst", ("A", "F", "fixed", "mean", ("A", "B", "C")))) == 5.0
    assert verdict_checks.better_cell(cells, worst) == pytest.approx(1.05)


def test_report_cli_reports_a_subset_of_trainings_and_seeds(tmp_path, capsys):
    path = tmp_path / "results.csv"
    rows = synthetic_rows({"MLAE": 4.0, "C": 10.0, "PD": 8.0, "PD-tuned": 3.0}, seeds=range(4))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    report.main([str(path), "--training", "F", "--seed", "0", "2"])
    out = capsys.readouterr().out
    assert "2 seed(s) per agent" in out and "| F E_y | F E_z |" in out and "FM E_y" not in out
    assert "| MLAE-F beats the tuned PD on the fixed target *(ours)* |" in out
    with pytest.raises(SystemExit):
        report.main([str(path), "--seed", "7"])                    # nothing left to report
    with pytest.raises(SystemExit):
        report.main([str(path), "--pooled"])                       # --pooled needs two files
    with pytest.raises(SystemExit):
        report.main([str(path), str(path), "--seed", "0"])         # a subset is of one file
    with pytest.raises(SystemExit):
        report.main([str(path), "--fresh-from", "4"])              # seeds 0-3: nothing from 4 on


def test_fresh_from_sets_which_seeds_check_the_others():
    assert report.first_seeds_of(range(14, 34), None) is None                  # the default: the lower half
    assert report.first_seeds_of(range(34), 14) == set(range(14))
    for bad in (0, 34, 99):
        with pytest.raises(ValueError, match="splits nothing"):
            report.first_seeds_of(range(34), bad)
    rows = synthetic_rows({"MLAE": 4.0, "C": 10.0, "PD": 8.0, "PD-tuned": 3.0}, seeds=range(6))
    agents, trainings, n = report.labels_present(sorted({f"{r['agent']}-{r['training']}-s{r['seed']}"
                                                         for r in rows if r["training"] != "-"}))
    md = lambda **kw: report.tables_markdown(rows, agents, trainings, n, 4, "c", None, mc_seeds=1, **kw)[0]
    assert "The verdicts of the first 3 training seeds alone and of the other 3" in md()
    assert "The verdicts of the first 2 training seeds alone and of the other 4" in md(fresh_from=2)


def test_report_versions_table_flags_a_real_change_only():
    before = synthetic_rows({"MLAE": 4.0, "C": 10.0})
    same = report.versions_table(before, synthetic_rows({"MLAE": 4.0, "C": 10.0}))
    assert "\n0 of 12 cells outside" in same
    better = report.versions_table(before, synthetic_rows({"MLAE": 3.0, "C": 10.0}))
    assert "| MLAE-F | fixed | 4.0" in better and "| 1.00 |" in better
    assert "\n6 of 12 cells outside" in better                 # the six MLAE cells moved, the six C cells did not


def test_report_pooled_rows_renumber_the_second_grid_and_keep_one_baseline():
    a, b = synthetic_rows({"MLAE": 4.0, "PD": 10.0}), synthetic_rows({"MLAE": 5.0, "PD": 10.0})
    pooled = report.pooled_rows(a, b)
    assert {int(r["seed"]) for r in pooled if r["agent"] == "MLAE"} == {0, 1, 2, 3, 4, 5}
    assert sum(r["agent"] == "PD" for r in pooled) == sum(r["agent"] == "PD" for r in a)
    assert abs(verdicts.Cells(pooled).point(("MLAE", "F", "fixed", "y")) - 4.5) < 0.6     # between the two grids


# =============================================================================
# experiments.sensitivity
# =============================================================================

def test_sensitivity_arm_replaces_only_the_cells_it_trained():
    base = synthetic_rows({"C": 10.0, "CA": 4.0, "PD": 6.0}, n_episodes=4)
    arm = [r for r in synthetic_rows({"CA": 9.0}, n_episodes=4) if r["training"] == "F"]
    mixed = sensitivity.with_cells_of(base, arm)
    cells = verdicts.Cells(mixed)
    assert abs(cells.point(("CA", "F", "fixed", "y")) - 9.0) < 0.3          # the arm's CA-F
    assert abs(cells.point(("CA", "FM", "fixed", "y")) - 4.0) < 0.3         # the baseline's CA-FM
    assert abs(cells.point(("C", "F", "fixed", "y")) - 10.0) < 0.3 and len(mixed) == len(base)
    claim_of = {c.text: c for c in claims.paper_claims()}
    assert sensitivity.claim_cells(claim_of["CA-F beats PD on the fixed target"]) == {("CA", "F"), ("PD", "F")}
    assert len(sensitivity.claim_cells(claim_of["MLA has the least error of the FM agents on the fixed target"])) == 8
    gains = sensitivity.pd_gains(2.0, 0.5)                                  # Kp = omega^2, Kd = 2 zeta omega
    assert gains.kp[1:] == (4.0, 4.0) and gains.kd[1:] == (2.0, 2.0) and sensitivity.pd_gains(*sensitivity.GUESS) == ut.PDGains()


def test_sensitivity_exit_price_factor_scales_only_the_exit_and_its_default_keeps_old_runs_reusable():
    # x100 penalties with the exit price held at the baseline's ratio to success: factor 1/100
    rc = dataclasses.replace(rw.RewardConfig(), w_p=100.0, w0_v=50.0, w0_a=25.0, exit_price_factor=0.01)
    env = make_env([0, 0.95, 1.0], agent="CA", reward_cfg=rc)
    env.reset(seed=0)
    for _ in range(20):
        s, r, terminated, truncated, info = env.step(np.array([[1.0, 0.0]]))
        if terminated[0]:
            break
    assert info["area_exceeded"][0]
    # worst step reward -(100 + 50 + 25) = -175, for ever at gamma 0.99: -17 500, times 0.01 (factor), times 0.01 (scale)
    np.testing.assert_allclose(r[0], -175 / 0.01 * 0.01 * 0.01, rtol=1e-6)
    # a run stored before the field existed (its settings lack it) is reusable by today's default job,
    # and refused, naming the field, by a job that sets it (store.normalise_settings fills the default)
    today = rx.run_settings(rx.parse_args(["--agent", "CA"]), trn.TrainConfig())
    old = copy.deepcopy(today)
    del old["reward_cfg"]["exit_price_factor"]
    old["reward_cfg"]["stage_fractions"] = old["train_cfg"].pop("stage_fractions")   # and the older layout
    store.refuse_reuse(Path("run"), store.RESULTS_VERSION, old, today, "fix")
    held = rx.run_settings(rx.parse_args(["--agent", "CA", "--penalty-scale", "100", "--exit-price-factor", "0.01"]),
                           trn.TrainConfig())
    assert held["reward_cfg"]["exit_price_factor"] == 0.01
    with pytest.raises(store.UsageError, match=r"reward_cfg.exit_price_factor: 1.0 -> 0.01"):
        store.refuse_reuse(Path("run"), store.RESULTS_VERSION, old, held, "fix")


# =============================================================================
# experiments.design
# =============================================================================

def design_arm(folder: Path, effects: dict, seeds=range(5)):
    """A results.csv of F runs with E = effects[agent] (small episode noise) for every agent given."""
    rows = [{**r, "E_y_meas": 0, "E_z_meas": 0, "exited": 0}
            for r in synthetic_rows(effects, n_episodes=16, seeds=seeds) if r["training"] != "FM"]
    folder.mkdir(parents=True)
    with open(folder / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def test_design_effects_and_difference_in_differences(tmp_path):
    ach, cls = rw.FAMILIES["achievement"], rw.FAMILIES["classical"]
    # baseline: achievement 4 cm, classical 8 cm (effect 4 / 8 - 1 = -50 %); x100: achievement 10, classical 5
    # (+100 %); scale 1: achievement 2.5 (against the x100 classical runs, 5: -50 %).
    design_arm(tmp_path / "baseline", {**{a: 4.0 for a in ach}, **{a: 8.0 for a in cls}, "PD": 9.0})
    design_arm(tmp_path / "weights_x100", {**{a: 10.0 for a in ach}, **{a: 5.0 for a in cls}, "PD": 9.0})
    rows, present = design.design_rows(tmp_path)
    assert present == [(0.01, 1), (0.01, 100)]                          # the scale-1 cell is missing
    design_arm(tmp_path / "scale_1", {a: 2.5 for a in ach})
    rows, present = design.design_rows(tmp_path)
    assert present == list(design.DESIGN)
    assert sum(r["agent"].endswith("@weights_x100") and r["agent"].startswith("C@") for r in rows) == 5 * 3 * 16
    e = design.design_effects(rows, present)
    got = lambda cell: e["cells"][(cell, "fixed")]
    assert abs(got((0.01, 1))["d"] + 0.5) < 0.02 and got((0.01, 1))["verdict"] == "holds"
    assert abs(got((0.01, 100))["d"] - 1.0) < 0.05 and got((0.01, 100))["verdict"] == "does not hold"
    assert abs(got((1, 1))["d"] + 0.5) < 0.02
    # ratio x1 -> x100 at scale 0.01: (1 + 1.0) / (1 - 0.5) - 1 = +300 %; x100 -> x1 (classical fixed): 2.5 / 10 - 1
    did = {n: v for (n, sc), v in e["did"].items() if sc == "fixed"}
    assert abs(did["penalty x1 -> x100 at scale 0.01 (bonus/penalty ratio / 100)"]["d"] - 3.0) < 0.2
    assert abs(did["(0.01, x100) -> (1, x1): bonus/penalty ratio x 100, the classical runs the same"]["d"] + 0.75) < 0.02
    own = e["own_scale"]["fixed"]                # achievement best at scale 1 (2.5), classical at product 1 (5)
    assert own["achievement_cell"] == (1, 1) and own["classical_cell"] == (1, 1) and abs(own["d"] + 0.5) < 0.02
    # the scale's own effect at penalty x1: achievement 4 -> 2.5 (-37.5 %), classical 8 -> 5 (-37.5 %), every agent alike
    assert abs(e["scale"][("achievement family", "fixed")]["d"] + 0.375) < 0.02
    assert abs(e["scale"][("C", "fixed")]["d"] + 0.375) < 0.03 and e["scale"][("C", "fixed")]["verdict"] == "holds"
    assert {n for n, sc in e["scale"] if sc == "fixed"} == {"achievement family", "classical family", *ach, *cls}
    md = "\n".join(design.render_design(e, present))
    assert "fixed: (0.01, ×1) achievement beats classical; (0.01, ×100) classical beats achievement" in md
    assert "exit price held" not in md                                      # the variant's arm is missing
    # the exit-price variant of (0.01, x100): achievement 4 against the x100 classical runs (5): -20 %,
    # against that cell's +100 %: (1 - 0.2) / (1 + 1.0) - 1 = -60 %
    design_arm(tmp_path / "exit_price_held", {a: 4.0 for a in ach})
    e = design.design_effects(*design.design_rows(tmp_path))
    assert abs(e["variants"][("0.01, ×100, exit price held", "fixed")]["d"] + 0.2) < 0.02
    assert abs(e["did"][("(0.01, x100) -> 0.01, ×100, exit price held", "fixed")]["d"] + 0.6) < 0.02
    md = "\n".join(design.render_design(e, present))
    assert "| 0.01, ×100, exit price held | exit_price_held / weights_x100 |" in md
    assert "(0.01, ×100, exit price held) achievement beats classical" in md
    assert "scale 0.01 -> 1 at penalty ×1: classical better (-38 %), achievement better (-38 %)" in md


# =============================================================================
# experiments.budget
# =============================================================================

def test_budget_rule_picks_the_first_budget_within_5_percent_of_the_longest():
    best = {20_000: 10.0, 25_000: 6.0, 30_000: 5.1, 40_000: 5.0, 50_000: 4.95, 60_000: 4.9}
    rows = [{"run": f"CA-F-s{s}", "step": step, "val_E_cm": e + 0.01 * s} for s in range(3)
            for step, e in best.items()]
    rows += [{"run": "CA-F-s0", "step": 27_500, "val_E_cm": 50.0}]           # a bad evaluation: selection ignores it
    md, chosen = budget.summary(rows, "cmd")
    assert chosen == 30_000, md                                             # 5.1 -> 4.9 is 4 %; 6.0 -> 4.9 is 18 %
    still_learning = [{**r, "val_E_cm": r["val_E_cm"] * (0.5 if r["step"] == 60_000 else 1)} for r in rows]
    assert budget.summary(still_learning, "cmd")[1] is None                 # the longest budget has not converged


# =============================================================================
# experiments.provenance
# =============================================================================

def test_provenance_committed_summaries_match_their_committed_inputs():
    # end to end: each run's rows -> results.csv (unmerged_rows; a packed grid's: the next test) -> tables.md
    # (the hash it records); a fidelity rung's rows -> the study's summary.md
    root = Path(__file__).parent / "results"
    must = [root / "sensitivity" / "summary.md", root / "budget" / "summary.md", root / "calibration" / "summary.md",
            root / "paper20" / "tables.md", root / "paper" / "tables.md",
            root / "fidelity" / "arms" / "latency_100ms" / "tables.md", root / "fidelity" / "summary.md",
            root / "realparts" / "engine_summary.md", root / "realparts" / "detector_summary.md",
            root / "realparts" / "summary.md"]
    for summary in must:
        assert provenance.recorded_inputs(summary.read_text()), f"{summary} records no inputs"
    for summary in sorted({*must, *root.rglob("tables.md")}):
        stale = provenance.stale_inputs(summary)
        assert not stale, f"{summary} no longer matches its inputs ({'; '.join(stale)}): regenerate it"
    merged = {p.parent: provenance.unmerged_rows(p.parent) for p in root.rglob("results.csv")}
    assert not {d: why for d, why in merged.items() if why}, "a results.csv is not the merge of its runs: merge again"
    assert sum(why == [] for why in merged.values()) >= 5       # the grids kept per run (paper20, the retrained arms)
    assert {d for d, why in merged.items() if why is None and not pack.is_packed(d)} == {root / "bf16",
                                                                                         root / "sensitivity" / "pd_gains"}


def test_provenance_unmerged_rows_name_the_run_whose_rows_changed(tmp_path):
    header, row = "agent,E_y", ["C,1.0", "C,2.0", "PD,3.0"]
    for run, lines in (("C-F-s0", row[:2]), ("baselines", row[2:])):
        (tmp_path / "runs" / run).mkdir(parents=True)
        (tmp_path / "runs" / run / "episodes.csv").write_text("\r\n".join([header, *lines]) + "\r\n")
    (tmp_path / "results.csv").write_text("\r\n".join([header, row[2], row[1], row[0]]) + "\r\n")
    assert provenance.unmerged_rows(tmp_path) == []                               # any order
    (tmp_path / "runs" / "C-F-s0" / "episodes.csv").write_text("\r\n".join([header, "C,1.5", row[1]]) + "\r\n")
    assert provenance.unmerged_rows(tmp_path) == ["runs/C-F-s0/episodes.csv: 1 of its 2 rows not in results.csv",
                                                  "results.csv: 1 rows from no run"]
    (tmp_path / "results.csv").write_text("\r\n".join([header, row[2], row[1], "C,1.5", row[1]]) + "\r\n")
    assert provenance.unmerged_rows(tmp_path) == ["results.csv: 1 rows from no run"]     # a row merged twice
    assert provenance.unmerged_rows(tmp_path / "runs") is None


def test_provenance_line_names_each_input_and_notices_a_change(tmp_path):
    (tmp_path / "a.csv").write_text("x\n1\n")
    (tmp_path / "out").mkdir()
    line = provenance.inputs_line([tmp_path / "a.csv"], tmp_path / "out")
    # sha256 of b"x\n1\n", worked out with hashlib here
    assert f"`../a.csv` {hashlib.sha256(b'x' + bytes([10]) + b'1' + bytes([10])).hexdigest()}" in line
    (tmp_path / "out" / "summary.md").write_text("# s\n\n" + line + "\n")
    assert provenance.stale_inputs(tmp_path / "out" / "summary.md") == []
    (tmp_path / "a.csv").write_text("x\n2\n")
    assert provenance.stale_inputs(tmp_path / "out" / "summary.md") == ["../a.csv: changed"]
    assert provenance.stale_inputs(tmp_path / "a.csv") is None


# =============================================================================
# experiments.pack
# =============================================================================

def _grid(folder: Path, runs: dict, source: Path | None = None) -> None:
    """A finished grid by hand: runs/<run>/ with episodes.csv, meta.json, curve.csv, actor.pt (a borrowed
    one also under `source`), and results.csv / curves.csv as run_experiments.write_outputs merges them."""
    base = folder / "runs" / "baselines"
    base.mkdir(parents=True)
    store.write_csv(base / "episodes.csv", [dict(zip(store.RESULT_FIELDS, ["PD", "-", 0, "fixed", 0, 9.5, 9, 9, 9, 0]))],
                    store.RESULT_FIELDS)
    store.write_json(base / "meta.json", {"results_version": 3})
    (base / "tuned_pd.json").write_text('{"kp": [1.0, 2.0, 2.0]}')      # not as write_json writes: it stays
    for name, (e_y, borrowed) in runs.items():
        run = folder / "runs" / name
        run.mkdir()
        agent, training, seed = trn.parse_run_name(name)
        store.write_csv(run / "episodes.csv", [dict(zip(store.RESULT_FIELDS, [agent, training, seed, "fixed", i, e, 1.5,
                                                                              e, 1.5, 0])) for i, e in enumerate(e_y)],
                        store.RESULT_FIELDS)
        store.write_csv(run / "curve.csv", [{"step": 2500 * (i + 1), "phase": "F", "stage": 1, "E": e} for i, e in
                                            enumerate(e_y)], ["step", "phase", "stage", "E"])
        store.write_json(run / "meta.json", {"run": name, "settings": {"lr": 0.001}, "best_step": 2500})
        (run / "actor.pt").write_bytes(f"weights of {name}".encode())
        if borrowed:
            (source / "runs" / name).mkdir(parents=True)
            (source / "runs" / name / "actor.pt").write_bytes(f"weights of {name}".encode())
    names = list(runs)
    store.write_csv(folder / "results.csv", rx.merged_rows(folder, names), store.RESULT_FIELDS)
    store.write_csv(folder / "curves.csv", rx.merged_curves(folder, names), ["run", "step", "phase", "stage", "E"])


def _files(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_pack_grid_keeps_one_file_per_grid_and_unpacks_byte_for_byte(tmp_path):
    grid, src = tmp_path / "grid", tmp_path / "src"
    _grid(grid, {"MLAE-F-s1": ([3.25, 4.0], True), "C-F-s0": ([1.0, 2.0], False)}, src)   # results.csv: not in name order
    before = _files(grid)
    assert pack.pack_grid(grid, actors_from=src) == 9      # 2 + 4 + 3 files: tuned_pd.json and the owned actor stay
    assert sorted(_files(grid)) == ["curves.csv", "results.csv", "runs.json", "runs/C-F-s0/actor.pt",
                                    "runs/baselines/tuned_pd.json"]
    index = json.loads((grid / "runs.json").read_text())["runs"]
    assert index["MLAE-F-s1"]["episodes.csv"] == [1, 3] and index["C-F-s0"]["episodes.csv"] == [3, 5]
    assert index["MLAE-F-s1"]["actor.pt"] == {"from": "../src/runs/MLAE-F-s1/actor.pt", "sha256":
                                              hashlib.sha256(b"weights of MLAE-F-s1").hexdigest()}
    assert pack.problems(grid) == []
    rows = pack.run_rows(grid)
    assert [r["E_y"] for r in rows["MLAE-F-s1"]] == ["3.25", "4.0"] and list(rows) == ["C-F-s0", "MLAE-F-s1", "baselines"]
    assert pack.run_metas(grid)["C-F-s0"]["best_step"] == 2500
    with pytest.raises(store.UsageError, match="is packed"):
        pack.refuse_packed(grid, "--out ")
    pack.unpack_grid(grid)
    assert _files(grid) == before                          # every file back, the borrowed actor copied from src
    # what problems catches: a row given to another run, a changed borrowed actor
    pack.pack_grid(grid, actors_from=src)
    text = (grid / "results.csv").read_text()
    (grid / "results.csv").write_text(text.replace("MLAE,F,1,fixed,1", "MLAE,F,2,fixed,1"))
    (src / "runs" / "MLAE-F-s1" / "actor.pt").write_bytes(b"retrained")
    assert pack.problems(grid) == ["MLAE-F-s1: its rows in results.csv are [('MLAE', 'F', '1'), ('MLAE', 'F', '2')]",
                                   "MLAE-F-s1: its actor ../src/runs/MLAE-F-s1/actor.pt is missing or changed"]


def test_pack_committed_packed_grids_are_whole_and_their_runs_merge_to_their_results_byte_for_byte(tmp_path):
    # a packed grid's tables regenerate from it: its runs unpacked and merged again by run_experiments'
    # merge give its results.csv and curves.csv byte for byte (and tables.md records results.csv's hash)
    root = Path(__file__).parent / "results"
    packed = sorted(p.parent for p in root.rglob(pack.INDEX))
    assert {root / "paper", root / "paper_128ep", root / "sensitivity" / "baseline"} <= set(packed)
    for grid in packed:
        assert pack.problems(grid) == [], grid
        index = json.loads((grid / pack.INDEX).read_text())
        dest = tmp_path / grid.relative_to(root)
        pack.unpack_runs(grid, index, dest, actors=False)
        runs = sorted((n for n in index["runs"] if n != "baselines"), key=lambda n: index["runs"][n]["episodes.csv"])
        store.write_csv(dest / "results.csv", rx.merged_rows(dest, runs), store.RESULT_FIELDS)
        store.write_csv(dest / "curves.csv", rx.merged_curves(dest, runs), ["run", *rx.CURVE_FIELDS])
        for f in ("results.csv", "curves.csv"):
            assert (dest / f).read_bytes() == (grid / f).read_bytes(), f"{grid / f} is not the merge of its runs"


def test_pack_grid_refuses_a_grid_whose_runs_are_not_merged_and_removes_nothing(tmp_path):
    grid = tmp_path / "grid"
    _grid(grid, {"C-F-s0": ([1.0, 2.0], False)})
    store.write_csv(grid / "runs" / "C-F-s0" / "episodes.csv", [dict(zip(store.RESULT_FIELDS, ["C", "F", 0, "fixed", 0,
                                                                                         7, 1.5, 7, 1.5, 0]))],
                    store.RESULT_FIELDS)                    # edited after the merge
    before = _files(grid)
    with pytest.raises(store.UsageError, match="not a block of the merged file"):
        pack.pack_grid(grid)
    assert _files(grid) == before


def test_pack_cli_bad_folders_are_one_line_and_exit_2(tmp_path, capsys):
    (tmp_path / "unmerged" / "runs").mkdir(parents=True)
    for args, word in ((["nowhere"], "nowhere has no runs/ folder"), ([str(tmp_path / "unmerged")], "has no results.csv"),
                       (["--unpack", str(tmp_path / "unmerged")], "is not packed")):
        assert pack.main(args) == 2
        err = capsys.readouterr().err
        assert word in err and len(err.strip().splitlines()) == 1


def test_pack_rung_merges_its_run_files_and_the_study_reads_both_layouts(tmp_path):
    from experiments import fidelity as xf
    d = tmp_path / "nominal"
    (d / "runs").mkdir(parents=True)
    row = lambda agent, seed, e: dict(zip(store.RESULT_FIELDS, [agent, "F", seed, "fixed", 0, e, e, e, e, 0]))
    store.write_csv(d / "baselines.csv", [row("PD", 0, 9.0)], store.RESULT_FIELDS)
    store.write_csv(d / "runs" / "paper20__C-F-s1.csv", [row("C", 1, 1.5)], store.RESULT_FIELDS)
    store.write_csv(d / "runs" / "arm__C-F-s0.csv", [row("C@arm", 0, 2.5)], store.RESULT_FIELDS)
    before, rows = _files(d), xf.rung_rows(d)
    assert pack.pack_rung(d) == 2
    assert sorted(_files(d)) == ["baselines.csv", "runs.csv"]
    assert (d / "runs.csv").read_text().splitlines()[1:] == ["arm__C-F-s0,C@arm,F,0,fixed,0,2.5,2.5,2.5,2.5,0",
                                                             "paper20__C-F-s1,C,F,1,fixed,0,1.5,1.5,1.5,1.5,0"]
    assert xf.rung_rows(d) == rows
    store.write_csv((d / "runs").mkdir() or d / "runs" / "paper20__C-F-s1.csv", [row("C", 1, 1.5)], store.RESULT_FIELDS)
    with pytest.raises(store.UsageError, match="also in"):  # a run re-tested again beside its packed rows
        xf.rung_rows(d)
    (d / "runs" / "paper20__C-F-s1.csv").unlink()
    pack.unpack_rung(d)
    assert _files(d) == before


def _fake_run(folder: Path, name: str, e_y: list, machine=None) -> None:
    run = folder / "runs" / name
    run.mkdir(parents=True)
    rows = [dict(zip(store.RESULT_FIELDS, ["C", "F", 0, scenario, i, e, 2 * e, e, 2 * e, 0]))
            for scenario in ("fixed", "square") for i, e in enumerate(e_y)]
    store.write_csv(run / "episodes.csv", rows, store.RESULT_FIELDS)
    (run / "meta.json").write_text(json.dumps({"machine": machine} if machine else {}))


def test_reproduce_counts_identical_rows_and_each_runs_median_shift(tmp_path):
    a, b = tmp_path / "committed", tmp_path / "here"
    m = {"cpu": "X", "numpy": "2", "numpy_simd": ["X86_V2", "X86_V3"], "torch_cpu_capability": "AVX2"}
    _fake_run(a, "C-F-s0", [1.0, 2.0, 4.0])
    _fake_run(b, "C-F-s0", [1.0, 2.2, 4.0], machine=m)     # one episode differs: the median 2.0 -> 2.2
    _fake_run(a, "C-F-s1", [3.0])                          # only in one folder: not compared
    got = reproduce.compare(a, b)
    assert got["runs"] == ["C-F-s0"]
    fixed = got["scenarios"]["fixed"]
    assert (fixed["runs"], fixed["rows"], fixed["identical"]) == (1, 3, 2)
    assert fixed["shifts"] == pytest.approx([0.1, 0.1])     # E_y and E_z (= 2 E_y) both +10 %
    text = reproduce.render(got, a, b)
    assert "| fixed | 1 | 3 | 2 (67%) | 10.00% | 2 of 2 |" in text
    assert "not recorded (1)" in text and "X, numpy 2 X86_V2+X86_V3, torch AVX2 (1)" in text
    with pytest.raises(store.UsageError, match="nowhere has no runs/ folder"):
        reproduce.compare(a, tmp_path / "nowhere")
    _fake_run(tmp_path / "other", "C-F-s9", [1.0])
    with pytest.raises(store.UsageError, match="no finished run in common"):
        reproduce.compare(a, tmp_path / "other")
    _fake_run(tmp_path / "short", "C-F-s0", [1.0, 2.0])
    with pytest.raises(store.UsageError, match="6 test rows in .* 4 in"):
        reproduce.compare(a, tmp_path / "short")


# =============================================================================
# experiments.benchmark
# =============================================================================

def test_benchmark_quick_writes_the_table(tmp_path):
    p = run_cli("--bench", "--quick", "--out", str(tmp_path))
    assert p.returncode == 0, p.stderr
    table = json.loads((tmp_path / "bench.json").read_text())
    for key, _, _ in benchmark.TARGETS:
        assert math.isfinite(table[key]) and table[key] > 0, key
        assert key in p.stdout
    assert p.stdout.count("target ") == len(benchmark.TARGETS)
    assert 0 < table["one_run_update_share"] < 1 and 0 < table["bf16_one_run_update_share"] < 1
    # each section announced before the table, the bf16 one flown by --quick on any CPU
    assert p.stdout.index("(a) simulator") < p.stdout.index("(d) end to end") < p.stdout.index("td3_vs_plain")
    assert "bf16 section: run" in p.stdout


def test_benchmark_native_bf16_reads_the_cpu_flags(tmp_path):
    flags = {"epyc_avx2": "flags\t\t: fpu sse2 avx avx2 fma\n", "sapphire_rapids": "flags\t: avx2 avx512f amx_bf16 amx_tile\n",
             "zen4": "flags : avx512f avx512_bf16\n", "neoverse_v1": "Features\t: fp asimd sve bf16\n",
             "avx512_only": "flags : avx512f avx512bw avx512_vnni\n"}
    for name, text in flags.items():
        (tmp_path / name).write_text("processor\t: 0\n" + text)
    assert {n: benchmark.native_bf16(str(tmp_path / n)) for n in flags} == {
        "epyc_avx2": False, "sapphire_rapids": True, "zen4": True, "neoverse_v1": True, "avx512_only": False}
    assert benchmark.native_bf16(str(tmp_path / "none")) is False


# =============================================================================
# experiments.calibration
# =============================================================================

def test_calibration_kendall_tau_and_its_exact_p_value():
    # (1, 2, 3, 4) against (1, 3, 2, 4): 5 concordant pairs, 1 discordant -> tau = 4/6
    assert calibration.kendall_tau([1, 2, 3, 4], [1, 3, 2, 4]) == pytest.approx(4 / 6)
    assert calibration.kendall_tau([1, 2, 3], [3, 2, 1]) == -1.0
    # n = 4: |tau| = 1 for 2 of the 24 orderings; |tau| >= 4/6 for 2 + 2 * 3 = 8 (one swap of neighbours: 3 each way)
    assert calibration.tau_p_value(1.0, 4) == pytest.approx(2 / 24)
    assert calibration.tau_p_value(4 / 6, 4) == pytest.approx(8 / 24)


def _cal_row(scenario, kp, ry, rz, **option):
    return {"scenario": scenario, "metric": "root_sum_sq", "error": "true", "pd_kp": kp, "pd_kd": 1.0,
            "ratio_y": ry, "ratio_z": rz, "option": protocol_search.option_text(option), "_option": option}


def test_calibration_summary_without_the_nominal_retest_says_what_to_run(tmp_path):
    # every section after the protocols' table sets a protocol against the nominal test: without its
    # re-test the summary stops there, saying which command gives it
    for f in ("fit.csv", "scenarios.csv"):
        shutil.copy(HERE / "results" / "calibration" / f, tmp_path / f)
    (tmp_path / "retest").mkdir()
    shutil.copy(HERE / "results" / "calibration" / "retest" / "pd_fit.csv", tmp_path / "retest" / "pd_fit.csv")
    md = calibration.summary(tmp_path, "python -m experiments.calibration --protocols pd_fit")
    assert "| pd_fit | the best fit |" in md and "## Out of sample" not in md
    assert md.rstrip().endswith("`python -m experiments.calibration --protocols nominal`.")
    assert (tmp_path / "summary.md").read_text() == md


def test_calibration_best_under_finds_the_least_max_log_ratio_of_the_whole_product():
    # Two shared readings (kp 0.5, 1).  kp = 1: the square's best option is 2x off, so its best max is
    # log 2; kp = 0.5: every scenario has an option within 10 %, but the fixed one only with RP starts.
    rows = [_cal_row("fixed", 0.5, 1.1, 1.0, fixed_starts="rp"), _cal_row("fixed", 0.5, 3.0, 1.0, fixed_starts="offset"),
            _cal_row("square", 0.5, 1.0, 0.95, square_side_m=0.5), _cal_row("square", 0.5, 1.05, 1.0, square_side_m=1.0),
            _cal_row("blinking", 0.5, 1.0, 1.0, blink_period_s=1.5),
            _cal_row("fixed", 1.0, 1.0, 1.0, fixed_starts="offset"), _cal_row("square", 1.0, 2.0, 1.0, square_side_m=0.5),
            _cal_row("blinking", 1.0, 1.0, 1.0, blink_period_s=3.0)]
    best = protocol_search.best_under(rows, lambda r: True)
    assert best["max_abs_log_ratio"] == pytest.approx(math.log(1.1))
    p = best["_protocol"]
    assert (p.pd_kp, p.fixed_starts, p.blink_period_s) == (0.5, "rp", 1.5)
    # within the binding max (log 1.1), the square takes its option of least squared log ratios: side 1 m
    # (log 1.05^2 = 0.0024 < log 0.95^2 = 0.0026)
    assert p.square_side_m == 1.0
    offset = protocol_search.best_under(rows, lambda r: r["scenario"] != "fixed" or r["_option"]["fixed_starts"] == "offset")
    assert offset["max_abs_log_ratio"] == pytest.approx(math.log(2.0)) and offset["_protocol"].pd_kp == 1.0
    fam, ordered, total = calibration.family_count(rows)
    assert total == 2 * 1 * 2 * 1 + 1 * 1 * 1 and fam == 2          # kp 0.5 with RP starts, either square


def test_calibration_order_and_text_support_of_a_candidate():
    pd = protocol_search.PAPER_PD
    same = {f"ratio_{s}_{ax}": 1.0 for s in sc.SCENARIOS for ax in ("y", "z")}
    assert protocol_search.order_matches(same)                  # the paper's own row: blinking < fixed < square
    flipped = dict(same, ratio_blinking_y=pd["fixed"][0] / pd["blinking"][0] * 1.01)   # blinking above fixed in y
    assert not protocol_search.order_matches(flipped)
    text = pr.Protocol(metric="root_sum_sq", fixed_starts="rp", square_side_m=0.5, blink_jump_m=(0.1, 0.075))
    assert protocol_search.text_supported(text)
    assert not protocol_search.text_supported(dataclasses.replace(text, metric="rms"))
    assert not protocol_search.text_supported(dataclasses.replace(text, blink_jump_m=(0.0, 0.0), blink_camera_off_s=1.0))
    assert not protocol_search.text_supported(dataclasses.replace(text, fixed_starts="offset"))


def test_calibration_protocol_text_round_trips_every_named_protocol():
    for name, p in pr.PROTOCOLS.items():
        assert protocol_search.parse_protocol(protocol_search.protocol_text(p)) == p, name
    assert protocol_search.protocol_text(pr.NOMINAL) == "nominal"


def test_calibration_named_protocols_are_the_committed_searchs_best_fits():
    rows = protocol_search.read_scenarios(HERE / "results" / "calibration" / "scenarios.csv")
    for name, rule in protocol_search.RULES.items():
        assert protocol_search.best_under(rows, rule)["_protocol"] == pr.PROTOCOLS[name], name
    # and the search's PD cell at the nominal readings is the nominal test's PD (the same flight)
    nominal = [r for r in rows if r["option"] in ("fixed_starts=offset fixed_steps=200 fixed_ends_on_success=False",)
               and r["metric"] == "rms" and r["error"] == "true" and r["pd_kp"] == 1.0 and r["pd_kd"] == 1.0]
    rows32 = [r for r in paper_tests.score(ut.pd_policy(ut.PDGains()), 32, "PD") if r["scenario"] == "fixed"]
    assert nominal and nominal[0]["E_y"] == pytest.approx(np.median([float(r["E_y"]) for r in rows32]), abs=1e-4)


# =============================================================================
# run_experiments
# =============================================================================

@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("quick") / "out"
    p = run_cli("--quick", "--out", str(out))
    assert p.returncode == 0, p.stderr
    return out, p


def cli_in_process(args, capsys):
    """run_experiments.main in this process: (exit code, stderr)."""
    code = rx.main(list(args))
    return code, capsys.readouterr().err


def copy_of(quick_run, tmp_path) -> Path:
    out = tmp_path / "copy"
    shutil.copytree(quick_run[0], out)
    return out


def live_processes_in_group(pgid: int) -> list:
    """Pids of the processes of a process group that are still alive (not zombies), from /proc (Linux)."""
    live = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()    # after "pid (comm)": state, ppid, pgrp, ...
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            live.append(int(stat.parent.name))
    return live


def test_run_experiments_quick_writes_the_output_contract(quick_run):
    out, p = quick_run
    with open(out / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    for col in ("agent", "training", "seed", "scenario", "episode", "E_y", "E_z"):
        assert col in rows[0]
    got = {(r["agent"], r["training"], r["scenario"]) for r in rows}
    for scenario in ("fixed", "square", "blinking"):
        for key in (("MLAE", "F"), ("MLAE", "FM"), ("PD", "-"), ("PD-tuned", "-")):
            assert (*key, scenario) in got
    # the baselines fly the same 4 test episodes in every scenario; the PD is not the tuned PD
    assert sum(r["agent"] == "PD" and r["scenario"] == "fixed" for r in rows) == 4
    pd = [float(r["E_y"]) for r in rows if r["agent"] == "PD"]
    tuned = [float(r["E_y"]) for r in rows if r["agent"] == "PD-tuned"]
    assert pd != tuned
    md = (out / "tables.md").read_text()
    for n in (5, 6, 7):
        assert f"Table {n}" in md
    figs = {f.name for f in (out / "figures").iterdir()}
    assert {"learning_curves.png", "timeseries_fixed.png", "timeseries_square.png",
            "timeseries_blinking.png", "boxplot_fixed_F.png", "boxplot_square_FM.png"} <= figs
    for run in ("MLAE-F-s0", "MLAE-FM-s0"):
        ckpt = torch.load(out / "runs" / run / "actor.pt", weights_only=True)
        assert ckpt["agent"] == "MLAE" and ckpt["format"] == store.CHECKPOINT_FORMAT and ckpt["actor"]["sizes"] == [4, 256, 256, 2]
        # the machine the arithmetic ran on: results are bit-identical only on the same instruction-set path
        made_on = json.loads((out / "runs" / run / "meta.json").read_text())["machine"]
        assert made_on["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
        assert made_on["numpy"] == np.__version__ and made_on["numpy_simd"] and made_on["cpu"]
    assert json.loads((out / "runs" / "baselines" / "meta.json").read_text())["machine"] == made_on
    with open(out / "curves.csv", newline="") as f:
        assert {r["run"] for r in csv.DictReader(f)} == {"MLAE-F-s0", "MLAE-FM-s0"}
    assert not list(out.rglob("*.tmp*")), "no temporary file may be left behind"
    assert "Table 5" in p.stdout and "steps/s" in p.stdout


def test_run_experiments_rerun_skips_finished_runs(quick_run):
    out, _ = quick_run
    before = (out / "runs" / "MLAE-F-s0" / "actor.pt").stat().st_mtime_ns
    p = run_cli("--quick", "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert "finished earlier: skipped" in p.stdout
    assert (out / "runs" / "MLAE-F-s0" / "actor.pt").stat().st_mtime_ns == before


@pytest.mark.parametrize("args, word", [
    (["--agent", "XYZ"], "unknown agent"),
    (["--training", "G"], "unknown training"),
    (["--steps", "0"], "--steps"),
    (["--steps", "-5"], "--steps"),
    (["--seeds", "0"], "--seeds"),
    (["--seed", "-1"], "--seed"),
    (["--jobs", "0"], "--jobs"),
    (["--test-episodes", "0"], "--test-episodes"),
    (["--quick", "--steps", "100"], "conflict"),
    (["--seed", "3", "3"], "given twice"),
    (["--training", "F", "FM", "F"], "given twice"),
    (["--agent", "C", "MLAE", "C"], "given twice"),
    (["--penalty-scale", "0"], "--penalty-scale"),
    (["--exit-horizon", "0"], "--exit-horizon"),
    (["--test-protocol", "paper"], "--test-protocol: unknown test protocol 'paper'"),
    (["--seeds", "4", "--fresh-from", "0"], "splits nothing"),       # no seed below 0: nothing to check
    (["--seed", "5", "6", "--fresh-from", "9"], "splits nothing"),   # every seed below 9: nothing fresh
    (["--seeds", "2", "--independent-check", "nowhere.csv"], "--independent-check"),
])
def test_run_experiments_bad_input_is_one_line_and_exit_2(tmp_path, capsys, args, word):
    code, err = cli_in_process([*args, "--out", str(tmp_path / "o")], capsys)
    assert code == 2
    assert word in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_run_experiments_out_that_is_a_file_is_refused(tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("keep me")
    code, err = cli_in_process(["--quick", "--out", str(f)], capsys)
    assert code == 2 and "is a file" in err
    assert f.read_text() == "keep me"


def test_run_experiments_refuses_a_packed_out_or_checkpoints_from(tmp_path, capsys):
    packed = tmp_path / "packed"
    (packed / "runs").mkdir(parents=True)
    (packed / "runs.json").write_text("{}")
    for args in (["--out", str(packed)], ["--checkpoints-from", str(packed), "--out", str(tmp_path / "o")]):
        code, err = cli_in_process(["--quick", *args], capsys)
        assert code == 2 and f"{packed} is packed (runs.json)" in err and "--unpack" in err
    assert sorted(p.name for p in packed.iterdir()) == ["runs", "runs.json"]       # nothing written into it


def test_run_experiments_out_not_writable_is_refused(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK):          # root ignores permission bits: use a path under a file instead
            (tmp_path / "f").write_text("")
            target = tmp_path / "f" / "sub"
        else:
            target = ro / "out"
        code, err = cli_in_process(["--quick", "--out", str(target)], capsys)
        assert code == 2 and ("cannot be written" in err or "is a file" in err)
    finally:
        ro.chmod(0o700)


def test_run_experiments_corrupt_or_foreign_checkpoint_is_refused(quick_run, tmp_path, capsys):
    out = copy_of(quick_run, tmp_path)
    for run in ("MLAE-F-s0", "MLAE-FM-s0"):                 # truncate both: the report loads the best one
        p = out / "runs" / run / "actor.pt"
        p.write_bytes(p.read_bytes()[:100])
    code, err = cli_in_process(["--quick", "--out", str(out)], capsys)
    assert code == 2 and "cannot be read" in err and "delete" in err
    for run in ("MLAE-F-s0", "MLAE-FM-s0"):                 # a torch file that is not ours
        torch.save({"something": torch.zeros(1)}, out / "runs" / run / "actor.pt")
    code, err = cli_in_process(["--quick", "--out", str(out)], capsys)
    assert code == 2 and "not a uavtrack checkpoint" in err
    for run in ("MLAE-F-s0", "MLAE-FM-s0"):                 # ours, from before the nets.py networks (format 1)
        torch.save({"actor": {"l1.weight": torch.zeros(256, 4)}, "agent": "MLAE", "training": "F", "seed": 0},
                   out / "runs" / run / "actor.pt")
    code, err = cli_in_process(["--quick", "--out", str(out)], capsys)
    assert code == 2 and "incompatible version" in err and "format 1" in err


def test_run_experiments_results_of_an_incompatible_version_are_refused(quick_run, tmp_path, capsys):
    out = copy_of(quick_run, tmp_path)
    p = out / "runs" / "MLAE-F-s0" / "episodes.csv"
    lines = p.read_text().splitlines()
    p.write_text("\n".join([lines[0].replace("E_y,", "Ey_old,")] + lines[1:]) + "\n")
    code, err = cli_in_process(["--quick", "--out", str(out)], capsys)
    assert code == 2 and "incompatible version" in err


def test_run_experiments_killed_run_resumes_to_identical_results(quick_run, tmp_path):
    """SIGKILL the whole command at a random moment, start it again: same results as uninterrupted."""
    ref, _ = quick_run
    out = tmp_path / "killed"
    delay = np.random.default_rng().uniform(2.0, 7.0)       # a quick run takes 10-30 s: always mid-way
    p = subprocess.Popen([sys.executable, str(HERE / "run_experiments.py"), "--quick", "--out", str(out)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    with pytest.raises(subprocess.TimeoutExpired):
        p.wait(timeout=delay)                                 # still running: kill it and its workers
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    done = run_cli("--quick", "--out", str(out))
    assert done.returncode == 0, (delay, done.stderr)
    for f in ("runs/MLAE-F-s0/episodes.csv", "runs/MLAE-FM-s0/episodes.csv", "runs/baselines/episodes.csv",
              "results.csv"):
        assert (out / f).read_bytes() == (ref / f).read_bytes(), (delay, f)
    for run in ("MLAE-F-s0", "MLAE-FM-s0"):
        a = torch.load(out / "runs" / run / "actor.pt", weights_only=True)["actor"]
        b = torch.load(ref / "runs" / run / "actor.pt", weights_only=True)["actor"]
        assert a["sizes"] == b["sizes"] and torch.equal(a["flat"], b["flat"])
    assert not list(out.rglob(".*.tmp*"))


def test_run_experiments_ctrl_c_is_one_line_exit_130_and_resumes(quick_run, tmp_path):
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it) mid-training: one line, exit 130,
    workers stopped, no temporary files; the same command then resumes to the uninterrupted results."""
    ref, _ = quick_run
    out = tmp_path / "interrupted"
    # SIG_DFL in the child: a suite started in the background (`pytest &`) passes SIGINT down ignored, and a
    # command started with SIGINT ignored rightly keeps ignoring it
    p = subprocess.Popen([sys.executable, str(HERE / "run_experiments.py"), "--quick", "--out", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 60
    while not list(out.glob("runs/MLAE-*/")) and time.monotonic() < deadline:     # wait until training runs
        time.sleep(0.2)
    time.sleep(1.0)
    os.killpg(p.pid, signal.SIGINT)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 130, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and "rerun the same command to resume" in lines[0] and "Traceback" not in stderr, stderr
    assert live_processes_in_group(p.pid) == []                # no worker of that command is left running
    assert not list(out.rglob(".*.tmp*"))
    done = run_cli("--quick", "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert (out / "results.csv").read_bytes() == (ref / "results.csv").read_bytes()


def test_run_experiments_retests_a_checkpoint_without_retraining(quick_run, tmp_path):
    out = copy_of(quick_run, tmp_path)
    results = out / "runs" / "MLAE-F-s0" / "episodes.csv"
    before = results.read_bytes()
    results.unlink()
    p = run_cli("--quick", "--out", str(out), "--training", "F", "--no-report")
    assert p.returncode == 0, p.stderr
    assert "tested the checkpoint" in p.stdout and "steps/s" not in p.stdout      # no training happened
    assert results.read_bytes() == before


def test_run_experiments_checkpoints_from_tests_another_folders_runs_on_more_episodes(quick_run, tmp_path, capsys):
    src, _ = quick_run
    out = tmp_path / "more_episodes"
    p = run_cli("--quick", "--training", "F", "--checkpoints-from", str(src), "--test-episodes", "6",
                "--no-report", "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert "tested the checkpoint" in p.stdout and "steps/s" not in p.stdout      # no training happened
    run, old = out / "runs" / "MLAE-F-s0", src / "runs" / "MLAE-F-s0"
    assert (run / "curve.csv").read_bytes() == (old / "curve.csv").read_bytes()
    rows = store.read_rows(run / "episodes.csv")
    assert [sum(r["scenario"] == s for r in rows) for s in paper_tests.SCENARIOS] == [6, 6, 6]
    # a checkpoint trained with other settings is refused, not tested under the new ones
    code, err = cli_in_process(["--quick", "--training", "F", "--checkpoints-from", str(src), "--penalty-scale",
                                "2", "--no-report", "--out", str(tmp_path / "other")], capsys)
    assert code == 2 and "made differently" in err and "w_p: 1.0 -> 2.0" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "other" / "runs" / "MLAE-F-s0").exists()                 # nothing copied
    code, err = cli_in_process(["--quick", "--checkpoints-from", str(tmp_path / "none"), "--out", str(out)], capsys)
    assert code == 2 and "no runs/ folder" in err



def test_run_experiments_test_protocol_scores_under_it_and_is_checked_on_reuse(quick_run, tmp_path, monkeypatch):
    # A trained run tested again under pd_fit (the worker of run_experiments, in process): its rows are
    # paper_tests.score's under that protocol, its meta.json names it, and reusing it for nominal is refused.
    src, _ = quick_run
    run = store.RunDir(tmp_path / "runs" / "MLAE-F-s0")
    shutil.copytree(src / "runs" / "MLAE-F-s0", run.path)
    run.episodes.unlink()
    settings = run.read_meta()["settings"]
    rx.train_and_test({"agent": "MLAE", "training": "F", "seed": 0, "run_dir": str(run.path), "settings": settings,
                       "n_test": 4, "protocol": "pd_fit"})
    as_text = lambda rows: [{k: str(v) for k, v in r.items()} for r in rows]
    actor = checkpoints.load_agent(run.path).policy
    assert store.read_rows(run.episodes) == as_text(paper_tests.score(actor, 4, "MLAE", "F", 0, protocol="pd_fit"))
    assert run.read_meta()["test_protocol"] == "pd_fit"
    run.check_finished(settings, 4, "pd_fit")
    with pytest.raises(store.UsageError, match="test protocol: pd_fit -> nominal"):
        run.check_finished(settings, 4, "nominal")
    # the baselines: the paper's PD with the protocol's gains for it (the tuned PD's search stubbed out)
    monkeypatch.setattr(rx.baselines, "tune_pd", lambda: ut.PDGains())
    base = store.RunDir(tmp_path / "runs" / "baselines")
    rx.fly_baselines(base, 4, "pd_fit")
    pd_rows = [r for r in store.read_rows(base.episodes) if r["agent"] == "PD"]
    assert pd_rows == as_text(paper_tests.score(ut.pd_policy(pr.PROTOCOLS["pd_fit"].pd_gains()), 4, "PD", "-",
                                                protocol="pd_fit"))
    with pytest.raises(store.UsageError, match="test protocol: pd_fit -> nominal"):
        rx.fly_baselines(base, 4, "nominal")


def test_fidelity_study_retests_the_stored_actors_resumably_and_summarises_the_rungs(quick_run, tmp_path, capsys):
    from experiments import fidelity as xf
    src, out = quick_run[0], tmp_path / "fid"
    args = ["--grid", str(src), "--rungs", "nominal", "latency_100ms", "--n-test", "4", "--out", str(out)]
    assert xf.main(args) == 0
    # the nominal re-test of each actor is its run's own test, row for row
    rows = xf.rung_rows(out / "nominal")
    for run in ("MLAE-F-s0", "MLAE-FM-s0"):
        ref = store.read_rows(src / "runs" / run / "episodes.csv")
        mine = [r for r in rows if f"{r['agent']}-{r['training']}-s{r['seed']}" == run]
        assert [(r["E_y"], r["E_z"], r["exited"]) for r in mine] == [(r["E_y"], r["E_z"], r["exited"]) for r in ref]
    assert {r["agent"] for r in rows} == {"MLAE", *xf.BASELINE_LABELS}
    delayed = xf.rung_rows(out / "latency_100ms")
    assert [r["E_y"] for r in delayed if r["agent"] == "PD"] != [r["E_y"] for r in rows if r["agent"] == "PD"]
    md = (out / "summary.md").read_text()
    assert "| latency_100ms |" in md and "## What becomes of the nominal verdicts" in md
    # each claim row ends with its tally over the two rungs (H/✗/≈/?), which sums to the rungs
    row = next(ln for ln in md.splitlines() if ln.startswith("| MLAE-F beats the PID-tuned on the fixed target |"))
    assert sum(map(int, row.rstrip(" |").rsplit("| ", 1)[1].split("/"))) == 2
    capsys.readouterr()
    assert xf.main(args) == 0 and "0 run(s) re-tested, 2 earlier" in capsys.readouterr().out      # resumed
    # the rows live once: a finished rung is packed, its run files in runs.csv (experiments.pack)
    assert sorted(p.name for p in (out / "nominal").iterdir()) == ["baselines.csv", "runs.csv", "tuned.json"]
    stem, lines = next(iter(pack.rung_files(out / "nominal").items()))
    (out / "nominal" / "runs").mkdir()
    (out / "nominal" / "runs" / ("copy__" + stem.split("__")[1] + ".csv")).write_bytes(b"".join(lines))
    with pytest.raises(store.UsageError, match="appears twice"):   # the same run under two names: refused
        xf.rung_rows(out / "nominal")
    assert xf.main(["--rungs", "latency_99ms", "--out", str(out)]) == 2
    assert "latency_99ms" in capsys.readouterr().err

# =============================================================================
# the layers of the import graph
# =============================================================================

# The import graph's layers: a module may import only modules of lower layers (the world never imports
# the learner, the learner never the experiments); every module of the repository is listed here.
LAYERS = {
    "quad_dynamics": 0, "rewards": 0, "tag_camera": 1, "scenarios": 1, "fidelity": 2, "worlds": 3, "uavtrack": 4,   # the world
    "nets": 4, "td3": 5,                                                                        # the learner
    "baselines": 5, "protocols": 5, "training": 6, "paper_tests": 7, "checkpoints": 7, "uavtrack_gym": 8,                                         # composed
    "experiments": 9, "experiments.claims": 9, "experiments.store": 9, "experiments.provenance": 9,
    "experiments.reference_td3": 9, "experiments.pack": 10, "experiments.reproduce": 11, "experiments.benchmark": 10, "experiments.animate": 10,
    "experiments.verdicts": 10, "experiments.stability": 11, "experiments.design": 11, "experiments.figures": 11,
    "experiments.verdict_checks": 12, "experiments.report": 13, "experiments.sensitivity": 14, "experiments.budget": 13,
    "experiments.fidelity": 13, "experiments.protocol_search": 13, "experiments.calibration": 14, "experiments.detector": 9, "experiments.detector_grid": 11,
    "experiments.engine": 10, "experiments.engine_study": 14, "experiments.realparts": 15,
    "run_experiments": 14,                                                                      # the command line
}


def repository_imports() -> dict:
    """{module: the repository's modules it imports}, from the source of every non-test .py file."""
    files = [p for p in HERE.rglob("*.py") if not p.name.startswith("test_") and "results" not in p.parts
             and not any(part.startswith(".") for part in p.relative_to(HERE).parts)]
    name = lambda p: ".".join(p.relative_to(HERE).with_suffix("").parts).removesuffix(".__init__")
    modules = {name(p): p for p in files}
    graph = {}
    for mod, path in modules.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module:
                found |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
        graph[mod] = found
    return graph


def upward_imports(graph: dict, layers: dict) -> dict:
    """{module: the repository modules it imports from its own or a higher layer}."""
    out = {mod: {m for m in imported if m in layers and m != mod and layers[m] >= layers[mod]}
           for mod, imported in graph.items()}
    return {m: v for m, v in out.items() if v}


def test_layers_every_module_imports_only_lower_layers():
    graph = repository_imports()
    assert set(graph) == set(LAYERS), f"modules missing from LAYERS or gone: {set(graph) ^ set(LAYERS)}"
    assert upward_imports(graph, LAYERS) == {}
    assert [m for m, imported in graph.items() if any(i.split(".")[0] == "gymnasium" for i in imported)] == \
        ["uavtrack_gym"]
    # the rule catches what it is for: the world importing the learner (as uavtrack once did for actor_policy)
    assert upward_imports({**graph, "uavtrack": graph["uavtrack"] | {"td3"}}, LAYERS) == {"uavtrack": {"td3"}}


def readme_reading_order() -> list:
    """The modules of the README's "Read the modules in this order" list, in its order (package modules
    under **Experiments** as experiments.<name>)."""
    text = (HERE / "README.md").read_text()
    section = text[text.index("Read the modules in this order"):text.index("## Reproduction decisions")]
    order, package = [], False
    for line in section.splitlines():
        if line.startswith("**"):
            package = line.startswith("**Experiments**")
        for name in re.findall(r"`([a-z_0-9]+)\.py`", line):
            module = f"experiments.{name}" if package else name
            if module not in order:
                order.append(module)
    return order


def test_layers_the_readme_reading_order_has_no_upward_import():
    order, graph = readme_reading_order(), repository_imports()
    assert {m for m in graph if m != "experiments"} <= set(order), "a module the README's reading order leaves out"
    position = {m: i for i, m in enumerate(order)}
    assert upward_imports(graph, position) == {}
    # the check catches what it is for: the benchmark listed above the reference update it imports
    swapped = {**position, "experiments.benchmark": position["experiments.reference_td3"] - 0.5}
    assert upward_imports(graph, swapped) == {"experiments.benchmark": {"experiments.reference_td3"}}


def test_layers_the_real_detector_and_its_extras_stay_off_the_reading_path():
    graph = repository_imports()
    extras = {"cv2", "pupil_apriltags", "experiments.detector", "experiments.detector_grid"}
    reading = [m for m in graph if "." not in m and m not in ("experiments", "run_experiments")]
    assert {m: graph[m] & extras for m in reading if graph[m] & extras} == {}
    assert "cv2" not in graph["experiments.detector"]                      # imported lazily, by extras()

