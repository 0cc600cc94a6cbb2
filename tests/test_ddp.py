"""DistributedDataParallel with synchronised BatchNorm over edges (eswn_ops.nn.sync).

Two CPU processes (gloo) each take half of a batch of pairs, so each holds a different number
of edges. After one DDP step the gradients (times the world size: DDP averages) and the
running statistics must equal those of a single process on the whole batch, in float64.
"""
import os
import socket
import tempfile

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from eswn_ops.nn import ESWN
from eswn_ops.nn import functional as EF
from eswn_ops.nn.sync import convert_sync_batchnorm, sync_batch_norm

WORLD = 2
SIZES_A = [7, 5, 9, 4]   # pairs 0,1 go to rank 0, pairs 2,3 to rank 1
SIZES_B = [6, 8, 5, 7]
C = 24


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _batch():
    g = torch.Generator().manual_seed(123)
    fa = torch.randn(sum(SIZES_A), C, generator=g, dtype=torch.float64)
    fb = torch.randn(sum(SIZES_B), C, generator=g, dtype=torch.float64)
    return fa, fb


def _ptr(sizes):
    p = torch.zeros(len(sizes) + 1, dtype=torch.long)
    p[1:] = torch.tensor(sizes).cumsum(0)
    return p


def _slice(f, sizes, pairs):
    p = _ptr(sizes).tolist()
    rows = torch.cat([torch.arange(p[b], p[b + 1]) for b in pairs])
    counts = [sizes[b] for b in pairs]
    return f[rows], _ptr(counts), rows


def _model(memory_efficient):
    torch.manual_seed(7)
    return ESWN(C, split=8, layers=2, channels=8, radius=1.25,
                memory_efficient=memory_efficient).double()


def _loss(scores):
    return (scores.sin() + scores ** 2).sum()


def _step(model, fa, fb, pa, pb):
    fa = fa.clone().requires_grad_(True)
    fb = fb.clone().requires_grad_(True)
    out = model(fa, fb, pa, pb)
    _loss(out.scores).backward()
    return out, fa.grad, fb.grad


def _worker(rank, port, outdir):
    torch.set_num_threads(1)
    os.environ["MASTER_ADDR"] = "127.0.0.1"
    os.environ["MASTER_PORT"] = str(port)
    dist.init_process_group("gloo", rank=rank, world_size=WORLD)
    try:
        res = {}
        fa, fb = _batch()
        pairs = [2 * rank, 2 * rank + 1]
        la, pa, rows_a = _slice(fa, SIZES_A, pairs)
        lb, pb, rows_b = _slice(fb, SIZES_B, pairs)
        for me in (True, False):
            model = convert_sync_batchnorm(_model(me))
            ddp = torch.nn.parallel.DistributedDataParallel(model)
            out, ga, gb = _step(ddp, la, lb, pa, pb)
            res[me] = dict(
                E=out.edges.num_edges,
                grads={n: p.grad.clone() * WORLD for n, p in model.named_parameters()},
                buffers={n: b.clone() for n, b in model.named_buffers()},
                ga=ga, gb=gb, rows_a=rows_a, rows_b=rows_b, scores=out.scores.detach(),
            )
        # the function itself on uneven row counts, incl. affine=False / momentum=None
        g = torch.Generator().manual_seed(5)
        v_all = torch.randn(11, 3, generator=g, dtype=torch.float64) * 3 + 10
        cut = 4
        v = (v_all[:cut] if rank == 0 else v_all[cut:]).clone().requires_grad_(True)
        bn = torch.nn.BatchNorm1d(3, momentum=None).double()
        w = torch.tensor([0.5, -1.5, 2.0], dtype=torch.float64, requires_grad=True)
        b = torch.tensor([0.1, 0.2, -0.3], dtype=torch.float64, requires_grad=True)
        y = sync_batch_norm(v, bn, w, b, True)
        gy = torch.linspace(-1, 1, 33, dtype=torch.float64).view(11, 3)
        gy = gy[:cut] if rank == 0 else gy[cut:]
        y.backward(gy)
        wg, bg = w.grad.clone(), b.grad.clone()
        dist.all_reduce(wg)
        dist.all_reduce(bg)
        res["fn"] = dict(y=y.detach(), gv=v.grad, gw=wg, gb=bg, rm=bn.running_mean.clone(),
                         rv=bn.running_var.clone(), nbt=bn.num_batches_tracked.clone())
        torch.save(res, os.path.join(outdir, f"rank{rank}.pt"))
    finally:
        dist.destroy_process_group()


