"""inspection.train's PPO loss in plain tensors against an independent implementation: torchrl's ``ClipPPOLoss``
(the loss the paper's RLlib PPO maps onto, docs/training.md) plus RLlib's additions written out here, on fixed
minibatches of a single deputy and of a team (per-deputy standardized advantages): the same losses, diagnostics
and gradients to float tolerance."""

from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict
from torch.distributions import kl_divergence
from torchrl.modules import IndependentNormal
from torchrl.objectives import ClipPPOLoss

from inspection.networks import policy_network, stochastic_actor, value_network, value_operator
from inspection.task import team_observation_size
from inspection.team.networks import team_actor, team_critic, team_policy_network, team_value_network
from inspection.ppo import MINIBATCH_KEYS, ppo_loss

GROUP = "deputies"


def settings(**overrides):
    base = dict(clip_epsilon=0.3, critic_coeff=1.0, entropy_coeff=0.0, value_clip=10.0, value_clip_style="rllib",
                normalize_advantage=True)
    return SimpleNamespace(**{**base, **overrides})


def minibatch(actor, critic, shape, obs_size, group=None, seed=0):
    """A fixed minibatch: observations, the sampling policy's actions and log-probs (a policy a little off the
    current one, so that ratios clip), advantages, value targets (some far, so that value clips act)."""
    g = torch.Generator().manual_seed(seed)
    key = (lambda k: k) if group is None else (lambda k: (group, k))
    td = TensorDict({key("observation"): torch.randn(*shape, obs_size, generator=g)}, batch_size=shape[:1])
    with torch.no_grad():
        actor(td)
        critic(td)
        td[key("loc")] = td[key("loc")] + 0.3 * torch.randn(td[key("loc")].shape, generator=g)
        dist = IndependentNormal(td[key("loc")], td[key("scale")], tanh_loc=False)
        td[key("action")] = dist.sample()
        td[key("action_log_prob")] = dist.log_prob(td[key("action")])
    td[key("advantage")] = torch.randn(*shape, 1, generator=g)
    td[key("value_target")] = td[key("state_value")] + 5 * torch.randn(*shape, 1, generator=g)
    return td


def reference_loss(actor, critic, td, ppo, kl_coeff, group=None, exclude=()):
    """ClipPPOLoss's terms with RLlib's value clip and KL penalty added as inspection.train added them."""
    loss_module = ClipPPOLoss(actor, critic, clip_epsilon=ppo.clip_epsilon, entropy_bonus=ppo.entropy_coeff > 0,
                              entropy_coeff=ppo.entropy_coeff if ppo.entropy_coeff > 0 else None,
                              critic_coeff=ppo.critic_coeff, loss_critic_type="l2",
                              normalize_advantage=ppo.normalize_advantage,
                              clip_value=ppo.value_clip if ppo.value_clip_style == "ppo2" else None, reduction="none",
                              normalize_advantage_exclude_dims=exclude)
    if group is not None:
        loss_module.set_keys(**{name: (group, name) for name in ("advantage", "value_target", "reward", "done",
                                                                 "terminated")},
                             value=(group, "state_value"), sample_log_prob=(group, "action_log_prob"),
                             action=(group, "action"))
    key = (lambda k: k) if group is None else (lambda k: (group, k))
    out = loss_module(td)
    dist = actor.get_dist(td.select(key("observation")))
    kl = kl_divergence(IndependentNormal(td[key("loc")], td[key("scale")], tanh_loc=False), dist).mean()
    critic_loss = out["loss_critic"]
    if ppo.value_clip_style == "rllib":
        critic_loss = critic_loss.clamp(max=ppo.value_clip * ppo.critic_coeff)
    total = out["loss_objective"].mean() + critic_loss.mean() + kl_coeff * kl
    if ppo.entropy_coeff > 0:
        total = total + out["loss_entropy"].mean()
    return total, {"objective": out["loss_objective"].mean(), "critic": critic_loss.mean(), "kl": kl,
                   "clip_fraction": out["clip_fraction"], "entropy": dist.entropy().mean()}


def gradients(loss, parameters):
    return torch.autograd.grad(loss, parameters)


def check(ours, theirs, parameters):
    (loss, stats), (ref_loss, ref_stats) = ours, theirs
    torch.testing.assert_close(loss, ref_loss, rtol=1e-5, atol=1e-6)
    for name, value in ref_stats.items():
        torch.testing.assert_close(stats[name], value, rtol=1e-5, atol=1e-6, msg=name)
    assert 0 < stats["clip_fraction"] < 1  # the batch exercises the clip
    for a, b in zip(gradients(loss, parameters), gradients(ref_loss, parameters)):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("ppo", [settings(), settings(value_clip_style="ppo2", value_clip=0.5),
                                 settings(entropy_coeff=0.01, critic_coeff=0.5, normalize_advantage=False)],
                         ids=["rllib", "ppo2", "entropy"])
def test_the_single_deputy_loss_is_clip_ppo_with_rllibs_additions(ppo):
    torch.manual_seed(0)
    actor_net, value_net = policy_network("all", init_log_std=-1.0), value_network("all")
    actor, critic = stochastic_actor(actor_net), value_operator(value_net)
    td = minibatch(actor, critic, (512,), 11)
    batch = {name: td[name] for name in MINIBATCH_KEYS}
    parameters = list(actor_net.parameters()) + list(value_net.parameters())
    check(ppo_loss(actor_net, value_net, batch, ppo, kl_coeff=0.2), reference_loss(actor, critic, td, ppo, 0.2),
          parameters)


@pytest.mark.parametrize("policy, algorithm", [("shared", "mappo"), ("per_deputy", "ippo")])
def test_the_team_loss_standardizes_each_deputys_advantages(policy, algorithm):
    torch.manual_seed(1)
    M = 3
    actor_net = team_policy_network("all", M, policy, init_log_std=-1.0)
    value_net = team_value_network("all", M, policy, algorithm)
    actor, critic = team_actor(actor_net), team_critic(value_net)
    td = minibatch(actor, critic, (256, M), team_observation_size("all", M), GROUP)
    td[GROUP, "advantage"][:, 1] += 3.0  # deputies on different scales: a global standardization would differ
    batch = {name: td[GROUP, name] for name in MINIBATCH_KEYS}
    ppo = settings()
    parameters = list(actor_net.parameters()) + list(value_net.parameters())
    ours = ppo_loss(actor_net, value_net, batch, ppo, kl_coeff=0.2, exclude_dims=(-2,))
    check(ours, reference_loss(actor, critic, td, ppo, 0.2, GROUP, exclude=(-2,)), parameters)
    pooled = ppo_loss(actor_net, value_net, batch, ppo, kl_coeff=0.2)  # all deputies pooled: another objective
    assert not torch.allclose(pooled[1]["objective"], ours[1]["objective"])
