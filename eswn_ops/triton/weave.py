"""Fused feature-weaving layer of ESWN (forward and backward) in Triton.

``weave_layer(state, idx, params, bn_a, bn_b, first, cross, update_stats=True) -> (gA, gB)``
computes exactly what ``eswn_ops.nn.eswn`` does for one layer (``first`` / ``later`` with
``run_layer``): both streams, shared phi1/phi2, one BatchNorm per stream, PReLU.

Launches per layer (kernels in ``_weave_kernels.py``; each launch covers both streams):

forward
  1. node_fwd_kernel   (first layer / cross="mean"; none for "transpose"): per node the
     node-level half of z (first layer: the point features; mean: the segment mean of the
     previous g) and its projections P1 = W1_oth f, P2 = W2_oth f, used by the other stream.
  2. seg_fwd_kernel    per own node: h = max over the segment of W1 z + b1 (first in segment
     order on ties), arg, then v = W2 [z, h] + b2 (the rows are walked twice, the second time
     cache-hot) written to the output buffer, and per-program BN partials (count, mean, M2).
  3. bn_stats_kernel   one program: fixed-order reduction of the partials -> mean, invstd;
     running mean / var / num_batches_tracked updated in place (eval: the running stats).
  4. bn_apply_kernel   g = PReLU(BN(v)) in place.
backward
  1. seg_b1_kernel     recompute v; per node sum(do), sum(vhat); per-program sum(do),
     sum(do vhat), PReLU-weight partials.
  2. bn_bwd_kernel     one program: dbn weight/bias, dprelu, BN-backward coefficients.
  3. seg_b2_kernel     recompute v, dv; dh from the node sums; dz (edge part written as the
     input gradient, other-node part per edge), own-node gradients, weight partials.
  4. sum_rows_kernel   fixed-order reduction of the weight partials (W1, b1, W2, b2).
  5. fin_node_kernel   (first / mean) node sums of the other stream's per-edge grads
     (mean: spread back over each segment; first: d fa_pt, d fb_pt, d dist) or
     fin_transpose_kernel (transpose: elementwise adds).

Saved for backward: the layer's inputs (state, idx, params: nothing new per edge), node-level
h (NA+NB, Cmid), arg positions (int32), the node features of the mean (NA+NB, C; first
layer: the inputs themselves) and the BN mean/invstd. No float atomics anywhere: every
cross-program reduction goes through per-program partials summed in a fixed order.

Each kernel launches through ``_launch.direct_launcher`` (``launch(K.<name>)[grid](...)``): in
eager mode the compiled kernel cached per argument layout (the JIT launch's binding of ~40
arguments costs more host time per launch than the cached one), under torch.compile the kernel
itself. CUDA-graph replays (eswn_ops/nn/graphs.py) launch nothing from Python.
"""
from __future__ import annotations

import json
import os
from typing import Sequence, Tuple

import torch
from torch import Tensor

from eswn_ops.triton import _utils  # (importing it also installs the interpreter compat patch)
from eswn_ops.triton import _weave_kernels as K
from eswn_ops.triton._launch import direct_launcher as launch

__all__ = ["weave_layer", "supported", "CONFIG", "config_from_json"]

MODE_FIRST, MODE_MEAN, MODE_TRANSPOSE = 0, 1, 2

