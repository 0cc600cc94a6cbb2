"""radius_edges / radius_edges_backward (Triton).

Forward, fp32 / fp16 / bf16 inputs without max_neighbors: tensor-core screen + exact band
------------------------------------------------------------------------------------------
(never an N x M buffer; one host read: the offsets with the edge total (the CUDA op: two);
src/dst identical to the direct-difference kernels further below, see "Exactness";
CONFIG["screen"] = False restores those for every dtype)

Every path reads ptr_a / ptr_b to the host in one copy and checks them there (first 0,
non-decreasing, last = the row count), raising the public wrapper's ValueError, which leaves
their values to this op, before any output exists. The direct-difference path reads them
before anything depends on them; the screened path reads them with the edge total (step 2),
its one host read: its kernels take the offsets unchecked, clamped into the rows of xa / xb
wherever they index, so that nothing before the count pass waits for the host.

0. ``_row_terms`` (one read of xa, one of xb): per row na = |a|^2 (fp32 direct sum of
   squares), ta = na - r2, the row's share of the margin ma = K0 + C na (below), and a
   non-finite flag (replaces torch isfinite().any()); for B: tb = nb, mb = C nb. A row with
   |x|^2 > ~FLT_MAX/4 (or NaN) gets m = +inf: always decided exactly, so the screen's
   arithmetic cannot overflow unnoticed. A block table (``_block_table_kernel``, one
   program, on the device) cuts every pair's A rows into blocks of BLOCK_N rows that never
   straddle two pairs (at most cdiv(NA, BLOCK_N) + B blocks: a bound known on the host);
   each has its pair's B range.
1. ``_screen_pass`` FILL=False, 1-D grid of blocks x S column parts: program (p, s) takes
   block p and the s-th of S equal parts (multiples of BLOCK_M columns) of its pair's B
   range; S = clamp(cdiv(NB / B, chunk_m), 1, max_parts) from host sizes only. Per
   BLOCK_N x BLOCK_M tile (``_screen_tile``):
     acc  = sum over K chunks of BLOCK_K of tl.dot(a[BN, BK], b^T[BK, BM]), fp32 accumulate;
            fp32 inputs with input_precision "tf32", fp16/bf16 with their native MMA (exact
            products); 2-D coalesced loads (K contiguous), masked on rows/columns/D tail;
     e    = (ta_i + tb_j) - 2 acc           (the screened d2 - r2)
     hit  = e <= 0;   near = not(|e| > ma_i + mb_j)   (NaN -> near)
   Rows/columns outside the block load ta/tb = +inf, mb = 0 (e = +inf: no hit, not near,
   no 2-D mask). A row of the tile with a near element (per row, from the same row
   reduction that counts its hits) is decided exactly in that tile instead: hit = in_pair &
   (d2e <= r2), d2e the direct-difference fp32 d2 computed by the very ``_d2_tile`` of the
   exact kernels (same loop over d, same rounding), EXACT_R rows at a time (registers); its
   other rows keep the screen's decisions (rows are independent, and every pass splits a
   tile's rows the same way). (Per tile until 2026-12-24: a whole-tile reduction, which
   crosses the warps, for every tile of the count pass.) The pass stores hits
   per (row, part) in counts[NA, S] (int32) and a 64-bit mask of the part's tiles that hold
   hits (tile j -> bit min(j, 63)). By default (CONFIG["flat_count"]) the count pass is
   ``_screen_count_flat`` instead: the same tiles and decisions, its first 63 tiles as one
   (tile, K chunk) loop that Triton pipelines across tiles; same counts and mask.
2. incl = cumsum(counts flattened row-major) (torch): (row, part) owns output positions
   [incl - count, incl). The host read fetches the offsets, the total and the two
   non-finite flags; errors (bad offsets, non-finite xa / xb, max_edges exceeded) are raised
   before src/dst/dist exist.
3. ``_screen_pass`` FILL=True: the same grid; recomputes only the tiles whose bit is set,
   with the same tile code (so the same decisions), and writes dst of each hit at
   incl - count + running count + rank in the tile row: canonical (src, dst) order, no sort,
   no atomics. (On clustered data the hits sit in few tiles, so this pass is cheap.)
   With CONFIG["fuse_dist"] (off by default: on the H100, 2026-12-24, this fill took 451 us
   against 192 + 205 for the fill and step 4) and tiles of at most 8,192 elements the fill
   also writes src and dist: per tile with hits it computes the direct-difference d2 of the
   whole tile with ``_d2_tile`` (the exact branch's loop: the same fp32 values the exact
   kernels compute, so dist is theirs bit for bit), dist = sqrt_rn(d2) cast to the input
   dtype, and decides the rows with a near element by that d2. Each B row is then
   read once per tile rather than once per edge: at B = 8, N = M = 4096, D = 240, the
   separate pass below moved 1.05 M x 960 B = 1.0 GB through L2 in 205 us (H100,
   2026-12-24), while the ~512 tiles holding the hits read 512 x 2 x 64 rows x 960 B = 63 MB.
4. ``_row_dist``, a program per 4 consecutive A rows: src = row and dist = sqrt_rn(fp32
   sum_d (xa[src, d] - xb[dst, d])^2), summed as a [BLOCK_E, BLOCK_D] tile (so in another
   order than the d loop: it may differ from the old kernels' dist in the last bit), cast
   to the input dtype.

Margin (a rigorous bound; per element; fp32 arithmetic)
  u = 2^-23 bounds the relative error of one fp32 operation, for round-to-nearest (2^-24)
  and for truncating adders alike (tensor-core accumulation is not documented as IEEE);
  gamma_n = n u / (1 - n u). Operand conversion t(x) = x (1 + d), |d| <= u_t: u_t = 2^-10
  for TF32 (10 explicit mantissa bits; the hardware may truncate, 2^-11 would assume
  rounding), 0 for fp16/bf16 (exact in their MMA) and for "ieee".
  * dot: |acc - a.b| <= sum |t(a_k) t(b_k) - a_k b_k| + gamma_{D+1} sum |t(a_k) t(b_k)|
                     <= eps_dot |a||b|,   eps_dot = 2u_t + u_t^2 + gamma_{D+1} (1 + u_t)^2
    (any summation order or blocking: each term sees at most D+1 roundings; Cauchy-Schwarz
    sum |a_k b_k| <= |a||b|; the masked D tail adds exact zeros). "tf32x3" (CONFIG): the
    dropped lo*lo and the split residuals are <= 2^-18 |a_k b_k| per product, 3D products
    are summed: eps_dot = 2^-18 + gamma_{3D+1} (1 + 2^-9).
  * norms: |na_c - na| <= gamma_{D+1} na (fp32 sum of D squares, any order); same for nb.
  * e = ((na_c - r2) + nb_c) - 2 acc: three roundings, each <= u times a result of size
    <= na + r2, na + nb + r2, na + nb + r2 + 2|acc|, 2|acc| <= (na + nb)(1 + eps_dot):
    <= 4u (na + nb) + 3u r2 to first order.
  * exact side: d2e = fl sum_k fl(a_k - b_k)^2 (the d loop): |d2e - d2| <= gamma_{D+2} d2,
    d2 <= (|a| + |b|)^2 <= 2 (na + nb).
  * underflow: subnormal results, or inputs flushed to zero by the MMA, add at most 2^-126
    per operation or per dropped product: c0 = (6D + 16) 2^-126 + 2^-124 sqrt(D), plus
    2^-124 sqrt(D) (na + nb).
  So |e - (d2e - r2)| <= c0 + 2 eps_dot |a||b| + c2 (na + nb) + 3u r2,
     c2 = gamma_{D+1} + 4u + 2 gamma_{D+2} + 2^-124 sqrt(D).
  The kernel relaxes 2|a||b| <= na + nb (equality for equal norms, e.g. unit vectors) so
  that the margin is separable, ma_i + mb_j, and costs one add and one per-column vector:
     margin = K0 + C (na + nb),  K0 = s f (c0 + 3u r2),  C = s f (eps_dot + c2),
  s = CONFIG["margin_scale"] (2: safety for second-order terms and anything the model
  misses), f = 1 + 2 gamma_{D+1} + 16u (rounding K0, C to fp32, evaluating the margin).
  r = inf (r2 = inf in fp32): no screen at all, every in-pair element is a hit (ALL).
  Unit vectors, D = 240, TF32: margin ~8.3e-3 in d2 (|d2s - d2| is typically ~1e-4).
Exactness: an element that is not near has |e| > margin >= |e - (d2e - r2)|, so e <= 0
  exactly when d2e <= r2; a tile with a near element is decided by d2e itself. Every
  decision therefore equals d2e <= r2, with d2e the same fp32 value the direct-difference
  kernels compute: src/dst are bit-identical to theirs (not only outside the contract's
  1e-5 band) as long as the bound holds. Count and fill run the same tile code on the same
  tiles; even if they disagreed on "near" at the margin, both decisions would be d2e <= r2.
  (CONFIG["check_fill"] compares their hit counts: a second host read, debugging only.)
  Under TRITON_INTERPRET tl.dot is an fp32 numpy matmul (no TF32 error): the tests force
  the exact branch everywhere (margin_scale huge), run the screen alone (margin_scale 0)
  and emulate TF32 truncation (CONFIG["emulate_tf32"]) to check the margin.

Performance prediction, H100 SXM, B = 8, N = M = 4096, D = 240, fp32, ~32 neighbours
  (made before the first GPU run; measured on the H100, 2026-12-21: 2.70 ms, 1.10x
  cdist + threshold + nonzero at 2.97 ms, against the 0.5-0.8 ms predicted here):
  * count pass: 2 * 8 * 4096^2 * 240 = 64.4 GFLOP. TF32 dense peak ~495 TFLOP/s, but with
    fp32 operands a 128 x 128 tile brings 32 FLOP per byte read from L2, so at ~5.5-7 TB/s
    of L2 bandwidth the pass is L2-bound at ~180-220 TFLOP/s; a short K (7.5 K steps per
    output tile: the pipeline prologue is exposed each tile) and a non-overlapped epilogue
    (~10 simple ops per element; one CTA per SM: ptxas gives the sm_90a count kernel 198
    registers, no spills, at 8 warps) cost more: I expect 0.3-0.45 ms.
  * exact branch: on the benchmark's data (clustered unit vectors, r = 0.5896) the band
    holds 72 elements over the 8 pairs (computed in fp64 on the CPU from the benchmark's
    generator with this margin): 32 of the 8192 128 x 128 tiles per pass (0.4 %), each
    ~35 us of one SM (SIMT d loop): ~10 us spread over 132 SMs, plus up to ~35 us of tail.
    Data with many distances near r (low D, dense point sets, norms |x| >> r) sends more
    tiles through it; the worst case (every tile) costs about the old kernels plus the
    screen.
  * fill pass: only the tiles holding hits, here the cluster-diagonal ones: ~256 of 8192
    tiles, ~0.02 ms (data whose hits are spread over all tiles pay a second full pass).
  * the rest: row terms ~25 us (two 31 MB reads), cumsum over NA x S = 262,144 counts
    ~10 us, the host read, _row_dist (1.05M edges x 960 B rows of xb, mostly L1/L2 hits)
    ~50-100 us, small torch ops for the block table.
  Expected total ~0.5-0.8 ms (goal <= 1.5 ms; was 30.6 ms). Next levers if it falls short:
  fp16 copies of the row-normalised features as screen operands (half the L2 bytes, twice
  the MMA rate; the bound changes to u_t = 2^-11 plus an absolute subnormal term), and a
  flattened tile/K loop so that loads prefetch across tiles.

Forward, fp64 or max_neighbors = k: direct differences everywhere (the original kernels)
------------------------------------------------------------------------------------------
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
2. row_ptr = cumsum(counts) (torch, on device); the second host read fetches the total with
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
import struct
from typing import Tuple

import torch
import triton
import triton.language as tl
from torch import Tensor
from torch._subclasses.functional_tensor import FunctionalTensorMode
from torch.library import triton_op

from eswn_ops import _validate as V
from eswn_ops.triton._eager import eager_function, eager_ok, triton_op_with_body
from eswn_ops.triton._launch import launcher
from eswn_ops.triton._utils import (FLOAT_DTYPES, acc_dtype, any_zero, known_zero, block_c, cdiv,
                                    check_index, interpreting, seg_bounds)

# Settings of the screened path (fp32/fp16/bf16, max_neighbors=None); tests and sweeps change
# them. Tile sizes: powers of two, block_n/block_m >= 16, block_k >= 16 (fp16/bf16 MMA; 8 for
# TF32), exact_rows divides block_n. Defaults measured on an H100 (2026-12-24, B = 8, N = M =
# 4096, D = 240, benchmarks/RESULTS.md "Seventh series"): the flattened count pass at 64 x 64
# tiles, 4 warps, 3 stages (two CTAs an SM) took the op to 1.67-1.68 ms, against 2.01-2.07 ms
# for the per-tile count pass at 128 x 128, 8 warps (one CTA an SM: 198 registers) and 1.79-2.36
# for the other tiles tried (64 x 64 at 2 / 4 stages or 8 warps, 32 x 64, 64 x 32, 64 x 128).
CONFIG = {
    "screen": True,            # False: the direct-difference kernels for every dtype
    "margin_scale": 2.0,       # safety factor on the rigorous bound (huge: every tile exact)
    "input_precision": "tf32",  # fp32 inputs: "tf32" | "tf32x3" | "ieee" (the bound follows)
    "emulate_tf32": False,     # tests: truncate fp32 operands to TF32 before tl.dot
    "check_fill": False,       # debugging: compare the fill's hit counts with the count pass
    "block_n": 64,             # A rows per tile
    "block_m": 64,             # B columns per tile
    "block_k": 32,             # K chunk of tl.dot
    "num_warps": 4,
    "num_stages": 3,
    "flat_count": True,        # count pass as one (tile, K chunk) loop (_screen_count_flat)
    "exact_rows": 32,          # rows per step of the exact branch
    "chunk_m": 512,            # target B columns per program (sets the column parts S)
    "max_parts": 64,           # cap on S (counts are NA x S int32)
    "norm_block_r": 16,        # _row_terms rows per program
    "fuse_dist": False,        # the fill writes src / dist (tiles <= 8,192 elements; slower)
    "dist_rows": 4,            # _row_dist A rows per program (one after the other)
    "dist_block_e": 32,        # _row_dist edges per step (tiles of more than 8,192 elements)
    "dist_block_d": 128,       # _row_dist feature block (cap)
}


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


# ----------------------------------------------------------------------------------------
# screened path (fp32 / fp16 / bf16, max_neighbors = None)
# ----------------------------------------------------------------------------------------
@triton.jit
def _row_terms(x_ptr, t_ptr, m_ptr, flag_ptr, N, D, SUB, K, C,
               BLOCK_R: tl.constexpr, BLOCK_D: tl.constexpr):
    """Per row: n2 = fp32 sum of squares; t = n2 - SUB; m = K + C n2 (the row's share of the
    margin; +inf when n2 > 8.5e37 ~ FLT_MAX / 4 or NaN: then e cannot overflow unnoticed,
    such rows always take the exact branch); *flag = 1 if any entry is non-finite (an atomic
    max of a program that found one, on a zeroed int64: the same value whatever the order;
    it replaces a per-row flag and a torch max over it, two launches and ~18 us a call)."""
    rows = tl.program_id(0).to(tl.int64) * BLOCK_R + tl.arange(0, BLOCK_R)
    rm = rows < N
    acc = tl.zeros([BLOCK_R, BLOCK_D], tl.float32)
    bad = tl.zeros([BLOCK_R, BLOCK_D], tl.int32)
    for d0 in range(0, D, BLOCK_D):
        dc = d0 + tl.arange(0, BLOCK_D)
        msk = rm[:, None] & (dc < D)[None, :]
        x = tl.load(x_ptr + rows[:, None] * D + dc[None, :], mask=msk, other=0.0).to(tl.float32)
        acc += x * x
        bad = bad | ((x != x) | (tl.abs(x) == float("inf"))).to(tl.int32)
    n2 = tl.sum(acc, axis=1)
    m = tl.where((n2 > 8.5e37) | (n2 != n2), float("inf"), K + C * n2)
    tl.store(t_ptr + rows, n2 - SUB, mask=rm)
    tl.store(m_ptr + rows, m, mask=rm)
    nbad = tl.max(tl.max(bad, axis=1), axis=0)
    if nbad > 0:
        tl.atomic_max(flag_ptr, nbad.to(tl.int64))


@triton.jit
def _dot_step(a, b, acc, PREC: tl.constexpr, NATIVE: tl.constexpr, EMU_TF32: tl.constexpr):
    """acc + a @ b for one K chunk of the screen (both count passes and the fill)."""
    if NATIVE:  # fp16 / bf16 MMA, exact products
        return tl.dot(a, b, acc)
    else:  # fp32 (or bf16 under the interpreter, whose bf16 dot is broken: exact in TF32)
        a = a.to(tl.float32)
        b = b.to(tl.float32)
        if EMU_TF32:  # tests: TF32 truncation of the operands (keep 10 mantissa bits)
            a = (a.to(tl.int32, bitcast=True) & -8192).to(tl.float32, bitcast=True)
            b = (b.to(tl.int32, bitcast=True) & -8192).to(tl.float32, bitcast=True)
        return tl.dot(a, b, acc, input_precision=PREC)


@triton.jit
def _screen_dot(xa_ptr, xb_ptr, rows, rv, cols, cv, D, PREC: tl.constexpr,
                NATIVE: tl.constexpr, EMU_TF32: tl.constexpr, BLOCK_N: tl.constexpr,
                BLOCK_M: tl.constexpr, BLOCK_K: tl.constexpr):
    """acc[i, j] = xa[rows i] . xb[cols j] on the tensor cores, fp32 accumulation; rows /
    columns outside rv / cv and the D tail load as 0."""
    kk = tl.arange(0, BLOCK_K)
    a_ptrs = xa_ptr + rows[:, None] * D + kk[None, :]        # [BN, BK], K contiguous
    b_ptrs = xb_ptr + cols[None, :] * D + kk[:, None]        # [BK, BM] = b^T, K contiguous
    acc = tl.zeros([BLOCK_N, BLOCK_M], tl.float32)
    for k in range(0, D, BLOCK_K):
        km = kk < D - k
        a = tl.load(a_ptrs, mask=rv[:, None] & km[None, :], other=0.0)
        b = tl.load(b_ptrs, mask=km[:, None] & cv[None, :], other=0.0)
        acc = _dot_step(a, b, acc, PREC, NATIVE, EMU_TF32)
        a_ptrs += BLOCK_K
        b_ptrs += BLOCK_K
    return acc


@triton.jit
def _classify(acc, tb_ptr, mb_ptr, ta, ma, cols, cv):
    """(hit, cnt, rnear) of a tile from its products acc (see _screen_tile): hit per element,
    and per row its screened hits cnt and whether it holds a near element, from one row
    reduction (hits in the low 16 bits, near elements above). Per row, not per tile: a
    reduction over the whole tile crosses the warps (shared memory and barriers, five
    BAR.SYNC per tile in the flat count pass's SASS at 64 x 64, 4 warps), a row reduction
    stays within a warp."""
    tb = tl.load(tb_ptr + cols, mask=cv, other=float("inf"))
    mb = tl.load(mb_ptr + cols, mask=cv, other=0.0)
    e = (ta[:, None] + tb[None, :]) - 2.0 * acc
    hit = e <= 0.0
    near = ~(tl.abs(e) > (ma[:, None] + mb[None, :]))
    v = tl.sum(hit.to(tl.int32) + (near.to(tl.int32) << 16), axis=1)
    return hit, v & 0xFFFF, v >= 0x10000


@triton.jit
def _or(a, b):
    return a | b


@triton.jit
def _any(v):
    """Whether any entry of the bool vector v is set."""
    return tl.max(v.to(tl.int32), axis=0) > 0


@triton.jit
def _screen_tile(xa_ptr, xb_ptr, tb_ptr, mb_ptr, rows, rv, ta, ma, cols, cv, D,
                 ALL: tl.constexpr, PREC: tl.constexpr, NATIVE: tl.constexpr,
                 EMU_TF32: tl.constexpr, BLOCK_N: tl.constexpr, BLOCK_M: tl.constexpr,
                 BLOCK_K: tl.constexpr):
    """The screen of one tile (the same code in both passes): (hit, cnt, rnear).

    ta = na - r2 (+inf for rows outside the block), ma = the row's margin share; columns
    outside cv get tb = +inf, mb = 0. So e = +inf (no hit, not near) outside the block with
    no mask; overflow or NaN makes an element near. rnear: the row has an element with
    |e| <= margin, and the caller decides that row of the tile exactly instead (every pass
    the same way: rows are independent)."""
    if ALL:  # r = inf: every in-pair element is a hit
        hit = rv[:, None] & cv[None, :]
        cnt = tl.sum(hit.to(tl.int32), axis=1)
        rnear = cnt < 0
    else:
        acc = _screen_dot(xa_ptr, xb_ptr, rows, rv, cols, cv, D, PREC, NATIVE, EMU_TF32,
                          BLOCK_N, BLOCK_M, BLOCK_K)
        hit, cnt, rnear = _classify(acc, tb_ptr, mb_ptr, ta, ma, cols, cv)
    return hit, cnt, rnear


@triton.jit
def _exact_sub(xa_ptr, xb_ptr, row0, row1, rr, cols, cv, r2, D, R: tl.constexpr,
               BLOCK_M: tl.constexpr):
    """Exact decisions of rows row0 + rr .. + R of the tile: (srows, srv, hit [R, BM]), with
    the direct-difference d2 of the original kernels (_d2_tile: same loop, same rounding)."""
    srows = row0 + rr + tl.arange(0, R)
    srv = srows < row1
    d2e = _d2_tile(xa_ptr, xb_ptr, srows, srv, cols, cv, D, False, R, BLOCK_M)
    return srows, srv, (srv[:, None] & cv[None, :]) & (d2e <= r2)


@triton.jit
def _spread(w, rr, R: tl.constexpr, BLOCK_N: tl.constexpr):
    """[BLOCK_N] vector with w[i - rr] at rr <= i < rr + R, 0 elsewhere (no slicing in Triton:
    a [BLOCK_N, R] select-reduce)."""
    eq = tl.arange(0, BLOCK_N)[:, None] == (rr + tl.arange(0, R))[None, :]
    return tl.sum(tl.where(eq, w[None, :], 0), axis=1)


@triton.jit
def _pick(v, rr, R: tl.constexpr, BLOCK_N: tl.constexpr):
    """v[rr:rr + R] of a [BLOCK_N] vector."""
    eq = tl.arange(0, BLOCK_N)[:, None] == (rr + tl.arange(0, R))[None, :]
    return tl.sum(tl.where(eq, v[:, None], 0), axis=0)


@triton.jit
def _positions(hit, base, run, lim):
    """(idx, ok, h) of a tile's hits: output position base + run + (rank within the tile
    row), written where ok (a hit below lim); h = hit as int32 (its row sums: the hits)."""
    h = hit.to(tl.int32)
    idx = base[:, None] + (run[:, None] + (tl.cumsum(h, axis=1) - h))
    return idx, hit & (idx < lim[:, None]), h


@triton.jit
def _emit(dst_ptr, hit, cols, base, run, lim):
    """Write dst of the tile's hits at their positions (_positions); returns the hits per
    row."""
    idx, ok, h = _positions(hit, base, run, lim)
    tl.store(dst_ptr + idx, cols[None, :] + tl.zeros_like(idx), mask=ok)
    return tl.sum(h, axis=1)


@triton.jit
def _emit_edges(dst_ptr, src_ptr, dist_ptr, hit, rows, cols, d2e, base, run, lim):
    """_emit with src and dist too: dist = sqrt_rn(d2e) in the output dtype (as _radius_fill
    writes it)."""
    idx, ok, h = _positions(hit, base, run, lim)
    zero = tl.zeros_like(idx)
    tl.store(dst_ptr + idx, cols[None, :] + zero, mask=ok)
    tl.store(src_ptr + idx, rows[:, None] + zero, mask=ok)
    tl.store(dist_ptr + idx, tl.sqrt_rn(d2e).to(dist_ptr.dtype.element_ty), mask=ok)
    return tl.sum(h, axis=1)


@triton.jit
def _program_block(pid, S, tab_ptr, BLOCK_N: tl.constexpr, BLOCK_M: tl.constexpr):
    """Program (block p, column part s) of the screen passes: (p, s, row0, row1, c0, c1,
    rows, rv): the block's rows and the part's columns [c0, c1) of its pair's B range."""
    p = pid // S
    s = pid - p * S
    row0 = tl.load(tab_ptr + p * 4)
    row1 = tl.load(tab_ptr + p * 4 + 1)
    lo = tl.load(tab_ptr + p * 4 + 2)
    hi = tl.load(tab_ptr + p * 4 + 3)
    part = tl.cdiv(tl.cdiv(hi - lo, S), BLOCK_M) * BLOCK_M
    c0 = lo + s * part
    c1 = tl.minimum(c0 + part, hi)
    rows = row0 + tl.arange(0, BLOCK_N)
    return s, row0, row1, c0, c1, rows, rows < row1


