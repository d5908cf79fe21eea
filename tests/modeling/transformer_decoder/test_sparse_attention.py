"""The sparse attention skips exactly the hidden work and equals the straightforward form.

Speed is checked by operation counts (ScoreCounter), never by time: a tile no query sees
is neither projected nor scored, a query is scored only against the tiles it sees."""
import importlib

import pytest
import torch
import torch.nn.functional as F

from msm_plugin.modeling.transformer_decoder import MSDecoder, hypersphere_attention
from msm_plugin.modeling.transformer_decoder.sparse_attention import (
    ScoreCounter,
    fixed_shift_ok,
    plan_groups,
    sparse_cross_attention,
    tiled_features,
    to_tiles,
)

sa = importlib.import_module("msm_plugin.modeling.transformer_decoder.sparse_attention")


def _dense_reference(qs, feats, logits, kappa, w_k, pos_y_term, pos_x_term, w_v, bias_v):
    """The same attention written out: keys/values per pixel, the published mask rule."""
    b, heads, nq, d = qs.shape
    h, w = feats.shape[-2:]
    flat = feats.flatten(2).transpose(1, 2)
    k = flat @ w_k.t() + (pos_y_term[:, None, :] + pos_x_term[None, :, :]).reshape(h * w, -1)
    v = flat @ w_v.t() + bias_v
    hidden = logits.flatten(2).sigmoid() < 0.5
    hidden = hidden.masked_fill(hidden.all(-1, keepdim=True), False)
    split = lambda x: x.view(b, h * w, heads, d).transpose(1, 2)  # noqa: E731
    return hypersphere_attention(qs, split(k), split(v), kappa, hidden[:, None], impl="reference")


def _blobs(nq, h, w, seed=0):
    """Mask logits: query j sees one rectangle (positive logits inside), the last query sees
    nothing (so, by the rule, everything)."""
    g = torch.Generator().manual_seed(seed)
    logits = -torch.rand(1, nq, h, w, generator=g, dtype=torch.float64) - 0.1
    for j in range(nq - 1):
        y0, x0 = int(torch.randint(0, h - 6, (1,), generator=g)), int(torch.randint(0, w - 9, (1,), generator=g))
        logits[0, j, y0:y0 + 5, x0:x0 + 8] = 1.0 + torch.rand(5, 8, generator=g, dtype=torch.float64)
    return logits


def _problem(nq=6, h=37, w=45, heads=2, d=4, c_in=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
    embed = heads * d
    qs = F.normalize(r(1, heads, nq, d), dim=-1) * 30.0
    return dict(qs=qs, feats=r(1, c_in, h, w), w_k=r(embed, c_in), pos_y_term=r(h, embed), pos_x_term=r(w, embed),
                w_v=r(embed, c_in), bias_v=r(embed))


@pytest.mark.parametrize("tile", [(8, 8), (16, 32), (5, 7)])
def test_sparse_cross_attention_equals_dense_and_skips_hidden_tiles(tile, monkeypatch):
    monkeypatch.setattr(sa, "GROUP_KEYS", 4 * tile[0] * tile[1])
    p = _problem()
    h, w = p["feats"].shape[-2:]
    logits = _blobs(p["qs"].shape[2], h, w)
    logits[0, -1] = -1.0  # the last query hides every key: it sees them all
    kwargs = {k: p[k] for k in ("qs", "w_k", "pos_x_term", "w_v", "bias_v")}
    with ScoreCounter() as c:
        out = sparse_cross_attention(tiles=tiled_features(p["feats"], tile), size=(h, w), mask_logits=logits,
                                     kappa=30.0, pos_y_term=p["pos_y_term"], tile=tile, **kwargs)
    ref = _dense_reference(p["qs"], p["feats"], logits, 30.0, p["w_k"], p["pos_y_term"], p["pos_x_term"],
                           p["w_v"], p["bias_v"])
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-10)

    # the counts: what the plan says, and no more than the slack over the exact tile pairs
    heads, nq = p["qs"].shape[1], p["qs"].shape[2]
    free = logits.flatten(2).amax(-1)[0] < 0
    seen = to_tiles((logits[0] >= 0) | free[:, None, None], tile, False).any(-1)  # (Q, n_tiles)
    tkeys = tile[0] * tile[1]
    groups = plan_groups(seen, tkeys)
    # real keys per tile (37 x 45 fills no tile shape exactly: the last row / column is partial)
    real = to_tiles(torch.ones(1, h, w), tile, 0.0)[0].sum(-1).long()
    assert real.sum() == h * w and (real < tkeys).any()
    assert c.scored == heads * sum(n * int(real[t].sum()) for t, n in groups)
    assert c.padding == heads * sum(n * len(t) for t, n in groups) * tkeys - c.scored
    # the plan's bound, in whole tiles: at most the slack over the tiles' own pairs
    assert c.scored + c.padding <= (1 + sa.GROUP_SLACK) * heads * int(seen.sum()) * tkeys
    assert c.projected_keys == int(real[seen.any(0)].sum())
    assert c.dense == heads * nq * h * w and c.total_keys == h * w
    assert c.scored < c.dense  # the hidden tiles are skipped


