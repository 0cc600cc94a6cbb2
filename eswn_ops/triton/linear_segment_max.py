"""linear_segment_max / linear_segment_max_backward (Triton).

Forward (v2, issue 5): y = x @ weight.T + bias is never materialised. Grid
(cdiv(S, SEGS), cdiv(Cmid, BLOCK_C)); a program owns SEGS consecutive segments and loads
their rows as one (SEGS * BLOCK_R, Cin) tile per step (segment j: positions ptr[j] + r0 + r).
The (SEGS * BLOCK_R, BLOCK_C) tile of y is built in registers as bias[c] + sum_k x[e,k] *
weight[c,k], accumulated in fp32 (fp64 for fp64 inputs): for fp32/fp16/bf16 through tl.dot
with CONFIG's input_precision, "ieee" (an FMA outer product, k in order, starting from the
bias) or "tf32x3" (the src default since 2026-12-23: three TF32 tensor-core products per
term, hi*hi + hi*lo + lo*hi, error ~2^-18 of each product, i.e. fp32 level; never plain
TF32), for fp64 as rank-1 updates in k order. The tile is viewed as (SEGS, BLOCK_R, BLOCK_C)
and reduced along the rows exactly like segment_max (``_utils.argmax_combine``: first in
segment order on ties, NaN largest).

Backward (no float atomics, fixed order):
* grad_x: grid (S, cdiv(Cin, BLOCK_K)). Within segment s the rows hit are arg[s, :]. For each
  channel c the program accumulates acc[c, :] = sum_{c' in order} [arg[s,c'] == arg[s,c]]
  grad_out[s,c'] * weight[c', :], and only the first channel of each distinct row stores it
  (plain store, grad_x initialised to zeros). Distinct segments own distinct rows (valid
  ptr/perm), so no cell is written twice.
* grad_weight / grad_bias: two-stage reduction. Stage 1, grid (n_chunks, Cmid blocks, Cin
  blocks): partial[chunk, c, :] = sum_{s in chunk, in order} grad_out[s,c] * x[arg[s,c], :]
  (and the bias partial). Stage 2 sums the chunks in chunk order. n_chunks depends only on
  S, so results are identical run to run.
"""
from __future__ import annotations

from typing import Optional, Tuple

import torch
import triton
import triton.language as tl
from torch import Tensor

from eswn_ops.triton._eager import eager_function, eager_ok, triton_op_with_body
from eswn_ops.triton._launch import launcher
from eswn_ops.triton._native import native_op
from eswn_ops.triton._utils import (acc_dtype, any_zero, argmax_combine, block_c, cdiv,
                                    check_float, check_segments, fits_int32, group_rows, pow2,
                                    seg_group, seg_tile, segment_index_args, store_argmax)

# Tile settings per grouping: the faster of the candidates measured on the H100 by
# benchmarks/tune_triton_ops.py (benchmarks/RESULTS.md, "Triton segment ops v2"). "dot" is the
# products' input_precision: "ieee" (fp32 FMA, the default) or "tf32x3" (three TF32 passes on
# the tensor cores, fp32-level error; a sweep variant).
# src: 2,048-element tiles at 4 warps with tf32x3 products, the fastest passing variant of the
# sweep of 2026-12-23 (H100; RESULTS.md, "Sixth series"): 0.329 ms at E = 4M against 0.375
# for the earlier 1,024 / 2 warps / ieee, 1.34x the CUDA kernel; 0.090 ms at 262,144.
CONFIG = {
    "src": dict(budget=2048, row_factor=1.0, min_r=4, max_r=64, max_segs=16, num_warps=4,
                max_c=64, block_k=32, dot="tf32x3"),
    "perm": dict(budget=1024, row_factor=1.0, min_r=4, max_r=64, max_segs=16, num_warps=2,
                 max_c=64, block_k=32),
}


