"""UAV target tracking: the paper's environment (Sec. III, Algorithm 3), the PD controller and
evaluation, composed from quad_dynamics, tag_camera, rewards and scenarios.  The world knows
nothing of the learner: training (Algorithms 1-2) is in training.py.

Frames: x forward (towards the tag), y left, z up.  The tag moves in the plane
x = x_tag; relative quantities are target minus UAV, in the level heading frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import quad_dynamics as qd
import rewards as rw
from scenarios import EpisodeSet, EpisodeSource
from tag_camera import CameraConfig, TagDetector


@dataclass(frozen=True)
class EnvConfig:
    dt_s: float = 0.1                     # decision 2: control step (10 Hz, camera rate)
    x_tag_m: float = 1.5                  # decision 1: the tag plane; also the x distance the PD keeps
    d_ref_m: float = 1.5                  # decision 1: desired x distance UAV -> tag
    tag_center_z_m: float = 1.0           # decision 1: nominal tag centre height
    max_accel_mps2: float = 2.0           # decision 26: action scale, a = max_accel * (c_y, c_z)
    max_epsd_stps: int = 200              # decision (Table 2 lost): MaxEpsdStps, 20 s
    trmnl_sta_thrshld: tuple = (0.03, 0.05)  # decision: TrmnlStaThrshld (position m, velocity m/s), Alg. 3 line 6
    pos_filter_alpha: float = 0.7         # decision: alpha-beta tracker position gain
    vel_filter_beta: float = 0.3          # decision: alpha-beta tracker velocity gain
    acc_filter_alpha: float = 0.3         # decision: EMA weight of the finite-difference acceleration
    discount: float = 0.99                # must equal TD3Config.discount: prices the terminal endings
    exit_horizon_steps: int | None = None  # decision: an exit pays r_worst this many steps (None: for ever)
    action_history: int = 0               # decision: the last k actions appended to s_t (a delay remedy)
    state_history: int = 0                # the last k states (y, z, v_y, v_z) too: frame stacking

    def __post_init__(self):
        for name in ("action_history", "state_history"):
            k = getattr(self, name)
            if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
                raise ValueError(f"EnvConfig.{name} must be a non-negative integer, got {k!r}")


def state_dim(cfg: EnvConfig) -> int:
    """Length of the state vector s_t: (y, z, v_y, v_z), the last `action_history` actions and the last
    `state_history` states."""
    return STATE_DIM + ACTION_DIM * cfg.action_history + STATE_DIM * cfg.state_history


@dataclass(frozen=True)
class PDGains:
    """a = Kp e + Kd de/dt per axis (x, y, z), on the measured relative state; yaw rate = -Kp_yaw yaw."""
    kp: tuple = (1.0, 1.0, 1.0)           # decision: the paper's PD (gains lost), 1/s^2
    kd: tuple = (1.0, 1.0, 1.0)           # decision: 1/s (omega_n = 1 rad/s, zeta = 0.5)
    kp_yaw: float = 1.0                   # decision: 1/s


def check_discount(cfg: EnvConfig, learner_discount: float) -> None:
    """Raise ValueError unless a learner discounts as the env prices Algorithm 3's endings
    (EnvConfig.discount: an exit pays r_worst / (1 - gamma), a success r + gamma r_best / (1 - gamma))."""
    if learner_discount != cfg.discount:
        raise ValueError(f"the endings are priced with discount {cfg.discount} (EnvConfig.discount: an exit pays "
                         f"r_worst / (1 - gamma), a success r + gamma r_best / (1 - gamma)) but the learner "
                         f"discounts with {learner_discount}: make both the same")


# --------------------------------------------------------------------------- PD controller

def pd_accel(O: np.ndarray, gains: PDGains, cfg: EnvConfig, kp=None, kd=None) -> np.ndarray:
    """PD on the measured observation O_t (N, 9): commanded acceleration (N, 3).

    e = (x_rel - d_ref, y_rel, z_rel), de/dt = relative velocity; `kp`/`kd` (N, 3) override the gains per vehicle
    (used by the vectorised gain search).
    """
    kp = np.asarray(gains.kp if kp is None else kp)
    kd = np.asarray(gains.kd if kd is None else kd)
    e = O[:, 0:3] - np.array([cfg.d_ref_m, 0.0, 0.0])
    return kp * e + kd * O[:, 3:6]


def pd_action(O: np.ndarray, gains: PDGains, cfg: EnvConfig, kp=None, kd=None) -> np.ndarray:
    """The PD's y-z command expressed as a TD3 action in [-1, 1]^2, shape (N, 2)."""
    return np.clip(pd_accel(O, gains, cfg, kp, kd)[:, 1:] / cfg.max_accel_mps2, -1.0, 1.0)


