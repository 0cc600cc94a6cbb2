"""Triton kernels of the fused feature-weaving layer (see eswn_ops/triton/weave.py).

Notation (one stream; stream A: own nodes = A-nodes grouped by row_ptr, "other" node of an
edge = dst; stream B: own = B-nodes grouped by col_ptr/col_perm, other = src):

    z[e] = [ own-node part (CN) | edge part x1 (CE) | other part (CO) ]   (CIN = CN+CE+CO)
    MODE 0 (first layer): own = f_own[node] (CN = D), x1 = dist (CE = 1), other = f_oth[oth]
    MODE 1 (cross mean):  CN = 0, x1 = g_own_prev (CE = C), other = mean node table[oth]
    MODE 2 (transpose):   CN = 0, x1 = g_own_prev, other = g_oth_prev[e] (edge level)

Node-level terms are computed once per node: the other part's projections P1 = W1o f,
P2 = W2o f (node kernel, gathered per edge), the own part's projections and W2h h (inside the
segment program of that node). Per edge only the x1 (and, for transpose, x2) matvecs remain.

Every program owns NPP consecutive nodes of one stream (programs [0, PA) stream A, the rest
stream B) and walks them in order, G nodes at a time in the segment kernels: one step loads
rows t .. t + BR - 1 of each of the G segments as one (G * BR)-row tile (segment order inside
each node), so a program has G node walks in flight instead of one. The segment kernels are
latency bound (a node's walk is a chain of dependent loads: ptr, perm, the other node's
index, its projections; benchmarks/NOTES.md), so G multiplies the loads in flight per
program, at the price of registers (ptxas: NOTES.md); G = 1 is the node-by-node walk. All
reductions across programs go through per-program partial buffers reduced in a fixed order
by a second kernel: no atomics, results bit-identical run to run.
"""
from __future__ import annotations

import os

import triton
import triton.language as tl

from eswn_ops.triton._utils import argmax_take, argmax_tile, seg_bounds, seg_rows


def _dot_precision() -> str:
    v = os.environ.get("ESWN_FUSED_DOT", "tf32x3")
    if v not in ("tf32x3", "ieee"):
        raise ValueError(f'ESWN_FUSED_DOT must be "tf32x3" or "ieee", got {v!r}')
    return v


# The fp32 products of the segment kernels (rows x 16-32 channels times 16-32 x 16-32
# weights, ten per row in seg_b2): "tf32x3" runs them on the tensor cores as three TF32
# products (hi*hi + hi*lo + lo*hi, each operand split into a TF32 head and tail), accurate to
# ~1e-6 relative, i.e. fp32 accuracy; "ieee" is Triton's FMA lowering. Measured on the H100
# (2026-12-21, benchmarks/NOTES.md): tf32x3 takes seg_b2 from 335 to 287 us per layer and
# seg_fwd from 122 to 108 us, seg_b1 unchanged. Read once at import (ESWN_FUSED_DOT); both
# are deterministic.
DOT_PRECISION = tl.constexpr(_dot_precision())


@triton.jit
def _mm(a, b, IS_F64: tl.constexpr):
    """a (M, K) @ b (K, N): tl.dot at DOT_PRECISION for fp32; for fp64 tl.dot as well, which
    Triton lowers to the fp64 tensor-core MMA on sm_90 (IEEE fp64 products and sums). The
    earlier broadcast multiply-sum held an (M, K, N) product in registers: seg_b2 in fp64
    spilled 60-65 KB a thread and compiled in ~40 s a mode (ptxas, benchmarks/NOTES.md),
    which kept the fp64 torch.compile test of the fused layer from finishing in a suite call."""
    if IS_F64:
        r = tl.dot(a, b, input_precision="ieee")
    else:
        r = tl.dot(a, b, input_precision=DOT_PRECISION)
    return r


@triton.jit
def _sqrt(x, IS_F64: tl.constexpr):
    """Correctly rounded sqrt (fp64 sqrt is always IEEE; fp32 needs sqrt_rn)."""
    if IS_F64:
        r = tl.sqrt(x)
    else:
        r = tl.sqrt_rn(x)
    return r


@triton.jit
def _node_range(pl, i, NPP, S, ptr_p, E):
    """Node index (clamped), validity and [start, end) of the i-th node of program pl."""
    node = pl * NPP + i
    valid = node < S
    nd = tl.minimum(node, S - 1).to(tl.int64)
    start, end = seg_bounds(ptr_p, nd, E)
    end = tl.where(valid, end, start)
    return nd, valid, start, end


@triton.jit
def _group_range(pl, i, NPP, S, ptr_p, E, G: tl.constexpr):
    """Nodes pl * NPP + i + g (g < G) of program pl, (G,): index (clamped), validity and
    [start, end), clamped to [0, E] (a bad ptr never reads out of bounds)."""
    node = pl * NPP + i + tl.arange(0, G)
    valid = node < S
    nd = tl.minimum(node, S - 1).to(tl.int64)
    start, end = seg_bounds(ptr_p, nd, E)
    end = tl.where(valid, end, start)
    return nd, valid, start, end


@triton.jit
def _group_rows(perm_p, start, end, t, E, HAS_PERM: tl.constexpr, G: tl.constexpr,
                BR: tl.constexpr):
    """Positions start[g] + t + r (r < BR) of the group's segments, their rows and mask, each
    (G * BR,) in node order (rows outside [0, E) masked, as seg_rows)."""
    pos = tl.reshape(start[:, None] + t + tl.arange(0, BR)[None, :], (G * BR,))
    end_r = tl.reshape(tl.broadcast_to(end[:, None], (G, BR)), (G * BR,))
    row, pm = seg_rows(perm_p, pos, end_r, E, HAS_PERM)
    return pos, row, pm


@triton.jit
def _rows_of(t, G: tl.constexpr, BR: tl.constexpr, BV: tl.constexpr):
    """(G, BV) per-node values repeated for each of the node's BR rows: (G * BR, BV); for
    G = 1 the (1, BV) row itself, which broadcasts (no BR-row copy held in registers)."""
    if G == 1:
        r = t
    else:
        r = tl.reshape(tl.broadcast_to(t[:, None, :], (G, BR, BV)), (G * BR, BV))
    return r


@triton.jit
def _per_node(t, G: tl.constexpr, BR: tl.constexpr, BV: tl.constexpr):
    """Sum of a (G * BR, BV) tile over each node's rows: (G, BV)."""
    if G == 1:
        r = tl.sum(t, axis=0)[None, :]
    else:
        r = tl.sum(tl.reshape(t, (G, BR, BV)), axis=1)
    return r


# Per-node matvecs in registers: (G, C, C) products, fewer registers than a tl.dot over the
# tile's rows (ptxas, benchmarks/NOTES.md), whose operands each thread holds replicated.
@triton.jit
def _matvec(w, f):
    """Per node g: w (R, K) @ f[g] (K,) -> (G, R)."""
    return tl.sum(w[None, :, :] * f[:, None, :], axis=2)


@triton.jit
def _vecmat(w, f):
    """Per node g: f[g] (R,) @ w (R, K) -> (G, K)."""
    return tl.sum(w[None, :, :] * f[:, :, None], axis=1)


@triton.jit
def _outer_sum(a, b):
    """sum over nodes g of a[g] (R,) outer b[g] (K,) -> (R, K)."""
    return tl.sum(a[:, :, None] * b[:, None, :], axis=0)


