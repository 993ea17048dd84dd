"""The harness: one training loop for every algorithm, its schedule of evaluations and checkpoints, progress.

    envs = num_envs copies of the env (a Gymnasium vector env, autoreset in SAME_STEP mode)
    until --steps env steps:
        action = agent.act(obs); step the envs
        agent.observe(obs, action, reward, next_obs, terminated, truncated); agent.update(progress)
        every eval_every steps:       evaluate the deterministic policy on its own env -> metrics.csv
        every checkpoint_every steps: checkpoint (the agent's state and buffer, counters, RNG states)

Agents are driven only through that interface (dexsac.agents); the run directory's format
is dexsac.rundir's. `observe` receives, for an env whose episode just ended, its final
observation (a truncated episode bootstraps from where it really ended); the next `act`
the next episode's first.

SIGINT (Ctrl-C) or SIGTERM ends the run at the end of its step with a checkpoint there, then
raises KeyboardInterrupt: a stop loses no steps. A second Ctrl-C stops at once.

Resume (``--resume``) continues the run in --out, wherever it now lives, from its newest
complete checkpoint: agent, optimisers, replay buffer, counters, RNG states and elapsed
time come back, and metrics rows written after it are dropped (they are recomputed), so
metrics.csv has no gap or duplicate. The envs are not checkpointed: a resumed run starts
fresh episodes, so it is a valid continuation but not bit-identical to an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import os
import platform
import random
import signal
import sys
import time
from collections import defaultdict, deque
from dataclasses import asdict, replace
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from dexsac import rundir
from dexsac.agents import ALGORITHMS
from dexsac.config import (
    AGENT,
    TRAIN_EPISODES,
    TrainConfig,
    derive_seed,
    load_run_config,
    resume_mismatches,
)
from dexsac.envs import check_env_id, final_observations, make_env, make_vector_env
from dexsac.errors import DexsacError
from dexsac.evaluate import evaluate
from dexsac.signals import handlers
from dexsac.video import VideoWriter, video_fps

METRIC_COLUMNS = [
    "step",  # env steps so far
    "wall_time_s",  # training wall-clock: env steps + updates (evaluation, videos, checkpoints excluded)
    "wall_time_total_s",  # everything, evaluation included
    "robot_time_s",  # step * env dt: what the hardware would have spent
    "eval_return",
    "eval_success_rate",  # empty where the env has no is_success
    "eval_final_angle_error",  # median |angle error| at episodes' ends (valve envs)
    "eval_safety_pos_violations",  # per episode: joint-steps within 5 degrees of a limit (valve envs, ROBEL)
    "eval_safety_vel_violations",  # per episode: joint-steps faster than 1 rad/s (valve envs, ROBEL)
    "train_episodes",
    "train_return",  # mean return of the last 10 training episodes
    "steps_per_s",  # env steps per training second since the previous row
    # ... then the metrics the agent's update returns, averaged since the previous row
]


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


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in ("dexsac", "torch", "mujoco", "gymnasium", "numpy"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def resume_settings(train_given: dict, algo_given: dict) -> tuple[TrainConfig, Any]:
    """The saved settings of the run in --out, with the flags given now on top; it resumes where it is."""
    out = train_given.get("out") or TrainConfig(**train_given).out
    rundir.check_unlocked(Path(out))  # a run starting there may not have written config.json yet
    saved, saved_algo = load_run_config(out)
    return replace(saved, **{**train_given, "out": out, "resume": True}), replace(saved_algo, **algo_given)


# ---------------------------------------------------------------------------- train


def train(cfg: TrainConfig, algo_cfg=None) -> Path:
    """Train (or with cfg.resume, continue) the run `cfg` describes in cfg.out; returns the run directory."""
    cfg.validate()
    config_cls, agent_cls = ALGORITHMS[cfg.algo]
    algo_cfg = config_cls() if algo_cfg is None else algo_cfg
    algo_cfg.validate()
    check_env_id(cfg.env)
    run_dir = Path(cfg.out)
    if cfg.resume:
        rundir.check_unlocked(run_dir)
        load_run_config(run_dir)  # no run there: say so before the directory is made
    # The envs first: a bad env option fails before anything is written.
    envs = make_vector_env(cfg.env, cfg.obs, getattr(algo_cfg, "num_envs", 1), cfg.vector_env, cfg.torch_threads,
                           **cfg.env_options())
    with contextlib.closing(envs), contextlib.closing(_eval_env(cfg)) as eval_env:
        frames = getattr(eval_env.unwrapped, "frames_per_step", 1)  # env steps (frames) per agent step
        algo_cfg = algo_cfg.resolved(envs.single_observation_space)  # the observation's defaults, as recorded
        run_dir.mkdir(parents=True, exist_ok=True)
        with rundir.lock(run_dir, "dexsac train"), StopSignals() as stop:
            device = resolve_device(cfg.device)
            start = _starting_checkpoint(run_dir, cfg, algo_cfg, device)
            if start is not None and _nothing_left(start, cfg):
                return run_dir
            _seed(cfg, start)
            agent = agent_cls(envs.single_observation_space, envs.single_action_space, algo_cfg, device=device,
                              seed=derive_seed(cfg.seed, AGENT), total_steps=-(-cfg.steps // frames),
                              frame_stack=cfg.frame_stack or 1)
            if start is not None:
                agent.load_state_dict({**start.agent, "replay": start.replay})
            _write_config(run_dir, cfg, algo_cfg, eval_env, device, resumed=start is not None)
            _Loop(cfg, agent, envs, eval_env, run_dir, start, frames).run(stop)
    return run_dir


class StopSignals:
    """While in force, SIGINT and SIGTERM only record a stop request (`signal`); a second SIGINT raises at once.

    The loop reads it at the end of each step, so a stop never leaves the agent or its buffer halfway
    through a step. Handlers can only be set from the main thread; elsewhere the signals keep theirs.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signal: int | None = None

    def _request(self, signum, frame) -> None:
        if self.signal is not None:
            if signum == signal.SIGINT:
                raise KeyboardInterrupt
            return
        self.signal = signum
        # os.write, not print: a handler that prints while the loop is printing would re-enter sys.stderr.
        os.write(2, f"dexsac: {signal.Signals(signum).name}: stopping at the end of this step, with a checkpoint "
                    "(Ctrl-C again to stop at once)\n".encode())

    def __enter__(self) -> StopSignals:
        self._handlers = handlers(dict.fromkeys(self.SIGNALS, self._request))
        self._handlers.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self._handlers.__exit__(*exc)


