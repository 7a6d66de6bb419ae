"""Helpers shared by the test files: DP3-layout zarr files and the console entry point."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

import numcodecs
import numpy as np
import pytest
import zarr


def write_dp3_zarr(
    path: str | Path,
    episodes: Sequence[dict[str, np.ndarray]],
    zarr_format: int = 2,
    compress_ends: bool = True,
    extra: dict[str, np.ndarray] | None = None,
) -> Path:
    """A replay buffer written straight with zarr's API in DP3's layout (as DP3's code writes it).

    Args:
        episodes: one dict per episode, key -> (T, ...) array; every key becomes `data/<key>`
            (float arrays stored as float32, others as they are), chunks of 100 steps, Blosc zstd.
        compress_ends: store `meta/episode_ends` with the same compressor (else zarr's default).
        extra: further `data/<key>` arrays written with zarr's defaults (keys fastdp ignores).
    """
    root = zarr.open_group(str(path), mode="w", zarr_format=zarr_format)
    data, meta = root.create_group("data"), root.create_group("meta")
    if zarr_format == 2:
        compressor = numcodecs.Blosc(cname="zstd", clevel=3, shuffle=numcodecs.Blosc.SHUFFLE)
    else:
        compressor = zarr.codecs.BloscCodec(cname="zstd", clevel=3, shuffle="shuffle")
    for key in episodes[0]:
        value = np.concatenate([episode[key] for episode in episodes])
        if np.issubdtype(value.dtype, np.floating):
            value = value.astype(np.float32)
        array = data.create_array(
            key, shape=value.shape, chunks=(100, *value.shape[1:]), dtype=value.dtype,
            compressors=compressor,
        )  # fmt: skip
        array[:] = value
    for key, value in (extra or {}).items():
        data.create_array(key, shape=value.shape, dtype=value.dtype)[:] = value
    ends = np.cumsum([len(next(iter(episode.values()))) for episode in episodes]).astype(np.int64)
    kwargs = {"compressors": compressor} if compress_ends else {}
    meta.create_array("episode_ends", shape=ends.shape, dtype="int64", **kwargs)[:] = ends
    return Path(path)


def run_cli(monkeypatch, capsys, *args) -> tuple[int, str, str]:
    """Run the console-script entry `fastdp ARGS` in-process: (exit code, stdout, stderr).

    The entry turns a FastDPError into one line on stderr and exit code 2; it always exits.
    """
    from fastdp.cli.main import main

    monkeypatch.setattr(sys, "argv", ["fastdp", *map(str, args)])
    with pytest.raises(SystemExit) as exit_info:
        main()
    captured = capsys.readouterr()
    return exit_info.value.code, captured.out, captured.err
