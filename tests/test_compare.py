"""`dexsac compare`: time to solve, the summary and its ratio, parallel runs (local and Ray), resume, the notebook."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from dexsac.agents.ppo import PPOConfig
from dexsac.agents.sac import SACConfig
from dexsac.cli import main
from dexsac.compare import runner
from dexsac.compare.report import (
    build_results,
    criterion,
    iqm,
    iqm_curve,
    plot_curves,
    iqm_interval,
    rescore,
    results_so_far,
    run_result,
    summarize,
    summary_markdown,
    time_to_solve,
)
from dexsac.compare.runner import CompareConfig, check_compare_dir, pinned_settings, run_compare, run_specs
from dexsac.config import TrainConfig
from dexsac.errors import DexsacError
from dexsac.evaluate import evaluate_run
from dexsac.rundir import find_checkpoint, load_checkpoint
from dexsac.train import train

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "time_to_solve.ipynb"
DT = 0.05  # Pendulum-v1
TINY_SAC = dict(learning_starts=300, batch_size=32, hidden_sizes=(32, 32))
TINY_PPO = dict(num_steps=128, update_epochs=2, num_minibatches=2, hidden_sizes=(16, 16))
# Every run "solves" at its first evaluation: deterministic steps to solve, whatever the policies learn.
BASE_FLAGS = [
    "--env", "Pendulum-v1", "--steps", "400", "--eval-every", "200", "--eval-episodes", "1", "--return-threshold=-1e9",
]  # fmt: skip
SAC_FLAGS = ["--sac-learning-starts", "300", "--sac-batch-size", "32", "--sac-hidden-sizes", "32", "32"]
PPO_FLAGS = ["--ppo-num-steps", "128", "--ppo-update-epochs", "2", "--ppo-num-minibatches", "2"]
PPO_FLAGS += ["--ppo-hidden-sizes", "16", "16"]


TRAIN_FIELDS = {f.name for f in dataclasses.fields(TrainConfig)}


def tiny_config(out, **overrides) -> CompareConfig:
    """A compare of one seed on Pendulum; overrides go to CompareConfig or to its TrainConfig template."""
    shared = dict(env="Pendulum-v1", steps=400, eval_every=200, eval_episodes=1)
    shared |= {k: v for k, v in overrides.items() if k in TRAIN_FIELDS}
    own = dict(seeds=1, return_threshold=-1e9) | {k: v for k, v in overrides.items() if k not in TRAIN_FIELDS}
    return CompareConfig(out=str(out), train=TrainConfig(**shared), **own)


TINY_ALGOS = {"sac": SACConfig(**TINY_SAC), "ppo": PPOConfig(**TINY_PPO)}


def row(step, success=None, ret=None, dt=0.1, seconds_per_step=0.01) -> dict:
    return {
        "step": step,
        "wall_time_s": step * seconds_per_step,
        "wall_time_total_s": step * seconds_per_step + 100.0,  # evaluation time: never counted
        "robot_time_s": step * dt,
        "eval_return": ret,
        "eval_success_rate": success,
    }


def solved_after(step: int | None, last=4000) -> list[dict]:
    """A curve evaluated every 1000 steps that first reaches success 1.0 at `step` (None: never)."""
    return [row(s, 1.0 if step is not None and s >= step else 0.2) for s in range(1000, last + 1, 1000)]


def read_steps(run_dir: Path) -> list[int]:
    with open(run_dir / "metrics.csv", newline="") as f:
        return [int(r["step"]) for r in csv.DictReader(f)]


# ---------------------------------------------------------------------------- time to solve


def test_time_to_solve_is_the_first_evaluation_at_the_threshold():
    curve = [row(1000, 0.2), row(2000, 0.8), row(3000, 0.5), row(4000, 1.0)]
    solved = time_to_solve(curve, "eval_success_rate", 0.8)
    assert solved["step"] == 2000  # not the later, higher one; a dip afterwards does not undo it
    assert solved["robot_hours"] == pytest.approx(2000 * 0.1 / 3600)
    assert solved["wall_minutes"] == pytest.approx(2000 * 0.01 / 60)  # training time, not wall_time_total_s


def test_never_solved_is_none_and_the_run_is_kept_as_not_solved():
    curve = [row(1000, 0.2), row(2000, 0.79)]
    assert time_to_solve(curve, "eval_success_rate", 0.8) is None
    result = run_result("ppo", 3, curve, "eval_success_rate", 0.8)
    assert result["solved"] is False and result["steps_to_solve"] is None and result["robot_hours_to_solve"] is None
    assert result["final_step"] == 2000 and result["final_success_rate"] == 0.79 and len(result["curve"]) == 2
    (entry,) = summarize([result], ["ppo"], "state", budget_steps=5000, dt=0.1)
    assert entry["seeds"] == 1 and entry["solved"] == 0 and entry["steps"]["median"] is None
    # For the IQM it counts at the budget: all the steps, robot time and compute it spent.
    assert entry["steps"]["iqm"] == 5000 and entry["robot_hours"]["iqm"] == pytest.approx(5000 * 0.1 / 3600)
    assert entry["wall_minutes"]["iqm"] == pytest.approx(2000 * 0.01 / 60)


def test_interquartile_mean_and_its_bootstrap_interval():
    assert iqm([1, 2, 3, 4, 100]) == 3  # the middle three of five: the outlier is cut
    assert iqm([5, 1, 3]) == 3  # a quarter of three is no seed: the mean
    assert iqm([1, 2, 3, 4, 5, 6, 7, 8]) == 4.5
    low, high = iqm_interval([1, 2, 3, 4, 100])
    assert low <= 3 <= high and low >= 1 and high <= 100
    assert iqm_interval([7, 7, 7, 7, 7]) == (7, 7)
    assert iqm_interval([1, 2, 3, 4, 100], seed=1) == iqm_interval([1, 2, 3, 4, 100], seed=1)  # seeded


def test_return_threshold_judges_the_return_where_the_env_has_no_success():
    curve = [row(200, ret=-1300.0), row(400, ret=-900.0), row(600, ret=-150.0)]
    assert criterion(0.8, -200.0) == ("eval_return", -200.0)
    assert criterion(0.8) == ("eval_success_rate", 0.8)
    assert time_to_solve(curve, "eval_success_rate", 0.8) is None  # Pendulum: success rate is None
    assert time_to_solve(curve, *criterion(0.8, -1000.0))["step"] == 400
    assert time_to_solve(curve, *criterion(0.8, -200.0))["step"] == 600


# ---------------------------------------------------------------------------- summary and ratio


def results_for(curves: dict) -> dict:
    settings = dict(
        env="dexsac/ValveTurnFixed-v0", obs="state", algos=["sac", "ppo"], seeds=3, steps=4000,
        eval_every=1000, eval_episodes=10, threshold=0.8, return_threshold=None, torch_threads=1,
    )  # fmt: skip
    return build_results(settings, {}, {"dt": 0.1}, curves)


def test_summary_medians_spread_and_ratio_of_median_robot_hours_and_wall_clock():
    curves = {("sac", 0): solved_after(1000), ("sac", 1): solved_after(2000), ("sac", 2): solved_after(3000)}
    # PPO: one seed never solves; it counts as the slowest, so the median is the middle solved seed.
    curves.update({("ppo", 0): solved_after(4000), ("ppo", 1): solved_after(None), ("ppo", 2): solved_after(3000)})
    results = results_for(curves)
    sac, ppo = results["summary"]
    spread = ("median", "min", "max")
    assert sac["solved"] == 3 and [sac["steps"][k] for k in spread] == [2000, 1000, 3000]
    assert ppo["solved"] == 2 and [ppo["steps"][k] for k in spread] == [4000, 3000, None]
    assert ppo["robot_hours"]["median"] == pytest.approx(4000 * 0.1 / 3600)
    ratio = results["ratio"]
    assert ratio["numerator"] == "sac" and ratio["denominator"] == "ppo" and ratio["unsolved"] == []
    assert ratio["robot_hours"] == pytest.approx(0.5) and ratio["wall_minutes"] == pytest.approx(0.5)

    assert sac["steps"]["iqm"] == 2000 and ppo["steps"]["iqm"] == pytest.approx((4000 + 4000 + 3000) / 3)
    text = summary_markdown(results)
    assert "| sac | state | 3 | 3/3 | 2,000 (1,000 - 3,000)<br>IQM 2,000 [" in text
    assert "| ppo | state | 3 | 2/3 | 4,000 (3,000 - not solved)<br>IQM 3,667 [" in text
    assert "ppo: 1 of 3 seeds not solved within 4,000 steps" in text
    assert "on 1 torch thread per run." in text
    assert "SAC/PPO ratio of median robot hours: 0.5 (SAC solves in less robot time); of median wall-clock minutes: 0.5 (SAC solves in less wall-clock)" in text


def test_ratio_is_not_defined_when_the_median_seed_did_not_solve():
    curves = {("sac", k): solved_after(1000) for k in range(3)}
    curves.update({("ppo", 0): solved_after(2000), ("ppo", 1): solved_after(None), ("ppo", 2): solved_after(None)})
    results = results_for(curves)
    assert results["ratio"]["robot_hours"] is None and results["ratio"]["unsolved"] == ["ppo"]
    text = summary_markdown(results)
    assert "ppo: 2 of 3 seeds not solved within 4,000 steps" in text
    assert "SAC/PPO ratio: not defined: the median seed of PPO did not solve within 4,000 steps" in text


def test_rescore_judges_the_same_curves_by_another_threshold():
    results = results_for({("sac", 0): [row(1000, 0.5), row(2000, 0.9)], ("ppo", 0): [row(1000, 0.3)]})
    assert results["runs"][0]["steps_to_solve"] == 2000 and not results["runs"][1]["solved"]
    looser = rescore(results, threshold=0.3)
    assert [r["steps_to_solve"] for r in looser["runs"]] == [1000, 1000]
    assert looser["criterion"] == {"metric": "eval_success_rate", "threshold": 0.3}


def test_the_iqm_curve_carries_a_stopped_run_on_and_ends_a_running_one_at_its_last_evaluation():
    grid = np.array([500.0, 1000.0, 2000.0])
    runs = [{"curve": [row(1000, 1.0)], "running": True}, {"curve": [row(1000, 0.0)], "running": False}]
    mid, _, _ = iqm_curve(runs, "eval_success_rate", lambda r: r["step"], grid)
    assert np.isnan(mid[0]) and mid[1] == pytest.approx(0.5)
    assert mid[2] == 0.0  # only the stopped run is known at 2000



def test_the_curves_legend_says_how_many_seeds_are_still_running():
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    results = results_for({("sac", 0): [row(1000, 1.0)], ("sac", 1): [row(1000, 0.5)], ("ppo", 0): [row(1000, 0.2)]})
    results["runs"][1]["running"] = True
    fig, axes = plt.subplots(1, 2)
    plot_curves(results, axes)
    labels = axes[0].get_legend_handles_labels()[1]
    plt.close(fig)
    assert "sac (IQM of 2 seeds, 1 still running)" in labels
    assert "ppo (IQM of 1 seed)" in labels


# ---------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def compared(tmp_path_factory):
    """A tiny SAC-vs-PPO compare on Pendulum through the CLI, 2 seeds each, on 2 spawned local workers."""
    out = tmp_path_factory.mktemp("compare") / "pendulum"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(runner, "available_cpus", lambda: 2)  # the spawn path even on a 1-core machine
        args = ["compare", *BASE_FLAGS, *SAC_FLAGS, *PPO_FLAGS, "--algos", "sac", "ppo", "--seeds", "2"]
        assert main([*args, "--out", str(out)]) == 0
    return out


def test_compare_writes_results_summary_and_curves(compared):
    results = json.loads((compared / "results.json").read_text())
    assert results["settings"]["env"] == "Pendulum-v1" and results["settings"]["seeds"] == 2
    assert results["algo_configs"]["sac"]["learning_starts"] == 300
    assert results["algo_configs"]["ppo"]["num_steps"] == 128
    assert results["criterion"] == {"metric": "eval_return", "threshold": -1e9}
    assert results["env"]["dt"] == pytest.approx(DT)
    names = ["sac-seed0", "sac-seed1", "ppo-seed0", "ppo-seed1"]
    assert results["execution"]["runs"] == dict.fromkeys(names, "trained")
    assert [(r["algo"], r["seed"]) for r in results["runs"]] == [("sac", 0), ("sac", 1), ("ppo", 0), ("ppo", 1)]
    for run in results["runs"]:
        first = run["curve"][0]
        assert run["solved"] and run["steps_to_solve"] == 200 == first["step"]
        assert run["robot_hours_to_solve"] == pytest.approx(first["step"] * DT / 3600)
        assert run["wall_minutes_to_solve"] == pytest.approx(first["wall_time_s"] / 60)
        assert run["curve"][-1]["step"] == run["final_step"] == 400
        assert run["final_return"] == run["curve"][-1]["eval_return"] and run["final_success_rate"] is None
    assert results["ratio"]["robot_hours"] == pytest.approx(1.0)

    summary = (compared / "summary.md").read_text()
    assert "| algo | obs | seeds | solved | env steps | robot hours | wall-clock minutes | final return |" in summary
    assert "| sac | state | 2 | 2/2 | 200 (200 - 200)<br>IQM 200 [200, 200] |" in summary
    assert "| ppo | state | 2 | 2/2 | 200 (200 - 200)<br>IQM 200 [200, 200] |" in summary
    assert "SAC/PPO ratio of median robot hours: 1 (a tie)" in summary
    assert (compared / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_each_run_is_an_ordinary_run_directory(compared):
    for algo, seed in [("sac", 0), ("ppo", 1)]:
        run_dir = compared / "runs" / f"{algo}-seed{seed}"
        config = json.loads((run_dir / "config.json").read_text())
        assert config["algo"] == algo and config["train"]["seed"] == seed
        assert {k: config["train"][k] for k in ("env", "obs", "steps", "eval_every", "eval_episodes")} == {
            "env": "Pendulum-v1", "obs": "state", "steps": 400, "eval_every": 200, "eval_episodes": 1,
        }  # fmt: skip
        assert config["algo_config"]["hidden_sizes"] == list({"sac": TINY_SAC, "ppo": TINY_PPO}[algo]["hidden_sizes"])
    assert evaluate_run(compared / "runs" / "sac-seed0", episodes=1)["episodes"] == 1  # what `dexsac eval DIR` does


def test_an_interrupted_compare_resumes_unfinished_runs_and_reuses_finished_ones(tmp_path, capsys):
    cfg = tiny_config(tmp_path / "cmp", workers=1)
    specs = run_specs(cfg, TINY_ALGOS)
    check_compare_dir(Path(cfg.out), pinned_settings(cfg, TINY_ALGOS))  # as the interrupted compare did
    sac_cfg, sac_algo = specs["sac", 0]
    train(dataclasses.replace(sac_cfg, steps=200), sac_algo)  # stopped halfway, with a checkpoint at 200
    ppo_dir = Path(specs["ppo", 0][0].out)  # killed before its first checkpoint: nothing to resume
    ppo_dir.mkdir(parents=True)
    (ppo_dir / "metrics.csv").write_text("step,wall_time_s\n")

    run_compare(cfg, TINY_ALGOS)
    results = json.loads((tmp_path / "cmp" / "results.json").read_text())
    assert results["execution"]["runs"] == {"sac-seed0": "resumed", "ppo-seed0": "trained"}
    sac_dir = Path(sac_cfg.out)
    events = [e["event"] for e in json.loads((sac_dir / "config.json").read_text())["history"]]
    assert events == ["created", "resumed"]
    assert read_steps(sac_dir) == [200, 400] and read_steps(ppo_dir) == [200, 400]
    assert "[resumed]" in capsys.readouterr().err

    metrics_before = (sac_dir / "metrics.csv").read_bytes()
    run_compare(cfg, TINY_ALGOS)  # everything finished: reused, nothing retrained
    results = json.loads((tmp_path / "cmp" / "results.json").read_text())
    assert set(results["execution"]["runs"].values()) == {"reused"}
    assert (sac_dir / "metrics.csv").read_bytes() == metrics_before


def test_results_so_far_shows_a_compare_in_progress_and_a_finished_one_as_written(tmp_path):
    never = dict(return_threshold=-1e-9)  # Pendulum returns are negative: no run solves, so runs go to the budget
    cfg = tiny_config(tmp_path / "cmp", workers=1, **never)
    specs = run_specs(cfg, TINY_ALGOS)
    check_compare_dir(Path(cfg.out), pinned_settings(cfg, TINY_ALGOS))
    sac_cfg, sac_algo = specs["sac", 0]
    train(dataclasses.replace(sac_cfg, steps=200), sac_algo)  # halfway; PPO has not started

    so_far = results_so_far(cfg.out)
    assert so_far["complete"] is False and "summary" not in so_far and "ratio" not in so_far
    [run] = so_far["runs"]
    assert (run["algo"], run["seed"], run["final_step"], run["running"], run["solved"]) == ("sac", 0, 200, True, False)
    assert so_far["criterion"] == {"metric": "eval_return", "threshold": -1e-9}

    run_compare(cfg, TINY_ALGOS)
    finished = results_so_far(cfg.out)
    assert finished == {**json.loads((tmp_path / "cmp" / "results.json").read_text()), "complete": True}
    with pytest.raises(DexsacError, match="not a compare directory"):
        results_so_far(tmp_path / "cmp" / "runs")


def test_other_settings_in_the_same_directory_are_refused_in_one_line(tmp_path, capsys):
    out = tmp_path / "cmp"
    cfg = tiny_config(out, algos=("sac",))
    check_compare_dir(out, pinned_settings(cfg, {"sac": SACConfig(**TINY_SAC)}))
    args = ["compare", *BASE_FLAGS, *SAC_FLAGS, "--algos", "sac", "--seeds", "1", "--steps", "600", "--out", str(out)]
    code = main(args)
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and err.startswith("dexsac: error: ")
    assert "other settings" in err and "steps 400 -> 600" in err
    assert not (out / "runs").exists()  # refused before any run started
    with pytest.raises(DexsacError, match=r"sac\.learning_starts 300 -> 10\)"):
        check_compare_dir(out, pinned_settings(cfg, {"sac": SACConfig(**{**TINY_SAC, "learning_starts": 10})}))


def test_extend_continues_unsolved_runs_to_a_larger_budget(tmp_path):
    algos = {"sac": TINY_ALGOS["sac"]}
    never = dict(return_threshold=-1e-9)  # Pendulum returns are negative: no run ever solves
    run_compare(tiny_config(tmp_path / "cmp", algos=("sac",), **never), algos)
    sac_dir = tmp_path / "cmp" / "runs" / "sac-seed0"
    assert read_steps(sac_dir) == [200, 400]
    longer = tiny_config(tmp_path / "cmp", algos=("sac",), steps=600, **never)
    with pytest.raises(DexsacError, match=r"steps 400 -> 600\) \(add --extend to continue"):
        run_compare(longer, algos)
    with pytest.raises(DexsacError, match="other settings"):  # extend allows a larger budget or more seeds only
        run_compare(tiny_config(tmp_path / "cmp", algos=("sac",), steps=600, eval_every=100, extend=True, **never),
                    algos)
    with pytest.raises(DexsacError, match="steps 400 -> 300"):
        run_compare(tiny_config(tmp_path / "cmp", algos=("sac",), steps=300, extend=True, **never), algos)

    run_compare(dataclasses.replace(longer, extend=True), algos)
    results = json.loads((tmp_path / "cmp" / "results.json").read_text())
    assert results["execution"]["runs"] == {"sac-seed0": "resumed"}
    assert read_steps(sac_dir) == [200, 400, 600]  # continued, not retrained
    pinned = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    assert pinned["settings"]["steps"] == 600 and [e["from_steps"] for e in pinned["extended"]] == [400]
    run_compare(longer, algos)  # the new budget is now the compare's own: no --extend needed
    assert json.loads((tmp_path / "cmp" / "results.json").read_text())["execution"]["runs"] == {"sac-seed0": "reused"}

    run_compare(dataclasses.replace(longer, seeds=2, extend=True), algos)  # one more seed: only it is trained
    results = json.loads((tmp_path / "cmp" / "results.json").read_text())
    assert results["execution"]["runs"] == {"sac-seed0": "reused", "sac-seed1": "trained"}
    assert [r["seed"] for r in results["runs"]] == [0, 1]
    history = json.loads((tmp_path / "cmp" / "compare.json").read_text())["extended"]
    assert [(e["from_seeds"], e["to_seeds"], e["to_steps"]) for e in history] == [(1, 1, 600), (1, 2, 600)]


def test_another_thread_count_or_device_continues_a_compare_and_is_recorded(tmp_path):
    never = dict(return_threshold=-1e-9)  # no run solves: each goes to the budget
    algos = {"sac": TINY_ALGOS["sac"]}
    run_compare(tiny_config(tmp_path / "cmp", algos=("sac",), **never), algos)
    two = tiny_config(tmp_path / "cmp", algos=("sac",), torch_threads=2, **never)
    run_compare(two, algos)  # where the runs compute, not what they compute: not refused
    results = json.loads((tmp_path / "cmp" / "results.json").read_text())
    assert results["execution"]["runs"] == {"sac-seed0": "reused"} and results["hardware"][0]["torch_threads"] == [1, 2]
    assert "thread count (torch_threads 1 -> 2 at " in (tmp_path / "cmp" / "summary.md").read_text()
    pinned = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    [entry] = pinned["hardware"]  # the compare's minutes now mix one thread and two
    assert pinned["settings"]["torch_threads"] == 2 and entry["torch_threads"] == [1, 2] and "device" not in entry
    check_compare_dir(tmp_path / "cmp", pinned_settings(two, algos))  # no change: nothing more recorded
    assert len(json.loads((tmp_path / "cmp" / "compare.json").read_text())["hardware"]) == 1
    cpu = pinned_settings(tiny_config(tmp_path / "cmp", algos=("sac",), device="cpu", **never), algos)
    check_compare_dir(tmp_path / "cmp", cpu)
    assert json.loads((tmp_path / "cmp" / "compare.json").read_text())["hardware"][1] | {"at": None} == {
        "device": ["auto", "cpu"], "torch_threads": [2, 1], "at": None}
    budget = tiny_config(tmp_path / "cmp", algos=("sac",), steps=600, torch_threads=3, **never)
    with pytest.raises(DexsacError, match=r"other settings \(steps 400 -> 600\) \(add --extend"):  # named alone
        check_compare_dir(tmp_path / "cmp", pinned_settings(budget, algos))


def test_a_compare_of_another_format_is_refused_in_one_line(tmp_path):
    out = tmp_path / "cmp"
    cfg = tiny_config(out, algos=("sac",))
    check_compare_dir(out, pinned_settings(cfg, {"sac": SACConfig(**TINY_SAC)}))
    saved = json.loads((out / "compare.json").read_text())
    (out / "compare.json").write_text(json.dumps({**saved, "format_version": 0, "dexsac": "0.0.9"}))
    with pytest.raises(DexsacError, match=r"written by dexsac 0.0.9 \(run format 0\)"):
        check_compare_dir(out, pinned_settings(cfg, {"sac": SACConfig(**TINY_SAC)}))


def test_a_second_compare_in_the_same_directory_is_refused_while_one_runs(tmp_path):
    fcntl = pytest.importorskip("fcntl")
    cfg = tiny_config(tmp_path / "cmp", algos=("sac",))
    (tmp_path / "cmp").mkdir()
    with open(tmp_path / "cmp" / ".lock", "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as the running compare does
        with pytest.raises(DexsacError, match="is in use by"):
            run_compare(cfg, {"sac": TINY_ALGOS["sac"]})
    assert not (tmp_path / "cmp" / "runs").exists()


def test_env_without_success_needs_a_return_threshold(tmp_path, capsys):
    code = main(["compare", "--env", "Pendulum-v1", "--algos", "sac", "--seeds", "1", "--steps", "10",
                 "--out", str(tmp_path / "cmp")])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and "--return-threshold" in err and err.count("\n") == 1


def test_missing_ray_names_the_extra(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(DexsacError, match=r"pip install 'dexsac\[ray\]'"):
        run_compare(tiny_config(tmp_path / "cmp", backend="ray", algos=("sac",)), {"sac": TINY_ALGOS["sac"]})


@pytest.fixture(scope="module")
def ray_cluster():
    """One local Ray for the module's Ray tests: starting one, and its workers, is most of their time."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def test_ray_backend_runs_the_same_run_function(tmp_path, ray_cluster, capsys):
    cfg = tiny_config(tmp_path / "cmp", algos=("sac",), steps=200, backend="ray")
    run_compare(cfg, {"sac": SACConfig(**TINY_SAC)})
    assert "compare: 1 run on Ray (1 CPU each)" in capsys.readouterr().err
    results = json.loads((tmp_path / "cmp" / "results.json").read_text())
    assert results["execution"]["backend"] == "ray" and results["execution"]["runs"] == {"sac-seed0": "trained"}
    assert results["runs"][0]["steps_to_solve"] == 200
    assert read_steps(tmp_path / "cmp" / "runs" / "sac-seed0") == [200]


