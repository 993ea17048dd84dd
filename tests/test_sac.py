"""SAC: the tanh-Gaussian density, gradient routing, target updates, temperature, and a learning check."""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest
import torch
from gymnasium import spaces
from torch import distributions as D
from torch import nn

from dexsac.agents.networks import (
    Actor,
    BatchRenorm,
    CompactEncoder,
    DrQEncoder,
    PaperEncoder,
    TwinQ,
    tanh_gaussian_log_prob,
)
from dexsac.agents.sac import SAC, SACConfig, soft_update
from dexsac.observations import batch_of_one
from dexsac.replay import Batch, ReplayBuffer

ACTIONS = spaces.Box(-1.0, 1.0, (3,), np.float32)
# The SAC paper's update (target critics, actor every critic step), small: the tests of its parts use it.
SMALL = dict(hidden_sizes=(32, 32), batch_size=16, feature_dim=16, crossq=False, actor_update_every=1)


def pixel_space(proprio: bool, side: int = 16, channels: int = 3) -> spaces.Dict:
    parts = {"pixels": spaces.Box(0, 255, (side, side, channels), np.uint8)}
    if proprio:
        parts["proprio"] = spaces.Box(-np.inf, np.inf, (4,), np.float32)
    return spaces.Dict(parts)


def random_batch(observation_space: spaces.Space, n: int = 16) -> Batch:
    def obs():
        if isinstance(observation_space, spaces.Box):
            return torch.randn(n, *observation_space.shape)
        h, w, c = observation_space["pixels"].shape
        # Channels-last, as the replay buffer's batches are.
        out = {"pixels": torch.randint(0, 256, (n, h, w, c), dtype=torch.uint8).permute(0, 3, 1, 2)}
        if "proprio" in observation_space.spaces:
            out["proprio"] = torch.randn(n, *observation_space["proprio"].shape)
        return out

    return Batch(obs(), torch.rand(n, 3) * 2 - 1, torch.randn(n), obs(), (torch.rand(n) > 0.1).float())


def params(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def changed(before: list[torch.Tensor], module: torch.nn.Module) -> bool:
    return any(not torch.equal(b, p) for b, p in zip(before, module.parameters()))


# ----------------------------------------------------------------------------- networks


def test_tanh_gaussian_log_prob_matches_change_of_variables():
    mean = torch.tensor([[0.3, -1.2, 0.0], [1.5, 0.2, -0.7]], dtype=torch.float64)
    log_std = torch.tensor([[-0.5, 0.1, -1.0], [0.3, -2.0, 0.0]], dtype=torch.float64)
    pre_tanh = mean + log_std.exp() * torch.randn(2, 3, dtype=torch.float64)
    reference = D.TransformedDistribution(
        D.Independent(D.Normal(mean, log_std.exp()), 1), [D.TanhTransform(cache_size=1)]
    ).log_prob(torch.tanh(pre_tanh))
    torch.testing.assert_close(tanh_gaussian_log_prob(pre_tanh, mean, log_std), reference)
    # Finite where tanh saturates (the naive log(1 - tanh(u)^2) is -inf at u = 20).
    assert torch.isfinite(tanh_gaussian_log_prob(torch.full((1, 3), 20.0), torch.zeros(1, 3), torch.zeros(1, 3))).all()


def test_actor_samples_in_bounds_with_clamped_log_std():
    actor = Actor(5, 3, (16,))
    with torch.no_grad():
        actor.net[-1].bias.fill_(100.0)  # push mean and log-std far out
    mean, log_std = actor(torch.randn(64, 5))
    assert log_std.max() <= 2.0 and log_std.min() >= -5.0
    torch.testing.assert_close(log_std, torch.full_like(log_std, 2.0))  # saturated at LOG_STD_MAX
    with torch.no_grad():
        actor.net[-1].bias.fill_(-100.0)
    torch.testing.assert_close(actor(torch.randn(64, 5))[1], torch.full_like(log_std, -5.0))  # and at LOG_STD_MIN
    with torch.no_grad():
        actor.net[-1].bias.fill_(100.0)
    action, log_prob = actor.sample(torch.randn(64, 5))
    assert action.abs().max() <= 1.0 and torch.isfinite(log_prob).all() and log_prob.shape == (64,)


def test_actor_sample_log_prob_is_tanh_gaussian_log_prob_in_values_and_gradients():
    # sample() writes the log-probability with the noise it drew; with the same noise, the formula
    # on (pre_tanh, mean, log_std) and the change-of-variables reference give the same values and gradients.
    actor = Actor(5, 3, (16,))
    features = torch.randn(64, 5)
    torch.manual_seed(7)
    action, log_prob = actor.sample(features)
    got = torch.autograd.grad((log_prob + action.sum(-1) * 0.3).sum(), list(actor.parameters()))

    torch.manual_seed(7)
    mean, log_std = actor(features)
    pre_tanh = mean + log_std.exp() * torch.randn_like(mean)
    want_log_prob = tanh_gaussian_log_prob(pre_tanh, mean, log_std)
    torch.testing.assert_close(action, torch.tanh(pre_tanh))
    torch.testing.assert_close(log_prob, want_log_prob)
    reference = D.TransformedDistribution(
        D.Independent(D.Normal(mean, log_std.exp()), 1), [D.TanhTransform(cache_size=1)]
    ).log_prob(torch.tanh(pre_tanh))
    torch.testing.assert_close(log_prob, reference)
    want = torch.autograd.grad((want_log_prob + torch.tanh(pre_tanh).sum(-1) * 0.3).sum(), list(actor.parameters()))
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w)


