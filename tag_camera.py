"""Pinhole camera on the airframe and AprilTag detection (replaces Gazebo's camera).

The camera looks along body +x and rotates with the airframe, so roll and pitch move the tag in
the image and can push it out of view.  A tag is detected when its four corners project inside the
image, within range and a few pixels wide; on top of that, detection fails in bursts (a two-state
Gilbert-Elliott chain): the "pulses" of sensor failure in the paper's Figs. 7, 12, 17.  The pose
estimate is rotated back to the level heading frame with the autopilot's known attitude, as an
on-board estimator would, with noise that grows with range.  Vectorised over a leading axis N.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from quad_dynamics import rotation_matrix, to_heading


@dataclass(frozen=True)
class CameraConfig:
    image_w_px: int = 640                  # decision 25: typical small-UAV camera
    image_h_px: int = 480                  # decision 25
    hfov_rad: float = np.deg2rad(80.0)     # decision 25: ~80 deg x 60 deg (square pixels -> vfov 64 deg)
    tag_side_m: float = 0.16               # decision 25: tag side within 0.15-0.2 m
    range_min_m: float = 0.3               # decision: closer than this the detector fails
    range_max_m: float = 6.0               # decision: beyond this the detector fails
    min_tag_px: float = 10.0               # decision: smallest detectable apparent side
    noise_base_m: float = 0.002            # decision: pose noise std at zero range
    noise_per_m: float = 0.002             # decision: pose noise std growth per metre of range
    dropout_rate: float = 0.10             # decision: long-run fraction of random misses
    dropout_mean_burst: float = 3.0        # decision: mean length of a miss burst, control steps

    @property
    def focal_px(self) -> float:
        return 0.5 * self.image_w_px / np.tan(0.5 * self.hfov_rad)

    @property
    def p_good_to_bad(self) -> float:
        """Gilbert-Elliott transition probabilities from the two configured statistics.

        Misses happen exactly in the Bad state, so a burst is one stay in Bad:
        mean burst = 1 / p_bg and the stationary miss rate = p_gb / (p_gb + p_bg).
        """
        return self.dropout_rate * self.p_bad_to_good / (1.0 - self.dropout_rate)

    @property
    def p_bad_to_good(self) -> float:
        return 1.0 / self.dropout_mean_burst


# Corner offsets of a tag facing -x (towards the UAV), in units of half its side: (4, 3).
_CORNERS = np.array([[0, 1, 1], [0, -1, 1], [0, -1, -1], [0, 1, -1]], dtype=float)
_PREVIOUS_CORNER = [3, 0, 1, 2]


def _pixels(points_body: np.ndarray, cfg: CameraConfig) -> tuple:
    """Pinhole model: optical axis = body +x; u grows to the right (body -y), v down (body -z),
    principal point at the image centre.  Returns (u, v), each of shape points_body.shape[:-1]."""
    f, depth = cfg.focal_px, points_body[..., 0]
    return (0.5 * cfg.image_w_px - f * points_body[..., 1] / depth,
            0.5 * cfg.image_h_px - f * points_body[..., 2] / depth)


def project(points_body: np.ndarray, cfg: CameraConfig) -> np.ndarray:
    """Pinhole projection of body-frame points (..., 3) to pixels (..., 2)."""
    return np.stack(_pixels(points_body, cfg), axis=-1)


def _corners_body(R: np.ndarray, rel_world: np.ndarray, cfg: CameraConfig) -> np.ndarray:
    """The tag's corners in the body frame, R^T (c - p), from the UAV's rotations R (N, 3, 3) and
    the tag centre relative to the UAV (N, 3): (4, N, 3), corners on the leading axis."""
    corners = rel_world[:, None, :] + (0.5 * cfg.tag_side_m) * _CORNERS        # (N, 4, 3), world, from the UAV
    return np.ascontiguousarray((corners @ R).transpose(1, 0, 2))


def tag_corner_pixels(drone_pos, roll, pitch, yaw, tag_center, cfg: CameraConfig) -> tuple:
    """Where the tag's four corners fall in the image of N vehicles: (pixels (N, 4, 2) as (u, v),
    in front of the camera (N, 4) bool).  For pictures (UAVTrack-v0's render) and pose solvers."""
    body = _corners_body(rotation_matrix(roll, pitch, yaw), tag_center - drone_pos, cfg)
    front = body[..., 0] > 1e-3
    body[..., 0] = np.where(front, body[..., 0], 1.0)
    return project(body, cfg).transpose(1, 0, 2), front.T


def tag_visible(drone_pos, roll, pitch, yaw, tag_center, cfg: CameraConfig) -> np.ndarray:
    """Geometric detectability of the tag for N vehicles, bool (N,)."""
    rel_world = tag_center - drone_pos
    return _visible(rotation_matrix(roll, pitch, yaw), rel_world, _norm3(rel_world), cfg)


def _visible(R: np.ndarray, rel_world: np.ndarray, dist: np.ndarray, cfg: CameraConfig) -> np.ndarray:
    """tag_visible from the rotations R (N, 3, 3), the tag centre relative to the UAV (N, 3) and its distance (N,).

    Corners go to the leading axis, (4, N): numpy reduces over a short leading axis
    fast, over a short last one slowly (docs/performance.md)."""
    corners_body = _corners_body(R, rel_world, cfg)                            # (4, N, 3)
    depth = corners_body[..., 0]
    in_front = depth.min(axis=0) > 1e-3
    corners_body[..., 0] = np.where(depth > 1e-3, depth, 1.0)                 # behind the camera: any finite value
    u, v = _pixels(corners_body, cfg)                                          # (4, N) each
    inside = ((u >= 0) & (u <= cfg.image_w_px) & (v >= 0) & (v <= cfg.image_h_px)).all(axis=0)
    in_range = (dist >= cfg.range_min_m) & (dist <= cfg.range_max_m)
    side_px = np.hypot(u - u[_PREVIOUS_CORNER], v - v[_PREVIOUS_CORNER]).min(axis=0)
    return in_front & inside & in_range & (side_px >= cfg.min_tag_px)


def _norm3(p: np.ndarray) -> np.ndarray:
    """Euclidean norm of (N, 3) rows, written out (numpy reduces a short last axis slowly)."""
    return np.sqrt(p[:, 0] * p[:, 0] + p[:, 1] * p[:, 1] + p[:, 2] * p[:, 2])


class TagDetector:
    """Tag detection for N vehicles with bursty dropout and held measurements.

    `keys` (N,) ints: vehicles with equal keys meet equal random draws (the channel's and the
    noise's), so K copies of m episodes (keys = tile(arange(m), K)) fly K policies on exactly the
    draws one policy meets alone; default each vehicle its own."""

    def __init__(self, n: int, cfg: CameraConfig, rng: np.random.Generator, keys=None):
        self.cfg, self.rng = cfg, rng
        self.keys = None if keys is None else np.asarray(keys, int)
        self.m = n if keys is None else int(self.keys.max()) + 1
        self.channel_bad = np.zeros(n, dtype=bool)   # Gilbert-Elliott state per vehicle
        self.held = np.zeros((n, 3))                 # last measured relative position

    def reset(self, idx: np.ndarray, rel_pos_true: np.ndarray) -> None:
        """Start episodes `idx` with a good channel and a noise-free first fix."""
        self.channel_bad[idx] = False
        self.held[idx] = rel_pos_true

    def measure(self, drone_pos, roll, pitch, yaw, tag_center):
        """One camera frame: (measured relative position (N, 3), detected (N,)).

        The relative position is target minus UAV in the level heading frame: the geometric detection and Gaussian
        noise of `frame`, missed where the channel is bad (`channel`); on a miss the last measurement is held
        (`hold`).  Another world (another detector, frames that come late or not at all) composes the same three
        calls in its own way, in this order, so the channel's and the noise's draws stay what they are.
        """
        channel_ok = self.channel()
        noisy, seen = self.frame(drone_pos, roll, pitch, yaw, tag_center)
        return self.hold(noisy, channel_ok & seen)

    def channel(self) -> np.ndarray:
        """Advance the Gilbert-Elliott channel one frame (one uniform draw per vehicle): (N,) True
        where the channel is good."""
        cfg = self.cfg
        u = self._draw(self.rng.random(self.m))
        self.channel_bad = np.where(self.channel_bad, u >= cfg.p_bad_to_good, u < cfg.p_good_to_bad)
        return ~self.channel_bad

    def frame(self, drone_pos, roll, pitch, yaw, tag_center) -> tuple:
        """The tag's relative position (heading frame) with the noise noise_base + noise_per_m x range
        (three normal draws per vehicle), and whether the tag is in view, (N, 3), (N,)."""
        cfg = self.cfg
        rel_world = tag_center - drone_pos
        dist = _norm3(rel_world)
        seen = _visible(rotation_matrix(roll, pitch, yaw), rel_world, dist, cfg)
        sigma = cfg.noise_base_m + cfg.noise_per_m * dist
        noisy = to_heading(rel_world, yaw) + sigma[:, None] * self._draw(self.rng.standard_normal((self.m, 3)))
        return noisy, seen

    def hold(self, measured: np.ndarray, detected: np.ndarray) -> tuple:
        """Hold `measured` where `detected`, else the last measurement: (held (N, 3), detected (N,))."""
        self.held = np.where(detected[:, None], measured, self.held)
        return self.held.copy(), detected

    def _draw(self, values: np.ndarray) -> np.ndarray:
        return values if self.keys is None else values[self.keys]
