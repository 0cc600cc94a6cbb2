"""The public ops: validation, backend choice, and (for the compiled library) fake kernels and
autograd registered through ``torch.library``.

Each public function takes exactly the arguments of ../shared/DESIGN.md section 2. The
compiled ops live in ``torch.ops.eswn_ops`` (schemas in csrc/registration.cpp); their backward
passes are ops too (``*_backward``), so the autograd formulas below hold no arithmetic of their
own beyond reshaping, and torch.compile can trace them.
"""
from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor

from eswn_ops import _lib
from eswn_ops import _validate as V
from eswn_ops import reference

__all__ = [
    "radius_edges",
    "segment_max",
    "linear_segment_max",
    "segment_mean_gather",
    "segment_softmax",
    "segment_log_softmax",
]


def _triton_op(name: str):
    # the package functions: torch.ops.eswn_ops.triton_* under torch.compile, the op bodies
    # directly in plain eager mode (eswn_ops/triton/_eager.py)
    import eswn_ops.triton as T

    return getattr(T, name)


def _op(name: str, backend: str):
    if backend == "triton":
        return _triton_op(name)
    fast = _COMPILED.get(name)
    if fast is None:
        fast = _COMPILED[name] = _compiled_call(name)
    return fast


_COMPILED = {}  # op name -> its _compiled_call


def _compiled_call(name: str):
    """``torch.ops.eswn_ops.<name>``, called below the Autograd key when autograd has nothing
    to record (plain eager mode, plain tensors, no input requiring grad or grad mode off).

    Why: the autograd formulas are registered with ``torch.library.register_autograd``, whose
    kernel at the Autograd key is Python (torch/_library/autograd.py: a metadata object, a
    context manager and a Python ``redispatch``) and runs on every call, with or without
    grad. On the 2-core development CPU that is ~11 of radius_edges' 18 us and ~7 of
    segment_max's 19 us of dispatch per call (2026-12-24, tiny inputs); on the GPU the ops
    at the training size are bound by host time, and radius_edges is timed from an idle GPU,
    so the host path before its first kernel is part of its time. Below autograd the
    dispatcher goes straight to the backend kernel; the outputs are what the op returns
    either way (they do not require grad here). Under torch.compile, a torch dispatch mode
    (fake tensors, make_fx, functionalization), functorch transforms or tensor subclasses,
    the full dispatch runs as before."""
    op = getattr(torch.ops.eswn_ops, name)
    default = op.default
    below = torch._C._AutoDispatchBelowAutograd
    plain = _lib.PLAIN_TENSORS

    def call(*args):
        if not _lib.plain_eager_mode():
            return op(*args)
        grad = torch.is_grad_enabled()
        for a in args:  # a loop, not all(<generator>): this path is a few us long
            if isinstance(a, Tensor) and (type(a) not in plain or (grad and a.requires_grad)):
                return op(*args)
        with below():
            return default(*args)

    return call


# --------------------------------------------------------------------------------------------
# public functions
# --------------------------------------------------------------------------------------------
def radius_edges(
    xa: Tensor,
    xb: Tensor,
    ptr_a: Tensor,
    ptr_b: Tensor,
    r: float,
    max_neighbors: Optional[int] = None,
    max_edges: Optional[int] = None,
) -> Tuple[Tensor, Tensor, Tensor]:
    """Edges (n, m) of the same pair with ||xa[n] - xb[m]||_2 <= r, in (src, dst) order.

    Returns ``(src, dst, dist)``: int64 A-node ids, int64 B-node ids, and the distances (in the
    dtype of xa, differentiable w.r.t. xa and xb). ``max_neighbors=k`` keeps each A-node's k
    nearest (ties: smaller dst); ``max_edges`` raises ValueError, stating the count, before the
    result is allocated. No N x M buffer is ever built.
    """
    V.features(xa, "xa", (2,))
    V.features(xb, "xb", (2,))
    if xa.dtype != xb.dtype:
        raise TypeError(f"xb must have the dtype of xa ({xa.dtype}), got {xb.dtype}")
    V.same_device(xa, "xa", xb, "xb")
    if xa.shape[1] != xb.shape[1]:
        raise ValueError(
            f"xa and xb must have the same feature size, got {xa.shape[1]} and {xb.shape[1]}"
        )
    V.same_device(xa, "xa", V.tensor(ptr_a, "ptr_a"), "ptr_a")
    V.same_device(xa, "xa", V.tensor(ptr_b, "ptr_b"), "ptr_b")
    be = _lib.resolve("radius_edges", xa.device)
    # The compiled op checks the offsets' values itself, on the host copy of ptr_a / ptr_b it
    # needs anyway (csrc: check_offsets), the Triton op likewise on its host copy; both check
    # finiteness in the host read that sizes their output, raising ValueError naming
    # ptr_a / ptr_b / xa / xb before anything is allocated. Checking here as well cost ~8
    # host syncs and five isfinite kernels (~0.12 ms of GPU time at B = 8, N = M = 4096,
    # D = 240) per call on the GPU.
    if be in ("compiled", "triton"):  # both ops check the offsets' values themselves
        V.ptr_shape(ptr_a, "ptr_a")
        V.ptr_shape(ptr_b, "ptr_b")
    else:
        V.ptr(ptr_a, xa.shape[0], "ptr_a", "xa")
        V.ptr(ptr_b, xb.shape[0], "ptr_b", "xb")
    if ptr_a.numel() != ptr_b.numel():
        raise ValueError(
            f"ptr_a and ptr_b must describe the same number of pairs, got {ptr_a.numel() - 1} "
            f"and {ptr_b.numel() - 1}"
        )
    r = V.radius(r)
    k = V.optional_count(max_neighbors, "max_neighbors")
    cap = V.optional_count(max_edges, "max_edges")
    if be == "reference":
        V.finite(xa, "xa")
        V.finite(xb, "xb")
        return reference.radius_edges(
            xa, xb, ptr_a, ptr_b, r, None if k < 0 else k, None if cap < 0 else cap
        )
    return _op("radius_edges", be)(xa, xb, ptr_a, ptr_b, r, k, cap)


