"""eswn_ops.triton._launch: the cached-launch path of the Triton ops, checked on the CPU with
a stand-in for a JITFunction (the real launches run in the GPU suite, tests/test_triton.py on
CUDA): which calls reuse a compiled kernel, which compile, which take the plain path, and that
the launcher gets the arguments in the kernel's order."""
from __future__ import annotations

import pytest
import torch

pytest.importorskip("triton")

from eswn_ops.triton import _launch as L  # noqa: E402


class _Param:
    def __init__(self, constexpr):
        self.is_constexpr = constexpr


class _Compiled:
    """Stands in for triton's CompiledKernel: records launcher calls."""

    def __init__(self):
        self.function = "function"
        self.packed_metadata = "packed"
        self.launches = []

    def run(self, *args):
        self.launches.append(args)

    def launch_metadata(self, grid, stream, *args):
        return ("meta", grid)


class _FakeJIT:
    """A kernel (x, n, flag, C: constexpr, B: constexpr); fn[grid](...) 'compiles' and
    launches once, returning a new _Compiled, as JITFunction.run returns its kernel."""

    arg_names = ["x", "n", "flag", "C", "B"]
    params = [_Param(False), _Param(False), _Param(False), _Param(True), _Param(True)]

    def __init__(self):
        self.plain = []  # (grid, args, kwargs, compiled) per plain-path call

    def __getitem__(self, grid):
        def go(*args, **kwargs):
            ck = _Compiled()
            self.plain.append((grid, args, kwargs, ck))
            return ck
        return go


@pytest.fixture
def fast(monkeypatch):
    monkeypatch.delenv("TRITON_INTERPRET", raising=False)
    monkeypatch.delenv("ESWN_TRITON_LAUNCH", raising=False)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)
    monkeypatch.setattr(torch._C, "_cuda_getCurrentRawStream", lambda d: 1234 + d,
                        raising=False)
    fn = _FakeJIT()
    return fn, L.FastKernel(fn)


def test_same_key_reuses_the_compiled_kernel(fast):
    fn, fk = fast
    x = torch.zeros(64)
    fk[(3, 2)](x, 37, True, C=16, B=4, num_warps=2)
    assert len(fn.plain) == 1
    ck = fn.plain[0][3]
    # same dtypes, alignment, integer class (not 1, not a multiple of 16, int32), constexprs
    y = torch.ones(64)
    fk[(5,)](y, 53, True, C=16, B=4, num_warps=2)
    assert len(fn.plain) == 1
    (launch,) = ck.launches
    assert launch[:4] == (5, 1, 1, 1234)
    assert launch[4:6] == ("function", "packed")
    assert launch[9] is y and launch[10:] == (53, True, 16, 4)


@pytest.mark.parametrize("change", [
    dict(C=32),                     # a constexpr's value
    dict(num_warps=4),              # a launch option
    dict(n=48),                     # an integer now divisible by 16
    dict(n=1),                      # an integer equal to 1
    dict(n=2 ** 31 + 3),            # an integer past int32
    dict(flag=False),               # a bool's value
    dict(x="double"),               # a pointer's dtype
    dict(x="misaligned"),           # a pointer no longer 16-byte aligned
])
def test_what_triton_specializes_on_compiles_again(fast, change):
    fn, fk = fast
    base = dict(x=torch.zeros(64), n=37, flag=True, C=16, B=4, num_warps=2)
    call = dict(base, **change)
    if call["x"] == "double":
        call["x"] = torch.zeros(64, dtype=torch.float64)
    elif call["x"] == "misaligned":
        call["x"] = torch.zeros(65)[1:]
    for kw in (base, call):
        kw = dict(kw)
        fk[(1,)](kw.pop("x"), kw.pop("n"), kw.pop("flag"), **kw)
    assert len(fn.plain) == 2
    kw = dict(call)
    fk[(1,)](kw.pop("x"), kw.pop("n"), kw.pop("flag"), **kw)  # now cached
    assert len(fn.plain) == 2 and len(fn.plain[1][3].launches) == 1


def test_unusual_calls_take_the_plain_path(fast):
    fn, fk = fast
    x = torch.zeros(64)
    fk[(1,)](x, 37, True, C=16)              # B left to a default
    fk[(1,)](x, 37, True, C=16)
    fk[lambda meta: (1,)](x, 37, True, C=16, B=4)   # a callable grid
    fk[(1,)](x, 37.0 + 0j, True, C=16, B=4)  # an argument kind the key does not know
    fk[(1,)](x, 37.0 + 0j, True, C=16, B=4)
    assert len(fn.plain) == 5
    assert all(not c[3].launches for c in fn.plain)


def test_a_second_device_compiles_its_own(fast, monkeypatch):
    fn, fk = fast
    x = torch.zeros(64)
    fk[(1,)](x, 37, True, C=16, B=4)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 1)
    fk[(1,)](x, 37, True, C=16, B=4)
    assert len(fn.plain) == 2
    fk[(1,)](x, 37, True, C=16, B=4)
    assert fn.plain[1][3].launches[0][3] == 1235  # device 1's current stream


def test_launcher_choice(monkeypatch):
    from torch._library.triton import set_wrap_triton_enabled

    fn = _FakeJIT()
    monkeypatch.delenv("TRITON_INTERPRET", raising=False)
    monkeypatch.setenv("ESWN_TRITON_LAUNCH", "fast")
    with set_wrap_triton_enabled(False):
        fk = L.launcher(fn)
        assert isinstance(fk, L.FastKernel) and L.launcher(fn) is fk  # one per kernel
        monkeypatch.setenv("ESWN_TRITON_LAUNCH", "jit")
        assert L.launcher(fn) is fn
        monkeypatch.setenv("ESWN_TRITON_LAUNCH", "fast")
        monkeypatch.setenv("TRITON_INTERPRET", "1")
        assert L.launcher(fn) is fn
    # while tracing (wrap_triton enabled), the kernel goes to torch's wrapper
    calls = []
    monkeypatch.setattr(L, "wrap_triton", lambda k: calls.append(k) or "wrapped")
    with set_wrap_triton_enabled(True):
        assert L.launcher(fn) == "wrapped" and calls == [fn]
