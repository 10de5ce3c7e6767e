"""UAVTrack-v0: the paper's task as a Gymnasium environment, with the paper's curriculum inside,
so that any RL library can train on exactly this task and be scored on exactly the paper's tests.

    import gymnasium, uavtrack_gym                    # importing uavtrack_gym registers UAVTrack-v0
    env = gymnasium.make("UAVTrack-v0", agent="MLAE", training="F")

`UAVTrackEnv` is one UAV (Gymnasium's single-env API, passes gymnasium.utils.env_checker.check_env);
`UAVTrackBatch` is n UAVs in one vectorised simulation, episodes in lockstep (see its docstring);
`gymnasium.make_vec("UAVTrack-v0", num_envs=n)` gives Gymnasium's SyncVectorEnv of n independent
`UAVTrackEnv`s (auto-reset; each sub-env's curriculum counts its own steps).  Both are thin layers
over `uavtrack.TrackingEnv`: a rollout through them is bit-identical to one through it.

What the environment owns, so that a learner needs nothing of `training.train`:
  * the schedule: a `training.Curriculum` of the TrainConfig, as `train` builds it,
    on the env's own step counter: FM's switch to moving targets and Algorithm 2's stage, both at
    episode starts; the stage clock runs over the TD3 phase (the steps after pd_explr_stps);
  * the reward: Eq. (1)-(7) for the agent type (Table 4), scaled by `reward_scale`, with
    Algorithm 3's endings priced with the declared `discount`; `check_discount(gamma)` raises if
    a learner discounts otherwise (a success or exit would be mispriced);
  * PD-boosted exploration (Algorithm 1): for the first `pd_explr_stps` steps (`exploring`) the
    paper's learner flies `pd_explore(info["O"], rng)`, the PD with Gaussian noise, and only
    fills its replay buffer; `info["O"]` (the 9-value observation O_t) is in every reset and step.
The paper's tests: `paper_tests.score(policy)`.
"""
from __future__ import annotations

import dataclasses
import warnings

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector.utils import batch_space

import ladder
import rewards as rw
import tag_camera
import training as trn
import uavtrack as ut

# Observation bounds (docs/gym.md derives them and says how they were checked): the estimate of
# (y, z) may pass the area by one step of travel plus the estimator's error, and |v| stays below what a
# 2 m/s^2 command reaches across the area plus the tag's own motion.  An estimate past the bounds is
# clipped to them, with a warning.
AREA_MARGIN_M = 0.5
SPEED_BOUND_MPS = 4.0


def observation_high(reward_cfg: rw.RewardConfig = rw.RewardConfig(), action_history: int = 0,
                     state_history: int = 0) -> np.ndarray:
    """Upper bounds of (y, z, v_y, v_z), of the last `action_history` actions (1 each) and of the last
    `state_history` states (as the state's); the lower bounds are their negatives, float32."""
    y_m, z_m = reward_cfg.max_rel_pos_m
    state = [y_m + AREA_MARGIN_M, z_m + AREA_MARGIN_M, SPEED_BOUND_MPS, SPEED_BOUND_MPS]
    return np.array(state + [1.0] * (2 * action_history) + state * state_history, np.float32)


# --------------------------------------------------------------------------- the picture (render_mode="rgb_array")

CAMERA_PANEL_PX = (240, 320)             # (height, width): the camera image at half its 480 x 640 resolution
VIEW_PANEL_PX = 240                      # the y-z view: a square of this side
VIEW_HALF_M = 1.6                        # ... showing +-1.6 m about the tag's nominal centre
SKY, TAG, HUD, UAV, AREA = (205, 222, 240), (25, 25, 25), (250, 250, 250), (31, 119, 180), (170, 170, 170)
SEEN, MISSED = (44, 160, 44), (214, 39, 40)


def _convex_mask(shape: tuple, corners: np.ndarray) -> np.ndarray:
    """Pixels (rows, cols) inside the convex polygon `corners` (K, 2) of (col, row) points."""
    rows, cols = np.mgrid[0:shape[0], 0:shape[1]] + 0.5
    side = []
    for (x0, y0), (x1, y1) in zip(corners, np.roll(corners, -1, axis=0)):
        side.append((x1 - x0) * (rows - y0) - (y1 - y0) * (cols - x0))
    side = np.stack(side)
    return (side >= 0).all(axis=0) | (side <= 0).all(axis=0)


