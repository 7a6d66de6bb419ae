"""`OnnxPolicy`: run an exported fastdp policy with numpy and onnxruntime only (no torch).

An export (`fastdp export RUN --out policy.onnx`) writes the cold-start graph to `policy.onnx` and,
when the policy warm-starts, the warm-start graph to `policy.warm.onnx` beside it (see
docs/deployment.md). Both graphs take the observation history in environment units and return the
action chunk in environment units; normalization, encoder and the fixed DDIM schedule are inside.
An export made with `--fused-scan` also needs fastdp's custom-op library, built from `fastdp_ops.c`
and registered with the session when the file uses the ops (fastdp/deploy/ops/__init__.py).

Two ways to drive it:

- `policy.act(obs) -> action` once per env step: keeps the observation history (the first
  observation repeated at reset), the action queue (replans every `n_action_steps` steps) and the
  warm-start prior, with seeded numpy noise;
- `policy(obs, prior, noise, prior_mask=None) -> chunk` on batches: the chunk-level runner callable
  of docs/architecture.md, the same contract as `fastdp.policy.TorchChunkPolicy`.
"""

from __future__ import annotations

import hashlib
import os
import platform
import warnings
from collections import deque
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from fastdp.deploy.ops import fastdp_cache_dir, library_path, stock_graph_path, uses_scan_op
from fastdp.deploy.prior import warm_start_prior
from fastdp.errors import FastDPError

METADATA_FORMAT = "fastdp.onnx_policy/1"
OBS_KEYS = ("point_cloud", "agent_pos")


class OnnxInputError(FastDPError, ValueError):
    """Input that does not fit the exported graph (both a ValueError and a FastDPError)."""


class StockFallbackWarning(UserWarning):
    """A fused export runs its stock-op twin: the custom-op library could not be built here."""


def _run(session: ort.InferenceSession, feeds: dict[str, np.ndarray], path: Path) -> np.ndarray:
    """The graph's actions; FastDPError when onnxruntime or a custom op refuses, or the actions
    are not all finite (a corrupt file: a robot must get an error, never a NaN)."""
    try:
        actions = session.run(["actions"], feeds)[0]
    except Exception as exc:  # onnxruntime's own types: Fail, InvalidArgument, RuntimeException
        first = (str(exc).strip().splitlines() or ["no message"])[0]
        raise FastDPError(f"{path.name} failed to run: {first}") from exc
    if not np.isfinite(actions).all():
        raise FastDPError(
            f"{path.name} returned non-finite actions for finite inputs: the file is corrupt"
        )
    return actions


def _choose_graphs(path: Path) -> tuple[Path, bool]:
    """The graph to run for the export at `path`, and whether it is the stock-op fallback: a
    fused export whose op library cannot be built here runs its `.stock.onnx` twin (one
    warning); an export without a twin (older ones) raises the build error."""
    if not path.is_file() or not uses_scan_op(path):
        return path, False
    try:
        library_path()
        return path, False
    except FastDPError as exc:
        stock = stock_graph_path(path)
        if not stock.is_file():
            raise
        warnings.warn(
            f"{exc}; running the stock-op graph {stock.name} instead (same actions, slower)",
            StockFallbackWarning,
            stacklevel=3,
        )
        return stock, True


def warm_graph_path(path: str | Path) -> Path:
    """Where the warm-start graph of the export at `path` lives: `x.onnx` -> `x.warm.onnx`."""
    path = Path(path)
    stem = path.name[: -len(".onnx")] if path.name.endswith(".onnx") else path.name
    return path.with_name(f"{stem}.warm.onnx")


def read_metadata(path: str | Path) -> dict[str, str]:
    """The fastdp metadata_props of an exported graph (FastDPError if it is not a fastdp export)."""
    session = _open_session(Path(path), _session_options(1, optimize=False), None)
    return _check_metadata(session, Path(path))


def _check_metadata(session: ort.InferenceSession, path: Path) -> dict[str, str]:
    meta = dict(session.get_modelmeta().custom_metadata_map)
    if meta.get("format") != METADATA_FORMAT:
        raise FastDPError(f"{path} is not a fastdp policy export (no '{METADATA_FORMAT}' metadata)")
    return meta


