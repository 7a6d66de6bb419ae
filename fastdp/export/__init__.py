"""ONNX export of a policy: one traced forward from observation history to the action chunk.

May import fastdp.policy and fastdp.deploy (metadata format, custom-op domain).
"""
