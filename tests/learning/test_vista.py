"""VisTA: the paper's full-size numbers, and tiny-config behaviour (shapes, seeds, learning, masking, checkpoints)."""

from __future__ import annotations

import io
import logging
from collections.abc import Iterator

import pytest
import torch

from polyumi.learning.errors import ConfigError
from polyumi.learning.models import MODALITIES, Vista, VistaConfig, count_parameters
from polyumi.learning.models.base import check_groups
from polyumi.learning.models.layers import CrossAttention, DiTBlock, FinalLayer, TransformerBlock

logger = logging.getLogger(__name__)

# The full-size parameter count, locked so an accidental architecture change shows up here (and in the log).
FULL_SIZE_PARAMETERS = 239_126_458


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    """Tiny models gain nothing from intra-op threads, and spinning OpenMP threads crawl on a shared 2-core box."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def make_obs(cfg: VistaConfig, batch: int, seed: int = 0, *, action: bool = True) -> dict[str, torch.Tensor]:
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


def perturb(model: torch.nn.Module, seed: int = 0, std: float = 0.05) -> None:
    """Give the zero-initialised gates and read-out non-zero values, so an untrained model depends on its input."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=gen) * std)


@pytest.fixture(scope="module")
def full_meta() -> Vista:
    """The full-size model on the meta device: real structure and parameter shapes, no memory or init cost."""
    with torch.device("meta"):
        return Vista(VistaConfig())


def test_full_size_numbers(full_meta: Vista) -> None:
    cfg = full_meta.config
    assert cfg.d_model == 624
    assert cfg.image_size == 224 and cfg.history == 2
    assert full_meta.wrist_stem.stride == 32 and full_meta.tactile_stem.stride == 32
    assert cfg.tokens_per_frame == 49
    assert cfg.audio_tokens == 96
    assert cfg.num_tokens == 294 == 2 * 49 + 2 * 49 + 96 + 2
    assert len(full_meta.fusion) == 8
    assert all(isinstance(b, TransformerBlock) and b.attn.heads == 8 for b in full_meta.fusion)
    assert len(full_meta.dit) == 18
    for blk in full_meta.dit:
        assert isinstance(blk, DiTBlock)
        assert blk.attn.heads == 8 and isinstance(blk.cross, CrossAttention) and blk.cross.heads == 8
        assert blk.adaLN.out_features == 9 * 624  # shift, scale, gate for self-attn, cross-attn and MLP
        # pre-norms are parameter-free: the modulation is all that scales and shifts them
        assert not blk.norm1.elementwise_affine and not blk.norm2.elementwise_affine
    assert isinstance(full_meta.final, FinalLayer) and full_meta.final.linear.out_features == 10
    assert full_meta.action_pos.shape == (16, 624)
    # embeddings: modality-specific spatial, shared temporal
    assert full_meta.wrist_pos.shape == full_meta.tactile_pos.shape == (49, 624)
    assert full_meta.audio_pos.shape == (96, 624) and full_meta.state_pos.shape == (1, 624)
    assert full_meta.time_pos.shape == (2, 624)
    n = count_parameters(full_meta)
    groups = full_meta.param_groups()
    check_groups(full_meta, groups)
    enc = sum(p.numel() for p in groups["encoder"])
    msg = f"full-size VisTA: {n:,} parameters ({enc:,} encoder, {n - enc:,} head)"
    print(msg)  # visible with pytest -s
    logger.info(msg)
    assert n == FULL_SIZE_PARAMETERS, msg


