"""The PPO loss of one minibatch (paper Eq. 1 plus the value and entropy terms), in plain
PyTorch; autograd differentiates it.

    J = L_clip + c1 * L_vf - c2 * H   (minimised)

with L_clip = -mean(min(r A, clip(r, 1 - eps, 1 + eps) A)), r = pi(a|s) / pi_old(a|s) the
probability ratio and A the advantage; L_vf = mean((V - R)^2) against the GAE returns R;
H the mean policy entropy.

See docs/ppo.md.
"""

from __future__ import annotations

import torch

STAT_NAMES = ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction")


def ppo_loss(logits: torch.Tensor, values: torch.Tensor, actions: torch.Tensor,
             logp_old: torch.Tensor, advantages: torch.Tensor, returns: torch.Tensor,
             clip_eps: float, c1: float, c2: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The loss J (0-d, differentiable) and its diagnostics.

    Args:
        logits: (T, B, A) action logits of the current policy.
        values: (T, B) critic values. actions: (T, B) long, the actions taken.
        logp_old: (T, B) their log-probabilities under the rollout policy.
        advantages, returns: (T, B) GAE advantages (normalised or not) and returns.
        clip_eps: the clipping epsilon; c1, c2: value-loss and entropy weights.
    Returns: J and a (5,) tensor of :data:`STAT_NAMES` (no gradient): the policy loss,
        value loss, entropy, approximate KL(old || new) = mean((r - 1) - log r) and the
        fraction of steps whose ratio is outside the clip range.
    """
    log_probs = torch.log_softmax(logits, dim=-1)
    logp = log_probs.gather(-1, actions[..., None])[..., 0]
    log_ratio = logp - logp_old
    ratio = log_ratio.exp()
    surrogate = ratio * advantages
    surrogate_clipped = ratio.clamp(1.0 - clip_eps, 1.0 + clip_eps) * advantages
    policy_loss = -torch.minimum(surrogate, surrogate_clipped).mean()
    value_loss = (values - returns).square().mean()
    entropy = -(log_probs.exp() * log_probs).sum(-1).mean()
    loss = policy_loss + c1 * value_loss - c2 * entropy
    with torch.no_grad():
        approx_kl = ((ratio - 1.0) - log_ratio).mean()
        clip_fraction = ((ratio - 1.0).abs() > clip_eps).to(logits.dtype).mean()
        stats = torch.stack([policy_loss, value_loss, entropy, approx_kl, clip_fraction])
    return loss, stats
