"""The decoders' attention on values: which keys a masked query attends to (captured
attention weights), and the hypersphere layers' kappa (each layer's output by hand)."""
import pytest
import torch
import torch.nn.functional as F

from msm_plugin.modeling.transformer_decoder import ATTENTION_IMPLS, MaskedDecoder, MeanShiftAttention, MSDecoder
from helpers.tolerance import assert_close_scaled

SMALL = dict(in_channels=8, hidden_dim=16, num_queries=6, nheads=2, dim_feedforward=32, mask_dim=12)


def _inputs(seed=1, h=5, w=6, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    x = [torch.randn(2, 8, h, w, generator=g, dtype=dtype)]
    return x, torch.randn(2, 12, h, w, generator=g, dtype=dtype)


def _expected_masks(out, size):
    """Cross-attention mask of each layer from the previous prediction (Mask2Former): a key
    is masked where the previous mask's sigmoid < 0.5, resized to the memory; a query that
    would mask every key masks none. Returns [(B, Q, h*w) bool] per layer."""
    masks = []
    for aux in out["aux_outputs"]:  # M0, then layers 1..L-1: the input of layers 1..L
        m = aux["pred_masks"]
        if tuple(m.shape[-2:]) != size:
            m = F.interpolate(m, size=size, mode="bilinear", align_corners=False)
        m = (m.sigmoid() < 0.5).flatten(2)
        m[m.all(-1)] = False
        masks.append(m)
    return masks


def _capture_mha_weights(dec, monkeypatch):
    """Record the per-head attention weights (B, heads, Q, K) of every cross-attention layer."""
    seen = []
    for layer in dec.transformer_cross_attention_layers:
        attn = layer.multihead_attn
        forward = attn.forward

        def capture(query, key, value, *args, _forward=forward, **kwargs):
            kwargs.update(need_weights=True, average_attn_weights=False)
            out, weights = _forward(query, key, value, *args, **kwargs)
            seen.append(weights.detach())
            return out, weights

        monkeypatch.setattr(attn, "forward", capture)
    return seen


@pytest.mark.parametrize("mask_features_size", [(5, 6), (10, 12)])
def test_masked_decoder_gives_masked_keys_zero_weight(monkeypatch, mask_features_size):
    torch.manual_seed(0)
    dec = MaskedDecoder(**SMALL, num_layers=3).eval()
    x, _ = _inputs()
    mf = torch.randn(2, 12, *mask_features_size, generator=torch.Generator().manual_seed(2))
    seen = _capture_mha_weights(dec, monkeypatch)
    with torch.no_grad():
        out = dec(x, mf)
    assert len(seen) == 3
    expected = _expected_masks(out, (5, 6))
    for i, (weights, mask) in enumerate(zip(seen, expected)):
        assert weights.shape == (2, 2, 6, 30)
        mask = mask[:, None].expand_as(weights)
        # the case tests something: some rows mask some, not all, of their keys
        partial = mask.any(-1) & ~mask.all(-1)
        assert partial.float().mean() > 0.3, f"layer {i}: too few partially masked rows"
        assert torch.all(weights[mask] == 0), f"layer {i}: masked keys got weight"
        assert torch.all(weights[~mask] > 0), f"layer {i}: an unmasked key got no weight"
        assert_close_scaled(weights.sum(-1), torch.ones(weights.shape[:-1]), 1e-5)


def test_masked_decoder_without_attention_mask_attends_everywhere(monkeypatch):
    torch.manual_seed(0)
    dec = MaskedDecoder(**SMALL, num_layers=2, use_attention_mask=False).eval()
    seen = _capture_mha_weights(dec, monkeypatch)
    with torch.no_grad():
        dec(*_inputs())
    assert len(seen) == 2 and all(torch.all(w > 0) for w in seen)


# ------------------------------------------------------------------ kappa
def _hand_hypersphere(attn: MeanShiftAttention, query, key, value, kappa, mask=None, projected=False):
    """Multi-head hypersphere attention by hand: per head normalise(softmax(kappa cos(q, k)) v),
    concatenated, then out_proj. query (B, Q, E); key/value (B, K, E), already projected when
    ``projected``; mask (B, Q, K) bool, True = masked."""
    e, heads = attn.embed_dim, attn.num_heads
    d = e // heads
    w_q, w_k, w_v = attn.in_proj_weight.chunk(3)
    b_q, b_k, b_v = attn.in_proj_bias.chunk(3)
    q = query @ w_q.t() + b_q
    k = key if projected else key @ w_k.t() + b_k
    v = value if projected else value @ w_v.t() + b_v
    outs = []
    for h in range(heads):
        s = slice(h * d, (h + 1) * d)
        qh = q[..., s] / q[..., s].norm(dim=-1, keepdim=True)
        kh = k[..., s] / k[..., s].norm(dim=-1, keepdim=True)
        logits = kappa * qh @ kh.transpose(1, 2)
        if mask is not None:
            logits = logits.masked_fill(mask, float("-inf"))
        weights = torch.exp(logits - logits.amax(-1, keepdim=True))
        weights = weights / weights.sum(-1, keepdim=True)
        o = weights @ v[..., s]
        outs.append(o / o.norm(dim=-1, keepdim=True))
    return torch.cat(outs, -1) @ attn.out_proj.weight.t() + attn.out_proj.bias


def _record_layer(layer, calls):
    def pre(module, args, kwargs):
        clone = lambda t: t.clone() if isinstance(t, torch.Tensor) else t  # noqa: E731 (keys are normalised in place)
        calls.append({"args": [clone(a) for a in args], "kwargs": {k: clone(v) for k, v in kwargs.items()}})

    def post(module, args, kwargs, output):
        calls[-1]["output"] = output.clone()

    return [layer.register_forward_pre_hook(pre, with_kwargs=True),
            layer.register_forward_hook(post, with_kwargs=True)]


def _with_pos(x, pos):
    return x if pos is None else x + pos


@pytest.mark.parametrize("impl", sorted(ATTENTION_IMPLS))
@pytest.mark.parametrize("kappa", [4.0, 55.0])
def test_ms_decoder_layers_use_their_kappa(impl, kappa):
    torch.manual_seed(0)
    dec = MSDecoder(**SMALL, num_layers=2, kappa=kappa, attention_impl=impl).double().eval()
    cross, self_calls, hooks = [], [], []
    for i in range(2):
        hooks += _record_layer(dec.transformer_cross_attention_layers[i], cross)
        hooks += _record_layer(dec.transformer_self_attention_layers[i], self_calls)
    with torch.no_grad():
        out = dec(*_inputs(dtype=torch.float64))
    for h in hooks:
        h.remove()
    masks = _expected_masks(out, (5, 6))
    assert len(cross) == len(self_calls) == 2
    with torch.no_grad():
        for i, call in enumerate(cross):
            layer = dec.transformer_cross_attention_layers[i]
            names = ("tgt", "memory", "mask_logits", "query_pos")
            given = {**dict(zip(names, call["args"])), **call["kwargs"]}
            tgt, memory, logits = given["tgt"], given["memory"], given.get("mask_logits")
            # the previous prediction, at the memory's size, is the layer's mask
            hidden = (logits.sigmoid() < 0.5).flatten(2)
            hidden[hidden.all(-1)] = False
            assert torch.equal(hidden, masks[i])
            src, pos = memory.memory_and_pos()  # (B, h*w, C): input_proj(features), positions
            q_in = _with_pos(tgt, given.get("query_pos"))
            attn = _hand_hypersphere(layer.meanshift_attn, q_in, src + pos, src, kappa, hidden)
            assert_close_scaled(call["output"], layer.norm(tgt + attn), 1e-9, msg=f"cross-attention {i}")
        for i, call in enumerate(self_calls):
            layer = dec.transformer_self_attention_layers[i]
            tgt = call["args"][0]
            qk = _with_pos(tgt, call["kwargs"].get("query_pos"))
            attn = _hand_hypersphere(layer.self_attn, qk, qk, tgt, kappa)
            assert_close_scaled(call["output"], layer.norm(tgt + attn), 1e-9, msg=f"self-attention {i}")


def test_ms_decoder_output_depends_on_kappa():
    outs = []
    for kappa in (4.0, 30.0):
        torch.manual_seed(0)
        dec = MSDecoder(**SMALL, num_layers=2, kappa=kappa).double().eval()
        with torch.no_grad():
            outs.append(dec(*_inputs(dtype=torch.float64))["pred_logits"])
    assert (outs[0] - outs[1]).abs().max() > 1e-3