# ------------------------------------------------------------------------------------------
# forward 1: node kernel (node features for MODE 1 = segment means; projections P1, P2 of the
# "other" part of z for every node, used by the opposite stream)
# ------------------------------------------------------------------------------------------
@triton.jit
def _node_fwd_body(pl, S, E, x_p, ptr_p, perm_p, F_p, P1_p, P2_p, w1_p, w2_p,
                   NPP, CO, CIN, CMID, COUT, OFF_O,
                   HAS_PERM: tl.constexpr, MODE: tl.constexpr, IS_F64: tl.constexpr,
                   BR: tl.constexpr, BO: tl.constexpr, BM: tl.constexpr, BC: tl.constexpr):
    ACC = tl.float64 if IS_F64 else tl.float32
    W2S = CIN + CMID
    ko = tl.arange(0, BO)
    kom = ko < CO
    cmv = tl.arange(0, BM)
    cmm = cmv < CMID
    cc = tl.arange(0, BC)
    ccm = cc < COUT
    w1o = tl.load(w1_p + cmv[:, None] * CIN + OFF_O + ko[None, :],
                  mask=cmm[:, None] & kom[None, :], other=0.0).to(ACC)
    w2o = tl.load(w2_p + cc[:, None] * W2S + OFF_O + ko[None, :],
                  mask=ccm[:, None] & kom[None, :], other=0.0).to(ACC)
    for i in range(0, NPP):
        nd, valid, start, end = _node_range(pl, i, NPP, S, ptr_p, E)
        if MODE == 1:
            acc = tl.zeros([BR, BO], ACC)
            for p in range(start, end, BR):
                pos = p + tl.arange(0, BR)
                row, pm = seg_rows(perm_p, pos, end, E, HAS_PERM)
                acc += tl.load(x_p + row[:, None] * CO + ko[None, :],
                               mask=pm[:, None] & kom[None, :], other=0.0).to(ACC)
            f = tl.sum(acc, axis=0) / tl.maximum(end - start, 1).to(ACC)
            tl.store(F_p + nd * CO + ko, f.to(F_p.dtype.element_ty), mask=kom & valid)
        else:
            f = tl.load(F_p + nd * CO + ko, mask=kom, other=0.0).to(ACC)
        p1 = tl.sum(w1o * f[None, :], axis=1)
        p2 = tl.sum(w2o * f[None, :], axis=1)
        tl.store(P1_p + nd * CMID + cmv, p1, mask=cmm & valid)
        tl.store(P2_p + nd * COUT + cc, p2, mask=ccm & valid)


@triton.jit
def node_fwd_kernel(xa_p, xb_p, ptr_a, ptr_b, perm_b, FA_p, FB_p, P1A_p, P2A_p, P1B_p, P2B_p,
                    w1_p, w2_p, E, NA, NB, QA, NPP, CO, CIN, CMID, COUT, OFF_O,
                    MODE: tl.constexpr, IS_F64: tl.constexpr, BR: tl.constexpr,
                    BO: tl.constexpr, BM: tl.constexpr, BC: tl.constexpr):
    pid = tl.program_id(0)
    if pid < QA:
        _node_fwd_body(pid, NA, E, xa_p, ptr_a, ptr_a, FA_p, P1A_p, P2A_p, w1_p, w2_p,
                       NPP, CO, CIN, CMID, COUT, OFF_O, False, MODE, IS_F64, BR, BO, BM, BC)
    else:
        _node_fwd_body(pid - QA, NB, E, xb_p, ptr_b, perm_b, FB_p, P1B_p, P2B_p, w1_p, w2_p,
                       NPP, CO, CIN, CMID, COUT, OFF_O, True, MODE, IS_F64, BR, BO, BM, BC)


# ------------------------------------------------------------------------------------------
# shared pieces of the segment kernels
# ------------------------------------------------------------------------------------------
@triton.jit
def _channels(CE, CO, CMID, COUT, BE: tl.constexpr, BO: tl.constexpr, BM: tl.constexpr,
              BC: tl.constexpr):
    """Channel ranges and masks of the segment kernels: the edge part x1 (CE), the other part
    (CO), phi1's outputs (CMID) and phi2's (COUT), padded to the blocks BE, BO, BM, BC."""
    ke = tl.arange(0, BE)
    ko = tl.arange(0, BO)
    cmv = tl.arange(0, BM)
    cc = tl.arange(0, BC)
    return ke, ke < CE, ko, ko < CO, cmv, cmv < CMID, cc, cc < COUT


@triton.jit
def _load_t(w_p, rows, rmask, ks, kmask, stride, off, ACC: tl.constexpr):
    """(K, R) tile: T[k, r] = W[rows[r], off + ks[k]]."""
    return tl.load(w_p + rows[None, :] * stride + off + ks[:, None],
                   mask=kmask[:, None] & rmask[None, :], other=0.0).to(ACC)


@triton.jit
def _load_m(w_p, rows, rmask, ks, kmask, stride, off, ACC: tl.constexpr):
    """(R, K) tile: M[r, k] = W[rows[r], off + ks[k]]."""
    return tl.load(w_p + rows[:, None] * stride + off + ks[None, :],
                   mask=rmask[:, None] & kmask[None, :], other=0.0).to(ACC)


@triton.jit
def _load_rows(x_p, oth_p, F_oth_p, row, pm, ke, kem, ko, kom, CE, CO,
               MODE: tl.constexpr, ACC: tl.constexpr):
    """x1 tile (BR, BE) and u tile (BR, BO): u = F_oth[oth[row]] (MODE 0/1) or x2[row]."""
    x = tl.load(x_p + row[:, None] * CE + ke[None, :], mask=pm[:, None] & kem[None, :],
                other=0.0).to(ACC)
    if MODE == 2:
        u = tl.load(F_oth_p + row[:, None] * CO + ko[None, :],
                    mask=pm[:, None] & kom[None, :], other=0.0).to(ACC)
    else:
        o = tl.load(oth_p + row, mask=pm, other=0).to(tl.int64)
        u = tl.load(F_oth_p + o[:, None] * CO + ko[None, :],
                    mask=pm[:, None] & kom[None, :], other=0.0).to(ACC)
    return x, u


@triton.jit
def _edge_proj(x1_p, x2_p, oth_p, P_p, row, pm, ke, kem, ko, kom, cv, cvm, CE, CO, NP, weT, woT,
               c, IS_F64: tl.constexpr, MODE: tl.constexpr, ACC: tl.constexpr):
    """(R, BV) tile of one linear layer over z: x1[row] @ weT + c (c: each row's node terms,
    (R, BV)), plus x2[row] @ woT (MODE 2, the other part is edge level) or the other node's
    projection P[oth[row], cv] (MODE 0/1, NP columns). Rows and columns outside pm / cvm
    read 0."""
    x = tl.load(x1_p + row[:, None] * CE + ke[None, :], mask=pm[:, None] & kem[None, :],
                other=0.0).to(ACC)
    y = _mm(x, weT, IS_F64) + c
    if MODE == 2:
        x2 = tl.load(x2_p + row[:, None] * CO + ko[None, :], mask=pm[:, None] & kom[None, :],
                     other=0.0).to(ACC)
        y += _mm(x2, woT, IS_F64)
    else:
        o = tl.load(oth_p + row, mask=pm, other=0).to(tl.int64)
        y += tl.load(P_p + o[:, None] * NP + cv[None, :], mask=pm[:, None] & cvm[None, :],
                     other=0.0).to(ACC)
    return y


