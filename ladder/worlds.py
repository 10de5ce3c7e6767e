"""The worlds of the fidelity ladder, built for `uavtrack.TrackingEnv(world=)`.

fidelity.py says what a rung is (a frozen `Fidelity`, the named `RUNGS`) and holds the formulas;
this module draws and applies them.  `World` is what TrackingEnv is given: a rung (or a
`Randomised` pick among rungs) with, optionally, another airframe (a
rigid-body engine's step) or a real tag detector in place of the camera model.  Its two calls are
TrackingEnv's world interface: `streams(seed_words)`, the world's own generators, and `build`, the
world of one episode batch: `uavtrack.NominalWorld` when nothing departs from the paper's world
(nothing is then drawn: the paper's simulator bit for bit), else `PerturbedWorld`.

`Perturbations` draws the processes of N episodes (wind, odometry bias, thrust error, misalignment,
misses, pose noise) from the streams of `fidelity.generators`, seeded as TrackingEnv seeds every
world (its docstring), so the camera's stream and thus the nominal noise stay what they are,
every agent meets the same wind, bias and misses, and two rungs that share a process share its
draws.  Per-episode draws are made once; per-step draws every control step, always the same count.
Vectorised over a leading episode axis N.
"""
from __future__ import annotations

import dataclasses
from collections import deque

import numpy as np

import quad_dynamics as qd
import uavtrack as ut
import ladder.fidelity as fd
import ladder.ranges as ranges
from quad_dynamics import QuadConfig, rotation_matrix
from tag_camera import CameraConfig, TagDetector, tag_corner_pixels, tag_visible


