"""Determinism: under torch.use_deterministic_algorithms(True) every op (forward and backward
through autograd) and an ESWN forward + backward give bit-identical results run to run, on CPU
(with several threads, so that a parallel split would show) and on CUDA when available.

Investigation (torch 2.13's list in torch.use_deterministic_algorithms.__doc__): the torch ops
the package calls outside its kernels are index_select (+ its backward: index_add), gather,
index_add / index_copy / scatter_reduce('amax'/'amin') in the reference, bincount without
weights, cumsum of integer counts, stable sort, unique, searchsorted, repeat_interleave,
F.linear and F.batch_norm. In deterministic mode torch runs all of them deterministically on CUDA
(index_add, index_copy, index_select backward, gather backward, scatter_add, scatter_reduce
'sum'/'mean' have deterministic paths; amax/amin are exact); none is on the "throws" list
(bincount *with weights*, cumsum of floats, scatter_reduce 'prod' would be). The compiled CUDA
and Triton kernels use no float atomics (CSR-ordered reductions, two-stage weight gradients,
dst-sorted radius backward). So no path needs to raise; this test pins that.
"""
import pytest
import torch

import eswn_ops
from eswn_ops.nn import ESWN

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
BACKENDS = ["auto", "reference"]
RUNS = 3


@pytest.fixture(autouse=True)
def _deterministic():
    prev = torch.are_deterministic_algorithms_enabled()
    prev_warn = torch.is_deterministic_algorithms_warn_only_enabled()
    threads = torch.get_num_threads()
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(2)  # a parallel split that changes the summation order would show
    yield
    torch.use_deterministic_algorithms(prev, warn_only=prev_warn)
    torch.set_num_threads(threads)


def _bits(t):
    """A tensor's exact content (NaN-safe), for bitwise comparison."""
    t = t.detach().cpu().contiguous()
    if t.is_floating_point():
        return t.view(torch.int64 if t.element_size() == 8 else torch.int32)
    return t


def _assert_identical(runs):
    first = runs[0]
    for other in runs[1:]:
        assert len(other) == len(first)
        for a, b in zip(first, other):
            if a is None or b is None:
                assert a is None and b is None
                continue
            assert a.shape == b.shape and a.dtype == b.dtype
            assert torch.equal(_bits(a), _bits(b)), "results differ between runs"


def _segment_inputs(device, E=3000, S=97, C=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    cuts = torch.sort(torch.randint(0, E + 1, (S - 1,), generator=g)).values
    ptr = torch.cat([torch.zeros(1, dtype=torch.long), cuts, torch.tensor([E])]).to(device)
    perm = torch.randperm(E, generator=g).to(device)
    # values with many ties and wide dynamic range: ordering of sums matters
    x = (torch.randn(E, C, generator=g, dtype=torch.float32) * 10 ** torch.randint(
        -3, 4, (E, 1), generator=g)).to(device)
    x[1::2] = x[0::2][: x[1::2].shape[0]]  # duplicate rows: ties
    return x, ptr, perm


def _run_op(name, device, backend):
    x, ptr, perm = _segment_inputs(device)
    with eswn_ops.backend(backend):
        x = x.clone().requires_grad_(True)
        g = torch.Generator().manual_seed(1)
        if name == "radius_edges":
            xa = torch.randn(600, 3, generator=g).to(device).requires_grad_(True)
            xb = torch.randn(500, 3, generator=g).to(device).requires_grad_(True)
            pa = torch.tensor([0, 250, 600], device=device)
            pb = torch.tensor([0, 300, 500], device=device)
            src, dst, dist = eswn_ops.radius_edges(xa, xb, pa, pb, 0.9)
            w = torch.randn(dist.shape, generator=g).to(device)
            ga, gb = torch.autograd.grad((dist * w).sum(), [xa, xb])
            return src, dst, dist, ga, gb
        if name == "linear_segment_max":
            w = torch.randn(8, x.shape[1], generator=g).to(device).requires_grad_(True)
            b = torch.randn(8, generator=g).to(device).requires_grad_(True)
            out, arg = eswn_ops.linear_segment_max(x, w, b, ptr, perm)
            up = torch.randn(out.shape, generator=g).to(device)
            return (out, arg) + torch.autograd.grad((out * up).sum(), [x, w, b])
        fn = getattr(eswn_ops, name)
        res = fn(x, ptr, perm)
        out = res[0] if isinstance(res, tuple) else res
        extra = (res[1],) if isinstance(res, tuple) else ()
        up = torch.randn(out.shape, generator=g).to(device)
        (gx,) = torch.autograd.grad((out * up).sum(), [x])
        return (out,) + extra + (gx,)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", ["radius_edges", "segment_max", "linear_segment_max",
                                  "segment_mean_gather", "segment_softmax",
                                  "segment_log_softmax"])
def test_op_bit_identical(name, device, backend):
    if backend == "auto" and device == "cpu" and not eswn_ops.compiled_has_cpu():
        pytest.skip("compiled CPU library not built")
    _assert_identical([_run_op(name, device, backend) for _ in range(RUNS)])


def _eswn_run(device, memory_efficient, impl, cross):
    torch.manual_seed(0)
    m = ESWN(24, split=8, layers=3, channels=8, radius=1.2, cross=cross,
             memory_efficient=memory_efficient, impl=impl).to(device)
    g = torch.Generator().manual_seed(3)
    fa = torch.randn(120, 24, generator=g).to(device).requires_grad_(True)
    fb = torch.randn(100, 24, generator=g).to(device).requires_grad_(True)
    pa = torch.tensor([0, 50, 120], device=device)
    pb = torch.tensor([0, 40, 100], device=device)
    out = m(fa, fb, pa, pb)
    grads = torch.autograd.grad((out.scores.sin() * out.scores).sum(),
                                [fa, fb, *m.parameters()])
    return (out.scores, out.edges.src, out.edges.dst, out.edges.col_perm, *grads,
            *m.buffers())


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("cfg", [(True, "eswn", "mean"), (False, "eswn", "transpose"),
                                 (False, "torch", "mean")],
                         ids=["recompute-mean", "plain-transpose", "torchops-mean"])
def test_eswn_forward_backward_bit_identical(device, cfg):
    runs = [_eswn_run(device, *cfg) for _ in range(RUNS)]
    assert runs[0][1].numel() > 100
    _assert_identical(runs)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_nondeterministic_torch_ops_raise_rather_than_differ():
    """The guard itself: an op torch cannot run deterministically raises in this mode (so a
    future use of one in the package would surface as an error here, not as drift)."""
    x = torch.randn(10, device="cuda")
    with pytest.raises(RuntimeError, match="deterministic"):
        torch.bincount(torch.zeros(10, dtype=torch.long, device="cuda"), weights=x)
