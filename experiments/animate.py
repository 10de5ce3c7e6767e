"""An animation of one test episode: a trained agent and the paper's PD side by side, each as
UAVTrack-v0 renders it (uavtrack_gym.frame: the camera image with the detection flag, and the
y-z view of UAV and tag).

    python -m experiments.animate results/paper_128ep/runs/MLAE-F-s0/actor.pt --scenario square --out docs/task.gif
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

import checkpoints
import paper_tests
import scenarios as sc
import training as trn
import uavtrack as ut
import uavtrack_gym as ug
from experiments import files


def fly(policy, scenario: str, env_cfg: ut.EnvConfig = ut.EnvConfig()) -> list:
    """The frames of a scenario's one-episode test set (its test seed, as figures.time_series flies)."""
    env = ut.TrackingEnv(1, paper_tests.episodes(scenario, 1), env_cfg=env_cfg, max_steps=sc.TEST_STEPS[scenario])
    s, info = env.reset(seed=sc.TEST_SEEDS[scenario])
    frames, trail = [ug.frame(env)], []
    for _ in range(sc.TEST_STEPS[scenario]):
        s, _, _, _, info = env.step(policy(s, info["O"]))
        trail = (trail + [env.quad.pos[0, 1:].copy()])[-40:]
        frames.append(ug.frame(env, 0, np.array(trail[:-1])))
    return frames


def animate(rows: list, titles: list, path: Path, command: str, fps: int = 10, every: int = 2) -> Path:
    """rows: one list of frames per policy, drawn one above the other; every `every`-th frame kept."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter
    h, w, _ = rows[0][0].shape
    fig, axes = plt.subplots(len(rows), 1, figsize=(w / 100, len(rows) * (h / 100 + 0.3) + 0.2), squeeze=False)
    images = []
    for ax, frames, title in zip(axes[:, 0], rows, titles):
        images.append(ax.imshow(frames[0]))
        ax.set_title(title, fontsize=8)
        ax.axis("off")
    fig.text(0.01, 0.005, command, fontsize=5, color="gray")
    fig.tight_layout(rect=(0, 0.02, 1, 1))
    steps = range(0, len(rows[0]), every)

    def draw(k):
        for im, frames in zip(images, rows):
            im.set_data(frames[k])
        return images

    anim = FuncAnimation(fig, draw, frames=steps, blit=True)
    files.atomic_write(path, lambda tmp: anim.save(tmp, writer=PillowWriter(fps=fps // every)))
    plt.close(fig)
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="Animate one test episode of a trained agent beside the paper's PD.")
    p.add_argument("actor", help="a run's selected actor, e.g. results/paper_128ep/runs/MLAE-F-s0/actor.pt")
    p.add_argument("--scenario", default="square", choices=sc.SCENARIOS)
    p.add_argument("--out", default="docs/task.gif")
    a = p.parse_args(argv)
    try:
        agent = checkpoints.load_agent(a.actor)
    except checkpoints.CheckpointError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    name = trn.run_name(agent.agent, agent.training, agent.seed)
    command = "python -m experiments.animate " + " ".join(argv if argv is not None else sys.argv[1:])
    rows = [fly(agent.policy, a.scenario, agent.env_cfg), fly(ut.pd_policy(ut.PDGains()), a.scenario)]
    print(animate(rows, [f"{name}, {a.scenario} target: camera (green: tag detected) | y-z plane",
                         "the paper's PD, the same episode"], Path(a.out), command))
    return 0


if __name__ == "__main__":
    sys.exit(main())
