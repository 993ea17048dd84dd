"""The time-to-solve report: scoring each run, statistics over seeds, summary.md and curves.png. Pure: no torch.

Solved means the first evaluation at which the deterministic policy's success rate reaches
`threshold` (or, with `return_threshold`, its return reaches that). A run that never gets
there is "not solved within N steps": it counts as slower than any solved seed for the
median, and at the budget (the steps, robot hours and compute it spent) for the
interquartile mean; it is never dropped.

The interquartile mean (the mean of the middle half of the seeds) and its 95% bootstrap
confidence interval over seeds follow Agarwal et al., "Deep RL at the Edge of the
Statistical Precipice" (NeurIPS 2021; the rliable library): with one task, their stratified
bootstrap is a bootstrap over seeds.
"""

from __future__ import annotations

import csv
import json
import math
import os
import statistics
from pathlib import Path
from typing import Any

import numpy as np

from dexsac.errors import DexsacError

RUN_COLUMNS = ("step", "wall_time_s", "wall_time_total_s", "robot_time_s", "eval_return", "eval_success_rate")
CLOCKS = ("steps", "robot_hours", "wall_minutes")
BOOTSTRAP_SAMPLES = 2000


def count(n: float, noun: str) -> str:
    """'1 seed', '2 seeds': a count that reads as prose."""
    return f"{n:g} {noun}{'' if n == 1 else 's'}"


def run_name(algo: str, seed: int) -> str:
    return f"{algo}-seed{seed}"


# ---------------------------------------------------------------------------- scoring one run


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
            return {"step": int(row["step"]), "robot_hours": row["robot_time_s"] / 3600,
                    "wall_minutes": row["wall_time_s"] / 60}
    return None


def read_curve(run_dir: str | os.PathLike) -> list[dict]:
    """The evaluation rows of a run's metrics.csv, with numbers as floats (None where empty)."""
    with open(Path(run_dir) / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    curve = []
    for row in rows:
        entry = {key: (float(row[key]) if row.get(key) not in (None, "") else None) for key in RUN_COLUMNS}
        entry["step"] = int(row["step"])
        curve.append(entry)
    return curve


def run_result(algo: str, seed: int, curve: list[dict], metric: str, threshold: float) -> dict:
    """One row of results.json: the run's time to solve (null when not solved), what it spent, its curve."""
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
        "final_wall_minutes": last["wall_time_s"] / 60 if last.get("wall_time_s") is not None else None,
        "final_success_rate": last.get("eval_success_rate"),
        "final_return": last.get("eval_return"),
        "curve": curve,
    }


# ---------------------------------------------------------------------------- statistics over seeds


def iqm(values) -> float:
    """Interquartile mean: the mean of the values left after a quarter is cut from each end (scipy's trim_mean)."""
    x = np.sort(np.asarray(values, dtype=float))
    cut = int(0.25 * len(x))
    return float(x[cut : len(x) - cut].mean())


