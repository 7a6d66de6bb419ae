"""FastDPPolicy (encoder + denoiser + DDIM, normalization inside) and the runner callable.

Warm-up (paper section 4.3): with a prior chunk the reverse process starts at timestep k from
x_k = sqrt(abar_k) * (prior + std * noise) in normalized action space and runs warmup_steps
DDIM steps from k down to 0; without one it starts from pure noise at the top of the schedule and
runs num_inference_steps. k is a fraction of the schedule (default 0.3: k = 30) or "matched" (the
paper's: the timestep whose sqrt((1 - abar) / abar) is closest to warmup_std). std is warmup_std,
or with warmup_std None the forward-process noise of k, sqrt((1 - abar_k) / abar_k), so that x_k is
a sample of q(x_k | prior) (the default; docs/evaluation.md has the measurements behind it).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from fastdp.deploy.prior import WARMUP_PRIORS
from fastdp.errors import FastDPError
from fastdp.policy.checkpoint import read_checkpoint, save_policy, weights_mismatch
from fastdp.policy.config import BACKBONES, PolicyConfig
from fastdp.policy.encoder import DP3Encoder, PriorEncoder
from fastdp.policy.mamba import FastDPBackbone
from fastdp.policy.scheduler import DDIMScheduler
from fastdp.policy.unet import ConditionalUnet1D, check_unet_horizon


def validate_config(config: PolicyConfig) -> None:
    """FastDPError for a config no policy can be built from."""
    if config.backbone not in BACKBONES:
        raise FastDPError(f"unknown backbone '{config.backbone}'; choose mamba or unet")
    if config.warmup_prior not in WARMUP_PRIORS:
        raise FastDPError(f"unknown warmup_prior '{config.warmup_prior}'; choose history or plan")
    if config.use_rgb and config.point_dim != 6:
        raise FastDPError(f"use_rgb needs point_dim 6 (xyz + rgb), got {config.point_dim}")
    if not 0.0 <= config.prior_dropout <= 1.0:
        raise FastDPError(f"prior_dropout must be in [0, 1], got {config.prior_dropout}")
    if config.warmup_std is not None and not config.warmup_std >= 0:
        raise FastDPError(f"warmup_std must be >= 0 or null (forward), got {config.warmup_std}")
    if config.warmup_start == "matched" and config.warmup_std is None:
        raise FastDPError("warmup_start 'matched' needs a numeric warmup_std (the paper's: 0.1)")
    if config.backbone == "unet":
        check_unet_horizon(config.horizon, config.unet_down_dims)


def _observation(obs: dict, config: PolicyConfig) -> tuple:
    """(point_cloud, agent_pos, frame_index) for `encode`, shapes checked: the last n_obs_steps of
    point_cloud (B, T, N, C) and agent_pos (B, T, D), frame_index None; or, where obs has a
    "frame_index" (B, T_o) (`PointCloudDataset.get_batch(share_frames=True)`), point_cloud as the
    distinct frames (U, N, C) the windows index into.
    """
    for key in ("point_cloud", "agent_pos"):
        if key not in obs:
            raise FastDPError(f"observation has no '{key}' (keys: {sorted(obs)})")
    point_cloud, agent_pos = obs["point_cloud"], obs["agent_pos"]
    frame_index = obs.get("frame_index")
    t_o, min_channels = config.n_obs_steps, 6 if config.use_rgb else 3
    if frame_index is None:
        cloud_ok = point_cloud.ndim == 4 and point_cloud.shape[1] >= t_o
    else:  # distinct frames (U, N, C), one index per window step; no history to cut
        cloud_ok = point_cloud.ndim == 3 and tuple(frame_index.shape) == tuple(agent_pos.shape[:2])
        cloud_ok = cloud_ok and agent_pos.shape[1] == t_o
    if (
        not cloud_ok
        or agent_pos.ndim != 3
        or agent_pos.shape[1] < t_o
        or point_cloud.shape[-1] < min_channels
        or agent_pos.shape[-1] != config.agent_pos_dim
    ):
        raise FastDPError(
            f"the policy expects point_cloud (B, {t_o}, N, >={min_channels}) and agent_pos "
            f"(B, {t_o}, {config.agent_pos_dim}), got {tuple(point_cloud.shape)} and "
            f"{tuple(agent_pos.shape)}"
            + ("" if frame_index is None else f" with frame_index {tuple(frame_index.shape)}")
        )
    if frame_index is None:
        point_cloud, agent_pos = point_cloud[:, -t_o:], agent_pos[:, -t_o:]
    return point_cloud, agent_pos, frame_index


class FastDPPolicy(nn.Module):
    """Point cloud + agent_pos history -> action chunk (B, T_p, A), in environment units."""

    def __init__(self, config: PolicyConfig, normalizer):
        super().__init__()
        validate_config(config)
        self.config = config
        self.normalizer = normalizer  # fastdp.data.LimitsNormalizer (not a module; moves itself)
        self.obs_encoder = DP3Encoder(
            agent_pos_dim=config.agent_pos_dim,
            point_dim=6 if config.use_rgb else 3,
            channels=config.encoder_channels,
            out_dim=config.encoder_out_dim,
            state_mlp_dims=config.state_mlp_dims,
        )
        cond_dim = self.obs_encoder.out_dim * config.n_obs_steps
        self.prior_encoder = None
        if config.condition_on_prior:
            self.prior_encoder = PriorEncoder(config.horizon, config.action_dim)
            cond_dim += self.prior_encoder.out_dim
        if config.backbone == "mamba":
            self.model = FastDPBackbone(
                config.action_dim, cond_dim, config.hidden_dim, config.n_layers,
                config.diffusion_step_embed_dim, config.d_state, config.d_conv, config.expand,
            )  # fmt: skip
        else:
            self.model = ConditionalUnet1D(
                config.action_dim, cond_dim, config.unet_down_dims,
                config.diffusion_step_embed_dim, config.unet_kernel_size, config.unet_n_groups,
            )  # fmt: skip
        self.scheduler = DDIMScheduler(
            num_train_timesteps=config.num_train_timesteps,
            beta_schedule=config.beta_schedule,
            clip_sample=config.clip_sample,
            prediction_type=config.prediction_type,
        )
        self.warmup_start_timestep = self.scheduler.start_timestep(
            config.warmup_start, config.warmup_std
        )
        self.warmup_noise_std = (
            self.scheduler.forward_std(self.warmup_start_timestep)
            if config.warmup_std is None
            else float(config.warmup_std)
        )

    # ---- shared pieces (predict_action and the ONNX export run these) -------------------------
    def encode_observation(
        self, point_cloud: torch.Tensor, agent_pos: torch.Tensor, frame_index=None
    ):
        """Normalized point_cloud (B, T_o, N, C), agent_pos (B, T_o, D) -> (B, T_o * 128).

        frame_index (B, T_o): point_cloud is (U, N, C), the distinct frames the windows use.
        """
        frames = None if frame_index is None else frame_index.reshape(-1)  # (B * T_o,)
        features = self.obs_encoder(point_cloud, agent_pos.flatten(0, 1), frames)  # (B * T_o, F)
        return features.reshape(agent_pos.shape[0], -1)  # (B, T_o * F)

    def normalize_points(self, point_cloud: torch.Tensor) -> torch.Tensor:
        """Environment units -> [-1, 1] (the export folds this into the first point layer)."""
        return self.normalizer.normalize("point_cloud", point_cloud)

    def encode(self, point_cloud: torch.Tensor, agent_pos: torch.Tensor, frame_index=None):
        """point_cloud (B, T_o, N, C), agent_pos (B, T_o, D), environment units -> (B, T_o * F).

        frame_index: see encode_observation.
        """
        agent_pos = self.normalizer.normalize("agent_pos", agent_pos)
        return self.encode_observation(self.normalize_points(point_cloud), agent_pos, frame_index)

    def condition(self, features, prior=None, has_prior=None) -> torch.Tensor:
        """The denoiser's global condition (B, G) from observation features (B, F).

        prior: normalized prior chunk (B, T_p, A), or None (no row has one); has_prior: (B,) bool,
        the rows whose prior is valid (None: all). Without condition_on_prior: the features.
        """
        if self.prior_encoder is None:
            return features
        if prior is None:  # the learned "no prior" embedding for every row
            embedding = self.prior_encoder.no_prior.expand(features.shape[0], -1)
        else:
            embedding = self.prior_encoder(prior, has_prior)
        return torch.cat([features, embedding], dim=-1)

    def warm_start(self, prior: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """x_k = sqrt(abar_k) (prior + std noise), k = warmup_start_timestep, std =
        warmup_noise_std; normalized."""
        abar = self.scheduler._abar[self.warmup_start_timestep]
        return math.sqrt(abar) * (prior + self.warmup_noise_std * noise)

    def sample(self, x: torch.Tensor, timesteps: list[int], cond: torch.Tensor) -> torch.Tensor:
        """DDIM over the given timesteps from x (normalized, at timesteps[0]) to the clean chunk."""
        context = self.model.prepare(timesteps, cond)  # per-chunk work, not per step
        for i, t in enumerate(timesteps):
            prev = timesteps[i + 1] if i + 1 < len(timesteps) else -1
            x = self.scheduler.step(self.model.denoise(x, i, context), t, x, prev)
        return x

    # ---- training -------------------------------------------------------------------------------
    def compute_loss(self, batch: dict) -> torch.Tensor:
        """Denoising MSE on a batch {"obs": {...}, "action", "prior_action", "prior_valid"}."""
        cfg = self.config
        cond = self.encode(*_observation(batch["obs"], cfg))
        action = self.normalizer.normalize("action", batch["action"])  # (B, T_p, A)
        batch_size = action.shape[0]
        if self.prior_encoder is not None:
            if "prior_action" not in batch or "prior_valid" not in batch:
                raise FastDPError("condition_on_prior needs prior_action and prior_valid in batch")
            prior = self.normalizer.normalize("action", batch["prior_action"])
            keep = torch.rand(batch_size, device=action.device) >= cfg.prior_dropout
            valid = (batch["prior_valid"].reshape(-1) > 0.5) & keep
            cond = self.condition(cond, prior, valid)
        noise = torch.randn_like(action)
        timesteps = torch.randint(0, cfg.num_train_timesteps, (batch_size,), device=action.device)
        noisy = self.scheduler.add_noise(action, noise, timesteps)
        prediction = self.model(noisy, timesteps, cond)
        target = action if cfg.prediction_type == "sample" else noise
        return F.mse_loss(prediction, target)

    # ---- sampling -------------------------------------------------------------------------------
    @torch.inference_mode()
    def predict_action(
        self,
        obs: dict,
        warm_start: torch.Tensor | None = None,
        noise: torch.Tensor | None = None,
        num_steps: int | None = None,
        generator: torch.Generator | None = None,
        *,
        warm_start_mask: torch.Tensor | None = None,
        warmup_steps: int | None = None,
        start_from_prior: bool = True,
    ) -> torch.Tensor:
        """Sample an action chunk (B, T_p, A) in environment units.

        obs: {"point_cloud" (B, T_o, N, C), "agent_pos" (B, T_o, D)}, environment units.
        warm_start: prior chunk (B, T_p, A) in environment units, or None (cold start).
        warm_start_mask: (B,) bool, rows that have a prior (None: all rows when warm_start given);
            the other rows start cold and their warm_start values are ignored (NaN is fine).
        noise: initial Gaussian (B, T_p, A); else drawn with `generator`.
        num_steps: DDIM steps of a cold start (default config.num_inference_steps).
        warmup_steps: DDIM steps of a warm start (default config.warmup_steps).
        start_from_prior: False keeps every row cold; the prior then only feeds FiLM
            (condition_on_prior).
        """
        cfg = self.config
        cond = self.encode(*_observation(obs, cfg))  # once per chunk
        batch, device = cond.shape[0], cond.device
        shape = (batch, cfg.horizon, cfg.action_dim)
        if noise is None:
            noise_device = generator.device if generator is not None else device
            noise = torch.randn(shape, generator=generator, device=noise_device)
        noise = noise.to(device=device, dtype=cond.dtype)
        if tuple(noise.shape) != shape:
            raise FastDPError(f"noise must have shape {shape}, got {tuple(noise.shape)}")

        has_prior = torch.zeros(batch, dtype=torch.bool, device=device)
        prior = None
        if warm_start is not None:
            if tuple(warm_start.shape) != shape:
                raise FastDPError(f"warm_start must have shape {shape}, got {warm_start.shape}")
            has_prior = torch.ones(batch, dtype=torch.bool, device=device)
            if warm_start_mask is not None:
                has_prior = warm_start_mask.to(device=device, dtype=torch.bool).reshape(batch)
            prior = self.normalizer.normalize("action", warm_start.to(device=device))
            prior = torch.where(has_prior[:, None, None], prior, 0.0)
        cond = self.condition(cond, prior, has_prior)

        warm = has_prior if start_from_prior else torch.zeros_like(has_prior)
        cold_timesteps = self.scheduler.inference_timesteps(num_steps or cfg.num_inference_steps)
        warm_timesteps = self.scheduler.warm_timesteps(
            self.warmup_start_timestep, warmup_steps or cfg.warmup_steps
        )
        n_warm = int(warm.sum())
        if n_warm == 0:
            actions = self.sample(noise, cold_timesteps, cond)
        elif n_warm == batch:
            actions = self.sample(self.warm_start(prior, noise), warm_timesteps, cond)
        else:  # mixed batch: each group runs its own schedule
            actions = torch.empty(shape, device=device)
            rows = warm.nonzero().squeeze(1)
            warm_x = self.warm_start(prior[rows], noise[rows])
            actions[rows] = self.sample(warm_x, warm_timesteps, cond[rows])
            rows = (~warm).nonzero().squeeze(1)
            actions[rows] = self.sample(noise[rows], cold_timesteps, cond[rows])
        return self.normalizer.unnormalize("action", actions)

    def with_warm_start(self, start: str, std: float | None) -> FastDPPolicy:
        """A copy of this policy whose warm chunks start at `start` ("matched" or a schedule
        fraction such as "0.5") with noise std around the prior; std None: the noise of that
        timestep, sqrt((1 - abar_k) / abar_k), so that x_k is a forward-process sample
        q(x_k | prior) (SDEdit's start)."""
        config = dataclasses.replace(self.config, warmup_start=start, warmup_std=std)
        policy = FastDPPolicy(config, self.normalizer)  # validates the config
        policy.load_state_dict(self.state_dict())
        return policy.to(next(self.parameters()).device).eval()

    # ---- checkpoints ----------------------------------------------------------------------------
    def save_pretrained(self, directory, ema_state_dict=None, extra_config=None) -> Path:
        """Write config.json, model/ema (if given)/normalizer .safetensors into `directory`."""
        return save_policy(self, directory, ema_state_dict, extra_config)

    @classmethod
    def from_pretrained(
        cls, path, use_ema: bool = True, device="cpu", backbone: str | None = None
    ) -> FastDPPolicy:
        """Load from a checkpoint dir or a run dir (checkpoints/final, else latest); no pickle.

        backbone: when given, FastDPError unless the checkpoint's backbone is this one.
        """
        checkpoint = read_checkpoint(path, use_ema=use_ema, backbone=backbone)
        policy = cls(checkpoint.config, checkpoint.normalizer)
        problem = weights_mismatch(policy.state_dict(), checkpoint.state, checkpoint.config)
        if problem:
            raise FastDPError(f"{checkpoint.weights}: {problem}")
        policy.load_state_dict(checkpoint.state, strict=True)
        return policy.to(device).eval()


class TorchChunkPolicy:
    """The runner callable around a FastDPPolicy: numpy in, numpy out, torch.inference_mode.

    policy(obs, prior=None, noise=None, prior_mask=None) -> actions (B, T_p, A) float32, where
      obs: {"point_cloud": (B, T_o, N, C), "agent_pos": (B, T_o, D)} float32, environment units;
      prior: (B, T_p, A) prior chunk in environment units, or None (every row starts cold);
      prior_mask: (B,) bool, True for rows whose prior is valid (None: all rows of `prior`);
        rows with False start cold (the first chunk of an episode), their prior values are ignored;
      noise: (B, T_p, A) standard Gaussian, so that each episode can own its RNG (None: drawn from
        torch's global RNG).
    With warmup False the prior never moves the start (it still feeds FiLM when the model was
    trained with condition_on_prior). `warmup_prior` says which prior the runner should pass.
    """

    def __init__(
        self,
        policy: FastDPPolicy,
        device="cpu",
        warmup: bool | None = None,
        warmup_steps: int | None = None,
        num_steps: int | None = None,
    ):
        cfg = policy.config
        self.device = torch.device(device)
        self.policy = policy.to(self.device).eval()
        self.n_obs_steps = cfg.n_obs_steps
        self.horizon = cfg.horizon
        self.n_action_steps = cfg.n_action_steps
        self.action_dim = cfg.action_dim
        self.warmup = cfg.warmup if warmup is None else bool(warmup)
        self.warmup_prior = cfg.warmup_prior
        self.warmup_start, self.warmup_std = cfg.warmup_start, policy.warmup_noise_std
        self.warmup_start_timestep = policy.warmup_start_timestep
        self.warmup_steps = warmup_steps or cfg.warmup_steps
        self.num_steps = num_steps or cfg.num_inference_steps
        self._uses_prior = self.warmup or cfg.condition_on_prior

    def _tensor(self, array) -> torch.Tensor:
        return torch.as_tensor(np.asarray(array, dtype=np.float32), device=self.device)

    def __call__(self, obs: dict, prior=None, noise=None, prior_mask=None) -> np.ndarray:
        with torch.inference_mode():
            obs_t = {key: self._tensor(obs[key]) for key in ("point_cloud", "agent_pos")}
            prior_t = mask_t = None
            if prior is not None and self._uses_prior:
                prior_t = self._tensor(prior)
                if prior_mask is not None:
                    mask_t = torch.as_tensor(np.asarray(prior_mask, dtype=bool), device=self.device)
            actions = self.policy.predict_action(
                obs_t,
                warm_start=prior_t,
                noise=None if noise is None else self._tensor(noise),
                num_steps=self.num_steps,
                warm_start_mask=mask_t,
                warmup_steps=self.warmup_steps,
                start_from_prior=self.warmup,
            )
            return actions.cpu().numpy().astype(np.float32, copy=False)
