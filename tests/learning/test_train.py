"""The training loop on tiny configs (CPU): run folder, determinism, resume equivalence, the loss falls, refusals."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from polyumi.learning.errors import CheckpointError, ConfigError, DatasetError, LearningError
from polyumi.learning.train import checkpoint as ckpt
from polyumi.learning.train.loop import StepInfo, TrainResult, read_run_config, train, weights_digest

from .train_support import make_store, metrics, state_equal, tiny_config


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_store(tmp_path_factory.mktemp("train") / "wipe.zarr")


def latest(run: Path) -> dict[str, object]:
    return ckpt.load_checkpoint(run / "checkpoints" / "latest.pt")


def test_run_folder_layout(store: Path, tmp_path: Path) -> None:
    cfg = tiny_config("max_steps=5", "checkpoint_every=2", "keep_checkpoints=2", "val_every=1")
    run = tmp_path / "run"
    result = train(cfg, store, run)
    assert isinstance(result, TrainResult) and result.step == 5 and result.start_step == 0 and not result.resumed
    assert json.loads((run / "config.json").read_text()) == cfg.to_dict()
    assert read_run_config(run) == cfg
    stats = json.loads((run / "stats.json").read_text())
    steps = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert steps == ["latest.pt", "step_0000004.pt", "step_0000005.pt"]  # step 2 pruned (keep 2)
    state = latest(run)
    assert state["step"] == 5 and state["policy"] == "vista" and state["config"] == cfg.to_dict()
    assert state["normalizer"] == stats and state["model_config"] == cfg.model
    assert {"model", "ema", "optimizer", "scheduler", "rng"} <= state.keys()
    recs = metrics(run)
    train_recs = [r for r in recs if "loss" in r]
    assert [r["step"] for r in train_recs] == [2, 4, 5]
    assert all(r["loss"] > 0 and r["samples_per_s"] > 0 and r["lr_head"] > r["lr_encoder"] for r in train_recs)
    assert any("val_loss" in r for r in recs) and result.val_loss is not None
    log = (run / "train.log").read_text()
    assert "resolved config" in log and '"lr_head": 0.0003' in log
    run_info = json.loads((run / "run.json").read_text())
    assert run_info["dataset"] == str(store.resolve()) and run_info["train_episodes"] and run_info["val_episodes"]
    assert not set(run_info["train_episodes"]) & set(run_info["val_episodes"])
    digests = json.loads((run / "digests.json").read_text())
    assert len(digests["model"]) == 1 and digests["model"][0] != digests["start"]


def test_same_seed_same_weights_other_seed_other_weights(store: Path, tmp_path: Path) -> None:
    a = train(tiny_config(), store, tmp_path / "a")
    b = train(tiny_config(), store, tmp_path / "b")
    c = train(tiny_config("seed=1"), store, tmp_path / "c")
    sa, sb, sc = latest(a.run_dir), latest(b.run_dir), latest(c.run_dir)
    assert state_equal(sa["model"], sb["model"]) and state_equal(sa["ema"], sb["ema"])  # type: ignore[arg-type]
    assert not state_equal(sa["model"], sc["model"])  # type: ignore[arg-type]
    assert a.final_loss == b.final_loss


def test_resume_continues_exactly(store: Path, tmp_path: Path) -> None:
    """2N steps straight == N steps, interrupted, then resumed for N more (mid-epoch, so the sampler skips)."""
    n = 3
    cfg = tiny_config(f"max_steps={2 * n}", f"checkpoint_every={n}", "data.augment.enabled=true")
    straight = train(cfg, store, tmp_path / "straight")

    def stop_at_n(info: StepInfo) -> None:
        if info.step == n:
            raise KeyboardInterrupt

    run = tmp_path / "resumed"
    with pytest.raises(KeyboardInterrupt):
        train(cfg, store, run, on_step=stop_at_n)
    assert latest(run)["step"] == n
    resumed = train(cfg, store, run)
    assert resumed.resumed and resumed.start_step == n and resumed.step == 2 * n
    a, b = latest(straight.run_dir), latest(run)
    for key in ("model", "ema", "optimizer", "scheduler"):
        assert state_equal(a[key], b[key]), key  # type: ignore[arg-type]
    assert [r["step"] for r in metrics(run) if "loss" in r] == [2, 4, 6]  # no duplicates from the resume
    assert [r["loss"] for r in metrics(run)] == [r["loss"] for r in metrics(straight.run_dir)]


def test_resume_may_extend_training(store: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    train(tiny_config("max_steps=2"), store, run)
    more = train(tiny_config("max_steps=4"), store, run)  # max_steps is resume-compatible
    assert more.start_step == 2 and more.step == 4 and latest(run)["step"] == 4
    done = train(tiny_config("max_steps=4"), store, run)  # nothing left to do: returns at once
    assert done.start_step == done.step == 4


def test_existing_run_with_other_config_is_refused_unless_forced(store: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    train(tiny_config("max_steps=2"), store, run)
    before = weights_digest_of(run)
    with pytest.raises(ConfigError, match=r"different config \(optim.lr_head: 0.0003 -> 0.001\).*--force"):
        train(tiny_config("max_steps=2", "optim.lr_head=1e-3"), store, run)
    assert weights_digest_of(run) == before  # untouched
    forced = train(tiny_config("max_steps=2", "optim.lr_head=1e-3"), store, run, force=True)
    assert forced.start_step == 0 and read_run_config(run).optim.lr_head == 1e-3
    other = make_store(tmp_path / "other.zarr", seed=1)
    with pytest.raises(ConfigError, match="dataset"):
        train(tiny_config("max_steps=2", "optim.lr_head=1e-3"), other, run)


def weights_digest_of(run: Path) -> str:
    return json.loads((run / "digests.json").read_text())["model"][0]  # type: ignore[no-any-return]


def test_folder_that_is_not_a_run_is_refused(store: Path, tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(CheckpointError, match="holds no run"):
        train(tiny_config(), store, tmp_path, force=True)
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_batch_larger_than_the_data_is_a_clear_error(store: Path, tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"fewer than data\.batch_size = 4096"):
        train(tiny_config("data.batch_size=4096"), store, tmp_path / "run")


def test_non_finite_loss_stops_with_the_checkpoint_intact(store: Path, tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    from polyumi.learning.models.vista import Vista

    real = Vista.loss

    def loss(self: Vista, batch: dict[str, torch.Tensor], **kw: object) -> torch.Tensor:
        out = real(self, batch)
        return out * float("nan") if self.training and ckpt_step[0] >= 2 else out

    ckpt_step = [0]

    def count(info: StepInfo) -> None:
        ckpt_step[0] = info.step

    monkeypatch.setattr(Vista, "loss", loss)
    with pytest.raises(LearningError, match="loss is nan at step 4"):
        train(tiny_config("max_steps=6", "checkpoint_every=2"), store, tmp_path / "run", on_step=count)
    assert latest(tmp_path / "run")["step"] == 2


@pytest.mark.slow
def test_loss_falls(store: Path, tmp_path: Path) -> None:
    cfg = tiny_config("max_steps=60", "log_every=10", "optim.lr_head=1e-3", "optim.lr_encoder=1e-3",
                      "optim.warmup_steps=5", "data.batch_size=8", "data.cache=true", "val_every=1")
    result = train(cfg, store, tmp_path / "run")
    recs = metrics(result.run_dir)
    losses = [r["loss"] for r in recs if "loss" in r]
    val = [r["val_loss"] for r in recs if "val_loss" in r]
    assert len(losses) >= 6 and len(val) >= 5  # every 10 steps and at every epoch end
    assert losses[-1] < 0.6 * losses[0], losses
    assert val[-1] < 0.8 * val[0], val  # the EMA weights on held-out episodes improve too


@pytest.mark.parametrize("policy", ["vista", "dp"])
def test_every_policy_trains_in_the_same_loop(store: Path, tmp_path: Path, policy: str) -> None:
    result = train(tiny_config("max_steps=2", policy=policy), store, tmp_path / policy)
    state = latest(result.run_dir)
    assert state["policy"] == policy and result.step == 2
    assert weights_digest_of(result.run_dir) != json.loads((result.run_dir / "digests.json").read_text())["start"]


def test_weights_digest_sees_every_tensor() -> None:
    net = torch.nn.Linear(2, 2)
    d0 = weights_digest(net)
    with torch.no_grad():
        net.bias[0] += 1e-7
    assert weights_digest(net) != d0