def test_twin_q_equals_two_separate_mlps_in_values_and_gradients():
    q = TwinQ(7, (8, 6, 5))
    x, a = torch.randn(5, 4), torch.randn(5, 3, requires_grad=True)
    upstream = torch.randn(2, 5)  # a different gradient per critic and row
    out = q(x, a)
    assert out.shape == (2, 5)
    (out * upstream).sum().backward()
    # Each critic's layers as (in, out) weights and biases, read from the fused parameters and their grads.
    weights = [q.w0.view(7, 2, 8).transpose(0, 1), *q.weights]
    biases = [q.b0.view(2, 1, 8), *q.biases]
    weight_grads = [q.w0.grad.view(7, 2, 8).transpose(0, 1), *(w.grad for w in q.weights)]
    bias_grads = [q.b0.grad.view(2, 1, 8), *(b.grad for b in q.biases)]
    a_ref = a.detach().clone().requires_grad_(True)
    for i in range(2):
        # The same critic as nn.Linear layers (which store weights transposed), from copies of its parameters.
        linears = []
        for w, b in zip(weights, biases):
            linear = nn.Linear(*w.shape[1:])
            with torch.no_grad():
                linear.weight.copy_(w[i].T)
                linear.bias.copy_(b[i, 0])
            linears.append(linear)
        reference = nn.Sequential(*[m for linear in linears[:-1] for m in (linear, nn.ReLU())], linears[-1])
        want = reference(torch.cat([x, a_ref], 1)).squeeze(-1)
        torch.testing.assert_close(out[i], want)
        (want * upstream[i]).sum().backward()  # a_ref.grad sums over both critics, as a.grad does
        for linear, w_grad, b_grad in zip(linears, weight_grads, bias_grads):
            torch.testing.assert_close(w_grad[i], linear.weight.grad.T)
            torch.testing.assert_close(b_grad[i, 0], linear.bias.grad)
    torch.testing.assert_close(a.grad, a_ref.grad)
    assert not torch.allclose(out[0], out[1])  # independently initialised


def test_batch_renorm_is_batch_norm_in_warm_up_and_uses_running_stats_in_eval():
    torch.manual_seed(0)
    brn = BatchRenorm(5, momentum=0.01, warmup_steps=10)
    bn = nn.BatchNorm1d(5, momentum=0.01, eps=1e-3)
    with torch.no_grad():
        for m in (brn, bn):
            m.weight.uniform_(0.5, 2.0)
        bn.bias.copy_(torch.randn(5))
        brn.bias.copy_(bn.bias)
        bn.weight.copy_(brn.weight)
    for _ in range(3):
        x = (torch.randn(64, 5) * 3 + 1).requires_grad_(True)
        x_ref = x.detach().clone().requires_grad_(True)
        upstream = torch.randn(64, 5)
        out, want = brn(x), bn(x_ref)
        torch.testing.assert_close(out, want)
        (out * upstream).sum().backward()
        (want * upstream).sum().backward()
        torch.testing.assert_close(x.grad, x_ref.grad)
    torch.testing.assert_close(brn.running_mean, bn.running_mean)
    torch.testing.assert_close(brn.running_var, bn.running_var)
    torch.testing.assert_close(brn.weight.grad, bn.weight.grad)
    assert int(brn.num_batches_tracked) == 3
    brn.eval()
    bn.eval()
    x = torch.randn(8, 5)
    mean_before = brn.running_mean.clone()
    expected = (x - brn.running_mean) / (brn.running_var + 1e-3).sqrt() * brn.weight + brn.bias
    torch.testing.assert_close(brn(x), expected)
    torch.testing.assert_close(brn(x), bn(x))
    assert torch.equal(brn.running_mean, mean_before) and int(brn.num_batches_tracked) == 3