def _eval_env(cfg: TrainConfig):
    return make_env(cfg.env, cfg.obs, render_mode="rgb_array" if cfg.video_every else None, **cfg.env_options())


def _starting_checkpoint(run_dir: Path, cfg: TrainConfig, algo_cfg, device: str) -> rundir.Checkpoint | None:
    """None for a new run (refused where one is already); for --resume, the checkpoint it continues from."""
    if not cfg.resume:
        if (run_dir / "metrics.csv").exists() or (run_dir / "config.json").exists():
            raise DexsacError(f"{run_dir} already holds a run; pass --resume to continue it, or choose another --out")
        return None
    saved, saved_algo = load_run_config(run_dir)
    diffs = resume_mismatches(saved, saved_algo, cfg, algo_cfg)
    if diffs:
        raise DexsacError(f"--resume: settings differ from {run_dir / 'config.json'}: {'; '.join(diffs)}")
    path, warnings = rundir.find_checkpoint(run_dir)
    start = rundir.load_checkpoint(path, device)
    for warning in warnings:
        buffer = "" if start.replay is not None or cfg.algo != "sac" else " (it has no replay buffer: SAC refills one)"
        print(f"dexsac: warning: {warning}; resuming from {path.name}{buffer}", file=sys.stderr)
    if start.step > cfg.steps:
        raise DexsacError(f"--steps {cfg.steps} is below the checkpoint's step {start.step}")
    return start


