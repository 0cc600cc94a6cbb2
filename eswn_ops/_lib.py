"""Loading the compiled library and choosing a backend for each call.

Backends:
  "compiled"  the C++ kernels of eswn_ops._C (CPU, and CUDA when built with CUDA);
              "cpu" and "cuda" are accepted as aliases.
  "triton"    the Triton kernels of eswn_ops.triton (CUDA tensors; CPU tensors only under
              TRITON_INTERPRET=1, for testing).
  "reference" the pure-PyTorch reference (eswn_ops.reference).
  "auto"      (default) CPU tensors: compiled, else reference. CUDA tensors: the faster of
              compiled and Triton for that op as measured (DEFAULT_CUDA_BACKEND, and
              CUDA_SIZE_SWITCH where the faster one depends on the input's size; from
              benchmarks/RESULTS.md), falling back to the other when one is not available
              (Triton when the CUDA kernels were not built), then to the reference.
"""
from __future__ import annotations

import contextlib
import os
import threading
import warnings

import torch

_BACKENDS = ("auto", "compiled", "triton", "reference")
_ALIASES = {"cpu": "compiled", "cuda": "compiled", "c++": "compiled"}

OPS = ("radius_edges", "segment_max", "linear_segment_max", "segment_mean_gather",
       "segment_softmax")

# Measured on the GPU suite (benchmarks/RESULTS.md, "Ninth series", H100, 2026-12-24): which
# backend is faster per op on CUDA. With their forward host path in C++ (the Triton launch mode
# "native") the Triton segment ops were faster than the compiled ones at E = 262,144 and at
# E = 4,194,304 (C = 16), except linear_segment_max at 4M; radius_edges is faster compiled.
DEFAULT_CUDA_BACKEND = {"radius_edges": "compiled", "segment_max": "triton",
                        "linear_segment_max": "triton", "segment_mean_gather": "triton",
                        "segment_softmax": "triton"}
# op -> (elements of x, backend): above that size of x the other backend is the default.
# linear_segment_max: Triton took 0.93-0.95x the compiled op's time at E x C = 4.2M elements
# and 1.16-1.17x at 67M; the switch sits at their geometric mean (2**24 elements), the
# crossover not being measured in between.
CUDA_SIZE_SWITCH = {"linear_segment_max": (1 << 24, "compiled")}

# Plain tensors: subclasses (DTensor, ...) keep the ops' full dispatch.
PLAIN_TENSORS = (torch.Tensor, torch.nn.Parameter)


def plain_eager_mode() -> bool:
    """True outside torch.compile, torch dispatch modes (fake tensors, make_fx,
    functionalization) and functorch transforms: where the ops' eager fast paths (the compiled
    ops below the Autograd key, the Triton op bodies called directly) may skip the dispatch."""
    return not (torch.compiler.is_compiling() or torch._C._len_torch_dispatch_stack()
                or torch._C._are_functorch_transforms_active())

_state = threading.local()
_global_backend = "auto"

LIB_LOADED = False
LIB_ERROR: str | None = None
try:
    from eswn_ops import _C  # noqa: F401  (loading registers torch.ops.eswn_ops.*)

    LIB_LOADED = True
except Exception as exc:  # pragma: no cover - exercised only without a build
    LIB_ERROR = f"{type(exc).__name__}: {exc}"
    if os.environ.get("ESWN_OPS_QUIET", "0") != "1":
        warnings.warn(
            "eswn_ops: the compiled library eswn_ops._C could not be loaded "
            f"({LIB_ERROR}); falling back to the slow pure-PyTorch reference. Build it with "
            "`pip install --no-build-isolation -e .` from the source tree (needs a C++ "
            "compiler; set FORCE_CUDA=1 to build the CUDA kernels without a visible GPU).",
            RuntimeWarning,
            stacklevel=2,
        )


_KERNELS: dict = {}


