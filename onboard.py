"""The tracker on board: a trained policy flown from its card alone, with numpy and the standard library.

`python run_experiments.py --export RUN --to DIR` writes DIR/actor.npz (the actor's weights), DIR/policy.json
(the card: what goes in, in which frame and unit, the estimator, the history, the action's clip and scale, the
PD that flies x and yaw, the training range and the errors measured) and DIR/POLICY.md.  Copy this file and
DIR to the companion computer; no torch, no repository:

    import onboard
    loop = onboard.Loop(onboard.load("DIR"))
    every control period (the card's control.dt_s, 0.1 s):
        cmd = loop.step(tag, velocity, yaw)     # tag: (3,) m, or None on a missed frame
        cmd.accel_mps2                          # (x, y, z) m/s^2, heading frame; cmd.yaw_rate_radps

Per tick, exactly as the simulator's env (uavtrack.TrackingEnv) and PD (uavtrack.pd_accel): the first
detection starts the track (the estimate is that fix, at rest); later ticks predict with the UAV's own
velocity change and correct by the alpha-beta residual on a detection, coast on a miss; the state (y, z,
v_y, v_z), then the last k actions and the last j states, newest first (zeros before the start), goes
through the actor in float32; its (c_y, c_z), clipped to [-1, 1], times max_accel flies y and z; the PD
flies x (kp (x - d_ref) + kd v_x) and yaw (-kp_yaw yaw).  Frames (the card's "inputs"): the level heading
frame, x forward along the heading, y left, z up; yaw positive counter-clockwise seen from above.

A measurement that is not finite is a miss, counted in `status()`; an odometry velocity or yaw that is
not finite keeps the last good one, counted too: nothing NaN is commanded.  A card that does not fit (a
missing field, an unknown version, weights of the wrong shape or not the card's) raises one CardError at load.

Command line (a flight log's replay, its columns in docs/onboard.md):

    python onboard.py replay DIR LOG.csv [--out COMMANDS.csv]
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import io
import json
import math
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CARD_FORMAT, CARD_VERSION = "uavtrack-policy", 1      # docs/decisions.md 34
CARD_FILE, WEIGHTS_FILE, CARD_PAGE = "policy.json", "actor.npz", "POLICY.md"
PAPER_STATE = ("y_rel_m", "z_rel_m", "vy_rel_mps", "vz_rel_mps")
ACTIONS = ("c_y", "c_z")
LOG_FIELDS = ("t_s", "tag_x_m", "tag_y_m", "tag_z_m", "vel_x_mps", "vel_y_mps", "vel_z_mps", "yaw_rad")
COMMAND_FIELDS = ("t_s", "accel_x_mps2", "accel_y_mps2", "accel_z_mps2", "yaw_rate_radps", "tracking")


class CardError(ValueError):
    """A policy card (or its weights, or a flight log) that does not fit; the message names the file and field."""


def state_layout(action_history: int, state_history: int) -> list:
    """The actor's input, entry by entry: the state s_t, the last k actions, the last j states, newest first."""
    rel = "tag minus UAV, level heading frame (x forward, y left, z up)"
    out = [{"name": n, "unit": "m" if n.endswith("_m") else "m/s", "frame": rel,
            "sign": "+ when the tag is left (y) or above (z) of the UAV, or moving so"} for n in PAPER_STATE]
    for i in range(1, action_history + 1):
        out += [{"name": f"{a}[t-{i}]", "unit": "1 (x max_accel m/s^2)", "frame": "heading frame",
                 "sign": "+ accelerates left (y) or up (z)"} for a in ACTIONS]
    for i in range(1, state_history + 1):
        out += [{**e, "name": f"{e['name']}[t-{i}]"} for e in out[:4]]
    return [{"index": i, **e} for i, e in enumerate(out)]


# --------------------------------------------------------------------------- the card

@dataclass(frozen=True)
class Card:
    """What the loop needs of a card, checked; `card` the whole policy.json."""
    dt_s: float
    alpha: float
    beta: float
    acc_alpha: float
    action_history: int
    state_history: int
    max_action: float
    max_accel: float
    d_ref: float
    kp_x: float
    kd_x: float
    kp_yaw: float
    weights: tuple                   # ((W (in, out), b (out,)), ...) float32
    card: dict


