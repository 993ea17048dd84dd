"""Pixel SAC on the DeepMind Control Suite at 100k environment steps (PlaNet's six tasks), beside DrQ and CURL.

Each task is a `dexsac compare` of SAC alone in OUT/<domain>-<task>/ (its compare.json pins the settings),
from 84x84 pixels with 3 frames stacked and PlaNet's action repeat, 100k env steps (frames) per run,
10 evaluation episodes every --eval-every frames and at 100k. The runs of every task go through one pool
of at most two workers (one torch thread each), longest first; a rerun with the same flags continues:
finished runs are reused, the others resume from their newest checkpoint. Then the table: the mean and
standard deviation over seeds of the evaluation return at 100k, the compute each run took, and the
published 100k scores (PUBLISHED) beside them, and a panel of curves per task; written to OUT/ (table.md,
results.json, curves.png) and, for the full benchmark (six tasks, 100k steps, 10 episodes), to
benchmarks/results/dmc100k/ too. The table also keeps the tasks that earlier commands ran in OUT with the
same settings, so tasks run one command at a time add up to one table.

    .venv/bin/python benchmarks/dmc100k.py                                   # dexsac's SAC defaults, 3 seeds
    .venv/bin/python benchmarks/dmc100k.py --encoder-filters 4 --out runs/dmc100k-f4
    .venv/bin/python benchmarks/dmc100k.py --tasks cartpole-swingup --seeds 1 --steps 4000 --eval-every 2000 \\
        --eval-episodes 2 --learning-starts 100 --out runs/dmc-smoke             # a smoke run
    .venv/bin/python benchmarks/dmc100k.py --seeds 5 --extend                # seeds 3 and 4 join the table
    .venv/bin/python benchmarks/dmc100k.py --seeds 2 --only-seeds 1          # seed 1 alone, seed 0 left as it is
    .venv/bin/python benchmarks/dmc100k.py --table-only                      # the table of the runs so far
    .venv/bin/python benchmarks/dmc100k.py --cost                            # what one run costs here, extrapolated
    .venv/bin/python benchmarks/dmc100k.py --obs state --seeds 5 --out runs/dmc100k-state  # beside "SAC state"

With 5 or more finished seeds a task's cell adds the IQM over seeds and its 95% bootstrap interval.
`--obs state` trains from the flattened observation dict (SAC's state defaults unless flags say otherwise):
the same agent without the encoder, so a gap that state shares is not the encoder's.

Every SACConfig setting is a flag of the same name as in `dexsac train` (--encoder, --encoder-filters,
--batch-size, --learning-starts, --updates-per-step, --augment-pad, ...). Note that SAC's
--learning-starts counts agent steps (transitions), not frames: 5000 of them are 10k-40k frames here.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import statistics
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import dexsac  # noqa: E402,F401 - MUJOCO_GL and the load order before anything imports mujoco
from _common import machine_line  # noqa: E402
from dexsac import rundir  # noqa: E402
from dexsac.allocator import keep_freed_memory  # noqa: E402
from dexsac.agents.sac import SACConfig  # noqa: E402
from dexsac.cli import _add_fields  # noqa: E402 - the SAC flags exactly as `dexsac train` spells them
from dexsac.compare.report import (  # noqa: E402
    count,
    hardware_changes,
    iqm,
    iqm_interval,
    read_curve,
    run_name,
    save_png,
)
from dexsac.compare.runner import (  # noqa: E402
    CompareConfig,
    check_compare_dir,
    pinned_settings,
    probe_env,
    run_compare,
    run_local,
    run_specs,
    same_experiment,
)
from dexsac.config import TrainConfig  # noqa: E402
from dexsac.envs.dmc import default_action_repeat, parse_env_id  # noqa: E402

TASKS = ("cartpole-swingup", "finger-spin", "reacher-easy", "cheetah-run", "walker-walk", "ball_in_cup-catch")
BENCHMARK_STEPS, BENCHMARK_EPISODES = 100_000, 10
IQM_SEEDS = 5  # from this many finished seeds a task also reports the IQM with a bootstrap interval
ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "dmc100k"

# Published mean and standard deviation of the evaluation return at 100k env steps (PlaNet's benchmark).
# DrQ: Kostrikov, Yarats & Fergus 2020, "Image Augmentation Is All You Need" (arXiv 2004.13649), Table 1,
#   10 seeds. CURL and SAC from state: Srinivas, Laskin & Abbeel 2020, "CURL" (arXiv 2004.04136; ICML
#   2020), Table 1 ("CURL" and "State SAC" columns); DrQ's Table 1 lists the same SAC-from-state row.
# Both tables list finger first (finger, cartpole, reacher, cheetah, walker, ball_in_cup).
PUBLISHED = {
    "DrQ": {
        "cartpole-swingup": (759, 92), "finger-spin": (901, 104), "reacher-easy": (601, 213),
        "cheetah-run": (344, 67), "walker-walk": (612, 164), "ball_in_cup-catch": (913, 53),
    },
    "CURL": {
        "cartpole-swingup": (582, 146), "finger-spin": (767, 56), "reacher-easy": (538, 233),
        "cheetah-run": (299, 48), "walker-walk": (403, 24), "ball_in_cup-catch": (769, 43),
    },
    "SAC state": {
        "cartpole-swingup": (835, 22), "finger-spin": (811, 46), "reacher-easy": (746, 25),
        "cheetah-run": (616, 18), "walker-walk": (891, 82), "ball_in_cup-catch": (746, 91),
    },
}
SOURCES = {
    "DrQ": "Kostrikov, Yarats & Fergus 2020, Image Augmentation Is All You Need, arXiv 2004.13649, Table 1",
    "CURL": "Srinivas, Laskin & Abbeel 2020, CURL, arXiv 2004.04136 (ICML 2020), Table 1",
    "SAC state": "the State SAC column of CURL's Table 1 (DrQ's Table 1 lists the same)",
}


# ---------------------------------------------------------------------------- the experiment


def task_compare(task: str, args, out: Path) -> CompareConfig:
    """One task's compare: SAC alone, every run to the budget ("solved" at DrQ's 100k return, for summary.md)."""
    train = TrainConfig(
        env=f"dmc:{task}", obs=args.obs, steps=args.steps, eval_every=args.eval_every,
        eval_episodes=args.eval_episodes, checkpoint_every=args.checkpoint_every, image_size=args.image_size,
        frame_stack=args.frame_stack, action_repeat=args.action_repeat, torch_threads=args.torch_threads,
        device=args.device,
    )
    return CompareConfig(algos=("sac",), seeds=args.seeds, out=str(out / task), workers=1, stop_when_solved=False,
                         return_threshold=float(PUBLISHED["DrQ"][task][0]), extend=args.extend, train=train)


def pixels_alone(size: int, stack: int):
    """The observation space of a dmc: pixel env: stacked images, no joint readings."""
    import numpy as np
    from gymnasium import spaces

    return spaces.Dict({"pixels": spaces.Box(0, 255, (size, size, 3 * stack), np.uint8)})


def observation_space(args):
    """The space SACConfig resolves its defaults for: pixels alone, or a state vector (any length will do)."""
    import numpy as np
    from gymnasium import spaces

    if args.obs == "state":
        return spaces.Box(-np.inf, np.inf, (1,), np.float32)
    return pixels_alone(args.image_size or 84, args.frame_stack or 3)


def action_repeat(cfg: CompareConfig) -> int:
    return cfg.train.action_repeat or default_action_repeat(parse_env_id(cfg.train.env)[0])


def run_all(compares: list[CompareConfig], sac: SACConfig, workers: int,
            only_seeds: list[int] | None = None) -> list[str]:
    """Train, resume or reuse every run of every task (of `only_seeds` alone if given), at most `workers` at once,
    longest first; failures."""
    jobs = []
    with contextlib.ExitStack() as locks:
        for cfg in compares:
            cfg.validate()
            probe_env(cfg)  # a bad setting or a missing renderer fails here, before any run
            out = Path(cfg.out)
            out.mkdir(parents=True, exist_ok=True)
            locks.enter_context(rundir.lock(out, "benchmarks/dmc100k.py"))
            check_compare_dir(out, pinned_settings(cfg, {"sac": sac}), cfg.extend)  # other settings: refused
            for (algo, seed), spec in run_specs(cfg, {"sac": sac}).items():
                if only_seeds is not None and seed not in only_seeds:
                    continue
                jobs.append((cfg.train.steps / action_repeat(cfg), f"{Path(cfg.out).name} seed {seed}", spec))
        jobs.sort(key=lambda job: -job[0])  # most agent steps (updates) first: the two workers finish together
        print(f"dmc100k: {count(len(jobs), 'run')}, {workers} at a time", file=sys.stderr, flush=True)
        failures = []

        def report(name: str, outcome: dict) -> None:
            if "error" in outcome:
                failures.append(f"{name}: {outcome['error']}")
                print(f"dmc100k: {name} FAILED: {failures[-1]}", file=sys.stderr, flush=True)
                return
            last = outcome["curve"][-1] if outcome["curve"] else {}
            print(f"dmc100k: {name} {outcome['status']}: return {last.get('eval_return')} at "
                  f"{last.get('step')} frames", file=sys.stderr, flush=True)

        run_local({name: spec for _, name, spec in jobs}, workers, compares[0].train.torch_threads, report)
    return failures


# ---------------------------------------------------------------------------- the table


def task_rows(cfg: CompareConfig) -> list[dict]:
    """Each seed's run as metrics.csv has it now: the return at its last evaluation and the compute it took."""
    rows = []
    for seed in range(cfg.seeds):
        metrics = Path(cfg.out) / "runs" / run_name("sac", seed) / "metrics.csv"
        curve = read_curve(metrics.parent) if metrics.is_file() else []
        last = curve[-1] if curve else None
        rows.append({
            "seed": seed,
            "step": last and last["step"],
            "finished": bool(last) and last["step"] >= cfg.train.steps,
            "return": last and last["eval_return"],
            "train_minutes": last and last["wall_time_s"] / 60,  # env steps and updates
            "total_minutes": last and last["wall_time_total_s"] / 60,  # evaluations and checkpoints too
            "curve": [(row["step"], row["eval_return"]) for row in curve],
        })
    return rows


