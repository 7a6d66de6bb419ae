"""ONNX export: trace `ChunkGraph` to the cold (and warm) graph, check, optimize, verify.

`export_policy(policy, out)` writes `out` and, with warm-up, its `.warm.onnx` sibling, with the
metadata `fastdp.deploy.OnnxPolicy` reads; `export_run` does it for a run or checkpoint dir.
"""

from __future__ import annotations

import os
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

import fastdp
from fastdp.errors import FastDPError
from fastdp.export.chunk import ChunkGraph

MIN_OPSET = 17  # LayerNormalization
INPUTS_COLD = ("point_cloud", "agent_pos", "noise")
INPUTS_WARM = (*INPUTS_COLD, "prior")
OUTPUT = "actions"


@dataclass
class ExportedGraph:
    kind: str  # "cold" | "warm"
    path: Path
    steps: int
    timesteps: list[int]
    nodes: int  # nodes in the ONNX file
    optimized_nodes: int = 0  # nodes after onnxruntime's ORT_ENABLE_ALL optimization
    max_abs_diff: float | None = None  # |ONNX - PyTorch| on random inputs, when verified


@dataclass
class ExportResult:
    graphs: list[ExportedGraph]
    metadata: dict[str, str] = field(default_factory=dict)


def export_run(run, out, **kwargs) -> ExportResult:
    """Load a run or checkpoint (EMA weights) and `export_policy` it; task taken from its config
    (the CLI passes `cloud=` from the task's env settings, which this room may not import)."""
    from fastdp.policy import FastDPPolicy, read_run_config

    config = read_run_config(run)
    policy = FastDPPolicy.from_pretrained(run, device="cpu")
    kwargs.setdefault("task", config.get("task"))
    return export_policy(policy, out, **kwargs)


def export_policy(
    policy,
    out,
    *,
    num_steps: int | None = None,
    warmup: bool | None = None,
    warmup_steps: int | None = None,
    opset: int = MIN_OPSET,
    task: str | None = None,
    verify: bool = True,
    fused_scan: bool = False,
    cloud: dict | None = None,
) -> ExportResult:
    """Write `out` (cold graph) and, with warm-up, `out`'s `.warm.onnx` sibling; check and verify.

    num_steps / warmup_steps: DDIM steps of cold / warm chunks (default: the policy config's);
    warmup: export the warm graph (default: config.warmup); verify: compare with predict_action;
    fused_scan: one `ai.fastdp::MambaInner` custom-op node per Mamba block and the PointNorm ops
    in the encoder (fastdp.deploy builds their library with the system C compiler on load), and
    the same graphs in stock ops beside them (`x.stock.onnx`, the no-compiler fallback);
    cloud: how the training cloud was made (`fastdp.envs.make.cloud_settings`: `crop_low`,
    `crop_high` xyz, `sampler`, `camera`, `convention`, `render_size`), written as the
    `cloud_*` metadata that `fastdp.deploy.camera.DepthToCloud.from_metadata` reads.
    """
    import onnx

    from fastdp.deploy.onnx_policy import warm_graph_path
    from fastdp.deploy.ops import stock_graph_path

    out = Path(out)
    if out.suffix != ".onnx":
        raise FastDPError(f"the output must be a .onnx file, got {out}")
    max_opset = torch.onnx._constants.ONNX_MAX_OPSET
    if not MIN_OPSET <= opset <= max_opset:
        raise FastDPError(f"--opset must be in {MIN_OPSET}..{max_opset}, got {opset}")
    cfg, scheduler = policy.config, policy.scheduler
    if fused_scan and cfg.backbone != "mamba":
        raise FastDPError(f"--fused-scan is for the mamba backbone; this policy is {cfg.backbone}")
    policy = policy.to("cpu").eval()
    cold_steps = scheduler.inference_timesteps(
        cfg.num_inference_steps if num_steps is None else num_steps
    )
    warmup = cfg.warmup if warmup is None else warmup
    start = policy.warmup_start_timestep
    warm_steps = scheduler.warm_timesteps(
        start, cfg.warmup_steps if warmup_steps is None else warmup_steps
    )
    metadata = _metadata(policy, task, cold_steps, warmup, warm_steps, opset, fused_scan)
    metadata.update(_cloud_metadata(cloud or {}))
    out.parent.mkdir(parents=True, exist_ok=True)
    plans = [("cold", out, cold_steps)]
    if warmup:
        plans.append(("warm", warm_graph_path(out), warm_steps))
    else:  # a stale warm graph (and its stock twin) of an earlier export would be loaded
        for stale in (warm_graph_path(out), stock_graph_path(warm_graph_path(out))):
            stale.unlink(missing_ok=True)
    graphs = []
    for kind, path, timesteps in plans:
        graph = ChunkGraph(policy, timesteps, warm=kind == "warm", fused_scan=fused_scan).eval()
        _export_graph(graph, path, kind, opset, {**metadata, "graph": kind}, fused_scan)
        model = onnx.load(str(path))
        onnx.checker.check_model(model, full_check=True)
        graphs.append(ExportedGraph(kind, path, len(timesteps), timesteps, len(model.graph.node)))
        _write_stock_twin(policy, path, kind, timesteps, opset, metadata, fused_scan)
    _inspect(policy, graphs, out, verify)
    return ExportResult(graphs, metadata)


