"""A real AprilTag detector behind the simulator's camera: render the tag, detect it, solve its pose.

tag_camera.py decides detection geometrically and adds Gaussian pose noise; fidelity.py's tag pose and dropout laws
add corner noise and flight-driven misses by guessed laws.  This module checks those laws against
the detector a real UAV runs: the tag (tag36h11, id 0) is rendered into a grey image of the
camera's size by the camera's own projection (a homography from the tag plane to the image, the
same pinhole as tag_camera.project), blurred by the UAV's motion during the exposure (the average
of K sub-frame renders), defocused, given pixel noise, quantised to 8 bits, detected by
pupil_apriltags (AprilTag 3) and its pose solved from the four corners by OpenCV's IPPE_SQUARE.

`measure(pos, roll, pitch, yaw, tag_center, rng, ...)` takes TagDetector.measure's inputs and
returns (meas (N, 3), detected (N,)) in its frame and signs.  `AprilTagCamera` is the detector of
the world `detector_apriltag` (ladder.world; decision 31): the paper's world with measure on every
camera frame (in a window of the image, its pixel noise seeded per episode and step) for the
camera model, which experiments.fidelity re-tests actors in.  The grid over poses, blur and noise, and the fit of
the cheap model's laws to it: experiments/detector_grid.py.

opencv-python-headless and pupil-apriltags are optional extras (requirements-real.txt), imported
only when a frame is rendered or detected; nothing on the reading path imports this module.
"""
from __future__ import annotations

import dataclasses
import functools
import importlib
import math
from dataclasses import dataclass

import numpy as np

import ladder.fidelity as fd
from quad_dynamics import rotation_matrix, to_heading
from tag_camera import CameraConfig, tag_corner_pixels

INSTALL = "pip install --no-deps -r requirements-real.txt"   # the extras' install command: PyFlyt declares numpy<2 (see the file)


def extras():
    """(cv2, pupil_apriltags), or one ImportError that names the install command."""
    try:
        return importlib.import_module("cv2"), importlib.import_module("pupil_apriltags")
    except ImportError as e:
        raise ImportError(f"the real tag detector needs the optional extras opencv-python-headless and "
                          f"pupil-apriltags ({e.name} is missing): {INSTALL}") from e


@dataclass(frozen=True)
class Sensor:
    """The image a real camera makes of the tag, and the detector's settings."""
    exposure_s: float = fd.Dropout().exposure_s   # the dropout law's exposure (indoor, 10 ms)
    subframe_px: float = 0.5               # exposure blur: sub-frames until no corner moves more than this between two
    supersample: int = 3                   # samples per pixel side: the pixel's area integrated (box filter)
    black_dn: float = 30.0                 # decision: printed black under indoor light, 8-bit grey level (~5 % reflectance ...
    white_dn: float = 200.0                # ... against ~80 % for the white paper, the sensor exposed below saturation)
    background_dn: float = 110.0           # decision: a mid-grey wall behind the tag's white border
    noise_dn: float = 2.0                  # decision: read + shot noise std of a small CMOS sensor at 8 bits in indoor light (1-3)
    defocus_sigma_px: float = 0.5          # decision: Gaussian PSF std of a fixed-focus M12 lens near its focus (0.3-1 px)
    quad_decimate: float = 2.0             # detector: pupil_apriltags' default, the usual on-board setting: 30 ms CPU a frame;
                                           # full resolution (1.0) holds the tag to 5 m (not 3) but costs 115 ms (summary.md)
    quad_sigma: float = 0.0                # detector: the default; 0.8 at decimate 1 costs 24 ms and holds the tag to 4 m
    refine_edges: bool = True              # detector: AprilTag 3's default edge refinement of the corners
    roi_margin_px: int | None = None       # None: render and detect the whole image; else only a window around the
                                           # tag, this far beyond its outline, on the 8 px grid of decimation x
                                           # threshold tiles (the rest is the uniform wall, where nothing is found)


