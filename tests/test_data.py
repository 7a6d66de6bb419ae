"""fastdp.data: replay buffer (DP3 layout, atomic appends), sampler windows, normalizer, Dataset."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import zarr
from helpers import write_dp3_zarr

from fastdp.data import LimitsNormalizer, PointCloudDataset, ReplayBuffer, SequenceSampler
from fastdp.data.dataset import split_episodes
from fastdp.errors import FastDPError


def make_episode(length: int, start: int = 0, n_points: int = 16, channels: int = 3) -> dict:
    """Arrays whose values encode the buffer step, so gathered windows can be checked exactly."""
    steps = np.arange(start, start + length, dtype=np.float32)
    return {
        "point_cloud": np.broadcast_to(steps[:, None, None], (length, n_points, channels)).copy(),
        "state": np.stack([steps + 100, -steps], axis=1),  # (T, 2)
        "action": np.stack([steps, steps * 2, steps * 0 + 7], axis=1),  # (T, 3), last constant
    }


def dp3_episodes(lengths, keys=("point_cloud", "state", "action")) -> list[dict]:
    """`make_episode`s laid end to end, so that their values count the buffer's steps."""
    starts = np.cumsum([0, *lengths[:-1]])
    return [
        {k: make_episode(n, int(s))[k] for k in keys} for n, s in zip(lengths, starts, strict=True)
    ]


# ----------------------------------------------------------------------------- sampler


def test_sampler_windows_and_edge_padding_match_hand_computed_reference():
    # Episode 0 = steps 0..4, episode 1 = steps 5..7; T_o = 2, T_p = 3.
    sampler = SequenceSampler(np.array([5, 8]), n_obs_steps=2, horizon=3)
    expected = {  # t: (obs, actions, prior actions, prior_valid)
        0: ([0, 0], [0, 1, 2], [0, 0, 0], False),
        1: ([0, 1], [1, 2, 3], [0, 0, 0], False),
        2: ([1, 2], [2, 3, 4], [0, 0, 1], False),
        3: ([2, 3], [3, 4, 4], [0, 1, 2], True),
        4: ([3, 4], [4, 4, 4], [1, 2, 3], True),
        5: ([5, 5], [5, 6, 7], [5, 5, 5], False),
        6: ([5, 6], [6, 7, 7], [5, 5, 5], False),
        7: ([6, 7], [7, 7, 7], [5, 5, 6], False),
    }
    assert len(sampler) == 8
    np.testing.assert_array_equal(sampler.steps, np.arange(8))
    np.testing.assert_array_equal(sampler.episode_of_sample, [0, 0, 0, 0, 0, 1, 1, 1])
    for t, (obs, act, prior, valid) in expected.items():
        window = sampler.window(t)
        np.testing.assert_array_equal(window["obs"], obs)
        np.testing.assert_array_equal(window["action"], act)
        np.testing.assert_array_equal(window["prior"], prior)
        assert bool(window["prior_valid"]) is valid


def test_sampler_selected_episodes_only():
    sampler = SequenceSampler(np.array([5, 8, 12]), n_obs_steps=3, horizon=2, episodes=[2, 0])
    np.testing.assert_array_equal(sampler.episodes, [0, 2])
    np.testing.assert_array_equal(sampler.steps, [0, 1, 2, 3, 4, 8, 9, 10, 11])
    np.testing.assert_array_equal(sampler.obs_indices[5], [8, 8, 8])  # first step of episode 2
    np.testing.assert_array_equal(sampler.action_indices[8], [11, 11])  # last step
    # no window of episode 2 reaches into episode 1 (steps 5..7)
    for table in (sampler.obs_indices, sampler.action_indices, sampler.prior_indices):
        assert not np.isin(table, [5, 6, 7]).any()


# ----------------------------------------------------------------------------- normalizer


