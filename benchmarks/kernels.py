"""What each CPU fast path of dexsac.agents.kernels saves: milliseconds per call, fast against plain.

The shapes are a pixel SAC update's (batch 256, 32x32 images, the compact encoder's 4
filters). Per op, `--rounds` interleaved rounds of fast and plain calls in one process; the
median of each. The random shift and the colour augmentation are also timed as
torchvision.transforms.v2 would do them (RandomCrop and ColorJitter called per image: v2 draws
one set of parameters per call), since torchvision is the field's library for image ops.

    .venv/bin/python benchmarks/kernels.py [--rounds 5] [--calls 50]

It also counts the page faults of a pixel update with and without dexsac.allocator's malloc
tuning (each in a fresh process: the tuning is process-wide).
"""

from __future__ import annotations

import argparse
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).parent))
from _common import machine_line  # noqa: E402

import dexsac.agents.kernels as kernels  # noqa: E402
from dexsac.agents.networks import random_colour  # noqa: E402


def _timer(fn, calls: int) -> float:
    fn()  # warm-up
    start = time.perf_counter()
    for _ in range(calls):
        fn()
    return (time.perf_counter() - start) / calls * 1e3


def cases() -> dict:
    torch.manual_seed(0)
    x = torch.randn(256, 4, 16, 16).contiguous(memory_format=torch.channels_last).requires_grad_(True)
    w, b = torch.randn(4, 4, 3, 3, requires_grad=True), torch.randn(4, requires_grad=True)
    grad = torch.randn(256, 4, 8, 8)
    pixels = torch.randint(0, 256, (256, 32, 32, 3), dtype=torch.uint8).permute(0, 3, 1, 2)
    shift = torch.randint(-4, 5, (256, 2))
    pooled = torch.randn(256, 4, 32, 32).contiguous(memory_format=torch.channels_last)

    def conv(fn):
        return lambda: torch.autograd.grad(fn(x, w, b, (2, 2), (1, 1)), (x, w, b), grad)

    def v2_shift():
        from torchvision.transforms import v2

        crop = v2.RandomCrop(32, padding=4, padding_mode="edge")
        return lambda: torch.stack([crop(image) for image in pixels])

    def v2_colour():
        from torchvision.transforms import v2

        jitter = v2.ColorJitter(0.3, 0.3, 0.3, 0.15)
        return lambda: torch.stack([jitter(image) for image in pixels])

    def pool(fn):
        def run():
            with torch.no_grad():
                fn(pooled)
        return run

    return {
        "conv2d (stride 2, 4 filters): forward + input and weight gradients": (
            conv(kernels.conv2d_fast), conv(kernels.conv2d_plain)),
        "shift_images (random shift, pad 4)": (
            lambda: kernels.shift_images_fast(pixels, shift, 4), lambda: kernels.shift_images_plain(pixels, shift, 4),
            v2_shift),
        "random_colour (networks, strength 0.3: one batched 3x3 matrix per image)": (
            lambda: random_colour(pixels, 0.3), None, v2_colour),
        "max_pool_2x2 (no grad, 4 channels)": (pool(kernels.max_pool_2x2_fast), pool(kernels.max_pool_2x2_plain)),
    }


def page_faults(tuned: bool) -> int:
    """Minor page faults of 100 compact-pixel SAC updates, in this (fresh) process."""
    import numpy as np
    from gymnasium import spaces

    from dexsac import allocator
    from dexsac.agents.sac import SAC, SACConfig
    from dexsac.replay import Batch

    if tuned:
        allocator.keep_freed_memory()
    space = spaces.Dict({"pixels": spaces.Box(0, 255, (32, 32, 3), np.uint8),
                         "proprio": spaces.Box(-np.inf, np.inf, (18,), np.float32)})
    agent = SAC(space, spaces.Box(-1, 1, (9,), np.float32), SACConfig())

    def obs():
        return {"pixels": torch.randint(0, 256, (256, 32, 32, 3), dtype=torch.uint8).permute(0, 3, 1, 2),
                "proprio": torch.randn(256, 18)}

    batch = Batch(obs(), torch.rand(256, 9) * 2 - 1, torch.randn(256), obs(), torch.ones(256))
    agent.learn(batch)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(100):
        agent.learn(batch)
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--calls", type=int, default=50)
    parser.add_argument("--faults", choices=["tuned", "untuned"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.faults:
        print(page_faults(args.faults == "tuned"))
        return
    torch.set_num_threads(1)
    print(machine_line())
    print(f"active: {kernels.ACTIVE}")
    for name, fns in cases().items():
        fns = [fn() if fn is not None and fn.__name__.startswith("v2_") else fn for fn in fns]
        times = [[] for _ in fns]
        for _ in range(args.rounds):
            for i, fn in enumerate(fns):
                if fn is not None:
                    times[i].append(_timer(fn, args.calls if i < 2 else max(args.calls // 10, 2)))
        fast, plain, *v2 = (statistics.median(t) if t else None for t in times)
        line = f"{name}: fast {fast:.3f} ms"
        if plain is not None:
            line += f", plain {plain:.3f} ms ({plain / fast:.2f}x)"
        if v2:
            line += f", torchvision v2 per image {v2[0]:.3f} ms ({v2[0] / fast:.1f}x)"
        print(line)
    faults = {}
    for mode in ("untuned", "tuned"):
        out = subprocess.run([sys.executable, __file__, "--faults", mode], check=True, capture_output=True, text=True)
        faults[mode] = int(out.stdout.strip().splitlines()[-1])
    print(f"page faults per pixel update: {faults['untuned'] / 100:.0f} without the malloc tuning, "
          f"{faults['tuned'] / 100:.0f} with it (dexsac.allocator)")


if __name__ == "__main__":
    main()
