"""Import Minari datasets (the D4RL Adroit demonstrations) into a fastdp zarr by state replay.

A Minari Adroit dataset stores, per step, the env's state vector observation, the action and, in
`infos["state"]`, the simulator state (`qpos`, `qvel` and the task's scene parameters such as the
door position). Point clouds were never recorded, so each step's recorded state is restored in
the fastdp Adroit env and the point cloud and `agent_pos` are rendered from it. A restore is
checked against the recording: the joint part of the env's observation must match at every step
and the whole observation at the first step (later site positions in a recording lag one
physics substep, see `fastdp.envs.adroit.AdroitTask.joint_obs`). Episodes that fail the check
are reported and skipped. Nothing is ever downloaded.

Step t of the output holds the observation before action t and action t, as DP3's files do.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fastdp.data.replay_buffer import ReplayBuffer
from fastdp.envs import NUM_POINTS, get_task, make_env
from fastdp.envs.adroit import (
    ADROIT_TASKS,
    INSTALL_HINT,
    AdroitTask,
    adroit_agent_pos,
    adroit_task,
)
from fastdp.errors import FastDPError

RESTORE_TOLERANCE = 1e-4  # max abs difference of a restored observation from the recorded one


@dataclass
class EpisodeOutcome:
    """What happened to one source episode: status is "kept", "failed" or "unrestorable"."""

    source_id: int
    status: str
    steps: int
    success: bool
    reason: str = ""
    max_obs_error: float = 0.0


@dataclass
class ImportResult:
    """Summary of one import."""

    path: Path
    dataset_id: str
    n_read: int = 0
    n_kept: int = 0
    n_steps: int = 0
    n_failed: int = 0  # unsuccessful episodes left out (only_success)
    unrestorable: list[EpisodeOutcome] = field(default_factory=list)
    max_obs_error: float = 0.0  # over the kept episodes


class EpisodeRestoreError(Exception):
    """A recorded episode cannot be reproduced in the fastdp env (the message says why)."""


# -- finding and checking the source dataset ---------------------------------------------------


def minari_root() -> Path:
    """Minari's local data folder: $MINARI_DATASETS_PATH, else ~/.minari/datasets."""
    root = os.environ.get("MINARI_DATASETS_PATH")
    return Path(root) if root else Path.home() / ".minari" / "datasets"


def resolve_minari_source(source: str) -> Path:
    """The Minari `data` directory (holding metadata.json) of a dataset id or path.

    A path may name the dataset folder (`.../D4RL/door/expert-v2`) or its `data` folder.
    """
    candidates = [Path(source).expanduser()]
    if not Path(source).is_absolute():
        candidates.append(minari_root() / source)
    for base in candidates:
        for data_dir in (base / "data", base):
            if (data_dir / "metadata.json").is_file():
                return data_dir
    if Path(source).expanduser().exists():
        raise FastDPError(f"{source} is not a Minari dataset (no metadata.json in it or in data/)")
    raise FastDPError(
        f"Minari dataset '{source}' is not in the local Minari data folder ({minari_root()}, "
        "set by MINARI_DATASETS_PATH); fastdp never downloads: on a machine with network run "
        f"`minari download {source}` and copy ~/.minari/datasets/{source} to that folder "
        "(or pass the copied folder's path)"
    )


def load_minari_dataset(source: str) -> Any:
    """Open a local Minari dataset (id or path) without downloading; FastDPError if impossible."""
    data_dir = resolve_minari_source(source)
    try:
        from minari import MinariDataset
    except ImportError as exc:
        raise FastDPError(f"importing Minari datasets needs minari: {INSTALL_HINT}") from exc
    try:
        return MinariDataset(data_dir)
    except ImportError as exc:  # the storage back-end (h5py / pyarrow) is missing
        raise FastDPError(
            f"reading {source} needs the '{exc.name or 'h5py'}' package: {INSTALL_HINT}"
        ) from exc
    except Exception as exc:  # minari raises ValueError/AssertionError/KeyError/OSError
        detail = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise FastDPError(f"cannot read Minari dataset {source}: {detail}") from exc


def check_dataset_task(dataset: Any, task: Any, label: str) -> None:
    """FastDPError unless `dataset` was recorded on the task's env with its action size."""
    spec = dataset.env_spec
    env_id = getattr(spec, "id", None)
    if env_id is None:
        raise FastDPError(
            f"{label} records no environment, so it cannot be checked against {task.env_id}"
        )
    if env_id != task.env_id:
        match = next(
            (f"adroit/{t.name}" for t in ADROIT_TASKS.values() if t.env_id == env_id), None
        )
        hint = f"; use --task {match}" if match else ""
        raise FastDPError(
            f"{label} was recorded on {env_id}, not on {task.env_id} (adroit/{task.name}){hint}"
        )
    shape = getattr(dataset.action_space, "shape", None)
    if shape != (task.action_dim,):
        raise FastDPError(
            f"{label} has actions of shape {shape}, adroit/{task.name} takes ({task.action_dim},)"
        )


