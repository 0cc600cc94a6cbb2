"""Shared helpers of the Triton backend (no triton import at module level beyond the guard).

* ``acc_dtype`` / ``tl_acc``: accumulation dtype per contract (fp64 for fp64, else fp32).
* ``block_c``: channel block = next_power_of_2(C) (capped; the grid's 2nd axis covers the rest).
* ``interpreter_compat``: Triton 3.6's interpreter turns scalar tensors into Python ints with
  ``int(ndarray)``, which NumPy >= 2.4 rejects for 1-element arrays of rank 1 (the
  interpreter represents scalars that way). Every ``for p in range(start, end, BLOCK)`` with
  data-dependent bounds hits that. When TRITON_INTERPRET=1 we wrap the interpreter's tensor
  patcher so that ``__index__`` uses ``.item()``. Compiled kernels are unaffected.
"""
from __future__ import annotations

import os

import torch
import triton

MAX_BLOCK_C = 128


def interpreting() -> bool:
    return os.environ.get("TRITON_INTERPRET", "0") == "1"


def _install_interpreter_compat() -> None:
    if not interpreting():
        return
    try:
        from triton.runtime import interpreter as _interp
    except Exception:  # pragma: no cover - layout differs between triton versions
        return
    orig = getattr(_interp, "_patch_lang_tensor", None)
    if orig is None or getattr(orig, "_eswn_compat", False):
        return

    def _index(self):
        return int(self.handle.data.reshape(-1)[0])

    def patched(tensor, scope):
        orig(tensor, scope)
        scope.set_attr(tensor, "__index__", _index)

    patched._eswn_compat = True
    _interp._patch_lang_tensor = patched


_install_interpreter_compat()


def acc_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


def is_f64(dtype: torch.dtype) -> bool:
    return dtype == torch.float64


def block_c(c: int, cap: int = MAX_BLOCK_C) -> int:
    return max(1, min(triton.next_power_of_2(max(int(c), 1)), cap))


def block_rows(bc: int, budget: int = 2048, cap: int = 32) -> int:
    """Rows per tile so that BLOCK_R * BLOCK_C stays near ``budget`` elements."""
    r = max(1, budget // max(bc, 1))
    return max(1, min(triton.next_power_of_2(r), cap))


FLOAT_DTYPES = (torch.float32, torch.float64, torch.float16, torch.bfloat16)
INDEX_DTYPES = (torch.int32, torch.int64)


def check_float(name: str, t: torch.Tensor, ndim: int) -> None:
    if t.dtype not in FLOAT_DTYPES:
        raise TypeError(f"{name} must be a floating tensor, got {t.dtype}")
    if t.dim() != ndim:
        raise ValueError(f"{name} must be {ndim}-D, got shape {tuple(t.shape)}")


def check_index(name: str, t: torch.Tensor, device: torch.device) -> None:
    if t.dtype not in INDEX_DTYPES:
        raise TypeError(f"{name} must be int32 or int64, got {t.dtype}")
    if t.dim() != 1:
        raise ValueError(f"{name} must be 1-D, got shape {tuple(t.shape)}")
    if t.device != device:
        raise ValueError(f"{name} is on {t.device}, expected {device}")


def check_segments(x: torch.Tensor, ptr: torch.Tensor, perm) -> None:
    """Cheap (host-sync-free) checks shared by the segment ops."""
    check_index("ptr", ptr, x.device)
    if ptr.numel() < 1:
        raise ValueError("ptr must have at least one entry (S+1 offsets)")
    if perm is not None:
        check_index("perm", perm, x.device)
        # torch._check_value: ValueError in eager, a deferred runtime assert (no guard) when
        # the sizes are unbacked symbols under torch.compile
        torch._check_value(perm.numel() == x.shape[0],
                           lambda: f"perm has {perm.numel()} entries, expected x.size(0) = {x.shape[0]}")


# ----------------------------------------------------------------------------------------
# shared device helpers
# ----------------------------------------------------------------------------------------
import triton.language as tl  # noqa: E402


@triton.jit
def seg_bounds(ptr_ptr, s, P):
    """[start, end) of segment s, clamped to [0, P] and end >= start (bad ptr never reads OOB)."""
    start = tl.load(ptr_ptr + s).to(tl.int64)
    end = tl.load(ptr_ptr + s + 1).to(tl.int64)
    start = tl.minimum(tl.maximum(start, 0), P)
    end = tl.minimum(tl.maximum(end, start), P)
    return start, end


@triton.jit
def seg_rows(perm_ptr, pos, end, E, HAS_PERM: tl.constexpr):
    """Rows of positions ``pos`` (< end) and their validity mask; rows outside [0, E) are
    dropped (masked), so a bad perm never addresses memory out of bounds."""
    pm = pos < end
    if HAS_PERM:
        row = tl.load(perm_ptr + pos, mask=pm, other=0).to(tl.int64)
        pm = pm & (row >= 0) & (row < E)
        row = tl.where(pm, row, 0)
    else:
        row = pos
    return row, pm


@triton.jit
def argmax_merge(v, valid, pos, best, bnan, bpos):
    """Merge a (BLOCK_R, BLOCK_C) tile ``v`` (positions ``pos`` (BLOCK_R,), mask ``valid``)
    into the running (best value, best-is-NaN, best position) of each channel.

    Order rule: NaN > +inf > ... > -inf; ties (and NaN vs NaN) go to the smaller position,
    i.e. the first in segment order. bpos < 0 means "nothing seen yet".
    """
    isn = (v != v) & valid
    key = tl.where(valid, tl.where(isn, float("inf"), v), float("-inf"))
    tnan = tl.max(isn.to(tl.int32), axis=0)
    tbest = tl.max(key, axis=0)
    hit = valid & (key == tbest[None, :]) & (isn.to(tl.int32) == tnan[None, :])
    big = 0x7FFFFFFFFFFFFFFF
    pos2 = pos[:, None].to(tl.int64) + tl.zeros_like(v).to(tl.int64)
    tpos = tl.min(tl.where(hit, pos2, big), axis=0)
    found = tpos != big
    take = found & ((bpos < 0) | ((tnan > 0) & (bnan == 0))
                    | ((bnan == 0) & (tnan == 0) & (tbest > best)))
    best = tl.where(take, tbest, best)
    bnan = tl.where(take, tnan, bnan)
    bpos = tl.where(take, tpos, bpos)
    return best, bnan, bpos


def known_zero(n) -> bool:
    """True when the (possibly symbolic) size n is known to be 0. Under torch.compile a size
    can be unbacked (e.g. the edge count of radius_edges); we then answer False and launch
    anyway: the kernels handle empty ranges, so this is only a shortcut, never a guard."""
    if isinstance(n, int):
        return n == 0
    try:
        from torch.fx.experimental.symbolic_shapes import guard_or_false
    except ImportError:  # older torch
        return bool(n == 0)
    return guard_or_false(n == 0)


def any_zero(*ns) -> bool:
    return any(known_zero(n) for n in ns)
