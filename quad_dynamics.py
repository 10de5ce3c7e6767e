"""Point-mass quadrotor with first-order attitude and thrust response.

This is the "internal PID of commercial UAVs" of the paper's problem formulation (Sec. III.A) plus the
inverse-kinematics block of its Fig. 2: the controllers command an acceleration in the level heading frame and a
yaw rate; the autopilot turns that into a collective thrust and roll/pitch set-points, which the airframe follows
with first-order lags.

Everything is vectorised over a leading vehicle axis N: one call steps one
vehicle or a thousand.  Units are SI throughout.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

GRAVITY_MPS2 = 9.81


@dataclass(frozen=True)
class QuadConfig:
    mass_kg: float = 1.0                   # decision 2: point mass; only k_d/m matters
    drag_coeff_kgps: float = 0.2           # decision 2: linear drag k_d (N per m/s)
    tau_attitude_s: float = 0.15           # decision 24: roll/pitch first-order lag
    tau_thrust_s: float = 0.05             # decision 24: collective-thrust lag
    tau_yaw_rate_s: float = 0.05           # decision 24: yaw-rate lag
    tilt_max_rad: float = np.deg2rad(25.0)  # decision 24: tilt limit of the IK block
    thrust_max_mps2: float = 2.0 * GRAVITY_MPS2  # decision 24: specific-thrust limit (2 g)
    physics_dt_s: float = 0.01             # decision 2: physics substep (semi-implicit Euler)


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
    fx, fy = accel_cmd[:, 0], accel_cmd[:, 1]
    fz = np.maximum(accel_cmd[:, 2] + GRAVITY_MPS2, 1e-6)   # the autopilot never commands thrust downwards
    horiz_max = fz * np.tan(cfg.tilt_max_rad)
    shrink = np.minimum(1.0, horiz_max / np.maximum(np.hypot(fx, fy), 1e-12))
    fx, fy = fx * shrink, fy * shrink
    norm = np.sqrt(fx * fx + fy * fy + fz * fz)
    thrust = np.minimum(norm, cfg.thrust_max_mps2)
    roll = np.arcsin(np.clip(-fy / norm, -1.0, 1.0))
    pitch = np.arctan2(fx, fz)
    return thrust, roll, pitch


def body_z_axis(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Body z axis in the world frame, R(yaw, pitch, roll) e_z, shape (..., 3)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    spcr = sp * cr
    z = np.empty(roll.shape + (3,))
    z[..., 0], z[..., 1], z[..., 2] = cy * spcr + sy * sr, sy * spcr - cy * sr, cp * cr
    return z


def rotation_matrix(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """ZYX Euler rotation body -> world, R = Rz(yaw) Ry(pitch) Rx(roll), shape (N, 3, 3).

    Its columns are the body axes in the world frame; the third is body_z_axis, written out here
    with the camera's own order of the products ((cy sp) cr, not cy (sp cr)): the two round
    differently in the last bit, and every committed result was made with each as it stands."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    R = np.empty(np.shape(roll) + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 0, 2] = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
    R[..., 1, 0], R[..., 1, 1], R[..., 1, 2] = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
    R[..., 2, 0], R[..., 2, 1], R[..., 2, 2] = -sp, cp * sr, cp * cr
    return R


