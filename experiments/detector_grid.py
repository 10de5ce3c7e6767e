"""The real detector's grid and the fit of the cheap camera model's laws to it.

    python -m experiments.detector_grid --grid     # measure: results/realparts/detector_grid.csv (seeded)
    python -m experiments.detector_grid --fit      # fit, figure, detector_summary.md from the csv (byte for byte;
                                                   # --time measures detector.measure's time anew)

The grid (ladder/detector.py renders, detects and solves each frame) is a union of sweeps, one
row per cell: `settings` (three detector settings over range, head-on), `pose` (range x view angle
x the tag's offset from the optical axis), `blur` (range x body rate during the exposure), `motion`
(range x the UAV's lateral speed), `noise` (range x pixel noise).  Each frame of a cell jitters the
pose a little (position +-2 cm, roll and pitch +-3 deg, yaw +-0.6 deg), so the cell averages over
the sub-pixel phase.  The fit gives the laws ladder/fidelity.py's calibrated rungs use (decision 31): pose
noise std a + b r + c r^2 (lateral and depth apart), the blur limit in tag cells, the apparent-cell
ramp (and the separate view-angle and range ramps, fidelity.ramp's ok/fail), and compares them
with today's guesses.
"""
from __future__ import annotations

import argparse
import csv
import itertools
import json
import multiprocessing as mp
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from ladder import fidelity as fd
from ladder import detector as dt
from experiments import provenance
from quad_dynamics import rotation_matrix
from tag_camera import CameraConfig, tag_corner_pixels

OUT = Path(__file__).resolve().parent.parent / "results" / "realparts"
CAM, SENSOR = CameraConfig(), dt.Sensor()
TAG = np.array([0.0, 0.0, 1.0])            # the tag centre, facing -x (tag_camera's tag)
SEED = 20260101
FRAMES = 30                                 # frames per cell
SETTINGS = ((1.0, 0.0), (2.0, 0.0), (1.0, 0.8))   # (quad_decimate, quad_sigma) compared
FIELDS = ["sweep", "range_m", "view_angle_deg", "offset_deg", "body_rate_radps", "speed_mps", "noise_dn",
          "defocus_px", "quad_decimate", "quad_sigma", "frames", "detected", "p_detect", "cell_px", "blur_px",
          "blur_cells", "depth_bias_m", "depth_std_m", "lat_bias_m", "lat_std_m", "vert_bias_m", "vert_std_m",
          "corner_rms_px", "ms_per_frame"]


def cells() -> list[dict]:
    """The grid's cells, in a fixed order (each seeded by its index)."""
    base = dict(view_angle_deg=0.0, offset_deg=0.0, body_rate_radps=0.0, speed_mps=0.0, noise_dn=SENSOR.noise_dn,
                defocus_px=SENSOR.defocus_sigma_px, quad_decimate=SENSOR.quad_decimate, quad_sigma=SENSOR.quad_sigma)
    out = []
    for (dec, sig), r in itertools.product(SETTINGS, (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0)):
        out.append({**base, "sweep": "settings", "range_m": r, "quad_decimate": dec, "quad_sigma": sig})
    for r, a, o in itertools.product((0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0),
                                     (0.0, 20.0, 40.0, 55.0, 65.0, 75.0), (0.0, 24.0)):
        out.append({**base, "sweep": "pose", "range_m": r, "view_angle_deg": a, "offset_deg": o})
    for r, w in itertools.product((0.75, 1.0, 1.5, 2.0, 3.0, 4.0), (0.0, 0.25, 0.5, 1.0, 1.5, 2.0, 3.0)):
        out.append({**base, "sweep": "blur", "range_m": r, "body_rate_radps": w})
    for r, v in itertools.product((1.0, 1.5, 2.0, 3.0), (0.5, 1.0, 2.0)):
        out.append({**base, "sweep": "motion", "range_m": r, "speed_mps": v})
    for r, s in itertools.product((1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0), (0.0, 2.0, 5.0, 10.0, 20.0)):
        out.append({**base, "sweep": "noise", "range_m": r, "noise_dn": s})
    return out


