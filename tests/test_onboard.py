"""The tracker outside the simulator: a range from a file, the exported policy and its card, the numpy-only
onboard loop checked against the simulator step for step, and a flight log's replay (docs/onboard.md).

The equality with the simulator (experiments/onboard_sim.py): the paper's test episodes flown by the loop,
fed by the tap only what the UAV's sensors give it, its whole command flown in place of the env's.
  * with the torch actor inside the loop, the rows are paper_tests.score's byte for byte and every step's
    command is the env's own, bit for bit: the loop is the env's estimator, history, clip and PD;
  * the card's numpy actor gives the torch actor's action on every state of those flights, within ACTION_TOL;
  * the card's numpy loop, in closed loop, gives rows within ROW_TOL_CM: float32 matmuls round in another
    order (numpy's BLAS, not torch's), by ~1e-7, which the closed loop amplifies over an episode (most in
    the blinking test and under delay; docs/onboard.md).
"""
from __future__ import annotations

import ast
import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import checkpoints
import ladder
import onboard
import paper_tests
import run_experiments as rx
import training as trn
from experiments import export, onboard_sim

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parent.parent
RANGE_AGENT = ROOT / "results/ranges/arms/CA-F-h16s16/runs/CA-F-s0"       # state and action history 16
PAPER_AGENT = ROOT / "results/paper20/runs/MLAE-F-s14"                     # no history
CRAZYFLIE = ROOT / "docs/examples/crazyflie.json"
EXAMPLE_LOG, EXAMPLE_COMMANDS = ROOT / "docs/examples/flight_log.csv", ROOT / "docs/examples/flight_commands.csv"
WORLDS = ("nominal", "latency_100ms", "wind_1.5")
N = 2                                     # test episodes per scenario
ACTION_TOL = 1e-5                         # (c_y, c_z) of the numpy actor against torch's, on each state of a flight
ROW_TOL_CM = 1.0                          # E_y, E_z and the measured ones, each row (the largest seen: 0.75 cm)


@pytest.fixture(scope="module")
def cards(tmp_path_factory):
    """The two committed agents and a short run trained from the Crazyflie range file, each exported."""
    out = tmp_path_factory.mktemp("cards")
    a = rx.parse_args(["--agent", "CA", "--training", "F", "--train-fidelity", str(CRAZYFLIE), "--action-history",
                       "2", "--state-history", "2", "--hidden", "16", "--out", str(out / "run")])
    rx.check_args(a)
    tiny = trn.TrainConfig(total_steps=300, pd_explr_stps=100, validate_every=300, n_validation=2)
    job = {"agent": "CA", "training": "F", "seed": 0, "run_dir": str(out / "run/runs/CA-F-s0"), "n_test": 2,
           "settings": rx.run_settings(a, tiny), "protocol": "nominal"}
    try:
        rx.train_and_test(job)                             # 300 env steps, 16-unit networks: a second or two
    finally:
        torch.use_deterministic_algorithms(False)
    runs = {"range": RANGE_AGENT, "paper": PAPER_AGENT, "range_file": Path(job["run_dir"])}
    for name, run in runs.items():
        export.export(run, out / name)
    return {name: (out / name, checkpoints.load_agent(run)) for name, run in runs.items()}


def torch_loop(agent, seen=None):
    """A loop flown by the torch actor; `seen` (a list) collects each tick's (states, torch actions)."""
    def policy(s):
        a = agent.policy(s, None)
        if seen is not None:
            seen.append((s.copy(), a.copy()))
        return a
    return lambda card, n: onboard.Loop(card, n, policy=policy)


def commands(batch, which: str) -> np.ndarray:
    """A tapped flight's commands (steps, N, 4): accel x, y, z and yaw rate."""
    return np.array([np.concatenate([a, r[:, None]], axis=1) for a, r in getattr(batch, which)])