# ------------------------------------------------------------------------------------------
# forward 2: segment kernel (h = segment max of phi1(z), arg; v = phi2; BN partial stats)
# ------------------------------------------------------------------------------------------
@triton.jit
def _stats_merge(v, vm, pm, cnt, mean, m2, ACC: tl.constexpr):
    """Merge a tile's per-channel mean / M2 (rows pm) into the program's running ones (Chan
    et al.): numerically stable and in a fixed order."""
    nt = tl.sum(pm.to(ACC), axis=0)
    mt = tl.sum(tl.where(vm, v, 0.0), axis=0) / tl.maximum(nt, 1.0)
    d = tl.where(vm, v - mt[None, :], 0.0)
    m2t = tl.sum(d * d, axis=0)
    ntot = cnt + nt
    delta = mt - mean
    frac = nt / tl.maximum(ntot, 1.0)
    mean = mean + delta * frac
    m2 = m2 + m2t + delta * delta * cnt * frac
    return ntot, mean, m2


@triton.jit
def _seg_fwd_body(pl, prow, S, E, x1_p, x2_p, oth_p, ptr_p, perm_p, F_own_p, P1_p, P2_p,
                  H_p, ARG_p, v_p, part_p, w1_p, b1_p, w2_p, b2_p,
                  NPP, CE, CO, CIN, CMID, COUT, OFF_E, OFF_O,
                  HAS_PERM: tl.constexpr, MODE: tl.constexpr, STATS: tl.constexpr,
                  IS_F64: tl.constexpr, G: tl.constexpr, BR: tl.constexpr,
                  BE: tl.constexpr, BO: tl.constexpr, BM: tl.constexpr, BC: tl.constexpr):
    ACC = tl.float64 if IS_F64 else tl.float32
    W2S = CIN + CMID
    ke, kem, ko, kom, cmv, cmm, cc, ccm = _channels(CE, CO, CMID, COUT, BE, BO, BM, BC)
    w1eT = _load_t(w1_p, cmv, cmm, ke, kem, CIN, OFF_E, ACC)     # (BE, BM)
    w2eT = _load_t(w2_p, cc, ccm, ke, kem, W2S, OFF_E, ACC)      # (BE, BC)
    w2h = _load_m(w2_p, cc, ccm, cmv, cmm, W2S, CIN, ACC)        # (BC, BM)
    b1 = tl.load(b1_p + cmv, mask=cmm, other=0.0).to(ACC)
    b2 = tl.load(b2_p + cc, mask=ccm, other=0.0).to(ACC)
    if MODE == 2:
        w1oT = _load_t(w1_p, cmv, cmm, ko, kom, CIN, OFF_O, ACC)  # (BO, BM)
        w2oT = _load_t(w2_p, cc, ccm, ko, kom, W2S, OFF_O, ACC)   # (BO, BC)
    else:  # the other part comes from the node projections P1, P2; _edge_proj ignores these
        w1oT = w1eT
        w2oT = w2eT
    if MODE == 0:
        w1n = _load_m(w1_p, cmv, cmm, ko, kom, CIN, 0, ACC)       # (BM, BO) own cols
        w2n = _load_m(w2_p, cc, ccm, ko, kom, W2S, 0, ACC)        # (BC, BO)
    cnt = tl.zeros([BC], ACC)
    mean = tl.zeros([BC], ACC)
    m2 = tl.zeros([BC], ACC)
    gr = tl.arange(0, G * BR) // BR                               # node of each tile row
    for i in range(0, NPP, G):
        nd, valid, start, end = _group_range(pl, i, NPP, S, ptr_p, E, G)
        steps = tl.max(end - start, axis=0)
        c1 = tl.zeros([G, BM], ACC) + b1[None, :]
        c2 = tl.zeros([G, BC], ACC) + b2[None, :]
        if MODE == 0:
            f = tl.load(F_own_p + nd[:, None] * CO + ko[None, :], mask=kom[None, :],
                        other=0.0).to(ACC)                        # (G, BO)
            c1 += _matvec(w1n, f)
            c2 += _matvec(w2n, f)
        c1r = _rows_of(c1, G, BR, BM)
        # pass 1: running argmax of y1 = W1 z + b1 over each segment
        best = tl.full([G, BM], float("-inf"), ACC)
        bnan = tl.zeros([G, BM], tl.int32)
        bpos = tl.full([G, BM], -1, tl.int64)
        for t in range(0, steps, BR):
            pos, row, pm = _group_rows(perm_p, start, end, t, E, HAS_PERM, G, BR)
            y = _edge_proj(x1_p, x2_p, oth_p, P1_p, row, pm, ke, kem, ko, kom, cmv, cmm, CE,
                           CO, CMID, w1eT, w1oT, c1r, IS_F64, MODE, ACC)
            # per node g, the tile's rows of g against row g of the (G, BM) state: G masked
            # reductions of the 2D tile (a (G, BR, BM) reshape of it costs ~30 registers)
            ym = pm[:, None] & cmm[None, :]
            for g in tl.static_range(G):
                tb, tn, tp = argmax_tile(y, ym & (gr == g)[:, None], pos[:, None], 0)
                best, bnan, bpos = argmax_take(tb[None, :], tn[None, :], tp[None, :], best,
                                               bnan, bpos, (tl.arange(0, G) == g)[:, None])
        has = bpos >= 0
        h = tl.where(has, tl.where(bnan > 0, float("nan"), best), 0.0)
        om = valid[:, None] & cmm[None, :]
        off = nd[:, None] * CMID + cmv[None, :]
        tl.store(H_p + off, h.to(H_p.dtype.element_ty), mask=om)
        tl.store(ARG_p + off, tl.where(has, bpos, -1).to(tl.int32), mask=om)
        hqr = _rows_of(_matvec(w2h, h) + c2, G, BR, BC)
        # pass 2 (rows cache-hot): v = W2 [z, h] + b2, BN partial statistics
        for t in range(0, steps, BR):
            pos, row, pm = _group_rows(perm_p, start, end, t, E, HAS_PERM, G, BR)
            v = _edge_proj(x1_p, x2_p, oth_p, P2_p, row, pm, ke, kem, ko, kom, cc, ccm, CE,
                           CO, COUT, w2eT, w2oT, hqr, IS_F64, MODE, ACC)
            vm = pm[:, None] & ccm[None, :]
            tl.store(v_p + row[:, None] * COUT + cc[None, :], v.to(v_p.dtype.element_ty),
                     mask=vm)
            if STATS:
                cnt, mean, m2 = _stats_merge(v, vm, pm, cnt, mean, m2, ACC)
    if STATS:
        base = part_p + prow * 3 * BC
        tl.store(base + cc, cnt)
        tl.store(base + BC + cc, mean)
        tl.store(base + 2 * BC + cc, m2)


@triton.jit
def seg_fwd_kernel(x1a_p, x1b_p, dst_p, src_p, ptr_a, ptr_b, perm_b, FA_p, FB_p,
                   P1A_p, P2A_p, P1B_p, P2B_p, HA_p, ARGA_p, HB_p, ARGB_p, ga_p, gb_p, part_p,
                   w1_p, b1_p, w2_p, b2_p, E, NA, NB, PA, NPP, CE, CO, CIN, CMID, COUT,
                   OFF_E, OFF_O, MODE: tl.constexpr, STATS: tl.constexpr,
                   IS_F64: tl.constexpr, G: tl.constexpr, BR: tl.constexpr, BE: tl.constexpr,
                   BO: tl.constexpr, BM: tl.constexpr, BC: tl.constexpr):
    pid = tl.program_id(0)
    if pid < PA:
        _seg_fwd_body(pid, pid, NA, E, x1a_p, x1b_p, dst_p, ptr_a, ptr_a, FA_p, P1B_p, P2B_p,
                      HA_p, ARGA_p, ga_p, part_p, w1_p, b1_p, w2_p, b2_p,
                      NPP, CE, CO, CIN, CMID, COUT, OFF_E, OFF_O,
                      False, MODE, STATS, IS_F64, G, BR, BE, BO, BM, BC)
    else:
        _seg_fwd_body(pid - PA, pid, NB, E, x1b_p, x1a_p, src_p, ptr_b, perm_b, FB_p,
                      P1A_p, P2A_p, HB_p, ARGB_p, gb_p, part_p, w1_p, b1_p, w2_p, b2_p,
                      NPP, CE, CO, CIN, CMID, COUT, OFF_E, OFF_O,
                      True, MODE, STATS, IS_F64, G, BR, BE, BO, BM, BC)