def episode_states(infos: dict | None, task: Any) -> dict[str, np.ndarray] | None:
    """The recorded simulator states of one episode ({key: (T or T+1, size)}), or None.

    Minari's D4RL datasets keep them in `infos["state"]`; D4RL's own files kept the same keys
    directly in `infos`. Both are accepted.
    """
    if not infos:
        return None
    for source in (infos.get("state"), infos):
        if isinstance(source, dict) and all(key in source for key, _ in task.state_layout):
            return {key: np.asarray(source[key]) for key, _ in task.state_layout}
    return None


def _no_states_message(label: str, task: Any, infos: dict | None) -> str:
    keys = ", ".join(key for key, _ in task.state_layout)
    found = ", ".join(sorted(infos)) if infos else "no infos at all"
    return (
        f"{label} has no recorded simulator states (infos['state'] with {keys}; it has: {found}); "
        "fastdp imports by restoring them, so this dataset cannot be imported"
    )


# -- replaying one episode ---------------------------------------------------------------------


def replay_episode(
    env: Any, task: Any, episode: Any, image: bool = False, tolerance: float = RESTORE_TOLERANCE
) -> tuple[dict[str, np.ndarray], float]:
    """Restore every recorded state of `episode` in `env` (a fastdp Adroit point-cloud env).

    Returns the episode arrays (point_cloud, state, action, full_state[, img]) and the largest
    observation difference seen; raises EpisodeRestoreError when a step does not reproduce.
    """
    states = episode_states(episode.infos, task)
    if states is None:
        raise EpisodeRestoreError("it has no recorded simulator states")
    actions = np.asarray(episode.actions, dtype=np.float32)
    observations = np.asarray(episode.observations, dtype=np.float64)
    n_steps = len(actions)
    if actions.ndim != 2 or n_steps == 0:
        raise EpisodeRestoreError(f"its actions have shape {actions.shape}")
    short = [key for key, value in states.items() if len(value) < n_steps]
    if short or len(observations) < n_steps:
        raise EpisodeRestoreError(f"fewer recorded states than its {n_steps} actions")

    restore = env.get_wrapper_attr("restore")
    state_observation = env.get_wrapper_attr("state_observation")
    full_state = env.get_wrapper_attr("full_state")
    joint_obs = np.asarray(task.joint_obs)
    arrays: dict[str, list[np.ndarray]] = {"point_cloud": [], "state": [], "full_state": []}
    if image:
        arrays["img"] = []
    worst = 0.0
    for t in range(n_steps):
        try:
            restore({key: value[t] for key, value in states.items()})
        except FastDPError as exc:
            raise EpisodeRestoreError(f"step {t}: {exc}") from exc
        except AssertionError as exc:  # gymnasium-robotics' own state-space check
            raise EpisodeRestoreError(f"step {t}: the env rejected the recorded state") from exc
        observed = state_observation()
        recorded = observations[t]
        if observed.shape != recorded.shape:
            raise EpisodeRestoreError(
                f"its observations have shape {recorded.shape}, the env gives {observed.shape}"
            )
        checked = slice(None) if t == 0 else joint_obs  # see the module docstring
        error = float(np.max(np.abs(observed[checked] - recorded[checked])))
        worst = max(worst, error)
        if not error <= tolerance:  # also catches NaN
            raise EpisodeRestoreError(
                f"step {t}: the restored observation differs from the recorded one by "
                f"{error:.3g} (tolerance {tolerance:g})"
            )
        size = env.get_wrapper_attr("render_size")
        rgb = env.get_wrapper_attr("render_rgb")(size, size) if image else None
        arrays["point_cloud"].append(env.get_wrapper_attr("point_cloud")(rgb))
        arrays["state"].append(adroit_agent_pos(env))
        arrays["full_state"].append(full_state())
        if image:
            arrays["img"].append(rgb)
    episode_arrays = {key: np.stack(values) for key, values in arrays.items()}
    episode_arrays["action"] = actions
    return episode_arrays, worst


def episode_success(episode: Any) -> bool | None:
    """Whether any step of the episode reported info["success"]; None when not recorded."""
    infos = episode.infos or {}
    if "success" not in infos:
        return None
    return bool(np.any(np.asarray(infos["success"])))


# -- the import --------------------------------------------------------------------------------


def _episodes(dataset: Any) -> Iterator[Any]:
    return iter(dataset.iterate_episodes())


