"""Tests for uavtrack: `pytest test_uavtrack.py`.

Every expected value below comes from somewhere other than the code under
test: numbers worked out by hand (shown in the comments), closed-form
responses (first-order lags, free fall, pinhole geometry, Markov-chain
statistics), simulations of a known truth (a true tie for the verdicts), or an
explicit second computation written out here (autograd for the hand-written
gradients).  No test re-computes a value by calling the same function it checks.

This file holds the tests of the paper's method, the modules a reader of the method reads
(quad_dynamics, tag_camera, rewards, scenarios, uavtrack, nets, td3, training), in the order of
their layers, and last the layers of the import graph themselves; it runs alone in under a
minute (`pytest test_uavtrack.py`).  The rest of the suite is in tests/: the fidelity ladder
(test_ladder.py), the public faces beyond the method (test_faces.py), the experiments package
(test_experiments.py), the command line (test_cli.py), the docs' snippets (test_docs.py) and bad
input at every face (test_inputs.py); `pytest` runs all of it.  Each test is named
test_<module>_<behaviour>.  Shared functions and the tiny training configuration TINY are at the
top (the training section adds SMALL_RUN, whose stage boundaries its tests read).
"""

from __future__ import annotations

import ast
import copy
import dataclasses
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

import quad_dynamics as qd
import rewards as rw
import scenarios as sc
import tag_camera as camera
import td3 as td3_module
import training as trn
import uavtrack as ut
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
    s1 = qd.step(s0, cmd, yaw_cmd, k_sub * dt, cfg, external_accel=wind)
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
        s = qd.step(s, cmd, yaw_cmd, 0.1, cfg, external_accel=wind)
        singles = [qd.step(singles[i], cmd[i:i + 1], yaw_cmd[i:i + 1], 0.1, cfg,
                           external_accel=wind[i:i + 1]) for i in range(n)]
    for f in ("pos", "vel", "roll", "pitch", "yaw", "yaw_rate", "thrust"):
        stacked = np.concatenate([getattr(x, f) for x in singles], axis=0)
        np.testing.assert_allclose(stacked, getattr(s, f), rtol=0, atol=1e-12, err_msg=f)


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


def test_uavtrack_state_history_stacks_the_last_states_and_actions_newest_first():
    cfg = ut.EnvConfig(action_history=2, state_history=2)
    env = ut.TrackingEnv(2, sc.paper_test_episodes("fixed", 2, cfg), env_cfg=cfg)
    s0, _ = env.reset(seed=0)
    assert s0.shape == (2, 4 + 4 + 8) == (2, ut.state_dim(cfg)) and not s0[:, 4:].any()   # zeros before the start
    a1, a2 = np.array([[0.1, 0.2], [0.3, 0.4]]), np.array([[-0.5, 0.6], [0.7, -0.8]])
    s1 = env.step(a1)[0]
    s2 = env.step(a2)[0]
    # built by hand: (y, z, v_y, v_z) of now, the actions a2, a1, then the states a2 and a1 were taken in
    expected = np.c_[s2[:, :4], a2, a1, s1[:, :4], s0[:, :4]]
    np.testing.assert_allclose(s2, expected, atol=1e-6)
    np.testing.assert_allclose(s1, np.c_[s1[:, :4], a1, np.zeros((2, 2)), s0[:, :4], np.zeros((2, 4))], atol=1e-6)
    states_only = ut.EnvConfig(state_history=1)
    env = ut.TrackingEnv(2, sc.paper_test_episodes("fixed", 2, states_only), env_cfg=states_only)
    t0 = env.reset(seed=0)[0]
    np.testing.assert_array_equal(env.step(a1)[0][:, 4:], t0[:, :4])      # no actions, the last state alone
    with pytest.raises(ValueError, match="EnvConfig.state_history must be a non-negative integer, got -1"):
        ut.EnvConfig(state_history=-1)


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
    fields = (rng.normal(size=(n, 4)), rng.uniform(-1, 1, (n, 2)), rng.normal(size=(n, 4)), rng.normal(size=n),
              rng.random(n) < terminated_frac)
    e = agent.buffer.extra_dim                         # the critic's own inputs at s and s', if it has any
    agent.buffer.add(*fields, *((rng.normal(size=(n, e)), rng.normal(size=(n, e))) if e else ()))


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
    # an asymmetric critic's buffer: the critic's own values e at s and e2 at s', beside each state
    e, e2 = np.array([0.5, -2.0]), np.array([3.0, 0.125])
    buffer = ReplayBuffer(4, 2, 10, extra_dim=2)
    buffer.add(s, a, s2, 1.5, True, e, e2)
    b = buffer.sample(3, torch.Generator().manual_seed(0))
    for got, want in [(b.state, s), (b.action, a), (b.next_state, s2), (b.reward, [1.5]), (b.not_done, [0.0]),
                      (b.critic_state, np.concatenate([s, e])), (b.next_critic_state, np.concatenate([s2, e2])),
                      (b.state_action, np.concatenate([s, e, a]))]:
        np.testing.assert_array_equal(got.numpy(), np.tile(np.asarray(want, np.float32), (3, 1)))