def load(path) -> Card:
    """The card of a folder (or its policy.json) and its weights, each field checked; else one CardError."""
    path = Path(path)
    file = path / CARD_FILE if path.is_dir() else path
    try:
        card = json.loads(file.read_text())
    except OSError as e:
        raise CardError(f"{file}: cannot be read ({e.strerror or type(e).__name__}); give the folder "
                        f"--export wrote or its {CARD_FILE}") from None
    except json.JSONDecodeError as e:
        raise CardError(f"{file}: not JSON (line {e.lineno}: {e.msg})") from None
    field = lambda name, kind="number", **kw: _field(card, name, file, kind, **kw)
    if not isinstance(card, dict) or card.get("format") != CARD_FORMAT:
        raise CardError(f"{file}: not a policy card (format {card.get('format') if isinstance(card, dict) else None!r}"
                        f", expected {CARD_FORMAT!r})")
    if card.get("version") != CARD_VERSION:
        raise CardError(f"{file}: card version {card.get('version')!r} is unknown to this loop (it reads version "
                        f"{CARD_VERSION}): export the policy again or use the onboard.py of its version")
    k, j = field("state.action_history", "count"), field("state.state_history", "count")
    if field("state.order", "text") != "newest first":
        raise CardError(f"{file}: field state.order must be 'newest first', got {card['state']['order']!r}")
    n_in = len(PAPER_STATE) + len(ACTIONS) * k + len(PAPER_STATE) * j
    layout = field("state.layout", "list")
    if [e.get("name") if isinstance(e, dict) else e for e in layout] != [e["name"] for e in state_layout(k, j)]:
        raise CardError(f"{file}: field state.layout does not list the {n_in} entries of a state with "
                        f"{k} actions and {j} states of history, newest first")
    if field("action.clip", "list") != [-1.0, 1.0]:
        raise CardError(f"{file}: field action.clip must be [-1.0, 1.0], got {json.dumps(card['action']['clip'])}")
    weights = _weights(file.parent / field("actor.weights", "text"), field("actor.sha256", "text"),
                       field("actor.layers", "list"), n_in, file)
    return Card(dt_s=field("control.dt_s", positive=True), alpha=field("estimator.pos_filter_alpha"),
                beta=field("estimator.vel_filter_beta"), acc_alpha=field("estimator.acc_filter_alpha"),
                action_history=k, state_history=j, max_action=field("actor.max_action", positive=True),
                max_accel=field("action.max_accel_mps2", positive=True), d_ref=field("pd.d_ref_m"),
                kp_x=field("pd.kp_x"), kd_x=field("pd.kd_x"), kp_yaw=field("pd.kp_yaw"), weights=weights, card=card)


def _field(card: dict, name: str, file: Path, kind: str = "number", positive: bool = False):
    value = card
    for key in name.split("."):
        if not isinstance(value, dict) or key not in value:
            raise CardError(f"{file}: field {name} is missing")
        value = value[key]
    ok = {"number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                              and (v > 0 or not positive),
          "count": lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0,
          "text": lambda v: isinstance(v, str), "list": lambda v: isinstance(v, list)}[kind]
    if not ok(value):
        want = {"number": "a positive finite number" if positive else "a finite number",
                "count": "a non-negative integer", "text": "a string", "list": "a list"}[kind]
        raise CardError(f"{file}: field {name} must be {want}, got {json.dumps(value)}")
    return float(value) if kind == "number" else value