def assert_rows_close(got: list, want: list, tol: float):
    assert [(r["scenario"], r["episode"], r["exited"]) for r in got] == \
        [(r["scenario"], r["episode"], r["exited"]) for r in want]
    worst = max(abs(float(g[k]) - float(w[k])) for g, w in zip(got, want) for k in ("E_y", "E_z", "E_y_meas", "E_z_meas"))
    assert worst <= tol, f"a row differs by {worst:.4f} cm"


# the run trained from a JSON range flies the range agent's loop (the same history): one world is its check
@pytest.mark.parametrize("name, world", [(n, w) for n in ("range", "paper") for w in WORLDS] + [("range_file", "wind_1.5")])
def test_onboard_loop_flies_the_simulators_rows_step_for_step(cards, name, world):
    card_dir, agent = cards[name]
    label = tuple(agent.labels.values())
    want = paper_tests.score(agent.policy, N, fidelity=world, env_cfg=agent.env_cfg, **agent.labels)
    # the loop with the torch actor: the env's rows byte for byte, its command bit for bit at every step
    seen = []
    rows, taps = onboard_sim.fly(card_dir, agent.env_cfg, N, world, label, mistake=torch_loop(agent, seen),
                                 record=True)
    assert rows == want
    for batch, _ in taps.values():
        assert np.array_equal(commands(batch, "flown"), commands(batch, "env"))
    # the card's numpy actor on every state of those flights: the torch actor's actions, to float32 rounding
    card = onboard.load(card_dir)
    states, actions = (np.concatenate(x) for x in zip(*seen))
    assert np.abs(onboard.actor(card.weights, card.max_action, states) - actions).max() <= ACTION_TOL
    # the card's numpy loop in closed loop: the rows within the tolerance, the same exits
    assert_rows_close(onboard_sim.fly(card_dir, agent.env_cfg, N, world, label), want, ROW_TOL_CM)


class OldestFirst(onboard.Loop):
    def _remember(self, paper, a):
        if self.card.state_history:
            self.last_states = np.concatenate([self.last_states[:, len(paper[0]):], paper], axis=1)
        if self.card.action_history:
            self.last_actions = np.concatenate([self.last_actions[:, 2:], a], axis=1)


class AlphaBetaSwapped(onboard.Loop):
    def _estimate(self, meas, seen):
        c = self.card
        self.card = type(c)(**{**c.__dict__, "alpha": c.beta, "beta": c.alpha})
        try:
            super()._estimate(meas, seen)
        finally:
            self.card = c


class PDSignFlipped(onboard.Loop):
    def _pd(self):
        accel_x, yaw_rate = super()._pd()
        return -accel_x, yaw_rate


@pytest.fixture(scope="module")
def range_agent_rows(cards):
    agent = cards["range"][1]
    return paper_tests.score(agent.policy, 2, env_cfg=agent.env_cfg, **agent.labels)


@pytest.mark.parametrize("mutant", [OldestFirst, AlphaBetaSwapped, PDSignFlipped])
def test_onboard_check_fails_for_a_wrong_history_order_estimator_or_pd_sign(cards, range_agent_rows, mutant):
    card_dir, agent = cards["range"]
    want = range_agent_rows
    wrong = lambda card, n: mutant(card, n, policy=lambda s: agent.policy(s, None))
    rows = onboard_sim.fly(card_dir, agent.env_cfg, 2, "nominal", tuple(agent.labels.values()), mistake=wrong)
    assert rows != want
    with pytest.raises(AssertionError):
        assert_rows_close(rows, want, ROW_TOL_CM)