def import_minari(
    source: str,
    task_id: str,
    out: str | Path,
    episodes: int | None = None,
    only_success: bool = True,
    overwrite: bool = False,
    num_points: int = NUM_POINTS,
    camera: str | None = None,
    image: bool = False,
    seed: int = 0,
    tolerance: float = RESTORE_TOLERANCE,
    on_start: Callable[[int], None] | None = None,
    on_episode: Callable[[EpisodeOutcome], None] | None = None,
) -> ImportResult:
    """Convert Minari dataset `source` (id or path) into a fastdp zarr at `out`.

    Reads episodes in order until `episodes` are kept (all when None); with `only_success`
    unsuccessful episodes are left out. Each episode is appended atomically, so an interrupted
    import leaves a valid dataset of the episodes finished so far. For progress bars,
    `on_start(n)` is called once the input is checked, with the number of episodes to expect,
    and `on_episode` after each source episode.
    """
    spec = get_task(task_id)
    if spec.suite != "adroit":
        raise FastDPError(f"importing Minari datasets supports the adroit tasks, not {spec.id}")
    if episodes is not None and episodes < 1:
        raise FastDPError(f"--episodes must be at least 1, got {episodes}")
    task = adroit_task(spec.name)
    dataset = load_minari_dataset(source)
    _check_source(dataset, task, only_success)

    env = make_env(spec.id, num_points=num_points, camera=camera, image=image, seed=seed)
    attrs = _provenance(spec.id, task, dataset, source, env, num_points, seed, only_success)
    buffer = ReplayBuffer.create(out, attrs=attrs, overwrite=overwrite)
    result = ImportResult(path=Path(out), dataset_id=dataset.id)
    kept_ids: list[int] = []

    def record_provenance() -> None:
        buffer.update_attrs(
            {
                "source_episodes": kept_ids,
                "skipped_unrestorable": [o.source_id for o in result.unrestorable],
            }
        )

    if on_start is not None:
        total = dataset.total_episodes
        on_start(total if episodes is None else min(episodes, total))
    try:
        for episode in _episodes(dataset):
            if episodes is not None and result.n_kept >= episodes:
                break
            outcome, arrays = _import_episode(
                env, task, episode, only_success, seed, image, tolerance, result
            )
            if arrays is not None:
                buffer.append_episode(arrays)
                kept_ids.append(outcome.source_id)
                record_provenance()  # which source episode each stored one is
            if on_episode is not None:
                on_episode(outcome)
    finally:
        record_provenance()
        env.close()
    return result


def _check_source(dataset: Any, task: AdroitTask, only_success: bool) -> None:
    """FastDPError unless the dataset is of `task`, has episodes and records what we need."""
    label = f"Minari dataset {dataset.id}"
    check_dataset_task(dataset, task, label)
    if dataset.total_episodes == 0:
        raise FastDPError(f"{label} has no episodes")
    first = dataset[0]
    if episode_states(first.infos, task) is None:
        raise FastDPError(_no_states_message(label, task, first.infos))
    if only_success and episode_success(first) is None:
        raise FastDPError(
            f"{label} does not record info['success']; pass --keep-failures to import every episode"
        )


def _provenance(
    task_id: str, task: AdroitTask, dataset: Any, source: str, env, num_points, seed, only_success
) -> dict:
    """The attributes of the output dataset: where it came from and how it was rendered."""
    return {
        "task": task_id,
        "source": "minari",
        "source_dataset": dataset.id,
        "source_path": str(resolve_minari_source(source)),
        "env_id": task.env_id,
        "camera": env.get_wrapper_attr("camera"),
        "num_points": num_points,
        "crop": [list(task.crop_low), list(task.crop_high)],
        "render_size": env.get_wrapper_attr("render_size"),
        "sampler": env.get_wrapper_attr("sampler"),
        "agent_pos": "24 hand joint angles (DP3's Adroit agent_pos)",
        "full_state": "qpos, qvel, " + ", ".join(key for key, _ in task.state_layout[2:]),
        "seed": seed,
        "expert": None,
        "only_success": only_success,
    }


def _import_episode(
    env, task: AdroitTask, episode: Any, only_success, seed, image, tolerance, result: ImportResult
) -> tuple[EpisodeOutcome, dict[str, np.ndarray] | None]:
    """Replay one source episode; its outcome (counted in `result`) and arrays if it is kept."""
    result.n_read += 1
    source_id = int(episode.id)
    success = bool(episode_success(episode))
    outcome = EpisodeOutcome(source_id, "kept", len(episode.actions), success)
    if only_success and not success:
        outcome.status = "failed"
        result.n_failed += 1
        return outcome, None
    env.reset(seed=seed + source_id)  # seeds the uniform sampler; the state is restored
    try:
        arrays, outcome.max_obs_error = replay_episode(
            env, task, episode, image=image, tolerance=tolerance
        )
    except EpisodeRestoreError as exc:
        outcome.status, outcome.reason = "unrestorable", str(exc)
        result.unrestorable.append(outcome)
        return outcome, None
    result.n_kept += 1
    result.n_steps += outcome.steps
    result.max_obs_error = max(result.max_obs_error, outcome.max_obs_error)
    return outcome, arrays
