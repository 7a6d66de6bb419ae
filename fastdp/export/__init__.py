"""ONNX export of a policy: one traced forward from observation history to the action chunk.

forms.py: the policy's network with the pieces swapped that ONNX Runtime wants in another form;
nodes.py: the custom-op nodes of --fused-scan, which the fused forms apply; chunk.py:
`ChunkGraph`, the traced forward over the policy's own methods; graph.py: `export_policy` /
`export_run` (trace, check, optimize, verify).
May import fastdp.data, fastdp.policy and fastdp.deploy (metadata format, custom-op domain).
"""

from fastdp.export.graph import (
    ExportedGraph,
    ExportResult,
    example_inputs,
    export_policy,
    export_run,
)

__all__ = ["ExportResult", "ExportedGraph", "example_inputs", "export_policy", "export_run"]
