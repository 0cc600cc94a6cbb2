"""The C++ host path of the Triton segment ops (eswn_ops/triton/_native.py, csrc/triton/).

On the CPU: the C++ plan of every op equals the launch its Python body makes (kernel, argument
classes, constexprs, warps, grid, integer arguments) over many shapes, dtypes and both
groupings, with the shipped CONFIG and with changed entries; registration admits only the
planned launch. On CUDA (the GPU suite): the native path's outputs are bit-identical to the
Python path's, and after the first call of a shape the kernel launches from C++ alone.
"""
from __future__ import annotations

import pytest
import torch

pytest.importorskip("triton")

import importlib  # noqa: E402

from eswn_ops.triton import _launch, _native  # noqa: E402

# the op modules (the package's attributes of these names are the op functions)
LSM = importlib.import_module("eswn_ops.triton.linear_segment_max")
SMX = importlib.import_module("eswn_ops.triton.segment_max")
SMG = importlib.import_module("eswn_ops.triton.segment_mean_gather")
SSM = importlib.import_module("eswn_ops.triton.segment_softmax")

needs_native = pytest.mark.skipif(not _native.available(),
                                  reason="eswn_ops._C without the Triton host path")


class _Recorder:
    """Stands in for launcher(fn): records fn[grid](*args, **kwargs) instead of launching."""

    def __init__(self, log, fn):
        self.log, self.fn = log, fn

    def __getitem__(self, grid):
        def go(*args, **kwargs):
            self.log.append((self.fn, grid, args, kwargs))
        return go


# (module, op body, C++ function name, extra args builder)
def _inputs(E, C, S, perm, dtype, idx, seed, cin=None):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(E, cin or C, generator=g, dtype=dtype)
    cuts = torch.sort(torch.randint(0, E + 1, (S - 1,), generator=g)).values
    ptr = torch.cat([torch.zeros(1, dtype=torch.long), cuts,
                     torch.full((1,), E, dtype=torch.long)]).to(idx)
    p = torch.randperm(E, generator=g).to(idx) if perm else None
    return x, ptr, p


def _python_launch(monkeypatch, module, body, args):
    """The one launch the Python body makes, as the C++ plan writes it."""
    log = []
    monkeypatch.setattr(module, "launcher", lambda fn: _Recorder(log, fn))
    body(*args)
    assert len(log) == 1
    return _native.launch_string(*log[0])


def _cases():
    shapes = [(1, 1, 1), (17, 3, 4), (300, 16, 10), (4096, 16, 128), (5000, 33, 7),
              (262_144, 16, 8_192), (1000, 128, 1000), (64, 200, 2), (2048, 16, 2048)]
    for i, (E, C, S) in enumerate(shapes):
        for perm in (False, True):
            dtype = torch.float64 if i % 3 == 2 else torch.float32
            idx = torch.int32 if i % 2 else torch.int64
            yield pytest.param(E, C, S, perm, dtype, idx, id=f"E{E}-C{C}-S{S}-{perm}-{idx}")


def _plan(name, x, ptr, perm, log=False, weight=None, bias=None):
    C = _native._C
    if name == "segment_max":
        return C.triton_segment_max(x, ptr, perm, False)
    if name == "linear_segment_max":
        return C.triton_linear_segment_max(x, weight, bias, ptr, perm, False)
    if name == "segment_mean_gather":
        return C.triton_segment_mean_gather(x, ptr, perm, False)
    return C.triton_segment_softmax(x, ptr, perm, log, False)


@pytest.fixture
def pushed():
    """The shipped CONFIG of every op pushed to the C++ plan (restored afterwards)."""
    ops = [(n, m) for n, m in (("segment_max", SMX), ("linear_segment_max", LSM),
                               ("segment_mean_gather", SMG), ("segment_softmax", SSM))]
    saved = {n: {g: dict(c) for g, c in m.CONFIG.items()} for n, m in ops}

    def push():
        for n, m in ops:
            for g, c in m.CONFIG.items():
                _native._C.triton_set_config(f"{n}/{g}", c)
    push()
    yield push
    for n, m in ops:
        for g in saved[n]:
            m.CONFIG[g] = saved[n][g]
    push()


@needs_native
@pytest.mark.parametrize("E,C,S,perm,dtype,idx", list(_cases()))
def test_cpp_plan_is_the_python_launch(monkeypatch, pushed, E, C, S, perm, dtype, idx):
    x, ptr, p = _inputs(E, C, S, perm, dtype, idx, seed=E + C + S)
    for name, mod, body, extra in (
            ("segment_max", SMX, SMX._segment_max_op.body, ()),
            ("segment_mean_gather", SMG, SMG._mean_gather_op.body, ()),
            ("segment_softmax", SSM, SSM._softmax_op.body, (False,)),
            ("segment_softmax", SSM, SSM._softmax_op.body, (True,))):
        want = _python_launch(monkeypatch, mod, body, (x, ptr, p) + extra)
        got = _plan(name, x, ptr, p, *extra)
        assert got == want, name