def cell_frames(cell: dict, rng: np.random.Generator, n: int):
    """The n frames' poses of a cell: (pos (n, 3), roll, pitch, yaw (n,), rates (n, 3), vel (n, 3)).
    The UAV sits at the view angle off the tag's normal (-x), at the tag's height, its camera turned
    by offset_deg off the tag; the body rate turns about a random axis across the optical axis and
    the lateral speed is along the image's horizontal."""
    th, off = np.deg2rad(cell["view_angle_deg"]), np.deg2rad(cell["offset_deg"])
    pos = TAG - cell["range_m"] * np.array([np.cos(th), np.sin(th), 0.0]) + rng.uniform(-0.02, 0.02, (n, 3))
    roll, pitch = rng.uniform(-0.05, 0.05, (2, n))
    yaw = th + off + rng.uniform(-0.01, 0.01, n)
    phi = rng.uniform(0, 2 * np.pi, n)
    rates = cell["body_rate_radps"] * np.stack([np.zeros(n), np.sin(phi), np.cos(phi)], axis=-1)
    side = rng.choice([-1.0, 1.0], n)
    vel = cell["speed_mps"] * side[:, None] * np.stack([-np.sin(yaw), np.cos(yaw), np.zeros(n)], axis=-1)
    return pos, roll, pitch, yaw, rates, vel


def measure_cell(args) -> dict:
    """Detect the FRAMES frames of one cell; its row of the csv."""
    index, cell, frames = args
    rng = np.random.default_rng([SEED, index])
    sensor = replace(SENSOR, noise_dn=cell["noise_dn"], defocus_sigma_px=cell["defocus_px"],
                     quad_decimate=cell["quad_decimate"], quad_sigma=cell["quad_sigma"])
    pos, roll, pitch, yaw, rates, vel = cell_frames(cell, rng, frames)
    px, _ = tag_corner_pixels(pos, roll, pitch, yaw, np.broadcast_to(TAG, pos.shape), CAM)
    cell_px = np.mean(np.hypot(*(px - np.roll(px, 1, axis=1)).transpose(2, 0, 1)), axis=1) / 8   # (n,)
    truth = np.einsum("nji,nj->ni", rotation_matrix(roll, pitch, yaw), TAG - pos)   # body frame (n, 3)
    err, corner_err, blur = [], [], []
    t0 = time.process_time()                # CPU time: the machine is shared, wall-clock would measure the load
    for i in range(frames):
        f = dt.frame(pos[i], roll[i], pitch[i], yaw[i], TAG, rng, CAM, sensor, rates[i], vel[i])
        blur.append(f["blur_px"])
        if f["corners"] is not None:
            err.append(f["body"] - truth[i])
            corner_err.append(f["corners"] - px[i])
    ms = 1000 * (time.process_time() - t0) / frames
    e = np.array(err).reshape(-1, 3)
    stat = lambda a, fn: float(fn(a)) if a.size >= 2 else float("nan")
    blur = np.array(blur)
    return {**cell, "frames": frames, "detected": len(err), "p_detect": len(err) / frames,
            "cell_px": float(cell_px.mean()), "blur_px": float(blur.mean()), "blur_cells": float(np.mean(blur / cell_px)),
            "depth_bias_m": stat(e[:, 0], np.mean), "depth_std_m": stat(e[:, 0], lambda a: a.std(ddof=1)),
            "lat_bias_m": stat(e[:, 1], np.mean), "lat_std_m": stat(e[:, 1], lambda a: a.std(ddof=1)),
            "vert_bias_m": stat(e[:, 2], np.mean), "vert_std_m": stat(e[:, 2], lambda a: a.std(ddof=1)),
            "corner_rms_px": float(np.sqrt(np.mean(np.square(corner_err)))) if corner_err else float("nan"),
            "ms_per_frame": ms}


