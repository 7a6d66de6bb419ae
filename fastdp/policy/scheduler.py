"""DDIM (Song et al. 2020) as DP3 configures diffusers' DDIMScheduler, plus warm-start timesteps.

Same numbers as `diffusers.DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2",
clip_sample=True, set_alpha_to_one=True, steps_offset=0, prediction_type="sample")` with eta = 0 and
"leading" timestep spacing, written out so the package does not depend on diffusers.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from fastdp.errors import FastDPError

BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2")
PREDICTION_TYPES = ("sample", "epsilon")


def make_betas(
    schedule: str, num_train_timesteps: int, beta_start: float = 1e-4, beta_end: float = 0.02
) -> torch.Tensor:
    """Beta schedule as diffusers builds it (float32)."""
    n = num_train_timesteps
    if schedule == "linear":
        return torch.linspace(beta_start, beta_end, n, dtype=torch.float32)
    if schedule == "scaled_linear":
        return torch.linspace(beta_start**0.5, beta_end**0.5, n, dtype=torch.float32) ** 2
    if schedule == "squaredcos_cap_v2":  # Nichol & Dhariwal's cosine, betas capped at 0.999

        def alpha_bar(t: float) -> float:
            return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

        betas = [min(1 - alpha_bar((i + 1) / n) / alpha_bar(i / n), 0.999) for i in range(n)]
        return torch.tensor(betas, dtype=torch.float32)
    raise FastDPError(
        f"unknown beta_schedule '{schedule}'; choose one of {', '.join(BETA_SCHEDULES)}"
    )


class DDIMScheduler:
    """Deterministic DDIM sampling (eta = 0) and the forward noising used for training."""

    def __init__(
        self,
        num_train_timesteps: int = 100,
        beta_schedule: str = "squaredcos_cap_v2",
        clip_sample: bool = True,
        prediction_type: str = "sample",
        set_alpha_to_one: bool = True,
        steps_offset: int = 0,
        clip_sample_range: float = 1.0,
    ):
        if prediction_type not in PREDICTION_TYPES:
            raise FastDPError(
                f"unknown prediction_type '{prediction_type}'; choose sample or epsilon"
            )
        self.num_train_timesteps = num_train_timesteps
        self.clip_sample = clip_sample
        self.clip_sample_range = clip_sample_range
        self.prediction_type = prediction_type
        self.steps_offset = steps_offset
        self.betas = make_betas(beta_schedule, num_train_timesteps)
        self.alphas_cumprod = torch.cumprod(1.0 - self.betas, dim=0)  # abar_t, float32 (T,)
        self.final_alpha_cumprod = 1.0 if set_alpha_to_one else float(self.alphas_cumprod[0])
        self._abar = self.alphas_cumprod.double().tolist()  # python floats for the sampling loop

    # ---- training ------------------------------------------------------------------------------
    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """q(x_t | x_0): sqrt(abar_t) x0 + sqrt(1 - abar_t) noise; t (B,) long, x0 (B, ...)."""
        abar = self.alphas_cumprod.to(x0.device)[t].to(x0.dtype)
        abar = abar.reshape(-1, *([1] * (x0.ndim - 1)))  # (B, 1, ..., 1)
        return abar.sqrt() * x0 + (1 - abar).sqrt() * noise

    # ---- timesteps -----------------------------------------------------------------------------
    def inference_timesteps(self, num_steps: int) -> list[int]:
        """Cold start: diffusers' "leading" spacing, e.g. [90, 80, ..., 0] for 10 of 100."""
        if not 1 <= num_steps <= self.num_train_timesteps:
            raise FastDPError(
                f"num_steps must be in 1..{self.num_train_timesteps}, got {num_steps}"
            )
        ratio = self.num_train_timesteps // num_steps
        return [i * ratio + self.steps_offset for i in range(num_steps - 1, -1, -1)]

    def matched_timestep(self, std: float) -> int:
        """Training timestep whose noise/signal ratio sqrt((1 - abar) / abar) is closest to std."""
        abar = self.alphas_cumprod.double()
        ratio = ((1 - abar) / abar).sqrt()
        return int((ratio - std).abs().argmin())

    def forward_std(self, timestep: int) -> float:
        """sqrt((1 - abar_k) / abar_k): the noise around the prior that makes
        sqrt(abar_k) (prior + std noise) a forward-process sample q(x_k | prior)."""
        abar = float(self._abar[timestep])
        return math.sqrt((1 - abar) / abar)

    def start_timestep(self, start: str, std: float | None) -> int:
        """Warm-start timestep k: "matched" (to std, a number: validate_config checks it) or a
        fraction of the schedule such as "0.3" (std unused)."""
        if start == "matched":
            return self.matched_timestep(std)
        try:
            fraction = float(start)
        except ValueError:
            fraction = -1.0
        if not 0.0 <= fraction <= 1.0:
            raise FastDPError(
                f"warmup_start must be 'matched' or a fraction in [0, 1], got '{start}'"
            )
        return min(round(fraction * self.num_train_timesteps), self.num_train_timesteps - 1)

    def warm_timesteps(self, start_timestep: int, num_steps: int) -> list[int]:
        """num_steps timesteps evenly spaced from start_timestep to 0 (at most k + 1 of them)."""
        if num_steps < 1:
            raise FastDPError(f"warmup_steps must be at least 1, got {num_steps}")
        steps = min(num_steps, start_timestep + 1)
        ts = np.round(np.linspace(start_timestep, 0, steps)).astype(int).tolist()
        return [int(t) for t in ts]

    # ---- sampling ------------------------------------------------------------------------------
    def step_coefficients(self, timestep: int, prev_timestep: int) -> tuple[float, float, float]:
        """(sqrt(abar_t), sqrt(1 - abar_t), sqrt(abar_prev)); prev < 0 means the final alpha."""
        abar_t = self._abar[timestep]
        abar_prev = self._abar[prev_timestep] if prev_timestep >= 0 else self.final_alpha_cumprod
        return math.sqrt(abar_t), math.sqrt(1 - abar_t), math.sqrt(abar_prev)

    def step(
        self, model_output: torch.Tensor, timestep: int, sample: torch.Tensor, prev_timestep: int
    ) -> torch.Tensor:
        """One DDIM update x_t -> x_prev (eta = 0), as diffusers' DDIMScheduler.step."""
        a_t, b_t, a_prev = self.step_coefficients(timestep, prev_timestep)
        b_prev = math.sqrt(1 - a_prev * a_prev)
        if self.prediction_type == "sample":
            x0 = model_output
            eps = (sample - a_t * x0) / b_t
        else:
            eps = model_output
            x0 = (sample - b_t * eps) / a_t
        if self.clip_sample:  # diffusers clips x0 but keeps eps from the unclipped prediction
            x0 = x0.clamp(-self.clip_sample_range, self.clip_sample_range)
        return a_prev * x0 + b_prev * eps