def _write_stock_twin(policy, path, kind, timesteps, opset, metadata, fused_scan) -> None:
    """Beside a fused graph, the same graph in stock ops (`x.stock.onnx`): what OnnxPolicy runs
    where the custom-op library cannot be built (no C compiler). Removes a stale one otherwise."""
    import onnx

    from fastdp.deploy.ops import stock_graph_path

    stock = stock_graph_path(path)
    if not fused_scan:
        stock.unlink(missing_ok=True)
        return
    graph = ChunkGraph(policy, timesteps, warm=kind == "warm", fused_scan=False).eval()
    twin = {**metadata, "graph": kind, "fused_scan": "false", "stock_twin_of": path.name}
    _export_graph(graph, stock, kind, opset, twin, False)
    onnx.checker.check_model(onnx.load(str(stock)), full_check=True)


def _cloud_metadata(cloud: dict) -> dict[str, str]:
    """`cloud_<key>` strings: vectors (the crop box) comma-joined, the rest (sampler, camera,
    convention, render size) as they are."""
    metadata = {}
    for key, value in cloud.items():
        if not isinstance(value, str) and np.ndim(value) == 1:
            value = ",".join(map(str, np.asarray(value, dtype=np.float64).tolist()))
        metadata[f"cloud_{key}"] = str(value)
    return metadata


def _metadata(policy, task, cold_steps, warmup, warm_steps, opset, fused_scan) -> dict[str, str]:
    """The metadata_props of both graphs (all strings), read back by fastdp.deploy."""
    from fastdp.deploy.onnx_policy import METADATA_FORMAT

    cfg, start = policy.config, policy.warmup_start_timestep
    point_channels = len(policy.normalizer.scale_offset("point_cloud")[0])
    metadata = {
        "format": METADATA_FORMAT,
        "fastdp_version": fastdp.__version__,
        "task": task or "",
        "backbone": cfg.backbone,
        "n_obs_steps": cfg.n_obs_steps,
        "horizon": cfg.horizon,
        "n_action_steps": cfg.n_action_steps,
        "action_dim": cfg.action_dim,
        "agent_pos_dim": cfg.agent_pos_dim,
        "num_points": cfg.num_points,
        "point_dim": point_channels,
        "steps": len(cold_steps),
        "timesteps": ",".join(map(str, cold_steps)),
        "warmup": "true" if warmup else "false",
        "warmup_steps": len(warm_steps),
        "warmup_timesteps": ",".join(map(str, warm_steps)),
        "warmup_std": policy.warmup_noise_std,  # the resolved noise around the prior
        "warmup_noise": "forward" if cfg.warmup_std is None else "fixed",
        "warmup_prior": cfg.warmup_prior,
        "warmup_start": cfg.warmup_start,
        "warmup_start_timestep": start,
        "condition_on_prior": "true" if cfg.condition_on_prior else "false",
        "prediction_type": cfg.prediction_type,
        "opset": opset,
        "fused_scan": "true" if fused_scan else "false",
        "stock_fallback": "true" if fused_scan else "false",  # x.stock.onnx beside a fused x.onnx
    }
    return {key: str(value) for key, value in metadata.items()}


