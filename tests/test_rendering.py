"""Headless backend choice: the user's MUJOCO_GL wins, else EGL, else OSMesa, else one clear error."""

import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import dexsac  # noqa: F401
from dexsac.envs import make_env, rendering
from dexsac.envs.pixels import PixelObservation


def _python(code: str, **env_vars) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    env.update(env_vars)
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)


def test_without_user_choice_egl_is_preferred_when_present():
    result = _python("import os, dexsac; print(os.environ['MUJOCO_GL'])")
    assert result.returncode == 0, result.stderr
    expected = "egl" if rendering._has_library("EGL") else "osmesa"
    assert result.stdout.strip() == expected


def test_user_choice_is_respected():
    result = _python("import os, dexsac; print(os.environ['MUJOCO_GL'])", MUJOCO_GL="disable")
    assert result.stdout.strip() == "disable"


def test_broken_backend_gives_one_clear_error_and_no_crash():
    code = "import dexsac\nfrom dexsac.envs import make_env\nmake_env('dexsac/ValveTurnFixed-v0')"
    result = _python(code, MUJOCO_GL="no-such-backend")
    assert result.returncode == 1  # a Python exception, not a signal (segfault) or a hang
    last_line = result.stderr.strip().splitlines()[-1]
    assert "RenderingUnavailableError" in last_line
    assert "libosmesa6" in last_line and "libegl1" in last_line


def test_no_headless_library_disables_gl_and_rendering_names_packages(monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(rendering, "_has_library", lambda name: False)
    assert rendering.choose_gl_backend() is None
    assert os.environ["MUJOCO_GL"] == "disable"
    env = make_env("dexsac/ValveTurnFixed-v0", "state")  # state needs no OpenGL
    with pytest.raises(rendering.RenderingUnavailableError, match="libosmesa6"):
        rendering.make_renderer(env.unwrapped.model, 32, 32)


def test_pixel_wrapper_serves_any_mujoco_env():
    env = make_env("InvertedPendulum-v5", "pixels", image_size=48, frame_stack=2)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"pixels"}
    assert obs["pixels"].shape == (48, 48, 6) and obs["pixels"].dtype == np.uint8
    assert env.observation_space.contains(obs)
    first = obs["pixels"].copy()
    for _ in range(5):
        obs, *_ = env.step(env.action_space.sample())
    assert not np.array_equal(obs["pixels"], first)
    env.close()


def test_pixel_wrapper_refuses_envs_not_rendering_rgb_arrays():
    with pytest.raises(ValueError, match="rgb_array"):
        PixelObservation(gym.make("InvertedPendulum-v5"))


def test_actions_are_rescaled_to_unit_box():
    env = make_env("Pendulum-v1")
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)


@pytest.mark.parametrize("env_id", ["dexsac/ValveTurnFixed-v0", "InvertedPendulum-v5"])
def test_an_optimiser_can_be_built_after_rendering(env_id):
    """torch's first Adam loads triton; after Mesa's LLVM it used to segfault (import order)."""
    code = (
        "import dexsac, torch\n"
        "from dexsac.envs import make_env\n"
        f"env = make_env({env_id!r}, 'pixels'); env.reset(seed=0); env.step(env.action_space.sample())\n"
        "torch.optim.Adam(torch.nn.Linear(2, 2).parameters())\n"
        "print('ok')"
    )
    result = _python(code)
    assert result.returncode == 0, result.stderr[-500:]
    assert result.stdout.strip() == "ok"
