"""Point-mass quadrotor with first-order attitude and thrust response.

This is the "internal PID of commercial UAVs" of the paper's problem
formulation (Sec. III.A) plus the inverse-kinematics block of its Fig. 2: the
controllers command an acceleration in the level heading frame and a yaw rate;
the autopilot turns that into a collective thrust and roll/pitch set-points,
which the airframe follows with first-order lags.

Everything is vectorised over a leading vehicle axis N: one call steps one
vehicle or a thousand.  Units are SI throughout.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GRAVITY_MPS2 = 9.81


@dataclass(frozen=True)
class QuadConfig:
    mass_kg: float = 1.0                   # SPEC: point mass; only k_d/m matters
    drag_coeff_kgps: float = 0.2           # SPEC: linear drag k_d (N per m/s)
    tau_attitude_s: float = 0.15           # SPEC: roll/pitch first-order lag
    tau_thrust_s: float = 0.05             # SPEC: collective-thrust lag
    tau_yaw_rate_s: float = 0.05           # SPEC: yaw-rate lag ("likewise")
    tilt_max_rad: float = np.deg2rad(25.0)  # SPEC: tilt limit of the IK block
    thrust_max_mps2: float = 2.0 * GRAVITY_MPS2  # SPEC: specific-thrust limit (2 g)
    physics_dt_s: float = 0.01             # SPEC: physics substep (semi-implicit Euler)


@dataclass
class QuadState:
    """State of N vehicles.  Shapes in comments."""
    pos: np.ndarray        # (N, 3) world position, m (x forward, y left, z up)
    vel: np.ndarray        # (N, 3) world velocity, m/s
    roll: np.ndarray       # (N,) rad
    pitch: np.ndarray      # (N,) rad
    yaw: np.ndarray        # (N,) rad
    yaw_rate: np.ndarray   # (N,) rad/s
    thrust: np.ndarray     # (N,) specific collective thrust, m/s^2

    @staticmethod
    def hover(pos: np.ndarray) -> "QuadState":
        """N vehicles level and at rest at `pos` (N, 3), thrust balancing gravity."""
        pos = np.array(pos, dtype=float).reshape(-1, 3)
        n = pos.shape[0]
        z = np.zeros(n)
        return QuadState(pos, np.zeros((n, 3)), z.copy(), z.copy(), z.copy(),
                         z.copy(), np.full(n, GRAVITY_MPS2))

    def index(self, i) -> "QuadState":
        """The vehicles selected by `i` (an index array or mask), as copies."""
        return QuadState(*(getattr(self, f)[i].copy() for f in self.__dataclass_fields__))


def inverse_kinematics(accel_cmd: np.ndarray, cfg: QuadConfig):
    """Fig. 2 inverse kinematics: level-frame acceleration -> thrust, roll, pitch.

    accel_cmd (N, 3) is the desired acceleration in the heading frame (x along
    the nose projected to the horizontal, z up).  The thrust vector must be
    f = accel + g e_z; its tilt from vertical is limited to `tilt_max_rad` by
    shrinking the horizontal part, and its magnitude to [0, thrust_max].
    Returns (thrust (N,), roll (N,), pitch (N,)) set-points, with the ZYX Euler
    convention in which body z is R e_z = (sin(pitch) cos(roll), -sin(roll),
    cos(pitch) cos(roll)) in the heading frame.
    """
    f = np.array(accel_cmd, dtype=float, copy=True)
    f[:, 2] += GRAVITY_MPS2
    f[:, 2] = np.maximum(f[:, 2], 1e-6)     # the autopilot never commands thrust downwards
    horiz = np.hypot(f[:, 0], f[:, 1])
    horiz_max = f[:, 2] * np.tan(cfg.tilt_max_rad)
    shrink = np.minimum(1.0, horiz_max / np.maximum(horiz, 1e-12))
    f[:, 0] *= shrink
    f[:, 1] *= shrink
    thrust = np.minimum(np.linalg.norm(f, axis=1), cfg.thrust_max_mps2)
    roll = np.arcsin(np.clip(-f[:, 1] / np.linalg.norm(f, axis=1), -1.0, 1.0))
    pitch = np.arctan2(f[:, 0], f[:, 2])
    return thrust, roll, pitch


def body_z_axis(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Body z axis in the world frame, R(yaw, pitch, roll) e_z, shape (N, 3)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.stack([cy * sp * cr + sy * sr, sy * sp * cr - cy * sr, cp * cr], axis=1)


def step(state: QuadState, accel_cmd: np.ndarray, yaw_rate_cmd: np.ndarray,
         duration_s: float, cfg: QuadConfig, wind_accel: np.ndarray | None = None) -> QuadState:
    """Advance N vehicles by `duration_s` with commands held constant (zero-order hold).

    accel_cmd (N, 3) in the heading frame, yaw_rate_cmd (N,), wind_accel (N, 3)
    an optional external acceleration (gust) in the world frame.  The lags are
    integrated exactly over each physics substep (so the first-order step
    response is exact); the translation uses semi-implicit Euler.
    Returns a new state; the input is not modified.
    """
    n_sub = int(round(duration_s / cfg.physics_dt_s))
    dt = cfg.physics_dt_s
    # Exact discretisation of x' = (x_sp - x) / tau over one substep.
    k_att = 1.0 - np.exp(-dt / cfg.tau_attitude_s)
    k_thr = 1.0 - np.exp(-dt / cfg.tau_thrust_s)
    k_yaw = 1.0 - np.exp(-dt / cfg.tau_yaw_rate_s)
    drag = cfg.drag_coeff_kgps / cfg.mass_kg

    thrust_sp, roll_sp, pitch_sp = inverse_kinematics(accel_cmd, cfg)
    pos, vel = state.pos.copy(), state.vel.copy()
    roll, pitch, yaw = state.roll.copy(), state.pitch.copy(), state.yaw.copy()
    yaw_rate, thrust = state.yaw_rate.copy(), state.thrust.copy()
    for _ in range(n_sub):
        roll += k_att * (roll_sp - roll)
        pitch += k_att * (pitch_sp - pitch)
        thrust += k_thr * (thrust_sp - thrust)
        yaw_rate += k_yaw * (yaw_rate_cmd - yaw_rate)
        yaw += yaw_rate * dt
        # m a = R [0, 0, T] - m g e_z - k_d v (+ gust)
        acc = body_z_axis(roll, pitch, yaw) * thrust[:, None] - drag * vel
        acc[:, 2] -= GRAVITY_MPS2
        if wind_accel is not None:
            acc += wind_accel
        vel += acc * dt          # semi-implicit Euler: velocity first,
        pos += vel * dt          # then position with the new velocity
    return QuadState(pos, vel, roll, pitch, yaw, yaw_rate, thrust)
