"""The open-loop probe: per inference setting, how far the predicted chunk is from the true
future on held-out demonstrations, and how much it moves when the prior is replaced by a random
one. Cheap evidence beside the closed-loop numbers (no simulator).

Windows are steps t of held-out expert episodes with a whole prior inside the episode. Priors:
`history` is the demonstrated actions t-T_p..t-1 (what the runner would pass after executing
them); `plan` is the rest of a cold-10 chunk predicted at t-T_a, padded with its last action;
`random` is uniform in the action range. Errors are mean squared, in normalized action units
([-1, 1] per dimension), over the whole chunk (`mse`) and its executed first T_a steps
(`mse_executed`); `prior_mse` is the error of the prior itself, `prior_shift` the RMS change of
the output when the prior is replaced by a random one (0 for a cold start unless the network is
conditioned on the prior).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fastdp.bench.settings import Setting, chunk_policy, parse_setting, random_prior


def probe_run(
    run: Path, heldout: Path, settings: list[str], windows: int, seed: int, device: str = "cpu"
) -> list[dict]:
    """One `probe` cell per setting for the trained `run` on the held-out replay buffer."""
    from fastdp.data.dataset import PointCloudDataset
    from fastdp.policy import FastDPPolicy

    policy = FastDPPolicy.from_pretrained(run, device=device)
    cfg = policy.config
    data = PointCloudDataset(
        heldout, n_obs_steps=cfg.n_obs_steps, horizon=cfg.horizon, val_ratio=0.0,
        num_points=cfg.num_points, use_rgb=cfg.use_rgb,
    )  # fmt: skip
    valid = np.flatnonzero(data.sampler.prior_valid)
    if not len(valid):
        raise RuntimeError(f"{heldout} has no window with a whole prior (episodes too short)")
    idx = valid[np.linspace(0, len(valid) - 1, min(windows, len(valid))).round().astype(int)]
    batch, before = _numpy(data.get_batch(idx)), _numpy(data.get_batch(idx - cfg.n_action_steps))
    obs = {k: batch[f"obs.{k}"] for k in ("point_cloud", "agent_pos")}
    shape = batch["action"].shape  # (B, T_p, A)
    noise = np.random.default_rng(seed).standard_normal(shape).astype(np.float32)
    low, high = policy.normalizer.stats("action")

    def norm(x: np.ndarray) -> np.ndarray:
        return np.asarray(policy.normalizer.normalize("action", x))

    cold10 = chunk_policy(policy, parse_setting("cold-10"), device)
    before_obs = {k: before[f"obs.{k}"] for k in ("point_cloud", "agent_pos")}
    plan = _plan_prior(cold10(before_obs, None, noise), cfg.n_action_steps)
    priors = {"history": batch["prior_action"], "plan": plan}
    random = random_prior(noise, low, high)
    truth = norm(batch["action"])
    cells = []
    for name in settings:
        setting = parse_setting(name)
        runner = chunk_policy(policy, setting, device)
        prior = random if setting.prior == "random" else priors[setting.prior]
        out = norm(runner(obs, prior, noise))
        moved = norm(runner(obs, random, noise))
        cells.append(_cell(setting, out, moved, truth, norm(prior), cfg.n_action_steps))
    return cells


def _cell(setting: Setting, out, moved, truth, prior, n_action_steps: int) -> dict:
    return {
        "setting": setting.name,
        "protocol": "probe",
        "episodes": int(len(out)),  # windows
        "successes": None,
        "ci95": None,
        "latency_p50_ms": None,
        "mse": float(np.mean((out - truth) ** 2)),
        "mse_executed": float(np.mean((out - truth)[:, :n_action_steps] ** 2)),
        "prior_mse": float(np.mean((prior - truth) ** 2)),
        "prior_shift": float(np.sqrt(np.mean((out - moved) ** 2))),
        "warm": setting.warm,
        "steps": setting.steps,
        "prior": setting.prior,
        "start": setting.start,
    }


def _plan_prior(chunk: np.ndarray, executed: int) -> np.ndarray:
    """What is left of each chunk after `executed` actions, its last action repeated to T_p
    (the `plan` rule of fastdp.deploy.prior, batched)."""
    rest = chunk[:, executed:]
    pad = np.repeat(rest[:, -1:], chunk.shape[1] - rest.shape[1], axis=1)
    return np.concatenate([rest, pad], axis=1)


def _numpy(batch: dict) -> dict:
    out = {}
    for key, value in batch.items():
        if isinstance(value, dict):
            out.update({f"{key}.{k}": v.numpy() for k, v in value.items()})
        else:
            out[key] = value.numpy()
    return out
