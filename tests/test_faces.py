"""Tests of the public faces beyond the method: the tuned baselines, the test protocols, paper_tests,
checkpoints and UAVTrack-v0.  Conventions: test_uavtrack.py's.
"""

from __future__ import annotations

import dataclasses
import math
import re
import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import baselines
import ladder
import checkpoints
from ladder import fidelity as fd
import paper_tests
import protocols as pr
import rewards as rw
import scenarios as sc
import tag_camera as camera
import training as trn
import uavtrack as ut
import uavtrack_gym as ug
from experiments import files
from td3 import ReplayBuffer, TD3

from test_uavtrack import HERE  # the shared helpers

torch.set_num_threads(1)


# =============================================================================
# baselines
# =============================================================================

def test_baselines_pid_resets_with_each_evaluation_and_is_bounded():
    pid = baselines.PIDPolicy(baselines.PIDGains(kp=(1.0, 1.0), ki=(2.0, 2.0), kd=(1.0, 1.0), integral_max_mps2=0.5))
    eps = sc.paper_test_episodes("fixed", 4, ut.EnvConfig())
    first = ut.evaluate(pid, eps, 50, seed=1)["E"]
    assert np.all(np.abs(pid.ki * pid.integral) <= 0.5 + 1e-12)
    np.testing.assert_array_equal(ut.evaluate(pid, eps, 50, seed=1)["E"], first)   # reset: the same again


def pid_observation(e: list, de: list) -> np.ndarray:
    """O (N, 9) with the relative position error e (N, 2: y, z, m) and its rate de (m/s); the rest zero."""
    O = np.zeros((len(e), 9))
    O[:, 1:3], O[:, 4:6] = e, de
    return O


def test_baselines_pid_does_not_integrate_while_saturated_in_the_errors_direction():
    # kp = ki = kd = 1, a clamp far away (|I| <= 10 m s); dt 0.1 s, a_max 2 m/s^2; five calls, constant O.
    pid = baselines.PIDPolicy(baselines.PIDGains(kp=(1.0, 1.0), ki=(1.0, 1.0), kd=(1.0, 1.0), integral_max_mps2=10.0))
    # UAV 0: y error 3 m (u = 3 >= 2, saturated towards the error: not integrated), z error 0.5 m (u < 2:
    # integrated, 0.05 m s a call).  UAV 1: y error -0.2 m closing at 5 m/s (u = 4.8, saturated against
    # the error: integrated, -0.02 a call), z at rest (integrates 0).
    O = pid_observation([[3.0, 0.5], [-0.2, 0.0]], [[0.0, 0.0], [5.0, 0.0]])
    commands = [pid(None, O) for _ in range(5)]
    np.testing.assert_allclose(pid.integral, [[0.0, 0.25], [-0.1, 0.0]], atol=1e-12)
    # z of UAV 0: u / a_max = (0.5 + 0.05 k) / 2 on call k; both y commands saturated at +1
    np.testing.assert_allclose([c[0, 1] for c in commands], [0.25, 0.275, 0.3, 0.325, 0.35], atol=1e-12)
    assert all(c[0, 0] == 1.0 and c[1, 0] == 1.0 for c in commands)
    # the error reverses to -0.5 m: no wound-up integral holds the command positive (it would be
    # (-0.5 + 1.5) / 2 = +0.5 had the five saturated calls been integrated)
    np.testing.assert_allclose(pid(None, pid_observation([[-0.5, 0.5]] * 2, [[0.0, 0.0]] * 2))[0, 0], -0.25,
                               atol=1e-12)


def test_baselines_pid_clamps_the_integral_term():
    # ki 4, clamp |ki I| <= 0.2 m/s^2, so |I| <= 0.05 m s; kp 1, kd 0; errors +-0.3 m never saturate
    # (u <= 0.3 + 0.2 = 0.5 < 2), so only the clamp bounds the integral: 0.03, then 0.05 from the second call.
    pid = baselines.PIDPolicy(baselines.PIDGains(kp=(1.0, 1.0), ki=(4.0, 4.0), kd=(0.0, 0.0), integral_max_mps2=0.2))
    O = pid_observation([[0.3, -0.3]], [[0.0, 0.0]])
    y = [pid(None, O)[0, 0] for _ in range(11)]
    np.testing.assert_allclose(pid.integral, [[0.05, -0.05]], atol=1e-12)
    # u / 2 = (0.3 + 4 I) / 2 with I = 0, 0.03, then 0.05: 0.15, 0.21, then 0.25 (unclamped, the 11th
    # would be (0.3 + 4 * 0.3) / 2 = 0.75)
    np.testing.assert_allclose(y, [0.15, 0.21] + [0.25] * 9, atol=1e-12)