def test_batch_renorm_after_warm_up_normalises_with_running_stats_where_the_clips_allow():
    torch.manual_seed(0)
    brn = BatchRenorm(4, momentum=0.5, warmup_steps=2)
    for _ in range(2):
        brn(torch.randn(256, 4) * 2 + 3)
    running_mean, running_var = brn.running_mean.clone(), brn.running_var.clone()
    x = (torch.randn(256, 4) * 2 + 3).requires_grad_(True)  # r and d well inside [1/3, 3] and [-5, 5]
    out = brn(x)
    want = (x - running_mean) / (running_var + 1e-3).sqrt() * brn.weight + brn.bias
    torch.testing.assert_close(out, want)
    out.square().sum().backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    # A batch far from the running statistics: r is clipped at r_max = 3.
    out = brn(torch.randn(256, 4) * 50)
    torch.testing.assert_close(out.std(dim=0, correction=0), torch.full((4,), 3.0), rtol=1e-4, atol=1e-4)


def test_twin_q_with_batch_renorm_equals_two_mlps_with_batch_norm():
    torch.manual_seed(0)
    q = TwinQ(7, (8, 6), batch_renorm=dict(momentum=0.1, warmup_steps=100))
    with torch.no_grad():
        for norm in q.norms:
            norm.weight.uniform_(0.5, 2.0)
            norm.bias.normal_()
    x, a = torch.randn(12, 4), torch.randn(12, 3, requires_grad=True)
    upstream = torch.randn(2, 12)
    weights = [q.w0.view(7, 2, 8).transpose(0, 1), *q.weights]
    biases = [q.b0.view(2, 1, 8), *q.biases]
    references = []
    for i in range(2):
        layers = []
        for k, (w, b) in enumerate(zip(weights, biases)):
            norm = nn.BatchNorm1d(w.shape[1], momentum=0.1, eps=1e-3)
            linear = nn.Linear(*w.shape[1:])
            width = w.shape[1]
            with torch.no_grad():
                norm.weight.copy_(q.norms[k].weight[i * width : (i + 1) * width])
                norm.bias.copy_(q.norms[k].bias[i * width : (i + 1) * width])
                linear.weight.copy_(w[i].T)
                linear.bias.copy_(b[i, 0])
            layers += [norm, linear] + ([nn.ReLU()] if k < len(weights) - 1 else [])
        references.append(nn.Sequential(*layers))
    for training in (True, False):
        q.train(training)
        a.grad = None
        out = q(x, a)
        assert out.shape == (2, 12)
        (out * upstream).sum().backward()
        a_ref = a.detach().clone().requires_grad_(True)
        for i, reference in enumerate(references):
            reference.train(training)
            want = reference(torch.cat([x, a_ref], 1)).squeeze(-1)
            torch.testing.assert_close(out[i], want)
            (want * upstream[i]).sum().backward()
        torch.testing.assert_close(a.grad, a_ref.grad)
    for k, norm in enumerate(q.norms):  # per-critic running statistics, from the one training pass
        width = norm.num_features // 2
        for i, reference in enumerate(references):
            torch.testing.assert_close(norm.running_var[i * width : (i + 1) * width], reference[3 * k].running_var)


CROSSQ = dict(SMALL, crossq=True, adam_beta1=0.5, actor_update_every=3, lr=1e-3)


@pytest.mark.parametrize("pixels", [False, True])
def test_crossq_actor_norm_default_is_on_from_state_and_off_from_pixels(pixels):
    space = pixel_space(True) if pixels else spaces.Box(-1, 1, (4,), np.float32)
    default = SAC(space, ACTIONS, SACConfig(**CROSSQ))
    assert SACConfig().crossq_actor_norm is None and len(default._critic_norms) == 3
    assert len(default._actor_norms) == (0 if pixels else 3)
    for setting in (False, True):  # an explicit setting wins over the default either way
        agent = SAC(space, ACTIONS, SACConfig(**CROSSQ, crossq_actor_norm=setting))
        assert len(agent._actor_norms) == (3 if setting else 0)


def test_crossq_critic_loss_is_the_joint_pass_with_the_detached_next_half():
    space = spaces.Box(-1, 1, (4,), np.float32)
    agent = SAC(space, ACTIONS, SACConfig(**CROSSQ))
    assert agent.target_critic is None
    assert agent.critic_optimizer.param_groups[0]["betas"] == (0.5, 0.999)
    assert agent.alpha_optimizer.param_groups[0]["betas"] == (0.9, 0.999)
    batch = random_batch(space)
    reference = copy.deepcopy(agent)
    torch.manual_seed(3)
    metrics = agent.update_critic(batch, batch.obs)
    torch.manual_seed(3)
    with torch.no_grad():
        reference.actor.eval()
        next_action, next_log_prob = reference.actor.sample(batch.next_obs)
    reference.critic.train()
    q_all = reference.critic(torch.cat([batch.obs, batch.next_obs]), torch.cat([batch.action, next_action]))
    q, next_q = q_all[:, :16], q_all[:, 16:].detach()
    y = batch.reward + 0.99 * batch.not_done * (next_q.min(dim=0).values - reference.alpha * next_log_prob)
    assert metrics["critic_loss"] == pytest.approx((q - y).pow(2).mean(dim=1).sum().item(), rel=1e-6)
    # The batch statistics saw both halves: the norms' running means moved towards the joint batch's.
    first = agent.critic.norms[0]
    joint = torch.cat([torch.cat([batch.obs, batch.action], 1), torch.cat([batch.next_obs, next_action], 1)])
    torch.testing.assert_close(first.running_mean[:7], agent.config.batch_renorm_momentum * joint.mean(0))
    assert not any(norm.training for norm in agent._critic_norms + agent._actor_norms)


