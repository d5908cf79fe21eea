"""Masked hypersphere attention that skips hidden keys exactly (block-sparse tiles).

The attention mask gives a hidden key weight exactly 0, so its logit, its exponential and
its share of the weighted sum are never needed. The decoder's cross-attention cuts the
pixel grid into tiles; per tile only the queries that see at least one of its pixels are
scored against it, and a tile no query sees is skipped whole, its key projection too.
Tiles with about the same seeing queries are processed together (a group is scored for
the union of its tiles' queries, at most ``GROUP_SLACK`` more pairs than the tiles alone),
so that the work comes in few, large matrix products. Inside a group the hidden (query,
key) pairs get weight exactly 0, as in the straightforward form.

No running maximum is needed: logits are ``kappa * cos`` in [-kappa, kappa], so the
weights ``exp(kappa * (cos - 1))`` lie in [exp(-2 kappa), 1], which neither overflows nor
underflows for ``2 kappa <= FIXED_SHIFT_LIMIT[dtype]`` (published kappa = 30: weights >=
8.8e-27 in float32). Softmax is shift invariant, so this equals the reference softmax up to
float rounding. (Hidden pairs are zeroed after the exponential: exp(-inf) is a slow path.)

Values: ``V = F W_v^T + c_v`` is an affine map of the pixel features ``F`` (C_in channels)
and a query's weights sum to its softmax denominator, so
``sum_k w_k V_k = W_v (sum_k w_k F_k) + c_v sum_k w_k``: a group seen by few queries
accumulates weighted features (C_in + 1 numbers per query and head, the + 1 being the
weight sum) and never projects its values; a group seen by many projects its values first,
whichever costs fewer multiply-adds.

The groups of a layer are independent sums, so they are spread over
``torch.get_num_threads()`` worker threads, each running single-threaded kernels (the
intra-op thread count is 1 while they run, and restored after): many small parallel
kernels would otherwise wait on each other at every step, which a busy CPU makes slow.
"""
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, List, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F

# largest 2 * kappa for which exp(-2 kappa) is a normal number of the dtype (with margin);
# bfloat16 has float32's exponent range
FIXED_SHIFT_LIMIT = {torch.float32: 80.0, torch.float64: 700.0, torch.bfloat16: 80.0}
TILE_SHAPE = (16, 32)  # pixels per cross-attention tile (rows, columns)
GROUP_KEYS = 8192  # at most this many keys (whole tiles) per group
GROUP_SLACK = 0.1  # a group may score this fraction more pairs than its tiles alone
TILE_KEYS = 1024  # keys per chunk of the generic (1-D) form


def fixed_shift_ok(kappa: float, dtype: torch.dtype) -> bool:
    """True if exp(kappa * (cos - 1)) cannot underflow in ``dtype`` (see the module doc)."""
    limit = FIXED_SHIFT_LIMIT.get(dtype)
    return limit is not None and 0.0 < float(kappa) and 2.0 * float(kappa) <= limit


class ScoreCounter:
    """Counts what the sparse paths compute while active (``with ScoreCounter() as c:``):
    ``scored`` (query, key) pairs per head against ``dense`` = heads x Q x K per call, and
    ``projected_keys`` against ``total_keys``, all over the real keys; ``padding``: the pairs
    scored on the padding that fills the last row / column of tiles (work, but no key of the
    dense problem). Operation counts, not time, for tests."""

    _active: List["ScoreCounter"] = []
    _lock = threading.Lock()

    def __init__(self):
        self.scored = 0
        self.dense = 0
        self.projected_keys = 0
        self.total_keys = 0
        self.padding = 0

    def __enter__(self) -> "ScoreCounter":
        with ScoreCounter._lock:
            ScoreCounter._active.append(self)
        return self

    def __exit__(self, *exc) -> None:
        with ScoreCounter._lock:
            ScoreCounter._active.remove(self)

    @classmethod
    def add(cls, scored: int, dense: int, projected_keys: int = 0, total_keys: int = 0, padding: int = 0) -> None:
        with cls._lock:
            for c in cls._active:
                c.scored += scored
                c.dense += dense
                c.projected_keys += projected_keys
                c.total_keys += total_keys
                c.padding += padding


