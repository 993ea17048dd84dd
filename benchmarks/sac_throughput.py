"""SAC gradient updates per second on this machine, from state and from pixels (each encoder preset).

Each case builds its replay buffer, fills it with random transitions, warms up,
then times `SAC.learn(buffer.sample(...))` calls: sampling is part of the figure
because it is part of every training step. Each pixel case runs in a fresh process
(as a training run has its own) beside the state case, in alternating blocks of
updates, and prints its median rate and its ratio to the state case's: the median
over blocks of its rate over the state rate in the blocks beside it. The host's
speed drifts by 15% within a minute; the ratio of neighbouring blocks hardly does.

    .venv/bin/python benchmarks/sac_throughput.py [--threads N] [--updates N] [--rounds N] [--device cpu|cuda]
        [--precisions fp32 bf16] [--cases NAME ...] [--blocks N] [--train-steps 0]

Then the whole training loop (env step, replay, one update per step) of dexsac's SAC
and of Stable-Baselines3's SAC (same 256x256 networks, batch 256) on the valve env,
interleaved, each run in a fresh process, with their ratio: SB3 is installed by `make
bench` for this only. SB3 runs with glibc's malloc as it ships (`--sb3-tuned-malloc`: with
the tuning `dexsac train` applies, `dexsac/allocator.py`).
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
from dexsac.allocator import keep_freed_memory
from dexsac.replay import ReplayBuffer

ACTIONS = spaces.Box(-1.0, 1.0, (9,), np.float32)
PROPRIO = spaces.Box(-np.inf, np.inf, (18,), np.float32)
PIXELS_32 = spaces.Dict({"pixels": spaces.Box(0, 255, (32, 32, 3), np.uint8), "proprio": PROPRIO})
STATE = "state (obs 21, act 9)"
CASES = {
    # name: (observation space, frame stack, SACConfig settings)
    STATE: (spaces.Box(-np.inf, np.inf, (21,), np.float32), 1, {}),
    "pixels compact (32x32x3 + proprio 18)": (PIXELS_32, 1, {"encoder": "compact"}),
    "pixels compact, target critics and encoder (SAC-AE)": (PIXELS_32, 1, {"encoder": "compact", "crossq": False,
                                                             "target_encoder": True}),
    "pixels compact, 8 filters (its count until 2026-12-13)": (PIXELS_32, 1, {"encoder": "compact", "encoder_filters": 8}),
    "pixels paper (32x32x3 + proprio 18)": (PIXELS_32, 1, {"encoder": "paper"}),
    "pixels drq (84x84x9, 3 frames)": (spaces.Dict({"pixels": spaces.Box(0, 255, (84, 84, 9), np.uint8)}), 3, {"encoder": "drq"}),
}


def filled_buffer(space: spaces.Space, frame_stack: int, size: int, rng: np.random.Generator) -> ReplayBuffer:
    buffer = ReplayBuffer(space, ACTIONS, capacity=size, frame_stack=frame_stack)
    obs = space.sample()
    for t in range(size - 1):
        next_obs = space.sample()
        buffer.add(obs, rng.uniform(-1, 1, 9), float(rng.normal()), next_obs, False, t % 200 == 199)
        obs = next_obs
    return buffer


class _Timed:
    """An agent and its replay buffer, timing `SAC.learn(buffer.sample(...))` calls."""

    def __init__(self, space, frame_stack, settings, device, batch_size, precision):
        self.rng = np.random.default_rng(0)
        self.buffer = filled_buffer(space, frame_stack, 2_000, self.rng)
        self.agent = SAC(space, ACTIONS, SACConfig(**settings, batch_size=batch_size, precision=precision), device=device)
        self.device, self.batch_size = device, batch_size

    def seconds(self, updates: int) -> float:
        start = time.perf_counter()
        for _ in range(updates):
            self.agent.learn(self.buffer.sample(self.batch_size, self.rng))
        if self.device.startswith("cuda"):
            torch.cuda.synchronize()
        return time.perf_counter() - start


def paired_updates_per_second(
    case: tuple | None, updates: int, warmup: int, device: str, batch_size: int, precision: str, blocks: int,
    state_updates: int,
) -> tuple[float, float | None, float | None]:
    """(state rate, case rate, ratio) from one process that alternates blocks of state and `case` updates.

    The ratio is the median over blocks of the case's rate over the state rate in the blocks
    beside it: the host's speed drifts by 15% within a minute, a ratio of neighbouring blocks does not.
    `case` None: state alone.
    """
    state_space, _, _ = CASES[STATE]
    runners = [_Timed(state_space, 1, {}, device, batch_size, precision)]
    if case is not None:
        runners.append(_Timed(*case, device, batch_size, precision))
    per_block = [max(state_updates // blocks, 1), max(updates // blocks, 1)]
    for runner in runners:
        runner.seconds(warmup)
    times = [[] for _ in runners]
    for block in range(blocks):
        order = list(enumerate(runners)) if block % 2 == 0 else list(enumerate(runners))[::-1]  # ABBA: no order bias
        for i, runner in order:
            times[i].append(runner.seconds(per_block[i]))
    rates = [per_block[i] * blocks / sum(t) for i, t in enumerate(times)]
    if case is None:
        return rates[0], None, None
    ratio = float(np.median([(per_block[1] / c) / (per_block[0] / s) for s, c in zip(*times)]))
    return rates[0], rates[1], ratio


def training_steps_per_second(env_id: str, learning_starts: int, steps: int, precision: str = "fp32") -> float:
    """dexsac's whole training loop (env step + replay + one update per step), learning phase only."""
    import csv
    import tempfile

    from dexsac.config import TrainConfig
    from dexsac.train import train

    with tempfile.TemporaryDirectory() as out:
        cfg = TrainConfig(
            env=env_id, steps=learning_starts + steps, eval_every=learning_starts, eval_episodes=1,
            out=f"{out}/run", progress=False, tensorboard=False, torch_threads=torch.get_num_threads(),
        )
        train(cfg, SACConfig(learning_starts=learning_starts, precision=precision))
        with open(f"{out}/run/metrics.csv") as f:
            rows = list(csv.DictReader(f))
    # Each row's steps_per_s covers the steps since the previous row; skip the random-action phase.
    previous, seconds = learning_starts, 0.0
    for row in rows:
        if int(row["step"]) > learning_starts:
            seconds += (int(row["step"]) - previous) / float(row["steps_per_s"])
            previous = int(row["step"])
    return (previous - learning_starts) / seconds


