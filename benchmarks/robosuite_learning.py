"""SAC and PPO on robosuite tasks from state: the time to success >= 0.8, 3 seeds each, through `dexsac compare`.

Cases (state observations; robosuite frames cost about 16 ms each on a software renderer, so pixels
are a GPU job):
    lift   robosuite:Lift:Panda          OSC_POSE, horizon 500, dense reward (robosuite's benchmark settings)
    valve  robosuite:ValveTurn:PandaDexRH  fixed start, horizon 200, dense reward (ScriptedPush solves it)

Each case is one compare directory (runs/robosuite-<case>): interrupted runs resume on a rerun of
the same command, and `--steps N --extend` continues the runs that have not solved. For Lift the
report sets dexsac's SAC evaluation return beside robosuite's published SAC benchmark (robosuite.ai,
v1.0 "Benchmarking": rlkit SAC, Panda, OSC_POSE, horizon 500, rewards normalised to at most 1 a step,
so both returns are out of 500) at the same env steps.

    .venv-robosuite/bin/python benchmarks/robosuite_learning.py --case lift                # 3 seeds x SAC, PPO
    .venv-robosuite/bin/python benchmarks/robosuite_learning.py --case valve
    .venv-robosuite/bin/python benchmarks/robosuite_learning.py --case lift --steps 1000000 --extend
    .venv-robosuite/bin/python benchmarks/robosuite_learning.py --case lift --smoke        # the pipeline, minutes
    .venv-robosuite/bin/python benchmarks/robosuite_learning.py --case lift --throughput    # steps/s -> the budget
    .venv-robosuite/bin/python benchmarks/robosuite_learning.py --from runs/robosuite-lift  # print it, even mid-run
    .venv-robosuite/bin/python benchmarks/robosuite_learning.py --from runs/robosuite-lift \
        --write benchmarks/results/robosuite-lift                                           # its files, for the repo
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import dexsac  # noqa: E402,F401 - chooses the GL backend before mujoco is imported
from _common import machine_line  # noqa: E402
from dexsac.agents.ppo import PPOConfig  # noqa: E402
from dexsac.agents.sac import SACConfig  # noqa: E402
from dexsac.compare.report import load_results, results_so_far  # noqa: E402
from dexsac.compare.runner import CompareConfig, run_compare  # noqa: E402
from dexsac.config import TrainConfig  # noqa: E402
from dexsac.rundir import read_metrics  # noqa: E402

CASES = {
    # env id, env options, steps, evaluation every, checkpoint every (a Lift SAC checkpoint holds its replay buffer)
    "lift": ("robosuite:Lift:Panda", {}, 300_000, 10_000, 50_000),
    "valve": ("robosuite:ValveTurn:PandaDexRH", {}, 300_000, 5_000, 25_000),
}
EVAL_EPISODES = 10
THRESHOLD = 0.8

# robosuite's v1.0 SAC benchmark on Lift (Panda, OSC_POSE), from the 5 seeds' runs it released: the
# evaluation return (5 deterministic episodes of 500 steps) averaged over evaluations within 25k
# steps either side of each step, then median (min, max) over the seeds. rlkit SAC: 1000 updates
# per 2500 env steps, batch 128, (256, 256) networks.
ROBOSUITE_SAC_LIFT = {
    50_000: (117, 81, 129), 100_000: (191, 171, 211), 150_000: (212, 182, 226), 200_000: (229, 175, 238),
    250_000: (225, 164, 238), 300_000: (223, 178, 289), 400_000: (244, 207, 293), 500_000: (283, 219, 370),
    750_000: (405, 346, 425), 1_000_000: (418, 370, 439), 2_000_000: (418, 395, 449),
}


def shared_settings(case: str, steps: int | None, smoke: bool) -> TrainConfig:
    env, options, default_steps, eval_every, checkpoint_every = CASES[case]
    if smoke:  # every stage of the pipeline once, in minutes: short episodes, one evaluation episode
        return TrainConfig(env=env, obs="state", env_kwargs={**options, "horizon": 50}, steps=steps or 600,
                           eval_every=300, eval_episodes=1, torch_threads=1, tensorboard=False)
    return TrainConfig(env=env, obs="state", env_kwargs=dict(options), steps=steps or default_steps,
                       eval_every=eval_every, checkpoint_every=checkpoint_every, eval_episodes=EVAL_EPISODES,
                       torch_threads=1, tensorboard=False)


def algo_settings(smoke: bool) -> dict:
    if smoke:
        return {"sac": SACConfig(learning_starts=100, batch_size=64),
                "ppo": PPOConfig(num_steps=128, num_minibatches=4)}
    return {"sac": SACConfig(), "ppo": PPOConfig()}


# ---------------------------------------------------------------------------- the report


def _at(curve: list[dict], step: int, key: str = "eval_return"):
    """The value at the last evaluation at or before `step` (None before the first, or past the run's end)."""
    rows = [row for row in curve if row["step"] <= step]
    if not rows or curve[-1]["step"] < step:
        return None
    return rows[-1][key]


def print_figures(results: dict) -> None:
    s = results["settings"]
    print(f"{s['env']} from {s['obs']}: success >= {s['threshold']} over {s['eval_episodes']} episodes, "
          f"evaluated every {s['eval_every']} steps, budget {s['steps']} steps; env options {s['env_kwargs']}")
    if not results.get("complete", True):
        print(f"in progress: {len(results['runs'])} of {len(s['algos']) * s['seeds']} runs have evaluated")
    for run in results["runs"]:
        if run.get("running"):
            text = (f"running: at {run['final_step']} steps, success {run['final_success_rate']}, "
                    f"return {run['final_return']:.1f}, {run['final_wall_minutes']:.1f} min compute")
        elif run["solved"]:
            text = (f"solved at {run['steps_to_solve']} steps = {run['robot_hours_to_solve']:.2f} robot hours, "
                    f"{run['wall_minutes_to_solve']:.1f} min compute")
        else:
            text = (f"not solved within {run['final_step']} steps (final success {run['final_success_rate']}, "
                    f"return {run['final_return']:.1f}, {run['final_wall_minutes']:.1f} min compute)")
        print(f"  {run['algo']} seed {run['seed']}: {text}")
    options = s["env_kwargs"]
    if s["env"].startswith("robosuite:Lift") and options.get("horizon", 500) == 500 \
            and options.get("controller", "OSC_POSE") == "OSC_POSE":  # robosuite's benchmark settings
        print_robosuite_reference(results)


def print_robosuite_reference(results: dict) -> None:
    """dexsac SAC's evaluation return beside robosuite's published SAC at the same env steps (returns out of 500)."""
    print("evaluation return at the same env steps: dexsac SAC per seed | robosuite SAC v1.0 median (min - max)")
    runs = [run for run in results["runs"] if run["algo"] == "sac"]
    for step, (median, low, high) in ROBOSUITE_SAC_LIFT.items():
        ours = [_at(run["curve"], step) for run in runs]
        if all(value is None for value in ours):
            continue
        cells = ", ".join("-" if value is None else f"{value:.0f}" for value in ours)
        print(f"  {step:>9,} steps: {cells:24s} | {median} ({low} - {high})")
    print("  ('-': the run had stopped on solving, or had not evaluated yet)")


def write_lift_returns(results: dict, path: Path) -> None:
    """returns.png: each SAC seed's evaluation return against env steps, over robosuite's published SAC band."""
    from dexsac.compare.report import save_png

    def draw(axes):
        steps = sorted(ROBOSUITE_SAC_LIFT)
        median, low, high = zip(*(ROBOSUITE_SAC_LIFT[step] for step in steps))
        thousands = [step / 1000 for step in steps]
        for ax, key, label in zip(axes, ("eval_return", "eval_success_rate"), ("return (of 500)", "success rate")):
            for run in (r for r in results["runs"] if r["algo"] == "sac"):
                curve = run["curve"]
                ax.plot([row["step"] / 1000 for row in curve], [row[key] for row in curve], marker=".",
                        label=f"dexsac SAC seed {run['seed']}")
            ax.set_xlabel("env steps (thousands)")
            ax.set_ylabel(f"evaluation {label}")
            ax.grid(alpha=0.3)
        last = max((row["step"] for r in results["runs"] for row in r["curve"]), default=steps[0]) / 1000
        shown = [k for k, x in enumerate(thousands) if x <= max(last, thousands[0]) * 1.2]
        axes[0].plot([thousands[k] for k in shown], [median[k] for k in shown], color="black",
                     label="robosuite v1.0 SAC, median of 5")
        axes[0].fill_between([thousands[k] for k in shown], [low[k] for k in shown], [high[k] for k in shown],
                             color="grey", alpha=0.3, label="robosuite, min - max")
        axes[1].axhline(THRESHOLD, color="grey", linestyle="--", linewidth=1, label="threshold")
        axes[0].set_title("robosuite:Lift:Panda (state, OSC_POSE, horizon 500)")
        for ax in axes:
            ax.legend(fontsize=8)

    save_png(path, draw)


def write_report(results: dict, directory: Path) -> None:
    """The compare's report files (report.write_report), and returns.png for Lift, into `directory`."""
    from dexsac.compare import report

    report.write_report(results, directory)
    if results["settings"]["env"].startswith("robosuite:Lift"):
        write_lift_returns(results, directory / "returns.png")
    print(f"wrote {', '.join(sorted(p.name for p in directory.iterdir()))} in {directory}")


# ---------------------------------------------------------------------------- throughput -> budget


def measure_throughput(case: str, algo: str, seconds: float) -> dict:
    """Training steps/s of `algo` on the case's env, after SAC's random warm-up; evaluation cost per episode.

    A short ordinary run: evaluations at every `block` steps bound the timed stretch, so SAC's warm-up
    (random actions, no updates) stays out of the rate and PPO's rate includes its updates.
    """
    env, options, *_ = CASES[case]
    sac, ppo = SACConfig(), PPOConfig()
    block = sac.learning_starts if algo == "sac" else ppo.num_steps
    probe_steps = max(1, int(seconds * (40 if algo == "sac" else 120)) // block) * block  # a guess of the rate
    cfg = TrainConfig(env=env, obs="state", env_kwargs=dict(options), algo=algo, steps=block + probe_steps,
                      eval_every=block, eval_episodes=1, torch_threads=1, tensorboard=False, progress=False,
                      out=os.path.join(tempfile.mkdtemp(prefix="dexsac-throughput-"), "run"))
    from dexsac.train import train

    train(cfg, sac if algo == "sac" else ppo)
    rows = read_metrics(cfg.out)
    first, last = rows[0], rows[-1]
    train_s = float(last["wall_time_s"]) - float(first["wall_time_s"])
    other_s = (float(last["wall_time_total_s"]) - float(last["wall_time_s"])) / len(rows)  # eval + checkpoint each
    return {"algo": algo, "steps_per_s": (int(last["step"]) - int(first["step"])) / train_s,
            "eval_episode_s": other_s, "timed_steps": int(last["step"]) - int(first["step"])}


def print_budget(case: str, rates: list[dict], steps: int | None) -> None:
    cfg = shared_settings(case, steps, smoke=False)
    evaluations = cfg.steps // cfg.eval_every
    print(f"extrapolated, per seed, to {cfg.steps:,} steps with {evaluations} evaluations of {cfg.eval_episodes} "
          "episodes (a run that solves stops earlier):")
    total = 0.0
    for r in rates:
        hours = (cfg.steps / r["steps_per_s"] + evaluations * cfg.eval_episodes * r["eval_episode_s"]) / 3600
        total += 3 * hours
        print(f"  {r['algo']}: {r['steps_per_s']:.1f} steps/s over {r['timed_steps']} steps, "
              f"{r['eval_episode_s']:.1f} s per evaluation episode -> {hours:.1f} h per seed, "
              f"{3 * hours:.1f} h for 3 seeds")
    print(f"  all 6 runs one after another: {total:.1f} core-hours (a worker per core divides the wall-clock)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", choices=list(CASES), default="lift")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=None, help="env steps per run (default: the case's)")
    parser.add_argument("--algos", nargs="+", default=["sac", "ppo"])
    parser.add_argument("--extend", action="store_true", help="continue a finished compare with a larger --steps")
    parser.add_argument("--workers", type=int, default=None, help="runs at once (default: one per core)")
    parser.add_argument("--out", default=None, help="compare directory (default: runs/robosuite-<case>[-smoke])")
    parser.add_argument("--smoke", action="store_true", help="a few hundred steps, 1 seed: checks the pipeline")
    parser.add_argument("--throughput", action="store_true", help="measure steps/s and extrapolate the budget")
    parser.add_argument("--seconds", type=float, default=60.0, help="--throughput: about this long per algorithm")
    parser.add_argument("--from", dest="existing", default=None,
                        help="only print the results of this compare, finished or in progress")
    parser.add_argument("--write", default=None, help="with --from: write its results, curves (and summary) here")
    args = parser.parse_args()
    if args.write and not args.existing:
        parser.error("--write needs --from DIR (the compare to report)")
    print(machine_line())
    if args.existing:
        results = results_so_far(args.existing)
        print_figures(results)
        if args.write:
            write_report(results, Path(args.write))
        return
    if args.throughput:
        started = time.perf_counter()
        rates = [measure_throughput(args.case, algo, args.seconds) for algo in args.algos]
        print(f"measured in {time.perf_counter() - started:.0f} s")
        print_budget(args.case, rates, args.steps)
        return
    train = shared_settings(args.case, args.steps, args.smoke)
    cfg = CompareConfig(
        algos=tuple(args.algos), seeds=1 if args.smoke else args.seeds, train=train, threshold=THRESHOLD,
        stop_when_solved=True, extend=args.extend, workers=args.workers,
        out=args.out or f"runs/robosuite-{args.case}" + ("-smoke" if args.smoke else ""),
    )
    algos = {name: config for name, config in algo_settings(args.smoke).items() if name in cfg.algos}
    print_figures(load_results(run_compare(cfg, algos)))


if __name__ == "__main__":
    try:
        main()
    except KeyboardInterrupt:  # the runs in progress checkpointed where they were (dexsac.train.StopSignals)
        sys.exit("robosuite_learning: stopped; rerun the same command to resume")
