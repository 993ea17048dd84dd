"""Colour augmentation (networks.colour_jitter / random_colour): torchvision's colour maths, per image, per frame."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gymnasium import spaces
from torchvision.transforms.v2 import functional as TF

from dexsac.agents.networks import colour_jitter, random_colour
import dexsac.agents.sac as sac_module
from dexsac.agents.sac import SAC, SACConfig
from dexsac.replay import Batch


def mid_range_images(n: int, frames: int = 1, side: int = 8) -> torch.Tensor:
    """uint8 (n, 3 x frames, side, side) in channels-last memory, values away from 0 and 255 (nothing clamps)."""
    g = torch.Generator().manual_seed(0)
    nhwc = torch.randint(70, 180, (n, side, side, 3 * frames), dtype=torch.uint8, generator=g)
    return nhwc.permute(0, 3, 1, 2)


@pytest.mark.parametrize(("which", "reference"), [
    (0, TF.adjust_brightness), (1, TF.adjust_contrast), (2, TF.adjust_saturation)])
def test_brightness_contrast_saturation_are_torchvisions_per_image(which, reference):
    images = mid_range_images(6)
    factors = torch.linspace(0.75, 1.25, 6)
    args = [torch.ones(6), torch.ones(6), torch.ones(6), torch.zeros(6)]
    args[which] = factors
    out = colour_jitter(images, *args)
    assert out.dtype == torch.uint8 and out.shape == images.shape
    for image, factor, jittered in zip(images, factors.tolist(), out):
        expected = (reference(image.float() / 255, factor) * 255).round()
        assert (jittered.float() - expected).abs().max() <= 1  # rounding: torchvision works in float here


def test_hue_turns_chroma_and_keeps_grey_and_luma():
    images = mid_range_images(4)
    one, zero = torch.ones(4), torch.zeros(4)
    assert torch.equal(colour_jitter(images, one, one, one, zero), images)
    assert torch.equal(colour_jitter(images, one, one, one, one), images)  # a whole turn
    turned = colour_jitter(images, one, one, one, torch.full((4,), 0.25))
    assert (turned.float() - images.float()).abs().mean() > 10  # colours moved
    luma = torch.tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)
    assert ((turned.float() * luma).sum(1) - (images.float() * luma).sum(1)).abs().max() <= 1.5
    grey = torch.full((2, 3, 4, 4), 120, dtype=torch.uint8)
    assert torch.equal(colour_jitter(grey, torch.ones(2), torch.ones(2), torch.ones(2), torch.full((2,), 0.3)), grey)


def test_each_frame_of_a_stack_gets_its_images_factors():
    stack = mid_range_images(3, frames=2)
    factors = (torch.tensor([0.8, 1.0, 1.2]), torch.tensor([1.1, 0.9, 1.0]), torch.tensor([0.7, 1.3, 1.0]),
               torch.tensor([0.1, -0.05, 0.0]))
    out = colour_jitter(stack, *factors)
    for frame in range(2):
        alone = colour_jitter(stack[:, 3 * frame : 3 * frame + 3], *factors)
        assert torch.equal(out[:, 3 * frame : 3 * frame + 3], alone)


def test_random_colour_draws_per_image_reproducibly_and_zero_is_off():
    images = mid_range_images(64)
    assert random_colour(images, 0.0) is images
    out = random_colour(images, 0.3, torch.Generator().manual_seed(0))
    change = (out.float() - images.float()).abs().mean(dim=(1, 2, 3))
    assert change.std() > 1  # each image its own draw, not one for the batch
    again = random_colour(images, 0.3, torch.Generator().manual_seed(0))
    assert torch.equal(out, again)


def test_sac_update_applies_colour_augmentation_to_both_observations(monkeypatch):
    space = spaces.Dict({"pixels": spaces.Box(0, 255, (16, 16, 3), np.uint8)})
    seen = []

    def spy(pixels, strength, generator=None):
        seen.append(strength)
        return random_colour(pixels, strength, generator)

    monkeypatch.setattr(sac_module, "random_colour", spy)
    agent = SAC(space, spaces.Box(-1, 1, (2,), np.float32),
                SACConfig(hidden_sizes=(16, 16), batch_size=8, feature_dim=8, augment_colour=0.2))
    obs = {"pixels": torch.randint(0, 256, (8, 3, 16, 16), dtype=torch.uint8)}
    agent.learn(Batch(obs, torch.zeros(8, 2), torch.zeros(8), obs, torch.ones(8)))
    assert seen == [0.2, 0.2]
    with pytest.raises(ValueError, match="--augment-colour"):
        SACConfig(augment_colour=1.5).validate()
