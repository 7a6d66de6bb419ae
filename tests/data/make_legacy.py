"""Write tests/data/legacy/: tiny checkpoints, their ONNX exports and the actions they gave.

Run once with the code of commit 16dde09 (before the package was reshaped, issue 10):
    .venv/bin/python tests/data/make_legacy.py
tests/test_legacy.py then checks that today's code loads those checkpoints and files and gives
the same actions (PyTorch and ONNX Runtime), and that a fresh export matches the old one.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from test_export import make_policy  # noqa: E402

from fastdp.deploy import OnnxPolicy  # noqa: E402
from fastdp.export.graph import example_inputs, export_policy  # noqa: E402

OUT = HERE / "legacy"
CASES = {  # name -> (variant of tests/test_export.py, fused_scan)
    "mamba": ("mamba", False),
    "mamba-prior-eps": ("mamba-prior-eps", False),
    "unet": ("unet", False),
    "mamba-fused": ("mamba-fused", True),
}


def main() -> None:
    shutil.rmtree(OUT, ignore_errors=True)
    OUT.mkdir(parents=True)
    for name, (variant, fused) in CASES.items():
        case = OUT / name
        policy = make_policy(variant)
        policy.save_pretrained(case / "checkpoint")
        export_policy(policy, case / "policy.onnx", verify=False, fused_scan=fused)
        inputs = {k: v.numpy() for k, v in example_inputs(policy, batch=3, seed=7).items()}
        obs = {k: torch.as_tensor(inputs[k]) for k in ("point_cloud", "agent_pos")}
        noise, prior = torch.as_tensor(inputs["noise"]), torch.as_tensor(inputs["prior"])
        torch_cold = policy.predict_action(obs, noise=noise).numpy()
        torch_warm = policy.predict_action(obs, warm_start=prior, noise=noise).numpy()
        onnx_policy = OnnxPolicy(case / "policy.onnx", cache_dir=case / "ort-cache")
        obs_np = {k: inputs[k] for k in ("point_cloud", "agent_pos")}
        onnx_cold = onnx_policy(obs_np, None, inputs["noise"])
        onnx_warm = onnx_policy(obs_np, inputs["prior"], inputs["noise"])
        shutil.rmtree(case / "ort-cache")
        np.savez(
            case / "io.npz", **inputs, torch_cold=torch_cold, torch_warm=torch_warm,
            onnx_cold=onnx_cold, onnx_warm=onnx_warm,
        )  # fmt: skip
        print(
            name,
            json.dumps(
                {
                    "cold": float(np.abs(torch_cold - onnx_cold).max()),
                    "warm": float(np.abs(torch_warm - onnx_warm).max()),
                }
            ),
        )


if __name__ == "__main__":
    main()