def sb3_training_steps_per_second(env_id: str, learning_starts: int, steps: int) -> float | None:
    """Stable-Baselines3's SAC on the same env, same sizes (256x256, batch 256, 1 update per step)."""
    try:
        from stable_baselines3 import SAC as SB3SAC
    except ImportError:
        return None
    from dexsac.envs import make_env

    model = SB3SAC(
        "MlpPolicy", make_env(env_id), batch_size=256, learning_starts=learning_starts, train_freq=1,
        gradient_steps=1, policy_kwargs={"net_arch": [256, 256]}, device="cpu", verbose=0, seed=0,
    )
    model.learn(total_timesteps=learning_starts)  # the random-action phase, untimed
    start = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


def _fresh_process(threads: int, tuned_malloc: bool, fn, *args):
    """fn(*args) in a new interpreter: each training run starts from a clean heap, with glibc's
    malloc as shipped, or tuned as `dexsac train` tunes it (mallopt is process-wide)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(_run_in_child, threads, tuned_malloc, fn, *args).result()


def _run_in_child(threads: int, tuned_malloc: bool, fn, *args):
    torch.set_num_threads(threads)
    if tuned_malloc:
        keep_freed_memory()
    return fn(*args)


def compare_with_sb3(
    env_id: str, learning_starts: int, steps: int, rounds: int, precisions: list[str], sb3_tuned_malloc: bool
) -> None:
    """Training steps/s of ours (per precision) and SB3's on `env_id`, interleaved rounds, medians, ratios.

    Every run gets a fresh process. Odd rounds run in the reverse order of even ones (ours, then
    SB3; SB3, then ours), so that a drift of the host's speed within a round does not favour either
    side. Ours tunes malloc (`dexsac train` does); SB3 runs with glibc's malloc as it ships, or with
    ours given `sb3_tuned_malloc`.
    """
    threads = torch.get_num_threads()
    ours: dict[str, list[float]] = {p: [] for p in precisions}
    theirs: list[float] = []
    for round_ in range(rounds):
        runs = [*precisions, "sb3"]
        for run in runs if round_ % 2 == 0 else runs[::-1]:
            if run == "sb3":
                rate = _fresh_process(
                    threads, sb3_tuned_malloc, sb3_training_steps_per_second, env_id, learning_starts, steps
                )
                if rate is None:
                    print("SB3 not installed (make bench installs it): no comparison")
                    break
                theirs.append(rate)
            else:
                ours[run].append(
                    _fresh_process(threads, True, training_steps_per_second, env_id, learning_starts, steps, run)
                )
        if len(theirs) <= round_:
            break
    for precision, rates in ours.items():
        name = f"dexsac SAC {precision} training, {env_id}"
        print(f"{name:46s} {np.median(rates):8.1f} env steps/s (median of {len(rates)})")
    if theirs:
        malloc = "tuned" if sb3_tuned_malloc else "glibc's"
        name = f"SB3 SAC training ({malloc} malloc), {env_id}"
        print(f"{name:46s} {np.median(theirs):8.1f} env steps/s (median of {len(theirs)})")
        for precision, rates in ours.items():
            # Per round, then the median: the host drifts between rounds.
            per_round = np.array(rates[: len(theirs)]) / np.array(theirs)
            print(f"ratio dexsac {precision} / SB3: {np.median(per_round):.2f}"
                  f"  (per round {' '.join(f'{r:.2f}' for r in per_round)})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--updates", type=int, default=200, help="timed updates per case and round (drq: a tenth)")
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--blocks", type=int, default=8, help="alternating blocks of state and case updates per process")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--cases", nargs="*", default=list(CASES), help="subset of case names")
    parser.add_argument("--env", default="dexsac/ValveTurnFixed-v0", help="env of the training-loop comparison")
    parser.add_argument("--train-steps", type=int, default=2000, help="timed learning steps per training run (0: none)")
    parser.add_argument("--rounds", type=int, default=2, help="interleaved rounds of the cases, and of ours vs SB3")
    parser.add_argument(
        "--sb3-tuned-malloc", action="store_true", help="give SB3's process dexsac's malloc tuning too (like for like)"
    )
    parser.add_argument("--precisions", nargs="+", default=["fp32", "bf16"], help="SACConfig.precision values")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    keep_freed_memory()  # as `dexsac train` does
    print(
        f"machine: {platform.machine()} {os.cpu_count()} cpus, torch {torch.__version__}, "
        f"threads {torch.get_num_threads()}, device {args.device}, batch {args.batch_size}"
    )
    # Each case runs in a fresh process (one case's heap, drq's is large, does not shape the next), beside
    # the state case in alternating blocks; rounds of the cases, medians over them.
    state_rates: dict[str, list[float]] = {p: [] for p in args.precisions}
    rates: dict[tuple[str, str], list[float]] = {}
    ratios: dict[tuple[str, str], list[float]] = {}
    # `--cases` with no names: no update cases (the training-loop comparison alone); state alone: None.
    paired = [name for name in args.cases if name != STATE] or ([None] if STATE in args.cases else [])
    for _ in range(args.rounds if paired else 0):
        for name in paired:
            case = CASES[name] if name else None
            slow = case is not None and case[2].get("encoder") == "drq" and args.device == "cpu"
            for precision in args.precisions:
                state_rate, rate, ratio = _fresh_process(
                    args.threads, True, paired_updates_per_second, case,
                    max(args.updates // 10, args.blocks) if slow else args.updates,
                    max(args.warmup // 10, 2) if slow else args.warmup, args.device, args.batch_size, precision,
                    args.blocks, args.updates // 10 if slow else args.updates,
                )
                state_rates[precision].append(state_rate)
                if name:
                    rates.setdefault((name, precision), []).append(rate)
                    ratios.setdefault((name, precision), []).append(ratio)
    for precision, rate in state_rates.items() if paired else ():
        print(f"{STATE + ', ' + precision:52s} {np.median(rate):8.1f} updates/s (median of {len(rate)} processes)")
    for (name, precision), rate in rates.items():
        ratio = np.median(ratios[name, precision])
        print(f"{name + ', ' + precision:52s} {np.median(rate):8.1f} updates/s (median of {len(rate)})  {ratio:.2f}x state"
              f"  (per round {' '.join(f'{r:.2f}' for r in ratios[name, precision])})")
    if args.train_steps:
        compare_with_sb3(args.env, 1000, args.train_steps, args.rounds, args.precisions, args.sb3_tuned_malloc)


if __name__ == "__main__":
    main()
