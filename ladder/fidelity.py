"""Fidelity: how the world departs from the idealised simulator (the fidelity ladder), as configuration.

Today's simulator has no delay between the camera frame and the command, exact UAV velocity as
odometry, no wind, an autopilot that is exactly the model, a tag pose with small Gaussian noise and
dropout independent of the flight.  `Fidelity` holds one config a family of departures (Perception:
latency and rate; Odometry; Wind; Autopilot; TagPose; Dropout), each in SI units with its sources;
`RUNGS` are the named levels of the ladder (one family at rising levels; `realistic`, the middle of
each at once; the tag pose and the dropout also by the laws calibrated on a real detector, decision
31).  `Fidelity()` is `nominal`, today's simulator bit for bit: the env then consumes the same random
numbers and does the same arithmetic (tested), because every perturbation is skipped, not applied at zero.

Pure functions hold the formulas (latency split, OU gust step, pose solve, dropout laws, pose
errors), and `generators` the perturbations' own random streams (one per process, kept apart from
the env's).  worlds.py draws the processes and flies an episode batch in a rung; a real detector and a
rigid-body engine enter there, as worlds (ladder/__init__.py names them).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from quad_dynamics import QuadConfig, rotation_matrix
from tag_camera import CameraConfig

STREAMS = ("wind", "odometry", "autopilot", "tag_pose", "dropout", "rung", "camera")   # one generator each
FIDELITY_STREAM = 17                       # seed word that keeps these generators apart from the env's


@dataclass(frozen=True)
class Perception:
    """Latency and rate of perception.  PX4's EKF2_EV_DELAY (vision-to-IMU delay) defaults to 175 ms
    (ekf2_params); AprilTag detection runs at 2-15 Hz on small onboard computers, 10 Hz here."""
    latency_s: float = 0.0                 # camera frame -> applied command; a multiple of the 0.01 s physics substep
    detection_rate_hz: float = 10.0        # camera frames per second; must divide the 10 Hz control rate
    blink_period_s: float = 0.0            # a camera that goes blind on a schedule (a blinking test, protocols.py):
    blink_off_s: float = 0.0               # no frame in the first blink_off_s of every blink_period_s; 0: never


@dataclass(frozen=True)
class Odometry:
    """The UAV's own velocity the tracker predicts with (TrackingEnv._estimate)."""
    noise_mps: float = 0.0                 # white noise std per axis (VIO/EKF velocity: 0.01-0.1 m/s; PX4 EKF2_EVV_NOISE 0.1)
    bias_walk_mps_sqrt_s: float = 0.0      # random-walk bias: its std grows as this * sqrt(t)


@dataclass(frozen=True)
class Wind:
    """Wind, acting through the drag: a wind w adds (k_d/m) w to the acceleration."""
    mean_mps: float = 0.0                  # horizontal mean wind (light air to light breeze: 0-1.5 m/s)
    direction_rad: float | None = None     # None: uniform per episode; 0 = +x, pi/2 = +y (lateral)
    gust_sigma_mps: float = 0.0            # Ornstein-Uhlenbeck gusts: stationary std per horizontal axis
    gust_tau_s: float = 1.0                # their correlation time (a 0.3-1 s range)
    gust_vertical_ratio: float = 0.5       # MIL-F-8785C low altitude: sigma_w/sigma_u = (0.177 + 0.000823 h_ft)^0.4 = 0.5 at 1 m


@dataclass(frozen=True)
class Autopilot:
    """Autopilot mismatch: the true airframe differs from the model the controllers were made on."""
    tau_attitude_s: float | None = None    # roll/pitch lag (model 0.15 s; ArduCopter input TC 0.15 s, Crazyflie 0.12-0.2 s)
    tau_thrust_s: float | None = None      # collective-thrust lag (model 0.05 s)
    hover_thrust_error: float = 0.0        # true thrust / commanded - 1, sign drawn per episode (battery sag, mass: +-5-10 %)

    def plant(self, quad_cfg: QuadConfig) -> QuadConfig:
        """The true airframe's configuration (the autopilot's lags), from the model's."""
        changes = {k: v for k, v in (("tau_attitude_s", self.tau_attitude_s), ("tau_thrust_s", self.tau_thrust_s))
                   if v is not None}
        return dataclasses.replace(quad_cfg, **changes) if changes else quad_cfg