def test_full_size_token_shapes(full_meta: Vista) -> None:
    with torch.device("meta"):
        obs = make_obs(VistaConfig(image_size=32), 1)  # random values only for the dtype; shapes below
        obs = {
            "wrist": torch.empty(1, 2, 3, 224, 224),
            "tactile": torch.empty(1, 2, 3, 224, 224),
            "audio": torch.empty(1, 3, 128, 48),
            "state": torch.empty(1, 2, 16),
        }
        wrist = full_meta.wrist_stem(obs["wrist"].flatten(0, 1))
        assert wrist.shape == (2, 512, 7, 7)  # 49 tokens per frame, 98 over H = 2
        assert full_meta.audio_stem(obs["audio"]).shape[-2:] == (16, 6)  # 96 audio tokens
        assert full_meta.state_mlp(obs["state"]).shape == (1, 2, 624)  # one token per history step
        cond = full_meta.tokens(obs)
        assert cond.shape == (1, 294, 624)
        out = full_meta.velocity(torch.empty(1, 16, 10), torch.empty(1), cond)
        assert out.shape == (1, 16, 10)


@pytest.mark.slow
def test_full_size_sample_runs_on_cpu() -> None:
    torch.manual_seed(0)
    model = Vista(VistaConfig()).eval()
    obs = make_obs(model.config, 1, action=False)
    out = model.sample(obs, generator=torch.Generator().manual_seed(0))
    assert out.shape == (1, 16, 10) and torch.isfinite(out).all()


def test_dit_starts_as_identity_with_zero_output() -> None:
    model = Vista(VistaConfig.tiny())
    for blk in model.dit:
        assert isinstance(blk, DiTBlock)
        assert torch.count_nonzero(blk.adaLN.weight) == 0 and torch.count_nonzero(blk.adaLN.bias) == 0
    assert torch.count_nonzero(model.final.linear.weight) == 0
    obs = make_obs(model.config, 2)
    v = model.velocity(obs["action"], torch.rand(2), model.tokens(obs))
    assert torch.count_nonzero(v) == 0


def test_tiny_shapes() -> None:
    model = Vista(VistaConfig.tiny())
    cfg = model.config
    obs = make_obs(cfg, 3)
    assert cfg.num_tokens == 2 * 2 * 4 + 24 + 2
    assert model.tokens(obs).shape == (3, cfg.num_tokens, 64)
    assert model.sample(obs).shape == (3, 16, 10)
    assert model.sample(obs, steps=1).shape == (3, 16, 10)
    loss = model.loss(obs)
    assert loss.dim() == 0 and torch.isfinite(loss)


def test_uint8_images_match_float_over_255() -> None:
    torch.manual_seed(0)
    model = Vista(VistaConfig.tiny()).eval()
    obs = make_obs(model.config, 2, action=False)
    gen = torch.Generator().manual_seed(4)
    for cam in ("wrist", "tactile"):
        obs[cam] = torch.randint(0, 256, obs[cam].shape, dtype=torch.uint8, generator=gen)
    unit = {k: v.float() / 255 if v.dtype == torch.uint8 else v for k, v in obs.items()}
    with torch.no_grad():
        assert torch.equal(model.tokens(obs), model.tokens(unit))


def test_bad_inputs_say_expected_and_got() -> None:
    model = Vista(VistaConfig.tiny())
    obs = make_obs(model.config, 2)
    obs["wrist"] = torch.rand(2, 2, 3, 32, 32)
    with pytest.raises(ConfigError, match=r"obs\['wrist'\]: expected shape \(B, 2, 3, 64, 64\)"):
        model.tokens(obs)
    obs = make_obs(model.config, 2)
    del obs["audio"]
    with pytest.raises(ConfigError, match="audio"):
        model.sample(obs)
    with pytest.raises(ConfigError, match="steps"):
        model.sample(make_obs(model.config, 1), steps=0)


