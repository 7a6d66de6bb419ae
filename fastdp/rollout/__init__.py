"""Closed-loop rollouts: the batched episode runner and `evaluate` (success, Wilson CI, latency,
videos) for any chunk policy (PyTorch or ONNX).

May import fastdp.envs and fastdp.deploy (the warm-start prior rule).
"""
