"""quad_dynamics.step's world interface flown by a rigid-body engine: PyFlyt's QuadX (a Crazyflie 2.x
airframe with four first-order motors, mixer and body-rate PID) on PyBullet.

    eng = Engine("matched")                       # or "stock"
    state = eng.step(state, accel_cmd, yaw_rate_cmd, 0.1, qd.QuadConfig())   # as qd.step
    res = uavtrack.evaluate(policy, episodes, 200, seed=1, world=ladder.world("engine_matched"))   # flown by the engine

The commanded accelerations go through quad_dynamics.inverse_kinematics (thrust, roll, pitch set-points in
the heading frame, the same block as the point mass), then an attitude loop of this module at the engine's
control rate (120 Hz) turns them into the engine's mode 0 command (body rates p, q, r and collective
throttle); the engine's rate PID, mixer, motors and rigid body do the rest at 240 Hz.  Frames are
uavtrack's (x forward, y left, z up; ZYX Euler angles, as PyBullet's), and QuadState is returned.

Two settings:
  * matched: the point mass's lags and drag as far as the engine allows.  The attitude loop commands the
    Euler rates (set-point - angle) / tau_attitude (QuadConfig's unless given), turned into body rates; with
    the engine's rate loop in series the roll step response fits a first-order lag of 0.149 s for 0.15 s
    (engine_study.roll_step), so it is left uncompensated; the collective thrust set-point is
    lagged by tau_thrust - the motors' 10 ms; the yaw rate by tau_yaw_rate; the body's quadratic drag is
    replaced by QuadConfig's linear drag, applied at every physics step.  What cannot be matched: the rate
    loop and motors are not first-order (a short overshoot, a few ms of transport), the thrust lag acts on
    the throttle (thrust ~ throttle^2), the mixer's saturation and the rigid body's inertia and
    rotational damping remain.
  * stock: the engine's own airframe (its quadratic body drag, rotational damping, motor lag) and its own
    attitude controller (mode 1's angle P loop, gains from the airframe's file) with the IK's thrust passed
    straight to the throttle (mode 1 closes a vertical-speed loop, which the acceleration command cannot
    drive), and the commanded yaw rate straight to the rate loop.
Motor noise is off (its bias unchecked), no wind; the engine's generator is seeded explicitly (PyFlyt
treats seed 0 as unseeded).  The UAVs of one batch fly in one Aviary, SPACING_M apart and ALTITUDE_M up.

PyFlyt and pybullet are optional extras (requirements-real.txt); nothing on the reading path imports this.
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np

import quad_dynamics as qd
from ladder.detector import INSTALL                    # the extras' one install command

SETTINGS = ("matched", "stock")
WORLD_SEED = 1                              # the engine's generator in the worlds engine_matched / engine_stock
CONTROL_HZ, PHYSICS_HZ = 120, 240      # PyFlyt's QuadX defaults (pybullet is tuned for 240 Hz)
SPACING_M = 10.0                       # between the UAVs of one batch, along the engine's x and y
ALTITUDE_M = 20.0                      # the batch's origin above the engine's ground plane
_HOT_CALLS = ("applyExternalForce", "applyExternalTorque", "getBasePositionAndOrientation", "getBaseVelocity",
              "getMatrixFromQuaternion", "getEulerFromQuaternion", "getLinkStates", "getContactPoints",
              "stepSimulation", "LINK_FRAME")


def require_engine():
    """PyFlyt's Aviary and QuadX, or ImportError naming the install command.  PyFlyt's numba-jitted PID and
    motor functions run as plain Python (NUMBA_DISABLE_JIT, unless numba is already loaded or the variable
    set): the same float64 arithmetic, as fast here, without the jit's 10-20 s start in every process."""
    if "numba" not in sys.modules:
        os.environ.setdefault("NUMBA_DISABLE_JIT", "1")
    try:
        from PyFlyt.core import Aviary
        from PyFlyt.core.drones import QuadX
    except ImportError as e:
        raise ImportError(f"the rigid-body engine needs the optional extras PyFlyt and pybullet ({e}): "
                          f"{INSTALL}") from e
    return Aviary, QuadX


