"""robosuite through dexsac: the adapter's contract and options, the ValveTurn task and its scripted push,
SAC training, `--env-kwargs` end to end, and evaluation videos.

Runs in the robosuite venv (.venv-robosuite, README "robosuite"); the core suite, without robosuite,
skips this file.
"""

import json
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("robosuite")

from dexsac.envs import make_env  # noqa: E402
from dexsac.envs import robosuite_env  # noqa: E402
from dexsac.envs.robosuite_env import parse_env_id  # noqa: E402
from dexsac.envs.robosuite_options import controller_configs  # noqa: E402
from dexsac.envs.robosuite_valve import ScriptedPush  # noqa: E402
from dexsac.envs.robosuite_valve_demo import run_scripted  # noqa: E402
from dexsac.envs.valve import SUCCESS_THRESHOLD  # noqa: E402


@pytest.fixture(scope="module")
def door_pixels():
    env = make_env("robosuite:Door", "pixels", image_size=32, frame_stack=2, render_mode="rgb_array", horizon=20)
    yield env
    env.close()


@pytest.fixture(scope="module")
def valve_state():
    env = make_env("robosuite:ValveTurn:PandaDexRH", "state")
    yield env
    env.close()


def test_ids_name_task_and_robots_with_panda_by_default():
    assert parse_env_id("robosuite:Door") == ("Door", ["Panda"])
    assert parse_env_id("robosuite:ValveTurn:PandaDexRH") == ("ValveTurn", ["PandaDexRH"])
    assert parse_env_id("robosuite:TwoArmLift:Panda+Sawyer") == ("TwoArmLift", ["Panda", "Sawyer"])
    for bad in ("robosuite:", "robosuite:Door:", "robosuite:a:b:c"):
        with pytest.raises(ValueError, match="robosuite id"):
            parse_env_id(bad)


def test_unknown_task_or_robot_is_a_value_error_with_a_suggestion():
    with pytest.raises(ValueError, match="did you mean Door"):
        make_env("robosuite:Dor")
    with pytest.raises(ValueError, match="unknown robosuite robot"):
        make_env("robosuite:Lift:Pandaa")


def test_pixel_spaces_uint8_images_of_the_requested_size_and_proprio(door_pixels):
    env = door_pixels
    assert env.observation_space["pixels"].shape == (32, 32, 6)  # 3 channels x 2 stacked frames
    assert env.observation_space["pixels"].dtype == np.uint8
    assert env.observation_space["proprio"].shape == (50,)  # Panda's robot0_proprio-state
    assert env.action_space.shape == (7,)
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert obs["pixels"].dtype == np.uint8 and obs["proprio"].dtype == np.float32
    assert np.array_equal(obs["pixels"][..., :3], obs["pixels"][..., 3:])  # after reset: one frame in every slot
    obs, *_ = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)
    assert env.unwrapped.dt == pytest.approx(0.05)  # 1 / control_freq (20 Hz)
    assert env.unwrapped.model.nq == env.unwrapped.data.qpos.size > 0
    assert env.render().shape == (360, 480, 3)


def test_state_obs_is_proprio_then_object_state():
    env = make_env("robosuite:Lift", "state", horizon=5)
    raw = env.unwrapped.robosuite_env.observation_spec()
    obs, _ = env.reset(seed=0)
    proprio, objects = raw["robot0_proprio-state"], raw["object-state"]
    assert env.observation_space.shape == (proprio.size + objects.size,) and obs.dtype == np.float32
    raw = env.unwrapped.robosuite_env._get_observations(force_update=True)
    np.testing.assert_allclose(obs, np.concatenate([raw["robot0_proprio-state"], raw["object-state"]]), rtol=1e-6)
    env.close()


def _project(model, data, camera: str, point: np.ndarray, size: int) -> tuple[int, int]:
    """(row, col) of a world point in an upright image (row 0 at the top) of a MuJoCo camera."""
    cam = model.camera(camera).id
    rel = data.cam_xmat[cam].reshape(3, 3).T @ (point - data.cam_xpos[cam])  # camera frame: x right, y up, -z ahead
    focal = size / 2 / np.tan(np.deg2rad(model.cam_fovy[cam]) / 2)
    return int(round(size / 2 - focal * rel[1] / -rel[2])), int(round(size / 2 + focal * rel[0] / -rel[2]))


