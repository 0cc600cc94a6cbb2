"""Shared helpers of the Triton backend (no triton import at module level beyond the guard).

* ``acc_dtype`` / ``tl_acc``: accumulation dtype per contract (fp64 for fp64, else fp32).
* ``block_c``: channel block = next_power_of_2(C) (capped; the grid's 2nd axis covers the rest).
* ``interpreter_compat``: Triton 3.6's interpreter turns scalar tensors into Python ints with
  ``int(ndarray)``, which NumPy >= 2.4 rejects for 1-element arrays of rank 1 (the
  interpreter represents scalars that way). Every ``for p in range(start, end, BLOCK)`` with
  data-dependent bounds hits that. When TRITON_INTERPRET=1 we wrap the interpreter's tensor
  patcher so that ``__index__`` uses ``.item()``. Compiled kernels are unaffected.
"""
from __future__ import annotations

import os

import torch
import triton

MAX_BLOCK_C = 128


def interpreting() -> bool:
    return os.environ.get("TRITON_INTERPRET", "0") == "1"


def _install_interpreter_compat() -> None:
    if not interpreting():
        return
    try:
        from triton.runtime import interpreter as _interp
    except Exception:  # pragma: no cover - layout differs between triton versions
        return
    orig = getattr(_interp, "_patch_lang_tensor", None)
    if orig is None or getattr(orig, "_eswn_compat", False):
        return

    def _index(self):
        return int(self.handle.data.reshape(-1)[0])

    def patched(tensor, scope):
        orig(tensor, scope)
        scope.set_attr(tensor, "__index__", _index)

    patched._eswn_compat = True
    _interp._patch_lang_tensor = patched


_install_interpreter_compat()


def acc_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


def is_f64(dtype: torch.dtype) -> bool:
    return dtype == torch.float64


# Host-side sizes in plain Python: triton.cdiv / triton.next_power_of_2 are
# constexpr_functions, ~2-5 us per host call, and these run on every op call.
def cdiv(a, b):
    """ceil(a / b) for ints or SymInts."""
    return (a + b - 1) // b


def pow2(n: int) -> int:
    """Smallest power of two >= n (n >= 1)."""
    n = int(n)
    return 1 if n <= 1 else 1 << (n - 1).bit_length()


def block_c(c: int, cap: int = MAX_BLOCK_C) -> int:
    return max(1, min(pow2(max(int(c), 1)), cap))


