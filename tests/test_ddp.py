"""`torchrun --nproc-per-node 2` trains with DDP on CPU (gloo): rank-0-only files, equal weights."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from safetensors.torch import load_file

from fastdp.training import run_io

sys.path.insert(0, str(Path(__file__).parent))
from test_train import TINY_POLICY, write_dataset  # noqa: E402

# Each rank trains through the library entry point and reports a digest of its final weights.
RANK_SCRIPT = """
import hashlib, json, os, sys
from fastdp.training import TrainConfig, train
config = TrainConfig(epochs=3, batch_size=4, lr=1e-3, lr_warmup_steps=2, checkpoint_every=2,
                     device="cpu", threads=1)
result = train(sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), config, progress=False)
state = result.policy.state_dict()
digests = {k: hashlib.sha256(v.numpy().tobytes()).hexdigest() for k, v in state.items()}
report = {"rank": int(os.environ["RANK"]), "digests": digests, **result.summary}
with open(os.path.join(sys.argv[4], f"rank{os.environ['RANK']}.json"), "w") as f:
    json.dump(report, f)
"""


def digest(tensor) -> str:
    return hashlib.sha256(tensor.contiguous().numpy().tobytes()).hexdigest()


def torchrun(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    launcher = shutil.which("torchrun", path=str(Path(sys.executable).parent)) or "torchrun"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [launcher, "--nproc-per-node", "2", "--standalone", *args],
        cwd=cwd, env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def test_two_gloo_ranks_train_identically_and_only_rank0_writes(tmp_path):
    dataset = write_dataset(tmp_path / "data.zarr", n_episodes=3, steps=10)  # 30 samples
    run, reports = tmp_path / "run", tmp_path / "reports"
    reports.mkdir()
    script = tmp_path / "rank.py"
    script.write_text(RANK_SCRIPT)
    proc = torchrun([str(script), str(dataset), str(run), json.dumps(TINY_POLICY), str(reports)],
                    tmp_path)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    rank0, rank1 = (json.loads((reports / f"rank{r}.json").read_text()) for r in (0, 1))
    assert rank0["digests"] == rank1["digests"]  # DDP kept the replicas in sync
    # 30 samples -> 15 per rank -> 4 batches of 4 per epoch on each rank
    assert rank0["steps"] == rank1["steps"] == 3 * 4
    # rank 0 alone wrote the run: one metrics line per epoch, checkpoints 2 and 3 (final)
    assert [r["epoch"] for r in run_io.read_metrics(run / "metrics.jsonl")] == [1, 2, 3]
    names = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert names == ["epoch_0002", "epoch_0003", "final", "latest"]
    assert sorted(p.name for p in run.iterdir()) == [
        "checkpoints", "config.json", "loss.png", "metrics.jsonl", "summary.json",
    ]  # fmt: skip
    # the checkpoint holds the weights both ranks ended with
    saved = load_file(str(run / "checkpoints" / "final" / "model.safetensors"))
    assert saved and all(digest(saved[k]) == rank0["digests"][k] for k in saved)
    # trainer_state keeps both ranks' RNG streams for an exact resume
    assert len(run_io.load_trainer_state(run / "checkpoints" / "final")["rng"]) == 2
