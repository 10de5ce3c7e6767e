"""Fidelity: how the world departs from the idealised simulator (the fidelity ladder), as configuration.

Today's simulator has no delay between the camera frame and the command, exact UAV velocity as
odometry, no wind, an autopilot that is exactly the model, a tag pose with small Gaussian noise and
dropout independent of the flight.  `Fidelity` names each departure in SI units; `RUNGS` are the
named levels of the ladder (R1-R6 and `realistic`, the middle level of each at once; R5 and R6 also
with the laws calibrated on a real detector, and a real detector itself through `real_detector`,
decision 31).  `Fidelity()`
is `nominal`, today's simulator bit for bit: the env then consumes the same random numbers and does
the same arithmetic (tested), because every perturbation is skipped, not applied at zero.

The perturbations are drawn by `Perturbations`, from generators of their own (one per process:
wind, odometry, autopilot, tag pose, dropout), seeded by the episode set's seed (for the tests: the
scenario's test seed), so the camera's stream and thus the nominal noise stay what they are, every
agent meets the same wind, bias and misses, and two rungs that share a process share its draws.
Pure functions hold the formulas (latency split, OU gust step, pose solve, dropout law).

The perturbed world lives here, in one object: `PerturbedWorld` composes the perturbations with the
airframe (quad_dynamics) and the camera (tag_camera) into one control step's flight, camera frame
and odometry; `NominalWorld` is the idealised simulator's, with the same three calls.  `world`
builds the one of an episode batch at each TrackingEnv reset (uavtrack.py), and the env delegates
to it, so its step reads as the paper's.  Vectorised over a leading episode axis N.
"""
from __future__ import annotations

import dataclasses
from collections import deque
from dataclasses import dataclass

import numpy as np

import quad_dynamics as qd
from quad_dynamics import QuadConfig, rotation_matrix
from tag_camera import CameraConfig, TagDetector, tag_corner_pixels, tag_visible

STREAMS = ("wind", "odometry", "autopilot", "tag_pose", "dropout", "rung", "camera")   # one generator each
FIDELITY_STREAM = 17                       # seed word that keeps these generators apart from the env's