def test_pixels_are_upright_the_red_cube_appears_where_the_camera_projects_it():
    from robosuite.utils.placement_samplers import UniformRandomSampler

    # The cube near the table's front right corner: low and to one side in agentview, far from its mirror image.
    corner = UniformRandomSampler(
        name="ObjectSampler", x_range=[0.25, 0.25], y_range=[0.2, 0.2], rotation=0.0, reference_pos=(0, 0, 0.8),
        z_offset=0.01, ensure_object_boundary_in_range=False,
    )
    env = make_env("robosuite:Lift", "pixels", image_size=64, horizon=5, placement_initializer=corner)
    obs, _ = env.reset(seed=0)
    rs = env.unwrapped.robosuite_env
    cube = rs.sim.data.body_xpos[rs.cube_body_id]
    row, col = _project(env.unwrapped.model, env.unwrapped.data, "agentview", cube, 64)
    image = obs["pixels"].astype(float)
    redness = image[..., 0] - image[..., 1:].mean(axis=-1)

    def around(r, c):
        return redness[max(r - 2, 0) : r + 3, max(c - 2, 0) : c + 3].max()

    assert row > 40, row  # well below the middle row: its mirror image is far away
    assert around(row, col) > 60, "the cube is not where the camera sees it"
    assert around(63 - row, col) < 30, "the image is upside down"
    raw = rs._get_observations(force_update=True)["agentview_image"]  # robosuite's own, OpenGL rows
    np.testing.assert_array_equal(obs["pixels"], raw[::-1])
    env.close()


def test_each_env_renders_its_own_camera_when_several_are_alive():
    # the trainer keeps a training and an evaluation env; robosuite alone would render the first
    # env's camera in the GL context of the env made last
    first = make_env("robosuite:Lift", "pixels", image_size=32, horizon=5)
    before, _ = first.reset(seed=0)
    second = make_env("robosuite:Door", "pixels", image_size=32, horizon=5)
    second.reset(seed=0)
    after, _ = first.reset(seed=0)
    np.testing.assert_array_equal(before["pixels"], after["pixels"])
    first.close()
    second.close()


def test_the_horizon_is_a_truncation_never_a_termination(door_pixels):
    env = door_pixels
    env.reset(seed=0)
    for step in range(1, env.unwrapped.horizon + 1):
        _, _, terminated, truncated, _ = env.step(np.zeros(7))
        assert not terminated
        assert truncated == (step == 20)


def test_is_success_is_in_every_info(door_pixels):
    env = door_pixels
    _, info = env.reset(seed=0)
    assert info["is_success"] is False
    _, _, _, _, info = env.step(np.zeros(7))
    assert info["is_success"] == env.unwrapped.robosuite_env._check_success()


def _rollout(env, seed: int, steps: int = 8) -> list[np.ndarray]:
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, *env.action_space.shape))
    obs, _ = env.reset(seed=seed)
    trajectory = [obs]
    for action in actions:
        obs, *_ = env.step(action)
        trajectory.append(obs)
    return trajectory


def test_reset_seed_replays_an_episode_exactly_including_robosuite_global_numpy_noise():
    # Door randomises the door's placement and the arm's joints (env.rng); observation noise is drawn
    # from numpy's global generator inside robosuite: both must follow reset(seed=...).
    from robosuite.utils.observables import create_gaussian_noise_corrupter

    def make():
        env = make_env("robosuite:Door", "state", horizon=50)
        env.unwrapped.robosuite_env.modify_observable(
            "robot0_joint_pos", "corrupter", create_gaussian_noise_corrupter(mean=0.0, std=0.01)
        )
        return env

    first, second = make(), make()
    np.random.seed(123)
    caller_state = np.random.get_state()[1].copy()
    reference = _rollout(first, seed=7)
    _rollout(first, seed=8)  # another episode in between must not matter
    for a, b in zip(reference, _rollout(first, seed=7)):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(reference, _rollout(second, seed=7)):  # nor which env instance runs it
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(reference[0], _rollout(second, seed=8)[0])
    np.testing.assert_array_equal(np.random.get_state()[1], caller_state)  # the caller's global stream untouched
    first.close()
    second.close()


def test_fast_render_turns_shadows_multisampling_and_reflections_off(door_pixels):
    import mujoco

    quality = door_pixels.unwrapped.model.vis.quality
    assert quality.shadowsize == 0 and quality.offsamples == 0
    context = door_pixels.unwrapped.robosuite_env.sim._render_context_offscreen
    assert context.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] == 0
    env = make_env("robosuite:Lift", "pixels", fast_render=False, horizon=5)
    assert env.unwrapped.model.vis.quality.shadowsize > 0
    env.close()


