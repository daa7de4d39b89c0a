"""TrainConfig loading and validation, the LR schedule, EMA, checkpoint files and parameter groups."""

from __future__ import annotations

import itertools
import json
import math
import random
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from polyumi.learning.errors import CheckpointError, ConfigError
from polyumi.learning.train import checkpoint as ckpt
from polyumi.learning.train.config import (
    RESUME_COMPATIBLE,
    TrainConfig,
    apply_set,
    diff_configs,
    incompatible_changes,
    load_config,
    parse_value,
    resolve_config,
)
from polyumi.learning.train.ema import EMA
from polyumi.learning.train.loop import no_decay_names, optimizer_groups
from polyumi.learning.train.schedule import make_scheduler, warmup_cosine


def test_defaults_are_the_contract() -> None:
    cfg = resolve_config({})
    assert cfg.policy == "vista" and cfg.preset == "full"
    assert cfg.optim.lr_encoder == 1e-4 and cfg.optim.lr_head == 3e-4
    assert cfg.optim.weight_decay == 1e-4 and cfg.optim.grad_clip == 1.0
    assert cfg.ema_decay == 0.999 and cfg.device == "auto" and cfg.bf16
    assert cfg.model["d_model"] == 624 and cfg.data.image_size == 224 and cfg.data.history == 2


def test_round_trip_through_json_is_identity() -> None:
    cfg = load_config(None, ["preset=tiny", "model.masked_modalities=['audio']", "data.augment.enabled=true"])
    again = resolve_config(json.loads(cfg.to_json()))
    assert again == cfg
    assert again.model["masked_modalities"] == ["audio"]
    assert again.model_config().masked_modalities == ("audio",)
    assert again.data.augment.enabled is True


