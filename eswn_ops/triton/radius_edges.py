"""radius_edges / radius_edges_backward (Triton).

Forward (never an N x M buffer; one host read):
1. ``_radius_count``, grid cdiv(NA, BLOCK_N): a program owns BLOCK_N consecutive A rows; each
   row's B range [lo, hi) is that of its pair (precomputed on device with searchsorted). It
   walks the union of its rows' B ranges in BLOCK_M column tiles and computes the squared
   distance tile by direct differences (loop over D, fp32 accumulation; fp64 for fp64), hit =
   in-pair & d2 <= r*r, and counts hits per row.
   max_neighbors = k: for a row with more than k hits the same kernel finds, by bisection on
   the bit pattern of the (non-negative) float threshold t, the smallest d2 value T with
   #{d2 <= T} >= k (31 steps for fp32, 63 for fp64, each a recount of the row's tiles), then
   less = #{d2 < T}; it stores thr = T and need = k - less. The kept edges are those with
   d2 < T plus the first ``need`` (in dst order) with d2 == T: exactly "k nearest, ties to the
   smaller dst". Other rows get thr = r*r and need = inf (keep every hit). Kept count =
   min(count, k).
2. row_ptr = cumsum(counts) (torch, on device); ONE host read fetches the total together with
   the non-finite flags of xa and xb; errors (xa/xb non-finite, max_edges exceeded) are raised
   before src/dst/dist are allocated.
3. ``_radius_fill``, same grid: recomputes the tiles in the same order (same code, so the same
   d2), compacts each row's kept hits with a cumsum along the tile's columns and writes
   src/dst/dist at row_ptr[n] + running count: canonical (src, dst) order with no sort.
   dist = sqrt(d2) (IEEE sqrt_rn for fp32) cast to the input dtype.

Backward: grad_xa[n] = sum_{e of n} g[e] (xa[n] - xb[dst e]) / dist[e] is a CSR reduction
(src is sorted; row pointers by searchsorted); grad_xb[m] = sum_{e of m} g[e] (xb[m] -
xa[src e]) / dist[e] uses the stable argsort of dst (ascending e within each m). One kernel
serves both sides: a program per node and D block, tiles of BLOCK_E edges accumulated in a
fixed order; terms with dist == 0 are 0.
"""
from __future__ import annotations

import math
from typing import Tuple

import torch
import triton
import triton.language as tl
from torch import Tensor
from torch._subclasses.functional_tensor import FunctionalTensorMode
from torch.library import triton_op, wrap_triton

from eswn_ops.triton._utils import (FLOAT_DTYPES, acc_dtype, any_zero, known_zero, block_c, check_index, seg_bounds)

_BIG = 0x3FFFFFFFFFFFFFFF


@triton.jit
def _d2_tile(xa_ptr, xb_ptr, rows, rm, cols, cmask, D,
             IS_F64: tl.constexpr, BLOCK_N: tl.constexpr, BLOCK_M: tl.constexpr):
    ACC = tl.float64 if IS_F64 else tl.float32
    d2 = tl.zeros([BLOCK_N, BLOCK_M], ACC)
    for d in range(0, D):
        a = tl.load(xa_ptr + rows * D + d, mask=rm, other=0.0).to(ACC)
        b = tl.load(xb_ptr + cols * D + d, mask=cmask, other=0.0).to(ACC)
        diff = a[:, None] - b[None, :]
        d2 += diff * diff
    return d2


@triton.jit
def _row_block(lo_ptr, hi_ptr, NA, BLOCK_N: tl.constexpr):
    rows = tl.program_id(0).to(tl.int64) * BLOCK_N + tl.arange(0, BLOCK_N)
    rm = rows < NA
    lo = tl.load(lo_ptr + rows, mask=rm, other=0)
    hi = tl.load(hi_ptr + rows, mask=rm, other=0)
    rm = rm & (hi > lo)
    m0 = tl.min(tl.where(rm, lo, 0x3FFFFFFFFFFFFFFF), axis=0)
    m1 = tl.max(tl.where(rm, hi, 0), axis=0)
    return rows, rm, lo, hi, m0, m1