@needs_native
@pytest.mark.parametrize("E,C,S,perm,dtype,idx", list(_cases()))
@pytest.mark.parametrize("cin", [1, 16, 40])
def test_cpp_plan_of_linear_segment_max(monkeypatch, pushed, E, C, S, perm, dtype, idx, cin):
    x, ptr, p = _inputs(E, C, S, perm, dtype, idx, seed=E + S, cin=cin)
    w = torch.randn(C, cin, dtype=dtype)
    b = torch.randn(C, dtype=dtype)
    want = _python_launch(monkeypatch, LSM, LSM._lsm_op.body, (x, w, b, ptr, p))
    assert _plan("linear_segment_max", x, ptr, p, weight=w, bias=b) == want


@needs_native
@pytest.mark.parametrize("change", [dict(budget=1024), dict(num_warps=8), dict(max_segs=4),
                                    dict(row_factor=2.0), dict(min_r=16, max_r=32),
                                    dict(max_c=16), dict(min_programs=8)])
def test_cpp_plan_follows_changed_config(monkeypatch, pushed, change):
    x, ptr, p = _inputs(5000, 40, 300, True, torch.float32, torch.int64, seed=3)
    for mod in (SMX, SMG, SSM):
        for g in ("src", "perm"):
            mod.CONFIG[g] = dict(mod.CONFIG[g], **change)
    pushed()
    for perm in (None, p):
        want = _python_launch(monkeypatch, SMX, SMX._segment_max_op.body, (x, ptr, perm))
        assert _plan("segment_max", x, ptr, perm) == want
        want = _python_launch(monkeypatch, SMG, SMG._mean_gather_op.body, (x, ptr, perm))
        assert _plan("segment_mean_gather", x, ptr, perm) == want


@needs_native
def test_a_stale_plan_differs_from_the_python_launch(monkeypatch, pushed):
    """What registration compares can fail: the C++ plan with the shipped settings against a
    Python launch with other warps."""
    x, ptr, _ = _inputs(5000, 16, 300, False, torch.float32, torch.int64, seed=4)
    planned = _plan("segment_max", x, ptr, None)
    monkeypatch.setitem(SMX.CONFIG, "src", dict(SMX.CONFIG["src"], num_warps=8))
    assert _python_launch(monkeypatch, SMX, SMX._segment_max_op.body, (x, ptr, None)) != planned


@needs_native
@pytest.mark.parametrize("bad", ["noncontiguous", "empty", "perm_len", "ptr_2d", "int_x",
                                 "other_dtype_ptr"])
def test_outside_the_plain_case_is_left_to_python(pushed, bad):
    x, ptr, p = _inputs(300, 16, 10, True, torch.float32, torch.int64, seed=5)
    if bad == "noncontiguous":
        x = torch.randn(16, 300).t()
    elif bad == "empty":
        ptr = torch.zeros(1, dtype=torch.long)
    elif bad == "perm_len":
        p = p[:-1]
    elif bad == "ptr_2d":
        ptr = ptr[None]
    elif bad == "int_x":
        x = x.to(torch.int32)
    else:
        ptr = ptr.to(torch.int16)
    assert _plan("segment_max", x, ptr, p) is None
    # and on CPU tensors the launching call never plans (the op is for CUDA tensors)
    x, ptr, p = _inputs(300, 16, 10, True, torch.float32, torch.int64, seed=5)
    assert _native._C.triton_segment_max(x, ptr, p) is None


class _FakeCK:
    def __init__(self, sig, function=0x1234):
        self.function = function
        self.src = type("Src", (), {"signature": sig})()
        self.metadata = type("MD", (), dict(num_warps=2, shared=0, num_ctas=1,
                                            global_scratch_size=0, profile_scratch_size=0,
                                            launch_cooperative_grid=False,
                                            launch_pdl=False))()


@needs_native
def test_registration_admits_only_the_planned_launch(monkeypatch, pushed):
    x, ptr, _ = _inputs(300, 16, 10, False, torch.float32, torch.int64, seed=6)
    log = []
    monkeypatch.setattr(SMX, "launcher", lambda fn: _Recorder(log, fn))
    SMX._segment_max_op.body(x, ptr, None)
    fn, grid, args, kwargs = log[0]
    sig = {n: ("constexpr" if c else "*fp32" if i < 5 else "i32")
           for i, (n, c) in enumerate(zip(fn.arg_names, _native._constexpr_flags(fn)))}
    made = _native.launch_string(fn, grid, args, kwargs)
    assert made == _plan("segment_max", x, ptr, None)
    # CPU tensors plan as device -1: the stand-in launches "on" -1
    _native.clear()
    try:
        before = _native.registered()
        # a kernel loaded for another device than the key's is not registered
        with pytest.warns(RuntimeWarning):
            assert _native._register(made, [(fn, grid, args, kwargs, _FakeCK(sig), 0)]) is False
        _native.clear()
        launch = (fn, grid, args, kwargs, _FakeCK(sig), -1)
        assert _native._register(made, [launch]) is True
        assert _native.registered() == before + 1 and not _native.REFUSED
        # another grid than planned: refused, with a warning
        other = made.replace("#g=", "#g=9")
        with pytest.warns(RuntimeWarning, match="does not reproduce"):
            assert _native._register(other, [launch]) is False
        assert _native.REFUSED and _native.REFUSED[-1][0] == other
        # a kernel that needs scratch memory is refused
        ck = _FakeCK(sig)
        ck.metadata.global_scratch_size = 128
        with pytest.warns(RuntimeWarning):
            assert _native._register(made, [(fn, grid, args, kwargs, ck, -1)]) is False
    finally:
        _native.clear()


