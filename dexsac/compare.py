"""Time to solve: SAC against PPO over seeds, with the same budget and evaluation schedule, and the report.

`dexsac compare --out DIR` trains every (algo, seed) pair as an ordinary run
directory, DIR/runs/<algo>-seed<k>/ (made by `dexsac.train.train`, so
`dexsac eval` reads each one), then writes::

    DIR/compare.json   the settings; a rerun with other settings in DIR is refused
    DIR/results.json   settings, one row per run (time to solve or null, final figures, the curve), summary
    DIR/summary.md     the table: median (min - max) over seeds of steps / robot hours / wall-clock to solve
    DIR/curves.png     success rate (or return) against robot hours and against wall-clock, a line per seed
    DIR/.lock          held while a compare runs there: a second one in the same DIR is refused

Solved means the first evaluation at which the deterministic policy's success
rate reaches `threshold` (or, with `return_threshold`, its return reaches that).
A run that never gets there is "not solved within N steps": it stays in the
table and counts as slower than any solved seed; it is never dropped.

Runs go to local worker processes (spawned, workers x torch_threads <= cores)
or to a Ray cluster (`backend="ray"`, `pip install 'dexsac[ray]'`). A rerun
of an interrupted compare resumes: finished runs are reused, runs with a
checkpoint continue from it, the rest start.

Only the pure part (time to solve, summary, report, plots) is imported by the
notebook; torch is imported where runs are trained.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import multiprocessing
import os
import shutil
import statistics
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

from dexsac.errors import DexsacError


@dataclass
class CompareConfig:
    """Settings of one time-to-solve experiment. Every field is a `dexsac compare` flag of the same name."""

    env: str = "dexsac/ValveTurnFixed-v0"
    """Gymnasium environment id every run trains on"""
    obs: Literal["state", "pixels"] = "state"
    """what the policies observe: ground-truth state or camera pixels (+ proprioception)"""
    algos: tuple[str, ...] = ("sac", "ppo")
    """algorithms to compare (registered in dexsac.train.ALGORITHMS)"""
    seeds: int = 3
    """seeds per algorithm: runs use seeds 0 .. K-1"""
    steps: int = 100_000
    """env steps per run: the budget within which a run must solve the task"""
    out: str | None = None
    """compare directory (default: runs/compare-<env>-<obs>)"""
    eval_every: int = 5_000
    """evaluate every this many env steps (PPO: at the first rollout boundary past it)"""
    eval_episodes: int = 10
    """deterministic episodes per evaluation"""
    threshold: float = 0.8
    """solved at the first evaluation whose success rate is at least this"""
    return_threshold: float | None = None
    """solved at the first evaluation whose mean return is at least this, instead (envs without success)"""
    stop_when_solved: bool = False
    """end each run at its first evaluation at the threshold (its time to solve is known; saves compute)"""
    extend: bool = False
    """allow a larger --steps or --seeds than DIR's compare.json holds: unsolved runs continue, new seeds start"""
    workers: int | None = None
    """runs at once (default local: cores // torch_threads; ray: as many as the cluster schedules)"""
    backend: Literal["local", "ray"] = "local"
    """where runs execute: local worker processes, or a Ray cluster (pip install 'dexsac[ray]')"""
    ray_address: str | None = None
    """Ray cluster address for ray.init (default: start a local Ray)"""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """torch device of every run"""
    torch_threads: int = 1
    """torch CPU threads per run (also the CPUs each Ray task asks for)"""
    image_size: int | None = None
    """pixel observations: image side in pixels (default: the env's)"""
    frame_stack: int | None = None
    """pixel observations: frames stacked on the channel axis (default: the env's)"""

    def __post_init__(self) -> None:
        self.algos = tuple(self.algos)
        if self.out is None:
            self.out = os.path.join("runs", f"compare-{self.env.replace('/', '_')}-{self.obs}")

    def validate(self) -> None:
        """ValueError naming the first setting that cannot work."""
        from dexsac.train import ALGORITHMS

        if not self.algos:
            raise ValueError("--algos needs at least one algorithm")
        for algo in self.algos:
            if algo not in ALGORITHMS:
                raise ValueError(f"unknown algo {algo!r} in --algos; choose from {', '.join(ALGORITHMS)}")
        if len(set(self.algos)) != len(self.algos):
            raise ValueError(f"--algos names an algorithm twice: {' '.join(self.algos)}")
        for name in ("seeds", "steps", "eval_every", "eval_episodes", "torch_threads"):
            if getattr(self, name) <= 0:
                raise ValueError(f"--{name.replace('_', '-')} must be positive, got {getattr(self, name)}")
        if self.workers is not None and self.workers <= 0:
            raise ValueError(f"--workers must be positive, got {self.workers}")
        if not 0 < self.threshold <= 1:
            raise ValueError(f"--threshold is a success rate in (0, 1], got {self.threshold}")
        if self.ray_address and self.backend != "ray":
            raise ValueError("--ray-address needs --backend ray")
        if self.stop_when_solved and self.return_threshold is not None:
            raise ValueError("--stop-when-solved stops on the success rate; it cannot be used with --return-threshold")