def _has_kernel(op: str, key: str) -> bool:
    """Whether eswn_ops._C registered a kernel of ``op`` for dispatch key ``key``. Read once
    and cached: a plain Python constant, so torch.compile does not break the graph on it."""
    got = _KERNELS.get((op, key))
    if got is None:
        got = False
        if LIB_LOADED:
            try:
                got = bool(torch._C._dispatch_has_kernel_for_dispatch_key(f"eswn_ops::{op}", key))
            except RuntimeError:
                got = False
        _KERNELS[(op, key)] = got
    return got


def compiled_has_cpu() -> bool:
    return _has_kernel("segment_max", "CPU")


def compiled_has_cuda() -> bool:
    return _has_kernel("segment_max", "CUDA")


_TRITON: list = []


def triton_available() -> bool:
    if not _TRITON:
        try:
            from eswn_ops import triton as _t

            _TRITON.append(bool(getattr(_t, "AVAILABLE", False)))
        except Exception:
            _TRITON.append(False)
    return _TRITON[0]


def _normalise(name: str) -> str:
    if not isinstance(name, str):
        raise TypeError(f"backend must be a string, got {type(name).__name__}")
    name = _ALIASES.get(name.lower(), name.lower())
    if name not in _BACKENDS:
        raise ValueError(f"backend must be one of {_BACKENDS + tuple(_ALIASES)}, got {name!r}")
    return name


def set_backend(name: str) -> None:
    """Choose the backend for every later call (all threads): see the module docstring."""
    global _global_backend
    _global_backend = _normalise(name)


def get_backend() -> str:
    return getattr(_state, "backend", None) or _global_backend


@contextlib.contextmanager
def backend(name: str):
    """Context manager: use ``name`` for the calls made inside the block (this thread)."""
    prev = getattr(_state, "backend", None)
    _state.backend = _normalise(name)
    try:
        yield
    finally:
        _state.backend = prev


_NATIVE: list = []  # (eswn_ops.triton._launch, _native) once imported, or None


def _triton_native_on() -> bool:
    """Whether the Triton segment ops run their forward host path in C++ (launch mode
    "native" and an eswn_ops._C that has it): what the Triton defaults were measured with."""
    if not _NATIVE:
        try:
            from eswn_ops.triton import _launch, _native

            _NATIVE.append((_launch, _native) if _native.available() else None)
        except Exception:
            _NATIVE.append(None)
    mods = _NATIVE[0]
    return mods is not None and mods[0]._MODE[0] == "native"


def resolve(op: str, device: torch.device, numel: int | None = None) -> str:
    """The concrete backend ("compiled", "triton" or "reference") for ``op`` on ``device``;
    ``numel``, the elements of the op's main input, for the defaults that depend on size
    (CUDA_SIZE_SWITCH)."""
    want = get_backend()
    is_cuda = device.type == "cuda"
    if want == "reference":
        return "reference"
    if want == "compiled":
        ok = compiled_has_cuda() if is_cuda else compiled_has_cpu()
        if not ok:
            raise RuntimeError(
                f"backend 'compiled' requested for {op} on {device}, but eswn_ops._C has no "
                f"{'CUDA' if is_cuda else 'CPU'} kernels ({LIB_ERROR or 'built without them'})"
            )
        return "compiled"
    if want == "triton":
        if not triton_available():
            raise RuntimeError(f"backend 'triton' requested for {op}, but triton is not importable")
        if not is_cuda and os.environ.get("TRITON_INTERPRET", "0") != "1":
            raise RuntimeError(
                f"backend 'triton' on {device} tensors needs TRITON_INTERPRET=1 (testing only)"
            )
        return "triton"
    # auto
    if is_cuda:
        pref = DEFAULT_CUDA_BACKEND.get(op, "compiled")
        switch = CUDA_SIZE_SWITCH.get(op)
        if switch is not None and isinstance(numel, int) and numel > switch[0]:
            pref = switch[1]
        if pref == "triton" and not (plain_eager_mode() and _triton_native_on()):
            # the figures are eager calls through the Triton ops' C++ host path: traced or
            # compiled, or with that path off, the default stays the compiled ops
            pref = "compiled"
        if pref == "triton" and triton_available():
            return "triton"
        if compiled_has_cuda():
            return "compiled"
        if triton_available():
            return "triton"
        return "reference"
    return "compiled" if compiled_has_cpu() else "reference"