# The printed tag, 10 x 10 cells: a one-cell white border around the 8 x 8 black square (whose outer
# edge is CameraConfig.tag_side_m) holding the 6 x 6 data bits.  True = white.  The bits are OpenCV's
# aruco DICT_APRILTAG_36h11, id 0 (generateImageMarker(dict, 0, 8, borderBits=1)), written out so the
# reading of the tag needs no extra; pupil_apriltags decodes it as tag36h11 id 0 with no bit error (tested).
_DATA_BITS = ("001000", "011010", "000101", "000110", "101110", "101011")
TAG_CELLS = np.zeros((10, 10), dtype=bool)
TAG_CELLS[0, :] = TAG_CELLS[-1, :] = TAG_CELLS[:, 0] = TAG_CELLS[:, -1] = True
TAG_CELLS[2:8, 2:8] = np.array([[c == "1" for c in row] for row in _DATA_BITS])
CELL_UNITS = 0.25                          # one cell in units of half the tag side (8 cells span -1..1)

# AprilTag's corners in tag_camera's order: detection corner _APRILTAG_ORDER[k] is tag_camera's corner
# k (top-left, top-right, bottom-right, bottom-left in the image).  AprilTag puts a pixel's centre at
# i + 0.5 like tag_camera (whose image spans [0, W] x [0, H]): its corners need no shift (measured on
# noise-free renders: mean offset < 0.03 px, test_detector_*).  OpenCV puts a pixel's centre at i,
# half a pixel off; solve_pose keeps tag_camera's coordinates, principal point (W/2, H/2), so the
# shift never enters.
_APRILTAG_ORDER = [1, 0, 3, 2]
APRILTAG_PIXEL_OFFSET = 0.0


def tag_homographies(R: np.ndarray, rel_world: np.ndarray, cfg: CameraConfig) -> np.ndarray:
    """Homographies (N, 3, 3) from the tag plane to the image: (x, y, 1) in units of half the tag side,
    x to the right and y down as the camera sees the tag (-world y, -world z: tag_camera's corners are
    (-1, -1), (1, -1), (1, 1), (-1, 1)), to homogeneous pixels (u w, v w, w), w the depth.

    A point c + x e1 + y e2 of the body frame projects (tag_camera._pixels) to u = c_x - f y_b / x_b,
    v = c_y - f z_b / x_b, i.e. by M = [[c_x, -f, 0], [c_y, 0, -f], [1, 0, 0]]: H = M [e1 e2 c]."""
    half = 0.5 * cfg.tag_side_m
    Rt = np.swapaxes(R, -1, -2)
    c = np.einsum("nij,nj->ni", Rt, rel_world)                 # tag centre, body frame (N, 3)
    e1, e2 = -half * Rt[:, :, 1], -half * Rt[:, :, 2]          # R^T (0, -h, 0), R^T (0, 0, -h)
    M = np.array([[0.5 * cfg.image_w_px, -cfg.focal_px, 0.0], [0.5 * cfg.image_h_px, 0.0, -cfg.focal_px],
                  [1.0, 0.0, 0.0]])
    return M @ np.stack([e1, e2, c], axis=-1)


