"""A zarr replay buffer in DP3's layout: `data/<key>` arrays over time steps, `meta/episode_ends`.

Written as zarr format 2 (what DP3 writes, so DP3 code reads ours and we read theirs); format 3
stores open too. Episodes are appended one at a time and become visible only when
`meta/episode_ends` is extended, which happens after all data arrays are written, so an interrupted
append leaves the buffer as it was before (the stray tail is ignored and overwritten next time).
"""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numcodecs
import numpy as np
import zarr

import fastdp
from fastdp.errors import FastDPError

CHUNK_STEPS = 100  # DP3's time-axis chunk length
# Keys that DP3's layout stores as float32 whatever the caller hands in.
FLOAT32_KEYS = ("point_cloud", "state", "action")


def _blosc_v2() -> numcodecs.Blosc:
    return numcodecs.Blosc(cname="zstd", clevel=3, shuffle=numcodecs.Blosc.SHUFFLE)


def _blosc_v3() -> Any:
    return zarr.codecs.BloscCodec(cname="zstd", clevel=3, shuffle="shuffle")


def _is_zarr_dir(path: Path) -> bool:
    return path.is_dir() and ((path / ".zgroup").is_file() or (path / "zarr.json").is_file())


def _jsonable(value: Any) -> Any:
    """Attributes must be JSON: turn numpy scalars/arrays and tuples into plain Python."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, Path):
        return str(value)
    return value


@contextlib.contextmanager
def zarr_read_errors(path: Path, what: str) -> Iterator[None]:
    """Turn a zarr/codec failure while reading `what` into one clear line."""
    try:
        yield
    except FastDPError:
        raise
    except Exception as exc:  # zarr, numcodecs and json raise many unrelated types
        detail = str(exc).splitlines()[0] if str(exc) else ""
        raise FastDPError(
            f"{path}: {what} is corrupt or unreadable ({type(exc).__name__}: {detail})"
        ) from exc


class ReplayBuffer:
    """Episodes of equal-rate arrays in one zarr group (DP3 layout); see docs/data.md."""

    def __init__(self, root: zarr.Group, path: Path, mode: str) -> None:
        self._root = root
        self.path = path
        self.mode = mode
        self._episode_ends = self._read_episode_ends()
        self._check_lengths()

    # ----------------------------------------------------------------- construction

    @classmethod
    def create(
        cls, path: str | Path, attrs: dict | None = None, overwrite: bool = False
    ) -> ReplayBuffer:
        """Make an empty buffer at `path` (zarr format 2); FastDPError if it exists."""
        path = Path(path)
        if path.exists() or path.is_symlink():
            if not overwrite:
                raise FastDPError(f"{path} already exists (pass --overwrite to replace it)")
            if path.is_dir() and not _is_zarr_dir(path) and any(path.iterdir()):
                raise FastDPError(
                    f"{path} is a non-empty directory that is not a zarr dataset; "
                    "refusing to overwrite it"
                )
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path)
            else:
                path.unlink()
        path.parent.mkdir(parents=True, exist_ok=True)
        root = zarr.open_group(str(path), mode="w", zarr_format=2)
        root.require_group("data")
        meta = root.require_group("meta")
        meta.create_array(
            "episode_ends",
            shape=(0,),
            chunks=(10_000,),
            dtype="int64",
            compressors=_blosc_v2(),
            fill_value=0,
        )
        root.update_attributes(_jsonable({**(attrs or {}), "fastdp_version": fastdp.__version__}))
        return cls(root, path, "a")

    @classmethod
    def open(cls, path: str | Path, mode: str = "r") -> ReplayBuffer:
        """Open an existing buffer (zarr format 2 or 3); mode "r" or "a" (append)."""
        if mode not in ("r", "a"):
            raise ValueError(f"mode must be 'r' or 'a', not {mode!r}")
        path = Path(path)
        if not path.exists():
            raise FastDPError(f"no dataset at {path} (path does not exist)")
        if not _is_zarr_dir(path):
            raise FastDPError(
                f"{path} is not a zarr dataset (expected a directory with .zgroup or zarr.json)"
            )
        with zarr_read_errors(path, "the zarr group metadata"):
            root = zarr.open_group(str(path), mode="r" if mode == "r" else "r+")
        for group in ("data", "meta"):
            if group not in root or not isinstance(root[group], zarr.Group):
                raise FastDPError(f"{path} has no '{group}' group; not a replay buffer")
        return cls(root, path, mode)

    # ----------------------------------------------------------------- validation

    def _read_episode_ends(self) -> np.ndarray:
        meta = self._root["meta"]
        if "episode_ends" not in meta:
            raise FastDPError(f"{self.path} has no meta/episode_ends; not a replay buffer")
        with zarr_read_errors(self.path, "meta/episode_ends"):
            ends = np.asarray(meta["episode_ends"][:])
        if ends.ndim != 1 or not np.issubdtype(ends.dtype, np.integer):
            raise FastDPError(
                f"{self.path}: meta/episode_ends must be a 1-D integer array, "
                f"got shape {ends.shape} dtype {ends.dtype}"
            )
        ends = ends.astype(np.int64)
        # An append interrupted between resizing episode_ends and writing its new entry leaves
        # the fill value 0 as the last entry: that episode never finished.
        if len(ends) and ends[-1] == 0:
            ends = ends[:-1]
        if np.any(np.diff(ends) <= 0) or (len(ends) and ends[0] <= 0):
            raise FastDPError(f"{self.path}: meta/episode_ends is not strictly increasing")
        return ends

    def _check_lengths(self) -> None:
        n_steps = self.n_steps
        for key in self.keys():
            with zarr_read_errors(self.path, f"data/{key} metadata"):
                length = self._root["data"][key].shape[0]
            if length < n_steps:
                raise FastDPError(
                    f"{self.path}: meta/episode_ends says {n_steps} steps but data/{key} "
                    f"has only {length}"
                )

    def require_keys(self, keys: Sequence[str]) -> None:
        """FastDPError naming the first of `keys` that is not a data array."""
        present = self.keys()
        for key in keys:
            if key not in present:
                raise FastDPError(
                    f"{self.path} has no data/{key} (it has: {', '.join(present) or 'nothing'})"
                )

    # ----------------------------------------------------------------- reading

    @property
    def episode_ends(self) -> np.ndarray:
        """(E,) int64 cumulative exclusive end step of each complete episode."""
        return self._episode_ends.copy()

    @property
    def n_episodes(self) -> int:
        return len(self._episode_ends)

    @property
    def n_steps(self) -> int:
        return int(self._episode_ends[-1]) if len(self._episode_ends) else 0

    @property
    def episode_lengths(self) -> np.ndarray:
        return np.diff(self._episode_ends, prepend=0)

    @property
    def zarr_format(self) -> int:
        return int(self._root.metadata.zarr_format)

    @property
    def attrs(self) -> dict:
        """Provenance attributes (task, camera, num_points, seed, expert, fastdp_version, ...)."""
        return dict(self._root.attrs)

    def keys(self) -> list[str]:
        """Names of the data arrays (e.g. action, point_cloud, state)."""
        try:
            return sorted(name for name, _ in self._root["data"].arrays())
        except Exception:  # a member's metadata is broken: name that member in the error
            for member in sorted(p for p in (self.path / "data").iterdir() if p.is_dir()):
                with zarr_read_errors(self.path, f"data/{member.name} metadata"):
                    zarr.open(str(member), mode="r")
            with zarr_read_errors(self.path, "the data group"):
                return sorted(name for name, _ in self._root["data"].arrays())

    def array(self, key: str) -> zarr.Array:
        """The zarr array behind data/<key> (for chunks, codecs; includes any stray tail)."""
        self.require_keys([key])
        with zarr_read_errors(self.path, f"data/{key} metadata"):
            return self._root["data"][key]

    def meta_array(self, key: str) -> zarr.Array:
        """The zarr array behind meta/<key> (e.g. episode_ends)."""
        return self._root["meta"][key]

    def __contains__(self, key: str) -> bool:
        return key in self.keys()

    def __getitem__(self, key: str) -> np.ndarray:
        """All complete steps of data/<key> as one numpy array (loads it)."""
        array = self.array(key)
        with zarr_read_errors(self.path, f"data/{key}"):
            return np.asarray(array[: self.n_steps])

    def get_episode(self, index: int) -> dict[str, np.ndarray]:
        """Every data array of episode `index` (negative counts from the end)."""
        if not -self.n_episodes <= index < self.n_episodes:
            raise FastDPError(
                f"episode {index} out of range: {self.path} has {self.n_episodes} episodes"
            )
        index %= self.n_episodes
        start = int(self._episode_ends[index - 1]) if index > 0 else 0
        end = int(self._episode_ends[index])
        episode = {}
        for key in self.keys():
            with zarr_read_errors(self.path, f"data/{key}"):
                episode[key] = np.asarray(self._root["data"][key][start:end])
        return episode

    def get_step(self, key: str, step: int) -> np.ndarray:
        """One time step of data/<key> without loading the whole array."""
        if not 0 <= step < self.n_steps:
            raise FastDPError(f"step {step} out of range: {self.path} has {self.n_steps} steps")
        array = self.array(key)
        with zarr_read_errors(self.path, f"data/{key}"):
            return np.asarray(array[step])

    # ----------------------------------------------------------------- writing

    def _require_writable(self) -> None:
        if self.mode == "r":
            raise FastDPError(f"{self.path} is open read-only; open it with mode='a' to append")

    def update_attrs(self, attrs: dict) -> None:
        """Merge `attrs` into the provenance attributes, in one write of the attributes file.

        (`zarr.Group.attrs.update` writes the file once per key, so a kill between two keys would
        leave, say, a new `episode_attempts` beside an old `next_attempt`.)
        """
        self._require_writable()
        self._root.update_attributes(_jsonable(attrs))

    def _new_array(self, key: str, value: np.ndarray) -> zarr.Array:
        compressor = _blosc_v2() if self.zarr_format == 2 else _blosc_v3()
        return self._root["data"].create_array(
            key,
            shape=(0, *value.shape[1:]),
            chunks=(CHUNK_STEPS, *value.shape[1:]),
            dtype=value.dtype,
            compressors=compressor,
            overwrite=True,
        )

    def _validate_episode(self, episode: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if not episode:
            raise FastDPError("cannot append an empty episode (no arrays)")
        arrays = {}
        for key, value in episode.items():
            value = np.asarray(value)
            if key in FLOAT32_KEYS and value.dtype != np.float32:
                value = value.astype(np.float32)
            if value.ndim == 0:
                raise FastDPError(f"episode array '{key}' needs a leading time axis")
            arrays[key] = value
        lengths = {key: len(value) for key, value in arrays.items()}
        if len(set(lengths.values())) != 1:
            raise FastDPError(f"episode arrays differ in length: {lengths}")
        if next(iter(lengths.values())) == 0:
            raise FastDPError("cannot append an episode of 0 steps")
        if self.n_episodes > 0:
            existing = set(self.keys())
            if set(arrays) != existing:
                raise FastDPError(
                    f"episode keys {sorted(arrays)} differ from the dataset's {sorted(existing)}"
                )
            for key, value in arrays.items():
                stored = self._root["data"][key]
                if value.shape[1:] != stored.shape[1:]:
                    raise FastDPError(
                        f"episode '{key}' has per-step shape {value.shape[1:]}, "
                        f"the dataset stores {stored.shape[1:]}"
                    )
                if not np.can_cast(value.dtype, stored.dtype, casting="same_kind"):
                    raise FastDPError(
                        f"episode '{key}' has dtype {value.dtype}, the dataset stores "
                        f"{stored.dtype}"
                    )
                arrays[key] = value.astype(stored.dtype, copy=False)
        return arrays

    def append_episode(self, episode: dict[str, np.ndarray]) -> None:
        """Append one episode (same leading length T for every key); atomic, see module doc."""
        self._require_writable()
        arrays = self._validate_episode(episode)
        start = self.n_steps
        end = start + len(next(iter(arrays.values())))
        data = self._root["data"]
        if self.n_episodes == 0:
            # Nothing committed yet: drop arrays a previous interrupted first append left behind.
            for key in self.keys():
                del data[key]
        for key, value in arrays.items():
            array = data[key] if key in data else self._new_array(key, value)
            array.resize((end, *array.shape[1:]))  # also drops any stray tail past `end`
            array[start:end] = value
        # Commit: the episode becomes visible only now.
        ends = self._root["meta"]["episode_ends"]
        ends.resize((self.n_episodes + 1,))
        ends[self.n_episodes] = end
        self._episode_ends = np.append(self._episode_ends, np.int64(end))

    def __repr__(self) -> str:
        return (
            f"ReplayBuffer({str(self.path)!r}, episodes={self.n_episodes}, steps={self.n_steps}, "
            f"keys={self.keys()})"
        )
