"""CUDA-graph replay of ESWN's fused weaving stack, forward and backward
(``ESWN(..., cuda_graphs=True)``).

Why. On an H100 the ESWN training step (B = 8, N = M = 1024, L = 10, C = 16, E = 262,141)
takes 23.8 ms of which only 11.8 ms is GPU time (benchmarks/RESULTS.md): the L fused weaving
layers issue ~90 launches per step (4 forward + 5 backward per layer), and their Python,
allocator and launch overhead (~0.7 ms per layer, benchmarks/NOTES.md) leaves the GPU idle.
Here the whole stack of L layers runs as one CUDA-graph replay in forward and one in backward.

Design
------
* What is captured: :func:`weave_stack`, the L calls of ``eswn_ops.triton.weave.weave_layer``
  that ``ESWN.score_edges`` makes on the fused path (the same function, nothing re-implemented).
  The edge selection stays outside (its output size needs a host synchronisation), and so does
  the output layer (its BatchNorm(1) is torch's, over the tensor length, which padding would
  change).
* Static shapes per bucket. The edge count E is padded to ``Eb = bucket_edges(E)``: E rounded
  up to a multiple of 2^(floor(log2 E) - 3) (at least 16), i.e. 8 buckets per octave and less
  than 12.5 % padding for E >= 128 (262,141 -> 262,144; 262,145 -> 294,912). A bucket's graphs
  are keyed by (device, the dtypes of fa_pt / fb_pt / dist, NA, NB, point-feature width, Eb,
  cross mode, whether a backward is recorded and which inputs require grad, every BatchNorm's
  training / track_running_stats / momentum / eps, the fused layer's CONFIG, inference mode).
  The key does not hold E: every E of a bucket replays the same graphs.
* Padding layout (:class:`StaticInputs`). Rows E..Eb-1 lie in no segment: row_ptr and col_ptr
  are the real ones (their last entries stay E), src = dst = 0 and dist = 0 on the padded rows,
  col_perm is the real permutation followed by the identity E..Eb-1. The layout is restored
  exactly on every load (a smaller E than the previous load resets the stale tail).
* Why padding is invisible (checked kernel by kernel in eswn_ops/triton/_weave_kernels.py):
  every segment kernel (node_fwd, seg_fwd, seg_b1, seg_b2, fin_node) walks ``ptr``, so it reads
  and writes rows in segments only; the forward BatchNorm statistics are counts and sums of
  those rows (per-program partials). The backward statistics (bn_bwd_kernel) used to divide
  by the tensor length E, the one place where padded rows would have counted: the kernel now
  divides by ptr[S] - ptr[0], the rows inside the stream's segments (equal to E for every
  EdgeSet, so unpadded results are bit-identical). The elementwise kernels (bn_apply,
  fin_transpose) also touch the padded rows, but only rows of the same tensor, which no
  segment kernel reads: padded output rows and padded gradient rows hold garbage that never
  reaches a real row. Replays therefore compute the eager fused layer's values on the first E
  rows, in the same order (tests/test_graphs.py checks bit equality under the Triton
  interpreter, with NaN in the padded rows; on CUDA only Triton's integer specialisations of
  E differ).
* Capture (:class:`_GraphSet`): static buffers are allocated, the real inputs copied in, then
  WARMUP_ITERS forward + backward runs on a side stream (Triton compiles there), as PyTorch
  documents for CUDA graphs; the BatchNorm running statistics (and num_batches_tracked) are
  saved before the warm-up and restored after it, so the warm-up leaves no trace. Then the
  forward (``weave_stack`` with autograd recording) is captured into one torch.cuda.CUDAGraph
  and ``torch.autograd.grad`` of its outputs w.r.t. (fa_pt, fb_pt, dist, every layer parameter
  that requires grad), with static grad-output buffers, into a second graph sharing the first
  one's private memory pool (what torch.cuda.make_graphed_callables does; it is not used
  because its warm-up would update the running statistics three times, its outputs and
  parameter gradients alias the static buffers, and it cannot slice or pad). The gradients
  are concatenated into one flat buffer inside the backward graph. Capture uses
  ``capture_error_mode="thread_local"`` so that other threads (a DataLoader's pin-memory
  thread) are not refused CUDA calls during the capture.
  - Parameters: the warm-up and the captures see fresh leaf aliases of the parameters
    (``p.detach().requires_grad_(...)``, made just before the warm-up: same storage and
    version counter), passed to ``weave_stack(params=...)``, and the backward takes its
    gradients w.r.t. those. The nn.Parameters' own AccumulateGrad nodes, kept alive by other
    autograd graphs (the previous step's loss, DDP, a pending graphed forward), record the
    stream they were created on and would have to be joined into the capture (torch >= 2.13
    raises for a stale default stream, torch.autograd.graph.set_override_stale_capture_stream),
    and parameter hooks (register_hook, DDP's) would run in the warm-up and be baked into the
    graph. The graphs read the parameters' live memory (optimizer updates are seen); the
    parameters receive their gradients only from the autograd node of the replay, so their
    hooks run once per real backward, as in eager mode.
  - Streams and devices: capture and replay run under ``torch.cuda.device(set's device)``;
    warm-up and capture run on one capture stream per device (given to torch.cuda.graph
    explicitly) inside an outer ``torch.cuda.stream`` context, so the caller's stream is
    current again afterwards even when capture_end raises.
  - The backward is captured with ``retain_graph=True`` (released right after the capture):
    with retain_graph=False the captured backward would free the saved activations into the
    pool during the capture, its later allocations would reuse that memory, and a second
    backward of one forward would replay on overwritten activations.
  - Warm-up, captures and emulated replays run under identity saved-tensor hooks: user hooks
    (torch.autograd.graph.save_on_cpu, checkpointing) do not run inside them (a device-to-host
    copy cannot be captured; the set's autograd graph never leaves it).
* Replay (:class:`_Replay`, an autograd.Function): forward copies the real inputs into the
  static buffers (8 copies), replays, and returns clones of the first E output rows (the
  outputs own their memory: a later replay cannot change them). Backward copies the incoming
  gradients into the first E rows of the static grad buffers, replays, clones the flat gradient
  buffer once and returns views of it (d fa_pt, d fb_pt, d dist[:E], one per parameter), so
  autograd's AccumulateGrad may keep them as .grad without aliasing graph memory: gradient
  accumulation over several backward calls stays correct. Parameters are read in place by
  the graphs (optimizer updates are seen), the running statistics are updated in place by the
  captured bn_stats kernel: exactly once per training forward, as in eager mode. Each
  parameter's ``_version`` and ``data_ptr`` are recorded at the forward; a backward that finds
  one changed (an in-place update or new storage between forward and backward, which eager
  autograd refuses for its saved tensors) raises a RuntimeError instead of using the new
  values.
* No-grad calls (eval, or training under torch.no_grad()) use a forward-only graph set (its
  own bucket key); in training mode it updates the running statistics as eager mode does.
* Pending backward. A set's saved activations live in its graph pool, so a second forward of
  the same set before the first one's backward would overwrite them. Each grad replay arms a
  token held by the autograd node; the set counts as pending while the token lives (the graph
  was not freed) and its backward has not run. A forward that finds every set of its bucket
  pending captures another set (up to MAX_SETS per bucket), beyond that it runs eagerly (warned
  once). Several backward passes of one forward (``backward(retain_graph=True)`` or
  ``autograd.grad(..., retain_graph=True)``, then another backward) replay the backward graph
  again on the same activations and are exact, as long as no later forward replayed the same
  set in between: the set counts as free once the first backward has run, and a backward
  whose set was replayed again since its forward raises a RuntimeError instead of returning
  wrong gradients.
* Cache: one list of sets per bucket, an LRU of CACHE_SIZE buckets per module
  (``ESWN.graph_cache``, not part of the state dict; a deepcopy or pickle of the module gets an
  empty cache). Moving or converting the module (new parameter or buffer storage) clears it.

Falls back to the eager fused layers (same results) when: not CUDA; the fused layer does not
apply (``ESWN._fused_layer`` is None: fused=False, impl="torch", cross="mean_src", synchronised
BatchNorm under DDP, an explicit backend choice, fp16); under torch.compile tracing
(torch.compiler.is_compiling()); inside someone else's stream capture; an nn.DataParallel
replica (``model._is_replica``: rebuilt on every call); under autocast (warned once); E < 2
(eager raises the BatchNorm error for E = 1 in training) or Eb >= 2^31; mixed dtypes, non-affine
BatchNorm or streams in different modes (warned once per reason); every set of the bucket
pending (warned once); or a failed capture (warned once, the bucket is not tried again). The
warnings point at the caller's code outside eswn_ops and torch.

Memory cost. A grad set holds the stack's forward + backward working set at Eb, about the
eager fused layers' peak: the saved layer outputs L x 2 x Eb x C x 4 bytes, the backward's
per-layer temporaries (~6 Eb C x 4 bytes) and the node-level tensors, plus static inputs and
grad buffers (~Eb (40 + 8 C) bytes). B = 8, N = M = 1024, L = 10, C = 16, Eb = 262,144:
~0.34 GB + 0.10 GB + 0.04 GB, about 0.5 GB per set (the whole eager step peaks at 0.43 GB,
RESULTS.md). A forward-only set needs ~0.1 GB there. At most CACHE_SIZE x MAX_SETS sets are
kept (4 x 2 = 8, ~4 GB worst case); a training run whose E stays within one or two buckets
holds one or two sets. Evicted sets free their pools once no pending backward refers to them.

Not thread-safe: one module's cache serves one thread at a time (as CUDA-graph capture does).

Host cost of the graphed stack, measured on the 2-core development CPU (2026-12-14; the
replays stubbed out, L = 10, ~2x slower than a typical GPU host): forward 0.4-0.6 ms (of it
~0.2 ms the ten ``WeaveLayer.tensors()`` calls that eager mode makes too), backward 0.8 ms,
most of it the autograd engine delivering 90 parameter gradients, which eager mode pays as
well. Add on the GPU host ~10 launches (8 input copies, 2 output clones) and one graph launch
per direction.

Prediction (made before any GPU run; from benchmarks/RESULTS.md and NOTES.md, H100, the size above;
the measured figures follow it):
the step is 23.8 ms with 11.8 ms of GPU time. With the stack replayed from graphs its host
cost drops from ~7 ms (10 layers x ~0.7 ms) to ~1 ms, and the GPU no longer waits on
launches inside the stack; the rest of the step (edge selection with its host sync, output
layer, loss, autograd) is ~2-3 ms of host time, mostly overlapped with GPU work. Expected:
~12-13 ms per step (GPU time plus the non-overlapped edge-selection prefix and ~0.1 ms of
copies and clones; padding adds work only to the elementwise kernels), i.e. ~1.9x faster
than now and ~4.2x faster than the torch composition (52.6 ms). The 8x target (6.6 ms) also
needs the segment kernels' GPU time cut (NOTES.md: seg_fwd + b1 + b2 = 0.84 ms per layer
against a ~0.03 ms floor each; the predicted retune to ~6 ms of GPU time would give ~7 ms per
step with graphs).

Measured (H100, 2026-12-21, commit d3c5f33, benchmarks/train_step.py): 14.63 ms per step,
3.41x the torch composition (49.94 ms), 62.8 MiB peak (0.03 of the composition's); 11.9 ms of
it GPU time, 8.9 ms of that in the fused segment kernels at the launch configuration of then.
Later (H100, 2026-12-21, commit d688f25, the gradients reset each step): 13.91 ms, 4.45x; 6.84
ms of GPU time, the rest host work outside the graphs (edge selection with its host reads,
output layer, loss, autograd), which now bounds the step (benchmarks/NOTES.md).
"""
from __future__ import annotations