# ------------------------------------------------------------------------------------------
# forward 3: BN statistics (fixed-order reduction of the partials), running-stat update
# ------------------------------------------------------------------------------------------
@triton.jit
def _bn_stats_one(part_p, p0, P, stat_p, rm_p, rv_p, nbt_p, COUT, eps: tl.constexpr,
                  momentum: tl.constexpr, TRAIN: tl.constexpr, UPDATE: tl.constexpr, MOM_NONE: tl.constexpr,
                  IS_F64: tl.constexpr, BP: tl.constexpr, BC: tl.constexpr):
    ACC = tl.float64 if IS_F64 else tl.float32
    cc = tl.arange(0, BC)
    ccm = cc < COUT
    # python floats would become fp32 constants: build them in ACC
    epsv = tl.full([BC], eps, ACC)
    one = tl.full([BC], 1.0, ACC)
    if TRAIN:
        ntot = tl.zeros([BC], ACC)
        stot = tl.zeros([BC], ACC)
        for q in range(0, P, BP):
            pp = q + tl.arange(0, BP)
            m = (pp < P)[:, None] & (cc[None, :] < BC)
            base = part_p + (p0 + pp)[:, None] * 3 * BC + cc[None, :]
            n = tl.load(base, mask=m, other=0.0)
            mu = tl.load(base + BC, mask=m, other=0.0)
            ntot += tl.sum(n, axis=0)
            stot += tl.sum(n * mu, axis=0)
        gmean = stot / tl.maximum(ntot, 1.0)
        m2 = tl.zeros([BC], ACC)
        for q in range(0, P, BP):
            pp = q + tl.arange(0, BP)
            m = (pp < P)[:, None] & (cc[None, :] < BC)
            base = part_p + (p0 + pp)[:, None] * 3 * BC + cc[None, :]
            n = tl.load(base, mask=m, other=0.0)
            mu = tl.load(base + BC, mask=m, other=0.0)
            mm = tl.load(base + 2 * BC, mask=m, other=0.0)
            d = mu - gmean[None, :]
            m2 += tl.sum(mm + n * d * d, axis=0)
        var = m2 / tl.maximum(ntot, 1.0)
        invstd = one / _sqrt(var + epsv, IS_F64)
        if UPDATE:
            nb = tl.load(nbt_p) + 1
            tl.store(nbt_p, nb)
            if MOM_NONE:
                fac = one / nb.to(ACC)
            else:
                fac = tl.full([BC], momentum, ACC)
            unb = m2 / tl.maximum(ntot - 1.0, 1.0)
            rm = tl.load(rm_p + cc, mask=ccm, other=0.0).to(ACC)
            rv = tl.load(rv_p + cc, mask=ccm, other=0.0).to(ACC)
            tl.store(rm_p + cc, (fac * gmean + (one - fac) * rm).to(rm_p.dtype.element_ty),
                     mask=ccm)
            tl.store(rv_p + cc, (fac * unb + (one - fac) * rv).to(rv_p.dtype.element_ty),
                     mask=ccm)
    else:
        gmean = tl.load(rm_p + cc, mask=ccm, other=0.0).to(ACC)
        rv = tl.load(rv_p + cc, mask=ccm, other=1.0).to(ACC)
        invstd = one / _sqrt(rv + epsv, IS_F64)
    tl.store(stat_p + cc, gmean)
    tl.store(stat_p + BC + cc, invstd)


@triton.jit
def bn_stats_kernel(part_p, PA, PB, stat_p, rma_p, rva_p, nbta_p, rmb_p, rvb_p, nbtb_p, COUT,
                    eps_a: tl.constexpr, eps_b: tl.constexpr, mom_a: tl.constexpr,
                    mom_b: tl.constexpr, TRAIN: tl.constexpr, UPDATE: tl.constexpr,
                    MOMN_A: tl.constexpr, MOMN_B: tl.constexpr, IS_F64: tl.constexpr,
                    BP: tl.constexpr, BC: tl.constexpr):
    _bn_stats_one(part_p, 0, PA, stat_p, rma_p, rva_p, nbta_p, COUT, eps_a, mom_a,
                  TRAIN, UPDATE, MOMN_A, IS_F64, BP, BC)
    _bn_stats_one(part_p, PA, PB, stat_p + 2 * BC, rmb_p, rvb_p, nbtb_p, COUT, eps_b, mom_b,
                  TRAIN, UPDATE, MOMN_B, IS_F64, BP, BC)


# ------------------------------------------------------------------------------------------
# forward 4: g = PReLU(BN(v)), in place
# ------------------------------------------------------------------------------------------
@triton.jit
def _bn_apply_one(g_p, stat_p, w_p, b_p, pw_p, pb, E, COUT, IS_F64: tl.constexpr,
                  BLOCK_E: tl.constexpr, BC: tl.constexpr):
    ACC = tl.float64 if IS_F64 else tl.float32
    rows = pb.to(tl.int64) * BLOCK_E + tl.arange(0, BLOCK_E)
    cc = tl.arange(0, BC)
    ccm = cc < COUT
    m = (rows < E)[:, None] & ccm[None, :]
    v = tl.load(g_p + rows[:, None] * COUT + cc[None, :], mask=m, other=0.0).to(ACC)
    mu = tl.load(stat_p + cc)
    inv = tl.load(stat_p + BC + cc)
    w = tl.load(w_p + cc, mask=ccm, other=0.0).to(ACC)
    b = tl.load(b_p + cc, mask=ccm, other=0.0).to(ACC)
    a = tl.load(pw_p).to(ACC)
    o = (v - mu[None, :]) * inv[None, :] * w[None, :] + b[None, :]
    g = tl.where(o > 0, o, a * o)
    tl.store(g_p + rows[:, None] * COUT + cc[None, :], g.to(g_p.dtype.element_ty), mask=m)


@triton.jit
def bn_apply_kernel(ga_p, gb_p, stat_p, bnwa_p, bnba_p, bnwb_p, bnbb_p, pw_p, E, COUT,
                    IS_F64: tl.constexpr, BLOCK_E: tl.constexpr, BC: tl.constexpr):
    pb = tl.program_id(0)
    if tl.program_id(1) == 0:
        _bn_apply_one(ga_p, stat_p, bnwa_p, bnba_p, pw_p, pb, E, COUT, IS_F64, BLOCK_E, BC)
    else:
        _bn_apply_one(gb_p, stat_p + 2 * BC, bnwb_p, bnbb_p, pw_p, pb, E, COUT, IS_F64,
                      BLOCK_E, BC)


# ------------------------------------------------------------------------------------------
# backward 1: recompute v, BN/PReLU backward statistics (per node and per program)
# ------------------------------------------------------------------------------------------
@triton.jit
def _recompute_v(x, u, w2eT, w2oT, hq, IS_F64: tl.constexpr):
    """v = W2 [z, h] + b2 of a tile, hq (R, COUT) holding each row's node terms."""
    return _mm(x, w2eT, IS_F64) + _mm(u, w2oT, IS_F64) + hq