def test_sigterm_to_a_ray_compare_checkpoints_its_run_where_it_is(tmp_path, ray_cluster):
    out = tmp_path / "cmp"
    metrics = out / "runs" / "sac-seed0" / "metrics.csv"

    def terminate_after_the_first_evaluation():
        while not (metrics.exists() and len(metrics.read_text().splitlines()) > 1):
            time.sleep(0.1)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=terminate_after_the_first_evaluation, daemon=True).start()
    cfg = tiny_config(out, algos=("sac",), steps=50_000, eval_every=100, checkpoint_every=50_000, backend="ray")
    with pytest.raises(KeyboardInterrupt):
        run_compare(cfg, {"sac": SACConfig(**TINY_SAC)})
    checkpoint = load_checkpoint(find_checkpoint(out / "runs" / "sac-seed0")[0])
    assert 100 <= checkpoint.step < 50_000  # the stop's checkpoint: the run has no periodic one below 50k
    assert read_steps(out / "runs" / "sac-seed0")[-1] <= checkpoint.step


# ---------------------------------------------------------------------------- the notebook


def test_notebook_is_stored_without_outputs():
    nbformat = pytest.importorskip("nbformat")
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    code = [cell for cell in notebook.cells if cell.cell_type == "code"]
    assert code and all(not cell.outputs and cell.execution_count is None for cell in code)


