"""Input validation of the public ops: clear Python exceptions that name the argument.

TypeError for a wrong type or dtype, ValueError for a wrong shape, device or value, IndexError
for an index out of range. Cheap checks (types, shapes, devices) always run. Value checks (ptr
monotone and ending at the row count, perm in range and a permutation, finite features) read the
data, which on CUDA costs a host sync; they run unless the caller vouches for the indices (the
ESWN layers do, because an EdgeSet validated them when it was built) or under torch.compile,
where the compiled kernels still guard every access.
"""
from __future__ import annotations

import contextlib
import math
import threading
from numbers import Integral, Real
from typing import Optional

import torch
from torch import Tensor

_INDEX_DTYPES = (torch.int32, torch.int64)


class _Local(threading.local):
    trusted = 0  # a class default: no getattr(..., default) (a caught AttributeError breaks
    # torch.compile's tracing of higher-order ops such as activation checkpointing)


_tls = _Local()


def _compiling() -> bool:
    try:
        return torch.compiler.is_compiling()
    except AttributeError:  # pragma: no cover
        return False


def value_checks_enabled() -> bool:
    # is_compiling first: under torch.compile nothing below may read tensor data on the host
    # (a .item()/bool() is a graph break), and the thread-local need not be consulted.
    if _compiling():
        return False
    return _tls.trusted <= 0


@contextlib.contextmanager
def trusted_indices():
    """Skip the O(S)/O(E) value checks of ptr/perm inside the block (they were validated
    once already, e.g. by EdgeSet). Shape, dtype and device checks still run. Under
    torch.compile value checks are off anyway, and the block changes nothing."""
    if _compiling():
        yield
        return
    _tls.trusted += 1
    try:
        yield
    finally:
        _tls.trusted -= 1


def tensor(t, name: str) -> Tensor:
    if not isinstance(t, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    return t


def features(t, name: str, dims) -> Tensor:
    tensor(t, name)
    if not t.is_floating_point():
        raise TypeError(f"{name} must be a floating point tensor, got dtype {t.dtype}")
    if t.dim() not in dims:
        want = " or ".join(f"{d}-D" for d in dims)
        raise ValueError(f"{name} must be {want}, got shape {tuple(t.shape)}")
    return t


def index(t, name: str) -> Tensor:
    tensor(t, name)
    if t.dtype not in _INDEX_DTYPES:
        raise TypeError(f"{name} must be an int32 or int64 tensor, got dtype {t.dtype}")
    if t.dim() != 1:
        raise ValueError(f"{name} must be 1-D, got shape {tuple(t.shape)}")
    return t


def same_device(ref: Tensor, ref_name: str, t: Optional[Tensor], name: str) -> None:
    if t is not None and t.device != ref.device:
        raise ValueError(f"{name} is on {t.device} but {ref_name} is on {ref.device}")


def ptr_shape(p: Tensor, name: str) -> None:
    """The checks of ``ptr`` that read no tensor data: dtype, 1-D, at least one entry."""
    index(p, name)
    if p.numel() < 1:
        raise ValueError(f"{name} must hold at least one offset (S+1 entries), got none")


def ptr(p: Tensor, rows: int, name: str, rows_name: str) -> None:
    ptr_shape(p, name)
    if not value_checks_enabled():
        return
    ptr_values(p, rows, name, rows_name)


def ptr_values(p: Tensor, rows: int, name: str, rows_name: str) -> None:
    """The value checks of ``ptr`` (first 0, non-decreasing, last = rows), always run: for an
    op that checks its own host copy of the offsets whatever the caller trusts."""
    p64 = p.long()
    first = int(p64[0])
    last = int(p64[-1])
    if first != 0:
        raise ValueError(f"{name} must start at 0, got {first}")
    if p.numel() > 1 and bool((p64[1:] < p64[:-1]).any()):
        bad = int((p64[1:] < p64[:-1]).nonzero()[0, 0])
        raise ValueError(
            f"{name} must be non-decreasing, but {name}[{bad + 1}] = {int(p64[bad + 1])} < "
            f"{name}[{bad}] = {int(p64[bad])}"
        )
    if last != rows:
        raise ValueError(f"{name} must end at the row count of {rows_name} ({rows}), got {last}")


def perm(pm: Optional[Tensor], rows: int, name: str = "perm", rows_name: str = "x") -> None:
    if pm is None:
        return
    index(pm, name)
    if pm.numel() != rows:
        raise ValueError(
            f"{name} must have one entry per row of {rows_name} ({rows}), got {pm.numel()}"
        )
    if not value_checks_enabled() or rows == 0:
        return
    p64 = pm.long()
    lo, hi = int(p64.min()), int(p64.max())
    if lo < 0 or hi >= rows:
        raise IndexError(f"{name} holds indices out of range [0, {rows}): min {lo}, max {hi}")
    if bool((torch.bincount(p64, minlength=rows) != 1).any()):
        raise ValueError(f"{name} must be a permutation of 0..{rows - 1} (it repeats an index)")


def radius(r) -> float:
    if isinstance(r, Tensor):
        if r.numel() != 1:
            raise ValueError(f"r must be a number, got a tensor of shape {tuple(r.shape)}")
        r = float(r)
    if isinstance(r, bool) or not isinstance(r, Real):
        raise TypeError(f"r must be a real number, got {type(r).__name__}")
    r = float(r)
    if math.isnan(r):
        raise ValueError("r must not be NaN")
    if r < 0:
        raise ValueError(f"r must be >= 0, got {r}")
    return r


def optional_count(v, name: str) -> int:
    """None -> -1 (no limit); otherwise a non-negative int."""
    if v is None:
        return -1
    if isinstance(v, bool) or not isinstance(v, Integral):
        raise TypeError(f"{name} must be an int or None, got {type(v).__name__}")
    if v < 0:
        raise ValueError(f"{name} must be >= 0 or None, got {v}")
    return int(v)


def finite(x: Tensor, name: str) -> None:
    """Non-finite features are an error. Eager: ValueError here (always; on CUDA this is a
    host sync, skipped inside trusted_indices). Under torch.compile no host read is allowed:
    on CPU the check is traced as an assertion op (torch._assert_async, which raises
    RuntimeError synchronously on CPU) so that even the reference backend keeps it; on CUDA a
    device-side assert would poison the context, so it is left to the compiled kernels, which
    check and raise ValueError themselves."""
    if _compiling():
        if not x.is_cuda:
            torch._assert_async(torch.isfinite(x).all(),
                                f"{name} contains non-finite values (NaN or Inf)")
        return
    if not value_checks_enabled() and x.is_cuda:
        return
    if x.numel() and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains non-finite values (NaN or Inf)")
