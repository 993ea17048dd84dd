"""The training loop, its evaluation schedule, metrics, checkpoints and resume.

A run directory (``--out DIR``) holds::

    config.json            resolved settings, env dt, package versions
    metrics.csv            one row per evaluation (see METRIC_COLUMNS)
    checkpoints/step_000001000/{agent.pt, trainer.pt, replay.npz}
    checkpoints/latest     the name of the newest complete checkpoint
    videos/step_000001000.mp4   (with --video-every)
    tensorboard/           (when the tensorboard package is installed)

Read top to bottom: settings (`TrainConfig`), the algorithm registry, the run
directory (metrics, checkpoints), then the SAC loop. A new algorithm (PPO)
registers an `Algorithm` with its own loop and reuses `Run` for everything else.

Resume (``--resume``) continues the same run after a crash or SIGKILL: agent,
optimisers, replay buffer, counters, RNG states and elapsed time come back from
the newest checkpoint, and metrics rows written after it are dropped (they are
recomputed), so metrics.csv never has a gap or a duplicate step. The env itself
is not checkpointed: training restarts a fresh episode at resume, so a resumed
run is a valid continuation but not bit-identical to an uninterrupted one.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import platform
import random
import re
import shutil
import sys
import time
from collections import defaultdict, deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from importlib import metadata
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from tqdm import tqdm

from dexsac.agents.ppo import PPO, PPOConfig, make_vector_env
from dexsac.agents.sac import SAC, SACConfig
from dexsac.allocator import keep_freed_memory
from dexsac.envs import DEFAULT_FRAME_STACK, DEFAULT_IMAGE_SIZE, make_env
from dexsac.errors import DexsacError
from dexsac.evaluate import evaluate
from dexsac.replay import ReplayBuffer
from dexsac.video import VideoWriter, video_fps

# Independent random streams derived from the one run seed (SeedSequence keeps them uncorrelated,
# so run seed 1 never replays run seed 0's episodes shifted by one).
TRAIN_EPISODE_STREAM, EVAL_STREAM, SAMPLING_STREAM = 0, 1, 2


@dataclass
class TrainConfig:
    """Settings of one training run. Every field is a `dexsac train` flag of the same name."""

    algo: str = "sac"
    """algorithm to train (registered in ALGORITHMS)"""
    obs: Literal["state", "pixels"] = "state"
    """what the policy observes: ground-truth state or camera pixels (+ proprioception)"""
    env: str = "dexsac/ValveTurnFixed-v0"
    """Gymnasium environment id (any registered id with Box actions)"""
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
    """continue the run in --out from its newest checkpoint"""
    image_size: int | None = None
    """pixel observations: image side in pixels (default: the env's)"""
    frame_stack: int | None = None
    """pixel observations: frames stacked on the channel axis (default: the env's)"""
    video_every: int = 0
    """write an evaluation video to DIR/videos every this many steps (0: never)"""
    checkpoint_every: int | None = None
    """write a checkpoint every this many steps (default: eval_every; always at the end)"""
    torch_threads: int = 1
    """torch CPU threads; keep threads + env workers <= cores (oversubscription is ruinous)"""
    stop_at_success: float | None = None
    """stop at the first evaluation whose success rate reaches this (time-to-solve runs); None: run all steps"""
    progress: bool = True
    """show a progress bar on stderr"""
    tensorboard: bool = True
    """also write TensorBoard scalars to DIR/tensorboard when tensorboard is installed"""

    def __post_init__(self) -> None:
        if self.checkpoint_every is None:
            self.checkpoint_every = self.eval_every
        if self.out is None:
            self.out = os.path.join("runs", f"{self.env.replace('/', '_')}-{self.obs}-{self.algo}-seed{self.seed}")
        if self.obs == "pixels":
            self.image_size = DEFAULT_IMAGE_SIZE if self.image_size is None else self.image_size
            self.frame_stack = DEFAULT_FRAME_STACK if self.frame_stack is None else self.frame_stack

    def validate(self) -> None:
        """ValueError naming the first setting that cannot work."""
        if self.algo not in ALGORITHMS:
            raise ValueError(f"unknown algo {self.algo!r}; choose one of {', '.join(ALGORITHMS)}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"unknown device {self.device!r}; choose auto, cpu or cuda")
        if self.seed < 0:
            raise ValueError(f"--seed must be >= 0, got {self.seed}")
        for name in ("steps", "eval_every", "eval_episodes", "checkpoint_every", "torch_threads"):
            if getattr(self, name) <= 0:
                raise ValueError(f"--{name.replace('_', '-')} must be positive, got {getattr(self, name)}")
        if self.video_every < 0:
            raise ValueError(f"--video-every must be >= 0 (0: no videos), got {self.video_every}")
        if self.stop_at_success is not None and not 0 < self.stop_at_success <= 1:
            raise ValueError(f"--stop-at-success is a success rate in (0, 1], got {self.stop_at_success}")
        if self.device == "cuda" and not torch.cuda.is_available():
            raise ValueError("--device cuda: torch sees no CUDA device here; use --device cpu or auto")


# Settings that may change when a run is resumed; anything else must match config.json.
RESUMABLE_CHANGES = ("steps", "resume", "device", "torch_threads", "progress", "tensorboard", "stop_at_success")


# ---------------------------------------------------------------------------- algorithms


@dataclass(frozen=True)
class Algorithm:
    """What the trainer needs from an algorithm: its hyperparameters, its agent, its loop."""

    config_cls: type
    make_agent: Callable[..., Any]  # (observation_space, action_space, config, device) -> agent
    # (run, agent, config, checkpoint or None): steps the env, updates the agent, calls run.end_step
    loop: Callable[[Run, Any, Any, dict | None], None]


ALGORITHMS: dict[str, Algorithm] = {}


def register_algorithm(name: str, algorithm: Algorithm) -> None:
    ALGORITHMS[name] = algorithm


def resolve_device(device: str) -> str:
    return ("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device


def env_dt(env) -> tuple[float, str]:
    """Seconds of robot time per env step, and where the number came from."""
    dt = getattr(env.unwrapped, "dt", None)
    if dt:
        return float(dt), "env.unwrapped.dt"
    fps = env.metadata.get("render_fps")
    if fps:
        return 1.0 / float(fps), "1 / metadata['render_fps']"
    return 1.0, "default 1.0 (the env gives no dt)"


def derived_seed(seed: int, *stream: int) -> int:
    return int(np.random.SeedSequence([seed, *stream]).generate_state(1)[0])


def eval_seed(seed: int) -> int:
    """Seed of the evaluation episodes: the same episodes at every evaluation of a run."""
    return derived_seed(seed, EVAL_STREAM)


def make_run_envs(cfg: TrainConfig, render: bool = False):
    """The env described by `cfg`; with `render`, one that also renders rgb_array frames for videos."""
    return make_env(
        cfg.env,
        cfg.obs,
        render_mode="rgb_array" if render else None,
        image_size=cfg.image_size,
        frame_stack=cfg.frame_stack,
    )


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in ("dexsac", "torch", "mujoco", "gymnasium", "numpy"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


# ---------------------------------------------------------------------------- run directory

METRIC_COLUMNS = [
    "step",  # env steps so far
    "wall_time_s",  # training wall-clock: env steps + updates (evaluation, videos, checkpoints excluded)
    "wall_time_total_s",  # everything, evaluation included
    "robot_time_s",  # step * env dt: what the hardware would have spent
    "eval_return",
    "eval_success_rate",  # empty where the env has no is_success
    "eval_final_angle_error",  # median |angle error| at episodes' ends (valve envs)
    "train_episodes",
    "train_return",  # mean return of the last 10 training episodes
    "steps_per_s",  # env steps per training second since the previous row
    "critic_loss",
    "actor_loss",
    "alpha",
    # ... then any other metric the agent's update returns, averaged since the previous row
]


def _csv_value(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    return str(value)


class MetricsLog:
    """metrics.csv: rows in memory, appended line by line; rewritten whole when a new column appears."""

    def __init__(self, path: Path):
        self.path = path
        self.columns = list(METRIC_COLUMNS)
        self.rows: list[dict[str, str]] = []
        if path.exists():
            with open(path, newline="") as f:
                reader = csv.DictReader(f)
                self.columns = list(reader.fieldnames or self.columns)
                for row in reader:
                    # A row cut short by a kill has missing fields: it is dropped, and recomputed.
                    if None in row.values() or not row.get("step", "").isdigit():
                        break
                    self.rows.append(row)

    def keep_until(self, step: int) -> None:
        """Drop rows after `step` (written after the checkpoint a resumed run starts from)."""
        kept, last = [], -1
        for row in self.rows:
            s = int(row["step"])
            if s > step or s <= last:
                break
            kept.append(row)
            last = s
        self.rows = kept
        self._rewrite()

    def append(self, row: dict[str, Any]) -> None:
        row = {key: _csv_value(value) for key, value in row.items()}
        new = [key for key in row if key not in self.columns]
        self.rows.append(row)
        if new or not self.path.exists():
            self.columns += new
            self._rewrite()
            return
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, self.columns, restval="").writerow(row)

    def _rewrite(self) -> None:
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, self.columns, restval="")
            writer.writeheader()
            writer.writerows(self.rows)
        os.replace(tmp, self.path)


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str) + "\n")
    os.replace(tmp, path)


CHECKPOINT_NAME = re.compile(r"^step_(\d+)$")


def _checkpoint_name(step: int) -> str:
    return f"step_{step:09d}"


def latest_checkpoint(run_dir: str | os.PathLike) -> Path:
    """The checkpoint `checkpoints/latest` names; DexsacError when there is none."""
    ckpt_dir = Path(run_dir) / "checkpoints"
    pointer = ckpt_dir / "latest"
    if pointer.is_file():
        path = ckpt_dir / pointer.read_text().strip()
        if path.is_dir():
            return path
        raise DexsacError(f"corrupt checkpoint pointer {pointer}: {path.name} does not exist")
    raise DexsacError(
        f"no checkpoint in {ckpt_dir} (the run stopped before its first checkpoint: delete it and start again)"
    )


def _flatten(prefix: str, value, out: dict) -> dict:
    """Nested dicts of arrays -> one flat dict with '/'-joined keys (np.savez stores no nesting)."""
    if isinstance(value, dict):
        for key, item in value.items():
            _flatten(f"{prefix}/{key}" if prefix else str(key), item, out)
    else:
        out[prefix] = np.asarray(value)
    return out


def _unflatten(flat) -> dict:
    nested: dict = {}
    for key in flat:
        *parents, leaf = key.split("/")
        node = nested
        for parent in parents:
            node = node.setdefault(parent, {})
        node[leaf] = flat[key]
    return nested


def save_checkpoint(run_dir: Path, step: int, agent_state: dict, trainer_state: dict, buffer=None) -> Path:
    """Write checkpoints/step_N atomically (a temporary folder renamed into place), then point `latest` at it.

    Only the newest checkpoint keeps the replay buffer (the big part); older ones keep
    agent and trainer state, enough for `dexsac eval --checkpoint`.
    """
    ckpt_dir = run_dir / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    final = ckpt_dir / _checkpoint_name(step)
    tmp = ckpt_dir / f".tmp-{final.name}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    torch.save(agent_state, tmp / "agent.pt")
    torch.save(trainer_state, tmp / "trainer.pt")
    if buffer is not None:
        with open(tmp / "replay.npz", "wb") as f:
            np.savez(f, **_flatten("", buffer.state_dict(), {}))
    if final.exists():  # left by a run killed after this step and resumed from an older checkpoint
        shutil.rmtree(final)
    os.replace(tmp, final)
    pointer_tmp = ckpt_dir / "latest.tmp"
    pointer_tmp.write_text(final.name + "\n")
    os.replace(pointer_tmp, ckpt_dir / "latest")
    for old in ckpt_dir.iterdir():
        if old != final and CHECKPOINT_NAME.match(old.name) and (old / "replay.npz").exists():
            (old / "replay.npz").unlink()
    return final


def load_checkpoint(path: str | os.PathLike, device: str = "cpu", with_replay: bool = True) -> dict:
    """{"agent", "trainer", "replay" (flat arrays or None)} from a checkpoint folder; DexsacError if corrupt."""
    path = Path(path)
    if path.is_file():  # accept .../step_N/agent.pt as well as .../step_N
        path = path.parent
    if not (path / "agent.pt").is_file():
        raise DexsacError(f"no checkpoint at {path} (agent.pt is missing)")
    try:
        # Our own files, holding RNG states and numpy values besides tensors: not weights-only.
        agent = torch.load(path / "agent.pt", map_location=device, weights_only=False)
        trainer = torch.load(path / "trainer.pt", map_location="cpu", weights_only=False)
        replay = None
        if with_replay and (path / "replay.npz").exists():
            with np.load(path / "replay.npz") as data:
                replay = _unflatten({key: data[key] for key in data.files})
    except Exception as exc:  # noqa: BLE001 - a truncated file fails in zipfile, pickle, numpy, ...
        raise DexsacError(f"corrupt checkpoint {path}: {type(exc).__name__}: {exc}") from None
    return {"agent": agent, "trainer": trainer, "replay": replay, "path": path}


def _from_dict(cls, data: dict):
    """A config dataclass from its JSON form (lists back to tuples where the default is a tuple)."""
    names = {f.name: f for f in fields(cls)}
    unknown = set(data) - set(names)
    if unknown:
        raise DexsacError(f"config.json has settings this dexsac does not know: {sorted(unknown)}")
    # What an older dexsac meant where it wrote less (read_saved); a setting still absent takes its default.
    data = cls.read_saved(data) if hasattr(cls, "read_saved") else data
    kwargs = {}
    for key, value in data.items():
        f = names[key]
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        kwargs[key] = tuple(value) if isinstance(default, tuple) and isinstance(value, list) else value
    return cls(**kwargs)


def load_run_config(run_dir: str | os.PathLike) -> tuple[TrainConfig, Any]:
    """(TrainConfig, algorithm config) from DIR/config.json; DexsacError when missing or unreadable."""
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise DexsacError(f"no run in {run_dir}: {path.name} is missing")
    try:
        data = json.loads(path.read_text())
        cfg = _from_dict(TrainConfig, data["train"])
        algo_cfg = _from_dict(ALGORITHMS[cfg.algo].config_cls, data["algo_config"])
    except DexsacError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise DexsacError(f"corrupt {path}: {type(exc).__name__}: {exc}") from None
    return cfg, algo_cfg


def resume_settings(train_overrides: dict, algo_overrides: dict) -> tuple[TrainConfig, Any]:
    """The saved settings of the run in --out, with the flags given now applied on top."""
    out = train_overrides.get("out") or TrainConfig(**train_overrides).out
    saved, saved_algo = load_run_config(out)
    cfg = dataclasses.replace(saved, **{**train_overrides, "out": saved.out, "resume": True})
    return cfg, dataclasses.replace(saved_algo, **algo_overrides)


def _check_resume_matches(run_dir: Path, cfg: TrainConfig, algo_cfg) -> None:
    saved, saved_algo = load_run_config(run_dir)
    diffs = [
        f"{name} {getattr(saved, name)!r} -> {getattr(cfg, name)!r}"
        for name in (f.name for f in fields(TrainConfig))
        if name not in RESUMABLE_CHANGES + ("out",) and getattr(saved, name) != getattr(cfg, name)
    ]
    diffs += [
        f"{name} {value!r} -> {getattr(algo_cfg, name)!r}"
        for name, value in asdict(saved_algo).items()
        if asdict(algo_cfg)[name] != value
    ]
    if diffs:
        raise DexsacError(
            f"--resume: settings differ from {run_dir / 'config.json'}: {'; '.join(diffs)}; "
            f"only {', '.join(RESUMABLE_CHANGES)} may change"
        )


# ---------------------------------------------------------------------------- the run


class Run:
    """Everything a training loop shares across algorithms: run dir, clock, evaluation, metrics, checkpoints.

    A loop calls `end_step(step)` after each env step; `Run` evaluates, writes videos
    and checkpoints on schedule, and asks the loop for its state through `loop_state`.
    """

    def __init__(self, cfg: TrainConfig, algo_cfg, agent, env, eval_env, device: str, start: dict | None):
        self.cfg, self.algo_cfg, self.agent, self.env, self.eval_env = cfg, algo_cfg, agent, env, eval_env
        self.dir = Path(cfg.out)
        self.device = device
        self.dt, _ = env_dt(env)
        start = start or {}
        self.step = start.get("step", 0)
        self.train_episodes = start.get("train_episodes", 0)
        self.recent_returns: deque[float] = deque(start.get("recent_returns", []), maxlen=10)
        self.losses: defaultdict[str, list[float]] = defaultdict(lambda: [0.0, 0])
        self.losses.update({k: list(v) for k, v in start.get("losses", {}).items()})
        self.last_eval = start.get("last_eval")  # (step, train time) of the previous metrics row
        self.last_success = start.get("last_success")
        self.stopped = False  # set by an evaluation reaching cfg.stop_at_success: the loop ends there
        self._time_offset = start.get("wall_time_total_s", 0.0)
        self._paused = start.get("paused_s", 0.0)  # evaluation, videos, checkpoints
        self._t0 = time.perf_counter()
        self.metrics = MetricsLog(self.dir / "metrics.csv")
        if start:
            self.metrics.keep_until(self.step)
        self.tb = self._tensorboard() if cfg.tensorboard else None
        self._pbar_mark: tuple[int, float] | None = None
        self.loop_state: Callable[[], dict] = dict  # the loop's own resumable state
        self.pbar = tqdm(
            total=cfg.steps, initial=self.step, unit="step", dynamic_ncols=True, disable=not cfg.progress, smoothing=0.1
        )

    # ---- clock

    def total_time(self) -> float:
        return self._time_offset + time.perf_counter() - self._t0

    def train_time(self) -> float:
        return self.total_time() - self._paused

    def _pause_from(self, t: float) -> None:
        self._paused += time.perf_counter() - t

    # ---- bookkeeping

    def _tensorboard(self):
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:  # optional: tensorboard is not a dependency
            return None
        # purge_step drops events a killed run wrote past the checkpoint, as metrics.csv does.
        return SummaryWriter(str(self.dir / "tensorboard"), purge_step=self.step or None)

    def episode_end(self, episode_return: float) -> None:
        self.train_episodes += 1
        self.recent_returns.append(float(episode_return))
        if self.tb:
            self.tb.add_scalar("train/episode_return", episode_return, self.step)

    def record_losses(self, update_metrics: dict[str, float]) -> None:
        for key, value in update_metrics.items():
            total = self.losses[key]
            total[0] += float(value)
            total[1] += 1

    def end_step(self, step: int) -> None:
        """Called by the loop when the env has taken `step` steps in all (1-based).

        Steps may jump (PPO reports whole rollouts): evaluation, videos and checkpoints
        happen at the first call at or past each multiple of their period.
        """
        previous, self.step = self.step, step
        self.pbar.update(step - previous)
        cfg = self.cfg

        def due(every: int) -> bool:
            return every > 0 and step // every > previous // every

        final = step >= cfg.steps
        if due(cfg.eval_every) or final:
            self._evaluate(video=due(cfg.video_every))
            final = final or self.stopped
        elif due(cfg.video_every):
            t = time.perf_counter()
            self._video_episode()
            self._pause_from(t)
        if due(cfg.checkpoint_every) or final:
            t = time.perf_counter()
            self.save()
            self._pause_from(t)
        if due(100) or final:
            # Rate since the last progress update, in training time (evaluation excluded).
            now = self.train_time()
            mark_step, mark_time = self._pbar_mark or (previous, now)
            self._pbar_mark = (step, now)
            postfix = {"sps": f"{(step - mark_step) / max(now - mark_time, 1e-9):.0f}"} if now > mark_time else {}
            if self.recent_returns:
                postfix["ret"] = f"{np.mean(self.recent_returns):.1f}"
            if self.last_success is not None:
                postfix["success"] = f"{self.last_success:.2f}"
            self.pbar.set_postfix(postfix, refresh=False)

    def _steps_per_s(self) -> float:
        last_step, last_time = self.last_eval or (0, 0.0)
        elapsed = self.train_time() - last_time
        return (self.step - last_step) / elapsed if elapsed > 0 else 0.0

    def _video_path(self) -> Path:
        return self.dir / "videos" / f"{_checkpoint_name(self.step)}.mp4"

    def _video_episode(self) -> None:
        with VideoWriter(self._video_path(), video_fps(self.eval_env)) as video:
            evaluate(self.agent, self.eval_env, 1, eval_seed(self.cfg.seed), video=video)

    def _evaluate(self, video: bool) -> None:
        t = time.perf_counter()
        train_time, steps_per_s = self.train_time(), self._steps_per_s()
        writer = VideoWriter(self._video_path(), video_fps(self.eval_env)) if video else None
        try:
            result = evaluate(
                self.agent, self.eval_env, self.cfg.eval_episodes, eval_seed(self.cfg.seed), video=writer, video_episodes=1
            )
        finally:
            if writer:
                writer.close()
        self.last_success = result["success_rate"]
        target = self.cfg.stop_at_success
        self.stopped = target is not None and result["success_rate"] is not None and result["success_rate"] >= target
        row = {
            "step": self.step,
            "wall_time_s": train_time,
            "wall_time_total_s": None,  # filled below, once evaluation time is known
            "robot_time_s": self.step * self.dt,
            "eval_return": result["mean_return"],
            "eval_success_rate": result["success_rate"],
            "eval_final_angle_error": result["median_final_angle_error"],
            "train_episodes": self.train_episodes,
            "train_return": float(np.mean(self.recent_returns)) if self.recent_returns else None,
            "steps_per_s": steps_per_s,
        }
        row.update({key: total / count for key, (total, count) in self.losses.items() if count})
        self._pause_from(t)
        row["wall_time_total_s"] = self.total_time()
        self.metrics.append(row)
        if self.tb:
            for key, value in row.items():
                if key != "step" and isinstance(value, (int, float)):
                    self.tb.add_scalar(f"metrics/{key}", value, self.step)
            self.tb.flush()
        self.losses.clear()
        self.last_eval = (self.step, train_time)
        self.pbar.write(
            f"step {self.step}: eval return {result['mean_return']:.2f}"
            + (f", success {result['success_rate']:.2f}" if result["success_rate"] is not None else "")
        )

    def save(self) -> None:
        trainer_state = {
            "step": self.step,
            "train_episodes": self.train_episodes,
            "recent_returns": list(self.recent_returns),
            "losses": dict(self.losses),
            "last_eval": self.last_eval,
            "last_success": self.last_success,
            "stopped": self.stopped,
            "wall_time_total_s": self.total_time(),
            "paused_s": self._paused,
            "rng": {
                "python": random.getstate(),
                "numpy": np.random.get_state(),
                "torch": torch.get_rng_state(),
                "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
            },
            "loop": self.loop_state(),
        }
        buffer = trainer_state["loop"].pop("buffer", None)
        save_checkpoint(self.dir, self.step, self.agent.state_dict(), trainer_state, buffer)

    def close(self) -> None:
        self.pbar.close()
        if self.tb:
            self.tb.close()


def _restore_rng(rng: dict) -> None:
    random.setstate(rng["python"])
    np.random.set_state(rng["numpy"])
    torch.set_rng_state(rng["torch"])
    if rng.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])