@triton.jit
def _bn_prelu_back(x1_p, oth_p, F_oth_p, dg_p, row, pm, ke, kem, ko, kom, cc, ccm, CE, CO,
                   COUT, w2eT, w2oT, hq, mu, inv, bw, bb, a, IS_F64: tl.constexpr,
                   MODE: tl.constexpr, ACC: tl.constexpr):
    """One tile of rows of a stream, back through g = PReLU(BN(v)) with v recomputed:
    (x, u, vm, vh, o, dg, do) = the tile's inputs (_load_rows), its (row, channel) mask, the
    normalised v (0 off the mask), the BN output, the incoming gradient dg (0 off the mask) and
    the gradient at o."""
    x, u = _load_rows(x1_p, oth_p, F_oth_p, row, pm, ke, kem, ko, kom, CE, CO, MODE, ACC)
    v = _recompute_v(x, u, w2eT, w2oT, hq, IS_F64)
    vm = pm[:, None] & ccm[None, :]
    dg = tl.load(dg_p + row[:, None] * COUT + cc[None, :], mask=vm, other=0.0).to(ACC)
    vh = tl.where(vm, (v - mu[None, :]) * inv[None, :], 0.0)
    o = vh * bw[None, :] + bb[None, :]
    do = tl.where(o > 0, dg, a * dg)
    return x, u, vm, vh, o, dg, do


@triton.jit
def _seg_b1_body(pl, prow, S, E, x1_p, oth_p, ptr_p, perm_p, F_own_p, F_oth_p, H_p, dg_p,
                 stat_p, bnw_p, bnb_p, pw_p, ND_p, part_p, w2_p, b2_p,
                 NPP, CE, CO, CIN, CMID, COUT, OFF_E, OFF_O,
                 HAS_PERM: tl.constexpr, MODE: tl.constexpr, IS_F64: tl.constexpr,
                 G: tl.constexpr, BR: tl.constexpr, BE: tl.constexpr, BO: tl.constexpr,
                 BM: tl.constexpr, BC: tl.constexpr):
    ACC = tl.float64 if IS_F64 else tl.float32
    W2S = CIN + CMID
    ke, kem, ko, kom, cmv, cmm, cc, ccm = _channels(CE, CO, CMID, COUT, BE, BO, BM, BC)
    w2eT = _load_t(w2_p, cc, ccm, ke, kem, W2S, OFF_E, ACC)
    w2oT = _load_t(w2_p, cc, ccm, ko, kom, W2S, OFF_O, ACC)
    w2h = _load_m(w2_p, cc, ccm, cmv, cmm, W2S, CIN, ACC)
    b2 = tl.load(b2_p + cc, mask=ccm, other=0.0).to(ACC)
    if MODE == 0:
        w2n = _load_m(w2_p, cc, ccm, ko, kom, W2S, 0, ACC)
    mu = tl.load(stat_p + cc)
    inv = tl.load(stat_p + BC + cc)
    bw = tl.load(bnw_p + cc, mask=ccm, other=0.0).to(ACC)
    bb = tl.load(bnb_p + cc, mask=ccm, other=0.0).to(ACC)
    a = tl.load(pw_p).to(ACC)
    psd = tl.zeros([BC], ACC)
    psdv = tl.zeros([BC], ACC)
    ppr = tl.zeros([BC], ACC)
    for i in range(0, NPP, G):
        nd, valid, start, end = _group_range(pl, i, NPP, S, ptr_p, E, G)
        steps = tl.max(end - start, axis=0)
        h = tl.load(H_p + nd[:, None] * CMID + cmv[None, :], mask=cmm[None, :],
                    other=0.0).to(ACC)                            # (G, BM)
        hq = _matvec(w2h, h) + b2[None, :]
        if MODE == 0:
            f = tl.load(F_own_p + nd[:, None] * CO + ko[None, :], mask=kom[None, :],
                        other=0.0).to(ACC)
            hq += _matvec(w2n, f)
        hqr = _rows_of(hq, G, BR, BC)
        sd = tl.zeros([G, BC], ACC)
        sv = tl.zeros([G, BC], ACC)
        for t in range(0, steps, BR):
            pos, row, pm = _group_rows(perm_p, start, end, t, E, HAS_PERM, G, BR)
            x, u, vm, vh, o, dg, do = _bn_prelu_back(x1_p, oth_p, F_oth_p, dg_p, row, pm, ke,
                                                     kem, ko, kom, cc, ccm, CE, CO, COUT,
                                                     w2eT, w2oT, hqr, mu, inv, bw, bb, a,
                                                     IS_F64, MODE, ACC)
            sd += _per_node(do, G, BR, BC)
            sv += _per_node(vh, G, BR, BC)
            psdv += tl.sum(do * vh, axis=0)
            ppr += tl.sum(tl.where(o > 0, 0.0, o * dg), axis=0)  # dg = 0 off the rows
        nm = valid[:, None] & (cc[None, :] < BC)
        off = nd[:, None] * 2 * BC + cc[None, :]
        tl.store(ND_p + off, sd, mask=nm)
        tl.store(ND_p + off + BC, sv, mask=nm)
        psd += tl.sum(sd, axis=0)
    base = part_p + prow * 3 * BC
    tl.store(base + cc, psd)
    tl.store(base + BC + cc, psdv)
    tl.store(base + 2 * BC + cc, ppr)


@triton.jit
def seg_b1_kernel(x1a_p, x1b_p, dst_p, src_p, ptr_a, ptr_b, perm_b, FA_p, FB_p, UA_p, UB_p,
                  HA_p, HB_p,
                  dga_p, dgb_p, stat_p, bnwa_p, bnba_p, bnwb_p, bnbb_p, pw_p, NDA_p, NDB_p,
                  part_p, w2_p, b2_p, E, NA, NB, PA, NPP, CE, CO, CIN, CMID, COUT,
                  OFF_E, OFF_O, MODE: tl.constexpr, IS_F64: tl.constexpr,
                  G: tl.constexpr, BR: tl.constexpr, BE: tl.constexpr, BO: tl.constexpr,
                  BM: tl.constexpr, BC: tl.constexpr):
    pid = tl.program_id(0)
    if pid < PA:
        _seg_b1_body(pid, pid, NA, E, x1a_p, dst_p, ptr_a, ptr_a, FA_p,
                     UA_p, HA_p, dga_p, stat_p, bnwa_p, bnba_p,
                     pw_p, NDA_p, part_p, w2_p, b2_p, NPP, CE, CO, CIN, CMID, COUT,
                     OFF_E, OFF_O, False, MODE, IS_F64, G, BR, BE, BO, BM, BC)
    else:
        _seg_b1_body(pid - PA, pid, NB, E, x1b_p, src_p, ptr_b, perm_b, FB_p,
                     UB_p, HB_p, dgb_p, stat_p + 2 * BC, bnwb_p,
                     bnbb_p, pw_p, NDB_p, part_p, w2_p, b2_p, NPP, CE, CO, CIN, CMID, COUT,
                     OFF_E, OFF_O, True, MODE, IS_F64, G, BR, BE, BO, BM, BC)


