"""Warm start vs cold start, paired and closed loop: success, latency and smoothness per setting.

    python benchmarks/warmup.py RUN [RUN ...] [--episodes 50] [--settings ...]
        [--out benchmarks/results/warmup] [--workers 2] [--commit]

Every setting of a run plays the same episodes (env seeds SEED..SEED+E-1) with the same noise
streams, so two settings differ only in how each chunk's denoising starts (or, with /taK, how many
of its actions run): the grammar of `fastdp.bench.settings` — cold-N, warm-<prior>-N[@F|~F] with
prior history | plan | random, any of them followed by /taK.

Each warm-<prior>-N is compared with cold-N on the same episodes (difference and exact McNemar
p-value), each cold-N with cold-10, each X/taK with X. Cells are written to OUT/bench.json after
each one (`{"cells": [...]}`), with OUT/bench.md (tables) and OUT/bench.png; a rerun skips the
cells already there
(same run, task, setting, episodes and seed), and `--commit` commits OUT after every cell, so a
long matrix survives an interrupted session. Latency: the policy call alone per chunk (batched over
workers when --workers > 1), after the first calls. Smoothness: docs/evaluation.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from fastdp.bench.cells import evaluate_setting, machine, recipe
from fastdp.bench.plots import plot_success_vs_steps
from fastdp.bench.settings import Setting, parse_setting, setting_fields
from fastdp.bench.stats import paired, pooled_pair
from fastdp.bench.store import commit as commit_paths
from fastdp.errors import FastDPError

DEFAULT_SETTINGS = (
    "cold-10 cold-5 cold-3 cold-2 cold-1 warm-history-5 warm-history-3 warm-history-2 "
    "warm-history-1 warm-plan-5 warm-plan-3 warm-plan-2 warm-plan-1 warm-random-5"
).split()


def run_cell(policy, setting: Setting, task: str, env_kwargs: dict, args) -> dict:
    return evaluate_setting(
        policy, setting, task, episodes=args.episodes, seed=args.seed, workers=args.workers,
        env_kwargs=env_kwargs, device=args.device,
    )  # fmt: skip


def _key(cell: dict) -> tuple:
    return (cell["run"], cell["task"], cell["setting"], cell["episodes"], cell["seed"])


def write_outputs(cells: list[dict], out: Path) -> None:
    (out / "bench.json").write_text(json.dumps({"cells": cells}, indent=1) + "\n")
    (out / "bench.md").write_text(render_tables(cells))
    write_plot(cells, out / "bench.png")


def render_tables(cells: list[dict]) -> str:
    lines = [
        "# Warm start vs cold start (closed loop, paired)",
        "",
        "Made by `benchmarks/warmup.py`; every setting of a run plays the same episodes and noise.",
        "Δ and p: this setting minus its control (warm-P-N vs cold-N, cold-N vs cold-10) on the",
        "same episodes, exact McNemar. Jump: mean |Δa| across chunk boundaries; step: within",
        "chunks. Latency: policy call p50 per chunk. Failures stall at: the median env step after",
        "which a failed episode's best shaped reward so far stopped growing (by >1% of its best;",
        "fastdp.rollout.stats.reward_progress), and the mean best reward those episodes reached",
        "(Meta-World: 10 is the goal).",
    ]
    for run, seed in dict.fromkeys((c["run"], c["seed"]) for c in cells):  # pairs share seeds
        rows = [c for c in cells if c["run"] == run and c["seed"] == seed]
        by_name = {c["setting"]: c for c in rows}
        first = rows[0]
        trained = first.get("recipe", {}).get("trained", {})
        lines += [
            "",
            f"## {first['task']} — `{run}`",
            "",
            f"Trained {trained.get('epochs')} epochs in {(trained.get('time_s') or 0) / 60:.0f} "
            f"min; {first['episodes']} episodes per setting (env seeds {first['seed']}.."
            f"{first['seed'] + first['episodes'] - 1}), {first['workers']} workers. "
            f"Machine: {first.get('machine')}.",
            "",
            "| setting | success | 95% CI | Δ vs control | McNemar p | p50 ms | jump | step "
            "| failures stall at | their best reward |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for c in rows:
            control = by_name.get(Setting(**setting_fields(c)).control)
            pair = paired(c, control) if control is not None and control is not c else None
            delta, p = _versus(pair, control)
            sm = c["smoothness"]
            lines.append(
                f"| {c['setting']} | {c['successes']}/{c['episodes']} ({c['success_rate']:.0%}) | "
                f"{c['ci95'][0]:.0%}–{c['ci95'][1]:.0%} | {delta} | {p} | "
                f"{_fmt(c['latency_p50_ms'], '.1f')} | {_fmt(sm['boundary_jump'], '.3f')} | "
                f"{_fmt(sm['step_change'], '.3f')} | {_failure_stall(c)} |"
            )
    lines += _pooled_tables(cells)
    return "\n".join(lines) + "\n"


def _pooled_tables(cells: list[dict]) -> list[str]:
    """Per run with several seed blocks: each setting played in every block, pooled (the
    episodes concatenated block by block, so pairs stay paired), against its control."""
    from fastdp.rollout.stats import wilson_interval

    lines = []
    for run in dict.fromkeys(c["run"] for c in cells):
        rows = [c for c in cells if c["run"] == run]
        seeds = sorted({c["seed"] for c in rows})
        if len(seeds) < 2:
            continue
        pooled = {}  # setting -> its cells, one per seed block
        for name in dict.fromkeys(c["setting"] for c in rows):
            blocks = [c for c in rows if c["setting"] == name]
            if sorted(c["seed"] for c in blocks) == seeds:
                pooled[name] = blocks
        lines += ["", f"### `{run}` pooled over env-seed blocks starting at {seeds}", ""]
        lines += ["| setting | success | 95% CI | Δ vs control | McNemar p |", "|" + "---|" * 5]
        for name, blocks in pooled.items():
            outcomes = [ok for c in blocks for ok in c["outcomes"]]
            n, k = len(outcomes), sum(outcomes)
            lo, hi = wilson_interval(k, n)
            control = parse_setting(name).control
            pair = None
            if control in pooled and control != name:
                pair = pooled_pair(blocks, pooled[control])
            delta, p = _versus(pair, {"setting": control})
            lines.append(f"| {name} | {k}/{n} ({k / n:.0%}) | {lo:.0%}–{hi:.0%} | {delta} | {p} |")
    return lines


def _versus(pair: dict | None, control: dict | None) -> tuple[str, str]:
    """The Δ and McNemar p columns of a paired comparison (fastdp.bench.stats), or dashes."""
    if pair is None:
        return "–", "–"
    return f"{pair['delta']:+.0%} vs {control['setting']}", f"{pair['p_value']:.2g}"


def _failure_stall(cell: dict) -> str:
    """`median stall step | mean best reward` of the cell's failed episodes (– if unrecorded)."""
    stalls, best = cell.get("stall_steps"), cell.get("best_rewards")
    if not stalls:
        return "– | –"
    failed = [i for i, ok in enumerate(cell["outcomes"]) if not ok]
    if not failed:
        return "no failures | –"
    median = float(np.median([stalls[i] for i in failed]))
    return f"{median:.0f} | {np.mean([best[i] for i in failed]):.2f}"