def test_normalizer_maps_limits_to_unit_range_and_round_trips():
    rng = np.random.default_rng(0)
    data = rng.uniform(-3, 5, size=(200, 4)).astype(np.float32)
    data[:, 2] = 0.25  # a constant channel
    norm = LimitsNormalizer.fit({"action": data})
    out = norm.normalize("action", data)
    assert out.dtype == np.float32 and out.shape == data.shape
    np.testing.assert_allclose(out[:, [0, 1, 3]].min(axis=0), -1.0, atol=1e-6)
    np.testing.assert_allclose(out[:, [0, 1, 3]].max(axis=0), 1.0, atol=1e-6)
    assert np.all(out[:, 2] == 0.0)  # constant channel -> exactly 0, no division by zero
    back = norm.unnormalize("action", out)
    assert np.all(back[:, 2] == np.float32(0.25))  # ... and back exactly
    np.testing.assert_allclose(back, data, atol=1e-5)
    assert np.isfinite(norm.normalize("action", data + 10)).all()


def test_normalizer_torch_keeps_type_dtype_and_matches_numpy():
    data = np.linspace(-1, 3, 30, dtype=np.float32).reshape(10, 3)
    norm = LimitsNormalizer.fit({"agent_pos": data})
    for dtype in (torch.float32, torch.float64):
        x = torch.as_tensor(data, dtype=dtype)[None]  # (1, 10, 3): leading axes are free
        y = norm.normalize("agent_pos", x)
        assert isinstance(y, torch.Tensor) and y.dtype == dtype and y.device == x.device
        np.testing.assert_allclose(y[0].numpy(), norm.normalize("agent_pos", data), atol=1e-6)
        torch.testing.assert_close(norm.unnormalize("agent_pos", y), x)
    with pytest.raises(ValueError, match="3 channels"):
        norm.normalize("agent_pos", np.zeros((2, 4)))


def test_normalizer_state_dict_and_safetensors_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    data = {"action": rng.normal(size=(50, 4)), "point_cloud": rng.normal(size=(5, 64, 3))}
    norm = LimitsNormalizer.fit(data)
    assert set(norm.state_dict()) == {
        "action.min",
        "action.max",
        "point_cloud.min",
        "point_cloud.max",
    }
    norm.save(tmp_path / "normalizer.safetensors")
    for loaded in (
        LimitsNormalizer.load(tmp_path / "normalizer.safetensors"),
        LimitsNormalizer.from_state_dict(norm.state_dict()),
    ):
        assert sorted(loaded.keys()) == ["action", "point_cloud"]
        for key, value in data.items():
            np.testing.assert_array_equal(
                loaded.normalize(key, value.astype(np.float32)),
                norm.normalize(key, value.astype(np.float32)),
            )
    with pytest.raises(FastDPError, match="no normalizer file"):
        LimitsNormalizer.load(tmp_path / "missing.safetensors")


# ----------------------------------------------------------------------------- replay buffer


def test_replay_buffer_round_trip_in_dp3_layout(tmp_path):
    path = tmp_path / "demo.zarr"
    rb = ReplayBuffer.create(path, attrs={"task": "metaworld/assembly", "seed": np.int64(3)})
    first, second = make_episode(150), make_episode(70, start=150)
    first["point_cloud"] = first["point_cloud"].astype(np.float64)  # stored as float32 anyway
    rb.append_episode(first)
    rb.append_episode(second)

    rb = ReplayBuffer.open(path)
    assert (rb.n_episodes, rb.n_steps, rb.zarr_format) == (2, 220, 2)
    assert rb.episode_ends.dtype == np.int64 and list(rb.episode_ends) == [150, 220]
    assert rb.keys() == ["action", "point_cloud", "state"]
    assert rb.attrs["task"] == "metaworld/assembly" and rb.attrs["seed"] == 3
    assert "fastdp_version" in rb.attrs
    for key in rb.keys():
        np.testing.assert_array_equal(rb.get_episode(1)[key], second[key])
        assert rb[key].dtype == np.float32 and len(rb[key]) == 220
    np.testing.assert_array_equal(rb.get_episode(0)["point_cloud"], first["point_cloud"])
    # DP3's on-disk layout: format-2 metadata, 100-step chunks, Blosc zstd 3 with shuffle.
    zarray = json.loads((path / "data" / "point_cloud" / ".zarray").read_text())
    assert zarray["chunks"] == [100, 16, 3] and zarray["dtype"] == "<f4"
    assert {k: zarray["compressor"][k] for k in ("id", "cname", "clevel", "shuffle")} == {
        "id": "blosc", "cname": "zstd", "clevel": 3, "shuffle": 1,
    }  # fmt: skip
    assert json.loads((path / "meta" / "episode_ends" / ".zarray").read_text())["dtype"] == "<i8"