class Perturbations:
    """The perturbation processes of N episodes under one fidelity.Fidelity, drawn from `rngs`
    (`fidelity.generators`).

    `keys` (N,) ints: episodes with the same key meet the same perturbations (the gain searches fly
    every gain on the same draws); default each episode its own.  Per-episode draws are made once;
    per-step draws every control step, always the same count, so every agent meets the same ones."""

    def __init__(self, fid: fd.Fidelity, n: int, rngs: dict, dt_s: float, keys=None, detector: bool = False):
        self.fid, self.n, self.dt_s, self.rng = fid, n, dt_s, rngs
        self.keys = np.arange(n) if keys is None else np.asarray(keys, int)
        if self.keys.shape != (n,):
            raise ValueError(f"fidelity keys must be one int per episode, shape ({n},); got {self.keys.shape}")
        self.m = int(self.keys.max()) + 1
        k = self.keys
        # wind: the mean in a random (or given) horizontal direction, gusts started stationary
        theta = self.rng["wind"].uniform(0, 2 * np.pi, self.m)[k] if fid.wind.direction_rad is None \
            else np.full(n, fid.wind.direction_rad)
        self.wind_mean = fid.wind.mean_mps * np.stack([np.cos(theta), np.sin(theta), np.zeros(n)], -1)   # (N, 3)
        self.gust_sigma = fid.wind.gust_sigma_mps * np.array([1.0, 1.0, fid.wind.gust_vertical_ratio])
        self.gust = self.gust_sigma * self.rng["wind"].standard_normal((self.m, 3))[k]                   # (N, 3)
        # odometry: the bias starts at zero and walks
        self.odometry_bias = np.zeros((n, 3))
        # autopilot: the true thrust per commanded, 1 +- the hover-thrust error, 1 +- error, the sign per episode
        sign = np.where(self.rng["autopilot"].random(self.m) < 0.5, -1.0, 1.0)[k]
        self.thrust_gain = 1.0 + fid.autopilot.hover_thrust_error * sign if fid.autopilot.hover_thrust_error else None
        # tag pose: the camera's attitude offset, a fixed small rotation about a random axis (as Euler offsets)
        axis = self.rng["tag_pose"].standard_normal((self.m, 3))[k]
        self.misalignment = fid.tag_pose.misalignment_rad * axis / np.linalg.norm(axis, axis=1, keepdims=True)
        # a real detector's pixel noise: one word for the batch, seeding each episode's frames
        self.camera_word = int(self.rng["camera"].integers(2 ** 62)) if detector else 0

    @property
    def has_wind(self) -> bool:
        return bool(self.fid.wind.mean_mps or self.fid.wind.gust_sigma_mps)

    def wind_accel(self, quad_cfg: QuadConfig) -> np.ndarray | None:
        """The wind's acceleration through the drag, (k_d/m) w, world frame (N, 3); None without wind."""
        if not self.has_wind:
            return None
        return (quad_cfg.drag_coeff_kgps / quad_cfg.mass_kg) * (self.wind_mean + self.gust)

    def advance(self) -> None:
        """One control step of the gust and the odometry bias (their draws are made with or without them)."""
        f, dt = self.fid, self.dt_s
        if f.wind.gust_sigma_mps:
            self.gust = fd.ou_step(self.gust, self.gust_sigma, f.wind.gust_tau_s, dt, self._normal("wind", 3))
        if f.odometry.bias_walk_mps_sqrt_s:
            self.odometry_bias = self.odometry_bias + f.odometry.bias_walk_mps_sqrt_s * np.sqrt(dt) * \
                self._normal("odometry", 3)

    def odometry(self, v_true: np.ndarray) -> np.ndarray:
        """The UAV's velocity as its odometry reports it, (N, 3): truth + bias + white noise."""
        if not (self.fid.odometry.noise_mps or self.fid.odometry.bias_walk_mps_sqrt_s):
            return v_true
        return v_true + self.odometry_bias + self.fid.odometry.noise_mps * self._normal("odometry", 3)

    def frame_due(self, step: int) -> bool:
        """A camera frame at this control step (the detection rate), unless the camera is blind then."""
        return step % fd.frame_period_steps(self.fid.perception.detection_rate_hz, self.dt_s) == 0 and not fd.blind(
            step, self.fid.perception.blink_period_s, self.fid.perception.blink_off_s, self.dt_s)

    def flight_miss(self, body_rate_radps, view_angle_rad, range_m, focal_px: float,
                    tag_side_m: float = CameraConfig.tag_side_m) -> np.ndarray:
        """Dropout: which frames the flight makes miss, (N,) bool."""
        u = self.rng["dropout"].random(self.m)[self.keys]
        return u < fd.flight_miss_probability(body_rate_radps, view_angle_rad, range_m, self.fid.dropout, focal_px,
                                            tag_side_m)

    def pose_normal(self) -> np.ndarray:
        """Tag pose calibrated: the N(0, 1) draws of the pose error, (N, 3)."""
        return self._normal("tag_pose", 3)

    def noise_seeds(self, step: int) -> np.ndarray:
        """A real detector's pixel-noise seeds of one frame, (N, 3): (the batch's camera word, the episode's
        key, the step), so an episode's frames are the same whoever flies beside it."""
        return np.stack([np.full(self.n, self.camera_word), self.keys, np.full(self.n, step)], -1)

    def corner_noise(self) -> np.ndarray:
        return self.fid.tag_pose.corner_noise_px * self._normal("tag_pose", 4, 2)

    def _normal(self, stream: str, *shape) -> np.ndarray:
        return self.rng[stream].standard_normal((self.m, *shape))[self.keys]


# --------------------------------------------------------------------------- the world TrackingEnv is given

