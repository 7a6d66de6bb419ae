"""`ChunkGraph`: the traceable forward of an export, observation history + noise -> action chunk.

It runs the policy's own methods (`encode`, `condition`, `warm_start`, `sample`: the ones
`FastDPPolicy.predict_action` runs) on the policy's export form (fastdp/export/forms.py), with
the DDIM schedule fixed, so the traced graph has no loop and no Python control flow. Two graphs
per export (see docs/deployment.md):

    policy.onnx       cold start: point_cloud, agent_pos, noise          -> actions
    policy.warm.onnx  warm start: point_cloud, agent_pos, noise, prior   -> actions
"""

from __future__ import annotations

from torch import nn

from fastdp.export.forms import for_export


class ChunkGraph(nn.Module):
    """Traceable: (point_cloud, agent_pos, noise[, prior]) in env units -> actions (B, T_p, A).

    warm=False: DDIM over `timesteps` from the noise; warm=True: from sqrt(abar_k) (prior + std
    noise) at k = timesteps[0], std = policy.warmup_noise_std, as `FastDPPolicy.predict_action`.
    """

    def __init__(self, policy, timesteps: list[int], warm: bool, fused_scan: bool = False):
        super().__init__()
        self.timesteps, self.warm = list(timesteps), warm
        self.policy = for_export(policy, self.timesteps, fused=fused_scan)

    def forward(self, point_cloud, agent_pos, noise, prior=None):
        policy, normalizer = self.policy, self.policy.normalizer
        features = policy.encode(point_cloud, agent_pos)  # (B, T_o * F)
        prior = normalizer.normalize("action", prior) if self.warm else None
        cond = policy.condition(features, prior)  # cold rows: the "no prior" embedding
        x = policy.warm_start(prior, noise) if self.warm else noise
        return normalizer.unnormalize("action", policy.sample(x, self.timesteps, cond))