def _airframe(setting: str, quad_cfg: qd.QuadConfig):
    """QuadX with its motor noise off and, when matched, QuadConfig's linear drag for the body's."""
    _, QuadX = require_engine()
    drag_per_s = quad_cfg.drag_coeff_kgps / quad_cfg.mass_kg

    class Airframe(QuadX):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.motors.noise_ratio = np.zeros_like(self.motors.noise_ratio)
            self.mass_kg = self.p.getDynamicsInfo(self.Id, -1)[0]
            if setting == "matched":
                self.body.drag_consts = np.zeros_like(self.body.drag_consts)

        def update_physics(self) -> None:
            super().update_physics()
            if setting == "matched":           # m a = -k_d v, v in the body frame (state[2]), at the centre of mass
                force = -drag_per_s * self.mass_kg * self.state[2]
                self.p.applyExternalForce(self.Id, -1, force, [0.0, 0.0, 0.0], self.p.LINK_FRAME)

    return Airframe


class Engine:
    """quad_dynamics.step in a rigid-body engine: `step(state, accel_cmd, yaw_rate_cmd, duration_s, cfg)`.

    The engine keeps the UAVs' full rigid-body state (rates, motor speeds, integrators) between calls; a
    call whose `state` is not the one it last returned (a new episode) places the UAVs at that state
    first (at rest in rotation, motors at its thrust).  `seed` seeds the engine's generator."""

    def __init__(self, setting: str = "matched", seed: int = 0, tau_attitude_s: float | None = None):
        if setting not in SETTINGS:
            raise ValueError(f"setting must be one of {SETTINGS}, got {setting!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise ValueError(f"seed must be an int (the engine's generator is always seeded), got {seed!r}")
        self.setting, self.seed = setting, int(seed)
        if tau_attitude_s is not None and not tau_attitude_s > 0:
            raise ValueError(f"tau_attitude_s must be a positive time constant (s) or None, got {tau_attitude_s!r}")
        self.tau_attitude_s = tau_attitude_s
        self.aviary, self.n, self._last, self._cfg = None, 0, None, None
        self.control_steps, self.seconds = 0, 0.0  # control steps flown (each by every UAV) and their wall time

    # the world interface ---------------------------------------------------------------------
    def step(self, state: qd.QuadState, accel_cmd: np.ndarray, yaw_rate_cmd: np.ndarray, duration_s: float,
             cfg: qd.QuadConfig, external_accel=None) -> qd.QuadState:
        """As quad_dynamics.step: N UAVs for `duration_s` with the commands held; returns a new state."""
        if external_accel is not None:
            raise ValueError("the engine flies without the model's wind: external_accel must be None "
                             "(fly the wind rungs with quad_dynamics)")
        k = duration_s * CONTROL_HZ
        if abs(k - round(k)) > 1e-9 or round(k) < 1:
            raise ValueError(f"duration_s must be a whole number of the engine's {CONTROL_HZ} Hz control steps, "
                             f"got {duration_s}")
        if self.aviary is None or state.pos.shape[0] != self.n or cfg != self._cfg:
            self._build(state, cfg)
        elif state is not self._last:
            self._place(state)
        thrust_sp, roll_sp, pitch_sp = qd.inverse_kinematics(np.asarray(accel_cmd, float), cfg)
        yaw_rate_cmd = np.asarray(yaw_rate_cmd, float)
        t0 = time.perf_counter()
        for _ in range(int(round(k))):
            self._control(thrust_sp, roll_sp, pitch_sp, yaw_rate_cmd)
            self.aviary.step()
        self._last = self.read()
        self.control_steps, self.seconds = self.control_steps + int(round(k)), self.seconds + time.perf_counter() - t0
        return self._last

    # the attitude loop -------------------------------------------------------------------------
    def _control(self, thrust_sp, roll_sp, pitch_sp, yaw_rate_cmd) -> None:
        """One control step: mode 0 set-points (p, q, r, throttle) for every UAV from the set-points."""
        s = self._states()
        roll, pitch = s[:, 1, 0], s[:, 1, 1]
        dt, cfg = 1.0 / CONTROL_HZ, self._cfg
        if self.setting == "matched":
            lag = lambda x, sp, tau: sp + (x - sp) * np.exp(-dt / tau)
            self._thrust = lag(self._thrust, thrust_sp, cfg.tau_thrust_s - self._motor_tau)
            self._yaw_rate = lag(self._yaw_rate, yaw_rate_cmd, cfg.tau_yaw_rate_s)
            gain = 1.0 / self._tau_attitude
            droll, dpitch, dyaw = gain * (roll_sp - roll), gain * (pitch_sp - pitch), self._yaw_rate
            cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
            rates = np.stack([droll - sp * dyaw, cr * dpitch + sr * cp * dyaw, -sr * dpitch + cr * cp * dyaw], -1)
            thrust = self._thrust
        else:                                   # mode 1's angle loop (PyFlyt's PID with ki = kd = 0), yaw rate direct
            d = self.aviary.drones[0]
            rates = np.clip(d.Kp_ang_pos * (np.stack([roll_sp, pitch_sp, np.zeros_like(roll)], -1) - s[:, 1]),
                            -d.lim_ang_pos, d.lim_ang_pos)
            rates[:, 2] = yaw_rate_cmd
            thrust = thrust_sp
        setpoints = np.concatenate([rates, self._throttle(thrust)[:, None]], axis=1)
        self.aviary.set_all_setpoints(setpoints)

    def _throttle(self, thrust_mps2: np.ndarray) -> np.ndarray:
        """The collective throttle that gives a specific thrust: each motor gives (max thrust / 4) throttle^2."""
        return np.sqrt(np.clip(thrust_mps2 * self._mass / self._max_thrust_n, 0.0, 1.0))

    # the engine's state ----------------------------------------------------------------------------
    def _states(self) -> np.ndarray:
        """(N, 4, 3): body rates, Euler angles, body velocity, position (engine frame), as PyFlyt keeps them."""
        return np.stack([d.state for d in self.aviary.drones])

    def read(self) -> qd.QuadState:
        """The UAVs' state as a QuadState in uavtrack's world (the batch's offsets removed)."""
        s = self._states()
        roll, pitch, yaw = s[:, 1].T
        vel = np.einsum("nij,nj->ni", qd.rotation_matrix(roll, pitch, yaw), s[:, 2])
        p_, q_, r_ = s[:, 0].T
        yaw_rate = (q_ * np.sin(roll) + r_ * np.cos(roll)) / np.cos(pitch)
        throttle = np.stack([d.motors.throttle for d in self.aviary.drones])
        thrust = 0.25 * self._max_thrust_n * np.sum(throttle ** 2, axis=1) / self._mass
        return qd.QuadState(s[:, 3] - self._offsets, vel, roll, pitch, yaw, yaw_rate, thrust)

    def _build(self, state: qd.QuadState, cfg: qd.QuadConfig) -> None:
        """A new Aviary with one UAV per row of `state`, SPACING_M apart, placed at `state`."""
        Aviary, _ = require_engine()
        if self.aviary is not None:
            self.aviary.disconnect()
        self.n, self._cfg = state.pos.shape[0], cfg
        self._tau_attitude = cfg.tau_attitude_s if self.tau_attitude_s is None else self.tau_attitude_s
        side = int(np.ceil(np.sqrt(self.n)))
        i = np.arange(self.n)
        self._offsets = np.stack([SPACING_M * (i % side), SPACING_M * (i // side), np.full(self.n, ALTITUDE_M)], -1)
        self.aviary = Aviary(start_pos=state.pos + self._offsets, start_orn=np.zeros((self.n, 3)),
                             drone_type="uavtrack_quadx",
                             drone_type_mappings={"uavtrack_quadx": _airframe(self.setting, cfg)},
                             drone_options=dict(control_hz=CONTROL_HZ), physics_hz=PHYSICS_HZ,
                             np_random=np.random.default_rng(self.seed))
        for name in _HOT_CALLS:                 # BulletClient looks each call up anew (inspect + partial) on every use:
            setattr(self.aviary, name, getattr(self.aviary, name))   # the same bound call, looked up once
        d = self.aviary.drones[0]
        self._mass, self._motor_tau = d.mass_kg, float(d.motors.tau[0])
        self._max_thrust_n = float(4 * d.motors.thrust_coef[0, 0] * d.motors.max_rpm[0] ** 2)
        self.aviary.set_mode(0)
        self._place(state)

    def _place(self, state: qd.QuadState) -> None:
        """Every UAV at `state`: pose and velocity, rotation only about the vertical (the yaw rate), motors
        at the state's thrust, the controllers' integrators and lags reset."""
        av = self.aviary
        throttle = self._throttle(state.thrust)
        for j, d in enumerate(av.drones):
            av.resetBasePositionAndOrientation(
                d.Id, state.pos[j] + self._offsets[j], av.getQuaternionFromEuler([state.roll[j], state.pitch[j],
                                                                                  state.yaw[j]]))
            av.resetBaseVelocity(d.Id, state.vel[j], [0.0, 0.0, state.yaw_rate[j]])
            d.set_mode(0)                      # resets the rate PID's integrator
            d.motors.throttle = np.full(4, throttle[j])
            d.update_state()
        self._thrust, self._yaw_rate = state.thrust.astype(float).copy(), state.yaw_rate.astype(float).copy()
        av.set_all_setpoints(np.concatenate([np.zeros((self.n, 3)), throttle[:, None]], axis=1))
        self._last = None

    def close(self) -> None:
        if self.aviary is not None:
            self.aviary.disconnect()
            self.aviary = None
