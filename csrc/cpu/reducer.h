// Segment iteration and reducers shared by the CPU segment kernels (segment_max,
// linear_segment_max, segment_mean_gather, segment_softmax). See docs/kernel_contract.md.
//
// Design:
//   * Everything here is a template, so each (feature dtype, ptr dtype, perm dtype) combination
//     gets its own fully inlined loop: no std::function, no virtual calls, no per-element
//     dispatch. Rows are produced by a small functor (IdentityRows or PermRows<perm_t>) so the
//     "no perm" case costs nothing and the perm case is a single load plus a range check.
//   * Values are validated while they are read (the contract asks the CPU kernels to re-check
//     what the Python wrapper already validated): SegmentPtr::bounds checks each ptr pair and
//     PermRows::operator() checks each perm entry, so a bad value raises instead of being used as
//     an address. The endpoint checks (ptr[0] == 0, ptr[S] == E) are O(1) and done up front.
//   * Reducers work on one whole row of C channels at a time with a plain loop over contiguous
//     channels, which the compiler vectorises (the max reducer uses branch-free selects).
//   * Accumulation is in at::opmath_type<scalar_t> (float for half/bfloat16/float, double for
//     double) in segment order p = ptr[s] .. ptr[s+1]-1, so results are deterministic and
//     independent of the number of threads: parallelism is only ever over whole segments.
#pragma once

#include <ATen/ATen.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <c10/util/Exception.h>

#include "eswn_ops/checks.h"

#include <algorithm>
#include <climits>
#include <cstdint>
#include <type_traits>