@triton.jit
def _count_le(xa_ptr, xb_ptr, rows, rm, lo, hi, m0, m1, t, D, STRICT: tl.constexpr,
              IS_F64: tl.constexpr, BLOCK_N: tl.constexpr, BLOCK_M: tl.constexpr):
    """Per row: #{m in [lo, hi): d2 <= t} (or < t when STRICT)."""
    cnt = tl.zeros([BLOCK_N], tl.int64)
    for m in range(m0, m1, BLOCK_M):
        cols = m + tl.arange(0, BLOCK_M)
        cmask = cols < m1
        inr = rm[:, None] & (cols[None, :] >= lo[:, None]) & (cols[None, :] < hi[:, None])
        d2 = _d2_tile(xa_ptr, xb_ptr, rows, rm, cols, cmask, D, IS_F64, BLOCK_N, BLOCK_M)
        if STRICT:
            hit = inr & (d2 < t[:, None])
        else:
            hit = inr & (d2 <= t[:, None])
        cnt += tl.sum(hit.to(tl.int64), axis=1)
    return cnt


@triton.jit
def _radius_count(xa_ptr, xb_ptr, lo_ptr, hi_ptr, r2_ptr, cnt_ptr, thr_ptr, need_ptr,
                  NA, D, K, HAS_K: tl.constexpr, IS_F64: tl.constexpr,
                  BLOCK_N: tl.constexpr, BLOCK_M: tl.constexpr):
    ACC = tl.float64 if IS_F64 else tl.float32
    IT = tl.int64 if IS_F64 else tl.int32
    NIT: tl.constexpr = 63 if IS_F64 else 31
    rows, rm, lo, hi, m0, m1 = _row_block(lo_ptr, hi_ptr, NA, BLOCK_N)
    r2 = tl.load(r2_ptr).to(ACC)
    r2v = tl.zeros([BLOCK_N], ACC) + r2
    cnt = _count_le(xa_ptr, xb_ptr, rows, rm, lo, hi, m0, m1, r2v, D, False,
                    IS_F64, BLOCK_N, BLOCK_M)
    out_m = rows < NA
    if HAS_K:
        sel = rm & (cnt > K)
        thr = r2v
        need = tl.full([BLOCK_N], 0x3FFFFFFFFFFFFFFF, tl.int64)
        if tl.max(sel.to(tl.int32), axis=0) > 0:
            # bisection on the bit pattern of t in [0, r2]: smallest T with #{d2 <= T} >= K
            lo_b = tl.zeros([BLOCK_N], IT)
            hi_b = tl.where(sel, r2v.to(IT, bitcast=True), 0)
            for it in range(0, NIT):
                act = lo_b < hi_b
                mid = lo_b + ((hi_b - lo_b) >> 1)
                t = mid.to(ACC, bitcast=True)
                c = _count_le(xa_ptr, xb_ptr, rows, rm & act, lo, hi, m0, m1, t, D, False,
                              IS_F64, BLOCK_N, BLOCK_M)
                ge = c >= K
                hi_b = tl.where(act & ge, mid, hi_b)
                lo_b = tl.where(act & (c < K), mid + 1, lo_b)
            T = lo_b.to(ACC, bitcast=True)
            less = _count_le(xa_ptr, xb_ptr, rows, rm & sel, lo, hi, m0, m1, T, D, True,
                             IS_F64, BLOCK_N, BLOCK_M)
            thr = tl.where(sel, T, r2v)
            need = tl.where(sel, K - less, need)
        tl.store(thr_ptr + rows, thr, mask=out_m)
        tl.store(need_ptr + rows, need, mask=out_m)
        cnt = tl.minimum(cnt, K)
    tl.store(cnt_ptr + rows, cnt, mask=out_m)


