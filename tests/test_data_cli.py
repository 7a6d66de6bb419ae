"""`fastdp data info` / `fastdp data show` through the real Typer app, on DP3-layout zarr files."""

from __future__ import annotations

import re

import matplotlib.image
import numpy as np
import pytest
from helpers import run_cli, write_dp3_zarr
from typer.testing import CliRunner

from fastdp.cli import main as cli_main
from fastdp.data import ReplayBuffer

runner = CliRunner()


def dp3_file(path, with_img=False, keys=("point_cloud", "state", "action")):
    """Two episodes (30 + 20 steps) written with zarr's format-2 API in DP3's layout."""
    rng = np.random.default_rng(0)
    steps = 50
    # A 'table' plane at z = 0 and a 'block' above it, so the picture has something to show.
    table = np.c_[rng.uniform(-0.5, 0.5, (steps, 200, 2)), np.zeros((steps, 200, 1))]
    block = np.c_[rng.uniform(-0.05, 0.05, (steps, 56, 2)), rng.uniform(0, 0.1, (steps, 56, 1))]
    values = {
        "point_cloud": np.concatenate([table, block], axis=1),  # (50, 256, 3)
        "state": np.tile(np.linspace(-1, 1, 9), (steps, 1)),
        "action": rng.uniform(-1, 1, (steps, 4)),
    }
    if with_img:
        values["img"] = rng.integers(0, 255, (steps, 32, 32, 3), dtype=np.uint8)
    keys = keys + (("img",) if with_img else ())
    episodes = [{k: values[k][:30] for k in keys}, {k: values[k][30:] for k in keys}]
    return write_dp3_zarr(path, episodes)


def test_info_on_a_dp3_format2_file(tmp_path):
    path = dp3_file(tmp_path / "dp3.zarr")
    result = runner.invoke(cli_main.app, ["data", "info", str(path)])
    assert result.exit_code == 0, result.output
    out = result.output
    assert "zarr format 2" in out
    assert "episodes 2" in out and "steps 50" in out
    assert "episode length min 20 / mean 25.0 / max 30" in out
    for row in (
        r"data/point_cloud +\(50, 256, 3\) +float32 +100 steps",
        r"data/state +\(50, 9\) +float32 +100 steps",
        r"data/action +\(50, 4\) +float32 +100 steps",
        r"meta/episode_ends +\(2,\) +int64",
    ):
        assert re.search(row, out), row
    assert "compression: blosc zstd L3 shuffle (every array)" in out
    assert "[-1..-1, -0.750..-0.750" in out  # per-channel state range
    assert "no attributes" in out


def test_info_shows_fastdp_provenance_and_skips_ranges_when_asked(tmp_path):
    path = tmp_path / "ours.zarr"
    rb = ReplayBuffer.create(path, attrs={"task": "metaworld/assembly", "camera": "corner2"})
    rb.append_episode({"point_cloud": np.ones((3, 8, 3)), "state": np.ones((3, 2)),
                       "action": np.ones((3, 4))})  # fmt: skip
    result = runner.invoke(cli_main.app, ["data", "info", str(path), "--no-ranges"])
    assert result.exit_code == 0, result.output
    assert "metaworld/assembly" in result.output and "corner2" in result.output
    assert "fastdp_version" in result.output
    assert "value ranges" not in result.output


@pytest.mark.parametrize("damage", ["missing", "not_zarr", "bad_zarray", "truncated_chunk"])
def test_info_bad_input_exits_2_with_one_line(tmp_path, monkeypatch, capsys, damage):
    path = dp3_file(tmp_path / "dp3.zarr")
    if damage == "missing":
        path = tmp_path / "nothing.zarr"
    elif damage == "not_zarr":
        path = tmp_path / "plain"
        path.mkdir()
    elif damage == "bad_zarray":
        (path / "data" / "state" / ".zarray").write_bytes(b"\x00garbage")
    elif damage == "truncated_chunk":
        chunk = path / "data" / "action" / "0.0"
        chunk.write_bytes(chunk.read_bytes()[:10])
    code, out, err = run_cli(monkeypatch, capsys, "data", "info", path)
    assert code == 2
    assert out == "" and err.startswith("error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err


def test_show_writes_a_png_with_the_camera_image_beside_the_cloud(tmp_path):
    plain = dp3_file(tmp_path / "plain.zarr")
    with_img = dp3_file(tmp_path / "img.zarr", with_img=True)
    pictures = {}
    for name, path in (("plain", plain), ("img", with_img)):
        out = tmp_path / f"{name}.png"
        result = runner.invoke(
            cli_main.app, ["data", "show", str(path), "--episode", "1", "--step", "-1", "--out",
                           str(out)],
        )  # fmt: skip
        assert result.exit_code == 0, result.output
        assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        pictures[name] = matplotlib.image.imread(out)
    height, width = pictures["plain"].shape[:2]
    assert height > 300 and width > 2 * height  # 3-D view + top view
    assert pictures["img"].shape[1] > pictures["plain"].shape[1] * 1.3  # + the camera image


def test_show_bad_episode_and_missing_key(tmp_path, monkeypatch, capsys):
    path = dp3_file(tmp_path / "dp3.zarr")
    code, _, err = run_cli(monkeypatch, capsys, "data", "show", path, "--episode", "5",
                            "--out", tmp_path / "x.png")  # fmt: skip
    assert code == 2 and "episode 5 out of range" in err and "has 2 episodes" in err
    code, _, err = run_cli(monkeypatch, capsys, "data", "show", path, "--step", "30",
                            "--out", tmp_path / "x.png")  # fmt: skip
    assert code == 2 and "episode 0 has 30 steps" in err
    no_cloud = dp3_file(tmp_path / "nocloud.zarr", keys=("state", "action"))
    code, _, err = run_cli(monkeypatch, capsys, "data", "show", no_cloud, "--out",
                            tmp_path / "x.png")  # fmt: skip
    assert code == 2 and "has no data/point_cloud" in err
    assert not (tmp_path / "x.png").exists()


def test_error_line_keeps_square_brackets(monkeypatch, capsys):
    """An install hint such as `fastdp[viz]` is printed as written, not eaten as rich markup."""
    from fastdp.errors import FastDPError

    def fail():
        raise FastDPError("needs the viz extra: pip install 'fastdp[viz]'")

    monkeypatch.setattr(cli_main, "app", fail)
    with pytest.raises(SystemExit) as info:
        cli_main.main()
    assert info.value.code == 2
    assert "pip install 'fastdp[viz]'" in capsys.readouterr().err