def _session_options(threads: int, optimize: bool = True) -> ort.SessionOptions:
    """Few, fused nodes run back to back: one thread, sequential, every graph optimization."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = (
        ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if optimize
        else ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    )
    options.log_severity_level = 3  # onnxruntime warnings are not actionable for users
    if threads == 1:  # no pool to keep awake: a spinning worker only steals the env's core
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return options


def _open_session(
    path: Path, options: ort.SessionOptions, providers: Sequence[str] | None
) -> ort.InferenceSession:
    if not path.is_file():
        raise FastDPError(f"no ONNX policy at {path}")
    if uses_scan_op(path):  # an export with --fused-scan: register the custom op's library
        options.register_custom_ops_library(str(library_path()))
    try:
        return ort.InferenceSession(
            str(path), options, providers=list(providers or ["CPUExecutionProvider"])
        )
    except Exception as exc:  # onnxruntime raises its own exception types for unreadable models
        first = (str(exc).strip().splitlines() or ["no message"])[0]  # one line for the CLI
        raise FastDPError(f"{path} is not a loadable ONNX model ({first})") from exc


def _cached_session(
    path: Path,
    threads: int,
    providers: Sequence[str] | None,
    cache_dir: Path | None,
) -> tuple[ort.InferenceSession, Path | None]:
    """A session on `path`; with a cache dir, the ORT-optimized graph is saved once and reused.

    The cache key is the model's bytes, the onnxruntime version, the providers and the CPU, since
    an `ORT_ENABLE_ALL` graph may hold layout choices specific to the hardware it was made on.
    """
    if cache_dir is None:
        return _open_session(path, _session_options(threads), providers), None
    if not path.is_file():
        raise FastDPError(f"no ONNX policy at {path}")
    digest = hashlib.sha256(path.read_bytes())
    digest.update(
        f"{ort.__version__}|{providers}|{platform.machine()}|{platform.processor()}".encode()
    )
    cached = cache_dir / f"{digest.hexdigest()[:24]}.onnx"
    if cached.is_file():
        try:
            return _open_session(cached, _session_options(threads), providers), cached
        except FastDPError:
            cached.unlink(missing_ok=True)  # a truncated cache file: rebuild it below
    options = _session_options(threads)
    try:
        cache_dir.mkdir(parents=True, exist_ok=True)
        partial = cached.with_suffix(f".{os.getpid()}.partial")
        options.optimized_model_filepath = str(partial)
        session = _open_session(path, options, providers)
        os.replace(partial, cached)  # atomic: a crash never leaves a half-written cache entry
        return session, cached
    except OSError:  # read-only or full disk on the robot: run without the cache
        return _open_session(path, _session_options(threads), providers), None


class OnnxPolicy:
    """An exported fastdp policy: per-step `act(obs)` and the chunk-level runner call.

    Args:
        path: the exported `.onnx` file (its `.warm.onnx` sibling is loaded when present).
        providers: onnxruntime execution providers (default: CPU).
        threads: intra-op threads (1 is fastest for batch 1 on small CPUs; see deployment.md).
        seed: seed of the numpy noise generator that `act` and calls without `noise` use.
        warmup: warm-start from the prior after the first chunk; None = as exported.
        cache_dir: where ORT-optimized graphs are cached (None: no cache; default under
            `~/.cache/fastdp/onnxruntime`).
    """

    def __init__(
        self,
        path: str | Path,
        providers: Sequence[str] | None = None,
        threads: int = 1,
        seed: int = 0,
        warmup: bool | None = None,
        cache_dir: str | Path | None = "default",
    ) -> None:
        self.path = Path(path)
        cache = fastdp_cache_dir("onnxruntime") if cache_dir == "default" else cache_dir
        cache = Path(cache) if cache is not None else None
        # graph_path: what runs (the stock-op twin when the fused ops cannot be built here)
        self.graph_path, self.stock_fallback = _choose_graphs(self.path)
        self._cold, cold_cached = _cached_session(self.graph_path, threads, providers, cache)
        self.optimized_paths: dict[str, Path] = {"cold": cold_cached} if cold_cached else {}
        self.metadata = _check_metadata(self._cold, self.path)
        meta = self.metadata
        self.task = meta.get("task") or None
        self.backbone = meta["backbone"]
        self.n_obs_steps = int(meta["n_obs_steps"])
        self.horizon = int(meta["horizon"])
        self.n_action_steps = int(meta["n_action_steps"])
        self.action_dim = int(meta["action_dim"])
        self.agent_pos_dim = int(meta["agent_pos_dim"])
        self.num_points = int(meta["num_points"])
        self.point_dim = int(meta["point_dim"])
        self.num_steps = int(meta["steps"])
        self.warmup_steps = int(meta["warmup_steps"])
        self.warmup_prior = meta["warmup_prior"]
        self.warmup_start = meta.get("warmup_start", "matched")
        self.warmup_start_timestep = int(meta.get("warmup_start_timestep", -1))
        self.warmup_std = float(meta.get("warmup_std", "nan"))
        exported_warm = meta["warmup"] == "true"
        if warmup and not exported_warm:
            raise FastDPError(f"{self.path} was exported without a warm-start graph (--no-warmup)")
        self.warmup = exported_warm if warmup is None else bool(warmup)
        self._warm = None
        if exported_warm:
            warm_path = warm_graph_path(self.path)
            if not warm_path.is_file():
                raise FastDPError(
                    f"warm-start graph {warm_path.name} is missing beside {self.path.name}; "
                    "copy both files of the export"
                )
            if self.stock_fallback:
                warm_path = stock_graph_path(warm_path)
            self._warm, warm_cached = _cached_session(warm_path, threads, providers, cache)
            if warm_cached:
                self.optimized_paths["warm"] = warm_cached
        self.reset(seed)

    # ----------------------------------------------------------------- chunk-level runner call

    def __call__(
        self,
        obs: Mapping[str, Any],
        prior: np.ndarray | None = None,
        noise: np.ndarray | None = None,
        prior_mask: np.ndarray | None = None,
    ) -> np.ndarray:
        """Action chunks (B, T_p, A) in environment units.

        obs: `point_cloud` (B, T_o, N, C) and `agent_pos` (B, T_o, D), environment units;
        prior: (B, T_p, A) warm-start prior in environment units, or None for a cold start;
        noise: (B, T_p, A) initial Gaussian noise (None: drawn from this policy's generator);
        prior_mask: (B,) bool, which rows of `prior` are real (the others start cold).
        """
        point_cloud, agent_pos = self._check_obs(obs)
        batch = point_cloud.shape[0]
        chunk_shape = (batch, self.horizon, self.action_dim)
        if noise is None:
            noise = self._rng.standard_normal(chunk_shape, dtype=np.float32)
        noise = _as_float32("noise", noise, chunk_shape)
        feeds = {"point_cloud": point_cloud, "agent_pos": agent_pos, "noise": noise}
        cold, warm = self.graph_path, warm_graph_path(self.path)
        warm = stock_graph_path(warm) if self.stock_fallback else warm
        if prior is None or not self.warmup:
            return _run(self._cold, feeds, cold)
        prior = _as_float32("prior", prior, chunk_shape)
        if prior_mask is None:
            return _run(self._warm, {**feeds, "prior": prior}, warm)
        mask = np.asarray(prior_mask)
        if mask.shape != (batch,) or mask.dtype != np.bool_:
            raise OnnxInputError(f"prior_mask must be a bool array of shape ({batch},)")
        out = np.empty(chunk_shape, dtype=np.float32)
        if mask.any():
            rows = {k: v[mask] for k, v in feeds.items()}
            out[mask] = _run(self._warm, {**rows, "prior": prior[mask]}, warm)
        if not mask.all():
            rows = {k: v[~mask] for k, v in feeds.items()}
            out[~mask] = _run(self._cold, rows, cold)
        return out

    def _check_obs(self, obs: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        if not isinstance(obs, Mapping):
            raise OnnxInputError(f"obs must be a dict with keys {OBS_KEYS}, got {type(obs)}")
        missing = [k for k in OBS_KEYS if k not in obs]
        if missing:
            raise OnnxInputError(f"obs is missing {missing} (it has {sorted(obs)})")
        T_o = self.n_obs_steps
        pc = np.asarray(obs["point_cloud"])
        batch = pc.shape[0] if pc.ndim == 4 else -1
        point_cloud = _as_float32(
            "point_cloud", pc, (batch, T_o, self.num_points, self.point_dim), "(B, T_o, N, C)"
        )
        agent_pos = _as_float32(
            "agent_pos", obs["agent_pos"], (batch, T_o, self.agent_pos_dim), "(B, T_o, D)"
        )
        return point_cloud, agent_pos

    # ----------------------------------------------------------------- per-step control loop

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode: empty history, queue and prior; reseed the noise if `seed` given."""
        if seed is not None or not hasattr(self, "_rng"):
            self._rng = np.random.default_rng(seed)
        self._history: deque[dict[str, np.ndarray]] = deque(maxlen=self.n_obs_steps)
        self._queue: deque[np.ndarray] = deque()
        self._executed: list[np.ndarray] = []  # actions handed out since reset, each (A,)
        self._last_chunk: np.ndarray | None = None  # (T_p, A)
        self._last_chunk_executed = 0
        self.n_replans = 0

    def act(self, obs: Mapping[str, Any]) -> np.ndarray:
        """The action (A,) for this env step; replans when the queue of `n_action_steps` is empty.

        obs: one env step's observation: `point_cloud` (N, C) and `agent_pos` (D,).
        """
        step = self._check_step_obs(obs)
        if not self._history:  # reset: the first observation fills the whole history
            self._history.extend([step] * self.n_obs_steps)
        else:
            self._history.append(step)
        if not self._queue:
            self._replan()
        action = self._queue.popleft()
        self._executed.append(action)
        self._last_chunk_executed += 1
        return action.copy()

    def _replan(self) -> None:
        stacked = {k: np.stack([h[k] for h in self._history])[None] for k in OBS_KEYS}
        prior = self.prior()
        noise = self._rng.standard_normal((1, self.horizon, self.action_dim), dtype=np.float32)
        chunk = self(stacked, None if prior is None else prior[None], noise)[0]  # (T_p, A)
        self._last_chunk, self._last_chunk_executed = chunk, 0
        self._queue.extend(chunk[: self.n_action_steps])
        self.n_replans += 1

    def prior(self) -> np.ndarray | None:
        """The warm-start prior (T_p, A) for the next chunk; None (cold) for the first chunk.

        The rule of `fastdp.deploy.prior` (the eval runner's too), over the actions handed out.
        """
        if not self.warmup:
            return None
        return warm_start_prior(
            self.warmup_prior,
            self._executed,
            self._last_chunk,
            self._last_chunk_executed,
            self.horizon,
        )

    def _check_step_obs(self, obs: Mapping[str, Any]) -> dict[str, np.ndarray]:
        if not isinstance(obs, Mapping):
            raise OnnxInputError(f"obs must be a dict with keys {OBS_KEYS}, got {type(obs)}")
        missing = [k for k in OBS_KEYS if k not in obs]
        if missing:
            raise OnnxInputError(f"obs is missing {missing} (it has {sorted(obs)})")
        return {
            "point_cloud": _as_float32(
                "point_cloud", obs["point_cloud"], (self.num_points, self.point_dim), "(N, C)"
            ),
            "agent_pos": _as_float32("agent_pos", obs["agent_pos"], (self.agent_pos_dim,), "(D,)"),
        }

    def __repr__(self) -> str:
        return (
            f"OnnxPolicy({str(self.path)!r}, backbone={self.backbone}, task={self.task}, "
            f"T_o={self.n_obs_steps}, T_p={self.horizon}, T_a={self.n_action_steps}, "
            f"steps={self.num_steps}, warmup={self.warmup})"
        )


def _as_float32(
    name: str, value: Any, shape: tuple[int, ...], layout: str | None = None
) -> np.ndarray:
    """`value` as a C-contiguous float32 array of `shape` (-1 = any size >= 1), all finite."""
    try:
        array = np.asarray(value)
    except Exception as exc:  # ragged lists and the like
        raise OnnxInputError(f"{name} is not an array ({exc})") from exc
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise OnnxInputError(f"{name} must be numeric, got dtype {array.dtype}")
    fits = array.ndim == len(shape) and all(
        want == got or (want == -1 and got >= 1)
        for want, got in zip(shape, array.shape, strict=True)
    )
    if not fits:
        want = "x".join("B" if s == -1 else str(s) for s in shape)
        hint = f" {layout}" if layout else ""
        raise OnnxInputError(f"{name} must have shape {want}{hint}, got {tuple(array.shape)}")
    array = np.ascontiguousarray(array, dtype=np.float32)
    if not np.isfinite(array).all():
        bad = int(array.size - np.isfinite(array).sum())
        raise OnnxInputError(f"{name} contains {bad} NaN or inf value(s)")
    return array