class World:
    """A world of the ladder for `uavtrack.TrackingEnv(world=)`: the rung `fidelity` (a fidelity.Fidelity;
    a fidelity.Randomised: a rung drawn for the batch at each reset, from the stream "rung"; a
    ranges.Ranges: a world drawn per episode key, MixedWorld, whose `privileged_dim` values an
    asymmetric critic may see), flown by `airframe` (a callable () -> a step with quad_dynamics.step's
    signature, made once per World at its first episode batch, e.g. a rigid-body engine's; None: the
    model's) and seen through `detector` (a real tag detector's frame function, see PerturbedWorld;
    None: the camera model).  `name` labels it (TrainConfig.fidelity, the studies' files)."""

    def __init__(self, fidelity, name: str, airframe=None, detector=None):
        self.fidelity, self.name, self._airframe, self.detector, self._step = fidelity, name, airframe, detector, None
        fids = fidelity.candidates() if hasattr(fidelity, "candidates") else (fidelity,)
        if detector is not None:
            for fid in fids:
                clash = {k: v for k, v in (("tag_pose.corner_noise_px", fid.tag_pose.corner_noise_px),
                                           ("tag_pose.misalignment_rad", fid.tag_pose.misalignment_rad),
                                           ("tag_pose.calibrated", fid.tag_pose.calibrated),
                                           ("dropout.flight", fid.dropout.flight)) if v}
                if clash:
                    raise ValueError(f"a real detector replaces the tag pose model and the flight's misses: set "
                                     f"{', '.join(f'{k}={v!r}' for k, v in clash.items())} to its default")
        if airframe is not None and any(f.wind.mean_mps or f.wind.gust_sigma_mps or f.autopilot.hover_thrust_error
                                        for f in fids):
            raise ValueError(f"world {name!r}: another airframe flies without the model's wind and thrust error")

    @property
    def random(self) -> bool:
        """Whether the world draws random numbers of its own (the paper's world draws none)."""
        return not (isinstance(self.fidelity, fd.Fidelity) and self.fidelity.nominal and self.detector is None)

    @property
    def validation(self) -> "World":
        """The world agent selection validates in: this one; for a world drawn per batch, its own
        `validation` rung (a drawn world fixed for the validation batch would select for that one)."""
        if hasattr(self.fidelity, "validation"):
            rung = self.fidelity.validation
            return World(fd.RUNGS[rung], rung)
        return self

    @property
    def privileged_dim(self) -> int | None:
        """Values an asymmetric critic sees of the world drawn per episode (PRIVILEGED); None: none to see."""
        return len(PRIVILEGED) if isinstance(self.fidelity, ranges.Ranges) else None

    def streams(self, seed_words: tuple) -> dict | None:
        return fd.generators(seed_words) if self.random else None

    def build(self, n: int, streams: dict | None, dt_s: float, quad_cfg: QuadConfig, keys=None):
        """The world of one batch of N episodes (the env's reset)."""
        if self._airframe is not None and self._step is None:
            self._step = self._airframe()
        if isinstance(self.fidelity, ranges.Ranges):
            return MixedWorld(self.fidelity, n, streams, dt_s, quad_cfg, keys, self._step)
        fid = self.fidelity.draw(streams["rung"]) if hasattr(self.fidelity, "draw") else self.fidelity
        if fid.nominal and self.detector is None:
            return ut.NominalWorld(dt_s, quad_cfg) if self._step is None else FlownWorld(dt_s, quad_cfg, self._step)
        return PerturbedWorld(fid, n, streams, dt_s, quad_cfg, keys, self._step, self.detector)

    def blinking(self, period_s: float, off_s: float) -> "World":
        """This world with a camera that sees nothing for off_s of every period_s (a test protocol's reading)."""
        if not isinstance(self.fidelity, fd.Fidelity):
            raise ValueError(f"a blinking camera needs one world, not the world drawn per batch {self.name!r}")
        blind = dataclasses.replace(self.fidelity.perception, blink_period_s=period_s, blink_off_s=off_s)
        out = World(dataclasses.replace(self.fidelity, perception=blind), self.name,
                    None, self.detector)
        out._airframe, out._step = self._airframe, self._step
        return out

    def __repr__(self) -> str:
        return f"World({self.name!r})"


class FlownWorld(ut.NominalWorld):
    """The paper's world flown by another airframe (a rigid-body engine's step)."""

    def __init__(self, dt_s: float, quad_cfg: QuadConfig, airframe):
        super().__init__(dt_s, quad_cfg)
        self.airframe = airframe

    def fly(self, quad: qd.QuadState, accel: np.ndarray, yaw_rate_cmd: np.ndarray) -> qd.QuadState:
        return self.airframe(quad, accel, yaw_rate_cmd, self.dt_s, self.quad_cfg)