@triton.jit
def _radius_fill(xa_ptr, xb_ptr, lo_ptr, hi_ptr, r2_ptr, rowptr_ptr, thr_ptr, need_ptr,
                 src_ptr, dst_ptr, dist_ptr, NA, D, TOTAL,
                 HAS_K: tl.constexpr, IS_F64: tl.constexpr,
                 BLOCK_N: tl.constexpr, BLOCK_M: tl.constexpr):
    ACC = tl.float64 if IS_F64 else tl.float32
    rows, rm, lo, hi, m0, m1 = _row_block(lo_ptr, hi_ptr, NA, BLOCK_N)
    r2 = tl.load(r2_ptr).to(ACC)
    base = tl.load(rowptr_ptr + rows, mask=rm, other=0)
    lim = tl.minimum(tl.load(rowptr_ptr + rows + 1, mask=rm, other=0), TOTAL)
    if HAS_K:
        thr = tl.load(thr_ptr + rows, mask=rm, other=0.0)
        need = tl.load(need_ptr + rows, mask=rm, other=0)
    run = tl.zeros([BLOCK_N], tl.int64)
    run_eq = tl.zeros([BLOCK_N], tl.int64)
    for m in range(m0, m1, BLOCK_M):
        cols = m + tl.arange(0, BLOCK_M)
        cmask = cols < m1
        inr = rm[:, None] & (cols[None, :] >= lo[:, None]) & (cols[None, :] < hi[:, None])
        d2 = _d2_tile(xa_ptr, xb_ptr, rows, rm, cols, cmask, D, IS_F64, BLOCK_N, BLOCK_M)
        hit = inr & (d2 <= r2)
        if HAS_K:
            eq = hit & (d2 == thr[:, None])
            eqi = eq.to(tl.int64)
            eqrank = tl.cumsum(eqi, axis=1) - eqi + run_eq[:, None]
            keep = hit & ((d2 < thr[:, None]) | (eq & (eqrank < need[:, None])))
            run_eq += tl.sum(eqi, axis=1)
        else:
            keep = hit
        ki = keep.to(tl.int64)
        idx = base[:, None] + run[:, None] + tl.cumsum(ki, axis=1) - ki
        ok = keep & (idx < lim[:, None]) & (idx >= 0)
        if IS_F64:
            dist = tl.sqrt(d2)
        else:
            dist = tl.sqrt_rn(d2)
        srcv = rows[:, None] + tl.zeros([BLOCK_N, BLOCK_M], tl.int64)
        dstv = cols[None, :] + tl.zeros([BLOCK_N, BLOCK_M], tl.int64)
        tl.store(src_ptr + idx, srcv, mask=ok)
        tl.store(dst_ptr + idx, dstv, mask=ok)
        tl.store(dist_ptr + idx, dist.to(dist_ptr.dtype.element_ty), mask=ok)
        run += tl.sum(ki, axis=1)


@triton.jit
def _dist_grad(g_ptr, xs_ptr, xo_ptr, oidx_ptr, dist_ptr, gptr_ptr, order_ptr, out_ptr,
               NO, E, D, HAS_ORDER: tl.constexpr, IS_F64: tl.constexpr,
               BLOCK_E: tl.constexpr, BLOCK_D: tl.constexpr):
    """out[n] = sum over the edges e of node n of g[e] (xs[n] - xo[oidx[e]]) / dist[e]."""
    ACC = tl.float64 if IS_F64 else tl.float32
    n = tl.program_id(0).to(tl.int64)
    dc = tl.program_id(1) * BLOCK_D + tl.arange(0, BLOCK_D)
    dm = dc < D
    start, end = seg_bounds(gptr_ptr, n, E)
    xs = tl.load(xs_ptr + n * D + dc, mask=dm, other=0.0).to(ACC)
    acc = tl.zeros([BLOCK_E, BLOCK_D], ACC)
    for p in range(start, end, BLOCK_E):
        pos = p + tl.arange(0, BLOCK_E)
        pm = pos < end
        if HAS_ORDER:
            e = tl.load(order_ptr + pos, mask=pm, other=0).to(tl.int64)
            pm = pm & (e >= 0) & (e < E)
        else:
            e = pos
        o = tl.load(oidx_ptr + e, mask=pm, other=0).to(tl.int64)
        pm = pm & (o >= 0) & (o < NO)
        gd = tl.load(g_ptr + e, mask=pm, other=0.0).to(ACC)
        dd = tl.load(dist_ptr + e, mask=pm, other=0.0).to(ACC)
        nz = pm & (dd != 0)
        coef = tl.where(nz, gd / tl.where(nz, dd, 1.0), 0.0)
        xo = tl.load(xo_ptr + o[:, None] * D + dc[None, :], mask=pm[:, None] & dm[None, :],
                     other=0.0).to(ACC)
        acc += coef[:, None] * (xs[None, :] - xo)
    res = tl.sum(acc, axis=0)
    tl.store(out_ptr + n * D + dc, res.to(out_ptr.dtype.element_ty), mask=dm)


