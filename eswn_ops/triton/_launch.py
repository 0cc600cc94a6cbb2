"""Kernel launches of the Triton ops with less host time than ``JITFunction.run``.

Why. At the training size (E = 262,144) a segment op's kernel runs ~10-20 us on an H100 and
its call is bound by host time: on an H200 host (2026-12-21, benchmarks/host_profile.py) the
compiled CUDA op took 17-23 us a call and the Triton op 42-51 us, about 20 us of it the launch
through ``kernel[grid](...)``. ``JITFunction.run`` redoes on every call what is fixed for a
given call site and argument layout: it binds the arguments by name, builds the
specialization (dtype and 16-byte alignment of every pointer, the range, divisibility by 16
and ``== 1`` of every integer), formats the options into a string for the cache key, checks
the kernel's globals, and only then calls the compiled launcher.

What. ``launcher(fn)`` is what the op bodies launch through instead of ``wrap_triton(fn)``:
* while torch.compile / make_fx traces (``wrap_triton`` enabled) it is ``wrap_triton(fn)``;
* under the interpreter (TRITON_INTERPRET=1), or with ``ESWN_TRITON_LAUNCH=jit``, it is ``fn``
  (the plain JIT launch);
* otherwise a :class:`FastKernel`: the first call with a given key goes through ``fn[grid]``
  (compiling if needed) and keeps the ``CompiledKernel`` it returns; later calls with the same
  key call that kernel's launcher directly, with the arguments in the kernel's order, on the
  current device's current stream, with Triton's launch hooks (profilers) passed through.

The key is finer than Triton's own specialization, so a cached kernel is never used for a call
that Triton would have compiled differently: the current device; per constexpr parameter its
value; per pointer its dtype and whether it is 16-byte aligned; per integer whether it is 1,
divisible by 16, within int32, within int64; per float and None their kind; the launch options
(num_warps, ...) by value. Any argument of another kind (a call Triton could specialize in a
way this key does not see), a parameter left to its default, or a callable grid takes the
plain ``fn[grid]`` path every time.
"""
from __future__ import annotations

import functools
import os

import torch
from triton import knobs

try:
    from torch._library.triton import is_wrap_triton_enabled
except ImportError:  # pragma: no cover - older torch: always trace-safe wrap_triton
    def is_wrap_triton_enabled() -> bool:
        return True

from torch.library import wrap_triton

from eswn_ops.triton._utils import interpreting

_I32 = 2 ** 31
_I64 = 2 ** 63
_UNCACHEABLE = object()


def fast_enabled() -> bool:
    """False with ESWN_TRITON_LAUNCH=jit (every launch through JITFunction.run) and under the
    interpreter."""
    if interpreting():
        return False
    return os.environ.get("ESWN_TRITON_LAUNCH", "fast") != "jit"


def launcher(fn):
    """The launchable form of the Triton kernel ``fn`` for the current context (module doc)."""
    if is_wrap_triton_enabled():
        return wrap_triton(fn)
    if not fast_enabled() or not hasattr(fn, "params"):
        return fn
    fk = fn.__dict__.get("_eswn_fast")
    if fk is None:
        fk = fn._eswn_fast = FastKernel(fn)
    return fk


def arg_key(a, constexpr: bool):
    """The part of the launch key for one argument (module doc), or _UNCACHEABLE."""
    if constexpr:
        try:
            hash(a)
        except TypeError:
            return _UNCACHEABLE
        return (type(a), a)
    t = type(a)
    if t is torch.Tensor or isinstance(a, torch.Tensor):
        return (a.dtype, (a.data_ptr() & 15) == 0)
    if t is bool:
        return (bool, a)
    if t is int:
        return (int, a == 1, (a & 15) == 0, -_I32 <= a < _I32, -_I64 <= a < _I64)
    if t is float:
        return float
    if a is None:
        return None
    return _UNCACHEABLE


class FastKernel:
    """``fn[grid](*args, **kwargs)`` with the compiled kernel cached per launch key."""

    __slots__ = ("fn", "names", "constexpr", "cache", "__weakref__")

    def __init__(self, fn):
        self.fn = fn
        self.names = tuple(fn.arg_names)
        self.constexpr = tuple(bool(p.is_constexpr) for p in fn.params)
        self.cache = {}

    def __getitem__(self, grid):
        return functools.partial(self.launch, grid)

    def launch(self, grid, *args, **kwargs):
        names = self.names
        n = len(args)
        if n > len(names) or callable(grid):
            return self.fn[grid](*args, **kwargs)
        full = list(args)
        for name in names[n:]:
            if name not in kwargs:  # a parameter left to its default: the plain path
                return self.fn[grid](*args, **kwargs)
            full.append(kwargs[name])
        opts = tuple((k, v) for k, v in kwargs.items() if k not in names)
        device = torch.cuda.current_device()
        parts = [device, opts, knobs.runtime.debug, knobs.compilation.instrumentation_mode]
        for a, c in zip(full, self.constexpr):
            k = arg_key(a, c)
            if k is _UNCACHEABLE:
                return self.fn[grid](*args, **kwargs)
            parts.append(k)
        key = tuple(parts)
        ck = self.cache.get(key)
        if ck is None:
            ck = self.fn[grid](*args, **kwargs)
            if ck is not None and not hasattr(ck, "result"):  # a finished compile only
                self.cache[key] = ck
            return ck
        g1 = grid[1] if len(grid) > 1 else 1
        g2 = grid[2] if len(grid) > 2 else 1
        stream = torch._C._cuda_getCurrentRawStream(device)
        enter = knobs.runtime.launch_enter_hook
        meta = None if enter is None else ck.launch_metadata(grid, stream, *full)
        ck.run(grid[0], g1, g2, stream, ck.function, ck.packed_metadata, meta, enter,
               knobs.runtime.launch_exit_hook, *full)
        return ck
