"""Gymnasium environments: the valve task, pixel observations, and `make_env`.

`make_env` is the one door every agent, the trainer and the evaluator go through:
it validates the id and the observation mode, serves pixels for any env that can
render, and rescales Box actions to [-1, 1] so agents never see env bounds.
"""

from __future__ import annotations

import difflib
import functools
import inspect
import os
import re
import signal

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode

from dexsac.envs.pixels import PixelObservation
from dexsac.envs.rendering import check_rendering
from dexsac.signals import handlers

VALVE_IDS = ("dexsac/ValveTurnFixed-v0", "dexsac/ValveTurnRandom-v0", "dexsac/ValveTurnRandomDynamics-v0")
RANDOMISATION_OPTIONS = ("dynamics", "appearance")  # make_env options only the valve takes
OBS_MODES = ("state", "pixels")
DEFAULT_IMAGE_SIZE = 32  # the SAC paper's image size: cheap on a CPU, enough to see the spoke
DEFAULT_FRAME_STACK = 1
ROBOSUITE_PREFIX, DMC_PREFIX = "robosuite:", "dmc:"  # robosuite:TASK[:ROBOT], dmc:DOMAIN-TASK
DMC_IMAGE_SIZE, DMC_FRAME_STACK = 84, 3  # the pixel benchmark's (PlaNet, CURL, DrQ)


def register_envs() -> None:
    from dexsac.envs.randomisation import DynamicsConfig

    # ROBEL's DClawTurnRandomDynamics: the Random valve with its dynamics drawn at every reset (scale 1).
    options = ({"variant": "fixed"}, {"variant": "random"}, {"variant": "random", "dynamics": DynamicsConfig()})
    for env_id, kwargs in zip(VALVE_IDS, options):
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point="dexsac.envs.valve:ValveTurnEnv",
                kwargs=kwargs,
                max_episode_steps=None,  # the env truncates itself (see ValveTurnEnv.episode_steps)
            )


def pixel_defaults(env_id: str) -> tuple[int, int]:
    """(image size, frame stack) of `env_id`'s pixels when none is asked for: DMC's benchmark size, else the paper's."""
    return (DMC_IMAGE_SIZE, DMC_FRAME_STACK) if env_id.startswith(DMC_PREFIX) else (DEFAULT_IMAGE_SIZE, DEFAULT_FRAME_STACK)


def check_env_id(env_id: str) -> None:
    """ValueError for an id Gymnasium does not know (robosuite and dm_control ids are checked when made)."""
    if env_id.startswith((ROBOSUITE_PREFIX, DMC_PREFIX)):
        return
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
    check_env_id(env_id)
    _check_randomisation(env_id, kwargs)
    default_size, default_stack = pixel_defaults(env_id)
    image_size = default_size if image_size is None else int(image_size)
    frame_stack = default_stack if frame_stack is None else int(frame_stack)
    if image_size < 8:
        raise ValueError(f"image_size must be >= 8, got {image_size}")
    if env_id.startswith(ROBOSUITE_PREFIX):  # imported here only: the core package never imports robosuite
        from dexsac.envs.robosuite_env import make_robosuite_env

        env = make_robosuite_env(
            env_id, obs, render_mode=render_mode, image_size=image_size, frame_stack=frame_stack, **kwargs
        )
    elif env_id.startswith(DMC_PREFIX):  # the DeepMind Control Suite (pip install 'dexsac[dmc]')
        from dexsac.envs.dmc import make_dmc_env

        env = make_dmc_env(env_id, obs, render_mode=render_mode, image_size=image_size, frame_stack=frame_stack,
                           **kwargs)
    elif is_valve(env_id):
        env = _gym_make(
            env_id, obs_mode=obs, render_mode=render_mode, image_size=image_size, frame_stack=frame_stack, **kwargs
        )
    elif obs == "state":
        env = _gym_make(env_id, render_mode=render_mode, **kwargs)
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


def _check_randomisation(env_id: str, kwargs: dict) -> None:
    """Drop dynamics=None / appearance=None (the env's own); ValueError where an env other than the valve gets one."""
    for key in RANDOMISATION_OPTIONS:
        if key in kwargs and kwargs[key] is None:
            del kwargs[key]
    given = [key for key in RANDOMISATION_OPTIONS if key in kwargs]
    if given and not is_valve(env_id):
        raise ValueError(f"{' and '.join(given)} randomisation is for the valve ({', '.join(VALVE_IDS)}), not {env_id}")


# Keyword arguments make_env itself gives the valve (the rest are the user's, e.g. episode_steps).
_MAKE_ENV_OWN = ("variant", "obs_mode", "render_mode", "image_size", "frame_stack")


