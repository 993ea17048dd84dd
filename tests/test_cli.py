"""`dexsac train | eval | compare` from the command line: resume after SIGKILL, one-line errors on bad input."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from dexsac.cli import build_parser, main
from dexsac.rundir import find_checkpoint, load_checkpoint

TINY = ["--env", "Pendulum-v1", "--learning-starts", "100", "--batch-size", "32", "--hidden-sizes", "32", "32"]
ROOT = Path(__file__).resolve().parents[1]


def dexsac_process(*args: str) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "dexsac.cli", *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def steps_in(metrics: Path) -> list[int]:
    with open(metrics, newline="") as f:
        return [int(row["step"]) for row in csv.DictReader(f)]


def test_resume_after_sigkill_finishes_the_same_run(tmp_path):
    out = tmp_path / "run"
    args = ["train", *TINY, "--steps", "600", "--eval-every", "100", "--eval-episodes", "1", "--out", str(out)]
    args += ["--no-progress"]
    first = dexsac_process(*args)
    pointer = out / "checkpoints" / "latest"
    deadline = time.monotonic() + 60
    while not (pointer.exists() and pointer.read_text().strip() >= "step_000000200"):
        assert first.poll() is None, first.communicate()[1]
        assert time.monotonic() < deadline, "no checkpoint within 60 s"
        time.sleep(0.02)
    assert first.poll() is None, "the run ended before it could be killed"
    first.send_signal(signal.SIGKILL)
    first.wait()
    killed_at = load_checkpoint(find_checkpoint(out)[0]).step
    assert 200 <= killed_at < 600

    second = dexsac_process(*args, "--resume")
    _, stderr = second.communicate(timeout=120)
    assert second.returncode == 0, stderr

    assert steps_in(out / "metrics.csv") == list(range(100, 601, 100))  # no gap, no duplicate
    final = load_checkpoint(find_checkpoint(out)[0])
    assert final.step == 600
    assert int(final.replay["has_next"].sum()) >= 600 - 5  # the steps before the kill are still there
    config = json.loads((out / "config.json").read_text())
    assert [event["event"] for event in config["history"]] == ["created", "resumed"]


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="two workers need two cores")
def test_sigterm_to_a_compare_checkpoints_its_runs_where_they_are_and_starts_no_other(tmp_path):
    out = tmp_path / "cmp"
    proc = dexsac_process(
        "compare", "--env", "Pendulum-v1", "--steps", "50000", "--eval-every", "100", "--eval-episodes", "1",
        "--return-threshold=1e9", "--algos", "sac", "--seeds", "3", "--workers", "2", "--sac-learning-starts", "100",
        "--sac-batch-size", "32", "--sac-hidden-sizes", "32", "32", "--out", str(out),
    )  # fmt: skip
    runs = [out / "runs" / f"sac-seed{seed}" for seed in (0, 1)]
    deadline = time.monotonic() + 120
    while not all((run / "metrics.csv").exists() and steps_in(run / "metrics.csv") for run in runs):
        assert proc.poll() is None, proc.communicate()[1]
        assert time.monotonic() < deadline, "the two runs had no evaluation within 120 s"
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr
    stopped = {Path(line.split(" checkpoint in ")[1]).parent.name: int(line.split()[4].rstrip(","))
               for line in stderr.splitlines() if line.startswith("dexsac: stopped at step")}
    assert set(stopped) == {"sac-seed0", "sac-seed1"}, stderr
    for run in runs:
        assert load_checkpoint(find_checkpoint(run)[0]).step == stopped[run.name] >= 100
    assert not (out / "runs" / "sac-seed2").exists()  # the third run never started
    assert "dexsac: interrupted (rerun the same command" in stderr


def test_unknown_env_is_one_error_line_from_the_console(tmp_path):
    proc = dexsac_process("train", "--env", "NoSuchEnv-v9", "--steps", "10", "--out", str(tmp_path / "x"))
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert "Traceback" not in stderr
    assert stderr.strip().splitlines() == ["dexsac: error: unknown environment id 'NoSuchEnv-v9'"]


class NoRenderEnv(gym.Env):
    """A Box-action env with no render modes: it cannot serve pixels."""

    metadata = {"render_modes": []}
    observation_space = gym.spaces.Box(-1, 1, (2,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (1,), np.float32)

    def __init__(self, render_mode=None):
        self.render_mode = render_mode

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(2, np.float32), {}

    def step(self, action):
        return np.zeros(2, np.float32), 0.0, False, False, {}


gym.register("DexsacTestNoRender-v0", entry_point=NoRenderEnv, max_episode_steps=10)


def one_error_line(capsys, argv: list[str]) -> str:
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dexsac: error: "), err
    return lines[0]


@pytest.fixture
def finished_run(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["train", *TINY, "--steps", "120", "--learning-starts", "60", "--eval-every", "120"]
    assert main([*argv, "--eval-episodes", "1", "--out", str(out), "--no-progress"]) == 0
    capsys.readouterr()
    return out


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--steps", "0"], "--steps must be positive"),
        (["--steps", "-5"], "--steps must be positive"),
        (["--steps", "ten"], "invalid int value"),
        (["--env", "Pendulum-v2"], "did you mean Pendulum-v1"),
        (["--env", "CartPole-v1"], "Discrete actions"),
        (["--env", "DexsacTestNoRender-v0", "--obs", "pixels"], "cannot serve pixels"),
        (["--obs", "rgb"], "invalid choice"),
        (["--algo", "dqn"], "invalid choice"),
        (["--resume"], "no run in"),
    ],
)
def test_bad_train_input_is_one_error_line(capsys, tmp_path, flags, message):
    line = one_error_line(capsys, ["train", "--env", "Pendulum-v1", "--out", str(tmp_path / "r"), *flags])
    assert message in line
    assert not (tmp_path / "r" / "metrics.csv").exists()


def test_existing_run_and_bad_checkpoints_are_one_error_line(capsys, finished_run, tmp_path):
    rerun = ["train", *TINY, "--steps", "120", "--out", str(finished_run)]
    assert "already holds a run" in one_error_line(capsys, rerun)
    assert "no run in" in one_error_line(capsys, ["eval", str(tmp_path / "missing")])
    assert "no checkpoint at" in one_error_line(capsys, ["eval", str(finished_run), "--checkpoint", str(tmp_path / "x")])

    # The only checkpoint damaged: nothing to fall back to.
    agent_file = find_checkpoint(finished_run)[0] / "agent.pt"
    agent_file.write_bytes(agent_file.read_bytes()[:64])
    line = one_error_line(capsys, ["eval", str(finished_run)])
    assert "no complete checkpoint" in line and "step_000000120 is damaged: agent.pt has 64 bytes" in line
    resume = ["train", "--out", str(finished_run), "--steps", "200", "--resume"]  # the saved settings
    assert "no complete checkpoint" in one_error_line(capsys, resume)


def test_train_flags_come_from_the_config_dataclasses():
    args = build_parser().parse_args(
        ["train", "--lr", "1e-3", "--hidden-sizes", "64", "64", "--steps", "1e5", "--no-augment", "--eval-every", "10"]
    )
    given = vars(args)
    assert given["algo:lr"] == 1e-3 and given["algo:hidden_sizes"] == (64, 64) and given["algo:augment"] is False
    assert given["steps"] == 100_000 and given["eval_every"] == 10
    assert "seed" not in given  # absent flags stay absent, so --resume keeps the saved value


# ---------------------------------------------------------------------------- every flag, every wrong value

# What each setting may hold, written here independently of the code's checks: the sweep below
# gives every flag the values its kind forbids. A new setting fails the test until it is listed.
KINDS = {
    "algo": "algo", "obs": "choice", "env": "env", "env_kwargs": "options", "steps": "positive_int",
    "seed": "non_negative_int", "out": "out", "eval_every": "positive_int", "eval_episodes": "positive_int",
    "device": "choice", "resume": "bool", "image_size": "image_size", "frame_stack": "positive_int",
    "action_repeat": "positive_int", "dynamics_scale": "non_negative", "appearance_scale": "non_negative",
    "video_every": "non_negative_int", "checkpoint_every": "positive_int", "keep_checkpoints": "positive_int",
    "torch_threads": "positive_int", "vector_env": "choice", "stop_at_success": "fraction", "stop_at_return": "finite",
    "progress": "bool", "tensorboard": "bool",
    # SAC
    "lr": "positive", "batch_size": "positive_int", "hidden_sizes": "widths", "gamma": "fraction", "tau": "fraction",
    "buffer_size": "positive_int", "learning_starts": "non_negative_int", "updates_per_step": "positive",
    "init_alpha": "positive", "autotune_alpha": "bool", "target_entropy": "finite", "actor_update_every": "positive_int",
    "target_update_every": "positive_int", "encoder": "choice", "encoder_filters": "positive_int",
    "feature_dim": "non_negative_int", "actor_trunk": "bool", "target_encoder": "bool", "encoder_tau": "fraction",
    "augment": "bool", "augment_pad": "non_negative_int", "augment_colour": "unit", "augment_copies": "positive_int",
    "precision": "choice", "crossq": "bool", "crossq_actor_norm": "bool", "batch_renorm_momentum": "fraction",
    "batch_renorm_warmup": "non_negative_int", "adam_beta1": "beta",
    "n_step": "positive_int", "critic_hidden_sizes": "widths",
    # PPO
    "num_envs": "positive_int", "num_steps": "positive_int", "gae_lambda": "fraction", "anneal_lr": "bool",
    "update_epochs": "positive_int", "num_minibatches": "positive_int", "norm_adv": "bool", "clip_coef": "positive",
    "clip_vloss": "bool", "ent_coef": "non_negative", "vf_coef": "non_negative", "max_grad_norm": "positive",
    "target_kl": "positive", "normalize_obs": "bool", "normalize_reward": "bool", "init_log_std": "finite",
    # compare
    "algos": "algos", "seeds": "positive_int", "threshold": "fraction", "return_threshold": "finite",
    "stop_when_solved": "bool", "extend": "bool", "workers": "positive_int", "backend": "choice",
    "ray_address": "needs_ray",
}
NOT_A_NUMBER = ["abc"]
WRONG = {
    "positive_int": [*NOT_A_NUMBER, "1.5", "1e30", "-1", "0"],
    "non_negative_int": [*NOT_A_NUMBER, "1.5", "1e30", "-1"],
    "image_size": [*NOT_A_NUMBER, "1e30", "-1", "0", "7"],
    "positive": [*NOT_A_NUMBER, "nan", "inf", "1e400", "-1", "0"],
    "non_negative": [*NOT_A_NUMBER, "nan", "inf", "-1"],
    "fraction": [*NOT_A_NUMBER, "nan", "1e400", "-1", "0", "2"],
    "beta": [*NOT_A_NUMBER, "nan", "inf", "-1", "1"],  # [0, 1)
    "unit": [*NOT_A_NUMBER, "nan", "inf", "-1", "1.5"],  # [0, 1]
    "finite": [*NOT_A_NUMBER, "nan", "inf", "-inf"],
    "bool": ["abc"],  # given as --flag=abc: a switch takes no value
    "choice": ["bogus"],
    "algo": ["dqn"],
    "widths": [*NOT_A_NUMBER, "0", "-1", "1e30"],
    "env": ["NoSuchEnv-v0"],
    "options": ["novalue", "=3", "no_such_option=1"],
    "algos": ["dqn"],
    "needs_ray": ["10.0.0.1:6379"],  # without --backend ray
    "out": ["a file"],  # an existing file, not a directory (see flag_with)
}


def sweep(cls, skip=()) -> list[tuple[str, str]]:
    cases = []
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        assert f.name in KINDS, f"{cls.__name__}.{f.name}: add its kind to KINDS"
        cases += [(f.name, value) for value in WRONG[KINDS[f.name]]]
    return cases


def test_every_train_and_compare_flag_with_a_wrong_value_is_one_error_line(capsys, tmp_path):
    from dexsac.agents.ppo import PPOConfig
    from dexsac.agents.sac import SACConfig
    from dexsac.compare.runner import PER_RUN, CompareConfig
    from dexsac.config import TrainConfig

    a_file = tmp_path / "a-file"
    a_file.write_text("")
    out = tmp_path / "never"
    # A value the test thinks wrong but the code accepts trains one step and exits 0: the test fails, never hangs.
    train_base = ["train", "--env", "Pendulum-v1", "--steps", "1", "--eval-every", "1", "--eval-episodes", "1",
                  "--out", str(out), "--no-progress"]  # fmt: skip
    compare_base = ["compare", "--env", "Pendulum-v1", "--steps", "1", "--eval-every", "1", "--eval-episodes", "1",
                    "--seeds", "1", "--return-threshold=-1e9", "--out", str(out), "--no-tensorboard"]  # fmt: skip
    argvs = []
    for algo, cls in (("sac", TrainConfig), ("sac", SACConfig), ("ppo", PPOConfig)):
        for name, value in sweep(cls):
            argvs.append([*train_base, "--algo", algo, *flag_with(name, value, a_file)])
    for name, value in sweep(CompareConfig, skip=("train",)) + sweep(TrainConfig, skip=PER_RUN):
        argvs.append([*compare_base, *flag_with(name, value, a_file)])
    for prefix, cls in (("sac", SACConfig), ("ppo", PPOConfig)):
        for name, value in sweep(cls):
            argvs.append([*compare_base, *flag_with(name, value, a_file, prefix)])
    argvs += [[*compare_base, "--algos", "sac", "sac"], [*train_base, "--device", "cuda"]]
    assert len(argvs) > 300
    for argv in argvs:
        if argv[-1] == "cuda" and torch.cuda.is_available():
            continue
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse's own errors
            code = exc.code
        err = capsys.readouterr().err
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and lines[0].startswith("dexsac: error: "), (argv[-1], err)
        assert "Traceback" not in err
    assert not out.exists()  # nothing was written for a run that could not start


def flag_with(name: str, value: str, a_file, prefix: str | None = None) -> list[str]:
    flag = "--" + (f"{prefix}-" if prefix else "") + name.replace("_", "-")
    if KINDS[name] == "out":
        return [flag, str(a_file)]
    if KINDS[name] in ("widths", "options", "algos"):
        return [flag, value]
    return [f"{flag}={value}"]


def test_the_last_line_says_whether_the_run_solved_at_which_step_and_after_how_long(tmp_path):
    from dexsac.cli import outcome

    header = "step,wall_time_s,wall_time_total_s,eval_return,eval_success_rate,eval_final_angle_error\n"
    (tmp_path / "metrics.csv").write_text(header + "5000,60,70,-40,0.2,0.9\n10000,150,170,80,0.9,0.05\n")
    assert outcome(tmp_path, 0.8) == ("SOLVED: success 0.90 >= 0.8 at step 10,000, after 2.5 min of training"
                                       " (2.8 in all)")
    (tmp_path / "metrics.csv").write_text(header + "5000,60,70,-40,0.2,0.9\n10000,150,170,-30,0.1,0.61\n")
    assert outcome(tmp_path, None) == ("NOT SOLVED: success stayed below 0.8 to step 10,000 (best 0.20 at step 5,000, "
                                       "median final angle error 0.61 rad), after 2.5 min of training (2.8 in all)")
    (tmp_path / "metrics.csv").write_text(header + "200,6,9,-150.5,,\n")
    assert outcome(tmp_path, None) == "finished: eval return -150.5 at step 200, after 0.1 min of training (0.1 in all)"
