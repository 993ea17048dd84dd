"""The DeepMind Control Suite through dexsac (dexsac.envs.dmc): the env contract, action repeat, the CLI.

dm-control is in the test extra, so CI runs this file; without dm_control installed it skips.
"""

import csv
import json
from pathlib import Path

import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

pytest.importorskip("dm_control")

from dexsac.agents.sac import SACConfig  # noqa: E402
from dexsac.cli import main  # noqa: E402
from dexsac.envs import make_env  # noqa: E402
from dexsac.envs.dmc import PLANET_ACTION_REPEAT, parse_env_id  # noqa: E402
from dexsac.errors import DexsacError  # noqa: E402

CARTPOLE = "dmc:cartpole-swingup"  # PlaNet's action repeat 8: 125 env steps per 1000-frame episode


@pytest.fixture(scope="module")
def cartpole_pixels():
    env = make_env(CARTPOLE, "pixels", render_mode="rgb_array")
    yield env
    env.close()


def rollout(env, seed: int, actions) -> tuple[list, list]:
    obs, _ = env.reset(seed=seed)
    observations, rewards = [obs], []
    for action in actions:
        obs, reward, *_ = env.step(action)
        observations.append(obs)
        rewards.append(reward)
    return observations, rewards


@pytest.mark.parametrize("obs", ["state", "pixels"])
def test_gymnasium_env_checker_passes(obs):
    env = make_env(CARTPOLE, obs)
    try:
        check_env(env.unwrapped, skip_render_check=True)
    finally:
        env.close()


def test_ids_name_domain_and_task():
    assert parse_env_id("dmc:cartpole-swingup") == ("cartpole", "swingup")
    assert parse_env_id("dmc:ball_in_cup-catch") == ("ball_in_cup", "catch")
    assert parse_env_id("dmc:cartpole-swingup_sparse") == ("cartpole", "swingup_sparse")


@pytest.mark.parametrize("bad, suggestion", [("dmc:cartpole-swingupp", "dmc:cartpole-swingup"),
                                             ("dmc:cartpole", "dmc:cartpole-"),
                                             ("dmc:walker_walk", "dmc:walker-walk")])
def test_a_bad_id_is_one_line_naming_the_suites_tasks(bad, suggestion):
    with pytest.raises(ValueError) as caught:
        make_env(bad, "state")
    message = str(caught.value)
    assert "\n" not in message
    assert f"did you mean {suggestion}" in message
    assert "the suite's tasks:" in message
    for task in ("dmc:finger-spin", "dmc:reacher-easy", "dmc:cheetah-run", "dmc:ball_in_cup-catch"):
        assert task in message


def test_an_option_the_env_lacks_names_those_it_takes():
    with pytest.raises(ValueError, match="no option 'episode_steps'; it accepts action_repeat"):
        make_env(CARTPOLE, "state", episode_steps=10)
    with pytest.raises(ValueError, match="action_repeat must be a positive integer"):
        make_env(CARTPOLE, "state", action_repeat=0)


def test_pixels_are_uint8_84x84_with_three_frames_stacked(cartpole_pixels):
    env = cartpole_pixels
    assert env.observation_space["pixels"].shape == (84, 84, 9)
    assert env.observation_space["pixels"].dtype == np.uint8
    assert list(env.observation_space.spaces) == ["pixels"]  # the benchmark's agents see no proprioception
    first, _ = env.reset(seed=0)
    assert env.observation_space.contains(first)
    assert np.array_equal(first["pixels"][..., :3], first["pixels"][..., 6:])  # after reset: one frame in each slot
    second, *_ = env.step(np.ones(1, np.float32))
    third, *_ = env.step(np.ones(1, np.float32))
    # Oldest first: each step drops the oldest frame and appends the new one.
    assert np.array_equal(second["pixels"][..., :6], first["pixels"][..., 3:])
    assert np.array_equal(third["pixels"][..., :6], second["pixels"][..., 3:])
    assert not np.array_equal(third["pixels"][..., 6:], second["pixels"][..., 6:])  # the cart moved


def test_rgb_array_render_is_a_larger_view_for_videos(cartpole_pixels):
    env = cartpole_pixels
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    assert frame.std() > 10  # a scene, not a blank buffer
    state_env = make_env(CARTPOLE, "state")
    try:
        state_env.reset(seed=0)
        assert state_env.render() is None  # no render_mode: no frames
    finally:
        state_env.close()