def test_replay_buffer_append_after_reopen_and_write_guards(tmp_path):
    path = tmp_path / "demo.zarr"
    ReplayBuffer.create(path).append_episode(make_episode(10))
    with pytest.raises(FastDPError, match="already exists"):
        ReplayBuffer.create(path)
    with pytest.raises(FastDPError, match="read-only"):
        ReplayBuffer.open(path).append_episode(make_episode(5, 10))
    rb = ReplayBuffer.open(path, mode="a")
    rb.append_episode(make_episode(5, 10))
    rb.update_attrs({"num_points": 16})
    rb = ReplayBuffer.open(path)
    assert list(rb.episode_ends) == [10, 15] and rb.attrs["num_points"] == 16
    np.testing.assert_array_equal(rb["action"][:, 0], np.arange(15))
    bad = make_episode(5)
    bad["state"] = bad["state"][:4]
    with pytest.raises(FastDPError, match="differ in length"):
        ReplayBuffer.open(path, mode="a").append_episode(bad)
    with pytest.raises(FastDPError, match="differ from the dataset"):
        ReplayBuffer.open(path, mode="a").append_episode({"action": np.zeros((3, 3))})
    # overwrite replaces a dataset but refuses to delete a directory that is not one
    assert ReplayBuffer.create(path, overwrite=True).n_episodes == 0
    other = tmp_path / "photos"
    other.mkdir()
    (other / "keep.jpg").write_bytes(b"x")
    with pytest.raises(FastDPError, match="refusing to overwrite"):
        ReplayBuffer.create(other, overwrite=True)
    assert (other / "keep.jpg").exists()


def test_interrupted_append_is_invisible_and_overwritten_by_the_next(tmp_path):
    path = tmp_path / "demo.zarr"
    rb = ReplayBuffer.create(path)
    rb.append_episode(make_episode(120))
    # Simulate a kill after the data arrays were written but before meta/episode_ends was.
    partial = make_episode(130, start=120)
    data = zarr.open_group(str(path), mode="r+")["data"]
    for key, value in partial.items():
        data[key].resize((250, *data[key].shape[1:]))
        data[key][120:250] = value + 1000
    rb = ReplayBuffer.open(path, mode="a")
    assert (rb.n_episodes, rb.n_steps) == (1, 120)
    assert len(rb["action"]) == 120
    # The next append starts at step 120 and leaves no stray tail behind.
    rb.append_episode(make_episode(30, start=120))
    rb = ReplayBuffer.open(path)
    assert list(rb.episode_ends) == [120, 150]
    np.testing.assert_array_equal(rb["action"][:, 0], np.arange(150))
    assert rb.array("point_cloud").shape[0] == 150

    # A kill between resizing meta/episode_ends and writing its entry leaves a fill value (0).
    ends = zarr.open_group(str(path), mode="r+")["meta"]["episode_ends"]
    ends.resize((3,))
    rb = ReplayBuffer.open(path, mode="a")
    assert list(rb.episode_ends) == [120, 150]
    rb.append_episode(make_episode(10, start=150))
    assert list(ReplayBuffer.open(path).episode_ends) == [120, 150, 160]