@dataclass(frozen=True)
class TagPose:
    """The tag pose solved from noisy corner pixels, so the depth error grows as range^2; or, calibrated,
    the law fitted to a real AprilTag 3 detector on rendered frames (experiments/detector_grid.py,
    results/realparts/detector_fit.json; decision 31): the solved pose's error std in the camera frame,
    a + b r + c r^2 (m, r the range), lateral (and vertical) and along the optical axis apart, in place
    of the camera model's 2 mm + 2 mm/m."""
    corner_noise_px: float = 0.0           # std of each corner coordinate (AprilTag corners: 0.3-1 px)
    misalignment_rad: float = 0.0          # fixed camera-IMU misalignment, random axis per episode (~1 deg)
    calibrated: bool = False               # the pose by the detector's law (corner_noise_px is then unused)
    std_lateral_abc: tuple = (3.42e-4, -1.33e-4, 7.87e-5)    # 0.3 / 0.7 / 1.6 mm at 1.5 / 3 / 5 m
    std_depth_abc: tuple = (2.06e-4, -7.09e-4, 1.76e-3)      # 3.1 / 14.0 / 40.8 mm at 1.5 / 3 / 5 m

    def __post_init__(self):
        if self.calibrated and self.corner_noise_px:       # a model the calibrated law would ignore
            raise ValueError(f"the calibrated pose noise replaces the tag pose model's corner noise: set "
                             f"corner_noise_px={self.corner_noise_px!r} to its default")


@dataclass(frozen=True)
class Dropout:
    """Dropout from the flight: a miss probability on top of the Gilbert-Elliott bursts (tag_camera),
    1 - (1 - p_blur)(1 - p_angle)(1 - p_range), each a linear ramp; or, calibrated (decision 31), the
    detector's law in the apparent size of a tag cell (f L / 8 / r x cos view angle, px) and the blur
    in tag cells."""
    flight: bool = False                   # misses from the flight at all
    exposure_s: float = 0.01               # decision: indoor exposure; blur = focal * body rate * exposure (px)
    blur_ok_px: float = 1.0                # decision: tag36h11 is 8 cells across, 5 px a cell at 1.5 m: blur
    blur_fail_px: float = 5.0              # of one cell (5 px) kills the decoding, below 1 px none
    view_angle_ok_rad: float = float(np.deg2rad(40.0))    # decision: AprilTag detects well to ~40 deg off-axis ...
    view_angle_fail_rad: float = float(np.deg2rad(75.0))  # ... and hardly beyond ~75 deg (Olson 2011, Fig. 8)
    range_ok_m: float = 1.5                # decision: the tag is 41 px at 1.5 m (the x distance kept) ...
    range_fail_m: float = 6.0              # ... and 10 px (CameraConfig.min_tag_px) at 6 m
    calibrated: bool = False               # the miss law by the detector's, not the three ramps
    cell_ok_px: float = 1.78               # apparent cell above this: detected; below cell_fail_px: missed
    cell_fail_px: float = 0.97
    blur_ok_cells: float = 1.50            # blur (focal x body rate x exposure) over the apparent cell
    blur_fail_cells: float = 2.31

    def __post_init__(self):
        if self.calibrated and not self.flight:
            raise ValueError("a calibrated dropout law sets the flight dropout's law: it needs flight=True")


@dataclass(frozen=True)
class Fidelity:
    """The world's perturbations, one config a family; every default is today's simulator (no perturbation)."""
    perception: Perception = Perception()
    odometry: Odometry = Odometry()
    wind: Wind = Wind()
    autopilot: Autopilot = Autopilot()
    tag_pose: TagPose = TagPose()
    dropout: Dropout = Dropout()

    @property
    def nominal(self) -> bool:
        return self == NOMINAL


NOMINAL = Fidelity()


@dataclass(frozen=True)
class Randomised:
    """Domain randomisation: at each reset one of `rungs` (names of RUNGS) is drawn for the whole batch
    (one episode when training, N = 1); the perturbations of that rung are then drawn as usual."""
    rungs: tuple
    validation: str = "realistic"          # the rung agent selection validates in (a rung drawn once would
                                           # select for that one rung)

    def draw(self, rng: np.random.Generator) -> Fidelity:
        return RUNGS[self.rungs[int(rng.integers(len(self.rungs)))]]

    def candidates(self) -> tuple:
        """Every Fidelity a draw can give."""
        return tuple(RUNGS[r] for r in self.rungs)