class PerturbedWorld:
    """The world of one rung (a non-nominal fidelity.Fidelity) for N episodes, NominalWorld's three calls:
    the true airframe flies the delayed command in the wind, the camera's frames come at the
    detection rate and miss with the flight, its pose is solved from noisy corners, odometry is
    noisy and biased.  The processes are drawn by `Perturbations` from `rngs` (`fidelity.generators`).
    `airframe`: the flight's step (quad_dynamics.step's signature; default the model's).  `detector`: a
    real detector, (drone_pos, roll, pitch, yaw, tag_center, body_rates (N, 3), vel (N, 3), noise_seeds
    (N, 3), CameraConfig) -> (meas (N, 3), detected (N,)) in the camera model's frame, which replaces
    the model's geometric detection and noise; the channel's misses still apply."""

    def __init__(self, fid: fd.Fidelity, n: int, rngs: dict, dt_s: float, quad_cfg: QuadConfig, keys=None,
                 airframe=None, detector=None):
        self.fid, self.n, self.dt_s, self.detector = fid, n, dt_s, detector
        self.airframe = qd.step if airframe is None else airframe
        self.perturb = Perturbations(fid, n, rngs, dt_s, keys, detector is not None)
        self.plant_cfg = fid.autopilot.plant(quad_cfg)                          # the autopilot's true lags
        fd.frame_period_steps(fid.perception.detection_rate_hz, dt_s)            # raises on a rate that does not divide
        lag_steps, self.latency_substeps = fd.latency_split(fid.perception.latency_s, dt_s, quad_cfg.physics_dt_s)
        # latency: commands in flight, oldest first; before the first frame the UAV hovers (zero command)
        self.commands = deque([np.zeros((n, 3))] * (lag_steps + 1), maxlen=lag_steps + 2)

    def fly(self, quad: qd.QuadState, accel: np.ndarray, yaw_rate_cmd: np.ndarray) -> qd.QuadState:
        """One control step: the command of frame k - q holds from d after the step starts, frame
        k - q - 1's before (latency); wind through the drag; the true airframe (autopilot), whose
        thrust is off by the hover-thrust error."""
        p, plant = self.perturb, self.plant_cfg
        self.attitude_before = (quad.roll, quad.pitch)              # for the flight's dropout's body rate
        self.commands.append(accel)
        wind = p.wind_accel(plant)
        if p.thrust_gain is None:
            fly = lambda q, a, t: self.airframe(q, a, yaw_rate_cmd, t, plant, wind)
        else:                                   # the autopilot's set-points, its thrust off by the error
            def fly(q, a, t):
                thrust_sp, roll_sp, pitch_sp = qd.inverse_kinematics(a, plant)
                return qd.respond(q, thrust_sp * p.thrust_gain, roll_sp, pitch_sp, yaw_rate_cmd, t, plant, wind)
        if self.latency_substeps:
            split_s = self.latency_substeps * plant.physics_dt_s
            quad = fly(fly(quad, self.commands[0], split_s), self.commands[1], self.dt_s - split_s)
        else:
            quad = fly(quad, self.commands[1], self.dt_s)
        p.advance()
        return quad

    def camera_frame(self, camera: TagDetector, quad: qd.QuadState, tag: np.ndarray, step: int) -> tuple:
        """The camera's frame at control step `step`, (measured (N, 3), detected (N,)), as TagDetector.measure,
        whose calls (channel, frame, hold) it composes in their order, so every draw of the camera is
        made, the frame perturbed between them (`perturb_frame`)."""
        detected = camera.channel()
        noisy, seen = camera.frame(quad.pos, quad.roll, quad.pitch, quad.yaw, tag)
        return camera.hold(*self.perturb_frame(detected, noisy, seen, camera.cfg, quad, tag, step))

    def perturb_frame(self, detected, noisy, seen, cam: CameraConfig, quad: qd.QuadState, tag: np.ndarray,
                      step: int) -> tuple:
        """The camera model's frame (the channel's `detected`, the noisy `noisy` and the geometry's `seen`)
        perturbed: none unless one is due (`Perturbations.frame_due`, the detection rate), the flight's
        misses (dropout), the pose solved from noisy corners by a misaligned camera (tag pose), or a
        real detector's.  (measured (N, 3), detected (N,)) for TagDetector.hold."""
        p, q, fid = self.perturb, quad, self.fid
        rel = tag - q.pos
        if not p.frame_due(step):
            detected = np.zeros(self.n, bool)
        if fid.dropout.flight:
            roll0, pitch0 = self.attitude_before                  # the attitude before this step's flight
            dist = np.sqrt(np.sum(rel * rel, axis=1))
            rate = np.sqrt(((q.roll - roll0) ** 2 + (q.pitch - pitch0) ** 2) / self.dt_s ** 2 + q.yaw_rate ** 2)
            miss = p.flight_miss(rate, np.arccos(np.clip(rel[:, 0] / dist, -1, 1)), dist, cam.focal_px,
                                 cam.tag_side_m)
            detected = detected & ~miss
        if self.detector is not None:           # the real detector's frame of each vehicle with a frame due
            roll0, pitch0 = self.attitude_before
            rates = np.stack([(q.roll - roll0) / self.dt_s, (q.pitch - pitch0) / self.dt_s, q.yaw_rate], -1)
            due = detected                      # its noise is seeded per vehicle: a subset renders the same frames
            noisy, seen = np.full((self.n, 3), np.nan), np.zeros(self.n, bool)
            if due.any():
                tag_n = np.broadcast_to(tag, (self.n, 3))
                noisy[due], seen[due] = self.detector(q.pos[due], q.roll[due], q.pitch[due], q.yaw[due], tag_n[due],
                                                      rates[due], q.vel[due], p.noise_seeds(step)[due], cam)
        elif fid.tag_pose.calibrated:         # the tag pose by the detector's law, in place of the model's noise
            (r, pt, y), R_camera = fd.camera_attitude(q.roll, q.pitch, q.yaw, p.misalignment)
            err = fd.calibrated_pose_error(p.pose_normal(), np.sqrt(np.sum(rel * rel, axis=1)), fid.tag_pose,
                                           rotation_matrix(q.roll, q.pitch, q.yaw), R_camera, rel)
            noisy, seen = qd.to_heading(rel + err, q.yaw), tag_visible(q.pos, q.roll, q.pitch, q.yaw, tag, cam)
        elif fid.tag_pose.corner_noise_px or fid.tag_pose.misalignment_rad:
            (r, pt, y), R_camera = fd.camera_attitude(q.roll, q.pitch, q.yaw, p.misalignment)
            pixels, _ = tag_corner_pixels(q.pos, r, pt, y, tag, cam)
            err = fd.tag_pose_error(pixels, p.corner_noise(), rotation_matrix(q.roll, q.pitch, q.yaw), R_camera,
                                    rel, cam.focal_px, 0.5 * cam.image_w_px, 0.5 * cam.image_h_px, cam.tag_side_m)
            noisy = noisy + qd.to_heading(err, q.yaw)
        return noisy, detected & seen

    def odometry(self, v_true: np.ndarray) -> np.ndarray:
        """The UAV's velocity in the heading frame as its odometry reports it, (N, 3)."""
        return self.perturb.odometry(v_true)

    def privileged(self) -> np.ndarray:
        """The world as only an asymmetric critic sees it at this step, (N, len(PRIVILEGED)), in PRIVILEGED's units."""
        f, p, n = self.fid, self.perturb, self.n
        thrust_error = 0.0 if p.thrust_gain is None else p.thrust_gain - 1.0
        drawn = (self.plant_cfg.tau_attitude_s, self.plant_cfg.tau_thrust_s, thrust_error, f.perception.latency_s,
                 1.0 / f.perception.detection_rate_hz, f.odometry.noise_mps, f.odometry.bias_walk_mps_sqrt_s,
                 f.tag_pose.misalignment_rad)
        return np.column_stack([np.broadcast_to(v, n) for v in drawn] + [p.wind_mean + p.gust, p.odometry_bias])


