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


def test_empty_launch_hooks_are_not_called(fast, monkeypatch):
    """Triton's launch hooks are HookChains, empty unless a profiler adds to them: an empty
    one is passed as None (no launch metadata built, no call per launch); a chain with a
    hook, or a plain callable, is passed with the metadata."""
    from triton import knobs

    fn, fk = fast
    x = torch.zeros(64)
    fk[(3,)](x, 37, True, C=16, B=4, num_warps=2)
    ck = fn.plain[0][3]
    chain = type(knobs.runtime.launch_enter_hook)
    monkeypatch.setattr(knobs.runtime, "launch_enter_hook", chain())
    monkeypatch.setattr(knobs.runtime, "launch_exit_hook", chain())
    fk[(3,)](x, 37, True, C=16, B=4, num_warps=2)
    assert ck.launches[-1][6:9] == (None, None, None)
    enter, leave = chain(), chain()
    enter.add(print)
    monkeypatch.setattr(knobs.runtime, "launch_enter_hook", enter)
    monkeypatch.setattr(knobs.runtime, "launch_exit_hook", leave)
    fk[(3,)](x, 37, True, C=16, B=4, num_warps=2)
    assert ck.launches[-1][6:9] == (("meta", (3,)), enter, None)
    monkeypatch.setattr(knobs.runtime, "launch_exit_hook", len)
    fk[(3,)](x, 37, True, C=16, B=4, num_warps=2)
    assert ck.launches[-1][7:9] == (enter, len)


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
    monkeypatch.setattr(L, "_MODE", ["fast"])
    with set_wrap_triton_enabled(False):
        fk = L.launcher(fn)
        assert isinstance(fk, L.FastKernel) and L.launcher(fn) is fk  # one per kernel
        L.set_launch_mode("jit")
        assert L.launcher(fn) is fn and L.get_launch_mode() == "jit"
        L.set_launch_mode("fast")
        assert L.launcher(fn) is fk
        # the interpreter's kernels launch only through fn[grid]
        monkeypatch.setattr(L, "InterpretedFunction", _FakeJIT)
        other = _FakeJIT()
        assert L.launcher(other) is other and L.launcher(other) is other
        # something that is not a kernel with parameters: passed through
        bare = type("Bare", (), {})()
        assert L.launcher(bare) is bare
    with pytest.raises(ValueError, match="launch mode"):
        L.set_launch_mode("fastest")
    # while tracing (wrap_triton enabled), the kernel goes to torch's wrapper
    calls = []
    monkeypatch.setattr(L, "wrap_triton", lambda k: calls.append(k) or "wrapped")
    with set_wrap_triton_enabled(True):
        assert L.launcher(fn) == "wrapped" and calls == [fn]


def test_a_runtime_argument_by_keyword_is_never_cached(fast):
    # its value would become part of the key: every call takes the plain path
    fn, fk = fast
    x = torch.zeros(64)
    for n in (37, 53, 37):
        fk[(1,)](x, n=n, flag=True, C=16, B=4)
    assert len(fn.plain) == 3 and not fk.cache


def test_positional_constexprs_take_the_generic_key(fast):
    fn, fk = fast
    x = torch.zeros(64)
    fk[(2, 3)](x, 37, True, 16, B=4)
    fk[(2, 3)](x, 53, True, 16, B=4)  # same key: cached
    assert len(fn.plain) == 1
    (launch,) = fn.plain[0][3].launches
    assert launch[:3] == (2, 3, 1) and launch[9] is x and launch[10:] == (53, True, 16, 4)
    fk[(2, 3)](x, 53, True, 32, B=4)  # another constexpr value
    assert len(fn.plain) == 2


def test_constexpr_true_and_one_are_different_keys(fast):
    fn, fk = fast
    x = torch.zeros(64)
    fk[(1,)](x, 37, True, C=16, B=True)
    fk[(1,)](x, 37, True, C=16, B=1)
    assert len(fn.plain) == 2