def _apply(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Pixels (..., 2) of tag-plane points xy (..., 2) under one homography H (3, 3)."""
    p = xy @ H[:, :2].T + H[:, 2]
    return p[..., :2] / p[..., 2:3]


_OUTLINE = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * (1.0 + CELL_UNITS)   # the white border's


def window(Hs: list, cfg: CameraConfig, sensor: Sensor) -> tuple:
    """The image window (u0, v0, u1, v1) rendered and detected: the whole image, or (roi_margin_px) the
    tag's outline over the exposure grown by the margin, its edges on multiples of 8 px, clipped."""
    W, Hpx = cfg.image_w_px, cfg.image_h_px
    if sensor.roi_margin_px is None:
        return 0, 0, W, Hpx
    box = np.concatenate([_apply(H, _OUTLINE) for H in Hs])
    m, g = sensor.roi_margin_px, 8
    u0, v0 = (max(0, int(np.floor((box[:, k].min() - m) / g)) * g) for k in (0, 1))
    u1, v1 = (min(n, int(np.ceil((box[:, k].max() + m) / g)) * g) for k, n in ((0, W), (1, Hpx)))
    return (u0, v0, u1, v1) if u1 > u0 and v1 > v0 else (0, 0, g, g)


def render(Hs: list, cfg: CameraConfig, sensor: Sensor, win: tuple | None = None) -> np.ndarray:
    """The noise-free image float of the tag in the window `win` (u0, v0, u1, v1; default the whole
    image, (H, W)), the mean of the sub-frame renders Hs (each a tag-plane-to-image homography;
    several = the exposure's motion blur), each pixel the mean of supersample^2 samples of its area.
    Only the tag's bounding box is rendered; the rest is wall."""
    wu0, wv0, wu1, wv1 = (0, 0, cfg.image_w_px, cfg.image_h_px) if win is None else win
    s = sensor.supersample
    img = np.full((wv1 - wv0, wu1 - wu0), sensor.background_dn, dtype=np.float64)
    box = np.concatenate([_apply(H, _OUTLINE) for H in Hs])
    u0, v0 = max(wu0, int(np.floor(box[:, 0].min())) - 1), max(wv0, int(np.floor(box[:, 1].min())) - 1)
    u1, v1 = min(wu1, int(np.ceil(box[:, 0].max())) + 1), min(wv1, int(np.ceil(box[:, 1].max())) + 1)
    if u1 <= u0 or v1 <= v0:
        return img
    u = u0 + (np.arange((u1 - u0) * s) + 0.5) / s              # sample positions, tag_camera's pixel coordinates
    v = v0 + (np.arange((v1 - v0) * s) + 0.5) / s
    levels = np.where(TAG_CELLS, sensor.white_dn, sensor.black_dn)
    acc = np.zeros((v.size, u.size))
    for H in Hs:
        Hi = np.linalg.inv(H)
        w = Hi[2, 0] * u[None, :] + Hi[2, 1] * v[:, None] + Hi[2, 2]
        x = (Hi[0, 0] * u[None, :] + Hi[0, 1] * v[:, None] + Hi[0, 2]) / w
        y = (Hi[1, 0] * u[None, :] + Hi[1, 1] * v[:, None] + Hi[1, 2]) / w
        col = np.floor((x + 1.0 + CELL_UNITS) / CELL_UNITS)
        row = np.floor((y + 1.0 + CELL_UNITS) / CELL_UNITS)
        inside = (col >= 0) & (col < 10) & (row >= 0) & (row < 10)
        acc += np.where(inside, levels[np.clip(row, 0, 9).astype(int), np.clip(col, 0, 9).astype(int)],
                        sensor.background_dn)
    acc /= len(Hs)
    img[v0 - wv0:v1 - wv0, u0 - wu0:u1 - wu0] = acc.reshape(v1 - v0, s, u1 - u0, s).mean(axis=(1, 3))
    return img


def expose(img: np.ndarray, sensor: Sensor, rng: np.random.Generator) -> np.ndarray:
    """The 8-bit frame: defocus (Gaussian PSF), pixel noise, rounding and clipping."""
    cv2, _ = extras()
    img = img.astype(np.float32)
    if sensor.defocus_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), sensor.defocus_sigma_px, borderType=cv2.BORDER_REPLICATE)
    img = img + np.float32(sensor.noise_dn) * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


@functools.cache
def _detector_class():
    """pupil_apriltags' Detector, freed in the C library's order.

    pupil-apriltags 1.0.4's own __del__ destroys the tag family first and the detector after it, and the
    detector's destruction (apriltag_detector_clear_families -> quick_decode_uninit) then reads the freed
    family and writes NULL into it: a use-after-free (valgrind shows it) that corrupts the heap, so that a
    later free aborts the process (glibc: "corrupted size vs. prev_size").  Freed here as the C library's
    own example frees them: the detector, then its family."""
    _, apriltags = extras()

    class Detector(apriltags.Detector):
        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            # the destructors, bound while the library is whole (not looked up at interpreter shutdown)
            self._destroy = [(self.libc.apriltag_detector_destroy, self.tag_detector_ptr)] + \
                [(getattr(self.libc, f"{family}_destroy"), tf) for family, tf in self.tag_families.items()]
            for fn, _ in self._destroy:
                fn.restype = None

        def __del__(self):
            destroy, self._destroy, self.tag_detector_ptr = getattr(self, "_destroy", ()), (), None
            for fn, ptr in destroy:              # the detector first, then its family
                fn(ptr)

    return Detector


@functools.lru_cache(maxsize=4)
def apriltag_detector(quad_decimate: float, quad_sigma: float, refine_edges: bool):
    """One pupil_apriltags detector per setting, single-threaded (deterministic, one core each)."""
    return _detector_class()(families="tag36h11", nthreads=1, quad_decimate=quad_decimate,
                             quad_sigma=quad_sigma, refine_edges=int(refine_edges))


