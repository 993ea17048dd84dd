"""Pixel observations for any Gymnasium env that renders rgb_array frames.

dm_control's idea: pixels come from wrapping an environment, not forking it.
"""

from __future__ import annotations

from collections import deque

import cv2
import gymnasium as gym
import numpy as np
from gymnasium import spaces


def resize_frame(frame: np.ndarray, size: int) -> np.ndarray:
    """Square uint8 frame of side `size` (area interpolation keeps thin spokes visible)."""
    if frame.shape[0] == size and frame.shape[1] == size:
        return np.ascontiguousarray(frame, dtype=np.uint8)
    return cv2.resize(frame, (size, size), interpolation=cv2.INTER_AREA)


class FrameStack:
    """The last `frames` RGB frames, concatenated on the channel axis (H x W x 3k).

    After a reset the first frame fills every slot, so a stack never mixes episodes.
    """

    def __init__(self, frames: int):
        if frames < 1:
            raise ValueError(f"frame_stack must be >= 1, got {frames}")
        self.frames = frames
        self._stack: deque[np.ndarray] = deque(maxlen=frames)

    def reset(self, frame: np.ndarray) -> np.ndarray:
        self._stack.clear()
        self._stack.extend([frame] * self.frames)
        return self.observation()

    def push(self, frame: np.ndarray) -> np.ndarray:
        self._stack.append(frame)
        return self.observation()

    def observation(self) -> np.ndarray:
        return np.concatenate(self._stack, axis=-1)


class PixelObservation(gym.Wrapper):
    """Replace an env's observation by ``{"pixels": uint8 H x W x 3k}``.

    With ``keep_state=True`` the wrapped env's own observation is kept as
    ``"proprio"`` (use it only for parts the policy may legitimately see).
    """

    def __init__(self, env: gym.Env, image_size: int = 64, frame_stack: int = 1, keep_state: bool = False):
        super().__init__(env)
        if env.render_mode != "rgb_array":
            raise ValueError(
                f"PixelObservation needs an env made with render_mode='rgb_array', got {env.render_mode!r}"
            )
        self.image_size = image_size
        self.keep_state = keep_state
        self._stack = FrameStack(frame_stack)
        parts = {"pixels": spaces.Box(0, 255, (image_size, image_size, 3 * frame_stack), np.uint8)}
        if keep_state:
            parts["proprio"] = env.observation_space
        self.observation_space = spaces.Dict(parts)

    def _frame(self) -> np.ndarray:
        frame = self.env.render()
        if frame is None:
            raise ValueError(f"{self.env.spec.id if self.env.spec else self.env} returned no rgb_array frame")
        return resize_frame(frame, self.image_size)

    def _observation(self, pixels: np.ndarray, state) -> dict:
        obs = {"pixels": pixels}
        if self.keep_state:
            obs["proprio"] = state
        return obs

    def reset(self, **kwargs):
        state, info = self.env.reset(**kwargs)
        return self._observation(self._stack.reset(self._frame()), state), info

    def step(self, action):
        state, reward, terminated, truncated, info = self.env.step(action)
        return self._observation(self._stack.push(self._frame()), state), reward, terminated, truncated, info