# How runs are executed, not what they compute: these may change when an interrupted compare is rerun.
EXECUTION_SETTINGS = ("out", "workers", "backend", "ray_address", "extend")

RUN_COLUMNS = ("step", "wall_time_s", "wall_time_total_s", "robot_time_s", "eval_return", "eval_success_rate")


def run_name(algo: str, seed: int) -> str:
    return f"{algo}-seed{seed}"


# ---------------------------------------------------------------------------- time to solve (pure)


def criterion(threshold: float = 0.8, return_threshold: float | None = None) -> tuple[str, float]:
    """(metrics column, value it must reach): success rate, or return when a return threshold is given."""
    if return_threshold is not None:
        return "eval_return", float(return_threshold)
    return "eval_success_rate", float(threshold)


def time_to_solve(curve: list[dict], metric: str = "eval_success_rate", threshold: float = 0.8) -> dict | None:
    """The first evaluation row with row[metric] >= threshold, in steps, robot hours and compute minutes.

    None when no row gets there (also when the env reports no success: the value is None).
    Wall-clock is training time only (`wall_time_s`: evaluation excluded).
    """
    for row in curve:
        value = row.get(metric)
        if value is not None and value >= threshold:
            return {
                "step": int(row["step"]),
                "robot_hours": row["robot_time_s"] / 3600,
                "wall_minutes": row["wall_time_s"] / 60,
            }
    return None


