"""SAC gradient updates per second on this machine, from state and from pixels (compact and drq presets).

Each case builds its replay buffer, fills it with random transitions, warms up,
then times a fixed number of `SAC.update(buffer.sample(...))` calls: sampling is
part of the figure because it is part of every training step.

    .venv/bin/python benchmarks/sac_throughput.py [--threads N] [--updates N] [--device cpu|cuda]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
import torch
from gymnasium import spaces

from dexsac.agents.sac import SAC, SACConfig
from dexsac.replay import ReplayBuffer

ACTIONS = spaces.Box(-1.0, 1.0, (9,), np.float32)
PROPRIO = spaces.Box(-np.inf, np.inf, (18,), np.float32)
CASES = {
    # name: (observation space, frame stack, encoder preset)
    "state (obs 21, act 9)": (spaces.Box(-np.inf, np.inf, (21,), np.float32), 1, "compact"),
    "pixels compact (32x32x3 + proprio 18)": (
        spaces.Dict({"pixels": spaces.Box(0, 255, (32, 32, 3), np.uint8), "proprio": PROPRIO}),
        1,
        "compact",
    ),
    "pixels drq (84x84x9, 3 frames)": (
        spaces.Dict({"pixels": spaces.Box(0, 255, (84, 84, 9), np.uint8)}),
        3,
        "drq",
    ),
}


def filled_buffer(space: spaces.Space, frame_stack: int, size: int, rng: np.random.Generator) -> ReplayBuffer:
    buffer = ReplayBuffer(space, ACTIONS, capacity=size, frame_stack=frame_stack)
    obs = space.sample()
    for t in range(size - 1):
        next_obs = space.sample()
        buffer.add(obs, rng.uniform(-1, 1, 9), float(rng.normal()), next_obs, False, t % 200 == 199)
        obs = next_obs
    return buffer


def updates_per_second(
    space: spaces.Space, frame_stack: int, encoder: str, updates: int, warmup: int, device: str, batch_size: int
) -> float:
    rng = np.random.default_rng(0)
    buffer = filled_buffer(space, frame_stack, 2_000, rng)
    agent = SAC(space, ACTIONS, SACConfig(encoder=encoder, batch_size=batch_size), device=device)
    for _ in range(warmup):
        agent.update(buffer.sample(batch_size, rng))
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(updates):
        agent.update(buffer.sample(batch_size, rng))
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    return updates / (time.perf_counter() - start)


def compare_with_sb3(updates: int, warmup: int) -> None:
    """Stable-Baselines3's SAC on the same state shapes, for reference (only when SB3 is installed)."""
    try:
        import gymnasium as gym
        from stable_baselines3 import SAC as SB3SAC
    except ImportError:
        print("SB3 not installed")
        return

    class RandomStateEnv(gym.Env):
        observation_space = spaces.Box(-np.inf, np.inf, (21,), np.float32)
        action_space = ACTIONS

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return self.observation_space.sample(), {}

        def step(self, action):
            return self.observation_space.sample(), 0.0, False, False, {}

    # learning_starts = total steps: learn() only fills the buffer (and sets up SB3's logger).
    model = SB3SAC("MlpPolicy", RandomStateEnv(), batch_size=256, learning_starts=2_000, device="cpu", verbose=0)
    model.learn(total_timesteps=2_000)
    model.train(gradient_steps=warmup, batch_size=256)
    start = time.perf_counter()
    model.train(gradient_steps=updates, batch_size=256)
    print(f"{'SB3 SAC state (obs 21, act 9)':40s} {updates / (time.perf_counter() - start):8.1f} updates/s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--updates", type=int, default=200, help="timed updates per case (pixels drq: a tenth)")
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--cases", nargs="*", default=list(CASES), help="subset of case names")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(
        f"machine: {platform.machine()} {os.cpu_count()} cpus, torch {torch.__version__}, "
        f"threads {torch.get_num_threads()}, device {args.device}, batch {args.batch_size}"
    )
    for name in args.cases:
        space, frame_stack, encoder = CASES[name]
        slow = encoder == "drq" and args.device == "cpu"
        n = max(args.updates // 10, 5) if slow else args.updates
        rate = updates_per_second(
            space, frame_stack, encoder, n, max(args.warmup // 10, 2) if slow else args.warmup, args.device,
            args.batch_size,
        )
        print(f"{name:40s} {rate:8.1f} updates/s  ({n} timed updates)")
    compare_with_sb3(args.updates, args.warmup)


if __name__ == "__main__":
    main()