def test_crossq_acting_reads_running_stats_and_changes_nothing():
    space = spaces.Box(-1, 1, (4,), np.float32)
    agent = SAC(space, ACTIONS, SACConfig(**CROSSQ))
    for _ in range(3):
        metrics = agent.learn(random_batch(space))
    assert set(metrics) >= {"critic_loss", "actor_loss", "entropy", "alpha"}  # the third update ran the actor
    assert all(math.isfinite(v) for v in metrics.values())
    assert [int(n.num_batches_tracked) for n in agent._actor_norms] == [1, 1, 1]
    assert [int(n.num_batches_tracked) for n in agent._critic_norms] == [3, 3, 3]
    state = copy.deepcopy(agent.actor.state_dict())
    obs = batch_of_one(space.sample())
    first = agent.act(obs, deterministic=True)
    assert np.array_equal(first, agent.act(obs, deterministic=True))
    for key, value in agent.actor.state_dict().items():
        assert torch.equal(value, state[key]), key


@pytest.mark.parametrize("crossq", [False, True])
def test_n_step_discount_weights_the_bootstrap(crossq):
    """A batch with discount gamma^m bootstraps with that weight instead of gamma."""
    space = spaces.Box(-1, 1, (4,), np.float32)
    settings = CROSSQ if crossq else SMALL
    batch = random_batch(space)
    losses = []
    for b in (batch._replace(discount=torch.full((16,), 0.25)), batch._replace(not_done=batch.not_done * 0.25 / 0.99)):
        torch.manual_seed(0)
        agent = SAC(space, ACTIONS, SACConfig(**settings))
        torch.manual_seed(1)
        losses.append(agent.learn(b)["critic_loss"])
    assert losses[0] == pytest.approx(losses[1], rel=1e-6)


def test_bf16_hidden_layers_keep_float32_outputs_close_to_fp32():
    torch.manual_seed(0)
    x, a = torch.randn(64, 20), torch.rand(64, 3) * 2 - 1
    q32 = TwinQ(23, (64, 64))
    q16 = copy.deepcopy(q32)
    q16.bf16 = True
    actor32 = Actor(20, 3, (64, 64))
    actor16 = copy.deepcopy(actor32)
    actor16.bf16 = True
    out32, out16 = q32(x, a), q16(x, a)
    assert out16.dtype == torch.float32 and not torch.equal(out16, out32)  # bf16 did run
    torch.testing.assert_close(out16, out32, rtol=0.05, atol=0.02)  # bf16 keeps ~3 significant digits
    for got, want in zip(actor16(x), actor32(x)):
        assert got.dtype == torch.float32
        torch.testing.assert_close(got, want, rtol=0.05, atol=0.02)
    out16.sum().backward()
    assert all(p.grad is not None and p.grad.dtype == torch.float32 for p in q16.parameters())


def test_unknown_precision_is_refused():
    with pytest.raises(ValueError, match="--precision must be one of fp32, bf16, got 'fp16'"):
        SAC(spaces.Box(-1, 1, (4,), np.float32), ACTIONS, SACConfig(**SMALL, precision="fp16"))


def test_encoder_presets_output_sizes():
    compact = CompactEncoder(3, 32)
    assert compact.repr_dim == 4 * 8 * 8  # the paper's four filters, strided: 32 -> 16 -> 8
    assert compact(torch.zeros(2, 3, 32, 32)).shape == (2, compact.repr_dim)
    odd = CompactEncoder(3, 33, filters=8)  # 33 -> 17 -> 9
    assert odd(torch.zeros(1, 3, 33, 33)).shape == (1, odd.repr_dim) == (1, 8 * 9 * 9)
    paper = PaperEncoder(3, 32)
    assert paper.repr_dim == 4 * 8 * 8  # the SAC paper's two 4-filter convs with 2x2 pooling
    assert paper(torch.zeros(2, 3, 32, 32)).shape == (2, paper.repr_dim)
    drq = DrQEncoder(9, 84)
    assert drq.repr_dim == 32 * 35 * 35
    assert drq(torch.zeros(1, 9, 84, 84)).shape == (1, drq.repr_dim)