# ------------------------------------------------------------------------------------------
# backward 2: BN-backward coefficients, dbn, dprelu (fixed-order reduction, one program)
# ------------------------------------------------------------------------------------------
@triton.jit
def _bn_bwd_one(part_p, p0, P, stat_p, bnw_p, coef_p, gbn_p, ptr_p, S, E, COUT,
                TRAIN: tl.constexpr, IS_F64: tl.constexpr, BP: tl.constexpr, BC: tl.constexpr):
    ACC = tl.float64 if IS_F64 else tl.float32
    cc = tl.arange(0, BC)
    ccm = cc < COUT
    sd = tl.zeros([BC], ACC)
    sdv = tl.zeros([BC], ACC)
    spr = tl.zeros([BC], ACC)
    for q in range(0, P, BP):
        pp = q + tl.arange(0, BP)
        m = (pp < P)[:, None] & (cc[None, :] < BC)
        base = part_p + (p0 + pp)[:, None] * 3 * BC + cc[None, :]
        sd += tl.sum(tl.load(base, mask=m, other=0.0), axis=0)
        sdv += tl.sum(tl.load(base + BC, mask=m, other=0.0), axis=0)
        spr += tl.sum(tl.load(base + 2 * BC, mask=m, other=0.0), axis=0)
    inv = tl.load(stat_p + BC + cc)
    w = tl.load(bnw_p + cc, mask=ccm, other=0.0).to(ACC)
    k = w * inv
    if TRAIN:
        # the count is the rows inside the stream's segments, ptr[S] - ptr[0] (== E for an
        # EdgeSet), not the tensor length E: rows in no segment (the bucket padding of
        # eswn_ops.nn.graphs) are in neither the forward statistics nor these means
        lo = tl.minimum(tl.maximum(tl.load(ptr_p).to(tl.int64), 0), E)
        hi = tl.minimum(tl.maximum(tl.load(ptr_p + S).to(tl.int64), lo), E)
        ne = tl.maximum(tl.zeros([BC], ACC) + (hi - lo).to(ACC), 1.0)
        am = sd / ne
        bm = sdv / ne
    else:
        am = tl.zeros([BC], ACC)
        bm = tl.zeros([BC], ACC)
    tl.store(coef_p + cc, k)
    tl.store(coef_p + BC + cc, am)
    tl.store(coef_p + 2 * BC + cc, bm)
    tl.store(gbn_p + cc, sdv.to(gbn_p.dtype.element_ty), mask=ccm)
    tl.store(gbn_p + COUT + cc, sd.to(gbn_p.dtype.element_ty), mask=ccm)
    return tl.sum(spr, axis=0)


@triton.jit
def bn_bwd_kernel(part_p, PA, PB, stat_p, bnwa_p, bnwb_p, coef_p, gbn_p, gpw_p, ptr_a, ptr_b,
                  NA, NB, E, COUT, TRAIN: tl.constexpr, IS_F64: tl.constexpr,
                  BP: tl.constexpr, BC: tl.constexpr):
    pa = _bn_bwd_one(part_p, 0, PA, stat_p, bnwa_p, coef_p, gbn_p, ptr_a, NA, E, COUT, TRAIN,
                     IS_F64, BP, BC)
    pb = _bn_bwd_one(part_p, PA, PB, stat_p + 2 * BC, bnwb_p, coef_p + 3 * BC,
                     gbn_p + 2 * COUT, ptr_b, NB, E, COUT, TRAIN, IS_F64, BP, BC)
    tl.store(gpw_p, (pa + pb).to(gpw_p.dtype.element_ty))


# ------------------------------------------------------------------------------------------
# backward 3: main gradient pass (dz edge parts, other-part grads per edge, own-node grads,
# per-program weight-gradient partials)
# ------------------------------------------------------------------------------------------
@triton.jit
def _stack_rows(COUT, CMID, W2S, CIN, BC: tl.constexpr, BM: tl.constexpr):
    """Rows s < BC + BM of the stack [W2 (COUT rows) | W1 (CMID rows)]: whether row s is a W2
    row, its offset in its matrix (row s or s - BC, times that matrix's row stride) and its
    mask."""
    s = tl.arange(0, BC + BM)
    s_w2 = s < BC
    r = tl.where(s_w2, s, s - BC)
    return s_w2, r * tl.where(s_w2, W2S, CIN), r < tl.where(s_w2, COUT, CMID)


@triton.jit
def _load_p(rp, rmask, ks, kmask, off, ACC: tl.constexpr):
    """(R, K) tile: M[r, k] = rp[r][off + ks[k]] (rp: each row's pointer)."""
    return tl.load(rp[:, None] + off + ks[None, :], mask=rmask[:, None] & kmask[None, :],
                   other=0.0).to(ACC)


@triton.jit
def _store_blk(p, acc, rows, rmask, ks, kmask, stride, off):
    tl.store(p + rows[:, None] * stride + off + ks[None, :], acc,
             mask=rmask[:, None] & kmask[None, :])


