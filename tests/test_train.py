"""The training loop: run-directory contents, seeding, checkpoints, resume and its metrics bookkeeping."""

from __future__ import annotations

import csv
import dataclasses
import json
import shutil
import signal

import gymnasium as gym
import numpy as np
import pytest

from dexsac.agents.sac import SACConfig
from dexsac.config import TrainConfig, load_run_config
from dexsac.errors import DexsacError
from dexsac.evaluate import evaluate_run
from dexsac.rundir import MetricsLog, find_checkpoint, load_checkpoint
from dexsac.train import METRIC_COLUMNS, train


def latest(run_dir):
    return find_checkpoint(run_dir)[0]

CONTRACT_COLUMNS = ["step", "wall_time_s", "robot_time_s", "eval_return", "eval_success_rate", "alpha", "steps_per_s"]


def tiny(out, steps=300, **overrides) -> tuple[TrainConfig, SACConfig]:
    cfg = dict(env="Pendulum-v1", steps=steps, eval_every=100, eval_episodes=1, out=str(out), progress=False)
    cfg.update({k: v for k, v in overrides.items() if k in TrainConfig.__dataclass_fields__})
    sac = dict(learning_starts=100, batch_size=32, hidden_sizes=(32, 32))
    sac.update({k: v for k, v in overrides.items() if k in SACConfig.__dataclass_fields__})
    return TrainConfig(**cfg), SACConfig(**sac)