@dataclass(frozen=True)
class Fidelity:
    """The world's perturbations; every default is today's simulator (no perturbation)."""
    # R1 perception.  PX4's EKF2_EV_DELAY (vision-to-IMU delay) defaults to 175 ms (ekf2_params);
    # AprilTag detection runs at 2-15 Hz on small onboard computers, 10 Hz here.
    latency_s: float = 0.0                 # camera frame -> applied command; a multiple of the 0.01 s physics substep
    detection_rate_hz: float = 10.0        # camera frames per second; must divide the 10 Hz control rate
    blink_period_s: float = 0.0            # a camera that goes blind on a schedule (a blinking test, protocols.py):
    blink_off_s: float = 0.0               # no frame in the first blink_off_s of every blink_period_s; 0: never
    # R2 odometry: the UAV's own velocity the tracker predicts with (TrackingEnv._estimate).
    odometry_noise_mps: float = 0.0        # white noise std per axis (VIO/EKF velocity: 0.01-0.1 m/s; PX4 EKF2_EVV_NOISE 0.1)
    odometry_bias_walk_mps_sqrt_s: float = 0.0   # random-walk bias: its std grows as this * sqrt(t)
    # R3 wind, acting through the drag: a wind w adds (k_d/m) w to the acceleration.
    wind_mean_mps: float = 0.0             # horizontal mean wind (light air to light breeze: 0-1.5 m/s)
    wind_direction_rad: float | None = None   # None: uniform per episode; 0 = +x, pi/2 = +y (lateral)
    gust_sigma_mps: float = 0.0            # Ornstein-Uhlenbeck gusts: stationary std per horizontal axis
    gust_tau_s: float = 1.0                # their correlation time (a 0.3-1 s range)
    gust_vertical_ratio: float = 0.5       # MIL-F-8785C low altitude: sigma_w/sigma_u = (0.177 + 0.000823 h_ft)^0.4 = 0.5 at 1 m
    # R4 autopilot mismatch: the true airframe differs from the model the controllers were made on.
    tau_attitude_s: float | None = None    # roll/pitch lag (model 0.15 s; ArduCopter input TC 0.15 s, Crazyflie 0.12-0.2 s)
    tau_thrust_s: float | None = None      # collective-thrust lag (model 0.05 s)
    hover_thrust_error: float = 0.0        # true thrust / commanded - 1, sign drawn per episode (battery sag, mass: +-5-10 %)
    # R5 tag pose: the pose solved from noisy corner pixels, so the depth error grows as range^2.
    corner_noise_px: float = 0.0           # std of each corner coordinate (AprilTag corners: 0.3-1 px)
    camera_misalignment_rad: float = 0.0   # fixed camera-IMU misalignment, random axis per episode (~1 deg)
    # R6 dropout from the flight: a miss probability on top of the Gilbert-Elliott bursts (tag_camera).
    flight_dropout: bool = False           # miss = 1 - (1 - p_blur)(1 - p_angle)(1 - p_range), each a linear ramp
    exposure_s: float = 0.01               # decision: indoor exposure; blur = focal * body rate * exposure (px)
    blur_ok_px: float = 1.0                # decision: tag36h11 is 8 cells across, 5 px a cell at 1.5 m: blur
    blur_fail_px: float = 5.0              # of one cell (5 px) kills the decoding, below 1 px none
    view_angle_ok_rad: float = float(np.deg2rad(40.0))    # decision: AprilTag detects well to ~40 deg off-axis ...
    view_angle_fail_rad: float = float(np.deg2rad(75.0))  # ... and hardly beyond ~75 deg (Olson 2011, Fig. 8)
    range_ok_m: float = 1.5                # decision: the tag is 41 px at 1.5 m (the x distance kept) ...
    range_fail_m: float = 6.0              # ... and 10 px (CameraConfig.min_tag_px) at 6 m
    # R5 and R6 calibrated: the laws fitted to a real AprilTag 3 detector on rendered frames
    # (experiments/detector_grid.py, results/realparts/detector_fit.json; decision 31).  R5: the solved
    # pose's error std in the camera frame, a + b r + c r^2 (m, r the range), lateral (and vertical) and
    # along the optical axis apart, replacing the camera model's 2 mm + 2 mm/m; R6: the miss law in the
    # apparent size of a tag cell (f L / 8 / r x cos view angle, px) and the blur in tag cells.
    pose_noise_calibrated: bool = False    # R5 by the detector's law (corner_noise_px is then unused)
    dropout_calibrated: bool = False       # R6 (with flight_dropout) by the detector's law, not the three ramps
    pose_std_lateral_abc: tuple = (3.42e-4, -1.33e-4, 7.87e-5)    # 0.3 / 0.7 / 1.6 mm at 1.5 / 3 / 5 m
    pose_std_depth_abc: tuple = (2.06e-4, -7.09e-4, 1.76e-3)      # 3.1 / 14.0 / 40.8 mm at 1.5 / 3 / 5 m
    cell_ok_px: float = 1.78               # apparent cell above this: detected; below cell_fail_px: missed
    cell_fail_px: float = 0.97
    blur_ok_cells: float = 1.50            # blur (focal x body rate x exposure) over the apparent cell
    blur_fail_cells: float = 2.31
    # A real detector in the loop (experiments.detector's rung "detector_apriltag"): a callable
    # (drone_pos, roll, pitch, yaw, tag_center, body_rates (N, 3), vel (N, 3), noise_seeds (N, 3), CameraConfig) ->
    # (meas (N, 3), detected (N,)) in TagDetector.measure's frame, which replaces the camera model's
    # geometric detection and noise; the Gilbert-Elliott misses still apply.  None: the model.
    real_detector: object = None

    @property
    def nominal(self) -> bool:
        return self == NOMINAL

    def plant(self, quad_cfg: QuadConfig) -> QuadConfig:
        """The true airframe's configuration (R4's lags), from the model's."""
        changes = {k: v for k, v in (("tau_attitude_s", self.tau_attitude_s), ("tau_thrust_s", self.tau_thrust_s))
                   if v is not None}
        return dataclasses.replace(quad_cfg, **changes) if changes else quad_cfg