@pytest.mark.parametrize("extra", [0, 3])
def test_td3_train_matches_the_autograd_reference(extra):
    # td3.TD3.train (gradients by hand, flat Adam, one-vector soft updates) against experiments/reference_td3.py
    # (torch.nn, autograd, torch.optim.Adam) started from the same weights, sharing the replay buffer, with a
    # copy of the agent's generator: the same minibatches and target noise.  Six iterations at policy_delay 2:
    # three critic-only steps and three with the delayed actor step and the soft target updates.  extra 3: an
    # asymmetric critic, which also sees 3 values per state that the actor does not.
    cfg = TD3Config(hidden=32, batch_size=64, buffer_size=10_000, discount=0.9, tau=0.05, policy_noise=0.3,
                    noise_clip=0.4, actor_lr=1e-3, critic_lr=2e-3)   # not the defaults: each is read from cfg
    agent = TD3(4, 2, 2.0, cfg, seed=0, critic_extra_dim=extra)      # max_action 2: the noise scales with it
    assert agent.critic.sizes[0] == 4 + extra + 2 and agent.actor.sizes[0] == 4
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
        load_stacked(moved, getattr(TD3(4, 2, 2.0, cfg, seed=0, critic_extra_dim=extra), name))  # they moved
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


@pytest.mark.slow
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

    def step(env, action, active=None):
        out = real_step(env, action, active)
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


@pytest.mark.slow
def test_training_pd_exploration_boost_lasts_exactly_pd_explr_stps(monkeypatch):
    # Algorithm 1: the PD (with noise) flies the first PDExplrStps steps, TD3 every step after, one update each
    explored, real = [], td3_module.TD3.explore
    monkeypatch.setattr(td3_module.TD3, "explore", lambda agent, s, rng: explored.append(1) or real(agent, s, rng))
    tc = trn.TrainConfig(total_steps=300, pd_explr_stps=120, validate_every=300, n_validation=2)
    result = trn.train("C", "F", 0, tc, TD3Config(hidden=16, batch_size=16))
    assert len(explored) == 300 - 120 == sum(result.updates_per_stage)       # a boost of 2 x 120 would leave 60


@pytest.mark.slow
def test_training_lockstep_uavs_store_a_transition_per_flying_uav_and_update_every_k(monkeypatch):
    # Beyond Algorithm 1 (decision 33): N UAVs fly their episodes in lockstep; a UAV whose episode has
    # ended adds nothing more, the budget is exact in transitions, and a TD3 update follows every K of
    # the transitions after the PD's boost.
    flown, added, real_step, real_add = [], [], ut.TrackingEnv.step, td3_module.ReplayBuffer.add

    def step(env, action, active=None):
        out = real_step(env, action, active)
        if isinstance(env.source, trn.Curriculum):
            flown.append((env.steps, np.array(active), out[2] | out[3]))
        return out
    monkeypatch.setattr(ut.TrackingEnv, "step", step)
    monkeypatch.setattr(td3_module.ReplayBuffer, "add",
                        lambda buf, s, *rest: added.append(len(s)) or real_add(buf, s, *rest))
    tc = trn.TrainConfig(total_steps=700, pd_explr_stps=200, validate_every=350, n_validation=2, vehicles=3,
                         update_every=3)
    result = trn.train("ML", "F", 0, tc, TD3Config(hidden=16, batch_size=16))
    n_active = [int(a.sum()) for _, a, _ in flown]
    assert added == n_active and sum(added) == 700                  # one row per flying UAV, none past the budget
    assert any(0 < k < 3 for k in n_active)                         # the UAVs' episodes did end apart
    for (t0, a0, end0), (t1, a1, _) in zip(flown, flown[1:]):
        if t1 == t0 + 1:                                            # the same episode: an ended UAV stays out
            assert not (a1 & ~(a0 & ~end0)).any()
    assert sum(result.updates_per_stage) == (700 - 200) // 3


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


