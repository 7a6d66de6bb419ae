"""`fastdp eval RUN|CHECKPOINT`: closed-loop success, latency and videos of a trained policy."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from fastdp.errors import FastDPError


def _load_torch_policy(
    path: str, device: str, threads: int, warmup, warmup_steps, prior, cold_steps=None, start=None
):
    """(runner callable, policy config dict, task id or None) from a run or checkpoint dir."""
    import torch

    from fastdp.policy import FastDPPolicy, TorchChunkPolicy

    torch.set_num_threads(threads)
    from fastdp.policy.checkpoint import read_run_config

    run_config = read_run_config(path)
    policy = FastDPPolicy.from_pretrained(path, device=device)
    if start is not None:
        policy = policy.with_warm_start(*_warm_start(policy.config, *start))
    chunk_policy = TorchChunkPolicy(
        policy, device=device, warmup=warmup, warmup_steps=warmup_steps, num_steps=cold_steps
    )
    if prior is not None:
        chunk_policy.warmup_prior = prior  # the runner builds the prior; the network is unchanged
    shapes = dict(run_config.get("policy", {}))
    camera = run_config.get("camera") or _dataset_camera(run_config.get("dataset"))
    if camera:
        shapes["camera"] = camera
    return chunk_policy, shapes, run_config.get("task")


def _warm_start(config, start: str | None, noise: str | None) -> tuple[str, float | None]:
    """(warmup_start, warmup_std) from --warmup-start / --warmup-noise over the trained ones."""
    from fastdp.policy.config import PAPER_WARMUP_STD

    start = start or config.warmup_start
    if noise is None:  # the trained noise, or the paper's where a matched start needs a number
        std = config.warmup_std
        return start, PAPER_WARMUP_STD if std is None and start == "matched" else std
    if noise == "forward":  # with a matched start: FastDPError from validate_config
        return start, None
    try:
        std = float(noise)
    except ValueError:
        std = -1.0
    if not std >= 0:
        raise FastDPError(f"--warmup-noise must be forward or a std >= 0, not {noise!r}")
    return start, std


def _dataset_camera(dataset: str | None) -> str | None:
    """The camera the training data was rendered from (its zarr attrs), when the data is here."""
    if not dataset or not Path(dataset).exists():
        return None
    from fastdp.data import ReplayBuffer

    try:
        camera = ReplayBuffer.open(dataset).attrs.get("camera")
    except FastDPError:
        return None
    return camera if isinstance(camera, str) and camera else None


def _load_onnx_policy(path: Path, threads: int, warmup, warmup_steps, prior):
    """(runner callable, metadata dict, task id or None) from an exported ONNX file."""
    if not path.is_file():
        raise FastDPError(f"no ONNX file at {path}")
    from fastdp.deploy import OnnxPolicy

    if warmup_steps is not None:
        raise FastDPError("--warmup-steps is fixed in an exported graph; re-export with --steps")
    # FastDPError if warm-up is asked for but was not exported
    policy = OnnxPolicy(str(path), threads=threads, warmup=warmup)
    if prior is not None:
        policy.warmup_prior = prior
    metadata = dict(getattr(policy, "metadata", {}) or {})
    return policy, metadata, metadata.get("task")


def _set_action_steps(policy, action_steps: int) -> None:
    """Execute `action_steps` actions of each chunk (the runner and OnnxPolicy.act read it)."""
    from fastdp.envs.chunk import check_action_steps

    check_action_steps(action_steps, int(policy.horizon), "--action-steps")
    policy.n_action_steps = int(action_steps)


def _rollout_recorder(rerun: Path | None, picked, task: str, policy, seed: int, episodes: int):
    """The runner's on_chunk callback that keeps the episodes to record (None: no --rerun)."""
    if rerun is None:
        if picked:
            raise FastDPError("--rerun-episode needs --rerun FILE.rrd")
        return None
    from fastdp.viz.recording import check_sink, import_rerun
    from fastdp.viz.rollout import RolloutRecorder

    check_sink(rerun, False, False)
    import_rerun()  # the missing extra is named before the episodes are played
    wrong = [k for k in picked or () if not 0 <= k < episodes]
    if wrong:
        raise FastDPError(f"--rerun-episode {wrong[0]} is not one of the {episodes} episodes")
    return RolloutRecorder(task, picked or range(min(3, episodes)), policy, seed=seed)


