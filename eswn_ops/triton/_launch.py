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
* for the interpreter's kernels (TRITON_INTERPRET=1), or in "jit" mode (``set_launch_mode``,
  or ``ESWN_TRITON_LAUNCH=jit`` in the environment at import), it is ``fn`` (the plain JIT
  launch);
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
plain ``fn[grid]`` path every time. Unlike ``JITFunction.run``, a cached launch does not check
the module globals a kernel reads (none of this package's kernels reads a global that changes
after import: settings such as ESWN_FUSED_DOT are read at import, the CONFIG entries are passed
as constexpr arguments and so are part of the key).
"""
from __future__ import annotations

import functools
import os
import threading

import torch
from triton import knobs

try:
    from torch._library.triton import is_wrap_triton_enabled
except ImportError:  # pragma: no cover - older torch: always trace-safe wrap_triton
    def is_wrap_triton_enabled() -> bool:
        return True

from torch.library import wrap_triton


_I32 = 2 ** 31
_I64 = 2 ** 63
_UNCACHEABLE = object()


try:
    from triton.runtime.interpreter import InterpretedFunction
except ImportError:  # pragma: no cover - a triton without the interpreter
    InterpretedFunction = ()

_MODE = ["native"]  # the launch mode of this process (set_launch_mode); a list: set in place
LAUNCH_MODES = ("native", "fast", "jit")


def set_launch_mode(mode: str) -> None:
    """``"native"`` (the default: the forward segment ops' host path in C++ where eswn_ops._C
    has it, ``eswn_ops/triton/_native.py``; every other launch as in "fast"), ``"fast"``
    (cached CompiledKernel launches from Python) or ``"jit"`` (every launch through
    ``JITFunction.run``). The environment variable ESWN_TRITON_LAUNCH sets it when
    eswn_ops.triton is imported; it is not read again per launch (~1 us of os.environ per
    read, on a path that costs ~20-30 us a call)."""
    if mode not in LAUNCH_MODES:
        raise ValueError(f"launch mode must be one of {LAUNCH_MODES}, got {mode!r}")
    _MODE[0] = mode


def get_launch_mode() -> str:
    return _MODE[0]


set_launch_mode(os.environ.get("ESWN_TRITON_LAUNCH", "native"))

# the launches of the cached path recorded while a capture is on (capture_start), per thread:
# how the native path (_native.py) learns which compiled kernel an op body launched
_CAPTURE = threading.local()


def capture_start() -> list:
    """Record this thread's launches through the cached path, as (fn, grid, args, kwargs,
    CompiledKernel, device), into the returned list until capture_stop()."""
    got = []
    _CAPTURE.launches = got
    return got


def capture_stop() -> None:
    _CAPTURE.launches = None


def launcher(fn):
    """The launchable form of the Triton kernel ``fn`` for the current context (module doc)."""
    if is_wrap_triton_enabled():
        return wrap_triton(fn)
    return _cached(fn)


def direct_launcher(fn):
    """``launcher`` for kernels launched outside a ``triton_op``: the fused weaving layer's
    autograd Function (eswn_ops/triton/weave.py), which torch.compile runs eagerly between its
    compiled regions (``weave._run_fused``), and which runs inside CUDA-graph captures
    (eswn_ops/nn/graphs.py; a cached launch goes to the current stream, the capture's). The
    cached launch, or ``fn`` itself should torch.compile ever trace the call (no wrap_triton
    here: outside a triton_op it would route an eager launch through a higher-order op)."""
    if torch.compiler.is_compiling():
        return fn
    return _cached(fn)


def _cached(fn):
    fk = fn.__dict__.get("_eswn_fast")
    if fk is None:
        # decided once per kernel: under the interpreter (TRITON_INTERPRET=1 when triton.jit
        # ran) the kernels are InterpretedFunctions, which launch only through fn[grid]; an
        # object without a kernel's parameters (a test's recorder) is passed through
        fast = hasattr(fn, "params") and not isinstance(fn, InterpretedFunction)
        fk = fn._eswn_fast = FastKernel(fn) if fast else False
    if fk is False or _MODE[0] == "jit":
        return fn
    return fk


def active_hook(hook):
    """A Triton launch hook, or None where it has nothing to call: Triton 3.6's hooks are
    HookChains, empty unless a profiler added to them, and the compiled launcher calls any hook
    that is not None, with launch metadata built for it, on every launch."""
    if hook is not None and not getattr(hook, "calls", True):
        return None
    return hook


def _hooks(runtime):
    """Triton's launch enter and exit hooks, each as ``active_hook`` gives it."""
    return active_hook(runtime.launch_enter_hook), active_hook(runtime.launch_exit_hook)


def arg_key(a, constexpr: bool):
    """The part of the launch key for one argument of the generic path (module doc), or
    _UNCACHEABLE."""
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


def int_class(a: int) -> int:
    """What Triton specializes an integer argument on, as one small int: == 1; else int32 /
    int64 / uint64 range, each divisible by 16 or not."""
    if a == 1:
        return 1
    if -_I32 <= a < _I32:
        return 2 if a & 15 else 3
    if -_I64 <= a < _I64:
        return 4 if a & 15 else 5
    return 6 if a & 15 else 7


class FastKernel:
    """``fn[grid](*args, **kwargs)`` with the compiled kernel cached per launch key.

    The call sites pass the runtime arguments by position and the constexprs and launch
    options by keyword; for them the key is built in one pass (the keywords by value and type,
    the positional arguments as in the module doc) and a hit launches at once. Any other
    shape of call is keyed argument by argument in the kernel's order (``arg_key``)."""

    __slots__ = ("fn", "names", "constexpr", "first_constexpr", "cache", "__weakref__")

    def __init__(self, fn):
        self.fn = fn
        self.names = tuple(fn.arg_names)
        self.constexpr = tuple(bool(p.is_constexpr) for p in fn.params)
        self.first_constexpr = next((i for i, c in enumerate(self.constexpr) if c),
                                    len(self.names))
        self.cache = {}

    def __getitem__(self, grid):
        return functools.partial(self.launch, grid)

    def launch(self, grid, *args, **kwargs):
        if len(args) > self.first_constexpr or type(grid) is not tuple:
            return self.generic(grid, args, kwargs)
        kn = knobs
        parts = [torch.cuda.current_device(), tuple(kwargs.items()),
                 tuple(map(type, kwargs.values())), kn.runtime.debug,
                 kn.compilation.instrumentation_mode]
        for a in args:
            t = type(a)
            if t is torch.Tensor:
                parts.append(a.dtype)
                parts.append(not a.data_ptr() & 15)
            elif t is int:
                parts.append(int_class(a))
            elif isinstance(a, torch.Tensor):
                parts.append(a.dtype)
                parts.append(not a.data_ptr() & 15)
            elif t is bool:
                parts.append(("b", a))
            elif t is float:
                parts.append(float)
            elif a is None:
                parts.append(None)
            else:  # a kind the key does not know
                return self.fn[grid](*args, **kwargs)
        try:
            key = tuple(parts)
            hit = self.cache.get(key)
        except TypeError:  # an unhashable keyword value
            return self.fn[grid](*args, **kwargs)
        if hit is None:
            return self._first(key, grid, args, kwargs)
        ck, tail = hit
        g1 = grid[1] if len(grid) > 1 else 1
        g2 = grid[2] if len(grid) > 2 else 1
        stream = torch._C._cuda_getCurrentRawStream(parts[0])
        enter, leave = _hooks(kn.runtime)
        meta = None if enter is None else ck.launch_metadata(grid, stream, *args, *tail)
        ck.run(grid[0], g1, g2, stream, ck.function, ck.packed_metadata, meta, enter, leave,
               *args, *tail)
        cap = getattr(_CAPTURE, "launches", None)
        if cap is not None:
            cap.append((self.fn, grid, args, kwargs, ck, parts[0]))
        return ck

    def _first(self, key, grid, args, kwargs):
        """A miss of the one-pass key: launch through JITFunction.run and keep the compiled
        kernel with the keyword arguments in the kernel's order, if every remaining parameter
        is a keyword constexpr (a runtime value passed by keyword must not become part of a
        key by value: the plain path then serves every call)."""
        tail = []
        for name, c in zip(self.names[len(args):], self.constexpr[len(args):]):
            if name not in kwargs or not c:
                return self.fn[grid](*args, **kwargs)
            tail.append(kwargs[name])
        ck = self.fn[grid](*args, **kwargs)
        if ck is not None and not hasattr(ck, "result"):  # a finished compile only
            self.cache[key] = (ck, tuple(tail))
            cap = getattr(_CAPTURE, "launches", None)
            if cap is not None:
                cap.append((self.fn, grid, args, kwargs, ck, key[0]))
        return ck

    def generic(self, grid, args, kwargs):
        """Calls of another shape: the key argument by argument in the kernel's order."""
        names = self.names
        n = len(args)
        if n > len(names) or callable(grid):
            return self.fn[grid](*args, **kwargs)
        full = list(args)
        for name in names[n:]:
            if name not in kwargs:  # a parameter left to its default: the plain path
                return self.fn[grid](*args, **kwargs)
            full.append(kwargs[name])
        kn = knobs
        device = torch.cuda.current_device()
        opts = tuple((k, v) for k, v in kwargs.items() if k not in names)
        parts = ["generic", device, opts, kn.runtime.debug,
                 kn.compilation.instrumentation_mode]
        for a, c in zip(full, self.constexpr):
            k = arg_key(a, c)
            if k is _UNCACHEABLE:
                return self.fn[grid](*args, **kwargs)
            parts.append(k)
        key = tuple(parts)
        hit = self.cache.get(key)
        if hit is None:
            ck = self.fn[grid](*args, **kwargs)
            if ck is not None and not hasattr(ck, "result"):
                self.cache[key] = (ck, ())
            return ck
        ck = hit[0]
        grid = tuple(grid)
        g1 = grid[1] if len(grid) > 1 else 1
        g2 = grid[2] if len(grid) > 2 else 1
        stream = torch._C._cuda_getCurrentRawStream(device)
        enter, leave = _hooks(kn.runtime)
        meta = None if enter is None else ck.launch_metadata(grid, stream, *full)
        ck.run(grid[0], g1, g2, stream, ck.function, ck.packed_metadata, meta, enter, leave,
               *full)
        return ck
