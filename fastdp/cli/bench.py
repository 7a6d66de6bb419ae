"""`fastdp bench SPEC|--preset NAME --out DIR`: the paper's tables by one command; see
docs/benchmarks.md ("fastdp bench")."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import typer
from rich.console import Console

from fastdp.errors import FastDPError

LOCAL_RAY = "local"


def bench_command(
    spec: Path = typer.Argument(None, help="Bench spec (TOML); or give --preset."),
    preset: str = typer.Option(
        None,
        help="A shipped spec: smoke, paper-metaworld, paper-horizon, paper-adroit or cpu-demos.",
    ),
    out: Path = typer.Option(None, "--out", "-o", help="Bench directory (data, runs, results)."),
    set_: list[str] = typer.Option(
        [], "--set", help="Override a spec key, TOML value: --set eval.episodes=20 (repeatable)."
    ),
    dry_run: bool = typer.Option(False, "--dry-run", help="Print the plan; run nothing."),
    workers: int = typer.Option(
        None, help="Jobs at once in local processes (default: one per 2 cores; 1 runs inline)."
    ),
    ray: str = typer.Option(
        None,
        "--ray",
        is_flag=False,
        flag_value=LOCAL_RAY,
        help="Run each job as a Ray task: --ray starts a local Ray, --ray ADDRESS joins a cluster "
        "(DIR must be on a filesystem every node sees). Needs pip install 'fastdp\\[ray]'.",
    ),
    only: list[str] = typer.Option(
        [],
        "--only",
        help="Run only the runs matching this glob, e.g. 'assembly__fastdp__s1' or '*unet*' "
        "(repeatable; --dry-run lists the run names).",
    ),
    probe: bool = typer.Option(False, "--probe", help="Add the open-loop probe protocol."),
    commit: bool = typer.Option(
        False, "--commit", help="git commit DIR's bench.json, tables.md and plots after each cell."
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a live bar."),
) -> None:
    from fastdp.bench.backends import make_backend
    from fastdp.bench.runner import needed_jobs, plan, run_bench
    from fastdp.bench.spec import load_spec
    from fastdp.bench.store import BenchStore

    if out is None:
        raise FastDPError("give the bench directory: --out DIR")
    loaded = load_spec(spec, preset, set_)
    if probe and "probe" not in loaded.protocols:
        loaded = dataclasses.replace(loaded, protocols=(*loaded.protocols, "probe"))
    console = Console()
    if dry_run:
        jobs = plan(loaded, out, only)
        todo = {job.key for job in needed_jobs(jobs, BenchStore(out))}
        cells = [c for job in jobs for c in job.cells]
        console.print(f"bench {loaded.name}: {len(cells)} cells, {len(jobs)} jobs "
                      f"({len(todo)} to run) into {out}")  # fmt: skip
        for job in jobs:
            state = "to run" if job.key in todo else "done"
            console.print(f"  {job.key:<60} {len(job.cells):>2} cells  {state}", highlight=False)
        return
    backend = make_backend(workers, None if ray == LOCAL_RAY else ray, ray is not None)
    summary = run_bench(
        loaded, out, backend, commit=commit, progress=progress, console=console, only=only
    )
    console.print(f"wrote {out / 'bench.json'}, {out / 'tables.md'}, {out / 'plots'}; "
                  f"{summary['failed_cells']} failed cells")  # fmt: skip


HELP = (
    "Train each (task, variant, seed) of a bench spec once and evaluate every inference setting "
    "(cold-N, warm-history|plan|random-N) on the same checkpoint, episodes and noise.\n\n"
    "Writes DIR/bench.json (one cell per task, variant, seed, setting and protocol: top5 from the "
    "evaluations during training, final over N episodes, probe), DIR/tables.md (the paper's "
    "Tables 4, 5 and 6 beside ours, paired McNemar tests) and DIR/plots/. Datasets go to "
    "DIR/data, runs to DIR/runs.\n\n"
    "Rerun the same command to resume: finished cells are kept, trained runs reused, "
    "interrupted ones resumed, failed cells retried."
)


def register(app: typer.Typer) -> None:
    app.command("bench", help=HELP)(bench_command)