@pytest.mark.slow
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


@pytest.mark.slow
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
        res = trn.train("C", training, 0, TINY if training == "F" else SMALL_RUN)   # F: any run's first validation
        monkeypatch.setattr(trn, "evaluate", real)
        phase = {step: ph for step, ph, _, _ in res.curve}
        if training == "F":
            assert res.best_step == res.curve[0][0] and res.best_score == 1.0
        else:
            assert phase[res.best_step] == "M" and res.best_score == 50.0
            assert res.best_step > SMALL_RUN.total_steps * SMALL_RUN.fm_fixed_fraction


@pytest.mark.slow
def test_training_validation_flies_with_the_runs_own_reward_config(monkeypatch):
    seen = []
    real = ut.evaluate
    monkeypatch.setattr(trn, "evaluate", lambda *a, **k: seen.append(k.get("reward_cfg")) or real(*a, **k))
    rc = dataclasses.replace(rw.RewardConfig(), max_rel_pos_m=(1.2, 0.9))
    trn.train("C", "F", 0, TINY, reward_cfg=rc)
    assert seen and all(r is rc for r in seen)


@pytest.mark.slow
def test_training_is_bit_identical_for_a_seed_and_differs_across_seeds():
    a, b, c = (trn.train("MLAE", "F", seed, TINY) for seed in (0, 0, 1))
    assert a.curve == b.curve
    assert torch.equal(a.actor_state["flat"], b.actor_state["flat"])
    assert not torch.equal(a.actor_state["flat"], c.actor_state["flat"])


def test_training_non_finite_observation_is_caught_at_its_step(monkeypatch):
    real_step = ut.TrackingEnv.step
    calls = {"n": 0}

    def poisoned(self, action, active=None):
        s, r, te, tr, info = real_step(self, action, active)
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
# the layers of the import graph
# =============================================================================

# The import graph's layers: a module may import only modules of lower layers (the world never imports
# the learner, the learner never the experiments); every module of the repository is listed here.
LAYERS = {
    "quad_dynamics": 0, "rewards": 0, "tag_camera": 1, "scenarios": 1, "uavtrack": 2,             # the paper's world
    "nets": 2, "td3": 3,                                                                        # the learner
    "training": 4,                                                                              # Algorithms 1-2
    "ladder.fidelity": 3, "ladder.detector": 4, "ladder.ranges": 4, "ladder.worlds": 5, "ladder.engine": 5,
    "ladder.range_file": 5, "onboard": 0,                          # a range from a file; the loop on board (numpy alone)
    "ladder": 6,                                                                                # the ladder
    "baselines": 7, "protocols": 7, "paper_tests": 8, "checkpoints": 8, "uavtrack_gym": 9,      # composed
    "experiments": 10, "experiments.claims": 10, "experiments.files": 9, "experiments.store": 10,
    "experiments.provenance": 9,
    "experiments.export": 10, "experiments.onboard_sim": 10,
    "experiments.reference_td3": 10, "experiments.pack": 11, "experiments.reproduce": 12, "experiments.benchmark": 11,
    "experiments.animate": 11, "experiments.verdicts": 11, "experiments.stability": 12, "experiments.design": 12,
    "experiments.figures": 12, "experiments.merge": 15, "experiments.verdict_checks": 13, "experiments.report": 14, "experiments.sensitivity": 15,
    "experiments.budget": 14, "experiments.fidelity": 14, "experiments.protocol_search": 14, "experiments.calibration": 15,
    "experiments.detector_grid": 12, "experiments.engine_study": 15, "experiments.realparts": 16,
    "experiments.range_design": 10, "experiments.range_regret": 11, "experiments.range_judged": 12,
    "experiments.range_regret_summary": 13, "experiments.range_summary": 14,
    "experiments.teacher_student": 15, "experiments.adaptation": 16, "experiments.range_study": 17,
    "run_experiments": 16,                                                                      # the command line
}
# The paper's method: what a reader of the method reads, importing only itself, numpy, torch and the standard library.
METHOD = ("quad_dynamics", "tag_camera", "rewards", "scenarios", "uavtrack", "nets", "td3", "training")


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
            elif isinstance(node, ast.ImportFrom) and node.module:   # `from package import module`: the module
                subs = {f"{node.module}.{a.name}" for a in node.names}
                found |= subs if subs <= set(modules) else {node.module} | subs
        graph[mod] = found
    return graph