def _mean_std(values: list[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    if len(values) == 1:  # one seed has no spread to report
        return values[0], None
    return statistics.fmean(values), statistics.pstdev(values)  # population std over seeds (numpy's default)


def table_compares(compares: list[CompareConfig], args, sac: SACConfig) -> list[CompareConfig]:
    """The tasks named, and the others OUT holds with the same settings (earlier commands'), in TASKS order."""
    named = {Path(cfg.out).name for cfg in compares}
    found = []
    for task in TASKS:
        pinned = Path(args.out) / task / "compare.json"
        if task in named or not pinned.is_file():
            continue
        saved = rundir.read_json(pinned)
        cfg = task_compare(task, args, Path(args.out))
        cfg = replace(cfg, seeds=saved.get("settings", {}).get("seeds", cfg.seeds))
        if same_experiment(saved, pinned_settings(cfg, {"sac": sac})):
            found.append(cfg)
    return sorted(compares + found, key=lambda cfg: TASKS.index(Path(cfg.out).name))


def build_table(compares: list[CompareConfig], sac: SACConfig, workers: int) -> dict:
    tasks = []
    for cfg in compares:
        task = Path(cfg.out).name
        rows = task_rows(cfg)
        finished = [row for row in rows if row["finished"]]
        returns = [row["return"] for row in finished]
        mean, std = _mean_std(returns)
        enough = len(returns) >= IQM_SEEDS
        pinned = Path(cfg.out) / "compare.json"
        hardware = rundir.read_json(pinned).get("hardware", []) if pinned.is_file() else []
        entry = {"task": task, "env": cfg.train.env, "action_repeat": action_repeat(cfg), "seeds": cfg.seeds,
                 "finished": len(finished), "mean": mean, "std": std,
                 "iqm": iqm(returns) if enough else None, "iqm_ci95": list(iqm_interval(returns)) if enough else None,
                 "train_minutes": _mean_std([row["train_minutes"] for row in finished])[0],
                 "total_minutes": _mean_std([row["total_minutes"] for row in finished])[0],
                 "runs": rows, "compare_dir": str(cfg.out), "hardware": hardware}
        for name, scores in PUBLISHED.items():
            entry[name] = scores[task]
        tasks.append(entry)
    train = compares[0].train
    return {
        "benchmark": f"DeepMind Control Suite, PlaNet's six tasks, {train.obs}",
        "settings": {"obs": train.obs, "steps": train.steps, "eval_every": train.eval_every,
                     "eval_episodes": train.eval_episodes, "seeds": compares[0].seeds,
                     "image_size": train.image_size, "frame_stack": train.frame_stack,
                     "action_repeat": train.action_repeat, "torch_threads": train.torch_threads, "workers": workers},
        "sac_config": asdict(sac),
        "published": {name: {"source": SOURCES[name], "scores": scores} for name, scores in PUBLISHED.items()},
        "tasks": tasks,
        "machine": machine_line(train.torch_threads),
        "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def _score(mean: float | None, std: float | None) -> str:
    if mean is None:
        return "-"
    return f"{mean:.0f}" if std is None else f"{mean:.0f} ± {std:.0f}"


def _dexsac_score(task: dict) -> str:
    """mean ± std, and from IQM_SEEDS finished seeds the IQM with its 95% bootstrap interval."""
    cell = _score(task["mean"], task["std"])
    if task.get("iqm") is not None:
        low, high = task["iqm_ci95"]
        cell += f"; IQM {task['iqm']:.0f} [{low:.0f}, {high:.0f}]"
    return cell


def table_markdown(results: dict) -> str:
    s, sac = results["settings"], results["sac_config"]
    at = f"{s['steps'] // 1000}k" if s["steps"] % 1000 == 0 else str(s["steps"])
    state = s.get("obs") == "state"  # results.json from before --obs existed are pixels
    seen = "the flattened state observation (no encoder)" if state else (
        f"{s['image_size']}x{s['image_size']} pixels, {s['frame_stack']} frames stacked, "
        f"encoder {sac['encoder']} with {sac['encoder_filters']} filters")
    shift = "" if state else f", random shift {sac['augment_pad'] if sac['augment'] else 0} px"
    lines = [
        f"# {'State' if state else 'Pixel'} SAC on the DeepMind Control Suite at {at} env steps",
        "",
        f"dexsac SAC from {seen}, batch {sac['batch_size']}, "
        f"{'CrossQ critics' if sac['crossq'] else 'target critics'}, lr {sac['lr']:g}, initial temperature "
        f"{sac['init_alpha']:g}, {sac['learning_starts']} random agent steps first, "
        f"{count(sac['updates_per_step'], 'update')} per agent step, {sac['n_step']}-step returns{shift}. "
        f"Return: {s['eval_episodes']} deterministic evaluation episodes at {s['steps']} env steps (frames), "
        f"mean ± std over seeds (population std; one seed: its return; from {IQM_SEEDS} seeds also the IQM and "
        f"its 95% bootstrap interval over seeds). Compute: minutes per run on this machine "
        f"({count(s['torch_threads'], 'torch thread')}, {count(s['workers'], 'run')} at a time), "
        "training / with evaluations.",
        "",
        "| task | action repeat | dexsac SAC | seeds | DrQ | CURL | SAC state | >= DrQ | > CURL | minutes per run |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    at_drq = above_curl = counted = 0
    for t in results["tasks"]:
        done = t["mean"] is not None and t["finished"] == t["seeds"]
        ge_drq = done and t["mean"] >= t["DrQ"][0]
        gt_curl = done and t["mean"] > t["CURL"][0]
        counted += done
        at_drq += ge_drq
        above_curl += gt_curl
        minutes = "-" if t["train_minutes"] is None else f"{t['train_minutes']:.0f} / {t['total_minutes']:.0f}"
        minutes += "*" * bool(t.get("hardware"))
        lines.append(
            f"| {t['task']} | {t['action_repeat']} | {_dexsac_score(t)} | {t['finished']}/{t['seeds']} | "
            f"{_score(*t['DrQ'])} | {_score(*t['CURL'])} | {_score(*t['SAC state'])} | "
            f"{('yes' if ge_drq else 'no') if done else '-'} | {('yes' if gt_curl else 'no') if done else '-'} | "
            f"{minutes} |")
    lines += [
        "",
        f"At or above DrQ on {at_drq} of {counted} finished tasks (goal: 4 of 6); above CURL on {above_curl} of "
        f"{counted} (goal: 6 of 6).",
    ]
    moved = [f"{t['task']} ({hardware_changes(t['hardware'])})" for t in results["tasks"] if t.get("hardware")]
    if moved:
        lines.append(f"*Resumed with another device or thread count, so these minutes mix two speeds: "
                     f"{'; '.join(moved)}.")
    if s["steps"] != BENCHMARK_STEPS:
        lines.append(f"These runs stop at {s['steps']} env steps: the published scores are at 100k.")
    lines += ["", "Published scores (mean ± std at 100k env steps):"]
    lines += [f"- {name}: {p['source']}" for name, p in results["published"].items()]
    lines += ["", results["machine"], ""]
    return "\n".join(lines)


def plot_table(results: dict, axes) -> None:
    """One panel per task: each seed's evaluation return against frames, their mean, DrQ's and CURL's 100k scores."""
    for ax, t in zip(axes, results["tasks"]):
        curves = [[(s, r) for s, r in run["curve"] if r is not None] for run in t["runs"]]
        curves = [curve for curve in curves if curve]
        for curve in curves:
            ax.plot(*zip(*curve), color="tab:blue", alpha=0.3, linewidth=1, marker=".")
        steps = sorted({step for curve in curves for step, _ in curve})
        # The mean where every seed with a curve has reached the step: fewer seeds would make it jump.
        common = [s for s in steps if all(curve[-1][0] >= s for curve in curves)]
        means = [statistics.fmean(dict(curve).get(s, math.nan) for curve in curves) for s in common]
        seeds = f"mean of {count(len(curves), 'seed')}"
        label = f"dexsac SAC ({seeds})" if curves else "dexsac SAC: no evaluation yet"
        ax.plot(common, means, color="tab:blue", linewidth=2.2, marker="o", label=label)
        for name, colour in (("DrQ", "tab:green"), ("CURL", "tab:orange")):
            ax.axhline(t[name][0], color=colour, linestyle="--", linewidth=1, label=f"{name} at 100k")
        ax.set(title=f"{t['task']} (action repeat {t['action_repeat']})", xlabel="env steps (frames)",
               ylabel="evaluation return", xlim=(0, results["settings"]["steps"]), ylim=(0, 1000))
        ax.xaxis.set_major_formatter(lambda x, _: f"{x / 1000:g}k")
        ax.grid(alpha=0.3)
        ax.legend(fontsize="x-small", loc="upper left")
    for ax in axes[len(results["tasks"]):]:
        ax.set_visible(False)


def write_table(results: dict, directories: list[Path]) -> None:
    text = table_markdown(results)
    print(text)
    columns = min(3, len(results["tasks"]))
    shape = (math.ceil(len(results["tasks"]) / columns), columns)
    for directory in directories:
        directory.mkdir(parents=True, exist_ok=True)
        rundir.write_json(directory / "results.json", results)
        rundir.write_atomic(directory / "table.md", text)
        save_png(directory / "curves.png", lambda axes: plot_table(results, axes),
                 figsize=(4.2 * shape[1], 3.4 * shape[0]), shape=shape)
        print(f"dmc100k: table written to {directory}/table.md, results.json and curves.png", file=sys.stderr)


# ---------------------------------------------------------------------------- the cost of one run


def measure_cost(args, sac: SACConfig, tasks: list[str]) -> None:
    """Time updates of each encoder preset at 84x84x9 (one process, interleaved) and each task's env step,
    then extrapolate one run's compute: agent steps x (env step + act) + updates x update + evaluations."""
    import numpy as np
    import torch
    from gymnasium import spaces

    from dexsac.agents.sac import SAC
    from dexsac.envs import make_env
    from dexsac.replay import ReplayBuffer

    torch.set_num_threads(args.torch_threads)
    size, stack = args.image_size or 84, args.frame_stack or 3
    space = pixels_alone(size, stack)
    presets = [tuple(p.split(":")) for p in args.cost_presets]
    rng = np.random.default_rng(0)

    frames = rng.integers(0, 256, (2_001, size, size, 3), dtype=np.uint8)

    def stacked(t: int) -> np.ndarray:  # frames t-k+1 .. t, oldest first
        return np.concatenate([frames[max(t - k, 0)] for k in range(stack - 1, -1, -1)], axis=-1)

    def agent_for(encoder: str, filters: str, action_dim: int):
        actions = spaces.Box(-1.0, 1.0, (action_dim,), np.float32)
        agent = SAC(space, actions, replace(sac, encoder=encoder, encoder_filters=int(filters)), seed=0,
                    total_steps=2_000, frame_stack=stack)
        buffer = ReplayBuffer(space, actions, 2_000, stack)
        for t in range(2_000):  # consecutive stacks share frames, as an episode's do
            buffer.add({"pixels": stacked(t)}, rng.uniform(-1, 1, action_dim), float(rng.normal()),
                       {"pixels": stacked(t + 1)}, False, t % 500 == 499)
        return agent, buffer

    print(machine_line())
    print(f"update cost at {size}x{size}x{3 * stack}, batch {sac.batch_size}, "
          f"{count(args.torch_threads, 'torch thread')}; "
          f"{args.cost_updates} updates per preset in {args.cost_rounds} interleaved rounds, after 5 warm-up updates")
    timed = {p: agent_for(*p, 6) for p in presets}
    for agent, buffer in timed.values():
        for _ in range(5):
            agent.learn(buffer.sample(sac.batch_size, rng))
    per_round = max(1, args.cost_updates // args.cost_rounds)
    seconds: dict[tuple, list[float]] = {p: [] for p in presets}
    cpu: dict[tuple, list[float]] = {p: [] for p in presets}  # this process's CPU time: what other load leaves out
    for r in range(args.cost_rounds):
        for p in (presets if r % 2 == 0 else presets[::-1]):  # alternate the order: drift favours no preset
            agent, buffer = timed[p]
            start, start_cpu = time.perf_counter(), time.process_time()
            for _ in range(per_round):
                agent.learn(buffer.sample(sac.batch_size, rng))
            seconds[p].append((time.perf_counter() - start) / per_round)
            cpu[p].append((time.process_time() - start_cpu) / per_round)
    update_ms = {p: 1e3 * statistics.median(s) for p, s in seconds.items()}
    for p, ms in update_ms.items():
        print(f"  {p[0]} {p[1]:>2} filters: {ms:7.1f} ms per update, {1e3 * statistics.median(cpu[p]):7.1f} ms CPU "
              f"(wall per round: {', '.join(f'{1e3 * x:.1f}' for x in seconds[p])})")
    _, buffer = next(iter(timed.values()))  # every preset's buffer holds the same frames
    start = time.perf_counter()
    for _ in range(per_round):
        buffer.sample(sac.batch_size, rng)
    print(f"  of each update, drawing the batch (gathering and stacking frames for obs and next obs): "
          f"{1e3 * (time.perf_counter() - start) / per_round:.1f} ms")
    act_ms = {}
    obs = {"pixels": stacked(0)[None]}
    for p, (agent, _) in timed.items():
        start = time.perf_counter()
        for _ in range(50):
            agent.act(obs, deterministic=True)
        act_ms[p] = 1e3 * (time.perf_counter() - start) / 50
    del timed

    print(f"\nenv step cost (pixels {size}x{size}, {stack} frames, dm_control render, MUJOCO_GL in force), "
          f"{args.cost_env_steps} random steps per task")
    env_ms = {}
    for task in tasks:
        env = make_env(f"dmc:{task}", "pixels", image_size=size, frame_stack=stack,
                       **({"action_repeat": args.action_repeat} if args.action_repeat else {}))
        try:
            env.reset(seed=0)
            start = time.perf_counter()
            for _ in range(args.cost_env_steps):
                _, _, terminated, truncated, _ = env.step(env.action_space.sample())
                if terminated or truncated:
                    env.reset()
            env_ms[task] = 1e3 * (time.perf_counter() - start) / args.cost_env_steps
            repeat = env.unwrapped.frames_per_step
        finally:
            env.close()
        print(f"  {task}: {env_ms[task]:.1f} ms per env step ({repeat} frames)")

    print(f"\none run of {args.steps} env steps, extrapolated (not measured end to end): agent steps x (env step + "
          f"act) + updates x update + {args.steps // args.eval_every} evaluations x {args.eval_episodes} episodes "
          f"x (env step + act); minutes")
    print("| task | agent steps | updates | " + " | ".join(f"{e} {f}" for e, f in presets) + " |")
    print("|---|---|---|" + "---|" * len(presets))
    totals = {p: 0.0 for p in presets}
    for task in tasks:
        repeat = args.action_repeat or default_action_repeat(task.split("-")[0])
        agent_steps = math.ceil(args.steps / repeat)
        updates = max(0, agent_steps - sac.learning_starts) * sac.updates_per_step
        eval_steps = (args.steps // args.eval_every) * args.eval_episodes * math.ceil(1000 / repeat)
        cells = []
        for p in presets:
            minutes = (agent_steps * (env_ms[task] + act_ms[p]) + updates * update_ms[p]
                       + eval_steps * (env_ms[task] + act_ms[p])) / 60e3
            totals[p] += minutes
            cells.append(f"{minutes:.0f}")
        print(f"| {task} | {agent_steps} | {updates:.0f} | " + " | ".join(cells) + " |")
    print("| all six, one seed | | | " + " | ".join(f"{totals[p]:.0f}" for p in presets) + " |")
    print(f"\n{count(args.seeds, 'seed')}, two runs at a time: about {args.seeds} x the last row / 2: "
          + ", ".join(f"{e} {f}: {totals[(e, f)] * args.seeds / 2 / 60:.1f} h" for e, f in presets))


# ---------------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__.split("\n\n", 1)[1],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--obs", choices=["pixels", "state"], default="pixels",
                        help="what SAC sees: pixels (the benchmark) or the flattened state (beside 'SAC state')")
    parser.add_argument("--tasks", nargs="+", choices=TASKS, default=list(TASKS), help="tasks (default: all six)")
    parser.add_argument("--seeds", type=int, default=3, help="seeds per task: runs use seeds 0 .. K-1")
    parser.add_argument("--steps", type=int, default=BENCHMARK_STEPS, help="env steps (frames) per run")
    parser.add_argument("--eval-every", type=int, default=20_000,
                        help="evaluate every this many frames (and at the end)")
    parser.add_argument("--eval-episodes", type=int, default=BENCHMARK_EPISODES)
    parser.add_argument("--checkpoint-every", type=int, default=10_000,
                        help="checkpoint every this many frames: an interrupted run loses at most this much")
    parser.add_argument("--image-size", type=int, default=None, help="pixels per side (default: 84)")
    parser.add_argument("--frame-stack", type=int, default=None, help="frames stacked (default: 3)")
    parser.add_argument("--action-repeat", type=int, default=None,
                        help="one for every task (default: PlaNet's per task)")
    parser.add_argument("--torch-threads", type=int, default=1)
    parser.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto")
    parser.add_argument("--workers", type=int, default=2, help="runs at once (at most two on this project's machines)")
    parser.add_argument("--out", default="runs/dmc100k", help="one compare directory per task under this")
    parser.add_argument("--only-seeds", type=int, nargs="+", default=None, metavar="SEED",
                        help="train only these of the seeds 0 .. K-1 (a later seed alone); the others are left as "
                             "they are, and the table counts the seeds that have finished")
    parser.add_argument("--extend", action="store_true",
                        help="more --seeds (or --steps) than OUT's compare.json records: keep its runs, add the new")
    parser.add_argument("--results", default=None,
                        help="also write results.json and table.md here (default: benchmarks/results/dmc100k "
                             "for the full benchmark, else nowhere but OUT)")
    parser.add_argument("--table-only", action="store_true",
                        help="train nothing: the table of the runs in OUT (every task with these settings)")
    parser.add_argument("--cost", action="store_true", help="train nothing: time updates and env steps, extrapolate")
    parser.add_argument("--cost-presets", nargs="+",
                        default=["compact:4", "compact:8", "compact:16", "compact:32", "drq:32"],
                        metavar="ENCODER:FILTERS", help="with --cost: the presets to time")
    parser.add_argument("--cost-updates", type=int, default=60, help="with --cost: updates timed per preset")
    parser.add_argument("--cost-rounds", type=int, default=3, help="with --cost: interleaved rounds")
    parser.add_argument("--cost-env-steps", type=int, default=100, help="with --cost: env steps timed per task")
    _add_fields(parser.add_argument_group("SAC settings (as `dexsac train` names them)"), SACConfig, "sac:")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    keep_freed_memory()  # as `dexsac train` and compare workers run: freed batch memory reused, not faulted in
    sac = SACConfig(**{key.split(":", 1)[1]: value for key, value in vars(args).items() if key.startswith("sac:")})
    sac = sac.resolved(observation_space(args))  # the defaults a run records
    sac.validate()
    if args.cost:
        if args.obs != "pixels":
            print("dmc100k: --cost times pixel updates; it takes no --obs state", file=sys.stderr)
            return 2
        measure_cost(args, sac, args.tasks)
        return 0
    if args.only_seeds and not all(0 <= seed < args.seeds for seed in args.only_seeds):
        print(f"dmc100k: --only-seeds takes seeds 0 .. {args.seeds - 1} of --seeds {args.seeds}", file=sys.stderr)
        return 2
    if args.workers > 2:
        print("dmc100k: --workers above 2 oversubscribes this project's 2-core machines", file=sys.stderr)
    out = Path(args.out)
    compares = [task_compare(task, args, out) for task in args.tasks]
    print(machine_line(args.torch_threads), file=sys.stderr)
    runs_per_task = len(set(args.only_seeds)) if args.only_seeds else args.seeds
    workers = max(1, min(args.workers, runs_per_task * len(compares)))
    failures = [] if args.table_only else run_all(compares, sac, workers, args.only_seeds)
    if not args.table_only and not args.only_seeds:  # the compare's report would train the seeds left out
        for cfg in compares:  # every run is finished now: the compare reuses them and writes its report
            if not any(f.startswith(f"{Path(cfg.out).name} ") for f in failures):
                run_compare(cfg, {"sac": sac})
    full = (args.obs == "pixels" and set(args.tasks) == set(TASKS) and args.steps == BENCHMARK_STEPS
            and args.eval_episodes == BENCHMARK_EPISODES)
    directories = [out]
    if args.results or full:
        directories.append(Path(args.results) if args.results else RESULTS)
    write_table(build_table(table_compares(compares, args, sac), sac, workers), directories)
    if failures:
        print(f"dmc100k: {count(len(failures), 'run')} failed; rerun the same command to retry them:\n  "
              + "\n  ".join(failures), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:  # the runs in progress checkpointed where they were (dexsac.train.StopSignals)
        sys.exit("dmc100k: stopped; rerun the same command to resume")
