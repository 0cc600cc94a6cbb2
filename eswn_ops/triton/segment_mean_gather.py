"""segment_mean_gather (Triton); the op is its own adjoint.

v2 (issue 5): grid (cdiv(S, SEGS), cdiv(C, BLOCK_C)); one program owns SEGS consecutive
segments, loaded as (SEGS, BLOCK_R, BLOCK_C) tiles (segment j: positions ptr[j] + r0 + r).
When every segment of the group fits one tile (the common case) the program reads its rows
once, sums them along the rows (fp32, fp64 for fp64; a fixed reduction tree, so results are
identical run to run), and stores the mean to the same rows: one read of x and perm, one
write of out. Longer groups sum chunk by chunk, then store in a second loop (re-reading perm,
not x). mean = sum / max(count, 1) with count = ptr[s+1]-ptr[s]. The output is allocated
uninitialised; rows in no segment (positions outside [ptr[0], ptr[S]), none for a valid ptr)
are zeroed by the same kernel (``_utils.zero_uncovered``).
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
                                    group_tile, row_group_start, seg_tile, segment_index_args)

# Tile settings per grouping: the faster of the candidates measured on the H100 by
# benchmarks/tune_triton_ops.py (benchmarks/RESULTS.md, "Triton segment ops v2").
CONFIG = {
    "src": dict(budget=4096, row_factor=1.0, min_r=4, max_r=64, max_segs=16, num_warps=4),
    "perm": dict(budget=2048, row_factor=1.0, min_r=4, max_r=64, max_segs=16, num_warps=2),
}


@triton.jit
def _mean_gather_kernel(x_ptr, ptr_ptr, perm_ptr, out_ptr, S, E,
                        C: tl.constexpr, HAS_PERM: tl.constexpr, IS_F64: tl.constexpr,
                        IDX64: tl.constexpr, SEGS: tl.constexpr, BLOCK_R: tl.constexpr,
                        BLOCK_C: tl.constexpr):
    ACC = tl.float64 if IS_F64 else tl.float32
    start, n, cols, cm = row_group_start(out_ptr, ptr_ptr, perm_ptr, S, E, C, SEGS, BLOCK_C,
                                         HAS_PERM, IDX64)
    cnt = tl.maximum(n, 1).to(ACC)
    maxn = tl.max(n, axis=0)
    if maxn <= BLOCK_R:
        loc, m3, off = group_tile(perm_ptr, start, n, 0, E, cols, cm, C, BLOCK_R,
                                  HAS_PERM, IDX64)
        v = tl.load(x_ptr + off, mask=m3, other=0.0).to(ACC)
        mean = tl.sum(v, axis=1) / cnt[:, None]
        val = tl.zeros([SEGS, BLOCK_R, BLOCK_C], ACC) + mean[:, None, :]
        tl.store(out_ptr + off, val.to(out_ptr.dtype.element_ty), mask=m3)
    else:
        acc = tl.zeros([SEGS, BLOCK_C], ACC)
        for r0 in range(0, maxn, BLOCK_R):
            loc, m3, off = group_tile(perm_ptr, start, n, r0, E, cols, cm, C, BLOCK_R,
                                      HAS_PERM, IDX64)
            v = tl.load(x_ptr + off, mask=m3, other=0.0).to(ACC)
            acc += tl.sum(v, axis=1)
        mean = acc / cnt[:, None]
        val = (tl.zeros([SEGS, BLOCK_R, BLOCK_C], ACC)
               + mean[:, None, :]).to(out_ptr.dtype.element_ty)
        for r0 in range(0, maxn, BLOCK_R):
            loc, m3, off = group_tile(perm_ptr, start, n, r0, E, cols, cm, C, BLOCK_R,
                                      HAS_PERM, IDX64)
            tl.store(out_ptr + off, val, mask=m3)


@triton_op_with_body("eswn_ops::triton_segment_mean_gather")
def _mean_gather_op(x: Tensor, ptr: Tensor, perm: Optional[Tensor] = None) -> Tensor:
    check_float("x", x, 2)
    check_segments(x, ptr, perm)
    E, C = x.shape
    S = ptr.shape[0] - 1
    if any_zero(S, C, E):
        return torch.zeros_like(x, memory_format=torch.contiguous_format)
    out = torch.empty_like(x, memory_format=torch.contiguous_format)
    x = x.contiguous()
    ptr, perm_arg, has_perm = segment_index_args(ptr, perm)
    SEGS, BR, BC, nw = seg_tile(CONFIG["perm" if has_perm else "src"], C, E, S, has_perm)
    launcher(_mean_gather_kernel)[(cdiv(S, SEGS), cdiv(C, BC))](
        x, ptr, perm_arg, out, S, E, C=C, HAS_PERM=has_perm,
        IS_F64=x.dtype == torch.float64, IDX64=not fits_int32(E, C),
        SEGS=SEGS, BLOCK_R=BR, BLOCK_C=BC, num_warps=nw)
    return out


@_mean_gather_op.register_fake
def _mean_gather_fake(x, ptr, perm=None):
    return torch.empty_like(x, memory_format=torch.contiguous_format)


def _setup(ctx, inputs, output):
    x, ptr, perm = inputs
    ctx.save_for_backward(ptr, perm)


def _backward(ctx, grad):
    ptr, perm = ctx.saved_tensors
    if grad is None:
        return None, None, None
    return segment_mean_gather(grad, ptr, perm), None, None


_mean_gather_op.register_autograd(_backward, setup_context=_setup)
_MeanGatherEager = eager_function(
    _mean_gather_op, _setup, _backward,
    native=native_op("segment_mean_gather", "triton_segment_mean_gather", CONFIG))


def segment_mean_gather(x: Tensor, ptr: Tensor, perm: Optional[Tensor] = None) -> Tensor:
    """out[perm[p]] = mean of x over the segment holding position p; other rows 0."""
    if eager_ok(x, ptr, perm):
        return _MeanGatherEager.call(x, ptr, perm)
    return torch.ops.eswn_ops.triton_segment_mean_gather(x, ptr, perm)
