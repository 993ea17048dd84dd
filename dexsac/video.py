"""Headless evaluation videos: H.264 MP4s that play in a browser.

Each frame shows the env's own ``rgb_array`` render and, for pixel observations,
what the policy saw (the newest stacked frame, upscaled without smoothing so
each policy pixel stays a visible block), with the step, the valve's angle
error and success written on it.
"""

from __future__ import annotations

import os

import cv2
import imageio_ffmpeg
import numpy as np

TEXT_COLOR = (255, 255, 255)
SUCCESS_COLOR = (80, 230, 80)


def policy_view(obs) -> np.ndarray | None:
    """The newest RGB frame of a pixel observation (H x W x 3k stack), or None for state observations."""
    if not isinstance(obs, dict) or "pixels" not in obs:
        return None
    return np.asarray(obs["pixels"])[..., -3:]


def _put_lines(frame: np.ndarray, lines: list[tuple[str, tuple[int, int, int]]]) -> None:
    scale = max(0.4, frame.shape[0] / 800)
    thickness = max(1, round(scale * 2))
    sizes = [cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness) for text, _ in lines]
    line_height = max(h + base for (_, h), base in sizes) + 4
    width = max(w for (w, _), _ in sizes) + 16
    # A dark band under the caption keeps it readable on light and dark scenes alike.
    band = frame[: line_height * len(lines) + 8, :width]
    band[:] = (band * 0.35).astype(np.uint8)
    for i, (text, color) in enumerate(lines):
        y = (i + 1) * line_height
        cv2.putText(frame, text, (8, y), cv2.FONT_HERSHEY_SIMPLEX, scale, color, thickness, cv2.LINE_AA)


def compose_frame(env_frame: np.ndarray, obs=None, info: dict | None = None, step: int = 0) -> np.ndarray:
    """One video frame: the env render, the policy's view beside it when there is one, and a caption.

    The result is uint8 RGB with even height and width (yuv420p needs both even).
    """
    frame = np.ascontiguousarray(env_frame[..., :3], dtype=np.uint8)
    height = frame.shape[0]
    view = policy_view(obs)
    if view is not None:
        big = cv2.resize(np.ascontiguousarray(view), (height, height), interpolation=cv2.INTER_NEAREST)
        gap = np.zeros((height, 4, 3), np.uint8)
        frame = np.concatenate([frame, gap, big], axis=1)
    frame = np.pad(frame, ((0, frame.shape[0] % 2), (0, frame.shape[1] % 2), (0, 0)))
    info = info or {}
    lines = [(f"step {step}", TEXT_COLOR)]
    if "angle_error" in info:
        lines.append((f"angle error {float(info['angle_error']):+.3f} rad", TEXT_COLOR))
    if "is_success" in info:
        success = bool(info["is_success"])
        lines.append(("success" if success else "not yet", SUCCESS_COLOR if success else TEXT_COLOR))
    _put_lines(frame, lines)
    return frame


def video_fps(env) -> float:
    """Real-time playback: the env's render_fps, else 1 / dt, else 30."""
    fps = env.metadata.get("render_fps")
    if fps:
        return float(fps)
    dt = getattr(env.unwrapped, "dt", None)
    return 1.0 / float(dt) if dt else 30.0


class VideoWriter:
    """Append frames of one fixed size to an H.264 / yuv420p MP4 with its index at the front (faststart)."""

    def __init__(self, path: str | os.PathLike, fps: float):
        self.path = os.fspath(path)
        self.fps = fps
        self.frames = 0
        self._size: tuple[int, int] | None = None
        self._writer = None

    def add(self, frame: np.ndarray) -> None:
        frame = np.ascontiguousarray(frame, dtype=np.uint8)
        size = (frame.shape[1], frame.shape[0])
        if self._writer is None:
            if size[0] % 2 or size[1] % 2:
                raise ValueError(f"video frames need even width and height, got {size}; use compose_frame")
            os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
            self._size = size
            self._writer = imageio_ffmpeg.write_frames(
                self.path,
                size,
                fps=self.fps,
                codec="libx264",
                pix_fmt_out="yuv420p",
                macro_block_size=1,  # compose_frame already made the size even; do not rescale
                output_params=["-movflags", "+faststart"],
            )
            self._writer.send(None)
        elif size != self._size:
            raise ValueError(f"video frame size changed from {self._size} to {size}")
        self._writer.send(frame.tobytes())
        self.frames += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
