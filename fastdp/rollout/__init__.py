"""Closed-loop rollouts of any chunk policy (PyTorch or ONNX): the batched episode runner
(`runner`), `evaluate` (`evaluate`), episode videos (`video`) and statistics: the Wilson interval
of the success rate and policy-call latency (`stats`).

May import fastdp.envs and fastdp.deploy (the warm-start prior rule).
"""