def test_baselines_tune_pd_returns_the_gains_that_flew_best():
    # Re-fly the returned gains and their grid neighbours on the RP starts, one evaluate per gain set:
    # the returned set must score no worse than any neighbour (re-flown here, one gain set at a time).
    kp_grid, kd_grid = (2.0, 4.0, 8.0, 16.0, 32.0), (2.0, 4.0, 8.0, 16.0)
    best = baselines.tune_pd(kp_grid=kp_grid, kd_grid=kd_grid)
    starts, cfg = sc.rp_starts(), ut.EnvConfig()

    def flown(kp, kd):
        g = ut.PDGains(kp=(1.0, kp, kp), kd=(1.0, kd, kd))
        return float(ut.evaluate(ut.pd_policy(g), sc.fixed_episodes(starts, cfg), cfg.max_epsd_stps, 0)["E"].mean())

    kp, kd = best.kp[1], best.kd[1]
    assert best.kp[1] == best.kp[2] and best.kd[1] == best.kd[2] and best.kp[0] == best.kd[0] == 1.0
    i, j = kp_grid.index(kp), kd_grid.index(kd)
    neighbours = [(kp_grid[a], kd_grid[b]) for a, b in ((i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1))
                  if 0 <= a < len(kp_grid) and 0 <= b < len(kd_grid)]
    assert neighbours
    mine = flown(kp, kd)
    assert all(mine <= flown(a, b) for a, b in neighbours)


def test_baselines_robust_objective_is_the_median_or_mean_episode_error_of_each_gain():
    # 2 gains x 3 episodes: gain 0's episodes err (E_y + E_z) / 2 = 1, 2, 10 cm; gain 1's 3, 3, 3 cm
    E = np.array([[1, 1], [1, 3], [10, 10], [2, 4], [3, 3], [4, 2]], float)
    np.testing.assert_allclose(baselines.robust_objective(E, 2, "median"), [2.0, 3.0])   # median: gain 0
    np.testing.assert_allclose(baselines.robust_objective(E, 2, "mean"), [13 / 3, 3.0])  # mean: gain 1
    with pytest.raises(ValueError, match="statistic must be 'median' or 'mean', got 'max'"):
        baselines.robust_objective(E, 2, "max")


def test_baselines_tune_robust_returns_the_gains_of_the_least_objective_over_the_range():
    eps = sc.scenario_episodes("fixed", 3, 10_000, ut.EnvConfig())
    grid = {"kp": (1.0, 4.0), "kd": (1.0, 4.0)}
    gains, best, table = baselines.tune_robust("PD", eps, "ranges", 10_000, grid=grid)
    (kp, kd), value = min(table.items(), key=lambda kv: kv[1])
    assert len(table) == 4 and best == value and gains.kp[1:] == (kp, kp) and gains.kd[1:] == (kd, kd)
    # each entry is its gain's median over the three episodes, flown alone in the same drawn worlds
    alone = ut.evaluate(ut.pd_policy(ut.PDGains(kp=(1.0, kp, kp), kd=(1.0, kd, kd))), eps, 200, 10_000,
                        world=ladder.world("ranges"), draw_keys=np.arange(3))["E"]
    assert value == pytest.approx(float(np.median(alone.mean(axis=1))))
    pid, _, table = baselines.tune_robust("PID", eps, "nominal", 10_000, grid={"kp": (2.0,), "ki": (0.0, 1.0), "kd": (2.0,)})
    assert len(table) == 2 and pid.kp == (2.0, 2.0) and pid.ki[0] in (0.0, 1.0)


# =============================================================================
# protocols (each reading of the paper's test against a hand-computed case)
# =============================================================================

def test_protocols_nominal_scores_the_rms_of_uavtrack_evaluate_bit_for_bit():
    # The nominal protocol is the test before it was configurable: evaluate's own RMS on the
    # scenarios' test episodes, TEST_STEPS long, the camera seeded by TEST_SEEDS.
    pd = ut.pd_policy(ut.PDGains())
    rows = paper_tests.score(pd, 4, "PD", protocol="nominal")
    for scenario in sc.SCENARIOS:
        res = ut.evaluate(pd, sc.paper_test_episodes(scenario, 4, ut.EnvConfig()), sc.TEST_STEPS[scenario],
                          seed=sc.TEST_SEEDS[scenario])
        got = [r for r in rows if r["scenario"] == scenario]
        assert [r["E_y"] for r in got] == [f"{v:.4f}" for v in res["E"][:, 0]]
        assert [r["E_z_meas"] for r in got] == [f"{v:.4f}" for v in res["E_meas"][:, 1]]


