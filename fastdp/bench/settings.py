"""Inference settings: the `cold-N` / `warm-<prior>-N[@F]` grammar and each one's runner callable.

    cold-N                 pure noise, N DDIM steps
    warm-<prior>-N         from the prior chunk (history | plan) with the paper's small noise (std
                           0.1), N steps from the timestep matched to it (k = 5): the paper's start
    warm-<prior>-N@F       the same noise, from schedule fraction F (e.g. warm-history-5@0.3)
    warm-<prior>-N~F       from fraction F as a forward-process sample of the prior: the noise
                           std is the one timestep F*100 has, sqrt((1 - abar_k) / abar_k) (SDEdit)
    warm-random-N          control: a prior drawn uniformly in the action range, N steps
    <any of these>/taK     the same, executing K actions of each chunk instead of the policy's
                           T_a (e.g. cold-10/ta2: replan every 2 env steps)

Every setting of a run plays the same episodes with the same noise streams, so two settings
differ only in how each chunk's denoising starts. Each warm-<prior>-N is paired with cold-N,
each cold-N with cold-10, and each X/taK with X.
"""

from __future__ import annotations

import dataclasses
import re
import zlib

import numpy as np

from fastdp.errors import FastDPError

SETTING = re.compile(
    r"^(?:cold-(\d+)|warm-(history|plan|random)-(\d+)(?:([@~])([0-9.]+))?)(?:/ta(\d+))?$"
)
SETTING_HELP = "cold-N or warm-history|plan|random-N[@fraction|~fraction], then /taK or nothing"
# how a default PolicyConfig starts its warm chunks: training_setting(PolicyConfig().to_dict())
DEFAULT_START = "warm-history-5~0.3"


@dataclasses.dataclass(frozen=True)
class Setting:
    name: str
    warm: bool
    steps: int
    prior: str = "history"  # history | plan | random
    start: str = "matched"  # or a schedule fraction
    forward: bool = False  # the start is q(x_k | prior): the noise std matched to k
    action_steps: int | None = None  # actions executed per chunk (None: the policy's T_a)

    @property
    def control(self) -> str:
        """The setting this one is paired with in the tables."""
        if self.action_steps is not None:
            return self.name.rsplit("/ta", 1)[0]
        return f"cold-{self.steps}" if self.warm else "cold-10"

    @property
    def family(self) -> str:
        """`cold` or the prior's name: one line per family in the success-vs-steps plot."""
        return self.prior if self.warm else "cold"


def parse_setting(name: str) -> Setting:
    """The Setting a name describes; FastDPError (one line) for a name outside the grammar."""
    match = SETTING.match(str(name))
    if not match:
        raise FastDPError(f"unknown setting {name!r}: use {SETTING_HELP}")
    cold_steps, prior, warm_steps, mark, start, action_steps = match.groups()
    steps = int(cold_steps or warm_steps)
    if steps < 1:
        raise FastDPError(f"setting {name!r}: at least 1 DDIM step")
    ta = None if action_steps is None else int(action_steps)
    if ta is not None and ta < 1:
        raise FastDPError(f"setting {name!r}: at least 1 action per chunk")
    if start is not None and not 0.0 < float(start) <= 1.0:
        raise FastDPError(f"setting {name!r}: the start fraction must be in (0, 1]")
    if cold_steps:
        return Setting(name, False, steps, action_steps=ta)
    return Setting(name, True, steps, prior, start or "matched", mark == "~", ta)


def setting_fields(cell: dict) -> dict:
    """The Setting fields a cell stores beside its results."""
    defaults = {f.name: f.default for f in dataclasses.fields(Setting)}
    return {name: cell.get(name, default) for name, default in defaults.items()}


def training_setting(policy_config: dict) -> str:
    """The setting the evaluations during training used: the policy config's own inference
    (a key missing from an old config.json means what the code that wrote it did: the paper's)."""
    if policy_config.get("warmup", True):
        prior = policy_config.get("warmup_prior", "history")
        start = policy_config.get("warmup_start", "matched")
        name = f"warm-{prior}-{policy_config.get('warmup_steps', 5)}"
        if policy_config.get("warmup_std", 0.1) is None:
            return f"{name}~{start}"
        return name if start == "matched" else f"{name}@{start}"
    return f"cold-{policy_config.get('num_inference_steps', 10)}"


class RandomPrior:
    """The runner callable with every prior replaced by one drawn uniformly in the action range.

    The draw is seeded by the chunk's noise, so it is the same for any number of workers."""

    def __init__(self, runner, low, high):
        self.runner, self.low, self.high = runner, low, high

    def __getattr__(self, name):
        return getattr(self.runner, name)

    def __call__(self, obs, prior=None, noise=None, prior_mask=None):
        if prior is not None:
            prior = random_prior(noise, self.low, self.high)
        return self.runner(obs, prior, noise, prior_mask=prior_mask)


def random_prior(noise: np.ndarray, low, high) -> np.ndarray:
    """(B, T_p, A) uniform in [low, high], each row seeded by its own noise row."""
    return np.stack([
        np.random.default_rng(zlib.crc32(row.tobytes())).uniform(
            low, high, row.shape
        )
        for row in noise
    ]).astype(np.float32)  # fmt: skip


def chunk_policy(policy, setting: Setting, device: str):
    """The runner callable for one setting (the policy rebuilt when the start point changes)."""
    runner = _chunk_runner(policy, setting, device)
    if setting.action_steps is not None:
        check_action_steps(setting, policy.config.horizon)
        runner.n_action_steps = setting.action_steps  # what the runner's chunk env executes
    return runner


def check_action_steps(setting: Setting, horizon: int) -> None:
    """FastDPError (one line) when a /taK setting executes more actions than a chunk has."""
    from fastdp.envs.chunk import check_action_steps as check

    if setting.action_steps is not None:
        check(setting.action_steps, horizon, f"setting {setting.name!r}: actions per chunk")


def _chunk_runner(policy, setting: Setting, device: str):
    from fastdp.policy import TorchChunkPolicy
    from fastdp.policy.config import PAPER_WARMUP_STD

    cfg = policy.config
    std = None if setting.forward else PAPER_WARMUP_STD
    if setting.warm and (setting.start, std) != (cfg.warmup_start, cfg.warmup_std):
        policy = policy.with_warm_start(setting.start, std).to(device)
    if not setting.warm:
        return TorchChunkPolicy(policy, device=device, warmup=False, num_steps=setting.steps)
    runner = TorchChunkPolicy(policy, device=device, warmup=True, warmup_steps=setting.steps)
    if setting.prior == "random":
        low, high = policy.normalizer.stats("action")
        return RandomPrior(runner, low, high)  # n_action_steps set on it shadows the runner's
    runner.warmup_prior = setting.prior  # the runner builds the prior; the network is unchanged
    return runner