def test_soft_update():
    source, target = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    original = params(target)
    soft_update(target, source, 0.0)
    assert not changed(original, target)
    soft_update(target, source, 0.25)
    for t, o, s in zip(target.parameters(), original, source.parameters()):
        torch.testing.assert_close(t, 0.75 * o + 0.25 * s)
    soft_update(target, source, 1.0)
    for t, s in zip(target.parameters(), source.parameters()):
        torch.testing.assert_close(t, s)
    soft_update(torch.nn.ReLU(), torch.nn.ReLU(), 0.5)  # nothing to average: no error


# ----------------------------------------------------------------------------- agent


def test_alpha_moves_toward_target_entropy():
    agent = SAC(spaces.Box(-1, 1, (4,), np.float32), ACTIONS, SACConfig(**SMALL))
    start = agent.alpha.item()
    agent.update_alpha(agent.target_entropy + 1.0)  # too random: lower the temperature
    assert agent.alpha.item() < start
    for _ in range(3):
        agent.update_alpha(agent.target_entropy - 1.0)  # too deterministic: raise it
    assert agent.alpha.item() > start
    assert agent.target_entropy == -3.0
    # The gradient set by hand is autograd's of J = log alpha (H - H_target): the same Adam step.
    log_alpha = agent.log_alpha.detach().clone().requires_grad_(True)
    reference = torch.optim.Adam([log_alpha], lr=agent.config.lr)
    reference.load_state_dict(copy.deepcopy(agent.alpha_optimizer.state_dict()))  # its own step count
    (log_alpha * (0.5 - agent.target_entropy)).backward()
    reference.step()
    agent.update_alpha(0.5)
    torch.testing.assert_close(agent.log_alpha.detach(), log_alpha.detach())


@pytest.mark.parametrize("actor_trunk", [False, True], ids=["shared-projection", "actor-trunk"])
@pytest.mark.parametrize("proprio", [False, True])
def test_critic_trains_the_encoder_and_the_actor_does_not(proprio, actor_trunk, monkeypatch):
    space = pixel_space(proprio)
    agent = SAC(space, ACTIONS, SACConfig(**SMALL, actor_trunk=actor_trunk))
    assert (agent.actor_trunk is not None) == actor_trunk
    actor = torch.nn.ModuleList([agent.actor] + ([agent.actor_trunk] if actor_trunk else []))
    batch = random_batch(space)

    before_encoder, before_actor = params(agent.encoder), params(actor)
    before_trunk = params(agent.actor_trunk) if actor_trunk else None
    monkeypatch.setattr(agent, "update_critic", lambda batch, features=None: {})
    agent.learn(batch)  # actor and alpha steps only
    assert changed(before_actor, agent.actor)
    if actor_trunk:  # the actor loss trains its own projection, and only that
        assert changed(before_trunk, agent.actor_trunk)
    assert not changed(before_encoder, agent.encoder)
    assert all(p.grad is None for p in agent.encoder.parameters())
    monkeypatch.undo()

    before_encoder, before_actor, before_critic = params(agent.encoder), params(actor), params(agent.critic)
    monkeypatch.setattr(agent, "update_actor", lambda features, actor_features=None: {"entropy": 0.0})
    agent.learn(batch)  # critic step only
    assert changed(before_encoder, agent.encoder) and changed(before_critic, agent.critic)
    assert not changed(before_actor, actor)


def test_the_actor_trunk_is_what_the_policy_reads():
    space = pixel_space(False)
    agent = SAC(space, ACTIONS, SACConfig(**SMALL, actor_trunk=True))
    obs = batch_of_one(space.sample())
    before = agent.act(obs, deterministic=True)
    with torch.no_grad():
        agent.encoder.project[0].weight.mul_(3.0)  # the critics' projection: not the actor's input
    assert np.array_equal(agent.act(obs, deterministic=True), before)
    with torch.no_grad():
        agent.actor_trunk[0].weight.mul_(3.0)
    assert not np.array_equal(agent.act(obs, deterministic=True), before)
    # From state there is no conv output to project: the flag leaves the actor as it is.
    assert SAC(spaces.Box(-1, 1, (4,), np.float32), ACTIONS, SACConfig(**SMALL, actor_trunk=True)).actor_trunk is None


