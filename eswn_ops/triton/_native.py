"""The C++ host path of the Triton segment ops (the "native" launch mode).

Why. At the training size (E = 262,144) the forward Triton segment ops were bound by host
time: on an H100 host (2026-12-24, benchmarks/host_profile.py) their Python path took 38-74 us
a call, the compiled CUDA ops' C++ path 22-31 us, while the Triton kernels ran 6-19 us
against the CUDA kernels' 14-33 us. Trimming the Python had run its course (benchmarks/NOTES.md,
"Triton host path"), so the op bodies of segment_max, linear_segment_max, segment_mean_gather and
segment_softmax (forward) also exist in C++ (csrc/triton/): the same checks for the plain case,
the same tile choice and launch plan, the outputs allocated, and the kernel that Triton compiled
for that specialization launched through the CUDA driver.

How. ``NativeOp(...)(body, args)`` is what the eager path of those ops calls:
* the C++ function plans the launch and looks its key up (what Triton specializes the kernel
  on, the constexprs and the warps, csrc/triton/launch.h). A hit launches and returns the
  outputs. Inputs outside the plain case (non-contiguous, mismatched, empty, ...) answer None
  and go to the Python body, which raises the errors and handles the edge cases.
* a miss returns the planned launch as a string. The Python body then runs (compiling the kernel
  if needed) with its launches captured; if it made exactly one launch and that launch is the
  planned one (``launch_string``: kernel, argument classes, constexprs, warps, grid, integer
  arguments), the compiled kernel's CUfunction is registered under the key and later calls
  with that key launch from C++. If it differs (a plan the C++ side does not reproduce), the
  key is refused: the Python path serves it from then on, with a warning once.
* the C++ plan reads the ops' CONFIG entries as they were pushed to it; a changed entry (a tuner
  trying settings) is pushed again before the next call (compared on every call).

The backward ops keep the Python path: a C++ path for them (opt-in) failed its bit-identity
tests on the card on 2026-12-24 and was taken out (benchmarks/NOTES.md).

The native path is skipped (the Python body runs) when the launch mode is not "native"
(``set_launch_mode``, ESWN_TRITON_LAUNCH), when Triton's launch hooks are set (profilers that
want to see every launch through Triton), when ``_utils.FORCE_INT64`` is on (tests), and when
eswn_ops._C was built without this path.
"""
from __future__ import annotations

import inspect
import warnings
from typing import Callable, Optional

import torch
from triton import knobs

from eswn_ops.triton import _launch
from eswn_ops.triton import _utils as U

# the dtype codes of the keys (csrc/triton/launch.cpp, dtype_code)
_DTYPE = {torch.float32: "f4", torch.float64: "f8", torch.float16: "f2", torch.bfloat16: "bf",
          torch.int32: "i4", torch.int64: "i8"}


def _load():
    try:
        from eswn_ops import _C
    except Exception:  # no build: the Python path only
        return None
    return _C if hasattr(_C, "triton_register") else None


_C = _load()
_KEEP: list = []  # the CompiledKernels whose CUfunctions are registered: kept alive
REFUSED: list = []  # (planned, Python launch) per refused key: what differed


def available() -> bool:
    return _C is not None


def _constexpr_flags(fn) -> list:
    """Per parameter of kernel ``fn``: whether it is a constexpr (a JITFunction's params, or
    the annotations of an interpreter kernel's function)."""
    params = getattr(fn, "params", None)
    if params is not None:
        return [bool(p.is_constexpr) for p in params]
    sig = inspect.signature(fn.fn)
    return ["constexpr" in str(p.annotation) for p in sig.parameters.values()]


def launch_string(fn, grid, args, kwargs) -> Optional[str]:
    """A Python launch ``fn[grid](*args, **kwargs)`` written as csrc/triton/launch.cpp writes a
    planned one (``Launch::check``), or None for a launch the C++ path cannot make."""
    dev = None
    parts = []
    ints = []
    for a in args:
        if isinstance(a, torch.Tensor):
            if dev is None:  # the first tensor's device, as the C++ plan keys it
                dev = a.device.index if a.device.type == "cuda" else -1
            parts.append(f"t{_DTYPE.get(a.dtype, '??')}{'u' if a.data_ptr() & 15 else 'a'},")
        elif type(a) is int:
            parts.append(f"i{_launch.int_class(a)},")
            ints.append(str(a))
        else:
            return None
    names = fn.arg_names
    consts = []
    for name, c in zip(names[len(args):], _constexpr_flags(fn)[len(args):]):
        if not c or name not in kwargs:
            return None
        v = kwargs[name]
        if type(v) is bool:
            consts.append(f"{name}={'T' if v else 'F'};")
        elif type(v) is int or type(v) is str:
            consts.append(f"{name}={v};")
        else:
            return None
    if set(kwargs) - set(names) != {"num_warps"}:
        return None
    g = tuple(grid) + (1,) * (3 - len(grid))
    return (f"{fn.__name__}|d{dev}|{''.join(parts)}|{''.join(consts)}|nw={kwargs['num_warps']}"
            f"#g={g[0]},{g[1]},{g[2]}#v={','.join(ints)}")