def _weights(npz: Path, sha256: str, layers: list, n_in: int, card_file: Path) -> tuple:
    """The actor's ((W, b), ...) from its .npz, checked against the card: hash, layer sizes, input, output."""
    try:
        blob = npz.read_bytes()
    except OSError as e:
        raise CardError(f"{npz}: the card's weights cannot be read ({e.strerror or type(e).__name__})") from None
    if hashlib.sha256(blob).hexdigest() != sha256:
        raise CardError(f"{npz}: not the weights {card_file} was exported with (its sha256 differs from actor.sha256)")
    sizes = [tuple(s) for s in layers] if all(isinstance(s, list) and len(s) == 2 for s in layers) else None
    if not sizes or sizes[0][0] != n_in or sizes[-1][1] != len(ACTIONS) or \
            any(a[1] != b[0] for a, b in zip(sizes[:-1], sizes[1:])):
        raise CardError(f"{card_file}: field actor.layers must chain from the state's {n_in} inputs to the "
                        f"{len(ACTIONS)} actions, got {json.dumps(layers)}")
    try:
        with np.load(io.BytesIO(blob), allow_pickle=False) as z:
            arrays = dict(z)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise CardError(f"{npz}: not an .npz of the actor's arrays ({type(e).__name__})") from None
    out = []
    for l, (n, m) in enumerate(sizes):
        W, b = arrays.get(f"W{l}"), arrays.get(f"b{l}")
        for name, a, shape in ((f"W{l}", W, (n, m)), (f"b{l}", b, (m,))):
            if a is None or a.shape != shape or a.dtype != np.float32 or not np.isfinite(a).all():
                got = "missing" if a is None else f"{a.dtype} {a.shape}"
                raise CardError(f"{npz}: {name} must be finite float32 of shape {shape} (actor.layers), got {got}")
        out.append((W, b))
    if len(arrays) != 2 * len(sizes):
        raise CardError(f"{npz}: holds {sorted(arrays)}, not the {2 * len(sizes)} arrays of actor.layers")
    return tuple(out)


def actor(weights: tuple, max_action: float, states: np.ndarray) -> np.ndarray:
    """mu(s) = max_action tanh(MLP(s)), ReLU between layers, in float32: (N, in) -> (N, 2)."""
    x = states
    for l, (W, b) in enumerate(weights):
        x = x @ W + b
        if l < len(weights) - 1:
            x = np.maximum(x, np.float32(0))
    return max_action * np.tanh(x)


# --------------------------------------------------------------------------- the loop

@dataclass(frozen=True)
class Command:
    """One tick's commands: accel_mps2 (N, 3) heading frame, yaw_rate_radps (N,), tracking (N,) (a track started)."""
    accel_mps2: np.ndarray
    yaw_rate_radps: np.ndarray
    tracking: np.ndarray


