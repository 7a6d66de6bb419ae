"""The FastDP policy: DP3 encoder, FiLM + Mamba denoiser (or DP3's U-Net), DDIM with warm-up.

config, encoder, scan (the selective scan), mamba, unet, scheduler (DDIM), policy (FastDPPolicy,
TorchChunkPolicy), checkpoint (the files; policy.py builds from them), cost (parameters, MACs).
May import fastdp.data and fastdp.deploy (the warm-start prior names; numpy only).
"""

from fastdp.policy.checkpoint import read_run_config, resolve_checkpoint
from fastdp.policy.config import PolicyConfig
from fastdp.policy.policy import FastDPPolicy, TorchChunkPolicy

__all__ = [
    "FastDPPolicy",
    "PolicyConfig",
    "TorchChunkPolicy",
    "read_run_config",
    "resolve_checkpoint",
]
