"""The teacher that sees the world, the DAgger student, the regret table and the held-out discipline
(experiments/teacher_student.py, experiments/adaptation.py, experiments/range_regret.py, experiments/range_design.py)."""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import checkpoints
import ladder
import ladder.fidelity as fd
import scenarios as sc
import uavtrack as ut
from experiments import adaptation, range_design, range_regret, teacher_student, verdicts
from experiments.store import RunDir, save_checkpoint
from ladder.ranges import Ranges
from ladder.worlds import PRIVILEGED, privileged_scale
from td3 import TD3

HERE = Path(__file__).resolve().parent.parent

SCALE = privileged_scale(ladder.ranges.RANGES["ranges"])
# the training range's tops: attitude lag 0.5 s, thrust lag 0.1 s, thrust error 0.1, latency 0.15 s, frame period
# 1 / 5 Hz, odometry noise 0.1 m/s, walk 0.02, misalignment 1 deg, wind 1.5 + 1.5 m/s, bias 0.02 sqrt(20) m/s


class Recorder:
    """A TD3-like agent that records what its actor is shown and hovers."""

    def __init__(self):
        self.seen, self.actor = [], None

    def select_action(self, s):
        self.seen.append(np.array(s))
        return np.zeros((len(s), 2))


def test_teacher_actor_sees_exactly_its_episodes_world_values_by_hand():
    # autopilot_0.5: a 0.5 s attitude lag, the model's 0.05 s thrust lag, 10 Hz, nothing else
    rec = Recorder()
    seen = teacher_student.Seen("autopilot_0.5", SCALE)
    eps = sc.scenario_episodes("fixed", 3, 0, ut.EnvConfig())
    ut.evaluate(teacher_student.Seeing(rec, seen), eps, 5, seed=0, world=seen)
    values = np.stack(rec.seen)[:, :, ut.STATE_DIM:]                      # (steps, N, 14)
    hand = np.zeros(len(PRIVILEGED))
    hand[:5] = [0.5 / 0.5, 0.05 / 0.1, 0.0, 0.0, 0.1 / 0.2]
    np.testing.assert_allclose(values, np.broadcast_to(hand, values.shape), atol=1e-12)
    # a world drawn per episode from a pinned range: each episode's drawn values, wind and all
    pinned = Ranges(tau_attitude_s=(0.3, 0.3), latency_s=(0.05, 0.05), wind_mean_mps=(1.0, 1.0),
                    gust_sigma_mps=(0.0, 0.0), hover_thrust_error=(0.0, 0.0), odometry_noise_mps=(0.0, 0.0),
                    odometry_bias_walk_mps_sqrt_s=(0.0, 0.0), camera_misalignment_rad=(0.0, 0.0),
                    detection_rates_hz=(10.0,))
    env = teacher_student.TeacherEnv(2, sc.scenario_episodes("fixed", 2, 0, ut.EnvConfig()), world=ladder.world(pinned), seed=0, scale=SCALE)
    s, _ = env.reset()
    v = s[:, ut.state_dim(env.cfg):]
    assert v.shape == (2, len(PRIVILEGED))
    np.testing.assert_allclose(v[:, 0], 0.3 / 0.5, rtol=1e-6)             # the drawn attitude lag
    np.testing.assert_allclose(v[:, 3], 0.05 / 0.15, rtol=1e-6)           # the drawn latency
    wind = np.linalg.norm(v[:, 8:11] * SCALE[8:11], axis=1)
    np.testing.assert_allclose(wind, 1.0, rtol=1e-5)                      # the mean wind, no gusts


def test_teacher_a_world_without_processes_is_told_the_world_that_stands_for_it():
    told = teacher_student.told_values(fd.RUNGS["autopilot_0.5"], 2)
    assert told.shape == (2, len(PRIVILEGED))
    np.testing.assert_allclose(told[0, :5], [0.5, 0.05, 0.0, 0.0, 0.1])
    np.testing.assert_allclose(told[:, 5:], 0.0)
    nominal = teacher_student.world_values(ut.NominalWorld(), 2, SCALE)       # the paper's world: told the nominal rung
    np.testing.assert_allclose(nominal[0, :2], [0.15 / 0.5, 0.05 / 0.1])


