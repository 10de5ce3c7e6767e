"""The worlds an episode batch flies in: the perturbation processes of a fidelity rung and the
world that composes them with the airframe and the camera.

fidelity.py says what a rung is (a frozen `Fidelity`, the named `RUNGS`) and holds the formulas;
this module draws and applies them.  `Perturbations` draws the processes of N episodes (wind,
odometry bias, thrust error, misalignment, misses, pose noise) from the generators of
fidelity.generators, seeded by the episode set's seed (for the tests: the scenario's test seed), so
the camera's stream and thus the nominal noise stay what they are, every agent meets the same wind,
bias and misses, and two rungs that share a process share its draws.  Per-episode draws are made
once; per-step draws every control step, always the same count.

`PerturbedWorld` composes the perturbations with the airframe (quad_dynamics, or the `airframe`
given) and the camera (tag_camera) into one control step's flight, camera frame and odometry;
`NominalWorld` is the idealised simulator's, with the same three calls.  `world` builds the one of
an episode batch at each TrackingEnv reset (uavtrack.py), and the env delegates to it, so its step
reads as the paper's.  Vectorised over a leading episode axis N.
"""
from __future__ import annotations

from collections import deque

import numpy as np

import fidelity as fd
import quad_dynamics as qd
from quad_dynamics import QuadConfig, rotation_matrix
from tag_camera import CameraConfig, TagDetector, tag_corner_pixels, tag_visible


class Perturbations:
    """The perturbation processes of N episodes under one fidelity.Fidelity, drawn from `rngs`
    (`fidelity.generators`).

    `keys` (N,) ints: episodes with the same key meet the same perturbations (the gain searches fly
    every gain on the same draws); default each episode its own.  Per-episode draws are made once;
    per-step draws every control step, always the same count, so every agent meets the same ones."""

    def __init__(self, fid: fd.Fidelity, n: int, rngs: dict, dt_s: float, keys=None):
        self.fid, self.n, self.dt_s, self.rng = fid, n, dt_s, rngs
        self.keys = np.arange(n) if keys is None else np.asarray(keys, int)
        if self.keys.shape != (n,):
            raise ValueError(f"fidelity keys must be one int per episode, shape ({n},); got {self.keys.shape}")
        self.m = int(self.keys.max()) + 1
        k = self.keys
        # R3: mean wind in a random (or given) horizontal direction, gusts started stationary
        theta = self.rng["wind"].uniform(0, 2 * np.pi, self.m)[k] if fid.wind_direction_rad is None \
            else np.full(n, fid.wind_direction_rad)
        self.wind_mean = fid.wind_mean_mps * np.stack([np.cos(theta), np.sin(theta), np.zeros(n)], -1)   # (N, 3)
        self.gust_sigma = fid.gust_sigma_mps * np.array([1.0, 1.0, fid.gust_vertical_ratio])
        self.gust = self.gust_sigma * self.rng["wind"].standard_normal((self.m, 3))[k]                   # (N, 3)
        # R2: the bias starts at zero and walks
        self.odometry_bias = np.zeros((n, 3))
        # R4: thrust gain 1 +- error, the sign per episode
        sign = np.where(self.rng["autopilot"].random(self.m) < 0.5, -1.0, 1.0)[k]
        self.thrust_gain = 1.0 + fid.hover_thrust_error * sign if fid.hover_thrust_error else None
        # R5: camera attitude offset, a fixed small rotation about a random axis (as Euler offsets)
        axis = self.rng["tag_pose"].standard_normal((self.m, 3))[k]
        self.misalignment = fid.camera_misalignment_rad * axis / np.linalg.norm(axis, axis=1, keepdims=True)
        # a real detector's pixel noise: one word for the batch, seeding each episode's frames
        self.camera_word = int(self.rng["camera"].integers(2 ** 62)) if fid.real_detector is not None else 0

    @property
    def has_wind(self) -> bool:
        return bool(self.fid.wind_mean_mps or self.fid.gust_sigma_mps)

    def wind_accel(self, quad_cfg: QuadConfig) -> np.ndarray | None:
        """The wind's acceleration through the drag, (k_d/m) w, world frame (N, 3); None without wind."""
        if not self.has_wind:
            return None
        return (quad_cfg.drag_coeff_kgps / quad_cfg.mass_kg) * (self.wind_mean + self.gust)

    def advance(self) -> None:
        """One control step of the gust and the odometry bias (their draws are made with or without them)."""
        f, dt = self.fid, self.dt_s
        if f.gust_sigma_mps:
            self.gust = fd.ou_step(self.gust, self.gust_sigma, f.gust_tau_s, dt, self._normal("wind", 3))
        if f.odometry_bias_walk_mps_sqrt_s:
            self.odometry_bias = self.odometry_bias + f.odometry_bias_walk_mps_sqrt_s * np.sqrt(dt) * \
                self._normal("odometry", 3)

    def odometry(self, v_true: np.ndarray) -> np.ndarray:
        """The UAV's velocity as its odometry reports it, (N, 3): truth + bias + white noise."""
        if not (self.fid.odometry_noise_mps or self.fid.odometry_bias_walk_mps_sqrt_s):
            return v_true
        return v_true + self.odometry_bias + self.fid.odometry_noise_mps * self._normal("odometry", 3)

    def frame_due(self, step: int) -> bool:
        """A camera frame at this control step (R1's detection rate), unless the camera is blind then."""
        return step % fd.frame_period_steps(self.fid.detection_rate_hz, self.dt_s) == 0 and not fd.blind(
            step, self.fid.blink_period_s, self.fid.blink_off_s, self.dt_s)

    def flight_miss(self, body_rate_radps, view_angle_rad, range_m, focal_px: float,
                    tag_side_m: float = CameraConfig.tag_side_m) -> np.ndarray:
        """R6: which frames the flight makes miss, (N,) bool."""
        u = self.rng["dropout"].random(self.m)[self.keys]
        return u < fd.flight_miss_probability(body_rate_radps, view_angle_rad, range_m, self.fid, focal_px, tag_side_m)

    def pose_normal(self) -> np.ndarray:
        """R5 calibrated: the N(0, 1) draws of the pose error, (N, 3)."""
        return self._normal("tag_pose", 3)

    def noise_seeds(self, step: int) -> np.ndarray:
        """A real detector's pixel-noise seeds of one frame, (N, 3): (the batch's camera word, the episode's
        key, the step), so an episode's frames are the same whoever flies beside it."""
        return np.stack([np.full(self.n, self.camera_word), self.keys, np.full(self.n, step)], -1)

    def corner_noise(self) -> np.ndarray:
        return self.fid.corner_noise_px * self._normal("tag_pose", 4, 2)

    def _normal(self, stream: str, *shape) -> np.ndarray:
        return self.rng[stream].standard_normal((self.m, *shape))[self.keys]