# --------------------------------------------------------------------------------------------
# Every launch site of the Triton ops takes the cached path. Run by the ops themselves (CPU
# tensors under the interpreter in CI, CUDA tensors on the card): each launch is also offered to
# a FastKernel around a stand-in with the kernel's own signature, twice; the second offer must
# hit its cache. A call site that passes a runtime argument by keyword, leaves a constexpr to its
# default or passes an argument kind the key does not know would silently take the plain
# (slower) path on the card, and fails here.
# --------------------------------------------------------------------------------------------
import importlib  # noqa: E402
import inspect  # noqa: E402
import re  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

_TRITON_DIR = Path(__file__).resolve().parents[1] / "eswn_ops" / "triton"


def _signature(fn):
    """(arg names, constexpr flags) of a JITFunction or of the interpreter's kernel."""
    if hasattr(fn, "params"):
        return list(fn.arg_names), [bool(p.is_constexpr) for p in fn.params]
    ps = list(inspect.signature(fn.fn).parameters.values())
    return [p.name for p in ps], ["constexpr" in str(p.annotation) for p in ps]


class _CountingJIT:
    def __init__(self, names, constexpr):
        self.arg_names = names
        self.params = [_Param(c) for c in constexpr]
        self.compiles = 0

    def __getitem__(self, grid):
        def go(*args, **kwargs):
            self.compiles += 1
            return _Compiled()
        return go


class _SiteChecker:
    """launcher(fn) stand-in: offers each launch to a fresh FastKernel twice, then launches fn
    as the op would have."""

    def __init__(self, fn, seen, sites):
        self.fn, self.seen, self.sites = fn, seen, sites

    def __getitem__(self, grid):
        caller = sys._getframe(1)  # the launch site: launcher(fn)[grid] in an op module
        self.sites.add((Path(caller.f_code.co_filename).name, caller.f_lineno))

        def go(*args, **kwargs):
            jit = _CountingJIT(*_signature(self.fn))
            fk = L.FastKernel(jit)
            fk[grid](*args, **kwargs)
            fk[grid](*args, **kwargs)
            self.seen.setdefault(self.fn.__name__, []).append(jit.compiles == 1 and bool(fk.cache))
            return self.fn[grid](*args, **kwargs)
        return go


# launch sites whose kernel is a variable: the kernels that variable takes, per module
_INDIRECT = {("segment_softmax", "kernel"): {"_softmax_fwd", "_softmax_bwd"}}
# how the modules launch: launcher(kernel) in the ops (triton_op bodies), launch(K.kernel) in
# the fused layer (direct_launcher, kernels in _weave_kernels)
_SITES = (("launcher", re.compile(r"\blauncher\((\w+)\)"), None),
          ("launch", re.compile(r"\blaunch\(K\.(\w+)\)"), "_weave_kernels"))


def _launch_sites():
    """({(module, launcher name, kernels' module): kernel names}, number of launch calls),
    read from the source (one launch call per regex match)."""
    sites, calls = {}, 0
    for path in sorted(_TRITON_DIR.glob("*.py")):
        if path.name == "_launch.py":
            continue
        text = path.read_text()
        for alias, pattern, owner in _SITES:
            for name in pattern.findall(text):
                calls += 1
                names = _INDIRECT.get((path.stem, name), {name})
                sites.setdefault((path.stem, alias, owner or path.stem), set()).update(names)
    return sites, calls


@pytest.fixture
def site_checks(monkeypatch):
    import os

    interp = os.environ.get("TRITON_INTERPRET", "0") == "1"
    if not (interp or torch.cuda.is_available()):
        pytest.skip("needs CUDA or TRITON_INTERPRET=1")
    import eswn_ops.triton  # noqa: F401

    # the cached path is what is checked: the forward segment ops' C++ host path ("native",
    # tests/test_triton_native.py) would launch past the stand-ins once it has their kernels
    monkeypatch.setattr(L, "_MODE", ["fast"])
    seen, sites, kernels = {}, set(), {}
    found, calls = _launch_sites()
    for (mod_name, alias, owner), names in found.items():
        mod = importlib.import_module(f"eswn_ops.triton.{mod_name}")
        kmod = importlib.import_module(f"eswn_ops.triton.{owner}")
        for n in names:
            assert hasattr(kmod, n), f"{alias}({n}) in {mod_name}: add its kernels to _INDIRECT"
            kernels[n] = getattr(kmod, n)
        monkeypatch.setattr(mod, alias, lambda fn: _SiteChecker(fn, seen, sites))
    if interp:
        monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)
        monkeypatch.setattr(torch._C, "_cuda_getCurrentRawStream", lambda d: 0, raising=False)
    dev = torch.device("cpu") if interp else torch.device("cuda")
    return seen, sites, calls, kernels, dev