@triton.jit
def _block_terms(r2_ptr, ta_ptr, ma_ptr, rows, rv, S, s):
    """(r2, ta, ma, slot) of the block's rows: ta = +inf, ma = 0 outside the block (what
    _screen_tile relies on); slot = the (row, part) index of cnt / incl."""
    ta = tl.load(ta_ptr + rows, mask=rv, other=float("inf"))
    ma = tl.load(ma_ptr + rows, mask=rv, other=0.0)
    return tl.load(r2_ptr), ta, ma, rows * S + s


@triton.jit
def _exact_count(xa_ptr, xb_ptr, row0, row1, cols, cv, r2, D, sel, EXACT_R: tl.constexpr,
                 BLOCK_N: tl.constexpr, BLOCK_M: tl.constexpr):
    """Hits per row of the block in one tile, decided by the exact branch, for the rows with
    sel (bool [BLOCK_N]); 0 for the others. A step of EXACT_R rows none of which is selected
    is skipped (its 240-step d loop is most of a near tile's cost)."""
    cnt = tl.zeros([BLOCK_N], tl.int32)
    sn = sel.to(tl.int32)
    for rr in range(0, BLOCK_N, EXACT_R):
        ssel = _pick(sn, rr, EXACT_R, BLOCK_N) > 0
        if _any(ssel):
            srows, srv, sh = _exact_sub(xa_ptr, xb_ptr, row0, row1, rr, cols, cv, r2, D,
                                        EXACT_R, BLOCK_M)
            sh = sh & ssel[:, None]
            cnt += _spread(tl.sum(sh.to(tl.int32), axis=1), rr, EXACT_R, BLOCK_N)
    return cnt


