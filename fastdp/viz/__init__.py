"""Rerun recordings of what a policy sees and does: datasets (`dataset`), closed-loop rollouts
(`rollout`), and the recording sinks and drawing helpers they share (`recording`).

May import fastdp.data and fastdp.rollout. Rerun (the `viz` extra) is imported only when a
recording is made, so importing this package costs nothing.
"""