def _prepare_run_dir(cfg: TrainConfig, algo_cfg) -> Path:
    run_dir = Path(cfg.out)
    if cfg.resume:
        _check_resume_matches(run_dir, cfg, algo_cfg)
        return run_dir
    has_checkpoints = (run_dir / "checkpoints").is_dir() and any((run_dir / "checkpoints").iterdir())
    if (run_dir / "metrics.csv").exists() or has_checkpoints:
        raise DexsacError(
            f"{run_dir} already holds a run (metrics.csv or checkpoints); "
            "pass --resume to continue it, or choose another --out"
        )
    run_dir.mkdir(parents=True, exist_ok=True)
    return run_dir


def _write_config(run_dir: Path, cfg: TrainConfig, algo_cfg, env, device: str) -> None:
    dt, dt_source = env_dt(env)
    path = run_dir / "config.json"
    previous = json.loads(path.read_text()) if cfg.resume and path.exists() else {}
    _write_json(
        path,
        {
            "algo": cfg.algo,
            "train": asdict(cfg) | {"resume": False},
            "algo_config": asdict(algo_cfg),
            "device": device,
            "env": {
                "id": cfg.env,
                "obs": cfg.obs,
                "dt": dt,
                "dt_source": dt_source,
                "observation_space": str(env.observation_space),
                "action_space": str(env.action_space),
                "max_episode_steps": getattr(env.spec, "max_episode_steps", None),
            },
            "eval_seed": eval_seed(cfg.seed),
            "versions": package_versions(),
            "command": sys.argv,
            "created": previous.get("created", time.strftime("%Y-%m-%dT%H:%M:%S%z")),
            "resumed": previous.get("resumed", []) + ([time.strftime("%Y-%m-%dT%H:%M:%S%z")] if cfg.resume else []),
        },
    )