def test_protocols_accumulated_metrics_against_hand_computed_sums():
    # y errors 1, 2, 2 cm and z errors 3, 0, 4 cm over three steps of 0.1 s
    err = np.array([[[0.01, 0.03]], [[0.02, 0.0]], [[0.02, 0.04]]])            # (steps, N=1, 2), m
    want = {"rms": (math.sqrt(9 / 3), math.sqrt(25 / 3)), "root_sum_sq": (3.0, 5.0), "sum_abs": (5.0, 7.0),
            "sum_abs_dt": (0.5, 0.7)}
    for metric, (y, z) in want.items():
        assert np.allclose(pr.accumulated(err, None, metric, 0.1), [[y, z]]), metric
    # an episode that ends after its 2nd step counts 1, 2 cm and 3, 0 cm only
    want2 = {"rms": (math.sqrt(5 / 2), math.sqrt(9 / 2)), "root_sum_sq": (math.sqrt(5), 3.0), "sum_abs": (3.0, 3.0),
             "sum_abs_dt": (0.3, 0.3)}
    for metric, (y, z) in want2.items():
        assert np.allclose(pr.accumulated(err, np.array([2]), metric, 0.1), [[y, z]]), metric
    with pytest.raises(ValueError, match="'mean_abs'"):
        pr.accumulated(err, None, "mean_abs", 0.1)


def test_protocols_fixed_test_may_end_at_algorithm_3s_terminal_state():
    # A UAV that starts on the tag, at rest, is in the terminal state after its first step: evaluate
    # records step 1, and a protocol ending fixed episodes on success counts that step alone.
    cfg = ut.EnvConfig()
    on_tag = sc.fixed_episodes(np.array([[cfg.x_tag_m - cfg.d_ref_m, 0.0, cfg.tag_center_z_m],
                                         [0.0, 0.5, 0.5]]), cfg)
    res = ut.evaluate(ut.pd_policy(ut.PDGains()), on_tag, 50, seed=0)
    assert res["success_step"][0] == 1
    assert res["success_step"][1] > 1                              # from 0.5 m away it takes longer
    ended = pr.Protocol(fixed_ends_on_success=True, metric="root_sum_sq").score(res, "fixed", cfg.dt_s)[0]
    assert np.allclose(ended[0], 100 * np.abs(res["err"][0, 0]))   # one step: sqrt(e1^2) = |e1|
    k = res["success_step"][1]
    assert np.allclose(ended[1], 100 * np.sqrt(np.sum(res["err"][:k, 1] ** 2, axis=0)))
    moving = ut.evaluate(ut.pd_policy(ut.PDGains()), sc.paper_test_episodes("square", 2, cfg), 20, seed=2)
    assert (moving["success_step"] == 0).all()                     # moving targets never end on success


def test_protocols_rp_starts_are_the_nine_rp_positions_in_turn():
    cfg = ut.EnvConfig()
    eps = pr.Protocol(fixed_starts="rp").episodes("fixed", 11, cfg)
    assert np.allclose(eps.drone_start[0], (0, 0.15, 0.5)) and np.allclose(eps.drone_start[8], (0, -0.5, 1.5))
    assert np.allclose(eps.drone_start[9], (0, 0.15, 0.5)) and np.allclose(eps.drone_start[10], (0, 0.15, 1.15))
    sq = pr.Protocol(square_starts="rp").episodes("square", 3, cfg)
    assert np.allclose(sq.drone_start[2], (0, 0.15, 1.5))
    assert np.allclose(sq.targets.position(0.0), pr.NOMINAL.episodes("square", 3, cfg).targets.position(0.0))


def test_protocols_square_of_another_side_and_speed():
    # side 0.5 m at 0.4 m/s: the tag starts at the centre + (-0.25, -0.25) and after 1.25 s (one side)
    # is at (+0.25, -0.25), after 2.5 s at (+0.25, +0.25)
    cfg = ut.EnvConfig()
    eps = pr.Protocol(square_side_m=0.5, square_speed_mps=0.4).episodes("square", 2, cfg)
    centre = np.array([cfg.x_tag_m, 0.0, cfg.tag_center_z_m])
    for t, (y, z) in ((0.0, (-0.25, -0.25)), (1.25, (0.25, -0.25)), (2.5, (0.25, 0.25)), (0.625, (0.0, -0.25))):
        assert np.allclose(eps.targets.position(t), centre + (0, y, z)), t


