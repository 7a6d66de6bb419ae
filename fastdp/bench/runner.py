"""`run_bench(spec, out, backend)`: plan the matrix as jobs, run what is not finished, record
every cell in DIR/bench.json as soon as it is known (a failed job's cells with its error), and
rewrite tables.md and the plots after each.

    DIR/data/<task>.zarr            demonstrations, collected once per task
    DIR/runs/<task>__<variant>__s<seed>   one training run per (task, variant, seed)
    DIR/bench.json, tables.md, plots/

Jobs run in spec order, variant by variant (the first variant's cells come first); a run's
evaluations are queued as soon as it is trained. Finished cells are never redone, and a job is
run only when a cell that needs it is missing, so a rerun of a finished bench does nothing.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from rich.console import Console

import fastdp
from fastdp.bench import store as bench_store
from fastdp.bench.cells import machine, recipe, top5_cell
from fastdp.bench.jobs import Job
from fastdp.bench.settings import parse_setting, training_setting
from fastdp.bench.spec import BenchSpec, Variant


def run_name(task: str, variant: Variant, seed: int) -> str:
    return f"{task.split('/')[-1]}__{variant.name}__s{seed}"


def plan(spec: BenchSpec, out: Path, only: list[str] | None = None) -> list[Job]:
    """Every job of the bench in the order it should run, each with the cells it produces; with
    `only`, just the runs matching those globs and what they need (see select_runs)."""
    data_dir, runs_dir = out / "data", out / "runs"
    jobs = []
    for task in spec.tasks:
        name = task.split("/")[-1]
        data = dataclasses.asdict(spec.data)
        jobs.append(Job("collect", f"collect:{task}", {"task": task, "out": str(data_dir /
                        f"{name}.zarr"), "data": data}))  # fmt: skip
        if "probe" in spec.protocols:
            held = {**data, "episodes": spec.probe.episodes, "seed": spec.probe.seed}
            jobs.append(Job("collect", f"heldout:{task}", {"task": task, "out": str(data_dir /
                            f"{name}-heldout.zarr"), "data": held}))  # fmt: skip
    for variant in spec.variants:
        for task in spec.tasks:
            for seed in spec.seeds_of(variant):
                jobs += _run_jobs(spec, variant, task, seed, data_dir, runs_dir)
    return select_runs(jobs, only) if only else jobs


def _run_jobs(spec, variant: Variant, task: str, seed: int, data_dir: Path, runs_dir: Path):
    """The train job of one (task, variant, seed) and the evaluations of its checkpoint."""
    from fastdp.policy import PolicyConfig

    name = run_name(task, variant, seed)
    run = str(runs_dir / name)
    train = spec.train_config(variant, seed).to_dict()
    policy = variant.policy_fields()
    base = {"task": task, "variant": variant.name, "backbone": variant.backbone, "seed": seed,
            "run": name, "eval_seed": spec.eval.seed}  # fmt: skip
    threads = int(train.get("threads") or 1)
    top5 = []
    if "top5" in spec.protocols:
        setting = training_setting({**PolicyConfig().to_dict(), **policy})
        top5 = [{**base, "setting": setting, "protocol": "top5", "episodes": None,
                 "eval_seed": train["eval_seed"]}]  # fmt: skip
    dataset = str(data_dir / f"{task.split('/')[-1]}.zarr")
    jobs = [Job("train", f"train:{name}", {"dataset": dataset, "run": run, "policy": policy,
                "train": train}, needs=(f"collect:{task}",), cpus=threads,
                gpus=1.0 if train["device"].startswith("cuda") else 0.0,
                cells=tuple(_keyed(c) for c in top5))]  # fmt: skip
    settings = spec.settings_of(variant)
    evaluation = dataclasses.asdict(spec.eval)
    gpus = 1.0 if spec.eval.device.startswith("cuda") else 0.0
    if "final" in spec.protocols:
        for setting in settings:
            episodes = spec.eval.episodes_for(setting)
            cell = _keyed({**base, "setting": setting, "protocol": "final", "episodes": episodes})
            args = {"run": run, "setting": setting, "episodes": episodes, "seed": spec.eval.seed,
                    "eval": evaluation}  # fmt: skip
            jobs.append(Job("final", f"final:{name}:{setting}", args, needs=(f"train:{name}",),
                            cpus=spec.eval.threads + spec.eval.workers - 1, gpus=gpus,
                            cells=(cell,)))  # fmt: skip
    # the probe scores one chunk open loop: how many of its actions run (/taK) does not matter
    probed = [s for s in settings if parse_setting(s).action_steps is None]
    if "probe" in spec.protocols and probed:
        stubs = tuple(_keyed({**base, "setting": s, "protocol": "probe",
                              "episodes": spec.probe.windows}) for s in probed)  # fmt: skip
        args = {"run": run, "heldout": str(data_dir / f"{task.split('/')[-1]}-heldout.zarr"),
                "settings": probed, "windows": spec.probe.windows,
                "seed": spec.probe.seed, "device": spec.eval.device}  # fmt: skip
        jobs.append(Job("probe", f"probe:{name}", args, cells=stubs, gpus=gpus,
                        needs=(f"train:{name}", f"heldout:{task}")))  # fmt: skip
    return jobs


def select_runs(jobs: list[Job], patterns: list[str]) -> list[Job]:
    """The jobs of the runs whose name (`assembly__fastdp__s1`) matches one of the glob
    `patterns`, and the collect jobs they need: one part of the matrix, e.g. to keep the cells of
    a run whose checkpoint was lost instead of training it again, or to split it over machines."""
    from fnmatch import fnmatch

    from fastdp.errors import FastDPError

    def run_of(job: Job) -> str | None:
        return Path(job.args["run"]).name if "run" in job.args else None

    names = list(dict.fromkeys(n for n in map(run_of, jobs) if n))
    chosen = {n for n in names if any(fnmatch(n, p) for p in patterns)}
    if not chosen:
        raise FastDPError(f"--only {' '.join(patterns)} matches no run of this bench; its runs: "
                          f"{', '.join(names)}")  # fmt: skip
    kept = [job for job in jobs if run_of(job) in chosen]
    keys = {job.key for job in kept} | {n for job in kept for n in job.needs}
    return [job for job in jobs if job.key in keys]


def _keyed(cell: dict) -> dict:
    return {**cell, "key": bench_store.cell_key(cell)}


def needed_jobs(jobs: list[Job], store: bench_store.BenchStore) -> list[Job]:
    """The jobs with a cell not finished yet, and the jobs those need (in plan order)."""
    by_key = {job.key: job for job in jobs}
    needed: set[str] = set()

    def need(key: str) -> None:
        if key not in needed:
            needed.add(key)
            for other in by_key[key].needs:
                need(other)

    for job in jobs:
        if any(not store.finished(cell["key"]) for cell in job.cells):
            need(job.key)
    return [job for job in jobs if job.key in needed]


class Matrix:
    """The running bench: the store, the spec, where cells are written, and what each run was."""

    def __init__(self, spec: BenchSpec, out: Path, commit: bool, console: Console):
        self.spec, self.out, self.commit, self.console = spec, Path(out), commit, console
        self.store = bench_store.BenchStore(self.out)
        self.store.header = {"spec": spec.to_dict(), "machine": machine(),
                             "fastdp_version": fastdp.__version__}  # fmt: skip
        self.variants = {v.name: v for v in spec.variants}
        self.bar = None
        self.new_cells = 0

    def finished_job(self, job: Job, result: dict) -> None:
        if job.kind == "train":
            for stub in job.cells:
                if self.store.finished(stub["key"]):
                    continue  # the run was reused for another cell's sake
                self._cell_from(lambda: top5_cell(Path(job.args["run"])), stub, job)
        elif job.kind in ("final", "probe"):
            by_setting = {c["setting"]: c for c in result["cells"]}
            for stub in job.cells:
                self._cell_from(lambda s=stub: by_setting[s["setting"]], stub, job)

    def failed_job(self, job: Job, error: str) -> None:
        for stub in job.cells:
            self.put({**stub, "error": error, "successes": None, "ci95": None,
                      "latency_p50_ms": None})  # fmt: skip

    def _cell_from(self, measure, stub: dict, job: Job) -> None:
        try:
            measured = measure()
        except Exception as exc:
            self.failed_job(dataclasses.replace(job, cells=(stub,)), describe(exc))
            return
        cell = {**measured, **{k: v for k, v in stub.items() if k != "episodes"}}
        if stub["protocol"] == "probe":
            cell["windows"], cell["episodes"] = measured["episodes"], stub["episodes"]
        if stub["protocol"] == "final":
            cell["episodes"] = measured["episodes"]
        cell.update(self._about_run(stub))
        self.put(cell)

    def _about_run(self, stub: dict) -> dict:
        """The config, budget and recipe every cell carries."""
        run = self.out / "runs" / stub["run"]
        variant = self.variants[stub["variant"]]
        saved = json.loads((run / "config.json").read_text())
        train = saved["train"]
        return {
            "config": {"variant": dataclasses.asdict(variant), "policy": saved["policy"]},
            "budget": {key: train.get(key) for key in ("epochs", "budget_minutes", "max_minutes")},
            "recipe": recipe(run),
            "horizon": saved["policy"]["horizon"],
            "machine": self.store.header["machine"],
            **dataclasses.asdict(parse_setting(stub["setting"])),
        }

    def put(self, cell: dict) -> None:
        from fastdp.bench.outputs import write_outputs

        self.store.put(cell)
        self.new_cells += 1
        write_outputs(self.store.cells, self.out, self.console)
        line = describe_cell(cell)
        if self.bar is not None:
            self.bar.update(advance=1)
            self.bar.print(line)
        else:
            self.console.print(line)
        if self.commit:
            paths = [self.out / name for name in bench_store.SMALL_FILES]
            bench_store.commit(paths, f"bench {self.spec.name}: {line}")


def describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}".strip()


def describe_cell(cell: dict) -> str:
    head = f"{cell['task']} {cell['variant']} s{cell['seed']} {cell['setting']} {cell['protocol']}"
    if cell.get("error"):
        return f"{head}: FAILED ({cell['error'][:200]})"
    if cell["protocol"] == "probe":
        return f"{head}: mse {cell['mse']:.4f}, prior shift {cell['prior_shift']:.4f}"
    rate = cell["successes"] / cell["episodes"] if cell["episodes"] else 0.0
    return f"{head}: {cell['successes']}/{cell['episodes']} ({rate:.0%})"


def run_bench(
    spec: BenchSpec,
    out: str | Path,
    backend=None,
    *,
    commit: bool = False,
    progress: bool = True,
    only: list[str] | None = None,
    console: Console | None = None,
) -> dict:
    """Run the bench `spec` into `out` on `backend` (None: inline), or only the runs matching
    `only` (see plan); a summary of what was done."""
    from fastdp.bench.backends import InlineBackend
    from fastdp.progress import ProgressBar, bar_column, count_column, remaining_column

    backend = backend or InlineBackend()
    console = console or Console()
    matrix = Matrix(spec, Path(out), commit, console)
    jobs = plan(spec, matrix.out, only)
    cells = [cell for job in jobs for cell in job.cells]
    todo = needed_jobs(jobs, matrix.store)
    if _supersede_untrained(todo, matrix, console):
        todo = needed_jobs(jobs, matrix.store)
    done = sum(matrix.store.finished(c["key"]) for c in cells)
    matrix.store.write()
    console.print(f"bench {spec.name}: {len(cells)} cells, {done} finished already, "
                  f"{len(todo)} jobs to run")  # fmt: skip
    bar = ProgressBar("[progress.description]{task.description}", bar_column(), count_column(),
                      remaining_column(), description=f"bench {spec.name}", total=len(cells),
                      console=console, enabled=progress and bool(todo))  # fmt: skip
    matrix.bar = bar
    try:
        with bar:
            if todo:
                bar.update(completed=done)
            failed = _schedule(todo, backend, matrix)
    finally:
        backend.close()
    from fastdp.bench.outputs import write_outputs

    write_outputs(matrix.store.cells, matrix.out, console)
    n_failed = sum(bool(c.get("error")) for c in matrix.store.cells)
    return {"cells": len(cells), "jobs_run": len(todo), "new_cells": matrix.new_cells,
            "failed_jobs": failed, "failed_cells": n_failed}  # fmt: skip


def _supersede_untrained(todo: list[Job], matrix: Matrix, console: Console) -> int:
    """A run that must be trained again (its checkpoint is gone: a fresh machine, a deleted
    runs/) cannot pair new cells with the ones measured on the old training: those move to
    bench.json's `superseded` and are measured again. How many moved."""
    from fastdp.bench.jobs import is_trained

    moved = 0
    for job in todo:
        if job.kind != "train" or is_trained(job.args["run"]):
            continue
        name = Path(job.args["run"]).name
        reason = "its run was trained again: the checkpoint these cells measured is gone"
        n = matrix.store.supersede(name, reason)
        if n:
            console.print(
                f"{name}: {n} cells measured a training whose checkpoint is gone; "
                "they move to superseded in bench.json and are measured again"
            )
        moved += n
    return moved


def _schedule(todo: list[Job], backend, matrix: Matrix) -> dict[str, str]:
    """Submit each job once its needs have finished (in plan order, at most backend.slots at a
    time); a job whose need failed fails with that error. Returns the failed jobs' errors."""
    pending = list(todo)
    running: dict = {}
    succeeded: set[str] = set()
    keys = {j.key for j in todo}  # a need outside them has finished in an earlier session
    failed: dict[str, str] = {}
    while pending or running:
        for job in list(pending):
            broken = [n for n in job.needs if n in failed]
            if broken:
                pending.remove(job)
                failed[job.key] = f"needs {broken[0]}, which failed: {failed[broken[0]]}"
                matrix.failed_job(job, failed[job.key])
            elif len(running) < backend.slots and all(
                n in succeeded or n not in keys for n in job.needs
            ):
                pending.remove(job)
                running[backend.submit(job)] = job
        if not running:
            break
        for handle in backend.wait(list(running)):
            job = running.pop(handle)
            try:
                result = backend.result(handle)
            except Exception as exc:  # recorded; the rest goes on
                failed[job.key] = describe(exc)
                matrix.failed_job(job, failed[job.key])
                continue
            succeeded.add(job.key)
            matrix.finished_job(job, result)
    return failed
