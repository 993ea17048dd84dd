"""`dexsac train | eval` from the command line: resume after SIGKILL, and one-line errors on bad input."""

from __future__ import annotations

import csv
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

from dexsac.cli import build_parser, main
from dexsac.train import latest_checkpoint, load_checkpoint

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
    killed_at = load_checkpoint(latest_checkpoint(out))["trainer"]["step"]
    assert 200 <= killed_at < 600

    second = dexsac_process(*args, "--resume")
    _, stderr = second.communicate(timeout=120)
    assert second.returncode == 0, stderr

    assert steps_in(out / "metrics.csv") == list(range(100, 601, 100))  # no gap, no duplicate
    final = load_checkpoint(latest_checkpoint(out))
    assert final["trainer"]["step"] == 600
    assert int(final["replay"]["has_next"].sum()) >= 600 - 5  # the steps before the kill are still there
    config = json.loads((out / "config.json").read_text())
    assert len(config["resumed"]) == 1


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
    assert "no checkpoint at" in one_error_line(capsys, ["eval", str(finished_run), "--checkpoint", str(tmp_path)])

    agent_file = latest_checkpoint(finished_run) / "agent.pt"
    agent_file.write_bytes(agent_file.read_bytes()[:64])
    assert "corrupt checkpoint" in one_error_line(capsys, ["eval", str(finished_run)])
    resume = ["train", "--out", str(finished_run), "--steps", "200", "--resume"]  # the saved settings
    assert "corrupt checkpoint" in one_error_line(capsys, resume)

    (finished_run / "checkpoints" / "latest").write_text("step_000000999\n")
    assert "corrupt checkpoint pointer" in one_error_line(capsys, ["eval", str(finished_run)])


def test_train_flags_come_from_the_config_dataclasses():
    args = build_parser().parse_args(
        ["train", "--lr", "1e-3", "--hidden-sizes", "64", "64", "--steps", "1e5", "--no-augment", "--eval-every", "10"]
    )
    given = vars(args)
    assert given["algo:lr"] == 1e-3 and given["algo:hidden_sizes"] == (64, 64) and given["algo:augment"] is False
    assert given["steps"] == 100_000 and given["eval_every"] == 10
    assert "seed" not in given  # absent flags stay absent, so --resume keeps the saved value
