"""Deployment latency per action chunk, batch 1: eager PyTorch, torch.compile, ONNX Runtime.

ONNX Runtime runs two exports of each FastDP case: stock ONNX ops, and `--fused-scan` (one
fastdp custom op per FiLM-Mamba layer, docs/deployment.md). Eager PyTorch and the ONNX Runtime
graphs are timed in alternating rounds, so that the ratios in a row compare the same machine
state.

For FastDP warm (5 steps), FastDP cold (10) and the U-Net (10; the small preset unless --unet full)
with Meta-World shapes (512 points, agent_pos 9, action 4, T_o 2, T_p 8). Also: MACs per chunk,
this machine's measured matmul rate (a batch-1-shaped and a large one) and the latency floor they
imply, and the node count of each ONNX graph. Weights are random: latency does not depend on them.
Then the full deploy step a robot runs, on a real 128x128 Meta-World depth frame: depth -> cloud
(`DepthToCloud`, the export's crop box, FPS to 512 points) -> `OnnxPolicy.act` (the fused export;
a new chunk every `n_action_steps` steps, warm-started), and the issue-15 check: the fused warm
chunk within 1.5x of the floor.

    python benchmarks/deploy.py                       # 1 thread
    python benchmarks/deploy.py --threads 2 --out docs/deploy_latency.md
    python benchmarks/deploy.py --no-compile --only "FastDP warm" --torch-calls 20 --ort-calls 100
    python benchmarks/deploy.py --against old/p.warm.onnx old/libfastdp_ops.so   # A/B only

`--against OLD LIBRARY` times another fused warm graph of the same shapes (an export made by
older code, with the op library it was built with) against today's, in one process, alternating
rounds, straight onnxruntime sessions: the comparison that stays fair on a busy machine.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from fastdp.data.normalizer import LimitsNormalizer
from fastdp.deploy import OnnxPolicy
from fastdp.export import example_inputs, export_policy
from fastdp.policy import FastDPPolicy, PolicyConfig
from fastdp.policy.cost import macs_per_chunk
from fastdp.policy.unet import UNET_DOWN_DIMS, UNET_SMALL_DOWN_DIMS


@dataclass
class Case:
    name: str
    config: PolicyConfig
    warm: bool


def make_policy(config: PolicyConfig) -> FastDPPolicy:
    rng = np.random.default_rng(0)
    data = {
        "point_cloud": rng.normal(size=(1000, 3)).astype(np.float32),
        "agent_pos": rng.normal(size=(1000, config.agent_pos_dim)).astype(np.float32),
        "action": rng.uniform(-1, 1, (1000, config.action_dim)).astype(np.float32),
    }
    torch.manual_seed(0)
    return FastDPPolicy(config, LimitsNormalizer.fit(data)).eval()


def percentiles(seconds: list[float]) -> dict[str, float]:
    ms = np.asarray(seconds) * 1e3
    return {"p50": float(np.percentile(ms, 50)), "p95": float(np.percentile(ms, 95)), "n": len(ms)}


def time_interleaved(fns: dict, calls: dict[str, int], rounds: int = 10) -> dict[str, dict]:
    """p50/p95 of each callable, timed in `rounds` alternating rounds (calls[name] / rounds calls
    of each per round), so that a slow spell on a shared machine hits every case alike."""
    seconds: dict[str, list[float]] = {name: [] for name in fns}
    for fn in fns.values():
        for _ in range(3):
            fn()
    for _ in range(rounds):
        for name, fn in fns.items():
            for _ in range(max(1, calls[name] // rounds)):
                start = time.perf_counter()
                fn()
                seconds[name].append(time.perf_counter() - start)
    return {name: {**percentiles(s), "min": min(s) * 1e3} for name, s in seconds.items()}


def time_calls(fn, calls: int, warmup: int = 5) -> dict[str, float]:
    for _ in range(warmup):
        fn()
    seconds = []
    for _ in range(calls):
        start = time.perf_counter()
        fn()
        seconds.append(time.perf_counter() - start)
    return percentiles(seconds)


def matmul_rate(m: int, k: int, n: int, seconds: float = 1.0) -> float:
    """Best GFLOP/s of torch's float32 (m, k) @ (k, n) over ~`seconds` of repeats."""
    a, b = torch.randn(m, k), torch.randn(k, n)
    flops, best = 2 * m * k * n, float("inf")
    for _ in range(3):
        a @ b
    deadline = time.perf_counter() + seconds
    while time.perf_counter() < deadline:
        start = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - start)
    return flops / best / 1e9