DEG = float(np.deg2rad(1.0))
REALISTIC = Fidelity(Perception(latency_s=0.1), Odometry(noise_mps=0.05, bias_walk_mps_sqrt_s=0.01),
                     Wind(mean_mps=0.75, gust_sigma_mps=1.0, gust_tau_s=0.5),
                     Autopilot(tau_attitude_s=0.2, tau_thrust_s=0.08, hover_thrust_error=0.05),
                     TagPose(corner_noise_px=0.5, misalignment_rad=DEG), Dropout(flight=True))   # the middle of each

RUNGS = {
    "nominal": NOMINAL,
    # latency and rate of perception
    "latency_50ms": Fidelity(perception=Perception(latency_s=0.05)),
    "latency_100ms": Fidelity(perception=Perception(latency_s=0.1)),
    "latency_150ms": Fidelity(perception=Perception(latency_s=0.15)),
    "rate_5hz": Fidelity(perception=Perception(detection_rate_hz=5.0)),
    "rate_2hz": Fidelity(perception=Perception(detection_rate_hz=2.0)),
    # odometry
    "odometry_0.01": Fidelity(odometry=Odometry(noise_mps=0.01, bias_walk_mps_sqrt_s=0.002)),
    "odometry_0.05": Fidelity(odometry=Odometry(noise_mps=0.05, bias_walk_mps_sqrt_s=0.01)),
    "odometry_0.1": Fidelity(odometry=Odometry(noise_mps=0.1, bias_walk_mps_sqrt_s=0.02)),
    # wind: mean plus gusts
    "wind_0.5": Fidelity(wind=Wind(mean_mps=0.0, gust_sigma_mps=0.5, gust_tau_s=1.0)),
    "wind_1.0": Fidelity(wind=Wind(mean_mps=0.75, gust_sigma_mps=1.0, gust_tau_s=0.5)),
    "wind_1.5": Fidelity(wind=Wind(mean_mps=1.5, gust_sigma_mps=1.5, gust_tau_s=0.3)),
    # autopilot mismatch
    "autopilot_0.1": Fidelity(autopilot=Autopilot(tau_attitude_s=0.1, tau_thrust_s=0.03, hover_thrust_error=0.05)),
    "autopilot_0.2": Fidelity(autopilot=Autopilot(tau_attitude_s=0.2, tau_thrust_s=0.08, hover_thrust_error=0.05)),
    "autopilot_0.3": Fidelity(autopilot=Autopilot(tau_attitude_s=0.3, tau_thrust_s=0.1, hover_thrust_error=0.1)),
    # tag pose
    "tag_pose_0.3": Fidelity(tag_pose=TagPose(corner_noise_px=0.3, misalignment_rad=0.5 * DEG)),
    "tag_pose_0.5": Fidelity(tag_pose=TagPose(corner_noise_px=0.5, misalignment_rad=DEG)),
    "tag_pose_1.0": Fidelity(tag_pose=TagPose(corner_noise_px=1.0, misalignment_rad=2 * DEG)),
    # dropout from the flight
    "dropout_flight": Fidelity(dropout=Dropout(flight=True)),
    "dropout_flight_slow": Fidelity(dropout=Dropout(flight=True, exposure_s=0.02)),
    # all at once: the middle level of each
    "realistic": REALISTIC,
    # the autopilot at PyFlyt QuadX's stock attitude lag alone (its angle loop's gain, 2 1/s: 0.499 s,
    # results/realparts/engine_lags.json; its motors are faster than the model's thrust lag, its hover exact)
    "autopilot_0.5": Fidelity(autopilot=Autopilot(tau_attitude_s=0.5)),
    # tag pose, dropout and all at once with the laws calibrated on the real detector (decision 31)
    "tag_pose_calibrated": Fidelity(tag_pose=TagPose(calibrated=True, misalignment_rad=DEG)),
    "dropout_calibrated": Fidelity(dropout=Dropout(flight=True, calibrated=True)),
    "dropout_calibrated_slow": Fidelity(dropout=Dropout(flight=True, calibrated=True, exposure_s=0.02)),
    "realistic_calibrated": dataclasses.replace(REALISTIC, tag_pose=TagPose(misalignment_rad=DEG, calibrated=True),
                                                dropout=Dropout(flight=True, calibrated=True)),
    # just outside the training range of ranges.RANGES["ranges"] (attitude lag 0.15-0.5 s, latency 0-150 ms):
    # where each controller fails beyond the range it was made for
    "autopilot_0.6": Fidelity(autopilot=Autopilot(tau_attitude_s=0.6)),
    "latency_200ms": Fidelity(perception=Perception(latency_s=0.2)),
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
# the rungs of the fidelity study (experiments/fidelity.py); the two beyond the range study's range are not its
STUDY_RUNGS = tuple(RUNGS)[:list(RUNGS).index("autopilot_0.6")]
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
    each step the command of frame k - q - 1 still holds, then frame k - q's (latency)."""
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


def flight_miss_probability(body_rate_radps, view_angle_rad, range_m, d: Dropout, focal_px: float,
                            tag_side_m: float = CameraConfig.tag_side_m):
    """Dropout: the probability that a frame is missed because of the flight: motion blur (focal x body rate
    x exposure, px), the view angle off the tag's normal and the range, each a linear ramp.  Calibrated
    (d.calibrated): two ramps fitted to the real detector, one in the apparent cell
    (apparent_cell_px: range and view angle in one variable), one in the blur over the cell head-on.
    Both laws take the blur of the body rates only; the UAV's translation during the exposure, which
    the fit's motion sweep includes, adds f v T / r (0.5 px at the test's 0.2 m/s and 1.5 m)."""
    blur_px = focal_px * np.asarray(body_rate_radps) * d.exposure_s
    if d.calibrated:
        cell_head_on = apparent_cell_px(range_m, 0.0, focal_px, tag_side_m)
        keep = ((1 - ramp(blur_px / cell_head_on, d.blur_ok_cells, d.blur_fail_cells))
                * (1 - ramp(apparent_cell_px(range_m, view_angle_rad, focal_px, tag_side_m),
                            d.cell_ok_px, d.cell_fail_px)))
        return 1.0 - keep
    keep = ((1 - ramp(blur_px, d.blur_ok_px, d.blur_fail_px))
            * (1 - ramp(view_angle_rad, d.view_angle_ok_rad, d.view_angle_fail_rad))
            * (1 - ramp(range_m, d.range_ok_m, d.range_fail_m)))
    return 1.0 - keep


# --------------------------------------------------------------------------- the processes of N episodes

def generators(seed_words: tuple) -> dict:
    """One generator per process (STREAMS), seeded by `seed_words` and kept apart from the env's stream."""
    return {s: np.random.default_rng([*seed_words, FIDELITY_STREAM, i]) for i, s in enumerate(STREAMS)}


def tag_pose_error(pixels, noise_px, R_believed, R_camera, rel_world, focal_px, cx_px, cy_px, tag_side_m):
    """Tag pose: the error of the solved tag position, world frame (N, 3).  The camera (attitude R_camera,
    misaligned from the autopilot's R_believed) sees the corners at `pixels` (N, 4, 2) plus `noise_px`;
    the pose solved from them is propagated as solve(noisy) - solve(true) (the solver's own
    approximation cancels), and rotated to the world with the attitude the estimator believes."""
    c_cam = np.einsum("nji,nj->ni", R_camera, rel_world)                     # R_camera^T rel: the true pose
    solve = lambda px: pose_from_corners(px, focal_px, cx_px, cy_px, tag_side_m)
    c_hat = c_cam + solve(pixels + noise_px) - solve(pixels)
    return np.einsum("nij,nj->ni", R_believed, c_hat) - rel_world


def pose_std(range_m, abc: tuple):
    """The calibrated tag pose law: the solved pose's error std a + b r + c r^2 (m) at range r (m)."""
    a, b, c = abc
    r = np.asarray(range_m, float)
    return a + b * r + c * r * r


def calibrated_pose_error(normal, range_m, pose: TagPose, R_believed, R_camera, rel_world):
    """Tag pose calibrated: the solved tag position's error, world frame (N, 3).  In the misaligned camera's
    frame (body axes: x along the optical axis) the solved centre is the true one plus pose_std's
    depth std along x and lateral std along y and z times `normal` (N, 3) ~ N(0, 1); it is rotated
    to the world with the attitude the estimator believes (as tag_pose_error)."""
    c_cam = np.einsum("nji,nj->ni", R_camera, rel_world)
    std = np.stack([pose_std(range_m, pose.std_depth_abc)] + [pose_std(range_m, pose.std_lateral_abc)] * 2, -1)
    return np.einsum("nij,nj->ni", R_believed, c_cam + std * normal) - rel_world


def camera_attitude(roll, pitch, yaw, misalignment):
    """The misaligned camera's Euler angles and rotation matrix (N, 3, 3)."""
    r, p, y = roll + misalignment[:, 0], pitch + misalignment[:, 1], yaw + misalignment[:, 2]
    return (r, p, y), rotation_matrix(r, p, y)
