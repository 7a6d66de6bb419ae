"""Exponential moving average of model weights, as Diffusion Policy's `EMAModel` (diffusers-style).

The decay warms up from 0: for the k-th update (k = 0, 1, ...)

    step  = max(0, k - update_after_step - 1)
    decay = 0                                        if step == 0
            clamp(1 - (1 + step / inv_gamma) ** -power, min_decay, max_decay) otherwise

and every trainable parameter becomes `decay * ema + (1 - decay) * param`. Frozen parameters and
buffers are copied. With DP's defaults (power 0.75, max 0.9999) the decay passes 0.99 after ~460
updates and 0.999 after ~10k.
"""

from __future__ import annotations

import copy

import torch
from torch import nn


class EMA:
    """Keeps `self.model`, an averaged copy of the model passed in (in eval mode, no grads)."""

    def __init__(
        self,
        model: nn.Module,
        power: float = 0.75,
        max_decay: float = 0.9999,
        min_decay: float = 0.0,
        inv_gamma: float = 1.0,
        update_after_step: int = 0,
    ) -> None:
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.power = power
        self.max_decay = max_decay
        self.min_decay = min_decay
        self.inv_gamma = inv_gamma
        self.update_after_step = update_after_step
        self.optimization_step = 0
        self._pairs_for: int | None = None  # id() of the source model the cached lists belong to
        self._trainable: tuple[list[torch.Tensor], list[torch.Tensor]] = ([], [])
        self._copied: tuple[list[torch.Tensor], list[torch.Tensor]] = ([], [])

    def decay(self, optimization_step: int) -> float:
        """The decay used for the update number `optimization_step` (0-based)."""
        step = max(0, optimization_step - self.update_after_step - 1)
        if step <= 0:
            return 0.0
        value = 1.0 - (1.0 + step / self.inv_gamma) ** -self.power
        return max(self.min_decay, min(value, self.max_decay))

    def _pairs(self, model: nn.Module) -> None:
        """Match the source's tensors to ours by name once (the same objects every step)."""
        if self._pairs_for == id(model):
            return
        ema_params = dict(self.model.named_parameters())
        ema_buffers = dict(self.model.named_buffers())
        trainable: tuple[list, list] = ([], [])
        copied: tuple[list, list] = ([], [])
        for name, param in model.named_parameters():
            target = trainable if param.requires_grad else copied
            target[0].append(ema_params[name])
            target[1].append(param.detach())
        for name, buffer in model.named_buffers():
            if buffer.is_floating_point() or buffer.is_complex():
                copied[0].append(ema_buffers[name])
                copied[1].append(buffer)
        self._trainable, self._copied, self._pairs_for = trainable, copied, id(model)

    @torch.no_grad()
    def step(self, model: nn.Module) -> None:
        """Fold the current weights of `model` (same architecture) into the average."""
        self._pairs(model)
        decay = self.decay(self.optimization_step)
        ema, source = self._trainable
        if ema:
            if decay == 0.0:
                torch._foreach_copy_(ema, source)
            else:
                # ema + (1 - decay) * (param - ema) == decay * ema + (1 - decay) * param
                torch._foreach_lerp_(ema, source, 1.0 - decay)
        if self._copied[0]:
            torch._foreach_copy_(self._copied[0], self._copied[1])
        self.optimization_step += 1

    def state_dict(self) -> dict:
        """The counters needed to resume; the averaged weights are `self.model.state_dict()`."""
        return {"optimization_step": self.optimization_step}

    def load_state_dict(self, state: dict) -> None:
        self.optimization_step = int(state["optimization_step"])
