"""Proximal Policy Optimisation (Schulman et al. 2017), clipped objective, GAE, vector envs; state or pixels.

The baseline against SAC, written after CleanRL's ppo_continuous_action.py: a diagonal
Gaussian policy with a state-independent log-std, a separate value MLP (64x64 tanh,
orthogonal init) for state; for pixels the SAC encoder (`ObservationEncoder`: conv net on
obs/255 - 0.5, proprio appended) is shared by policy and value and trained by both losses.
Actions are sampled unbounded and clipped to [-1, 1] only when sent to the env; the rollout
keeps the unclipped sample, whose log-probability is the one the ratio needs.

The loop, as the harness (dexsac/train.py) drives it, over `num_envs` envs at once:
    act      -> a ~ pi_old(.|s), with log pi_old(a|s) and V_old(s) kept for the rollout
    observe  -> the step's rewards and ends; V(s_final) where a time limit cut an episode
    update   -> once num_steps steps are in: compute_gae, then update_epochs passes over
                num_minibatches shuffled minibatches of
                L = clipped_surrogate_loss - ent_coef H[pi] + vf_coef value_loss
        delta_t = r_t + gamma (1 - term_t) V(s_{t+1}) - V(s_t)
        A_t     = delta_t + gamma lambda (1 - done_t) A_{t+1},     R_t = A_t + V(s_t)

A termination never bootstraps. A truncation (time limit) bootstraps from V(s_final), the
value of the observation the episode really ended in, which `observe` receives as next_obs.
A checkpoint keeps the agent and its normalisers, not a rollout in progress: a resumed run
starts a fresh rollout, as it starts fresh episodes.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import ClassVar, Literal

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from dexsac.agents.networks import ObservationEncoder, preset_filters
from dexsac.settings import check_choices, check_fields, require
from dexsac.observations import action_dim, index, observation_layout, to_tensor


@dataclass
class PPOConfig:
    """PPO hyperparameters; defaults are CleanRL's ppo_continuous_action.py unless noted."""

    num_envs: int = 1
    """Parallel envs. 1 (CleanRL) suits a 2-core machine: workers + torch threads must not exceed the cores."""
    num_steps: int = 2048
    """Rollout length per env; a rollout holds num_envs * num_steps transitions."""
    gamma: float = 0.99
    """Discount factor (also of the return that reward normalisation tracks)."""
    gae_lambda: float = 0.95
    """GAE lambda: 0 is the one-step TD advantage, 1 the Monte-Carlo advantage."""
    lr: float = 3e-4
    """Adam learning rate (of policy, value and, for pixels, the shared encoder)."""
    anneal_lr: bool = True
    """Anneal lr linearly to 0 over training; needs `progress` passed to `PPO.update`."""
    update_epochs: int = 10
    """Passes over each rollout."""
    num_minibatches: int = 32
    """Minibatches per pass; minibatch size is num_envs * num_steps / num_minibatches."""
    norm_adv: bool = True
    """Normalise advantages to zero mean, unit std within each minibatch."""
    clip_coef: float = 0.2
    """Surrogate clip range epsilon: the ratio pi/pi_old is clipped to [1 - eps, 1 + eps]."""
    clip_vloss: bool = True
    """Clip the value update around the rollout's values by clip_coef (CleanRL's default)."""
    ent_coef: float = 0.0
    """Entropy bonus coefficient."""
    vf_coef: float = 0.5
    """Value loss coefficient."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip."""
    target_kl: float | None = None
    """Stop the epochs of an update early once the approximate KL exceeds this; None never stops."""
    normalize_obs: bool = True
    """Running mean/std normalisation (clipped to +-10) of state obs and of pixel obs' proprio; frozen in act()."""
    normalize_reward: bool = True
    """Divide rewards by a running std of the discounted return, then clip to +-10 (CleanRL's NormalizeReward)."""
    hidden_sizes: tuple[int, ...] = (64, 64)
    """Hidden widths (tanh) of the policy-mean MLP and of the value MLP."""
    init_log_std: float = 0.0
    """Initial log-std of the Gaussian policy (a learned, state-independent parameter)."""
    encoder: Literal["compact", "paper", "drq"] = "compact"
    """Pixel encoder preset from networks.py: "compact" (CPUs), "paper" (the SAC paper's) or "drq" (GPUs)."""
    encoder_filters: int | None = None
    """Filters per conv layer; None: the preset's for the image size (compact 4, 16 from 64 px; paper 4; drq 32)."""
    feature_dim: int = 50
    """Width of the encoder's Linear-LayerNorm-tanh projection; 0 feeds raw conv features."""

    RESOLVED: ClassVar[tuple[str, ...]] = ("encoder_filters",)
    """The fields `resolved` sets where None."""

    def __post_init__(self):
        self.hidden_sizes = tuple(self.hidden_sizes)

    def resolved(self, observation_space: spaces.Space) -> PPOConfig:
        """A copy with the encoder's filters set for this observation space's image size, where None."""
        pixels = observation_layout(observation_space).pixels
        return replace(self, encoder_filters=preset_filters(self.encoder, self.encoder_filters, pixels and pixels[0]))

    def validate(self) -> None:
        check_choices(self)
        check_fields(
            self,
            positive=("num_envs", "num_steps", "lr", "update_epochs", "num_minibatches", "clip_coef", "max_grad_norm",
                      "target_kl", "encoder_filters"),
            non_negative=("ent_coef", "vf_coef", "feature_dim"),
            fractions=("gamma", "gae_lambda"),
            finite=("init_log_std",),
        )
        require(len(self.hidden_sizes) > 0 and all(w > 0 for w in self.hidden_sizes),
                f"--hidden-sizes must be positive widths, got {self.hidden_sizes}")
        require(self.num_minibatches <= self.batch_size,
                f"--num-minibatches {self.num_minibatches} exceeds the rollout's {self.batch_size} transitions")

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.num_steps