def test_a_config_resolves_its_defaults_by_observation_and_reads_back_the_same():
    from dexsac.agents.ppo import PPOConfig
    from dexsac.settings import config_from_dict

    def picked(config, space):
        r = config.resolved(space)
        return r.crossq, r.updates_per_step, r.init_alpha, r.encoder_filters

    state = spaces.Box(-np.inf, np.inf, (27,), np.float32)
    # State, and the valve's pixels with joint readings: CrossQ at half an update per step, 4 filters at 32 px.
    assert picked(SACConfig(), state) == (True, 0.5, 1.0, 4)
    assert picked(SACConfig(), pixel_space(True, 32)) == (True, 0.5, 1.0, 4)
    # Pixels alone (DMC): DrQ's target critics, one update per step, alpha 0.1; 16 filters from 64 px.
    assert picked(SACConfig(), pixel_space(False, 84)) == (False, 1.0, 0.1, 16)
    assert picked(SACConfig(), pixel_space(False, 32)) == (False, 1.0, 0.1, 4)
    assert picked(SACConfig(), pixel_space(True, 84)) == (True, 0.5, 1.0, 16)
    # A setting given is kept; only the fields left None follow the observation.
    assert picked(SACConfig(crossq=True, encoder_filters=8), pixel_space(False, 84)) == (True, 1.0, 0.1, 8)
    assert SACConfig(encoder="drq").resolved(pixel_space(False, 84)).encoder_filters == 32
    assert PPOConfig().resolved(pixel_space(True, 84)).encoder_filters == 16
    assert PPOConfig().resolved(pixel_space(True, 32)).encoder_filters == 4
    resolved = SACConfig().resolved(pixel_space(False, 84))
    assert resolved.resolved(pixel_space(True, 32)) == resolved  # once resolved, it stays as recorded
    assert config_from_dict(SACConfig, dataclasses.asdict(resolved)) == resolved
    assert config_from_dict(PPOConfig, dataclasses.asdict(PPOConfig(encoder_filters=6))).encoder_filters == 6


def test_a_run_resolved_for_its_observation_matches_the_defaults_it_was_asked_with():
    from dexsac.config import TrainConfig, resume_mismatches

    cfg = TrainConfig(env="dexsac/ValveTurnFixed-v0")
    saved = SACConfig().resolved(pixel_space(False, 84))
    assert resume_mismatches(cfg, saved, cfg, SACConfig()) == []  # None: what the run resolved
    assert resume_mismatches(cfg, saved, cfg, SACConfig(crossq=True)) == ["crossq False -> True"]
    assert resume_mismatches(cfg, SACConfig(target_entropy=-3.0), cfg, SACConfig()) == ["target_entropy -3.0 -> None"]


def test_target_encoder_with_crossq_is_refused():
    with pytest.raises(ValueError, match="--target-encoder needs --no-crossq"):
        SACConfig(target_encoder=True, crossq=True).validate()
    small = {**SMALL, "crossq": None}
    with pytest.raises(ValueError, match="--target-encoder needs --no-crossq"):  # CrossQ by default with joints
        SAC(pixel_space(True), ACTIONS, SACConfig(**small, target_encoder=True))
    SACConfig(target_encoder=True, crossq=False).validate()
    SAC(pixel_space(False), ACTIONS, SACConfig(**small, target_encoder=True))  # pixels alone: target critics


def test_augmented_copies_share_one_target_the_mean_over_their_next_observations():
    space = pixel_space(True)
    agent = SAC(space, ACTIONS, SACConfig(**SMALL, augment_copies=2))
    one = random_batch(space, 8)
    other = random_batch(space, 8)  # the second copy: other pixels of the same transitions
    batch = Batch(
        {k: torch.cat([one.obs[k], other.obs[k]]) for k in one.obs}, one.action.repeat(2, 1), one.reward.repeat(2),
        {k: torch.cat([one.next_obs[k], other.next_obs[k]]) for k in one.next_obs}, one.not_done.repeat(2),
    )
    with torch.no_grad():
        torch.manual_seed(7)
        next_action, next_log_prob = agent.actor.sample(agent.encoder(batch.next_obs))
        next_q = agent.target_critic(agent.encoder(batch.next_obs), next_action).min(dim=0).values
        y = batch.reward + agent.config.gamma * batch.not_done * (next_q - agent.alpha * next_log_prob)
        q = agent.critic(agent.encoder(batch.obs), batch.action)
        shared = y.view(2, 8).mean(dim=0).repeat(2)
        expected = (q - shared).pow(2).mean(dim=1).sum().item()
        assert expected != pytest.approx((q - y).pow(2).mean(dim=1).sum().item(), rel=1e-3)  # the mean matters
    torch.manual_seed(7)
    assert agent.update_critic(batch, agent.encoder(batch.obs))["critic_loss"] == pytest.approx(expected, rel=1e-6)


