"""What a worker runs: `run_job(job)` for the four kinds of job of a bench.

    collect   expert demonstrations of a task -> DIR/data/<task>.zarr (resumed when there)
    train     one (task, variant, seed) -> DIR/runs/<name> (reused when finished, else resumed)
    final     one setting of a trained run, closed loop -> one cell
    probe     every setting of a trained run, open loop -> one cell per setting

A job is plain data (paths, dicts), so the same function runs inline, in a local process or as a
Ray task; it returns a dict of results, or raises, and the runner records the error.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from fastdp.errors import FastDPError

# TrainConfig fields that say where and how fast a run trains, not what it learns: a finished
# run is reused whatever these are
_TRAIN_INCIDENTAL = ("device", "threads", "eval_workers", "logger", "max_minutes")


@dataclass(frozen=True)
class Job:
    kind: str  # collect | train | final | probe
    key: str  # unique within a bench
    args: dict
    needs: tuple[str, ...] = ()  # keys of the jobs that must finish first
    cpus: int = 1  # what the job asks of a Ray node
    gpus: float = 0.0
    cells: tuple[dict, ...] = field(default_factory=tuple)  # the cell stubs it produces


def run_job(job: Job) -> dict:
    """Run one job; its results dict (see the module docstring)."""
    started = time.perf_counter()
    result = _KINDS[job.kind](**job.args)
    return {**result, "wall_s": time.perf_counter() - started}


def collect_job(task: str, out: str, data: dict) -> dict:
    """Collect (or resume) the task's demonstrations; a dataset that already holds enough
    episodes is reused once collect's resume check has passed every recorded setting."""
    from fastdp.sources.collect import (
        AttemptsExhausted,
        CollectConfig,
        ResumeMismatch,
        collect,
    )

    out_path = Path(out)
    data = {**data, "expert_config": data.get("expert_config") or None}
    config = CollectConfig(task=task, out=out_path, resume=out_path.exists(), **data)
    try:
        result = collect(config)
    except AttemptsExhausted as exc:  # its advice names collect's CLI flags; a bench has a spec
        raise FastDPError(
            f"{exc}. In a bench: --set data.max_attempts=N (larger) and rerun the same command, "
            "which resumes the collection"
        ) from exc
    except ResumeMismatch as exc:  # reusing it would train on other demonstrations
        raise FastDPError(
            f"{exc}. In a bench: move the dataset (and the runs trained on it) aside, or set "
            "data.* to the recorded values"
        ) from exc
    return {"dataset": out, "episodes": result.kept, "reused": result.steps == 0}


def train_job(dataset: str, run: str, policy: dict, train: dict) -> dict:
    """Train the run, or reuse it when it has a final checkpoint, or resume it from latest.

    A resumed run gets what is left of its time budget (max_minutes counts per session).
    """
    from fastdp.training import TrainConfig
    from fastdp.training import train as train_policy
    from fastdp.training.run_io import RunDir

    run_dir = RunDir(run)
    summary_path = run_dir.path / "summary.json"
    finished = is_trained(run)
    if finished or run_dir.can_resume():
        same_config(run_dir.read_config() or {}, policy, train, run)
    if finished:
        return {"run": run, "summary": json.loads(summary_path.read_text()), "reused": True}
    resume = run_dir.can_resume()
    if resume and train.get("max_minutes"):
        spent = max([r.get("time_s", 0.0) for r in run_dir.read_metrics()] or [0.0]) / 60
        train = {**train, "max_minutes": max(train["max_minutes"] - spent, 0.01)}
    result = train_policy(
        dataset, run, policy, TrainConfig.from_dict(train), resume=resume,
        overwrite=not resume and not run_dir.is_empty(), progress=False,
    )  # fmt: skip
    return {"run": run, "summary": result.summary, "reused": False, "resumed": resume}


def is_trained(run: str | Path) -> bool:
    """Whether the run has finished training here (a final checkpoint and its summary)."""
    run = Path(run)
    return (run / "checkpoints" / "final").exists() and (run / "summary.json").is_file()


def same_config(saved: dict, policy: dict, train: dict, run: str) -> None:
    """FastDPError when the run on disk was trained with other settings than the spec asks."""
    for section, wanted in (("policy", policy), ("train", train)):
        for name, value in wanted.items():
            if section == "train" and name in _TRAIN_INCIDENTAL:
                continue
            old = saved.get(section, {}).get(name)
            if json.loads(json.dumps(value)) != old:
                raise FastDPError(
                    f"{run} was trained with {name}={old!r}, the spec asks for {value!r}; "
                    "give the variant another name or use another --out"
                )


def final_job(run: str, setting: str, episodes: int, seed: int, eval: dict) -> dict:
    """One setting of the run's final EMA checkpoint over `episodes` episodes."""
    import torch

    from fastdp.bench.cells import evaluate_setting
    from fastdp.bench.settings import parse_setting
    from fastdp.policy import FastDPPolicy, read_run_config
    from fastdp.rollout.evaluate import check_env_fits

    torch.set_num_threads(int(eval["threads"]))
    config = read_run_config(run)
    task = config["task"]
    env_kwargs = check_env_fits(config["policy"], task)
    if isinstance(config.get("camera"), str) and config["camera"]:
        env_kwargs["camera"] = config["camera"]  # evaluate as the data was rendered
    policy = FastDPPolicy.from_pretrained(run, device=eval["device"])
    cell = evaluate_setting(
        policy, parse_setting(setting), task, episodes=episodes, seed=seed,
        workers=int(eval["workers"]), env_kwargs=env_kwargs, device=eval["device"],
        max_episode_steps=eval.get("max_episode_steps"),
    )  # fmt: skip
    return {"cells": [cell]}


def probe_job(run: str, heldout: str, settings: list, windows: int, seed: int, device: str) -> dict:
    from fastdp.bench.probe import probe_run

    return {"cells": probe_run(Path(run), Path(heldout), list(settings), windows, seed, device)}


_KINDS = {"collect": collect_job, "train": train_job, "final": final_job, "probe": probe_job}