# --------------------------------------------------------------------------- the paper's world

class NominalWorld:
    """The paper's world, TrackingEnv's world interface (its docstring): the model airframe
    (quad_dynamics) flies this step's command, the camera model (tag_camera) takes a frame every
    step, odometry is the true velocity.  It draws nothing of its own (the camera's draws are the env's)."""
    random, name = False, "nominal"

    def __init__(self, dt_s: float = 0.1, quad_cfg: qd.QuadConfig = qd.QuadConfig()):
        self.dt_s, self.quad_cfg = dt_s, quad_cfg

    def streams(self, seed_words: tuple) -> None:
        return None

    def build(self, n: int, streams, dt_s: float, quad_cfg: qd.QuadConfig, keys=None) -> "NominalWorld":
        return NominalWorld(dt_s, quad_cfg)

    def fly(self, quad: qd.QuadState, accel: np.ndarray, yaw_rate_cmd: np.ndarray) -> qd.QuadState:
        """One control step under the command (N, 3) and yaw rate (N,)."""
        return qd.step(quad, accel, yaw_rate_cmd, self.dt_s, self.quad_cfg)

    def camera_frame(self, camera: TagDetector, quad: qd.QuadState, tag: np.ndarray, step: int) -> tuple:
        """The frame of control step `step`: (measured (N, 3), detected (N,))."""
        return camera.measure(quad.pos, quad.roll, quad.pitch, quad.yaw, tag)

    def odometry(self, v_true: np.ndarray) -> np.ndarray:
        """The UAV's heading-frame velocity as its odometry reports it, (N, 3)."""
        return v_true


NOMINAL_WORLD = NominalWorld()


# --------------------------------------------------------------------------- environment

# The learner's side of the env (Sec. III.C-D): s_t = (y_rel, z_rel, vy_rel, vz_rel), a_t = (c_y, c_z) in [-1, 1]^2.
STATE_DIM, ACTION_DIM, MAX_ACTION = 4, 2, 1.0