def test_protocols_blinking_jumps_their_size_and_period():
    cfg = ut.EnvConfig()
    p = pr.Protocol(blink_jump_m=(0.1, 0.075), blink_period_s=1.5, blinking_steps=200)
    eps = p.episodes("blinking", 64, cfg)
    j = eps.targets.jumps
    assert j.shape[1] == math.ceil(200 * 0.1 / 1.5) + 1                 # periods drawn for 20 s
    assert np.abs(j[:, :, 0]).max() <= 0.1 and np.abs(j[:, :, 1]).max() <= 0.075 and (j[:, 0] == 0).all()
    assert np.abs(j[:, 1:, 0]).max() > 0.09                            # uniform: it does reach near the bound
    centre = np.array([cfg.x_tag_m, 0.0, cfg.tag_center_z_m])
    assert np.allclose(eps.targets.position(1.49), centre)
    assert np.allclose(eps.targets.position(1.5)[:, 1:], centre[1:] + j[:, 1])
    assert np.allclose(eps.targets.position(3.0)[:, 1:], centre[1:] + j[:, 2])
    still = pr.Protocol(blink_jump_m=(0.0, 0.0), blink_camera_off_s=1.0).episodes("blinking", 4, cfg)
    assert np.allclose(still.targets.position(7.7), centre)


def test_protocols_blinking_camera_is_blind_on_its_schedule():
    # period 1.5 s, blind 1 s, at 10 Hz: blind at steps 0-9, sees at 10-14, blind at 15-24 ...
    assert [fd.blind(k, 1.5, 1.0, 0.1) for k in (0, 9, 10, 14, 15, 24, 25)] == [True, True, False, False, True,
                                                                                  True, False]
    with pytest.raises(ValueError, match="blink_off_s=0.05"):
        fd.blind(3, 1.5, 0.05, 0.1)
    cfg = ut.EnvConfig()
    p = pr.Protocol(blink_jump_m=(0.0, 0.0), blink_period_s=1.5, blink_camera_off_s=1.0)
    res = ut.evaluate(ut.pd_policy(ut.PDGains()), p.episodes("blinking", 3, cfg), 45, seed=3, record=True,
                      world=p.world("blinking"))
    detected = res["series"]["detected"]                            # (steps, N): row k is step k + 1
    blind = np.array([(k + 1) % 15 < 10 for k in range(45)])
    assert not detected[blind].any() and detected[~blind].mean() > 0.8
    assert p.world("fixed").fidelity == fd.NOMINAL              # the other tests see as always
    with pytest.raises(ValueError, match="randomised"):
        p.world("blinking", "randomised")


def test_protocols_measured_error_and_the_pds_gains():
    cfg = ut.EnvConfig()
    res = ut.evaluate(ut.pd_policy(ut.PDGains()), sc.paper_test_episodes("fixed", 3, cfg), 30, seed=1)
    E, E_meas = pr.Protocol(error="measured").score(res, "fixed", cfg.dt_s)
    assert np.array_equal(E, E_meas) and np.allclose(E, res["E_meas"])
    g = pr.Protocol(pd_kp=0.5, pd_kd=2.0).pd_gains()
    assert g.kp == (1.0, 0.5, 0.5) and g.kd == (1.0, 2.0, 2.0) and g.kp_yaw == ut.PDGains().kp_yaw


def test_protocols_episode_lengths_are_the_steps_flown_and_scored():
    # A fixed test one step long, scored by sum |e|: each episode's E is its error after that one step,
    # which a 1-step evaluate of the same episodes gives; 3 steps give the sum of three.
    cfg = ut.EnvConfig()
    pd = ut.pd_policy(ut.PDGains())
    for steps in (1, 3):
        p = pr.Protocol(fixed_steps=steps, metric="sum_abs")
        assert p.steps("fixed") == steps and p.steps("square") == sc.TEST_STEPS["square"]
        rows = [r for r in paper_tests.score(pd, 2, "PD", protocol=p) if r["scenario"] == "fixed"]
        res = ut.evaluate(pd, sc.paper_test_episodes("fixed", 2, cfg), steps, seed=sc.TEST_SEEDS["fixed"])
        want = 100 * np.abs(res["err"]).sum(axis=0)                     # (N, 2), cm
        assert [float(r["E_y"]) for r in rows] == pytest.approx(want[:, 0], abs=1e-4)
        assert [float(r["E_z"]) for r in rows] == pytest.approx(want[:, 1], abs=1e-4)


def test_protocols_refuse_unknown_readings_naming_them():
    with pytest.raises(ValueError, match="'bogus'.*nominal"):
        pr.resolve("bogus")
    with pytest.raises(ValueError, match="'bogus'.*nominal"):
        paper_tests.score(ut.pd_policy(ut.PDGains()), 2, protocol="bogus")
    for bad, match in ((dict(metric="mean"), "'mean'"), (dict(fixed_starts="far"), "'far'"),
                       (dict(square_steps=0), "square_steps"), (dict(blink_camera_off_s=4.0), "blink_camera_off_s"),
                       (dict(square_side_m=float("nan")), "square_side_m"), (dict(blink_jump_m=(0.1,)), "blink_jump_m")):
        with pytest.raises(ValueError, match=match):
            pr.Protocol(**bad)


# =============================================================================
# paper_tests
# =============================================================================