def test_onboard_module_imports_only_numpy_and_the_standard_library(cards, tmp_path):
    tree = ast.parse((ROOT / "onboard.py").read_text())
    imported = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names} | \
        {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert imported - set(sys.stdlib_module_names) - {"__future__"} == {"numpy"}
    # alone in an empty folder with a card: it loads and steps, and nothing of torch or the repository is loaded
    shutil.copy(ROOT / "onboard.py", tmp_path / "onboard.py")
    shutil.copytree(cards["range"][0], tmp_path / "card")
    code = ("import sys, onboard\n"
            "loop = onboard.Loop(onboard.load('card'))\n"
            "cmd = loop.step([1.5, 0.1, -0.05], [0.0, 0.0, 0.0], 0.0)\n"
            "assert cmd.tracking[0] and abs(cmd.accel_mps2[0, 1]) > 0\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'uavtrack', 'ladder', 'experiments')))\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    p = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "[]"


def test_onboard_a_nonfinite_measurement_is_a_miss_and_counted(cards):
    card = onboard.load(cards["range"][0])
    vel, ticks = [0.02, -0.01, 0.0], [[1.5, 0.2, -0.1], [1.48, 0.18, -0.08], [1.47, 0.17, -0.07]]
    clean, odd = onboard.Loop(card), onboard.Loop(card)
    for k, tag in enumerate(ticks + [None, [1.46, 0.15, -0.06]]):
        want = clean.step(tag, vel, 0.01)
        got = odd.step([np.nan, 0.1, 0.1] if tag is None else tag, vel, 0.01)
        assert np.array_equal(got.accel_mps2, want.accel_mps2)
    assert odd.status() == {**clean.status(), "nonfinite_tag": 1}
    assert clean.status()["misses"] == 1
    # odometry and yaw that are not finite: the last good ones are kept; nothing NaN is commanded
    before = odd.step(None, vel, 0.01)
    for bad_vel, bad_yaw in (([np.inf, 0, 0], 0.01), (vel, np.nan), ([np.nan] * 3, np.inf)):
        cmd = odd.step([np.inf, np.inf, np.inf], bad_vel, bad_yaw)
        assert np.isfinite(cmd.accel_mps2).all() and np.isfinite(cmd.yaw_rate_radps).all()
    assert odd.status()["nonfinite_odometry"] == 3 and odd.status()["nonfinite_tag"] == 4
    assert np.isfinite(before.accel_mps2).all()


def test_onboard_refuses_a_measurement_of_the_wrong_shape_naming_it(cards):
    loop = onboard.Loop(onboard.load(cards["paper"][0]))
    for args, words in ((([1.5, 0.0], [0, 0, 0], 0.0), "tag must be of shape (1, 3), got shape (2,)"),
                        (([1.5, 0, 0], "fast", 0.0), "velocity must be numbers of shape (1, 3), got 'fast'"),
                        (([1.5, 0, 0], [0, 0, 0], [0.0, 0.1]), "yaw must be of shape (1,), got shape (2,)")):
        with pytest.raises(ValueError) as e:
            loop.step(*args)
        assert words in str(e.value)
    assert loop.status()["ticks"] == 0


def test_onboard_waits_for_the_first_detection_hovering(cards):
    loop = onboard.Loop(onboard.load(cards["paper"][0]))
    for _ in range(3):
        cmd = loop.step(None, [0.1, 0.0, 0.0], 0.2)
        assert not cmd.tracking[0] and not cmd.accel_mps2.any() and not cmd.yaw_rate_radps.any()
    cmd = loop.step([1.6, 0.0, 0.0], [0.1, 0.0, 0.0], 0.2)
    assert cmd.tracking[0] and cmd.accel_mps2[0, 0] == pytest.approx(0.1) and cmd.yaw_rate_radps[0] == -0.2
    assert loop.status()["waiting"] == 3 and loop.status()["detections"] == 1


def rewrite(card_dir: Path, tmp_path: Path, change) -> Path:
    out = tmp_path / "bad"
    shutil.copytree(card_dir, out)
    card = json.loads((out / onboard.CARD_FILE).read_text())
    change(card, out)
    (out / onboard.CARD_FILE).write_text(json.dumps(card))
    return out


def _drop(card, key, sub):
    del card[key][sub]


def _wrong_shape(card, out):
    weights = dict(np.load(out / onboard.WEIGHTS_FILE))
    weights["W1"] = weights["W1"][:, :-1]
    blob = export.npz_bytes(tuple((weights[f"W{l}"], weights[f"b{l}"]) for l in range(3)))
    (out / onboard.WEIGHTS_FILE).write_bytes(blob)
    card["actor"]["sha256"] = __import__("hashlib").sha256(blob).hexdigest()


@pytest.mark.parametrize("change, words", [
    (lambda c, o: _drop(c, "estimator", "vel_filter_beta"), "field estimator.vel_filter_beta is missing"),
    (lambda c, o: c.update(version=2), "card version 2 is unknown to this loop"),
    (lambda c, o: c.update(format="other"), "not a policy card"),
    (lambda c, o: c["pd"].update(kp_x="1"), 'field pd.kp_x must be a finite number, got "1"'),
    (lambda c, o: c["control"].update(dt_s=0), "field control.dt_s must be a positive finite number, got 0"),
    (lambda c, o: c["state"].update(action_history=8), "field state.layout does not list the 84 entries"),
    (lambda c, o: c["state"].update(order="oldest first"), "field state.order must be 'newest first'"),
    (lambda c, o: c["actor"].update(sha256="0" * 64), "not the weights"),
    (_wrong_shape, "W1 must be finite float32 of shape (64, 64) (actor.layers), got float32 (64, 63)"),
    (lambda c, o: c["actor"]["layers"][2].__setitem__(0, 60), "field actor.layers must chain from the state's 100"),
    (lambda c, o: (o / onboard.WEIGHTS_FILE).unlink(), "the card's weights cannot be read"),
])
def test_onboard_refuses_a_card_that_does_not_fit(cards, tmp_path, change, words):
    bad = rewrite(cards["range"][0], tmp_path, change)
    with pytest.raises(onboard.CardError) as e:
        onboard.load(bad)
    assert words in str(e.value) and str(bad) in str(e.value) and "\n" not in str(e.value)


def test_onboard_refuses_a_card_whose_arrays_are_not_the_layers(cards, tmp_path):
    def change(card, out):
        card["actor"]["layers"][1] = [64, 63]
        card["actor"]["layers"][2] = [63, 2]
    bad = rewrite(cards["range"][0], tmp_path, change)
    with pytest.raises(onboard.CardError, match=r"W1 must be finite float32 of shape \(64, 63\)"):
        onboard.load(bad)
    with pytest.raises(onboard.CardError, match="cannot be read"):
        onboard.load(tmp_path / "nowhere")


# ----------------------------------------------------------------------------- export

def test_export_writes_the_card_of_a_committed_range_agent(cards, tmp_path):
    card_dir, agent = cards["range"]
    card = json.loads((card_dir / onboard.CARD_FILE).read_text())
    assert (card["state"]["action_history"], card["state"]["state_history"], len(card["state"]["layout"])) == (16, 16, 100)
    assert card["state"]["layout"][4]["name"] == "c_y[t-1]" and card["state"]["layout"][36]["name"] == "y_rel_m[t-1]"
    assert card["estimator"]["pos_filter_alpha"] == agent.env_cfg.pos_filter_alpha == 0.7
    assert card["pd"] == {**card["pd"], "d_ref_m": 1.5, "kp_x": 1.0, "kd_x": 1.0, "kp_yaw": 1.0}
    assert card["training"]["range"] == ladder.range_file.as_dict(ladder.ranges.RANGES["ranges"])
    assert card["training"]["commit"] == json.loads((RANGE_AGENT / "meta.json").read_text())["commit"]
    assert card["actor"]["layers"] == [[100, 64], [64, 64], [64, 2]] and card["actor"]["check"]["max_abs_diff"] < 1e-6
    # the errors in each held-out world, from the committed rows
    rows = [r for r in csv.DictReader(open(ROOT / "results/ranges/worlds/wind_1.5.csv"))
            if r["agent"] == "CA-F-h16s16" and r["seed"] == "0" and r["scenario"] == "square"]
    assert card["measured"]["wind_1.5"]["square"]["E_y_cm"] == round(float(np.median([float(r["E_y"]) for r in rows])), 2)
    assert {"engine_stock", "detector_apriltag", "latency_200ms"} <= set(card["measured"])
    page = (card_dir / onboard.CARD_PAGE).read_text()
    assert "| wind_1.5 |" in page and "newest first" in page and "| latency_s | 0 | 0.15 |" in page
    # the same bytes each time; the command line writes it too
    assert rx.main(["--export", str(RANGE_AGENT), "--to", str(tmp_path / "again")]) == 0
    for f in (onboard.WEIGHTS_FILE, onboard.CARD_PAGE):
        assert (tmp_path / "again" / f).read_bytes() == (card_dir / f).read_bytes()


def test_export_of_a_paper_agent_names_its_fidelity_rungs(cards):
    card = json.loads((cards["paper"][0] / onboard.CARD_FILE).read_text())
    assert card["training"]["range"] is None and card["training"]["world"] == "nominal"
    assert len(card["measured"]) == 26 and card["measured"]["latency_100ms"]["source"] == \
        "results/fidelity/latency_100ms/runs.csv"


def test_export_a_run_trained_from_a_range_file_records_its_range(cards):
    card_dir, agent = cards["range_file"]
    meta = json.loads((Path(agent.path).parent / "meta.json").read_text())
    want = ladder.range_file.as_dict(ladder.range_file.read(CRAZYFLIE))
    assert meta["settings"]["train_range"] == want and meta["settings"]["train_cfg"]["fidelity"] == str(CRAZYFLIE)
    assert json.loads((card_dir / onboard.CARD_FILE).read_text())["training"]["range"] == want


@pytest.mark.parametrize("args, words", [
    (["--export", "results/nowhere"], "--export RUN_OR_ACTOR and --to DIR go together"),
    (["--export", "results/nowhere", "--to", "TMP"], "--export: results/nowhere does not exist"),
    (["--export", str(PAPER_AGENT), "--to", "TMP/file"], "is a file: give a folder"),
])
def test_export_refuses_bad_input_in_one_line(args, words, tmp_path, capsys):
    (tmp_path / "file").write_text("")
    args = [a.replace("TMP", str(tmp_path)) for a in args]
    assert rx.main(args) == 2
    err = capsys.readouterr().err
    assert words in err and err.count("\n") == 1


# ----------------------------------------------------------------------------- range files

@pytest.mark.parametrize("text, words", [
    ('{"tau_attitude_s": [0.2, 0.1]}', "field tau_attitude_s must have 0 <= low <= high, got [0.2, 0.1]"),
    ('{"latency_s": [0, NaN]}', "field latency_s must be a pair [low, high] of finite numbers, got [0, NaN]"),
    ('{"wind_mean_mps": ["0", 1]}', 'field wind_mean_mps must be a pair [low, high] of finite numbers, got ["0", 1]'),
    ('{"wind_mean_mps": [true, 1]}', "field wind_mean_mps must be a pair [low, high] of finite numbers"),
    ('{"gust_tau_s": [0, 1]}', "field gust_tau_s is a time constant: its low must be above 0 s"),
    ('{"odometry_noise_mps": [-0.1, 0.1]}', "field odometry_noise_mps must have 0 <= low <= high"),
    ('{"detection_rates_hz": [3]}', "field detection_rates_hz: 3 Hz does not divide the 10 Hz control rate"),
    ('{"detection_rates_hz": []}', "field detection_rates_hz must be a non-empty list of positive rates"),
    ('{"tau_attitude": [0.1, 0.2]}', "unknown field 'tau_attitude'"),
    ('[0.1, 0.2]', "must hold one JSON object of range fields, got list"),
    ('{"latency_s": [0, 0.1],}', "is not JSON (line 1"),
])
def test_range_file_refuses_a_bad_field_naming_it_and_the_file(text, words, tmp_path, capsys):
    path = tmp_path / "my_uav.json"
    path.write_text(text)
    with pytest.raises(ladder.range_file.RangeFileError) as e:
        ladder.world(str(path))
    assert words in str(e.value) and str(path) in str(e.value)
    # the command line refuses it before anything trains
    assert rx.main(["--quick", "--train-fidelity", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --train-fidelity: range file") and words in err and err.count("\n") == 1
    assert not (tmp_path / "out" / "runs").exists() or not any((tmp_path / "out" / "runs").iterdir())


def test_range_file_is_a_world_of_the_gym_env_and_the_ladder(tmp_path):
    import gymnasium
    import uavtrack_gym  # noqa: F401  (registers UAVTrack-v0)
    env = gymnasium.make("UAVTrack-v0", agent="CA", training="F", fidelity=str(CRAZYFLIE))
    obs, _ = env.reset(seed=0)
    assert np.isfinite(env.step(np.zeros(2))[0]).all() and env.unwrapped.world.name == str(CRAZYFLIE)
    with pytest.raises(ValueError, match="cannot be read"):
        gymnasium.make("UAVTrack-v0", fidelity=str(tmp_path / "none.json"))
    # a field left out keeps the project's range
    (tmp_path / "part.json").write_text('{"latency_s": [0.05, 0.12]}')
    spec = ladder.world(str(tmp_path / "part.json")).fidelity
    assert spec == ladder.ranges.Ranges(latency_s=(0.05, 0.12))


# ----------------------------------------------------------------------------- replay

def replay_cli(*args, cwd=ROOT):
    return subprocess.run([sys.executable, str(ROOT / "onboard.py"), "replay", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=120)


def test_replay_the_example_log_gives_its_committed_commands(cards, tmp_path):
    p = replay_cli(cards["range"][0], EXAMPLE_LOG, "--out", tmp_path / "commands.csv")
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "commands.csv").read_bytes() == EXAMPLE_COMMANDS.read_bytes()
    assert p.stderr.startswith("replayed 60 ticks")


def test_replay_of_a_simulated_log_gives_the_commands_flown(cards, tmp_path):
    card_dir, agent = cards["range"]
    onboard_sim.log(card_dir, agent.env_cfg, "latency_100ms", "blinking", 40, tmp_path / "log.csv")
    card = onboard.load(card_dir)
    rows, status = onboard.replay(card, onboard.read_log(tmp_path / "log.csv", card.dt_s))
    # the same flight, flown again with its loop's commands recorded
    eps = paper_tests.episodes("blinking", 1)
    tap = onboard_sim.Tap("latency_100ms")
    pilot = onboard_sim.Pilot(onboard.Loop(card, 1), tap, eps.targets.position(0.0) - eps.drone_start)
    import uavtrack as ut
    ut.evaluate(pilot, eps, 39, seed=3, world=tap, env_cfg=agent.env_cfg)
    flown = commands(tap.batch, "flown")[:, 0]
    got = np.array([[float(r[k]) for k in onboard.COMMAND_FIELDS[1:5]] for r in rows])
    assert np.abs(got[:39] - flown).max() <= 5e-7 and len(rows) == 40
    assert status["ticks"] == 40 and status["misses"] == sum(r["tag_x_m"] == "" for r in csv.DictReader(open(tmp_path / "log.csv")))


@pytest.mark.parametrize("edit, words", [
    (lambda rows: [{k: v for k, v in r.items() if k != "yaw_rad"} for r in rows], "lacks the column(s) yaw_rad"),
    (lambda rows: rows[:2] + [{**rows[2], "vel_x_mps": "fast"}] + rows[3:], "line 4, column vel_x_mps: 'fast' is not a number"),
    (lambda rows: rows[:3] + rows[4:], "line 5: t_s 0.4 is not one control period (0.1 s) after the row before"),
    (lambda rows: rows[:1] + [{**rows[1], "tag_y_m": ""}] + rows[2:], "line 3: give all three tag cells, or none"),
    (lambda rows: [], "lacks the column(s)"),
])
def test_replay_refuses_a_bad_log_naming_the_line(cards, tmp_path, edit, words):
    rows = edit(list(csv.DictReader(open(EXAMPLE_LOG))))
    bad = tmp_path / "bad.csv"
    with open(bad, "w", newline="") as f:
        fields = list(rows[0]) if rows else []
        w = csv.DictWriter(f, fieldnames=fields)
        if fields:
            w.writeheader()
        w.writerows(rows)
    p = replay_cli(cards["range"][0], bad)
    assert p.returncode == 2 and words in p.stderr and str(bad) in p.stderr and p.stderr.count("\n") == 1
