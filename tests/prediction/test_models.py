import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from mpcmerge.prediction.config import LSTMConfig, TransformerConfig  # noqa: E402
from mpcmerge.prediction.models.lstm import LSTMEncoderDecoder  # noqa: E402
from mpcmerge.prediction.models.transformer import (  # noqa: E402
    MultiHeadAttention,
    TrajectoryTransformer,
    sinusoidal_encoding,
)
from tests.prediction import TINY_TRANSFORMER  # noqa: E402


def model(decoding="direct", **kw):
    torch.manual_seed(0)
    cfg = TransformerConfig(**{**TINY_TRANSFORMER, "decoding": decoding, "patch_steps": 5, **kw})
    return TrajectoryTransformer(
        cfg, n_features=6, horizon_steps=23, max_input_steps=11, input_ratio=2
    ).eval()


def test_positional_encoding_is_eqs_6_and_7():
    pe = sinusoidal_encoding(50, 8)
    pos, i = 17, 2
    assert pe[pos, 2 * i] == pytest.approx(math.sin(pos / 10000 ** (2 * i / 8)), abs=1e-6)
    assert pe[pos, 2 * i + 1] == pytest.approx(math.cos(pos / 10000 ** (2 * i / 8)), abs=1e-6)


def test_multi_head_attention_equals_eqs_10_to_12():
    torch.manual_seed(1)
    mha = MultiHeadAttention(8, 2)
    x = torch.randn(3, 5, 8)
    out = mha(x, x)
    q, k, v = mha.w_q(x), mha.w_k(x), mha.w_v(x)
    heads = []
    for h in range(2):
        sl = slice(4 * h, 4 * h + 4)
        att = torch.softmax(q[..., sl] @ k[..., sl].transpose(1, 2) / 2.0, dim=-1)  # sqrt(d_k) = 2
        heads.append(att @ v[..., sl])
    ref = mha.w_o(torch.cat(heads, dim=-1))
    assert torch.allclose(out, ref, atol=1e-5)


@pytest.mark.parametrize("decoding", ["direct", "rollout"])
@pytest.mark.parametrize("t_in", [1, 6, 11])
def test_output_shapes(decoding, t_in):
    m = model(decoding)
    x = torch.randn(4, t_in, 6)
    y = torch.randn(4, 23, 4)
    assert m(x, y).shape == (4, 23, 4)
    assert m.generate(x, 23).shape == (4, 23, 4)
    assert m.generate(x, 7).shape == (4, 7, 4)
    with pytest.raises(ValueError, match="n_steps must be in"):
        m.generate(x, 24)


def test_rollout_decoder_is_causal():
    """Changing a future target (decoder input) must not change any earlier output."""
    m = model("rollout")
    x = torch.randn(2, 11, 6)
    y = torch.randn(2, 23, 4)
    out = m(x, y)
    y2 = y.clone()
    y2[:, 12] += 5.0  # step 12 lies in patch 2 (steps 10..14)
    out2 = m(x, y2)
    assert torch.allclose(out[:, :15], out2[:, :15], atol=1e-6)  # patches 0-2 do not see patch 2's truth
    assert not torch.allclose(out[:, 15:20], out2[:, 15:20])  # patch 3 does


def test_rollout_generate_feeds_back_its_own_outputs():
    m = model("rollout")
    x = torch.randn(3, 8, 6)
    gen = m.generate(x, 23)
    with torch.no_grad():
        teacher = m(x, gen)  # teacher forcing on its own outputs gives the same sequence
    assert torch.allclose(gen, teacher, atol=1e-5)


def test_encoder_output_at_a_step_depends_on_all_inputs_but_not_on_padding():
    m = model("direct")
    x = torch.randn(1, 11, 6)
    full = m.generate(x, 23)
    shorter = m.generate(x[:, 5:], 23)  # a shorter window sits at the same (anchor-aligned) positions
    assert full.shape == shorter.shape and not torch.allclose(full, shorter)
    x2 = x.clone()
    x2[:, 0] += 1.0
    assert not torch.allclose(m.generate(x2, 23), full)


def test_lstm_shapes():
    torch.manual_seed(0)
    m = LSTMEncoderDecoder(
        LSTMConfig(hidden_size=8, n_layers=2, step_embedding=4),
        n_features=6,
        horizon_steps=23,
        max_input_steps=11,
    )
    x = torch.randn(5, 9, 6)
    assert m(x).shape == (5, 23, 4) and m.generate(x, 10).shape == (5, 10, 4)


def test_paper_size_config():
    cfg = TransformerConfig.paper()
    assert (cfg.n_heads, cfg.n_encoder_layers, cfg.n_decoder_layers, cfg.d_ff) == (12, 4, 4, 64)
    assert cfg.d_model % cfg.n_heads == 0
    from mpcmerge.exceptions import ConfigError

    with pytest.raises(ConfigError, match="divisible by n_heads"):
        TransformerConfig(d_model=50, n_heads=12)
    with pytest.raises(ConfigError, match="decoding must be one of"):
        TransformerConfig(decoding="beam")
    assert np.isfinite(sum(p.sum().item() for p in model().parameters()))