# --------------------------------------------------------------------------- the world of one rung

def world(spec: fd.Fidelity | fd.Randomised, n: int, rngs: dict | None, dt_s: float, quad_cfg: QuadConfig, keys=None,
          airframe=None):
    """The world N episodes fly in under `spec` (for a fidelity.Randomised, its rung drawn from rngs["rung"]):
    NominalWorld when the rung is nominal (nothing is drawn), else PerturbedWorld.  `airframe`: the
    flight's step, quad_dynamics.step's signature (default quad_dynamics.step; a rigid-body engine's,
    experiments.engine.Engine.step, flies the episodes in it)."""
    fid = spec.draw(rngs["rung"]) if isinstance(spec, fd.Randomised) else spec
    if fid.nominal:
        return NominalWorld(dt_s, quad_cfg, airframe)
    return PerturbedWorld(fid, n, rngs, dt_s, quad_cfg, keys, airframe)


class NominalWorld:
    """The idealised simulator (the paper's world): the model airframe flies the command of this
    step, the camera takes a frame at every step, odometry is the true velocity."""

    def __init__(self, dt_s: float, quad_cfg: QuadConfig, airframe=None):
        self.dt_s, self.quad_cfg = dt_s, quad_cfg
        self.airframe = qd.step if airframe is None else airframe

    def fly(self, quad: qd.QuadState, accel: np.ndarray, yaw_rate_cmd: np.ndarray) -> qd.QuadState:
        """One control step of the airframe under the command (N, 3) and yaw rate (N,)."""
        return self.airframe(quad, accel, yaw_rate_cmd, self.dt_s, self.quad_cfg)

    def camera_frame(self, camera: TagDetector, quad: qd.QuadState, tag: np.ndarray, step: int) -> tuple:
        """The camera's frame at control step `step`: (measured (N, 3), detected (N,))."""
        return camera.measure(quad.pos, quad.roll, quad.pitch, quad.yaw, tag)

    def odometry(self, v_true: np.ndarray) -> np.ndarray:
        """The UAV's velocity in the heading frame as its odometry reports it, (N, 3)."""
        return v_true