def test_valve_turn_builds_for_the_dexterous_hand_and_starts_at_zero_with_target_pi(valve_state):
    env = valve_state
    assert env.action_space.shape == (12,)  # Panda OSC_POSE (6) + Inspire hand (6)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert info["valve_angle"] == pytest.approx(0.0)
    assert abs(info["angle_error"]) == pytest.approx(np.pi)
    assert info["is_success"] is False
    assert env.unwrapped.horizon == 200


def test_valve_success_is_dexsacs_wrapped_error_below_threshold(valve_state):
    env = valve_state
    env.reset(seed=0)
    rs = env.unwrapped.robosuite_env
    for angle, success in ((np.pi - 0.5 * SUCCESS_THRESHOLD, True), (-np.pi + 0.5 * SUCCESS_THRESHOLD, True),
                           (np.pi - 2 * SUCCESS_THRESHOLD, False)):
        rs.sim.data.qpos[rs.valve_qpos_addr] = angle
        rs.sim.forward()
        assert rs._check_success() is success
        assert env.unwrapped._info()["is_success"] is success


# Random starts with a long way to go, either way round (errors +2.52, -2.47 and -2.58 rad).
@pytest.mark.parametrize("robot, start, seeds", [("PandaDexRH", "fixed", [0]), ("PandaDexRH", "random", [0, 5]),
                                                 ("Panda", "random", [9])])
def test_the_scripted_push_turns_the_valve_to_its_target_and_leaves_it_there(robot, start, seeds):
    for seed in seeds:
        row = run_scripted(robot, start, episodes=1, seed=seed)[0]
        assert row["steps"] == 200  # the whole episode: success is read at its end
        assert row["success"] and abs(row["final_error"]) < SUCCESS_THRESHOLD, row
        assert abs(row["start_error"]) > 2.4  # it had a long way to turn
        assert row["first_success_step"] < 180


def test_the_scripted_push_refuses_an_arm_controller_without_osc_deltas():
    env = make_env("robosuite:ValveTurn:Panda", "state", controller="JOINT_POSITION", horizon=5)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="OSC delta"):
        ScriptedPush(env.unwrapped.robosuite_env)
    env.close()


def test_the_task_module_never_imports_the_adapter():
    # robosuite_env imports robosuite_valve (to register ValveTurn); the reverse would be a cycle
    code = ("import sys, dexsac.envs.robosuite_valve, dexsac.envs.robosuite_import; "
            "assert 'dexsac.envs.robosuite_env' not in sys.modules, 'robosuite_valve imported the adapter'")
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)


# ---------------------------------------------------------------------------- options


def test_an_unknown_option_is_one_error_naming_the_accepted_keys():
    with pytest.raises(ValueError) as info:
        make_env("robosuite:Lift", "state", horizn=200)
    message = str(info.value)
    assert "\n" not in message and "robosuite:Lift:Panda has no option 'horizn'" in message
    assert "did you mean horizon?" in message
    accepted = message.split("it accepts ")[1].split(", ")
    for key in ("horizon", "camera_names", "controller", "reward_scale", "placement_initializer", "fast_render"):
        assert key in accepted  # the adapter's own, then Lift's __init__ (robosuite.make passes those on)
    assert "use_camera_obs" not in accepted  # the adapter sets it from the obs mode
    with pytest.raises(ValueError, match="no option 'table_friction'.*start, target_angle"):
        make_env("robosuite:ValveTurn:PandaDexRH", "state", table_friction=1.0)  # Lift's, not ValveTurn's
    with pytest.raises(ValueError, match="'use_camera_obs' is dexsac's to set"):
        make_env("robosuite:Lift", "state", use_camera_obs=True)


def test_controller_names_an_arm_controller_and_keeps_each_robots_gripper():
    from robosuite.controllers import load_composite_controller_config

    env = make_env("robosuite:Lift", "state", controller="OSC_POSITION", horizon=5)
    assert env.action_space.shape == (4,)  # 3 position deltas + the gripper, against OSC_POSE's 6 + 1
    controller = env.unwrapped.robosuite_env.robots[0].part_controllers["right"]
    assert type(controller).__name__ == "OperationalSpaceController" and len(controller.output_max) == 3
    env.close()
    dex = controller_configs("OSC_POSITION", ["PandaDexRH"])["body_parts"]["right"]
    assert dex["type"] == "OSC_POSITION"
    assert dex["gripper"] == load_composite_controller_config(robot="PandaDexRH")["body_parts"]["right"]["gripper"]
    both = controller_configs("OSC_POSE", ["Panda", "Sawyer"])
    assert isinstance(both, list) and len(both) == 2
    with pytest.raises(ValueError, match="unknown controller 'OSC'.*OSC_POSITION.*BASIC"):
        make_env("robosuite:Lift", "state", controller="OSC")
    with pytest.raises(ValueError, match="controller or controller_configs, not both"):
        make_env("robosuite:Lift", "state", controller="OSC_POSE", controller_configs={})