namespace eswn_ops {
namespace cpu {

// ---------------------------------------------------------------------------------------------
// Index dtype dispatch: calls f(T{}) with T = int32_t or int64_t. Used (nested) for ptr and perm,
// which may have different index dtypes.
template <typename F>
inline void dispatch_index(at::ScalarType t, const char* name, F&& f) {
  if (t == at::kInt) {
    f(int32_t{});
  } else if (t == at::kLong) {
    f(int64_t{});
  } else {
    TORCH_CHECK_TYPE(false, name, " must be int32 or int64, got ", t);
  }
}

// ---------------------------------------------------------------------------------------------
// Row maps: position p in segment order -> row of x.

// perm = None: segment s is rows ptr[s]..ptr[s+1]-1; ptr's checks already bound p.
struct IdentityRows {
  inline int64_t operator()(int64_t p) const { return p; }
  inline int64_t unchecked(int64_t p) const { return p; }
};

// perm given: row = perm[p], checked against [0, num_rows) on the first read. Later passes over
// the same segment (softmax, mean) use unchecked() on the entries already checked.
template <typename perm_t>
struct PermRows {
  const perm_t* perm;
  int64_t num_rows;
  inline int64_t operator()(int64_t p) const {
    const int64_t r = static_cast<int64_t>(perm[p]);
    TORCH_CHECK_INDEX(r >= 0 && r < num_rows, "perm[", p, "] = ", r, " is out of range for x with ",
                      num_rows, " rows");
    return r;
  }
  inline int64_t unchecked(int64_t p) const { return static_cast<int64_t>(perm[p]); }
};

// ---------------------------------------------------------------------------------------------
// Segment offsets. bounds(s) checks 0 <= ptr[s] <= ptr[s+1] <= E for the segment being
// processed, so a thread never walks positions outside [0, E) even when some other segment's
// offsets (checked by another thread) are the bad ones.
template <typename ptr_t>
struct SegmentPtr {
  const ptr_t* ptr;
  int64_t num_segments;  // S
  int64_t num_positions;  // E = ptr[S]
  inline void bounds(int64_t s, int64_t& begin, int64_t& end) const {
    begin = static_cast<int64_t>(ptr[s]);
    end = static_cast<int64_t>(ptr[s + 1]);
    TORCH_CHECK_VALUE(begin >= 0 && begin <= end && end <= num_positions,
                      "ptr must be non-decreasing with values in [0, ", num_positions,
                      "], but ptr[", s, "] = ", begin, " and ptr[", s + 1, "] = ", end);
  }
};

// Calls f(SegmentPtr<ptr_t>, rows) where rows is IdentityRows or PermRows<perm_t>, after the O(1)
// endpoint checks. ptr and perm must be contiguous CPU tensors (the callers pass .contiguous()).
template <typename F>
inline void with_segments(const at::Tensor& ptr, const c10::optional<at::Tensor>& perm,
                          int64_t num_rows, F&& f) {
  const int64_t S = ptr.numel() - 1;
  dispatch_index(ptr.scalar_type(), "ptr", [&](auto ptr_tag) {
    using ptr_t = decltype(ptr_tag);
    const ptr_t* p = ptr.data_ptr<ptr_t>();
    const int64_t first = static_cast<int64_t>(p[0]);
    const int64_t last = static_cast<int64_t>(p[S]);
    TORCH_CHECK_VALUE(first == 0, "ptr[0] must be 0, got ", first);
    TORCH_CHECK_VALUE(last == num_rows, "ptr[-1] must equal the number of rows (", num_rows,
                      "), got ", last);
    SegmentPtr<ptr_t> seg{p, S, num_rows};
    if (perm.has_value()) {
      dispatch_index(perm->scalar_type(), "perm", [&](auto perm_tag) {
        using perm_t = decltype(perm_tag);
        f(seg, PermRows<perm_t>{perm->data_ptr<perm_t>(), num_rows});
      });
    } else {
      f(seg, IdentityRows{});
    }
  });
}

// The inputs of a CPU segment op after check_segments: x (E, C) (the caller checks its dtype and
// shape first), ptr (S + 1) and perm, all contiguous. The kernels re-check values as they read
// them (SegmentPtr::bounds, PermRows).
struct SegmentInputs {
  at::Tensor x, ptr;
  c10::optional<at::Tensor> perm;
  int64_t E = 0, C = 0, S = 0;
};

inline SegmentInputs prepare_segments(const at::Tensor& x, const at::Tensor& ptr,
                                      const c10::optional<at::Tensor>& perm) {
  check_segments(x, ptr, perm);
  SegmentInputs in;
  in.x = x.contiguous();
  in.ptr = ptr.contiguous();
  if (perm.has_value()) in.perm = perm->contiguous();
  in.E = x.size(0);
  in.C = x.size(1);
  in.S = ptr.numel() - 1;
  return in;
}

// Grain size (in segments) for at::parallel_for: about 32K element operations per task, so small
// inputs stay on one thread. Depends only on shapes, and only decides how whole segments are
// shared out, never how a segment is reduced.
inline int64_t segment_grain(int64_t rows, int64_t segments, int64_t channels) {
  const int64_t per_seg = std::max<int64_t>(1, rows / std::max<int64_t>(1, segments)) *
                          std::max<int64_t>(1, channels);
  return std::max<int64_t>(1, 32768 / per_seg);
}

// ---------------------------------------------------------------------------------------------
// Reducers over one row of C contiguous channels.

// Max with argmax. The rules (docs/kernel_contract.md): the first row in segment order wins ties;
// NaN is larger than every number including +inf, and the first NaN wins. A candidate a replaces
// the current best b iff  a > b  (a strictly larger number; false whenever either is NaN)  or
// (a is NaN and b is not). Once b is NaN nothing replaces it. Written as selects, not branches,
// so the channel loop vectorises. idx_t is what is tracked per channel: the kernels track the
// position within the segment as int32 (same lane width as float, so GCC vectorises the blend
// even with SSE2 only; an int64 index next to float lanes defeats the vectoriser) and map it to
// a row once per segment; int64 rows are the fallback for segments of 2^31 rows or more.
template <typename acc_t>
struct MaxReducer {
  template <typename in_t, typename idx_t>
  static inline void init(acc_t* __restrict best, idx_t* __restrict arg,
                          const in_t* __restrict v, idx_t idx, int64_t C) {
    for (int64_t c = 0; c < C; ++c) {
      best[c] = static_cast<acc_t>(v[c]);
      arg[c] = idx;
    }
  }
  template <typename in_t, typename idx_t>
  static inline void update(acc_t* __restrict best, idx_t* __restrict arg,
                            const in_t* __restrict v, idx_t idx, int64_t C) {
    for (int64_t c = 0; c < C; ++c) {
      const acc_t a = static_cast<acc_t>(v[c]);
      const acc_t b = best[c];
      const bool take = (a > b) | ((a != a) & (b == b));
      best[c] = take ? a : b;
      arg[c] = take ? idx : arg[c];
    }
  }
};

// Max value only (softmax's shift): NaN propagates, as torch.amax / scatter_reduce("amax") do.
template <typename acc_t>
struct MaxValueReducer {
  template <typename in_t>
  static inline void init(acc_t* __restrict best, const in_t* __restrict v, int64_t C) {
    for (int64_t c = 0; c < C; ++c) best[c] = static_cast<acc_t>(v[c]);
  }
  template <typename in_t>
  static inline void update(acc_t* __restrict best, const in_t* __restrict v, int64_t C) {
    for (int64_t c = 0; c < C; ++c) {
      const acc_t a = static_cast<acc_t>(v[c]);
      const acc_t b = best[c];
      best[c] = ((a > b) | (a != a)) ? a : b;
    }
  }
};

// Sum (mean = sum / count), accumulated in acc_t in segment order.
template <typename acc_t>
struct SumReducer {
  static inline void init(acc_t* __restrict sum, int64_t C) {
    for (int64_t c = 0; c < C; ++c) sum[c] = acc_t(0);
  }
  template <typename in_t>
  static inline void update(acc_t* __restrict sum, const in_t* __restrict v, int64_t C) {
    for (int64_t c = 0; c < C; ++c) sum[c] += static_cast<acc_t>(v[c]);
  }
};

// Walks segment [begin, end) in order. row_values(row) returns a pointer to the C values of that
// row (x's row for segment_max, a freshly computed x@W^T+b row for linear_segment_max); the
// functor is a template parameter so it inlines. pos is per-thread scratch of C int32. Fills
// best and arg (rows, int64); returns false (and leaves them untouched) when the segment is empty.
template <typename acc_t, typename Rows, typename RowValues>
inline bool reduce_segment_argmax(int64_t begin, int64_t end, const Rows& rows,
                                  RowValues&& row_values, acc_t* best, int32_t* pos, int64_t* arg,
                                  int64_t C) {
  if (begin >= end) return false;
  if (end - begin <= INT32_MAX) {
    MaxReducer<acc_t>::init(best, pos, row_values(rows(begin)), int32_t(0), C);
    for (int64_t p = begin + 1; p < end; ++p)
      MaxReducer<acc_t>::update(best, pos, row_values(rows(p)), static_cast<int32_t>(p - begin), C);
    for (int64_t c = 0; c < C; ++c) arg[c] = rows.unchecked(begin + pos[c]);
  } else {
    int64_t row = rows(begin);
    MaxReducer<acc_t>::init(best, arg, row_values(row), row, C);
    for (int64_t p = begin + 1; p < end; ++p) {
      row = rows(p);
      MaxReducer<acc_t>::update(best, arg, row_values(row), row, C);
    }
  }
  return true;
}

// Checks one arg entry of a backward op: -1 (empty segment) or a row in [0, num_rows).
inline void check_arg_entry(int64_t a, int64_t s, int64_t c, int64_t num_rows) {
  TORCH_CHECK_INDEX(a >= -1 && a < num_rows, "arg[", s, ", ", c, "] = ", a,
                    " is out of range: must be -1 or in [0, ", num_rows, ")");
}

}  // namespace cpu
}  // namespace eswn_ops