def read_metrics(run_dir) -> list[dict[str, str]]:
    with open(run_dir / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "pendulum"
    train(*tiny(out))
    return out


def test_run_writes_config_metrics_and_checkpoints(run_dir):
    config = json.loads((run_dir / "config.json").read_text())
    assert config["train"]["env"] == "Pendulum-v1" and config["train"]["seed"] == 0
    assert config["algo"] == "sac" and config["algo_config"]["batch_size"] == 32
    assert config["env"]["dt"] == pytest.approx(0.05)
    assert set(config["versions"]) >= {"dexsac", "torch", "mujoco", "gymnasium", "numpy", "python"}

    rows = read_metrics(run_dir)
    assert [int(r["step"]) for r in rows] == [100, 200, 300]
    assert set(CONTRACT_COLUMNS) <= set(rows[0]) and set(METRIC_COLUMNS) <= set(rows[0])
    for row in rows:
        assert float(row["robot_time_s"]) == pytest.approx(int(row["step"]) * 0.05)
        assert row["eval_success_rate"] == ""  # Pendulum has no notion of success
        assert 0 < float(row["wall_time_s"]) <= float(row["wall_time_total_s"])
    assert float(rows[-1]["critic_loss"]) > 0 and 0 < float(rows[-1]["alpha"]) <= 1

    newest = latest(run_dir)
    assert newest.name == "step_000000300" and (newest / "replay.npz").exists()
    older = run_dir / "checkpoints" / "step_000000100"
    assert (older / "agent.pt").exists() and not (older / "replay.npz").exists()  # the buffer is kept once
    ckpt = load_checkpoint(newest)
    assert ckpt.step == 300 and ckpt.trainer["train_episodes"] == 1  # 200-step episodes


def test_eval_of_final_checkpoint_reproduces_last_metrics_row(run_dir):
    result = evaluate_run(run_dir)
    assert result["step"] == 300 and result["episodes"] == 1
    assert result["mean_return"] == pytest.approx(float(read_metrics(run_dir)[-1]["eval_return"]), abs=1e-6)


def test_same_seed_same_run(tmp_path):
    returns = []
    for name in ("a", "b"):
        train(*tiny(tmp_path / name, steps=150, eval_every=150))
        returns.append([r["eval_return"] for r in read_metrics(tmp_path / name)])
    assert returns[0] == returns[1]


def test_existing_run_is_not_overwritten(run_dir):
    with pytest.raises(DexsacError, match="already holds a run.*--resume"):
        train(*tiny(run_dir))


def test_resume_without_a_run_is_a_clear_error_and_makes_no_directory(tmp_path):
    with pytest.raises(DexsacError, match="no run in"):
        train(*tiny(tmp_path / "nothing", resume=True))
    assert not (tmp_path / "nothing").exists()


def test_resume_with_changed_settings_is_refused(run_dir, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    with pytest.raises(DexsacError, match="batch_size 32 -> 64"):
        train(*tiny(copy, steps=400, resume=True, batch_size=64))


def test_a_run_of_another_format_is_refused_in_one_line(run_dir, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    config = json.loads((copy / "config.json").read_text())
    (copy / "config.json").write_text(json.dumps({**config, "format_version": 0, "dexsac": "0.0.9"}))
    with pytest.raises(DexsacError, match=r"written by dexsac 0.0.9 \(run format 0\); this is dexsac .* \(run format 1\)"):
        load_run_config(copy)


def test_resume_continues_and_recomputes_rows_past_the_checkpoint(run_dir, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    # A run killed after writing the row of step 400 but before its checkpoint left this behind:
    with open(copy / "metrics.csv", "a") as f:
        f.write("400,1.0,1.0,20.0,-9999.0\n")
    train(*tiny(copy, steps=500, resume=True))
    rows = read_metrics(copy)
    assert [int(r["step"]) for r in rows] == [100, 200, 300, 400, 500]
    assert float(rows[3]["eval_return"]) != -9999.0
    assert float(rows[3]["wall_time_s"]) > float(rows[2]["wall_time_s"])  # elapsed time carried over
    ckpt = load_checkpoint(latest(copy))
    assert ckpt.step == 500
    # The buffer grew to the longer run and kept what came before the resume (minus the slots
    # that episode-final observations take once it is full).
    has_next = ckpt.replay["has_next"]
    assert len(has_next) == 500 and int(has_next.sum()) >= 500 - 5
    assert json.loads((copy / "config.json").read_text())["train"]["steps"] == 500


def test_metrics_log_drops_a_row_cut_short_by_a_kill(tmp_path):
    log = MetricsLog(tmp_path / "metrics.csv", METRIC_COLUMNS)
    log.append({"step": 100, "eval_return": -1.5})
    log.append({"step": 200, "eval_return": -1.0})
    with open(tmp_path / "metrics.csv", "a") as f:
        f.write("3")  # the first byte of a row for step 300
    reread = MetricsLog(tmp_path / "metrics.csv", METRIC_COLUMNS)
    assert [r["step"] for r in reread.rows] == ["100", "200"]
    reread.keep_until(100)
    assert [r["step"] for r in MetricsLog(tmp_path / "metrics.csv", METRIC_COLUMNS).rows] == ["100"]


def test_new_metric_columns_rewrite_the_header(tmp_path):
    log = MetricsLog(tmp_path / "metrics.csv", METRIC_COLUMNS)
    log.append({"step": 100, "eval_return": -1.5})
    log.append({"step": 200, "eval_return": -1.0, "new_loss": 0.25})
    rows = read_metrics(tmp_path)
    assert rows[0]["new_loss"] == "" and float(rows[1]["new_loss"]) == 0.25


def test_bad_settings_are_value_errors(tmp_path):
    for bad in ({"steps": 0}, {"steps": -3}, {"eval_every": 0}, {"video_every": -1}, {"seed": -1}):
        with pytest.raises(ValueError):
            tiny(tmp_path / "x", **bad)[0].validate()
    assert not list(tmp_path.iterdir())  # validation comes before anything is written


def test_ppo_runs_through_the_same_loop_and_learns_once_per_rollout(tmp_path):
    from dexsac.agents.ppo import PPOConfig

    out = tmp_path / "ppo"
    cfg = TrainConfig(
        algo="ppo", env="InvertedPendulum-v5", steps=700, eval_every=250, eval_episodes=1, out=str(out), progress=False
    )
    ppo = PPOConfig(num_steps=128, num_minibatches=4, update_epochs=2)
    train(cfg, ppo)
    rows = read_metrics(out)
    assert [int(r["step"]) for r in rows] == [250, 500, 700]
    assert all(float(r["policy_loss"]) == float(r["policy_loss"]) for r in rows)  # finite, present
    # Rollouts of 128 steps: five full ones, then the run's last 60 steps: six updates in 700 steps.
    assert load_checkpoint(latest(out)).agent["num_updates"] == 6

    train(dataclasses.replace(cfg, steps=1000, resume=True), ppo)
    assert [int(r["step"]) for r in read_metrics(out)] == [250, 500, 700, 750, 1000]


class _AlwaysSucceeds(gym.Env):
    """A 10-step episode that reports success at every step: the stop rule's trigger."""

    observation_space = gym.spaces.Box(-1, 1, (3,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (2,), np.float32)

    def __init__(self, render_mode=None):
        self.render_mode = render_mode

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(3, np.float32), {"is_success": True}

    def step(self, action):
        self.t += 1
        return np.zeros(3, np.float32), 0.0, False, self.t >= 10, {"is_success": True}


def test_stop_at_success_ends_the_run_at_the_first_solving_evaluation(tmp_path):
    if "dexsac-test/AlwaysSucceeds-v0" not in gym.registry:
        gym.register("dexsac-test/AlwaysSucceeds-v0", entry_point=_AlwaysSucceeds)
    out = tmp_path / "stop"
    cfg, sac = tiny(out, steps=1000, env="dexsac-test/AlwaysSucceeds-v0", stop_at_success=0.8, learning_starts=50)
    train(cfg, sac)
    assert [int(r["step"]) for r in read_metrics(out)] == [100]
    ckpt = load_checkpoint(latest(out), with_replay=False)
    assert ckpt.step == 100 and ckpt.trainer["stopped"]

    train(dataclasses.replace(cfg, resume=True), sac)  # already solved: nothing more to do
    assert [int(r["step"]) for r in read_metrics(out)] == [100]

    # Without the stop rule the same run continues to its budget.
    train(dataclasses.replace(cfg, resume=True, stop_at_success=None, steps=300), sac)
    assert [int(r["step"]) for r in read_metrics(out)] == [100, 200, 300]


def _signal_on_observe(monkeypatch, signals: dict[int, int]) -> None:
    """The process signals itself from inside the loop as the agent observes transition k (signals[k]: one or more)."""
    import os

    from dexsac.agents.sac import SAC

    observe, seen = SAC.observe, [0]

    def observing(self, *args, **kwargs):
        observe(self, *args, **kwargs)
        seen[0] += 1
        for signum in np.atleast_1d(signals.get(seen[0], [])):
            os.kill(os.getpid(), int(signum))  # handled before os.kill returns, when it signals its own process

    monkeypatch.setattr(SAC, "observe", observing)


@pytest.mark.parametrize("stop", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_stop_signal_ends_the_step_with_a_checkpoint_there_and_resume_loses_nothing(tmp_path, monkeypatch, stop):
    out = tmp_path / "run"
    before = signal.getsignal(stop)
    _signal_on_observe(monkeypatch, {250: stop})
    with pytest.raises(KeyboardInterrupt):
        train(*tiny(out, steps=400))
    assert signal.getsignal(stop) is before  # the loop's handler is gone with it
    ckpt = load_checkpoint(latest(out))
    assert ckpt.step == 250  # the step the signal came in, not the last scheduled checkpoint (200)
    assert int(ckpt.replay["has_next"].sum()) >= 250 - 2  # every transition so far (episode ends aside)
    assert [int(r["step"]) for r in read_metrics(out)] == [100, 200]

    monkeypatch.undo()
    train(*tiny(out, steps=400, resume=True))
    assert [int(r["step"]) for r in read_metrics(out)] == [100, 200, 300, 400]
    final = load_checkpoint(latest(out))
    assert final.step == 400 and int(final.replay["has_next"].sum()) >= 400 - 3


def test_a_second_ctrl_c_stops_at_once_without_a_checkpoint(tmp_path, monkeypatch):
    out = tmp_path / "run"
    _signal_on_observe(monkeypatch, {250: [signal.SIGINT, signal.SIGINT]})
    with pytest.raises(KeyboardInterrupt):
        train(*tiny(out, steps=400))
    assert load_checkpoint(latest(out)).step == 200  # the scheduled one: the second Ctrl-C came before the stop's
