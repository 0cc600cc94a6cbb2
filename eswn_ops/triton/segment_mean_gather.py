"""segment_mean_gather (Triton); the op is its own adjoint.

Grid (S, cdiv(C, BLOCK_C)). Pass 1 sums the segment's rows tile by tile (BLOCK_R rows) into a
(BLOCK_R, BLOCK_C) accumulator (fp32, fp64 for fp64), reduced once at the end: a fixed order,
so results are identical run to run. mean = sum / max(count, 1) with count = ptr[s+1]-ptr[s].
Pass 2 writes the mean to every row of the segment. The output starts as zeros, so rows in
no segment are 0.
"""
from __future__ import annotations

from typing import Optional

import torch
import triton
import triton.language as tl
from torch import Tensor
from torch.library import triton_op, wrap_triton

from eswn_ops.triton._utils import any_zero, block_c, block_rows, check_float, check_segments, seg_bounds, seg_rows


@triton.jit
def _mean_gather_kernel(x_ptr, ptr_ptr, perm_ptr, out_ptr, E, C,
                        HAS_PERM: tl.constexpr, IS_F64: tl.constexpr,
                        BLOCK_R: tl.constexpr, BLOCK_C: tl.constexpr):
    ACC = tl.float64 if IS_F64 else tl.float32
    s = tl.program_id(0).to(tl.int64)
    cols = tl.program_id(1) * BLOCK_C + tl.arange(0, BLOCK_C)
    cm = cols < C
    start, end = seg_bounds(ptr_ptr, s, E)
    acc = tl.zeros([BLOCK_R, BLOCK_C], ACC)
    for p in range(start, end, BLOCK_R):
        pos = p + tl.arange(0, BLOCK_R)
        row, pm = seg_rows(perm_ptr, pos, end, E, HAS_PERM)
        m = pm[:, None] & cm[None, :]
        acc += tl.load(x_ptr + row[:, None] * C + cols[None, :], mask=m, other=0.0).to(ACC)
    cnt = tl.maximum(end - start, 1).to(ACC)
    mean = tl.sum(acc, axis=0) / cnt
    val = (tl.zeros([BLOCK_R, BLOCK_C], ACC) + mean[None, :]).to(out_ptr.dtype.element_ty)
    for p in range(start, end, BLOCK_R):
        pos = p + tl.arange(0, BLOCK_R)
        row, pm = seg_rows(perm_ptr, pos, end, E, HAS_PERM)
        m = pm[:, None] & cm[None, :]
        tl.store(out_ptr + row[:, None] * C + cols[None, :], val, mask=m)


@triton_op("eswn_ops::triton_segment_mean_gather", mutates_args=())
def _mean_gather_op(x: Tensor, ptr: Tensor, perm: Optional[Tensor] = None) -> Tensor:
    check_float("x", x, 2)
    check_segments(x, ptr, perm)
    E, C = x.shape
    S = ptr.shape[0] - 1
    out = torch.zeros_like(x, memory_format=torch.contiguous_format)
    if any_zero(S, C):
        return out
    x = x.contiguous()
    ptr = ptr.contiguous()
    perm_arg = perm.contiguous() if perm is not None else ptr
    BC = block_c(C)
    BR = block_rows(BC)
    wrap_triton(_mean_gather_kernel)[(S, triton.cdiv(C, BC))](
        x, ptr, perm_arg, out, E, C, HAS_PERM=perm is not None,
        IS_F64=x.dtype == torch.float64, BLOCK_R=BR, BLOCK_C=BC)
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


def segment_mean_gather(x: Tensor, ptr: Tensor, perm: Optional[Tensor] = None) -> Tensor:
    """out[perm[p]] = mean of x over the segment holding position p; other rows 0."""
    return torch.ops.eswn_ops.triton_segment_mean_gather(x, ptr, perm)