def test_tiles_no_query_sees_are_never_projected():
    # every query (the free one too) sees only the top-left corner: one tile of many
    p = _problem(nq=3, h=64, w=64)
    logits = -torch.ones(1, 3, 64, 64, dtype=torch.float64)
    logits[:, :, :8, :8] = 1.0
    with ScoreCounter() as c:
        sparse_cross_attention(tiles=tiled_features(p["feats"], (16, 16)), size=(64, 64), mask_logits=logits,
                               kappa=30.0, tile=(16, 16), **{k: v for k, v in p.items() if k != "feats"})
    assert c.projected_keys == 256 and c.total_keys == 64 * 64
    assert c.scored == 2 * 3 * 256 and c.dense == 2 * 3 * 64 * 64


def test_plan_groups_merges_tiles_with_the_same_queries():
    seen = torch.zeros(4, 6, dtype=torch.bool)
    seen[0, :3] = True  # query 0 sees tiles 0-2
    seen[1:, 3:5] = True  # queries 1-3 see tiles 3-4; nobody sees tile 5
    groups = sorted((sorted(t), n) for t, n in plan_groups(seen, 512))
    assert groups == [([0, 1, 2], 1), ([3, 4], 3)]


def test_generic_sparse_impl_equals_reference_over_several_chunks(monkeypatch):
    monkeypatch.setattr(sa, "TILE_KEYS", 8)
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 3, 5, 4, generator=g, dtype=torch.float64),
               torch.randn(2, 3, 37, 4, generator=g, dtype=torch.float64),
               torch.randn(2, 3, 37, 6, generator=g, dtype=torch.float64))
    mask = torch.rand(2, 1, 5, 37, generator=g) < 0.7
    mask[:, :, :, 8:16] = True  # a chunk no query sees
    mask[1, 0, 2, :-1], mask[1, 0, 2, -1] = True, False  # one key only, in the short last chunk
    with ScoreCounter() as c:
        out = hypersphere_attention(q, k, v, 30.0, mask, impl="sparse")
    torch.testing.assert_close(out, hypersphere_attention(q, k, v, 30.0, mask, impl="reference"), rtol=0, atol=1e-10)
    assert c.scored < c.dense


def test_fixed_shift_limits():
    assert fixed_shift_ok(30.0, torch.float32) and fixed_shift_ok(300.0, torch.float64)
    assert not fixed_shift_ok(45.0, torch.float32)  # exp(-90) is no normal float32
    assert not fixed_shift_ok(30.0, torch.float16) and not fixed_shift_ok(0.0, torch.float32)


def _decoder_pair(**kwargs):
    args = dict(in_channels=8, hidden_dim=16, num_queries=6, nheads=2, dim_feedforward=32, num_layers=2, mask_dim=8)
    args.update(kwargs)
    torch.manual_seed(0)
    fast = MSDecoder(attention_impl="sparse", **args)
    ref = MSDecoder(attention_impl="reference", **args)
    ref.load_state_dict(fast.state_dict())
    return fast.eval(), ref.eval()


def _blobby_inputs(h, w, dtype, seed=1):
    # smooth features, so that masks are blobs and the sparse path has tiles to skip
    g = torch.Generator().manual_seed(seed)
    low = torch.randn(1, 8, h // 16 + 1, w // 16 + 1, generator=g, dtype=dtype)
    x = F.normalize(F.interpolate(low, size=(h, w), mode="bilinear", align_corners=True), dim=1)
    mf = F.interpolate(torch.randn(1, 8, h // 16 + 1, w // 16 + 1, generator=g, dtype=dtype), size=(h, w),
                       mode="bilinear", align_corners=True) * 4.0
    return [x], mf


@pytest.mark.parametrize("size", [(240, 320), (480, 640)])
def test_small_decoder_at_full_size_equals_reference(size):
    # a small-width model, so that the reference form fits a CI budget at 480 x 640
    fast, ref = _decoder_pair()
    x, mf = _blobby_inputs(*size, dtype=torch.float64)
    with torch.no_grad(), ScoreCounter() as c:
        out = fast.double()(x, mf)
        expected = ref.double()(x, mf)
    for key in ("pred_logits", "pred_masks"):
        scale = expected[key].abs().max().item()
        torch.testing.assert_close(out[key], expected[key], rtol=0, atol=1e-9 * max(1.0, scale))
    assert 0 < c.scored < c.dense  # some hidden keys were skipped
    # and in float32, as the model runs, within 1e-4 of the magnitude
    x32, mf32 = [x[0].float()], mf.float()
    with torch.no_grad():
        out, expected = fast.float()(x32, mf32), ref.float()(x32, mf32)
    for key in ("pred_logits", "pred_masks"):
        scale = expected[key].abs().max().item()
        torch.testing.assert_close(out[key], expected[key], rtol=0, atol=1e-4 * max(1.0, scale))


def test_sparse_runs_on_worker_threads_and_restores_the_thread_count():
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        fast, ref = _decoder_pair()
        x, mf = _blobby_inputs(64, 96, dtype=torch.float64)
        with torch.no_grad():
            out, expected = fast.double()(x, mf), ref.double()(x, mf)
        assert torch.get_num_threads() == 2
        torch.testing.assert_close(out["pred_masks"], expected["pred_masks"], rtol=0, atol=1e-9)
    finally:
        torch.set_num_threads(threads)
