"""Soft Actor-Critic (Haarnoja et al. 2018, "SAC Algorithms and Applications"), state or pixels.

Pixels follow the SAC-AE / DrQ routing: one encoder is shared by actor and
critics, the critic loss alone trains it, and the actor sees detached features.
By default the target critics read the online encoder's features of the next
observation, the same features the next action is drawn from (DrQ-v2: one encoder
pass per update fewer); `target_encoder=True` gives them a slowly-moving copy of
the encoder instead (SAC-AE, DrQ). Proprioception is appended after the encoder
(see `ObservationEncoder`).

One update (`SAC.update`) reads top to bottom:
    update_critic  -> J_Q = E[(Q_i(s,a) - y)^2],  y = r + gamma (1 - d) (min_j Q'_j(s',a') - alpha log pi(a'|s'))
    update_actor   -> J_pi = E[alpha log pi(a|s) - min_j Q_j(s,a)],  a ~ pi(.|s) reparameterised
    update_alpha   -> J_alpha = E[-log alpha (log pi(a|s) + H_target)]
    soft_update    -> theta' <- (1 - tau) theta' + tau theta
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from dexsac.agents.networks import Actor, ObservationEncoder, TwinQ, preset_filters, random_shift, saved_filters
from dexsac.replay import Batch


@dataclass
class SACConfig:
    """SAC hyperparameters; defaults are the SAC paper's (table 1) unless noted."""

    lr: float = 3e-4
    """Adam learning rate of actor, critics (and encoder) and temperature."""
    batch_size: int = 256
    """Transitions per gradient step."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """Hidden layer widths of the actor and of each critic."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Polyak rate of the target critics."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity, in transitions."""
    learning_starts: int = 5_000
    """Env steps of uniformly random actions before the first update."""
    updates_per_step: int = 1
    """Gradient steps per env step once learning has started."""
    init_alpha: float = 1.0
    """Initial entropy temperature."""
    autotune_alpha: bool = True
    """Learn alpha towards `target_entropy`; False keeps it at `init_alpha`."""
    target_entropy: float | None = None
    """Entropy target of the policy; None means -dim(A)."""
    actor_update_every: int = 1
    """Update actor and alpha every N critic updates (DrQ/SAC-AE use 2)."""
    target_update_every: int = 1
    """Polyak-update the targets every N critic updates (SAC-AE uses 2)."""
    encoder: Literal["compact", "paper", "drq"] = "compact"
    """Pixel encoder preset: "compact" (CPUs: the paper's scale, strided), "paper" (the SAC paper's), "drq" (GPUs)."""
    encoder_filters: int | None = None
    """Filters per conv layer; None: the preset's (compact 4, paper 4, drq 32), filled in when the config is made, so config.json records the count."""
    feature_dim: int = 50
    """Width of the encoder's Linear-LayerNorm-tanh projection (SAC-AE); 0 feeds raw conv features."""
    target_encoder: bool = False
    """Target critics read a Polyak-averaged copy of the encoder (SAC-AE, DrQ); off: the online encoder's next-obs features (DrQ-v2)."""
    encoder_tau: float = 0.05
    """Polyak rate of the target encoder (SAC-AE), with `target_encoder`."""
    augment: bool = True
    """Random-shift augmentation of obs and next_obs pixels in updates (DrQ)."""
    augment_pad: int = 4
    """Maximum shift, in pixels, of the augmentation."""
    precision: Literal["fp32", "bf16"] = "fp32"
    """Compute precision: "bf16" runs encoder convs and hidden layers under bfloat16 autocast (faster on AVX512-BF16/AMX CPUs and GPUs); outputs, losses and weights stay float32."""

    def __post_init__(self):
        self.encoder_filters = preset_filters(self.encoder, self.encoder_filters)

    @staticmethod
    def read_saved(data: dict) -> dict:
        """A config.json's settings as today's: what an older dexsac meant where it wrote less or None."""
        data = {"target_encoder": True, **data}  # written before 2026-12-13: the runs had a target encoder
        data["encoder_filters"] = saved_filters(data.get("encoder", "compact"), data.get("encoder_filters"))
        return data

    def to_dict(self) -> dict:
        return asdict(self)