def test_attribute_update_interrupted_leaves_all_old_or_all_new(tmp_path, monkeypatch):
    # A collection commits its provenance lists and counter together; a kill between two keys
    # once left a new episode_attempts beside an old next_attempt, and the resume then repeated an
    # attempt. Fail every write of the attributes file after the first, as a kill would.
    path = tmp_path / "demo.zarr"
    old = {"episode_attempts": [0, 1], "next_attempt": 2, "episode_seeds": [7, 8]}
    ReplayBuffer.create(path, attrs=old)
    writes = []
    real_set = zarr.storage.LocalStore.set

    async def set_then_die(self, key, value):
        if key.endswith(".zattrs"):
            writes.append(key)
            if len(writes) > 1:
                raise OSError("killed")
        await real_set(self, key, value)

    monkeypatch.setattr(zarr.storage.LocalStore, "set", set_then_die)
    new = {"episode_attempts": [0, 1, 2], "next_attempt": 3, "episode_seeds": [7, 8, 9]}
    try:
        ReplayBuffer.open(path, mode="a").update_attrs(new)
    except OSError:
        pass
    monkeypatch.undo()
    attrs = ReplayBuffer.open(path).attrs
    assert {key: attrs[key] for key in new} in (old, new)
    assert writes == [".zattrs"]  # one write: nothing can land between the keys


def test_interrupted_first_append_leaves_an_empty_valid_buffer(tmp_path):
    path = tmp_path / "demo.zarr"
    ReplayBuffer.create(path)
    data = zarr.open_group(str(path), mode="r+")["data"]
    data.create_array("action", shape=(40, 3), dtype="float32")[:] = 5.0
    rb = ReplayBuffer.open(path, mode="a")
    assert rb.n_episodes == 0 and len(rb["action"]) == 0
    rb.append_episode(make_episode(12))
    assert ReplayBuffer.open(path).keys() == ["action", "point_cloud", "state"]


@pytest.mark.parametrize("zarr_format", [2, 3])
def test_reads_zarr_written_directly_in_dp3_layout(tmp_path, zarr_format):
    path = write_dp3_zarr(
        tmp_path / "dp3.zarr", dp3_episodes([6, 4]), zarr_format=zarr_format, compress_ends=False
    )
    rb = ReplayBuffer.open(path)
    assert (rb.n_episodes, rb.n_steps, rb.zarr_format) == (2, 10, zarr_format)
    assert rb.attrs == {}
    np.testing.assert_array_equal(rb["state"][:, 0], np.arange(10) + 100)
    ds = PointCloudDataset(path, n_obs_steps=2, horizon=4, val_ratio=0.0)
    assert len(ds) == 10 and ds.shapes == {
        "point_cloud": (16, 3),
        "agent_pos": (2,),
        "action": (3,),
    }
    item = ds[6]  # first step of episode 1
    torch.testing.assert_close(item["action"][:, 0], torch.tensor([6.0, 7.0, 8.0, 9.0]))
    torch.testing.assert_close(item["obs"]["agent_pos"][:, 0], torch.tensor([106.0, 106.0]))


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        ("missing", "does not exist"),
        ("not_zarr", "not a zarr dataset"),
        ("no_episode_ends", "no meta/episode_ends"),
        ("bad_zarray", "corrupt"),
        ("short_data", "has only"),
        ("unsorted_ends", "not strictly increasing"),
    ],
)
def test_open_errors_are_one_clear_line(tmp_path, damage, message):
    path = write_dp3_zarr(tmp_path / "dp3.zarr", dp3_episodes([6, 4]), compress_ends=False)
    if damage == "missing":
        path = tmp_path / "nothing.zarr"
    elif damage == "not_zarr":
        path = tmp_path / "plain"
        path.mkdir()
        (path / "notes.txt").write_text("hello")
    elif damage == "no_episode_ends":
        del zarr.open_group(str(path), mode="r+")["meta"]["episode_ends"]
    elif damage == "bad_zarray":
        (path / "data" / "action" / ".zarray").write_text("{not json")
    elif damage == "short_data":
        zarr.open_group(str(path), mode="r+")["meta"]["episode_ends"][:] = [6, 40]
    elif damage == "unsorted_ends":
        zarr.open_group(str(path), mode="r+")["meta"]["episode_ends"][:] = [7, 3]
    with pytest.raises(FastDPError, match=message) as info:
        ReplayBuffer.open(path)
    assert "\n" not in str(info.value)