class MixedWorld:
    """N episodes each in a world of its own, drawn from a ranges.Ranges: one PerturbedWorld per episode
    key (episodes with equal keys, e.g. one episode flown by several gains side by side, share it),
    NominalWorld's three calls on the whole batch.  Each key's world and its perturbations are seeded
    by one word drawn for it from the stream "rung", so an episode's world and draws do not depend on
    who flies beside it; its flight does to rounding only (numpy's matmul of the substeps, in the
    airframe, rounds a vehicle's last bits by its place among the vehicles flown together).  The
    camera's channel and noise are drawn once for the batch, as everywhere."""

    def __init__(self, spec: ranges.Ranges, n: int, rngs: dict, dt_s: float, quad_cfg: QuadConfig, keys=None,
                 airframe=None):
        keys = np.arange(n) if keys is None else np.asarray(keys, int)
        words = rngs["rung"].integers(2 ** 62, size=int(keys.max()) + 1)
        self.groups = []                                   # (vehicle indices, the key's world)
        for key in np.unique(keys):
            idx = np.flatnonzero(keys == key)
            fid = spec.draw(np.random.default_rng([int(words[key]), RANGE_STREAM]))
            self.groups.append((idx, PerturbedWorld(fid, len(idx), fd.generators((int(words[key]),)), dt_s, quad_cfg,
                                                    np.zeros(len(idx), int), airframe)))
        self.n, self.scale = n, privileged_scale(spec)

    @property
    def fidelities(self) -> list:
        """The world of each vehicle, (N,) Fidelity."""
        out = [None] * self.n
        for idx, w in self.groups:
            for i in idx:
                out[i] = w.fid
        return out

    def fly(self, quad: qd.QuadState, accel: np.ndarray, yaw_rate_cmd: np.ndarray) -> qd.QuadState:
        parts = [(idx, w.fly(quad.index(idx), accel[idx], yaw_rate_cmd[idx])) for idx, w in self.groups]
        fields = {}
        for name in ("pos", "vel", "roll", "pitch", "yaw", "yaw_rate", "thrust"):
            ref = getattr(parts[0][1], name)
            out = np.empty((self.n,) + ref.shape[1:])
            for idx, q in parts:
                out[idx] = getattr(q, name)
            fields[name] = out
        return qd.QuadState(**fields)

    def camera_frame(self, camera: TagDetector, quad: qd.QuadState, tag: np.ndarray, step: int) -> tuple:
        detected = camera.channel()
        noisy, seen = camera.frame(quad.pos, quad.roll, quad.pitch, quad.yaw, tag)
        tag = np.broadcast_to(tag, (self.n, 3))
        for idx, w in self.groups:
            noisy[idx], detected[idx] = w.perturb_frame(detected[idx], noisy[idx], seen[idx], camera.cfg,
                                                        quad.index(idx), tag[idx], step)
        return camera.hold(noisy, detected)

    def odometry(self, v_true: np.ndarray) -> np.ndarray:
        out = np.empty_like(v_true)
        for idx, w in self.groups:
            out[idx] = w.odometry(v_true[idx])
        return out

    def privileged(self) -> np.ndarray:
        """What only an asymmetric critic sees of each vehicle's world at this step, (N, len(PRIVILEGED)), each
        value over the top of its range (privileged_scale): of order 1 (the wind and bias, with gusts
        and walks, can pass 1)."""
        out = np.empty((self.n, len(PRIVILEGED)))
        for idx, w in self.groups:
            out[idx] = w.privileged()
        return out / self.scale


