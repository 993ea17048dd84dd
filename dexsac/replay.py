"""Replay buffer that stores every observation once.

Layout: slot `i` holds one observation (its newest image frame, uint8, H x W x C
as the env renders it, and/or its float32 vector) and, when the transition that starts there is
complete, the action, reward and `terminated` flag taken from it; its next
observation is slot `i + 1`. An episode of T steps therefore fills T + 1 slots
(its final observation has no transition of its own), and nothing is stored twice:
no next_obs array, and with a frame stack of k only the newest 3-channel frame of
each step. Stacks are rebuilt at sampling time from the frames before, clipped at
the episode's first frame -- the same stack the env produced, since after a
reset it repeats the first frame k times.

A transition may be sampled only if it is complete (so never across an episode
boundary, where slot i + 1 belongs to the next episode) and every frame its
stack reads is still in the buffer (the circular wrap overwrites the oldest).
"""

from __future__ import annotations

import math
import os
from typing import NamedTuple

import numpy as np
import torch
from gymnasium import spaces

from dexsac.observations import observation_layout, to_tensor

GIB = 1024**3


class BufferTooLargeError(ValueError):
    """The replay buffer would not fit in the memory this machine has available."""


class Batch(NamedTuple):
    """A sampled minibatch. Pixel obs are dicts of uint8 (B, 3k, H, W) "pixels" and float32 "proprio".

    The pixels are a channels-last view (torch.channels_last strides) of the stored
    H x W x C frames: the encoder's convs take that layout without any transposing copy.
    """

    obs: torch.Tensor | dict[str, torch.Tensor]
    action: torch.Tensor  # (B, A) float32
    reward: torch.Tensor  # (B,) float32
    next_obs: torch.Tensor | dict[str, torch.Tensor]
    not_done: torch.Tensor  # (B,) float32: 1 - terminated; a time-limit truncation still bootstraps
    discount: torch.Tensor | None = None  # (B,) float32 gamma^m of n-step samples (m steps taken); None: one step