def test_paper_tests_score_refuses_a_policy_that_returns_nan_or_the_wrong_shape():
    with pytest.raises(ValueError, match="nan"):
        paper_tests.score(lambda s, O: np.full((len(s), 2), np.nan), 2)
    with pytest.raises(ValueError, match=r"shape \(2, 3\)"):
        paper_tests.score(lambda s, O: np.zeros((len(s), 3)), 2)
    for n in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="n_episodes must be a positive integer"):
            paper_tests.score(lambda s, O: np.zeros((len(s), 2)), n)


def test_paper_tests_give_the_rows_of_results_csv():
    pd = ut.pd_policy(ut.PDGains())
    rows = paper_tests.score(pd, 4, "PD", "-", 0)
    assert list(rows[0]) == files.RESULT_FIELDS == paper_tests.FIELDS
    # the call sequence run_experiments used before the tests were public, seeds written out
    for scenario, seed in (("fixed", 1), ("square", 2), ("blinking", 3)):
        eps = sc.scenario_episodes(scenario, 4, seed, ut.EnvConfig())
        res = ut.evaluate(pd, eps, sc.TEST_STEPS[scenario], seed=seed)
        mine = [r for r in rows if r["scenario"] == scenario]
        assert [r["E_y"] for r in mine] == [f"{e:.4f}" for e in res["E"][:, 0]]
        assert [r["E_z_meas"] for r in mine] == [f"{e:.4f}" for e in res["E_meas"][:, 1]]
    # and the values it gave (PD, 4 episodes) before the change
    assert [(r["E_y"], r["E_z"]) for r in rows[::4]] == [("0.2936", "9.7904"), ("8.2927", "7.0572"),
                                                         ("13.7461", "12.0484")]
    assert paper_tests.episodes("blinking", 4).drone_start.tobytes() == eps.drone_start.tobytes()


@pytest.mark.parametrize("rung", ["nominal", "realistic"])
def test_paper_tests_score_batch_gives_each_policy_the_rows_it_gets_alone(rung):
    # three different policies, one of them stateful (the PID's integrator), flown side by side
    policies = [ut.pd_policy(ut.PDGains()), baselines.PIDPolicy(baselines.PIDGains()),
                lambda s, O: np.tanh(3.0 * s[:, :2] - 0.5 * s[:, 2:4])]
    labels = [("PD", "-", 0), ("PID", "-", 0), ("P", "F", 7)]
    batch = paper_tests.score_batch(policies, labels, 3, fidelity=rung)
    assert batch == [paper_tests.score(p, 3, *label, fidelity=rung) for p, label in zip(policies, labels)]
    assert batch[0] != batch[2]                     # the copies did fly different policies
    with pytest.raises(ValueError, match=r"policy of \('bad', 'F', 1\).*shape \(3, 3\)"):
        paper_tests.score_batch([policies[0], lambda s, O: np.zeros((len(s), 3))],
                                [("PD", "-", 0), ("bad", "F", 1)], 3)


# =============================================================================
# checkpoints
# =============================================================================

def numpy_actor(state: dict, s: np.ndarray) -> np.ndarray:
    """mu(s) written out from a checkpoint's flat parameters (nets.StackedMLP's layout: per layer W (in, out)
    then b (out), stack 1; ReLU between layers, tanh on the last, max action 1)."""
    flat, sizes, at, x = state["flat"].double().numpy(), state["sizes"], 0, s
    for l, (i, o) in enumerate(zip(sizes[:-1], sizes[1:])):
        w, b = flat[at:at + i * o].reshape(i, o), flat[at + i * o:at + i * o + o]
        at += i * o + o
        x = x @ w + b
        x = np.maximum(x, 0) if l < len(sizes) - 2 else np.tanh(x)
    assert at == len(flat)
    return x


def test_checkpoints_load_agent_makes_a_committed_actor_a_policy():
    run = HERE / "results" / "paper20" / "runs" / "MLAE-F-s14"
    agent = checkpoints.load_agent(run)
    assert (agent.agent, agent.training, agent.seed, agent.path) == ("MLAE", "F", 14, run / "actor.pt")
    assert agent.labels == {"agent": "MLAE", "training": "F", "seed": 14} and agent.env_cfg == ut.EnvConfig()
    s = np.random.default_rng(0).uniform(-1, 1, (5, 4))
    state = torch.load(run / "actor.pt", weights_only=True)["actor"]
    np.testing.assert_allclose(agent.policy(s, np.zeros((5, 9))), numpy_actor(state, s), atol=1e-5)
    same = checkpoints.load_agent(run / "actor.pt")                 # the file itself: the same agent
    np.testing.assert_array_equal(same.policy(s, None), agent.policy(s, None))
    # an arm trained under 100 ms of delay with the last 2 actions in its state: labelled, and given 4 + 2 * 2 values
    arm = checkpoints.load_agent(HERE / "results/fidelity/arms/latency_100ms_h2/runs/C-F-s0")
    assert arm.agent == "C@latency_100ms+h2" and arm.env_cfg.action_history == 2
    assert arm.policy(np.zeros((3, 8)), None).shape == (3, 2)