# Targets for the number of programs per stream (each program owns NPP consecutive nodes).
# b2 has the largest per-program partial (the weight gradients), so it uses fewer programs.
# *_warps: warps per program of each kernel, whose tiles are only BR x 16 to 32 wide. Each
# program walks its nodes one step after another (G nodes a step, *_nodes below), so a kernel
# is bound by the latency of a step times the steps per resident program, and the registers
# per program (ptxas, sm_90: benchmarks/NOTES.md) decide how many programs an SM holds;
# benchmarks/tune_fused.py sweeps every key. ESWN_FUSED_CONFIG (a JSON object, or the path of
# a file holding one) overrides keys at import, e.g. the best configuration that tune_fused.py
# wrote.
# *_nodes: nodes per step of a segment kernel (G in _weave_kernels), each step loading the
# next BR rows of G segments as one tile so that G node walks are in flight per program.
# The values are tune_fused.py's choice on the training step of benchmarks/train_step.py
# (H200, 2026-12-21, commit 3ac03cd; benchmarks/RESULTS.md): one warp per program, 4 nodes a
# step in fwd / b1 and 2 in b2, which took the five kernels' GPU time per step from 9.41 ms
# (the earlier 4 warps, 1 node a step, b2 over 512 programs) to 5.54 ms.
# b2_stack (0 or 1): seg_b2 takes phi1's and phi2's products of a row tile as one stacked
# product each (STACK in _weave_kernels._seg_b2_body; where phi1 and phi2 have one block
# width). Same results; fewer spills by ptxas (benchmarks/NOTES.md); off until timed on a card.
CONFIG = {"fwd_programs": 1024, "b1_programs": 1024, "b2_programs": 2048,
          "node_programs": 4096, "block_r": 16, "fwd_warps": 1, "b1_warps": 1,
          "b2_warps": 1, "node_warps": 1, "fwd_nodes": 4, "b1_nodes": 4, "b2_nodes": 2,
          "b2_stack": 0}


def _sum_rows(part: Tensor, P: int, N: int, dtype) -> Tensor:
    """Column sums of the (P, N) per-program partials in a fixed order, in two launches:
    chunks of _SUM_CHUNK rows, then the chunks. One launch over the whole height had only
    cdiv(N, 64) programs (21 for the weights of a C = 16 layer) walking P = 4096 rows one
    tile after another: 131 us per layer on the H100 (2026-12-21), against ~7 us to read
    the 21 MB once."""
    BLK, BP = 64, 64
    cols = _utils.cdiv(N, BLK)
    out = torch.empty((N,), dtype=dtype, device=part.device)
    if P <= _SUM_CHUNK:
        launch(K.sum_rows_kernel)[(cols, 1)](part, out, P, N, _SUM_CHUNK, BLOCK_P=BP, BLOCK_N=BLK)
        return out
    S = _utils.cdiv(P, _SUM_CHUNK)
    tmp = torch.empty((S, N), dtype=part.dtype, device=part.device)
    launch(K.sum_rows_kernel)[(cols, S)](part, tmp, P, N, _SUM_CHUNK, BLOCK_P=BP, BLOCK_N=BLK)
    R2 = _utils.cdiv(S, BP) * BP
    launch(K.sum_rows_kernel)[(cols, 1)](tmp, out, S, N, R2, BLOCK_P=BP, BLOCK_N=BLK)
    return out


# Rows per chunk of the first sum_rows launch (two of its 64-row tiles): 4096 partials -> 32
# chunks, 672 programs for a C = 16 layer.
_SUM_CHUNK = 128