def train(cfg: TrainConfig, algo_cfg=None) -> Path:
    """Train (or with cfg.resume, continue) the run `cfg` describes; returns the run directory."""
    cfg.validate()
    algorithm = ALGORITHMS[cfg.algo]
    algo_cfg = algorithm.config_cls() if algo_cfg is None else algo_cfg
    run_dir = _prepare_run_dir(cfg, algo_cfg)
    device = resolve_device(cfg.device)
    start = load_checkpoint(latest_checkpoint(run_dir), device) if cfg.resume else None
    if start and start["trainer"]["step"] > cfg.steps:
        raise DexsacError(f"--steps {cfg.steps} is below the checkpoint's step {start['trainer']['step']}")
    last_success = start and start["trainer"].get("last_success")
    if cfg.stop_at_success is not None and last_success is not None and last_success >= cfg.stop_at_success:
        return run_dir  # it already reached its success target: nothing left to do

    torch.set_num_threads(cfg.torch_threads)
    keep_freed_memory()  # ~20% faster pixel updates (dexsac/allocator.py)
    random.seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)
    torch.manual_seed(cfg.seed)
    env = make_run_envs(cfg)
    eval_env = make_run_envs(cfg, render=cfg.video_every > 0)
    try:
        agent = algorithm.make_agent(env.observation_space, env.action_space, algo_cfg, device)
        if start:
            agent.load_state_dict(start["agent"])
            _restore_rng(start["trainer"]["rng"])
        _write_config(run_dir, cfg, algo_cfg, env, device)
        run = Run(cfg, algo_cfg, agent, env, eval_env, device, start and start["trainer"])
        try:
            algorithm.loop(run, agent, algo_cfg, start)
        finally:
            run.close()
    finally:
        env.close()
        eval_env.close()
    return run_dir


