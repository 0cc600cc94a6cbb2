"""Data-parallel ESWN training with torchrun: one process per GPU (NCCL), or CPU processes
(gloo) without GPUs. BatchNorm statistics over edges are synchronised across processes
(eswn_ops.nn.sync), so the step equals one process on the concatenated batch.

    torchrun --nproc_per_node 2 benchmarks/ddp_train.py --batch-per-rank 8 --points 1024
    torchrun --nproc_per_node 1 benchmarks/ddp_train.py ...        # the one-GPU baseline
    torchrun --nproc_per_node 2 benchmarks/ddp_train.py --check    # gradients vs one process

--check: after one step, rank 0 recomputes the step on the whole (concatenated) batch in a
single process without DDP and compares every parameter gradient (fp32 tolerance).
Prints throughput (pairs per second) over --steps timed steps.
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import time

# NVLink multicast stays off on the lent machines (device README): set before NCCL starts.
for _k, _v in (("NCCL_NVLS_ENABLE", "0"), ("TORCH_SYMM_MEM_DISABLE_MULTICAST", "1"),
               ("NVSHMEM_DISABLE_NVLS", "1")):
    os.environ.setdefault(_k, _v)

import torch  # noqa: E402
import torch.distributed as dist  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from eswn_ops.nn import ESWN, matching_nll  # noqa: E402
from eswn_ops.nn.sync import convert_sync_batchnorm  # noqa: E402


def make_batch(B, N, C, noise, seed, device):
    """B pairs of noisy views of the same features under random permutations, with the ground
    truth as flat (gt_src, gt_dst)."""
    g = torch.Generator().manual_seed(seed)
    t = torch.randn(B, N, C, generator=g)
    perm = torch.stack([torch.randperm(N, generator=g) for _ in range(B)])
    fa = t + noise * torch.randn(B, N, C, generator=g)
    fb = torch.gather(t, 1, perm[..., None].expand(-1, -1, C)) + noise * torch.randn(
        B, N, C, generator=g)
    inv = torch.argsort(perm, dim=1)
    gt_src = torch.arange(B * N)
    gt_dst = (inv + torch.arange(B)[:, None] * N).reshape(-1)
    return [x.to(device) for x in (fa, fb, gt_src, gt_dst)]


def step(model, batch):
    fa, fb, s, d = batch
    scores, edges = model(fa, fb, extra_edges=(s, d))
    loss, _ = matching_nll(scores, edges, s, d)
    loss.backward()
    return loss


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--batch-per-rank", type=int, default=8)
    p.add_argument("--points", type=int, default=1024, help="N = M per pair")
    p.add_argument("--channels-in", type=int, default=64)
    p.add_argument("--layers", type=int, default=10)
    p.add_argument("--radius", type=float, default=1.1)
    p.add_argument("--noise", type=float, default=0.6)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--check", action="store_true")
    p.add_argument("--out", default=None, help="JSON file for the throughput (rank 0)")
    args = p.parse_args()
    use_cuda = torch.cuda.is_available()
    dist.init_process_group("nccl" if use_cuda else "gloo")
    rank, world = dist.get_rank(), dist.get_world_size()
    device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if use_cuda else "cpu")
    if use_cuda:
        torch.cuda.set_device(device)
    torch.manual_seed(0)
    model = ESWN(args.channels_in, split=16, layers=args.layers, channels=16,
                 radius=args.radius).to(device).train()
    reference = copy.deepcopy(model) if args.check else None
    model = convert_sync_batchnorm(model)
    ddp = torch.nn.parallel.DistributedDataParallel(
        model, device_ids=[device.index] if use_cuda else None)
    B = args.batch_per_rank
    batches = [make_batch(world * B, args.points, args.channels_in, args.noise, seed, device)
               for seed in range(2)]

    def shard(batch):  # this rank's pairs of the global batch
        fa, fb, s, d = batch
        N = args.points
        lo, hi = rank * B, (rank + 1) * B
        sel = (s >= lo * N) & (s < hi * N)
        return fa[lo:hi], fb[lo:hi], s[sel] - lo * N, d[sel] - lo * N

    if args.check:
        step(ddp, shard(batches[0]))
        if rank == 0:
            step(reference, batches[0])  # one process, the whole batch, no DDP
            # relative to the largest gradient entry: some gradients (the biases before a
            # BatchNorm) are exactly 0 in exact arithmetic, so a per-tensor ratio means nothing
            scale = max(float(b.grad.abs().max()) for b in reference.parameters())
            worst = max(float((a.grad - b.grad).abs().max())
                        for a, b in zip(model.parameters(), reference.parameters())) / scale
            print(f"gradient check vs one process on the concatenated batch: max error "
                  f"{worst:.2e} of the largest gradient ({'PASS' if worst < 1e-4 else 'FAIL'})",
                  flush=True)
        ddp.zero_grad(set_to_none=True)
    opt = torch.optim.Adam(ddp.parameters(), lr=1e-3)
    local = [shard(b) for b in batches]

    def train(steps):  # optimiser steps, then wait for every rank's device work
        for i in range(steps):
            opt.zero_grad(set_to_none=True)
            step(ddp, local[i % 2])
            opt.step()
        if use_cuda:
            torch.cuda.synchronize()
        dist.barrier()

    train(3)  # warm-up
    t0 = time.perf_counter()
    train(args.steps)
    dt = time.perf_counter() - t0
    pairs_per_s = args.steps * B * world / dt
    if rank == 0:
        res = dict(world=world, batch_per_rank=B, n=args.points, steps=args.steps,
                   step_ms=dt / args.steps * 1e3, pairs_per_s=pairs_per_s,
                   device=torch.cuda.get_device_name(device) if use_cuda else "cpu")
        print(json.dumps(res), flush=True)
        if args.out:
            with open(args.out, "w") as fh:
                json.dump(res, fh)
    dist.destroy_process_group()


if __name__ == "__main__":
    main()
