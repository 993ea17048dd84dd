"""Evaluation videos: H.264 MP4s a browser plays, the policy's view beside the env, and `dexsac eval --video`."""

from __future__ import annotations

import json

import imageio_ffmpeg
import numpy as np
import pytest

from dexsac.cli import main
from dexsac.video import VideoWriter, compose_frame


def probe(path) -> tuple[dict, list[np.ndarray]]:
    """(ffmpeg's metadata, decoded RGB frames) of a video file."""
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    width, height = meta["size"]
    frames = [np.frombuffer(f, np.uint8).reshape(height, width, 3) for f in reader]
    return meta, frames


def test_writer_makes_browser_playable_h264(tmp_path):
    path = tmp_path / "v.mp4"
    with VideoWriter(path, fps=10) as video:
        for i in range(7):
            video.add(compose_frame(np.full((51, 33, 3), 20 * i, np.uint8), step=i))
    meta, frames = probe(path)
    assert meta["codec"] == "h264" and meta["pix_fmt"].startswith("yuv420p")
    assert meta["size"] == (34, 52)  # odd sizes padded to even, never rescaled
    assert len(frames) == 7
    data = path.read_bytes()
    assert data.index(b"moov") < data.index(b"mdat")  # faststart: playback starts before the download ends


def test_writer_refuses_odd_or_changing_sizes(tmp_path):
    with VideoWriter(tmp_path / "a.mp4", fps=10) as video:
        with pytest.raises(ValueError, match="even"):
            video.add(np.zeros((5, 4, 3), np.uint8))
        video.add(np.zeros((4, 4, 3), np.uint8))
        with pytest.raises(ValueError, match="changed"):
            video.add(np.zeros((6, 4, 3), np.uint8))


def test_frame_shows_policy_view_beside_env_with_nearest_upscaling():
    env_frame = np.zeros((200, 300, 3), np.uint8)
    pixels = np.zeros((4, 4, 6), np.uint8)  # two stacked frames: the newest is the last 3 channels
    pixels[..., 3:] = 200
    pixels[3, 3, 3:] = 10
    frame = compose_frame(env_frame, {"pixels": pixels}, {"angle_error": -0.5, "is_success": False}, step=3)
    assert frame.shape == (200, 300 + 4 + 200, 3)
    view = frame[:, 304:]  # the caption sits top-left, over the env render
    assert (view[-50:, -50:] == 10).all()  # one policy pixel -> a 50 x 50 block, not a blur
    assert (view[-51, -50:] == 200).all() and (view[-50:, -51] == 200).all()


def test_caption_is_drawn():
    blank = compose_frame(np.zeros((60, 200, 3), np.uint8))
    captioned = compose_frame(np.zeros((60, 200, 3), np.uint8), info={"angle_error": 0.05, "is_success": True})
    assert blank[:10].max() > 0  # "step 0"
    assert (captioned != blank).any()  # angle error and success lines


def test_eval_cli_writes_json_and_video(tmp_path, capsys):
    out = tmp_path / "run"
    train = ["train", "--env", "InvertedPendulum-v5", "--obs", "pixels", "--image-size", "16", "--steps", "60"]
    train += ["--learning-starts", "30", "--batch-size", "16", "--hidden-sizes", "32", "32", "--eval-every", "60"]
    assert main([*train, "--eval-episodes", "1", "--out", str(out), "--no-progress"]) == 0
    capsys.readouterr()

    video, report = tmp_path / "eval.mp4", tmp_path / "eval.json"
    assert main(["eval", str(out), "--episodes", "2", "--video", str(video), "--json", str(report)]) == 0
    result = json.loads(report.read_text())
    assert json.loads(capsys.readouterr().out) == result
    assert result["episodes"] == 2 and len(result["returns"]) == 2
    assert isinstance(result["mean_return"], float)
    assert result["success_rate"] is None and result["median_final_angle_error"] is None  # not a valve env
    assert result["step"] == 60

    meta, frames = probe(video)
    assert meta["codec"] == "h264"
    assert len(frames) == sum(result["lengths"]) + 2  # every step, plus each episode's first observation
    width, height = meta["size"]
    assert width == 2 * height + 4  # the square render, a gap, the policy's view at the same height