# ---------------------------------------------------------------------------- SAC


def _sac_loop(run: Run, agent: SAC, config: SACConfig, start: dict | None) -> None:
    """Off-policy loop: random actions for learning_starts steps, then act, store, update every step."""
    cfg, env = run.cfg, run.env
    loop_state = (start or {}).get("trainer", {}).get("loop", {})
    # As long as the run, at most: a 1e6-slot pixel buffer for a short run would not fit in memory.
    # A resumed run with more --steps gets a longer buffer. (Each episode's final observation takes
    # a slot of its own, so a buffer this long drops the first few transitions near the end.)
    capacity = min(config.buffer_size, cfg.steps)
    buffer = ReplayBuffer(
        env.observation_space, env.action_space, capacity, frame_stack=cfg.frame_stack if cfg.obs == "pixels" else 1
    )
    sampling_rng = np.random.default_rng(derived_seed(cfg.seed, SAMPLING_STREAM))
    env.action_space.seed(cfg.seed)
    if start:
        buffer.load_state_dict(start["replay"])
        sampling_rng.bit_generator.state = loop_state["sampling_rng"]
        env.action_space.np_random.bit_generator.state = loop_state["action_rng"]
    update_debt = loop_state.get("update_debt", 0.0)

    run.loop_state = lambda: {
        "buffer": buffer,
        "sampling_rng": sampling_rng.bit_generator.state,
        "action_rng": env.action_space.np_random.bit_generator.state,
        "update_debt": update_debt,
    }

    # Every episode (also the fresh one a resumed run starts) is seeded from the run seed and its index.
    obs, _ = env.reset(seed=derived_seed(cfg.seed, TRAIN_EPISODE_STREAM, run.train_episodes))
    episode_return = 0.0
    for step in range(run.step + 1, cfg.steps + 1):
        if step <= config.learning_starts:
            action = env.action_space.sample()
        else:
            action = agent.act(obs, deterministic=False)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        buffer.add(obs, action, float(reward), next_obs, terminated, truncated)
        episode_return += float(reward)
        obs = next_obs
        if terminated or truncated:
            run.episode_end(episode_return)
            episode_return = 0.0
            obs, _ = env.reset(seed=derived_seed(cfg.seed, TRAIN_EPISODE_STREAM, run.train_episodes))
        if step >= config.learning_starts and len(buffer) >= config.batch_size:
            update_debt += config.updates_per_step  # a float works too: 0.5 updates every other step
            while update_debt >= 1:
                run.record_losses(agent.update(buffer.sample(config.batch_size, sampling_rng)))
                update_debt -= 1
        run.end_step(step)
        if run.stopped:
            break