def measure_rates(rates: dict[str, float] | None = None) -> dict[str, float]:
    """The matmul rates (GFLOP/s), the best of this measurement and `rates`: the machine's speed,
    which a 1 s measurement misses when another job holds the core for all of it."""
    now = {"large": matmul_rate(1024, 1024, 1024), "batch1": matmul_rate(8, 128, 512)}
    return {k: max(v, (rates or {}).get(k, 0.0)) for k, v in now.items()}


def apply_floor(row: dict, rates: dict[str, float]) -> None:
    """The floor (2 MACs / rate) of a case and each ONNX Runtime graph's ratios to it; the large
    rate is the best of `rates` and the one measured in the case's rounds."""
    rates = {**rates, "large": max(rates["large"], row.get("rate_large_in_rounds", 0.0))}
    row["rates_gflops"] = rates
    for rate_name, rate in rates.items():
        row[f"floor_ms_{rate_name}"] = 2 * row["macs_M"] * 1e6 / (rate * 1e9) * 1e3
    for key in ("ort", "ort_fused"):
        if row.get(key) is not None:
            row[f"{key}_vs_floor"] = row[key]["p50"] / row["floor_ms_large"]
            # the fastest chunk against the floor (itself a best time): steadier than the p50 on
            # a VM whose other jobs take the core for part of the run
            row[f"{key}_min_vs_floor"] = row[key]["min"] / row["floor_ms_large"]


def run_case(case: Case, args, workdir: Path) -> dict:
    policy = make_policy(case.config)
    inputs = example_inputs(policy, batch=1, seed=0, warm=True)
    obs_t = {k: inputs[k] for k in ("point_cloud", "agent_pos")}
    prior_t = inputs["prior"] if case.warm else None
    row: dict = {"case": case.name, "params_M": sum(p.numel() for p in policy.parameters()) / 1e6}
    row["macs_M"] = macs_per_chunk(policy, warm=case.warm)["total"] / 1e6

    def eager():
        return policy.predict_action(obs_t, warm_start=prior_t, noise=inputs["noise"])

    row["compile"] = None
    if not args.no_compile:
        # predict_action runs under torch.inference_mode, which dynamo's guards reject here;
        # compile the undecorated function under no_grad instead (same computation)
        undecorated = policy.predict_action.__wrapped__

        def no_grad_call():
            with torch.no_grad():
                return undecorated(policy, obs_t, warm_start=prior_t, noise=inputs["noise"])

        try:
            compiled = torch.compile(no_grad_call)
            start = time.perf_counter()
            compiled()
            row["compile_s"] = time.perf_counter() - start
            row["compile"] = time_calls(compiled, args.torch_calls)
        except Exception as exc:  # noqa: BLE001 - no compiler toolchain etc.: report, go on
            row["compile_error"] = f"{type(exc).__name__}: {str(exc).splitlines()[0][:120]}"

    obs = {k: v.numpy() for k, v in obs_t.items()}
    prior = inputs["prior"].numpy() if case.warm else None
    noise = inputs["noise"].numpy()
    fns, calls = {"eager": eager}, {"eager": args.torch_calls}
    variants = [("ort", False)] + ([("ort_fused", True)] if case.config.backbone == "mamba" else [])
    for key, fused in variants:
        path = workdir / f"{case.name.replace(' ', '_')}{'_fused' if fused else ''}.onnx"
        start = time.perf_counter()
        result = export_policy(policy, path, warmup=case.warm, verify=False, fused_scan=fused)
        row[f"{key}_export_s"] = time.perf_counter() - start
        graph = result.graphs[-1]
        row[f"{key}_nodes"], row[f"{key}_ort_nodes"] = graph.nodes, graph.optimized_nodes
        runtime = OnnxPolicy(path, threads=args.threads, cache_dir=workdir / "cache")
        fns[key], calls[key] = (lambda r=runtime: r(obs, prior, noise)), args.ort_calls
    # the floor's 1024^3 matmul in the same alternating rounds: a busy spell that slows the
    # chunks also slows some of its calls, and its fastest call is the machine's rate
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    fns["matmul_large"], calls["matmul_large"] = (lambda: a @ b), 50
    load_before = load_average()
    row.update(time_interleaved(fns, calls))
    row["load_average"] = f"{load_before} -> {load_average()[13:]}"
    row["rate_large_in_rounds"] = 2 * 1024**3 / (row.pop("matmul_large")["min"] / 1e3) / 1e9
    row.setdefault("ort_fused", None)
    for key in ("ort", "ort_fused"):
        if row[key] is not None:
            row[f"{key}_vs_eager"] = row[key]["p50"] / row["eager"]["p50"]
    return row


