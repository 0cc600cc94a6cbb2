"""linear_segment_max / linear_segment_max_backward (Triton).

Forward: y = x @ weight.T + bias is never materialised. Grid (S, cdiv(Cmid, BLOCK_C)); a
program walks its segment BLOCK_R rows at a time, builds the (BLOCK_R, BLOCK_C) tile of y in
registers as bias[c] + sum_k x[e,k] * weight[c,k] (rank-1 updates in k order, accumulated in
fp32, fp64 for fp64 inputs, no TF32), then merges it into the running argmax exactly like
segment_max (first in segment order on ties, NaN largest).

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
from torch.library import triton_op, wrap_triton

from eswn_ops.triton._utils import (acc_dtype, any_zero, argmax_merge, block_c, block_rows, check_float,
                                    check_segments, seg_bounds, seg_rows)


@triton.jit
def _lsm_fwd(x_ptr, w_ptr, b_ptr, ptr_ptr, perm_ptr, out_ptr, arg_ptr, E, CIN, CMID,
             HAS_PERM: tl.constexpr, IS_F64: tl.constexpr,
             BLOCK_R: tl.constexpr, BLOCK_C: tl.constexpr):
    ACC = tl.float64 if IS_F64 else tl.float32
    s = tl.program_id(0).to(tl.int64)
    cols = tl.program_id(1) * BLOCK_C + tl.arange(0, BLOCK_C)
    cm = cols < CMID
    start, end = seg_bounds(ptr_ptr, s, E)
    bias = tl.load(b_ptr + cols, mask=cm, other=0.0).to(ACC)
    best = tl.full([BLOCK_C], float("-inf"), ACC)
    bnan = tl.zeros([BLOCK_C], tl.int32)
    bpos = tl.full([BLOCK_C], -1, tl.int64)
    for p in range(start, end, BLOCK_R):
        pos = p + tl.arange(0, BLOCK_R)
        row, pm = seg_rows(perm_ptr, pos, end, E, HAS_PERM)
        y = tl.zeros([BLOCK_R, BLOCK_C], ACC) + bias[None, :]
        for k in range(0, CIN):
            xk = tl.load(x_ptr + row * CIN + k, mask=pm, other=0.0).to(ACC)
            wk = tl.load(w_ptr + cols * CIN + k, mask=cm, other=0.0).to(ACC)
            y += xk[:, None] * wk[None, :]
        valid = pm[:, None] & cm[None, :]
        best, bnan, bpos = argmax_merge(y, valid, pos, best, bnan, bpos)
    has = bpos >= 0
    if HAS_PERM:
        arg = tl.load(perm_ptr + bpos, mask=has & cm, other=-1).to(tl.int64)
    else:
        arg = bpos
    arg = tl.where(has, arg, -1)
    out = tl.where(has, tl.where(bnan > 0, float("nan"), best), 0.0)
    tl.store(out_ptr + s * CMID + cols, out.to(out_ptr.dtype.element_ty), mask=cm)
    tl.store(arg_ptr + s * CMID + cols, arg, mask=cm)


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


@triton_op("eswn_ops::triton_linear_segment_max", mutates_args=())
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
    ptr = ptr.contiguous()
    perm_arg = perm.contiguous() if perm is not None else ptr
    out = torch.empty((S, CMID), dtype=x.dtype, device=x.device)
    arg = torch.empty((S, CMID), dtype=torch.int64, device=x.device)
    BC = block_c(CMID, cap=64)
    BR = block_rows(BC, budget=1024, cap=32)
    wrap_triton(_lsm_fwd)[(S, triton.cdiv(CMID, BC))](
        x, weight, bias, ptr, perm_arg, out, arg, E, CIN, CMID,
        HAS_PERM=perm is not None, IS_F64=x.dtype == torch.float64, BLOCK_R=BR, BLOCK_C=BC)
    return out, arg


@_lsm_op.register_fake
def _lsm_fake(x, weight, bias, ptr, perm=None):
    S = ptr.shape[0] - 1
    C = weight.shape[0]
    return x.new_empty((S, C)), x.new_empty((S, C), dtype=torch.int64)


@triton_op("eswn_ops::triton_linear_segment_max_backward", mutates_args=())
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
    wrap_triton(_lsm_bwd_x)[(S, triton.cdiv(CIN, BK))](
        g, a, w, grad_x, E, CIN, CMID, IS_F64=f64, BLOCK_C=BCF, BLOCK_K=BK)
    # grad_weight / grad_bias: two-stage fixed-order reduction over segments
    nch = torch.sym_max(1, torch.sym_min(triton.cdiv(S, 16), 256))
    chunk = triton.cdiv(S, nch)
    nch = triton.cdiv(S, chunk)
    pw = torch.empty((nch, CMID, CIN), dtype=acc, device=x.device)
    pb = torch.empty((nch, CMID), dtype=acc, device=x.device)
    BC = block_c(CMID, cap=32)
    BK2 = block_c(CIN, cap=64)
    wrap_triton(_lsm_bwd_w_partial)[(nch, triton.cdiv(CMID, BC), triton.cdiv(CIN, BK2))](
        g, a, x, pw, pb, S, E, CIN, CMID, chunk, IS_F64=f64, BLOCK_C=BC, BLOCK_K=BK2)
    grad_w = torch.empty((CMID, CIN), dtype=weight.dtype, device=x.device)
    grad_b = torch.empty((CMID,), dtype=weight.dtype, device=x.device)
    BLK = 256
    wrap_triton(_sum_chunks)[(triton.cdiv(CMID * CIN, BLK),)](pw, grad_w, nch, CMID * CIN, BLOCK=BLK)
    wrap_triton(_sum_chunks)[(triton.cdiv(CMID, BLK),)](pb, grad_b, nch, CMID, BLOCK=BLK)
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


def linear_segment_max(x: Tensor, weight: Tensor, bias: Tensor, ptr: Tensor,
                       perm: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
    """segment_max(x @ weight.T + bias, ptr, perm) without materialising the product."""
    return torch.ops.eswn_ops.triton_linear_segment_max(x, weight, bias, ptr, perm)


def linear_segment_max_backward(grad_out: Tensor, arg: Tensor, x: Tensor,
                                weight: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    return torch.ops.eswn_ops.triton_linear_segment_max_backward(grad_out, arg, x, weight)