def one_error_line(capsys, argv: list[str]) -> str:
    from dexsac.cli import main

    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("dexsac: error: "), err
    return lines[0]


def test_an_unknown_option_on_the_command_line_is_one_error_line_and_writes_nothing(capsys, tmp_path):
    out = tmp_path / "run"
    line = one_error_line(capsys, ["train", "--env", "robosuite:Lift", "--steps", "10", "--out", str(out),
                                   "--no-progress", "--env-kwargs", "horizn=200"])
    assert "has no option 'horizn'" in line and "horizon" in line.split("it accepts ")[1]
    assert not out.exists()


def test_sac_trains_from_pixels_on_robosuite_lift(tmp_path, monkeypatch):
    import json

    from dexsac.agents.sac import SACConfig
    from dexsac.train import TrainConfig, train

    monkeypatch.setattr(robosuite_env, "DEFAULT_HORIZON", 100)  # short episodes: the smoke run sees a few
    cfg = TrainConfig(
        env="robosuite:Lift", obs="pixels", steps=300, image_size=32, eval_every=300, eval_episodes=1,
        out=str(tmp_path / "run"), progress=False, tensorboard=False,
    )
    sac = SACConfig(batch_size=32, learning_starts=100, buffer_size=1000, hidden_sizes=(64, 64), feature_dim=32)
    run_dir = train(cfg, sac)
    rows = (run_dir / "metrics.csv").read_text().splitlines()
    header, last = rows[0].split(","), dict(zip(rows[0].split(","), rows[-1].split(",")))
    assert int(last["step"]) == 300 and last["eval_success_rate"] != "" and float(last["critic_loss"]) >= 0
    assert "alpha" in header
    config = json.loads((run_dir / "config.json").read_text())
    assert config["env"]["id"] == "robosuite:Lift" and config["env"]["dt"] == pytest.approx(0.05)


# ---------------------------------------------------------------------------- --env-kwargs end to end, and videos

CAMERAS = ["agentview", "robot0_eye_in_hand"]
OPTIONS = ["horizon=20", f"camera_names={json.dumps(CAMERAS)}", "controller=OSC_POSITION"]
TINY_SAC = ["--learning-starts", "10", "--batch-size", "8", "--hidden-sizes", "16", "16", "--feature-dim", "16",
            "--eval-every", "20", "--eval-episodes", "1", "--no-progress", "--no-tensorboard"]


@pytest.fixture(scope="module")
def lift_run(tmp_path_factory):
    """A 20-step pixel run on Lift with the issue's options (shorter horizon), then resumed to 40 steps."""
    from dexsac.cli import main

    out = tmp_path_factory.mktemp("lift") / "run"
    argv = ["train", "--env", "robosuite:Lift", "--obs", "pixels", "--image-size", "32", "--out", str(out)]
    assert main([*argv, "--steps", "20", *TINY_SAC, "--env-kwargs", *OPTIONS]) == 0
    assert main(["train", "--out", str(out), "--resume", "--steps", "40", "--no-progress"]) == 0
    return out


def test_env_kwargs_reach_robosuite_and_config_json_and_resume_reuses_them(lift_run):
    config = json.loads((lift_run / "config.json").read_text())
    assert config["train"]["env_kwargs"] == {"horizon": 20, "camera_names": CAMERAS, "controller": "OSC_POSITION"}
    assert "(4,)" in config["env"]["action_space"]  # OSC_POSITION: 3 + gripper
    assert "32, 32, 6" in config["env"]["observation_space"]  # two cameras on the channel axis
    assert [event["event"] for event in config["history"]] == ["created", "resumed"]
    rows = (lift_run / "metrics.csv").read_text().splitlines()
    header = rows[0].split(",")
    last = dict(zip(header, rows[-1].split(",")))
    assert int(last["step"]) == 40 and int(last["train_episodes"]) == 2  # 20-step episodes, before and after


def probe_video(path) -> tuple[dict, list[np.ndarray]]:
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    width, height = meta["size"]
    return meta, [np.frombuffer(f, np.uint8).reshape(height, width, 3) for f in reader]