def load_average() -> str:
    return "load average " + " ".join(f"{v:.2f}" for v in os.getloadavg())


def compare_graphs(
    graphs: dict[str, tuple[Path, Path]],
    feeds: dict,
    threads: int,
    rounds: int = 40,
    calls: int = 15,
) -> dict[str, dict]:
    """p50 / p25 / min ms of each (graph, op library) pair, `calls` runs each per round in
    alternating rounds (onnxruntime sessions as OnnxPolicy makes them, without the cache)."""
    import onnxruntime as ort

    runs = {}
    for name, (graph, library) in graphs.items():
        options = ort.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if threads == 1:
            options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        options.register_custom_ops_library(str(library))
        session = ort.InferenceSession(str(graph), options, providers=["CPUExecutionProvider"])
        runs[name] = lambda s=session: s.run(None, feeds)
    seconds: dict[str, list[float]] = {name: [] for name in runs}
    for run in runs.values():
        for _ in range(5):
            run()
    for _ in range(rounds):
        for name, run in runs.items():
            for _ in range(calls):
                start = time.perf_counter()
                run()
                seconds[name].append(time.perf_counter() - start)
    stats = {}
    for name, values in seconds.items():
        ms = np.asarray(values) * 1e3
        stats[name] = {q: float(np.percentile(ms, v)) for q, v in (("p50", 50), ("p25", 25))}
        stats[name]["min"] = float(ms.min())
    return stats


def against(args, workdir: Path) -> str:
    """Today's fused warm graph (FastDP warm, Meta-World shapes) against args.against's."""
    from fastdp.deploy.ops import library_path

    old_graph, old_library = (Path(p) for p in args.against)
    policy = make_policy(PolicyConfig(warmup_steps=5))
    path = workdir / "today.onnx"
    export_policy(policy, path, warmup=True, verify=False, fused_scan=True)
    inputs = example_inputs(policy, batch=1, seed=0, warm=True)
    feeds = {k: inputs[k].numpy() for k in ("point_cloud", "agent_pos", "noise", "prior")}
    graphs = {
        "old": (old_graph, old_library),
        "today": (workdir / "today.warm.onnx", library_path()),
    }
    before = load_average()
    stats = compare_graphs(graphs, feeds, args.threads)
    lines = [
        f"fused warm chunk, today vs {old_graph} ({before} -> {load_average()[13:]}), "
        "40 alternating rounds of 15 calls, ms:",
        "| graph | p50 | p25 | min |",
        "|---|---|---|---|",
    ]
    for name, row in stats.items():
        lines.append(f"| {name} | {row['p50']:.2f} | {row['p25']:.2f} | {row['min']:.2f} |")
    ratio = {q: stats["today"][q] / stats["old"][q] for q in ("p50", "p25", "min")}
    lines.append(
        f"\ntoday / old: p50 {ratio['p50']:.3f}, p25 {ratio['p25']:.3f}, min {ratio['min']:.3f}"
    )
    return "\n".join(lines) + "\n"


