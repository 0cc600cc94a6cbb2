"""segment_max / segment_max_backward (Triton).

Forward (v2, issue 5): grid (cdiv(S, SEGS), cdiv(C, BLOCK_C)); one program owns SEGS
consecutive segments and loads them as one (SEGS, BLOCK_R, BLOCK_C) tile per step (segment j
reads positions ptr[j] + r0 + r, r < BLOCK_R, masked past its end), so a program has SEGS
segments' rows in flight at once instead of one segment's. The tile is reduced along the rows
with one tuple reduction over (value, position) under a total order (``_utils.argmax_combine``:
NaN largest, ties to the smaller position, i.e. the first in segment order), then merged into
the running (value, position) of each segment and channel. ``out`` is the carried value of x
itself (bit-identical to x[arg]). Tile shape and num_warps come from ``CONFIG`` (see
``_utils.seg_tile``); offsets are int32 when E*C and S*C fit, else int64.

Backward: grad_x = zeros(num_rows, C); grid (cdiv(S, BLOCK_S), cdiv(C, BLOCK_C)); every
(s, c) with 0 <= arg[s, c] < num_rows stores grad_out[s, c] into grad_x[arg[s, c], c]. No
atomics: an arg produced by segment_max over disjoint segments (ptr/perm valid, which the
public wrappers check) has distinct rows per channel, so each cell is written at most once
and the result equals the contract's ordered "+=" exactly. (For a hand-made arg that repeats
a row within a channel the result is memory-safe but one of the duplicates wins.)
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
from eswn_ops.triton._utils import (any_zero, argmax_combine, block_c, block_rows, cdiv,
                                    check_float, check_segments, fits_int32, group_tile,
                                    seg_group, seg_tile, segment_index_args, store_argmax)

# Tile settings per grouping: the faster of the candidates measured on the H100 by
# benchmarks/tune_triton_ops.py (benchmarks/RESULTS.md, "Triton segment ops v2").
CONFIG = {
    "src": dict(budget=2048, row_factor=1.0, min_r=4, max_r=64, max_segs=16, num_warps=2),
    "perm": dict(budget=2048, row_factor=1.0, min_r=4, max_r=64, max_segs=16, num_warps=2),
}


@triton.jit
def _segment_max_fwd(x_ptr, ptr_ptr, perm_ptr, out_ptr, arg_ptr, S, E,
                     C: tl.constexpr, HAS_PERM: tl.constexpr, IDX64: tl.constexpr,
                     SEGS: tl.constexpr, BLOCK_R: tl.constexpr, BLOCK_C: tl.constexpr):
    segs, sm, start, n = seg_group(ptr_ptr, S, E, SEGS, IDX64)
    cols = tl.program_id(1) * BLOCK_C + tl.arange(0, BLOCK_C)
    cm = cols < C
    if IDX64:
        BIG: tl.constexpr = 0x7FFFFFFFFFFFFFFF
        bi = tl.full([SEGS, BLOCK_C], BIG, tl.int64)
    else:
        BIG: tl.constexpr = 0x7FFFFFFF
        bi = tl.full([SEGS, BLOCK_C], BIG, tl.int32)
    bv = tl.full([SEGS, BLOCK_C], float("-inf"), x_ptr.dtype.element_ty)
    maxn = tl.max(n, axis=0)
    for r0 in range(0, maxn, BLOCK_R):
        loc, m3, off = group_tile(perm_ptr, start, n, r0, E, cols, cm, C, BLOCK_R,
                                  HAS_PERM, IDX64)
        v = tl.load(x_ptr + off, mask=m3, other=float("-inf"))
        i3 = tl.where(m3, loc[None, :, None], BIG)
        tv, ti = tl.reduce((v, i3), 1, argmax_combine)
        bv, bi = argmax_combine(bv, bi, tv, ti)
    store_argmax(out_ptr, arg_ptr, perm_ptr, bv, bi, BIG, start, segs, sm, cols, cm, C,
                 HAS_PERM, IDX64)


@triton.jit
def _segment_max_bwd(g_ptr, arg_ptr, gx_ptr, S, C, R,
                     BLOCK_S: tl.constexpr, BLOCK_C: tl.constexpr):
    srow = tl.program_id(0).to(tl.int64) * BLOCK_S + tl.arange(0, BLOCK_S)
    cols = tl.program_id(1) * BLOCK_C + tl.arange(0, BLOCK_C)
    m = (srow[:, None] < S) & (cols[None, :] < C)
    off = srow[:, None] * C + cols[None, :]
    a = tl.load(arg_ptr + off, mask=m, other=-1).to(tl.int64)
    g = tl.load(g_ptr + off, mask=m, other=0.0)
    ok = m & (a >= 0) & (a < R)
    tl.store(gx_ptr + a * C + cols[None, :], g.to(gx_ptr.dtype.element_ty), mask=ok)


@triton_op_with_body("eswn_ops::triton_segment_max")
def _segment_max_op(x: Tensor, ptr: Tensor, perm: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
    check_float("x", x, 2)
    check_segments(x, ptr, perm)
    E, C = x.shape
    S = ptr.shape[0] - 1
    if any_zero(S, C):
        return (x.new_zeros((S, C)),
                torch.full((S, C), -1, dtype=torch.int64, device=x.device))
    x = x.contiguous()
    ptr, perm_arg, has_perm = segment_index_args(ptr, perm)
    out = torch.empty((S, C), dtype=x.dtype, device=x.device)
    arg = torch.empty((S, C), dtype=torch.int64, device=x.device)
    SEGS, BR, BC, nw = seg_tile(CONFIG["perm" if has_perm else "src"], C, E, S, has_perm)
    idx64 = not (fits_int32(E, C) and fits_int32(S + 1, C))
    launcher(_segment_max_fwd)[(cdiv(S, SEGS), cdiv(C, BC))](
        x, ptr, perm_arg, out, arg, S, E, C=C, HAS_PERM=has_perm, IDX64=idx64,
        SEGS=SEGS, BLOCK_R=BR, BLOCK_C=BC, num_warps=nw)
    return out, arg


@_segment_max_op.register_fake
def _segment_max_fake(x, ptr, perm=None):
    S = ptr.shape[0] - 1
    return x.new_empty((S, x.shape[1])), x.new_empty((S, x.shape[1]), dtype=torch.int64)


@triton_op_with_body("eswn_ops::triton_segment_max_backward")
def _segment_max_backward_op(grad_out: Tensor, arg: Tensor, num_rows: int) -> Tensor:
    S, C = grad_out.shape
    grad_x = grad_out.new_zeros((num_rows, C))
    if any_zero(S, C, num_rows):
        return grad_x
    g = grad_out.contiguous()
    a = arg.contiguous()
    BC = block_c(C)
    BS = block_rows(BC, budget=4096, cap=128)
    launcher(_segment_max_bwd)[(cdiv(S, BS), cdiv(C, BC))](
        g, a, grad_x, S, C, num_rows, BLOCK_S=BS, BLOCK_C=BC, num_warps=4)
    return grad_x


@_segment_max_backward_op.register_fake
def _segment_max_backward_fake(grad_out, arg, num_rows):
    return grad_out.new_empty((num_rows, grad_out.shape[1]))


def _setup(ctx, inputs, output):
    x, ptr, perm = inputs
    ctx.num_rows = x.shape[0]
    ctx.save_for_backward(output[1])


def _backward(ctx, grad_out, grad_arg):
    (arg,) = ctx.saved_tensors
    if grad_out is None:
        return None, None, None
    return segment_max_backward(grad_out, arg, ctx.num_rows), None, None


_segment_max_op.register_autograd(_backward, setup_context=_setup)
_SegmentMaxEager = eager_function(
    _segment_max_op, _setup, _backward,
    native=native_op("segment_max", "triton_segment_max", CONFIG))


def segment_max(x: Tensor, ptr: Tensor, perm: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
    """(out (S,C), arg (S,C) int64): per-segment max, first in segment order on ties."""
    if eager_ok(x, ptr, perm):
        return _SegmentMaxEager.call(x, ptr, perm)
    return torch.ops.eswn_ops.triton_segment_max(x, ptr, perm)


def segment_max_backward(grad_out: Tensor, arg: Tensor, num_rows: int) -> Tensor:
    if eager_ok(grad_out, arg):
        return _segment_max_backward_op.body(grad_out, arg, num_rows)
    return torch.ops.eswn_ops.triton_segment_max_backward(grad_out, arg, num_rows)