def test_eval_video_shows_the_frontview_beside_the_policy_input(lift_run, tmp_path):
    import cv2

    from dexsac.cli import main
    from dexsac.config import eval_episode_seed

    video = tmp_path / "eval.mp4"
    assert main(["eval", str(lift_run), "--episodes", "1", "--video", str(video)]) == 0
    meta, frames = probe_video(video)
    assert meta["codec"] == "h264" and meta["pix_fmt"].startswith("yuv420p")
    height, width = robosuite_env.VIDEO_SIZE
    assert meta["size"] == (width + 4 + height, height)  # the 480 x 360 render | 4 px gap | the 360 x 360 view
    assert len(frames) == 21  # reset + the run's horizon of 20 steps: eval reused --env-kwargs
    env = make_env("robosuite:Lift", "pixels", image_size=32, render_mode="rgb_array", horizon=20,
                   camera_names=CAMERAS, controller="OSC_POSITION")
    obs, _ = env.reset(seed=eval_episode_seed(0, 0))
    front = env.render()
    env.unwrapped.render_camera = "agentview"
    other = env.render()
    env.close()
    below_caption = slice(100, None)
    left, right = frames[0][:, :width].astype(float), frames[0][:, width + 4:].astype(float)
    front_diff = np.abs(left[below_caption] - front[below_caption]).mean()
    assert front_diff < 8 and np.abs(left[below_caption] - other[below_caption]).mean() > 3 * front_diff
    view = cv2.resize(obs["pixels"][..., -3:], (height, height), interpolation=cv2.INTER_NEAREST)
    assert np.abs(right - view).mean() < 8  # the newest camera's image (eye in hand), blocks of 360 / 32 px


# ---------------------------------------------------------------------------- the learning benchmark's settings


def _benchmark():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[1] / "benchmarks" / "robosuite_learning.py"
    spec = importlib.util.spec_from_file_location("robosuite_learning", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_learning_benchmark_settings_are_valid_runs_and_lift_sits_beside_robosuites_figures(capsys, tmp_path):
    bench = _benchmark()
    for case in bench.CASES:
        for smoke in (False, True):
            cfg = bench.shared_settings(case, None, smoke)
            cfg.validate()
            assert cfg.obs == "state" and cfg.torch_threads == 1
    lift = bench.shared_settings("lift", None, smoke=False)
    assert lift.eval_episodes == 10 and lift.steps >= 300_000 and "horizon" not in lift.env_kwargs  # robosuite's 500
    curve = [{"step": s, "eval_return": s / 1000} for s in range(10_000, 310_000, 10_000)]
    results = {"settings": {"env": "robosuite:Lift:Panda", "obs": "state", "threshold": 0.8, "eval_episodes": 10,
                            "eval_every": 10_000, "steps": 300_000, "env_kwargs": {}},
               "runs": [{"algo": "sac", "seed": 0, "solved": False, "final_step": 300_000, "final_success_rate": 0.0,
                         "final_return": 300.0, "final_wall_minutes": 1.0, "curve": curve}]}
    bench.print_figures(results)
    lines = capsys.readouterr().out.splitlines()
    row = next(line for line in lines if line.strip().startswith("300,000 steps"))
    assert row.split("|")[0].split(":")[1].strip() == "300"  # ours at 300k, beside robosuite's
    assert row.split("|")[1].strip() == "223 (178 - 289)"
    assert not any(line.strip().startswith("400,000") for line in lines)  # past our curve's end: no row

    # a compare in progress (what `--from DIR` reads while it runs): a running seed, and the report files
    curve = [{**r, "eval_success_rate": 0.1, "robot_time_s": r["step"] * 0.05, "wall_time_s": r["step"] / 30}
             for r in curve]
    running = {**results["runs"][0], "seed": 1, "running": True, "final_step": 20_000, "curve": curve[:2]}
    results["runs"] = [{**results["runs"][0], "curve": curve}, running]
    results |= {"complete": False, "criterion": {"metric": "eval_success_rate", "threshold": 0.8}}
    results["settings"] |= {"algos": ["sac", "ppo"], "seeds": 3}
    bench.print_figures(results)
    out = capsys.readouterr().out
    assert "in progress: 2 of 6 runs have evaluated" in out
    assert "sac seed 1: running: at 20000 steps" in out and "sac seed 0: not solved within 300000" in out
    bench.write_report(results, tmp_path / "report")
    assert sorted(p.name for p in (tmp_path / "report").iterdir()) == ["curves.png", "results.json", "returns.png"]
