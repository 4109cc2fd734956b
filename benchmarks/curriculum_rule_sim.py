"""How often the terrain curriculum's two demotion rules demote an idealised walker (no terrain).

The walker follows its commands with a fixed gain (1.0 = perfect tracking) for whole 20 s episodes,
commands drawn as the env draws them (uniform in +-range, `still` of them zero, resampled every
`resample` s); promotion and both demotion rules as in HexapodEnv._next_level. Pure numpy, seconds.

    python benchmarks/curriculum_rule_sim.py [--episodes 1000]
"""
from __future__ import annotations

import argparse

import numpy as np

from wbcl_jax.envs.config import CommandConfig


def simulate(progress, gain, episodes, resample=3.0, still=0.15, T=20.0, dt=0.02, tile=6.0, seed=0):
    rng = np.random.default_rng(seed)
    cc = CommandConfig()  # the env's ranges, start -> max as the command curriculum progresses
    lo = np.array([cc.lin_x_start, cc.lin_y_start, cc.yaw_start])
    hi = lo + progress * (np.array([cc.lin_x_max, cc.lin_y_max, cc.yaw_max]) - lo)
    steps, every = int(round(T / dt)), int(round(resample / dt))
    up = down_legacy = down_cmd = 0
    for _ in range(episodes):
        p, travel, yaw = np.zeros(2), np.zeros(2), 0.0
        for i in range(steps):
            if i % every == 0:
                c = np.zeros(3) if rng.uniform() < still else rng.uniform(-hi, hi)
            r = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
            travel += r @ c[:2] * dt
            p += gain * (r @ c[:2]) * dt
            yaw += gain * c[2] * dt
        walked = np.linalg.norm(p)
        promote = walked > tile / 2
        up += promote
        down_legacy += (walked < 0.5 * np.linalg.norm(c[:2]) * T) and not promote
        down_cmd += (walked < 0.5 * np.linalg.norm(travel)) and not promote
    return up / episodes, down_legacy / episodes, down_cmd / episodes


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=1000)
    args = ap.parse_args()
    print("| command progress | tracking gain | promoted | demoted, legged_gym rule | demoted, commanded rule |")
    print("| --- | --- | --- | --- | --- |")
    for prog in (0.0, 0.5, 1.0):
        for gain in (1.0, 0.7, 0.4):
            up, dl, dc = simulate(prog, gain, args.episodes)
            print(f"| {prog} | {gain} | {up:.0%} | {dl:.0%} | {dc:.0%} |")


if __name__ == "__main__":
    main()
