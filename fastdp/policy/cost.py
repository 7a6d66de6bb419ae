"""What a policy costs: parameters per module and multiply-accumulates (MACs) per action chunk.

MACs are counted with torch.utils.flop_counter.FlopCounterMode on the real sampling path
(`predict_action`, batch 1), MACs = FLOPs / 2. Like every such counter it counts matmuls and
convolutions only; element-wise work (norms, activations, the scan's recurrence) is not counted.
"""

from __future__ import annotations

import torch
from torch.utils.flop_counter import FlopCounterMode


def _count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def parameter_table(policy) -> list[tuple[str, int]]:
    """[(module name, parameters)] covering every parameter once; the last row is the total."""
    rows = [(f"obs_encoder.{name}", _count(m)) for name, m in policy.obs_encoder.named_children()]
    if policy.prior_encoder is not None:
        rows.append(("prior_encoder", _count(policy.prior_encoder)))
    for name, module in policy.model.named_children():
        if name == "layers":  # FastDP: sum each part over the FiLM + Mamba layers
            n = len(module)
            for part in ("film", "norm", "mixer"):
                total = sum(_count(getattr(layer, part)) for layer in module)
                rows.append((f"model.layers.*.{part} (x{n})", total))
        else:
            rows.append((f"model.{name}", _count(module)))
    rows.append(("total", _count(policy)))
    assert sum(n for _, n in rows[:-1]) == rows[-1][1], "parameter table misses a module"
    return rows


def dummy_observation(policy, batch: int = 1) -> dict[str, torch.Tensor]:
    """Zeros shaped like the policy's observation (environment units), on its device."""
    cfg = policy.config
    device = next(policy.parameters()).device
    channels = len(policy.normalizer.scale_offset("point_cloud")[0])
    return {
        "point_cloud": torch.zeros(batch, cfg.n_obs_steps, cfg.num_points, channels, device=device),
        "agent_pos": torch.zeros(batch, cfg.n_obs_steps, cfg.agent_pos_dim, device=device),
    }


def _flops(fn) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def macs_per_chunk(policy, warm: bool = False, num_steps: int | None = None) -> dict[str, int]:
    """{"total", "encoder", "denoiser", "steps"} MACs of one chunk at batch 1.

    warm: start from a prior (config.warmup_steps steps unless num_steps); else a cold start
    (config.num_inference_steps unless num_steps).
    """
    cfg = policy.config
    obs = dummy_observation(policy)
    device = obs["agent_pos"].device
    noise = torch.zeros(1, cfg.horizon, cfg.action_dim, device=device)
    if warm:
        steps = num_steps or cfg.warmup_steps
        kwargs = {"warm_start": torch.zeros_like(noise), "warmup_steps": steps}
    else:
        steps = num_steps or cfg.num_inference_steps
        kwargs = {"num_steps": steps}
    steps = min(steps, policy.warmup_start_timestep + 1) if warm else steps
    total = _flops(lambda: policy.predict_action(obs, noise=noise, **kwargs)) // 2
    with torch.inference_mode():
        encoder = _flops(lambda: policy.encode(obs["point_cloud"], obs["agent_pos"])) // 2
    return {"total": total, "encoder": encoder, "denoiser": total - encoder, "steps": steps}