def _check_inputs(xa, xb, ptr_a, ptr_b, r):
    for name, t in (("xa", xa), ("xb", xb)):
        if t.dtype not in FLOAT_DTYPES:
            raise TypeError(f"{name} must be a floating tensor, got {t.dtype}")
        if t.dim() != 2:
            raise ValueError(f"{name} must be 2-D (N, D), got shape {tuple(t.shape)}")
    if xa.dtype != xb.dtype:
        raise TypeError(f"xa and xb must have the same dtype, got {xa.dtype} and {xb.dtype}")
    if xa.device != xb.device:
        raise ValueError(f"xa is on {xa.device} but xb on {xb.device}")
    if xa.shape[1] != xb.shape[1]:
        raise ValueError(f"xa has {xa.shape[1]} features but xb has {xb.shape[1]}")
    check_index("ptr_a", ptr_a, xa.device)
    check_index("ptr_b", ptr_b, xa.device)
    if ptr_a.numel() != ptr_b.numel() or ptr_a.numel() < 1:
        raise ValueError(f"ptr_a ({ptr_a.numel()}) and ptr_b ({ptr_b.numel()}) must have the "
                         "same length B+1 >= 1")
    r = float(r)
    if math.isnan(r) or r < 0:
        raise ValueError(f"r must be a non-negative number, got r={r}")
    return r


@triton_op("eswn_ops::triton_radius_edges", mutates_args=())
def _radius_op(xa: Tensor, xb: Tensor, ptr_a: Tensor, ptr_b: Tensor, r: float,
               max_neighbors: int = -1, max_edges: int = -1) -> Tuple[Tensor, Tensor, Tensor]:
    r = _check_inputs(xa, xb, ptr_a, ptr_b, r)
    dev = xa.device
    NA, D = xa.shape
    NB = xb.shape[0]
    B = ptr_a.numel() - 1
    k = int(max_neighbors) if max_neighbors is not None and max_neighbors >= 0 else -1
    xa = xa.contiguous()
    xb = xb.contiguous()
    f64 = xa.dtype == torch.float64
    acc = acc_dtype(xa.dtype)
    flags = [(~torch.isfinite(xa)).any().to(torch.int64),
             (~torch.isfinite(xb)).any().to(torch.int64)]
    launch = NA > 0 and NB > 0 and B > 0 and k != 0
    BN, BM = 32, 64
    if launch:
        pa = ptr_a.to(torch.int64)
        pb = ptr_b.to(torch.int64)
        pair = torch.searchsorted(pa, torch.arange(NA, device=dev), right=True) - 1
        pair = pair.clamp(0, B - 1)
        lo = pb.index_select(0, pair).clamp(0, NB)
        hi = torch.maximum(pb.index_select(0, pair + 1).clamp(0, NB), lo)
        r2 = torch.full((1,), r * r, dtype=acc, device=dev)
        counts = torch.empty(NA, dtype=torch.int64, device=dev)
        if k > 0:
            thr = torch.empty(NA, dtype=acc, device=dev)
            need = torch.empty(NA, dtype=torch.int64, device=dev)
        else:
            thr, need = r2, counts  # unused dummies
        grid = (triton.cdiv(NA, BN),)
        wrap_triton(_radius_count)[grid](
            xa, xb, lo, hi, r2, counts, thr, need, NA, D, max(k, 0),
            HAS_K=k > 0, IS_F64=f64, BLOCK_N=BN, BLOCK_M=BM)
        row_ptr = torch.cat([counts.new_zeros(1), torch.cumsum(counts, 0)])
        flags.append(row_ptr[-1])
    else:
        flags.append(torch.zeros((), dtype=torch.int64, device=dev))
    bad_a, bad_b, total = torch.stack(flags).tolist()  # the one host synchronisation
    if bad_a:
        raise ValueError("radius_edges: xa contains non-finite values (NaN or inf)")
    if bad_b:
        raise ValueError("radius_edges: xb contains non-finite values (NaN or inf)")
    if max_edges is not None and max_edges >= 0 and total > max_edges:
        raise ValueError(
            f"radius_edges would select {total} edges, more than max_edges={int(max_edges)}")
    src = torch.empty(total, dtype=torch.int64, device=dev)
    dst = torch.empty(total, dtype=torch.int64, device=dev)
    dist = torch.empty(total, dtype=xa.dtype, device=dev)
    if total > 0:
        wrap_triton(_radius_fill)[grid](
            xa, xb, lo, hi, r2, row_ptr, thr, need, src, dst, dist, NA, D, total,
            HAS_K=k > 0, IS_F64=f64, BLOCK_N=BN, BLOCK_M=BM)
    return src, dst, dist


# triton_op decomposes into its body under FunctionalTensorMode (AOTDispatcher) so that
# Inductor sees the kernels. That cannot work here: the body reads the edge count on the
# host (data-dependent size, errors raised from it). Keep the op opaque in that mode (the
# same path torch.export takes): torch.compile then uses the fake kernel below (an unbacked
# output size) and calls the op at run time.
def _opaque_under_functionalization(mode, op, types, args, kwargs):
    return mode.__torch_dispatch__(op, types, args, kwargs)


