"""Peers on dexsac's valve from state: sb3-contrib's CrossQ and Stable-Baselines3's SAC, beside dexsac's runs.

Each peer x seed trains on `make_env("dexsac/ValveTurnFixed-v0")` with one torch thread and
dexsac's evaluation schedule: the deterministic policy over 10 episodes (the same episode
seeds as dexsac's run of that seed, through dexsac's own `evaluate`) every 2,500 steps,
stopping at the first evaluation with success >= 0.8. Compute minutes are training time
only (evaluation excluded), as in dexsac's metrics.csv. The peers run with their own
defaults but for the networks, set to dexsac's 256x256 (CrossQ: sb3-contrib's defaults,
lr 1e-3, batch 256, policy delay 3, BatchRenorm, no target networks; SAC: SB3's, learning
starts 100). Both are installed for this benchmark only:

    .venv/bin/pip install -e '.[bench]'
    .venv/bin/python benchmarks/peers.py --seeds 5 --steps 100000 --dexsac runs/compare-valve-state

Each finished run is saved as JSON in --out, so an interrupted benchmark skips the runs it
has. With --dexsac, the SAC runs of that `dexsac compare` directory are printed beside.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
import dexsac  # noqa: E402,F401 - registers the valve
from _common import machine_line  # noqa: E402
from dexsac.envs import make_env  # noqa: E402
from dexsac.evaluate import evaluate  # noqa: E402

ENV = "dexsac/ValveTurnFixed-v0"
NETS = [256, 256]


class _Policy:
    """An SB3 model behind dexsac's `act` (a batch of observations in, actions out)."""

    def __init__(self, model):
        self.model = model

    def act(self, obs, deterministic: bool = False) -> np.ndarray:
        return self.model.predict(obs, deterministic=deterministic)[0]


def make_model(peer: str, env, seed: int):
    if peer == "crossq":
        from sb3_contrib import CrossQ

        return CrossQ("MlpPolicy", env, seed=seed, verbose=0, policy_kwargs={"net_arch": {"pi": NETS, "qf": NETS}})
    from stable_baselines3 import SAC

    return SAC("MlpPolicy", env, seed=seed, verbose=0, policy_kwargs={"net_arch": NETS})


def run(peer: str, seed: int, steps: int, eval_every: int, episodes: int) -> dict:
    """One peer run to its first solving evaluation (or the budget): steps and compute minutes, and its curve."""
    from stable_baselines3.common.callbacks import BaseCallback

    torch.set_num_threads(1)
    env, eval_env = make_env(ENV, "state"), make_env(ENV, "state")
    curve: list[dict] = []
    clock = {"start": 0.0, "paused": 0.0}

    class Schedule(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % eval_every:
                return True
            t = time.perf_counter()
            train_minutes = (t - clock["start"] - clock["paused"]) / 60
            result = evaluate(_Policy(self.model), eval_env, episodes, seed)
            clock["paused"] += time.perf_counter() - t
            curve.append({"step": self.num_timesteps, "success_rate": result["success_rate"],
                          "wall_minutes": train_minutes})
            print(f"  {peer} seed {seed}: step {self.num_timesteps} success {result['success_rate']:.2f}", flush=True)
            return result["success_rate"] < 0.8

    model = make_model(peer, env, seed)
    clock["start"] = time.perf_counter()
    model.learn(total_timesteps=steps, callback=Schedule())
    env.close()
    eval_env.close()
    solved = next((row for row in curve if row["success_rate"] >= 0.8), None)
    return {"peer": peer, "seed": seed, "solved": solved is not None, "steps_to_solve": solved and solved["step"],
            "wall_minutes_to_solve": solved and solved["wall_minutes"], "curve": curve}


def dexsac_runs(compare_dir: str | None) -> dict[int, dict]:
    if not compare_dir:
        return {}
    results = json.loads((Path(compare_dir) / "results.json").read_text())
    return {r["seed"]: r for r in results["runs"] if r["algo"] == "sac"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--peers", nargs="+", choices=["crossq", "sac"], default=["crossq", "sac"])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--eval-every", type=int, default=2_500)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--out", default="runs/peers")
    parser.add_argument("--dexsac", default=None, help="a dexsac compare directory whose SAC runs to print beside")
    parser.add_argument("--train-seeds", type=int, nargs="+", default=None,
                        help="train only these seeds (default: all); two processes on disjoint seeds share one --out")
    args = parser.parse_args()
    print(machine_line())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    for peer in args.peers:
        for seed in range(args.seeds):
            path = out / f"{peer}-seed{seed}.json"
            if not path.exists() and (args.train_seeds is None or seed in args.train_seeds):
                path.write_text(json.dumps(run(peer, seed, args.steps, args.eval_every, args.eval_episodes)) + "\n")
            results[peer, seed] = json.loads(path.read_text()) if path.exists() else None
    ours = dexsac_runs(args.dexsac)

    def cell(r: dict | None) -> str:
        if r is None:
            return "-"
        if not r["solved"]:
            return f"not solved in {args.steps:,}"
        return f"{r['steps_to_solve']:,} steps, {r['wall_minutes_to_solve']:.1f} min"

    print(f"\n{ENV} from state: steps and compute minutes to success >= 0.8 (10 episodes every {args.eval_every:,})")
    print("| seed | " + " | ".join(["dexsac SAC", *args.peers]) + " |")
    print("|---|" + "---|" * (1 + len(args.peers)))
    for seed in range(args.seeds):
        theirs = [cell(results[peer, seed]) for peer in args.peers]
        mine = ours.get(seed)
        mine_cell = cell(mine and {"solved": mine["solved"], "steps_to_solve": mine["steps_to_solve"],
                                   "wall_minutes_to_solve": mine["wall_minutes_to_solve"]})
        print(f"| {seed} | {mine_cell} | " + " | ".join(theirs) + " |")


if __name__ == "__main__":
    main()