def test_notebook_shows_the_table_and_the_curves_of_a_compare(compared, tmp_path, monkeypatch):
    import nbclient
    import nbformat

    # A kernel spec of this very interpreter, found first on JUPYTER_PATH: no install step, no other python.
    spec_dir = tmp_path / "jupyter" / "kernels" / "dexsac-test"
    spec_dir.mkdir(parents=True)
    argv = [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"]
    (spec_dir / "kernel.json").write_text(json.dumps({"argv": argv, "display_name": "dexsac", "language": "python"}))
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path / "jupyter"))
    monkeypatch.setenv("IPYTHONDIR", str(tmp_path / "ipython"))
    monkeypatch.setenv("DEXSAC_COMPARE_DIR", str(compared))
    monkeypatch.delenv("MPLBACKEND", raising=False)

    notebook = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(
        notebook, kernel_name="dexsac-test", timeout=120, resources={"metadata": {"path": str(NOTEBOOK.parent)}}
    )
    client.execute()
    outputs = [output for cell in notebook.cells if cell.cell_type == "code" for output in cell.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    markdown = [o["data"]["text/markdown"] for o in outputs if "text/markdown" in o.get("data", {})]
    assert any("| sac | state | 2 | 2/2 |" in text for text in markdown)  # the summary table
    assert any("| ppo | 1 | 200 |" in text for text in markdown)  # the per-run table
    assert any("image/png" in o.get("data", {}) for o in outputs)  # the curves


def test_a_setting_added_since_a_compare_was_written_reads_as_its_default(tmp_path):
    out = tmp_path / "cmp"
    cfg = tiny_config(out, algos=("sac",))
    pinned = pinned_settings(cfg, {"sac": SACConfig(**TINY_SAC)})
    check_compare_dir(out, pinned)
    saved = json.loads((out / "compare.json").read_text())
    del saved["settings"]["keep_checkpoints"], saved["algo_configs"]["sac"]["augment_pad"]  # not yet settings then
    (out / "compare.json").write_text(json.dumps(saved))
    check_compare_dir(out, pinned)  # both at their defaults: the same experiment
    with pytest.raises(DexsacError, match=r"keep_checkpoints 3 -> 5"):
        check_compare_dir(out, pinned_settings(tiny_config(out, algos=("sac",), keep_checkpoints=5),
                                               {"sac": SACConfig(**TINY_SAC)}))


class _Writes(io.RawIOBase):
    """A raw stream that records each write, as the pipe under a compare's stderr would see them."""

    def __init__(self):
        self.writes: list[bytes] = []

    def writable(self) -> bool:
        return True

    def write(self, data) -> int:
        self.writes.append(bytes(data))
        return len(data)


def test_each_stderr_line_of_a_parallel_compare_is_one_write_even_under_pythonunbuffered(monkeypatch):
    # PYTHONUNBUFFERED's stderr: no binary buffer, text written through; print() is then two writes,
    # and two workers' "stopped at step" lines interleaved on one pipe.
    raw = _Writes()
    monkeypatch.setattr(sys, "stderr", io.TextIOWrapper(raw, write_through=True))
    runner._whole_lines()
    print("dexsac: stopped at step 107, checkpoint in runs/sac-seed0/checkpoints", file=sys.stderr, flush=True)
    print("dexsac: stopped at step 153, checkpoint in runs/sac-seed1/checkpoints", file=sys.stderr, flush=True)
    assert raw.writes == [b"dexsac: stopped at step 107, checkpoint in runs/sac-seed0/checkpoints\n",
                          b"dexsac: stopped at step 153, checkpoint in runs/sac-seed1/checkpoints\n"]