@triton.jit
def _seg_b2_body(pl, prow, S, E, x1_p, oth_p, ptr_p, perm_p, F_own_p, F_oth_p, H_p, ARG_p,
                 dg_p, stat_p, coef_p, bnw_p, bnb_p, pw_p, ND_p, dx_p, du_p, dfo_p, part_p,
                 w1_p, w2_p, b2_p, NPP, CE, CO, CIN, CMID, COUT, OFF_E, OFF_O,
                 HAS_PERM: tl.constexpr, MODE: tl.constexpr, IS_F64: tl.constexpr,
                 G: tl.constexpr, BR: tl.constexpr, BE: tl.constexpr, BO: tl.constexpr,
                 BM: tl.constexpr, BC: tl.constexpr, STACK: tl.constexpr):
    ACC = tl.float64 if IS_F64 else tl.float32
    W2S = CIN + CMID
    ke, kem, ko, kom, cmv, cmm, cc, ccm = _channels(CE, CO, CMID, COUT, BE, BO, BM, BC)
    w2eT = _load_t(w2_p, cc, ccm, ke, kem, W2S, OFF_E, ACC)   # (BE, BC)
    w2oT = _load_t(w2_p, cc, ccm, ko, kom, W2S, OFF_O, ACC)   # (BO, BC)
    if STACK:
        # phi2's and phi1's rows stacked, [W2 rows | W1 rows] (BC + BM, .): the row pass then
        # takes dz's edge parts and both layers' weight gradients as one product each with
        # [dv | dy1] (R, BC + BM), half the products, weight tiles and accumulators of the
        # layers apart (ptxas: fewer spills, benchmarks/NOTES.md); weave.py sets STACK only
        # where BM == BC, which the join of dv and dy1 needs
        tl.static_assert(BC == BM, "seg_b2 stacks [dv | dy1] only where BM == BC")
        s_w2, s_off, svm = _stack_rows(COUT, CMID, W2S, CIN, BC, BM)
        wsp = tl.where(s_w2, w2_p, w1_p) + s_off                  # (BC + BM,) row pointers
        wse = _load_p(wsp, svm, ke, kem, OFF_E, ACC)             # (BC + BM, BE)
        wso = _load_p(wsp, svm, ko, kom, OFF_O, ACC)             # (BC + BM, BO)
        gwe = tl.zeros([BC + BM, BE], ACC)                      # [gW2e | gW1e], as wse
        gwo = tl.zeros([BC + BM, BO], ACC)
    else:
        w2e = _load_m(w2_p, cc, ccm, ke, kem, W2S, OFF_E, ACC)    # (BC, BE)
        w2o = _load_m(w2_p, cc, ccm, ko, kom, W2S, OFF_O, ACC)    # (BC, BO)
        w1e = _load_m(w1_p, cmv, cmm, ke, kem, CIN, OFF_E, ACC)   # (BM, BE)
        w1o = _load_m(w1_p, cmv, cmm, ko, kom, CIN, OFF_O, ACC)   # (BM, BO)
        gw1e = tl.zeros([BM, BE], ACC)
        gw1o = tl.zeros([BM, BO], ACC)
        gw2e = tl.zeros([BC, BE], ACC)
        gw2o = tl.zeros([BC, BO], ACC)
    w2h = _load_m(w2_p, cc, ccm, cmv, cmm, W2S, CIN, ACC)     # (BC, BM)
    b2 = tl.load(b2_p + cc, mask=ccm, other=0.0).to(ACC)
    if MODE == 0:
        w1n = _load_m(w1_p, cmv, cmm, ko, kom, CIN, 0, ACC)   # (BM, BO)
        w2n = _load_m(w2_p, cc, ccm, ko, kom, W2S, 0, ACC)    # (BC, BO)
    mu = tl.load(stat_p + cc)
    inv = tl.load(stat_p + BC + cc)
    kk = tl.load(coef_p + cc)
    am = tl.load(coef_p + BC + cc)
    bm = tl.load(coef_p + 2 * BC + cc)
    bw = tl.load(bnw_p + cc, mask=ccm, other=0.0).to(ACC)
    bb = tl.load(bnb_p + cc, mask=ccm, other=0.0).to(ACC)
    a = tl.load(pw_p).to(ACC)
    gw2h = tl.zeros([BC, BM], ACC)
    gw1n = tl.zeros([BM, BO], ACC)
    gw2n = tl.zeros([BC, BO], ACC)
    gb1 = tl.zeros([BM], ACC)
    gb2 = tl.zeros([BC], ACC)
    for i in range(0, NPP, G):
        nd, valid, start, end = _group_range(pl, i, NPP, S, ptr_p, E, G)
        steps = tl.max(end - start, axis=0)
        noff = nd[:, None] * CMID + cmv[None, :]
        h = tl.load(H_p + noff, mask=cmm[None, :], other=0.0).to(ACC)       # (G, BM)
        if STACK:
            # positions as stored, int32 (the fused layer takes E < 2^31): the per-row copy
            # apr that a G > 1 step holds across its row loop costs half an int64 one's
            ap = tl.load(ARG_p + noff, mask=cmm[None, :], other=-1)
        else:
            ap = tl.load(ARG_p + noff, mask=cmm[None, :], other=-1).to(tl.int64)
        ap = tl.where(valid[:, None], ap, -1)
        hq = _matvec(w2h, h) + b2[None, :]
        if MODE == 0:
            f = tl.load(F_own_p + nd[:, None] * CO + ko[None, :], mask=kom[None, :],
                        other=0.0).to(ACC)
            hq += _matvec(w2n, f)
        doff = nd[:, None] * 2 * BC + cc[None, :]
        sd = tl.load(ND_p + doff)
        sv = tl.load(ND_p + doff + BC)
        cnt = (end - start).to(ACC)
        # sum over the segment of dv = k (do - mean(do) - vhat mean(do vhat))
        sn = tl.where(ccm[None, :] & valid[:, None],
                      kk[None, :] * (sd - cnt[:, None] * am[None, :] - sv * bm[None, :]), 0.0)
        dh = tl.where(ap >= 0, _vecmat(w2h, sn), 0.0)                        # (G, BM)
        gw2h += _outer_sum(sn, h)
        gb2 += tl.sum(sn, axis=0)
        gb1 += tl.sum(dh, axis=0)
        if MODE == 0:
            gw1n += _outer_sum(dh, f)
            gw2n += _outer_sum(sn, f)
            dfo = _vecmat(w1n, dh) + _vecmat(w2n, sn)
            tl.store(dfo_p + nd[:, None] * CO + ko[None, :], dfo.to(dfo_p.dtype.element_ty),
                     mask=kom[None, :] & valid[:, None])
        hqr = _rows_of(hq, G, BR, BC)
        apr = _rows_of(ap, G, BR, BM)
        dhr = _rows_of(dh, G, BR, BM)
        for t in range(0, steps, BR):
            pos, row, pm = _group_rows(perm_p, start, end, t, E, HAS_PERM, G, BR)
            x, u, vm, vh, o, dg, do = _bn_prelu_back(x1_p, oth_p, F_oth_p, dg_p, row, pm, ke,
                                                     kem, ko, kom, cc, ccm, CE, CO, COUT,
                                                     w2eT, w2oT, hqr, mu, inv, bw, bb, a,
                                                     IS_F64, MODE, ACC)
            dv = tl.where(vm, kk[None, :] * (do - am[None, :] - vh * bm[None, :]), 0.0)
            if STACK:
                hit = (pos.to(tl.int32)[:, None] == apr) & pm[:, None]
                dy1 = tl.where(hit, dhr, 0.0)
                # [dv | dy1] (R, BC + BM): joined on a new last axis, moved before the channels
                dvy = tl.reshape(tl.permute(tl.join(dv, dy1), (0, 2, 1)), (G * BR, BC + BM))
                dx = _mm(dvy, wse, IS_F64)
                du = _mm(dvy, wso, IS_F64)
            else:
                hit = (pos[:, None] == apr) & pm[:, None]
                dy1 = tl.where(hit, dhr, 0.0)
                dx = _mm(dv, w2e, IS_F64) + _mm(dy1, w1e, IS_F64)
                du = _mm(dv, w2o, IS_F64) + _mm(dy1, w1o, IS_F64)
            tl.store(dx_p + row[:, None] * CE + ke[None, :], dx.to(dx_p.dtype.element_ty),
                     mask=pm[:, None] & kem[None, :])
            tl.store(du_p + row[:, None] * CO + ko[None, :], du.to(du_p.dtype.element_ty),
                     mask=pm[:, None] & kom[None, :])
            if STACK:
                dvyt = tl.trans(dvy)
                gwe += _mm(dvyt, x, IS_F64)
                gwo += _mm(dvyt, u, IS_F64)
            else:
                dvt = tl.trans(dv)
                dyt = tl.trans(dy1)
                gw2e += _mm(dvt, x, IS_F64)
                gw2o += _mm(dvt, u, IS_F64)
                gw1e += _mm(dyt, x, IS_F64)
                gw1o += _mm(dyt, u, IS_F64)
    # weight-gradient partials, flat layout [W1 (CMID, CIN) | b1 | W2 (COUT, W2S) | b2]
    base = part_p + prow * (CMID * CIN + CMID + COUT * W2S + COUT)
    tl.store(base + CMID * CIN + cmv, gb1, mask=cmm)
    base2 = base + CMID * CIN + CMID
    if STACK:  # each stacked row into its matrix's part, as the weights were read
        gsp = tl.where(s_w2, base2, base) + s_off
        tl.store(gsp[:, None] + OFF_E + ke[None, :], gwe, mask=svm[:, None] & kem[None, :])
        tl.store(gsp[:, None] + OFF_O + ko[None, :], gwo, mask=svm[:, None] & kom[None, :])
    else:
        _store_blk(base, gw1e, cmv, cmm, ke, kem, CIN, OFF_E)
        _store_blk(base, gw1o, cmv, cmm, ko, kom, CIN, OFF_O)
        _store_blk(base2, gw2e, cc, ccm, ke, kem, W2S, OFF_E)
        _store_blk(base2, gw2o, cc, ccm, ko, kom, W2S, OFF_O)
    _store_blk(base2, gw2h, cc, ccm, cmv, cmm, W2S, CIN)
    tl.store(base2 + COUT * W2S + cc, gb2, mask=ccm)
    if MODE == 0:
        _store_blk(base, gw1n, cmv, cmm, ko, kom, CIN, 0)
        _store_blk(base2, gw2n, cc, ccm, ko, kom, W2S, 0)