def test_launch_modes():
    assert _launch.get_launch_mode() in _launch.LAUNCH_MODES
    old = _launch.get_launch_mode()
    try:
        for m in _launch.LAUNCH_MODES:
            _launch.set_launch_mode(m)
            assert _launch.get_launch_mode() == m
        with pytest.raises(ValueError, match="launch mode"):
            _launch.set_launch_mode("c++")
    finally:
        _launch.set_launch_mode(old)


# ------------------------------------------------------------------------------------------
# on the card
# ------------------------------------------------------------------------------------------
cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


def _call(name, x, ptr, p, w=None, b=None, log=False):
    if name == "segment_max":
        return SMX.segment_max(x, ptr, p)
    if name == "linear_segment_max":
        return LSM.linear_segment_max(x, w, b, ptr, p)
    if name == "segment_mean_gather":
        return SMG.segment_mean_gather(x, ptr, p)
    return SSM.segment_softmax(x, ptr, p, log)


@cuda
@needs_native
@pytest.mark.parametrize("name", ["segment_max", "linear_segment_max", "segment_mean_gather",
                                  "segment_softmax", "log_softmax"])
@pytest.mark.parametrize("E,C,S,perm,dtype,idx", list(_cases()))
def test_cuda_native_equals_python_path(monkeypatch, name, E, C, S, perm, dtype, idx):
    x, ptr, p = (t.cuda() if t is not None else None
                 for t in _inputs(E, C, S, perm, dtype, idx, seed=E + 7 * S))
    w = torch.randn(C, C, dtype=dtype, device="cuda") if name == "linear_segment_max" else None
    b = torch.randn(C, dtype=dtype, device="cuda") if w is not None else None
    log = name == "log_softmax"
    op = "segment_softmax" if log else name
    old = _launch.get_launch_mode()
    _native.clear()
    try:
        _launch.set_launch_mode("fast")
        want = _call(op, x, ptr, p, w, b, log)
        _launch.set_launch_mode("native")
        first = _call(op, x, ptr, p, w, b, log)   # registers (or finds) the kernel
        n = _native.registered()
        mod = {"segment_max": SMX, "linear_segment_max": LSM, "segment_mean_gather": SMG,
               "segment_softmax": SSM}[op]

        def no_python_launch(fn):
            raise AssertionError("the Python path launched")
        monkeypatch.setattr(mod, "launcher", no_python_launch)
        second = _call(op, x, ptr, p, w, b, log)  # from C++ alone
        assert _native.registered() == n == 1, _native.REFUSED
    finally:
        _launch.set_launch_mode(old)
    for a, b_, c in zip(*(o if isinstance(o, tuple) else (o,) for o in (want, first, second))):
        assert torch.equal(a, b_) and torch.equal(a, c)
    assert not _native.REFUSED, _native.REFUSED


# ------------------------------------------------------------------------------------------
# the CUDA defaults that these figures chose (eswn_ops._lib.DEFAULT_CUDA_BACKEND)
# ------------------------------------------------------------------------------------------
@needs_native
def test_cuda_defaults_follow_the_measured_figures(monkeypatch):
    from torch.utils._python_dispatch import TorchDispatchMode

    from eswn_ops import _lib

    monkeypatch.setattr(_lib, "compiled_has_cuda", lambda: True)
    monkeypatch.setattr(_lib, "_global_backend", "auto")
    cuda = torch.device("cuda")
    want = {"radius_edges": "compiled", "segment_max": "triton", "segment_mean_gather": "triton",
            "segment_softmax": "triton", "linear_segment_max": "triton"}
    for op, be in want.items():
        assert _lib.resolve(op, cuda) == be, op
    # linear_segment_max above 2**24 elements of x: the compiled op (faster at E x C = 67M)
    assert _lib.resolve("linear_segment_max", cuda, 262_144 * 16) == "triton"
    assert _lib.resolve("linear_segment_max", cuda, 4_194_304 * 16) == "compiled"
    # CPU tensors keep the compiled ops
    assert _lib.resolve("segment_max", torch.device("cpu")) == "compiled"
    # the Triton defaults were measured through the C++ host path: without it, or traced,
    # the compiled ops
    with monkeypatch.context() as m:
        m.setattr(_launch, "_MODE", ["fast"])
        assert _lib.resolve("segment_max", cuda) == "compiled"

    class Mode(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            return func(*args, **(kwargs or {}))
    with Mode():
        assert _lib.resolve("segment_softmax", cuda) == "compiled"
    # an explicit backend is always honoured
    with _lib.backend("compiled"):
        assert _lib.resolve("segment_max", cuda) == "compiled"