def deploy_step(args, workdir: Path) -> dict:
    """p50/p95 of one robot step (depth -> cloud -> action) and of its parts, on a real frame."""
    from fastdp.deploy.camera import DepthToCloud
    from fastdp.envs import make_env
    from fastdp.envs.make import cloud_settings
    from fastdp.geometry import Intrinsics

    task = "metaworld/assembly"
    env = make_env(task, num_points=512)
    obs, _ = env.reset(seed=0)
    cam, model, data = env.get_wrapper_attr("camera_id"), env.unwrapped.model, env.unwrapped.data
    depth = env.get_wrapper_attr("render_depth")()  # (128, 128) float32 metres
    pose = (data.cam_xpos[cam].copy(), data.cam_xmat[cam].reshape(3, 3).copy())
    agent_pos = obs["agent_pos"]
    intrinsics = Intrinsics.from_fovy(model.cam_fovy[cam], *depth.shape[::-1])
    far = 0.99 * model.vis.map.zfar * model.stat.extent
    env.close()

    policy = make_policy(PolicyConfig(warmup_steps=5))
    path = workdir / "deploy_step.onnx"
    export_policy(
        policy, path, verify=False, fused_scan=True, cloud=cloud_settings(task), task=task
    )
    runtime = OnnxPolicy(path, threads=args.threads, cache_dir=workdir / "cache")
    to_cloud = DepthToCloud.from_metadata(
        runtime.metadata, intrinsics, convention="opengl", max_depth=far
    )
    cloud_s, replan_s, queued_s = [], [], []
    for step in range(5 + args.step_calls):
        if step % 200 == 0:  # a new episode every 200 steps, as Meta-World's
            runtime.reset(seed=step)
        start = time.perf_counter()
        cloud = to_cloud(depth, pose)
        middle = time.perf_counter()
        replans = runtime.n_replans
        runtime.act({"point_cloud": cloud, "agent_pos": agent_pos})
        end = time.perf_counter()
        if step >= 5:  # the first steps warm the caches up
            cloud_s.append(middle - start)
            (replan_s if runtime.n_replans > replans else queued_s).append(end - middle)
    cloud, replan, queued = (percentiles(s) for s in (cloud_s, replan_s, queued_s))  # ms
    return {
        "points_in_view": int((depth.reshape(-1) < far).sum()),
        "cloud": cloud,
        "act_replan": replan,
        "act_queued": queued,
        "step_replan_p50": cloud["p50"] + replan["p50"],
        "step_queued_p50": cloud["p50"] + queued["p50"],
        "n_action_steps": runtime.n_action_steps,
    }


def render_step(step: dict, rows: list[dict]) -> str:
    """The deploy-step lines and the 1.5x-of-the-floor check, as markdown."""
    lines = [
        "| deploy step (fused export, 1 frame 128x128) | p50 ms | p95 ms |",
        "|---|---|---|",
        f"| depth -> cloud (DepthToCloud, {step['points_in_view']} px in view -> 512 FPS) "
        f"| {step['cloud']['p50']:.2f} | {step['cloud']['p95']:.2f} |",
        f"| act, replanning step (warm chunk) | {step['act_replan']['p50']:.2f} "
        f"| {step['act_replan']['p95']:.2f} |",
        f"| act, queued step | {step['act_queued']['p50']:.3f} | {step['act_queued']['p95']:.3f} |",
        f"| full step depth -> action, replanning (p50 sum) | {step['step_replan_p50']:.2f} | |",
        f"| full step, queued (p50 sum) | {step['step_queued_p50']:.2f} | |",
    ]
    warm = next((r for r in rows if "warm" in r["case"] and r["ort_fused"] is not None), None)
    if warm is not None:
        ratio = warm["ort_fused_vs_floor"]
        verdict = "met" if ratio <= 1.5 else "not met"
        lines.append(
            f"\nissue 15 target, fused warm chunk within 1.5x of the floor: {ratio:.2f}x "
            f"({warm['ort_fused']['p50']:.2f} ms vs {warm['floor_ms_large']:.2f} ms): {verdict}; "
            f"stock {warm['ort_vs_floor']:.2f}x; fastest chunks: fused "
            f"{warm['ort_fused_min_vs_floor']:.2f}x ({warm['ort_fused']['min']:.2f} ms), stock "
            f"{warm['ort_min_vs_floor']:.2f}x; fused / stock p50 "
            f"{warm['ort_fused']['p50'] / warm['ort']['p50']:.3f}; {warm['load_average']}"
        )
    return "\n".join(lines) + "\n"


