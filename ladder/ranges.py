"""Worlds known only as a range: a training distribution over continuous ranges of the ladder's
departures, one world drawn per episode.

A user knows the lag, delay, wind and thrust error of their UAV only as a range.  `Ranges` holds
those ranges (each with its source); `draw` turns one generator into one `fidelity.Fidelity`, the
world of one episode.  `worlds.World(Ranges)` draws one per episode key at each reset (episodes
with equal keys meet the same world, as they meet the same perturbations), seeded through the
world's stream "rung", so training (one episode a reset) draws a world per episode and a
validation batch flies each of its episodes in a world of its own.  The tag pose and dropout
laws are the calibrated ones (decision 31) throughout.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import ladder.fidelity as fd


@dataclass(frozen=True)
class Ranges:
    """Uniform ranges (low, high) per departure; `detection_rates_hz` a uniform choice."""
    # autopilot: from the model's 0.15 s attitude lag (ArduCopter's input time constant 0.15 s; Crazyflie's angle
    # loop, 6 1/s, about 0.17 s) to PyFlyt QuadX's stock angle loop (2 1/s: 0.5 s, results/realparts/engine_lags.json)
    tau_attitude_s: tuple = (0.15, 0.5)
    tau_thrust_s: tuple = (0.05, 0.1)          # the model's collective-thrust lag to the ladder's autopilot_0.3
    hover_thrust_error: tuple = (0.0, 0.1)     # |true / commanded - 1|, sign drawn per episode (battery sag, mass)
    # perception: camera frame to command, 0-150 ms in whole 10 ms physics substeps (PX4's EKF2_EV_DELAY
    # default 175 ms; onboard AprilTag pipelines 30-150 ms), at 10 or 5 Hz
    latency_s: tuple = (0.0, 0.15)
    detection_rates_hz: tuple = (10.0, 5.0)
    # wind through the drag: light air to a light breeze, Ornstein-Uhlenbeck gusts of 0.3-1 s
    wind_mean_mps: tuple = (0.0, 1.5)
    gust_sigma_mps: tuple = (0.0, 1.5)
    gust_tau_s: tuple = (0.3, 1.0)
    # odometry (VIO / EKF velocity: 0.01-0.1 m/s; PX4 EKF2_EVV_NOISE 0.1) and a random-walk bias
    odometry_noise_mps: tuple = (0.0, 0.1)
    odometry_bias_walk_mps_sqrt_s: tuple = (0.0, 0.02)
    camera_misalignment_rad: tuple = (0.0, float(np.deg2rad(1.0)))   # camera-IMU misalignment, up to ~1 deg

    def __post_init__(self):
        for name in ("tau_attitude_s", "tau_thrust_s", "hover_thrust_error", "latency_s", "wind_mean_mps",
                     "gust_sigma_mps", "gust_tau_s", "odometry_noise_mps", "odometry_bias_walk_mps_sqrt_s",
                     "camera_misalignment_rad"):
            lo, hi = getattr(self, name)
            if not (np.isfinite(lo) and np.isfinite(hi) and 0 <= lo <= hi):
                raise ValueError(f"Ranges.{name} must be a (low, high) pair with 0 <= low <= high, got {(lo, hi)}")
        if min(self.tau_attitude_s[0], self.tau_thrust_s[0], self.gust_tau_s[0]) <= 0:
            raise ValueError("Ranges: a time constant's range must start above 0 s")
        if not self.detection_rates_hz:
            raise ValueError("Ranges.detection_rates_hz must name at least one rate")

    def draw(self, rng: np.random.Generator) -> fd.Fidelity:
        """One world: 11 uniform draws from `rng`, in the order of the fields (the latency rounded to the
        0.01 s physics substep, the rate a choice among detection_rates_hz)."""
        u = rng.random(11)
        at = lambda lo_hi, x: lo_hi[0] + (lo_hi[1] - lo_hi[0]) * x
        rate = self.detection_rates_hz[min(int(u[4] * len(self.detection_rates_hz)), len(self.detection_rates_hz) - 1)]
        return fd.Fidelity(
            perception=fd.Perception(latency_s=round(float(at(self.latency_s, u[3])) / 0.01) * 0.01,
                                     detection_rate_hz=float(rate)),
            odometry=fd.Odometry(noise_mps=float(at(self.odometry_noise_mps, u[8])),
                                 bias_walk_mps_sqrt_s=float(at(self.odometry_bias_walk_mps_sqrt_s, u[9]))),
            wind=fd.Wind(mean_mps=float(at(self.wind_mean_mps, u[5])),
                         gust_sigma_mps=float(at(self.gust_sigma_mps, u[6])), gust_tau_s=float(at(self.gust_tau_s, u[7]))),
            autopilot=fd.Autopilot(tau_attitude_s=float(at(self.tau_attitude_s, u[0])),
                                   tau_thrust_s=float(at(self.tau_thrust_s, u[1])),
                                   hover_thrust_error=float(at(self.hover_thrust_error, u[2]))),
            tag_pose=fd.TagPose(misalignment_rad=float(at(self.camera_misalignment_rad, u[10])), calibrated=True),
            dropout=fd.Dropout(flight=True, calibrated=True))

    def candidates(self) -> tuple:
        """The corners a draw can reach that a check of the whole range needs: the lowest and highest
        of every range (World checks what an airframe or a detector could not fly)."""
        lo, hi = (fd.Fidelity(wind=fd.Wind(mean_mps=self.wind_mean_mps[i], gust_sigma_mps=self.gust_sigma_mps[i]),
                              autopilot=fd.Autopilot(tau_attitude_s=self.tau_attitude_s[i],
                                                     hover_thrust_error=self.hover_thrust_error[i]),
                              tag_pose=fd.TagPose(misalignment_rad=self.camera_misalignment_rad[i]),
                              dropout=fd.Dropout(flight=True)) for i in (0, 1))
        return lo, hi


RANGES = {
    "ranges": Ranges(),                                   # the range a user of a small quadrotor knows
}
