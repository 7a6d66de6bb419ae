"""Training: the loop (`train`), its config, EMA, the run directory and progress display.

May import fastdp.data, fastdp.policy, fastdp.rollout (evaluation during training) and fastdp.envs.
"""