def frame(env: ut.TrackingEnv, i: int = 0, trail: np.ndarray | None = None) -> np.ndarray:
    """UAV i of a TrackingEnv as a picture, (240, 560, 3) uint8: on the left its camera image (the
    tag where the pinhole model puts it, the aim point, and the detection flag: green = the tag
    was detected this frame, red = missed); on the right the y-z plane seen from behind the UAV
    (y to the left, as in the image): the tag, the UAV (with `trail` (K, 2), its past (y, z)),
    and the area around the tag that Algorithm 3 ends the episode outside of."""
    h, w = CAMERA_PANEL_PX
    cam = np.empty((h, w, 3), np.uint8)
    cam[:] = SKY
    q, tag = env.quad, env.episodes.targets.position(env.t_s)
    uv, front = tag_camera.tag_corner_pixels(q.pos[i:i + 1], q.roll[i:i + 1], q.pitch[i:i + 1], q.yaw[i:i + 1],
                                             tag[i:i + 1], env.camera_cfg)
    if front.all():
        cam[_convex_mask((h, w), uv[0] * (w / env.camera_cfg.image_w_px))] = TAG
    cam[h // 2, w // 2 - 8:w // 2 + 9] = HUD
    cam[h // 2 - 8:h // 2 + 9, w // 2] = HUD
    cam[6:20, 6:20] = SEEN if env.last_detected[i] else MISSED
    view = np.empty((VIEW_PANEL_PX, VIEW_PANEL_PX, 3), np.uint8)
    view[:] = HUD
    centre = np.array([0.0, env.cfg.tag_center_z_m])
    px = lambda yz: np.stack([(VIEW_HALF_M - (yz[..., 0] - centre[0])) / (2 * VIEW_HALF_M) * VIEW_PANEL_PX,
                              (VIEW_HALF_M - (yz[..., 1] - centre[1])) / (2 * VIEW_HALF_M) * VIEW_PANEL_PX], -1)
    y_m, z_m = env.reward_cfg.max_rel_pos_m
    box = px(tag[i, 1:] + np.array([[y_m, z_m], [-y_m, z_m], [-y_m, -z_m], [y_m, -z_m]]))
    c0, r0 = np.clip(box.min(axis=0).astype(int), 0, VIEW_PANEL_PX - 1)
    c1, r1 = np.clip(box.max(axis=0).astype(int), 0, VIEW_PANEL_PX - 1)
    view[r0, c0:c1 + 1] = view[r1, c0:c1 + 1] = AREA
    view[r0:r1 + 1, c0] = view[r0:r1 + 1, c1] = AREA
    half = 0.5 * env.camera_cfg.tag_side_m
    view[_convex_mask(view.shape[:2], px(tag[i, 1:] + half * np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]])))] = TAG
    rows, cols = np.mgrid[0:VIEW_PANEL_PX, 0:VIEW_PANEL_PX] + 0.5
    for yz in [] if trail is None else trail:
        c, r = px(np.asarray(yz))
        view[(cols - c) ** 2 + (rows - r) ** 2 <= 2.0] = tuple(int(v + (255 - v) * 0.6) for v in UAV)
    c, r = px(q.pos[i, 1:])
    view[(cols - c) ** 2 + (rows - r) ** 2 <= 36.0] = UAV
    return np.concatenate([cam, view], axis=1)