def _write_recording(recorder, path: Path, console: Console) -> None:
    from fastdp.viz.recording import close_recording, open_recording

    rec = open_recording(f"eval {recorder.task_id}", out=path)
    logged = recorder.write(rec)
    close_recording(rec, web=False)
    episodes = ", ".join(map(str, logged["episodes"]))
    chunks = logged["chunks"]
    console.print(f"rerun recording: [bold]{path}[/] (episodes {episodes}, {chunks} chunks)")


def _print_summary(console: Console, results: dict, out: Path) -> None:
    from fastdp.rollout.evaluate import describe_inference

    lat = results["latency_ms"]
    table = Table(title=f"fastdp eval: {results['task']}", show_header=False)
    table.add_column(style="bold")
    table.add_column()
    lo, hi = results["ci95"]
    table.add_row(
        "success",
        f"{results['success_rate']:.0%}  ({results['n_success']}/{results['episodes']}, "
        f"95% CI {lo:.0%}-{hi:.0%})",
    )
    table.add_row("denoising", describe_inference(results["policy"]))
    steps = results["mean_steps_to_success"]
    table.add_row("steps to success", "-" if steps is None else f"{steps:.1f}")
    table.add_row("mean return", f"{results['mean_return']:.1f}")
    if lat["n"]:
        per = f"per call, {lat['mean_batch']:.1f} envs batched" if lat["batched"] else "per chunk"
        table.add_row("policy latency", f"p50 {lat['p50']:.1f} ms, p95 {lat['p95']:.1f} ms ({per})")
        for kind in ("warm", "cold"):
            if lat[kind]["n"]:
                table.add_row(
                    f"  {kind} calls",
                    f"p50 {lat[kind]['p50']:.1f} ms, p95 {lat[kind]['p95']:.1f} ms "
                    f"(n={lat[kind]['n']})",
                )
    if results["n_errors"]:
        first = next(e["error"] for e in results["per_episode"] if e["error"])
        table.add_row("[red]env errors", f"{results['n_errors']} episode(s); first: {first}")
    if results["videos"]:
        table.add_row("videos", f"{len(results['videos'])} in {out / 'videos'}")
    table.add_row("results", str(out / "results.json"))
    console.print(table)


