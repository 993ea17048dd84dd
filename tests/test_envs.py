"""The valve task's contract: spaces, determinism, success, pixels that show the valve, bad input."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import dexsac  # noqa: F401 - registers the ids
from dexsac.envs import VALVE_IDS, make_env
from dexsac.envs.scripted import run_episode
from dexsac.envs.valve import EPISODE_STEPS, SUCCESS_THRESHOLD, ValveTurnEnv


@pytest.mark.parametrize("obs", ["state", "pixels"])
@pytest.mark.parametrize("env_id", VALVE_IDS)
def test_gymnasium_env_checker_passes(env_id, obs):
    env = make_env(env_id, obs)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("obs", ["state", "pixels"])
def test_same_seed_and_actions_give_identical_rollouts(obs):
    def rollout():
        env = make_env("dexsac/ValveTurnRandom-v0", obs)
        actions = np.random.default_rng(7).uniform(-1, 1, (30, 9))
        first, _ = env.reset(seed=123)
        trace = [first]
        for a in actions:
            o, r, *_ = env.step(a)
            trace.extend([o, r])
        env.close()
        return trace

    a, b = rollout(), rollout()
    for x, y in zip(a, b):
        if isinstance(x, dict):
            for key in x:
                np.testing.assert_array_equal(x[key], y[key])
        else:
            np.testing.assert_array_equal(x, y)


def test_different_seeds_give_different_random_starts():
    env = make_env("dexsac/ValveTurnRandom-v0")
    angles = {round(env.reset(seed=s)[1]["valve_angle"], 6) for s in range(5)}
    assert len(angles) == 5


def test_fixed_variant_starts_at_zero_with_target_pi():
    env = make_env("dexsac/ValveTurnFixed-v0")
    _, info = env.reset(seed=3)
    assert info["valve_angle"] == 0.0
    assert info["angle_error"] == pytest.approx(-np.pi)  # wrapped to [-pi, pi)
    assert not info["is_success"]


def test_state_observation_layout():
    env = make_env("dexsac/ValveTurnFixed-v0")
    obs, _ = env.reset(seed=0)
    action = np.linspace(-0.5, 0.5, 9)
    obs, _, _, _, info = env.step(action)
    angle = info["valve_angle"]
    np.testing.assert_allclose(obs[9:11], [np.cos(angle), np.sin(angle)], atol=1e-6)
    np.testing.assert_allclose(obs[11:20], action, atol=1e-6)
    assert obs[20] == pytest.approx(info["angle_error"], abs=1e-6)


def test_time_limit_is_truncation_never_termination():
    env = make_env("dexsac/ValveTurnFixed-v0")
    env.reset(seed=0)
    for step in range(1, EPISODE_STEPS + 1):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        assert not terminated
        assert truncated == (step == EPISODE_STEPS)


def test_control_runs_at_10_hz():
    env = make_env("dexsac/ValveTurnFixed-v0")
    assert env.unwrapped.dt == pytest.approx(0.1)


def test_reward_is_the_sum_of_named_terms():
    env = make_env("dexsac/ValveTurnFixed-v0")
    env.reset(seed=0)
    _, reward, _, _, info = env.step(np.zeros(9))
    terms = info["reward_terms"]
    assert set(terms) == {"angle_error", "pose_deviation", "fast_joints", "near_target", "at_target"}
    assert reward == pytest.approx(sum(terms.values()))
    assert terms["angle_error"] == pytest.approx(-5 * abs(info["angle_error"]))


def test_target_changes_per_step_are_limited():
    """A full-range command moves the joint target by at most 2pi/3 rad/s x 0.1 s."""
    env = make_env("dexsac/ValveTurnFixed-v0", reset_noise=0.0)
    env.reset(seed=0)
    before = env.unwrapped.data.ctrl.copy()
    env.step(np.ones(9))
    change = env.unwrapped.data.ctrl - before
    assert np.all(np.abs(change) <= 2 * np.pi / 3 * 0.1 + 1e-9)
    assert np.all(change > 0)


# --- the task can be done, and is not done by chance -------------------------------------


def test_scripted_gait_solves_fixed_valve():
    env = make_env("dexsac/ValveTurnFixed-v0")
    results = [run_episode(env, seed=s) for s in range(10)]
    successes = sum(r["is_success"] for r in results)
    assert successes >= 9, [round(r["final_error"], 3) for r in results]
    assert all(abs(r["final_error"]) < SUCCESS_THRESHOLD for r in results if r["is_success"])


def test_scripted_gait_solves_most_random_starts():
    env = make_env("dexsac/ValveTurnRandom-v0")
    results = [run_episode(env, seed=100 + s) for s in range(10)]
    assert sum(r["is_success"] for r in results) >= 8, [round(r["final_error"], 3) for r in results]


def test_random_policy_almost_never_succeeds():
    env = make_env("dexsac/ValveTurnFixed-v0")
    env.action_space.seed(0)
    successes = 0
    for seed in range(10):
        env.reset(seed=seed)
        for _ in range(EPISODE_STEPS):
            *_, truncated, info = env.step(env.action_space.sample())
        successes += info["is_success"]
    assert successes <= 1


# --- pixels --------------------------------------------------------------------------------


def _pixels_at(angle: float, size: int = 64) -> np.ndarray:
    env = ValveTurnEnv(obs_mode="pixels", image_size=size, reset_noise=0.0)
    env.reset(seed=0)
    env.data.qpos[env._valve_qpos] = angle
    import mujoco

    mujoco.mj_forward(env.model, env.data)
    frame = env.pixel_frame()
    env.close()
    return frame


def _red_mask(frame: np.ndarray) -> np.ndarray:
    r, g, b = (frame[..., i].astype(int) for i in range(3))
    return (r > 150) & (g < 90) & (b < 90)


def test_two_valve_angles_give_clearly_different_images():
    a, b = _pixels_at(0.0), _pixels_at(np.pi / 3)  # pi/3: spokes cannot line up with themselves
    changed = np.abs(a.astype(int) - b.astype(int)).max(axis=-1) > 40
    assert changed.mean() > 0.05


@pytest.mark.parametrize("size", [32, 64])
@pytest.mark.parametrize("angle", [0.0, 1.0, 2.5, -2.0])
def test_red_spoke_is_visible_and_points_along_the_valve_angle(angle, size):
    frame = _pixels_at(angle, size)
    mask = _red_mask(frame)
    assert mask.mean() > 0.04  # the spoke covers about 7% of the image
    rows, cols = np.nonzero(mask)
    centre = (frame.shape[0] - 1) / 2
    # The palm camera's image "up" is world +x and "right" is world -y.
    seen = np.arctan2(-(cols.mean() - centre), -(rows.mean() - centre))
    assert abs(np.angle(np.exp(1j * (seen - angle)))) < 0.25


def test_default_pixel_observation_is_small_uint8_with_proprio():
    env = make_env("dexsac/ValveTurnRandom-v0", "pixels", frame_stack=3)
    obs, _ = env.reset(seed=0)
    assert obs["pixels"].dtype == np.uint8 and obs["pixels"].shape == (32, 32, 9)
    assert obs["proprio"].shape == (18,)
    np.testing.assert_array_equal(obs["pixels"][..., :3], obs["pixels"][..., 6:])  # reset fills the stack
    obs, *_ = env.step(np.ones(9))
    assert not np.array_equal(obs["pixels"][..., 6:], obs["pixels"][..., :3])


def test_rgb_array_render_is_the_larger_video_view():
    env = make_env("dexsac/ValveTurnFixed-v0", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == (360, 480, 3)
    assert frame.std() > 10
    env.close()


# --- bad input -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "action, words",
    [
        (np.full(9, np.nan), "NaN"),
        (np.zeros(8), "shape"),
        (np.zeros((3, 3)), "shape"),
        ("left", "array"),
    ],
)
def test_bad_actions_raise_a_clear_value_error(action, words):
    env = make_env("dexsac/ValveTurnFixed-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=words):
        env.step(action)


def test_nan_error_names_the_joint():
    env = make_env("dexsac/ValveTurnFixed-v0")
    env.reset(seed=0)
    action = np.zeros(9)
    action[4] = np.nan
    with pytest.raises(ValueError, match="F2_middle"):
        env.step(action)


def test_unknown_obs_mode_is_a_value_error():
    with pytest.raises(ValueError, match="obs mode 'depth'"):
        make_env("dexsac/ValveTurnFixed-v0", "depth")
    with pytest.raises(ValueError, match="obs_mode 'depth'"):
        ValveTurnEnv(obs_mode="depth")


def test_unknown_env_id_suggests_a_close_one():
    with pytest.raises(ValueError, match="did you mean dexsac/ValveTurnFixed-v0"):
        make_env("dexsac/ValveTurnFixd-v0")


def test_async_env_workers_leave_ctrl_c_to_the_training_loop():
    import os
    import signal
    import time

    from dexsac.envs import make_vector_env

    before = signal.getsignal(signal.SIGINT)
    envs = make_vector_env("Pendulum-v1", "state", num_envs=2, mode="async")
    try:
        assert signal.getsignal(signal.SIGINT) is before  # this process keeps its own handler
        envs.reset(seed=0)
        for worker in envs.processes:  # what a Ctrl-C in the terminal sends the whole process group
            os.kill(worker.pid, signal.SIGINT)
            os.kill(worker.pid, signal.SIGTERM)
        time.sleep(0.2)
        _, reward, *_ = envs.step(envs.action_space.sample())  # the workers still step
        assert reward.shape == (2,) and all(worker.is_alive() for worker in envs.processes)
    finally:
        envs.close()