NOMINAL = Fidelity()


@dataclass(frozen=True)
class Randomised:
    """Domain randomisation: at each reset one of `rungs` (names of RUNGS) is drawn for the whole batch
    (one episode when training, N = 1); the perturbations of that rung are then drawn as usual."""
    rungs: tuple

    def draw(self, rng: np.random.Generator) -> Fidelity:
        return RUNGS[self.rungs[int(rng.integers(len(self.rungs)))]]


MIDDLE = dict(latency_s=0.1, odometry_noise_mps=0.05, odometry_bias_walk_mps_sqrt_s=0.01, wind_mean_mps=0.75,
              gust_sigma_mps=1.0, gust_tau_s=0.5, tau_attitude_s=0.2, tau_thrust_s=0.08, hover_thrust_error=0.05,
              corner_noise_px=0.5, camera_misalignment_rad=float(np.deg2rad(1.0)), flight_dropout=True)

RUNGS = {
    "nominal": NOMINAL,
    # R1 perception latency and rate
    "latency_50ms": Fidelity(latency_s=0.05),
    "latency_100ms": Fidelity(latency_s=0.1),
    "latency_150ms": Fidelity(latency_s=0.15),
    "rate_5hz": Fidelity(detection_rate_hz=5.0),
    "rate_2hz": Fidelity(detection_rate_hz=2.0),
    # R2 odometry
    "odometry_0.01": Fidelity(odometry_noise_mps=0.01, odometry_bias_walk_mps_sqrt_s=0.002),
    "odometry_0.05": Fidelity(odometry_noise_mps=0.05, odometry_bias_walk_mps_sqrt_s=0.01),
    "odometry_0.1": Fidelity(odometry_noise_mps=0.1, odometry_bias_walk_mps_sqrt_s=0.02),
    # R3 wind: mean plus gusts
    "wind_0.5": Fidelity(wind_mean_mps=0.0, gust_sigma_mps=0.5, gust_tau_s=1.0),
    "wind_1.0": Fidelity(wind_mean_mps=0.75, gust_sigma_mps=1.0, gust_tau_s=0.5),
    "wind_1.5": Fidelity(wind_mean_mps=1.5, gust_sigma_mps=1.5, gust_tau_s=0.3),
    # R4 autopilot mismatch
    "autopilot_0.1": Fidelity(tau_attitude_s=0.1, tau_thrust_s=0.03, hover_thrust_error=0.05),
    "autopilot_0.2": Fidelity(tau_attitude_s=0.2, tau_thrust_s=0.08, hover_thrust_error=0.05),
    "autopilot_0.3": Fidelity(tau_attitude_s=0.3, tau_thrust_s=0.1, hover_thrust_error=0.1),
    # R5 tag pose
    "tag_pose_0.3": Fidelity(corner_noise_px=0.3, camera_misalignment_rad=float(np.deg2rad(0.5))),
    "tag_pose_0.5": Fidelity(corner_noise_px=0.5, camera_misalignment_rad=float(np.deg2rad(1.0))),
    "tag_pose_1.0": Fidelity(corner_noise_px=1.0, camera_misalignment_rad=float(np.deg2rad(2.0))),
    # R6 dropout from the flight
    "dropout_flight": Fidelity(flight_dropout=True),
    "dropout_flight_slow": Fidelity(flight_dropout=True, exposure_s=0.02),
    # all at once: the middle level of each
    "realistic": Fidelity(**MIDDLE),
    # R4 at the stock autopilot's measured attitude lag alone (PyFlyt QuadX's angle loop: 0.499 s,
    # results/realparts/engine_lags.json; its motors are faster than the model's thrust lag, its hover exact)
    "autopilot_0.5": Fidelity(tau_attitude_s=0.5),
    # R5, R6 and all at once with the laws calibrated on the real detector (decision 31)
    "tag_pose_calibrated": Fidelity(pose_noise_calibrated=True, camera_misalignment_rad=float(np.deg2rad(1.0))),
    "dropout_calibrated": Fidelity(flight_dropout=True, dropout_calibrated=True),
    "dropout_calibrated_slow": Fidelity(flight_dropout=True, dropout_calibrated=True, exposure_s=0.02),
    "realistic_calibrated": Fidelity(**{**MIDDLE, "corner_noise_px": 0.0}, pose_noise_calibrated=True,
                                     dropout_calibrated=True),
}
LADDER = {                                 # the rungs of each perturbation, in order of level (for figures)
    "latency": ("nominal", "latency_50ms", "latency_100ms", "latency_150ms"),
    "rate": ("nominal", "rate_5hz", "rate_2hz"),
    "odometry": ("nominal", "odometry_0.01", "odometry_0.05", "odometry_0.1"),
    "wind": ("nominal", "wind_0.5", "wind_1.0", "wind_1.5"),
    "autopilot": ("nominal", "autopilot_0.1", "autopilot_0.2", "autopilot_0.3", "autopilot_0.5"),
    "tag_pose": ("nominal", "tag_pose_0.3", "tag_pose_0.5", "tag_pose_1.0"),
    "dropout": ("nominal", "dropout_flight", "dropout_flight_slow"),
}
# "randomised": a rung per episode, drawn from the rungs before realistic (the committed arm's 20; later rungs join no draw)
RANDOMISED = Randomised(tuple(RUNGS)[:list(RUNGS).index("realistic")])