def detect_corners(image: np.ndarray, sensor: Sensor):
    """Tag id 0's corners (4, 2) in tag_camera's order and pixel coordinates, or None."""
    det = apriltag_detector(sensor.quad_decimate, sensor.quad_sigma, sensor.refine_edges)
    hits = [d for d in det.detect(image) if d.tag_id == 0]
    if not hits:
        return None
    return np.asarray(hits[0].corners, float)[_APRILTAG_ORDER] + APRILTAG_PIXEL_OFFSET


def solve_pose(corners: np.ndarray, cfg: CameraConfig) -> np.ndarray:
    """Tag centre in the body frame (3,) from its corners (4, 2) (tag_camera's order and pixels) by
    cv2.solvePnP's IPPE_SQUARE, whose object points are (-L/2, L/2), (L/2, L/2), (L/2, -L/2),
    (-L/2, -L/2): top-left, top-right, bottom-right, bottom-left with the tag's y up, our order.
    OpenCV's camera frame (x right, y down, z forward) is body (-y, -z, x)."""
    cv2, _ = extras()
    h = 0.5 * cfg.tag_side_m
    obj = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], dtype=np.float64)
    K = np.array([[cfg.focal_px, 0, 0.5 * cfg.image_w_px], [0, cfg.focal_px, 0.5 * cfg.image_h_px], [0, 0, 1]])
    ok, _, tvec = cv2.solvePnP(obj, corners.astype(np.float64), K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if not ok:
        return np.full(3, np.nan)
    x, y, z = tvec.ravel()
    return np.array([z, -x, -y])


def _sub_frames(pos, roll, pitch, yaw, tag, rates, vel, cfg: CameraConfig, sensor: Sensor):
    """The homographies of one vehicle's sub-frames over the exposure (centred on the frame's time),
    and the largest corner motion over the whole exposure, px (the blur)."""
    ends = np.array([-0.5, 0.5]) * sensor.exposure_s
    at = lambda t: (pos + vel * t[:, None], roll + rates[0] * t, pitch + rates[1] * t, yaw + rates[2] * t)
    px, front = tag_corner_pixels(*at(ends), np.broadcast_to(tag, (2, 3)), cfg)
    blur_px = float(np.max(np.hypot(*(px[1] - px[0]).T)))
    if not front.all():
        return [], blur_px
    k = max(1, math.ceil(blur_px / sensor.subframe_px)) if sensor.exposure_s > 0 else 1
    t = (np.arange(k) + 0.5) / k * sensor.exposure_s - 0.5 * sensor.exposure_s
    p, r, pt, y = at(t)
    Hs = tag_homographies(rotation_matrix(r, pt, y), tag - p, cfg)
    return list(Hs), blur_px


def frame(pos, roll, pitch, yaw, tag, rng, cfg: CameraConfig = CameraConfig(), sensor: Sensor = Sensor(),
          rates=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0)) -> dict:
    """One vehicle's frame: {'image' (the window's, Sensor.roi_margin_px), 'corners' (4, 2) image pixels
    or None, 'body' (3,) the solved tag centre in the body frame (nan on a miss), 'blur_px'}.  pos, tag (3,); angles rad; rates (roll, pitch, yaw)
    rad/s and vel (3,) m/s world during the exposure."""
    Hs, blur_px = _sub_frames(np.asarray(pos, float), float(roll), float(pitch), float(yaw), np.asarray(tag, float),
                              np.asarray(rates, float), np.asarray(vel, float), cfg, sensor)
    if not Hs:                                                 # the tag is (partly) behind the camera
        shape = (cfg.image_h_px, cfg.image_w_px) if sensor.roi_margin_px is None else (8, 8)
        image = expose(np.full(shape, sensor.background_dn), sensor, rng)
        return {"image": image, "corners": None, "body": np.full(3, np.nan), "blur_px": blur_px}
    win = window(Hs, cfg, sensor)
    image = expose(render(Hs, cfg, sensor, win), sensor, rng)
    corners = detect_corners(image, sensor)
    if corners is not None:
        corners = corners + np.array(win[:2], float)           # window -> image pixels
    body = np.full(3, np.nan) if corners is None else solve_pose(corners, cfg)
    return {"image": image, "corners": corners, "body": body, "blur_px": blur_px}