import contextlib
import os
import sys
import warnings
import weakref
from collections import OrderedDict
from typing import List, Optional, Sequence, Tuple

import torch
from torch import Tensor

__all__ = ["bucket_edges", "StaticInputs", "weave_stack", "GraphCache", "CACHE_SIZE",
           "MAX_SETS", "WARMUP_ITERS"]

CACHE_SIZE = 4          # buckets kept per module (LRU)
MAX_SETS = 2            # graph sets per bucket (pending-backward double forwards)
WARMUP_ITERS = 2        # forward + backward runs on a side stream before the capture
MIN_GRANULE = 16        # smallest bucket step (keeps Eb a multiple of 16)
CAPTURE_ERROR_MODE = "thread_local"


def bucket_edges(E: int) -> int:
    """The padded edge count of E's bucket: E rounded up to a multiple of
    max(16, 2^(floor(log2 E) - 3)) (8 buckets per octave, < 12.5 % padding for E >= 128)."""
    E = int(E)
    if E <= 0:
        return 0
    g = max(MIN_GRANULE, 1 << max(E.bit_length() - 4, 0))
    return -(-E // g) * g


def weave_stack(state: Sequence[Tensor], idx: Sequence[Tensor], layers, cross: str,
                params: Optional[Sequence[Sequence[Tensor]]] = None) -> Tuple[Tensor, Tensor]:
    """The L fused weaving layers of ESWN.score_edges: what the graphs capture.

    state: (fa_pt, fb_pt, dist); idx: (src, dst, row_ptr, col_ptr, col_perm); layers: the
    WeaveLayer modules (their BatchNorms: modes, running statistics); params: per layer the 9
    tensors to use in place of ``layer.tensors()`` (the graph sets pass leaf aliases of the
    parameters, see _GraphSet.capture), default the parameters themselves. Returns (gA, gB),
    both (E, C) for E = len(src)."""
    from eswn_ops.triton.weave import weave_layer

    state = tuple(state)
    layers = list(layers)
    if params is None:
        params = [layer.tensors() for layer in layers]
    elif len(params) != len(layers):
        raise ValueError(f"params: {len(params)} tensor groups for {len(layers)} layers")
    for i, (layer, p) in enumerate(zip(layers, params)):
        state = weave_layer(state, idx, tuple(p), layer.bn_a, layer.bn_b, i == 0, cross)
    return state


class StaticInputs:
    """Fixed-address, padded inputs of one bucket: fa_pt (NA, D), fb_pt (NB, D), dist (Eb,),
    src, dst, col_perm (Eb,), row_ptr (NA + 1), col_ptr (NB + 1).

    ``load(state, idx)`` copies a real (E-edge) input in: rows E..Eb-1 lie in no segment
    (row_ptr / col_ptr end at E), src = dst = 0 and dist = 0 there, col_perm continues with the
    identity E..Eb-1."""

    def __init__(self, NA: int, NB: int, D: int, Eb: int, dtype, device):
        f = dict(dtype=dtype, device=device)
        i = dict(dtype=torch.long, device=device)
        self.Eb = Eb
        self.fa = torch.zeros(NA, D, **f)
        self.fb = torch.zeros(NB, D, **f)
        self.dist = torch.zeros(Eb, **f)
        self.src = torch.zeros(Eb, **i)
        self.dst = torch.zeros(Eb, **i)
        self.row_ptr = torch.zeros(NA + 1, **i)
        self.col_ptr = torch.zeros(NB + 1, **i)
        self._ident = torch.arange(Eb, **i)
        self.col_perm = self._ident.clone()
        self._dirty = 0  # rows [E, _dirty) hold real rows of an earlier, larger load

    @property
    def state(self) -> Tuple[Tensor, Tensor, Tensor]:
        return self.fa, self.fb, self.dist

    @property
    def idx(self) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        return self.src, self.dst, self.row_ptr, self.col_ptr, self.col_perm

    def load(self, state: Sequence[Tensor], idx: Sequence[Tensor]) -> int:
        fa, fb, dist = state
        src, dst, row_ptr, col_ptr, col_perm = idx
        E = src.numel()
        if E > self.Eb:
            raise ValueError(f"{E} edges do not fit the bucket of {self.Eb}")
        with torch.no_grad():
            self.fa.copy_(fa)
            self.fb.copy_(fb)
            self.dist[:E].copy_(dist)
            self.src[:E].copy_(src)
            self.dst[:E].copy_(dst)
            self.row_ptr.copy_(row_ptr)
            self.col_ptr.copy_(col_ptr)
            self.col_perm[:E].copy_(col_perm)
            if E < self._dirty:  # restore the padding layout over the previous load's rows
                tail = slice(E, self._dirty)
                self.dist[tail].zero_()
                self.src[tail].zero_()
                self.dst[tail].zero_()
                self.col_perm[tail].copy_(self._ident[tail])
        self._dirty = E
        return E


class _Token:
    """Lives as long as the autograd node of one grad replay (weakly referenced by its set)."""
    __slots__ = ("__weakref__",)


def _bn_buffers(layers) -> List[Tensor]:
    out = []
    for layer in layers:
        for bn in (layer.bn_a, layer.bn_b):
            for b in (bn.running_mean, bn.running_var, bn.num_batches_tracked):
                if b is not None:
                    out.append(b)
    return out


def _ident(t):
    return t


def _no_user_saved_hooks():
    """Identity saved-tensor hooks: the user's (save_on_cpu, checkpointing, ...) must not run
    in the warm-up, the capture or an emulated replay (a device-to-host copy cannot be
    captured, and the captured autograd graph never leaves the set)."""
    enabled = getattr(torch._C._autograd, "_saved_tensors_hooks_is_enabled", None)
    if enabled is not None and not enabled():
        return contextlib.nullcontext()  # hooks disabled: no user hook can run either
    return torch.autograd.graph.saved_tensors_hooks(_ident, _ident)


_CAPTURE_STREAMS = {}  # device index -> the side stream of warm-ups and captures there


def _capture_stream(device) -> "torch.cuda.Stream":
    i = torch.device(device).index
    i = torch.cuda.current_device() if i is None else i
    s = _CAPTURE_STREAMS.get(i)
    if s is None:
        s = _CAPTURE_STREAMS[i] = torch.cuda.Stream(device=i)
    return s


class _GraphSet:
    """The static buffers and the captured forward (and backward) graphs of one bucket."""

    def __init__(self, layers, cross: str, NA: int, NB: int, D: int, Eb: int, dtype, device,
                 grad: bool, req: Optional[Tuple[bool, ...]], emulate: bool):
        self.layers = list(layers)
        self.cross = cross
        self.grad = grad
        self.emulate = emulate
        self.device = torch.device(device)
        # the tensors the captured bodies read as the layers' parameters: the parameters
        # themselves for a forward-only set, leaf aliases of them for a grad set (capture)
        self.layer_params = [tuple(layer.tensors()) for layer in self.layers]
        self.params = [p for ps in self.layer_params for p in ps]
        self.static = StaticInputs(NA, NB, D, Eb, dtype, device)
        self.gen = 0               # forward replays so far
        self._token = None         # weakref to the token of the last grad replay
        self._done = True          # its backward has run
        self._graphs = ()
        self._fwd = self._bwd = None
        self._graph_outs = None
        self.out: Optional[Tuple[Tensor, Tensor]] = None
        self.flat: Optional[Tensor] = None
        if grad:
            self.req = tuple(req)
            for t, r in zip(self.static.state, self.req):
                t.requires_grad_(r)
            cout = self.layers[-1].phi2.weight.shape[0]
            self.dout = (torch.zeros(Eb, cout, dtype=dtype, device=device),
                         torch.zeros(Eb, cout, dtype=dtype, device=device))
            # flat gradient layout: (input index, shape) and numel per input needing grad
            ins = [(k, t) for k, (t, r) in enumerate(zip(self._inputs(), self.req)) if r]
            self.layout = [(k, tuple(t.shape)) for k, t in ins]
            self.sizes = [t.numel() for _, t in ins]

    def _device_ctx(self):
        if self.device.type == "cuda" and not self.emulate:
            return torch.cuda.device(self.device)
        return contextlib.nullcontext()

    def _make_aliases(self):
        """Fresh leaf aliases of the parameters (same storage, same version counter): the
        warm-up and the captured backward take their gradients w.r.t. these, never w.r.t. the
        nn.Parameters. The parameters' AccumulateGrad nodes (kept alive by other autograd
        graphs, e.g. the previous step's loss, DDP's hooks, a pending graphed forward) record
        the stream they were created on, which the capture would have to join (torch >= 2.13
        raises for the default stream), and their hooks (register_hook, DDP, ...) would run
        in the warm-up and be baked into the graph. The graphs still read the parameters'
        memory (optimizer updates are seen); the parameters get their gradients from
        _Replay.backward only."""
        it = iter(self.req[3:])
        self.layer_params = [tuple(p.detach().requires_grad_(next(it)) for p in ps)
                             for ps in self.layer_params]
        self.params = [p for ps in self.layer_params for p in ps]

    # -------------------------------------------------------------- captured bodies
    def _inputs(self) -> List[Tensor]:
        return list(self.static.state) + self.params

    # Under capture the results below are the graph's output buffers (self.out, self.flat);
    # later runs (emulation) copy into the same buffers, as a replay would overwrite them.
    def _run_forward(self):
        with torch.set_grad_enabled(self.grad), _no_user_saved_hooks():
            outs = weave_stack(self.static.state, self.static.idx, self.layers, self.cross,
                               self.layer_params)
        self._graph_outs = outs if self.grad else None
        outs = (outs[0].detach(), outs[1].detach())
        if self.out is None:
            self.out = outs
        else:
            for o, n in zip(self.out, outs):
                o.copy_(n)

    def _run_backward(self):
        # retain_graph=True: the captured backward must not free the saved activations into
        # the pool (later allocations of the same capture would reuse their memory, and a
        # second backward of one forward would replay on garbage)
        ins = [t for t, r in zip(self._inputs(), self.req) if r]
        with _no_user_saved_hooks():
            grads = torch.autograd.grad(self._graph_outs, ins, grad_outputs=self.dout,
                                        allow_unused=True, retain_graph=True)
            flat = torch.cat([(torch.zeros_like(t) if g is None else g).reshape(-1)
                              for g, t in zip(grads, ins)])
        if self.flat is None:
            self.flat = flat
        else:
            self.flat.copy_(flat)

    # -------------------------------------------------------------- capture
    def capture(self, state, idx):
        """Load the real inputs, warm up (running statistics restored), capture. CUDA: on the
        set's device, warm-up and capture on that device's capture stream (the caller's
        stream is current again afterwards, also when the capture fails)."""
        if self.grad:
            self._make_aliases()
        with self._device_ctx():
            self.static.load(state, idx)
            if self.emulate or self.device.type != "cuda":
                self._capture_bodies(None)
                return
            cap = _capture_stream(self.device)
            torch.cuda.synchronize()
            cap.wait_stream(torch.cuda.current_stream())
            try:
                with torch.cuda.stream(cap):
                    self._capture_bodies(cap)
            finally:
                torch.cuda.current_stream().wait_stream(cap)
                torch.cuda.synchronize()

    def _capture_bodies(self, cap):
        saved = [(b, b.clone()) for b in _bn_buffers(self.layers)]
        try:
            for _ in range(WARMUP_ITERS):  # Triton compiles here, outside the capture
                self._run_forward()
                if self.grad:
                    self._run_backward()
        finally:
            with torch.no_grad():
                for b, v in saved:
                    b.copy_(v)
        self._graph_outs = self.out = self.flat = None  # the capture allocates them
        if cap is None:  # emulation (tests on CPU): "replay" re-runs the recorded bodies
            self._fwd = self._run_forward
            self._bwd = self._run_backward if self.grad else None
            return
        torch.cuda.synchronize()
        pool = torch.cuda.graph_pool_handle()
        fwd = torch.cuda.CUDAGraph()
        with _no_user_saved_hooks():
            with torch.cuda.graph(fwd, pool=pool, stream=cap,
                                  capture_error_mode=CAPTURE_ERROR_MODE):
                self._run_forward()
            graphs = [fwd]
            if self.grad:
                bwd = torch.cuda.CUDAGraph()
                try:
                    with torch.cuda.graph(bwd, pool=pool, stream=cap,
                                          capture_error_mode=CAPTURE_ERROR_MODE):
                        self._run_backward()
                finally:
                    # the autograd graph of the capture is spent (its activations stay in
                    # the pool, where the replays write them)
                    self._graph_outs = None
                graphs.append(bwd)
                self._bwd = bwd.replay
        self._graphs = tuple(graphs)
        self._fwd = fwd.replay

    # -------------------------------------------------------------- replay
    def pending(self) -> bool:
        return (not self._done and self._token is not None and self._token() is not None)

    def replay_forward(self, state, idx) -> int:
        with self._device_ctx():
            E = self.static.load(state, idx)
            self._fwd()
        self.gen += 1
        return E

    def replay_backward(self, da: Tensor, db: Tensor, E: int) -> Tensor:
        """Replay the backward for incoming (E, C) gradients; a clone of the flat gradient."""
        with self._device_ctx(), torch.no_grad():
            self.dout[0][:E].copy_(da)
            self.dout[1][:E].copy_(db)
            self._bwd()
            return self.flat.clone()

    def forward_only(self, state, idx) -> Tuple[Tensor, Tensor]:
        E = self.replay_forward(state, idx)
        oa, ob = self.out
        return oa[:E].clone(), ob[:E].clone()

    def arm(self, token: _Token):
        self._token = weakref.ref(token)
        self._done = False

    def unpack(self, flat: Tensor, E: int) -> List[Optional[Tensor]]:
        """Views of one flat gradient buffer: one per input (None where no grad)."""
        grads: List[Optional[Tensor]] = [None] * len(self.req)
        for (k, shape), v in zip(self.layout, flat.split(self.sizes)):
            grads[k] = v.view(shape) if len(shape) != 1 else v
        if self.req[2]:
            grads[2] = grads[2][:E]
        return grads


class _Replay(torch.autograd.Function):
    """One grad replay of a set: forward and backward graphs behind one autograd node."""

    @staticmethod
    def forward(ctx, gs: _GraphSet, idx, fa, fb, dist, *params):
        E = gs.replay_forward((fa, fb, dist), idx)
        token = _Token()
        gs.arm(token)
        ctx.gs, ctx.gen, ctx.E, ctx.token = gs, gs.gen, E, token
        # what eager autograd's saved-tensor check would catch (the graphs read the
        # parameters' memory at backward time): in-place changes and replaced storage
        ctx.params = params
        ctx.versions = tuple(p._version for p in params)
        ctx.ptrs = tuple(p.data_ptr() for p in params)
        oa, ob = gs.out
        return oa[:E].clone(), ob[:E].clone()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, da, db):
        gs = ctx.gs
        if gs.gen != ctx.gen:
            raise RuntimeError(
                "ESWN cuda_graphs: the graphed weaving stack was replayed again (a later "
                "forward of the same edge bucket) after this forward's first backward; a "
                "second backward through it (retain_graph=True) would read overwritten "
                "activations. Run the backward passes before the next forward, or use "
                "cuda_graphs=False.")
        for k, (p, v, ptr) in enumerate(zip(ctx.params, ctx.versions, ctx.ptrs)):
            if p._version != v or p.data_ptr() != ptr:
                what = ("modified by an in-place operation (version %d, %d at the forward)"
                        % (p._version, v) if p._version != v else
                        "given new storage (e.g. .data = ...)")
                layer, j = divmod(k, 9)
                raise RuntimeError(
                    f"ESWN cuda_graphs: parameter {j} (of WeaveLayer.tensors()) of weaving "
                    f"layer {layer}, {tuple(p.shape)}, needed for gradient computation was "
                    f"{what} between the forward and this backward; the graphed backward "
                    f"would use the new values. Modify parameters (optimizer.step()) only "
                    f"after the backward, or use cuda_graphs=False.")
        E = ctx.E
        flat = gs.replay_backward(da, db, E)
        if gs._token is not None and gs._token() is ctx.token:
            gs._done = True
        return (None, None, *gs.unpack(flat, E))