def test_learn_augments_each_copy_of_the_batch_on_its_own(monkeypatch):
    import dexsac.agents.sac as sac_module

    space = pixel_space(True)
    agent = SAC(space, ACTIONS, SACConfig(**SMALL, augment_copies=2))
    batch = random_batch(space)
    shifted, seen = [], {}
    real_shift = sac_module.random_shift

    def shift(pixels, pad):
        shifted.append(pixels)
        return real_shift(pixels, pad)

    def update_critic(batch, features):
        seen.update(batch=batch, features=features)
        return {}

    monkeypatch.setattr(sac_module, "random_shift", shift)
    monkeypatch.setattr(agent, "update_critic", update_critic)
    agent.learn(batch)
    assert [p.shape[0] for p in shifted] == [32, 32]  # obs and next_obs, each two copies of 16
    for pixels, original in zip(shifted, (batch.obs["pixels"], batch.next_obs["pixels"])):
        assert torch.equal(pixels[:16], original) and torch.equal(pixels[16:], original)
    got = seen["batch"]
    assert seen["features"].shape[0] == 32
    assert torch.equal(got.action, batch.action.repeat(2, 1)) and torch.equal(got.reward, batch.reward.repeat(2))
    assert torch.equal(got.not_done, batch.not_done.repeat(2))
    assert torch.equal(got.obs["proprio"], batch.obs["proprio"].repeat(2, 1))
    # Independent shifts: some image's two copies differ (16 images all drawing the same of 81 shifts: ~1e-30).
    assert not torch.equal(got.obs["pixels"][:16], got.obs["pixels"][16:])
    # From state there is nothing to augment: one copy.
    assert SAC(spaces.Box(-1, 1, (4,), np.float32), ACTIONS, SACConfig(**SMALL, augment_copies=2)).copies == 1


def test_augmented_copies_without_an_augmentation_are_refused():
    with pytest.raises(ValueError, match="--augment-copies 2 needs an augmentation"):
        SACConfig(augment_copies=2, augment=False).validate()
    with pytest.raises(ValueError, match="--augment-copies 2 needs an augmentation"):
        SACConfig(augment_copies=2, augment_pad=0).validate()
    SACConfig(augment_copies=2, augment=False, augment_colour=0.2).validate()


@pytest.mark.parametrize("target_encoder", [False, True])
def test_target_critics_read_the_online_encoder_or_its_polyak_copy(target_encoder):
    space = pixel_space(True)
    agent = SAC(space, ACTIONS, SACConfig(**SMALL, target_encoder=target_encoder, augment=False))
    assert (agent.target_encoder is not None) == target_encoder
    assert ("target_encoder" in agent.state_dict()) == target_encoder
    if target_encoder:
        with torch.no_grad():  # make the copy differ from the online encoder, so the two routings differ
            for p in agent.target_encoder.parameters():
                p.add_(0.5 * torch.randn_like(p))
    batch = random_batch(space)
    with torch.no_grad():
        torch.manual_seed(7)
        next_features = agent.encoder(batch.next_obs)
        next_action, next_log_prob = agent.actor.sample(next_features)
        target_features = agent.target_encoder(batch.next_obs) if target_encoder else next_features
        next_q = agent.target_critic(target_features, next_action).min(dim=0).values
        y = batch.reward + agent.config.gamma * batch.not_done * (next_q - agent.alpha * next_log_prob)
        expected = (agent.critic(agent.encoder(batch.obs), batch.action) - y).pow(2).mean(dim=1).sum().item()
    torch.manual_seed(7)
    assert agent.update_critic(batch, agent.encoder(batch.obs))["critic_loss"] == pytest.approx(expected, rel=1e-6)
    if target_encoder:
        before = params(agent.target_encoder)
        agent.learn(batch)
        assert changed(before, agent.target_encoder)


def test_actor_step_leaves_critic_weights_without_gradients():
    agent = SAC(spaces.Box(-1, 1, (4,), np.float32), ACTIONS, SACConfig(**SMALL))
    before = params(agent.critic)
    agent.update_actor(torch.randn(16, 4))
    assert not changed(before, agent.critic)
    assert all(p.grad is None and p.requires_grad for p in agent.critic.parameters())


@pytest.mark.parametrize(
    "space",
    [spaces.Box(-1, 1, (4,), np.float32), pixel_space(False), pixel_space(True), pixel_space(True, 84, 9)],
    ids=["box", "pixels", "pixels+proprio", "drq-84x84x9"],
)
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_update_runs_and_losses_are_finite(space, precision):
    encoder = "drq" if isinstance(space, spaces.Dict) and space["pixels"].shape[0] == 84 else "compact"
    agent = SAC(space, ACTIONS, SACConfig(**SMALL, encoder=encoder, precision=precision))
    target_before = params(agent.target_critic)
    for _ in range(2):
        metrics = agent.learn(random_batch(space, 4 if encoder == "drq" else 16))
    assert set(metrics) >= {"critic_loss", "q_mean", "actor_loss", "entropy", "alpha_loss", "alpha"}
    assert all(math.isfinite(v) for v in metrics.values())
    assert changed(target_before, agent.target_critic)
    obs = batch_of_one(space.sample())
    agent.transitions = agent.config.learning_starts  # past the random warm-up: the policy acts
    action = agent.act(obs)
    assert action.shape == (1, 3) and action.dtype == np.float32 and np.abs(action).max() <= 1.0
    assert np.array_equal(agent.act(obs, deterministic=True), agent.act(obs, deterministic=True))