def test_sample_is_fusion_once_and_matches_plain_euler() -> None:
    torch.manual_seed(0)
    model = Vista(VistaConfig.tiny())
    perturb(model)
    obs = make_obs(model.config, 2, action=False)
    calls = {"fusion": 0, "dit": 0}
    h1 = model.fusion_norm.register_forward_hook(lambda *a: calls.__setitem__("fusion", calls["fusion"] + 1))
    h2 = model.final.register_forward_hook(lambda *a: calls.__setitem__("dit", calls["dit"] + 1))
    out = model.sample(obs, steps=7, generator=torch.Generator().manual_seed(3))
    h1.remove()
    h2.remove()
    assert calls == {"fusion": 1, "dit": 7}
    # Reference: Euler from tau = 1 to 0 without any caching.
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():
        cond = model.tokens(obs)
        x = torch.randn(2, 16, 10, generator=gen)
        for i in range(7):
            x = x - model.velocity(x, torch.full((2,), 1 - i / 7), cond) / 7
    assert torch.allclose(out, x, atol=1e-5)


def test_seeded_determinism() -> None:
    torch.manual_seed(123)
    a = Vista(VistaConfig.tiny())
    torch.manual_seed(123)
    b = Vista(VistaConfig.tiny())
    for (na, pa), (nb, pb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert na == nb and torch.equal(pa, pb), na
    perturb(a)
    obs = make_obs(a.config, 2, action=False)
    s1 = a.sample(obs, generator=torch.Generator().manual_seed(5))
    s2 = a.sample(obs, generator=torch.Generator().manual_seed(5))
    s3 = a.sample(obs, generator=torch.Generator().manual_seed(6))
    assert torch.equal(s1, s2)
    assert not torch.allclose(s1, s3)
    batch = make_obs(a.config, 2)
    l1 = a.loss(batch, generator=torch.Generator().manual_seed(1))
    l2 = a.loss(batch, generator=torch.Generator().manual_seed(1))
    assert torch.equal(l1, l2)


@pytest.mark.slow
def test_loss_falls_on_a_tiny_batch() -> None:
    torch.manual_seed(0)
    model = Vista(VistaConfig.tiny(image_size=32))
    batch = make_obs(model.config, 2)
    # A fixed evaluation: the batch repeated under one set of noise draws, so the comparison is not luck.
    big = {k: v.repeat(16, *([1] * (v.dim() - 1))) for k, v in batch.items()}

    def evaluate() -> float:
        with torch.no_grad():
            return float(model.loss(big, generator=torch.Generator().manual_seed(123)))

    before = evaluate()
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    gen = torch.Generator().manual_seed(0)
    for _ in range(60):
        loss = model.loss(batch, generator=gen)
        opt.zero_grad()
        loss.backward()  # type: ignore[no-untyped-call]
        opt.step()
    after = evaluate()
    print(f"loss {before:.3f} -> {after:.3f}")
    assert after < 0.7 * before, (before, after)


def test_gradients_reach_every_parameter() -> None:
    torch.manual_seed(0)
    model = Vista(VistaConfig.tiny())
    groups = model.param_groups()
    check_groups(model, groups)
    assert set(groups) == {"encoder", "head"}
    names = {id(p): n for n, p in model.named_parameters()}
    assert all(names[id(p)].startswith(("wrist_stem", "tactile_stem", "audio_stem", "state_mlp"))
               for p in groups["encoder"])
    batch = make_obs(model.config, 2)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(0)
    # Zero-init read-out, AdaLN gates and ResNet residual scales pass gradient only once the layer after them has
    # moved: four steps open every path (read-out, gates, fusion + stems, residual branches).
    for _ in range(4):
        opt.zero_grad()
        model.loss(batch, generator=gen).backward()  # type: ignore[no-untyped-call]
        opt.step()
    for group, params in groups.items():
        dead = [names[id(p)] for p in params if p.grad is None or torch.count_nonzero(p.grad) == 0]
        assert not dead, f"{group}: no gradient for {dead}"


@pytest.mark.parametrize("masked", MODALITIES)
def test_masked_modality_cannot_reach_the_action(masked: str) -> None:
    torch.manual_seed(0)
    model = Vista(VistaConfig.tiny(masked_modalities=(masked,)))
    perturb(model)
    open_model = Vista(VistaConfig.tiny())
    open_model.load_state_dict(model.state_dict())
    a = make_obs(model.config, 2, seed=1, action=False)
    b = dict(a)
    b[masked] = make_obs(model.config, 2, seed=2, action=False)[masked]
    def run(m: Vista, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        return m.sample(obs, steps=3, generator=torch.Generator().manual_seed(0))
    assert torch.equal(run(model, a), run(model, b))
    assert not torch.allclose(run(open_model, a), run(open_model, b))  # the same weights do read it unmasked


def test_state_dict_round_trip_predicts_identically() -> None:
    torch.manual_seed(0)
    model = Vista(VistaConfig.tiny())
    perturb(model)
    buf = io.BytesIO()
    torch.save(model.state_dict(), buf)
    buf.seek(0)
    torch.manual_seed(99)
    clone = Vista(VistaConfig.tiny())
    clone.load_state_dict(torch.load(buf, weights_only=True))
    obs = make_obs(model.config, 2, action=False)
    assert torch.equal(
        model.sample(obs, generator=torch.Generator().manual_seed(0)),
        clone.sample(obs, generator=torch.Generator().manual_seed(0)),
    )


def test_fusion_attention_is_bidirectional() -> None:
    """The FIRST fused token (wrist, oldest frame, patch 0) changes when only the LAST input token changes (the
    state at the newest history step): no causal mask anywhere in the fusion encoder."""
    torch.manual_seed(0)
    model = Vista(VistaConfig.tiny()).eval()
    a = make_obs(model.config, 2, seed=1, action=False)
    b = {k: v.clone() for k, v in a.items()}
    b["state"][:, -1] = -b["state"][:, -1]
    with torch.no_grad():
        ta, tb = model.tokens(a), model.tokens(b)
        # the state MLP's output (the last input token before fusion) is all that differs ...
        za, zb = model.state_mlp(a["state"]), model.state_mlp(b["state"])
    assert torch.equal(za[:, 0], zb[:, 0]) and not torch.allclose(za[:, -1], zb[:, -1])
    # ... and every fused token sees it, the first one included
    assert (ta[:, 0] - tb[:, 0]).abs().max() > 1e-4
    assert ((ta - tb).abs().amax(dim=(0, 2)) > 1e-6).all()


def test_fusion_blocks_are_pre_norm() -> None:
    """Each fusion block computes x + SA(LN1(x)), then + MLP(LN2(.)) (pre-norm; the residual stream itself is
    never normalized inside a block), and the stack ends with one LayerNorm."""
    torch.manual_seed(0)
    model = Vista(VistaConfig.tiny()).eval()
    blk = model.fusion[0]
    assert isinstance(blk, TransformerBlock)
    x = torch.randn(2, model.config.num_tokens, model.config.d_model) * 3 + 1
    with torch.no_grad():
        h = x + blk.attn(blk.norm1(x))
        pre = h + blk.mlp(blk.norm2(h))
        g = blk.norm1(x + blk.attn(x))  # what a post-norm block would give
        post = blk.norm2(g + blk.mlp(g))
        out = blk(x)
    assert torch.allclose(out, pre, atol=1e-5)
    assert not torch.allclose(out, post, atol=1e-2)
    # the residual keeps the input's scale (mean ~1, std ~3), which post-norm would reset to (0, 1)
    assert abs(float(out.mean()) - 1.0) < 0.5 and float(out.std()) > 2.0
    # the fused tokens C are the LayerNorm of the last block's output
    obs = make_obs(model.config, 1, action=False)
    seen: list[torch.Tensor] = []
    hook = model.fusion[-1].register_forward_hook(lambda _m, _i, o: seen.append(o))
    with torch.no_grad():
        cond = model.tokens(obs)
    hook.remove()
    assert torch.allclose(cond, model.fusion_norm(seen[0]), atol=1e-6)
