from __future__ import annotations

import dataclasses

import pytest
import torch

from rephoto.errors import ConfigError
from rephoto.stage2.kadfp.config import MODEL_PRESETS, PARAM_COUNTS, EncoderKind, ModelConfig
from rephoto.stage2.kadfp.corr import CorrBlock, coords_grid
from rephoto.stage2.kadfp.model import KADFP, parameter_report
from rephoto.stage2.kadfp.padder import InputPadder
from rephoto.stage2.kadfp.twins import LocallyGroupedAttention, LTwinsSVT
from rephoto.stage2.kadfp.update import convex_upsample


@pytest.mark.parametrize("encoder", [EncoderKind.TWINS, EncoderKind.CNN])
def test_forward_shapes(encoder: EncoderKind) -> None:
    torch.manual_seed(0)
    cfg = dataclasses.replace(MODEL_PRESETS["tiny"], encoder=encoder)
    m = KADFP(cfg).train()
    x1, x2 = torch.rand(2, 3, 40, 56), torch.rand(2, 3, 40, 56)
    out = m(x1, x2)
    assert out["flow"].shape == (2, 2, 40, 56)
    assert out["flow_low"].shape == (2, 2, 5, 7)
    assert len(out["flow_preds"]) == cfg.iters
    m.eval()
    with torch.inference_mode():
        out = m(x1, x2)
    assert len(out["flow_preds"]) == 1 and torch.isfinite(out["flow"]).all()


def test_rejects_bad_shapes() -> None:
    m = KADFP(MODEL_PRESETS["tiny"])
    with pytest.raises(ValueError, match="multiples of 8"):
        m(torch.rand(1, 3, 30, 32), torch.rand(1, 3, 30, 32))


def test_twins_gives_eighth_resolution() -> None:
    enc = LTwinsSVT(MODEL_PRESETS["small"].twins, 96)
    assert enc(torch.rand(1, 3, 48, 72)).shape == (1, 96, 6, 9)


def test_local_attention_stays_in_window() -> None:
    """A change in one window must not affect tokens of another window (LSA is local)."""
    torch.manual_seed(0)
    att = LocallyGroupedAttention(8, 2, window=4)
    x = torch.rand(1, 8, 8, 8)
    y1 = att(x)
    x2 = x.clone()
    x2[0, 0, 0] += 5.0  # window (0, 0)
    y2 = att(x2)
    assert torch.allclose(y1[0, 4:, 4:], y2[0, 4:, 4:])
    assert not torch.allclose(y1[0, :4, :4], y2[0, :4, :4])


@pytest.mark.parametrize("preset", sorted(MODEL_PRESETS))
@pytest.mark.parametrize("encoder", ["twins", "cnn"])
def test_documented_parameter_counts(preset: str, encoder: str) -> None:
    cfg = dataclasses.replace(MODEL_PRESETS[preset], encoder=EncoderKind(encoder))
    rep = parameter_report(cfg)
    assert (rep["feature_encoder"], rep["total"]) == PARAM_COUNTS[(preset, encoder)]


def test_config_round_trip_and_errors() -> None:
    cfg = MODEL_PRESETS["paper"]
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match="unknown field"):
        ModelConfig.from_dict({**cfg.to_dict(), "bogus": 1})
    with pytest.raises(ConfigError, match="encoder"):
        ModelConfig(encoder="vit")


@pytest.mark.parametrize("mode", ["corner", "centre"])
def test_padder_round_trip(mode: str) -> None:
    x = torch.rand(2, 3, 37, 50)
    p = InputPadder(x.shape, mode=mode)
    (y,) = p.pad_tensors(x)
    assert y.shape[-2] % 8 == 0 and y.shape[-1] % 8 == 0 and y.shape[-2:] == (40, 56)
    assert torch.equal(p.unpad(y), x)
    if mode == "corner":
        assert p.offset() == (0, 0)


def test_corr_lookup_peaks_at_true_shift() -> None:
    """Features shifted by (2, 1): the correlation lookup at zero flow peaks at offset (+2, +1)."""
    torch.manual_seed(0)
    f1 = torch.randn(1, 16, 12, 12)
    f2 = torch.roll(f1, shifts=(1, 2), dims=(2, 3))
    corr = CorrBlock(f1, f2, levels=1, radius=3)
    feats = corr.lookup(coords_grid(1, 12, 12, f1.device))  # 1×49×12×12
    k = feats[0, :, 6, 6].argmax().item()
    dy, dx = divmod(k, 7)
    assert (dx - 3, dy - 3) == (2, 1)


def test_convex_upsample_of_constant_flow() -> None:
    flow = torch.full((1, 2, 3, 4), 1.5)
    up = convex_upsample(flow, torch.randn(1, 64 * 9, 3, 4))
    assert up.shape == (1, 2, 24, 32)
    # interior pixels see only constant neighbours: 8 × 1.5
    assert torch.allclose(up[0, :, 8:16, 8:24], torch.tensor(12.0))


def test_forward_both_equals_two_forward_calls() -> None:
    torch.manual_seed(0)
    m = KADFP(MODEL_PRESETS["tiny"]).eval()
    a, b = torch.rand(2, 3, 32, 40), torch.rand(2, 3, 32, 40)
    with torch.inference_mode():
        ab, ba = m.forward_both(a, b)
        assert torch.allclose(ab["flow"], m(a, b)["flow"], atol=1e-5)
        assert torch.allclose(ba["flow"], m(b, a)["flow"], atol=1e-5)


def test_the_exported_softmax_over_neighbours_is_torchs(monkeypatch) -> None:
    from rephoto.stage2.kadfp import update

    x = torch.randn(2, 1, 9, 8, 8, 3, 4, generator=torch.Generator().manual_seed(0)) * 5
    want = torch.softmax(x, dim=2)
    monkeypatch.setattr(torch.onnx, "is_in_onnx_export", lambda: True)  # the exp / sum form
    got = update._softmax_over_neighbours(x)
    assert torch.allclose(got, want, atol=1e-6) and torch.allclose(got.sum(dim=2), torch.ones(2, 1, 8, 8, 3, 4))
