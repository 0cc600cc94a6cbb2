"""segment_softmax / segment_softmax_backward (Triton).

v2 (issue 5): grid (cdiv(S, SEGS), cdiv(C, BLOCK_C)); one program owns SEGS consecutive
segments, loaded as (SEGS, BLOCK_R, BLOCK_C) tiles (segment j: positions ptr[j] + r0 + r).

Forward. When every segment of the group fits one tile (the common case) it is one pass in
registers: load, mx = NaN-propagating max along the rows (mx = 0 when it is not finite, as
the reference: the shift then does not matter, NaN/inf propagate), den = sum exp(x - mx),
store exp(x - mx) / den, or (log) x - mx - log(den): one read of x, one write of out.
Longer groups take two passes: an online max/sum (den rescaled by exp(old shift - new shift),
the shift being the running max where finite, else 0) and the store pass.
Backward, same tiling: dot = sum_seg(grad_out * out) (softmax) or sum_seg(grad_out) (log),
then grad_x = out * (grad_out - dot), or grad_out - exp(out) * dot; one pass when the group
fits one tile, else two.
Accumulation in fp32 (fp64 for fp64); fixed reduction trees (identical run to run). Outputs
are allocated uninitialised; rows in no segment (none for a valid ptr) are zeroed by the same
kernel (``_utils.zero_uncovered``).
"""
from __future__ import annotations

from typing import Optional

import torch
import triton
import triton.language as tl
from torch import Tensor

from eswn_ops.triton._eager import eager_function, eager_ok, triton_op_with_body
from eswn_ops.triton._launch import launcher
from eswn_ops.triton._native import native_op
from eswn_ops.triton._utils import (any_zero, cdiv, check_float, check_segments, fits_int32,
                                    group_tile, max_nan_combine, row_group_start, seg_tile,
                                    segment_index_args)

# Tile settings per grouping: the faster of the candidates measured on the H100 by
# benchmarks/tune_triton_ops.py (benchmarks/RESULTS.md, "Triton segment ops v2"); the
# backward entries are the untuned starting point (the sweep times the forward only).
CONFIG = {
    "src": dict(budget=2048, row_factor=1.0, min_r=4, max_r=64, max_segs=16, num_warps=2),
    "perm": dict(budget=2048, row_factor=1.0, min_r=4, max_r=64, max_segs=16, num_warps=2),
    "bwd_src": dict(budget=4096, row_factor=1.0, min_r=4, max_r=64, max_segs=16, num_warps=4),
    "bwd_perm": dict(budget=4096, row_factor=1.0, min_r=4, max_r=64, max_segs=16, num_warps=4),
}


@triton.jit
def _finite_shift(mx):
    fin = (mx == mx) & (mx != float("inf")) & (mx != float("-inf"))
    return tl.where(fin, mx, 0.0)


