"""Shared model parts: encoders, registry, configs, flow matching and the DDPM/DDIM schedule."""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest
import torch

from polyumi.learning.errors import ConfigError
from polyumi.learning.models import (
    POLICIES,
    AudioCNN,
    DiffusionPolicy,
    DPConfig,
    ResNet18,
    StateMLP,
    Vista,
    VistaConfig,
    build_policy,
    config_for,
    config_from_dict,
    config_to_dict,
    count_parameters,
    mask_inputs,
)
from polyumi.learning.models.diffusion import DDPMSchedule, make_betas
from polyumi.learning.models.encoders import group_count, norm2d
from polyumi.learning.models.flow import euler_integrate, interpolate, sample_time, target_velocity


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    """Tiny models gain nothing from intra-op threads, and spinning OpenMP threads crawl on a shared 2-core box."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_resnet18_is_stride_32_with_groupnorm() -> None:
    net = ResNet18(width=16)
    assert net.out_channels == 128
    out = net(torch.rand(2, 3, 64, 96))
    assert out.shape == (2, 128, 2, 3)
    assert any(isinstance(m, torch.nn.GroupNorm) for m in net.modules())
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in ResNet18(width=16, norm="batch").modules())


@pytest.mark.parametrize(("channels", "groups"), [(512, 32), (64, 32), (32, 16), (16, 8), (8, 4), (24, 8), (2, 1)])
def test_group_norm_groups_keep_two_channels(channels: int, groups: int) -> None:
    assert group_count(channels) == groups
    norm = norm2d("group", channels)
    assert isinstance(norm, torch.nn.GroupNorm) and norm.num_groups == groups
    assert channels // groups >= 2 or groups == 1
    # the tiny stems (width 16) are no instance norm: every GroupNorm has >= 2 channels per group
    tiny = [m for m in ResNet18(width=16).modules() if isinstance(m, torch.nn.GroupNorm)]
    assert tiny and all(m.num_channels // m.num_groups >= 2 for m in tiny)


def test_image_encoders_read_uint8_as_float_over_255() -> None:
    torch.manual_seed(0)
    u8 = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8, generator=torch.Generator().manual_seed(1))
    unit = u8.float() / 255
    for net in (ResNet18(width=16), ResNet18(width=16, norm="batch").eval()):
        assert torch.equal(net(u8), net(unit))
    with pytest.raises(ConfigError, match=r"dtype torch\.int64"):
        ResNet18(width=16)(u8.long())


def test_resnet18_full_width_has_resnet18_size() -> None:
    net = ResNet18()
    assert net.out_channels == 512
    # torchvision's resnet18 has 11,689,512 parameters, 513,000 of them in the fc classifier we leave out;
    # GroupNorm has the same affine parameters as BatchNorm.
    assert count_parameters(net) == 11_689_512 - 513_000


def test_audio_cnn_gives_96_tokens_from_log_mel() -> None:
    net = AudioCNN(width=16)
    out = net(torch.randn(2, 3, 128, 48))
    assert out.shape == (2, 64, 16, 6)
    assert net.num_tokens == 96
    assert AudioCNN(width=16, grid=(8, 3))(torch.randn(1, 3, 128, 48)).shape == (1, 64, 8, 3)


def test_audio_cnn_stride_two_halves_the_first_map_and_keeps_the_grid() -> None:
    net = AudioCNN(width=16, grid=(8, 3), stride=2)
    assert net.net[:3](torch.randn(1, 3, 128, 48)).shape == (1, 16, 64, 24)
    assert net(torch.randn(2, 3, 128, 48)).shape == (2, 64, 8, 3)
    assert VistaConfig.tiny().audio_stride == 2 and VistaConfig().audio_stride == 1  # the full model: as designed


def test_state_mlp_keeps_leading_dims() -> None:
    assert StateMLP(16, 32)(torch.randn(3, 2, 16)).shape == (3, 2, 32)


@pytest.mark.parametrize(
    ("factory", "message"),
    [
        (lambda: ResNet18(width=12), "multiple of 8"),
        (lambda: ResNet18(norm="layer"), "norm"),
        (lambda: AudioCNN(grid=(0, 6)), "grid"),
        (lambda: AudioCNN(stride=3), "stride"),
        (lambda: VistaConfig(audio_stride=0), "audio_stride"),
        (lambda: VistaConfig(audio_stride=3), "audio_stride: expected 1 or 2"),
        (lambda: VistaConfig(d_model=100), "d_model: expected a positive multiple of fusion_heads (8), got 100"),
        (lambda: VistaConfig(image_size=200), "image_size"),
        (lambda: VistaConfig(masked_modalities=("smell",)), "masked_modalities"),
        (lambda: VistaConfig(time_distribution="lognormal"), "time_distribution"),
        (lambda: VistaConfig(dit_layers=0), "dit_layers"),
        (lambda: DPConfig(cameras=("front",)), "cameras"),
        (lambda: DPConfig(down_dims=(30, 60)), "down_dims"),
        (lambda: DPConfig(inference_steps=200), "inference_steps"),
        (lambda: DPConfig(action_horizon=10), "action_horizon"),
        (lambda: DPConfig(kernel_size=4), "kernel_size"),
    ],
)
def test_configs_reject_bad_values(factory: object, message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        factory()  # type: ignore[operator]


def test_registry_builds_both_policies() -> None:
    assert set(POLICIES) == {"vista", "dp"}
    assert isinstance(build_policy("vista", VistaConfig.tiny()), Vista)
    assert isinstance(build_policy("dp", DPConfig.tiny()), DiffusionPolicy)
    with pytest.raises(ConfigError, match="expected one of"):
        build_policy("mulsa", VistaConfig.tiny())
    with pytest.raises(ConfigError, match="expected a VistaConfig"):
        build_policy("vista", DPConfig.tiny())


def test_config_for_presets_and_overrides() -> None:
    assert config_for("vista") == VistaConfig()
    assert config_for("vista", "tiny") == VistaConfig.tiny()
    cfg = config_for("dp", "tiny", cameras=["wrist", "tactile"], down_dims=[16, 32], n_groups=4)
    assert cfg.cameras == ("wrist", "tactile") and cfg.down_dims == (16, 32)
    assert config_for("vista", "tiny", mlp_ratio=3).mlp_ratio == 3.0
    with pytest.raises(ConfigError, match="unknown keys"):
        config_for("vista", "tiny", d_modle=32)
    with pytest.raises(ConfigError, match="preset"):
        config_for("vista", "huge")
    with pytest.raises(ConfigError, match="d_model"):
        config_for("vista", "tiny", d_model=66)


@pytest.mark.parametrize("name", ["vista", "dp"])
@pytest.mark.parametrize("preset", ["full", "tiny"])
def test_config_dict_round_trip(name: str, preset: str) -> None:
    import json

    cfg = config_for(name, preset, masked_modalities=["audio"])
    d = json.loads(json.dumps(config_to_dict(cfg)))
    assert config_from_dict(name, d) == cfg
    with pytest.raises(ConfigError, match="unknown keys"):
        config_from_dict(name, {**d, "extra": 1})


def test_mask_inputs_zeroes_only_masked() -> None:
    obs = {"audio": torch.ones(2, 3), "state": torch.ones(2, 4), "wrist": torch.full((2, 1), 7, dtype=torch.uint8)}
    out = mask_inputs(obs, ("audio", "tactile", "wrist"))
    assert torch.equal(out["audio"], torch.zeros(2, 3))
    assert out["wrist"].dtype == torch.uint8 and torch.count_nonzero(out["wrist"]) == 0  # same dtype, zeros
    assert out["state"] is obs["state"]
    assert torch.equal(obs["audio"], torch.ones(2, 3))  # the caller's dict is untouched


def _uint8_batch(cfg: VistaConfig | DPConfig, n: int) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(3)
    s, h = cfg.image_size, cfg.history
    return {
        "wrist": torch.randint(0, 256, (n, h, 3, s, s), dtype=torch.uint8, generator=gen),
        "tactile": torch.randint(0, 256, (n, h, 3, s, s), dtype=torch.uint8, generator=gen),
        "audio": torch.randn(n, 3, 128, 48, generator=gen),
        "state": torch.rand(n, h, 16, generator=gen) * 2 - 1,
        "action": torch.rand(n, 16, 10, generator=gen) * 2 - 1,
    }


@pytest.mark.parametrize("name", ["vista", "dp"])
@pytest.mark.parametrize("masked", [(), ("wrist",)])
def test_policies_take_uint8_or_unit_float_images_alike(name: str, masked: tuple[str, ...]) -> None:
    torch.manual_seed(0)
    model = build_policy(name, config_for(name, "tiny", image_size=32, masked_modalities=list(masked),
                                          cameras=["wrist", "tactile"]) if name == "dp"
                         else config_for(name, "tiny", image_size=32, masked_modalities=list(masked)))
    with torch.no_grad():
        for p in model.parameters():  # open VisTA's zero-initialised gates so the output depends on the input
            p.add_(torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())) * 0.05)
    u8 = _uint8_batch(model.config, 2)
    unit = {k: v.float() / 255 if v.dtype == torch.uint8 else v for k, v in u8.items()}
    for batch in (u8, unit):
        batch["action"] = u8["action"]

    def run(batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        loss = model.loss(batch, generator=torch.Generator().manual_seed(0))
        return loss, model.sample(batch, steps=2, generator=torch.Generator().manual_seed(0))

    (l8, s8), (lf, sf) = run(u8), run(unit)
    assert torch.equal(l8, lf) and torch.equal(s8, sf)
    assert s8.dtype == torch.float32


@pytest.mark.parametrize("name", ["vista", "dp"])
def test_sample_runs_in_eval_mode_and_restores_the_callers_mode(name: str) -> None:
    """With BatchNorm stems and dropout, sampling in train mode changes nothing and gives the eval-mode output."""
    torch.manual_seed(0)
    if name == "vista":
        cfg: VistaConfig | DPConfig = config_for("vista", "tiny", image_size=32, stem_norm="batch", dropout=0.3)
    else:
        cfg = config_for("dp", "tiny", image_size=32, resnet_norm="batch")
    model = build_policy(name, cfg)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=torch.Generator().manual_seed(p.numel())) * 0.05)
    obs = _uint8_batch(cfg, 3)
    del obs["action"]
    before = {k: v.clone() for k, v in model.state_dict().items()}
    model.train()
    frozen = next(m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d))
    frozen.eval()  # a caller's mixed modes come back exactly as they were
    out_train = model.sample(obs, steps=2, generator=torch.Generator().manual_seed(0))
    assert model.training and not frozen.training
    assert all(m.training for m in model.modules() if m is not frozen and isinstance(m, torch.nn.BatchNorm2d))
    after = model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before), "sampling changed BatchNorm running stats"
    assert not out_train.requires_grad
    model.eval()
    out_eval = model.sample(obs, steps=2, generator=torch.Generator().manual_seed(0))
    assert not any(m.training for m in model.modules())
    assert torch.equal(out_train, out_eval)


# ---- flow matching -------------------------------------------------------------------------------------------


def test_flow_path_endpoints_and_target() -> None:
    x0, noise = torch.randn(4, 16, 10), torch.randn(4, 16, 10)
    assert torch.allclose(interpolate(x0, noise, torch.zeros(4)), x0)
    assert torch.allclose(interpolate(x0, noise, torch.ones(4)), noise)
    # d x_tau / d tau by finite differences equals the target velocity.
    tau = torch.full((4,), 0.3)
    fd = (interpolate(x0, noise, tau + 1e-3) - interpolate(x0, noise, tau - 1e-3)) / 2e-3
    assert torch.allclose(fd, target_velocity(x0, noise), atol=1e-3)


@pytest.mark.parametrize("steps", [1, 3, 10])
def test_euler_with_exact_velocity_reaches_target(steps: int) -> None:
    gen = torch.Generator().manual_seed(0)
    x0 = torch.randn(3, 16, 10, generator=gen)
    noise = torch.randn(3, 16, 10, generator=gen)
    # The straight path's velocity is constant, so Euler is exact at any step count ...
    out = euler_integrate(lambda x, tau: target_velocity(x0, noise), noise, steps)
    assert torch.allclose(out, x0, atol=1e-5)
    # ... and so is the marginal field of a point target, v(x, tau) = (x - x0) / tau.
    out = euler_integrate(lambda x, tau: (x - x0) / tau.view(-1, 1, 1), noise, steps)
    assert torch.allclose(out, x0, atol=1e-5)
    with pytest.raises(ConfigError):
        euler_integrate(lambda x, tau: x, noise, 0)


def test_time_distribution_beta_and_uniform() -> None:
    gen = torch.Generator().manual_seed(0)
    tau = sample_time(200_000, "beta", generator=gen)
    assert float(tau.min()) >= 0.001 and float(tau.max()) <= 1.0
    s = (tau - 0.001) / 0.999
    assert abs(float(s.mean()) - 0.6) < 0.005  # Beta(1.5, 1): mean a / (a + b) = 0.6
    assert abs(float((s < 0.5).float().mean()) - 0.5**1.5) < 0.005  # CDF s^1.5
    u = (sample_time(200_000, "uniform", generator=gen) - 0.001) / 0.999
    assert abs(float(u.mean()) - 0.5) < 0.005
    with pytest.raises(ConfigError):
        sample_time(3, "normal")


# ---- DDPM / DDIM ---------------------------------------------------------------------------------------------


def test_squaredcos_betas() -> None:
    betas = make_betas(100)
    assert betas.shape == (100,) and float(betas.max()) <= 0.999 and float(betas.min()) > 0
    abar = torch.cumprod(1 - betas, 0)
    assert torch.all(abar[1:] < abar[:-1])
    # alpha_bar follows cos^2 of the normalized time (relative to t = 0).
    f = [math.cos(((t / 100) + 0.008) / 1.008 * math.pi / 2) ** 2 for t in (0, 50)]
    assert float(abar[49]) == pytest.approx(f[1] / f[0], rel=1e-6)
    assert float(abar[-1]) < 1e-3
    with pytest.raises(ConfigError):
        make_betas(10, "sigmoid")


def test_ddim_timesteps_spacing() -> None:
    trailing = DDPMSchedule(100)  # the default: the first step is the last training step, t = 99
    assert trailing.ddim_timesteps(10) == [99, 89, 79, 69, 59, 49, 39, 29, 19, 9]
    assert trailing.ddim_timesteps(3) == [99, 66, 32]  # diffusers: round(arange(100, 0, -100/3)) - 1
    assert trailing.ddim_timesteps(1) == [99]
    leading = DDPMSchedule(100, timestep_spacing="leading")
    assert leading.ddim_timesteps(10) == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    for sched in (trailing, leading):
        assert sched.ddim_timesteps(100) == list(range(99, -1, -1))
        with pytest.raises(ConfigError):
            sched.ddim_timesteps(101)
    with pytest.raises(ConfigError, match="timestep_spacing"):
        DDPMSchedule(100, timestep_spacing="linspace")
    with pytest.raises(ConfigError, match="timestep_spacing"):
        DPConfig(timestep_spacing="linspace")
    assert DPConfig().timestep_spacing == "trailing" and DPConfig().use_clipped_model_output is False


def _oracle_eps(sched: DDPMSchedule, x0: torch.Tensor, x_t: torch.Tensor, t: int) -> torch.Tensor:
    a = float(sched.alphas_cumprod[t])
    return (x_t - math.sqrt(a) * x0) / math.sqrt(1 - a)


@pytest.mark.parametrize("spacing", ["trailing", "leading"])
@pytest.mark.parametrize("steps", [100, 10, 1])
def test_ddim_with_true_noise_returns_x0(steps: int, spacing: str) -> None:
    # float64: at t = 99 (trailing) sqrt(abar) is 5e-4, so float32 rounding of eps alone would move x0 by ~1e-4.
    sched = DDPMSchedule(100, timestep_spacing=spacing)
    gen = torch.Generator().manual_seed(1)
    x0 = (torch.rand(2, 16, 10, generator=gen) * 1.8 - 0.9).double()
    noise = torch.randn(2, 16, 10, generator=gen).double()
    ts = sched.ddim_timesteps(steps)
    x = sched.add_noise(x0, noise, torch.full((2,), ts[0]))
    for i, t in enumerate(ts):
        eps = _oracle_eps(sched, x0, x, t)
        if i == 0:
            assert torch.allclose(eps, noise, atol=1e-8)  # the oracle predicts the true noise
        x = sched.ddim_step(x, eps, t, ts[i + 1] if i + 1 < len(ts) else -1)
    assert torch.allclose(x, x0, atol=1e-8)


@pytest.mark.parametrize("spacing", ["trailing", "leading"])
def test_ddim_10_steps_from_pure_noise_samples_a_two_point_target(spacing: str) -> None:
    """The Bayes-optimal denoiser of the data {-c, +c} (equal weights): 10 DDIM steps from N(0, 1), as `sample`
    starts, land on the two points in equal shares, with either spacing."""
    sched = DDPMSchedule(100, timestep_spacing=spacing)
    c = 0.6

    def eps(x: torch.Tensor, t: int) -> torch.Tensor:
        a = float(sched.alphas_cumprod[t])
        mean_x0 = c * torch.tanh(math.sqrt(a) * c * x / (1 - a))  # E[x0 | x_t]
        return (x - math.sqrt(a) * mean_x0) / math.sqrt(1 - a)

    x = torch.randn(4000, 1, 1, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    ts = sched.ddim_timesteps(10)
    for i, t in enumerate(ts):
        x = sched.ddim_step(x, eps(x, t), t, ts[i + 1] if i + 1 < len(ts) else -1)
    err = (x.abs() - c).abs()
    assert float((x > 0).double().mean()) == pytest.approx(0.5, abs=0.03)
    assert float(err.median()) < 1e-3 and float(err.mean()) < 0.02, (float(err.median()), float(err.mean()))


def test_ddim_keeps_the_networks_epsilon_unless_told() -> None:
    """diffusers' use_clipped_model_output=False (the default): x0 is clipped, epsilon stays the model's."""
    x = torch.full((1, 2, 1), 0.5, dtype=torch.float64)
    out = torch.full((1, 2, 1), -3.0, dtype=torch.float64)  # implies x0 far outside [-1, 1]
    t, t_prev = 49, 39
    a_t, a_p = (float(DDPMSchedule(100).alphas_cumprod[k]) for k in (t, t_prev))
    x0_clip = max(-1.0, min(1.0, (0.5 - math.sqrt(1 - a_t) * -3.0) / math.sqrt(a_t)))
    assert x0_clip == 1.0
    raw = DDPMSchedule(100).ddim_step(x, out, t, t_prev)
    assert torch.allclose(raw, torch.full_like(x, math.sqrt(a_p) * x0_clip + math.sqrt(1 - a_p) * -3.0))
    eps_clip = (0.5 - math.sqrt(a_t) * x0_clip) / math.sqrt(1 - a_t)
    clipped = DDPMSchedule(100, use_clipped_model_output=True).ddim_step(x, out, t, t_prev)
    assert torch.allclose(clipped, torch.full_like(x, math.sqrt(a_p) * x0_clip + math.sqrt(1 - a_p) * eps_clip))
    unclipped = DDPMSchedule(100, clip_sample=False).ddim_step(x, out, t, t_prev)
    assert float(unclipped.max()) > 1.0  # no clipping at all


def test_ddpm_ancestral_with_true_noise_returns_x0() -> None:
    sched = DDPMSchedule(100)
    gen = torch.Generator().manual_seed(2)
    x0 = torch.rand(2, 16, 10, generator=gen) * 1.8 - 0.9
    x = torch.randn(2, 16, 10, generator=gen)
    for t in range(99, -1, -1):
        x = sched.ddpm_step(x, _oracle_eps(sched, x0, x, t), t, generator=gen)
    assert torch.allclose(x, x0, atol=1e-4)


def test_add_noise_matches_closed_form() -> None:
    sched = DDPMSchedule(100)
    x0, noise = torch.ones(3, 2, 2), torch.full((3, 2, 2), 2.0)
    t = torch.tensor([0, 50, 99])
    out = sched.add_noise(x0, noise, t)
    for i, ti in enumerate(t.tolist()):
        a = float(sched.alphas_cumprod[ti])
        assert torch.allclose(out[i], torch.full((2, 2), math.sqrt(a) + 2 * math.sqrt(1 - a)))


@pytest.mark.parametrize("name", ["vista", "dp"])
def test_bf16_autocast_runs_and_integrates_in_float32(name: str) -> None:
    torch.manual_seed(0)
    model = build_policy(name, config_for(name, "tiny", image_size=32))
    cfg = model.config
    gen = torch.Generator().manual_seed(0)
    batch = {
        "wrist": torch.rand(2, 2, 3, 32, 32, generator=gen),
        "tactile": torch.rand(2, 2, 3, 32, 32, generator=gen),
        "audio": torch.randn(2, 3, 128, 48, generator=gen),
        "state": torch.rand(2, 2, 16, generator=gen),
        "action": torch.rand(2, cfg.action_horizon, cfg.action_dim, generator=gen) * 2 - 1,
    }
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss = model.loss(batch)
        out = model.sample(batch, steps=2)
    assert loss.dtype == torch.float32 and torch.isfinite(loss)
    assert out.dtype == torch.float32 and out.shape == (2, 16, 10)