def _reached(cfg: TrainConfig, success: float | None, mean_return: float | None) -> bool:
    """Whether an evaluation meets the run's stop rule (--stop-at-success, --stop-at-return)."""
    return (cfg.stop_at_success is not None and success is not None and success >= cfg.stop_at_success) or (
        cfg.stop_at_return is not None and mean_return is not None and mean_return >= cfg.stop_at_return)


def _nothing_left(start: rundir.Checkpoint, cfg: TrainConfig) -> bool:
    return start.step >= cfg.steps or _reached(cfg, start.trainer.get("last_success"), start.trainer.get("last_return"))


def _seed(cfg: TrainConfig, start: rundir.Checkpoint | None) -> None:
    torch.set_num_threads(cfg.torch_threads)
    random.seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)
    torch.manual_seed(cfg.seed)
    if start is not None:
        restore_rng(start.trainer["rng"])


def _write_config(run_dir: Path, cfg: TrainConfig, algo_cfg, env, device: str, resumed: bool) -> None:
    dt, dt_source = env_dt(env)
    previous = rundir.read_config(run_dir) if resumed else {}
    event = {"event": "resumed" if resumed else "created", "dir": str(run_dir.resolve()),
             "at": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "command": sys.argv}
    rundir.write_config(run_dir, {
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
        },
        "versions": package_versions(),
        "history": previous.get("history", []) + [event],  # where and when the run went: a record, not a target
    })


# ---------------------------------------------------------------------------- RNG states as JSON


def rng_state() -> dict:
    version, keys, gauss = random.getstate()
    name, mt, pos, has_gauss, cached = np.random.get_state()
    state = {
        "python": [version, list(keys), gauss],
        "numpy": [name, mt.tolist(), pos, has_gauss, cached],
        "torch": rundir.bytes_to_text(torch.get_rng_state().numpy().tobytes()),
    }
    if torch.cuda.is_available():
        state["cuda"] = [rundir.bytes_to_text(s.numpy().tobytes()) for s in torch.cuda.get_rng_state_all()]
    return state


def restore_rng(state: dict) -> None:
    version, keys, gauss = state["python"]
    random.setstate((version, tuple(keys), gauss))
    name, mt, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, np.array(mt, np.uint32), pos, has_gauss, cached))

    def tensor(text: str) -> torch.Tensor:
        return torch.frombuffer(bytearray(rundir.text_to_bytes(text)), dtype=torch.uint8)

    torch.set_rng_state(tensor(state["torch"]))
    if state.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([tensor(s) for s in state["cuda"]])


# ---------------------------------------------------------------------------- the loop