def _run_fused_layers(dev, g, monkeypatch):
    """ESWN through the fused layer (first layer and a later one) in both cross modes of the
    fused path: training forward + backward, then an evaluation forward; the weight partials
    summed in one stage ("mean") and in two ("transpose", as at E = 262,144), so that every
    launch site runs."""
    from eswn_ops.nn import ESWN
    from eswn_ops.triton import weave

    chunk = weave._SUM_CHUNK

    fa = torch.randn(2, 8, 6, generator=g).to(dev).requires_grad_()
    fb = torch.randn(2, 7, 6, generator=g).to(dev).requires_grad_()
    for cross in ("mean", "transpose"):
        monkeypatch.setattr(weave, "_SUM_CHUNK", chunk if cross == "mean" else 2)
        torch.manual_seed(0)
        model = ESWN(6, split=2, layers=2, channels=4, radius=None, cross=cross,
                     fused=True).to(dev)
        model.train()
        model(fa, fb).scores.square().mean().backward()
        model.eval()
        with torch.no_grad():
            model(fa, fb)


def test_every_launch_site_takes_the_cached_path(site_checks, monkeypatch):
    import eswn_ops.triton as T

    seen, sites, calls, kernels, dev = site_checks
    RE = importlib.import_module("eswn_ops.triton.radius_edges")
    g = torch.Generator().manual_seed(0)
    sizes = [3, 0, 5, 2]
    ptr = torch.tensor([0, 3, 3, 8, 10], device=dev)
    E = sum(sizes)
    perm = torch.randperm(E, generator=g).to(dev)
    x = torch.randn(E, 4, generator=g).to(dev).requires_grad_()
    w = torch.randn(16, 4, generator=g).to(dev).requires_grad_()
    b = torch.randn(16, generator=g).to(dev).requires_grad_()
    for p in (None, perm):
        out, _ = T.segment_max(x, ptr, p)
        lo, _ = T.linear_segment_max(x, w, b, ptr, p)
        sm = T.segment_softmax(x, ptr, p)
        lsm = T.segment_softmax(x, ptr, p, True)
        mg = T.segment_mean_gather(x, ptr, p)
        (out.sum() + lo.sum() + (sm * x).sum() + lsm.sum() + mg.sum()).backward()
    # radius_edges: the screened path and the direct-difference one, forward and backward
    xa = torch.randn(6, 3, generator=g).to(dev).requires_grad_()
    xb = torch.randn(7, 3, generator=g).to(dev).requires_grad_()
    pa = torch.tensor([0, 2, 6], device=dev)
    pb = torch.tensor([0, 4, 7], device=dev)
    saved = dict(RE.CONFIG)
    try:
        for screen, flat in ((True, False), (True, True), (False, False)):
            RE.CONFIG.update(screen=screen, flat_count=flat, block_n=32, block_m=32,
                             block_k=16, num_warps=4, num_stages=2, chunk_m=64, exact_rows=16,
                             norm_block_r=8, dist_block_e=16, dist_block_d=16)
            _, _, dist = T.radius_edges(xa, xb, pa, pb, 3.0)
            _, _, dk = T.radius_edges(xa, xb, pa, pb, 3.0, max_neighbors=2)
            (dist.sum() + dk.sum()).backward()
    finally:
        RE.CONFIG.clear()
        RE.CONFIG.update(saved)
    _run_fused_layers(dev, g, monkeypatch)
    uncached = {k: v for k, v in seen.items() if not all(v)}
    assert not uncached, f"launches that would take the plain path on the card: {uncached}"
    assert set(seen) == set(kernels), f"kernels not launched: {set(kernels) - set(seen)}"
    assert len(sites) == calls, f"launch sites run: {sorted(sites)}"