def test_toml_file_then_sets_then_fixed(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text('policy = "vista"\nseed = 3\n[optim]\nlr_head = 1e-3\nwarmup_steps = 7\n[data]\nbatch_size = 4\n')
    cfg = load_config(f, ["optim.lr_head=2e-3", "preset=tiny"], policy="dp")
    assert cfg.policy == "dp"  # --policy wins over the file
    assert cfg.seed == 3 and cfg.optim.warmup_steps == 7 and cfg.data.batch_size == 4
    assert cfg.optim.lr_head == 2e-3  # --set wins over the file
    assert cfg.model["image_size"] == cfg.data.image_size == 64  # the tiny model's size reaches the dataset


def test_parse_value_is_toml_with_bare_strings() -> None:
    assert parse_value("3") == 3 and parse_value("1e-4") == 1e-4 and parse_value("true") is True
    assert parse_value('["audio", "state"]') == ["audio", "state"]
    assert parse_value("dp") == "dp" and parse_value('"x y"') == "x y" and parse_value("cuda:1") == "cuda:1"


@pytest.mark.parametrize(("sets", "message"), [
    (["optim.lrhead=1e-3"], "optim.lrhead: unknown key; did you mean 'lr_head'"),
    (["epoch=3"], "epoch: unknown key; did you mean 'epochs'"),
    (["data.augment.jiter=1"], "data.augment.jiter: unknown key"),
    (["model.d_modle=64"], "d_modle"),
    (["epochs=0"], "epochs: expected > 0, got 0"),
    (["epochs=1.5"], "epochs: expected an integer, got 1.5"),
    (["bf16=1"], "bf16: expected true or false"),
    (["optim.lr_head=-1"], "optim.lr_head: expected > 0"),
    (["optim.betas=[0.9]"], "optim.betas: expected a list of 2 values"),
    (["data.split_by=day"], "data.split_by: expected one of"),
    (["policy=foo"], "policy: expected one of ['dp', 'vista'], got 'foo'"),
    (["preset=huge"], "preset: expected one of"),
    (["device=tpu"], "device: expected 'auto', 'cpu'"),
    (["optim=3"], "optim: expected a table of keys"),
    (["seed"], "expected key=value"),
    (["seed.x=1"], None),
    (["data.image_size=96", "model.image_size=64"], "data.image_size = 96 but model.image_size = 64"),
    (["model.d_model=66", "preset=tiny"], "model.d_model: expected a positive multiple"),
])
def test_bad_keys_and_values_name_the_problem(sets: list[str], message: str | None) -> None:
    with pytest.raises(ConfigError) as err:
        load_config(None, sets)
    if message is not None:
        assert message in str(err.value)


def test_shared_keys_follow_the_side_that_set_them() -> None:
    assert load_config(None, ["preset=tiny", "data.image_size=96"]).model["image_size"] == 96
    assert load_config(None, ["preset=tiny", "model.history=3"]).data.history == 3
    assert load_config(None, ["policy=dp", "preset=tiny", "data.action_horizon=8"]).model["action_horizon"] == 8
    with pytest.raises(ConfigError, match="must agree"):
        TrainConfig(preset="tiny")  # constructed directly, the data side is still 224


def test_apply_set_refuses_to_descend_into_a_value() -> None:
    raw: dict[str, object] = {"seed": 1}
    with pytest.raises(ConfigError, match="seed is a value"):
        apply_set(raw, "seed.x=2")


def test_resume_compatibility() -> None:
    a = load_config(None, ["preset=tiny"]).to_dict()
    b = load_config(None, ["preset=tiny", "epochs=7", "data.num_workers=0", "max_steps=9"]).to_dict()
    c = load_config(None, ["preset=tiny", "optim.lr_head=1e-3", "model.masked_modalities=['audio']"]).to_dict()
    assert set(diff_configs(a, b)) == {"epochs", "data.num_workers", "max_steps"} <= RESUME_COMPATIBLE
    assert incompatible_changes(a, b) == {}
    assert set(incompatible_changes(a, c)) == {"optim.lr_head", "model.masked_modalities"}


def test_missing_toml_and_bad_toml(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("seed = = 3\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


# Schedule ----------------------------------------------------------------------------------------------------------

def test_warmup_then_cosine() -> None:
    f = [warmup_cosine(s, warmup_steps=10, total_steps=110, min_ratio=0.1) for s in range(130)]
    assert f[0] == pytest.approx(1 / 11) and f[9] == pytest.approx(10 / 11)
    assert all(b > a for a, b in itertools.pairwise(f[:11]))  # rising warm-up
    assert f[10] == pytest.approx(1.0)
    assert f[60] == pytest.approx(0.1 + 0.9 * 0.5)  # half-way down the cosine
    assert all(b <= a for a, b in itertools.pairwise(f[10:111]))
    assert f[110] == pytest.approx(0.1) and f[129] == pytest.approx(0.1)  # stays at the floor


def test_scheduler_keeps_each_group_base_lr() -> None:
    p1, p2 = nn.Parameter(torch.zeros(2)), nn.Parameter(torch.zeros(2))
    opt = torch.optim.AdamW([{"params": [p1], "lr": 1e-4}, {"params": [p2], "lr": 3e-4}])
    sched = make_scheduler(opt, warmup_steps=0, total_steps=4)
    assert [g["lr"] for g in opt.param_groups] == pytest.approx([1e-4, 3e-4])
    for _ in range(2):
        opt.step()
        sched.step()
    assert [g["lr"] for g in opt.param_groups] == pytest.approx([0.5e-4, 1.5e-4])


# EMA ------------------------------------------------------------------------------------------------------------------

def test_ema_warms_up_and_tracks() -> None:
    model = nn.Linear(2, 1)
    ema = EMA(model, 0.9)
    with torch.no_grad():
        model.weight.fill_(1.0)
    assert ema.current_decay() == pytest.approx(0.1)
    ema.update(model)
    for _ in range(200):
        ema.update(model)
    assert ema.current_decay() == 0.9
    w = ema.module.get_parameter("weight")
    assert torch.allclose(w, torch.ones_like(w), atol=1e-6)
    assert not any(p.requires_grad for p in ema.module.parameters())
    other = EMA(nn.Linear(2, 1), 0.9)
    other.load_state_dict(ema.state_dict())
    assert other.updates == 201 and torch.equal(other.module.get_parameter("weight"), w)
    with pytest.raises(ConfigError):
        EMA(model, 1.0)


# Checkpoint files ----------------------------------------------------------------------------------------------------

def test_checkpoint_round_trip_and_errors(tmp_path: Path) -> None:
    path = tmp_path / "c" / "x.pt"
    ckpt.save_checkpoint(path, {"step": 3, "w": torch.arange(4), "rng": ckpt.capture_rng()})
    state = ckpt.load_checkpoint(path)
    assert state["step"] == 3 and torch.equal(state["w"], torch.arange(4))
    assert [p.name for p in path.parent.iterdir()] == ["x.pt"]  # no temporary left behind
    with pytest.raises(CheckpointError, match="no checkpoint"):
        ckpt.load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot read"):
        ckpt.load_checkpoint(tmp_path / "junk.pt")
    torch.save({"format": "other"}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a polyumi checkpoint"):
        ckpt.load_checkpoint(tmp_path / "other.pt")
    torch.save({"format": ckpt.CHECKPOINT_FORMAT, "version": 99}, tmp_path / "v99.pt")
    with pytest.raises(CheckpointError, match="version 99"):
        ckpt.load_checkpoint(tmp_path / "v99.pt")


def test_atomic_write_keeps_the_old_file_on_failure(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "a.bin"
    ckpt.atomic_write_bytes(path, b"old")

    def boom(src: object, dst: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr("polyumi.learning.train.checkpoint.os.replace", boom)
    with pytest.raises(OSError, match="disk full"):
        ckpt.atomic_write_bytes(path, b"new")
    assert path.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin"]


def test_rng_capture_restore_replays_every_stream(tmp_path: Path) -> None:
    ckpt.seed_everything(5)
    state = ckpt.capture_rng()
    first = (random.random(), float(np.random.rand()), float(torch.rand(())))
    ckpt.save_checkpoint(tmp_path / "r.pt", {"rng": state})
    ckpt.restore_rng(ckpt.load_checkpoint(tmp_path / "r.pt")["rng"])  # through weights_only loading
    assert (random.random(), float(np.random.rand()), float(torch.rand(()))) == first


def test_prune_keeps_the_newest(tmp_path: Path) -> None:
    for step in (5, 10, 15, 20):
        (tmp_path / ckpt.checkpoint_name(step)).write_bytes(b"x")
    (tmp_path / ckpt.LATEST).write_bytes(b"x")
    ckpt.prune_checkpoints(tmp_path, 2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["latest.pt", "step_0000015.pt", "step_0000020.pt"]
    assert [s for s, _ in ckpt.step_checkpoints(tmp_path)] == [15, 20]


# Parameter groups ----------------------------------------------------------------------------------------------------

def test_no_weight_decay_on_norms_biases_and_embeddings() -> None:
    from polyumi.learning.models.registry import build_policy

    cfg = load_config(None, ["preset=tiny"])
    model = build_policy("vista", cfg.model_config())
    groups = optimizer_groups(model, cfg)
    by_name = {g["name"]: g for g in groups}
    assert set(by_name) == {"encoder", "encoder_no_decay", "head", "head_no_decay"}
    assert by_name["encoder"]["lr"] == cfg.optim.lr_encoder and by_name["head"]["lr"] == cfg.optim.lr_head
    assert by_name["head"]["weight_decay"] == cfg.optim.weight_decay
    assert by_name["head_no_decay"]["weight_decay"] == 0.0 and by_name["encoder_no_decay"]["weight_decay"] == 0.0
    all_ids = [id(p) for g in groups for p in g["params"]]
    assert len(all_ids) == len(set(all_ids)) == len(list(model.parameters()))
    exempt = no_decay_names(model)
    names = {id(p): n for n, p in model.named_parameters()}
    for g in groups:
        for p in g["params"]:
            assert (names[id(p)] in exempt) == (g["weight_decay"] == 0.0)
    decayed = [names[id(p)] for g in groups if g["weight_decay"] > 0 for p in g["params"]]
    assert decayed and all(model.get_parameter(n).ndim >= 2 and not n.endswith("_pos") for n in decayed)
    assert any(model.get_parameter(n).ndim == 1 for n in exempt)  # biases / norm weights
    assert {"wrist_pos", "time_pos", "action_pos"} <= exempt  # VisTA's learned token embeddings


def test_weight_decay_free_module_kinds() -> None:
    net = nn.Sequential(nn.Linear(3, 4), nn.LayerNorm(4), nn.Embedding(5, 4), nn.GroupNorm(2, 4))
    net.register_parameter("pos_embed", nn.Parameter(torch.zeros(1, 3, 4)))
    net.register_parameter("audio_pos", nn.Parameter(torch.zeros(3, 4)))
    net.register_parameter("positions", nn.Parameter(torch.zeros(3, 4)))  # not an embedding name: decayed
    assert no_decay_names(net) == {"0.bias", "1.weight", "1.bias", "2.weight", "3.weight", "3.bias", "pos_embed",
                                   "audio_pos"}
    assert math.isfinite(warmup_cosine(0, warmup_steps=0, total_steps=1))
