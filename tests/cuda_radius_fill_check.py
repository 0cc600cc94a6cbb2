"""radius_edges on CUDA: the bitmask fill writes the same bits as the other fill paths.

The float path has four ways of writing an edge's distance, each meant to give the canonical
warp_d2 value bit for bit (csrc/cuda/radius_edges.cuh): the bitmask fill (the default for rows
within ESWN_RADIUS_MASK_BYTES: radius_mask_fill_kernel, or with ESWN_RADIUS_FILL=block
radius_mask_fill_block_kernel, B rows staged in shared memory, for 16-byte rows of D <= 256),
the screen's FILL pass (lane_d2, every row with ESWN_RADIUS_MASK_BYTES=0)
and the v1 kernels (warp_d2, ESWN_RADIUS_VARIANT=old). These settings are read once per
process, so this runs in steps:

    python tests/cuda_radius_fill_check.py save OUT.pt
    ESWN_RADIUS_FILL=block python tests/cuda_radius_fill_check.py compare OUT.pt
    ESWN_RADIUS_MASK_BYTES=0 python tests/cuda_radius_fill_check.py compare OUT.pt
    ESWN_RADIUS_VARIANT=old python tests/cuda_radius_fill_check.py compare OUT.pt

Cases: D below, at and above a warp's 32 lanes and the fill's register-resident 256, D % 4
!= 0 and 16-byte-misaligned rows (the scalar fill), unit and Gaussian features, several pairs
and empty ones. Exit status 1 on any difference.
"""
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import eswn_ops  # noqa: E402,F401  (loads the ops)

OPS = torch.ops.eswn_ops
DEV = torch.device("cuda")
CASES = [  # (Ns, Ms, D, unit, misaligned)
    ([40, 0, 70], [55, 30, 0], 3, False, False),
    ([300, 129], [260, 400], 16, True, False),
    ([200], [333], 33, False, False),
    ([512, 77], [640, 90], 240, True, False),
    ([512], [700], 240, True, True),
    ([150], [260], 256, True, False),
    ([130], [150], 300, True, False),
    ([90], [201], 300, False, True),
]


def features(n, D, unit, misaligned, g):
    x = torch.randn(n, D, generator=g, dtype=torch.float64)
    if unit:
        x = x / x.norm(dim=1, keepdim=True).clamp(min=1e-12)
    x = x.float()
    if not misaligned:
        return x.to(DEV)
    buf = torch.empty(n * D + 1, device=DEV)  # rows 4 bytes off the 16-byte alignment
    out = buf[1:].view(n, D)
    out.copy_(x)
    return out


def run_cases():
    results = []
    for i, (Ns, Ms, D, unit, mis) in enumerate(CASES):
        g = torch.Generator().manual_seed(100 + i)
        xa = features(sum(Ns), D, unit, mis, g)
        xb = features(sum(Ms), D, unit, mis, g)
        pa = torch.tensor([0] + Ns, device=DEV).cumsum(0)
        pb = torch.tensor([0] + Ms, device=DEV).cumsum(0)
        # r: about 5 % of the first pair's (n, m) are edges
        d = torch.cdist(xa[:Ns[0]].double(), xb[:Ms[0]].double())
        r = float(d.flatten().kthvalue(max(1, d.numel() // 20)).values)
        src, dst, dist = OPS.radius_edges(xa, xb, pa, pb, r, -1, -1)
        results.append((src.cpu(), dst.cpu(), dist.cpu()))
        print(f"case {i}: Ns={Ns} Ms={Ms} D={D} unit={unit} misaligned={mis}: "
              f"{src.numel()} edges")
    return results


def main():
    if len(sys.argv) != 3 or sys.argv[1] not in ("save", "compare"):
        print(__doc__)
        return 2
    mode, path = sys.argv[1], sys.argv[2]
    got = run_cases()
    if mode == "save":
        torch.save(got, path)
        print(f"saved {len(got)} cases to {path}")
        return 0
    want = torch.load(path)
    bad = 0
    for i, (a, b) in enumerate(zip(got, want)):
        for name, x, y in zip(("src", "dst", "dist"), a, b):
            if name == "dist":  # bit patterns
                x, y = x.view(torch.int32), y.view(torch.int32)
            if not (x.shape == y.shape and torch.equal(x, y)):
                bad += 1
                print(f"case {i}: {name} differs ({tuple(x.shape)} vs {tuple(y.shape)})")
    env = {k: v for k, v in os.environ.items() if k.startswith("ESWN_RADIUS")}
    print(f"{len(got)} cases compared with {env or 'the defaults'}: "
          f"{'identical' if bad == 0 else f'{bad} differences'}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
