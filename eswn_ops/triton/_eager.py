"""The eager fast path of the Triton segment ops.

Every Triton op is registered with ``torch.library.triton_op`` so that torch.compile sees its
kernels; that registration is also what ``torch.ops.eswn_ops.triton_*`` calls go through in
eager mode, and its dispatch chain costs more host time than the kernel launch itself. Measured
on the H100 (2026-12-14, segment_max at E = 262,144, benchmarks/tune_triton_ops.py): 74.8 us
per ``torch.ops`` call against 20.9 us for the raw Triton launch, which put every Triton op at
2.3-3x the compiled CUDA op at that size while the GPU work is ~10 us. On 2026-12-21 the
public Triton call measured 103.0 us on the H100 before ``eager_function`` built a classic
Function (below) and 63.4 us after it, on the H200 (compiled 31.5 us, raw launch 21.6 us).

So in plain eager mode the public Triton functions call the op's Python body directly, with
its autograd formula (the same ``setup_context`` / ``backward`` pair registered on the op) in
a ``torch.autograd.Function``. Under torch.compile, inside a torch dispatch mode (fake tensors,
make_fx, functionalization), under functorch transforms, or with tensor subclasses, they call
the registered op, whose behaviour is unchanged.
"""
from __future__ import annotations

import functools
import inspect
from typing import Callable

import torch
from torch.library import triton_op

from eswn_ops._lib import PLAIN_TENSORS, plain_eager_mode


try:  # wrap_triton launches through a higher-order op unless this is off (triton_op's own
    # eager kernel turns it off the same way): the direct call must too, or it gets slower
    from torch._library.triton import set_wrap_triton_enabled
except ImportError:  # pragma: no cover - older torch: no fast path
    set_wrap_triton_enabled = None
# the thread-local flag behind set_wrap_triton_enabled (torch 2.11-2.14), set directly in body()
try:
    import torch._library.triton as _wrap_mod

    _WRAP_STATE = _wrap_mod.wrap_triton_enabled
    _WRAP_DEFAULT = _wrap_mod.wrap_triton_enabled_default
    if not isinstance(_WRAP_DEFAULT, bool):
        _WRAP_STATE = None
except (ImportError, AttributeError):  # pragma: no cover - another torch layout
    _WRAP_STATE = None


def triton_op_with_body(name: str) -> Callable:
    """``triton_op(name, mutates_args=())`` that also keeps the body as ``op.body``, callable
    directly (kernels launched straight, as inside the op's eager kernel)."""

    def deco(fn):
        op = triton_op(name, fn, mutates_args=())

        @functools.wraps(fn)
        def body(*args):
            if _WRAP_STATE is None:
                with set_wrap_triton_enabled(False):
                    return fn(*args)
            # what set_wrap_triton_enabled(False) does, without its generator-based context
            # manager (~1.5 us of a call that takes ~15 us of Python)
            prev = _WRAP_STATE.__dict__.get("value", _WRAP_DEFAULT)
            _WRAP_STATE.value = False
            try:
                return fn(*args)
            finally:
                _WRAP_STATE.value = prev

        op.body = body
        return op

    return deco


def eager_ok(*args) -> bool:
    """True when the op body may run directly (plain eager mode, plain tensors)."""
    if set_wrap_triton_enabled is None or not plain_eager_mode():
        return False
    for a in args:  # a loop, not all(<generator>): ~0.5 us less on a ~20 us path
        if isinstance(a, torch.Tensor) and type(a) not in PLAIN_TENSORS:
            return False
    return True


def eager_function(op, setup_context: Callable, backward: Callable, native=None):
    """A torch.autograd.Function running ``op.body`` with the op's autograd formula.

    The Function is the classic kind (``forward(ctx, *args)`` calling the op's
    ``setup_context`` itself) rather than one with a separate ``setup_context``: for the
    latter, ``Function.apply`` binds the arguments through ``inspect.signature`` on every call,
    which measured 59% of ``apply``'s host time (cProfile, segment_max with the launch
    stubbed, CPU, 2026-12-21). The op's defaults are filled in here once instead.

    ``native`` (an ``_native.NativeOp`` or None): the op's C++ host path, which the body tries
    first with the same (completed) arguments.
    """
    body = op.body
    defaults = tuple(p.default for p in inspect.signature(body).parameters.values())
    if native is not None:
        py_body = body

        def body(*args):
            return native(py_body, args)

    def complete(args):
        return args + defaults[len(args):] if len(args) < len(defaults) else args

    def forward(ctx, *args):
        args = complete(args)
        out = body(*args)
        setup_context(ctx, args, out)
        return out

    cls = type(
        f"_Eager{op.body.__name__}",
        (torch.autograd.Function,),
        {"forward": staticmethod(forward), "backward": staticmethod(backward)},
    )

    def call(*args):
        """``cls.apply(*args)`` where autograd has something to record, else the body alone
        (the same values without the Function's host cost: a few us of the ~45 us a call
        takes at E = 262,144, benchmarks/host_profile.py)."""
        if torch.is_grad_enabled():
            for a in args:
                if isinstance(a, torch.Tensor) and a.requires_grad:
                    return cls.apply(*args)
        return body(*complete(args))

    cls.call = staticmethod(call)
    return cls