def test_the_env_exposes_frame_time_model_and_data():
    env = make_env(CARTPOLE, "state")
    try:
        inner = env.unwrapped
        assert inner.dt == pytest.approx(0.01)  # one frame: cartpole's control timestep
        assert inner.frames_per_step == 8
        assert isinstance(inner.model, mujoco.MjModel) and isinstance(inner.data, mujoco.MjData)
        assert env.metadata["render_fps"] == pytest.approx(1 / 0.08)  # one video frame per env step
    finally:
        env.close()


@pytest.mark.parametrize("task", sorted(PLANET_ACTION_REPEAT))
def test_default_action_repeat_is_planets(task):
    env_id = {"cartpole": "dmc:cartpole-swingup", "finger": "dmc:finger-spin", "reacher": "dmc:reacher-easy",
              "cheetah": "dmc:cheetah-run", "walker": "dmc:walker-walk", "ball_in_cup": "dmc:ball_in_cup-catch"}[task]
    env = make_env(env_id, "state")
    try:
        expected = {"cartpole": 8, "finger": 2, "reacher": 4, "cheetah": 4, "walker": 2, "ball_in_cup": 4}[task]
        assert env.unwrapped.frames_per_step == expected
        assert env.unwrapped.episode_frames == 1000
    finally:
        env.close()


def test_action_repeat_sums_the_rewards_of_its_frames():
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (12, 1)).astype(np.float32)
    once, repeated = make_env(CARTPOLE, "state", action_repeat=1), make_env(CARTPOLE, "state", action_repeat=4)
    try:
        assert repeated.unwrapped.frames_per_step == 4 and repeated.unwrapped.dt == once.unwrapped.dt
        frames_obs, frame_rewards = rollout(once, 3, np.repeat(actions, 4, axis=0))
        step_obs, step_rewards = rollout(repeated, 3, actions)
        np.testing.assert_allclose(step_rewards, np.add.reduceat(frame_rewards, np.arange(0, 48, 4)), rtol=1e-12)
        assert max(frame_rewards) > 0  # the sums compared are not all zero
        for i in range(len(actions) + 1):  # each env step ends where its 4th frame did
            np.testing.assert_array_equal(step_obs[i], frames_obs[4 * i])
    finally:
        once.close()
        repeated.close()


@pytest.mark.parametrize("repeat, steps", [(None, 125), (3, 334)])
def test_episodes_end_by_truncation_at_1000_frames(repeat, steps):
    options = {} if repeat is None else {"action_repeat": repeat}
    env = make_env(CARTPOLE, "state", **options)
    try:
        env.reset(seed=0)
        ends = []
        for _ in range(steps):
            _, _, terminated, truncated, info = env.step(env.action_space.sample())
            ends.append((terminated, truncated))
            assert info == {}  # no success signal, nothing else
        assert ends[:-1] == [(False, False)] * (steps - 1)
        assert ends[-1] == (False, True)  # a time limit, never a termination
        assert env.unwrapped._frame == 1000  # the last of 334 steps of 3 holds one frame
        with pytest.raises(RuntimeError, match="call reset"):
            env.step(env.action_space.sample())
    finally:
        env.close()


@pytest.mark.parametrize("obs", ["state", "pixels"])
def test_reset_seed_replays_episodes_exactly(obs):
    actions = np.random.default_rng(1).uniform(-1, 1, (5, 1)).astype(np.float32)
    first, second = make_env(CARTPOLE, obs), make_env(CARTPOLE, obs)
    try:
        a_obs, a_rewards = rollout(first, 7, actions)
        rollout(first, 8, actions)  # another episode in between must not matter
        b_obs, b_rewards = rollout(first, 7, actions)
        c_obs, c_rewards = rollout(second, 7, actions)  # nor which env instance
        d_obs, _ = rollout(second, 9, actions)
    finally:
        first.close()
        second.close()

    def flat(observations):
        return [o["pixels"] if obs == "pixels" else o for o in observations]

    for other in (flat(b_obs), flat(c_obs)):
        for x, y in zip(flat(a_obs), other):
            np.testing.assert_array_equal(x, y)
    assert a_rewards == b_rewards == c_rewards
    assert not np.array_equal(flat(a_obs)[0], flat(d_obs)[0])  # another seed, another start


