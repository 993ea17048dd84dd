"""Soft Actor-Critic (Haarnoja et al. 2018, "SAC Algorithms and Applications"), from state or pixels.

Pixels follow the SAC-AE / DrQ routing: one encoder is shared by actor and critics, the
critic loss alone trains it, and the actor sees detached features (with `actor_trunk`, the
detached conv output through its own projection, as DrQ's and DrQ-v2's actors). The next observation's
features come from the online encoder, the features the next action is drawn from (DrQ-v2);
without CrossQ, `target_encoder=True` gives the target critics a Polyak-averaged copy of the
encoder instead (SAC-AE, DrQ). Proprioception is appended after the encoder. `augment_copies` is
DrQ's K = M: the batch under several augmentations, each transition's target the mean over its copies.

The loop, as the harness (dexsac/train.py) drives it:
    act      -> uniform random actions for `learning_starts` steps, then a ~ pi(.|s)
    observe  -> the transition goes into the replay buffer (each frame stored once)
    update   -> `updates_per_step` gradient steps on minibatches from the buffer (`learn`)

One gradient step (`learn`) reads top to bottom:
    update_critic  -> J_Q = E[(Q_i(s,a) - y)^2],  y = r + gamma (1 - d) (min_j Q'_j(s',a') - alpha log pi(a'|s'))
    update_actor   -> J_pi = E[alpha log pi(a|s) - min_j Q_j(s,a)],  a ~ pi(.|s) reparameterised
    update_alpha   -> J_alpha = E[-log alpha (log pi(a|s) + H_target)]
    soft_update    -> theta' <- (1 - tau) theta' + tau theta

`crossq` swaps the critics for CrossQ's (Bhatt et al., ICLR 2024): BatchRenorm layers, no target
copies, and Q'(s', a') read from the same pass as Q(s, a) (`_joint_pass_q`). `n_step`
bootstraps after up to n rewards (y = sum_k gamma^k r_k + gamma^m ...).
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, replace
from typing import ClassVar, Literal

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from dexsac.agents.networks import (
    Actor,
    BatchRenorm,
    ObservationEncoder,
    TwinQ,
    batch_renorm_layers,
    preset_filters,
    random_colour,
    random_shift,
    trunk,
)
from dexsac.settings import check_choices, check_fields, require
from dexsac.observations import action_dim, index, observation_layout, to_tensor
from dexsac.replay import Batch, ReplayBuffer


@dataclass
class SACConfig:
    """SAC hyperparameters. Defaults: CrossQ critics with n-step returns at half an update per env step,
    chosen on 5-seed time-to-solve on the valve (BENCHMARKS.md); the paper's (table 1) are noted beside.

    Fields left None depend on the observation; `resolved` fills them in, and config.json records that.
    From pixels alone (no joint readings: the DeepMind Control benchmark) the defaults are DrQ's: target
    critics, one update per env step, initial temperature 0.1. CrossQ's critics did not learn there.
    """

    lr: float = 1e-3
    """Adam learning rate of actor, critics (and encoder) and temperature (CrossQ's; the SAC paper's is 3e-4)."""
    batch_size: int = 256
    """Transitions per gradient step."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """Hidden layer widths of the actor and of each critic."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Polyak rate of the target critics."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity, in transitions (at most the run's steps are allocated)."""
    learning_starts: int = 100
    """Env steps of uniformly random actions before the first update (the paper: 5000)."""
    updates_per_step: float | None = None
    """Gradient steps per env step once learning has started; None: 0.5 (one every other step), 1 from pixels alone (the paper's, DrQ's)."""
    init_alpha: float | None = None
    """Initial entropy temperature; None: 1, 0.1 from pixels alone (DrQ's)."""
    autotune_alpha: bool = True
    """Learn alpha towards `target_entropy`; False keeps it at `init_alpha`."""
    target_entropy: float | None = None
    """Entropy target of the policy; None means -dim(A)."""
    actor_update_every: int = 3
    """Update actor and alpha every N critic updates (CrossQ 3, DrQ/SAC-AE 2, the SAC paper 1)."""
    target_update_every: int = 1
    """Polyak-update the targets every N critic updates (SAC-AE uses 2)."""
    encoder: Literal["compact", "paper", "drq"] = "compact"
    """Pixel encoder preset: "compact" (CPUs: the paper's scale, strided), "paper" (the SAC paper's), "drq" (GPUs)."""
    encoder_filters: int | None = None
    """Filters per conv layer; None: the preset's for the image size (compact 4, 16 from 64 px; paper 4; drq 32)."""
    feature_dim: int = 50
    """Width of the encoder's Linear-LayerNorm-tanh projection (SAC-AE); 0 feeds raw conv features."""
    actor_trunk: bool = False
    """From pixels: the actor reads the detached conv output through its own projection, which the actor
    loss trains (DrQ's and DrQ-v2's actors); off: it reads the critics' projected features, detached."""
    target_encoder: bool = False
    """Target critics read a Polyak-averaged copy of the encoder (SAC-AE, DrQ); off: the online encoder's next-obs features (DrQ-v2)."""
    encoder_tau: float = 0.05
    """Polyak rate of the target encoder (SAC-AE), with `target_encoder`."""
    augment: bool = True
    """Random-shift augmentation of obs and next_obs pixels in updates (DrQ)."""
    augment_pad: int = 4
    """Maximum shift, in pixels, of the augmentation."""
    augment_colour: float = 0.0
    """Colour augmentation of obs and next_obs pixels in updates, per image: brightness, contrast and saturation
    x U(1 - s, 1 + s), hue turned by U(-s/2, s/2) (torchvision's ColorJitter(s, s, s, s/2)); 0: off."""
    augment_copies: int = 1
    """From pixels: each update's batch under this many independent augmentations; the critic and actor losses
    span them all (DrQ's actor sees one), each transition's target the mean over its copies' (DrQ's K = M, 2)."""
    precision: Literal["fp32", "bf16"] = "fp32"
    """Compute precision: "bf16" runs encoder convs and hidden layers under bfloat16 autocast (faster on AVX512-BF16/AMX CPUs and GPUs); outputs, losses and weights stay float32."""
    crossq: bool | None = None
    """CrossQ (Bhatt et al., ICLR 2024): BatchRenorm in the critics (and, with `crossq_actor_norm`, the actor), no target critics, one joint critic pass over [(s, a); (s', a')] so the batch statistics cover both halves, the s' half's Q detached as the target. None: on, except from pixels alone."""
    crossq_actor_norm: bool | None = None
    """With `crossq`: BatchRenorm layers in the actor too (the paper's and sb3-contrib's); it acts and draws next actions with the running statistics. None: on from state, off from pixels (on detached pixel features it diverged in 2 of 5 seeds)."""
    batch_renorm_momentum: float = 0.1
    """With `crossq`: rate at which BatchRenorm's running statistics follow the batches'."""
    batch_renorm_warmup: int = 100_000
    """With `crossq`: training batches of plain batch normalisation before BatchRenorm renormalises towards the running statistics."""
    adam_beta1: float = 0.5
    """Adam's beta1 for actor, critics and encoder (CrossQ uses 0.5); the temperature's keeps 0.9."""
    n_step: int = 3
    """Bootstrap after n steps: targets from n-step returns of the replay buffer (DrQ-v2 uses 3), cut short where an episode ends."""
    critic_hidden_sizes: tuple[int, ...] | None = None
    """Hidden layer widths of each critic; None: `hidden_sizes` (CrossQ's paper widens them to 2048)."""

    RESOLVED: ClassVar[tuple[str, ...]] = ("crossq", "updates_per_step", "init_alpha", "encoder_filters")
    """The fields `resolved` sets where None."""

    def __post_init__(self):
        self.hidden_sizes = tuple(self.hidden_sizes)
        self.critic_hidden_sizes = tuple(self.critic_hidden_sizes) if self.critic_hidden_sizes else None

    def resolved(self, observation_space: spaces.Space) -> SACConfig:
        """A copy with the fields left None set for this observation space (unchanged where they are set)."""
        layout = observation_layout(observation_space)
        pixels_alone = layout.pixels is not None and layout.vector_key is None

        def pick(value, default, from_pixels_alone):
            return value if value is not None else (from_pixels_alone if pixels_alone else default)

        return replace(
            self,
            crossq=pick(self.crossq, True, False),
            updates_per_step=pick(self.updates_per_step, 0.5, 1.0),
            init_alpha=pick(self.init_alpha, 1.0, 0.1),
            encoder_filters=preset_filters(self.encoder, self.encoder_filters, layout.pixels and layout.pixels[0]),
        )

    def validate(self) -> None:
        check_choices(self)
        check_fields(
            self,
            positive=("lr", "batch_size", "buffer_size", "updates_per_step", "init_alpha", "actor_update_every",
                      "target_update_every", "encoder_filters", "n_step", "batch_renorm_momentum",
                      "augment_copies"),
            non_negative=("learning_starts", "feature_dim", "augment_pad", "batch_renorm_warmup", "augment_colour"),
            fractions=("gamma", "tau", "encoder_tau"),
            finite=("target_entropy",),
        )
        for name in ("hidden_sizes", "critic_hidden_sizes"):
            widths = getattr(self, name)
            require(widths is None or (len(widths) > 0 and all(w > 0 for w in widths)),
                    f"--{name.replace('_', '-')} must be positive widths, got {widths}")
        require(self.augment_colour <= 1, f"--augment-colour must be in [0, 1], got {self.augment_colour}")
        require(self.augment_copies == 1 or (self.augment and self.augment_pad > 0) or self.augment_colour > 0,
                f"--augment-copies {self.augment_copies} needs an augmentation (--augment-pad or --augment-colour)")
        require(0 <= self.adam_beta1 < 1, f"--adam-beta1 must be in [0, 1), got {self.adam_beta1}")
        require(not (self.crossq and self.target_encoder),
                "--target-encoder needs --no-crossq: CrossQ has no target critics")
        require(self.batch_renorm_momentum <= 1, f"--batch-renorm-momentum must be in (0, 1], got {self.batch_renorm_momentum}")
        require(self.batch_size <= self.buffer_size,
                f"--batch-size {self.batch_size} is larger than --buffer-size {self.buffer_size}")


def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """Polyak averaging in place: target <- (1 - tau) target + tau source (buffers copied)."""
    with torch.no_grad():
        for t, s in zip(target.parameters(), source.parameters()):
            t.lerp_(s, tau)
        for t, s in zip(target.buffers(), source.buffers()):
            t.copy_(s)


class SAC:
    """The agent: networks, optimisers and its replay buffer; `act`, `observe`, `update` drive it."""

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        config: SACConfig | None = None,
        *,
        device: str | torch.device = "cpu",
        seed: int = 0,
        total_steps: int | None = None,
        frame_stack: int = 1,
    ):
        self.config = cfg = (config or SACConfig()).resolved(observation_space)
        cfg.validate()
        self.device = torch.device(device)
        self.observation_space, self.action_space = observation_space, action_space
        self.action_dim = action_dim(action_space, "SAC")
        self.action_shape = action_space.shape
        self.target_entropy = -float(self.action_dim) if cfg.target_entropy is None else float(cfg.target_entropy)

        self._make_networks(observation_space)
        self.log_alpha = torch.tensor(math.log(cfg.init_alpha), device=self.device, requires_grad=True)

        # Fused Adam: one kernel per parameter group (CPU and CUDA).
        adam = dict(lr=cfg.lr, fused=True, betas=(cfg.adam_beta1, 0.999))
        # The encoder belongs to the critic's optimiser: only the critic loss trains it.
        self.critic_optimizer = torch.optim.Adam([*self.critic.parameters(), *self.encoder.parameters()], **adam)
        actor_trunk = self.actor_trunk.parameters() if self.actor_trunk is not None else ()
        self.actor_optimizer = torch.optim.Adam([*self.actor.parameters(), *actor_trunk], **adam)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=cfg.lr, fused=True)
        self.num_updates = 0

        # The loop's state: the buffer (made at the first `observe`), exploration and sampling draws.
        self.rng = np.random.default_rng(seed)
        self.buffer: ReplayBuffer | None = None
        self.buffer_capacity = min(cfg.buffer_size, total_steps or cfg.buffer_size)
        self.frame_stack = frame_stack
        self.transitions = 0
        self.update_debt = 0.0

    def _make_networks(self, observation_space: spaces.Space) -> None:
        cfg, bf16 = self.config, self.config.precision == "bf16"
        self.encoder = ObservationEncoder(observation_space, cfg.encoder, cfg.feature_dim, cfg.encoder_filters, bf16)
        self.encoder.to(self.device)
        self.pixels = self.encoder.pixels
        self.copies = cfg.augment_copies if self.pixels else 1  # augmented copies of each update's batch
        feat = self.encoder.out_dim
        brn = dict(momentum=cfg.batch_renorm_momentum, warmup_steps=cfg.batch_renorm_warmup) if cfg.crossq else None
        norm_actor = cfg.crossq and (cfg.crossq_actor_norm if cfg.crossq_actor_norm is not None else not self.pixels)
        actor_norm = (lambda n: BatchRenorm(n, **brn)) if norm_actor else None
        self.actor = Actor(feat, self.action_dim, cfg.hidden_sizes, bf16=bf16, norm=actor_norm).to(self.device)
        # The actor's own projection of the conv output (its optimiser's, saved as "actor_trunk").
        self.actor_trunk = None
        if self.pixels and cfg.actor_trunk:
            self.actor_trunk = trunk(self.encoder.conv.repr_dim, cfg.feature_dim).to(self.device)
        critic_hidden = cfg.critic_hidden_sizes or cfg.hidden_sizes
        self.critic = TwinQ(feat + self.action_dim, critic_hidden, bf16=bf16, batch_renorm=brn).to(self.device)
        # CrossQ has no target critics: the joint pass's s' half is the target.
        self.target_critic = None if cfg.crossq else copy.deepcopy(self.critic).requires_grad_(False)
        self.target_encoder = (
            copy.deepcopy(self.encoder).requires_grad_(False) if self.pixels and cfg.target_encoder else None
        )
        # BatchRenorm layers rest in eval mode (running statistics: acting, next actions, the actor's Q);
        # an update switches them to training mode for the passes whose batch statistics they learn from.
        self._actor_norms, self._critic_norms = batch_renorm_layers(self.actor), batch_renorm_layers(self.critic)
        _set_training(self._actor_norms + self._critic_norms, False)

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.detach().exp()

    # ------------------------------------------------------------------ the loop

    def act(self, obs, deterministic: bool = False) -> np.ndarray:
        """Actions in [-1, 1] for a batch of observations; uniform random until `learning_starts` transitions."""
        n = len(obs["pixels"] if isinstance(obs, dict) else obs)
        if not deterministic and self.transitions < self.config.learning_starts:
            return self.rng.uniform(-1.0, 1.0, (n, *self.action_shape)).astype(np.float32)
        with torch.inference_mode():
            _, features = self.encoder.encode(to_tensor(obs, self.device), self.actor_trunk)
            action = self.actor.deterministic(features) if deterministic else self.actor.sample(features)[0]
        return action.cpu().numpy().reshape(n, *self.action_shape)

    def observe(self, obs, action, reward, next_obs, terminated, truncated) -> None:
        """Store a batch of one transition (`next_obs` is the observation the step ended in)."""
        if len(reward) != 1:
            raise ValueError(f"SAC learns from one env; got a batch of {len(reward)} transitions")
        if self.buffer is None:
            self.buffer = self._new_buffer()
        self.buffer.add(index(obs, 0), action[0], float(reward[0]), index(next_obs, 0), bool(terminated[0]),
                        bool(truncated[0]))
        self.transitions += 1

    def update(self, progress: float | None = None) -> dict[str, float] | None:
        """The gradient steps now due (a fraction of `updates_per_step` carries over); None when none was."""
        cfg = self.config
        if self.transitions < cfg.learning_starts or self.buffer is None or len(self.buffer) < cfg.batch_size:
            return None
        self.update_debt += cfg.updates_per_step
        metrics = None
        while self.update_debt >= 1:
            metrics = self.learn(self.buffer.sample(cfg.batch_size, self.rng, cfg.n_step, cfg.gamma))
            self.update_debt -= 1
        return metrics

    def _new_buffer(self) -> ReplayBuffer:
        return ReplayBuffer(self.observation_space, self.action_space, self.buffer_capacity, self.frame_stack)

    # ------------------------------------------------------------------ learning

    def _augment(self, obs):
        if not self.pixels:
            return obs
        pixels = random_shift(obs["pixels"], self.config.augment_pad) if self.config.augment else obs["pixels"]
        return {**obs, "pixels": random_colour(pixels, self.config.augment_colour)}

    def learn(self, batch: Batch) -> dict[str, float]:
        """One gradient step of the critics (and, on schedule, actor and alpha), then the target update."""
        device = self.device
        # gamma^m (n-step samples) times 1 - terminated: the bootstrap's weight, in `not_done`.
        not_done = batch.not_done if batch.discount is None else batch.not_done * batch.discount / self.config.gamma
        batch = Batch(
            obs=_to(batch.obs, device),
            action=batch.action.to(device),
            reward=batch.reward.to(device),
            next_obs=_to(batch.next_obs, device),
            not_done=not_done.to(device),
        )
        if self.copies > 1:  # DrQ's K = M: rows i, B + i, ... are one transition, each copy augmented on its own
            rows = torch.arange(len(batch.reward), device=device).repeat(self.copies)
            parts = {name: part for name, part in batch._asdict().items() if part is not None}
            batch = batch._replace(**{name: index(part, rows) for name, part in parts.items()})
        batch = batch._replace(obs=self._augment(batch.obs), next_obs=self._augment(batch.next_obs))
        actor_steps = (self.num_updates + 1) % self.config.actor_update_every == 0
        # Encoded once: the critics' features with grads, the actor's detached (or, on its steps, through its trunk).
        features, actor_features = self.encoder.encode(batch.obs, self.actor_trunk if actor_steps else None)
        metrics = self.update_critic(batch, features)
        self.num_updates += 1
        if actor_steps:
            metrics |= self.update_actor(features.detach(), actor_features)
            if self.config.autotune_alpha:
                metrics |= self.update_alpha(metrics["entropy"])
        if self.target_critic is not None and self.num_updates % self.config.target_update_every == 0:
            soft_update(self.target_critic, self.critic, self.config.tau)
            if self.target_encoder is not None:
                soft_update(self.target_encoder, self.encoder, self.config.encoder_tau)
        metrics["alpha"] = self.alpha.item()
        return metrics

    def update_critic(self, batch: Batch, features: torch.Tensor) -> dict[str, float]:
        """Twin soft-Q regression onto the clipped double-Q target; also trains the encoder.

        y = r + gamma (1 - d) (min_j Q'_j(s', a') - alpha log pi(a'|s')), a' ~ pi(.|s') from the online
        encoder's features of s'. Q' is the target critics' (`_target_critic_q`) or, with CrossQ, the
        critics' own from the joint pass (`_joint_pass_q`).
        """
        with torch.no_grad():
            next_features, next_actor_features = self.encoder.encode(batch.next_obs, self.actor_trunk)
            next_action, next_log_prob = self.actor.sample(next_actor_features)
        read_q = self._joint_pass_q if self.config.crossq else self._target_critic_q
        q, next_q = read_q(batch, features, next_features, next_action)  # (2, B) each, next_q without gradient
        with torch.no_grad():
            soft_value = next_q.min(dim=0).values - self.alpha * next_log_prob  # V(s')
            target = batch.reward + self.config.gamma * batch.not_done * soft_value
            if self.copies > 1:  # DrQ's K: one target per transition, the mean over its copies
                target = target.view(self.copies, -1).mean(dim=0).repeat(self.copies)
        critic_loss = (q - target).pow(2).mean(dim=1).sum()  # sum over the two critics of their MSE

        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optimizer.step()
        return {"critic_loss": critic_loss.item(), "q_mean": q.detach().mean().item()}

    def _target_critic_q(self, batch: Batch, features, next_features, next_action):
        """Q(s, a), and Q'(s', a') from the target critics (on the target encoder's features, if any)."""
        with torch.no_grad():
            target_features = next_features if self.target_encoder is None else self.target_encoder(batch.next_obs)
            next_q = self.target_critic(target_features, next_action)
        return self.critic(features, batch.action), next_q

    def _joint_pass_q(self, batch: Batch, features, next_features, next_action):
        """CrossQ: one critic pass over [(s, a); (s', a')] in BatchRenorm's training mode, no target critics.

        The batch statistics span both halves, so the s half's loss also reaches the s' half's
        activations; the s' half's Q-values are detached, the target.
        """
        n = batch.action.shape[0]
        _set_training(self._critic_norms, True)
        q_all = self.critic(torch.cat([features, next_features]), torch.cat([batch.action, next_action]))  # (2, 2B)
        _set_training(self._critic_norms, False)
        return q_all[:, :n], q_all[:, n:].detach()

    def update_actor(self, features: torch.Tensor, actor_features: torch.Tensor | None = None) -> dict[str, float]:
        """Reparameterised policy step on (detached) features; the critics are held fixed.

        `actor_features` (default: `features`) are what the actor reads: its own trunk's, with `actor_trunk`.

        With CrossQ the actor's BatchRenorm layers learn from this batch (training mode); the
        critics read theirs in eval mode (running statistics), as in sb3-contrib.
        """
        _set_training(self._actor_norms, True)
        action, log_prob = self.actor.sample(features if actor_features is None else actor_features)
        _set_training(self._actor_norms, False)
        # Frozen critic weights: gradients flow through Q to the action only, saving their weight grads.
        self.critic.requires_grad_(False)
        q = self.critic(features, action).min(dim=0).values
        self.critic.requires_grad_(True)
        actor_loss = (self.alpha * log_prob - q).mean()

        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optimizer.step()
        return {"actor_loss": actor_loss.item(), "entropy": -log_prob.detach().mean().item()}

    def update_alpha(self, entropy: float) -> dict[str, float]:
        """Temperature step: alpha falls while the policy's entropy is above the target, rises below it."""
        # J(alpha) = log alpha (H - H_target), with H = -E[log pi]: its gradient in log alpha is
        # H - H_target, set directly rather than through autograd.
        gap = entropy - self.target_entropy
        alpha_loss = self.log_alpha.item() * gap
        self.log_alpha.grad = torch.full_like(self.log_alpha, gap)
        self.alpha_optimizer.step()
        return {"alpha_loss": alpha_loss, "alpha": self.alpha.item()}

    # ------------------------------------------------------------------ checkpoints

    def state_dict(self) -> dict:
        """Networks, optimisers, counters and draws; "replay" holds the buffer's arrays (saved apart)."""
        state = {
            "config": asdict(self.config),
            "encoder": self.encoder.state_dict(),
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "log_alpha": self.log_alpha.detach().cpu(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "alpha_optimizer": self.alpha_optimizer.state_dict(),
            "num_updates": self.num_updates,
            "transitions": self.transitions,
            "update_debt": self.update_debt,
            "rng": self.rng.bit_generator.state,
        }
        if self.target_critic is not None:
            state["target_critic"] = self.target_critic.state_dict()
        if self.target_encoder is not None:
            state["target_encoder"] = self.target_encoder.state_dict()
        if self.actor_trunk is not None:
            state["actor_trunk"] = self.actor_trunk.state_dict()
        if self.buffer is not None:
            state["replay"] = self.buffer.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        """Restore `state_dict()`; without "replay" (an evaluation, or an older checkpoint) the buffer starts empty."""
        for name in ("encoder", "actor", "critic"):
            getattr(self, name).load_state_dict(state[name])
        if self.target_critic is not None:
            self.target_critic.load_state_dict(state["target_critic"])
        if self.target_encoder is not None:
            self.target_encoder.load_state_dict(state["target_encoder"])
        if self.actor_trunk is not None:
            self.actor_trunk.load_state_dict(state["actor_trunk"])
        with torch.no_grad():
            self.log_alpha.copy_(torch.as_tensor(state["log_alpha"]))
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.alpha_optimizer.load_state_dict(state["alpha_optimizer"])
        self.num_updates = int(state["num_updates"])
        self.transitions = int(state["transitions"])
        self.update_debt = float(state["update_debt"])
        self.rng.bit_generator.state = state["rng"]
        if state.get("replay") is not None:
            self.buffer = self._new_buffer()
            self.buffer.load_state_dict(state["replay"])


def _set_training(norms: list[nn.Module], mode: bool) -> None:
    for norm in norms:
        norm.training = mode


def _to(obs, device: torch.device):
    if isinstance(obs, dict):
        return {k: v.to(device, non_blocking=True) for k, v in obs.items()}
    return obs.to(device, non_blocking=True)