@pytest.fixture(scope="module")
def ddp_results():
    if not dist.is_available() or not dist.is_gloo_available():
        pytest.skip("torch.distributed with gloo is not available")
    with tempfile.TemporaryDirectory() as d:
        mp.spawn(_worker, args=(_free_port(), d), nprocs=WORLD, join=True)
        yield [torch.load(os.path.join(d, f"rank{r}.pt")) for r in range(WORLD)]


@pytest.mark.parametrize("memory_efficient", [True, False], ids=["recompute", "plain"])
def test_ddp_matches_single_process(ddp_results, memory_efficient):
    fa, fb = _batch()
    model = _model(memory_efficient)
    out, ga, gb = _step(model, fa, fb, _ptr(SIZES_A), _ptr(SIZES_B))
    res = [r[memory_efficient] for r in ddp_results]
    # different edge counts per process, together the whole batch's
    assert res[0]["E"] != res[1]["E"]
    assert res[0]["E"] + res[1]["E"] == out.edges.num_edges
    torch.testing.assert_close(torch.cat([r["scores"] for r in res]), out.scores.detach(),
                               rtol=1e-12, atol=1e-12)
    for n, p in model.named_parameters():
        for r in res:
            torch.testing.assert_close(r["grads"][n], p.grad, rtol=1e-10, atol=1e-12, msg=n)
    for n, b in model.named_buffers():
        for r in res:
            torch.testing.assert_close(r["buffers"][n], b, rtol=1e-12, atol=1e-12, msg=n)
    # input gradients: each process gets the whole-batch gradient of its own rows
    for r in res:
        torch.testing.assert_close(r["ga"], ga[r["rows_a"]], rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(r["gb"], gb[r["rows_b"]], rtol=1e-10, atol=1e-12)


def test_sync_batch_norm_function_uneven_rows(ddp_results):
    g = torch.Generator().manual_seed(5)
    v = (torch.randn(11, 3, generator=g, dtype=torch.float64) * 3 + 10).requires_grad_(True)
    bn = torch.nn.BatchNorm1d(3, momentum=None).double()
    w = torch.tensor([0.5, -1.5, 2.0], dtype=torch.float64, requires_grad=True)
    b = torch.tensor([0.1, 0.2, -0.3], dtype=torch.float64, requires_grad=True)
    y = EF.batch_norm(v, bn, w, b, True)  # no process group here: the plain path
    gy = torch.linspace(-1, 1, 33, dtype=torch.float64).view(11, 3)
    y.backward(gy)
    r0, r1 = ddp_results[0]["fn"], ddp_results[1]["fn"]
    tol = dict(rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(torch.cat([r0["y"], r1["y"]]), y.detach(), **tol)
    torch.testing.assert_close(torch.cat([r0["gv"], r1["gv"]]), v.grad, **tol)
    for r in (r0, r1):
        torch.testing.assert_close(r["gw"], w.grad, **tol)
        torch.testing.assert_close(r["gb"], b.grad, **tol)
        torch.testing.assert_close(r["rm"], bn.running_mean, **tol)
        torch.testing.assert_close(r["rv"], bn.running_var, **tol)
        assert int(r["nbt"]) == int(bn.num_batches_tracked) == 1


def test_convert_flags_only_eswn_batchnorms():
    m = torch.nn.Sequential(torch.nn.BatchNorm1d(4), _model(True))
    convert_sync_batchnorm(m)
    assert not getattr(m[0], "eswn_sync", False)
    flagged = [bn for bn in m[1].modules() if getattr(bn, "eswn_sync", False)]
    assert len(flagged) == 2 * 2 + 2  # two per weaving layer, two in the output layer
    # without a process group the flagged model is the plain model
    fa, fb = _batch()
    ref = _model(True)
    a = m[1](fa, fb, _ptr(SIZES_A), _ptr(SIZES_B)).scores
    b = ref(fa, fb, _ptr(SIZES_A), _ptr(SIZES_B)).scores
    assert torch.equal(a, b)