def test_state_observation_is_the_flattened_observation_dict():
    env = make_env(CARTPOLE, "state")
    try:
        obs, _ = env.reset(seed=0)
        raw = env.unwrapped.dm_env.task.get_observation(env.unwrapped.physics)
        assert list(raw) == ["position", "velocity"]  # cartpole's order: 3 position values, then 2 velocities
        assert obs.dtype == np.float32 and obs.shape == (5,)
        np.testing.assert_allclose(obs, np.concatenate([raw["position"], raw["velocity"]]), rtol=1e-6)
    finally:
        env.close()


def test_pixel_training_through_the_cli_counts_frames(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["train", "--algo", "sac", "--env", CARTPOLE, "--obs", "pixels", "--steps", "200", "--eval-every", "100",
            "--eval-episodes", "1", "--learning-starts", "10", "--batch-size", "8", "--out", str(out), "--no-progress"]
    assert main(argv) == 0, capsys.readouterr().err
    with open(out / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    # 8 frames an env step: the first evaluation after frame 100 is at 13 x 8 = 104, the last at the budget.
    assert [int(row["step"]) for row in rows] == [104, 200]
    assert float(rows[-1]["robot_time_s"]) == pytest.approx(200 * 0.01)  # frames x the time of one frame
    assert rows[-1]["critic_loss"] not in ("", None)  # the agent updated: pixels went through the encoder
    config = json.loads((out / "config.json").read_text())
    assert config["train"]["image_size"] == 84 and config["train"]["frame_stack"] == 3
    assert config["env"]["observation_space"] == "Dict('pixels': Box(0, 255, (84, 84, 9), uint8))"
    # Pixels alone: the run records the defaults it took, DrQ's critics and schedule and 16 filters at 84 px.
    sac = config["algo_config"]
    assert (sac["crossq"], sac["updates_per_step"], sac["init_alpha"], sac["encoder_filters"]) == (False, 1.0, 0.1, 16)


def load_benchmark():
    """benchmarks/dmc100k.py as a module (benchmarks/ is not a package)."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "dmc100k.py"
    spec = importlib.util.spec_from_file_location("dmc100k", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_published_scores_follow_the_task_names_not_the_papers_row_order():
    bench = load_benchmark()
    # The papers list finger first: DrQ's 901 is finger spin's, 759 cartpole swingup's.
    assert bench.PUBLISHED["DrQ"]["finger-spin"] == (901, 104)
    assert bench.PUBLISHED["DrQ"]["cartpole-swingup"] == (759, 92)
    assert bench.PUBLISHED["CURL"]["finger-spin"] == (767, 56)
    assert bench.PUBLISHED["SAC state"]["walker-walk"] == (891, 82)
    assert all(set(scores) == set(bench.TASKS) for scores in bench.PUBLISHED.values())


def test_benchmark_table_counts_the_goals_from_each_runs_metrics(tmp_path):
    bench = load_benchmark()
    args = bench.build_parser().parse_args(["--out", str(tmp_path), "--steps", "1000", "--seeds", "2",
                                            "--torch-threads", "3",
                                            "--tasks", "cartpole-swingup", "finger-spin", "walker-walk"])
    compares = [bench.task_compare(task, args, tmp_path) for task in args.tasks]
    # cartpole: both seeds above DrQ's 759; finger: between CURL's 767 and DrQ's 901; walker: one seed unfinished.
    finals = {"cartpole-swingup": [800, 780], "finger-spin": [850, 800], "walker-walk": [950, None]}
    columns = "step,wall_time_s,wall_time_total_s,robot_time_s,eval_return,eval_success_rate"
    for cfg in compares:
        for seed, value in enumerate(finals[Path(cfg.out).name]):
            run = Path(cfg.out) / "runs" / f"sac-seed{seed}"
            run.mkdir(parents=True)
            rows = ["500,60,90,5,100,"] + ([f"1000,120,180,10,{value},"] if value is not None else [])
            (run / "metrics.csv").write_text("\n".join([columns, *rows]) + "\n")
    moved = {"hardware": [{"torch_threads": [1, 2], "at": "2026-12-21T16:00:00+0000"}]}  # resumed on two threads
    (tmp_path / "finger-spin" / "compare.json").write_text(json.dumps(moved))
    results = bench.build_table(compares, SACConfig().resolved(bench.pixels_alone(84, 3)), workers=2)
    rows = {t["task"]: t for t in results["tasks"]}
    assert "(3 threads)" in results["machine"]  # the runs' torch threads, not this process's
    assert "(1 thread)," in bench.machine_line(1)
    cartpole = rows["cartpole-swingup"]
    assert cartpole["mean"] == pytest.approx(790) and cartpole["std"] == pytest.approx(10)
    assert cartpole["train_minutes"] == pytest.approx(2) and cartpole["total_minutes"] == pytest.approx(3)
    assert rows["walker-walk"]["finished"] == 1  # the unfinished seed is left out of the mean
    text = bench.table_markdown(results)
    assert "| cartpole-swingup | 8 | 790 ± 10 | 2/2 | 759 ± 92 | 582 ± 146 | 835 ± 22 | yes | yes | 2 / 3 |" in text
    assert "| finger-spin | 2 | 825 ± 25 | 2/2 | 901 ± 104 | 767 ± 56 | 811 ± 46 | no | yes | 2 / 3* |" in text
    assert "mix two speeds: finger-spin (torch_threads 1 -> 2 at 2026-12-21T16:00:00+0000)." in text
    assert rows["walker-walk"]["std"] is None  # one finished seed: no spread, not a std of 0
    assert "| walker-walk | 2 | 950 | 1/2 |" in text and "| - | - |" in text  # not judged until every seed is in
    assert "At or above DrQ on 1 of 2 finished tasks (goal: 4 of 6); above CURL on 2 of 2 (goal: 6 of 6)." in text
    # The settings that decide the score, as the benchmark's pixels-alone defaults resolve them.
    assert "encoder compact with 16 filters" in text and "target critics, lr 0.001, initial temperature 0.1," in text
    assert "1 update per agent step" in text and "(3 torch threads, 2 runs at a time)" in text
    twice = {**results, "sac_config": {**results["sac_config"], "updates_per_step": 2}}
    assert "2 updates per agent step" in bench.table_markdown(twice)
    bench.write_table(results, [tmp_path / "table"])
    assert (tmp_path / "table" / "table.md").read_text() == text
    png = (tmp_path / "table" / "curves.png").read_bytes()
    width, height = int.from_bytes(png[16:20], "big"), int.from_bytes(png[20:24], "big")  # the IHDR chunk
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and width > 3 * height  # three tasks: one row of three panels


def test_benchmark_adds_seeds_to_a_task_only_with_extend(tmp_path, monkeypatch):
    bench = load_benchmark()
    started = []
    monkeypatch.setattr(bench, "probe_env", lambda cfg: None)
    monkeypatch.setattr(bench, "run_local", lambda specs, *rest: started.append(sorted(specs)))

    def run(*flags):
        args = bench.build_parser().parse_args(["--out", str(tmp_path), "--tasks", "cartpole-swingup", *flags])
        return bench.run_all([bench.task_compare("cartpole-swingup", args, tmp_path)], SACConfig(), workers=1)

    run("--seeds", "2")
    with pytest.raises(DexsacError, match="seeds 2 -> 3.*--extend"):
        run("--seeds", "3")
    run("--seeds", "3", "--extend")
    assert started == [["cartpole-swingup seed 0", "cartpole-swingup seed 1"],
                       ["cartpole-swingup seed 0", "cartpole-swingup seed 1", "cartpole-swingup seed 2"]]
    saved = json.loads((tmp_path / "cartpole-swingup" / "compare.json").read_text())
    assert saved["settings"]["seeds"] == 3 and saved["extended"][0]["from_seeds"] == 2


def test_benchmark_trains_a_later_seed_alone_with_only_seeds(tmp_path, monkeypatch, capsys):
    bench = load_benchmark()
    started, compared = [], []
    monkeypatch.setattr(bench, "probe_env", lambda cfg: None)
    monkeypatch.setattr(bench, "run_local", lambda specs, *rest: started.append(sorted(specs)))
    monkeypatch.setattr(bench, "run_compare", lambda cfg, *rest: compared.append(Path(cfg.out).name))
    tasks = ["--tasks", "reacher-easy", "ball_in_cup-catch"]
    assert bench.main(["--out", str(tmp_path), *tasks, "--seeds", "2", "--only-seeds", "1"]) == 0
    assert started == [["ball_in_cup-catch seed 1", "reacher-easy seed 1"]]  # seed 0 neither trained nor reused
    assert compared == []  # the compare's report would train seed 0
    assert "| reacher-easy | 4 | - | 0/2 |" in (tmp_path / "table.md").read_text()
    # Seed 0 later, then the whole: the pinned seeds are 2 throughout, so no --extend is asked for.
    assert bench.main(["--out", str(tmp_path), *tasks, "--seeds", "2", "--only-seeds", "0"]) == 0
    assert bench.main(["--out", str(tmp_path), *tasks, "--seeds", "2"]) == 0
    assert started[1:] == [["ball_in_cup-catch seed 0", "reacher-easy seed 0"],
                           ["ball_in_cup-catch seed 0", "ball_in_cup-catch seed 1", "reacher-easy seed 0",
                            "reacher-easy seed 1"]]
    assert compared == ["reacher-easy", "ball_in_cup-catch"]
    assert bench.main(["--out", str(tmp_path), *tasks, "--seeds", "2", "--only-seeds", "2"]) == 2
    assert "--only-seeds takes seeds 0 .. 1 of --seeds 2" in capsys.readouterr().err
    assert len(started) == 3  # the bad seed trained nothing
    assert bench.main(["--out", str(tmp_path), "--tasks", "reacher-easy", "--seeds", "2", "--only-seeds", "1"]) == 0
    assert "dmc100k: 1 run, 1 at a time" in capsys.readouterr().err


def test_benchmark_table_keeps_the_tasks_an_earlier_command_ran_with_the_same_settings(tmp_path, monkeypatch):
    bench = load_benchmark()
    monkeypatch.setattr(bench, "probe_env", lambda cfg: None)
    monkeypatch.setattr(bench, "run_local", lambda specs, *rest: None)
    monkeypatch.setattr(bench, "run_compare", lambda cfg, *rest: None)

    def tasks_in_table(*flags):
        assert bench.main(["--out", str(tmp_path), "--seeds", "2", *flags]) == 0
        return [row["task"] for row in json.loads((tmp_path / "results.json").read_text())["tasks"]]

    assert tasks_in_table("--tasks", "reacher-easy") == ["reacher-easy"]
    assert tasks_in_table("--tasks", "ball_in_cup-catch", "cartpole-swingup") == [
        "cartpole-swingup", "reacher-easy", "ball_in_cup-catch"]  # TASKS order, whatever the flags' order
    # Other settings in the same OUT: the table is theirs alone, not a mix under one header.
    assert tasks_in_table("--tasks", "cheetah-run", "--n-step", "1") == ["cheetah-run"]
    assert tasks_in_table("--tasks", "reacher-easy", "--table-only") == [
        "cartpole-swingup", "reacher-easy", "ball_in_cup-catch"]


def test_benchmark_from_state_reports_the_iqm_of_five_seeds_and_keeps_the_pixel_table(tmp_path, monkeypatch):
    bench = load_benchmark()
    monkeypatch.setattr(bench, "RESULTS", tmp_path / "pixel-table")  # where the full pixel benchmark writes
    monkeypatch.setattr(bench, "probe_env", lambda cfg: None)
    out = tmp_path / "state"
    columns = "step,wall_time_s,wall_time_total_s,robot_time_s,eval_return,eval_success_rate"
    finals = [100, 500, 520, 540, 900]  # IQM: the middle 3 of 5 (numpy's interpolated quartiles)
    for task in bench.TASKS:
        for seed, value in enumerate(finals):
            run = out / task / "runs" / f"sac-seed{seed}"
            run.mkdir(parents=True)
            (run / "metrics.csv").write_text(f"{columns}\n100000,60,90,5,{value},\n")
    # --table-only trains nothing; all six tasks at 100k would be the full benchmark, were it from pixels.
    assert bench.main(["--obs", "state", "--seeds", "5", "--out", str(out), "--table-only"]) == 0
    text = (out / "table.md").read_text()
    assert text.startswith("# State SAC on the DeepMind Control Suite at 100k env steps")
    assert "from the flattened state observation (no encoder)" in text and "random shift" not in text
    # State's defaults are SAC's from state, not the pixels-alone ones: CrossQ critics, temperature 1.
    assert "CrossQ critics" in text and "initial temperature 1," in text and "3-step returns" in text
    cell = f"| finger-spin | 2 | 512 ± {np.std(finals):.0f}; IQM 520 ["
    assert cell in text
    results = json.loads((out / "results.json").read_text())
    assert results["settings"]["obs"] == "state"
    finger = next(t for t in results["tasks"] if t["task"] == "finger-spin")
    low, high = finger["iqm_ci95"]
    assert finger["iqm"] == pytest.approx(520) and low <= 520 <= high and low >= 100 and high <= 900
    assert not (tmp_path / "pixel-table").exists()  # the state table never replaces the pixel one
    assert bench.main(["--obs", "state", "--cost"]) == 2  # --cost times pixel updates only