def available_memory_bytes() -> int:
    """MemAvailable from /proc/meminfo, else free physical pages from os.sysconf."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


class _Layout(NamedTuple):
    frame_shape: tuple[int, ...] | None  # (H, W, C) of one stored frame, or None without pixels
    vector_key: str | None  # "proprio", "state" (Box obs) or None
    vector_shape: tuple[int, ...]
    action_dim: int


def _layout(observation_space: spaces.Space, action_space: spaces.Space, frame_stack: int) -> _Layout:
    if not isinstance(action_space, spaces.Box):
        raise ValueError(f"the replay buffer needs Box actions, got {type(action_space).__name__}")
    obs = observation_layout(observation_space)
    action_dim = int(math.prod(action_space.shape))
    if obs.pixels is None:
        return _Layout(None, obs.vector_key, obs.vector_shape, action_dim)
    h, w, c = obs.pixels
    if frame_stack < 1 or c % frame_stack:
        raise ValueError(f"pixels have {c} channels, which frame_stack={frame_stack} does not divide")
    return _Layout((h, w, c // frame_stack), obs.vector_key, obs.vector_shape, action_dim)


class ReplayBuffer:
    """Circular buffer of transitions; see the module docstring for the layout."""

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        capacity: int,
        frame_stack: int = 1,
    ):
        if capacity < 2:
            raise ValueError(f"replay buffer capacity must be >= 2, got {capacity}")
        needed = self.estimate_bytes(observation_space, action_space, capacity, frame_stack)
        available = available_memory_bytes()
        if needed > available:
            raise BufferTooLargeError(
                f"replay buffer needs {needed / GIB:.2f} GiB for capacity {capacity}, "
                f"only {available / GIB:.2f} GiB available; lower --buffer-size"
            )
        self.capacity = int(capacity)
        self.frame_stack = int(frame_stack)
        self._layout = _layout(observation_space, action_space, frame_stack)
        n, lay = self.capacity, self._layout
        # np.empty only reserves address space: pages are committed as slots are written.
        self.frames = np.empty((n, *lay.frame_shape), np.uint8) if lay.frame_shape else None
        self.vectors = np.empty((n, *lay.vector_shape), np.float32) if lay.vector_key else None
        self.actions = np.empty((n, lay.action_dim), np.float32)
        self.rewards = np.empty(n, np.float32)
        self.terminated = np.empty(n, np.bool_)
        self.has_next = np.zeros(n, np.bool_)  # slot i's transition is complete (its next obs is slot i + 1)
        self.step_in_episode = np.empty(n, np.int32)  # 0 at an episode's first observation
        self.pos = 0  # the slot written next
        self.size = 0  # slots holding data
        self.num_transitions = 0
        self._episode_open = False  # the newest slot is an observation that the next `add` continues from

    # ------------------------------------------------------------------ sizing

    @staticmethod
    def estimate_bytes(
        observation_space: spaces.Space, action_space: spaces.Space, capacity: int, frame_stack: int = 1
    ) -> int:
        """Bytes the arrays take when full: per slot, one frame + vector + action + reward + flags + step."""
        lay = _layout(observation_space, action_space, frame_stack)
        per_slot = 4 * lay.action_dim + 4 + 1 + 1 + 4
        if lay.frame_shape:
            per_slot += math.prod(lay.frame_shape)
        if lay.vector_key:
            per_slot += 4 * math.prod(lay.vector_shape)
        return int(capacity) * per_slot

    def __len__(self) -> int:
        """Number of complete transitions stored (some may still be unsampleable at the wrap)."""
        return self.num_transitions

    # ------------------------------------------------------------------ writing

    def _write_obs(self, obs, step: int) -> int:
        slot = self.pos
        if self.has_next[slot]:  # overwriting the oldest transition
            self.has_next[slot] = False
            self.num_transitions -= 1
        if self.frames is not None:
            pixels = obs["pixels"]
            self.frames[slot] = pixels[..., -self._layout.frame_shape[-1] :]
        if self._layout.vector_key == "state":
            self.vectors[slot] = obs
        elif self._layout.vector_key == "proprio":
            self.vectors[slot] = obs["proprio"]
        self.step_in_episode[slot] = step
        self.pos = (slot + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        return slot

    def _continues_newest(self, obs) -> bool:
        """Whether `obs` is the observation stored in the newest slot (the last `next_obs`)."""
        if not self._episode_open:
            return False
        slot = (self.pos - 1) % self.capacity
        if self.frames is not None:
            newest = obs["pixels"][..., -self._layout.frame_shape[-1] :]
            if not np.array_equal(self.frames[slot], newest):
                return False
        if self._layout.vector_key == "state":
            return np.array_equal(self.vectors[slot], np.asarray(obs, np.float32).reshape(self._layout.vector_shape))
        if self._layout.vector_key == "proprio":
            return np.array_equal(self.vectors[slot], np.asarray(obs["proprio"], np.float32))
        return True

    def add(self, obs, action, reward: float, next_obs, terminated: bool, truncated: bool) -> None:
        """Store one env step. After `terminated or truncated` the next call starts a new episode.

        An `obs` that is not the previous `next_obs` (a reset the buffer was not
        told about, e.g. after resuming) also starts a new episode.
        """
        if self._continues_newest(obs):
            slot = (self.pos - 1) % self.capacity
        else:
            slot = self._write_obs(obs, 0)
        self.actions[slot] = np.asarray(action, np.float32).reshape(-1)
        self.rewards[slot] = reward
        self.terminated[slot] = bool(terminated)
        self._write_obs(next_obs, int(self.step_in_episode[slot]) + 1)
        self.has_next[slot] = True
        self.num_transitions += 1
        self._episode_open = not (terminated or truncated)

    # ------------------------------------------------------------------ sampling

    def _sampleable(self, idx: np.ndarray) -> np.ndarray:
        """Complete transitions whose oldest stacked frame has not been overwritten."""
        age = (self.pos - 1 - idx) % self.capacity  # 0 = newest slot
        reach = np.minimum(self.step_in_episode[idx], self.frame_stack - 1) if self.frames is not None else 0
        return self.has_next[idx] & (age + reach < self.size)

    def sample_indices(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        if self.num_transitions == 0:
            raise ValueError("cannot sample from a replay buffer with no complete transitions")
        idx = rng.integers(0, self.size, batch_size)
        bad = ~self._sampleable(idx)
        for _ in range(1000):  # rejection: almost every slot starts a sampleable transition
            if not bad.any():
                return idx
            idx[bad] = rng.integers(0, self.size, int(bad.sum()))
            bad[bad] = ~self._sampleable(idx[bad])
        raise ValueError("replay buffer holds too few sampleable transitions")

    def _stacked_frames(self, idx: np.ndarray) -> np.ndarray:
        """(B, H, W, 3k): frames idx-k+1 .. idx, oldest first, clipped at each episode's first frame."""
        k = self.frame_stack
        if k == 1:
            return self.frames[idx]
        back = np.arange(k - 1, -1, -1)  # oldest first, as the env concatenates them
        back = np.minimum(back[None, :], self.step_in_episode[idx][:, None])
        # Each pixel's C bytes as one item: the transpose then moves whole pixels, not single bytes.
        pixel = self.frames.view(np.dtype((np.void, self.frames.shape[-1]))).squeeze(-1)
        frames = pixel[(idx[:, None] - back) % self.capacity]  # (B, k, H, W)
        b, _, h, w = frames.shape
        stacked = np.ascontiguousarray(frames.transpose(0, 2, 3, 1))  # (B, H, W, k): stacks on the last axis
        return stacked.view(self.frames.dtype).reshape(b, h, w, -1)

    def _obs(self, idx: np.ndarray):
        if self.frames is None:
            return to_tensor(self.vectors[idx])
        obs = {"pixels": self._stacked_frames(idx)}
        if self.vectors is not None:
            obs["proprio"] = self.vectors[idx]
        return to_tensor(obs)

    def sample(self, batch_size: int, rng: np.random.Generator, n_step: int = 1, gamma: float = 0.99) -> Batch:
        """A minibatch of transitions; with `n_step` > 1, of n-step transitions.

        An n-step transition from slot i runs m = n steps, fewer where its episode ends first
        (terminated or truncated) or the buffer's newest slot comes first: reward = sum_{k<m}
        gamma^k r_{i+k}, next_obs = the observation m steps on, not_done = 1 - terminated of its
        last step, and `discount` = gamma^m for the bootstrap.
        """
        idx = self.sample_indices(batch_size, rng)
        if n_step <= 1:
            return Batch(
                obs=self._obs(idx),
                action=torch.from_numpy(self.actions[idx]),
                reward=torch.from_numpy(self.rewards[idx]),
                next_obs=self._obs((idx + 1) % self.capacity),
                not_done=torch.from_numpy(1.0 - self.terminated[idx].astype(np.float32)),
            )
        reward = self.rewards[idx].astype(np.float64)
        steps = np.ones(len(idx), np.int64)
        alive = np.ones(len(idx), np.bool_)
        for k in range(1, n_step):
            j = (idx + k) % self.capacity
            alive &= ~self.terminated[(j - 1) % self.capacity] & self.has_next[j]  # transition j continues it
            reward[alive] += gamma**k * self.rewards[j[alive]]  # only written slots: no arithmetic on unset memory
            steps += alive
        last = (idx + steps - 1) % self.capacity
        return Batch(
            obs=self._obs(idx),
            action=torch.from_numpy(self.actions[idx]),
            reward=torch.from_numpy(reward.astype(np.float32)),
            next_obs=self._obs((idx + steps) % self.capacity),
            not_done=torch.from_numpy(1.0 - self.terminated[last].astype(np.float32)),
            discount=torch.from_numpy((gamma ** steps.astype(np.float64)).astype(np.float32)),
        )

    # ------------------------------------------------------------------ checkpoints

    def state_dict(self) -> dict[str, np.ndarray]:
        """The filled slots as numpy arrays (ready for np.savez), plus where the circular order starts.

        The arrays are views, not copies: a checkpoint of a buffer that fills most
        of memory must not need that memory twice.
        """
        n = self.size
        state = {
            "actions": self.actions[:n],
            "rewards": self.rewards[:n],
            "terminated": self.terminated[:n],
            "has_next": self.has_next[:n],
            "step_in_episode": self.step_in_episode[:n],
            "oldest": np.array((self.pos - n) % self.capacity if n == self.capacity else 0),
            "episode_open": np.array(self._episode_open),
            "frame_stack": np.array(self.frame_stack),
        }
        if self.frames is not None:
            state["frames"] = self.frames[:n]
        if self.vectors is not None:
            state["vectors"] = self.vectors[:n]
        return state

    def load_state_dict(self, state) -> None:
        """Restore from `state_dict()`, or from a checkpoint's `NpzArrays`; keeps the newest `capacity` slots.

        Each array is written into this buffer's own memory, oldest slot first, and read from an
        `NpzArrays` row range by row range: a resume never holds the buffer twice.
        """
        arrays = state if hasattr(state, "read_rows") else _InMemory(state)
        if int(arrays["frame_stack"]) != self.frame_stack:
            raise ValueError(f"checkpoint has frame_stack={int(arrays['frame_stack'])}, buffer has {self.frame_stack}")
        saved = arrays.shape("has_next")[0]
        for key, array in (("frames", self.frames), ("vectors", self.vectors)):
            if (array is None) != (key not in arrays):
                raise ValueError(f"checkpoint and buffer disagree on whether observations have {key}")
            if array is not None and tuple(arrays.shape(key)) != (saved, *array.shape[1:]):
                raise ValueError(f"checkpoint {key} have shape {arrays.shape(key)}, buffer ({saved}, {array.shape[1:]})")
        keep = min(saved, self.capacity)
        oldest = int(arrays["oldest"])
        # Chronological slot r (0 = oldest) is saved row (oldest + r) % saved; restore r = saved-keep .. saved-1.
        first = saved - keep
        segments = []  # (saved rows start, stop, destination start)
        for r0, r1 in ((first, saved - oldest), (max(first, saved - oldest), saved)):
            if r1 > r0:
                segments.append(((oldest + r0) % saved, (oldest + r0) % saved + (r1 - r0), r0 - first))
        targets = {
            "has_next": self.has_next, "actions": self.actions, "rewards": self.rewards, "terminated": self.terminated,
            "step_in_episode": self.step_in_episode, "frames": self.frames, "vectors": self.vectors,
        }
        for key, array in targets.items():
            if array is not None:
                for start, stop, to in segments:
                    arrays.read_rows(key, start, stop, array[to : to + stop - start])
        self.has_next[keep:] = False
        if keep:
            self.has_next[keep - 1] = False  # the newest slot's next observation was never stored
        self.size = keep
        self.pos = keep % self.capacity
        self.num_transitions = int(self.has_next[:keep].sum())
        self._episode_open = bool(arrays["episode_open"]) and keep > 0


class _InMemory:
    """`state_dict()`'s arrays behind the reading interface of `dexsac.rundir.NpzArrays`."""

    def __init__(self, state: dict):
        self._state = {key: np.asarray(value) for key, value in state.items()}

    def __contains__(self, key: str) -> bool:
        return key in self._state

    def __getitem__(self, key: str) -> np.ndarray:
        return self._state[key]

    def shape(self, key: str) -> tuple[int, ...]:
        return self._state[key].shape

    def read_rows(self, key: str, start: int, stop: int, out: np.ndarray) -> None:
        out[...] = self._state[key][start:stop]