_SKIP_DIRS = (os.path.dirname(os.path.dirname(os.path.abspath(__file__))) + os.sep,
              os.path.dirname(os.path.abspath(torch.__file__)) + os.sep)


def _user_stacklevel() -> int:
    """warnings.warn's stacklevel for the caller of _user_stacklevel: the first frame outside
    eswn_ops and torch (the user's call of the module)."""
    f = sys._getframe(1)
    level = 1
    while f.f_back is not None and os.path.abspath(f.f_code.co_filename).startswith(_SKIP_DIRS):
        f = f.f_back
        level += 1
    return level


def _autocast_on(device_type: str) -> bool:
    try:
        return torch.is_autocast_enabled(device_type)
    except TypeError:  # pragma: no cover - older torch
        return torch.is_autocast_enabled()


class GraphCache:
    """Per-module cache of graph sets (LRU over buckets). ``run`` returns (gA, gB) from the
    graphs, or None where the caller must run the eager fused layers.

    ``emulate=True`` (tests) runs the same machinery without CUDA graphs: capture records the
    bodies and "replay" re-runs them on the static buffers, so buffer reuse, padding, the
    pending-backward guard and the gradient plumbing can be tested on CPU under the Triton
    interpreter. ``stats`` counts captures, replays and fallbacks by reason."""

    def __init__(self, size: Optional[int] = None, max_sets: Optional[int] = None,
                 emulate: bool = False):
        self.size = CACHE_SIZE if size is None else int(size)
        self.max_sets = MAX_SETS if max_sets is None else int(max_sets)
        self.emulate = bool(emulate)
        self._buckets: "OrderedDict[tuple, List[_GraphSet]]" = OrderedDict()
        self._failed = set()
        self._warned = set()
        self._ptrs = None
        self.stats = {}

    # a module copy gets an empty cache (graphs and their pools are not copyable)
    def __deepcopy__(self, memo):
        return GraphCache(self.size, self.max_sets, self.emulate)

    def __getstate__(self):
        return dict(size=self.size, max_sets=self.max_sets, emulate=self.emulate)

    def __setstate__(self, d):
        self.__init__(**d)

    def clear(self):
        self._buckets.clear()
        self._failed.clear()
        self._ptrs = None

    @property
    def num_sets(self) -> int:
        return sum(len(s) for s in self._buckets.values())

    def _count(self, what: str):
        self.stats[what] = self.stats.get(what, 0) + 1

    def _warn(self, kind: str, msg: str):
        if kind not in self._warned:
            self._warned.add(kind)
            warnings.warn(msg, RuntimeWarning, stacklevel=_user_stacklevel())

    _FALLBACK_WARNINGS = {
        "autocast": "autocast is enabled",
        "dtype": "the point features, distances and weaving-layer parameters do not all "
                 "have one dtype",
        "affine": "a weaving layer's BatchNorm is not affine",
        "bn modes": "the two streams' BatchNorms of a weaving layer are in different modes",
    }

    def _warn_fallback(self, reason: str):
        msg = self._FALLBACK_WARNINGS.get(reason)
        if msg is not None:
            self._warn(reason, f"ESWN cuda_graphs: {msg}; the weaving layers run eagerly "
                       f"(warned once)")

    def _skip(self, model, state, idx) -> Optional[str]:
        if getattr(model, "_is_replica", False):
            return "replica"  # an nn.DataParallel replica: rebuilt every call, no caching
        dev = state[0].device
        if dev.type != "cuda" and not self.emulate:
            return "device"
        if dev.type == "cuda" and torch.cuda.is_current_stream_capturing():
            return "capturing"
        if _autocast_on(dev.type):
            return "autocast"
        E = idx[0].numel()
        if E < 2 or bucket_edges(E) >= 2 ** 31:
            return "edges"
        if model.cross not in ("mean", "transpose"):
            return "cross"
        return None

    @staticmethod
    def _capturable(model, state, params) -> Optional[str]:
        from eswn_ops.triton.weave import _bn_flags, supported

        dt = state[0].dtype
        if any(t.dtype != dt for t in (*state, *params)):
            return "dtype"
        if not supported(model.cross, state[0].device, dt):
            return "unsupported"
        for layer in model.layers:
            if not (layer.bn_a.affine and layer.bn_b.affine):
                return "affine"
            fa, fb = _bn_flags(layer.bn_a, layer.bn_b, True)
            if fa != fb:
                return "bn modes"
        return None

    def run(self, model, state: Sequence[Tensor], idx: Sequence[Tensor]
            ) -> Optional[Tuple[Tensor, Tensor]]:
        if torch.compiler.is_compiling():
            return None  # traced by torch.compile: the eager layers (nothing else touched)
        state = tuple(state)
        idx = tuple(idx)
        reason = self._skip(model, state, idx)
        if reason is not None:
            self._count("eager: " + reason)
            self._warn_fallback(reason)
            return None
        from eswn_ops.triton.weave import CONFIG

        fa, fb, dist = state
        layers = model.layers
        params = [p for layer in layers for p in layer.tensors()]
        bns = [layer._modules[n] for layer in layers for n in ("bn_a", "bn_b")]
        bufs = [bn._buffers.get(n) for bn in bns
                for n in ("running_mean", "running_var", "num_batches_tracked")]
        ptrs = tuple(map(Tensor.data_ptr, params)) + tuple(
            0 if b is None else b.data_ptr() for b in bufs)
        if ptrs != self._ptrs:  # new module storage (moved, converted, rebuilt): start over
            self.clear()
            self._ptrs = ptrs
        grad = torch.is_grad_enabled() and any(t.requires_grad for t in (*state, *params))
        req = tuple(t.requires_grad for t in (*state, *params)) if grad else None
        Eb = bucket_edges(idx[0].numel())
        key = (fa.device, fa.dtype, fb.dtype, dist.dtype, fa.shape[0], fb.shape[0],
               fa.shape[1], Eb, model.cross,
               grad, req,
               tuple((bn.training, bn.track_running_stats, bn.momentum, bn.eps) for bn in bns),
               tuple(CONFIG.items()), torch.is_inference_mode_enabled())
        if key in self._failed:
            self._count("eager: failed before")
            return None
        sets = self._buckets.get(key)
        if sets is None:
            sets = []  # entered into the LRU once a capture succeeds
        else:
            self._buckets.move_to_end(key)
        gs = next((s for s in sets if not (s.grad and s.pending())), None)
        if gs is None:
            if len(sets) >= self.max_sets:
                self._count("eager: pending")
                self._warn("pending", f"ESWN cuda_graphs: {len(sets)} forwards of the same "
                           f"edge bucket await their backward; this call runs eagerly "
                           f"(warned once)")
                return None
            why = self._capturable(model, state, params)
            if why is not None:
                self._failed.add(key)
                self._count("eager: " + why)
                self._warn_fallback(why)
                return None
            try:
                gs = _GraphSet(layers, model.cross, fa.shape[0], fb.shape[0], fa.shape[1], Eb,
                               fa.dtype, fa.device, grad, req, self.emulate)
                gs.capture(state, idx)
            except Exception as exc:  # noqa: BLE001 - any capture failure: run eagerly
                self._failed.add(key)
                self._count("eager: capture failed")
                self._warn("capture", f"ESWN cuda_graphs: capturing the weaving stack failed "
                           f"({type(exc).__name__}: {exc}); running the layers eagerly "
                           f"(warned once)")
                return None
            sets.append(gs)
            if key not in self._buckets:
                self._buckets[key] = sets
                while len(self._buckets) > self.size:
                    self._buckets.popitem(last=False)
            self._count("captures")
        self._count("replays")
        if gs.grad:
            return _Replay.apply(gs, idx, fa, fb, dist, *params)
        return gs.forward_only(state, idx)
