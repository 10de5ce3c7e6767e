"""Bad input at the public faces: one ValueError (TypeError for a wrong type) naming the parameter
and the value, raised before any work is done."""
from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import torch

import rewards as rw
import ladder
import training as trn
import uavtrack_gym as ug

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("fields, error, words", [
    ({"total_steps": 1.5}, TypeError, "TrainConfig.total_steps must be a positive integer, got 1.5"),
    ({"total_steps": 0}, ValueError, "TrainConfig.total_steps must be a positive integer, got 0"),
    ({"total_steps": -5}, ValueError, "TrainConfig.total_steps must be a positive integer, got -5"),
    ({"total_steps": True}, TypeError, "TrainConfig.total_steps must be a positive integer, got True"),
    ({"pd_explr_stps": -1}, ValueError, "TrainConfig.pd_explr_stps must be a non-negative integer, got -1"),
    ({"total_steps": 100}, ValueError, "TrainConfig.pd_explr_stps must be at most total_steps (100), got 5000"),
    ({"validate_every": 0}, ValueError, "TrainConfig.validate_every must be a positive integer, got 0"),
    ({"n_validation": 2.0}, TypeError, "TrainConfig.n_validation must be a positive integer, got 2.0"),
    ({"validation_seed": -1}, ValueError, "TrainConfig.validation_seed must be a non-negative integer, got -1"),
    ({"pd_explr_noise": float("nan")}, ValueError, "TrainConfig.pd_explr_noise must be a finite number >= 0.0, got nan"),
    ({"pd_explr_noise": "0.3"}, TypeError, "TrainConfig.pd_explr_noise must be a finite number >= 0.0, got '0.3'"),
    ({"fm_fixed_fraction": 1.5}, ValueError, "TrainConfig.fm_fixed_fraction must be a finite number in [0.0, 1.0], got 1.5"),
    ({"start_jitter_m": float("inf")}, ValueError, "TrainConfig.start_jitter_m must be a finite number >= 0.0, got inf"),
    ({"relabel_buffer": 1}, TypeError, "TrainConfig.relabel_buffer must be True or False, got 1"),
    ({"stage_fractions": (0.5, 0.5)}, TypeError, "TrainConfig.stage_fractions must be 3 finite non-negative shares "
                                                 "adding up to 1, got (0.5, 0.5)"),
    ({"stage_fractions": (0.5, 0.6, -0.1)}, ValueError, "TrainConfig.stage_fractions must be 3 finite non-negative "
                                                        "shares adding up to 1, got (0.5, 0.6, -0.1)"),
    ({"fidelity": 3}, TypeError, "TrainConfig.fidelity must be a world's name, got 3"),
    ({"vehicles": 0}, ValueError, "TrainConfig.vehicles must be a positive integer, got 0"),
    ({"update_every": 2.0}, TypeError, "TrainConfig.update_every must be a positive integer, got 2.0"),
])
def test_train_config_refuses_a_bad_field_naming_it_and_the_value(fields, error, words):
    with pytest.raises(error, match=re.escape(words)):
        trn.TrainConfig(**fields)
    with pytest.raises(error, match=re.escape(words)):      # a replace builds a TrainConfig too
        dataclasses.replace(trn.TrainConfig(), **fields)


def test_train_refuses_a_world_that_is_not_the_one_its_config_names():
    tc = trn.TrainConfig(total_steps=400, pd_explr_stps=100, fidelity="bogus")
    with pytest.raises(ValueError, match=re.escape("TrainConfig.fidelity is 'bogus' but the world given is")):
        trn.train("MLAE", "F", 0, tc)                       # the paper's world is "nominal"
    with pytest.raises(ValueError, match=re.escape("unknown world 'bogus'")):
        ladder.world("bogus")                               # and the ladder names no such world