def test_student_labels_are_the_teachers_actions_on_the_students_own_states():
    d = 4
    teacher = type("T", (), {"select_action": lambda self, s: np.tanh(s[:, :2] + 10 * s[:, d:d + 2])})()
    student = type("S", (), {"select_action": lambda self, s: -s[:, :2]})()
    s_aug = np.arange(12.0).reshape(2, 6) / 10
    flown, label = teacher_student.dagger_labels(student, teacher, s_aug, d, teacher_flies=False)
    np.testing.assert_array_equal(flown, -s_aug[:, :2])                  # the student flies its own action
    np.testing.assert_array_equal(label, teacher.select_action(s_aug))   # labelled by the teacher on the same state
    flown, _ = teacher_student.dagger_labels(student, teacher, s_aug, d, teacher_flies=True)
    np.testing.assert_array_equal(flown, teacher.select_action(s_aug))   # the first batch: the teacher flies


def test_student_recovers_a_known_linear_teacher():
    W = np.array([[-0.8, 0.0], [0.0, -0.8], [-0.4, 0.0], [0.0, -0.4]])

    class Linear:                               # a PD on the state, blind to the world values beside it
        def select_action(self, s):
            return np.clip(s[:, :4] @ W, -1, 1)

    settings = json.loads(json.dumps(adaptation.teacher_settings("CA", 1000, 16, 0)))
    res, _ = teacher_student.dagger(Linear(), settings, 0, ladder.world("nominal"), SCALE, steps=2000, vehicles=16,
                               lr=3e-3, validate_every=2000)
    student = checkpoints.load_actor(res.actor_state, checkpoints.configs(settings)[3], ut.EnvConfig())
    gaps, sizes = [], []

    def fly(s, O):                              # the student flies; on each of its states, how far from the teacher
        a = student.select_action(s)
        gaps.append(a - Linear().select_action(s))
        sizes.append(Linear().select_action(s))
        return a

    ut.evaluate(fly, sc.scenario_episodes("fixed", 16, 5, ut.EnvConfig()), 60, seed=5)
    rms = lambda x: float(np.sqrt(np.mean(np.square(x))))
    assert rms(gaps) < 0.1 * rms(sizes)


def _rows(label, seeds, values, scenario="fixed"):
    return [{"agent": label, "training": "-" if label.startswith(("PD", "PID")) else "F", "seed": seed,
             "scenario": scenario, "episode": i, "E_y": v, "E_z": v, "E_y_meas": v, "E_z_meas": v, "exited": 0}
            for seed in seeds for i, v in enumerate(values)]


def test_regret_arithmetic_on_a_hand_case():
    rows = (_rows("PID-ceiling", [0], [2.0, 2.0, 2.0]) + _rows("PD-ceiling", [0], [1.0, 1.0, 1.0])
            + _rows("PID-range", [0], [4.0, 4.0, 4.0]) + _rows("PD-range", [0], [3.0, 3.0, 3.0])
            + _rows("CA-F-h16s16", [0, 1, 2], [1.5, 1.5, 1.5]))
    cells = verdicts.Cells(rows, n_boot=400)
    assert range_regret.best_specialist(cells, "latency_100ms", "fixed", "mean") == ("PD-ceiling", 1.0)
    r, lo, hi = range_regret.ratio(cells, "CA-F-h16s16", "PD-ceiling", "fixed", "y")
    assert (r, lo, hi) == (1.5, 1.5, 1.5)                                  # constant episodes: no spread
    out = range_regret.regret_rows({"latency_100ms": cells, "nominal": cells}, ["CA-F-h16s16"])
    assert {float(x["ratio"]) for x in out} == {1.5}
    # the worst and the geometric mean over two worlds, one ratio 1.5 and one 2/3 (a hand-made second row)
    second = dict(next(x for x in out if x["axis"] == "mean"), world="wind_1.5", ratio="0.6667")
    worst, where, gm, n = range_regret.worst_and_mean(out + [second], "CA-F-h16s16", scenarios=("fixed",))
    assert (worst, n) == (1.5, 3) and where.startswith("latency_100ms")
    assert gm == pytest.approx((1.5 * 1.5 * 0.6667) ** (1 / 3), rel=1e-6)
    # a world the controller's training distribution holds is left out of its worst and mean
    rungs = [dict(x, controller="MLAE-F-h16s16-rungs") for x in out + [second]]      # its pick holds all three
    assert range_regret.worst_and_mean(rungs, "MLAE-F-h16s16-rungs", scenarios=("fixed",)) is None
    held = rungs + [dict(second, controller="MLAE-F-h16s16-rungs", world="autopilot_0.5", ratio="1.2")]
    assert range_regret.worst_and_mean(held, "MLAE-F-h16s16-rungs", scenarios=("fixed",))[:2] == (1.2, "autopilot_0.5, fixed")