class TrackingEnv:
    """N UAVs tracking N tags; Gymnasium-style API without requiring gymnasium.

    observation = state vector s_t = (y_rel, z_rel, vy_rel, vz_rel) (Sec. III.C), (N, 4); with
                  EnvConfig.action_history = k also the last k actions, newest first, (N, 4 + 2k), and
                  EnvConfig.state_history = j the last j states, newest first, (N, 4 + 2k + 4j)
    action      = (c_y, c_z) in [-1, 1]^2 (Sec. III.D), (N, 2); the PD flies x and yaw.
    info["O"]   = the 9-value observation O_t; also "detected", "true_rel", "success", "area_exceeded".

    Episodes come from `source` (scenarios.EpisodeSource) at each reset: an EpisodeSet
    (the same episodes every time) or training.Curriculum, which draws from the training
    distribution at the env's own step counter `env_steps` and sets the Algorithm 2 `stage`.
    Endings (Algorithm 3), decided on the simulator's ground truth:
      * success (fixed targets only): terminated, and pays the value of hovering
        on the target for ever, r + gamma * r_best / (1 - gamma), so ending early
        is never worse than staying;
      * leaving the area: terminated, and pays r_worst / (1 - gamma), the worst
        discounted return, so a free exit never beats staying;
      * MaxEpsdStps: truncated (bootstrap from the next state).
    info["reward_terms"] holds the components of each step reward (rewards.TERMS),
    so a stored transition can be priced again for another stage (`price`).
    There is no auto-reset: call reset() again.

    `world`, the world the UAVs fly in (default the paper's, `NominalWorld`; the ladder's: ladder.world), has
    `random` (whether it draws numbers of its own), `streams(seed_words)` (its generators) and `build(n, streams,
    dt_s, quad_cfg, keys)`, at each reset the batch's world, whose `fly(quad, accel, yaw_rate_cmd)`,
    `camera_frame(camera, quad, tag, step)` and `odometry(v_true)` the step delegates to. Seeding, the one
    convention: `rng` (episodes, the camera's noise and misses) is default_rng(s) of reset(seed=s), else of the
    constructor's seed; a world's streams are seeded by (s,) at reset(seed=s), else (seed, 1) by the constructor's
    seed, else by one word drawn from `rng` at the first reset, and run on over the resets that follow.
    `draw_keys` (N,) ints: vehicles with equal keys meet equal draws (the camera's and the world's), so the gain
    searches and paper_tests.score_batch fly every gain or policy on the same draws.
    """

    def __init__(self, n: int, source: EpisodeSource, agent: rw.AgentType | None = None,
                 env_cfg: EnvConfig = EnvConfig(), reward_cfg: rw.RewardConfig = rw.RewardConfig(),
                 quad_cfg: qd.QuadConfig = qd.QuadConfig(), camera_cfg: CameraConfig = CameraConfig(),
                 pd_gains: PDGains = PDGains(), max_steps: int | None = None, seed: int | None = None,
                 world=None, draw_keys=None):
        self.n, self.source = n, source
        self.env_steps = 0                              # steps since construction: the curriculum's clock
        self.agent = agent or rw.AGENTS["C"]
        self.cfg, self.reward_cfg, self.quad_cfg, self.camera_cfg = env_cfg, reward_cfg, quad_cfg, camera_cfg
        self.pd_gains = pd_gains
        self.max_steps = max_steps or env_cfg.max_epsd_stps
        self.stage = 3                                  # Algorithm 2 stage; the source sets it at reset
        self._action_shapes = ((n, ACTION_DIM),) + (((ACTION_DIM,),) if n == 1 else ())
        self.rng = np.random.default_rng(seed)          # episodes and camera noise; reset(seed=) reseeds
        self._r_worst, self._r_best = rw.reward_bounds(self.agent, reward_cfg)
        self.world_spec = NOMINAL_WORLD if world is None else world
        if not all(hasattr(self.world_spec, k) for k in ("random", "streams", "build")):
            raise ValueError(f"world must be a world (uavtrack.NominalWorld, or ladder.world(name) for the fidelity "
                             f"ladder's), got {world!r}")
        self.draw_keys = None if draw_keys is None else np.asarray(draw_keys)
        if draw_keys is not None and (self.draw_keys.shape != (n,) or self.draw_keys.dtype.kind not in "iu"):
            raise ValueError(f"draw_keys must be one int per UAV, shape ({n},); got {self.draw_keys.dtype} "
                             f"{self.draw_keys.shape}")
        self.world_streams = None if seed is None else self._streams((seed, 1))

    # Gymnasium-style API ------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
            self.world_streams = self._streams((seed,))
        self.episodes, self.stage = self.source.draw(self.rng, self.n, self.env_steps)     # Algorithm 2 stage
        if len(self.episodes) != self.n:
            raise ValueError(f"the episode source gave {len(self.episodes)} episodes for {self.n} UAVs")
        self.quad = qd.QuadState.hover(self.episodes.drone_start)
        self.t_s, self.steps = 0.0, 0
        self.camera = TagDetector(self.n, self.camera_cfg, self.rng, self.draw_keys)
        tag = self.episodes.targets.position(0.0)
        self.camera.reset(np.arange(self.n), tag - self.quad.pos)
        self.rel_pos = tag - self.quad.pos                # measured (first fix is exact)
        self.rel_vel = np.zeros((self.n, 3))
        self.rel_acc = np.zeros((self.n, 3))
        if self.world_spec.random and self.world_streams is None:   # unseeded: one word from the env's stream
            self.world_streams = self._streams((int(self.rng.integers(2 ** 63)),))
        self.world = self.world_spec.build(self.n, self.world_streams, self.cfg.dt_s, self.quad_cfg, self.draw_keys)
        self.prev_drone_vel = self.world.odometry(self._drone_vel_heading())
        self.last_detected = np.ones(self.n, bool)      # the first fix is a detection
        self.last_actions = np.zeros((self.n, 2 * self.cfg.action_history))   # newest first
        self.last_states = np.zeros((self.n, STATE_DIM * self.cfg.state_history))   # newest first; zeros before the start
        info = self._info(self.last_detected, tag - self.quad.pos)
        return self._state(), info

    def step(self, action: np.ndarray, active: np.ndarray | None = None):
        """One control step of every UAV; `active` (N,) bool: the UAVs whose step is a transition, the
        only ones the curriculum's clock `env_steps` counts (default all)."""
        action = np.asarray(action, float)
        if action.shape not in self._action_shapes:
            raise ValueError(f"an action must be {self.n} (c_y, c_z) pair(s), shape ({self.n}, 2); got "
                             f"shape {action.shape}: {np.array2string(action.ravel()[:6], precision=3)}")
        if not np.isfinite(action).all():
            raise ValueError(f"an action must be finite; got {np.array2string(action.ravel()[:6], precision=3)}")
        action = np.minimum(np.maximum(action.reshape(self.n, 2), -1.0), 1.0)
        cfg = self.cfg
        if cfg.state_history:                                       # the state this action was taken in
            self.last_states = np.concatenate([self._paper_state(), self.last_states[:, :-STATE_DIM]], axis=1)
        accel = pd_accel(self.observation(), self.pd_gains, cfg)    # PD owns x (and yaw below)
        accel[:, 1:] = cfg.max_accel_mps2 * action                  # TD3 (or the PD) owns y, z
        yaw_rate_cmd = -self.pd_gains.kp_yaw * self.quad.yaw
        self.quad = self.world.fly(self.quad, accel, yaw_rate_cmd)
        self.t_s += cfg.dt_s
        self.steps += 1
        self.env_steps += self.n if active is None else int(np.count_nonzero(active))
        tag = self.episodes.targets.position(self.t_s)
        meas, detected = self.world.camera_frame(self.camera, self.quad, tag, self.steps)
        self._estimate(meas, detected)
        self.last_detected = detected
        if cfg.action_history:
            self.last_actions = np.concatenate([action, self.last_actions[:, :-2]], axis=1)

        yz, v_yz, a_yz = self.rel_pos[:, 1:], self.rel_vel[:, 1:], self.rel_acc[:, 1:]
        terms = rw.reward_terms(yz, v_yz, a_yz, self.agent, self.reward_cfg)
        # Algorithm 3 (episode completion status), on the true relative state.
        true_rel = tag - self.quad.pos
        err_y, err_z = np.abs(true_rel[:, 1]), np.abs(true_rel[:, 2])
        pos_thr, vel_thr = cfg.trmnl_sta_thrshld
        if self.episodes.moving:                   # lines 15-24: a moving tag's episode never ends in success
            success = np.zeros(self.n, bool)
        else:                                      # lines 6-8: TrmnlStaStatus
            v = np.abs(self.quad.vel)
            success = (err_y < pos_thr) & (err_z < pos_thr) & (v[:, 1] < vel_thr) & (v[:, 2] < vel_thr)
        max_y, max_z = self.reward_cfg.max_rel_pos_m
        area_exceeded = (err_y > max_y) | (err_z > max_z)        # lines 9-11: FlgAreaExcd
        terminated = success | area_exceeded                     # lines 15-24: EpsdCmplt = terminated | truncated
        truncated = ~terminated & (self.steps >= self.max_steps)  # lines 12-14: MaxEpsdStps, a time limit
        info = self._info(detected, true_rel, success=success, area_exceeded=area_exceeded)
        info["reward_terms"] = terms
        return self._state(), self.price(terms, success, area_exceeded, self.stage), terminated, truncated, info

    def price(self, terms: np.ndarray, success: np.ndarray, area_exceeded: np.ndarray, stage: int) -> np.ndarray:
        """The (scaled, float32) reward of steps with these reward terms and endings, in an Algorithm 2 stage:
        the step reward, or the price of its ending (see the class docstring)."""
        g, r = self.cfg.discount, rw.stage_reward(terms, self.agent, stage, self.reward_cfg)
        k = self.cfg.exit_horizon_steps
        exit_return = self._r_worst / (1 - g) if k is None else self._r_worst * (1 - g ** k) / (1 - g)
        exit_return = self.reward_cfg.exit_price_factor * exit_return
        r = np.where(success, r + g * self._r_best / (1 - g), r)
        r = np.where(area_exceeded, exit_return, r)
        return (self.reward_cfg.reward_scale * r).astype(np.float32)

    # internals ------------------------------------------------------------------
    def _streams(self, seed_words: tuple):
        return self.world_spec.streams(seed_words) if self.world_spec.random else None

    def _estimate(self, meas: np.ndarray, detected: np.ndarray) -> None:
        """Relative position / velocity / acceleration estimate from the camera.

        An alpha-beta tracker: between frames the estimate is predicted with the
        UAV's own velocity change (its IMU odometry; the target is assumed to
        keep its velocity), and a detection corrects it by the finite-difference
        residual.  On a miss the camera's measurement holds its last value and
        the estimate coasts on the prediction.  Acceleration is the lightly
        filtered finite difference of the velocity estimate.
        """
        cfg, dt = self.cfg, self.cfg.dt_s
        v_drone = self.world.odometry(self._drone_vel_heading())
        vel_pred = self.rel_vel - (v_drone - self.prev_drone_vel)
        pos_pred = self.rel_pos + vel_pred * dt
        residual = np.where(detected[:, None], meas - pos_pred, 0.0)
        new_vel = vel_pred + (cfg.vel_filter_beta / dt) * residual
        self.rel_pos = pos_pred + cfg.pos_filter_alpha * residual
        a_raw = (new_vel - self.rel_vel) / dt
        self.rel_acc = self.rel_acc + cfg.acc_filter_alpha * (a_raw - self.rel_acc)
        self.rel_vel, self.prev_drone_vel = new_vel, v_drone

    def _drone_vel_heading(self) -> np.ndarray:
        """The UAV's own velocity in the heading frame, (N, 3)."""
        return qd.to_heading(self.quad.vel, self.quad.yaw)

    def observation(self) -> np.ndarray:
        """O_t (Sec. III.C): relative position, velocity, acceleration in x, y, z, (N, 9)."""
        return np.concatenate([self.rel_pos, self.rel_vel, self.rel_acc], axis=1)

    def _paper_state(self) -> np.ndarray:
        return np.concatenate([self.rel_pos[:, 1:], self.rel_vel[:, 1:]], axis=1)

    def _state(self) -> np.ndarray:
        """s_t = (y_rel, z_rel, vy_rel, vz_rel), (N, 4), then the last action_history actions (N, 2k) and the
        last state_history states (N, 4k), each newest first."""
        return np.concatenate([self._paper_state(), self.last_actions, self.last_states], axis=1).astype(np.float32)

    def _info(self, detected, true_rel, success=None, area_exceeded=None) -> dict:
        z = np.zeros(self.n, bool)
        return {"O": self.observation(), "detected": detected, "true_rel": true_rel,
                "success": z if success is None else success,
                "area_exceeded": z if area_exceeded is None else area_exceeded}