def read_curve(run_dir: str | os.PathLike) -> list[dict]:
    """The evaluation rows of a run's metrics.csv, with numbers as floats (None where empty)."""
    import csv

    with open(Path(run_dir) / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    curve = []
    for row in rows:
        entry = {key: (float(row[key]) if row.get(key) not in (None, "") else None) for key in RUN_COLUMNS}
        entry["step"] = int(row["step"])
        curve.append(entry)
    return curve


def run_result(algo: str, seed: int, curve: list[dict], metric: str, threshold: float) -> dict:
    """One row of results.json: the run's time to solve (null when not solved), final figures, its curve."""
    solved = time_to_solve(curve, metric, threshold)
    last = curve[-1] if curve else {}
    return {
        "algo": algo,
        "seed": seed,
        "run_dir": f"runs/{run_name(algo, seed)}",
        "solved": solved is not None,
        "steps_to_solve": solved and solved["step"],
        "robot_hours_to_solve": solved and solved["robot_hours"],
        "wall_minutes_to_solve": solved and solved["wall_minutes"],
        "final_step": last.get("step"),
        "final_success_rate": last.get("eval_success_rate"),
        "final_return": last.get("eval_return"),
        "curve": curve,
    }


def _spread(values: list[float]) -> dict:
    """Median, min and max over seeds; an unsolved seed is +inf (slower than any solved one), shown as None."""

    def finite(x: float) -> float | None:
        return x if math.isfinite(x) else None

    if not values:
        return {"median": None, "min": None, "max": None}
    return {"median": finite(statistics.median(values)), "min": finite(min(values)), "max": finite(max(values))}


def summarize(runs: list[dict], algos: list[str] | tuple[str, ...], obs: str) -> list[dict]:
    """Per algorithm: seeds, how many solved, spread of steps / robot hours / wall minutes to solve, finals."""
    summary = []
    for algo in algos:
        rows = [r for r in runs if r["algo"] == algo]
        entry: dict[str, Any] = {"algo": algo, "obs": obs, "seeds": len(rows), "solved": sum(r["solved"] for r in rows)}
        for key in ("steps", "robot_hours", "wall_minutes"):
            values = [r[f"{key}_to_solve"] if r["solved"] else math.inf for r in rows]
            entry[key] = _spread(values)
        for key in ("final_success_rate", "final_return"):
            entry[key] = _spread([r[key] for r in rows if r[key] is not None])
        summary.append(entry)
    return summary


def speed_ratio(summary: list[dict], numerator: str = "sac", denominator: str = "ppo") -> dict | None:
    """numerator / denominator of the median robot hours and of the median wall-clock to solve.

    A ratio is None unless both medians are finite (at least half the seeds of each solved);
    `unsolved` names the algorithms whose median seed did not solve. None without both algorithms.
    """
    by_algo = {entry["algo"]: entry for entry in summary}
    if numerator not in by_algo or denominator not in by_algo:
        return None
    ratio: dict[str, Any] = {"numerator": numerator, "denominator": denominator}
    unsolved = [a for a in (numerator, denominator) if by_algo[a]["robot_hours"]["median"] is None]
    for key in ("robot_hours", "wall_minutes"):
        top, bottom = by_algo[numerator][key]["median"], by_algo[denominator][key]["median"]
        ratio[key] = top / bottom if top is not None and bottom else None
    ratio["unsolved"] = unsolved
    return ratio


def _ratio_pair(algos) -> tuple[str, str] | None:
    if "sac" in algos and "ppo" in algos:
        return "sac", "ppo"
    return (algos[0], algos[1]) if len(algos) >= 2 else None


def build_results(settings: dict, algo_configs: dict, env_info: dict, curves: dict[tuple[str, int], list]) -> dict:
    """results.json's content from the settings and each run's curve (keyed by (algo, seed))."""
    metric, threshold = criterion(settings["threshold"], settings["return_threshold"])
    runs = [run_result(algo, seed, curve, metric, threshold) for (algo, seed), curve in curves.items()]
    summary = summarize(runs, settings["algos"], settings["obs"])
    pair = _ratio_pair(settings["algos"])
    return {
        "settings": settings,
        "algo_configs": algo_configs,
        "env": env_info,
        "criterion": {"metric": metric, "threshold": threshold},
        "runs": runs,
        "summary": summary,
        "ratio": speed_ratio(summary, *pair) if pair else None,
    }


def rescore(results: dict, threshold: float | None = None, return_threshold: float | None = None) -> dict:
    """The same results judged by another threshold (the curves are kept; nothing is retrained)."""
    settings = dict(results["settings"])
    if return_threshold is not None:
        settings["return_threshold"] = return_threshold
    elif threshold is not None:
        settings["threshold"], settings["return_threshold"] = threshold, None
    curves = {(r["algo"], r["seed"]): r["curve"] for r in results["runs"]}
    rescored = build_results(settings, results["algo_configs"], results["env"], curves)
    return {**results, **rescored}


# ---------------------------------------------------------------------------- report (pure)


def _number(x: float | None, kind: str = "") -> str:
    if x is None:
        return "not solved"
    if kind == "steps":
        return str(int(x))
    return f"{x:.0f}" if abs(x) >= 1000 else f"{x:.3g}"  # returns like -1234: no 1.23e+03


def _cell(spread: dict, kind: str) -> str:
    median, low, high = (_number(spread[k], kind) for k in ("median", "min", "max"))
    if spread["median"] is None and spread["min"] is None:
        return "not solved"
    return f"{median} ({low} - {high})"


def summary_markdown(results: dict) -> str:
    """summary.md: what was compared, the table, who did not solve within budget, the SAC/PPO ratio."""
    s, env, crit = results["settings"], results["env"], results["criterion"]
    on_return = crit["metric"] == "eval_return"
    what = f"mean evaluation return >= {crit['threshold']:g}" if on_return else f"success rate >= {crit['threshold']:g}"
    budget_hours = s["steps"] * env["dt"] / 3600
    final_key = "final_return" if on_return else "final_success_rate"
    final_name = final_key.replace("_", " ")
    lines = [
        f"# Time to solve: {s['env']}, {s['obs']} observations",
        "",
        f"Solved: the first evaluation ({s['eval_episodes']} deterministic episodes every {s['eval_every']} env steps)"
        f" with {what}. Budget: {s['steps']} env steps = {budget_hours:.3g} robot hours (dt {env['dt']:g} s).",
        "Cells: median over seeds (min - max). A seed that did not solve counts as slower than every seed that did.",
        *(["Each run stopped at its first solving evaluation (--stop-when-solved)."] if s.get("stop_when_solved") else []),
        "",
        f"| algo | obs | seeds | solved | env steps | robot hours | wall-clock minutes | {final_name} |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for entry in results["summary"]:
        final = entry[final_key]
        final_text = "n/a" if final["median"] is None else _cell(final, "final")
        lines.append(
            f"| {entry['algo']} | {entry['obs']} | {entry['seeds']} | {entry['solved']}/{entry['seeds']} | "
            f"{_cell(entry['steps'], 'steps')} | {_cell(entry['robot_hours'], 'hours')} | "
            f"{_cell(entry['wall_minutes'], 'minutes')} | {final_text} |"
        )
    lines.append("")
    for entry in results["summary"]:
        missed = entry["seeds"] - entry["solved"]
        if missed:
            lines.append(f"- {entry['algo']}: {missed} of {entry['seeds']} seeds not solved within {s['steps']} steps.")
    ratio = results.get("ratio")
    if ratio:
        top, bottom = ratio["numerator"].upper(), ratio["denominator"].upper()
        if ratio["unsolved"]:
            names = " and ".join(a.upper() for a in ratio["unsolved"])
            lines.append(
                f"- {top}/{bottom} ratio: not defined: the median seed of {names} "
                f"did not solve within {s['steps']} steps."
            )
        else:
            def sooner(value: float, clock: str) -> str:
                return f"{top if value < 1 else bottom} solves in less {clock}" if value != 1 else "a tie"

            lines.append(
                f"- {top}/{bottom} ratio of median robot hours: {ratio['robot_hours']:.3g} "
                f"({sooner(ratio['robot_hours'], 'robot time')}); of median wall-clock minutes: "
                f"{ratio['wall_minutes']:.3g} ({sooner(ratio['wall_minutes'], 'wall-clock')})."
            )
    lines += [
        "",
        "Robot hours are env steps x dt: what the hardware would spend acting (resets excluded). Wall-clock is"
        " the compute spent training here (env steps and updates; evaluation excluded), so it depends on this"
        f" machine and on {s['torch_threads']} torch thread(s) per run.",
        "",
    ]
    return "\n".join(lines)


ALGO_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple")


def plot_curves(results: dict, axes) -> None:
    """Success rate (or return) against robot hours (axes[0]) and wall-clock minutes (axes[1]); a line per seed."""
    metric, threshold = results["criterion"]["metric"], results["criterion"]["threshold"]
    label = "mean evaluation return" if metric == "eval_return" else "evaluation success rate"
    for k, algo in enumerate(results["settings"]["algos"]):
        colour = ALGO_COLOURS[k % len(ALGO_COLOURS)]
        for i, run in enumerate(r for r in results["runs"] if r["algo"] == algo):
            points = [row for row in run["curve"] if row[metric] is not None]
            y = [row[metric] for row in points]
            hours = [p["robot_time_s"] / 3600 for p in points]
            minutes = [p["wall_time_s"] / 60 for p in points]
            for ax, x in zip(axes, (hours, minutes)):
                ax.plot(x, y, color=colour, alpha=0.8, marker=".", label=algo if i == 0 else None)
    for ax, xlabel in zip(axes, ("robot hours (env steps x dt)", "wall-clock minutes (training compute)")):
        ax.axhline(threshold, color="grey", linestyle="--", linewidth=1, label="threshold")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend()
    axes[0].set_title(f"{results['settings']['env']} ({results['settings']['obs']})")


def write_curves(results: dict, path: str | os.PathLike) -> None:
    """curves.png, drawn off-screen (a bare Figure: no pyplot, no display, no global backend)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    plot_curves(results, fig.subplots(1, 2))
    fig.savefig(path, dpi=110)


# ---------------------------------------------------------------------------- one run (in a worker)


def _latest_step(run_dir: Path) -> int | None:
    """The step of the checkpoint `checkpoints/latest` names, or None when there is no usable one."""
    from dexsac.train import CHECKPOINT_NAME

    pointer = run_dir / "checkpoints" / "latest"
    if not pointer.is_file():
        return None
    name = pointer.read_text().strip()
    match = CHECKPOINT_NAME.match(name)
    if not match or not (run_dir / "checkpoints" / name / "agent.pt").is_file():
        return None
    return int(match.group(1))


def run_one(train_cfg, algo_cfg) -> dict:
    """Train, resume or reuse the run `train_cfg.out`; returns its curve. Module-level: spawn and Ray pickle it.

    finished (latest checkpoint at --steps): reused as is, once its config.json matches.
    checkpointed but short of --steps:        continued with resume=True.
    anything else (no checkpoint yet):        nothing can be resumed, so it is cleared and started.
    """
    from dexsac.train import _check_resume_matches, train

    from dexsac.train import latest_checkpoint, load_checkpoint

    run_dir = Path(train_cfg.out)
    step = _latest_step(run_dir)
    if step is not None and step > train_cfg.steps:
        raise DexsacError(f"{run_dir} holds {step} steps, more than --steps {train_cfg.steps}")
    stopped = (
        step is not None
        and train_cfg.stop_at_success is not None
        and load_checkpoint(latest_checkpoint(run_dir), with_replay=False)["trainer"].get("stopped", False)
    )
    if step == train_cfg.steps or stopped:
        _check_resume_matches(run_dir, train_cfg, algo_cfg)
        status = "reused"
    else:
        if step is None and run_dir.exists():
            shutil.rmtree(run_dir)
        status = "resumed" if step is not None else "trained"
        cfg = dataclasses.replace(train_cfg, resume=step is not None)
        run_dir.mkdir(parents=True, exist_ok=True)
        # The trainer prints a line per evaluation; with several runs at once that belongs in each run's log.
        with open(run_dir / "train.log", "a") as log, contextlib.redirect_stdout(log):
            train(cfg, algo_cfg)
    return {"status": status, "curve": read_curve(run_dir)}


def _init_worker(torch_threads: int) -> None:
    # Before torch is imported in the fresh (spawned) process, so OpenMP starts with this many threads.
    os.environ["OMP_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = str(torch_threads)
    # A worker outliving a killed compare would keep writing its run while the rerun resumes it.
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), daemon=True).start()


def _exit_with_parent(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(1)


@contextlib.contextmanager
def _lock(out: Path):
    """Hold DIR/.lock while running: a second compare in the same DIR would train the same runs twice."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        yield
        return
    with open(out / ".lock", "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DexsacError(f"another dexsac compare is running in {out}; wait for it or stop it") from None
        yield


# ---------------------------------------------------------------------------- the experiment


def available_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def local_workers(cfg: CompareConfig, runs: int) -> int:
    """Workers for the local backend: workers x torch_threads <= cores, never more than the runs."""
    cpus = available_cpus()
    if cfg.workers is None:
        return max(1, min(runs, cpus // cfg.torch_threads))
    if cfg.workers * cfg.torch_threads > cpus:
        raise ValueError(
            f"--workers {cfg.workers} x --torch-threads {cfg.torch_threads} exceeds the {cpus} CPU cores here "
            "(oversubscribed runs slow each other down and skew wall-clock); lower one of them"
        )
    return min(cfg.workers, runs)


def run_specs(cfg: CompareConfig, algo_configs: dict[str, Any]) -> dict[tuple[str, int], tuple]:
    """(algo, seed) -> (TrainConfig, algorithm config) of each run: same env, obs, budget and evaluations."""
    from dexsac.train import TrainConfig

    specs = {}
    for algo in cfg.algos:
        for seed in range(cfg.seeds):
            train_cfg = TrainConfig(
                algo=algo,
                obs=cfg.obs,
                env=cfg.env,
                steps=cfg.steps,
                seed=seed,
                # Absolute: spawned and Ray workers need not share this process's working directory.
                out=str(Path(cfg.out).resolve() / "runs" / run_name(algo, seed)),
                eval_every=cfg.eval_every,
                eval_episodes=cfg.eval_episodes,
                device=cfg.device,
                image_size=cfg.image_size,
                frame_stack=cfg.frame_stack,
                torch_threads=cfg.torch_threads,
                progress=False,
                stop_at_success=cfg.threshold if cfg.stop_when_solved else None,
            )
            train_cfg.validate()
            specs[algo, seed] = (train_cfg, algo_configs[algo])
    return specs


def _jsonable(value):
    return json.loads(json.dumps(value, default=str))


def experiment_settings(cfg: CompareConfig, algo_configs: dict[str, Any]) -> dict:
    """What compare.json pins: every setting that changes what the runs compute or how they are judged."""
    settings = {k: v for k, v in asdict(cfg).items() if k not in EXECUTION_SETTINGS}
    return _jsonable({"settings": settings, "algo_configs": {a: asdict(algo_configs[a]) for a in cfg.algos}})


def _flat_settings(pinned: dict) -> dict:
    """{"steps": 400, ..., "sac.lr": 3e-4, ...}: one name per setting, for a readable list of differences."""
    flat = dict(pinned.get("settings", {}))
    for algo, config in pinned.get("algo_configs", {}).items():
        flat.update({f"{algo}.{name}": value for name, value in config.items()})
    return flat


def _with_defaults(saved: dict) -> dict:
    """compare.json's settings as today's: what an older dexsac meant where it wrote less (train._from_dict)."""
    from dexsac.train import ALGORITHMS, _from_dict

    algos = tuple(a for a in saved.get("algo_configs", {}) if a in ALGORITHMS)  # an unknown one shows as a difference
    configs = {}
    for a in algos:
        names = {f.name for f in dataclasses.fields(ALGORITHMS[a].config_cls)}
        configs[a] = _from_dict(ALGORITHMS[a].config_cls, {k: v for k, v in saved["algo_configs"][a].items() if k in names})
    read = experiment_settings(CompareConfig(env="", algos=algos), configs)
    return {
        **saved,
        "settings": read["settings"] | saved.get("settings", {}),
        # a setting this dexsac does not know stays as saved, and shows as a difference
        "algo_configs": {a: c | read["algo_configs"].get(a, {}) for a, c in saved.get("algo_configs", {}).items()},
    }


def check_compare_dir(out: Path, pinned: dict, extend: bool = False) -> None:
    """Write DIR/compare.json, or refuse when it records other settings (results would mix).

    With `extend`, a larger step budget and more seeds are the differences allowed:
    compare.json then records them (and the old values under "extended"); every run
    that has not solved continues from its checkpoint, as an interrupted run resumes,
    and the new seeds start.
    """
    path = out / "compare.json"
    if path.exists():
        try:
            saved = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise DexsacError(f"corrupt {path}: {exc}") from None
        before, now = _flat_settings(_with_defaults(saved)), _flat_settings(pinned)
        names = list(now) + [name for name in before if name not in now]
        diffs = [n for n in names if before.get(n) != now.get(n)]
        growing = bool(diffs) and all(n in ("steps", "seeds") and now[n] > before[n] for n in diffs)
        if diffs and not (extend and growing):
            changes = "; ".join(f"{n} {before.get(n)!r} -> {now.get(n)!r}" for n in diffs)
            hint = " (add --extend to continue its runs with the larger budget or seeds)" if growing else ""
            raise DexsacError(
                f"{out} holds a compare with other settings ({changes}){hint}; "
                "rerun with the settings in its compare.json to resume it, or choose another --out"
            )
        if diffs:
            history = saved.get("extended", []) + [
                {f"{edge}_{n}": value[n] for n in ("steps", "seeds") for edge, value in (("from", before), ("to", now))}
                | {"at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
            ]
            _write_text(path, json.dumps({**saved, **pinned, "extended": history}, indent=2) + "\n")
        return
    out.mkdir(parents=True, exist_ok=True)
    _write_text(path, json.dumps({**pinned, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}, indent=2) + "\n")


def probe_env(cfg: CompareConfig) -> dict:
    """Make the env once before any run: a bad id or obs mode fails here, and the success signal is checked."""
    import numpy as np

    from dexsac.envs import make_env
    from dexsac.train import env_dt

    env = make_env(cfg.env, cfg.obs, image_size=cfg.image_size, frame_stack=cfg.frame_stack)
    try:
        dt, dt_source = env_dt(env)
        env.reset(seed=0)
        _, _, _, _, info = env.step(np.zeros(env.action_space.shape, env.action_space.dtype))
    finally:
        env.close()
    has_success = "is_success" in info
    if cfg.return_threshold is None and not has_success:
        raise DexsacError(
            f"{cfg.env} reports no is_success, so a success rate cannot be measured: "
            "pass --return-threshold R (solved at the first evaluation with mean return >= R)"
        )
    return {"id": cfg.env, "obs": cfg.obs, "dt": dt, "dt_source": dt_source, "has_success": has_success}


def _progress_line(done: int, total: int, algo: str, seed: int, outcome: dict, result: dict | None) -> str:
    head = f"[{done}/{total}] {algo} seed {seed}"
    if result is None:
        return f"{head}: FAILED: {outcome['error']}"
    if result["solved"]:
        text = (
            f"solved at step {result['steps_to_solve']} ({result['robot_hours_to_solve']:.3g} robot h, "
            f"{result['wall_minutes_to_solve']:.3g} min compute)"
        )
    else:
        text = f"not solved within {result['final_step']} steps"
    return f"{head}: {text} [{outcome['status']}]"


def _execute(cfg: CompareConfig, specs: dict, workers: int, report) -> dict:
    """Run every spec on local workers; report(key, outcome) as each finishes. Returns key -> outcome."""
    outcomes: dict = {}
    print(f"compare: {len(specs)} runs in {Path(cfg.out) / 'runs'}, {workers} worker(s) of "
          f"{cfg.torch_threads} torch thread(s)", file=sys.stderr)
    if workers == 1:  # in this process: nothing to spawn, and a debugger sees the run
        for key, spec in specs.items():
            try:
                outcomes[key] = run_one(*spec)
            except Exception as exc:  # noqa: BLE001 - as in a worker: one failed run must not lose the others
                outcomes[key] = {"error": f"{type(exc).__name__}: {exc}"}
            report(key, outcomes[key])
        return outcomes
    context = multiprocessing.get_context("spawn")  # fork would copy torch's threads and GL state
    pool = ProcessPoolExecutor(workers, mp_context=context, initializer=_init_worker, initargs=(cfg.torch_threads,))
    with pool:
        futures = {pool.submit(run_one, *spec): key for key, spec in specs.items()}
        pending = set(futures)
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in finished:
                key = futures[future]
                try:
                    outcomes[key] = future.result()
                except Exception as exc:  # noqa: BLE001 - one failed run must not lose the others
                    outcomes[key] = {"error": f"{type(exc).__name__}: {exc}"}
                report(key, outcomes[key])
    return outcomes


def _import_ray():
    try:
        import ray
    except ImportError:
        raise DexsacError("--backend ray needs Ray, which is not installed: pip install 'dexsac[ray]'") from None
    return ray


def _execute_ray(cfg: CompareConfig, specs: dict, report) -> dict:
    ray = _import_ray()
    started = not ray.is_initialized()
    if started:
        ray.init(address=cfg.ray_address) if cfg.ray_address else ray.init(include_dashboard=False)
    print(f"compare: {len(specs)} runs on Ray ({cfg.torch_threads} CPU(s) each), in {Path(cfg.out) / 'runs'}; "
          "a cluster's nodes must share that directory", file=sys.stderr)
    remote = ray.remote(num_cpus=cfg.torch_threads)(run_one)
    limit = cfg.workers or len(specs)
    queue, refs, outcomes = list(specs.items()), {}, {}
    try:
        while queue or refs:
            while queue and len(refs) < limit:
                key, spec = queue.pop(0)
                refs[remote.remote(*spec)] = key
            finished, _ = ray.wait(list(refs), num_returns=1)
            key = refs.pop(finished[0])
            try:
                outcomes[key] = ray.get(finished[0])
            except Exception as exc:  # noqa: BLE001 - RayTaskError wraps the run's own exception
                cause = getattr(exc, "cause", None) or exc
                outcomes[key] = {"error": f"{type(cause).__name__}: {' '.join(str(cause).split())[:300]}"}
            report(key, outcomes[key])
    finally:
        if started:
            ray.shutdown()
    return outcomes


def run_compare(cfg: CompareConfig, algo_configs: dict[str, Any] | None = None) -> Path:
    """Train (or resume, or reuse) every run of `cfg`, then write results.json, summary.md and curves.png."""
    from dexsac.train import ALGORITHMS, package_versions

    cfg.validate()
    algo_configs = dict(algo_configs or {})
    foreign = sorted(set(algo_configs) - set(cfg.algos))
    if foreign:
        raise ValueError(f"settings given for {', '.join(foreign)}, which is not in --algos {' '.join(cfg.algos)}")
    for algo in cfg.algos:
        algo_configs.setdefault(algo, ALGORITHMS[algo].config_cls())
    out = Path(cfg.out)
    specs = run_specs(cfg, algo_configs)
    if cfg.backend == "ray":
        _import_ray()  # a missing Ray is reported before any work is done
    workers = local_workers(cfg, len(specs)) if cfg.backend == "local" else None
    env_info = probe_env(cfg)
    pinned = experiment_settings(cfg, algo_configs)
    check_compare_dir(out, pinned, extend=cfg.extend)
    metric, threshold = criterion(cfg.threshold, cfg.return_threshold)

    done = 0

    def report(key, outcome):
        nonlocal done
        done += 1
        result = run_result(*key, outcome["curve"], metric, threshold) if "curve" in outcome else None
        print(_progress_line(done, len(specs), *key, outcome, result), file=sys.stderr, flush=True)

    with _lock(out):
        if cfg.backend == "ray":
            outcomes = _execute_ray(cfg, specs, report)
        else:
            outcomes = _execute(cfg, specs, workers, report)
    failed = [f"{run_name(*key)}: {outcomes[key]['error']}" for key in specs if "error" in outcomes[key]]
    if failed:
        raise DexsacError(
            f"{len(failed)} of {len(specs)} runs failed ({'; '.join(failed)}); "
            "finished runs are kept: rerun the same command to retry the others"
        )
    results = build_results(pinned["settings"], pinned["algo_configs"], env_info,
                            {key: outcomes[key]["curve"] for key in specs})
    results["execution"] = {
        "backend": cfg.backend,
        "workers": cfg.workers,
        "ray_address": cfg.ray_address,
        "runs": {run_name(*key): outcomes[key]["status"] for key in specs},
    }
    results["versions"] = package_versions()
    results["written"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    _write_text(out / "results.json", json.dumps(results, indent=2) + "\n")
    _write_text(out / "summary.md", summary_markdown(results))
    write_curves(results, out / "curves.png")
    return out


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def load_results(compare_dir: str | os.PathLike) -> dict:
    """DIR/results.json; DexsacError when the compare has not finished there."""
    path = Path(compare_dir) / "results.json"
    if not path.is_file():
        raise DexsacError(f"no results in {compare_dir}: {path.name} is missing (has the compare finished?)")
    return json.loads(path.read_text())


__all__ = [
    "CompareConfig",
    "build_results",
    "criterion",
    "load_results",
    "plot_curves",
    "read_curve",
    "rescore",
    "run_compare",
    "speed_ratio",
    "summarize",
    "summary_markdown",
    "time_to_solve",
    "write_curves",
]