@triton.jit
def _softmax_fwd(x_ptr, ptr_ptr, perm_ptr, out_ptr, S, E,
                 C: tl.constexpr, HAS_PERM: tl.constexpr, LOG: tl.constexpr,
                 IS_F64: tl.constexpr, IDX64: tl.constexpr, SEGS: tl.constexpr,
                 BLOCK_R: tl.constexpr, BLOCK_C: tl.constexpr):
    ACC = tl.float64 if IS_F64 else tl.float32
    start, n, cols, cm = row_group_start(out_ptr, ptr_ptr, perm_ptr, S, E, C, SEGS, BLOCK_C,
                                         HAS_PERM, IDX64)
    maxn = tl.max(n, axis=0)
    if maxn <= BLOCK_R:
        loc, m3, off = group_tile(perm_ptr, start, n, 0, E, cols, cm, C, BLOCK_R,
                                  HAS_PERM, IDX64)
        v = tl.load(x_ptr + off, mask=m3, other=float("-inf")).to(ACC)
        mx = _finite_shift(tl.reduce(v, 1, max_nan_combine))
        sh = v - mx[:, None, :]
        ex = tl.exp(sh)
        den = tl.sum(tl.where(m3, ex, 0.0), axis=1)
        if LOG:
            y = sh - tl.log(den)[:, None, :]
        else:
            y = ex / den[:, None, :]
        tl.store(out_ptr + off, y.to(out_ptr.dtype.element_ty), mask=m3)
    else:
        mx = tl.full([SEGS, BLOCK_C], float("-inf"), ACC)
        den = tl.zeros([SEGS, BLOCK_C], ACC)
        for r0 in range(0, maxn, BLOCK_R):
            loc, m3, off = group_tile(perm_ptr, start, n, r0, E, cols, cm, C, BLOCK_R,
                                      HAS_PERM, IDX64)
            v = tl.load(x_ptr + off, mask=m3, other=float("-inf")).to(ACC)
            nmx = max_nan_combine(mx, tl.reduce(v, 1, max_nan_combine))
            s_old = _finite_shift(mx)
            s_new = _finite_shift(nmx)
            part = tl.sum(tl.where(m3, tl.exp(v - s_new[:, None, :]), 0.0), axis=1)
            den = tl.where(den == 0, 0.0, den * tl.exp(s_old - s_new)) + part
            mx = nmx
        shift = _finite_shift(mx)
        logden = tl.log(den)
        for r0 in range(0, maxn, BLOCK_R):
            loc, m3, off = group_tile(perm_ptr, start, n, r0, E, cols, cm, C, BLOCK_R,
                                      HAS_PERM, IDX64)
            v = tl.load(x_ptr + off, mask=m3, other=0.0).to(ACC)
            sh = v - shift[:, None, :]
            if LOG:
                y = sh - logden[:, None, :]
            else:
                y = tl.exp(sh) / den[:, None, :]
            tl.store(out_ptr + off, y.to(out_ptr.dtype.element_ty), mask=m3)


@triton.jit
def _softmax_bwd(g_ptr, o_ptr, ptr_ptr, perm_ptr, gx_ptr, S, E,
                 C: tl.constexpr, HAS_PERM: tl.constexpr, LOG: tl.constexpr,
                 IS_F64: tl.constexpr, IDX64: tl.constexpr, SEGS: tl.constexpr,
                 BLOCK_R: tl.constexpr, BLOCK_C: tl.constexpr):
    ACC = tl.float64 if IS_F64 else tl.float32
    start, n, cols, cm = row_group_start(gx_ptr, ptr_ptr, perm_ptr, S, E, C, SEGS, BLOCK_C,
                                         HAS_PERM, IDX64)
    maxn = tl.max(n, axis=0)
    if maxn <= BLOCK_R:
        loc, m3, off = group_tile(perm_ptr, start, n, 0, E, cols, cm, C, BLOCK_R,
                                  HAS_PERM, IDX64)
        g = tl.load(g_ptr + off, mask=m3, other=0.0).to(ACC)
        o = tl.load(o_ptr + off, mask=m3, other=0.0).to(ACC)
        if LOG:
            dot = tl.sum(g, axis=1)
            gx = g - tl.exp(o) * dot[:, None, :]
        else:
            dot = tl.sum(g * o, axis=1)
            gx = o * (g - dot[:, None, :])
        tl.store(gx_ptr + off, gx.to(gx_ptr.dtype.element_ty), mask=m3)
    else:
        dot = tl.zeros([SEGS, BLOCK_C], ACC)
        for r0 in range(0, maxn, BLOCK_R):
            loc, m3, off = group_tile(perm_ptr, start, n, r0, E, cols, cm, C, BLOCK_R,
                                      HAS_PERM, IDX64)
            g = tl.load(g_ptr + off, mask=m3, other=0.0).to(ACC)
            if LOG:
                dot += tl.sum(g, axis=1)
            else:
                dot += tl.sum(g * tl.load(o_ptr + off, mask=m3, other=0.0).to(ACC), axis=1)
        for r0 in range(0, maxn, BLOCK_R):
            loc, m3, off = group_tile(perm_ptr, start, n, r0, E, cols, cm, C, BLOCK_R,
                                      HAS_PERM, IDX64)
            g = tl.load(g_ptr + off, mask=m3, other=0.0).to(ACC)
            o = tl.load(o_ptr + off, mask=m3, other=0.0).to(ACC)
            if LOG:
                gx = g - tl.exp(o) * dot[:, None, :]
            else:
                gx = o * (g - dot[:, None, :])
            tl.store(gx_ptr + off, gx.to(gx_ptr.dtype.element_ty), mask=m3)