# --------------------------------------------------------------------------- evaluation

def evaluate(policy, episodes: EpisodeSet, steps: int, seed: int, record: bool = False, **env_kwargs) -> dict:
    """Fly `policy(s (N, 4), O (N, 9)) -> action (N, 2)` on all episodes at once.

    Test metric (Sec. IV): E_y, E_z = RMS of the true y and z tracking error over the episode, in cm
    (also the measured error).  Tests run the full horizon (no success ending).  A UAV that leaves the
    area has lost the target: from its exit step on, both axes count at the area bound (MaxRelPos,
    100 cm in y, 80 cm in z), the largest error a UAV still in the area can have, so losing the target
    never scores better than tracking it.  For other readings of the metric (protocols.py): the scored
    errors of every step, "err" and "err_meas" (steps, N, 2) in m, and "success_step" (N,), the step of
    the first Algorithm 3 terminal state in the area (0: never; fixed targets only).

    `env_kwargs` go to TrackingEnv, e.g. world= a world of the fidelity ladder (ladder.world(name)), whose draws
    are seeded by `seed` as well.  A policy with a `reset(n)` method (a stateful controller, e.g. PIDPolicy's
    integrator) is reset first.
    """
    env = TrackingEnv(len(episodes), episodes, max_steps=steps, **env_kwargs)
    s, info = env.reset(seed=seed)
    n = len(episodes)
    if hasattr(policy, "reset"):
        policy.reset(n)
    alive = np.ones(n, bool)
    success_step = np.zeros(n, int)                 # the step (1, 2, ...) of the first success in the area; 0: none
    err_true = np.zeros((steps, n, 2))
    err_meas = np.zeros((steps, n, 2))
    bound = np.asarray(env.reward_cfg.max_rel_pos_m, float)          # (2,): y, z
    series = []                                     # per step, with record: what happened, what E_y, E_z count
    for k in range(steps):
        s, _, terminated, _, info = env.step(policy(s, info["O"]))
        alive &= ~info["area_exceeded"]
        success_step = np.where((success_step == 0) & alive & info["success"], k + 1, success_step)
        err_true[k] = np.where(alive[:, None], info["true_rel"][:, 1:], bound)
        err_meas[k] = np.where(alive[:, None], info["O"][:, 1:3], bound)
        if record:
            series.append(dict(t_s=env.t_s, true_rel=info["true_rel"][:, 1:].copy(), meas_rel=info["O"][:, 1:3].copy(),
                               scored=err_true[k].copy(), detected=info["detected"].copy(),
                               tag=env.episodes.targets.position(env.t_s)[:, 1:], drone=env.quad.pos[:, 1:].copy()))
    rms = lambda e: 100.0 * np.sqrt(np.mean(e ** 2, axis=0))    # (n, 2), cm
    out = {"E": rms(err_true), "E_meas": rms(err_meas), "exited": ~alive,
           "err": err_true, "err_meas": err_meas, "success_step": success_step}
    if record:
        out["series"] = {key: np.asarray([row[key] for row in series]) for key in series[0]}
    return out


def pd_policy(gains: PDGains, cfg: EnvConfig = EnvConfig()):
    return lambda s, O: pd_action(O, gains, cfg)