def _make_sac(observation_space, action_space, config: SACConfig, device: str) -> SAC:
    return SAC(observation_space, action_space, config, device)


register_algorithm("sac", Algorithm(config_cls=SACConfig, make_agent=_make_sac, loop=_sac_loop))


# ---------------------------------------------------------------------------- PPO


def _ppo_loop(run: Run, agent: PPO, config: PPOConfig, start: dict | None) -> None:
    """On-policy loop: collect a rollout from the vector env, update, report the steps taken.

    Evaluations and checkpoints fall on the first rollout boundary at or past their period.
    The last rollout is shortened so the run takes exactly --steps env steps. A resumed run
    starts fresh episodes (the vector env is not checkpointed; agent and normalisers are).
    """
    cfg = run.cfg
    envs = make_vector_env(
        cfg.env, cfg.obs, config, torch_threads=cfg.torch_threads, image_size=cfg.image_size, frame_stack=cfg.frame_stack
    )
    try:
        obs, _ = envs.reset(seed=derived_seed(cfg.seed, TRAIN_EPISODE_STREAM, run.train_episodes))
        step = run.step
        while step < cfg.steps and not run.stopped:
            num_steps = min(config.num_steps, -(-(cfg.steps - step) // config.num_envs))
            rollout, obs, episodes = agent.collect(envs, obs, num_steps)
            run.record_losses(agent.update(rollout, progress=step / cfg.steps))
            for episode in episodes:
                run.episode_end(episode["return"])
            step = min(step + num_steps * config.num_envs, cfg.steps)
            run.end_step(step)
    finally:
        envs.close()


register_algorithm("ppo", Algorithm(config_cls=PPOConfig, make_agent=PPO, loop=_ppo_loop))
