"""Deployment runtime: exported policies on numpy + onnxruntime only (`OnnxPolicy`), the
warm-start prior rule (`prior`, also used by the eval runner), the fused-op library (`ops`) and
a robot camera's depth frame -> observation cloud (`camera.DepthToCloud`).

Imports no other fastdp subpackage (only the shared fastdp.errors and fastdp.geometry) and
never torch.
"""

from fastdp.deploy.prior import WARMUP_PRIORS, warm_start_prior

__all__ = [
    "WARMUP_PRIORS",
    "OnnxInputError",
    "OnnxPolicy",
    "read_metadata",
    "warm_graph_path",
    "warm_start_prior",
]
_ONNX_NAMES = ("OnnxInputError", "OnnxPolicy", "read_metadata", "warm_graph_path")


def __getattr__(name: str):
    # onnxruntime is imported when a runtime is asked for: the eval runner needs only the prior
    if name in _ONNX_NAMES:
        from fastdp.deploy import onnx_policy

        return getattr(onnx_policy, name)
    raise AttributeError(f"module 'fastdp.deploy' has no attribute {name!r}")
