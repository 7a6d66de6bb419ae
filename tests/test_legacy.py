"""Checkpoints and exports made by earlier code (tests/data/legacy, made at commit 16dde09 by
tests/data/make_legacy.py) still load and give the same actions, and today's export of the same
checkpoint gives the actions the old export gave."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from fastdp.deploy import OnnxPolicy
from fastdp.export import export_policy
from fastdp.policy import FastDPPolicy

LEGACY = Path(__file__).parent / "data" / "legacy"
CASES = {"mamba": False, "mamba-prior-eps": False, "unet": False, "mamba-fused": True}


def _io(case: str) -> dict[str, np.ndarray]:
    with np.load(LEGACY / case / "io.npz") as data:
        return dict(data)


def _obs(io: dict) -> dict[str, np.ndarray]:
    return {k: io[k] for k in ("point_cloud", "agent_pos")}


@pytest.mark.parametrize("case", list(CASES))
def test_old_checkpoint_gives_the_same_actions(case):
    io = _io(case)
    policy = FastDPPolicy.from_pretrained(LEGACY / case / "checkpoint")
    obs = {k: torch.as_tensor(v) for k, v in _obs(io).items()}
    noise, prior = torch.as_tensor(io["noise"]), torch.as_tensor(io["prior"])
    cold = policy.predict_action(obs, noise=noise).numpy()
    warm = policy.predict_action(obs, warm_start=prior, noise=noise).numpy()
    # 1e-5, not 1e-6: the UNet's convolutions round differently with another torch thread count
    np.testing.assert_allclose(cold, io["torch_cold"], atol=1e-5, rtol=0)
    np.testing.assert_allclose(warm, io["torch_warm"], atol=1e-5, rtol=0)


@pytest.mark.parametrize("case", ["mamba", "mamba-fused"])
def test_old_export_loads_and_gives_the_same_actions(case, tmp_path):
    io = _io(case)
    policy = OnnxPolicy(LEGACY / case / "policy.onnx", cache_dir=tmp_path)
    np.testing.assert_allclose(policy(_obs(io), None, io["noise"]), io["onnx_cold"], atol=1e-6)
    np.testing.assert_allclose(
        policy(_obs(io), io["prior"], io["noise"]), io["onnx_warm"], atol=1e-6
    )


@pytest.mark.parametrize("case", list(CASES))
def test_todays_export_matches_the_old_export(case, tmp_path):
    io = _io(case)
    policy = FastDPPolicy.from_pretrained(LEGACY / case / "checkpoint")
    path = tmp_path / "policy.onnx"
    export_policy(policy, path, verify=False, fused_scan=CASES[case])
    onnx_policy = OnnxPolicy(path, cache_dir=tmp_path / "cache")
    cold = onnx_policy(_obs(io), None, io["noise"])
    warm = onnx_policy(_obs(io), io["prior"], io["noise"])
    np.testing.assert_allclose(cold, io["onnx_cold"], atol=1e-6, rtol=0)
    np.testing.assert_allclose(warm, io["onnx_warm"], atol=1e-6, rtol=0)
