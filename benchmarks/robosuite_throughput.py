"""Env steps/s of robosuite's Door (Panda) against dexsac's own valve scene, in one run.

Usage (the robosuite venv, README "robosuite"):
    .venv-robosuite/bin/python benchmarks/robosuite_throughput.py [--seconds 2] [--rounds 3]

Variants: Door with an 84x84 agentview camera as robosuite ships it (its default render settings),
the same through dexsac's adapter (fast render: shadows, multisampling, reflections off) and
through the adapter with robosuite's render settings, Door without a camera, and dexsac's valve
task from state and from 84x84 pixels (on this venv's mujoco, older than the core venv's).
Each figure is the median of interleaved rounds, so a noisy neighbour hits every variant alike.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import dexsac  # noqa: E402,F401 - chooses the GL backend before mujoco is imported
from _common import machine_line  # noqa: E402
from dexsac.envs import make_env  # noqa: E402
from dexsac.envs.robosuite_env import import_robosuite  # noqa: E402

SIZE = 84


def rate(step, seconds: float, warmup: int = 5) -> float:
    """Calls of `step` per second, over about `seconds`."""
    for _ in range(warmup):  # renderer contexts, numba's first calls
        step()
    n, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        step()
        n += 1
    return n / elapsed


def robosuite_stepper(camera: bool):
    """robosuite's own env, as robosuite.make builds it (only the camera size set)."""
    robosuite = import_robosuite()
    env = robosuite.make(
        "Door", robots="Panda", use_camera_obs=camera, has_offscreen_renderer=camera, camera_names="agentview",
        camera_heights=SIZE, camera_widths=SIZE, ignore_done=True, seed=0,
    )
    env.reset()
    actions = np.random.default_rng(0).uniform(-1, 1, (1000, env.action_dim))
    context = env.sim._render_context_offscreen
    i = 0

    def step():
        nonlocal i
        if context is not None:  # robosuite renders into the current GL context: ours, as if alone
            context.gl_ctx.make_current()
        env.step(actions[i % len(actions)])
        i += 1

    return step, env.close


def gym_stepper(env_id: str, obs: str, **kwargs):
    env = make_env(env_id, obs, **kwargs)
    env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (1000, *env.action_space.shape)).astype(np.float32)
    i = 0

    def step():
        nonlocal i
        _, _, terminated, truncated, _ = env.step(actions[i % len(actions)])
        if terminated or truncated:
            env.reset()
        i += 1

    return step, env.close


VARIANTS = {
    "Door 84x84 camera, robosuite as shipped": lambda: robosuite_stepper(camera=True),
    "Door 84x84 pixels, dexsac adapter (fast render)": lambda: gym_stepper(
        "robosuite:Door:Panda", "pixels", image_size=SIZE
    ),
    "Door 84x84 pixels, dexsac adapter, robosuite's render settings": lambda: gym_stepper(
        "robosuite:Door:Panda", "pixels", image_size=SIZE, fast_render=False
    ),
    "Door without camera, robosuite": lambda: robosuite_stepper(camera=False),
    "dexsac valve, state": lambda: gym_stepper("dexsac/ValveTurnFixed-v0", "state"),
    "dexsac valve, 84x84 pixels": lambda: gym_stepper("dexsac/ValveTurnFixed-v0", "pixels", image_size=SIZE),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="timed seconds per variant per round")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds; each figure is their median")
    args = parser.parse_args()
    robosuite = import_robosuite()
    print(machine_line() + f", robosuite {robosuite.__version__}")
    print(f"settings: {args.rounds} interleaved rounds of {args.seconds:g} s per variant, Door: Panda, OSC_POSE, 20 Hz")
    steppers = {name: make() for name, make in VARIANTS.items()}
    rates: dict[str, list[float]] = {name: [] for name in VARIANTS}
    for _ in range(args.rounds):
        for name, (step, _) in steppers.items():
            rates[name].append(rate(step, args.seconds))
    for _, close in steppers.values():
        close()
    median = {name: float(np.median(r)) for name, r in rates.items()}
    for name, value in median.items():
        print(f"{name:66s} {value:8.1f} steps/s  ({1000 / value:6.1f} ms/step)")
    names = list(VARIANTS)
    shipped, fast, slow, no_camera, valve_state, valve_pixels = (median[n] for n in names)
    print(f"adapter (fast render) / robosuite as shipped:      {fast / shipped:5.2f}x")
    print(f"adapter (fast render) / adapter, robosuite render: {fast / slow:5.2f}x")
    print(f"Door camera as shipped / Door without camera:      {shipped / no_camera:5.3f}")
    print(f"dexsac valve pixels / Door adapter pixels:         {valve_pixels / fast:5.1f}x")
    print(f"dexsac valve state / Door without camera:          {valve_state / no_camera:5.1f}x")


if __name__ == "__main__":
    main()