def _popcount(x: int) -> int:
    return bin(x).count("1")


def plan_groups(seen: torch.Tensor, tile_keys: int) -> List[Tuple[List[int], int]]:
    """Group the tiles that some query sees.

    Args:
        seen: (Q, n_tiles) bool, True where the query sees some key of the tile.
        tile_keys: keys per tile.

    Returns:
        [(tile ids, number of queries seeing any of them)]: tiles sorted by their set of
        seeing queries, then merged greedily while the group has at most ``GROUP_KEYS``
        keys and its union scores at most ``1 + GROUP_SLACK`` times its tiles' own pairs.
    """
    bits = np.packbits(seen.t().contiguous().numpy(), axis=1)  # (n_tiles, ceil(Q / 8))
    sets = [int.from_bytes(row.tobytes(), "big") for row in bits]
    order = sorted((t for t, s in enumerate(sets) if s), key=lambda t: sets[t], reverse=True)
    max_tiles = max(1, GROUP_KEYS // tile_keys)
    groups: List[Tuple[List[int], int]] = []
    tiles: List[int] = []
    union = own = 0
    for t in order:
        n = _popcount(sets[t])
        if tiles:
            merged = union | sets[t]
            if len(tiles) < max_tiles and _popcount(merged) * (len(tiles) + 1) <= (1 + GROUP_SLACK) * (own + n):
                tiles.append(t)
                union, own = merged, own + n
                continue
            groups.append((tiles, _popcount(union)))
        tiles, union, own = [t], sets[t], n
    if tiles:
        groups.append((tiles, _popcount(union)))
    return groups


class _single_threaded_kernels:
    """Intra-op threads = 1 inside (restored on exit), for kernels run by worker threads."""

    def __enter__(self):
        self.threads = torch.get_num_threads()
        if self.threads > 1:
            torch.set_num_threads(1)
        return self.threads

    def __exit__(self, *exc):
        if self.threads > 1:
            torch.set_num_threads(self.threads)


_POOL: Optional[ThreadPoolExecutor] = None
_POOL_SIZE = 0
_POOL_LOCK = threading.Lock()


def _run_spread(jobs: Sequence[Callable[[int], None]], workers: int) -> None:
    """Run ``job(worker_id)`` for every job on up to ``workers`` threads. Worker w runs jobs
    w, w + workers, ... in order, so each worker's sums (and the result) do not depend on
    which thread happens to be faster."""
    global _POOL, _POOL_SIZE
    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            job(0)
        return
    with _POOL_LOCK:
        if _POOL is None or _POOL_SIZE < workers:
            if _POOL is not None:
                _POOL.shutdown(wait=True)
            _POOL, _POOL_SIZE = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="msm-sparse"), workers
        pool = _POOL

    def worker(wid: int) -> None:
        for job in jobs[wid::workers]:
            job(wid)

    futures = [pool.submit(worker, w) for w in range(workers)]
    errors = [f.exception() for f in futures]
    for e in errors:
        if e is not None:
            raise e


def sparse_hypersphere_attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, kappa: float, hidden: torch.Tensor, unit_keys: bool = False
) -> torch.Tensor:
    """Hypersphere attention over runs of ``TILE_KEYS`` keys, skipping the hidden ones.

    Args:
        q, k: (B, heads, Q | K, d); v: (B, heads, K, d_v).
        kappa: concentration (the caller checks ``fixed_shift_ok``).
        hidden: bool (B, 1, Q, K), the same for every head; True = masked. No row may be
            fully hidden.
        unit_keys: k is already L2-normalised per head.

    Returns:
        (B, heads, Q, d_v), unit L2 norm per head. Inference only (no autograd graph).
    """
    b, heads, nq, _ = q.shape
    n_keys, dv = k.shape[-2], v.shape[-1]
    qs = F.normalize(q, p=2.0, dim=-1) * kappa
    out = q.new_empty((b, heads, nq, dv))
    for i in range(b):
        acc = q.new_zeros((heads, nq, dv + 1))
        scored = 0
        for s0 in range(0, n_keys, TILE_KEYS):
            s1 = min(s0 + TILE_KEYS, n_keys)
            keep = ~hidden[i, 0, :, s0:s1]  # (Q, T)
            rows = keep.any(-1).nonzero()[:, 0]
            n = rows.numel()
            if n == 0:
                continue
            kt = k[i, :, s0:s1] if unit_keys else F.normalize(k[i, :, s0:s1], p=2.0, dim=-1)
            w = torch.matmul(qs[i, :, rows], kt.transpose(1, 2)).sub_(kappa).exp_().mul_(keep[rows].to(q.dtype))
            vt = torch.cat([v[i, :, s0:s1], v.new_ones((heads, s1 - s0, 1))], dim=-1)
            acc.index_add_(1, rows, torch.bmm(w, vt))
            scored += heads * n * (s1 - s0)
        ScoreCounter.add(scored, heads * nq * n_keys)
        out[i] = F.normalize(acc[..., :dv] / acc[..., dv:], p=2.0, dim=-1)
    return out