def test_train_config_with_budget_refuses_a_non_integer_budget():
    with pytest.raises(TypeError, match=re.escape("total_steps must be a positive integer, got 1.5")):
        trn.TrainConfig().with_budget(1.5)
    assert trn.TrainConfig().with_budget(600).pd_explr_stps == 150      # the rule of --steps, unchanged


@pytest.mark.parametrize("kwargs, error, words", [
    ({"total_steps": 1.5}, TypeError, "total_steps must be a positive integer, got 1.5"),
    ({"pd_explr_stps": 2.5}, TypeError, "pd_explr_stps must be a non-negative integer, got 2.5"),
    ({"pd_explr_stps": 30_000}, ValueError, "pd_explr_stps must be at most total_steps (20000), got 30000"),
])
def test_gym_make_refuses_a_non_integer_budget(kwargs, error, words):
    with pytest.raises(error, match=re.escape(words)):
        gymnasium.make("UAVTrack-v0", **kwargs)


@pytest.mark.parametrize("n, error", [(0, ValueError), (-1, ValueError), (1.5, TypeError), (True, TypeError)])
def test_uavtrack_batch_refuses_a_num_envs_that_is_not_a_positive_integer(n, error):
    with pytest.raises(error, match=re.escape(f"num_envs must be a positive integer, got {n!r}")):
        ug.UAVTrackBatch(n)


@pytest.mark.parametrize("flag, value", [("--exit-price-factor", "nan"), ("--reward-scale", "inf"),
                                         ("--penalty-scale", "-inf")])
def test_cli_refuses_a_non_finite_scale_before_creating_out(tmp_path, flag, value):
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, str(ROOT / "run_experiments.py"), "--quick", "--no-report", "--out", str(out),
                        f"{flag}={value}"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and not out.exists()
    assert p.stderr == f"error: {flag} must be a finite positive number, got {value}\n"


@pytest.mark.parametrize("flag", ["--vehicles", "--update-every", "--batch-size"])
def test_cli_refuses_a_schedule_count_below_one_before_creating_out(tmp_path, flag):
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, str(ROOT / "run_experiments.py"), "--quick", "--no-report", "--out", str(out),
                        flag, "0"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and not out.exists()
    assert p.stderr == f"error: {flag} must be positive, got 0\n"


@pytest.mark.parametrize("agent, training, seed, error, words", [
    ("X", "F", 0, ValueError, f"unknown agent 'X': use one of {' '.join(rw.AGENTS)}"),
    ("MLAE", "M", 0, ValueError, "training must be F or FM, got 'M'"),
    ("MLAE", "F", -1, ValueError, "seed must be a non-negative integer, got -1"),
    ("MLAE", "F", 1.5, TypeError, "seed must be a non-negative integer, got 1.5"),
])
def test_train_refuses_an_unknown_agent_or_training_before_any_work(monkeypatch, agent, training, seed, error, words):
    def no_agent(*a, **k):
        raise AssertionError("an agent was built before the arguments were checked")
    monkeypatch.setattr(trn, "TD3", no_agent)
    with pytest.raises(error, match=re.escape(words)):
        trn.train(agent, training, seed, trn.TrainConfig(total_steps=10, pd_explr_stps=2))


def test_tracking_env_step_says_whether_an_action_is_non_finite_or_of_the_wrong_shape():
    env = ug.UAVTrackEnv().tracking_env
    env.reset(seed=0)
    with pytest.raises(ValueError, match=re.escape("an action must be finite; got [nan  0.]")) as e:
        env.step(np.array([np.nan, 0.0]))          # shape (2,) is accepted for one UAV: not a shape problem
    assert "shape" not in str(e.value)
    with pytest.raises(ValueError, match=re.escape("an action must be finite; got [ 0. inf]")):
        env.step(np.array([[0.0, np.inf]]))
    with pytest.raises(ValueError, match=re.escape("shape (1, 2); got shape (3,): [0. 0. 0.]")):
        env.step(np.zeros(3))
    assert env.steps == 0                          # nothing was flown on a refused action