def test_held_out_every_judged_arm_is_judged_only_where_its_training_never_went():
    """Every arm with committed runs: the world its runs recorded (meta.json) is the one ARMS names, and every held-out
    world its distribution holds is in `in_distribution` (so marked and left out); the answered arms hold none."""
    for arm in range_design.ARMS:
        runs = range_design.arm_runs(arm)
        if not runs:
            continue
        recorded = {json.loads((r / "meta.json").read_text())["settings"]["train_cfg"]["fidelity"] for r in runs}
        assert recorded == {range_design.ARMS[arm][1]}, arm
        world = recorded.pop()
        named = set(fd.RANDOMISED.rungs) if world == "randomised" else set() if world in ladder.ranges.RANGES else {world}
        assert named & set(range_design.HELD_OUT) == range_design.in_distribution(arm), arm
    for arm in range_design.ANSWERED:
        assert not range_design.in_distribution(arm), arm
    assert range_design.in_distribution("MLAE-F-h16s16-rungs") >= {"nominal", "wind_1.5"}
    for arm, world in range_design.SPECIALISTS.items():
        assert range_design.in_distribution(arm) == {world}


def test_adaptation_bad_flags_get_one_clear_error(tmp_path, capsys):
    code = adaptation.main(["student", "--teacher", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")])
    assert code == 2 and "nowhere" in capsys.readouterr().err
    ordinary = range_design.OUT / "arms" / "CA-F-h16s16"
    code = adaptation.main(["student", "--teacher", str(ordinary), "--seed", "0", "--out", str(tmp_path / "o")])
    assert code == 2 and "not a teacher" in capsys.readouterr().err
    with pytest.raises(SystemExit):                                       # a student setting without a teacher
        adaptation.main(["student", "--vehicles", "8", "--out", str(tmp_path / "o")])
    code = adaptation.main(["teacher", "--steps", "0", "--out", str(tmp_path / "o")])
    assert code == 2 and "--steps" in capsys.readouterr().err


def test_adaptation_a_teacher_whose_history_does_not_fit_is_refused(tmp_path):
    settings = adaptation.teacher_settings("CA", 1000, 16, 16)
    agent = TD3(ut.STATE_DIM + len(PRIVILEGED), 2, 1.0, checkpoints.configs(settings)[3])   # no history
    rd = RunDir(tmp_path / "runs" / "CA-F-s0")
    rd.path.mkdir(parents=True)
    save_checkpoint(rd, agent.actor.state_dict(), "CA", "F", 0, 0, settings)
    with pytest.raises(checkpoints.CheckpointError, match="history 16"):
        teacher_student.load_teacher(rd.path)


def test_range_study_retest_new_seeds_flies_only_the_seeds_not_in_the_file(tmp_path):
    from experiments import files, range_study
    arm, world, src = "CA-F-h16s16@nominal", "nominal", HERE / "results" / "ranges"
    shutil.copy(src / "tuned.json", tmp_path / "tuned.json")
    shutil.copytree(src / "arms" / arm / "runs", tmp_path / "arms" / arm / "runs")
    committed = files.read_csv(src / "worlds" / f"{world}.csv")
    (tmp_path / "worlds").mkdir()
    files.write_csv(tmp_path / "worlds" / f"{world}.csv",
                    [r for r in committed if not (r["agent"] == arm and r["seed"] == "9")], files.RESULT_FIELDS)
    path = range_study.retest(world, out=tmp_path, arm=arm, new_seeds=True)
    key = lambda r: tuple(r[k] for k in files.RESULT_FIELDS)
    assert sorted(map(key, files.read_csv(path))) == sorted(map(key, committed))      # seed 9 flown again, alike
    assert json.loads(path.with_name(f"{world}.{arm}.timing.json").read_text())["policies"] == 1
    with pytest.raises(files.UsageError, match="--new-seeds"):
        range_study.retest(world, out=tmp_path, new_seeds=True)
