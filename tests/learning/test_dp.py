"""Diffusion Policy baseline on tiny configs: shapes, seeds, learning, masking, checkpoints, the full-size build."""

from __future__ import annotations

import io
from collections.abc import Iterator

import pytest
import torch

from polyumi.learning.errors import ConfigError
from polyumi.learning.models import DiffusionPolicy, DPConfig, ResNet18, count_parameters
from polyumi.learning.models.base import check_groups
from polyumi.learning.models.encoders import SpatialSoftmax

# Full-size parameter counts, locked so an accidental architecture change shows up here (docs/diffusion-policy.md).
FULL_SIZE_PARAMETERS = 78_715_050
FULL_SIZE_ENCODER = 11_197_088
FULL_SIZE_TWO_CAMERAS = 91_747_146


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    """Tiny models gain nothing from intra-op threads, and spinning OpenMP threads crawl on a shared 2-core box."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def make_obs(cfg: DPConfig, batch: int, seed: int = 0, *, action: bool = True) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    s, h = cfg.image_size, cfg.history
    obs = {
        "wrist": torch.rand(batch, h, 3, s, s, generator=gen),
        "tactile": torch.rand(batch, h, 3, s, s, generator=gen),
        "audio": torch.randn(batch, 3, 128, 48, generator=gen),
        "state": torch.rand(batch, h, cfg.state_dim, generator=gen) * 2 - 1,
    }
    if action:
        obs["action"] = torch.rand(batch, cfg.action_horizon, cfg.action_dim, generator=gen) * 2 - 1
    return obs


def test_full_size_structure() -> None:
    with torch.device("meta"):
        model = DiffusionPolicy(DPConfig())
    cfg = model.config
    assert cfg.cameras == ("wrist",) and cfg.diffusion_steps == 100 and cfg.inference_steps == 10
    assert cfg.beta_schedule == "squaredcos_cap_v2" and cfg.prediction == "epsilon"
    assert isinstance(model.encoders["wrist"].trunk, ResNet18) and model.encoders["wrist"].trunk.out_channels == 512
    assert model.cond_dim == 2 * (64 + 16)
    assert [level.res1.out_ch for level in model.unet.down] == [256, 512, 1024]  # type: ignore[union-attr]
    n = count_parameters(model)
    groups = model.param_groups()
    check_groups(model, groups)
    enc = sum(p.numel() for p in groups["encoder"])
    msg = f"full-size Diffusion Policy: {n:,} parameters ({enc:,} encoder, {n - enc:,} U-Net)"
    print(msg)  # visible with pytest -s
    assert (n, enc) == (FULL_SIZE_PARAMETERS, FULL_SIZE_ENCODER), msg
    with torch.device("meta"):
        both = DiffusionPolicy(DPConfig(cameras=("wrist", "tactile")))
    assert count_parameters(both) == FULL_SIZE_TWO_CAMERAS  # a second ResNet-18 + its keypoints, wider FiLM


def test_encoders_are_the_shared_module() -> None:
    model = DiffusionPolicy(DPConfig.tiny(cameras=("wrist", "tactile")))
    assert set(model.encoders) == {"wrist", "tactile"}
    for enc in model.encoders.values():
        assert type(enc.trunk) is ResNet18 and isinstance(enc.pool, SpatialSoftmax)
    assert model.encoders["wrist"].trunk is not model.encoders["tactile"].trunk  # one ResNet per camera


@pytest.mark.parametrize("cameras", [("wrist",), ("wrist", "tactile")])
@pytest.mark.parametrize("pool", ["spatial_softmax", "avg"])
def test_shapes(cameras: tuple[str, ...], pool: str) -> None:
    model = DiffusionPolicy(DPConfig.tiny(cameras=cameras, pool=pool))
    obs = make_obs(model.config, 3)
    assert model.global_cond(obs).shape == (3, model.cond_dim)
    assert model.sample(obs).shape == (3, 16, 10)
    assert model.sample(obs, steps=100).shape == (3, 16, 10)
    loss = model.loss(obs)
    assert loss.dim() == 0 and torch.isfinite(loss)


def test_unet_three_levels_round_trips_the_horizon() -> None:
    model = DiffusionPolicy(DPConfig.tiny(down_dims=(16, 32, 64)))
    out = model.unet(torch.randn(2, 16, 10), torch.tensor([3, 70]), torch.randn(2, model.cond_dim))
    assert out.shape == (2, 16, 10)


def test_unused_camera_is_never_read() -> None:
    model = DiffusionPolicy(DPConfig.tiny())
    obs = make_obs(model.config, 2, action=False)
    del obs["tactile"], obs["audio"]
    assert model.sample(obs).shape == (2, 16, 10)
    del obs["state"]
    with pytest.raises(ConfigError, match="state"):
        model.sample(obs)
    assert DiffusionPolicy(DPConfig.tiny(use_state=False)).sample(
        {"wrist": make_obs(DPConfig.tiny(), 1)["wrist"]}
    ).shape == (1, 16, 10)


def test_seeded_determinism() -> None:
    torch.manual_seed(7)
    a = DiffusionPolicy(DPConfig.tiny())
    torch.manual_seed(7)
    b = DiffusionPolicy(DPConfig.tiny())
    for (na, pa), (nb, pb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert na == nb and torch.equal(pa, pb), na
    obs = make_obs(a.config, 2, action=False)
    s1 = a.sample(obs, generator=torch.Generator().manual_seed(1))
    s2 = a.sample(obs, generator=torch.Generator().manual_seed(1))
    s3 = a.sample(obs, generator=torch.Generator().manual_seed(2))
    assert torch.equal(s1, s2) and not torch.allclose(s1, s3)
    batch = make_obs(a.config, 2)
    assert torch.equal(
        a.loss(batch, generator=torch.Generator().manual_seed(0)),
        a.loss(batch, generator=torch.Generator().manual_seed(0)),
    )


@pytest.mark.slow
def test_loss_falls_on_a_tiny_batch() -> None:
    torch.manual_seed(0)
    model = DiffusionPolicy(DPConfig.tiny(image_size=32))
    batch = make_obs(model.config, 2)
    # A fixed evaluation: the batch repeated under one set of noise draws, so the comparison is not luck.
    big = {k: v.repeat(16, *([1] * (v.dim() - 1))) for k, v in batch.items()}

    def evaluate() -> float:
        with torch.no_grad():
            return float(model.loss(big, generator=torch.Generator().manual_seed(123)))

    before = evaluate()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(0)
    for _ in range(80):
        loss = model.loss(batch, generator=gen)
        opt.zero_grad()
        loss.backward()  # type: ignore[no-untyped-call]
        opt.step()
    after = evaluate()
    print(f"loss {before:.3f} -> {after:.3f}")
    assert after < 0.9 * before, (before, after)


def test_gradients_reach_every_parameter() -> None:
    torch.manual_seed(0)
    model = DiffusionPolicy(DPConfig.tiny(cameras=("wrist", "tactile")))
    groups = model.param_groups()
    check_groups(model, groups)
    names = {id(p): n for n, p in model.named_parameters()}
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    batch = make_obs(model.config, 2)
    gen = torch.Generator().manual_seed(0)
    for _ in range(2):  # the ResNets' zero-init residual scales open after one step
        opt.zero_grad()
        model.loss(batch, generator=gen).backward()  # type: ignore[no-untyped-call]
        opt.step()
    for group, params in groups.items():
        dead = [names[id(p)] for p in params if p.grad is None or torch.count_nonzero(p.grad) == 0]
        assert not dead, f"{group}: no gradient for {dead}"


@pytest.mark.parametrize("masked", ["wrist", "state"])
def test_masked_modality_cannot_reach_the_action(masked: str) -> None:
    torch.manual_seed(0)
    model = DiffusionPolicy(DPConfig.tiny(masked_modalities=(masked,)))
    open_model = DiffusionPolicy(DPConfig.tiny())
    open_model.load_state_dict(model.state_dict())
    a = make_obs(model.config, 2, seed=1, action=False)
    b = dict(a)
    b[masked] = make_obs(model.config, 2, seed=2, action=False)[masked]

    def run(m: DiffusionPolicy, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        return m.sample(obs, steps=2, generator=torch.Generator().manual_seed(0))

    assert torch.equal(run(model, a), run(model, b))
    assert not torch.allclose(run(open_model, a), run(open_model, b))


def test_state_dict_round_trip_predicts_identically() -> None:
    torch.manual_seed(0)
    model = DiffusionPolicy(DPConfig.tiny())
    buf = io.BytesIO()
    torch.save(model.state_dict(), buf)
    buf.seek(0)
    torch.manual_seed(1)
    clone = DiffusionPolicy(DPConfig.tiny())
    clone.load_state_dict(torch.load(buf, weights_only=True))
    obs = make_obs(model.config, 2, action=False)
    assert torch.equal(
        model.sample(obs, generator=torch.Generator().manual_seed(0)),
        clone.sample(obs, generator=torch.Generator().manual_seed(0)),
    )


def test_uint8_images_match_float_over_255() -> None:
    torch.manual_seed(0)
    model = DiffusionPolicy(DPConfig.tiny(cameras=("wrist", "tactile"))).eval()
    obs = make_obs(model.config, 2, action=False)
    gen = torch.Generator().manual_seed(4)
    for cam in ("wrist", "tactile"):
        obs[cam] = torch.randint(0, 256, obs[cam].shape, dtype=torch.uint8, generator=gen)
    unit = {k: v.float() / 255 if v.dtype == torch.uint8 else v for k, v in obs.items()}
    with torch.no_grad():
        assert torch.equal(model.global_cond(obs), model.global_cond(unit))


@pytest.mark.parametrize("spacing", ["trailing", "leading"])
def test_sample_uses_the_configured_spacing(spacing: str) -> None:
    model = DiffusionPolicy(DPConfig.tiny(timestep_spacing=spacing))
    seen: list[int] = []
    hook = model.unet.register_forward_pre_hook(lambda _m, args: seen.append(int(args[1][0])))
    model.sample(make_obs(model.config, 1, action=False), steps=4)
    hook.remove()
    assert seen == ([99, 74, 49, 24] if spacing == "trailing" else [75, 50, 25, 0])
