"""Settings of a training run (`TrainConfig`), reading a run's settings back, and the seeds a run derives."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dexsac import rundir
from dexsac.agents import ALGORITHMS
from dexsac.envs import pixel_defaults
from dexsac.envs.randomisation import AppearanceConfig, DynamicsConfig
from dexsac.errors import DexsacError
from dexsac.settings import check_choices, check_fields, config_from_dict, require

# Independent random streams derived from the one run seed (SeedSequence keeps them uncorrelated,
# so run seed 1 never replays run seed 0's episodes shifted by one).
TRAIN_EPISODES, EVALUATION, AGENT, HELD_OUT = 0, 1, 2, 3


def derive_seed(seed: int, *stream: int) -> int:
    """A 32-bit seed for `stream` (a tuple of ints) of run seed `seed`."""
    return int(np.random.SeedSequence([seed, *stream]).generate_state(1)[0])


def eval_episode_seed(seed: int, episode: int) -> int:
    """Reset seed of evaluation episode `episode` of a run with seed `seed`: the same at every evaluation."""
    return derive_seed(seed, EVALUATION, episode)


# ---------------------------------------------------------------------------- the run


@dataclass
class TrainConfig:
    """Settings of one training run. Every field is a `dexsac train` flag of the same name."""

    algo: str = "sac"
    """algorithm to train (see dexsac.agents.ALGORITHMS)"""
    obs: Literal["state", "pixels"] = "state"
    """what the policy observes: ground-truth state or camera pixels (+ proprioception)"""
    env: str = "dexsac/ValveTurnFixed-v0"
    """Gymnasium environment id (any registered id with Box actions, or robosuite:TASK[:ROBOT])"""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """options passed to the env, as KEY=VALUE (values read as JSON, else as text), e.g. episode_steps=100"""
    steps: int = 100_000
    """environment steps to train for"""
    seed: int = 0
    """seed of every random stream (python, numpy, torch, envs, action sampling)"""
    out: str | None = None
    """run directory (default: runs/<env>-<obs>-<algo>-seed<seed>)"""
    eval_every: int = 5_000
    """evaluate the deterministic policy every this many env steps (and at the end)"""
    eval_episodes: int = 10
    """episodes per evaluation, on a separate, differently seeded env"""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """torch device; auto picks CUDA when available"""
    resume: bool = False
    """continue the run in --out from its newest complete checkpoint"""
    image_size: int | None = None
    """pixel observations: image side in pixels (default: the env's)"""
    frame_stack: int | None = None
    """pixel observations: frames stacked on the channel axis (default: the env's)"""
    action_repeat: int | None = None
    """dm_control envs: frames each action is repeated for (default: the task's, PlaNet's); steps count frames"""
    dynamics_scale: float = 0.0
    """valve: draw joint damping, friction, servo gains, mount and observation noise at every reset, ROBEL's ranges
    x this (0: the env as registered, which is nominal except for ValveTurnRandomDynamics, at 1)"""
    appearance_scale: float = 0.0
    """valve pixels: draw colours, light and camera pose at every reset, x this (0: nominal)"""
    video_every: int = 0
    """write an evaluation video to DIR/videos every this many steps (0: never)"""
    checkpoint_every: int | None = None
    """write a checkpoint every this many steps (default: eval_every; always at the end)"""
    keep_checkpoints: int = 3
    """checkpoints kept: the newest N, plus the best by evaluation success, then return"""
    torch_threads: int = 1
    """torch CPU threads; keep threads + env workers <= cores (oversubscription is ruinous)"""
    vector_env: Literal["auto", "sync", "async"] = "auto"
    """several envs (an algorithm's num_envs > 1): "sync" in this process, "async" a worker each; "auto": async
    where every env gets a core beside the torch threads"""
    stop_at_success: float | None = None
    """stop at the first evaluation whose success rate reaches this (time-to-solve runs); None: run all steps"""
    stop_at_return: float | None = None
    """stop at the first evaluation whose mean return reaches this (envs without success); None: run all steps"""
    progress: bool = True
    """show a progress bar on stderr"""
    tensorboard: bool = True
    """also write TensorBoard scalars to DIR/tensorboard when tensorboard is installed"""

    def __post_init__(self) -> None:
        self.env_kwargs = dict(self.env_kwargs)
        if self.checkpoint_every is None:
            self.checkpoint_every = self.eval_every
        if self.out is None:
            self.out = os.path.join("runs", f"{self.env.replace('/', '_')}-{self.obs}-{self.algo}-seed{self.seed}")
        if self.obs == "pixels":  # the env's defaults, written out so that config.json records them
            image_size, frame_stack = pixel_defaults(self.env)
            self.image_size = image_size if self.image_size is None else self.image_size
            self.frame_stack = frame_stack if self.frame_stack is None else self.frame_stack

    def validate(self) -> None:
        """ValueError naming the first setting that cannot work (before anything is written)."""
        require(self.algo in ALGORITHMS, f"unknown algo {self.algo!r}; choose one of {', '.join(ALGORITHMS)}")
        check_choices(self)
        check_fields(self, positive=("steps", "eval_every", "eval_episodes", "checkpoint_every", "keep_checkpoints",
                                     "torch_threads", "frame_stack", "action_repeat"),
                     non_negative=("seed", "video_every", "dynamics_scale", "appearance_scale"),
                     fractions=("stop_at_success",),
                     finite=("stop_at_return",))
        require(self.image_size is None or self.image_size >= 8, f"--image-size must be >= 8, got {self.image_size}")
        require(isinstance(self.env_kwargs, dict), f"--env-kwargs must be KEY=VALUE pairs, got {self.env_kwargs!r}")
        require(not self.appearance_scale or self.obs == "pixels",
                "--appearance-scale changes only what the camera sees; use it with --obs pixels")
        require(not os.path.isfile(self.out), f"--out {self.out} is a file, not a directory")
        if self.device == "cuda":
            import torch

            require(torch.cuda.is_available(), "--device cuda: torch sees no CUDA device here; use --device cpu or auto")

    def env_options(self) -> dict[str, Any]:
        """Keyword arguments of `make_env` for this run's env (besides id, obs and render mode)."""
        options = {"image_size": self.image_size, "frame_stack": self.frame_stack, **self.env_kwargs}
        if self.action_repeat is not None:
            options["action_repeat"] = self.action_repeat
        if self.dynamics_scale:
            options["dynamics"] = DynamicsConfig(scale=self.dynamics_scale)
        if self.appearance_scale:
            options["appearance"] = AppearanceConfig(scale=self.appearance_scale)
        return options


# Settings that may change when a run is resumed; anything else must match config.json.
RESUMABLE_CHANGES = ("steps", "resume", "device", "torch_threads", "progress", "tensorboard", "stop_at_success",
                     "stop_at_return", "keep_checkpoints", "out", "vector_env")


def load_run_config(run_dir: str | os.PathLike) -> tuple[TrainConfig, Any]:
    """(TrainConfig, algorithm settings) from DIR/config.json; DexsacError when missing or unreadable.

    `out` is the directory it was read from: a copied or moved run lives where it is now.
    """
    config = rundir.read_config(run_dir)
    try:
        cfg = config_from_dict(TrainConfig, {**config["train"], "out": str(run_dir)})
        algo_cfg = config_from_dict(ALGORITHMS[cfg.algo][0], config["algo_config"])
    except DexsacError as exc:
        raise DexsacError(f"{Path(run_dir) / 'config.json'}: {exc}") from None
    except (KeyError, TypeError, ValueError) as exc:
        raise DexsacError(f"corrupt {Path(run_dir) / 'config.json'}: {type(exc).__name__}: {exc}") from None
    return cfg, algo_cfg


def resume_mismatches(saved: TrainConfig, saved_algo, cfg: TrainConfig, algo_cfg) -> list[str]:
    """The settings that differ between a saved run and the one asked for, except RESUMABLE_CHANGES."""
    diffs = [
        f"{name} {getattr(saved, name)!r} -> {getattr(cfg, name)!r}"
        for name in (f.name for f in dataclasses.fields(TrainConfig))
        if name not in RESUMABLE_CHANGES and getattr(saved, name) != getattr(cfg, name)
    ]
    now = asdict(algo_cfg)
    # A field left None takes the value the run resolved for its observation (the same env, so the same value).
    by_observation = getattr(algo_cfg, "RESOLVED", ())
    return diffs + [f"{name} {value!r} -> {now[name]!r}" for name, value in asdict(saved_algo).items()
                    if now[name] != value and not (name in by_observation and now[name] is None)]