@triton.jit
def _lsm_fwd(x_ptr, w_ptr, b_ptr, ptr_ptr, perm_ptr, out_ptr, arg_ptr, S, E,
             CIN: tl.constexpr, CMID: tl.constexpr, HAS_PERM: tl.constexpr,
             IS_F64: tl.constexpr, IDX64: tl.constexpr, SEGS: tl.constexpr,
             BLOCK_R: tl.constexpr, BLOCK_C: tl.constexpr, BLOCK_K: tl.constexpr,
             DOT: tl.constexpr):
    ACC = tl.float64 if IS_F64 else tl.float32
    M: tl.constexpr = SEGS * BLOCK_R
    segs, sm, start, n = seg_group(ptr_ptr, S, E, SEGS, IDX64)
    cols = tl.program_id(1) * BLOCK_C + tl.arange(0, BLOCK_C)
    cm = cols < CMID
    bias = tl.load(b_ptr + cols, mask=cm, other=0.0).to(ACC)
    if IDX64:
        BIG: tl.constexpr = 0x7FFFFFFFFFFFFFFF
        bi = tl.full([SEGS, BLOCK_C], BIG, tl.int64)
    else:
        BIG: tl.constexpr = 0x7FFFFFFF
        bi = tl.full([SEGS, BLOCK_C], BIG, tl.int32)
    bv = tl.full([SEGS, BLOCK_C], float("-inf"), ACC)
    maxn = tl.max(n, axis=0)
    for r0 in range(0, maxn, BLOCK_R):
        loc, row, pm = group_rows(perm_ptr, start, n, r0, E, BLOCK_R, HAS_PERM, IDX64)
        row2 = tl.reshape(row, [M])
        pm2 = tl.reshape(pm, [M])
        y = tl.zeros([M, BLOCK_C], ACC) + bias[None, :]
        if IS_F64:
            for k in range(0, CIN):
                xk = tl.load(x_ptr + row2 * CIN + k, mask=pm2, other=0.0).to(ACC)
                wk = tl.load(w_ptr + cols * CIN + k, mask=cm, other=0.0).to(ACC)
                y += xk[:, None] * wk[None, :]
        else:
            for k0 in tl.static_range(0, CIN, BLOCK_K):
                kk = k0 + tl.arange(0, BLOCK_K)
                km = kk < CIN
                xt = tl.load(x_ptr + row2[:, None] * CIN + kk[None, :],
                             mask=pm2[:, None] & km[None, :], other=0.0).to(ACC)
                wt = tl.load(w_ptr + cols[None, :] * CIN + kk[:, None],
                             mask=km[:, None] & cm[None, :], other=0.0).to(ACC)
                y = tl.dot(xt, wt, acc=y, input_precision=DOT)
        y3 = tl.reshape(y, [SEGS, BLOCK_R, BLOCK_C])
        m3 = pm[:, :, None] & cm[None, None, :]
        v = tl.where(m3, y3, float("-inf"))
        i3 = tl.where(m3, loc[None, :, None], BIG)
        tv, ti = tl.reduce((v, i3), 1, argmax_combine)
        bv, bi = argmax_combine(bv, bi, tv, ti)
    store_argmax(out_ptr, arg_ptr, perm_ptr, bv, bi, BIG, start, segs, sm, cols, cm, CMID,
                 HAS_PERM, IDX64)


@triton.jit
def _lsm_bwd_x(g_ptr, arg_ptr, w_ptr, gx_ptr, E, CIN, CMID,
               IS_F64: tl.constexpr, BLOCK_C: tl.constexpr, BLOCK_K: tl.constexpr):
    ACC = tl.float64 if IS_F64 else tl.float32
    s = tl.program_id(0).to(tl.int64)
    ks = tl.program_id(1) * BLOCK_K + tl.arange(0, BLOCK_K)
    km = ks < CIN
    cs = tl.arange(0, BLOCK_C)
    cm = cs < CMID
    a = tl.load(arg_ptr + s * CMID + cs, mask=cm, other=-1).to(tl.int64)
    ok = cm & (a >= 0) & (a < E)
    a = tl.where(ok, a, -1)
    acc = tl.zeros([BLOCK_C, BLOCK_K], ACC)
    first = tl.full([BLOCK_C], -1, tl.int32)  # first channel holding the same row
    for c2 in range(0, CMID):
        a2 = tl.load(arg_ptr + s * CMID + c2).to(tl.int64)
        g2 = tl.load(g_ptr + s * CMID + c2).to(ACC)
        w2 = tl.load(w_ptr + c2 * CIN + ks, mask=km, other=0.0).to(ACC)
        same = ok & (a == a2)
        first = tl.where(same & (first < 0), c2, first)
        coef = tl.where(same, g2, 0.0)
        acc += coef[:, None] * w2[None, :]
    # representative of each distinct row: its first channel
    rep = ok & (first == cs)
    tl.store(gx_ptr + a[:, None] * CIN + ks[None, :], acc.to(gx_ptr.dtype.element_ty),
             mask=rep[:, None] & km[None, :])


