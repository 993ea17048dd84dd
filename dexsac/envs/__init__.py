"""Gymnasium environments: the valve task, pixel observations, and `make_env`.

`make_env` is the one door every agent, the trainer and the evaluator go through:
it validates the id and the observation mode, serves pixels for any env that can
render, and rescales Box actions to [-1, 1] so agents never see env bounds.
"""

from __future__ import annotations

import difflib

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from dexsac.envs.pixels import PixelObservation
from dexsac.envs.rendering import load_torch_compiler_first

VALVE_IDS = ("dexsac/ValveTurnFixed-v0", "dexsac/ValveTurnRandom-v0")
OBS_MODES = ("state", "pixels")
DEFAULT_IMAGE_SIZE = 32  # the SAC paper's image size: cheap on a CPU, enough to see the spoke
DEFAULT_FRAME_STACK = 1


def register_envs() -> None:
    for env_id, variant in zip(VALVE_IDS, ("fixed", "random")):
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point="dexsac.envs.valve:ValveTurnEnv",
                kwargs={"variant": variant},
                max_episode_steps=None,  # the env truncates itself (see ValveTurnEnv.episode_steps)
            )


def _check_env_id(env_id: str) -> None:
    if env_id in gym.registry:
        return
    close = difflib.get_close_matches(env_id, list(gym.registry), n=3)
    hint = f"; did you mean {', '.join(close)}?" if close else ""
    raise ValueError(f"unknown environment id {env_id!r}{hint}")


def is_valve(env_id: str) -> bool:
    return env_id in VALVE_IDS


def make_env(
    env_id: str,
    obs: str = "state",
    *,
    render_mode: str | None = None,
    image_size: int | None = None,
    frame_stack: int | None = None,
    normalize_actions: bool = True,
    **kwargs,
) -> gym.Env:
    """Make `env_id` serving `obs` ("state" or "pixels"); ValueError on bad input."""
    if obs not in OBS_MODES:
        raise ValueError(f"unknown obs mode {obs!r}; choose one of {', '.join(OBS_MODES)}")
    robosuite = env_id.startswith("robosuite:")  # robosuite:TASK[:ROBOT]; README "robosuite"
    if not robosuite:
        _check_env_id(env_id)
    image_size = DEFAULT_IMAGE_SIZE if image_size is None else int(image_size)
    frame_stack = DEFAULT_FRAME_STACK if frame_stack is None else int(frame_stack)
    if image_size < 8:
        raise ValueError(f"image_size must be >= 8, got {image_size}")
    if robosuite:  # imported here only: the core package never imports robosuite
        from dexsac.envs.robosuite_env import make_robosuite_env

        env = make_robosuite_env(
            env_id, obs, render_mode=render_mode, image_size=image_size, frame_stack=frame_stack, **kwargs
        )
    elif is_valve(env_id):
        env = gym.make(
            env_id, obs_mode=obs, render_mode=render_mode, image_size=image_size, frame_stack=frame_stack, **kwargs
        )
    elif obs == "state":
        env = gym.make(env_id, render_mode=render_mode, **kwargs)
    else:
        env = _make_pixel_env(env_id, image_size, frame_stack, **kwargs)
    if not isinstance(env.action_space, spaces.Box):
        name = type(env.action_space).__name__
        env.close()
        raise ValueError(f"{env_id} has {name} actions; dexsac agents need continuous (Box) actions")
    if normalize_actions and not (np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)):
        unit = np.ones(env.action_space.shape, np.float32)  # float32 bounds: no precision warning
        env = gym.wrappers.RescaleAction(env, -unit, unit)
    return env


def _make_pixel_env(env_id: str, image_size: int, frame_stack: int, **kwargs) -> gym.Env:
    spec = gym.spec(env_id)
    modes = spec.metadata.get("render_modes", []) if hasattr(spec, "metadata") else []
    try:
        env = gym.make(env_id, render_mode="rgb_array", **kwargs)
    except Exception as exc:  # noqa: BLE001 - envs reject render modes in many ways
        raise ValueError(f"{env_id} cannot serve pixels: it does not render rgb_array frames ({exc})") from None
    modes = env.metadata.get("render_modes", modes)
    if "rgb_array" not in modes:
        env.close()
        raise ValueError(f"{env_id} cannot serve pixels: its render modes are {modes}")
    _fast_software_rendering(env)
    load_torch_compiler_first()  # before Gymnasium's renderer opens its GL context
    try:  # a first frame now, so a missing renderer dependency fails here, clearly
        env.reset()
        env.render()
    except gym.error.DependencyNotInstalled as exc:
        env.close()
        raise ValueError(f"{env_id} cannot serve pixels: {exc}") from None
    return PixelObservation(env, image_size=image_size, frame_stack=frame_stack)


def _fast_software_rendering(env: gym.Env) -> None:
    """Turn off shadows and multisampling in Gymnasium's MuJoCo envs before their first render.

    On llvmpipe these two settings cost most of a frame (FACTS: ~40 ms -> ~0.5 ms).
    """
    model = getattr(env.unwrapped, "model", None)
    vis = getattr(model, "vis", None)
    if vis is not None:
        vis.quality.shadowsize = 0
        vis.quality.offsamples = 0