# ----------------------------------------------------------------------------- small pure pieces


class RunningMeanStd(nn.Module):
    """Running mean and (population) variance over batches, merged exactly (Chan et al.'s parallel rule).

    Buffers, not parameters: they travel in state_dict and are never trained.
    Before the first update it normalises nothing (mean 0, var 1).
    """

    def __init__(self, shape: tuple[int, ...] = (), epsilon: float = 1e-8, clip: float = 10.0):
        super().__init__()
        self.register_buffer("mean", torch.zeros(shape, dtype=torch.float64))
        self.register_buffer("var", torch.ones(shape, dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.epsilon = epsilon
        self.clip = clip

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Fold in a batch (B, *shape)."""
        x = x.to(torch.float64).reshape(-1, *self.mean.shape)
        batch_count = x.shape[0]
        batch_mean = x.mean(0)
        batch_var = x.var(0, unbiased=False)
        total = self.count + batch_count
        delta = batch_mean - self.mean
        m2 = self.var * self.count + batch_var * batch_count + delta.pow(2) * self.count * batch_count / total
        self.mean += delta * batch_count / total
        self.var.copy_(m2 / total)
        self.count.copy_(total)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        std = (self.var + self.epsilon).sqrt()
        return ((x - self.mean.to(x.dtype)) / std.to(x.dtype)).clamp(-self.clip, self.clip)


def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    terminateds: torch.Tensor,
    truncateds: torch.Tensor,
    final_values: torch.Tensor,
    next_value: torch.Tensor,
    gamma: float = 0.99,
    lam: float = 0.95,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Generalised advantage estimates and their returns, for (T, N) rollouts.

    rewards[t], terminateds[t], truncateds[t] belong to the step taken from the state
    whose value is values[t]. final_values[t] is V(final obs) where truncateds[t]
    (ignored elsewhere); next_value (N,) is V of the obs after the last step.

        V(s_{t+1}) = final_values[t] if the episode ended at t, values[t+1] else (next_value at t = T-1)
        delta_t    = r_t + gamma (1 - term_t) V(s_{t+1}) - V(s_t)      termination: no bootstrap
        A_t        = delta_t + gamma lambda (1 - done_t) A_{t+1}     done = term or trunc: no leak across episodes
        R_t        = A_t + V(s_t)
    """
    rewards, values, final_values = (torch.as_tensor(x, dtype=torch.float32) for x in (rewards, values, final_values))
    terminated = torch.as_tensor(terminateds).float()
    truncated = torch.as_tensor(truncateds).float()
    next_value = torch.as_tensor(next_value, dtype=torch.float32)
    done = torch.maximum(terminated, truncated)

    following_values = torch.cat([values[1:], next_value.unsqueeze(0)], dim=0)
    following_values = torch.where(done.bool(), final_values, following_values)
    deltas = rewards + gamma * (1.0 - terminated) * following_values - values

    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(next_value)
    for t in reversed(range(rewards.shape[0])):
        last = deltas[t] + gamma * lam * (1.0 - done[t]) * last
        advantages[t] = last
    return advantages, advantages + values


def clipped_surrogate_loss(
    new_log_prob: torch.Tensor, old_log_prob: torch.Tensor, advantages: torch.Tensor, clip_coef: float
) -> torch.Tensor:
    """L^CLIP as a loss: E[max(-A r, -A clip(r, 1 - eps, 1 + eps))], r = pi(a|s) / pi_old(a|s).

    The max of the negated terms is the pessimistic (min) objective: once the ratio has
    moved past the clip in the advantage's favour, the clipped term wins and its gradient is zero.
    """
    ratio = (new_log_prob - old_log_prob).exp()
    unclipped = -advantages * ratio
    clipped = -advantages * ratio.clamp(1.0 - clip_coef, 1.0 + clip_coef)
    return torch.max(unclipped, clipped).mean()


def value_loss(
    new_values: torch.Tensor, old_values: torch.Tensor, returns: torch.Tensor, clip_coef: float | None = None
) -> torch.Tensor:
    """0.5 E[(V - R)^2]; with clip_coef, 0.5 E[max((V - R)^2, (V_old + clip(V - V_old, -eps, eps) - R)^2)]."""
    unclipped = (new_values - returns).pow(2)
    if clip_coef is None:
        return 0.5 * unclipped.mean()
    clipped_values = old_values + (new_values - old_values).clamp(-clip_coef, clip_coef)
    return 0.5 * torch.max(unclipped, (clipped_values - returns).pow(2)).mean()


def explained_variance(predicted: torch.Tensor, target: torch.Tensor) -> float:
    """1 - Var[target - predicted] / Var[target]: 1 is perfect, 0 is a constant's score; nan for constant targets."""
    var_target = target.var(unbiased=False)
    if var_target == 0:
        return float("nan")
    return float(1.0 - (target - predicted).var(unbiased=False) / var_target)


# ----------------------------------------------------------------------------- networks


def tanh_mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int, out_std: float) -> nn.Sequential:
    """CleanRL's PPO MLP: Linear -> tanh blocks, orthogonal weights (gain sqrt 2, output gain out_std), zero biases.

    Not networks.mlp: PPO's small-output-gain orthogonal init and tanh are part of why its defaults work.
    """
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [_orthogonal(nn.Linear(in_dim, width), math.sqrt(2.0)), nn.Tanh()]
        in_dim = width
    layers.append(_orthogonal(nn.Linear(in_dim, out_dim), out_std))
    return nn.Sequential(*layers)


def _orthogonal(layer: nn.Linear, gain: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


class ActorCritic(nn.Module):
    """Encoder (flatten for state, shared CNN for pixels) -> Gaussian policy mean and value heads."""

    def __init__(self, observation_space: spaces.Space, action_dim: int, cfg: PPOConfig):
        super().__init__()
        self.encoder = ObservationEncoder(observation_space, cfg.encoder, cfg.feature_dim, cfg.encoder_filters)
        features = self.encoder.out_dim
        self.actor_mean = tanh_mlp(features, cfg.hidden_sizes, action_dim, out_std=0.01)
        self.actor_log_std = nn.Parameter(torch.full((action_dim,), float(cfg.init_log_std)))
        self.critic = tanh_mlp(features, cfg.hidden_sizes, 1, out_std=1.0)

    def distribution(self, features: torch.Tensor) -> torch.distributions.Normal:
        mean = self.actor_mean(features)
        return torch.distributions.Normal(mean, self.actor_log_std.exp().expand_as(mean))

    def value(self, obs) -> torch.Tensor:
        return self.critic(self.encoder(obs)).squeeze(-1)

    def forward(self, obs, action: torch.Tensor | None = None):
        """(action, log pi(action|s), entropy, V(s)); samples the action when none is given."""
        features = self.encoder(obs)
        dist = self.distribution(features)
        if action is None:
            action = dist.sample()
        return action, dist.log_prob(action).sum(-1), dist.entropy().sum(-1), self.critic(features).squeeze(-1)


# ----------------------------------------------------------------------------- rollouts


@dataclass
class Rollout:
    """num_steps x num_envs transitions, as `PPO.update` reads them. All tensors are (T, N, ...)."""

    obs: torch.Tensor | dict[str, torch.Tensor]
    """As the networks read them: normalised float state, or {"pixels": uint8 (T, N, C, H, W) channels-last, "proprio"}."""
    actions: torch.Tensor
    """The UNCLIPPED Gaussian samples (the env received them clipped to [-1, 1])."""
    log_probs: torch.Tensor
    """log pi_old(action | obs) at collection."""
    values: torch.Tensor
    """V_old(obs) at collection."""
    rewards: torch.Tensor
    """Rewards as trained on (normalised when normalize_reward)."""
    terminateds: torch.Tensor
    """1.0 where the step ended its episode by termination."""
    truncateds: torch.Tensor
    """1.0 where the step ended its episode by a time limit (and did not terminate)."""
    final_values: torch.Tensor
    """V(final obs) where truncated, else 0."""
    next_value: torch.Tensor
    """(N,) V(obs after the last step): bootstraps the unfinished episodes."""

    @property
    def num_steps(self) -> int:
        return self.actions.shape[0]


def _flatten_steps(x, batch_size: int):
    if isinstance(x, dict):
        return {k: v.reshape(batch_size, *v.shape[2:]) for k, v in x.items()}
    return x.reshape(batch_size, *x.shape[2:])


# ----------------------------------------------------------------------------- the agent


class PPO:
    """The agent: `act` on a batch of observations, `observe` the step, `update` once a rollout is in."""

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        config: PPOConfig | None = None,
        *,
        device: str | torch.device = "cpu",
        seed: int = 0,
        total_steps: int | None = None,
        frame_stack: int = 1,
    ):
        self.config = cfg = (config or PPOConfig()).resolved(observation_space)
        cfg.validate()
        self.device = torch.device(device)
        self.observation_space = observation_space
        self.action_shape = action_space.shape
        self.action_dim = action_dim(action_space, "PPO")
        self.total_steps = total_steps

        self.net = ActorCritic(observation_space, self.action_dim, cfg).to(self.device)
        self.pixels = self.net.encoder.pixels
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=cfg.lr, eps=1e-5)  # CleanRL's eps

        if self.pixels:
            proprio = observation_space.spaces.get("proprio")
            rms_shape = proprio.shape if proprio is not None else None
        else:
            rms_shape = observation_space.shape
        self.obs_rms = RunningMeanStd(rms_shape).to(self.device) if cfg.normalize_obs and rms_shape else None
        self.return_rms = RunningMeanStd(()) if cfg.normalize_reward else None
        self.num_updates = 0
        self.transitions = 0
        # The rollout in progress; like the envs' episodes, not checkpointed.
        self._steps: list[dict] = []
        self._pending: dict | None = None  # what `act` computed for the step `observe` completes
        self._last_obs = None
        self._discounted_return: np.ndarray | None = None

    # ------------------------------------------------------------------ observations

    def _observe(self, obs, update_stats: bool = False):
        """A batch of env observations -> tensors as the networks read them (state and proprio normalised).

        With update_stats the observation normaliser first folds this batch in (collection only).
        """
        batch = to_tensor(obs, self.device)
        if not self.pixels:
            return self._normalize(batch, update_stats)
        if "proprio" in batch:
            batch["proprio"] = self._normalize(batch["proprio"], update_stats)
        return batch

    def _normalize(self, x: torch.Tensor, update_stats: bool) -> torch.Tensor:
        if self.obs_rms is None:
            return x
        if update_stats:
            self.obs_rms.update(x)
        return self.obs_rms.normalize(x)

    def _normalize_reward(self, reward: np.ndarray, done: np.ndarray) -> np.ndarray:
        """r / std(G), G_t = gamma G_{t-1} + r_t restarted at episode starts; clipped to +-10."""
        if self.return_rms is None:
            return reward
        if self._discounted_return is None or len(self._discounted_return) != len(reward):
            self._discounted_return = np.zeros(len(reward))
        self._discounted_return = self._discounted_return * self.config.gamma + reward
        self.return_rms.update(torch.as_tensor(self._discounted_return))
        scaled = reward / math.sqrt(float(self.return_rms.var) + self.return_rms.epsilon)
        self._discounted_return[done] = 0.0
        return np.clip(scaled, -self.return_rms.clip, self.return_rms.clip)

    # ------------------------------------------------------------------ the loop

    @torch.no_grad()  # not inference_mode: the rollout's tensors are inputs to autograd in `learn`
    def act(self, obs, deterministic: bool = False) -> np.ndarray:
        """Actions in [-1, 1] for a batch of observations.

        deterministic: the policy's mean, normalisers frozen (evaluation). Otherwise a sample,
        whose log-probability and value the rollout keeps, and the normaliser learns the batch.
        """
        if deterministic:
            mean = self.net.distribution(self.net.encoder(self._observe(obs))).mean
            return mean.clamp(-1.0, 1.0).cpu().numpy().reshape(-1, *self.action_shape)
        net_obs = self._observe(obs, update_stats=True)
        action, log_prob, _, value = self.net(net_obs)
        self._pending = {"obs": net_obs, "actions": action, "log_probs": log_prob, "values": value}
        return action.clamp(-1.0, 1.0).cpu().numpy().reshape(-1, *self.action_shape)

    @torch.no_grad()
    def observe(self, obs, action, reward, next_obs, terminated, truncated) -> None:
        """Complete the step `act` began; `next_obs` holds each env's final observation where its episode ended."""
        if self._pending is None:
            raise RuntimeError("PPO.observe needs the act(obs) of the same step first")
        step, self._pending = self._pending, None
        reward = np.asarray(reward, dtype=np.float64)
        terminated, truncated = np.asarray(terminated, bool), np.asarray(truncated, bool)
        done = terminated | truncated
        truncated = truncated & ~terminated  # a step that does both ends the task: no bootstrap
        final_values = torch.zeros(len(reward), device=self.device)
        if truncated.any():
            cut = np.flatnonzero(truncated)
            final_values[torch.as_tensor(cut, device=self.device)] = self.net.value(self._observe(index(next_obs, cut)))
        reward = self._normalize_reward(reward, done)
        as_tensor = lambda x: torch.as_tensor(x, dtype=torch.float32, device=self.device)  # noqa: E731
        step.update(rewards=as_tensor(reward), terminateds=as_tensor(terminated), truncateds=as_tensor(truncated),
                    final_values=final_values)
        self._steps.append(step)
        self._last_obs = next_obs
        self.transitions += len(reward)

    def update(self, progress: float | None = None) -> dict[str, float] | None:
        """Learn from the rollout once it holds num_steps steps (or the run's last ones); None before."""
        full = len(self._steps) >= self.config.num_steps
        last = self.total_steps is not None and self.transitions >= self.total_steps
        if not self._steps or not (full or last):
            return None
        return self.learn(self.take_rollout(), progress)

    @torch.no_grad()
    def take_rollout(self) -> Rollout:
        """The steps observed since the last update, as one Rollout; the next rollout starts empty."""
        steps, self._steps = self._steps, []

        def stack(key):
            if key == "obs" and self.pixels:  # stacked in their NHWC memory, seen as (T, N, C, H, W): channels-last
                pixels = torch.stack([s["obs"]["pixels"].permute(0, 2, 3, 1) for s in steps]).permute(0, 1, 4, 2, 3)
                rest = {k: torch.stack([s["obs"][k] for s in steps]) for k in steps[0]["obs"] if k != "pixels"}
                return {"pixels": pixels, **rest}
            return torch.stack([s[key] for s in steps])

        next_value = self.net.value(self._observe(self._last_obs))
        return Rollout(**{key: stack(key) for key in steps[0]}, next_value=next_value)

    # ------------------------------------------------------------------ learning

    def learn(self, rollout: Rollout, progress: float | None = None) -> dict[str, float]:
        """update_epochs passes of minibatch Adam steps on one rollout.

        progress: the fraction of training done before this rollout was collected; with
        anneal_lr the learning rate is lr * (1 - progress) (CleanRL's schedule). None keeps it.
        """
        cfg = self.config
        if cfg.anneal_lr and progress is not None:
            for group in self.optimizer.param_groups:
                group["lr"] = cfg.lr * (1.0 - float(progress))

        advantages, returns = compute_gae(
            rollout.rewards,
            rollout.values,
            rollout.terminateds,
            rollout.truncateds,
            rollout.final_values,
            rollout.next_value,
            cfg.gamma,
            cfg.gae_lambda,
        )
        batch_size = rollout.actions.shape[0] * rollout.actions.shape[1]
        obs = _flatten_steps(rollout.obs, batch_size)
        actions, old_log_probs, old_values, advantages, returns = (
            _flatten_steps(x, batch_size)
            for x in (rollout.actions, rollout.log_probs, rollout.values, advantages, returns)
        )

        totals = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "approx_kl": 0.0, "clip_fraction": 0.0}
        num_minibatches = min(cfg.num_minibatches, batch_size)
        count = 0
        for _ in range(cfg.update_epochs):
            epoch_kl = 0.0
            for rows in torch.randperm(batch_size, device=self.device).tensor_split(num_minibatches):
                step = self.minibatch_step(index(obs, rows), actions[rows], old_log_probs[rows], old_values[rows],
                                           advantages[rows], returns[rows])
                for name, value in step.items():
                    totals[name] += value
                count += 1
                epoch_kl += step["approx_kl"] / num_minibatches
            if cfg.target_kl is not None and epoch_kl > cfg.target_kl:
                break

        self.num_updates += 1
        metrics = {name: total / count for name, total in totals.items()}  # means over all minibatch steps
        metrics["explained_variance"] = explained_variance(old_values, returns)
        metrics["lr"] = self.optimizer.param_groups[0]["lr"]
        return metrics

    def minibatch_step(self, obs, actions, old_log_probs, old_values, advantages, returns) -> dict[str, float]:
        """One Adam step on L = clipped_surrogate_loss - ent_coef H[pi] + vf_coef value_loss."""
        cfg = self.config
        _, new_log_prob, entropy, new_value = self.net(obs, actions)
        log_ratio = new_log_prob - old_log_probs
        with torch.no_grad():
            # k3 estimator of KL(pi_old || pi): E[(r - 1) - log r] >= 0, low variance.
            approx_kl = ((log_ratio.exp() - 1.0) - log_ratio).mean().item()
            clip_fraction = ((log_ratio.exp() - 1.0).abs() > cfg.clip_coef).float().mean().item()
        if cfg.norm_adv and len(advantages) > 1:
            advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)

        pg_loss = clipped_surrogate_loss(new_log_prob, old_log_probs, advantages, cfg.clip_coef)
        v_loss = value_loss(new_value, old_values, returns, cfg.clip_coef if cfg.clip_vloss else None)
        entropy_mean = entropy.mean()
        loss = pg_loss - cfg.ent_coef * entropy_mean + cfg.vf_coef * v_loss

        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.net.parameters(), cfg.max_grad_norm)
        self.optimizer.step()
        return {"policy_loss": pg_loss.item(), "value_loss": v_loss.item(), "entropy": entropy_mean.item(),
                "approx_kl": approx_kl, "clip_fraction": clip_fraction}

    # ------------------------------------------------------------------ checkpoints

    def state_dict(self) -> dict:
        return {
            "config": asdict(self.config),
            "net": self.net.state_dict(),
            "obs_rms": self.obs_rms.state_dict() if self.obs_rms is not None else None,
            "return_rms": self.return_rms.state_dict() if self.return_rms is not None else None,
            "optimizer": self.optimizer.state_dict(),
            "num_updates": self.num_updates,
            "transitions": self.transitions,
        }

    def load_state_dict(self, state: dict) -> None:
        self.net.load_state_dict(state["net"])
        for name in ("obs_rms", "return_rms"):
            module = getattr(self, name)
            if (module is None) != (state[name] is None):
                raise ValueError(f"checkpoint and agent disagree on {name} (normalize_obs / normalize_reward)")
            if module is not None:
                module.load_state_dict(state[name])
        self.optimizer.load_state_dict(state["optimizer"])
        self.num_updates = int(state["num_updates"])
        self.transitions = int(state["transitions"])