def _pad_to(x: torch.Tensor, hp: int, wp: int, fill) -> torch.Tensor:
    """(N, H, W) -> (N, hp, wp), padded at the bottom/right with ``fill``."""
    n, h, w = x.shape
    if (h, w) == (hp, wp):
        return x
    out = x.new_full((n, hp, wp), fill)
    out[:, :h, :w] = x
    return out


def to_tiles(x: torch.Tensor, tile: Tuple[int, int], fill) -> torch.Tensor:
    """(N, H, W) -> (N, n_tiles, th * tw): padded to whole tiles with ``fill``, tiles in
    row-major order, pixels row-major inside a tile."""
    th, tw = tile
    n, h, w = x.shape
    nty, ntx = -(-h // th), -(-w // tw)
    x = _pad_to(x, nty * th, ntx * tw, fill)
    return x.view(n, nty, th, ntx, tw).permute(0, 1, 3, 2, 4).reshape(n, nty * ntx, th * tw)


def tiled_features(feats: torch.Tensor, tile: Tuple[int, int] = TILE_SHAPE) -> torch.Tensor:
    """feats (B, C_in, H, W) -> (B, n_tiles, th * tw, C_in + 1): per tile its pixels'
    features and a last column of ones (zeros at the padding, which no query sees)."""
    b, c, h, w = feats.shape
    ones = feats.new_ones((b, 1, h, w))
    x = torch.cat([feats, ones], dim=1).reshape(b * (c + 1), h, w)
    return to_tiles(x, tile, 0.0).view(b, c + 1, -1, tile[0] * tile[1]).permute(0, 2, 3, 1).contiguous()


def sparse_cross_attention(
    *,
    qs: torch.Tensor,
    tiles: torch.Tensor,
    size: Tuple[int, int],
    mask_logits: Optional[torch.Tensor],
    kappa: float,
    w_k: torch.Tensor,
    pos_y_term: torch.Tensor,
    pos_x_term: torch.Tensor,
    w_v: torch.Tensor,
    bias_v: torch.Tensor,
    tile: Tuple[int, int] = TILE_SHAPE,
    compute_dtype: Optional[torch.dtype] = None,
) -> torch.Tensor:
    """Masked hypersphere cross-attention from the pixel features, group of tiles by group.

    Per group: keys ``K = F w_k^T + A[y] + B[x]`` (the key bias folded into A), normalised
    per head; scores of the queries that see the group; weights ``exp(kappa (cos - 1))``,
    0 where hidden; then weighted features (few queries) or weighted projected values
    (many). Equal to softmax attention with V = F w_v^T + bias_v up to rounding.

    Args:
        qs: (B, heads, Q, d) per-head unit queries times kappa.
        tiles: (B, n_tiles, th * tw, C_in + 1) from ``tiled_features``.
        size: (H, W) of the feature map.
        mask_logits: (B, Q, H, W) or None (no mask): a key is hidden from a query where its
            logit is negative; a query that would see no key sees them all.
        kappa: concentration (``fixed_shift_ok`` must hold).
        w_k: (E, C_in) folded key projection; pos_y_term (H, E) holds A + the key bias,
            pos_x_term (W, E) holds B.
        w_v: (E, C_in), bias_v (E,): folded value projection.
        tile: the tile shape ``tiles`` was made with.
        compute_dtype: the dtype of the per-group products (keys, scores, weights, weighted
            sums); None: ``qs``'s. bfloat16 runs them on the CPU's bf16 units; each
            group's sum is added into float32 accumulators, and the output is ``qs``'s dtype.

    Returns:
        (B, heads, Q, d), unit L2 norm per head.
    """
    b, heads, nq, d = qs.shape
    c_in = w_k.shape[1]
    out_dtype = qs.dtype
    cdt = out_dtype if compute_dtype is None else compute_dtype
    acc_dtype = torch.promote_types(out_dtype, torch.float32)  # never accumulate in bf16
    # the per-group operands in the compute dtype; w_v and bias_v also stay as given for
    # the final projection of the accumulated features
    tiles, w_k = tiles.to(cdt), w_k.to(cdt)
    pos_y_term, pos_x_term = pos_y_term.to(cdt), pos_x_term.to(cdt)
    w_v_c, bias_v_c = w_v.to(cdt), bias_v.to(cdt)
    embed = heads * d
    th, tw = tile
    h, w = size
    nty, ntx = -(-h // th), -(-w // tw)
    n_tiles, tkeys = nty * ntx, th * tw
    # real (not padding) keys per tile: the last tile row / column may be partial
    real_keys = [min(th, h - ty * th) * min(tw, w - tx * tw) for ty in range(nty) for tx in range(ntx)]
    # position terms per tile row / column, transposed (the padding's keys are never seen)
    pos_y = pos_y_term.new_zeros((embed, nty * th))
    pos_y[:, :h] = pos_y_term.t()
    pos_x = pos_x_term.new_zeros((embed, ntx * tw))
    pos_x[:, :w] = pos_x_term.t()
    pos_y, pos_x = pos_y.view(embed, nty, th, 1), pos_x.view(embed, ntx, 1, tw)
    w_v_heads = w_v.view(heads, d, c_in)
    bias_v_col = bias_v_c[:, None]
    # the -kappa shift rides in the score product: [qs, -kappa] . [k, 1]
    qs_ext = torch.cat([qs, qs.new_full(qs.shape[:-1] + (1,), -float(kappa))], dim=-1).to(cdt)
    out = qs.new_empty((b, heads, nq, d))
    real_tiles = None  # (n_tiles, T): the real (not padding) keys of each tile, where needed
    for i in range(b):
        if mask_logits is None:
            grid = None
            groups = plan_groups(torch.ones((nq, n_tiles), dtype=torch.bool), tkeys)
        else:
            # the logits as (Q, tile row, th, tile column, tw), -inf at the padding: a view
            # of the map where the tiles cover it exactly; each group gathers its own tiles
            # of the hidden map below (a tiled copy of all the logits cost 30-45 ms a layer
            # at 480 x 640, more than the groups' gathers together)
            lg = mask_logits[i].detach()
            grid = _pad_to(lg, nty * th, ntx * tw, float("-inf")).view(nq, nty, th, ntx, tw)
            # per (query, tile): sees some key / sees every key (NaN counts as seen, as
            # ``logit < 0`` is the hidden rule)
            # (rows of a tile first: reducing the 32 contiguous columns first is a slow
            # path in bfloat16, 5x the time)
            seen = ~(grid.amax(dim=2).amax(dim=-1).view(nq, n_tiles) < 0)
            full = ~(grid.amin(dim=2).amin(dim=-1).view(nq, n_tiles) < 0)
            # a query that hides every key (max logit < 0) sees them all, the padding excepted
            free = (lg.flatten(1).amax(-1) < 0).nonzero()[:, 0]
            is_free = torch.zeros(nq, dtype=torch.bool)
            if free.numel():
                if real_tiles is None:
                    real_tiles = to_tiles(torch.ones((1, h, w), dtype=torch.bool), tile, False)[0]
                is_free[free] = True
                seen[free] = True
                full[free] = torch.tensor([r == tkeys for r in real_keys])  # tiles without padding
            hidden = grid < 0  # (Q, tile row, th, tile column, tw); NaN is seen
            groups = plan_groups(seen, tkeys)
        with _single_threaded_kernels() as workers:
            workers = max(1, min(workers, len(groups)))
            acc_f = qs.new_zeros((workers, heads, nq, c_in + 1), dtype=acc_dtype)  # weighted features + sums
            acc_v = qs.new_zeros((workers, heads, nq, d + 1), dtype=acc_dtype)  # weighted values + sums
            counts = [0] * workers  # scored pairs on real keys, per worker
            padded = [0] * workers  # scored pairs on the padding

            def job(group, wid):
                tile_ids, n = group
                tid = torch.tensor(tile_ids, dtype=torch.long)
                keys_n = len(tile_ids) * tkeys
                ft = tiles[i].index_select(0, tid).view(keys_n, c_in + 1)
                # keys, transposed: (E, keys) = w_k F^T + (A[y] + B[x])^T, then per head unit
                pos = (pos_y[:, tid // ntx] + pos_x[:, tid % ntx]).view(embed, keys_n)
                keys = torch.addmm(pos, w_k, ft[:, :c_in].t()).view(heads, d, keys_n)
                norm = keys.square().sum(1, keepdim=True).sqrt_().clamp_min_(1e-12)
                unit = ft.new_empty((heads, d + 1, keys_n))
                torch.div(keys, norm, out=unit[:, :d])
                unit[:, d] = 1.0
                del keys, norm
                rows, keep = None, None
                q_g = qs_ext[i]
                if grid is not None:
                    if n < nq:
                        rows = seen[:, tid].any(-1).nonzero()[:, 0]
                        q_g = q_g.index_select(1, rows)
                    # no mask needed where each query of the group sees every key of it
                    if not (full[:, tid] if rows is None else full.index_select(0, rows)[:, tid]).all():
                        # the group's tiles, (tiles, Q, th, tw), then its queries, in the
                        # order of ``tiles``: tile by tile, row-major inside a tile
                        hidden_g = hidden[:, tid // ntx, :, tid % ntx, :]
                        if rows is not None:
                            hidden_g = hidden_g.index_select(1, rows)
                        seen_g = ~hidden_g
                        free_g = is_free if rows is None else is_free.index_select(0, rows)
                        if free_g.any():
                            seen_g[:, free_g] = real_tiles.index_select(0, tid).view(-1, 1, th, tw)
                        keep = seen_g.permute(1, 0, 2, 3).reshape(n, keys_n).to(cdt)
                wts = torch.bmm(q_g, unit).exp_()  # (heads, n, keys)
                if keep is not None:
                    wts.mul_(keep)  # exactly 0 where hidden
                # multiply-adds per key: weighted features heads*n*(C_in+1), or the value
                # projection C_in*E plus weighted values heads*n*(d+1)
                if heads * n * (c_in + 1) <= c_in * embed + heads * n * (d + 1):
                    part = torch.mm(wts.view(heads * n, keys_n), ft).view(heads, n, c_in + 1)
                    target = acc_f[wid]
                else:
                    values = torch.addmm(bias_v_col, w_v_c, ft[:, :c_in].t()).view(heads, d, keys_n)
                    unit[:, :d] = values  # reuse the buffer: [V^T; 1] per head
                    part = torch.bmm(wts, unit.transpose(1, 2))
                    target = acc_v[wid]
                part = part.to(acc_dtype)
                if rows is None:
                    target.add_(part)
                else:
                    target.index_add_(1, rows, part)
                real = sum(real_keys[t] for t in tile_ids)
                counts[wid] += heads * n * real
                padded[wid] += heads * n * (keys_n - real)

            _run_spread([lambda wid, grp=grp: job(grp, wid) for grp in groups], workers)
        acc_f, acc_v = acc_f.sum(0), acc_v.sum(0)
        projected = sum(real_keys[t] for tile_ids, _ in groups for t in tile_ids)
        ScoreCounter.add(sum(counts), heads * nq * h * w, projected, h * w, sum(padded))
        # sum_k w_k V_k = W_v (sum_k w_k F_k) + bias_v sum_k w_k, per head
        num = torch.bmm(acc_f[..., :c_in], w_v_heads.transpose(1, 2).to(acc_dtype))
        num = num + acc_f[..., c_in:] * bias_v.view(heads, 1, d).to(acc_dtype) + acc_v[..., :d]
        den = acc_f[..., c_in:] + acc_v[..., d:]
        out[i] = F.normalize(num / den, p=2.0, dim=-1)
    return out