def resolve(fidelity) -> Fidelity | Randomised:
    """A Fidelity, a Randomised, or a rung name (RUNGS, or "randomised"); a bad name raises ValueError."""
    if isinstance(fidelity, (Fidelity, Randomised)):
        return fidelity
    if isinstance(fidelity, str):
        if fidelity == "randomised":
            return RANDOMISED
        if fidelity in RUNGS:
            return RUNGS[fidelity]
    raise ValueError(f"unknown fidelity {fidelity!r}: use a fidelity.Fidelity or one of the rungs "
                     f"{', '.join([*RUNGS, 'randomised'])}")


# --------------------------------------------------------------------------- formulas

def latency_split(latency_s: float, dt_s: float, physics_dt_s: float) -> tuple[int, int]:
    """A delay d = q dt + r as (q control steps of queue, r in physics substeps): for the first r of
    each step the command of frame k - q - 1 still holds, then frame k - q's (R1)."""
    substeps = latency_s / physics_dt_s
    if latency_s < 0 or abs(substeps - round(substeps)) > 1e-6:
        raise ValueError(f"latency_s must be a non-negative multiple of the {physics_dt_s} s physics substep, "
                         f"got {latency_s}")
    per_step = int(round(dt_s / physics_dt_s))
    q, r = divmod(int(round(substeps)), per_step)
    return q, r


def frame_period_steps(detection_rate_hz: float, dt_s: float) -> int:
    """Control steps between camera frames: 10 Hz -> 1, 5 Hz -> 2, 2 Hz -> 5."""
    period = 1.0 / (detection_rate_hz * dt_s) if detection_rate_hz > 0 else 0.0
    if period < 1 - 1e-9 or abs(period - round(period)) > 1e-6:
        raise ValueError(f"detection_rate_hz must divide the {1 / dt_s:g} Hz control rate, got {detection_rate_hz}")
    return int(round(period))


def blind(step: int, blink_period_s: float, blink_off_s: float, dt_s: float) -> bool:
    """Whether a blinking camera sees nothing at control step `step` (the step whose frame is taken at
    t = step dt): blind in the first blink_off_s of every blink_period_s, both whole control steps."""
    if not blink_off_s:
        return False
    period, off = blink_period_s / dt_s, blink_off_s / dt_s
    if min(period, off) < 1 - 1e-9 or off > period + 1e-9 or max(abs(period - round(period)),
                                                                   abs(off - round(off))) > 1e-6:
        raise ValueError(f"a blinking camera needs 0 < blink_off_s <= blink_period_s, both multiples of the "
                         f"{dt_s} s control step; got blink_off_s={blink_off_s}, blink_period_s={blink_period_s}")
    return step % int(round(period)) < int(round(off))