RANGE_STREAM = 23                          # seed word of a key's draw of its world, apart from its perturbations'
# What an asymmetric critic sees of a world (TrainConfig.privileged_critic; the actor never does): the drawn
# autopilot lags (s), its thrust error (true / commanded - 1), the latency (s) and frame period (s), the
# odometry's noise (m/s) and bias walk (m/s/sqrt(s)), the camera's misalignment (rad), and at the current step
# the wind (mean + gust, m/s, world frame) and the odometry's bias (m/s).
PRIVILEGED = ("tau_attitude_s", "tau_thrust_s", "thrust_error", "latency_s", "frame_period_s", "odometry_noise_mps",
              "odometry_bias_walk_mps_sqrt_s", "misalignment_rad", "wind_x_mps", "wind_y_mps", "wind_z_mps",
              "odometry_bias_x_mps", "odometry_bias_y_mps", "odometry_bias_z_mps")


def privileged_scale(spec: ranges.Ranges) -> np.ndarray:
    """PRIVILEGED's scales, in its order: the top of each range (the frame period's, 1 / the lowest rate; the
    wind's, its mean's and gusts' tops, on every axis; the odometry bias's, its walk over a 20 s episode,
    EnvConfig's 200 steps); a range pinned at 0 is scaled by 1, so it stays 0."""
    wind, bias = spec.wind_mean_mps[1] + spec.gust_sigma_mps[1], spec.odometry_bias_walk_mps_sqrt_s[1] * 20 ** 0.5
    tops = (spec.tau_attitude_s[1], spec.tau_thrust_s[1], spec.hover_thrust_error[1], spec.latency_s[1],
            1.0 / min(spec.detection_rates_hz), spec.odometry_noise_mps[1], spec.odometry_bias_walk_mps_sqrt_s[1],
            spec.camera_misalignment_rad[1], wind, wind, wind, bias, bias, bias)
    return np.array([t if t > 0 else 1.0 for t in tops])