def measure(drone_pos, roll, pitch, yaw, tag_center, rng: np.random.Generator, cfg: CameraConfig = CameraConfig(),
            sensor: Sensor = Sensor(), body_rates_radps=None, vel_mps=None):
    """One camera frame of N vehicles through the real detector: (meas (N, 3), detected (N,)).

    Inputs as tag_camera.TagDetector.measure's: drone_pos, tag_center (N, 3) world; roll, pitch, yaw
    (N,) rad; rng the frame's pixel noise (one image of draws per vehicle, in vehicle order, so the
    same generator state gives the same frames), or a sequence of N generators, one per vehicle.  body_rates_radps (N, 3): roll, pitch and yaw rates
    during the exposure; vel_mps (N, 3): the UAV's world velocity (default: still).  meas is the
    solved tag centre minus the UAV in the level heading frame (the body-frame pose rotated back by
    the known roll and pitch), TagDetector.measure's frame and signs; nan where not detected.  No
    Gilbert-Elliott misses and no holding: a rung holds the last detection as TagDetector does.
    One image per vehicle (a loop: rendering and detection do not vectorise)."""
    pos = np.asarray(drone_pos, float)
    n = pos.shape[0]
    tag = np.broadcast_to(np.asarray(tag_center, float), (n, 3))
    rates = np.zeros((n, 3)) if body_rates_radps is None else np.asarray(body_rates_radps, float)
    vel = np.zeros((n, 3)) if vel_mps is None else np.asarray(vel_mps, float)
    roll, pitch, yaw = (np.broadcast_to(np.asarray(a, float), (n,)) for a in (roll, pitch, yaw))
    rngs = [rng] * n if isinstance(rng, np.random.Generator) else list(rng)
    body = np.stack([frame(pos[i], roll[i], pitch[i], yaw[i], tag[i], rngs[i], cfg, sensor, rates[i], vel[i])["body"]
                     for i in range(n)])
    rel_world = np.einsum("nij,nj->ni", rotation_matrix(roll, pitch, yaw), body)
    meas = to_heading(rel_world, yaw)
    return meas, np.isfinite(meas).all(axis=1)


# --------------------------------------------------------------------------- the rung

RUNG_SENSOR = Sensor(roi_margin_px=32)     # the rung detects in a window (decision 31; window_check, realparts' Cost)


def window_check(n: int = 200, seed: int = 1, cfg: CameraConfig = CameraConfig()) -> dict:
    """The window against the whole image on n noise-free frames (0.7-5.5 m, off-axis, tilted, turning):
    frames whose detection differs, and the corners' largest and median difference (px) where both detect."""
    rng = np.random.default_rng(seed)
    whole, win = Sensor(noise_dn=0.0), dataclasses.replace(RUNG_SENSOR, noise_dn=0.0)
    tag, diffs, mismatches = np.array([0.0, 0.0, 1.0]), [], 0
    for _ in range(n):
        d = rng.uniform(0.7, 5.5)
        pos = np.array([-d, rng.uniform(-0.25, 0.25) * d, 1.0 + rng.uniform(-0.3, 0.3)])
        rates, att = rng.normal(0.0, 0.5, 3), rng.uniform(-0.1, 0.1, 3)
        a, b = (frame(pos, *att, tag, np.random.default_rng(0), cfg, s, rates)["corners"] for s in (whole, win))
        if (a is None) != (b is None):
            mismatches += 1
        elif a is not None:
            diffs.append(float(np.abs(a - b).max()))
    return {"frames": n, "detected": len(diffs), "detection_mismatches": mismatches,
            "corner_diff_max_px": max(diffs, default=0.0), "corner_diff_median_px": float(np.median(diffs)) if diffs else 0.0}


class AprilTagCamera:
    """The detector of the world detector_apriltag (ladder.worlds.PerturbedWorld's `detector`): `measure` on
    each camera frame of a TrackingEnv, its pixel noise seeded per vehicle by the world's noise seeds
    (batch word, episode key, step)."""

    def __init__(self, sensor: Sensor = RUNG_SENSOR):
        self.sensor = sensor
        extras()                               # a missing extra stops here, before anything is flown

    def __call__(self, drone_pos, roll, pitch, yaw, tag_center, body_rates, vel, noise_seeds, cfg: CameraConfig):
        rngs = [np.random.default_rng([int(v) for v in seeds]) for seeds in noise_seeds]
        return measure(drone_pos, roll, pitch, yaw, tag_center, rngs, cfg, self.sensor, body_rates, vel)

    def __repr__(self) -> str:
        return f"AprilTagCamera({self.sensor})"


RUNG_NAME = "detector_apriltag"           # the world ladder.world(RUNG_NAME): the paper's with this camera
