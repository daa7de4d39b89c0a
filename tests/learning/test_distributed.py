"""DistributedDataParallel under torchrun: 2 CPU processes (gloo) end with identical, trained weights."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from polyumi.learning.errors import ConfigError
from polyumi.learning.train.distributed import DistContext, init_distributed, resolve_device
from polyumi.learning.train.loop import ResumableSampler

from .train_support import make_store

REPO = Path(__file__).resolve().parents[2]


def _train_command(tmp_path: Path) -> list[str]:
    """`-m polyumi train` once polyumi/cli.py registers it; until then a two-line launcher of the same function."""
    from polyumi import cli

    names = {c.name or (c.callback.__name__ if c.callback else "") for c in cli.app.registered_commands}
    if "train" in names:
        return ["-m", "polyumi", "train"]
    launcher = tmp_path / "train_main.py"
    launcher.write_text("import typer\nfrom polyumi.learning.cli import train_cmd\ntyper.run(train_cmd)\n")
    return [str(launcher)]


@pytest.mark.slow
def test_torchrun_two_processes_end_identical_and_trained(tmp_path: Path) -> None:
    store = make_store(tmp_path / "wipe.zarr", episodes=4)
    out = tmp_path / "run"
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR",
                                                           "MASTER_PORT")}
    env["OMP_NUM_THREADS"] = "1"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           *_train_command(tmp_path), "--policy", "vista", "--dataset", str(store), "--out", str(out),
           "--preset", "tiny", "--set", "data.batch_size=2", "--set", "data.num_workers=0", "--set", "max_steps=3",
           "--set", "log_every=1", "--set", "val_every=1", "--set", "data.val_fraction=0.25", "--no-progress"]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env=env, timeout=240, check=False)
    assert proc.returncode == 0, proc.stderr[-4000:]
    digests = json.loads((out / "digests.json").read_text())
    assert len(digests["model"]) == 2 and len(set(digests["model"])) == 1  # both ranks: the same weights
    assert len(set(digests["ema"])) == 1
    assert digests["model"][0] != digests["start"]  # ... and they trained
    state = torch.load(out / "checkpoints" / "latest.pt", weights_only=True)
    assert state["world_size"] == 2 and len(state["rng"]) == 2 and state["step"] == 3
    assert not torch.equal(state["rng"][0]["torch"], state["rng"][1]["torch"])  # each rank its own noise stream
    recs = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in recs if "loss" in r] == [1, 2, 3]  # rank 0 alone writes
    assert any("val_loss" in r for r in recs)


def test_single_process_needs_no_process_group(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(name, raising=False)
    ctx = init_distributed("cpu")
    assert ctx == DistContext() and ctx.is_main and not ctx.distributed
    monkeypatch.setenv("WORLD_SIZE", "two")
    with pytest.raises(ConfigError, match="WORLD_SIZE: expected an integer"):
        init_distributed("cpu")


def test_resolve_device() -> None:
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto") == torch.device("cuda:0" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="CUDA is not available"):
            resolve_device("cuda:0")
    with pytest.raises(ConfigError, match="device"):
        resolve_device("quantum")


def test_sampler_shards_are_disjoint_and_resume_skips() -> None:
    data = list(range(23))
    shards = [list(ResumableSampler(data, num_replicas=2, rank=r, shuffle=True, seed=4, drop_last=True))
              for r in range(2)]
    assert len(shards[0]) == len(shards[1]) == 11 and not set(shards[0]) & set(shards[1])
    s = ResumableSampler(data, num_replicas=2, rank=1, shuffle=True, seed=4, drop_last=True)
    s.set_epoch(3)
    full = list(s)
    s.skip_next(4)
    assert list(s) == full[4:]
    assert list(s) == full  # the skip applies once
    s.set_epoch(4)
    assert list(s) != full  # a new permutation each epoch