@triton.jit
def _lsm_bwd_w_partial(g_ptr, arg_ptr, x_ptr, pw_ptr, pb_ptr, S, E, CIN, CMID, CHUNK,
                       IS_F64: tl.constexpr, BLOCK_C: tl.constexpr, BLOCK_K: tl.constexpr):
    ACC = tl.float64 if IS_F64 else tl.float32
    ch = tl.program_id(0).to(tl.int64)
    cs = tl.program_id(1) * BLOCK_C + tl.arange(0, BLOCK_C)
    cm = cs < CMID
    kb = tl.program_id(2)
    ks = kb * BLOCK_K + tl.arange(0, BLOCK_K)
    km = ks < CIN
    s0 = ch * CHUNK
    s1 = tl.minimum(s0 + CHUNK, S)
    acc = tl.zeros([BLOCK_C, BLOCK_K], ACC)
    accb = tl.zeros([BLOCK_C], ACC)
    for s in range(s0, s1):
        a = tl.load(arg_ptr + s * CMID + cs, mask=cm, other=-1).to(tl.int64)
        ok = cm & (a >= 0) & (a < E)
        g = tl.where(ok, tl.load(g_ptr + s * CMID + cs, mask=ok, other=0.0).to(ACC), 0.0)
        xv = tl.load(x_ptr + a[:, None] * CIN + ks[None, :], mask=ok[:, None] & km[None, :],
                     other=0.0).to(ACC)
        acc += g[:, None] * xv
        accb += g
    tl.store(pw_ptr + (ch * CMID + cs[:, None]) * CIN + ks[None, :], acc,
             mask=cm[:, None] & km[None, :])
    if kb == 0:
        tl.store(pb_ptr + ch * CMID + cs, accb, mask=cm)


@triton.jit
def _sum_chunks(p_ptr, out_ptr, NCH, N, BLOCK: tl.constexpr):
    """out[i] = sum_{ch in order} p[ch, i] (stage 2 of a fixed-order reduction)."""
    i = tl.program_id(0).to(tl.int64) * BLOCK + tl.arange(0, BLOCK)
    m = i < N
    acc = tl.load(p_ptr + i, mask=m, other=0.0)
    for ch in range(1, NCH):
        acc += tl.load(p_ptr + ch * N + i, mask=m, other=0.0)
    tl.store(out_ptr + i, acc.to(out_ptr.dtype.element_ty), mask=m)


def _check_linear(x, weight, bias):
    check_float("x", x, 2)
    check_float("weight", weight, 2)
    check_float("bias", bias, 1)
    if weight.shape[1] != x.shape[1]:
        raise ValueError(f"weight has {weight.shape[1]} input channels, x has {x.shape[1]}")
    if bias.shape[0] != weight.shape[0]:
        raise ValueError(f"bias has {bias.shape[0]} entries, weight has {weight.shape[0]} rows")
    if weight.dtype != x.dtype or bias.dtype != x.dtype:
        raise TypeError("x, weight and bias must have the same dtype")


