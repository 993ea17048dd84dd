"""Deterministic evaluation: the policy's mean action, fixed episode seeds, optional video.

`evaluate` serves the training loop's schedule and `dexsac eval` alike, so a
checkpoint evaluated from the command line with the run's seed and episode
count reproduces the metrics row of the step it was written at.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dexsac.video import VideoWriter, compose_frame, video_fps


def episode_seed(seed: int, episode: int) -> int:
    """Reset seed of evaluation episode `episode`: independent of how many episodes are run."""
    return int(np.random.SeedSequence([seed, episode]).generate_state(1)[0])


def evaluate(
    agent,
    env,
    episodes: int,
    seed: int,
    video: VideoWriter | None = None,
    video_episodes: int | None = None,
) -> dict:
    """Run `episodes` deterministic episodes; with `video`, record the first `video_episodes` (default all).

    Success and angle error are read from the info of each episode's last step
    (where the env reports them: `is_success`, `angle_error`), so they describe
    where the policy left the valve, not whether it passed the target on the way.
    """
    returns, lengths, successes, final_errors = [], [], [], []
    for episode in range(episodes):
        obs, info = env.reset(seed=episode_seed(seed, episode))
        record = video is not None and (video_episodes is None or episode < video_episodes)
        t, total, done = 0, 0.0, False
        if record:
            _add_frame(video, env, obs, info, t)
        while not done:
            action = agent.act(obs, deterministic=True)
            obs, reward, terminated, truncated, info = env.step(action)
            total += float(reward)
            t += 1
            done = terminated or truncated
            if record:
                _add_frame(video, env, obs, info, t)
        returns.append(total)
        lengths.append(t)
        if "is_success" in info:
            successes.append(bool(info["is_success"]))
        if "angle_error" in info:
            final_errors.append(abs(float(info["angle_error"])))
    return {
        "episodes": episodes,
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "success_rate": float(np.mean(successes)) if successes else None,
        "median_final_angle_error": float(np.median(final_errors)) if final_errors else None,
        "returns": returns,
        "lengths": lengths,
        "successes": successes or None,
        "final_angle_errors": final_errors or None,
    }


def _add_frame(video: VideoWriter, env, obs, info: dict, step: int) -> None:
    frame = env.render()
    if frame is None:
        raise ValueError("cannot record a video: the env was not made with render_mode='rgb_array'")
    video.add(compose_frame(frame, obs, info, step))


def evaluate_run(
    run_dir: str | os.PathLike,
    episodes: int | None = None,
    seed: int | None = None,
    video_path: str | os.PathLike | None = None,
    checkpoint: str | os.PathLike | None = None,
    device: str = "auto",
    torch_threads: int = 1,
) -> dict:
    """Evaluate a run's checkpoint (default: the latest) the way training did; `dexsac eval`."""
    import torch

    # train.py owns the run-directory format and imports `evaluate` from here: import it late.
    from dexsac import train as training

    cfg, algo_cfg = training.load_run_config(run_dir)
    episodes = cfg.eval_episodes if episodes is None else episodes
    if episodes <= 0:
        raise ValueError(f"--episodes must be positive, got {episodes}")
    torch.set_num_threads(torch_threads)
    device = training.resolve_device(device)
    ckpt_path = Path(checkpoint) if checkpoint is not None else training.latest_checkpoint(run_dir)
    ckpt = training.load_checkpoint(ckpt_path, device, with_replay=False)
    env = training.make_run_envs(cfg, render=video_path is not None)
    try:
        agent = training.ALGORITHMS[cfg.algo].make_agent(env.observation_space, env.action_space, algo_cfg, device)
        try:
            agent.load_state_dict(ckpt["agent"])
        except Exception as exc:  # noqa: BLE001 - shape or key mismatches come in many types
            raise training.DexsacError(f"checkpoint {ckpt['path']} does not fit this run's agent: {exc}") from None
        eval_seed = training.eval_seed(cfg.seed if seed is None else seed)
        if video_path is None:
            result = evaluate(agent, env, episodes, eval_seed)
        else:
            with VideoWriter(video_path, video_fps(env)) as video:
                result = evaluate(agent, env, episodes, eval_seed, video=video)
            result["video"] = str(video_path)
    finally:
        env.close()
    return {
        "run": str(run_dir),
        "checkpoint": str(ckpt["path"]),
        "step": ckpt["trainer"]["step"],
        "env": cfg.env,
        "obs": cfg.obs,
        "algo": cfg.algo,
        "seed": cfg.seed if seed is None else seed,
        **result,
    }