def test_checkpoints_load_agent_refuses_bad_input_naming_the_path(tmp_path):
    corrupt = tmp_path / "corrupt" / "actor.pt"
    corrupt.parent.mkdir()
    corrupt.write_bytes((HERE / "results/paper20/runs/MLAE-F-s14/actor.pt").read_bytes()[:100])
    foreign = tmp_path / "foreign.pt"
    torch.save({"something": torch.zeros(1)}, foreign)
    old = tmp_path / "old.pt"
    torch.save({"actor": {}, "agent": "C", "training": "F", "seed": 0}, old)
    for path, why in ((tmp_path / "nowhere", "does not exist"), (tmp_path, "is not a run folder"),
                      (corrupt.parent, "cannot be read"), (corrupt, "cannot be read"),
                      (foreign, "not a uavtrack checkpoint"), (old, "checkpoint format 1, expected 3")):
        with pytest.raises(checkpoints.CheckpointError) as e:
            checkpoints.load_agent(path)
        assert str(path) in str(e.value) and why in str(e.value) and "\n" not in str(e.value)


def test_checkpoints_readme_snippet_loads_and_scores_a_committed_agent():
    readme = (HERE / "README.md").read_text()
    code = next(b for b in re.findall(r"```python\n(.*?)```", readme, re.S) if "checkpoints.load_agent(" in b)
    p = subprocess.run([sys.executable, "-c", code], cwd=HERE, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    median = float(re.fullmatch(r"median E_y, cm: (\S+)\n", p.stdout).group(1))
    assert 0 < median < 100                                           # an error in cm, below the area bound


# =============================================================================
# uavtrack_gym
# =============================================================================

def rollout(reset, step, actions):
    """Fly a fixed action sequence, resetting after each ending; every value each call returned."""
    out = [reset()]
    for a in actions:
        out.append(step(a))
        if np.any(out[-1][2]) or np.any(out[-1][3]):
            out.append(reset())
    return out


def test_uavtrack_gym_env_passes_gymnasiums_checker_without_a_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error")                        # check_env warns on e.g. infinite bounds
        for training in ("F", "FM"):
            env = gymnasium.make("UAVTrack-v0", agent="MLAE", training=training)
            assert isinstance(env.unwrapped, ug.UAVTrackEnv)
            check_env(env.unwrapped)
            s, info = env.reset(seed=0)
            s, r, terminated, truncated, info = env.step(env.action_space.sample())
            assert s.shape == (4,) and type(r) is float and type(terminated) is bool and type(truncated) is bool
            assert info["O"].shape == (9,)


def test_uavtrack_gym_rollout_is_bit_identical_to_tracking_env_through_the_curriculum():
    # FM, 600 steps: the switch to moving squares at env step 300, Algorithm 2's stage 2 from 300
    # (150 PD steps, then thirds of the 450 TD3 steps), stage 3 from 450; episodes end by exits too.
    seed, agent = 5, "MLAE"
    actions = 0.5 * np.random.default_rng(0).uniform(-1, 1, (600, 2))
    env = ug.UAVTrackEnv(agent, "FM", total_steps=600, pd_explr_stps=150)
    tc_ = dataclasses.replace(trn.TrainConfig(), total_steps=600, pd_explr_stps=150)
    assert env.curriculum == trn.Curriculum("FM", tc_)        # train's own schedule
    native = ut.TrackingEnv(1, trn.Curriculum("FM", tc_), rw.AGENTS[agent], seed=seed)
    seeded = iter([seed])

    def native_reset():
        s, info = native.reset()
        return s, {**info, "stage": native.stage, "moving": native.episodes.moving}

    gym_calls = rollout(lambda: env.reset(seed=next(seeded, None)), env.step, actions)
    nat_calls = rollout(native_reset, native.step, actions)
    assert len(gym_calls) == len(nat_calls) > 610                               # over ten episodes
    stages, moving = set(), set()
    for g, n in zip(gym_calls, nat_calls):
        assert g[0].tobytes() == n[0][0].tobytes()                              # observation, bit for bit
        assert g[-1]["O"].tobytes() == n[-1]["O"][0].tobytes()
        if len(g) == 5:
            assert np.float32(g[1]) == n[1][0] and (g[2], g[3]) == (n[2][0], n[3][0])
            assert g[4]["reward_terms"].tobytes() == n[4]["reward_terms"][0].tobytes()
        else:                                                                   # a reset: the curriculum's choice
            assert (g[1]["stage"], g[1]["moving"]) == (n[1]["stage"], n[1]["moving"])
            stages.add(g[1]["stage"]), moving.add(g[1]["moving"])
    assert stages == {1, 2, 3} and moving == {False, True}


def test_uavtrack_gym_pd_boosted_exploration_stores_the_same_transitions_as_train(monkeypatch):
    agents = []

    class Recording(TD3):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            agents.append(self)

    monkeypatch.setattr(trn, "TD3", Recording)
    seed, steps = 3, 400                           # PD exploration only; FM switches to squares at step 200
    trn.train("MLAE", "FM", seed, trn.TrainConfig(total_steps=steps, pd_explr_stps=steps, validate_every=10 ** 9,
                                                n_validation=1))
    env = ug.UAVTrackEnv("MLAE", "FM", total_steps=steps, pd_explr_stps=steps)
    rng, buffer = np.random.default_rng([seed, 1]), ReplayBuffer(4, 2, steps)     # train's noise stream
    s, info = env.reset(seed=seed)
    moving = set()
    while buffer.count < steps:
        assert env.exploring
        a = env.pd_explore(info["O"], rng)                       # Algorithm 1: the PD plus noise
        s2, r, terminated, truncated, info = env.step(a)
        buffer.add(s, a, s2, r, terminated)
        moving.add(info["moving"])
        s = s2
        if terminated or truncated:
            s, info = env.reset()
    assert not env.exploring and moving == {False, True}
    assert agents[0].buffer.count == steps
    assert torch.equal(buffer.rows[:steps], agents[0].buffer.rows[:steps])


def test_uavtrack_gym_observation_bounds_hold_random_and_pd_episodes_including_exits():
    """200 UAVs with held random actions (most exit, fast) and 400 with the PD plus noise (the
    exploration's 0.3, and 1.0, which exits), half on RP starts, half on squares; a clipped
    observation warns, and the warning is an error here, so the unclipped estimates are checked."""
    rng = np.random.default_rng(0)
    peak, exits = np.zeros(4), 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for policy in ("random", "pd 0.3", "pd 1.0"):
            batch = ug.UAVTrackBatch(100, "C", "FM", total_steps=2, pd_explr_stps=0)    # squares from step 1
            for _ in range(2):                                   # the first batch fixed targets, then squares
                s, info = batch.reset(seed=int(rng.integers(1000)))
                held = rng.choice([-1.0, 1.0], (100, 2))
                while not batch.done:
                    if policy == "random":
                        change = rng.random(100) < 0.1
                        held[change] = rng.uniform(-1, 1, (change.sum(), 2))
                        a = held
                    else:
                        a = np.clip(batch.pd_action(info["O"]) + rng.normal(0, float(policy[3:]), (100, 2)), -1, 1)
                    s, r, terminated, truncated, info = batch.step(a)
                    assert s in batch.observation_space
                    peak = np.maximum(peak, np.abs(s[info["active"]]).max(axis=0))
                    exits += int(info["area_exceeded"][info["active"]].sum())
    assert exits > 250 and peak[0] > 1.0                  # the exit steps, past the area, were among them
    assert np.all(peak < ug.observation_high())


def test_uavtrack_gym_batch_samples_n_training_episodes_and_matches_tracking_env():
    tc_ = trn.TrainConfig()
    batch = ug.UAVTrackBatch(6, "MLA", "F")
    native = ut.TrackingEnv(6, trn.Curriculum("F", tc_), rw.AGENTS["MLA"], seed=4)
    actions = 0.3 * np.random.default_rng(1).uniform(-1, 1, (250, 6, 2))
    (sg, ig), (sn, inn) = batch.reset(seed=4), native.reset()
    assert len({tuple(p) for p in native.episodes.drone_start}) == 6                 # n episodes, not one
    assert sg.tobytes() == sn.tobytes() and ig["O"].tobytes() == inn["O"].tobytes()
    k, stored = 0, 0
    while not batch.done:
        g, n = batch.step(actions[k]), native.step(actions[k])
        act = g[4]["active"]
        assert g[0][act].tobytes() == n[0][act].tobytes()         # ended UAVs fly on, clipped to the bounds
        assert np.array_equal(g[0], np.clip(n[0], -ug.observation_high(), ug.observation_high()))
        assert np.array_equal(g[1][act], n[1][act]) and np.all(g[1][~act] == 0)
        assert np.array_equal(g[2], n[2] & act) and np.array_equal(g[3], n[3] & act)
        stored, k = stored + int(act.sum()), k + 1
    assert 0 < stored < 6 * k <= 6 * 200 and batch.env_steps == stored           # the clock counts transitions
    with pytest.raises(RuntimeError, match="call reset"):
        batch.step(actions[0])


def test_uavtrack_gym_vector_env_gives_the_new_episodes_O_after_an_auto_reset():
    envs = gymnasium.make_vec("UAVTrack-v0", num_envs=2, vectorization_mode="sync", agent="C")
    s, info = envs.reset(seed=0)
    resets, ended = 0, np.zeros(2, bool)
    for a in np.random.default_rng(2).choice([-1.0, 1.0], (80, 2, 2)):     # full thrust: exits within ~2 s
        s, r, terminated, truncated, info = envs.step(a)       # an ended sub-env is reset by this step
        # the observation is O's (y, z, v_y, v_z) on every step, auto-reset steps included (a missing
        # info["O"] would read as zeros there)
        np.testing.assert_array_equal(s, info["O"][:, [1, 2, 4, 5]].astype(np.float32))
        resets, ended = resets + int(ended.sum()), terminated | truncated
    assert resets >= 4


def test_uavtrack_gym_discount_and_reward_scale_price_the_endings_and_a_wrong_discount_is_refused():
    rc = rw.RewardConfig()
    worst = -(rc.w_p + rc.w0_v + rc.w0_a)
    for discount, scale in ((0.99, 0.01), (0.9, 1.0)):
        env = ug.UAVTrackEnv("C", "F", discount=discount, reward_scale=scale)
        env.reset(seed=0)
        for _ in range(100):
            s, r, terminated, truncated, info = env.step(np.array([1.0, 1.0]))     # straight out of the area
            if terminated:
                break
        assert info["area_exceeded"] and env.discount == discount and env.reward_scale == scale
        np.testing.assert_allclose(r, scale * worst / (1 - discount), rtol=1e-6)    # Algorithm 3, README 13
    env.check_discount(0.9)
    with pytest.raises(ValueError, match=r"discount 0\.9 .* with 0\.99: make both the same"):
        env.check_discount(0.99)


@pytest.mark.parametrize("kwargs, word", [({"total_steps": -5}, "total_steps must be a positive"),
                                          ({"total_steps": 0}, "total_steps must be a positive"),
                                          ({"pd_explr_stps": -1}, "pd_explr_stps must be a non-negative"),
                                          ({"discount": 1.0}, r"discount must be in \(0, 1\)"),
                                          ({"reward_scale": float("nan")}, "reward_scale must be positive"),
                                          ({"agent": "XY"}, "unknown agent 'XY'"),
                                          ({"render_mode": "ansi"}, "render_mode must be None or one of"),
                                          ({"flight": 1}, "unexpected keyword argument 'flight'")])
def test_uavtrack_gym_make_refuses_bad_arguments_naming_the_value(kwargs, word):
    with pytest.raises((ValueError, TypeError), match=word):
        gymnasium.make("UAVTrack-v0", **kwargs)


def test_uavtrack_gym_step_refuses_a_nan_action_and_never_flies_on_it():
    env = gymnasium.make("UAVTrack-v0").unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="nan"):
        env.step(np.array([np.nan, 0.0], np.float32))
    s, r, *_ = env.step(np.zeros(2, np.float32))
    assert np.isfinite(s).all() and np.isfinite(r)