def test_truncated_chunk_and_missing_key_errors(tmp_path):
    path = write_dp3_zarr(tmp_path / "dp3.zarr", dp3_episodes([6, 4]), compress_ends=False)
    chunk = path / "data" / "point_cloud" / "0.0.0"
    chunk.write_bytes(chunk.read_bytes()[:20])
    with pytest.raises(FastDPError, match=r"data/point_cloud is corrupt"):
        PointCloudDataset(path)
    path = write_dp3_zarr(
        tmp_path / "nostate.zarr",
        dp3_episodes([6, 4], keys=("point_cloud", "action")),
        compress_ends=False,
    )
    with pytest.raises(FastDPError, match=r"has no data/state \(it has: action, point_cloud\)"):
        PointCloudDataset(path)


# ----------------------------------------------------------------------------- dataset


def three_episodes(tmp_path) -> tuple[ReplayBuffer, PointCloudDataset]:
    """Episodes of 7, 5 and 6 steps whose values count the buffer's steps; T_o 2, T_p 3."""
    path = tmp_path / "demo.zarr"
    rb = ReplayBuffer.create(path)
    for length, start in ((7, 0), (5, 7), (6, 12)):
        rb.append_episode(make_episode(length, start))
    return rb, PointCloudDataset(path, n_obs_steps=2, horizon=3, val_ratio=0.0)


def test_dataset_items_and_batches_follow_the_window_definition(tmp_path):
    rb, ds = three_episodes(tmp_path)
    sampler = SequenceSampler(rb.episode_ends, 2, 3)
    assert len(ds) == 18
    batch = ds.get_batch(np.arange(18))
    assert batch["obs"]["point_cloud"].shape == (18, 2, 16, 3)
    assert batch["obs"]["agent_pos"].shape == (18, 2, 2)
    assert batch["action"].shape == batch["prior_action"].shape == (18, 3, 3)
    assert batch["prior_valid"].shape == (18,)
    for tensor in (batch["action"], batch["prior_action"], *batch["obs"].values()):
        assert tensor.dtype == torch.float32
    # the stored values are the buffer step, so they must equal the sampler's index tables
    np.testing.assert_array_equal(batch["obs"]["point_cloud"][:, :, 0, 0], sampler.obs_indices)
    np.testing.assert_array_equal(batch["obs"]["agent_pos"][:, :, 0], sampler.obs_indices + 100)
    np.testing.assert_array_equal(batch["action"][:, :, 1], sampler.action_indices * 2)
    np.testing.assert_array_equal(batch["prior_action"][:, :, 0], sampler.prior_indices)
    np.testing.assert_array_equal(batch["prior_valid"], sampler.prior_valid.astype(np.float32))
    # __getitem__ and a DataLoader batch agree with get_batch
    item = ds[9]
    torch.testing.assert_close(item["action"], batch["action"][9])
    assert item["prior_valid"].shape == ()
    loaded = next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))
    torch.testing.assert_close(loaded["obs"]["point_cloud"], batch["obs"]["point_cloud"][:4])