def run_grid(path: Path, workers: int = 2, frames: int = FRAMES, limit: int | None = None) -> list[dict]:
    """Measure every cell (two processes; each cell's draws its own, so the rows do not depend on
    the number of workers) and write the csv."""
    todo = [(i, c, frames) for i, c in enumerate(cells())][:limit]
    rows = []
    with mp.get_context("fork").Pool(workers) as pool:
        for row in pool.imap(measure_cell, todo):
            rows.append(row)
            print(f"{len(rows)}/{len(todo)} {row['sweep']} r={row['range_m']} a={row['view_angle_deg']} "
                  f"w={row['body_rate_radps']} s={row['noise_dn']} p={row['p_detect']:.2f} {row['ms_per_frame']:.0f} ms",
                  flush=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, FIELDS, lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{r[k]:.6g}" if isinstance(r[k], float) else r[k]) for k in FIELDS})
    return rows


def read_grid(path: Path) -> list[dict]:
    with open(path) as fh:
        return [{k: (v if k == "sweep" else float(v)) for k, v in r.items()} for r in csv.DictReader(fh)]


# --------------------------------------------------------------------------- the fit

def fit_ramp(x, p, weight, other=1.0, top=None):
    """(ok, fail) of p = other * (1 - fidelity.ramp(x, ok, fail)), by weighted least squares over a grid
    of pairs from x's smallest value to `top` (default 1.2 x its largest).  fail < ok fits a law that
    falls as x falls (a ramp in the apparent cell size)."""
    x, p, weight, other = (np.asarray(a, float) for a in (x, p, weight, other))
    grid = np.linspace(x.min(), x.max() * 1.2 if top is None else top, 241)
    ok, fail = (g.ravel() for g in np.meshgrid(grid, grid, indexing="ij"))
    keep = ok != fail
    ok, fail = ok[keep], fail[keep]
    model = other * (1 - np.clip((x[None, :] - ok[:, None]) / (fail - ok)[:, None], 0.0, 1.0))
    sse = np.sum(weight * (p - model) ** 2, axis=1)
    i = int(np.argmin(sse))
    return float(ok[i]), float(fail[i])


def residual_rms(p, model, weight) -> float:
    return float(np.sqrt(np.sum(weight * (np.asarray(p) - model) ** 2) / np.sum(weight)))


def apparent_cell(range_m, view_angle_deg):
    """The apparent tag cell of the camera, px (fidelity.apparent_cell_px)."""
    return fd.apparent_cell_px(range_m, np.deg2rad(view_angle_deg), CAM.focal_px, CAM.tag_side_m)


def lateral_std(c: dict) -> float:
    """A cell's lateral pose std: the rms of its horizontal and vertical stds (both across the optical axis)."""
    return float(np.sqrt(0.5 * (c["lat_std_m"] ** 2 + c["vert_std_m"] ** 2)))


def fit_quadratic(r, std):
    """(a, b, c) of std = a + b r + c r^2, least squares of the relative error (the stds span two decades)."""
    A = np.stack([np.ones_like(r), r, r * r], axis=-1) / std[:, None]
    return [float(v) for v in np.linalg.lstsq(A, np.ones_like(r), rcond=None)[0]]


def default_cells(rows, sweep, **fixed):
    """The rows of one sweep at the default sensor and detector, with the given inputs."""
    d = dict(noise_dn=SENSOR.noise_dn, defocus_px=SENSOR.defocus_sigma_px, quad_decimate=SENSOR.quad_decimate,
             quad_sigma=SENSOR.quad_sigma, **fixed)
    return [r for r in rows if r["sweep"] == sweep and all(abs(r[k] - v) < 1e-9 for k, v in d.items())]


def r5_pose_std(range_m: float, corner_noise_px: float, n: int = 4000) -> tuple:
    """fidelity R5's (lateral, depth) std of the solved pose head-on at range_m: fd.tag_pose_error
    of n corner-noise draws."""
    rng = np.random.default_rng(0)
    pos = np.broadcast_to(TAG - [range_m, 0, 0], (n, 3))
    z = np.zeros(n)
    px, _ = tag_corner_pixels(pos, z, z, z, np.broadcast_to(TAG, (n, 3)), CAM)
    R = rotation_matrix(z, z, z)
    err = fd.tag_pose_error(px, corner_noise_px * rng.standard_normal((n, 4, 2)), R, R, TAG - pos, CAM.focal_px,
                            0.5 * CAM.image_w_px, 0.5 * CAM.image_h_px, CAM.tag_side_m)
    return float(err[:, 1].std()), float(err[:, 0].std())


def fit(rows: list[dict]) -> dict:
    """The cheap model's laws from the grid (see the module docstring)."""
    ok = lambda rs: [r for r in rs if r["detected"] >= 10]
    head_on = ok(default_cells(rows, "pose", view_angle_deg=0.0, offset_deg=0.0))
    r = np.array([c["range_m"] for c in head_on])
    lat = np.array([lateral_std(c) for c in head_on])
    depth = np.array([c["depth_std_m"] for c in head_on])
    col = lambda rs, k: np.array([c[k] for c in rs])
    # fidelity's law keep = (1 - p_angle)(1 - p_range)(1 - p_blur): the ramps fitted jointly, by turns
    pose = default_cells(rows, "pose")
    rp, ap, pp, wp = col(pose, "range_m"), col(pose, "view_angle_deg"), col(pose, "p_detect"), col(pose, "frames")
    range_rf = fit_ramp(rp[ap == 0], pp[ap == 0], wp[ap == 0])
    for _ in range(4):
        angle_rf = fit_ramp(ap, pp, wp, 1 - fd.ramp(rp, *range_rf), top=90.0)
        range_rf = fit_ramp(rp, pp, wp, 1 - fd.ramp(ap, *angle_rf))
    product = (1 - fd.ramp(rp, *range_rf)) * (1 - fd.ramp(ap, *angle_rf))
    blur_rows = default_cells(rows, "blur") + default_cells(rows, "motion")
    rb = col(blur_rows, "range_m")
    blur_rf = fit_ramp(col(blur_rows, "blur_cells"), col(blur_rows, "p_detect"), col(blur_rows, "frames"),
                       1 - fd.ramp(rb, *range_rf))
    # one variable instead of two: the apparent size of a cell along the tag's foreshortened side, px
    cell_px = apparent_cell(rp, ap)
    cell_rf = fit_ramp(cell_px, pp, wp, top=float(cell_px.max()))
    blur_cell_rf = fit_ramp(col(blur_rows, "blur_cells"), col(blur_rows, "p_detect"), col(blur_rows, "frames"),
                            1 - fd.ramp(apparent_cell(rb, 0.0), *cell_rf))
    cell_15 = float(apparent_cell(1.5, 0.0))
    out = {
        "lateral_std_m_abc": fit_quadratic(r, lat), "depth_std_m_abc": fit_quadratic(r, depth),
        "range_ok_fail_m": range_rf, "view_angle_ok_fail_deg": angle_rf, "blur_ok_fail_cells": blur_rf,
        "pose_cells_residual_rms": residual_rms(pp, product, wp),
        "apparent_cell_ok_fail_px": cell_rf,
        "apparent_cell_residual_rms": residual_rms(pp, 1 - fd.ramp(cell_px, *cell_rf), wp),
        "blur_ok_fail_cells_with_apparent_cell": blur_cell_rf,
        "cell_px_at_1.5m": cell_15,
    }
    out["blur_ok_fail_px_at_1.5m"] = [v * cell_15 for v in out["blur_ok_fail_cells"]]
    c15 = [c for c in head_on if abs(c["range_m"] - 1.5) < 1e-9][0]
    out["head_on_1.5m"] = {k: c15[k] for k in ("p_detect", "frames", "lat_bias_m", "lat_std_m", "vert_bias_m", "vert_std_m",
                                               "depth_bias_m", "depth_std_m", "corner_rms_px", "ms_per_frame")}
    tc = CameraConfig()
    out["today_at_1.5m"] = {"tag_camera_std_m": tc.noise_base_m + 1.5 * tc.noise_per_m,
                            **{f"R5_{s}px_lat_depth_std_m": r5_pose_std(1.5, s) for s in (0.3, 0.5, 1.0)}}
    out["corner_rms_px_head_on"] = {f"{c['range_m']:g}": c["corner_rms_px"] for c in head_on}
    out["settings"] = [{k: c[k] for k in ("quad_decimate", "quad_sigma", "range_m", "p_detect", "ms_per_frame")}
                       for c in rows if c["sweep"] == "settings"]
    return out


def figure(rows: list[dict], f: dict, path: Path) -> None:
    """Model vs detector, today's guesses drawn beside."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    tc, fid = CameraConfig(), fd.Fidelity()
    fig, ax = plt.subplots(2, 3, figsize=(15, 8.5))
    head_on = [c for c in default_cells(rows, "pose", view_angle_deg=0.0, offset_deg=0.0) if c["detected"] >= 10]
    r = np.array([c["range_m"] for c in head_on])
    rr = np.linspace(0.3, 7.0, 100)
    r5 = {s: np.array([r5_pose_std(x, s, 1000) for x in rr[::9]]) for s in (0.3, 1.0)}
    nominal = tc.noise_base_m + tc.noise_per_m * rr
    for k, (name, key) in enumerate((("lateral", "lateral_std_m_abc"), ("depth", "depth_std_m_abc"))):
        a = ax[0, k]
        meas = [lateral_std(c) if k == 0 else c["depth_std_m"] for c in head_on]
        a.plot(r, 1000 * np.array(meas), "ko", label="AprilTag 3 + IPPE (head-on)")
        a.plot(rr, 1000 * np.polyval(f[key][::-1], rr), "k-", label="fit a + b r + c r$^2$")
        a.plot(rr, 1000 * nominal, "C0--", label="tag_camera: 2 mm + 2 mm/m")
        for s, col in ((0.3, "C1"), (1.0, "C3")):
            a.plot(rr[::9], 1000 * np.hypot(tc.noise_base_m + tc.noise_per_m * rr[::9], r5[s][:, k]), col + ":",
                   label=f"tag_camera + R5 corner noise {s} px")
        a.set(xlabel="range (m)", ylabel=f"{name} pose error std (mm)", yscale="log", title=f"{name} pose noise")
        a.legend(fontsize=7)
    a = ax[0, 2]
    for o, m in ((0.0, "o"), (24.0, "s")):
        cs = default_cells(rows, "pose", view_angle_deg=0.0, offset_deg=o)
        a.plot([c["range_m"] for c in cs], [c["p_detect"] for c in cs], "k" + m, mfc="none" if o else "k",
               label=f"detector, head-on, tag {o:g} deg off axis")
    for dec, sig in dt_settings_other():
        cs = [c for c in rows if c["sweep"] == "settings" and c["quad_decimate"] == dec and c["quad_sigma"] == sig]
        a.plot([c["range_m"] for c in cs], [c["p_detect"] for c in cs], "x-", lw=0.8, label=f"decimate {dec:g}, sigma {sig:g}")
    a.plot(rr, 1 - fd.ramp(rr, *f["range_ok_fail_m"]), "k-", label="fit ramp %.2f / %.2f m" % tuple(f["range_ok_fail_m"]))
    a.plot(rr, 1 - fd.ramp(rr, fid.dropout.range_ok_m, fid.dropout.range_fail_m), "C3--", label="fidelity R6: 1.5 / 6 m")
    a.plot(rr, (rr <= tc.range_max_m).astype(float), "C0:", label="tag_camera: geometric, to 6 m")
    a.plot(rr, 1 - fd.ramp(apparent_cell(rr, 0.0), *f["apparent_cell_ok_fail_px"]), color="0.5", lw=2, alpha=0.6,
           label="fit in the apparent cell: %.2f / %.2f px" % tuple(f["apparent_cell_ok_fail_px"]))
    a.set(xlabel="range (m)", ylabel="detection probability", title="range")
    a.legend(fontsize=7)
    a = ax[1, 0]
    aa = np.linspace(0, 85, 100)
    for r_, col in ((1.0, "C0"), (2.0, "C1"), (3.0, "C2"), (5.0, "C4")):
        cs = default_cells(rows, "pose", range_m=r_, offset_deg=0.0)
        a.plot([c["view_angle_deg"] for c in cs], [c["p_detect"] for c in cs], "o", color=col, label=f"detector {r_:g} m")
        a.plot(aa, 1 - fd.ramp(apparent_cell(r_, aa), *f["apparent_cell_ok_fail_px"]), "-", color=col, lw=2, alpha=0.4)
        a.plot(aa, (1 - fd.ramp(aa, *f["view_angle_ok_fail_deg"])) * (1 - fd.ramp(r_, *f["range_ok_fail_m"])), "--",
               color=col, lw=0.8)
    a.plot([], [], "k--", lw=0.8, label="fit angle x range ramps (%.0f / %.0f deg)" % tuple(f["view_angle_ok_fail_deg"]))
    a.plot([], [], "-", color="0.5", lw=2, alpha=0.6, label="fit in the apparent cell size")
    a.plot(aa, 1 - fd.ramp(np.deg2rad(aa), fid.dropout.view_angle_ok_rad, fid.dropout.view_angle_fail_rad), "C3--", label="fidelity R6: 40 / 75 deg")
    a.set(xlabel="view angle off the tag normal (deg)", ylabel="detection probability", title="view angle")
    a.legend(fontsize=7)
    a = ax[1, 1]
    for r_, col in zip((0.75, 1.0, 1.5, 2.0, 3.0, 4.0), ("C0", "C1", "C2", "C4", "C5", "C6")):
        for sweep, m in (("blur", "o"), ("motion", "^")):
            cs = default_cells(rows, sweep, range_m=r_)
            if cs:
                a.plot([c["blur_cells"] for c in cs], [c["p_detect"] for c in cs], m, color=col,
                       label=f"{r_:g} m" if sweep == "blur" else None)
    bb = np.linspace(0, 6, 200)
    a.plot(bb, 1 - fd.ramp(bb, *f["blur_ok_fail_cells"]), "k-", label="fit %.2f / %.2f cells" % tuple(f["blur_ok_fail_cells"]))
    c15 = f["cell_px_at_1.5m"]
    a.plot(bb, 1 - fd.ramp(bb * c15, fid.dropout.blur_ok_px, fid.dropout.blur_fail_px), "C3--", label="fidelity R6 (1 / 5 px) at 1.5 m")
    a.set(xlabel="blur during the exposure (tag cells; o body rate, ^ speed)", ylabel="detection probability",
          title="motion blur", xlim=(0, 6))
    a.legend(fontsize=7)
    a = ax[1, 2]
    for s, col in zip((0.0, 2.0, 5.0, 10.0, 20.0), ("C0", "C1", "C2", "C3", "C4")):
        cs = [c for c in rows if c["sweep"] == "noise" and c["noise_dn"] == s and c["detected"] >= 5]
        a.plot([c["range_m"] for c in cs], [c["corner_rms_px"] for c in cs], "o-", color=col, lw=0.8, label=f"noise {s:g} DN")
    a.axhspan(0.3, 1.0, color="C3", alpha=0.12, label="fidelity R5: 0.3-1 px")
    a.set(xlabel="range (m)", ylabel="corner error rms (px)", title="corner error (detector)", yscale="log")
    a.legend(fontsize=7)
    fig.suptitle("Real AprilTag detector vs the cheap camera model (python -m experiments.detector_grid --fit)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def dt_settings_other():
    return [s for s in SETTINGS if s != (SENSOR.quad_decimate, SENSOR.quad_sigma)]


def measure_time(n: int = 8, repeats: int = 3) -> float:
    """CPU ms per vehicle-frame of detector.measure at 1.5 m head-on, still (median of repeats)."""
    rng = np.random.default_rng(0)
    pos = np.broadcast_to(TAG - [1.5, 0, 0], (n, 3)) + rng.uniform(-0.02, 0.02, (n, 3))
    z = np.zeros(n)
    times = []
    for _ in range(repeats):
        t = time.process_time()
        dt.measure(pos, z, z, z, np.broadcast_to(TAG, (n, 3)), rng)
        times.append(1000 * (time.process_time() - t) / n)
    return float(np.median(times))


def write_summary(rows: list[dict], f: dict, out: Path) -> None:
    """results/realparts/detector_summary.md: the inputs' hashes, the grid, the fit beside today's guesses
    (results/realparts/summary.md, experiments.realparts, sets it beside the engine and the re-tests)."""
    here = Path(__file__).resolve()
    inputs = [here.parent.parent / "ladder" / "detector.py", here, here.parent.parent / "tag_camera.py",
             here.parent.parent / "ladder" / "fidelity.py",
             out / "detector_grid.csv"]
    tc, fid = CameraConfig(), fd.Fidelity()
    h = f["head_on_1.5m"]
    today = f["today_at_1.5m"]
    poly = lambda abc, r: abc[0] + abc[1] * r + abc[2] * r * r
    n_frames = int(sum(r["frames"] for r in rows))
    by_sweep = {s: sum(1 for r in rows if r["sweep"] == s) for s in dict.fromkeys(r["sweep"] for r in rows)}
    L = ["# The real AprilTag detector against the cheap camera model",
         "",
         "Made by `python -m experiments.detector_grid --grid --fit` (seed %d; the extras of"
         " `requirements-real.txt`).  Each frame: tag36h11 id 0 (%g m black square) rendered by tag_camera's"
         " projection into a %dx%d image (focal %.1f px), exposure blur (%g ms, sub-frames), defocus,"
         " pixel noise, 8 bits; pupil_apriltags, cv2.solvePnP IPPE_SQUARE." % (
             SEED, tc.tag_side_m, tc.image_w_px, tc.image_h_px, tc.focal_px, 1000 * SENSOR.exposure_s),
         "", provenance.inputs_line(inputs, out), "",
         "## The sensor and the detector", ""]
    L += [f"- {k} = {v}" for k, v in asdict(SENSOR).items()]
    L += ["", "## The grid", "",
          f"{len(rows)} cells, {n_frames} frames ({FRAMES} a cell): " + ", ".join(f"{k} {v}" for k, v in by_sweep.items())
          + ".  One row per cell in `detector_grid.csv` (inputs, frames, detections, pose error bias and std in the"
          " camera frame: depth = along the optical axis, lat = horizontal, vert = vertical; corner error rms; ms per"
          " frame).", "",
          "## Head-on at 1.5 m against today's model", "",
          "| quantity | real detector | today |", "|---|---|---|",
          f"| detection rate | {h['p_detect']:.3f} ({int(h['frames'])} frames) | tag_camera: geometric 1, then the"
          f" Gilbert-Elliott misses ({tc.dropout_rate:g}); R6 range ramp: 1 (below {fid.dropout.range_ok_m:g} m) |",
          f"| lateral std (mm) | {1000 * h['lat_std_m']:.2f} (vert {1000 * h['vert_std_m']:.2f}) |"
          f" tag_camera {1000 * today['tag_camera_std_m']:.1f}; R5 0.3 / 1 px: {1000 * today['R5_0.3px_lat_depth_std_m'][0]:.2f}"
          f" / {1000 * today['R5_1.0px_lat_depth_std_m'][0]:.2f} |",
          f"| lateral bias (mm) | {1000 * h['lat_bias_m']:.2f} (vert {1000 * h['vert_bias_m']:.2f}) | 0 |",
          f"| depth std (mm) | {1000 * h['depth_std_m']:.2f} | tag_camera {1000 * today['tag_camera_std_m']:.1f};"
          f" R5 0.3 / 1 px: {1000 * today['R5_0.3px_lat_depth_std_m'][1]:.2f} / {1000 * today['R5_1.0px_lat_depth_std_m'][1]:.2f} |",
          f"| depth bias (mm) | {1000 * h['depth_bias_m']:.2f} | 0 |",
          f"| corner error rms (px) | {h['corner_rms_px']:.3f} | R5: 0.3-1 |",
          f"| time per frame (ms, render + detect + solve) | {h['ms_per_frame']:.0f} | - |",
          "",
          "## The fit beside today's guesses", "",
          "| law | fit to the detector | today |", "|---|---|---|",
          "| lateral pose std a + b r + c r^2 (m) | a = %.2e, b = %.2e, c = %.2e (at 1.5 / 3 / 5 m: %.1f / %.1f / %.1f mm) |"
          " %g + %g r (%.1f / %.1f / %.1f mm) |" % (*f["lateral_std_m_abc"], *(1000 * poly(f["lateral_std_m_abc"], r) for r in (1.5, 3, 5)),
                                                 tc.noise_base_m, tc.noise_per_m,
                                                 *(1000 * (tc.noise_base_m + tc.noise_per_m * r) for r in (1.5, 3, 5))),
          "| depth pose std a + b r + c r^2 (m) | a = %.2e, b = %.2e, c = %.2e (at 1.5 / 3 / 5 m: %.1f / %.1f / %.1f mm) |"
          " %g + %g r (%.1f / %.1f / %.1f mm) |" % (*f["depth_std_m_abc"], *(1000 * poly(f["depth_std_m_abc"], r) for r in (1.5, 3, 5)),
                                                 tc.noise_base_m, tc.noise_per_m,
                                                 *(1000 * (tc.noise_base_m + tc.noise_per_m * r) for r in (1.5, 3, 5))),
          "| blur ok / fail (with the range ramp) | %.2f / %.2f tag cells (%.1f / %.1f px at 1.5 m, %.2f px a cell) | %g / %g px at any range |" % (
              *f["blur_ok_fail_cells"], *f["blur_ok_fail_px_at_1.5m"], f["cell_px_at_1.5m"], fid.dropout.blur_ok_px, fid.dropout.blur_fail_px),
          "| view angle ok / fail (jointly with range, fidelity's product law) | %.0f / %.0f deg | %.0f / %.0f deg |" % (
              *f["view_angle_ok_fail_deg"], np.rad2deg(fid.dropout.view_angle_ok_rad), np.rad2deg(fid.dropout.view_angle_fail_rad)),
          "| range ok / fail (jointly with the view angle) | %.2f / %.2f m | %g / %g m (tag_camera: up to %g m) |" % (
              *f["range_ok_fail_m"], fid.dropout.range_ok_m, fid.dropout.range_fail_m, tc.range_max_m),
          "| range and view angle in one law: the apparent cell (f L / 8 / r x cos angle) ok / fail | %.2f / %.2f px"
          " (residual rms of p over the pose cells %.3f, against %.3f for the angle x range ramps) | - |" % (
              *f["apparent_cell_ok_fail_px"], f["apparent_cell_residual_rms"], f["pose_cells_residual_rms"]),
          "| corner noise | %s px rms (head-on, by range) | 0.3-1 px |" % ", ".join(
              f"{k} m: {v:.2f}" for k, v in f["corner_rms_px_head_on"].items()),
          "",
          "## Detector settings (head-on, noise %g DN)" % SENSOR.noise_dn, ""]
    ranges = sorted({c["range_m"] for c in f["settings"]})
    L += ["| quad_decimate, quad_sigma | " + " | ".join(f"p at {r:g} m" for r in ranges) + " | ms per frame (mean) |",
          "|" + "---|" * (len(ranges) + 2)]
    for dec, sig in SETTINGS:
        cs = [c for c in f["settings"] if c["quad_decimate"] == dec and c["quad_sigma"] == sig]
        chosen = " (used)" if (dec, sig) == (SENSOR.quad_decimate, SENSOR.quad_sigma) else ""
        L.append(f"| {dec:g}, {sig:g}{chosen} | " + " | ".join(f"{c['p_detect']:.2f}" for c in cs)
                 + f" | {np.mean([c['ms_per_frame'] for c in cs]):.0f} |")
    L += ["", f"`detector.measure` on the whole image: {f['measure_ms_per_vehicle_frame']:.0f} ms per vehicle and frame"
          " at 1.5 m, still (the rung `detector_apriltag` detects in a window of it: summary.md, \"Cost\").  Times are"
          " CPU time of one process (single-threaded detector) on this machine's cores, not wall-clock (the machine is"
          " shared; they vary with its load).",
          "", "![fit](detector_fit.png)", ""]
    (out / "detector_summary.md").write_text("\n".join(L))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--grid", action="store_true", help="measure the grid (writes detector_grid.csv)")
    p.add_argument("--fit", action="store_true", help="fit, figure and summary from the csv")
    p.add_argument("--out", type=Path, default=OUT)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--time", action="store_true",
                   help="measure detector.measure's time anew (with --fit; else the recorded time is kept)")
    a = p.parse_args(argv)
    if not (a.grid or a.fit):
        p.error("give --grid and/or --fit")
    dt.extras()
    csv_path = a.out / "detector_grid.csv"
    if a.grid:
        t = time.perf_counter()
        run_grid(csv_path, a.workers)
        print(f"grid: {time.perf_counter() - t:.0f} s")
    if a.fit:
        rows = read_grid(csv_path)
        f = fit(rows)
        fit_json = a.out / "detector_fit.json"
        recorded = json.loads(fit_json.read_text()).get("measure_ms_per_vehicle_frame") if fit_json.exists() else None
        f["measure_ms_per_vehicle_frame"] = measure_time() if a.time or recorded is None else recorded
        f["sensor"] = asdict(SENSOR)
        fit_json.write_text(json.dumps(f, indent=1) + "\n")
        figure(rows, f, a.out / "detector_fit.png")
        write_summary(rows, f, a.out)


if __name__ == "__main__":
    main()