def ou_step(w: np.ndarray, sigma: np.ndarray, tau_s: float, dt_s: float, normal: np.ndarray) -> np.ndarray:
    """Exact Ornstein-Uhlenbeck step: w' = w e^{-dt/tau} + sigma sqrt(1 - e^{-2 dt/tau}) n, with `normal`
    n ~ N(0, 1) of w's shape, so w stays N(0, sigma^2) with autocorrelation e^{-|lag|/tau}."""
    phi = np.exp(-dt_s / tau_s)
    return w * phi + sigma * np.sqrt(1.0 - phi * phi) * normal


def pose_from_corners(pixels: np.ndarray, focal_px: float, cx_px: float, cy_px: float, tag_side_m: float):
    """Tag centre in the camera (body) frame (N, 3) from its corner pixels (N, 4, 2), for a near
    fronto-parallel tag: depth = f L / side_px, lateral = -(u_c - c_x) depth / f (tag_camera's
    pinhole: optical axis body +x, u to body -y, v to body -z)."""
    u, v = pixels[..., 0], pixels[..., 1]
    side_px = np.mean(np.hypot(u - np.roll(u, 1, axis=1), v - np.roll(v, 1, axis=1)), axis=1)
    depth = focal_px * tag_side_m / side_px
    return np.stack([depth, -(u.mean(axis=1) - cx_px) * depth / focal_px,
                     -(v.mean(axis=1) - cy_px) * depth / focal_px], axis=-1)


def ramp(x, ok, fail):
    """0 below `ok`, 1 above `fail`, linear in between."""
    return np.clip((np.asarray(x, float) - ok) / (fail - ok), 0.0, 1.0)


def apparent_cell_px(range_m, view_angle_rad, focal_px: float, tag_side_m: float):
    """The apparent size of one of the tag's 8 x 8 cells along its foreshortened side, px:
    f L / 8 / r x cos(view angle)."""
    return focal_px * tag_side_m / 8.0 / np.asarray(range_m) * np.cos(view_angle_rad)


def flight_miss_probability(body_rate_radps, view_angle_rad, range_m, fid: Fidelity, focal_px: float,
                            tag_side_m: float = CameraConfig.tag_side_m):
    """R6: the probability that a frame is missed because of the flight: motion blur (focal x body rate
    x exposure, px), the view angle off the tag's normal and the range, each a linear ramp.  Calibrated
    (fid.dropout_calibrated): two ramps fitted to the real detector, one in the apparent cell
    (apparent_cell_px: range and view angle in one variable), one in the blur over the cell head-on.
    Both laws take the blur of the body rates only; the UAV's translation during the exposure, which
    the fit's motion sweep includes, adds f v T / r (0.5 px at the test's 0.2 m/s and 1.5 m)."""
    blur_px = focal_px * np.asarray(body_rate_radps) * fid.exposure_s
    if fid.dropout_calibrated:
        cell_head_on = apparent_cell_px(range_m, 0.0, focal_px, tag_side_m)
        keep = ((1 - ramp(blur_px / cell_head_on, fid.blur_ok_cells, fid.blur_fail_cells))
                * (1 - ramp(apparent_cell_px(range_m, view_angle_rad, focal_px, tag_side_m),
                            fid.cell_ok_px, fid.cell_fail_px)))
        return 1.0 - keep
    keep = ((1 - ramp(blur_px, fid.blur_ok_px, fid.blur_fail_px))
            * (1 - ramp(view_angle_rad, fid.view_angle_ok_rad, fid.view_angle_fail_rad))
            * (1 - ramp(range_m, fid.range_ok_m, fid.range_fail_m)))
    return 1.0 - keep


# --------------------------------------------------------------------------- the processes of N episodes

def generators(seed_words: tuple) -> dict:
    """One generator per process (STREAMS), seeded by `seed_words` and kept apart from the env's stream."""
    return {s: np.random.default_rng([*seed_words, FIDELITY_STREAM, i]) for i, s in enumerate(STREAMS)}


