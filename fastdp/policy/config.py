"""Every hyper-parameter of the policy in one frozen dataclass; `config.json` is its `asdict`."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from fastdp.errors import FastDPError


@dataclass(frozen=True)
class PolicyConfig:
    # shapes (filled in from the dataset)
    action_dim: int = 4
    agent_pos_dim: int = 9
    num_points: int = 512
    point_dim: int = 3  # 3 = xyz; 6 = xyz + rgb (DP3 drops rgb by default)
    use_rgb: bool = False
    # horizons (paper: T_o=2, T_p=8, T_a=4)
    n_obs_steps: int = 2
    horizon: int = 8
    n_action_steps: int = 4
    # DP3 encoder
    encoder_channels: tuple[int, ...] = (64, 128, 256)
    encoder_out_dim: int = 64
    state_mlp_dims: tuple[int, ...] = (64, 64)
    # denoiser
    backbone: str = "mamba"  # "mamba" (FastDP) or "unet" (DP3's ConditionalUnet1D)
    diffusion_step_embed_dim: int = 128
    hidden_dim: int = 128  # FastDP action encoder width
    n_layers: int = 7  # FiLM + Mamba blocks; 7 gives ~1.8M parameters for Meta-World
    d_state: int = 16
    d_conv: int = 4
    expand: int = 2
    unet_down_dims: tuple[int, ...] = (512, 1024, 2048)  # ~255M; UNET_SMALL_DOWN_DIMS is ~35.7M
    unet_kernel_size: int = 5
    unet_n_groups: int = 8
    # diffusion (as DP3: DDIM, 100 train steps, squaredcos_cap_v2, clip, predict the sample)
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    beta_schedule: str = "squaredcos_cap_v2"
    clip_sample: bool = True
    prediction_type: str = "sample"  # or "epsilon"
    # historical-action warm-up (paper section 4.3; our default start: docs/evaluation.md)
    warmup: bool = True
    warmup_std: float | None = None  # noise around the prior; None: the forward-process noise
    warmup_steps: int = 5  # of the start timestep, so that x_k is a sample of q(x_k | prior)
    warmup_prior: str = "history"  # "history" (executed actions t-T_p..t-1) or "plan"
    warmup_start: str = "0.3"  # a schedule fraction, or "matched" (the paper's: k set by the std)
    condition_on_prior: bool = False
    prior_dropout: float = 0.3  # with condition_on_prior: share of training samples without a prior

    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> PolicyConfig:
        return config_from_dict(cls, data, "policy")


def config_from_dict(cls, data: dict, kind: str):
    """Rebuild a config dataclass from its `config.json` dict (JSON lists back to tuples)."""
    unknown = set(data) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise FastDPError(f"unknown {kind} config keys: {sorted(unknown)}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


def saved_policy_fields(data: dict) -> dict:
    """A saved config.json's policy dict, with the start the code that wrote it used where it
    predates the warmup_start key: the paper's, k matched to std 0.1 (not today's default)."""
    return {"warmup_start": "matched", "warmup_std": PAPER_WARMUP_STD, **data}


PAPER_WARMUP_STD = 0.1  # the paper's noise around the prior (with start "matched": k = 5 of 100)
BACKBONES = ("mamba", "unet")  # FastDP's Mamba denoiser, DP3's ConditionalUnet1D
UNET_SMALL_DOWN_DIMS = (184, 368, 736)  # 35.7M params with Meta-World shapes (paper: 35.51M)