@triton_op_with_body("eswn_ops::triton_linear_segment_max")
def _lsm_op(x: Tensor, weight: Tensor, bias: Tensor, ptr: Tensor,
            perm: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
    _check_linear(x, weight, bias)
    check_segments(x, ptr, perm)
    E, CIN = x.shape
    CMID = weight.shape[0]
    S = ptr.shape[0] - 1
    if any_zero(S, CMID):
        return (x.new_zeros((S, CMID)),
                torch.full((S, CMID), -1, dtype=torch.int64, device=x.device))
    x = x.contiguous()
    weight = weight.contiguous()
    bias = bias.contiguous()
    ptr, perm_arg, has_perm = segment_index_args(ptr, perm)
    out = torch.empty((S, CMID), dtype=x.dtype, device=x.device)
    arg = torch.empty((S, CMID), dtype=torch.int64, device=x.device)
    cfg = CONFIG["perm" if has_perm else "src"]
    f64 = x.dtype == torch.float64
    SEGS, BR, BC, nw = seg_tile(cfg, CMID, E, S, has_perm, min_c=16)
    if SEGS * BR < 16:  # tl.dot needs M >= 16
        SEGS = cdiv(16, BR)
    BK = max(16, min(pow2(CIN), cfg.get("block_k", 32)))
    idx64 = not (fits_int32(E, CIN) and fits_int32(S + 1, CMID))
    launcher(_lsm_fwd)[(cdiv(S, SEGS), cdiv(CMID, BC))](
        x, weight, bias, ptr, perm_arg, out, arg, S, E, CIN=CIN, CMID=CMID,
        HAS_PERM=has_perm, IS_F64=f64, IDX64=idx64, SEGS=SEGS, BLOCK_R=BR, BLOCK_C=BC,
        BLOCK_K=BK, DOT=cfg.get("dot", "ieee"), num_warps=nw)
    return out, arg


@_lsm_op.register_fake
def _lsm_fake(x, weight, bias, ptr, perm=None):
    S = ptr.shape[0] - 1
    C = weight.shape[0]
    return x.new_empty((S, C)), x.new_empty((S, C), dtype=torch.int64)


@triton_op_with_body("eswn_ops::triton_linear_segment_max_backward")
def _lsm_backward_op(grad_out: Tensor, arg: Tensor, x: Tensor,
                     weight: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    S, CMID = grad_out.shape
    E, CIN = x.shape
    grad_x = x.new_zeros((E, CIN))
    if any_zero(S, CMID, CIN):
        return grad_x, weight.new_zeros(weight.shape), weight.new_zeros((CMID,))
    g = grad_out.contiguous()
    a = arg.contiguous()
    x = x.contiguous()
    w = weight.contiguous()
    f64 = x.dtype == torch.float64
    acc = acc_dtype(x.dtype)
    # grad_x
    BCF = block_c(CMID, cap=1 << 30)  # whole Cmid in one block (representative trick)
    BK = block_c(CIN, cap=max(1, min(64, 4096 // BCF)))
    launcher(_lsm_bwd_x)[(S, cdiv(CIN, BK))](
        g, a, w, grad_x, E, CIN, CMID, IS_F64=f64, BLOCK_C=BCF, BLOCK_K=BK, num_warps=4)
    # grad_weight / grad_bias: two-stage fixed-order reduction over segments
    nch = torch.sym_max(1, torch.sym_min(cdiv(S, 16), 256))
    chunk = cdiv(S, nch)
    nch = cdiv(S, chunk)
    pw = torch.empty((nch, CMID, CIN), dtype=acc, device=x.device)
    pb = torch.empty((nch, CMID), dtype=acc, device=x.device)
    BC = block_c(CMID, cap=32)
    BK2 = block_c(CIN, cap=64)
    launcher(_lsm_bwd_w_partial)[(nch, cdiv(CMID, BC), cdiv(CIN, BK2))](
        g, a, x, pw, pb, S, E, CIN, CMID, chunk, IS_F64=f64, BLOCK_C=BC, BLOCK_K=BK2,
        num_warps=4)
    grad_w = torch.empty((CMID, CIN), dtype=weight.dtype, device=x.device)
    grad_b = torch.empty((CMID,), dtype=weight.dtype, device=x.device)
    BLK = 256
    launcher(_sum_chunks)[(cdiv(CMID * CIN, BLK),)](pw, grad_w, nch, CMID * CIN, BLOCK=BLK,
                                                    num_warps=4)
    launcher(_sum_chunks)[(cdiv(CMID, BLK),)](pb, grad_b, nch, CMID, BLOCK=BLK, num_warps=4)
    return grad_x, grad_w, grad_b


@_lsm_backward_op.register_fake
def _lsm_backward_fake(grad_out, arg, x, weight):
    return x.new_empty(x.shape), weight.new_empty(weight.shape), weight.new_empty((weight.shape[0],))


def _setup(ctx, inputs, output):
    x, weight, bias, ptr, perm = inputs
    ctx.save_for_backward(x, weight, output[1])


def _backward(ctx, grad_out, grad_arg):
    x, weight, arg = ctx.saved_tensors
    if grad_out is None:
        return None, None, None, None, None
    gx, gw, gb = linear_segment_max_backward(grad_out, arg, x, weight)
    return gx, gw, gb, None, None


_lsm_op.register_autograd(_backward, setup_context=_setup)
_LinearSegmentMaxEager = eager_function(
    _lsm_op, _setup, _backward,
    native=native_op("linear_segment_max", "triton_linear_segment_max", CONFIG))


def linear_segment_max(x: Tensor, weight: Tensor, bias: Tensor, ptr: Tensor,
                       perm: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
    """segment_max(x @ weight.T + bias, ptr, perm) without materialising the product."""
    if eager_ok(x, weight, bias, ptr, perm):
        return _LinearSegmentMaxEager.call(x, weight, bias, ptr, perm)
    return torch.ops.eswn_ops.triton_linear_segment_max(x, weight, bias, ptr, perm)


def linear_segment_max_backward(grad_out: Tensor, arg: Tensor, x: Tensor,
                                weight: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    if eager_ok(grad_out, arg, x, weight):
        return _lsm_backward_op.body(grad_out, arg, x, weight)
    return torch.ops.eswn_ops.triton_linear_segment_max_backward(grad_out, arg, x, weight)