@triton.jit
def _count_tiles(xa_ptr, xb_ptr, tb_ptr, mb_ptr, rows, rv, ta, ma, row0, row1, m0, c0, c1, r2,
                 D, run, tmask, ALL: tl.constexpr, PREC: tl.constexpr, NATIVE: tl.constexpr,
                 EMU_TF32: tl.constexpr, BLOCK_N: tl.constexpr, BLOCK_M: tl.constexpr,
                 BLOCK_K: tl.constexpr, EXACT_R: tl.constexpr):
    """The count pass over the part's tiles from column m0 on, one tile at a time: adds each
    row's hits to run and sets tile j's bit min(j, 63) of tmask when it has any (j counted
    from c0); a row with a near element in the tile is counted there by the exact branch."""
    for m in range(m0, c1, BLOCK_M):
        cols = m + tl.arange(0, BLOCK_M)
        cv = cols < c1
        hit, cnt, rnear = _screen_tile(xa_ptr, xb_ptr, tb_ptr, mb_ptr, rows, rv, ta, ma,
                                       cols, cv, D, ALL, PREC, NATIVE, EMU_TF32,
                                       BLOCK_N, BLOCK_M, BLOCK_K)
        if _any(rnear):
            cnt = tl.where(rnear, _exact_count(xa_ptr, xb_ptr, row0, row1, cols, cv, r2, D,
                                               rnear, EXACT_R, BLOCK_N, BLOCK_M), cnt)
        run += cnt
        j = tl.minimum((m - c0) // BLOCK_M, 63)
        tmask = tmask | ((tl.sum(cnt, axis=0) > 0).to(tl.int64) << j)
    return run, tmask


@triton.jit
def _screen_pass(xa_ptr, xb_ptr, ta_ptr, ma_ptr, tb_ptr, mb_ptr, tab_ptr, r2_ptr,
                 cnt_ptr, tmask_ptr, incl_ptr, dst_ptr, src_ptr, dist_ptr, fcnt_ptr, D, S,
                 TOTAL, FILL: tl.constexpr, ALL: tl.constexpr, PREC: tl.constexpr,
                 NATIVE: tl.constexpr, EMU_TF32: tl.constexpr, BLOCK_N: tl.constexpr,
                 BLOCK_M: tl.constexpr, BLOCK_K: tl.constexpr, EXACT_R: tl.constexpr,
                 CHECK: tl.constexpr, FUSED_DIST: tl.constexpr):
    """Program (block p, column part s). Count pass (FILL=False): hits per (row, part) into
    cnt, and a bit mask of the part's tiles that have hits (bit min(j, 63) for tile j) into
    tmask. Fill pass: recomputes only those tiles (the same _screen_tile and _exact_sub, so
    the same decisions) and writes dst of each hit at its canonical position (CHECK: and its
    hit counts into fcnt). The exact branch works on EXACT_R rows at a time (registers).
    FUSED_DIST (tiles of at most 8,192 elements): the fill also writes src and dist, from the
    direct-difference d2 of the whole tile (``_d2_tile``, the exact branch's arithmetic), and
    decides the rows with a near element by that same d2 (elementwise the values the count
    pass's EXACT_R-row steps computed, so the same decisions); no ``_row_dist`` then."""
    pid = tl.program_id(0)
    s, row0, row1, c0, c1, rows, rv = _program_block(pid, S, tab_ptr, BLOCK_N, BLOCK_M)
    r2, ta, ma, slot = _block_terms(r2_ptr, ta_ptr, ma_ptr, rows, rv, S, s)
    run = tl.zeros([BLOCK_N], tl.int32)
    if FILL:
        tmask = tl.load(tmask_ptr + pid)
        incl = tl.load(incl_ptr + slot, mask=rv, other=0)
        base = incl - tl.load(cnt_ptr + slot, mask=rv, other=0)
        lim = tl.minimum(incl, TOTAL)
        for m in range(c0, c1, BLOCK_M):
            j = tl.minimum((m - c0) // BLOCK_M, 63)
            if ((tmask >> j) & 1) != 0:
                cols = m + tl.arange(0, BLOCK_M)
                cv = cols < c1
                hit, cnt, rnear = _screen_tile(xa_ptr, xb_ptr, tb_ptr, mb_ptr, rows, rv, ta,
                                               ma, cols, cv, D, ALL, PREC, NATIVE, EMU_TF32,
                                               BLOCK_N, BLOCK_M, BLOCK_K)
                if FUSED_DIST:
                    d2e = _d2_tile(xa_ptr, xb_ptr, rows, rv, cols, cv, D, False, BLOCK_N,
                                   BLOCK_M)
                    exact = (rv[:, None] & cv[None, :]) & (d2e <= r2)
                    hit = tl.where(rnear[:, None], exact, hit)
                    run += _emit_edges(dst_ptr, src_ptr, dist_ptr, hit, rows, cols, d2e, base,
                                       run, lim)
                elif _any(rnear):
                    # the rows without a near element from the screen, the others exactly
                    # (rows are independent: each writes only its own positions)
                    run += _emit(dst_ptr, hit & ~rnear[:, None], cols, base, run, lim)
                    rn = rnear.to(tl.int32)
                    for rr in range(0, BLOCK_N, EXACT_R):
                        ssel = _pick(rn, rr, EXACT_R, BLOCK_N) > 0
                        if _any(ssel):  # (as _exact_count: a step without such rows is skipped)
                            srows, srv, sh = _exact_sub(xa_ptr, xb_ptr, row0, row1, rr, cols,
                                                        cv, r2, D, EXACT_R, BLOCK_M)
                            sh = sh & ssel[:, None]
                            sslot = srows * S + s
                            sincl = tl.load(incl_ptr + sslot, mask=srv, other=0)
                            sbase = sincl - tl.load(cnt_ptr + sslot, mask=srv, other=0)
                            n = _emit(dst_ptr, sh, cols, sbase,
                                      _pick(run, rr, EXACT_R, BLOCK_N), tl.minimum(sincl, TOTAL))
                            run += _spread(n, rr, EXACT_R, BLOCK_N)
                else:
                    run += _emit(dst_ptr, hit, cols, base, run, lim)
        if CHECK:  # debugging: the hits the fill found per (row, part)
            tl.store(fcnt_ptr + slot, run, mask=rv)
    else:
        run, tmask = _count_tiles(xa_ptr, xb_ptr, tb_ptr, mb_ptr, rows, rv, ta, ma, row0,
                                  row1, c0, c0, c1, r2, D, run, (pid * 0).to(tl.int64), ALL,
                                  PREC, NATIVE, EMU_TF32, BLOCK_N, BLOCK_M, BLOCK_K, EXACT_R)
        tl.store(cnt_ptr + slot, run, mask=rv)
        tl.store(tmask_ptr + pid, tmask)


@triton.jit
def _screen_count_flat(xa_ptr, xb_ptr, ta_ptr, ma_ptr, tb_ptr, mb_ptr, tab_ptr, r2_ptr,
                       cnt_ptr, tmask_ptr, D, S, PREC: tl.constexpr, NATIVE: tl.constexpr,
                       EMU_TF32: tl.constexpr, BLOCK_N: tl.constexpr, BLOCK_M: tl.constexpr,
                       BLOCK_K: tl.constexpr, EXACT_R: tl.constexpr, OFF32: tl.constexpr):
    """The count pass of ``_screen_pass`` (FILL=False, ALL=False) with its first 63 tiles as
    one loop over (tile, K chunk), so that Triton's pipeliner, which pipelines innermost loops
    only, keeps the next tile's first chunks in flight while a tile is classified (in
    _screen_pass each tile's K loop, 8 chunks at D = 240, starts with an empty pipeline). The
    loop must hold no inner loop: a row with a near element in a tile only sets the tile's bit
    in its ``nmask_r`` there and adds nothing; after the loop those rows of those tiles are
    counted by the exact branch, and tiles from the 64th on by _screen_pass's own per-tile
    code (they share tmask bit 63). The tile masks are kept per row and OR-ed over the rows
    once at the end: nothing in the loop reduces across the warps. Same tiles, same products
    in the same order (tl.dot over the same K chunks), same decisions: counts and tmask equal
    _screen_pass's."""
    pid = tl.program_id(0)
    s, row0, row1, c0, c1, rows, rv = _program_block(pid, S, tab_ptr, BLOCK_N, BLOCK_M)
    r2, ta, ma, slot = _block_terms(r2_ptr, ta_ptr, ma_ptr, rows, rv, S, s)
    run = tl.zeros([BLOCK_N], tl.int32)
    # per row: the tiles where it has hits (tmask_r) and where it has a near element (nmask_r),
    # OR-ed over the rows once after the loop, not per tile
    tmask_r = tl.zeros([BLOCK_N], tl.int64)
    nmask_r = tl.zeros([BLOCK_N], tl.int64)
    ntiles = tl.where(row1 > row0, tl.maximum(tl.cdiv(c1 - c0, BLOCK_M), 0), 0)
    nflat = tl.minimum(ntiles, 63)
    KS = tl.cdiv(D, BLOCK_K)
    kk = tl.arange(0, BLOCK_K)
    jj = tl.arange(0, BLOCK_M)
    # The loop's loads are masked on K only: a row or column outside the block reads a real
    # one of the block (clamped index), whose ta / tb = +inf (loaded masked above and below)
    # makes e = +inf there (no hit, not near; NaN from non-finite data: near, so the exact
    # branch, with the real masks, decides). OFF32: element offsets fit int32 (host check).
    rows_c = tl.minimum(rows, tl.maximum(row1 - 1, 0))
    if OFF32:
        a_off = (rows_c * D).to(tl.int32)[:, None] + kk[None, :]
    else:
        a_off = (rows_c * D)[:, None] + kk[None, :]
    acc = tl.zeros([BLOCK_N, BLOCK_M], tl.float32)
    for it in range(0, nflat * KS):
        t = it // KS
        k = (it - t * KS) * BLOCK_K
        cols = c0 + t * BLOCK_M + jj
        cols_c = tl.minimum(cols, c1 - 1)
        if OFF32:
            b_off = (cols_c * D).to(tl.int32)[None, :] + kk[:, None]
        else:
            b_off = (cols_c * D)[None, :] + kk[:, None]
        km = kk < D - k
        a = tl.load(xa_ptr + (a_off + k), mask=km[None, :], other=0.0)
        b = tl.load(xb_ptr + (b_off + k), mask=km[:, None], other=0.0)
        acc = _dot_step(a, b, acc, PREC, NATIVE, EMU_TF32)
        if k + BLOCK_K >= D:  # the tile's last chunk: classify it (as _screen_tile does)
            hit, cnt, rnear = _classify(acc, tb_ptr, mb_ptr, ta, ma, cols, cols < c1)
            run += tl.where(rnear, 0, cnt)
            bit = (pid * 0 + 1).to(tl.int64) << t.to(tl.int64)
            tmask_r = tmask_r | tl.where(rnear | (cnt == 0), 0, bit)
            nmask_r = nmask_r | tl.where(rnear, bit, 0)
            acc = tl.zeros([BLOCK_N, BLOCK_M], tl.float32)
    nmask = tl.reduce(nmask_r, 0, _or)
    for t in range(0, 63):  # the rows with a near element, decided exactly
        if ((nmask >> t) & 1) != 0:
            cols = c0 + t * BLOCK_M + jj
            cv = cols < c1
            sel = ((nmask_r >> t) & 1) != 0
            cnt = _exact_count(xa_ptr, xb_ptr, row0, row1, cols, cv, r2, D, sel, EXACT_R,
                               BLOCK_N, BLOCK_M)
            run += cnt
            tmask_r = tmask_r | tl.where(cnt > 0, (pid * 0 + 1).to(tl.int64) << t, 0)
    tmask = tl.reduce(tmask_r, 0, _or)
    # tiles 63 .. (they share bit 63): the per-tile code of _screen_pass
    run, tmask = _count_tiles(xa_ptr, xb_ptr, tb_ptr, mb_ptr, rows, rv, ta, ma, row0, row1,
                              c0 + 63 * BLOCK_M, c0, c1, r2, D, run, tmask, False, PREC,
                              NATIVE, EMU_TF32, BLOCK_N, BLOCK_M, BLOCK_K, EXACT_R)
    tl.store(cnt_ptr + slot, run, mask=rv)
    tl.store(tmask_ptr + pid, tmask)


@triton.jit
def _row_dist(xa_ptr, xb_ptr, cnt_ptr, incl_ptr, dst_ptr, src_ptr, dist_ptr, NA, NB, D, S,
              TOTAL, ROWS: tl.constexpr, BLOCK_E: tl.constexpr, BLOCK_D: tl.constexpr):
    """Program per ROWS consecutive A rows, one after the other: row n's edges [start, end)
    (from the per-(row, part) offsets) get src = n and dist = sqrt_rn(fp32 sum_d (xa[n, d] -
    xb[dst, d])^2). Why several rows a program: neighbouring A rows (one cluster) share most
    of their B rows, which the next row then finds in L1; with a program per row, 1.05 M
    edges x 960 B went through L2 (205 us on the H100, 2026-12-24, about its L2 rate)."""
    for i in range(ROWS):
        _row_dist_one(xa_ptr, xb_ptr, cnt_ptr, incl_ptr, dst_ptr, src_ptr, dist_ptr,
                      tl.program_id(0).to(tl.int64) * ROWS + i, NA, NB, D, S, TOTAL,
                      BLOCK_E, BLOCK_D)


@triton.jit
def _row_dist_one(xa_ptr, xb_ptr, cnt_ptr, incl_ptr, dst_ptr, src_ptr, dist_ptr, n, NA, NB, D,
                  S, TOTAL, BLOCK_E: tl.constexpr, BLOCK_D: tl.constexpr):
    """_row_dist for row n (nothing for n >= NA)."""
    ok = n < NA
    start = tl.load(incl_ptr + n * S, mask=ok, other=0) - tl.load(cnt_ptr + n * S, mask=ok,
                                                                   other=0)
    end = tl.minimum(tl.load(incl_ptr + n * S + S - 1, mask=ok, other=0), TOTAL)
    start = tl.maximum(tl.minimum(start, end), 0)
    for e0 in range(start, end, BLOCK_E):
        e = e0 + tl.arange(0, BLOCK_E)
        em = e < end
        t = tl.load(dst_ptr + e, mask=em, other=0)
        tm = em & (t >= 0) & (t < NB)
        acc = tl.zeros([BLOCK_E, BLOCK_D], tl.float32)
        for d0 in range(0, D, BLOCK_D):
            dc = d0 + tl.arange(0, BLOCK_D)
            dm = dc < D
            a = tl.load(xa_ptr + n * D + dc, mask=dm, other=0.0).to(tl.float32)
            b = tl.load(xb_ptr + t[:, None] * D + dc[None, :], mask=tm[:, None] & dm[None, :],
                        other=0.0).to(tl.float32)
            diff = a[None, :] - b
            acc += diff * diff
        dist = tl.sqrt_rn(tl.sum(acc, axis=1))
        tl.store(dist_ptr + e, dist.to(dist_ptr.dtype.element_ty), mask=em)
        tl.store(src_ptr + e, n + tl.zeros([BLOCK_E], tl.int64), mask=em)


@triton.jit
def _clamped_pairs(pa_ptr, pb_ptr, b, bm, NA, NB, BN: tl.constexpr):
    """(a0, a1, q0, q1, nblk) of pairs b: their A rows [a0, a1) and B rows [q0, q1), clamped
    into [0, NA] / [0, NB] and non-decreasing within a pair, and their block count."""
    a0 = tl.minimum(tl.maximum(tl.load(pa_ptr + b, mask=bm, other=0).to(tl.int64), 0), NA)
    a1 = tl.minimum(tl.maximum(tl.load(pa_ptr + b + 1, mask=bm, other=0).to(tl.int64), a0), NA)
    q0 = tl.minimum(tl.maximum(tl.load(pb_ptr + b, mask=bm, other=0).to(tl.int64), 0), NB)
    q1 = tl.minimum(tl.maximum(tl.load(pb_ptr + b + 1, mask=bm, other=0).to(tl.int64), q0), NB)
    nblk = tl.where(bm & (q1 > q0), (a1 - a0 + BN - 1) // BN, 0)
    return a0, a1, q0, q1, nblk


@triton.jit
def _block_table_kernel(pa_ptr, pb_ptr, tab_ptr, B, NA, NB, G, BN: tl.constexpr,
                        CHUNK: tl.constexpr, LOG: tl.constexpr):
    """The block table on the device, one program: tab[g] = [row0, row1, lo, hi] for the G
    rows of tab, then the pairs' inclusive block-count sums at tab + 4 G (scratch). Block g
    belongs to the first pair b with cum[b] > g (a binary search of LOG >= bit_length(B)
    steps); past the last real block the rows are all 0 (no rows, no columns). The offsets
    are read as they are, unchecked (the host checks them at the op's one host read, before
    any output exists), so every value is clamped into xa's / xb's rows first: whatever the
    offsets hold, every block lies inside xa and its columns inside xb, and at most G blocks
    are written."""
    cum_ptr = tab_ptr + 4 * G
    carry = tl.zeros([1], tl.int64)
    for b0 in range(0, B, CHUNK):
        b = b0 + tl.arange(0, CHUNK)
        bm = b < B
        a0, a1, q0, q1, nblk = _clamped_pairs(pa_ptr, pb_ptr, b, bm, NA, NB, BN)
        tl.store(cum_ptr + b, tl.cumsum(nblk, 0) + tl.sum(carry, 0), mask=bm)
        carry += tl.sum(nblk, 0)
    tl.debug_barrier()  # the sums are read back below by other threads of this program
    for g0 in range(0, G, CHUNK):
        g = g0 + tl.arange(0, CHUNK)
        gm = g < G
        lo = tl.zeros([CHUNK], tl.int64)
        hi = lo + B
        for _ in tl.static_range(LOG):
            act = lo < hi
            mid = (lo + hi) // 2
            le = tl.load(cum_ptr + mid, mask=act, other=0) <= g
            lo = tl.where(act & le, mid + 1, lo)
            hi = tl.where(act & ~le, mid, hi)
        real = gm & (lo < B)
        a0, a1, q0, q1, nblk = _clamped_pairs(pa_ptr, pb_ptr, lo, real, NA, NB, BN)
        first = tl.load(cum_ptr + lo, mask=real, other=0) - nblk
        row0 = tl.where(real, a0 + (g - first) * BN, 0)
        tl.store(tab_ptr + g * 4, row0, mask=gm)
        tl.store(tab_ptr + g * 4 + 1, tl.where(real, a1, 0), mask=gm)
        tl.store(tab_ptr + g * 4 + 2, tl.where(real, q0, 0), mask=gm)
        tl.store(tab_ptr + g * 4 + 3, tl.where(real, q1, 0), mask=gm)


def _read_offsets(ptr_a: Tensor, ptr_b: Tensor, *extra: Tensor):
    """ptr_a / ptr_b (and the 1-D int64 tensors ``extra``) on the host in one read (one cat,
    one copy): int64 numpy arrays (pa, pb, the values of extra in order)."""
    n = ptr_a.numel()
    h = torch.cat([ptr_a.to(torch.int64), ptr_b.to(torch.int64), *extra]).cpu().numpy()
    return h[:n], h[n:2 * n], h[2 * n:]


def _check_offsets(pa, pb, NA: int, NB: int) -> None:
    """The public wrapper's value checks of the host offsets (first 0, non-decreasing, last =
    the row count), whatever the caller trusts. numpy, not torch: each torch op on a small
    CPU tensor costs ~3-10 us of dispatch."""
    n = pa.shape[0]
    for p, rows, name, rows_name in ((pa, NA, "ptr_a", "xa"), (pb, NB, "ptr_b", "xb")):
        if p[0] != 0 or p[-1] != rows or (n > 1 and bool((p[1:] < p[:-1]).any())):
            V.ptr_values(torch.from_numpy(p), rows, name, rows_name)  # raises, with the message


def _host_offsets(ptr_a: Tensor, ptr_b: Tensor, NA: int, NB: int):
    """ptr_a / ptr_b on the host as int64 numpy arrays (one read for both, as the CUDA op
    reads them), checked (``_check_offsets``)."""
    pa, pb, _ = _read_offsets(ptr_a, ptr_b)
    _check_offsets(pa, pb, NA, NB)
    return pa, pb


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


_U = 2.0 ** -23
_F32_MAX = 3.0e38


def _gamma(n: int) -> float:
    x = n * _U
    return x / (1.0 - x) if x < 0.5 else _F32_MAX


def _margin_consts(D: int, dtype: torch.dtype, prec: str, r2: float, scale: float):
    """(K0, C): the kernel's margin is K0 + C (na + nb), the bound B of the docstring with
    2 |a||b| <= na + nb, times margin_scale and the fudge factor f (r2: the fp32 value the
    kernel compares to, finite)."""
    g1 = _gamma(D + 1)
    if dtype in (torch.float16, torch.bfloat16) or prec == "ieee":
        eps_dot = g1
    elif prec == "tf32x3":
        eps_dot = 2.0 ** -18 + _gamma(3 * D + 1) * (1.0 + 2.0 ** -9)
    else:  # "tf32"
        ut = 2.0 ** -10
        eps_dot = 2.0 * ut + ut * ut + g1 * (1.0 + ut) ** 2
    sq = math.sqrt(max(D, 1))
    c0 = (6 * D + 16) * 2.0 ** -126 + 2.0 ** -124 * sq
    c2 = g1 + 4.0 * _U + 2.0 * _gamma(D + 2) + 2.0 ** -124 * sq
    c3 = 3.0 * _U
    f = float(scale) * (1.0 + 2.0 * g1 + 16.0 * _U)
    return min(f * (c0 + c3 * r2), _F32_MAX), min(f * (eps_dot + c2), _F32_MAX)


def _to_f32(x: float) -> float:
    """x rounded to fp32 on the host (as torch.full(..., dtype=float32) stores it)."""
    try:
        return struct.unpack("f", struct.pack("f", x))[0]
    except OverflowError:
        return math.inf


def _use_screen(dtype: torch.dtype, k: int) -> bool:
    return bool(CONFIG["screen"]) and k < 0 and dtype != torch.float64


def _row_terms_of(x: Tensor, sub: float, k: float, c: float, flag: Tensor):
    """(t, m) of x's rows (``_row_terms``); flag (a zeroed int64 element) set to 1 when x
    holds a non-finite value."""
    N, D = x.shape
    t = torch.empty(N, dtype=torch.float32, device=x.device)
    m = torch.empty(N, dtype=torch.float32, device=x.device)
    BR = CONFIG["norm_block_r"]
    BD = block_c(D, cap=128)
    launcher(_row_terms)[(cdiv(N, BR),)](x, t, m, flag, N, D, sub, k, c,
                                          BLOCK_R=BR, BLOCK_D=BD)
    return t, m


def _forward_screen(xa, xb, ptr_a, ptr_b, r, max_edges):
    dev = xa.device
    NA, D = xa.shape
    NB = xb.shape[0]
    B = ptr_a.numel() - 1
    cfg = CONFIG
    launch = NA > 0 and NB > 0 and B > 0
    if not launch:
        _host_offsets(ptr_a, ptr_b, NA, NB)  # their value checks
        flags = [(~torch.isfinite(xa)).any().to(torch.int64),
                 (~torch.isfinite(xb)).any().to(torch.int64),
                 torch.zeros((), dtype=torch.int64, device=dev)]
    else:
        BN, BM, BK = cfg["block_n"], cfg["block_m"], cfg["block_k"]
        # Triton 3.6's interpreter computes a bf16 tl.dot wrongly: there bf16 goes through
        # the fp32 path (bf16 values are exact in TF32, so the margin is the same)
        native = xa.dtype == torch.float16 or (xa.dtype == torch.bfloat16 and not interpreting())
        prec = cfg["input_precision"]
        r2h = _to_f32(r * r)  # the fp32 r^2 of the comparisons, on the host
        every = math.isinf(r2h)
        K0, C = (0.0, 0.0) if every else _margin_consts(D, xa.dtype, prec, r2h, cfg["margin_scale"])
        bad = torch.zeros(2, dtype=torch.int64, device=dev)  # non-finite xa, xb
        ta, ma = _row_terms_of(xa, 0.0 if every else r2h, K0, C, bad)
        tb, mb = _row_terms_of(xb, 0.0, 0.0, C, bad[1:])
        r2 = torch.full((1,), r2h, dtype=torch.float32, device=dev)  # r*r > FLT_MAX: inf
        S = max(1, min(int(cfg["max_parts"]), cdiv(cdiv(NB, B), int(cfg["chunk_m"]))))
        counts = torch.zeros(NA * S, dtype=torch.int32, device=dev)
        # The block table on the device, from the offsets as they are (clamped into the rows
        # there), so that nothing before the count pass waits for the host: the offsets are
        # read and checked with the edge total, at the op's one host read. (Built on the host
        # from a first read until 2026-12-24: the GPU idled from that read to the count pass.)
        G = cdiv(NA, BN) + B  # a bound on the blocks: at most cdiv(na, BN) + 1 per pair
        tab = torch.empty(4 * G + B, dtype=torch.int64, device=dev)  # + the pairs' sums
        # (contiguous: the kernel indexes the raw pointers; a strided view is copied)
        launcher(_block_table_kernel)[(1,)](ptr_a.contiguous(), ptr_b.contiguous(), tab, B, NA,
                                            NB, G, BN=BN, CHUNK=1024,
                                            LOG=max(1, B.bit_length()))
        tmask = torch.empty(G * S, dtype=torch.int64, device=dev)
        check = bool(cfg["check_fill"])
        fused = bool(cfg["fuse_dist"]) and BN * BM <= 8192
        kw = dict(ALL=every, PREC=prec, NATIVE=native, EMU_TF32=bool(cfg["emulate_tf32"]),
                  BLOCK_N=BN, BLOCK_M=BM, BLOCK_K=BK, EXACT_R=min(cfg["exact_rows"], BN),
                  CHECK=check, FUSED_DIST=fused, num_warps=cfg["num_warps"],
                  num_stages=cfg["num_stages"])
        grid = (G * S,)
        if cfg["flat_count"] and not every:
            launcher(_screen_count_flat)[grid](
                xa, xb, ta, ma, tb, mb, tab, r2, counts, tmask, D, S, PREC=prec,
                NATIVE=native, EMU_TF32=bool(cfg["emulate_tf32"]), BLOCK_N=BN, BLOCK_M=BM,
                BLOCK_K=BK, EXACT_R=min(cfg["exact_rows"], BN),
                OFF32=max(NA, NB) * D < 2**31 - BK, num_warps=cfg["num_warps"],
                num_stages=cfg["num_stages"])
        else:
            launcher(_screen_pass)[grid](
                xa, xb, ta, ma, tb, mb, tab, r2, counts, tmask, tmask, tmask, tmask, ta,
                tmask, D, S, 0, FILL=False, **kw)
        incl = torch.cumsum(counts, 0, dtype=torch.int64)
        flags = [bad, incl[-1:]]
    total, src, dst, dist = _sync_and_allocate(flags, max_edges, xa.dtype, dev,
                                               (ptr_a, ptr_b, NA, NB) if launch else None)
    if total > 0:
        fcnt = torch.zeros_like(counts) if check else counts
        launcher(_screen_pass)[grid](
            xa, xb, ta, ma, tb, mb, tab, r2, counts, tmask, incl, dst, src, dist, fcnt, D, S,
            total, FILL=True, **kw)
        if check and not torch.equal(fcnt, counts):  # a second host read, debugging only
            raise RuntimeError("radius_edges: the fill pass found other hits than the count "
                               "pass (the screen's error bound does not hold?)")
        if not fused:
            rows = int(cfg["dist_rows"])
            launcher(_row_dist)[(cdiv(NA, rows),)](
                xa, xb, counts, incl, dst, src, dist, NA, NB, D, S, total, ROWS=rows,
                BLOCK_E=cfg["dist_block_e"], BLOCK_D=block_c(D, cap=cfg["dist_block_d"]))
    return src, dst, dist


def _sync_and_allocate(flags, max_edges, dtype, dev, offsets=None):
    """The op's host read that sizes the output: ``flags`` = [xa non-finite, xb non-finite,
    edge count] (device int64 scalars; with ``offsets``, int64 vectors holding those three in
    order), and with ``offsets`` = (ptr_a, ptr_b, NA, NB) the offsets in the same read,
    checked first (the screened path, whose kernels took them unchecked); raises the input
    errors and the max_edges error before allocating, then allocates (src, dst, dist)."""
    if offsets is None:
        bad_a, bad_b, total = torch.stack(flags).tolist()
    else:
        ptr_a, ptr_b, NA, NB = offsets
        pa, pb, h = _read_offsets(ptr_a, ptr_b, *flags)
        _check_offsets(pa, pb, NA, NB)
        bad_a, bad_b, total = (int(v) for v in h)
    if bad_a:
        raise ValueError("radius_edges: xa contains non-finite values (NaN or inf)")
    if bad_b:
        raise ValueError("radius_edges: xb contains non-finite values (NaN or inf)")
    if max_edges is not None and max_edges >= 0 and total > max_edges:
        raise ValueError(
            f"radius_edges would select {total} edges, more than max_edges={int(max_edges)}")
    src = torch.empty(total, dtype=torch.int64, device=dev)
    dst = torch.empty(total, dtype=torch.int64, device=dev)
    dist = torch.empty(total, dtype=dtype, device=dev)
    return total, src, dst, dist


def _forward_exact(xa, xb, ptr_a, ptr_b, r, k, max_edges):
    dev = xa.device
    NA, D = xa.shape
    NB = xb.shape[0]
    B = ptr_a.numel() - 1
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
        launcher(_radius_count)[grid](
            xa, xb, lo, hi, r2, counts, thr, need, NA, D, max(k, 0),
            HAS_K=k > 0, IS_F64=f64, BLOCK_N=BN, BLOCK_M=BM)
        row_ptr = torch.cat([counts.new_zeros(1), torch.cumsum(counts, 0)])
        flags.append(row_ptr[-1])
    else:
        flags.append(torch.zeros((), dtype=torch.int64, device=dev))
    total, src, dst, dist = _sync_and_allocate(flags, max_edges, xa.dtype, dev)
    if total > 0:
        launcher(_radius_fill)[grid](
            xa, xb, lo, hi, r2, row_ptr, thr, need, src, dst, dist, NA, D, total,
            HAS_K=k > 0, IS_F64=f64, BLOCK_N=BN, BLOCK_M=BM)
    return src, dst, dist


@triton_op_with_body("eswn_ops::triton_radius_edges")
def _radius_op(xa: Tensor, xb: Tensor, ptr_a: Tensor, ptr_b: Tensor, r: float,
               max_neighbors: int = -1, max_edges: int = -1) -> Tuple[Tensor, Tensor, Tensor]:
    r = _check_inputs(xa, xb, ptr_a, ptr_b, r)
    k = int(max_neighbors) if max_neighbors is not None and max_neighbors >= 0 else -1
    xa = xa.contiguous()
    xb = xb.contiguous()
    if _use_screen(xa.dtype, k):  # reads and checks the offsets after its first launches
        return _forward_screen(xa, xb, ptr_a, ptr_b, r, max_edges)
    _host_offsets(ptr_a, ptr_b, xa.shape[0], xb.shape[0])  # their value checks
    return _forward_exact(xa, xb, ptr_a, ptr_b, r, k, max_edges)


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
        launcher(_dist_grad)[(NA, triton.cdiv(D, BD))](
            g, xa_c, xb_c, dst, dist, row_ptr, row_ptr, grad_xa, NB, E, D,
            HAS_ORDER=False, IS_F64=f64, BLOCK_E=BE, BLOCK_D=BD)
    if not known_zero(NB):
        sdst, order = torch.sort(dst, stable=True)
        col_ptr = torch.searchsorted(sdst, torch.arange(NB + 1, device=dev, dtype=sdst.dtype))
        launcher(_dist_grad)[(NB, triton.cdiv(D, BD))](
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
# in plain eager mode the op's body runs directly, with its autograd formula (as the segment
# ops do, eswn_ops/triton/_eager.py): the custom-op dispatch costs tens of us a call, and on the
# card that host time left the GPU idle (benchmarks/NOTES.md, "Triton radius_edges host path")
_RadiusEager = eager_function(_radius_op, _setup, _backward)


def radius_edges(xa: Tensor, xb: Tensor, ptr_a: Tensor, ptr_b: Tensor, r: float,
                 max_neighbors: int = -1, max_edges: int = -1) -> Tuple[Tensor, Tensor, Tensor]:
    """(src, dst, dist) of all same-pair (n, m) with ||xa[n] - xb[m]|| <= r, sorted by
    (src, dst). None is accepted for max_neighbors / max_edges (= -1, no limit)."""
    k = -1 if max_neighbors is None else int(max_neighbors)
    me = -1 if max_edges is None else int(max_edges)
    if eager_ok(xa, xb, ptr_a, ptr_b):
        return _RadiusEager.call(xa, xb, ptr_a, ptr_b, float(r), k, me)
    return torch.ops.eswn_ops.triton_radius_edges(xa, xb, ptr_a, ptr_b, float(r), k, me)


def radius_edges_backward(grad_dist: Tensor, xa: Tensor, xb: Tensor, src: Tensor, dst: Tensor,
                          dist: Tensor) -> Tuple[Tensor, Tensor]:
    return torch.ops.eswn_ops.triton_radius_edges_backward(grad_dist, xa, xb, src, dst, dist)
