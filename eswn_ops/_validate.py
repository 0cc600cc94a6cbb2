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
_tls = threading.local()


def value_checks_enabled() -> bool:
    if getattr(_tls, "trusted", 0) > 0:
        return False
    try:
        if torch.compiler.is_compiling():
            return False
    except AttributeError:  # pragma: no cover
        pass
    return True


@contextlib.contextmanager
def trusted_indices():
    """Skip the O(S)/O(E) value checks of ptr/perm inside the block (they were validated
    once already, e.g. by EdgeSet). Shape, dtype and device checks still run."""
    _tls.trusted = getattr(_tls, "trusted", 0) + 1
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


def ptr(p: Tensor, rows: int, name: str, rows_name: str) -> None:
    index(p, name)
    if p.numel() < 1:
        raise ValueError(f"{name} must hold at least one offset (S+1 entries), got none")
    if not value_checks_enabled():
        return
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
    if not value_checks_enabled() and x.is_cuda:
        return
    if x.numel() and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains non-finite values (NaN or Inf)")