class Perturbations:
    """The perturbation processes of N episodes under one Fidelity, drawn from `rngs` (`generators`).

    `keys` (N,) ints: episodes with the same key meet the same perturbations (the gain searches fly
    every gain on the same draws); default each episode its own.  Per-episode draws are made once;
    per-step draws every control step, always the same count, so every agent meets the same ones."""

    def __init__(self, fid: Fidelity, n: int, rngs: dict, dt_s: float, keys=None):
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
            self.gust = ou_step(self.gust, self.gust_sigma, f.gust_tau_s, dt, self._normal("wind", 3))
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
        return step % frame_period_steps(self.fid.detection_rate_hz, self.dt_s) == 0 and not blind(
            step, self.fid.blink_period_s, self.fid.blink_off_s, self.dt_s)

    def flight_miss(self, body_rate_radps, view_angle_rad, range_m, focal_px: float,
                    tag_side_m: float = CameraConfig.tag_side_m) -> np.ndarray:
        """R6: which frames the flight makes miss, (N,) bool."""
        u = self.rng["dropout"].random(self.m)[self.keys]
        return u < flight_miss_probability(body_rate_radps, view_angle_rad, range_m, self.fid, focal_px, tag_side_m)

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


def tag_pose_error(pixels, noise_px, R_believed, R_camera, rel_world, focal_px, cx_px, cy_px, tag_side_m):
    """R5: the error of the solved tag position, world frame (N, 3).  The camera (attitude R_camera,
    misaligned from the autopilot's R_believed) sees the corners at `pixels` (N, 4, 2) plus `noise_px`;
    the pose solved from them is propagated as solve(noisy) - solve(true) (the solver's own
    approximation cancels), and rotated to the world with the attitude the estimator believes."""
    c_cam = np.einsum("nji,nj->ni", R_camera, rel_world)                     # R_camera^T rel: the true pose
    solve = lambda px: pose_from_corners(px, focal_px, cx_px, cy_px, tag_side_m)
    c_hat = c_cam + solve(pixels + noise_px) - solve(pixels)
    return np.einsum("nij,nj->ni", R_believed, c_hat) - rel_world


def pose_std(range_m, abc: tuple):
    """The calibrated R5 law: the solved pose's error std a + b r + c r^2 (m) at range r (m)."""
    a, b, c = abc
    r = np.asarray(range_m, float)
    return a + b * r + c * r * r


def calibrated_pose_error(normal, range_m, fid: Fidelity, R_believed, R_camera, rel_world):
    """R5 calibrated: the solved tag position's error, world frame (N, 3).  In the misaligned camera's
    frame (body axes: x along the optical axis) the solved centre is the true one plus pose_std's
    depth std along x and lateral std along y and z times `normal` (N, 3) ~ N(0, 1); it is rotated
    to the world with the attitude the estimator believes (as tag_pose_error)."""
    c_cam = np.einsum("nji,nj->ni", R_camera, rel_world)
    std = np.stack([pose_std(range_m, fid.pose_std_depth_abc)] + [pose_std(range_m, fid.pose_std_lateral_abc)] * 2, -1)
    return np.einsum("nij,nj->ni", R_believed, c_cam + std * normal) - rel_world


def to_heading(v_world, yaw):
    """World-frame vectors (N, 3) in the level heading frame (rotated by -yaw about z)."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.stack([cy * v_world[:, 0] + sy * v_world[:, 1], -sy * v_world[:, 0] + cy * v_world[:, 1],
                     v_world[:, 2]], -1)


def camera_attitude(roll, pitch, yaw, misalignment):
    """The misaligned camera's Euler angles and rotation matrix (N, 3, 3)."""
    r, p, y = roll + misalignment[:, 0], pitch + misalignment[:, 1], yaw + misalignment[:, 2]
    return (r, p, y), rotation_matrix(r, p, y)


# --------------------------------------------------------------------------- the world of one rung