def iqm_interval(values, seed: int = 0, samples: int = BOOTSTRAP_SAMPLES) -> tuple[float, float]:
    """95% percentile bootstrap confidence interval of the IQM, resampling seeds with replacement."""
    x = np.asarray(values, dtype=float)
    rng = np.random.default_rng(seed)
    draws = x[rng.integers(0, len(x), (samples, len(x)))]
    draws.sort(axis=1)
    cut = int(0.25 * len(x))
    means = draws[:, cut : len(x) - cut].mean(axis=1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def _spread(values: list[float]) -> dict:
    """Median, min and max; an unsolved seed is +inf (slower than any solved one), shown as None."""

    def finite(x: float) -> float | None:
        return x if math.isfinite(x) else None

    if not values:
        return {"median": None, "min": None, "max": None}
    return {"median": finite(statistics.median(values)), "min": finite(min(values)), "max": finite(max(values))}


def _at_budget(run: dict, clock: str, budget_steps: int, dt: float) -> float:
    """What a run spent on `clock` to solve, or, unsolved, all it spent within the budget."""
    if run["solved"]:
        return run[f"{clock}_to_solve"]
    if clock == "steps":
        return float(budget_steps)
    if clock == "robot_hours":
        return budget_steps * dt / 3600
    return run.get("final_wall_minutes") or 0.0


def summarize(runs: list[dict], algos, obs: str, budget_steps: int, dt: float) -> list[dict]:
    """Per algorithm: seeds, how many solved; per clock the median (min, max) and the IQM with its 95% CI."""
    summary = []
    for algo in algos:
        rows = [r for r in runs if r["algo"] == algo]
        entry: dict[str, Any] = {"algo": algo, "obs": obs, "seeds": len(rows), "solved": sum(r["solved"] for r in rows)}
        for clock in CLOCKS:
            entry[clock] = _spread([r[f"{clock}_to_solve"] if r["solved"] else math.inf for r in rows])
            counted = [_at_budget(r, clock, budget_steps, dt) for r in rows]
            if counted:
                low, high = iqm_interval(counted)
                entry[clock] |= {"iqm": iqm(counted), "ci": [low, high]}
        for key in ("final_success_rate", "final_return"):
            entry[key] = _spread([r[key] for r in rows if r[key] is not None])
        summary.append(entry)
    return summary


def speed_ratio(summary: list[dict], numerator: str = "sac", denominator: str = "ppo") -> dict | None:
    """numerator / denominator of the median (and of the IQM) robot hours and wall-clock to solve.

    A median ratio is None unless both medians are finite (at least half the seeds of each solved);
    `unsolved` names the algorithms whose median seed did not solve. None without both algorithms.
    """
    by_algo = {entry["algo"]: entry for entry in summary}
    if numerator not in by_algo or denominator not in by_algo:
        return None
    ratio: dict[str, Any] = {"numerator": numerator, "denominator": denominator}
    ratio["unsolved"] = [a for a in (numerator, denominator) if by_algo[a]["robot_hours"]["median"] is None]
    for clock in ("robot_hours", "wall_minutes"):
        top, bottom = by_algo[numerator][clock], by_algo[denominator][clock]
        ratio[clock] = top["median"] / bottom["median"] if top["median"] is not None and bottom["median"] else None
        ratio[f"{clock}_iqm"] = top["iqm"] / bottom["iqm"] if top.get("iqm") and bottom.get("iqm") else None
    return ratio


def _ratio_pair(algos) -> tuple[str, str] | None:
    if "sac" in algos and "ppo" in algos:
        return "sac", "ppo"
    return (algos[0], algos[1]) if len(algos) >= 2 else None


def build_results(settings: dict, algo_configs: dict, env_info: dict, curves: dict[tuple[str, int], list]) -> dict:
    """results.json's content from the settings and each run's curve (keyed by (algo, seed))."""
    metric, threshold = criterion(settings["threshold"], settings["return_threshold"])
    runs = [run_result(algo, seed, curve, metric, threshold) for (algo, seed), curve in curves.items()]
    summary = summarize(runs, settings["algos"], settings["obs"], settings["steps"], env_info["dt"])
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
    return {**results, **build_results(settings, results["algo_configs"], results["env"], curves)}


def load_results(compare_dir: str | os.PathLike) -> dict:
    """DIR/results.json; DexsacError when the compare has not finished there."""
    path = Path(compare_dir) / "results.json"
    if not path.is_file():
        raise DexsacError(f"no results in {compare_dir}: {path.name} is missing (has the compare finished?)")
    return json.loads(path.read_text())


def results_so_far(compare_dir: str | os.PathLike) -> dict:
    """A compare's results while it runs (or after it stopped short): settings, criterion and each run's curve.

    Built from compare.json and the evaluations each run has logged, with `complete` false and no summary
    or ratio (a run still going is neither solved nor unsolved). A finished compare gives its results.json.
    """
    out = Path(compare_dir)
    if (out / "results.json").is_file():
        return {**load_results(out), "complete": True}
    if not (out / "compare.json").is_file():
        raise DexsacError(f"{compare_dir} is not a compare directory: compare.json is missing")
    pinned = json.loads((out / "compare.json").read_text())
    settings = pinned["settings"]
    metric, threshold = criterion(settings["threshold"], settings["return_threshold"])
    runs = []
    for algo in settings["algos"]:
        for seed in range(settings["seeds"]):
            run_dir = out / "runs" / run_name(algo, seed)
            curve = read_curve(run_dir) if (run_dir / "metrics.csv").is_file() else []
            if curve:
                run = run_result(algo, seed, curve, metric, threshold)
                run["running"] = not run["solved"] and run["final_step"] < settings["steps"]
                runs.append(run)
    return {"settings": settings, "algo_configs": pinned["algo_configs"], "complete": False,
            "criterion": {"metric": metric, "threshold": threshold}, "runs": runs}


# ---------------------------------------------------------------------------- summary.md


def _number(x: float | None, kind: str = "") -> str:
    if x is None:
        return "not solved"
    if kind == "steps":
        return f"{int(round(x)):,}"
    return f"{x:.0f}" if abs(x) >= 1000 else f"{x:.3g}"  # returns like -1234: no 1.23e+03


def _cell(spread: dict, kind: str) -> str:
    if spread["median"] is None and spread["min"] is None:
        return "not solved"
    median, low, high = (_number(spread[k], kind) for k in ("median", "min", "max"))
    return f"{median} ({low} - {high})"


def _iqm_cell(spread: dict, kind: str) -> str:
    if spread.get("iqm") is None:
        return "n/a"
    low, high = spread["ci"]
    return f"{_number(spread['iqm'], kind)} [{_number(low, kind)}, {_number(high, kind)}]"


def hardware_changes(history: list[dict]) -> str:
    """compare.json's "hardware" entries in words: "torch_threads 1 -> 2 at 2026-12-21T16:00:00+0000"."""
    return "; ".join(", ".join(f"{name} {change[0]} -> {change[1]}" for name, change in entry.items() if name != "at")
                     + f" at {entry['at']}" for entry in history)


def summary_markdown(results: dict) -> str:
    """summary.md: what was compared, the table, who did not solve within budget, the ratios."""
    s, env, crit = results["settings"], results["env"], results["criterion"]
    on_return = crit["metric"] == "eval_return"
    what = f"mean evaluation return >= {crit['threshold']:g}" if on_return else f"success rate >= {crit['threshold']:g}"
    final_key = "final_return" if on_return else "final_success_rate"
    lines = [
        f"# Time to solve: {s['env']}, {s['obs']} observations",
        "",
        f"Solved: the first evaluation ({s['eval_episodes']} deterministic episodes every {s['eval_every']} env steps)"
        f" with {what}. Budget: {s['steps']:,} env steps = {s['steps'] * env['dt'] / 3600:.3g} robot hours"
        f" (dt {env['dt']:g} s).",
        "Cells: median over seeds (min - max), then the interquartile mean [95% bootstrap CI]. For the median an"
        " unsolved seed is slower than every solved one; for the IQM it counts at the budget (what it spent).",
        *(["Each run stopped at its first solving evaluation (--stop-when-solved)."] if s.get("stop_when_solved") else []),
        "",
        f"| algo | obs | seeds | solved | env steps | robot hours | wall-clock minutes | {final_key.replace('_', ' ')} |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for e in results["summary"]:
        final = "n/a" if e[final_key]["median"] is None else _cell(e[final_key], "final")
        cells = " | ".join(f"{_cell(e[c], c)}<br>IQM {_iqm_cell(e[c], c)}" for c in CLOCKS)
        lines.append(f"| {e['algo']} | {e['obs']} | {e['seeds']} | {e['solved']}/{e['seeds']} | {cells} | {final} |")
    lines.append("")
    for e in results["summary"]:
        if e["seeds"] > e["solved"]:
            lines.append(f"- {e['algo']}: {e['seeds'] - e['solved']} of {e['seeds']} seeds not solved within"
                         f" {s['steps']:,} steps.")
    lines += _ratio_lines(results.get("ratio"), s["steps"])
    lines += [
        "",
        "Robot hours are env steps x dt: what the hardware would spend acting (resets excluded). Wall-clock is"
        " the compute spent training here (env steps and updates; evaluation excluded), so it depends on this"
        f" machine and on {count(s['torch_threads'], 'torch thread')} per run.",
    ]
    if results.get("hardware"):
        lines[-1] += (f" The runs were continued with another device or thread count"
                      f" ({hardware_changes(results['hardware'])}): their wall-clock mixes two speeds.")
    lines.append("")
    return "\n".join(lines)


def _ratio_lines(ratio: dict | None, steps: int) -> list[str]:
    if not ratio:
        return []
    top, bottom = ratio["numerator"].upper(), ratio["denominator"].upper()
    if ratio["unsolved"]:
        names = " and ".join(a.upper() for a in ratio["unsolved"])
        return [f"- {top}/{bottom} ratio: not defined: the median seed of {names} did not solve within {steps:,} steps."]

    def sooner(value: float, clock: str) -> str:
        return "a tie" if value == 1 else f"{top if value < 1 else bottom} solves in less {clock}"

    line = (f"- {top}/{bottom} ratio of median robot hours: {ratio['robot_hours']:.3g} "
            f"({sooner(ratio['robot_hours'], 'robot time')}); of median wall-clock minutes: "
            f"{ratio['wall_minutes']:.3g} ({sooner(ratio['wall_minutes'], 'wall-clock')}).")
    if ratio.get("robot_hours_iqm") and ratio.get("wall_minutes_iqm"):
        line += f" Of the IQMs: {ratio['robot_hours_iqm']:.3g} and {ratio['wall_minutes_iqm']:.3g}."
    return [line]


# ---------------------------------------------------------------------------- curves.png

ALGO_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple")


def _carried(points: list[tuple[float, float]], grid: np.ndarray) -> np.ndarray:
    """A run's value at each grid point: its latest evaluation at or before it (NaN before the first)."""
    xs = np.array([p[0] for p in points])
    ys = np.array([p[1] for p in points])
    where = np.searchsorted(xs, grid, side="right") - 1
    return np.where(where >= 0, ys[np.clip(where, 0, None)], np.nan)


def iqm_curve(runs: list[dict], metric: str, x_of, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IQM over seeds of `metric` at each grid point, with its 95% bootstrap band.

    A run that stopped (solved, or at the budget) carries its last value on; one still running ends there.
    """
    table = []
    for run in runs:
        points = [(x_of(row), row[metric]) for row in run["curve"] if row[metric] is not None]
        if points:
            values = _carried(points, grid)
            table.append(np.where(grid > points[-1][0], np.nan, values) if run.get("running") else values)
    values = np.array(table)
    mid, low, high = (np.full(len(grid), np.nan) for _ in range(3))
    for j in range(len(grid)):
        column = values[:, j][~np.isnan(values[:, j])] if len(values) else []
        if len(column):
            mid[j] = iqm(column)
            low[j], high[j] = iqm_interval(column, samples=500)
    return mid, low, high


def plot_curves(results: dict, axes) -> None:
    """Success rate (or return) against robot hours (axes[0]) and wall-clock minutes (axes[1]).

    A thin line per seed; per algorithm, the IQM over seeds as a thick line with its 95% band.
    """
    metric, threshold = results["criterion"]["metric"], results["criterion"]["threshold"]
    label = "mean evaluation return" if metric == "eval_return" else "evaluation success rate"
    clocks = ((lambda row: row["robot_time_s"] / 3600), (lambda row: row["wall_time_s"] / 60))
    for k, algo in enumerate(results["settings"]["algos"]):
        colour = ALGO_COLOURS[k % len(ALGO_COLOURS)]
        runs = [r for r in results["runs"] if r["algo"] == algo]
        for ax, x_of in zip(axes, clocks):
            ends = [x_of(row) for r in runs for row in r["curve"]]
            if not ends:
                continue
            for run in runs:
                points = [row for row in run["curve"] if row[metric] is not None]
                ax.plot([x_of(p) for p in points], [p[metric] for p in points], color=colour, alpha=0.25, linewidth=1)
            grid = np.linspace(0, max(ends), 120)
            mid, low, high = iqm_curve(runs, metric, x_of, grid)
            running = sum(bool(r.get("running")) for r in runs)
            # A running seed leaves the IQM after its last evaluation: past it, fewer seeds make it.
            of = count(len(runs), "seed") + (f", {running} still running" if running else "")
            ax.plot(grid, mid, color=colour, linewidth=2.2, label=f"{algo} (IQM of {of})")
            ax.fill_between(grid, low, high, color=colour, alpha=0.2, linewidth=0)
    for ax, xlabel in zip(axes, ("robot hours (env steps x dt)", "wall-clock minutes (training compute)")):
        ax.axhline(threshold, color="grey", linestyle="--", linewidth=1, label="threshold")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    axes[0].set_title(f"{results['settings']['env']} ({results['settings']['obs']})")


def write_report(results: dict, directory: str | os.PathLike) -> None:
    """results.json, curves.png and, once the compare is complete, summary.md into `directory`."""
    from dexsac import rundir

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    rundir.write_json(directory / "results.json", results)
    if results.get("complete", True):
        rundir.write_atomic(directory / "summary.md", summary_markdown(results))
    write_curves(results, directory / "curves.png")


def write_curves(results: dict, path: str | os.PathLike) -> None:
    """curves.png."""
    save_png(path, lambda axes: plot_curves(results, axes))


def save_png(path: str | os.PathLike, draw, figsize=(11, 4.2), shape=(1, 2)) -> None:
    """`draw(axes)` on a `shape` grid of axes (a flat array; two side by side unless told), saved off-screen
    (a bare Figure: no pyplot, no display, no backend)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    draw(np.asarray(fig.subplots(*shape, squeeze=False)).ravel())
    fig.savefig(path, dpi=110)