_radius_op.register_torch_dispatch(FunctionalTensorMode, _opaque_under_functionalization)


@_radius_op.register_fake
def _radius_fake(xa, xb, ptr_a, ptr_b, r, max_neighbors=-1, max_edges=-1):
    n = torch.library.get_ctx().new_dynamic_size()
    return (xa.new_empty((n,), dtype=torch.int64), xa.new_empty((n,), dtype=torch.int64),
            xa.new_empty((n,)))


@triton_op("eswn_ops::triton_radius_edges_backward", mutates_args=())
def _radius_backward_op(grad_dist: Tensor, xa: Tensor, xb: Tensor, src: Tensor, dst: Tensor,
                        dist: Tensor) -> Tuple[Tensor, Tensor]:
    NA, D = xa.shape
    NB = xb.shape[0]
    E = src.shape[0]
    dev = xa.device
    grad_xa = torch.zeros((NA, D), dtype=xa.dtype, device=dev)
    grad_xb = torch.zeros((NB, D), dtype=xb.dtype, device=dev)
    if any_zero(D):
        return grad_xa, grad_xb
    g = grad_dist.contiguous()
    xa_c = xa.contiguous()
    xb_c = xb.contiguous()
    src = src.contiguous()
    dst = dst.contiguous()
    dist = dist.contiguous()
    f64 = xa.dtype == torch.float64
    BD = block_c(D, cap=64)
    BE = max(1, min(64, 2048 // BD))
    if not known_zero(NA):
        row_ptr = torch.searchsorted(src, torch.arange(NA + 1, device=dev, dtype=src.dtype))
        wrap_triton(_dist_grad)[(NA, triton.cdiv(D, BD))](
            g, xa_c, xb_c, dst, dist, row_ptr, row_ptr, grad_xa, NB, E, D,
            HAS_ORDER=False, IS_F64=f64, BLOCK_E=BE, BLOCK_D=BD)
    if not known_zero(NB):
        sdst, order = torch.sort(dst, stable=True)
        col_ptr = torch.searchsorted(sdst, torch.arange(NB + 1, device=dev, dtype=sdst.dtype))
        wrap_triton(_dist_grad)[(NB, triton.cdiv(D, BD))](
            g, xb_c, xa_c, src, dist, col_ptr, order, grad_xb, NA, E, D,
            HAS_ORDER=True, IS_F64=f64, BLOCK_E=BE, BLOCK_D=BD)
    return grad_xa, grad_xb


@_radius_backward_op.register_fake
def _radius_backward_fake(grad_dist, xa, xb, src, dst, dist):
    return xa.new_empty(xa.shape), xb.new_empty(xb.shape)


def _setup(ctx, inputs, output):
    xa, xb = inputs[0], inputs[1]
    src, dst, dist = output
    ctx.save_for_backward(xa, xb, src, dst, dist)


def _backward(ctx, g_src, g_dst, g_dist):
    xa, xb, src, dst, dist = ctx.saved_tensors
    if g_dist is None:
        g_dist = torch.zeros_like(dist)
    gxa, gxb = radius_edges_backward(g_dist, xa, xb, src, dst, dist)
    return gxa, gxb, None, None, None, None, None


_radius_op.register_autograd(_backward, setup_context=_setup)


def radius_edges(xa: Tensor, xb: Tensor, ptr_a: Tensor, ptr_b: Tensor, r: float,
                 max_neighbors: int = -1, max_edges: int = -1) -> Tuple[Tensor, Tensor, Tensor]:
    """(src, dst, dist) of all same-pair (n, m) with ||xa[n] - xb[m]|| <= r, sorted by
    (src, dst). None is accepted for max_neighbors / max_edges (= -1, no limit)."""
    k = -1 if max_neighbors is None else int(max_neighbors)
    me = -1 if max_edges is None else int(max_edges)
    return torch.ops.eswn_ops.triton_radius_edges(xa, xb, ptr_a, ptr_b, float(r), k, me)


def radius_edges_backward(grad_dist: Tensor, xa: Tensor, xb: Tensor, src: Tensor, dst: Tensor,
                          dist: Tensor) -> Tuple[Tensor, Tensor]:
    return torch.ops.eswn_ops.triton_radius_edges_backward(grad_dist, xa, xb, src, dst, dist)