def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """Polyak averaging in place: target <- (1 - tau) target + tau source (buffers copied)."""
    with torch.no_grad():
        targets, sources = list(target.parameters()), list(source.parameters())
        if targets:  # one op for all of them (a foreach op refuses an empty list)
            torch._foreach_lerp_(targets, sources, tau)
        for t, s in zip(target.buffers(), source.buffers()):
            t.copy_(s)


def _to_device(obs, device: torch.device):
    if isinstance(obs, dict):
        return {k: v.to(device, non_blocking=True) for k, v in obs.items()}
    return obs.to(device, non_blocking=True)


class SAC:
    """The agent: networks, optimisers, `act` for one observation, `update` for one minibatch."""

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        config: SACConfig | None = None,
        device: str | torch.device = "cpu",
    ):
        if not isinstance(action_space, spaces.Box):
            raise ValueError(f"SAC needs Box actions, got {type(action_space).__name__}")
        if not (np.all(action_space.low == -1) and np.all(action_space.high == 1)):
            raise ValueError("SAC expects actions rescaled to [-1, 1] (make_env does this)")
        self.config = cfg = config or SACConfig()
        self.device = torch.device(device)
        self.observation_space = observation_space
        self.action_dim = int(math.prod(action_space.shape))
        self.action_shape = action_space.shape
        self.target_entropy = -float(self.action_dim) if cfg.target_entropy is None else float(cfg.target_entropy)

        if cfg.precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be fp32 or bf16, got {cfg.precision!r}")
        bf16 = cfg.precision == "bf16"
        self.encoder = ObservationEncoder(observation_space, cfg.encoder, cfg.feature_dim, cfg.encoder_filters, bf16)
        self.encoder.to(self.device)
        self.pixels = self.encoder.pixels
        feat = self.encoder.out_dim
        self.actor = Actor(feat, self.action_dim, cfg.hidden_sizes, bf16=bf16).to(self.device)
        self.critic = TwinQ(feat + self.action_dim, cfg.hidden_sizes, bf16=bf16).to(self.device)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.target_encoder = (
            copy.deepcopy(self.encoder).requires_grad_(False) if self.pixels and cfg.target_encoder else None
        )
        self.log_alpha = torch.tensor(math.log(cfg.init_alpha), device=self.device, requires_grad=True)

        # Fused Adam: one kernel per parameter group (CPU and CUDA, torch >= 2.4); ~5% faster than foreach here.
        adam = dict(lr=cfg.lr, fused=True)
        # The encoder belongs to the critic's optimiser: only the critic loss trains it.
        self.critic_optimizer = torch.optim.Adam([*self.critic.parameters(), *self.encoder.parameters()], **adam)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), **adam)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], **adam)
        self.num_updates = 0

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.detach().exp()

    # ------------------------------------------------------------------ acting

    def _obs_tensor(self, obs):
        """One env observation -> a batch of one, laid out as the replay buffer returns it."""
        if not self.pixels:
            return torch.as_tensor(np.asarray(obs, np.float32), device=self.device).unsqueeze(0)
        # H x W x 3k -> (1, 3k, H, W) with channels-last strides: a view, as the replay buffer's batches are.
        batch = {"pixels": torch.as_tensor(np.ascontiguousarray(obs["pixels"])).permute(2, 0, 1).unsqueeze(0)}
        if "proprio" in obs:
            batch["proprio"] = torch.as_tensor(np.asarray(obs["proprio"], np.float32)).unsqueeze(0)
        return _to_device(batch, self.device)

    @torch.inference_mode()
    def act(self, obs, deterministic: bool = False) -> np.ndarray:
        """Action in [-1, 1] for ONE unbatched observation (array, or dict of arrays)."""
        features = self.encoder(self._obs_tensor(obs))
        action = self.actor.deterministic(features) if deterministic else self.actor.sample(features)[0]
        return action[0].cpu().numpy().reshape(self.action_shape)

    # ------------------------------------------------------------------ learning

    def _augment(self, obs):
        if not (self.pixels and self.config.augment):
            return obs
        return {**obs, "pixels": random_shift(obs["pixels"], self.config.augment_pad)}

    def update(self, batch: Batch) -> dict[str, float]:
        """One gradient step of the critics (and, on schedule, actor and alpha), then the target update."""
        obs = self._augment(_to_device(batch.obs, self.device))
        next_obs = self._augment(_to_device(batch.next_obs, self.device))
        batch = batch._replace(
            obs=obs,
            next_obs=next_obs,
            action=batch.action.to(self.device),
            reward=batch.reward.to(self.device),
            not_done=batch.not_done.to(self.device),
        )
        features = self.encoder(batch.obs)  # encoded once: grads for the critic, detached for the actor
        metrics = self.update_critic(batch, features)
        self.num_updates += 1
        if self.num_updates % self.config.actor_update_every == 0:
            metrics |= self.update_actor(features.detach())
            if self.config.autotune_alpha:
                metrics |= self.update_alpha(metrics["entropy"])
        if self.num_updates % self.config.target_update_every == 0:
            soft_update(self.target_critic, self.critic, self.config.tau)
            if self.target_encoder is not None:
                soft_update(self.target_encoder, self.encoder, self.config.encoder_tau)
        metrics["alpha"] = self.alpha.item()
        return metrics

    def update_critic(self, batch: Batch, features: torch.Tensor | None = None) -> dict[str, float]:
        """Twin soft-Q regression onto the clipped double-Q target; also trains the encoder."""
        if features is None:
            features = self.encoder(batch.obs)
        with torch.no_grad():
            next_features = self.encoder(batch.next_obs)
            next_action, next_log_prob = self.actor.sample(next_features)
            target_features = next_features if self.target_encoder is None else self.target_encoder(batch.next_obs)
            next_q = self.target_critic(target_features, next_action).min(dim=0).values
            soft_value = next_q - self.alpha * next_log_prob  # V(s') = min Q'(s', a') - alpha log pi(a'|s')
            target = batch.reward + self.config.gamma * batch.not_done * soft_value

        q = self.critic(features, batch.action)  # (2, B)
        critic_loss = (q - target).pow(2).mean(dim=1).sum()  # sum over the two critics of their MSE

        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optimizer.step()
        return {"critic_loss": critic_loss.item(), "q_mean": q.detach().mean().item()}

    def update_actor(self, features: torch.Tensor) -> dict[str, float]:
        """Reparameterised policy step on (detached) features; the critics are held fixed."""
        action, log_prob = self.actor.sample(features)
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
        # J(alpha) = E[-log alpha (log pi + H_target)] = log alpha (H - H_target), with H = -E[log pi]:
        # its gradient in log alpha is H - H_target, set directly rather than through autograd.
        gap = entropy - self.target_entropy
        alpha_loss = self.log_alpha.item() * gap
        self.log_alpha.grad = torch.full_like(self.log_alpha, gap)
        self.alpha_optimizer.step()
        return {"alpha_loss": alpha_loss, "alpha": self.alpha.item()}

    # ------------------------------------------------------------------ checkpoints

    def state_dict(self) -> dict:
        state = {
            "config": self.config.to_dict(),
            "encoder": self.encoder.state_dict(),
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "target_critic": self.target_critic.state_dict(),
            "log_alpha": self.log_alpha.detach().cpu(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "alpha_optimizer": self.alpha_optimizer.state_dict(),
            "num_updates": self.num_updates,
        }
        if self.target_encoder is not None:
            state["target_encoder"] = self.target_encoder.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        for name in ("encoder", "actor", "critic", "target_critic"):
            getattr(self, name).load_state_dict(state[name])
        if self.target_encoder is not None:
            self.target_encoder.load_state_dict(state["target_encoder"])
        with torch.no_grad():
            self.log_alpha.copy_(torch.as_tensor(state["log_alpha"]))
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.alpha_optimizer.load_state_dict(state["alpha_optimizer"])
        self.num_updates = int(state["num_updates"])