def to_heading(v_world: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """World-frame vectors (N, 3) in the level heading frame (rotated by -yaw about z)."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    out = v_world.copy()
    out[:, 0], out[:, 1] = cy * v_world[:, 0] + sy * v_world[:, 1], -sy * v_world[:, 0] + cy * v_world[:, 1]
    return out


@lru_cache(maxsize=None)
def _substep_weights(n_sub: int, dt: float, cfg: QuadConfig):
    """Powers and sums that unroll n_sub substeps of the lags and of semi-implicit Euler.

    Lag x' = (x_sp - x)/tau, exact per substep: x_k = x_sp + (x_0 - x_sp) d^k, d = e^{-dt/tau}.
    Euler with drag, v_k = c v_{k-1} + dt f_k (c = 1 - dt k_d/m) and p_k = p_{k-1} + dt v_k, gives
        v_K = c^K v_0 + dt sum_k c^{K-k} f_k,
        p_K = p_0 + dt (sum_k c^k) v_0 + dt^2 sum_k (sum_{m=0}^{K-k} c^m) f_k.
    """
    k = np.arange(1, n_sub + 1)[:, None]                      # substep index, (K, 1) against (N,)
    decay = lambda tau: np.exp(-dt / tau) ** k
    c = 1.0 - dt * cfg.drag_coeff_kgps / cfg.mass_kg
    cpow = c ** np.arange(n_sub + 1)                          # c^0 .. c^K
    return dict(k=k, att=decay(cfg.tau_attitude_s), thr=decay(cfg.tau_thrust_s), yaw=decay(cfg.tau_yaw_rate_s),
                yaw_sum=np.cumsum(decay(cfg.tau_yaw_rate_s), axis=0),   # sum_{j<=k} d^j, for yaw_k
                v_from_v0=cpow[-1], p_from_v0=cpow[1:].sum(),
                v_from_f=cpow[n_sub - k[:, 0]], p_from_f=np.cumsum(cpow)[n_sub - k[:, 0]])


def step(state: QuadState, accel_cmd: np.ndarray, yaw_rate_cmd: np.ndarray,
         duration_s: float, cfg: QuadConfig, external_accel: np.ndarray | None = None) -> QuadState:
    """Advance N vehicles by `duration_s` with commands held constant (zero-order hold): the
    autopilot's inverse kinematics (Fig. 2), then the airframe's response (`respond`).

    accel_cmd (N, 3) in the heading frame, yaw_rate_cmd (N,), external_accel (N, 3) an optional acceleration from
    outside the vehicle (e.g. wind through the drag), world frame. Returns a new state; the input is not modified.
    """
    thrust_sp, roll_sp, pitch_sp = inverse_kinematics(accel_cmd, cfg)
    return respond(state, thrust_sp, roll_sp, pitch_sp, yaw_rate_cmd, duration_s, cfg, external_accel)


def respond(state: QuadState, thrust_sp: np.ndarray, roll_sp: np.ndarray, pitch_sp: np.ndarray,
            yaw_rate_cmd: np.ndarray, duration_s: float, cfg: QuadConfig,
            external_accel: np.ndarray | None = None) -> QuadState:
    """The airframe's response to the autopilot's set-points (thrust per mass, roll, pitch, yaw rate,
    each (N,)) held for `duration_s`.  The lags are exact over each physics substep; the translation
    is semi-implicit Euler.  The K substeps are computed at once (the lags have closed forms and Euler
    is linear in the thrust accelerations, _substep_weights): the loop's numbers to rounding (tested),
    without numpy's per-call overhead at small N (docs/performance.md)."""
    n_sub, dt = int(round(duration_s / cfg.physics_dt_s)), cfg.physics_dt_s
    w = _substep_weights(n_sub, dt, cfg)
    lag = lambda x0, sp, d: sp + (x0 - sp) * d                 # (K, N): the value after each substep
    roll, pitch = lag(state.roll, roll_sp, w["att"]), lag(state.pitch, pitch_sp, w["att"])
    thrust, yaw_rate = lag(state.thrust, thrust_sp, w["thr"]), lag(state.yaw_rate, yaw_rate_cmd, w["yaw"])
    # yaw_k = yaw_0 + dt sum_{j<=k} yaw_rate_j, with yaw_rate_j = cmd + (r_0 - cmd) d^j
    yaw = state.yaw + dt * (w["k"] * yaw_rate_cmd + (state.yaw_rate - yaw_rate_cmd) * w["yaw_sum"])
    # m a = R [0, 0, T] - m g e_z - k_d v (+ external): the non-drag part f_k per substep, (K, N, 3)
    f = body_z_axis(roll, pitch, yaw) * thrust[..., None]
    f[..., 2] -= GRAVITY_MPS2
    if external_accel is not None:
        f += external_accel
    f = f.reshape(n_sub, -1)                                    # (K, 3N): the sums over k are two dot products
    vel = w["v_from_v0"] * state.vel + (dt * w["v_from_f"] @ f).reshape(-1, 3)
    pos = state.pos + (dt * w["p_from_v0"]) * state.vel + (dt * dt * w["p_from_f"] @ f).reshape(-1, 3)
    return QuadState(pos, vel, roll[-1], pitch[-1], yaw[-1], yaw_rate[-1], thrust[-1])