class Loop:
    """The control loop of N vehicles (1 on board; more to check it against the simulator side by side)."""

    COUNTS = ("ticks", "detections", "misses", "nonfinite_tag", "nonfinite_odometry", "waiting")

    def __init__(self, card: Card, n: int = 1, policy=None):
        self.card, self.n = card, n
        # the actor, (N, in) float32 -> (N, 2); `policy` replaces it (e.g. the torch actor, to time the two)
        self.policy = policy or (lambda s: actor(card.weights, card.max_action, s))
        self.reset()

    def reset(self) -> None:
        n, c = self.n, self.card
        self.started = np.zeros(n, bool)
        self.rel_pos, self.rel_vel, self.rel_acc = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
        self.prev_vel, self.vel, self.yaw = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n)
        self.last_actions = np.zeros((n, len(ACTIONS) * c.action_history))     # newest first
        self.last_states = np.zeros((n, len(PAPER_STATE) * c.state_history))   # newest first
        self.counts = {k: np.zeros(n, int) for k in self.COUNTS}

    def status(self) -> dict:
        """Ticks, detections, misses (a non-finite tag among them, also counted apart), odometry readings
        that were not finite (the last good one kept) and ticks waiting for the first detection, over all vehicles."""
        return {k: int(v.sum()) for k, v in self.counts.items()}

    def step(self, tag, velocity, yaw, detected=None) -> Command:
        """One tick: the camera's measured tag position (N, 3) or (3,) m, None or non-finite for a miss, and
        `detected` (N,) bool if given; the odometry velocity (N, 3) and yaw (N,) of the UAV; the commands."""
        n, c = self.n, self.card
        tag_given = tag is not None
        tag = np.full((n, 3), np.nan) if tag is None else _values(tag, (n, 3), "tag")
        finite = np.isfinite(tag).all(axis=1)
        given = np.full(n, tag_given) if detected is None else _values(detected, (n,), "detected").astype(bool)
        seen = given & finite
        vel, yaw = _values(velocity, (n, 3), "velocity"), _values(yaw, (n,), "yaw")
        good_vel, good_yaw = np.isfinite(vel).all(axis=1), np.isfinite(yaw)
        self.vel = np.where(good_vel[:, None], vel, self.vel)
        self.yaw = np.where(good_yaw, yaw, self.yaw)
        for key, count in (("ticks", True), ("detections", seen), ("misses", ~seen), ("nonfinite_tag", given & ~finite),
                           ("nonfinite_odometry", ~(good_vel & good_yaw)), ("waiting", ~(self.started | seen))):
            self.counts[key] += count
        meas = np.where(seen[:, None], tag, 0.0)
        start = seen & ~self.started
        self._estimate(meas, seen)
        if start.any():                           # the first detection: the estimate is that fix, at rest
            self.rel_pos[start], self.rel_vel[start], self.rel_acc[start] = meas[start], 0.0, 0.0
            self.prev_vel[start], self.last_actions[start], self.last_states[start] = self.vel[start], 0.0, 0.0
            self.started |= start
        paper = np.concatenate([self.rel_pos[:, 1:], self.rel_vel[:, 1:]], axis=1)
        s = np.concatenate([paper, self.last_actions, self.last_states], axis=1).astype(np.float32)
        a = np.minimum(np.maximum(np.asarray(self.policy(s), float), -1.0), 1.0)
        self._remember(paper, a)
        accel = np.empty((n, 3))
        accel[:, 0], yaw_rate = self._pd()
        accel[:, 1:] = c.max_accel * a
        hold = ~self.started                      # no track yet: hover, heading held
        return Command(np.where(hold[:, None], 0.0, accel), np.where(hold, 0.0, yaw_rate), self.started.copy())

    def _remember(self, paper: np.ndarray, a: np.ndarray) -> None:
        """This tick's state and action into the histories, newest first (the oldest drops out)."""
        if self.card.state_history:
            self.last_states = np.concatenate([paper, self.last_states[:, :-len(PAPER_STATE)]], axis=1)
        if self.card.action_history:
            self.last_actions = np.concatenate([a, self.last_actions[:, :-len(ACTIONS)]], axis=1)

    def _pd(self) -> tuple:
        """The PD of x and yaw (uavtrack.pd_accel and TrackingEnv's yaw loop): (accel_x (N,), yaw rate (N,))."""
        c = self.card
        return c.kp_x * (self.rel_pos[:, 0] - c.d_ref) + c.kd_x * self.rel_vel[:, 0], -c.kp_yaw * self.yaw

    def _estimate(self, meas: np.ndarray, seen: np.ndarray) -> None:
        """The alpha-beta tracker of a started track: predict with the UAV's own velocity change, correct
        by the residual of a detection; the acceleration a lightly filtered finite difference."""
        c, dt = self.card, self.card.dt_s
        vel_pred = self.rel_vel - (self.vel - self.prev_vel)
        pos_pred = self.rel_pos + vel_pred * dt
        residual = np.where(seen[:, None], meas - pos_pred, 0.0)
        new_vel = vel_pred + (c.beta / dt) * residual
        keep = self.started[:, None]
        a_raw = (new_vel - self.rel_vel) / dt
        self.rel_pos = np.where(keep, pos_pred + c.alpha * residual, self.rel_pos)
        self.rel_acc = np.where(keep, self.rel_acc + c.acc_alpha * (a_raw - self.rel_acc), self.rel_acc)
        self.rel_vel, self.prev_vel = np.where(keep, new_vel, self.rel_vel), np.where(keep, self.vel, self.prev_vel)