@triton.jit
def seg_b2_kernel(x1a_p, x1b_p, dst_p, src_p, ptr_a, ptr_b, perm_b, FA_p, FB_p, UA_p, UB_p,
                  HA_p, ARGA_p,
                  HB_p, ARGB_p, dga_p, dgb_p, stat_p, coef_p, bnwa_p, bnba_p, bnwb_p, bnbb_p,
                  pw_p, NDA_p, NDB_p, dxa_p, dxb_p, dua_p, dub_p, dfoa_p, dfob_p, part_p,
                  w1_p, w2_p, b2_p, E, NA, NB, PA, NPP, CE, CO, CIN, CMID, COUT, OFF_E, OFF_O,
                  MODE: tl.constexpr, IS_F64: tl.constexpr, G: tl.constexpr, BR: tl.constexpr,
                  BE: tl.constexpr, BO: tl.constexpr, BM: tl.constexpr, BC: tl.constexpr,
                  STACK: tl.constexpr):
    pid = tl.program_id(0)
    if pid < PA:
        _seg_b2_body(pid, pid, NA, E, x1a_p, dst_p, ptr_a, ptr_a, FA_p,
                     UA_p, HA_p, ARGA_p, dga_p, stat_p, coef_p,
                     bnwa_p, bnba_p, pw_p, NDA_p, dxa_p, dua_p, dfoa_p, part_p, w1_p, w2_p,
                     b2_p, NPP, CE, CO, CIN, CMID, COUT, OFF_E, OFF_O,
                     False, MODE, IS_F64, G, BR, BE, BO, BM, BC, STACK)
    else:
        _seg_b2_body(pid - PA, pid, NB, E, x1b_p, src_p, ptr_b, perm_b, FB_p,
                     UB_p, HB_p, ARGB_p, dgb_p, stat_p + 2 * BC,
                     coef_p + 3 * BC, bnwb_p, bnbb_p, pw_p, NDB_p, dxb_p, dub_p, dfob_p,
                     part_p, w1_p, w2_p, b2_p, NPP, CE, CO, CIN, CMID, COUT, OFF_E, OFF_O,
                     True, MODE, IS_F64, G, BR, BE, BO, BM, BC, STACK)


# ------------------------------------------------------------------------------------------
# backward 4: fixed-order sum of per-program partials
# ------------------------------------------------------------------------------------------
@triton.jit
def sum_rows_kernel(p_ptr, out_ptr, P, N, R, BLOCK_P: tl.constexpr, BLOCK_N: tl.constexpr):
    """out[s, i] = sum over rows q in [s R, min(s R + R, P)) of p[q, i], for the column block
    program_id(0) and the row chunk s = program_id(1): tiles of BLOCK_P rows, each reduced by
    tl.sum and added in row order (a fixed order, so identical run to run). Launched twice
    (weave._sum_rows): the P partial rows in chunks of R, then the chunks' sums."""
    i = tl.program_id(0).to(tl.int64) * BLOCK_N + tl.arange(0, BLOCK_N)
    s = tl.program_id(1).to(tl.int64)
    m = i < N
    lo = s * R
    hi = tl.minimum(lo + R, P)
    acc = tl.zeros([BLOCK_N], p_ptr.dtype.element_ty)
    for q in range(lo, hi, BLOCK_P):
        rows = q + tl.arange(0, BLOCK_P)
        t = tl.load(p_ptr + rows.to(tl.int64)[:, None] * N + i[None, :],
                    mask=(rows < hi)[:, None] & m[None, :], other=0.0)
        acc += tl.sum(t, axis=0)
    tl.store(out_ptr + s * N + i, acc.to(out_ptr.dtype.element_ty), mask=m)


# ------------------------------------------------------------------------------------------
# backward 5: gradients of the layer's inputs (node sums of the other stream's per-edge
# grads; mean: spread back over the segment; first layer: node features and dist)
# ------------------------------------------------------------------------------------------
@triton.jit
def _fin_node_body(pl, S, E, ptr_p, perm_p, du_p, dx_p, dx2_p, ddist_p, dfo_p, dfeat_p,
                   NPP, CO, HAS_PERM: tl.constexpr, IS_A: tl.constexpr, MODE: tl.constexpr,
                   IS_F64: tl.constexpr, BR: tl.constexpr, BO: tl.constexpr):
    ACC = tl.float64 if IS_F64 else tl.float32
    ko = tl.arange(0, BO)
    kom = ko < CO
    for i in range(0, NPP):
        nd, valid, start, end = _node_range(pl, i, NPP, S, ptr_p, E)
        acc = tl.zeros([BR, BO], ACC)
        for p in range(start, end, BR):
            pos = p + tl.arange(0, BR)
            row, pm = seg_rows(perm_p, pos, end, E, HAS_PERM)
            acc += tl.load(du_p + row[:, None] * CO + ko[None, :],
                           mask=pm[:, None] & kom[None, :], other=0.0).to(ACC)
            if MODE == 0:
                if IS_A:
                    d = (tl.load(dx_p + row, mask=pm, other=0.0).to(ACC)
                         + tl.load(dx2_p + row, mask=pm, other=0.0).to(ACC))
                    tl.store(ddist_p + row, d.to(ddist_p.dtype.element_ty), mask=pm)
        tot = tl.sum(acc, axis=0)
        if MODE == 0:
            g = tl.load(dfo_p + nd * CO + ko, mask=kom, other=0.0).to(ACC) + tot
            tl.store(dfeat_p + nd * CO + ko, g.to(dfeat_p.dtype.element_ty), mask=kom & valid)
        else:
            dm = tot / tl.maximum(end - start, 1).to(ACC)
            for p in range(start, end, BR):
                pos = p + tl.arange(0, BR)
                row, pm = seg_rows(perm_p, pos, end, E, HAS_PERM)
                m = pm[:, None] & kom[None, :]
                ptrs = dx_p + row[:, None] * CO + ko[None, :]
                d = tl.load(ptrs, mask=m, other=0.0).to(ACC) + dm[None, :]
                tl.store(ptrs, d.to(dx_p.dtype.element_ty), mask=m)


@triton.jit
def fin_node_kernel(ptr_a, ptr_b, perm_b, dua_p, dub_p, dxa_p, dxb_p, ddist_p, dfoa_p, dfob_p,
                    dfa_p, dfb_p, E, NA, NB, QA, NPP, CO, MODE: tl.constexpr,
                    IS_F64: tl.constexpr, BR: tl.constexpr, BO: tl.constexpr):
    pid = tl.program_id(0)
    if pid < QA:
        _fin_node_body(pid, NA, E, ptr_a, ptr_a, dub_p, dxa_p, dxb_p, ddist_p, dfoa_p, dfa_p,
                       NPP, CO, False, True, MODE, IS_F64, BR, BO)
    else:
        _fin_node_body(pid - QA, NB, E, ptr_b, perm_b, dua_p, dxb_p, dxa_p, ddist_p, dfob_p,
                       dfb_p, NPP, CO, True, False, MODE, IS_F64, BR, BO)


@triton.jit
def fin_transpose_kernel(dga_p, dgb_p, dua_p, dub_p, N, BLOCK: tl.constexpr):
    """transpose: dgA_prev += dzB's second half (dub), dgB_prev += dzA's (dua)."""
    i = tl.program_id(0).to(tl.int64) * BLOCK + tl.arange(0, BLOCK)
    m = i < N
    a = tl.load(dga_p + i, mask=m, other=0.0) + tl.load(dub_p + i, mask=m, other=0.0)
    b = tl.load(dgb_p + i, mask=m, other=0.0) + tl.load(dua_p + i, mask=m, other=0.0)
    tl.store(dga_p + i, a, mask=m)
    tl.store(dgb_p + i, b, mask=m)