class PerturbedWorld:
    """The world of one rung (a non-nominal fidelity.Fidelity) for N episodes, NominalWorld's three calls:
    the true airframe flies the delayed command in the wind, the camera's frames come at the
    detection rate and miss with the flight, its pose is solved from noisy corners, odometry is
    noisy and biased.  The processes are drawn by `Perturbations` from `rngs` (`fidelity.generators`)."""

    def __init__(self, fid: fd.Fidelity, n: int, rngs: dict, dt_s: float, quad_cfg: QuadConfig, keys=None,
                 airframe=None):
        self.fid, self.n, self.dt_s = fid, n, dt_s
        self.airframe = qd.step if airframe is None else airframe
        self.perturb = Perturbations(fid, n, rngs, dt_s, keys)
        self.plant_cfg = fid.plant(quad_cfg)                          # R4: the true airframe
        fd.frame_period_steps(fid.detection_rate_hz, dt_s)            # raises on a rate that does not divide
        lag_steps, self.latency_substeps = fd.latency_split(fid.latency_s, dt_s, quad_cfg.physics_dt_s)
        # R1: commands in flight, oldest first; before the first frame the UAV hovers (zero command)
        self.commands = deque([np.zeros((n, 3))] * (lag_steps + 1), maxlen=lag_steps + 2)

    def fly(self, quad: qd.QuadState, accel: np.ndarray, yaw_rate_cmd: np.ndarray) -> qd.QuadState:
        """One control step: the command of frame k - q holds from d after the step starts, frame
        k - q - 1's before (R1); wind through the drag (R3); the true airframe (R4)."""
        p, plant = self.perturb, self.plant_cfg
        self.attitude_before = (quad.roll, quad.pitch)              # for R6's body rate
        self.commands.append(accel)
        wind = p.wind_accel(plant)
        fly = lambda q, a, t: self.airframe(q, a, yaw_rate_cmd, t, plant, wind, p.thrust_gain)
        if self.latency_substeps:
            split_s = self.latency_substeps * plant.physics_dt_s
            quad = fly(fly(quad, self.commands[0], split_s), self.commands[1], self.dt_s - split_s)
        else:
            quad = fly(quad, self.commands[1], self.dt_s)
        p.advance()
        return quad

    def camera_frame(self, camera: TagDetector, quad: qd.QuadState, tag: np.ndarray, step: int) -> tuple:
        """The camera's frame at control step `step`: none unless one is due (`Perturbations.frame_due`,
        R1's rate), the flight's misses (R6), the pose solved from noisy corners by a misaligned
        camera (R5).  (measured (N, 3), detected (N,)), as TagDetector.measure."""
        p, q, fid, cam = self.perturb, quad, self.fid, camera.cfg
        rel = tag - q.pos
        blocked = None if p.frame_due(step) else np.ones(self.n, bool)
        if fid.flight_dropout:
            roll0, pitch0 = self.attitude_before                  # the attitude before this step's flight
            dist = np.sqrt(np.sum(rel * rel, axis=1))
            rate = np.sqrt(((q.roll - roll0) ** 2 + (q.pitch - pitch0) ** 2) / self.dt_s ** 2 + q.yaw_rate ** 2)
            miss = p.flight_miss(rate, np.arccos(np.clip(rel[:, 0] / dist, -1, 1)), dist, cam.focal_px,
                                 cam.tag_side_m)
            blocked = miss if blocked is None else blocked | miss
        if fid.real_detector is not None:       # the real detector's frame of each vehicle with a frame due
            roll0, pitch0 = self.attitude_before
            rates = np.stack([(q.roll - roll0) / self.dt_s, (q.pitch - pitch0) / self.dt_s, q.yaw_rate], -1)
            due = np.ones(self.n, bool) if blocked is None else ~blocked
            solved = (np.full((self.n, 3), np.nan), np.zeros(self.n, bool))
            if due.any():                       # its noise is seeded per vehicle: a subset renders the same frames
                tag_n = np.broadcast_to(tag, (self.n, 3))
                meas, seen = fid.real_detector(q.pos[due], q.roll[due], q.pitch[due], q.yaw[due], tag_n[due], rates[due],
                                               q.vel[due], p.noise_seeds(step)[due], cam)
                solved[0][due], solved[1][due] = meas, seen
            return camera.measure(q.pos, q.roll, q.pitch, q.yaw, tag, blocked, None, solved)
        if fid.pose_noise_calibrated:           # R5 by the detector's law, in place of the model's noise
            (r, pt, y), R_camera = fd.camera_attitude(q.roll, q.pitch, q.yaw, p.misalignment)
            err = fd.calibrated_pose_error(p.pose_normal(), np.sqrt(np.sum(rel * rel, axis=1)), fid,
                                           rotation_matrix(q.roll, q.pitch, q.yaw), R_camera, rel)
            solved = (qd.to_heading(rel + err, q.yaw), tag_visible(q.pos, q.roll, q.pitch, q.yaw, tag, cam))
            return camera.measure(q.pos, q.roll, q.pitch, q.yaw, tag, blocked, None, solved)
        pose_error = None
        if fid.corner_noise_px or fid.camera_misalignment_rad:
            (r, pt, y), R_camera = fd.camera_attitude(q.roll, q.pitch, q.yaw, p.misalignment)
            pixels, _ = tag_corner_pixels(q.pos, r, pt, y, tag, cam)
            err = fd.tag_pose_error(pixels, p.corner_noise(), rotation_matrix(q.roll, q.pitch, q.yaw), R_camera,
                                    rel, cam.focal_px, 0.5 * cam.image_w_px, 0.5 * cam.image_h_px, cam.tag_side_m)
            pose_error = qd.to_heading(err, q.yaw)
        return camera.measure(q.pos, q.roll, q.pitch, q.yaw, tag, blocked, pose_error)

    def odometry(self, v_true: np.ndarray) -> np.ndarray:
        """The UAV's velocity in the heading frame as its odometry reports it (R2), (N, 3)."""
        return self.perturb.odometry(v_true)