def _values(x, shape: tuple, name: str) -> np.ndarray:
    """`x` as floats of `shape` (or one vehicle's, without the leading 1); else one ValueError naming it."""
    try:
        a = np.asarray(x, float)
    except (TypeError, ValueError):
        raise ValueError(f"Loop.step: {name} must be numbers of shape {shape}, got {x!r}") from None
    if a.size != int(np.prod(shape)) or a.shape not in (shape, shape[1:], (1,) * (len(shape) - 1) + shape[1:]):
        raise ValueError(f"Loop.step: {name} must be of shape {shape}, got shape {a.shape}: {x!r}")
    return a.reshape(shape)


# --------------------------------------------------------------------------- a flight log's replay

def read_log(path, dt_s: float) -> list:
    """A flight log's rows (LOG_FIELDS; an empty tag cell: a missed frame) as (t, tag or None, vel, yaw),
    one per control tick; a missing column, a cell that is not a number or a gap in time: one CardError."""
    path = Path(path)
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            rows, header = list(reader), reader.fieldnames or []
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise CardError(f"{path}: the flight log cannot be read ({getattr(e, 'strerror', None) or e})") from None
    missing = [k for k in LOG_FIELDS if k not in header]
    if missing or not rows:
        raise CardError(f"{path}: the flight log lacks the column(s) {', '.join(missing)} (it needs "
                        f"{','.join(LOG_FIELDS)})" if missing else f"{path}: the flight log has no rows")
    out = []
    for i, row in enumerate(rows, start=2):                      # line 1 is the header
        def number(key, blank_ok=False):
            cell = (row[key] or "").strip()
            if blank_ok and not cell:
                return None
            try:
                return float(cell)
            except ValueError:
                raise CardError(f"{path}: line {i}, column {key}: {cell!r} is not a number") from None
        t = number("t_s")
        tags = [number(k, blank_ok=True) for k in LOG_FIELDS[1:4]]
        if (None in tags) and tags != [None] * 3:
            raise CardError(f"{path}: line {i}: give all three tag cells, or none for a missed frame")
        if not math.isfinite(t) or (out and abs(t - out[-1][0] - dt_s) > 0.5 * dt_s):
            raise CardError(f"{path}: line {i}: t_s {t} is not one control period ({dt_s} s) after the row "
                            f"before: the loop steps every {dt_s} s; log one row a tick, the tag empty on a miss")
        out.append((t, None if tags[0] is None else tags, [number(k) for k in LOG_FIELDS[4:7]], number("yaw_rad")))
    return out


def replay(card: Card, log: list) -> tuple:
    """The commands the loop gives over a flight log's rows (read_log): (rows of COMMAND_FIELDS, status)."""
    loop, out = Loop(card), []
    for t, tag, vel, yaw in log:
        cmd = loop.step(tag, vel, yaw)
        out.append({"t_s": f"{t:.3f}", **{f: f"{v + 0.0:.6f}" for f, v in zip(COMMAND_FIELDS[1:4], cmd.accel_mps2[0])},
                    "yaw_rate_radps": f"{cmd.yaw_rate_radps[0] + 0.0:.6f}", "tracking": int(cmd.tracking[0])})
    return out, loop.status()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="onboard.py", description="The tracker on board (numpy only).")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("replay", help="the commands the loop gives over a flight log (CSV, docs/onboard.md)")
    r.add_argument("card", help="the folder --export wrote (or its policy.json)")
    r.add_argument("log", help=f"a CSV of one row a control tick: {','.join(LOG_FIELDS)}")
    r.add_argument("--out", help="the commands' CSV (default: standard output)")
    a = p.parse_args(argv)
    try:
        card = load(a.card)
        rows, status = replay(card, read_log(a.log, card.dt_s))
    except CardError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        target = open(a.out, "w", newline="") if a.out else sys.stdout
    except OSError as e:
        print(f"error: --out {a.out} cannot be written ({e.strerror})", file=sys.stderr)
        return 2
    try:
        writer = csv.DictWriter(target, fieldnames=COMMAND_FIELDS, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    finally:
        if a.out:
            target.close()
    print("replayed " + ", ".join(f"{v} {k}" for k, v in status.items()), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
