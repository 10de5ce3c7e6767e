"""The paper's test protocol as configuration: each reading of the words Sec. IV gives its tests in.

The paper reports its tests (Tables 5-7) without the test itself: how the error is accumulated, where
the UAV starts, the test square, what "blinking" is, how long an episode lasts.  Every verdict rests on
these choices, so each is a field of `Protocol`, with the sentence it reads.  `NOMINAL` is the test of
decisions 19-23 (docs/decisions.md), bit for bit: `paper_tests.score` with it gives the rows it gave
before the protocol was configurable (tested).  `PROTOCOLS` names the readings the studies use; the
ones fitted to the paper's PD row come from `python -m experiments.calibration`
(results/calibration/summary.md).

A protocol decides a scenario's episodes (`episodes`), its length (`steps`), the world it is flown in
(`fidelity`: a camera that blinks), the paper's PD (`pd_gains`) and the score of each episode
(`score`, from the errors uavtrack.evaluate records at every step).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import ladder
import scenarios as sc
from uavtrack import PDGains

# Sec. IV: "the accumulated error on the y axis, which is named as E_y ... They both indicate the
# accumulated root mean square error."  Each reading, per axis, over the steps an episode counts:
METRICS = {
    "rms": "sqrt(mean e^2), cm: the root mean square over the episode (decision 23)",
    "root_sum_sq": "sqrt(sum e^2), cm: the root of the accumulated squares",
    "sum_abs": "sum |e| over the control steps, cm",
    "sum_abs_dt": "sum |e| dt, cm s: the accumulated error as a time integral",
}
ERRORS = ("true", "measured")       # the simulator's error, or the estimator's (what the state vector holds)
STARTS = ("offset", "rp")           # where a test UAV starts: around the tag, or the RP starts in turn


@dataclass(frozen=True)
class Protocol:
    """One reading of the paper's tests; the defaults are the nominal test (decisions 19-23)."""
    # The metric (Sec. IV, above).
    metric: str = "rms"
    error: str = "true"                     # Sec. IV, "the error on the y axis": of the truth or of the estimate
    # Where the UAV starts.  Sec. IV: "For training, the set of initial random positions was selected with
    # N = 9" (RP); the test's starts are not given.  "offset": around the tag (scenarios.scenario_episodes);
    # "rp": the nine RP starts in turn, as DsrdDronePos in Algorithm 1.
    fixed_starts: str = "offset"
    fixed_start_m: float = sc.FIXED_START_M  # "offset" fixed starts: within +- this of the tag (y, z)
    square_starts: str = "offset"           # the square test's starts ("offset": near the tag's first corner)
    blinking_starts: str = "offset"         # the blinking test's starts
    # Sec. III.E: "the episode ends with ... one of three conditions in the fixed target, namely entering
    # the inner area of a square surrounding the target" (Algorithm 3, lines 6-7 and 15-17): a fixed test
    # episode that reaches the terminal state may end there, and accumulate no more error.
    fixed_ends_on_success: bool = False
    # Sec. IV.B, "the target that moves along a square trajectory": side and speed not given (the FM
    # training squares have "a diameter of 0.5, 1 and 1.5 meters").
    square_side_m: float = sc.SQUARE_TEST["side_m"]
    square_speed_mps: float = sc.SQUARE_TEST["speed_mps"]
    # Sec. IV.C: "the target moves in a disconnected way" (the tag jumps, +- (y, z) every period), and
    # "the frequent sensor failure that occurs because of the reduced quality of the UAV camera" (the
    # camera sees nothing for blink_camera_off_s at the start of every period; 0: it never blinks).
    blink_jump_m: tuple = sc.BLINK_JUMP_M
    blink_period_s: float = sc.BLINK_PERIOD_S
    blink_camera_off_s: float = 0.0
    # MaxEpsdStps (Table 2) did not survive: the length of each test, in control steps.
    fixed_steps: int = sc.TEST_STEPS["fixed"]
    square_steps: int = sc.TEST_STEPS["square"]
    blinking_steps: int = sc.TEST_STEPS["blinking"]
    # Decision 19: the paper's PD's gains are lost.  Its y-z gains (the PD baseline only: the PD that flies
    # x and yaw for every agent keeps PDGains()).
    pd_kp: float = 1.0
    pd_kd: float = 1.0

    def __post_init__(self):
        choices = {"metric": tuple(METRICS), "error": ERRORS, "fixed_starts": STARTS, "square_starts": STARTS,
                   "blinking_starts": STARTS}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"unknown {name} {getattr(self, name)!r}; expected one of {', '.join(allowed)}")
        for name in ("fixed_steps", "square_steps", "blinking_steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise ValueError(f"{name} must be a positive number of control steps, got {v!r}")
        positive = ("fixed_start_m", "square_side_m", "square_speed_mps", "blink_period_s", "pd_kp", "pd_kd")
        for name in positive:
            if not np.isfinite(getattr(self, name)) or getattr(self, name) <= 0:
                raise ValueError(f"{name} must be a positive finite number, got {getattr(self, name)!r}")
        if len(self.blink_jump_m) != 2 or not all(np.isfinite(j) and j >= 0 for j in self.blink_jump_m):
            raise ValueError(f"blink_jump_m must be two non-negative (y, z) half-ranges in m, got {self.blink_jump_m!r}")
        if not 0 <= self.blink_camera_off_s <= self.blink_period_s:
            raise ValueError(f"blink_camera_off_s must lie in [0, blink_period_s = {self.blink_period_s}], "
                             f"got {self.blink_camera_off_s!r}")

    def steps(self, scenario: str) -> int:
        return {"fixed": self.fixed_steps, "square": self.square_steps, "blinking": self.blinking_steps}[scenario]

    def episodes(self, scenario: str, n: int, cfg: sc.World) -> sc.EpisodeSet:
        """The scenario's n test episodes, seeded by scenarios.TEST_SEEDS (the same for every agent), drawn
        as scenarios.scenario_episodes draws them, under this reading.  Starts "rp": episode i starts at
        the RP start i mod 9 (the offsets are still drawn, so the blinking jumps stay those of "offset")."""
        if scenario not in sc.TEST_SEEDS:
            raise ValueError(f"unknown scenario {scenario!r}; expected fixed, square or blinking")
        rng = np.random.default_rng(sc.TEST_SEEDS[scenario])
        if scenario == "fixed":
            eps = sc.fixed_test_episodes(rng, n, cfg, self.fixed_start_m)
        else:
            offset = sc.moving_test_offsets(rng, n)
            eps = (sc.square_episodes(np.full(n, self.square_side_m), self.square_speed_mps, offset, cfg)
                   if scenario == "square" else
                   sc.blinking_episodes(sc.blink_jumps(rng, n, self.blinking_steps, tuple(self.blink_jump_m),
                                                       self.blink_period_s, cfg.dt_s), offset, cfg, self.blink_period_s))
        starts = {"fixed": self.fixed_starts, "square": self.square_starts, "blinking": self.blinking_starts}[scenario]
        if starts == "rp":
            eps.drone_start = sc.rp_starts()[np.arange(n) % len(sc.rp_starts())]
        return eps

    def world(self, scenario: str, world="nominal") -> ladder.World:
        """The world a scenario is flown in: `world` (ladder.world's: a name, a Fidelity, a World), with the
        blinking camera on the blinking test.  A world drawn per batch cannot carry it (refused)."""
        world = ladder.world(world)
        if scenario != "blinking" or not self.blink_camera_off_s:
            return world
        if not hasattr(world, "blinking"):
            raise ValueError(f"a blinking camera needs a world of the ladder (ladder.World), not {world!r}")
        return world.blinking(self.blink_period_s, self.blink_camera_off_s)

    def pd_gains(self) -> PDGains:
        """The paper's PD under this reading: PDGains() with the y-z gains pd_kp, pd_kd."""
        base = PDGains()
        return PDGains(kp=(base.kp[0], self.pd_kp, self.pd_kp), kd=(base.kd[0], self.pd_kd, self.pd_kd),
                       kp_yaw=base.kp_yaw)

    def score(self, res: dict, scenario: str, dt_s: float) -> tuple:
        """(E, E_meas), each (N, 2) in the metric's unit: the episodes of uavtrack.evaluate's `res` scored
        by this reading (E: of the `error` it reads; E_meas: of the estimator's, always)."""
        counted = None
        if scenario == "fixed" and self.fixed_ends_on_success:
            steps = res["err"].shape[0]
            counted = np.where(res["success_step"] > 0, res["success_step"], steps)
        e_meas = accumulated(res["err_meas"], counted, self.metric, dt_s)
        e = e_meas if self.error == "measured" else accumulated(res["err"], counted, self.metric, dt_s)
        return e, e_meas


def accumulated(err: np.ndarray, counted, metric: str, dt_s: float) -> np.ndarray:
    """An episode's error per axis in cm, (N, 2), from its errors at every step `err` (steps, N, 2) in m,
    counting the first `counted` (N,) steps of each episode (None: all) by `metric` (METRICS)."""
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; expected one of {', '.join(METRICS)}")
    if counted is None and metric == "rms":
        return 100.0 * np.sqrt(np.mean(err ** 2, axis=0))        # decision 23, as uavtrack.evaluate's E
    steps = err.shape[0]
    counted = np.full(err.shape[1], steps) if counted is None else np.asarray(counted)
    mask = (np.arange(steps)[:, None] < counted[None, :])[:, :, None]          # (steps, N, 1)
    sq, ab = np.sum(np.where(mask, err ** 2, 0.0), axis=0), np.sum(np.where(mask, np.abs(err), 0.0), axis=0)
    return 100.0 * {"rms": lambda: np.sqrt(sq / counted[:, None]), "root_sum_sq": lambda: np.sqrt(sq),
                    "sum_abs": lambda: ab, "sum_abs_dt": lambda: ab * dt_s}[metric]()


NOMINAL = Protocol()

# The named readings.  The fitted ones are the search's best under each rule of experiments.calibration
# (RULES; results/calibration/summary.md): each is the protocol that fits the paper's PD row best among the
# readings the rule allows (tested against the committed search).
_RP = dict(metric="root_sum_sq", fixed_starts="rp", square_starts="rp", square_side_m=0.5, pd_kp=0.5)
PROTOCOLS = {
    "nominal": NOMINAL,
    # the best fit of all: a camera blind 1 s in every 1.5 s on a tag that stays, the estimate's error
    "pd_fit": Protocol(**_RP, error="measured", blink_jump_m=(0.0, 0.0), blink_period_s=1.5, blink_camera_off_s=1.0,
                       fixed_steps=300, square_steps=400),
    # the best the paper's sentences support one by one (experiments.calibration.text_supported)
    "pd_fit_text": Protocol(**_RP, blink_jump_m=(0.1, 0.075), blink_camera_off_s=1.0, fixed_steps=300,
                            square_steps=400, blinking_steps=200),
    # the best accumulating |e| dt instead
    "pd_fit_sum_abs_dt": Protocol(**dict(_RP, metric="sum_abs_dt"), error="measured", fixed_ends_on_success=True,
                                  square_speed_mps=0.4, blink_jump_m=(0.2, 0.15), blinking_steps=200, pd_kd=2.0),
    # the best keeping the nominal fixed-test starts (within +-0.5 m of the tag)
    "pd_fit_offset": Protocol(metric="root_sum_sq", error="measured", square_side_m=1.5, square_speed_mps=0.4,
                              blink_jump_m=(0.2, 0.15), fixed_steps=300, square_steps=400, blinking_steps=200,
                              pd_kp=0.5, pd_kd=2.0),
}


def resolve(protocol) -> Protocol:
    """A Protocol, or the name of one (PROTOCOLS); anything else raises ValueError naming the known ones."""
    if isinstance(protocol, Protocol):
        return protocol
    if isinstance(protocol, str) and protocol in PROTOCOLS:
        return PROTOCOLS[protocol]
    raise ValueError(f"unknown test protocol {protocol!r}: use a protocols.Protocol or one of {', '.join(PROTOCOLS)}")