def world(spec: Fidelity | Randomised, n: int, rngs: dict | None, dt_s: float, quad_cfg: QuadConfig, keys=None,
          airframe=None):
    """The world N episodes fly in under `spec` (for a Randomised, its rung drawn from rngs["rung"]):
    NominalWorld when the rung is nominal (nothing is drawn), else PerturbedWorld.  `airframe`: the
    flight's step, quad_dynamics.step's signature (default quad_dynamics.step; a rigid-body engine's,
    experiments.engine.Engine.step, flies the episodes in it)."""
    fid = spec.draw(rngs["rung"]) if isinstance(spec, Randomised) else spec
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
    """The world of one rung (a non-nominal Fidelity) for N episodes, NominalWorld's three calls:
    the true airframe flies the delayed command in the wind, the camera's frames come at the
    detection rate and miss with the flight, its pose is solved from noisy corners, odometry is
    noisy and biased.  The processes are drawn by `Perturbations` from `rngs` (`generators`)."""

    def __init__(self, fid: Fidelity, n: int, rngs: dict, dt_s: float, quad_cfg: QuadConfig, keys=None,
                 airframe=None):
        self.fid, self.n, self.dt_s = fid, n, dt_s
        self.airframe = qd.step if airframe is None else airframe
        pose = {"corner_noise_px": fid.corner_noise_px, "camera_misalignment_rad": fid.camera_misalignment_rad,
                "pose_noise_calibrated": fid.pose_noise_calibrated}
        pose["flight_dropout"] = fid.flight_dropout               # a real detector misses by itself (R6's law stacked)
        clash = {k: v for k, v in pose.items() if v} if fid.real_detector is not None else \
            {"corner_noise_px": fid.corner_noise_px} if fid.pose_noise_calibrated and fid.corner_noise_px else {}
        if clash:
            raise ValueError(f"{'a real detector' if fid.real_detector is not None else 'the calibrated pose noise'} "
                             f"replaces R5's pose model (a real detector R6's misses too): set {', '.join(f'{k}={v!r}' for k, v in clash.items())} "
                             "to its default")
        if fid.dropout_calibrated and not fid.flight_dropout:
            raise ValueError("dropout_calibrated sets R6's law: it needs flight_dropout=True")
        self.perturb = Perturbations(fid, n, rngs, dt_s, keys)
        self.plant_cfg = fid.plant(quad_cfg)                          # R4: the true airframe
        frame_period_steps(fid.detection_rate_hz, dt_s)               # raises on a rate that does not divide
        lag_steps, self.latency_substeps = latency_split(fid.latency_s, dt_s, quad_cfg.physics_dt_s)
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
            (r, pt, y), R_camera = camera_attitude(q.roll, q.pitch, q.yaw, p.misalignment)
            err = calibrated_pose_error(p.pose_normal(), np.sqrt(np.sum(rel * rel, axis=1)), fid,
                                        rotation_matrix(q.roll, q.pitch, q.yaw), R_camera, rel)
            solved = (to_heading(rel + err, q.yaw), tag_visible(q.pos, q.roll, q.pitch, q.yaw, tag, cam))
            return camera.measure(q.pos, q.roll, q.pitch, q.yaw, tag, blocked, None, solved)
        pose_error = None
        if fid.corner_noise_px or fid.camera_misalignment_rad:
            (r, pt, y), R_camera = camera_attitude(q.roll, q.pitch, q.yaw, p.misalignment)
            pixels, _ = tag_corner_pixels(q.pos, r, pt, y, tag, cam)
            err = tag_pose_error(pixels, p.corner_noise(), rotation_matrix(q.roll, q.pitch, q.yaw), R_camera,
                                 rel, cam.focal_px, 0.5 * cam.image_w_px, 0.5 * cam.image_h_px, cam.tag_side_m)
            cy, sy = np.cos(q.yaw), np.sin(q.yaw)                  # world -> heading frame
            pose_error = np.stack([cy * err[:, 0] + sy * err[:, 1], -sy * err[:, 0] + cy * err[:, 1], err[:, 2]], -1)
        return camera.measure(q.pos, q.roll, q.pitch, q.yaw, tag, blocked, pose_error)

    def odometry(self, v_true: np.ndarray) -> np.ndarray:
        """The UAV's velocity in the heading frame as its odometry reports it (R2), (N, 3)."""
        return self.perturb.odometry(v_true)