def env_keywords(env_id: str) -> list[str]:
    """The keyword arguments `env_id`'s constructor accepts (besides those make_env passes), where it can tell."""
    spec = gym.spec(env_id)
    creator = spec.entry_point
    if isinstance(creator, str):
        creator = gym.envs.registration.load_env_creator(creator)
    try:
        parameters = inspect.signature(creator).parameters.values()
    except (TypeError, ValueError):
        return []
    named = (p.name for p in parameters if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY))
    return [name for name in named if name not in _MAKE_ENV_OWN and name not in (spec.kwargs or {})]


def _gym_make(env_id: str, **kwargs) -> gym.Env:
    """gym.make, with an option the env does not take reported in one line that names those it does."""
    try:
        return gym.make(env_id, **kwargs)
    except TypeError as exc:
        if "unexpected keyword argument" not in str(exc):
            raise
        accepted = env_keywords(env_id)
        listing = f"; it accepts {', '.join(accepted)}" if accepted else "; it takes no options"
        unknown = re.search(r"unexpected keyword argument '([^']+)'", str(exc))
        raise ValueError(f"{env_id} has no option {unknown.group(1) if unknown else ''!r}{listing}") from None


def _make_pixel_env(env_id: str, image_size: int, frame_stack: int, **kwargs) -> gym.Env:
    spec = gym.spec(env_id)
    modes = spec.metadata.get("render_modes", []) if hasattr(spec, "metadata") else []
    try:
        env = _gym_make(env_id, render_mode="rgb_array", **kwargs)
    except ValueError:
        raise
    except Exception as exc:  # noqa: BLE001 - envs reject render modes in many ways
        raise ValueError(f"{env_id} cannot serve pixels: it does not render rgb_array frames ({exc})") from None
    modes = env.metadata.get("render_modes", modes)
    if "rgb_array" not in modes:
        env.close()
        raise ValueError(f"{env_id} cannot serve pixels: its render modes are {modes}")
    _fast_software_rendering(env)
    check_rendering()  # triton before Mesa, and a GL crash becomes one line (before Gymnasium renders)
    try:  # a first frame now, so a missing renderer dependency fails here, clearly
        env.reset()
        env.render()
    except gym.error.DependencyNotInstalled as exc:
        env.close()
        raise ValueError(f"{env_id} cannot serve pixels: {exc}") from None
    return PixelObservation(env, image_size=image_size, frame_stack=frame_stack)


def _fast_software_rendering(env: gym.Env) -> None:
    """Turn off shadows and multisampling in Gymnasium's MuJoCo envs before their first render.

    On llvmpipe (Mesa's software renderer) these two settings cost most of a frame.
    """
    model = getattr(env.unwrapped, "model", None)
    vis = getattr(model, "vis", None)
    if vis is not None:
        vis.quality.shadowsize = 0
        vis.quality.offsamples = 0


def make_vector_env(
    env_id: str, obs: str, num_envs: int = 1, mode: str = "auto", torch_threads: int = 1, **kwargs
) -> gym.vector.VectorEnv:
    """`num_envs` copies of `make_env(env_id, obs, **kwargs)`, autoreset in SAME_STEP mode.

    mode "sync" steps them in this process, "async" in a worker process each; "auto" picks
    async only where every env gets a core beside the torch threads (2 cores: never).
    """
    if mode not in ("auto", "sync", "async"):
        raise ValueError(f"unknown vector env mode {mode!r}; choose auto, sync or async")
    if mode == "auto":
        mode = "async" if num_envs > 1 and num_envs + torch_threads <= (os.cpu_count() or 1) else "sync"
    fns = [functools.partial(make_env, env_id, obs, **kwargs) for _ in range(num_envs)]
    if mode == "sync":
        return gym.vector.SyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP)
    # The workers inherit the ignored stops: Ctrl-C is the training loop's to act on, not theirs.
    with handlers(dict.fromkeys((signal.SIGINT, signal.SIGTERM), signal.SIG_IGN)):
        return gym.vector.AsyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP)


def final_observations(next_obs, done: np.ndarray, info: dict):
    """Where each env's step ended: `next_obs`, except the final observation of envs whose episode just ended.

    In SAME_STEP autoreset the step that ends an episode returns the next episode's first
    observation; the final one is in info["final_obs"].
    """
    if not np.any(done):
        return next_obs
    ended = np.flatnonzero(done)
    if isinstance(next_obs, dict):
        real = {key: value.copy() for key, value in next_obs.items()}
        for i in ended:
            for key in real:
                real[key][i] = info["final_obs"][i][key]
        return real
    real = np.array(next_obs, copy=True)
    for i in ended:
        real[i] = info["final_obs"][i]
    return real