class _Task:
    """What both forms share: the TrackingEnv of the paper's task and the functions a learner needs."""

    def _build(self, n: int, agent: str, training: str, total_steps: int | None, pd_explr_stps: int | None,
               discount: float | None, reward_scale: float | None, train_cfg: trn.TrainConfig,
               env_cfg: ut.EnvConfig, reward_cfg: rw.RewardConfig, fidelity=None) -> None:
        agent_type = trn.agent_of(agent)
        for name, value, ok, need in (      # total_steps and pd_explr_stps: TrainConfig checks them
                ("discount", discount, lambda v: 0 < v < 1, "in (0, 1)"),
                ("reward_scale", reward_scale, lambda v: v > 0, "positive")):
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float, np.number))
                                      or not np.isfinite(value) or not ok(value)):
                raise ValueError(f"{name} must be {need}, got {value!r}")
        if total_steps is not None:     # as run_experiments --steps: PDExplrStps at most a quarter of it
            train_cfg = train_cfg.with_budget(total_steps)
        if pd_explr_stps is not None:
            train_cfg = dataclasses.replace(train_cfg, pd_explr_stps=pd_explr_stps)
        # the world: a name of ladder.names(), a ladder.fidelity.Fidelity or a ladder.World (raises on a bad name)
        self.world = ladder.world(train_cfg.fidelity if fidelity is None else fidelity)
        if fidelity is not None:
            train_cfg = dataclasses.replace(train_cfg, fidelity=self.world.name)
        if discount is not None:
            env_cfg = dataclasses.replace(env_cfg, discount=discount)
        if reward_scale is not None:
            reward_cfg = dataclasses.replace(reward_cfg, reward_scale=reward_scale)
        self.agent, self.training, self.train_cfg = agent_type, training, train_cfg
        self.curriculum = trn.Curriculum(training, train_cfg, env_cfg)    # raises on a training other than F/FM
        self.tracking_env = ut.TrackingEnv(n, self.curriculum, self.agent, env_cfg, reward_cfg, world=self.world)
        self.discount, self.reward_scale = env_cfg.discount, reward_cfg.reward_scale
        self.pd_explr_stps, self.pd_explr_noise = train_cfg.pd_explr_stps, train_cfg.pd_explr_noise
        self._high = observation_high(reward_cfg, env_cfg.action_history, env_cfg.state_history)
        self._warned = False

    @property
    def env_steps(self) -> int:
        """The curriculum's clock: transitions since construction."""
        return self.tracking_env.env_steps

    @property
    def stage(self) -> int:
        """Algorithm 2 stage of the current episodes (set by the curriculum at each reset)."""
        return self.tracking_env.stage

    @property
    def exploring(self) -> bool:
        """Algorithm 1: the paper's learner flies the PD (pd_explore) for the first pd_explr_stps steps."""
        return self.env_steps < self.pd_explr_stps

    def check_discount(self, discount: float) -> None:
        """Raise ValueError unless a learner's discount is the one the endings are priced with
        (make the environment with discount= the learner's)."""
        ut.check_discount(self.tracking_env.cfg, discount)

    def pd_action(self, O: np.ndarray) -> np.ndarray:
        """The PD's y-z command as an action in [-1, 1]^2 from the observation O_t (info["O"]),
        (9,) -> (2,) or (N, 9) -> (N, 2): uavtrack.pd_action with the env's gains."""
        O = np.asarray(O, float)
        a = ut.pd_action(O.reshape(-1, 9), self.tracking_env.pd_gains, self.tracking_env.cfg)
        return a.reshape(O.shape[:-1] + (2,))

    def pd_explore(self, O: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Algorithm 1's PD-boosted exploration action: the PD plus Gaussian noise (pd_explr_noise), clipped,
        exactly as training.train draws it (with train's rng, np.random.default_rng([seed, 1]))."""
        a = self.pd_action(O)
        return np.clip(a + rng.normal(0, self.pd_explr_noise, a.shape), -1, 1)

    def _observe(self, s: np.ndarray, counts: np.ndarray | bool = True) -> np.ndarray:
        """s clipped to the declared bounds; warns (once) if an observation that `counts` (is part of a
        transition) was past them."""
        out = np.clip(s, -self._high, self._high)
        past = np.any(out != s, axis=-1) & counts
        if not self._warned and np.any(past):
            self._warned = True
            warnings.warn(f"an observation {s[past].reshape(-1, len(self._high))[0].tolist()} left the declared bounds "
                          f"{self._high.tolist()} and was clipped (uavtrack_gym: observation bounds); "
                          "warned once per environment")
        return out


class UAVTrackEnv(_Task, gymnasium.Env):
    """One UAV tracking the tag: the paper's task (Sec. III) as a Gymnasium environment.

    observation  s_t = (y, z, v_y, v_z) relative to the tag, estimated (m, m/s), float32 Box
    action       a_t = (c_y, c_z) in [-1, 1]^2, times 2 m/s^2; the PD flies x and yaw
    reward       agent's Eq. (1)-(7) reward at the curriculum's stage, scaled; endings priced (Algorithm 3)
    terminated   success on a fixed target, or leaving the area; truncated: MaxEpsdStps (200 steps)
    info         "O" (9,), "detected", "true_rel" (3,), "success", "area_exceeded", "stage", "moving";
                 after a step also "reward_terms" (6,), the parts of the reward (rewards.TERMS)
    fidelity     a world of the fidelity ladder (a name of ladder.names(), a Fidelity or a ladder.World) to
                 train in (default: train_cfg.fidelity, "nominal"); env_cfg.action_history = k appends the
                 last k actions to the observation and state_history = j the last j states (4 + 2k + 4j values)
    Episodes come from the curriculum (reset options are not used); `reset(seed=)` seeds np_random,
    which draws the episodes and the camera's noise.  The defaults are the paper's run: 20 000 steps,
    5 000 of PD exploration; `total_steps` alone also sets pd_explr_stps = min(5 000, total_steps / 4).
    """
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, agent: str = "MLAE", training: str = "F", total_steps: int | None = None,
                 pd_explr_stps: int | None = None, discount: float | None = None, reward_scale: float | None = None,
                 train_cfg: trn.TrainConfig = trn.TrainConfig(), env_cfg: ut.EnvConfig = ut.EnvConfig(),
                 reward_cfg: rw.RewardConfig = rw.RewardConfig(), render_mode: str | None = None, fidelity=None):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.render_mode = render_mode
        self._build(1, agent, training, total_steps, pd_explr_stps, discount, reward_scale, train_cfg, env_cfg,
                    reward_cfg, fidelity)
        self.observation_space = spaces.Box(-self._high, self._high, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self._ended = True
        self._trail = []

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        s, info = self.tracking_env.reset(seed=seed)    # seeds the env's generator and its world's streams
        self._np_random = self.tracking_env.rng         # one generator: Gymnasium's is the env's (its seed kept)
        self._ended = False
        self._trail = []
        return self._observe(s[0]), self._info(info)

    def render(self) -> np.ndarray | None:
        """render_mode "rgb_array": the camera image and the y-z view of the current step (`frame`)."""
        if self.render_mode is None:
            return None
        self._trail = (self._trail + [self.tracking_env.quad.pos[0, 1:].copy()])[-40:]
        return frame(self.tracking_env, 0, np.array(self._trail[:-1]))

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self._ended:
            raise RuntimeError("the episode has ended: call reset()")
        s, r, terminated, truncated, info = self.tracking_env.step(action)
        self._ended = bool(terminated[0] or truncated[0])
        out = self._info(info)
        out["reward_terms"] = info["reward_terms"][0]
        return self._observe(s[0]), float(r[0]), bool(terminated[0]), bool(truncated[0]), out

    def _info(self, info: dict) -> dict:
        return {"O": info["O"][0], "detected": bool(info["detected"][0]), "true_rel": info["true_rel"][0],
                "success": bool(info["success"][0]), "area_exceeded": bool(info["area_exceeded"][0]),
                "stage": self.stage, "moving": bool(self.tracking_env.episodes.moving)}


class UAVTrackBatch(_Task):
    """n UAVs in one vectorised simulation (uavtrack.TrackingEnv(n)): the fast way to collect
    experience, with Gymnasium's vector shapes (num_envs, single_observation_space, batched
    observation_space and action_space; reward, terminated, truncated (n,); info of (n, ...) arrays).

    Unlike a Gymnasium vector env, the n episodes run in lockstep: reset() starts n episodes drawn
    from the curriculum together; a UAV whose episode has ended keeps being simulated, but its
    steps are not transitions: info["active"] (n,) marks the UAVs whose episode was running
    before this step, the only ones to store (the others report reward 0 and no ending, and do not
    advance the curriculum's clock).  When every episode has ended (`done`, at MaxEpsdStps at the
    latest) call reset().  For independent auto-reset, use gymnasium.make_vec (module docstring).
    """
    metadata = {"render_modes": []}

    def __init__(self, num_envs: int, agent: str = "MLAE", training: str = "F", total_steps: int | None = None,
                 pd_explr_stps: int | None = None, discount: float | None = None, reward_scale: float | None = None,
                 train_cfg: trn.TrainConfig = trn.TrainConfig(), env_cfg: ut.EnvConfig = ut.EnvConfig(),
                 reward_cfg: rw.RewardConfig = rw.RewardConfig(), fidelity=None):
        trn.check_count("num_envs", num_envs)
        self.num_envs = num_envs
        self._build(num_envs, agent, training, total_steps, pd_explr_stps, discount, reward_scale, train_cfg,
                    env_cfg, reward_cfg, fidelity)
        self.single_observation_space = spaces.Box(-self._high, self._high, dtype=np.float32)
        self.single_action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.np_random: np.random.Generator | None = None
        self._active = np.zeros(num_envs, bool)

    @property
    def done(self) -> bool:
        """Every episode of the batch has ended: reset() next."""
        return not self._active.any()

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        s, info = self.tracking_env.reset(seed=seed)    # seeds the env's generator and its world's streams
        self.np_random = self.tracking_env.rng          # the same stream as Gymnasium's seeding
        self._active = np.ones(self.num_envs, bool)
        return self._observe(s), self._info(info, self._active.copy())

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        if self.done:
            raise RuntimeError("every episode of the batch has ended: call reset()")
        active = self._active.copy()
        s, r, terminated, truncated, info = self.tracking_env.step(actions, active)   # the clock counts transitions only
        r, terminated, truncated = np.where(active, r, 0).astype(np.float32), terminated & active, truncated & active
        self._active = active & ~(terminated | truncated)
        out = self._info(info, active)
        out["reward_terms"] = info["reward_terms"]
        return self._observe(s, counts=active), r, terminated, truncated, out

    def _info(self, info: dict, active: np.ndarray) -> dict:
        keys = ("O", "detected", "true_rel", "success", "area_exceeded")
        return {**{k: info[k] for k in keys}, "active": active, "stage": self.stage,
                "moving": bool(self.tracking_env.episodes.moving)}


if "UAVTrack-v0" not in gymnasium.registry:
    gymnasium.register("UAVTrack-v0", entry_point="uavtrack_gym:UAVTrackEnv")
