"""load_policy: shapes, the checkpoint round trip, and no train/deploy skew (predict == the Dataset path)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from polyumi.learning.data.dataset import EpisodeDataset
from polyumi.learning.data.features import ACTION_DIM, ACTION_HORIZON, observation_at
from polyumi.learning.errors import CheckpointError
from polyumi.learning.models.registry import build_policy
from polyumi.learning.policy import OBSERVATION_KEYS, LoadedPolicy, load_policy
from polyumi.learning.store.reader import EpisodeStore
from polyumi.learning.train import checkpoint as ckpt
from polyumi.learning.train.loop import train

from .train_support import make_store, tiny_config


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_store(tmp_path_factory.mktemp("policy") / "wipe.zarr", episodes=3)


@pytest.fixture(scope="module")
def run(store: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return train(tiny_config("max_steps=3"), store, tmp_path_factory.mktemp("policy") / "run").run_dir


def test_predict_shape_and_determinism(store: Path, run: Path) -> None:
    policy = load_policy(run, device="cpu")
    assert isinstance(policy, LoadedPolicy) and policy.device == torch.device("cpu") and policy.step == 3
    assert policy.config.policy == "vista" and not policy.model.training
    obs = observation_at(EpisodeStore(store).episode(0), 0.5)
    a = policy.predict(obs)
    assert a.shape == (ACTION_HORIZON, ACTION_DIM) and a.dtype == np.float32 and np.isfinite(a).all()
    b = policy.predict(obs)
    assert not np.array_equal(a, b)  # the generator moved on: a new noise draw
    policy.reset()
    assert np.array_equal(policy.predict(obs), a)  # reseeded: the same draw again
    again = load_policy(run, device="cpu")
    assert np.array_equal(again.predict(obs), a)  # a fresh load starts from the same seed
    batch = policy.predict_batch([obs, obs])
    assert batch.shape == (2, ACTION_HORIZON, ACTION_DIM)


def test_predict_is_the_dataset_path(store: Path, run: Path) -> None:
    """observation_at + predict == the Dataset's item for that time + model.sample with the same noise seed."""
    policy = load_policy(run, device="cpu", seed=11)
    cfg = policy.config.data.dataset_config()
    ds = EpisodeDataset(store, cfg, normalizer=policy.normalizer)
    ep_store = EpisodeStore(store)
    for i in (0, len(ds) // 2, len(ds) - 1):
        eid, t = ds.sample_index()[i]
        item = ds[i]
        obs = observation_at(ep_store.episode(eid), t, cfg.history, cfg.rate_hz, cfg.modalities)
        inputs = policy.inputs([obs])
        for key in OBSERVATION_KEYS:
            torch.testing.assert_close(inputs[key][0], item[key], rtol=0, atol=1e-6)
        policy.reset()
        got = policy.predict(obs)
        with torch.no_grad():
            ref = policy.model.sample({k: item[k][None] for k in OBSERVATION_KEYS},
                                      generator=torch.Generator().manual_seed(11))
        want = policy.normalizer.unnormalize("action", ref.numpy())[0]
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_checkpoint_round_trip_predicts_identically(store: Path, run: Path, tmp_path: Path) -> None:
    """A model written into a checkpoint and loaded back gives the in-memory model's actions exactly."""
    source = ckpt.load_checkpoint(run / "checkpoints" / "latest.pt")
    cfg = tiny_config("max_steps=3")
    torch.manual_seed(123)
    model = build_policy("vista", cfg.model_config()).eval()
    state = {**source, "model": model.state_dict(), "ema": {"decay": 0.9, "updates": 1, "module": model.state_dict()},
             "step": 42}
    state.pop("format")
    state.pop("version")
    ckpt.save_checkpoint(tmp_path / "checkpoints" / "latest.pt", state)
    policy = load_policy(tmp_path, device="cpu", seed=5)
    assert policy.step == 42
    ds = EpisodeDataset(store, cfg.data.dataset_config(), normalizer=policy.normalizer)
    batch = {k: torch.stack([ds[0][k], ds[5][k]]) for k in OBSERVATION_KEYS}
    got = policy.predict_inputs(batch)
    with torch.no_grad():
        ref = model.sample(batch, generator=torch.Generator().manual_seed(5)).numpy()
    np.testing.assert_array_equal(got, policy.normalizer.unnormalize("action", ref).astype(np.float32))
    direct = load_policy(tmp_path / "checkpoints" / "latest.pt", device="cpu", seed=5)  # a file works too
    np.testing.assert_array_equal(direct.predict_inputs(batch), got)


def test_ema_and_raw_weights_differ(store: Path, run: Path) -> None:
    obs = observation_at(EpisodeStore(store).episode(1), 0.3)
    ema = load_policy(run, device="cpu").predict(obs)
    raw = load_policy(run, device="cpu", use_ema=False).predict(obs)
    assert not np.allclose(ema, raw)


def test_dp_policy_predicts(store: Path, tmp_path: Path) -> None:
    run = train(tiny_config("max_steps=1", "model.inference_steps=2", policy="dp"), store, tmp_path / "dp").run_dir
    policy = load_policy(run, device="cpu")
    a = policy.predict(observation_at(EpisodeStore(store).episode(0), 1.0))
    assert a.shape == (ACTION_HORIZON, ACTION_DIM) and np.isfinite(a).all()


def test_missing_and_broken_runs_are_clear_errors(run: Path, tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="no such run folder"):
        load_policy(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="no checkpoint yet"):
        load_policy(tmp_path / "empty")
    broken = tmp_path / "broken"
    shutil.copytree(run, broken)
    latest = broken / "checkpoints" / "latest.pt"
    latest.unlink()  # a hard link: replace it instead of truncating the shared file
    latest.write_bytes((run / "checkpoints" / "latest.pt").read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="cannot read"):
        load_policy(broken)