def _segment_inputs(x: Tensor, ptr: Tensor, perm: Optional[Tensor], dims=(2,)) -> None:
    V.features(x, "x", dims)
    V.same_device(x, "x", V.tensor(ptr, "ptr"), "ptr")
    if perm is not None:
        V.same_device(x, "x", V.tensor(perm, "perm"), "perm")
    V.ptr(ptr, x.shape[0], "ptr", "x")
    V.perm(perm, x.shape[0], "perm", "x")


def segment_max(x: Tensor, ptr: Tensor, perm: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
    """Per segment and channel, the maximum of x and the row attaining it (first in segment
    order on ties; NaN propagates). Empty segment: 0 and -1. x is (E, C) or (E,)."""
    _segment_inputs(x, ptr, perm, (1, 2))
    if x.dim() == 1:
        out, arg = segment_max(x[:, None], ptr, perm)
        return out[:, 0], arg[:, 0]
    be = _lib.resolve("segment_max", x.device)
    if be == "reference":
        return reference.segment_max(x, ptr, perm)
    return _op("segment_max", be)(x, ptr, perm)


def linear_segment_max(
    x: Tensor, weight: Tensor, bias: Tensor, ptr: Tensor, perm: Optional[Tensor] = None
) -> Tuple[Tensor, Tensor]:
    """segment_max(x @ weight.T + bias, ptr, perm) without materialising the product."""
    _segment_inputs(x, ptr, perm)
    V.features(weight, "weight", (2,))
    V.features(bias, "bias", (1,))
    V.same_device(x, "x", weight, "weight")
    V.same_device(x, "x", bias, "bias")
    if weight.dtype != x.dtype or bias.dtype != x.dtype:
        raise TypeError(
            f"weight and bias must have the dtype of x ({x.dtype}), got {weight.dtype} and "
            f"{bias.dtype}"
        )
    if weight.shape[1] != x.shape[1]:
        raise ValueError(
            f"weight must be (Cmid, {x.shape[1]}) to match x, got {tuple(weight.shape)}"
        )
    if bias.shape[0] != weight.shape[0]:
        raise ValueError(f"bias must have {weight.shape[0]} entries, got {bias.shape[0]}")
    be = _lib.resolve("linear_segment_max", x.device, x.numel())
    if be == "reference":
        return reference.linear_segment_max(x, weight, bias, ptr, perm)
    return _op("linear_segment_max", be)(x, weight, bias, ptr, perm)


def segment_mean_gather(x: Tensor, ptr: Tensor, perm: Optional[Tensor] = None) -> Tensor:
    """Every row receives the mean of its own segment (rows in no segment get 0)."""
    _segment_inputs(x, ptr, perm, (1, 2))
    if x.dim() == 1:
        return segment_mean_gather(x[:, None], ptr, perm)[:, 0]
    be = _lib.resolve("segment_mean_gather", x.device)
    if be == "reference":
        return reference.segment_mean_gather(x, ptr, perm)
    return _op("segment_mean_gather", be)(x, ptr, perm)


def _softmax(x: Tensor, ptr: Tensor, perm: Optional[Tensor], log: bool) -> Tensor:
    _segment_inputs(x, ptr, perm, (1, 2))
    if x.dim() == 1:
        return _softmax(x[:, None], ptr, perm, log)[:, 0]
    be = _lib.resolve("segment_softmax", x.device)
    if be == "reference":
        return reference._segment_softmax(x, ptr, perm, log)
    return _op("segment_softmax", be)(x, ptr, perm, log)


def segment_softmax(x: Tensor, ptr: Tensor, perm: Optional[Tensor] = None) -> Tensor:
    """Softmax within each segment, per channel; x is (E,) or (E, C)."""
    return _softmax(x, ptr, perm, False)


def segment_log_softmax(x: Tensor, ptr: Tensor, perm: Optional[Tensor] = None) -> Tensor:
    """Log of segment_softmax, computed stably (for losses)."""
    return _softmax(x, ptr, perm, True)


# --------------------------------------------------------------------------------------------
# fake kernels and autograd of the compiled ops
# --------------------------------------------------------------------------------------------
def _register_compiled() -> None:
    lib = "eswn_ops::"

    @torch.library.register_fake(lib + "radius_edges")
    def _(xa, xb, ptr_a, ptr_b, r, max_neighbors=-1, max_edges=-1):
        n = torch.library.get_ctx().new_dynamic_size()
        return (xa.new_empty(n, dtype=torch.long), xa.new_empty(n, dtype=torch.long),
                xa.new_empty(n))

    @torch.library.register_fake(lib + "radius_edges_backward")
    def _(grad_dist, xa, xb, src, dst, dist):
        return torch.empty_like(xa), torch.empty_like(xb)

    @torch.library.register_fake(lib + "segment_max")
    def _(x, ptr, perm=None):
        shape = (ptr.shape[0] - 1, x.shape[1])
        return x.new_empty(shape), x.new_empty(shape, dtype=torch.long)

    @torch.library.register_fake(lib + "segment_max_backward")
    def _(grad_out, arg, num_rows):
        return grad_out.new_empty((num_rows, grad_out.shape[1]))

    @torch.library.register_fake(lib + "linear_segment_max")
    def _(x, weight, bias, ptr, perm=None):
        shape = (ptr.shape[0] - 1, weight.shape[0])
        return x.new_empty(shape), x.new_empty(shape, dtype=torch.long)

    @torch.library.register_fake(lib + "linear_segment_max_backward")
    def _(grad_out, arg, x, weight):
        return torch.empty_like(x), torch.empty_like(weight), weight.new_empty(weight.shape[0])

    @torch.library.register_fake(lib + "segment_mean_gather")
    def _(x, ptr, perm=None):
        return torch.empty_like(x)

    @torch.library.register_fake(lib + "segment_softmax")
    def _(x, ptr, perm=None, log=False):
        return torch.empty_like(x)

    @torch.library.register_fake(lib + "segment_softmax_backward")
    def _(grad_out, out, ptr, perm=None, log=False):
        return torch.empty_like(grad_out)

    ops = torch.ops.eswn_ops

    # radius_edges: dist is differentiable w.r.t. xa and xb
    def setup_radius(ctx, inputs, output):
        xa, xb = inputs[0], inputs[1]
        src, dst, dist = output
        ctx.save_for_backward(xa, xb, src, dst, dist)

    def backward_radius(ctx, grad_src, grad_dst, grad_dist):
        xa, xb, src, dst, dist = ctx.saved_tensors
        if grad_dist is None:
            return None, None, None, None, None, None, None
        gxa, gxb = ops.radius_edges_backward(grad_dist, xa, xb, src, dst, dist)
        return gxa, gxb, None, None, None, None, None

    torch.library.register_autograd(lib + "radius_edges", backward_radius,
                                    setup_context=setup_radius)

    def setup_max(ctx, inputs, output):
        ctx.num_rows = inputs[0].shape[0]
        ctx.save_for_backward(output[1])

    def backward_max(ctx, grad_out, grad_arg):
        (arg,) = ctx.saved_tensors
        return ops.segment_max_backward(grad_out, arg, ctx.num_rows), None, None

    torch.library.register_autograd(lib + "segment_max", backward_max, setup_context=setup_max)

    def setup_lin(ctx, inputs, output):
        x, weight = inputs[0], inputs[1]
        ctx.save_for_backward(x, weight, output[1])

    def backward_lin(ctx, grad_out, grad_arg):
        x, weight, arg = ctx.saved_tensors
        gx, gw, gb = ops.linear_segment_max_backward(grad_out, arg, x, weight)
        return gx, gw, gb, None, None

    torch.library.register_autograd(lib + "linear_segment_max", backward_lin,
                                    setup_context=setup_lin)

    def setup_mean(ctx, inputs, output):
        ptr, perm = inputs[1], inputs[2]
        ctx.has_perm = perm is not None
        ctx.save_for_backward(ptr, perm if perm is not None else ptr)

    def backward_mean(ctx, grad):
        ptr, perm = ctx.saved_tensors
        # the op is its own adjoint (a symmetric averaging operator)
        return ops.segment_mean_gather(grad, ptr, perm if ctx.has_perm else None), None, None

    torch.library.register_autograd(lib + "segment_mean_gather", backward_mean,
                                    setup_context=setup_mean)

    def setup_softmax(ctx, inputs, output):
        ptr, perm, log = inputs[1], inputs[2], inputs[3]
        ctx.log = log
        ctx.has_perm = perm is not None
        ctx.save_for_backward(output, ptr, perm if perm is not None else ptr)

    def backward_softmax(ctx, grad):
        out, ptr, perm = ctx.saved_tensors
        gx = ops.segment_softmax_backward(grad, out, ptr, perm if ctx.has_perm else None, ctx.log)
        return gx, None, None, None

    torch.library.register_autograd(lib + "segment_softmax", backward_softmax,
                                    setup_context=setup_softmax)


if _lib.LIB_LOADED:
    _register_compiled()