def test_shared_frame_batches_hold_each_frame_once_and_index_the_same_windows(tmp_path):
    _, ds = three_episodes(tmp_path)
    indices = np.array([3, 4, 5, 6, 7, 8, 12, 2])  # neighbours, an episode edge (7), a repeat
    plain, shared = ds.get_batch(indices), ds.get_batch(indices, share_frames=True)
    frames, frame_index = shared["obs"]["point_cloud"], shared["obs"]["frame_index"]
    assert frame_index.shape == (8, 2) and frames.ndim == 3
    # windows 3..6 use steps 2..6 (5 frames), 7 and 8 use 7, 7, 8 (an episode's first step
    # repeats), 12 uses 12, 12 and 2 uses 1, 2: 9 distinct frames for 16 window steps
    assert len(frames) == 9
    torch.testing.assert_close(frames[frame_index], plain["obs"]["point_cloud"])
    torch.testing.assert_close(shared["obs"]["agent_pos"], plain["obs"]["agent_pos"])
    for key in ("action", "prior_action", "prior_valid"):
        torch.testing.assert_close(shared[key], plain[key])


def test_dataset_split_is_seeded_by_episode_and_normalizer_uses_train_only(tmp_path):
    path = tmp_path / "demo.zarr"
    rb = ReplayBuffer.create(path)
    for i in range(10):
        rb.append_episode(make_episode(5, 5 * i))
    ds = PointCloudDataset(path, n_obs_steps=1, horizon=2, val_ratio=0.2, seed=3)
    val = ds.get_validation_dataset()
    assert len(val.sampler.episodes) == 2 and len(ds.sampler.episodes) == 8
    assert set(val.sampler.episodes).isdisjoint(ds.sampler.episodes)
    assert len(ds) + len(val) == 50
    again = PointCloudDataset(path, n_obs_steps=1, horizon=2, val_ratio=0.2, seed=3, split="val")
    np.testing.assert_array_equal(again.sampler.episodes, val.sampler.episodes)
    other_seeds = [split_episodes(10, 0.2, seed)[1] for seed in range(4, 10)]
    assert any(not np.array_equal(other, val.sampler.episodes) for other in other_seeds)
    train_steps = ds.sampler.steps
    lo, hi = ds.get_normalizer().stats("action")
    np.testing.assert_array_equal(lo, [train_steps.min(), train_steps.min() * 2, 7])
    np.testing.assert_array_equal(hi, [train_steps.max(), train_steps.max() * 2, 7])
    small = PointCloudDataset(path, val_ratio=0.2, seed=3, max_train_episodes=3)
    assert len(small.sampler.episodes) == 3
    assert set(small.sampler.episodes) <= set(ds.sampler.episodes)


def test_dataset_subsamples_points_and_drops_rgb_unless_asked(tmp_path):
    path = tmp_path / "rgb.zarr"
    rb = ReplayBuffer.create(path)
    rng = np.random.default_rng(0)
    episode = make_episode(4, n_points=64, channels=6)
    episode["point_cloud"] = rng.uniform(0, 1, size=(4, 64, 6)).astype(np.float32)
    episode["point_cloud"][..., 3:] *= 255
    rb.append_episode(episode)
    ds = PointCloudDataset(path, val_ratio=0.0, num_points=20)
    assert ds.shapes["point_cloud"] == (20, 3)
    points = ds[0]["obs"]["point_cloud"][0].numpy()
    # every kept point is one of the stored points of that step, none twice
    stored = episode["point_cloud"][0, :, :3]
    assert all(np.isclose(stored, p).all(axis=1).any() for p in points)
    assert len(np.unique(points, axis=0)) == 20
    again = PointCloudDataset(path, val_ratio=0.0, num_points=20)
    torch.testing.assert_close(again[0]["obs"]["point_cloud"], ds[0]["obs"]["point_cloud"])
    assert PointCloudDataset(path, val_ratio=0.0, use_rgb=True).shapes["point_cloud"] == (64, 6)
    with pytest.raises(FastDPError, match="num_points=100"):
        PointCloudDataset(path, num_points=100)