def render(rows: list[dict], rates: dict[str, float], args) -> tuple[Table, str]:
    columns = [
        "case", "params", "MACs/chunk", "floor (large / b1 mm)", "eager p50 / p95",
        "compile p50 / p95", "ORT p50 / p95", "ORT / eager", "ORT / floor", "ONNX nodes (ORT)",
        "ORT fused-scan p50 / p95", "fused / eager", "fused / floor", "fused nodes (ORT)",
    ]  # fmt: skip
    table = Table(title=f"latency per chunk, batch 1, {args.threads} thread(s), ms")
    for column in columns:
        table.add_column(column, justify="right" if column != "case" else "left")
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:

        def pair(stats):
            return "-" if stats is None else f"{stats['p50']:.2f} / {stats['p95']:.2f}"

        compile_cell = pair(row["compile"])
        if row["compile"] is not None:
            compile_cell += f" (compile {row['compile_s']:.0f} s)"
        elif "compile_error" in row:
            compile_cell = "failed"
        cells = [
            row["case"],
            f"{row['params_M']:.2f}M",
            f"{row['macs_M']:.1f}M",
            f"{row['floor_ms_large']:.2f} / {row['floor_ms_batch1']:.2f}",
            pair(row["eager"]),
            compile_cell,
        ]
        for key in ("ort", "ort_fused"):
            if row[key] is None:
                cells += ["-"] * 4
                continue
            cells += [
                pair(row[key]),
                f"{row[f'{key}_vs_eager']:.2f}x",
                f"{row[f'{key}_vs_floor']:.1f}x",
                f"{row[f'{key}_nodes']} ({row[f'{key}_ort_nodes']})",
            ]
        table.add_row(*cells)
        lines.append("| " + " | ".join(cells) + " |")
    note = (
        f"matmul rate, {args.threads} thread(s): large 1024^3 "
        f"{max(r['rates_gflops']['large'] for r in rows):.0f} GFLOP/s, "
        f"batch-1-shaped (8x128 @ 128x512) {rates['batch1']:.0f} GFLOP/s; floor = 2 MACs / "
        "rate (the best of 1 s before and after each case and 50 calls in its rounds)."
    )
    return table, "\n".join(lines) + f"\n\n{note}\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="torch and ORT intra-op threads")
    unet_help = f"small {UNET_SMALL_DOWN_DIMS} or full {UNET_DOWN_DIMS} down_dims"
    parser.add_argument("--unet", choices=("small", "full"), default="small", help=unet_help)
    parser.add_argument("--torch-calls", type=int, default=30, help="timed calls, PyTorch")
    parser.add_argument("--ort-calls", type=int, default=200, help="timed calls, ONNX Runtime")
    parser.add_argument("--no-compile", action="store_true", help="skip torch.compile")
    parser.add_argument("--only", nargs="*", help="case names to run (default: all)")
    parser.add_argument("--step-calls", type=int, default=200, help="timed robot steps")
    parser.add_argument("--no-step", action="store_true", help="skip the depth -> action step")
    parser.add_argument("--out", type=Path, help="write the table: .md or .json")
    parser.add_argument(
        "--against", nargs=2, metavar=("OLD_WARM_ONNX", "OLD_LIBRARY"),
        help="only time today's fused warm graph against this one, alternating",
    )  # fmt: skip
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.against:
        with tempfile.TemporaryDirectory() as tmp:
            Console(width=220).print(against(args, Path(tmp)))
        return

    down = UNET_DOWN_DIMS if args.unet == "full" else UNET_SMALL_DOWN_DIMS
    cases = [
        Case("FastDP warm (5)", PolicyConfig(warmup_steps=5), warm=True),
        Case("FastDP cold (10)", PolicyConfig(num_inference_steps=10), warm=False),
        Case(f"UNet {args.unet} (10)", PolicyConfig(backbone="unet", unet_down_dims=down), False),
    ]
    if args.only:
        cases = [c for c in cases if any(o.lower() in c.name.lower() for o in args.only)]
    console = Console(width=220)
    rates = measure_rates()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for case in cases:
            console.print(f"[bold]{case.name}[/] ...")
            rows.append(run_case(case, args, Path(tmp)))
            rates = measure_rates(rates)  # before and after each case: the best
        for row in rows:
            apply_floor(row, rates)
        step = None
        if not args.no_step:
            console.print("[bold]deploy step[/] (depth -> cloud -> action) ...")
            step = deploy_step(args, Path(tmp))
    table, markdown = render(rows, rates, args)
    console.print(table)
    console.print(markdown.splitlines()[-1])
    if step is not None:
        markdown += "\n" + render_step(step, rows)
        console.print(render_step(step, rows))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        if args.out.suffix == ".json":
            result = {"rates_gflops": rates, "rows": rows, "deploy_step": step}
            args.out.write_text(json.dumps(result, indent=2))
        else:
            args.out.write_text(markdown)
        console.print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