def _launch(kernel, key, tensors, ptr, perm, out, E, C, log, dtype):
    S = ptr.shape[0] - 1
    ptr, perm_arg, has_perm = segment_index_args(ptr, perm)
    SEGS, BR, BC, nw = seg_tile(CONFIG[key + ("perm" if has_perm else "src")], C, E, S, has_perm)
    launcher(kernel)[(cdiv(S, SEGS), cdiv(C, BC))](
        *tensors, ptr, perm_arg, out, S, E, C=C, HAS_PERM=has_perm, LOG=log,
        IS_F64=dtype == torch.float64, IDX64=not fits_int32(E, C), SEGS=SEGS, BLOCK_R=BR,
        BLOCK_C=BC, num_warps=nw)


@triton_op_with_body("eswn_ops::triton_segment_softmax")
def _softmax_op(x: Tensor, ptr: Tensor, perm: Optional[Tensor] = None, log: bool = False) -> Tensor:
    check_float("x", x, 2)
    check_segments(x, ptr, perm)
    E, C = x.shape
    S = ptr.shape[0] - 1
    if any_zero(S, C, E):
        return torch.zeros_like(x, memory_format=torch.contiguous_format)
    out = torch.empty_like(x, memory_format=torch.contiguous_format)
    _launch(_softmax_fwd, "", (x.contiguous(),), ptr, perm, out, E, C, log, x.dtype)
    return out


@_softmax_op.register_fake
def _softmax_fake(x, ptr, perm=None, log=False):
    return torch.empty_like(x, memory_format=torch.contiguous_format)


@triton_op_with_body("eswn_ops::triton_segment_softmax_backward")
def _softmax_backward_op(grad_out: Tensor, out: Tensor, ptr: Tensor,
                         perm: Optional[Tensor] = None, log: bool = False) -> Tensor:
    E, C = out.shape
    S = ptr.shape[0] - 1
    if any_zero(S, C, E):
        return torch.zeros_like(out, memory_format=torch.contiguous_format)
    grad_x = torch.empty_like(out, memory_format=torch.contiguous_format)
    _launch(_softmax_bwd, "bwd_", (grad_out.contiguous(), out.contiguous()), ptr, perm, grad_x,
            E, C, log, out.dtype)
    return grad_x


@_softmax_backward_op.register_fake
def _softmax_backward_fake(grad_out, out, ptr, perm=None, log=False):
    return torch.empty_like(out, memory_format=torch.contiguous_format)


def _setup(ctx, inputs, output):
    x, ptr, perm, log = inputs
    ctx.log = log
    ctx.save_for_backward(output, ptr, perm)


def _backward(ctx, grad):
    out, ptr, perm = ctx.saved_tensors
    if grad is None:
        return None, None, None, None
    return segment_softmax_backward(grad, out, ptr, perm, ctx.log), None, None, None


_softmax_op.register_autograd(_backward, setup_context=_setup)
_SoftmaxEager = eager_function(
    _softmax_op, _setup, _backward,
    native=native_op("segment_softmax", "triton_segment_softmax", CONFIG))


def segment_softmax(x: Tensor, ptr: Tensor, perm: Optional[Tensor] = None, log: bool = False) -> Tensor:
    """Per-segment, per-channel (log-)softmax of x (E, C). A 1-D x is treated as (E, 1)."""
    if x.dim() == 1:
        return segment_softmax(x[:, None], ptr, perm, log)[:, 0]
    if eager_ok(x, ptr, perm):
        return _SoftmaxEager.call(x, ptr, perm, log)
    return torch.ops.eswn_ops.triton_segment_softmax(x, ptr, perm, log)


def segment_softmax_backward(grad_out: Tensor, out: Tensor, ptr: Tensor,
                             perm: Optional[Tensor] = None, log: bool = False) -> Tensor:
    if eager_ok(grad_out, out, ptr, perm):
        return _softmax_backward_op.body(grad_out, out, ptr, perm, log)
    return torch.ops.eswn_ops.triton_segment_softmax_backward(grad_out, out, ptr, perm, log)