def _params(fn, ck) -> Optional[str]:
    """The kernel's runtime parameters as the C++ launch packs them ('p' pointer, 'i' int32,
    'l' int64, '-' specialized away), from the compiled kernel's signature; None if any other."""
    sig = ck.src.signature
    out = []
    for name, c in zip(fn.arg_names, _constexpr_flags(fn)):
        if c:
            continue
        ty = sig.get(name)
        if ty == "constexpr":
            out.append("-")
        elif isinstance(ty, str) and ty.startswith("*"):
            out.append("p")
        elif ty == "i32":
            out.append("i")
        elif ty == "i64":
            out.append("l")
        else:
            return None
    return "".join(out)


def _admitted_params(plan: str, launch) -> Optional[str]:
    """The kernel's parameters (``_params``) if a captured launch (fn, grid, args, kwargs,
    CompiledKernel, device) is the planned one and a plain launch (no cluster, no scratch, no
    cooperative or PDL launch) of a kernel loaded for the key's device; else None."""
    fn, grid, args, kwargs, ck, device = launch
    md = getattr(ck, "metadata", None)
    if not (md is not None and launch_string(fn, grid, args, kwargs) == plan
            and bool(getattr(ck, "function", None))
            and getattr(md, "num_ctas", 1) == 1 and not getattr(md, "global_scratch_size", 0)
            and not getattr(md, "profile_scratch_size", 0)
            and not getattr(md, "launch_cooperative_grid", False)
            and not getattr(md, "launch_pdl", False)
            and plan.split("|", 2)[1] == f"d{device}"):
        return None
    return _params(fn, ck)


def _register(planned: str, launches) -> bool:
    """Register the captured launch's kernel under the planned key if the body made exactly
    one launch and it is the planned one (``_admitted_params``); refuse the key otherwise.
    Nothing captured (the launch bypassed the cached path): neither."""
    key = planned.split("#", 1)[0]
    if not launches:  # the body launched past the cached path (jit mode, a test's stand-in)
        return False
    par = _admitted_params(planned, launches[0]) if len(launches) == 1 else None
    if par is None:
        made = [launch_string(*la[:4]) for la in launches]
        _C.triton_refuse(key)
        REFUSED.append((planned, "\n".join(str(m) for m in made)))
        warnings.warn(f"eswn_ops: the C++ host path of Triton kernel {key.split('|')[0]} does "
                      f"not reproduce its Python launch (planned {planned}, launched {made}); "
                      "that call shape keeps the Python path", RuntimeWarning, stacklevel=3)
        return False
    ck = launches[0][4]
    md = ck.metadata
    _C.triton_register(key, int(ck.function), int(md.num_warps), int(md.shared), par)
    _KEEP.append(ck)
    return True


class NativeOp:
    """The eager entry of one op (module doc): ``op(body, args)``. ``groups``: the op module's
    CONFIG entries its C++ plan reads (pushed as "<name>/<group>")."""

    def __init__(self, name: str, native: Callable, config: dict, groups=("src", "perm")):
        self.name = name
        self.native = native
        self.config = config
        self.groups = tuple(groups)
        self.pushed: dict = {}

    def _sync(self) -> bool:
        cfg = self.config
        pushed = self.pushed
        for g in self.groups:
            if cfg[g] != pushed.get(g):
                break
        else:
            return True
        try:
            for g in self.groups:
                _C.triton_set_config(f"{self.name}/{g}", cfg[g])
        except (KeyError, RuntimeError, TypeError, ValueError):
            # a setting the C++ plan does not know: this op keeps the Python path until the
            # CONFIG entries change again
            self.pushed = {}
            return False
        self.pushed = {g: dict(cfg[g]) for g in self.groups}
        return True

    def __call__(self, body: Callable, args: tuple):
        if (_launch._MODE[0] != "native" or U.FORCE_INT64
                or _launch.active_hook(knobs.runtime.launch_enter_hook) is not None
                or not self._sync()):
            return body(*args)
        r = self.native(*args)
        if r is None:
            return body(*args)
        if type(r) is not str:
            return r
        launches = _launch.capture_start()
        try:
            out = body(*args)
        finally:
            _launch.capture_stop()
        _register(r, launches)
        return out


def native_op(name: str, attr: str, config: dict,
              groups=("src", "perm")) -> Optional[NativeOp]:
    """The NativeOp of op ``name`` (its C++ function ``_C.<attr>``), or None without the build
    (or with a build that lacks that function)."""
    fn = getattr(_C, attr, None) if _C is not None else None
    if fn is None:
        return None
    return NativeOp(name, fn, config, groups)


def registered() -> int:
    """How many kernels the C++ path can launch (refused keys included)."""
    return 0 if _C is None else int(_C.triton_registered())


def clear() -> None:
    """Forget every registered kernel (the next call of each key registers again)."""
    if _C is not None:
        _C.triton_clear()
    _KEEP.clear()
    REFUSED.clear()