def _bn_tile(BC: int) -> int:
    """Rows per step of the one-program BatchNorm reductions (bn_stats, bn_bwd) at 8 warps:
    ~32 values per thread and tensor. At 128 rows their 2 x 1024 partials took 8 dependent
    steps per pass and stream: 31 us (bn_stats) and 48 us (bn_bwd) per layer on the H100."""
    return max(16, min(1024, 8192 // BC))


def config_from_json(text: str) -> dict:
    """The CONFIG keys of a JSON object (text, or the path of a file holding it), checked:
    known keys only, positive ints (b2_stack: 0 or 1), powers of two for block_r, the warp
    counts and the nodes per step."""
    src = text
    if not text.lstrip().startswith("{"):
        if not os.path.isfile(text):
            raise ValueError(f"ESWN_FUSED_CONFIG: {text!r} is neither a JSON object nor a file")
        with open(text) as fh:
            src = fh.read()
    try:
        cfg = json.loads(src)
    except json.JSONDecodeError as exc:
        raise ValueError(f"ESWN_FUSED_CONFIG: not valid JSON ({exc})") from None
    if not isinstance(cfg, dict):
        raise ValueError("ESWN_FUSED_CONFIG: expected a JSON object of CONFIG keys")
    for key, val in cfg.items():
        if key not in CONFIG:
            raise ValueError(f"ESWN_FUSED_CONFIG: unknown key {key!r} (known: {sorted(CONFIG)})")
        if key == "b2_stack":
            if isinstance(val, bool) or val not in (0, 1):
                raise ValueError(f"ESWN_FUSED_CONFIG: b2_stack must be 0 or 1, got {val!r}")
            continue
        if isinstance(val, bool) or not isinstance(val, int) or val < 1:
            raise ValueError(f"ESWN_FUSED_CONFIG: {key} must be a positive int, got {val!r}")
        pow2 = key == "block_r" or key.endswith("_warps") or key.endswith("_nodes")
        if pow2 and val & (val - 1):
            raise ValueError(f"ESWN_FUSED_CONFIG: {key} must be a power of two, got {val}")
        if key.endswith("_warps") and val > 16:
            raise ValueError(f"ESWN_FUSED_CONFIG: {key} must be at most 16, got {val}")
        if key.endswith("_nodes") and val > 64:
            raise ValueError(f"ESWN_FUSED_CONFIG: {key} must be at most 64, got {val}")
    return cfg


def _config_from_env() -> None:
    text = os.environ.get("ESWN_FUSED_CONFIG", "").strip()
    if text:
        CONFIG.update(config_from_json(text))


_config_from_env()


def supported(cross: str, device, dtype) -> bool:
    """True when weave_layer runs fused (else it falls back to the unfused composition)."""
    device = torch.device(device)
    if cross not in ("mean", "transpose"):
        return False
    if dtype not in (torch.float32, torch.float64):
        return False
    if device.type == "cuda":
        return True
    return device.type == "cpu" and _utils.interpreting()


def _pow2(c: int) -> int:
    return max(16, _utils.pow2(max(int(c), 1)))


def _npp(n: int, target: int, group: int = 1) -> int:
    """Nodes per program for about ``target`` programs over n nodes, a multiple of the
    kernel's nodes per step ``group`` (a program's steps never reach its neighbour's nodes)."""
    npp = max(1, -(-n // max(1, target)))
    return -(-npp // group) * group


def _bn_flags(bn_a, bn_b, update_stats: bool):
    flags = []
    for bn in (bn_a, bn_b):
        train = bool(bn.training or not bn.track_running_stats)
        upd = bool(train and update_stats and bn.track_running_stats)
        flags.append((train, upd))
    return flags


def _fallback(state, idx, params, bn_a, bn_b, first, cross, update_stats):
    """The unfused composition of eswn_ops.nn.eswn (first / later / run_layer)."""
    from eswn_ops.nn.functional import EswnOps, Stream, cross as cross_fn, weave_stream

    src, dst, row_ptr, col_ptr, col_perm = idx
    w1, b1, w2, b2, bnaw, bnab, bnbw, bnbb, pw = params
    sa = Stream(row_ptr, None, src, row_ptr.numel() - 1)
    sb = Stream(col_ptr, col_perm, dst, col_ptr.numel() - 1)
    if first:
        fa, fb, dist = state
        a, b, d = fa.index_select(0, src), fb.index_select(0, dst), dist[:, None]
        zA, zB = torch.cat([a, d, b], 1), torch.cat([b, d, a], 1)
    else:
        zA, zB = cross_fn(state[0], state[1], sa, sb, cross, EswnOps)
    gA = weave_stream(zA, sa, w1, b1, w2, b2, bn_a, bnaw, bnab, pw, EswnOps, update_stats)
    gB = weave_stream(zB, sb, w1, b1, w2, b2, bn_b, bnbw, bnbb, pw, EswnOps, update_stats)
    return gA, gB


class _Cfg:
    pass


def _dummy(like: Tensor) -> Tensor:
    return torch.zeros(1, dtype=like.dtype, device=like.device)


class _WeaveFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, cfg, bn_a, bn_b, *tensors):
        ns = cfg.n_state
        state = tensors[:ns]
        src, dst, row_ptr, col_ptr, col_perm = tensors[ns:ns + 5]
        w1, b1, w2, b2, bnaw, bnab, bnbw, bnbb, pw = tensors[ns + 5:]
        mode = cfg.mode
        dev = w1.device
        dt = w1.dtype
        f64 = dt == torch.float64
        acc = torch.float64 if f64 else torch.float32
        E = src.numel()
        NA, NB = row_ptr.numel() - 1, col_ptr.numel() - 1
        CMID, CIN = w1.shape
        COUT = w2.shape[0]
        if mode == MODE_FIRST:
            fa, fb, dist = state
            FA, FB = fa.contiguous(), fb.contiguous()
            x1a = x1b = dist.contiguous()
            CN = CO = FA.shape[1]
            CE = 1
        else:
            x1a, x1b = state[0].contiguous(), state[1].contiguous()
            CN, CE, CO = 0, x1a.shape[1], x1a.shape[1]
            FA = FB = None
        OFF_E, OFF_O = CN, CN + CE
        BR = CONFIG["block_r"]
        BE, BO, BM, BC = _pow2(CE), _pow2(CO), _pow2(CMID), _pow2(COUT)
        src, dst = src.contiguous(), dst.contiguous()
        row_ptr, col_ptr = row_ptr.contiguous(), col_ptr.contiguous()
        col_perm = col_perm.contiguous()
        dmy = _dummy(w1)
        # 1. node kernel
        P1A = torch.empty((NA, CMID), dtype=acc, device=dev)
        P2A = torch.empty((NA, COUT), dtype=acc, device=dev)
        P1B = torch.empty((NB, CMID), dtype=acc, device=dev)
        P2B = torch.empty((NB, COUT), dtype=acc, device=dev)
        if mode != MODE_TRANSPOSE:
            if mode == MODE_MEAN:
                FA = torch.empty((NA, CO), dtype=dt, device=dev)
                FB = torch.empty((NB, CO), dtype=dt, device=dev)
            npp = _npp(max(NA, NB), CONFIG["node_programs"])
            QA, QB = -(-NA // npp), -(-NB // npp)
            launch(K.node_fwd_kernel)[(QA + QB,)](
                x1a, x1b, row_ptr, col_ptr, col_perm, FA, FB, P1A, P2A, P1B, P2B, w1, w2,
                E, NA, NB, QA, npp, CO, CIN, CMID, COUT, OFF_O,
                MODE=mode, IS_F64=f64, BR=BR, BO=BO, BM=BM, BC=BC,
                num_warps=CONFIG["node_warps"])
        else:
            FA = FB = dmy
        # 2. segment kernel
        (train, upd_a), (_, upd_b) = cfg.flags
        upd = upd_a
        gA = torch.empty((E, COUT), dtype=dt, device=dev)
        gB = torch.empty((E, COUT), dtype=dt, device=dev)
        HA = torch.empty((NA, CMID), dtype=dt, device=dev)
        HB = torch.empty((NB, CMID), dtype=dt, device=dev)
        ARGA = torch.empty((NA, CMID), dtype=torch.int32, device=dev)
        ARGB = torch.empty((NB, CMID), dtype=torch.int32, device=dev)
        G = CONFIG["fwd_nodes"]
        npp = _npp(max(NA, NB), CONFIG["fwd_programs"], G)
        PA, PB = -(-NA // npp), -(-NB // npp)
        part = torch.empty((PA + PB, 3, BC), dtype=acc, device=dev)
        launch(K.seg_fwd_kernel)[(PA + PB,)](
            x1a, x1b, dst, src, row_ptr, col_ptr, col_perm, FA, FB, P1A, P2A, P1B, P2B,
            HA, ARGA, HB, ARGB, gA, gB, part, w1, b1, w2, b2,
            E, NA, NB, PA, npp, CE, CO, CIN, CMID, COUT, OFF_E, OFF_O,
            MODE=mode, STATS=train, IS_F64=f64, G=G, BR=BR, BE=BE, BO=BO, BM=BM, BC=BC,
            num_warps=CONFIG["fwd_warps"])
        # 3. statistics (+ running-stat update)
        stat = torch.empty((2, 2, BC), dtype=acc, device=dev)

        def bufs(bn):
            if bn.track_running_stats and bn.running_mean is not None:
                return bn.running_mean, bn.running_var, bn.num_batches_tracked
            z = torch.zeros(1, dtype=acc, device=dev)
            return z, z, torch.zeros(1, dtype=torch.int64, device=dev)

        rma, rva, nba = bufs(bn_a)
        rmb, rvb, nbb = bufs(bn_b)
        launch(K.bn_stats_kernel)[(1,)](
            part, PA, PB, stat, rma, rva, nba, rmb, rvb, nbb, COUT,
            eps_a=float(bn_a.eps), eps_b=float(bn_b.eps),
            mom_a=0.0 if bn_a.momentum is None else float(bn_a.momentum),
            mom_b=0.0 if bn_b.momentum is None else float(bn_b.momentum),
            TRAIN=train, UPDATE=upd, MOMN_A=bn_a.momentum is None,
            MOMN_B=bn_b.momentum is None, IS_F64=f64, BP=_bn_tile(BC), BC=BC, num_warps=8)
        # 4. normalisation + PReLU, in place
        BLOCK_E = 64
        launch(K.bn_apply_kernel)[(_utils.cdiv(E, BLOCK_E), 2)](
            gA, gB, stat, bnaw, bnab, bnbw, bnbb, pw, E, COUT,
            IS_F64=f64, BLOCK_E=BLOCK_E, BC=BC)

        ctx.cfg = cfg
        ctx.dims = (E, NA, NB, CN, CE, CO, CIN, CMID, COUT, OFF_E, OFF_O, BE, BO, BM, BC)
        node_feats = (FA, FB) if mode == MODE_MEAN else ()
        ctx.save_for_backward(*state, src, dst, row_ptr, col_ptr, col_perm,
                              w1, b1, w2, b2, bnaw, bnab, bnbw, bnbb, pw,
                              HA, HB, ARGA, ARGB, stat, *node_feats)
        return gA, gB

    @staticmethod
    def backward(ctx, dgA, dgB):
        cfg = ctx.cfg
        mode = cfg.mode
        ns = cfg.n_state
        saved = ctx.saved_tensors
        state = saved[:ns]
        src, dst, row_ptr, col_ptr, col_perm = saved[ns:ns + 5]
        w1, b1, w2, b2, bnaw, bnab, bnbw, bnbb, pw = saved[ns + 5:ns + 14]
        HA, HB, ARGA, ARGB, stat = saved[ns + 14:ns + 19]
        (E, NA, NB, CN, CE, CO, CIN, CMID, COUT, OFF_E, OFF_O, BE, BO, BM, BC) = ctx.dims
        dev, dt = w1.device, w1.dtype
        f64 = dt == torch.float64
        acc = torch.float64 if f64 else torch.float32
        BR = CONFIG["block_r"]
        train = cfg.flags[0][0]
        if mode == MODE_FIRST:
            fa, fb, dist = state
            FA, FB = fa.contiguous(), fb.contiguous()
            x1a = x1b = dist.contiguous()
            UA, UB = FB, FA
        elif mode == MODE_MEAN:
            x1a, x1b = state[0].contiguous(), state[1].contiguous()
            FA, FB = saved[ns + 19:ns + 21]
            UA, UB = FB, FA
        else:
            x1a, x1b = state[0].contiguous(), state[1].contiguous()
            FA = FB = _dummy(w1)
            UA, UB = x1b, x1a
        dgA = torch.zeros((E, COUT), dtype=dt, device=dev) if dgA is None else dgA.contiguous()
        dgB = torch.zeros((E, COUT), dtype=dt, device=dev) if dgB is None else dgB.contiguous()
        # 1. BN / PReLU backward statistics
        G = CONFIG["b1_nodes"]
        npp = _npp(max(NA, NB), CONFIG["b1_programs"], G)
        PA, PB = -(-NA // npp), -(-NB // npp)
        NDA = torch.empty((NA, 2, BC), dtype=acc, device=dev)
        NDB = torch.empty((NB, 2, BC), dtype=acc, device=dev)
        part1 = torch.empty((PA + PB, 3, BC), dtype=acc, device=dev)
        launch(K.seg_b1_kernel)[(PA + PB,)](
            x1a, x1b, dst, src, row_ptr, col_ptr, col_perm, FA, FB, UA, UB, HA, HB,
            dgA, dgB, stat, bnaw, bnab, bnbw, bnbb, pw, NDA, NDB, part1, w2, b2,
            E, NA, NB, PA, npp, CE, CO, CIN, CMID, COUT, OFF_E, OFF_O,
            MODE=mode, IS_F64=f64, G=G, BR=BR, BE=BE, BO=BO, BM=BM, BC=BC,
            num_warps=CONFIG["b1_warps"])
        # 2. coefficients, dbn, dprelu
        coef = torch.empty((2, 3, BC), dtype=acc, device=dev)
        gbn = torch.empty((2, 2, COUT), dtype=dt, device=dev)
        gpw = torch.empty((1,), dtype=dt, device=dev)
        launch(K.bn_bwd_kernel)[(1,)](
            part1, PA, PB, stat, bnaw, bnbw, coef, gbn, gpw, row_ptr, col_ptr, NA, NB, E, COUT,
            TRAIN=train, IS_F64=f64, BP=_bn_tile(BC), BC=BC, num_warps=8)
        # 3. main gradient pass
        G = CONFIG["b2_nodes"]
        npp2 = _npp(max(NA, NB), CONFIG["b2_programs"], G)
        PA2, PB2 = -(-NA // npp2), -(-NB // npp2)
        NW = CMID * CIN + CMID + COUT * (CIN + CMID) + COUT
        part2 = torch.empty((PA2 + PB2, NW), dtype=acc, device=dev)
        if mode == MODE_FIRST:
            dxa = torch.empty((E,), dtype=dt, device=dev)
            dxb = torch.empty((E,), dtype=dt, device=dev)
            dfoa = torch.empty((NA, CO), dtype=acc, device=dev)
            dfob = torch.empty((NB, CO), dtype=acc, device=dev)
        else:
            dxa = torch.empty((E, CE), dtype=dt, device=dev)
            dxb = torch.empty((E, CE), dtype=dt, device=dev)
            dfoa = dfob = torch.zeros(1, dtype=acc, device=dev)
        dua = torch.empty((E, CO), dtype=acc, device=dev)
        dub = torch.empty((E, CO), dtype=acc, device=dev)
        launch(K.seg_b2_kernel)[(PA2 + PB2,)](
            x1a, x1b, dst, src, row_ptr, col_ptr, col_perm, FA, FB, UA, UB, HA, ARGA, HB, ARGB,
            dgA, dgB, stat, coef, bnaw, bnab, bnbw, bnbb, pw, NDA, NDB, dxa, dxb, dua, dub,
            dfoa, dfob, part2, w1, w2, b2, E, NA, NB, PA2, npp2, CE, CO, CIN, CMID, COUT,
            OFF_E, OFF_O, MODE=mode, IS_F64=f64, G=G, BR=BR, BE=BE, BO=BO, BM=BM, BC=BC,
            STACK=bool(CONFIG["b2_stack"]) and BM == BC, num_warps=CONFIG["b2_warps"])
        # 4. weight gradients
        gw = _sum_rows(part2, PA2 + PB2, NW, dt)
        o = 0
        gw1 = gw[o:o + CMID * CIN].view(CMID, CIN)
        o += CMID * CIN
        gb1 = gw[o:o + CMID]
        o += CMID
        gw2 = gw[o:o + COUT * (CIN + CMID)].view(COUT, CIN + CMID)
        o += COUT * (CIN + CMID)
        gb2 = gw[o:o + COUT]
        # 5. input gradients
        if mode == MODE_TRANSPOSE:
            BLK = 1024
            n = E * CE
            launch(K.fin_transpose_kernel)[(_utils.cdiv(n, BLK),)](dxa, dxb, dua, dub, n, BLOCK=BLK)
            dstate = (dxa, dxb)
        else:
            npp = _npp(max(NA, NB), CONFIG["node_programs"])
            QA, QB = -(-NA // npp), -(-NB // npp)
            if mode == MODE_FIRST:
                dfa = torch.empty((NA, CO), dtype=dt, device=dev)
                dfb = torch.empty((NB, CO), dtype=dt, device=dev)
                ddist = torch.empty((E,), dtype=dt, device=dev)
            else:
                dfa = dfb = ddist = _dummy(w1)
            launch(K.fin_node_kernel)[(QA + QB,)](
                row_ptr, col_ptr, col_perm, dua, dub, dxa, dxb, ddist, dfoa, dfob, dfa, dfb,
                E, NA, NB, QA, npp, CO, MODE=mode, IS_F64=f64, BR=BR, BO=BO,
                num_warps=CONFIG["node_warps"])
            if mode == MODE_FIRST:
                dstate = (dfa.to(state[0].dtype), dfb.to(state[1].dtype),
                          ddist.to(state[2].dtype))
            else:
                dstate = (dxa, dxb)
        grads = list(dstate) + [None] * 5 + [gw1, gb1, gw2, gb2, gbn[0, 0], gbn[0, 1],
                                             gbn[1, 0], gbn[1, 1], gpw.view_as(pw)]
        needs = ctx.needs_input_grad[3:]
        grads = [g if need else None for g, need in zip(grads, needs)]
        return (None, None, None, *grads)


def _empty_result(state, params, first):
    w2 = params[2]
    cout = w2.shape[0]
    z = w2.new_zeros((0, cout))
    if torch.is_grad_enabled():
        # keep the outputs connected to the inputs (all gradients are zero)
        dep = sum(p.sum() * 0 for p in list(params) + list(state) if p.requires_grad)
        if isinstance(dep, Tensor):
            z = z + dep
    return z, z.clone()


@torch.compiler.disable
def _run_fused(cfg, bn_a, bn_b, *tensors):
    """The fused layer runs eagerly under torch.compile (a graph break per layer). Traced,
    its raw Triton launches would become user-kernel nodes in the graph: inductor's
    decomposition of those nodes fails in the backward graph with dynamic shapes (measured on
    the H100, torch 2.11), and the interpreter used on CPU cannot be traced at all. Each call
    is already one fused unit, so compiling around it loses nothing."""
    return _WeaveFn.apply(cfg, bn_a, bn_b, *tensors)


def weave_layer(state: Sequence[Tensor], idx: Sequence[Tensor], params: Sequence[Tensor],
                bn_a: torch.nn.BatchNorm1d, bn_b: torch.nn.BatchNorm1d, first: bool,
                cross: str, update_stats: bool = True) -> Tuple[Tensor, Tensor]:
    """One fused feature-weaving layer (both streams). See the module docstring.

    state: (fa_pt, fb_pt, dist) when ``first`` else (gA_prev, gB_prev);
    idx: (src, dst, row_ptr, col_ptr, col_perm) of an EdgeSet;
    params: (W1, b1, W2, b2, bnA_w, bnA_b, bnB_w, bnB_b, prelu_w).
    Falls back to the unfused composition where :func:`supported` says no.
    """
    state = tuple(state)
    idx = tuple(idx)
    params = tuple(params)
    if cross not in ("mean", "mean_src", "transpose"):
        raise ValueError(f"cross must be 'mean', 'mean_src' or 'transpose', got {cross!r}")
    w1 = params[0]
    src = idx[0]
    E = src.numel()
    flags = _bn_flags(bn_a, bn_b, update_stats)
    fused = (supported("mean" if first else cross, w1.device, w1.dtype)
             and all(t.dtype == w1.dtype for t in params + state)
             and flags[0] == flags[1] and E < 2 ** 31
             and bn_a.affine and bn_b.affine and params[4] is not None)
    if not fused:
        return _fallback(state, idx, params, bn_a, bn_b, first, cross, update_stats)
    if E == 0:
        return _empty_result(state, params, first)
    if flags[0][0] and E == 1:
        raise ValueError("Expected more than 1 value per channel when training, got E = 1 "
                         "edge")
    cfg = _Cfg()
    cfg.mode = MODE_FIRST if first else (MODE_MEAN if cross == "mean" else MODE_TRANSPOSE)
    cfg.n_state = len(state)
    cfg.flags = flags
    return _run_fused(cfg, bn_a, bn_b, *state, *idx, *params)
