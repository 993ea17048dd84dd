"""Randomised valve dynamics and appearance: is the task still doable, what a reset costs, what SAC learns.

Cheap mode (the default, about a minute on 2 cores) measures:

- the scripted gait (dexsac.envs.scripted, privileged, no learning) at dynamics scales 0, 1 and 2
  on the Fixed and Random valves: success rate with its 95% bootstrap interval, safety counters,
  and at scale 1 success split by whether the draw lowered the hand's mount by more than 2 mm;
- the cost of a reset (and of a step) with randomisation against a nominal one, as a ratio of
  medians, the two envs reset alternately in one process so that load on the machine hits both.

    .venv/bin/python benchmarks/robustness.py
    .venv/bin/python benchmarks/robustness.py --episodes 20 --resets 2000

Learning mode (hours of CPU) trains SAC per case as a `dexsac compare` of SAC alone (3 seeds; runs
resume after an interruption), then runs the robustness grid (`dexsac eval DIR --dynamics-scale
0 1 2 ...`, held-out draws) on each run's final checkpoint and prints success per setting and the
steps and compute minutes to solve, against the nominal case:

    state-nominal    state, Random valve, nominal dynamics       grid: dynamics 0 1 2
    state-dynamics1  state, Random valve, dynamics scale 1       grid: dynamics 0 1 2
    pixels-nominal   pixels, Random valve, nominal appearance    grid: appearance 0 1
    pixels-appear1   pixels, Random valve, appearance scale 1    grid: appearance 0 1
    pixels-appear1-colour   the same, with colour augmentation (SAC --augment-colour 0.3)

    .venv/bin/python benchmarks/robustness.py --learning --cases state-nominal state-dynamics1
    .venv/bin/python benchmarks/robustness.py --learning --cases pixels-nominal pixels-appear1 --steps 300000
    .venv/bin/python benchmarks/robustness.py --learning --from runs/robustness   # print finished cases only
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import dexsac  # noqa: E402,F401
from _common import machine_line  # noqa: E402
from dexsac.envs import make_env  # noqa: E402
from dexsac.envs.randomisation import AppearanceConfig, DynamicsConfig  # noqa: E402
from dexsac.envs.scripted import ScriptedTurner  # noqa: E402
from dexsac.robustness import mean_interval  # noqa: E402

VALVES = ("dexsac/ValveTurnFixed-v0", "dexsac/ValveTurnRandom-v0")
LOW_MOUNT = -0.002  # m: a hand lowered more than this cannot lift its fingertips over the spokes at every angle

# ---------------------------------------------------------------------------- cheap mode


def scripted_episodes(env_id: str, scale: float, episodes: int, first_seed: int = 10_000) -> list[dict]:
    """The scripted gait's episodes at one dynamics scale: success, the mount's height offset, safety counts."""
    env = make_env(env_id, dynamics=DynamicsConfig(scale=scale))
    rows = []
    for k in range(episodes):
        controller = ScriptedTurner(env)
        obs, info = env.reset(seed=first_seed + k)
        mount_z = info["dynamics"]["mount_offset"][2]
        pos = vel = 0
        for _ in range(env.unwrapped.episode_steps):
            obs, _, _, _, info = env.step(controller(obs))
            pos, vel = pos + info["safety_pos_violation"], vel + info["safety_vel_violation"]
        rows.append({"success": info["is_success"], "mount_z": mount_z, "pos": pos, "vel": vel})
    env.close()
    return rows


def rate(successes) -> str:
    if not len(successes):
        return "-"
    low, high = mean_interval(np.asarray(successes, float))
    return f"{np.mean(successes):.2f} [{low:.2f}, {high:.2f}] ({int(np.sum(successes))}/{len(successes)})"


def print_scripted(episodes: int) -> dict:
    print(f"\nscripted gait, {episodes} episodes per setting (seeds 10000..), success rate [95% bootstrap CI]:")
    results = {}
    for env_id in VALVES:
        for scale in (0.0, 1.0, 2.0):
            rows = scripted_episodes(env_id, scale, episodes)
            success = [r["success"] for r in rows]
            results[env_id, scale] = rows
            print(f"  {env_id} dynamics scale {scale:g}: success {rate(success)}; per episode "
                  f"{np.mean([r['pos'] for r in rows]):.0f} joint-steps near a limit, "
                  f"{np.mean([r['vel'] for r in rows]):.0f} over 1 rad/s")
            if scale > 0:
                low = [r["success"] for r in rows if r["mount_z"] < LOW_MOUNT]
                high = [r["success"] for r in rows if r["mount_z"] >= LOW_MOUNT]
                print(f"      mount lowered > 2 mm: {rate(low)};  otherwise: {rate(high)}")
    return results


def timed(fn, n: int) -> float:
    start = time.perf_counter()
    for i in range(n):
        fn(i)
    return (time.perf_counter() - start) / n


def cost_ratio(nominal, randomised, calls: int, per_block: int = 20) -> tuple[float, float, float]:
    """(median nominal s, median randomised s, their ratio) of `fn(i)` calls, alternating blocks of `per_block`."""
    times: dict[str, list[float]] = {"nominal": [], "randomised": []}
    for block in range(max(2, calls // per_block)):
        order = (("nominal", nominal), ("randomised", randomised))
        for name, fn in order if block % 2 == 0 else order[::-1]:
            times[name].append(timed(fn, per_block))
    a, b = np.median(times["nominal"]), np.median(times["randomised"])
    return float(a), float(b), float(b / a)


def print_costs(resets: int) -> None:
    print(f"\nreset and step cost, randomised against nominal (one process, alternating blocks of 20 calls, "
          f"median over {max(2, resets // 20)} blocks):")
    for obs in ("state", "pixels"):
        extra = {"appearance": AppearanceConfig()} if obs == "pixels" else {}
        nominal = make_env("dexsac/ValveTurnRandom-v0", obs)
        randomised = make_env("dexsac/ValveTurnRandom-v0", obs, dynamics=DynamicsConfig(), **extra)
        calls = resets if obs == "state" else max(40, resets // 10)
        for env in (nominal, randomised):  # first renders and allocations out of the way
            for i in range(5):
                env.reset(seed=i)
        a, b, ratio = cost_ratio(lambda i: nominal.reset(seed=i), lambda i: randomised.reset(seed=i), calls)
        what = "dynamics 1" + (" + appearance 1" if extra else "")
        print(f"  {obs:6s} reset: nominal {a * 1e6:7.0f} us, {what} {b * 1e6:7.0f} us: ratio {ratio:.2f} (goal <= 2)")
        action = np.zeros(9, np.float32)
        a, b, ratio = cost_ratio(lambda i: nominal.step(action), lambda i: randomised.step(action), calls)
        print(f"  {obs:6s} step:  nominal {a * 1e6:7.0f} us, {what} {b * 1e6:7.0f} us: ratio {ratio:.2f}")
        nominal.close()
        randomised.close()


# ---------------------------------------------------------------------------- learning mode

CASES = {
    "state-nominal": {"obs": "state", "train": {}, "grid": {"dynamics_scales": (0.0, 1.0, 2.0)}},
    "state-dynamics1": {"obs": "state", "train": {"dynamics_scale": 1.0}, "grid": {"dynamics_scales": (0.0, 1.0, 2.0)}},
    "pixels-nominal": {"obs": "pixels", "train": {},
                       "grid": {"dynamics_scales": (0.0,), "appearance_scales": (0.0, 1.0)}},
    "pixels-appear1": {"obs": "pixels", "train": {"appearance_scale": 1.0},
                       "grid": {"dynamics_scales": (0.0,), "appearance_scales": (0.0, 1.0)}},
    "pixels-appear1-colour": {"obs": "pixels", "train": {"appearance_scale": 1.0}, "sac": {"augment_colour": 0.3},
                              "grid": {"dynamics_scales": (0.0,), "appearance_scales": (0.0, 1.0)}},
}


def run_case(name: str, args) -> Path:
    """Train the case's seeds (a SAC-only compare; resumes) and write each run's robustness report."""
    from dexsac.agents.sac import SACConfig
    from dexsac.compare.runner import CompareConfig, run_compare
    from dexsac.config import TrainConfig
    from dexsac.robustness import evaluate_robustness

    case = CASES[name]
    steps = args.steps or (150_000 if case["obs"] == "state" else 300_000)
    shared = TrainConfig(env=args.env, obs=case["obs"], steps=steps, eval_every=args.eval_every,
                         eval_episodes=args.eval_episodes, **case["train"])
    cfg = CompareConfig(algos=("sac",), seeds=args.seeds, train=shared, stop_when_solved=args.stop_when_solved,
                        workers=args.workers, out=str(Path(args.out) / name))
    out = run_compare(cfg, {"sac": SACConfig(**case.get("sac", {}))})
    for seed in range(args.seeds):
        run = out / "runs" / f"sac-seed{seed}"
        if not (run / "robustness.json").exists():
            evaluate_robustness(run, episodes=args.grid_episodes, **case["grid"])
    return out


def print_case(name: str, out: Path) -> dict:
    """Per seed: steps / robot hours / compute minutes to solve (training's evaluations), success per grid setting."""
    from dexsac.compare.report import load_results

    results = load_results(out)
    print(f"\n{name} ({results['settings']['env']}, {results['settings']['obs']}, "
          f"{results['settings']['steps']} steps budget):")
    summary = {"case": name, "runs": []}
    for run in results["runs"]:
        report = json.loads((out / run["run_dir"] / "robustness.json").read_text())
        cells = {f"d{s['dynamics_scale']:g}/a{s['appearance_scale']:g}": s for s in report["settings"]}
        solved = (f"solved at {run['steps_to_solve']} steps, {run['wall_minutes_to_solve']:.1f} compute min"
                  if run["solved"] else f"not solved within {run['final_step']} steps")
        grid = ", ".join(f"{key} {s['success_rate']:.2f} [{s['success_rate_ci95'][0]:.2f}, "
                         f"{s['success_rate_ci95'][1]:.2f}]" for key, s in cells.items())
        print(f"  seed {run['seed']}: {solved}; held-out success ({report['episodes']} episodes, step "
              f"{report['step']}): {grid}")
        summary["runs"].append({"seed": run["seed"], "solved": run["solved"], "steps_to_solve": run["steps_to_solve"],
                                "wall_minutes_to_solve": run["wall_minutes_to_solve"],
                                "success": {key: s["success_rate"] for key, s in cells.items()}})
    for key in summary["runs"][0]["success"] if summary["runs"] else ():
        rates = [r["success"][key] for r in summary["runs"]]
        print(f"  {key}: median success over seeds {np.median(rates):.2f} ({', '.join(f'{r:.2f}' for r in rates)})")
    return summary


PAIRS = (("state-dynamics1", "state-nominal"), ("pixels-appear1", "pixels-nominal"),
         ("pixels-appear1-colour", "pixels-nominal"))  # randomised, nominal


def print_against_nominal(summaries: list[dict]) -> None:
    """Median steps and compute minutes to solve of each randomised case beside its nominal one."""
    by_name = {s["case"]: s for s in summaries}

    def median(case: dict, key: str) -> str:
        values = [r[key] for r in case["runs"] if r["solved"]]
        solved = f"{len(values)}/{len(case['runs'])} solved"
        return f"{solved}, median {np.median(values):.4g}" if values else solved

    for randomised, nominal in PAIRS:
        if randomised in by_name and nominal in by_name:
            for key, what in (("steps_to_solve", "steps"), ("wall_minutes_to_solve", "compute minutes")):
                print(f"  {what} to solve: {randomised} {median(by_name[randomised], key)}; "
                      f"{nominal} {median(by_name[nominal], key)}")


def learning(args) -> None:
    summaries = []
    for name in args.cases:
        out = Path(args.out) / name
        if args.existing is None:
            out = run_case(name, args)
        elif not (out / "results.json").exists():
            print(f"\n{name}: no finished compare in {out}")
            continue
        summaries.append(print_case(name, out))
    print("\nagainst nominal training:")
    print_against_nominal(summaries)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "summary.json").write_text(json.dumps(summaries, indent=2) + "\n")
    print(f"\nwritten: {Path(args.out) / 'summary.json'}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=40, help="scripted episodes per setting")
    parser.add_argument("--resets", type=int, default=2000, help="state resets (and steps) timed per env")
    parser.add_argument("--learning", action="store_true", help="train SAC per case and run the robustness grid")
    parser.add_argument("--cases", nargs="+", choices=list(CASES), default=list(CASES))
    parser.add_argument("--env", default="dexsac/ValveTurnRandom-v0", help="the valve every case trains on")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=None, help="budget (default: 150k state, 300k pixels)")
    parser.add_argument("--eval-every", type=int, default=2500)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--stop-when-solved", action="store_true",
                        help="end each run at success >= 0.8 (saves compute; the grid then sees a just-solved policy)")
    parser.add_argument("--grid-episodes", type=int, default=50, help="held-out episodes per grid setting")
    parser.add_argument("--workers", type=int, default=None, help="runs at once (default: one per core)")
    parser.add_argument("--out", default="runs/robustness", help="one compare directory per case under this")
    parser.add_argument("--from", dest="existing", default=None, help="with --learning: only print finished cases")
    args = parser.parse_args()
    if args.existing is not None:
        args.out = args.existing
    warnings.filterwarnings("ignore", module="gymnasium")
    print(machine_line())
    if args.learning:
        learning(args)
        return
    print_scripted(args.episodes)
    print_costs(args.resets)


if __name__ == "__main__":
    main()