def test_layers_the_papers_method_imports_only_itself_numpy_and_torch():
    graph, allowed = repository_imports(), set(METHOD) | {"numpy", "torch"} | set(sys.stdlib_module_names)
    top = lambda name: name if name in METHOD else name.split(".")[0]
    outside = {m: sorted(i for i in graph[m] if top(i) not in allowed) for m in METHOD}
    assert {m: v for m, v in outside.items() if v} == {}
    # the check catches what it is for: the env importing the ladder (as it once did for its rungs)
    graph["uavtrack"] = graph["uavtrack"] | {"ladder"}
    assert "ladder" in {top(i) for i in graph["uavtrack"]} - allowed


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
    under **Experiments** as experiments.<name>, under **The fidelity ladder** as ladder.<name>)."""
    text = (HERE / "README.md").read_text()
    section = text[text.index("Read the modules in this order"):text.index("## Reproduction decisions")]
    order, package = [], ""
    for line in section.splitlines():
        if line.startswith("**"):
            package = {"**Experiments**": "experiments", "**The fidelity ladder**": "ladder"}.get(line.split(" (")[0], "")
        for name in re.findall(r"`([a-z_0-9]+)\.py`", line):
            module = package if name == "__init__" else f"{package}.{name}" if package else name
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
    assert "experiments.reference_td3" in upward_imports(graph, swapped)["experiments.benchmark"]


def test_layers_the_papers_method_reads_in_at_most_1800_lines():
    # the README's blocks before the fidelity ladder (World, Learner, Training) are the paper's method;
    # what goes beyond the paper plugs in from outside them, so they stay one sitting's reading
    text = (HERE / "README.md").read_text()
    block = text[text.index("Read the modules in this order"):text.index("**The fidelity ladder**")]
    method = re.findall(r"`([a-z_0-9]+)\.py`", block)
    assert sorted(method) == sorted(METHOD)
    assert sum(len((HERE / f"{m}.py").read_text().splitlines()) for m in method) <= 1800


def test_layers_the_real_detector_and_its_extras_stay_off_the_reading_path():
    # no module imports an extra when it is imported: the detector and the engine import theirs when a
    # frame is rendered or an engine built, and ladder.world imports those two modules by name only
    extras = {"cv2", "pupil_apriltags", "PyFlyt", "pybullet", "ladder.detector", "ladder.engine"}
    loaded = {}
    for path in [p for p in HERE.rglob("*.py") if "results" not in p.parts and not p.name.startswith("test_")
                 and not any(part.startswith(".") for part in p.relative_to(HERE).parts)]:
        tree, names = ast.parse(path.read_text()), set()
        for node in tree.body:
            if isinstance(node, ast.Import):
                names |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module:
                names |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
        loaded[str(path.relative_to(HERE))] = {n for n in names if n.split(".")[0] in extras or n in extras}
    studies = ("experiments/detector_grid.py", "experiments/engine_study.py", "experiments/realparts.py",
               "experiments/fidelity.py", "ladder/engine.py")
    assert {f: v for f, v in loaded.items() if v and f not in studies} == {}
    assert loaded["ladder/engine.py"] == {"ladder.detector"}                 # for the install command alone