def example_inputs(policy, batch: int = 1, seed: int = 0, warm: bool = True):
    """Random inputs in environment units inside the normalizer's range: dict of float32 tensors."""
    cfg, norm = policy.config, policy.normalizer
    gen = torch.Generator().manual_seed(seed)
    point_channels = len(norm.scale_offset("point_cloud")[0])

    def within(key: str, shape: tuple[int, ...]) -> torch.Tensor:
        lo, hi = (torch.as_tensor(v) for v in norm.stats(key))
        return lo + (hi - lo) * torch.rand(*shape, lo.shape[0], generator=gen)

    T_o, T_p = cfg.n_obs_steps, cfg.horizon
    inputs = {
        "point_cloud": within("point_cloud", (batch, T_o, cfg.num_points)),
        "agent_pos": within("agent_pos", (batch, T_o)),
        "noise": torch.randn(batch, T_p, cfg.action_dim, generator=gen),
    }
    assert inputs["point_cloud"].shape[-1] == point_channels
    if warm:
        inputs["prior"] = within("action", (batch, T_p))
    return inputs


def _export_graph(
    graph: ChunkGraph, path: Path, kind: str, opset: int, metadata: dict, fused_scan: bool
) -> None:
    """Trace `graph` to `path` (atomically) with a dynamic batch axis and the metadata props."""
    import onnx

    from fastdp.deploy.ops import DOMAIN

    names = INPUTS_WARM if kind == "warm" else INPUTS_COLD
    args = tuple(example_inputs(graph.policy, batch=2, warm=kind == "warm").values())
    dynamic = {name: {0: "batch"} for name in (*names, OUTPUT)}
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # tracer warnings about Python floats are expected
            torch.onnx.export(
                graph, args, str(tmp), dynamo=False, opset_version=opset,
                input_names=list(names), output_names=[OUTPUT], dynamic_axes=dynamic,
                do_constant_folding=True, custom_opsets={DOMAIN: 1} if fused_scan else None,
            )  # fmt: skip
        model = onnx.load(str(tmp))
        model.producer_name, model.producer_version = "fastdp", fastdp.__version__
        model.doc_string = f"fastdp {metadata['backbone']} policy, {kind} start"
        onnx.helper.set_model_props(model, metadata)
        onnx.save(model, str(tmp))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _inspect(policy, graphs: list[ExportedGraph], out: Path, verify: bool) -> None:
    """Count the nodes onnxruntime runs (ORT_ENABLE_ALL) and, with verify, set each graph's
    max |ONNX - PyTorch| over a random batch of 3."""
    import onnx

    from fastdp.deploy import OnnxPolicy

    with tempfile.TemporaryDirectory() as cache:
        onnx_policy = OnnxPolicy(out, cache_dir=cache)  # the cache holds the optimized graphs
        for graph in graphs:
            graph.optimized_nodes = len(
                onnx.load(onnx_policy.optimized_paths[graph.kind]).graph.node
            )
            if verify:
                graph.max_abs_diff = _max_abs_diff(policy, onnx_policy, graph)


def _max_abs_diff(policy, onnx_policy, graph: ExportedGraph) -> float:
    warm = graph.kind == "warm"
    inputs = example_inputs(policy, batch=3, seed=1, warm=warm)
    obs = {k: inputs[k] for k in ("point_cloud", "agent_pos")}
    reference = policy.predict_action(
        obs,
        warm_start=inputs.get("prior"),
        noise=inputs["noise"],
        num_steps=None if warm else graph.steps,
        warmup_steps=graph.steps if warm else None,
    ).numpy()
    actions = onnx_policy(
        {k: v.numpy() for k, v in obs.items()},
        inputs["prior"].numpy() if warm else None,
        inputs["noise"].numpy(),
    )
    return float(np.abs(actions - reference).max())