def _fmt(value, spec: str) -> str:
    return "–" if value is None else format(value, spec)


def write_plot(cells: list[dict], path: Path) -> None:
    """Success vs DDIM steps per run: cold and each prior as lines, Wilson CIs as bars."""
    tasks = {c["run"]: c["task"] for c in cells}
    plot_success_vs_steps(cells, path, group=lambda c: c["run"], title=lambda run: tasks[run])


def commit(out: Path, message: str) -> None:
    """git add + commit OUT (a long matrix keeps its finished cells across sessions)."""
    commit_paths([out], message)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="trained run (or checkpoint) directories")
    parser.add_argument("--settings", nargs="+", default=DEFAULT_SETTINGS)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per policy call")
    parser.add_argument("--out", default="benchmarks/results/warmup")
    parser.add_argument("--commit", action="store_true", help="git commit OUT after every cell")
    args = parser.parse_args()
    try:
        settings = [parse_setting(name) for name in args.settings]
    except FastDPError as exc:
        sys.exit(str(exc))

    import torch

    from fastdp.policy import FastDPPolicy, read_run_config
    from fastdp.rollout.evaluate import check_env_fits

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cells = (
        json.loads((out / "bench.json").read_text())["cells"]
        if (out / "bench.json").is_file()
        else []
    )
    done = {_key(c) for c in cells}
    for run_arg in args.runs:
        run = Path(run_arg)
        config = read_run_config(run)
        task = config.get("task") or sys.exit(f"{run} names no task")
        policy = FastDPPolicy.from_pretrained(run, device=args.device)
        env_kwargs = check_env_fits(config.get("policy", {}), task)
        for setting in settings:
            key = (run.name, task, setting.name, args.episodes, args.seed)
            if key in done:
                print(f"{task} {setting.name}: done already, skipped")
                continue
            cell = run_cell(policy, setting, task, env_kwargs, args)
            cell.update(
                run=run.name,
                path=str(run),
                machine=machine(),
                recipe=recipe(run),
                command=" ".join(sys.argv),
            )
            cells.append(cell)
            done.add(key)
            write_outputs(cells, out)
            print(
                f"{task} {setting.name:<18} {cell['successes']:>3}/{cell['episodes']:<3} "
                f"p50 {_fmt(cell['latency_p50_ms'], '6.1f')} ms  jump "
                f"{_fmt(cell['smoothness']['boundary_jump'], '.3f')}  ({cell['wall_s']:.0f} s)",
                flush=True,
            )
            if args.commit:
                commit(
                    out,
                    f"bench warmup: {task} {setting.name} ({cell['successes']}/{cell['episodes']})",
                )
    print(f"wrote {out / 'bench.json'}, {out / 'bench.md'}, {out / 'bench.png'}")


if __name__ == "__main__":  # the guard matters: eval workers are spawned processes
    main()