class _Loop:
    """One run's loop: steps the envs, drives the agent, keeps the schedule, the clocks and the books."""

    def __init__(self, cfg: TrainConfig, agent, envs, eval_env, run_dir: Path, start: rundir.Checkpoint | None,
                 frames_per_step: int = 1):
        self.cfg, self.agent, self.envs, self.eval_env, self.dir = cfg, agent, envs, eval_env, run_dir
        self.frames_per_step = frames_per_step
        saved = start.trainer if start is not None else {}
        self.step = saved.get("step", 0)
        self.train_episodes = saved.get("train_episodes", 0)
        self.recent_returns: deque[float] = deque(saved.get("recent_returns", []), maxlen=10)
        self.losses: defaultdict[str, list[float]] = defaultdict(lambda: [0.0, 0])
        self.losses.update({k: list(v) for k, v in saved.get("losses", {}).items()})
        self.last_eval = saved.get("last_eval")  # [step, train time] of the previous metrics row
        self.last_success = saved.get("last_success")
        self.evaluation: dict | None = None  # the evaluation at this step, for checkpoint ranking
        self.last_return = saved.get("last_return")
        self.stopped = False  # an evaluation met the stop rule: the loop ends there
        self.checkpointed_step = self.step  # the step of the newest checkpoint (a resume's own, or 0)
        self.clock = _Clock(saved.get("wall_time_total_s", 0.0), saved.get("paused_s", 0.0))
        self.dt, _ = env_dt(eval_env)
        self.metrics = rundir.MetricsLog(run_dir / "metrics.csv", METRIC_COLUMNS)
        if start is not None:
            self.metrics.keep_until(self.step)
        self.tb = _tensorboard(run_dir, self.step) if cfg.tensorboard else None
        self._rate_mark: tuple[int, float] | None = None
        self.pbar = tqdm(total=cfg.steps, initial=self.step, unit="step", dynamic_ncols=True,
                         disable=not cfg.progress, smoothing=0.1)

    def run(self, stop: StopSignals | None = None) -> None:
        cfg, agent, envs = self.cfg, self.agent, self.envs
        stop = stop or StopSignals()
        # A resumed run starts fresh episodes, seeded from the run seed and the episode count.
        obs, _ = envs.reset(seed=derive_seed(cfg.seed, TRAIN_EPISODES, self.train_episodes))
        returns = np.zeros(envs.num_envs)
        try:
            while self.step < cfg.steps and not self.stopped and stop.signal is None:
                action = agent.act(obs)
                next_obs, reward, terminated, truncated, info = envs.step(action)
                done = terminated | truncated
                agent.observe(obs, action, reward, final_observations(next_obs, done, info), terminated, truncated)
                self._record(agent.update(progress=self.step / cfg.steps))
                returns += reward
                for i in np.flatnonzero(done):
                    self._episode_end(float(returns[i]))
                    returns[i] = 0.0
                obs = next_obs
                self._end_step(min(self.step + envs.num_envs * self.frames_per_step, cfg.steps))
        finally:
            self.pbar.close()
            if self.tb:
                self.tb.close()
        if stop.signal is not None:
            if self.step > self.checkpointed_step:
                with self.clock.paused():
                    self._checkpoint()
            saved = f"checkpoint in {self.dir / 'checkpoints'}" if self.checkpointed_step else "no checkpoint yet"
            print(f"dexsac: stopped at step {self.step}, {saved}", file=sys.stderr, flush=True)
            raise KeyboardInterrupt

    # ---- the schedule

    def _end_step(self, step: int) -> None:
        previous, self.step = self.step, step
        self.pbar.update(step - previous)
        cfg = self.cfg

        def due(every: int) -> bool:
            return every > 0 and step // every > previous // every

        final = step >= cfg.steps
        video = due(cfg.video_every)
        if due(cfg.eval_every) or final:
            with self.clock.paused():
                self._evaluate(video)
            final = final or self.stopped
        elif video:
            with self.clock.paused(), VideoWriter(self._video_path(), video_fps(self.eval_env)) as writer:
                evaluate(self.agent, self.eval_env, 1, cfg.seed, video=writer)
        if due(cfg.checkpoint_every) or final:
            with self.clock.paused():
                self._checkpoint()
        if due(100) or final:
            self._show_progress(previous)

    def _evaluate(self, video: bool) -> None:
        train_time, steps_per_s = self.clock.train_time(), self._steps_per_s()
        writer = VideoWriter(self._video_path(), video_fps(self.eval_env)) if video else None
        try:
            result = evaluate(self.agent, self.eval_env, self.cfg.eval_episodes, self.cfg.seed, video=writer,
                              video_episodes=1)
        finally:
            if writer:
                writer.close()
        success = self.last_success = result["success_rate"]
        self.last_return = result["mean_return"]
        self.stopped = _reached(self.cfg, success, self.last_return)
        self.evaluation = {"step": self.step, "success_rate": success, "return": result["mean_return"]}
        row = {
            "step": self.step,
            "wall_time_s": train_time,
            "wall_time_total_s": self.clock.total_time(),
            "robot_time_s": self.step * self.dt,
            "eval_return": result["mean_return"],
            "eval_success_rate": success,
            "eval_final_angle_error": result["median_final_angle_error"],
            "eval_safety_pos_violations": result["mean_safety_pos_violations"],
            "eval_safety_vel_violations": result["mean_safety_vel_violations"],
            "train_episodes": self.train_episodes,
            "train_return": float(np.mean(self.recent_returns)) if self.recent_returns else None,
            "steps_per_s": steps_per_s,
        }
        row.update({key: total / count for key, (total, count) in self.losses.items() if count})
        self.metrics.append(row)
        if self.tb:
            for key, value in row.items():
                if key != "step" and isinstance(value, (int, float)):
                    self.tb.add_scalar(f"metrics/{key}", value, self.step)
            self.tb.flush()
        self.losses.clear()
        self.last_eval = [self.step, train_time]
        self.pbar.write(f"step {self.step}: eval return {result['mean_return']:.2f}"
                        + (f", success {success:.2f}" if success is not None else ""))

    def _checkpoint(self) -> None:
        trainer_state = {
            "step": self.step,
            "train_episodes": self.train_episodes,
            "recent_returns": list(self.recent_returns),
            "losses": dict(self.losses),
            "last_eval": self.last_eval,
            "last_success": self.last_success,
            "last_return": self.last_return,
            "stopped": self.stopped,
            "wall_time_total_s": self.clock.total_time(),
            "paused_s": self.clock.paused_s,
            "rng": rng_state(),
        }
        agent_state = self.agent.state_dict()
        replay = agent_state.pop("replay", None)
        evaluation = self.evaluation if self.evaluation and self.evaluation["step"] == self.step else None
        rundir.save_checkpoint(self.dir, self.step, agent_state, trainer_state, replay, evaluation,
                               self.cfg.keep_checkpoints)
        self.checkpointed_step = self.step

    # ---- the books

    def _record(self, update_metrics: dict[str, float] | None) -> None:
        for key, value in (update_metrics or {}).items():
            total = self.losses[key]
            total[0] += float(value)
            total[1] += 1

    def _episode_end(self, episode_return: float) -> None:
        self.train_episodes += 1
        self.recent_returns.append(episode_return)
        if self.tb:
            self.tb.add_scalar("train/episode_return", episode_return, self.step)

    def _steps_per_s(self) -> float:
        last_step, last_time = self.last_eval or (0, 0.0)
        elapsed = self.clock.train_time() - last_time
        return (self.step - last_step) / elapsed if elapsed > 0 else 0.0

    def _show_progress(self, previous: int) -> None:
        # Rate since the last progress update, in training time (evaluation excluded).
        now = self.clock.train_time()
        mark_step, mark_time = self._rate_mark or (previous, now)
        self._rate_mark = (self.step, now)
        postfix = {"sps": f"{(self.step - mark_step) / (now - mark_time):.0f}"} if now > mark_time else {}
        if self.recent_returns:
            postfix["ret"] = f"{np.mean(self.recent_returns):.1f}"
        if self.last_success is not None:
            postfix["success"] = f"{self.last_success:.2f}"
        self.pbar.set_postfix(postfix, refresh=False)

    def _video_path(self) -> Path:
        return self.dir / "videos" / f"{rundir.checkpoint_name(self.step)}.mp4"


class _Clock:
    """Wall-clock of a run across resumes; `paused()` blocks (evaluation, checkpoints) do not count as training."""

    def __init__(self, offset: float, paused_s: float):
        self._offset, self.paused_s, self._t0 = offset, paused_s, time.perf_counter()

    def total_time(self) -> float:
        return self._offset + time.perf_counter() - self._t0

    def train_time(self) -> float:
        return self.total_time() - self.paused_s

    @contextlib.contextmanager
    def paused(self):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.paused_s += time.perf_counter() - start


def _tensorboard(run_dir: Path, step: int):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # optional: tensorboard is not a dependency
        return None
    # purge_step drops events a killed run wrote past the checkpoint, as metrics.csv does.
    return SummaryWriter(str(run_dir / "tensorboard"), purge_step=step or None)


__all__ = ["METRIC_COLUMNS", "TrainConfig", "env_dt", "package_versions", "resume_settings", "train"]