def block_rows(bc: int, budget: int = 2048, cap: int = 32) -> int:
    """Rows per tile so that BLOCK_R * BLOCK_C stays near ``budget`` elements."""
    r = max(1, budget // max(bc, 1))
    return max(1, min(pow2(r), cap))


FLOAT_DTYPES = (torch.float32, torch.float64, torch.float16, torch.bfloat16)
INDEX_DTYPES = (torch.int32, torch.int64)


def check_float(name: str, t: torch.Tensor, ndim: int) -> None:
    if t.dtype not in FLOAT_DTYPES:
        raise TypeError(f"{name} must be a floating tensor, got {t.dtype}")
    if t.dim() != ndim:
        raise ValueError(f"{name} must be {ndim}-D, got shape {tuple(t.shape)}")


def check_index(name: str, t: torch.Tensor, device: torch.device) -> None:
    if t.dtype not in INDEX_DTYPES:
        raise TypeError(f"{name} must be int32 or int64, got {t.dtype}")
    if t.dim() != 1:
        raise ValueError(f"{name} must be 1-D, got shape {tuple(t.shape)}")
    if t.device != device:
        raise ValueError(f"{name} is on {t.device}, expected {device}")


def segment_index_args(ptr: torch.Tensor, perm):
    """(ptr, perm_arg, has_perm) as the segment kernels take them: contiguous, and without perm
    ptr stands in for the perm pointer (never read: HAS_PERM is False)."""
    ptr = ptr.contiguous()
    if perm is None:
        return ptr, ptr, False
    return ptr, perm.contiguous(), True


def check_segments(x: torch.Tensor, ptr: torch.Tensor, perm) -> None:
    """Cheap (host-sync-free) checks shared by the segment ops."""
    check_index("ptr", ptr, x.device)
    if ptr.numel() < 1:
        raise ValueError("ptr must have at least one entry (S+1 offsets)")
    if perm is not None:
        check_index("perm", perm, x.device)
        n, e = perm.numel(), x.shape[0]
        if type(n) is int and type(e) is int:  # eager: a plain test (~1.5 us less a call)
            if n != e:
                raise ValueError(f"perm has {n} entries, expected x.size(0) = {e}")
            return
        # torch._check_value: a deferred runtime assert (no guard) when the sizes are unbacked
        # symbols under torch.compile
        torch._check_value(n == e, lambda: f"perm has {n} entries, expected x.size(0) = {e}")


# ----------------------------------------------------------------------------------------
# shared device helpers
# ----------------------------------------------------------------------------------------
import triton.language as tl  # noqa: E402


@triton.jit
def seg_bounds(ptr_ptr, s, P):
    """[start, end) of segment s, clamped to [0, P] and end >= start (bad ptr never reads OOB)."""
    start = tl.load(ptr_ptr + s).to(tl.int64)
    end = tl.load(ptr_ptr + s + 1).to(tl.int64)
    start = tl.minimum(tl.maximum(start, 0), P)
    end = tl.minimum(tl.maximum(end, start), P)
    return start, end


@triton.jit
def seg_rows(perm_ptr, pos, end, E, HAS_PERM: tl.constexpr):
    """Rows of positions ``pos`` (< end) and their validity mask; rows outside [0, E) are
    dropped (masked), so a bad perm never addresses memory out of bounds."""
    pm = pos < end
    if HAS_PERM:
        row = tl.load(perm_ptr + pos, mask=pm, other=0).to(tl.int64)
        pm = pm & (row >= 0) & (row < E)
        row = tl.where(pm, row, 0)
    else:
        row = pos
    return row, pm


@triton.jit
def argmax_tile(v, valid, pos, AXIS: tl.constexpr):
    """Winner of a tile ``v`` along AXIS (positions ``pos``, broadcastable to v; mask
    ``valid``): (best key, is-NaN flag, position; position 2**63 - 1 where nothing is valid).

    Order rule: NaN > +inf > ... > -inf; ties (and NaN vs NaN) go to the smaller position,
    i.e. the first in segment order."""
    isn = (v != v) & valid
    key = tl.where(valid, tl.where(isn, float("inf"), v), float("-inf"))
    tnan = tl.max(isn.to(tl.int32), axis=AXIS)
    tbest = tl.max(key, axis=AXIS)
    hit = (valid & (key == tl.expand_dims(tbest, AXIS))
           & (isn.to(tl.int32) == tl.expand_dims(tnan, AXIS)))
    big = 0x7FFFFFFFFFFFFFFF
    pos2 = pos.to(tl.int64) + tl.zeros_like(v).to(tl.int64)
    tpos = tl.min(tl.where(hit, pos2, big), axis=AXIS)
    return tbest, tnan, tpos


@triton.jit
def argmax_take(tbest, tnan, tpos, best, bnan, bpos, sel):
    """Merge a tile's winner (argmax_tile) into the running (best value, best-is-NaN, best
    position) where ``sel`` (broadcastable); the tile, coming later in segment order, wins
    only when strictly greater (or the first NaN). bpos < 0 means "nothing seen yet"."""
    found = tpos != 0x7FFFFFFFFFFFFFFF
    take = sel & found & ((bpos < 0) | ((tnan > 0) & (bnan == 0))
                          | ((bnan == 0) & (tnan == 0) & (tbest > best)))
    best = tl.where(take, tbest, best)
    bnan = tl.where(take, tnan, bnan)
    bpos = tl.where(take, tpos, bpos)
    return best, bnan, bpos


def known_zero(n) -> bool:
    """True when the (possibly symbolic) size n is known to be 0. Under torch.compile a size
    can be unbacked (e.g. the edge count of radius_edges); we then answer False and launch
    anyway: the kernels handle empty ranges, so this is only a shortcut, never a guard."""
    if isinstance(n, int):
        return n == 0
    try:
        from torch.fx.experimental.symbolic_shapes import guard_or_false
    except ImportError:  # older torch
        return bool(n == 0)
    return guard_or_false(n == 0)


def any_zero(*ns) -> bool:
    return any(known_zero(n) for n in ns)


# ----------------------------------------------------------------------------------------
# v2 segment kernels: several segments per program (issue 5).
# ----------------------------------------------------------------------------------------
_INT32_LIMIT = 2 ** 31
FORCE_INT64 = False  # tests: take the int64-offset code path at small sizes


def fits_int32(*extents) -> bool:
    """True when every extent is a concrete int and their product is < 2**31, so element
    offsets can be computed in int32. Symbolic sizes (torch.compile) answer False: int64."""
    if FORCE_INT64:
        return False
    p = 1
    for n in extents:
        if not isinstance(n, int):
            return False
        p *= max(n, 1)
    return p < _INT32_LIMIT


def seg_tile(cfg: dict, C, E, S, has_perm: bool, min_c: int = 1):
    """(SEGS, BLOCK_R, BLOCK_C, num_warps) of the v2 segment kernels from a CONFIG entry.

    cfg keys: ``budget`` (elements of the (SEGS, BLOCK_R, BLOCK_C) tile), ``row_factor``
    (BLOCK_R = pow2(avg segment length * row_factor), clamped to [min_r, max_r]), ``max_segs``,
    ``num_warps``, ``max_c`` (channel block cap). Only host ints are read (E / S concrete);
    symbolic sizes use ``default_r``.
    """
    key = (tuple(cfg.values()), C if isinstance(C, int) else None,
           E if isinstance(E, int) else None, S if isinstance(S, int) else None, has_perm, min_c)
    got = _SEG_TILE_CACHE.get(key)
    if got is not None:
        return got
    bc = max(min_c, min(pow2(max(int(C), 1)), cfg.get("max_c", MAX_BLOCK_C)))
    if isinstance(E, int) and isinstance(S, int) and S > 0:
        avg = max(E / S, 1.0)
        br = pow2(int(avg * cfg.get("row_factor", 1.0) + 0.999))
    else:
        br = cfg.get("default_r", 32)
    br = max(cfg.get("min_r", 4), min(br, cfg.get("max_r", 64)))
    segs = max(1, min(cfg.get("max_segs", 16), cfg.get("budget", 4096) // (br * bc)))
    segs = 1 << (segs.bit_length() - 1)  # power of two
    # keep at least ~2 programs per SM-ish when S is small (S concrete only)
    if isinstance(S, int):
        while segs > 1 and cdiv(S, segs) < cfg.get("min_programs", 264):
            segs //= 2
    out = (segs, br, bc, cfg.get("num_warps", 4))
    if len(_SEG_TILE_CACHE) > 4096:
        _SEG_TILE_CACHE.clear()
    _SEG_TILE_CACHE[key] = out
    return out


_SEG_TILE_CACHE: dict = {}


@triton.jit
def seg_group(ptr_ptr, S, P, SEGS: tl.constexpr, IDX64: tl.constexpr):
    """Segments pid*SEGS .. pid*SEGS+SEGS-1 of this program: (start, n) of each, (SEGS,),
    clamped to [0, P] with n >= 0 (bad ptr never reads OOB); segments >= S get n = 0.
    start is int64 when IDX64 else int32; n likewise."""
    segs = tl.program_id(0) * SEGS + tl.arange(0, SEGS)
    sm = segs < S
    start = tl.load(ptr_ptr + segs, mask=sm, other=0).to(tl.int64)
    end = tl.load(ptr_ptr + segs + 1, mask=sm, other=0).to(tl.int64)
    start = tl.minimum(tl.maximum(start, 0), P)
    end = tl.minimum(tl.maximum(end, start), P)
    n = end - start
    if not IDX64:
        start = start.to(tl.int32)
        n = n.to(tl.int32)
    return segs, sm, start, n


@triton.jit
def group_rows(perm_ptr, start, n, r0, E, BLOCK_R: tl.constexpr, HAS_PERM: tl.constexpr,
               IDX64: tl.constexpr):
    """Positions start[j] + r0 + r (r < BLOCK_R) of the group's segments, (SEGS, BLOCK_R):
    (local index r0 + r, row of x, mask). Rows outside [0, E) are masked out."""
    loc = r0 + tl.arange(0, BLOCK_R)
    if IDX64:
        loc = loc.to(tl.int64)
    pm = loc[None, :] < n[:, None]
    pos = start[:, None] + loc[None, :]
    if HAS_PERM:
        row = tl.load(perm_ptr + pos, mask=pm, other=0)
        if IDX64:
            row = row.to(tl.int64)
        else:
            row = row.to(tl.int32)
        pm = pm & (row >= 0) & (row < E)
        row = tl.where(pm, row, 0)
    else:
        row = pos
    return loc, row, pm


@triton.jit
def group_tile(perm_ptr, start, n, r0, E, cols, cm, C: tl.constexpr, BLOCK_R: tl.constexpr,
               HAS_PERM: tl.constexpr, IDX64: tl.constexpr):
    """The (SEGS, BLOCK_R, BLOCK_C) tile of rows r0 .. r0 + BLOCK_R - 1 of the group's segments
    (group_rows) and columns cols (valid where cm): (local index, mask, element offsets)."""
    loc, row, pm = group_rows(perm_ptr, start, n, r0, E, BLOCK_R, HAS_PERM, IDX64)
    m3 = pm[:, :, None] & cm[None, None, :]
    off = row[:, :, None] * C + cols[None, None, :]
    return loc, m3, off


@triton.jit
def argmax_combine(v1, i1, v2, i2):
    """Total order for (value, index) pairs: NaN > +inf > ... > -inf; equal values (and NaN vs
    NaN) go to the smaller index. Commutative and associative (indices are distinct)."""
    n1 = v1 != v1
    n2 = v2 != v2
    lt = i1 < i2
    take1 = (n1 & ((~n2) | lt)) | ((~n1) & (~n2) & ((v1 > v2) | ((v1 == v2) & lt)))
    return tl.where(take1, v1, v2), tl.where(take1, i1, i2)


@triton.jit
def store_argmax(out_ptr, arg_ptr, perm_ptr, bv, bi, big, start, segs, sm, cols, cm, C,
                 HAS_PERM: tl.constexpr, IDX64: tl.constexpr):
    """Epilogue of the argmax kernels (segment_max, linear_segment_max): local winner bi
    (``big`` where a segment had no row) -> the row id (through perm), value 0 and arg -1 for
    empty segments; (SEGS, BLOCK_C) stores into the (S, C) outputs."""
    found = (bi != big) & cm[None, :]
    pos = start[:, None] + tl.where(found, bi, 0)
    if HAS_PERM:
        arg = tl.load(perm_ptr + pos, mask=found, other=-1).to(tl.int64)
    else:
        arg = pos.to(tl.int64)
    arg = tl.where(found, arg, -1)
    out = tl.where(found, bv, 0.0)
    if IDX64:
        off = segs.to(tl.int64)[:, None] * C + cols[None, :]
    else:
        off = segs[:, None] * C + cols[None, :]
    om = sm[:, None] & cm[None, :]
    tl.store(out_ptr + off, out.to(out_ptr.dtype.element_ty), mask=om)
    tl.store(arg_ptr + off, arg, mask=om)


@triton.jit
def max_nan_combine(a, b):
    """max that propagates NaN (as torch.amax)."""
    return tl.maximum(a, b, propagate_nan=tl.PropagateNan.ALL)


@triton.jit
def zero_uncovered(out_ptr, ptr_ptr, perm_ptr, S, E, C: tl.constexpr, cols, cm,
                   HAS_PERM: tl.constexpr, BLOCK_U: tl.constexpr, BLOCK_C: tl.constexpr):
    """Zero the rows of positions outside [ptr[0], ptr[S]) (rows in no segment), shared out
    across the programs of grid axis 0. With a valid ptr (ptr[0] == 0, ptr[S] == E) the loop
    is empty: two cached scalar loads per program."""
    first = tl.load(ptr_ptr).to(tl.int64)
    last = tl.load(ptr_ptr + S).to(tl.int64)
    first = tl.minimum(tl.maximum(first, 0), E)
    last = tl.minimum(tl.maximum(last, first), E)
    n_unc = first + (E - last)
    step = tl.num_programs(0).to(tl.int64) * BLOCK_U
    for q0 in range(tl.program_id(0).to(tl.int64) * BLOCK_U, n_unc, step):
        q = q0 + tl.arange(0, BLOCK_U)
        qm = q < n_unc
        p = tl.where(q < first, q, last + (q - first))
        if HAS_PERM:
            row = tl.load(perm_ptr + p, mask=qm, other=-1).to(tl.int64)
        else:
            row = p
        ok = qm & (row >= 0) & (row < E)
        z = tl.zeros([BLOCK_U, BLOCK_C], out_ptr.dtype.element_ty)
        tl.store(out_ptr + row[:, None] * C + cols[None, :], z, mask=ok[:, None] & cm[None, :])


@triton.jit
def row_group_start(out_ptr, ptr_ptr, perm_ptr, S, E, C: tl.constexpr, SEGS: tl.constexpr,
                    BLOCK_C: tl.constexpr, HAS_PERM: tl.constexpr, IDX64: tl.constexpr):
    """Start of the kernels that write one output row per input row (segment_mean_gather,
    segment_softmax and its backward): the program's segment group (seg_group), its column
    block and mask, after zeroing out's rows in no segment (zero_uncovered)."""
    segs, sm, start, n = seg_group(ptr_ptr, S, E, SEGS, IDX64)
    cols = tl.program_id(1) * BLOCK_C + tl.arange(0, BLOCK_C)
    cm = cols < C
    zero_uncovered(out_ptr, ptr_ptr, perm_ptr, S, E, C, cols, cm, HAS_PERM, 64, BLOCK_C)
    return start, n, cols, cm