@pytest.mark.parametrize("settings", [SMALL, CROSSQ, {**SMALL, "actor_trunk": True}],
                         ids=["target-critics", "crossq", "actor-trunk"])
def test_state_dict_round_trip_restores_behaviour(settings):
    space = pixel_space(True)
    config = SACConfig(**settings)
    agent = SAC(space, ACTIONS, config)
    for _ in range(3):
        agent.learn(random_batch(space))
    assert ("target_critic" in agent.state_dict()) == (not config.crossq)
    assert ("actor_trunk" in agent.state_dict()) == config.actor_trunk
    restored = SAC(space, ACTIONS, config)
    restored.load_state_dict(copy.deepcopy(agent.state_dict()))
    obs = batch_of_one(space.sample())
    assert np.array_equal(agent.act(obs, deterministic=True), restored.act(obs, deterministic=True))
    assert restored.alpha.item() == agent.alpha.item() and restored.num_updates == 3
    batch = random_batch(space)
    torch.manual_seed(1)
    a = agent.learn(batch)
    torch.manual_seed(1)
    b = restored.learn(batch)
    assert a == b  # optimiser moments restored too


def test_the_loop_acts_at_random_then_learns_on_schedule_from_its_own_buffer():
    space = spaces.Box(-1, 1, (4,), np.float32)
    agent = SAC(space, ACTIONS, SACConfig(**SMALL, learning_starts=20, updates_per_step=0.5), seed=3)
    twin = SAC(space, ACTIONS, SACConfig(**SMALL, learning_starts=20, updates_per_step=0.5), seed=3)
    obs = np.zeros((1, 4), np.float32)
    updates = []
    for t in range(30):
        action = agent.act(obs)
        assert action.shape == (1, 3) and np.abs(action).max() <= 1
        if t < 20:  # uniform random from the agent's own seeded generator
            np.testing.assert_array_equal(action, twin.act(obs))
            twin.transitions += 1
        next_obs = np.full((1, 4), (t + 1) / 30, np.float32)
        agent.observe(obs, action, np.array([1.0]), next_obs, np.array([False]), np.array([t % 10 == 9]))
        updates.append(agent.update() is not None)
        obs = next_obs
    # From the 20th transition on, half an update per step: one every other step.
    assert updates == [False] * 19 + [False, True] * 5 + [False] and agent.num_updates == 5
    assert len(agent.buffer) == 30 and "replay" in agent.state_dict()
    with pytest.raises(ValueError, match="one env"):
        agent.observe(np.zeros((2, 4), np.float32), np.zeros((2, 3)), np.ones(2), np.zeros((2, 4), np.float32),
                      np.zeros(2, bool), np.zeros(2, bool))


def test_sac_learns_from_replay_buffer_batches():
    """The agent consumes ReplayBuffer batches as they come (dict, uint8, channels first)."""
    space = pixel_space(True, side=8, channels=6)
    buffer = ReplayBuffer(space, ACTIONS, capacity=64, frame_stack=2)
    rng = np.random.default_rng(0)
    obs = space.sample()
    for t in range(40):
        nxt = space.sample()
        buffer.add(obs, ACTIONS.sample(), 0.0, nxt, False, t % 10 == 9)
        obs = nxt
    agent = SAC(space, ACTIONS, SACConfig(**SMALL))
    metrics = agent.learn(buffer.sample(16, rng))
    assert math.isfinite(metrics["critic_loss"])


# ----------------------------------------------------------------------------- learning (slow)


@pytest.mark.slow
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pendulum_learns(seed, precision, tmp_path):
    """State SAC on Pendulum-v1 through the harness: a deterministic eval return >= -250 within 15k steps."""
    from dexsac.config import TrainConfig
    from dexsac.rundir import read_metrics
    from dexsac.train import train

    cfg = TrainConfig(env="Pendulum-v1", steps=15_000, seed=seed, eval_every=1_000, eval_episodes=5,
                      stop_at_return=-250.0, out=str(tmp_path / "run"), progress=False)
    train(cfg, SACConfig(learning_starts=1_000, precision=precision))
    history = [(int(r["step"]), float(r["eval_return"])) for r in read_metrics(tmp_path / "run")]
    print(f"{precision} seed {seed}: (steps, eval return) {history}")
    assert history[-1][1] >= -250.0, f"{precision} seed {seed}: eval returns {history} stay below -250 in 15k steps"
