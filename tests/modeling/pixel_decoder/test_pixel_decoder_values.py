"""MSDeformAttn on values: with identity projections and hand-set offsets and weights, one
query's output is the value it samples, so which pixel it reads is visible."""
import math

import pytest
import torch

from msm_plugin.modeling.pixel_decoder import MSDeformAttn
from helpers.tolerance import assert_close_scaled


def _identity_attn(n_levels, n_points, offsets, logits):
    """MSDeformAttn with d_model 2, one head, identity value/output projections, offsets
    (n_levels, n_points, 2) in pixels (x, y) and attention logits (n_levels, n_points),
    both independent of the query (zero weights, biases only)."""
    attn = MSDeformAttn(d_model=2, n_levels=n_levels, n_heads=1, n_points=n_points)
    with torch.no_grad():
        for lin in (attn.value_proj, attn.output_proj):
            lin.weight.copy_(torch.eye(2))
            lin.bias.zero_()
        attn.sampling_offsets.weight.zero_()
        attn.sampling_offsets.bias.copy_(torch.as_tensor(offsets, dtype=torch.float32).flatten())
        attn.attention_weights.weight.zero_()
        attn.attention_weights.bias.copy_(torch.as_tensor(logits, dtype=torch.float32).flatten())
    return attn.eval()


def _level(h, w, base):
    """(h, w, 2) values: channel 0 = base + 10 row + col, channel 1 = -(that)."""
    rows = torch.arange(h, dtype=torch.float32)[:, None]
    cols = torch.arange(w, dtype=torch.float32)[None, :]
    v = base + 10 * rows + cols
    return torch.stack([v, -v], dim=-1)


def _centre(row, col, h, w):
    return [(col + 0.5) / w, (row + 0.5) / h]


def _run(attn, levels, ref):
    value = torch.cat([lv.reshape(-1, 2) for lv in levels])[None]
    shapes = torch.tensor([lv.shape[:2] for lv in levels])
    query = torch.ones(1, 1, 2)  # irrelevant: offsets and weights are the biases
    with torch.no_grad():
        return attn(query, torch.tensor(ref, dtype=torch.float32).view(1, 1, len(levels), 2), value, shapes)[0, 0]


@pytest.mark.parametrize("offset, pixel", [((2.0, 1.0), (1, 3)), ((-1.0, 2.0), (2, 0)), ((0.0, 0.0), (0, 1))])
def test_one_point_reads_the_offset_pixel(offset, pixel):
    # reference: centre of pixel (row 0, col 1) of a 4 x 5 map; offset (dx, dy) in pixels
    level = _level(4, 5, 100.0)
    attn = _identity_attn(1, 1, [[offset]], [[0.0]])
    out = _run(attn, [level], [_centre(0, 1, 4, 5)])
    assert_close_scaled(out, level[pixel], 1e-6)


def test_offset_outside_the_map_reads_zero_padding():
    level = _level(4, 5, 100.0)
    out = _run(_identity_attn(1, 1, [[(-2.0, -1.0)]], [[0.0]]), [level], [_centre(0, 1, 4, 5)])
    assert_close_scaled(out, torch.zeros(2), 1e-6)


def test_half_pixel_offset_interpolates_bilinearly():
    level = _level(4, 5, 100.0)
    out = _run(_identity_attn(1, 1, [[(0.5, 1.5)]], [[0.0]]), [level], [_centre(1, 1, 4, 5)])
    # between rows 2, 3 and columns 1, 2: the mean of the four values
    expected = (level[2, 1] + level[2, 2] + level[3, 1] + level[3, 2]) / 4
    assert_close_scaled(out, expected, 1e-6)


def test_points_and_levels_are_weighted_by_the_softmax():
    # level 0 is 4 x 5, level 1 is 2 x 3 (offsets are in each level's own pixels)
    l0, l1 = _level(4, 5, 100.0), _level(2, 3, 500.0)
    offsets = [[(1.0, 2.0), (3.0, 0.0)], [(1.0, 0.0), (-1.0, 1.0)]]
    w = torch.tensor([[0.4, 0.1], [0.3, 0.2]])
    attn = _identity_attn(2, 2, offsets, w.log())
    ref = [_centre(1, 0, 4, 5), _centre(0, 1, 2, 3)]
    out = _run(attn, [l0, l1], ref)
    # level 0 from (row 1, col 0): (row 3, col 1) and (row 1, col 3); level 1 from (row 0,
    # col 1): (row 0, col 2) and (row 1, col 0)
    expected = 0.4 * l0[3, 1] + 0.1 * l0[1, 3] + 0.3 * l1[0, 2] + 0.2 * l1[1, 0]
    assert_close_scaled(out, expected, 1e-6)
    assert math.isclose(float(w.sum()), 1.0)
