"""Where jobs run: inline (one at a time, in this process), a local process pool, or Ray.

Each backend has `slots` (how many jobs may run at once; Ray's scheduler decides for itself),
`submit(job) -> handle`, `wait(handles) -> finished handles` and `result(handle)` (the job's
dict, or the job's exception raised here). No scheduling of our own beyond "submit what is ready".
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os

from fastdp.bench.jobs import Job, run_job
from fastdp.errors import FastDPError


class InlineBackend:
    """Runs each job when submitted, in this process (workers == 1; tests, debugging)."""

    slots = 1

    def submit(self, job: Job) -> cf.Future:
        future: cf.Future = cf.Future()
        try:
            future.set_result(run_job(job))
        except Exception as exc:  # recorded in the cell; the bench goes on
            future.set_exception(exc)
        return future

    def wait(self, handles: list) -> list:
        return list(handles)

    def result(self, handle):
        return handle.result()

    def close(self) -> None:
        pass


class PoolBackend:
    """A local pool of `workers` spawned processes (no fork: torch and MuJoCo are threaded)."""

    def __init__(self, workers: int):
        self.slots = workers
        context = multiprocessing.get_context("spawn")
        self._pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=context)

    def submit(self, job: Job) -> cf.Future:
        return self._pool.submit(run_job, job)

    def wait(self, handles: list) -> list:
        done, _ = cf.wait(handles, return_when=cf.FIRST_COMPLETED)
        return list(done)

    def result(self, handle):
        return handle.result()

    def close(self) -> None:
        self._pool.shutdown(cancel_futures=True)


class RayBackend:
    """Each job a Ray task asking for its CPUs (and GPUs); `address` None starts a local Ray
    (or uses the one this process already started), else connects to that cluster."""

    slots = 1 << 30  # Ray queues tasks by their resources

    def __init__(self, address: str | None = None):
        try:
            import ray
        except ImportError as exc:
            raise FastDPError("--ray needs Ray: pip install 'fastdp[ray]'") from exc
        self._ray = ray
        if not ray.is_initialized():
            ray.init(address=address, log_to_driver=False)
        self._remote = ray.remote(max_retries=0)(run_job)

    def submit(self, job: Job):
        options = {"num_cpus": job.cpus, "num_gpus": job.gpus}
        return self._remote.options(**options).remote(job)

    def wait(self, handles: list) -> list:
        done, _ = self._ray.wait(list(handles), num_returns=1)
        return done

    def result(self, handle):
        try:
            return self._ray.get(handle)
        except self._ray.exceptions.RayTaskError as exc:
            cause = getattr(exc, "cause", None)
            raise (cause if isinstance(cause, BaseException) else exc) from None

    def close(self) -> None:
        pass


def make_backend(workers: int | None, ray_address: str | None, use_ray: bool):
    """The backend the CLI's --workers / --ray ask for (workers None: the machine's size)."""
    if use_ray:
        return RayBackend(ray_address)
    workers = default_workers() if workers is None else workers
    if workers < 1:
        raise FastDPError(f"--workers must be at least 1, got {workers}")
    return InlineBackend() if workers == 1 else PoolBackend(workers)


def default_workers(cpus_per_job: int = 2) -> int:
    """One job per `cpus_per_job` cores (training and evaluation use two threads each)."""
    return max(1, (os.cpu_count() or 1) // cpus_per_job)
