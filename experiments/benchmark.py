"""Performance benchmark: `python run_experiments.py --bench [--out DIR]`.

Prints one table and writes it to DIR/bench.json:
  (a) simulator vehicle-steps/s (dynamics + camera + reward) at N = 1 and N = 1024;
  (b) TD3 updates/s of td3.py and of the plain reference update
      (experiments/reference_td3.py: torch.nn modules, autograd, default Adam,
      per-parameter soft update) on the same buffer, interleaved repeats in one
      process, and their ratio;
  (c) the FLOP ceiling of one update from the layer sizes and the matmul rate
      measured in the same run, and the fraction td3.py reaches;
  (d) end-to-end training env-steps/s, one run on one core and two runs on two
      cores, and the share of wall time spent inside TD3 updates;
  (e) the range study's training setting (64-unit networks, the world "ranges", the last 16 states and
      actions; experiments/range_study.py) against the paper's (256 units, nominal, no history), and its
      cost arm of 8 UAVs in lockstep with an update every 8 transitions: one run's env steps/s each;
  (f) the onboard loop (onboard.py, one vehicle, a committed range agent's card): one control tick with
      its numpy actor and with the torch actor in its place, and the numpy tick over the control period;
and the same (b)-(d) for the opt-in bfloat16 hidden layers (TD3Config.bf16_hidden),
with the ceiling also from the bf16 matmul rate; that section only where the CPU multiplies
bfloat16 natively (`native_bf16`), elsewhere it is skipped, saying so (without it a bf16 update is
~50x slower and the section alone takes hours; `--quick` flies it anyway at its tiny budgets).
Each measurement is announced as it starts; medians of several repeats; on a shared machine
the ratios are what count.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np
import torch

import rewards as rw
import training as trn
import uavtrack as ut
from experiments.reference_td3 import ReferenceTD3
from td3 import TD3, TD3Config

STATE_DIM, ACTION_DIM, HIDDEN, BATCH = ut.STATE_DIM, ut.ACTION_DIM, TD3Config().hidden, TD3Config().batch_size


def say(text: str) -> None:
    """One line of progress, out at once (the benchmark runs minutes; a pipe would hold it back)."""
    print(text, flush=True)


# --------------------------------------------------------------------------- (a) simulator

def sim_steps_per_s(n: int, steps: int) -> float:
    env = ut.TrackingEnv(n, trn.Curriculum("F"), rw.AGENTS["MLAE"], max_steps=10 ** 9)     # RP starts
    env.reset(seed=0)
    a = np.zeros((n, 2))
    t = time.perf_counter()
    for _ in range(steps):
        env.step(a)
    return n * steps / (time.perf_counter() - t)


# --------------------------------------------------------------------------- (b) td3.py vs the reference update

def shipped_td3(bf16_hidden: bool = False) -> TD3:
    agent = TD3(STATE_DIM, ACTION_DIM, ut.MAX_ACTION, TD3Config(buffer_size=100_000, bf16_hidden=bf16_hidden), seed=0)
    n = 100_000
    agent.buffer.add(np.random.randn(n, STATE_DIM), np.random.uniform(-1, 1, (n, ACTION_DIM)),
                     np.random.randn(n, STATE_DIM), np.random.randn(n), np.zeros(n))
    return agent


def updates_per_s(train, n: int) -> float:
    for _ in range(10):
        train()
    t = time.perf_counter()
    for _ in range(n):
        train()
    return n / (time.perf_counter() - t)


def matmul_gflops(dtype=torch.float32, size: int = 256, reps: int = 2000) -> float:
    a, b = torch.randn(size, size, dtype=dtype), torch.randn(size, size, dtype=dtype)
    for _ in range(min(50, reps)):
        a @ b
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * size ** 3 * reps / (time.perf_counter() - t) / 1e9


def update_gflop() -> float:
    """FLOPs of one TD3 iteration at these sizes (forward = 2 m n k per layer, backward = 2x forward)."""
    layers = lambda i, o: 2 * BATCH * (i * HIDDEN + HIDDEN * HIDDEN + HIDDEN * o)
    actor, critic = layers(STATE_DIM, ACTION_DIM), layers(STATE_DIM + ACTION_DIM, 1)
    critic_step = actor + 2 * critic + 3 * 2 * critic          # target a', twin target Q, twin Q fwd+bwd
    actor_step = 3 * (actor + critic)                           # mu(s), Q1(s, mu(s)), backward through both
    return (critic_step + actor_step / 2) / 1e9


# --------------------------------------------------------------------------- (d) end to end

def _train_job(steps: int, bf16_hidden: bool = False, n_validation: int = trn.TrainConfig.n_validation) -> dict:
    torch.set_num_threads(1)
    tc = trn.TrainConfig(total_steps=steps, pd_explr_stps=steps // 5, validate_every=steps, n_validation=n_validation)
    t = time.perf_counter()
    res = trn.train("MLAE", "F", 0, tc, td3_cfg=TD3Config(bf16_hidden=bf16_hidden))
    wall = time.perf_counter() - t
    return {"steps_per_s": steps / wall, "update_share": res.update_s / wall}


def end_to_end(steps: int, bf16_hidden: bool = False, repeats: int = 1,
               n_validation: int = trn.TrainConfig.n_validation) -> dict:
    """One run alone, then two side by side (fresh processes each time), each validated once at its end on
    `n_validation` episodes a target type; medians over repeats."""
    ctx = mp.get_context("spawn")
    reps = []
    for _ in range(repeats):
        with ctx.Pool(1) as pool:
            one = pool.apply(_train_job, (steps, bf16_hidden, n_validation))
        with ctx.Pool(2) as pool:
            two = sum(r["steps_per_s"] for r in pool.starmap(_train_job, [(steps, bf16_hidden, n_validation)] * 2))
        reps.append({"one_run_steps_per_s": one["steps_per_s"], "one_run_update_share": one["update_share"],
                     "two_runs_total_steps_per_s": two, "two_run_speedup": two / one["steps_per_s"]})
        say(f"    repeat {len(reps)}/{repeats}: one run {one['steps_per_s']:.0f} env steps/s, two {two:.0f}")
    return {k: float(np.median([r[k] for r in reps])) for k in reps[0]}


def _setting_job(steps: int, n_validation: int, hidden: int, world: str, history: int, vehicles: int = 1,
                 update_every: int = 1, batch: int = 256) -> float:
    import ladder
    torch.set_num_threads(1)
    tc = trn.TrainConfig(total_steps=steps, pd_explr_stps=steps // 5, validate_every=steps, fidelity=world,
                         vehicles=vehicles, update_every=update_every, n_validation=n_validation)
    cfg = ut.EnvConfig(action_history=history, state_history=history)
    t = time.perf_counter()
    trn.train("MLAE", "F", 0, tc, td3_cfg=TD3Config(hidden=hidden, batch_size=batch), env_cfg=cfg,
              world=ladder.world(world))
    return steps / (time.perf_counter() - t)


# (hidden units, world, k, UAVs in lockstep, transitions per update, batch): the paper's setting, the range
# study's design (experiments/range_study.py, CHOSEN) and its cheapest cost arm (8 UAVs, an update every 8)
SETTINGS = {"paper": (256, "nominal", 0), "range_study": (64, "ranges", 16),
            "range_study_n8u8": (64, "ranges", 16, 8, 8, 256)}


def settings_end_to_end(steps: int, repeats: int = 1, n_validation: int = trn.TrainConfig.n_validation) -> dict:
    """(e): one run alone of each setting (a fresh process each), medians over repeats, and their ratio."""
    ctx, got = mp.get_context("spawn"), {k: [] for k in SETTINGS}
    for _ in range(repeats):
        for name, args in SETTINGS.items():
            with ctx.Pool(1) as pool:
                got[name].append(pool.apply(_setting_job, (steps, n_validation, *args)))
    out = {f"{name}_setting_steps_per_s": float(np.median(v)) for name, v in got.items()}
    out["range_study_vs_paper_setting"] = out["range_study_setting_steps_per_s"] / out["paper_setting_steps_per_s"]
    out["range_study_n8u8_vs_range_study"] = (out["range_study_n8u8_setting_steps_per_s"]
                                              / out["range_study_setting_steps_per_s"])
    say("    " + ", ".join(f"{k} {v:.2f}" for k, v in out.items()))
    return out


# --------------------------------------------------------------------------- (f) the onboard loop

ONBOARD_AGENT = Path(__file__).resolve().parent.parent / "results/ranges/arms/CA-F-h16s16/runs/CA-F-s0"


def onboard_cost(ticks: int, repeats: int = 5) -> dict:
    """(f): us per control tick of the onboard loop, its numpy actor against the torch actor (TD3.select_action)
    in its place, interleaved repeats of `ticks` ticks each on noisy measurements with a miss every tenth."""
    import tempfile
    import checkpoints
    import onboard
    from experiments import export
    agent = checkpoints.load_agent(ONBOARD_AGENT)
    with tempfile.TemporaryDirectory() as tmp:
        export.export(ONBOARD_AGENT, tmp)
        card = onboard.load(tmp)
    rng = np.random.default_rng(0)
    tags = np.array([1.5, 0.0, 0.0]) + 0.05 * rng.standard_normal((ticks, 3))
    vels = 0.1 * rng.standard_normal((ticks, 3))
    loops = {"numpy": lambda: onboard.Loop(card), "torch": lambda: onboard.Loop(card, policy=lambda s: agent.policy(s, None))}
    times = {k: [] for k in loops}
    for _ in range(repeats):
        for name, make in loops.items():
            loop = make()
            t = time.perf_counter()
            for k in range(ticks):
                loop.step(None if k % 10 == 9 else tags[k], vels[k], 0.0)
            times[name].append(1e6 * (time.perf_counter() - t) / ticks)
    out = {f"onboard_{k}_us_per_tick": float(np.median(v)) for k, v in times.items()}
    out["onboard_torch_vs_numpy"] = out["onboard_torch_us_per_tick"] / out["onboard_numpy_us_per_tick"]
    out["onboard_numpy_share_of_period"] = out["onboard_numpy_us_per_tick"] / (1e6 * card.dt_s)
    say("    " + ", ".join(f"{k} {v:.4g}" for k, v in out.items()))
    return out


# The performance targets (docs/performance.md): (key, comparison, bound).
TARGETS = [("sim_vehicle_steps_per_s_N1024", ">=", 1e6), ("sim_us_per_step_N1", "<=", 100.0),
           ("td3_vs_plain", ">=", 1.5), ("td3_fraction_of_ceiling", ">=", 0.5),
           ("one_run_update_share", ">=", 0.85), ("two_run_speedup", ">=", 1.8)]


# `--bench --quick`: a smoke run of every section, bf16 included on any CPU (on one without native bfloat16
# a bf16 update is ~50x slower, so the quick budgets stay tiny: 20 env steps = 16 TD3 updates per end-to-end run,
# validated on 4 episodes a target type, as run_experiments --quick trains)
QUICK = dict(repeats=1, sim_steps=(20, 4), updates=5, e2e_steps=20, e2e_validation=4, mm_reps=20, bf16=True,
             onboard_ticks=20)
# CPU flags of a native bfloat16 matmul (/proc/cpuinfo): x86 AVX512-BF16 (Cooper Lake, Zen 4) or AMX
# (Sapphire Rapids); Arm's BF16 extension.  torch.backends.cpu.get_cpu_capability() cannot tell: it
# names the vector width of ATen's kernels (AVX2, AVX512), not whether bf16 is multiplied in hardware.
BF16_FLAGS = ("avx512_bf16", "amx_bf16", "bf16")


def native_bf16(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """Whether this CPU multiplies bfloat16 natively: one of BF16_FLAGS among the flags (x86) or
    features (Arm) of `cpuinfo`; False where that file cannot be read (not Linux: unknown)."""
    try:
        with open(cpuinfo) as f:
            flags = {w for ln in f if ln.startswith(("flags", "Features")) for w in ln.split(":", 1)[1].split()}
    except OSError:
        return False
    return bool(flags & set(BF16_FLAGS))


def main(out: Path, repeats: int = 5, sim_steps=(2000, 200), updates: int = 200, e2e_steps: int = 2500,
         mm_reps: int = 2000, bf16: bool | None = None, onboard_ticks: int = 2000,
         e2e_validation: int = trn.TrainConfig.n_validation) -> dict:
    """Run every section, announcing each as it starts, then print the table and write DIR/bench.json.
    `bf16`: fly the bf16 section (None: where `native_bf16`)."""
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)             # as in training (training.train)
    torch.manual_seed(0)
    np.random.seed(0)
    native = native_bf16()
    bf16 = native if bf16 is None else bf16
    say(f"benchmark on {torch.backends.cpu.get_cpu_capability()} kernels, native bf16: "
        f"{'yes' if native else 'no'}; bf16 section: {'run' if bf16 else 'skipped'}")
    say(f"(a) simulator: {repeats} x {sim_steps[0]} steps at N = 1, {repeats} x {sim_steps[1]} at N = 1024")
    sim1 = np.median([sim_steps_per_s(1, sim_steps[0]) for _ in range(repeats)])
    sim1024 = np.median([sim_steps_per_s(1024, sim_steps[1]) for _ in range(repeats)])
    say(f"    {1e6 / sim1:.0f} us per step at N = 1, {sim1024:.3g} vehicle-steps/s at N = 1024")
    trains = {"td3": shipped_td3().train, "plain": ReferenceTD3(shipped_td3()).train}
    mm_dtypes = {"mm32": torch.float32}
    if bf16:
        trains["td3_bf16"], mm_dtypes["mm16"] = shipped_td3(bf16_hidden=True).train, torch.bfloat16
    rates = {k: [] for k in (*trains, *mm_dtypes)}
    say(f"(b, c) TD3 updates/s ({', '.join(trains)}; {updates} updates each) and 256^3 matmul GFLOP/s "
        f"({', '.join(mm_dtypes)}), {repeats} interleaved repeats")
    for i in range(repeats):                                   # interleaved, same conditions
        for k, train in trains.items():
            rates[k].append(updates_per_s(train, updates))
        for k, dtype in mm_dtypes.items():
            rates[k].append(matmul_gflops(dtype, reps=mm_reps))
        say(f"    repeat {i + 1}/{repeats}: " + ", ".join(f"{k} {v[-1]:.1f}" for k, v in rates.items()))
    ups = {k: float(np.median(v)) for k, v in rates.items()}
    ceiling32 = ups["mm32"] / update_gflop()
    e2e_reps = min(repeats, 3)
    say(f"(d) end to end: {e2e_reps} x (one run, then two side by side) of {e2e_steps} env steps, fp32")
    e2e = end_to_end(e2e_steps, repeats=e2e_reps, n_validation=e2e_validation)
    say(f"(e) the range study's training setting against the paper's: {e2e_reps} x one run of {e2e_steps} env steps each")
    e2e.update(settings_end_to_end(e2e_steps, repeats=e2e_reps, n_validation=e2e_validation))
    say(f"(f) the onboard loop: {repeats} interleaved x {onboard_ticks} control ticks, numpy and torch actor")
    e2e.update(onboard_cost(onboard_ticks, repeats))
    table = {
        "sim_vehicle_steps_per_s_N1": float(sim1), "sim_us_per_step_N1": 1e6 / float(sim1),
        "sim_vehicle_steps_per_s_N1024": float(sim1024),
        "td3_updates_per_s": ups["td3"], "plain_updates_per_s": ups["plain"], "td3_vs_plain": ups["td3"] / ups["plain"],
        "matmul_gflops_256": ups["mm32"], "update_gflop": update_gflop(), "flop_ceiling_updates_per_s": ceiling32,
        "td3_fraction_of_ceiling": ups["td3"] / ceiling32, **e2e,
    }
    if bf16:
        say("(d) end to end: the same in bf16 (TD3Config.bf16_hidden)")
        e2e16 = end_to_end(e2e_steps, bf16_hidden=True, repeats=e2e_reps, n_validation=e2e_validation)
        table.update({
            "bf16_td3_updates_per_s": ups["td3_bf16"], "bf16_td3_vs_plain": ups["td3_bf16"] / ups["plain"],
            "bf16_matmul_gflops_256": ups["mm16"], "bf16_flop_ceiling_updates_per_s": ups["mm16"] / update_gflop(),
            "bf16_td3_fraction_of_fp32_ceiling": ups["td3_bf16"] / ceiling32,
            **{"bf16_" + k: v for k, v in e2e16.items()},
        })
    elif not native:
        say("bf16 section skipped: this CPU has no native bfloat16 matmul (none of "
            f"{', '.join(BF16_FLAGS)} in /proc/cpuinfo), where it runs ~50x slower than fp32")
    width = max(map(len, table))
    say(f"benchmark (1 torch thread per process; medians of {repeats} repeats, end to end of "
        f"{e2e_reps}; the targets of docs/performance.md on the right)")
    bounds = {k: (op, b) for k, op, b in TARGETS}
    for k, v in table.items():
        target = ""
        if k in bounds:
            op, b = bounds[k]
            met = v >= b if op == ">=" else v <= b
            target = f"  target {op} {b:g}: {'met' if met else 'NOT met'}"
        say(f"  {k:<{width}}  {v:12.3f}{target}")
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / ".bench.json.tmp"
    tmp.write_text(json.dumps(table, indent=2))
    tmp.replace(out / "bench.json")
    say(f"wrote {out / 'bench.json'}")
    return table