def eval_command(
    path: str = typer.Argument(
        None, help="Run directory (uses checkpoints/final, else latest) or a checkpoint dir."
    ),
    env: str = typer.Option(
        None, "--env", help="Task id, e.g. metaworld/assembly (default: the trained task)."
    ),
    episodes: int = typer.Option(20, "--episodes", help="Number of episodes."),
    seed: int = typer.Option(0, "--seed", help="Episode j uses env seed SEED+j."),
    steps: int = typer.Option(
        None, "--steps", help="Max env steps per episode (default: the task's)."
    ),
    warmup: bool = typer.Option(
        None,
        "--warmup/--no-warmup",
        help="Warm-start chunks from a prior (default: as the policy was trained).",
    ),
    warmup_steps: int = typer.Option(
        None, "--warmup-steps", help="Denoising steps of a warm-started chunk."
    ),
    prior: str = typer.Option(
        None, "--prior", help="Warm-start prior: history (executed actions) or plan."
    ),
    warmup_start: str = typer.Option(
        None,
        "--warmup-start",
        help="Where warm chunks start: a schedule fraction (0.3, the default of new runs: k = 30 "
        "of 100) or matched (the paper's: the timestep whose noise level is --warmup-noise's). "
        "(default: as trained)",
    ),
    warmup_noise: str = typer.Option(
        None,
        "--warmup-noise",
        help="Noise around the prior: forward (the noise of the start timestep, so the start is a "
        "forward-process sample of the prior; the default of new runs) or a std such as 0.1 (the "
        "paper's). (default: as trained)",
    ),
    cold_steps: int = typer.Option(
        None,
        "--cold-steps",
        help="DDIM steps of a cold-started chunk (default: the policy's, 10). With --no-warmup "
        "every chunk is cold: --no-warmup --cold-steps 5 is the setting that did no harm on the "
        "tasks measured (docs/evaluation.md).",
    ),
    action_steps: int = typer.Option(
        None,
        "--action-steps",
        help="Actions executed from each predicted chunk before the next call (T_a, 1 to T_p; "
        "default: the policy's, 4). Fewer replan more often: more calls, more reactive.",
    ),
    workers: int = typer.Option(1, "--workers", help="Parallel env processes."),
    videos: int = typer.Option(0, "--videos", help="Write MP4s of the first K episodes."),
    out: Path = typer.Option(
        None, "--out", help="Output directory (default: RUN/eval, or next to the ONNX file)."
    ),
    device: str = typer.Option("cpu", "--device", help="Torch device: cpu, cuda, cuda:1."),
    threads: int = typer.Option(
        1,
        "--threads",
        help="Torch CPU threads (1: fastest for batch-1 chunks, leaves cores to the envs).",
    ),
    onnx: Path = typer.Option(
        None, "--onnx", help="Evaluate an exported ONNX policy (fastdp export) instead."
    ),
    rerun: Path = typer.Option(
        None, "--rerun", help="Write a Rerun recording of the rollouts (FILE.rrd)."
    ),
    rerun_episode: list[int] = typer.Option(
        None, "--rerun-episode", help="Episode to record (repeat it; default the first 3)."
    ),
) -> None:
    """Run the policy closed loop: success rate (95% Wilson CI), latency, videos."""
    from fastdp.deploy.prior import WARMUP_PRIORS
    from fastdp.rollout.evaluate import check_env_fits, evaluate

    if prior is not None and prior not in WARMUP_PRIORS:
        raise FastDPError(f"--prior must be one of {', '.join(WARMUP_PRIORS)}, not {prior!r}")
    if cold_steps is not None and (cold_steps < 1 or onnx is not None):
        raise FastDPError("--cold-steps must be >= 1, and is fixed in an exported graph")
    start = None
    if warmup_start is not None or warmup_noise is not None:
        if onnx is not None:
            raise FastDPError("the warm start is fixed in an exported graph; re-export instead")
        start = (warmup_start, warmup_noise)
    if onnx is not None:
        policy, shapes, trained_task = _load_onnx_policy(onnx, threads, warmup, warmup_steps, prior)
        default_out = onnx.with_name(onnx.stem + "_eval")
    elif path is not None:
        policy, shapes, trained_task = _load_torch_policy(
            path, device, threads, warmup, warmup_steps, prior, cold_steps, start
        )
        default_out = Path(path) / "eval"
    else:
        raise FastDPError("give a run or checkpoint directory, or --onnx FILE")
    if action_steps is not None:
        _set_action_steps(policy, action_steps)
    task = env or trained_task
    if not task:
        raise FastDPError("the policy does not record its task; pass --env TASK")
    env_kwargs = check_env_fits(shapes, task)
    if shapes.get("camera") and task == trained_task:  # another task: its default camera
        env_kwargs["camera"] = shapes["camera"]
    out_dir = out if out is not None else default_out
    recorder = _rollout_recorder(rerun, rerun_episode, task, policy, seed, episodes)
    results = evaluate(
        policy,
        task,
        episodes=episodes,
        seed=seed,
        workers=workers,
        videos=videos,
        out_dir=out_dir,
        env_kwargs=env_kwargs,
        max_episode_steps=steps,
        on_chunk=recorder,
    )
    _print_summary(Console(), results, out_dir)
    if recorder is not None:
        _write_recording(recorder, rerun, Console())


def register(app: typer.Typer) -> None:
    app.command("eval")(eval_command)