def test_uavtrack_gym_render_rgb_array_shows_the_tag_where_the_camera_sees_it():
    env = gymnasium.make("UAVTrack-v0", render_mode="rgb_array")
    check_env(env.unwrapped, skip_render_check=False)
    env.reset(seed=3)
    img = env.render()
    assert img.shape == (ug.CAMERA_PANEL_PX[0], ug.CAMERA_PANEL_PX[1] + ug.VIEW_PANEL_PX, 3) and img.dtype == np.uint8
    # the tag's dark pixels in the camera panel lie where tag_camera projects its corners (half resolution)
    te = env.unwrapped.tracking_env
    q, tag = te.quad, te.episodes.targets.position(te.t_s)
    uv, front = camera.tag_corner_pixels(q.pos, q.roll, q.pitch, q.yaw, tag, te.camera_cfg)
    assert front.all()
    cam = img[:, :ug.CAMERA_PANEL_PX[1]]
    rows, cols = np.nonzero((cam == ug.TAG).all(axis=2))
    lo, hi = uv[0].min(axis=0) / 2, uv[0].max(axis=0) / 2
    assert len(rows) > 50 and lo[0] - 1 <= cols.min() and cols.max() <= hi[0] + 1
    assert lo[1] - 1 <= rows.min() and rows.max() <= hi[1] + 1
    assert (cam[6:20, 6:20] == ug.SEEN).all()              # the first fix is a detection
    plain = gymnasium.make("UAVTrack-v0")
    plain.reset(seed=3)
    assert plain.render() is None                          # no render_mode: nothing drawn
