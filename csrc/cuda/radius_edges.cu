// CUDA implementation of radius_edges and radius_edges_backward (kernels: radius_edges.cuh).
// radius_edges synchronises twice with the host: once to read ptr_a / ptr_b (B+1 values each,
// needed to shape the grid and validated here), once to read the edge total and the
// non-finite flags before the outputs are allocated. The backward does not synchronise.
// The first read waits only for its own copy: the screen's squared norms, which do not depend
// on the offsets, are enqueued behind it and run while the host plans the screen launch.
#include <ATen/cuda/CUDAEvent.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <string>
#include <vector>

#include "eswn_ops/checks.h"

#include "radius_edges.cuh"
#include "radius_screen.cuh"

namespace eswn_ops {
namespace cuda {
namespace {

std::vector<int64_t> host_offsets(const at::Tensor& p, const char* name) {
  check_index_tensor(p, name);
  at::Tensor h = p.to(at::kCPU).to(at::kLong).contiguous();
  const int64_t* d = h.data_ptr<int64_t>();
  return std::vector<int64_t>(d, d + h.numel());
}

// ptr_a / ptr_b on the host without waiting for the work queued after them: both copied raw
// (int32 or int64, as given) into one pinned buffer by two cudaMemcpyAsync on the current
// stream, an event behind them, and finish() waiting for that event only, then widening to
// int64 on the host. No at::cat / dtype conversion on the device: the op is timed from an idle
// GPU, and those launches and their allocation sat on the host path before its first kernel.
// Offsets on the CPU (no wait at all) or on another device than the stream's are copied one by
// one in finish().
class OffsetsCopy {
 public:
  OffsetsCopy(const at::Tensor& p, const at::Tensor& q) : p_(p), q_(q) {
    check_index_tensor(p, "ptr_a");
    check_index_tensor(q, "ptr_b");
    async_ = p.is_cuda() && q.device() == p.device() &&
             p.device().index() == c10::cuda::current_device();
    if (!async_) return;
    pc_ = p.contiguous();  // 1-D offsets are contiguous unless a strided view was passed
    qc_ = q.contiguous();
    const size_t pbytes = static_cast<size_t>(pc_.numel()) * pc_.element_size();
    const size_t qbytes = static_cast<size_t>(qc_.numel()) * qc_.element_size();
    host_ = at::empty({static_cast<int64_t>(pbytes + qbytes)},
                      at::TensorOptions().dtype(at::kByte).pinned_memory(true));
    cudaStream_t stream = at::cuda::getCurrentCUDAStream();
    uint8_t* h = host_.data_ptr<uint8_t>();
    if (pbytes > 0)
      C10_CUDA_CHECK(cudaMemcpyAsync(h, pc_.data_ptr(), pbytes, cudaMemcpyDeviceToHost, stream));
    if (qbytes > 0)
      C10_CUDA_CHECK(cudaMemcpyAsync(h + pbytes, qc_.data_ptr(), qbytes, cudaMemcpyDeviceToHost,
                                     stream));
    done_.record(at::cuda::getCurrentCUDAStream());
    pending_ = true;
  }

  // The copies write into host_ until the event: never hand the pinned block back to the
  // caching host allocator (which knows nothing of raw copies) before they are done, also when
  // an error unwinds the op between the constructor and finish().
  ~OffsetsCopy() {
    if (pending_) {
      try {
        done_.synchronize();
      } catch (...) {
      }
    }
  }

  void finish(std::vector<int64_t>& hp, std::vector<int64_t>& hq) {
    if (!async_) {
      hp = host_offsets(p_, "ptr_a");
      hq = host_offsets(q_, "ptr_b");
      return;
    }
    done_.synchronize();
    pending_ = false;
    const uint8_t* h = host_.data_ptr<uint8_t>();
    widen(h, pc_, hp);
    widen(h + static_cast<size_t>(pc_.numel()) * pc_.element_size(), qc_, hq);
  }

 private:
  static void widen(const uint8_t* h, const at::Tensor& t, std::vector<int64_t>& out) {
    const int64_t n = t.numel();
    out.resize(static_cast<size_t>(n));
    if (t.scalar_type() == at::kLong) {
      std::memcpy(out.data(), h, static_cast<size_t>(n) * sizeof(int64_t));
    } else {  // int32 (check_index_tensor admits int32 and int64 only)
      const int32_t* v = reinterpret_cast<const int32_t*>(h);
      for (int64_t i = 0; i < n; ++i) out[i] = v[i];
    }
  }

  const at::Tensor& p_;
  const at::Tensor& q_;
  bool async_ = false;
  bool pending_ = false;
  at::Tensor pc_, qc_, host_;
  at::cuda::CUDAEvent done_;
};

void check_offsets(const std::vector<int64_t>& p, const char* name, int64_t rows,
                   const char* xname) {
  TORCH_CHECK_VALUE(!p.empty(), name, " must have at least one entry (B+1 offsets)");
  TORCH_CHECK_VALUE(p[0] == 0, name, "[0] must be 0, got ", p[0]);
  for (size_t i = 1; i < p.size(); ++i)
    TORCH_CHECK_VALUE(p[i] >= p[i - 1], name, " must be non-decreasing, but ", name, "[", i,
                      "] = ", p[i], " < ", name, "[", i - 1, "] = ", p[i - 1]);
  TORCH_CHECK_VALUE(p.back() == rows, name, "[-1] must equal ", xname, ".size(0) = ", rows,
                    ", got ", p.back());
}

void launch_nonfinite(const at::Tensor& x, int64_t* flag, cudaStream_t stream) {
  const int64_t n = x.numel();
  if (n == 0) return;
  ESWN_DISPATCH_FEATURES(x.scalar_type(), "radius_nonfinite", [&] {
    nonfinite_flag_kernel<scalar_t><<<grid_for(n, 256 * 8, 4096), 256, 0, stream>>>(
        x.data_ptr<scalar_t>(), n, flag);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
}

// Host plan of RadiusMeta: pa | pb | blk | slot | tc (each B+1). With tiles (tile_m, tile_n > 0)
// pair b has tc = ceil(nb / tile_n) column tiles, ceil(na / tile_m) * tc blocks and na * tc
// slots (one per row and column tile); without (the fp64 scan) one slot per row, no blocks.
struct MetaPlan {
  std::vector<int64_t> v;
  int64_t B = 0;
  int64_t max_nb = 0;  // largest pair of B nodes
  const int64_t* blk() const { return v.data() + 2 * (B + 1); }
  const int64_t* slot() const { return v.data() + 3 * (B + 1); }
  const int64_t* tc() const { return v.data() + 4 * (B + 1); }
};

MetaPlan plan_meta(const std::vector<int64_t>& pa, const std::vector<int64_t>& pb, int64_t tile_m,
                   int64_t tile_n) {
  MetaPlan P;
  P.B = static_cast<int64_t>(pa.size()) - 1;
  const int64_t B = P.B;
  P.v.assign(5 * (B + 1), 0);
  int64_t* m_pa = P.v.data();
  int64_t* m_pb = m_pa + (B + 1);
  int64_t* m_blk = m_pb + (B + 1);
  int64_t* m_slot = m_blk + (B + 1);
  int64_t* m_tc = m_slot + (B + 1);
  const bool tiled = tile_m > 0 && tile_n > 0;
  for (int64_t b = 0; b <= B; ++b) {
    m_pa[b] = pa[b];
    m_pb[b] = pb[b];
  }
  for (int64_t b = 0; b < B; ++b) {
    const int64_t na = pa[b + 1] - pa[b];
    const int64_t nb = pb[b + 1] - pb[b];
    P.max_nb = std::max(P.max_nb, nb);
    const int64_t tc = tiled ? ceil_div(nb, tile_n) : 1;
    m_tc[b] = tc;
    m_blk[b + 1] = m_blk[b] + (tiled ? ceil_div(na, tile_m) * tc : 0);
    m_slot[b + 1] = m_slot[b] + na * tc;
  }
  TORCH_CHECK(m_blk[B] < (int64_t{1} << 31), "radius_edges: too many tiles");
  // The screens count a row's hits, and their within-row prefix, in int32.
  TORCH_CHECK_VALUE(P.max_nb < (int64_t{1} << 31), "radius_edges: a batch item of xb has ",
                    P.max_nb, " rows; at most 2^31 - 1 per item are supported");
  return P;
}

// The plan on the device (pinned + non_blocking: no host wait; the caching host allocator
// keeps the buffer until the copy has run). `keep` holds the device buffer M points into.
RadiusMeta upload_meta(const MetaPlan& P, const at::Device& dev, at::Tensor& keep) {
  at::Tensor h = at::empty({static_cast<int64_t>(P.v.size())},
                           at::TensorOptions().dtype(at::kLong).pinned_memory(true));
  std::copy(P.v.begin(), P.v.end(), h.data_ptr<int64_t>());
  keep = h.to(dev, /*non_blocking=*/true);
  RadiusMeta M;
  M.pa = keep.data_ptr<int64_t>();
  M.pb = M.pa + (P.B + 1);
  M.blk = M.pb + (P.B + 1);
  M.slot = M.blk + (P.B + 1);
  M.tc = M.slot + (P.B + 1);
  M.B = P.B;
  return M;
}

// The one synchronisation that sizes the output: info (device, int64) = [edge count,
// non-finite xa, non-finite xb], or, when `total` is given, the edge count read from there (the
// last row end of the scan) and only the flags from info. Raises the input and max_edges
// errors before allocating src / dst / dist (int64, int64, xa's dtype); returns the edge count.
int64_t sync_and_allocate(const at::Tensor& info, const int64_t* total_dev, int64_t max_edges,
                          const at::Tensor& xa, at::Tensor& src, at::Tensor& dst,
                          at::Tensor& dist) {
  // through pinned memory (the caching host allocator's block): no staging copy in the driver,
  // which a pageable destination needs, on the op's critical path (the GPU idles until the
  // fill is launched); the count straight from the scan's last element (no device copy into
  // info first: one launch fewer between the screen and this read)
  at::Tensor info_h = at::empty({3}, at::TensorOptions().dtype(at::kLong).pinned_memory(true));
  int64_t* ih = info_h.data_ptr<int64_t>();
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  const int64_t* id = info.data_ptr<int64_t>();
  if (total_dev != nullptr) {
    C10_CUDA_CHECK(cudaMemcpyAsync(ih, total_dev, sizeof(int64_t), cudaMemcpyDeviceToHost,
                                   stream));
    C10_CUDA_CHECK(cudaMemcpyAsync(ih + 1, id + 1, 2 * sizeof(int64_t), cudaMemcpyDeviceToHost,
                                   stream));
  } else {
    C10_CUDA_CHECK(cudaMemcpyAsync(ih, id, 3 * sizeof(int64_t), cudaMemcpyDeviceToHost, stream));
  }
  // also the wait that makes handing info_h back to the host allocator safe (raw copies)
  C10_CUDA_CHECK(cudaStreamSynchronize(stream));
  TORCH_CHECK_VALUE(ih[1] == 0, "radius_edges: xa contains non-finite values (NaN or inf)");
  TORCH_CHECK_VALUE(ih[2] == 0, "radius_edges: xb contains non-finite values (NaN or inf)");
  const int64_t total = ih[0];
  TORCH_CHECK_VALUE(max_edges < 0 || total <= max_edges, "radius_edges would select ", total,
                    " edges, more than max_edges=", max_edges);
  src = at::empty({total}, xa.options().dtype(at::kLong));
  dst = at::empty({total}, xa.options().dtype(at::kLong));
  dist = at::empty({total}, xa.options());
  return total;
}

// Rows with more than k hits: per-row selection (persistent grid, one scratch row of max_nb
// keys per block, at most ~64 MiB of scratch).
template <typename T>
void launch_select(const at::Tensor& xa, const at::Tensor& xb, const RadiusMeta& M, int64_t NA,
                   int64_t D, T r2, const at::Tensor& hits, const at::Tensor& incl, int64_t k,
                   int64_t max_nb, at::Tensor& src, at::Tensor& dst, at::Tensor& dist,
                   cudaStream_t stream) {
  const int sms = at::cuda::getCurrentDeviceProperties()->multiProcessorCount;
  int64_t G = std::min<int64_t>(NA, 2 * static_cast<int64_t>(sms));
  G = std::min<int64_t>(G, std::max<int64_t>(1, (int64_t{64} << 20) / (max_nb * 8)));
  at::Tensor scratch = at::empty({G * max_nb}, xa.options().dtype(at::kLong));
  radius_select_kernel<T><<<static_cast<unsigned>(G), 256, 0, stream>>>(
      xa.data_ptr<T>(), xb.data_ptr<T>(), M, NA, D, r2, hits.data_ptr<int64_t>(),
      incl.data_ptr<int64_t>(), k, reinterpret_cast<uint64_t*>(scratch.data_ptr<int64_t>()),
      max_nb, src.data_ptr<int64_t>(), dst.data_ptr<int64_t>(), dist.data_ptr<T>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

template <typename T>
void radius_impl(const at::Tensor& xa, const at::Tensor& xb, const std::vector<int64_t>& pa,
                 const std::vector<int64_t>& pb, double r, int64_t k, int64_t max_edges,
                 at::Tensor& src, at::Tensor& dst, at::Tensor& dist) {
  constexpr bool kTc = std::is_same<T, float>::value;
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  const int64_t B = static_cast<int64_t>(pa.size()) - 1;
  const int64_t NA = xa.size(0);
  const int64_t NB = xb.size(0);
  const int64_t D = xa.size(1);
  const auto dev = xa.device();
  const auto lopt = xa.options().dtype(at::kLong);

  const MetaPlan P = kTc ? plan_meta(pa, pb, kRTM, kRTN) : plan_meta(pa, pb, 0, 0);
  const int64_t max_nb = P.max_nb;
  const int64_t num_slots = P.slot()[B];
  const int64_t total_blocks = P.blk()[B];
  at::Tensor meta_d;
  const RadiusMeta M = upload_meta(P, dev, meta_d);

  const T r2 = static_cast<T>(r * r);
  at::Tensor info = at::zeros({3}, lopt);  // total, non-finite xa, non-finite xb
  launch_nonfinite(xa, info.data_ptr<int64_t>() + 1, stream);
  launch_nonfinite(xb, info.data_ptr<int64_t>() + 2, stream);

  at::Tensor slot_counts = at::empty({num_slots}, xa.options().dtype(at::kInt));
  at::Tensor slot_prefix = at::empty({num_slots}, xa.options().dtype(at::kInt));
  at::Tensor hits = at::empty({NA}, lopt);
  at::Tensor kept = at::empty({NA}, lopt);
  at::Tensor incl;
  at::Tensor sqa, sqb;
  // Screen error bounds (see radius_edges.cuh): TF32 operand rounding + fp32 accumulation.
  const float eps_tc =
      static_cast<float>(1.5 * std::ldexp(1.0, -10) +
                         static_cast<double>(D + 8) * std::ldexp(1.0, -23));
  const float eps_acc = static_cast<float>(static_cast<double>(D + 8) * std::ldexp(1.0, -23));
  const bool vec4 = (D % 4 == 0) && aligned16(xa.data_ptr()) && aligned16(xb.data_ptr());

  if (NA > 0) {
    if constexpr (kTc) {
      sqa = at::empty({NA}, xa.options());
      sqb = at::empty({std::max<int64_t>(NB, 1)}, xa.options());
      sqnorm_kernel<<<grid_for(NA, 8), 256, 0, stream>>>(xa.data_ptr<float>(), NA, D,
                                                         sqa.data_ptr<float>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
      if (NB > 0) {
        sqnorm_kernel<<<grid_for(NB, 8), 256, 0, stream>>>(xb.data_ptr<float>(), NB, D,
                                                           sqb.data_ptr<float>());
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      }
      if (total_blocks > 0) {
        auto kfn = vec4 ? radius_tc_kernel<false, true> : radius_tc_kernel<false, false>;
        allow_dynamic_smem(kfn, kRadiusTcSmem);
        kfn<<<static_cast<unsigned>(total_blocks), 256, kRadiusTcSmem, stream>>>(
            xa.data_ptr<float>(), xb.data_ptr<float>(), sqa.data_ptr<float>(),
            sqb.data_ptr<float>(), M, D, r2, eps_tc, eps_acc, slot_counts.data_ptr<int>(),
            nullptr, nullptr, nullptr, k, nullptr, nullptr, nullptr);
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      }
    } else {
      radius_scan_kernel<false, T><<<grid_for(NA, 8), 256, 0, stream>>>(
          xa.data_ptr<T>(), NB > 0 ? xb.data_ptr<T>() : nullptr, M, NA, D, r2,
          slot_counts.data_ptr<int>(), nullptr, nullptr, k, nullptr, nullptr, nullptr);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
    radius_row_kernel<<<grid_for(NA, 256), 256, 0, stream>>>(
        slot_counts.data_ptr<int>(), slot_prefix.data_ptr<int>(), M, NA, k,
        hits.data_ptr<int64_t>(), kept.data_ptr<int64_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    incl = at::cumsum(kept, 0);
  }
  const int64_t total = sync_and_allocate(
      info, NA > 0 ? incl.data_ptr<int64_t>() + (NA - 1) : nullptr, max_edges, xa, src, dst,
      dist);
  if (total == 0) return;

  if constexpr (kTc) {
    if (total_blocks > 0) {
      auto kfn = vec4 ? radius_tc_kernel<true, true> : radius_tc_kernel<true, false>;
      allow_dynamic_smem(kfn, kRadiusTcSmem);
      kfn<<<static_cast<unsigned>(total_blocks), 256, kRadiusTcSmem, stream>>>(
          xa.data_ptr<float>(), xb.data_ptr<float>(), sqa.data_ptr<float>(),
          sqb.data_ptr<float>(), M, D, r2, eps_tc, eps_acc, nullptr,
          slot_prefix.data_ptr<int>(), hits.data_ptr<int64_t>(), incl.data_ptr<int64_t>(), k,
          src.data_ptr<int64_t>(), dst.data_ptr<int64_t>(), dist.data_ptr<float>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
  } else {
    radius_scan_kernel<true, T><<<grid_for(NA, 8), 256, 0, stream>>>(
        xa.data_ptr<T>(), xb.data_ptr<T>(), M, NA, D, r2, nullptr, hits.data_ptr<int64_t>(),
        incl.data_ptr<int64_t>(), k, src.data_ptr<int64_t>(), dst.data_ptr<int64_t>(),
        dist.data_ptr<T>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  if (k > 0 && max_nb > 0)
    launch_select<T>(xa, xb, M, NA, D, r2, hits, incl, k, max_nb, src, dst, dist, stream);
}

// ---- variant "new" (float) ------------------------------------------------------------------

// Run-time options, read once per process:
//   ESWN_RADIUS_VARIANT     "new" (default) or "old" (the WMMA count + fill kernels)
//   ESWN_RADIUS_MASK_BYTES  bitmask budget of the new variant in bytes (default 32 MiB);
//                           rows past it are recomputed by a second screen, 0 = always
//   ESWN_RADIUS_FILL        "warp" (default: radius_mask_fill_kernel) or "block"
//                           (radius_mask_fill_block_kernel where it applies, VEC4 rows of
//                           D <= 256). On the H100 (2026-12-24) the block fill was bit-identical
//                           and memcheck-clean but slower, 193.5 against 149.8 us at B = 8,
//                           N = M = 4096, D = 240: the warp fill stays the default
struct RadiusOptions {
  bool use_old = false;
  bool block_fill = false;
  int64_t mask_bytes = int64_t{32} << 20;
  std::string error;
};

const RadiusOptions& radius_options() {
  static const RadiusOptions opts = [] {
    RadiusOptions o;
    // a two-way choice: unset, empty or `dflt` keeps false, `alt` sets it, anything else errs
    auto choice = [&o](const char* name, const char* dflt, const char* alt, bool& flag) {
      const char* v = std::getenv(name);
      if (!v) return;
      const std::string s(v);
      if (s == alt)
        flag = true;
      else if (!s.empty() && s != dflt)
        o.error = std::string(name) + " must be '" + dflt + "' or '" + alt + "', got '" + s + "'";
    };
    choice("ESWN_RADIUS_VARIANT", "new", "old", o.use_old);
    choice("ESWN_RADIUS_FILL", "warp", "block", o.block_fill);
    const EnvCount mask = env_count("ESWN_RADIUS_MASK_BYTES");  // empty reads as unset
    if (!mask.ok)
      o.error = "ESWN_RADIUS_MASK_BYTES must be a byte count >= 0, got '" + mask.text + "'";
    else if (mask.set)
      o.mask_bytes = mask.value;
    return o;
  }();
  return opts;
}

// Screen margin constants (derivation: radius_edges.cuh). u = 2^-24 (fp32 rounding); ut = 2^-10:
// the operands reach the tensor cores as raw fp32 bits, and whether the hardware truncates them
// to tf32 (the top 19 bits), rounds them or keeps them, |x - x'| < 2^-10 |x|.
ScreenConsts screen_consts(int64_t D, float r2) {
  const double u = std::ldexp(1.0, -24);
  const double ut = std::ldexp(1.0, -10);
  const double slack = 1.0 + std::ldexp(1.0, -4);
  const double L = static_cast<double>(ceil_div(D, 32) + 5);  // fma chain + xor tree
  const double inf = std::numeric_limits<double>::infinity();
  const double nu = (L + 2) * u;
  const double gam = nu < 0.25 ? nu / (1.0 - nu) : inf;  // huge D: everything is band
  const double t2 = (1 + ut) * (1 + ut);
  const double eps_d = (t2 - 1) + t2 * static_cast<double>(D + 8) * std::ldexp(1.0, -22);
  ScreenConsts c;
  c.r2 = r2;
  c.cd = static_cast<float>(slack * 2 * eps_d);
  c.cl = static_cast<float>(slack * (gam + 8 * u));
  c.cab1 = static_cast<float>(slack * std::ldexp(1.0, -125) * std::sqrt(static_cast<double>(D)) *
                              1.01);
  const double cab0 = slack * std::ldexp(1.0, -125) * static_cast<double>(2 * D + 16);
  c.k0 = static_cast<float>(static_cast<double>(c.cl) * static_cast<double>(r2) + cab0);
  return c;
}

// What the screen needs of the features alone: squared norms and the non-finite flags in
// info = [0 (the edge total is read from the scan: sync_and_allocate), non-finite xa,
// non-finite xb]. Launched before the offsets are on the host.
struct ScreenNorms {
  at::Tensor info, sqa, sqb;
};

ScreenNorms screen_norms(const at::Tensor& xa, const at::Tensor& xb) {
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  const int64_t NA = xa.size(0), NB = xb.size(0), D = xa.size(1);
  ScreenNorms N;
  // zeroed by a memset, not at::zeros' fill kernel (~host time before the first kernel)
  N.info = at::empty({3}, xa.options().dtype(at::kLong));
  C10_CUDA_CHECK(cudaMemsetAsync(N.info.data_ptr<int64_t>(), 0, 3 * sizeof(int64_t), stream));
  N.sqa = at::empty({std::max<int64_t>(NA, 1)}, xa.options());
  N.sqb = at::empty({std::max<int64_t>(NB, 1)}, xa.options());
  if (NA > 0) {
    sqnorm_flag_kernel<<<grid_for(NA, 8), 256, 0, stream>>>(
        xa.data_ptr<float>(), NA, D, N.sqa.data_ptr<float>(), N.info.data_ptr<int64_t>() + 1);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  if (NB > 0) {
    sqnorm_flag_kernel<<<grid_for(NB, 8), 256, 0, stream>>>(
        xb.data_ptr<float>(), NB, D, N.sqb.data_ptr<float>(), N.info.data_ptr<int64_t>() + 2);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  return N;
}

void radius_screen_float(const at::Tensor& xa, const at::Tensor& xb,
                         const std::vector<int64_t>& pa, const std::vector<int64_t>& pb, double r,
                         int64_t k, int64_t max_edges, int64_t mask_budget,
                         const ScreenNorms& norms, at::Tensor& src, at::Tensor& dst,
                         at::Tensor& dist) {
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  const int64_t B = static_cast<int64_t>(pa.size()) - 1;
  const int64_t NA = xa.size(0);
  const int64_t NB = xb.size(0);
  const int64_t D = xa.size(1);
  const auto dev = xa.device();
  const auto lopt = xa.options().dtype(at::kLong);

  // tiles of kSBM x kSBN, slot = (row, column tile)
  const MetaPlan P = plan_meta(pa, pb, kSBM, kSBN);
  const int64_t max_nb = P.max_nb;
  const int64_t* m_blk = P.blk();
  const int64_t* m_slot = P.slot();
  const int64_t* m_tc = P.tc();
  const int64_t total_blocks = m_blk[B];
  const int64_t num_slots = m_slot[B];

  // Bitmask coverage: rows [0, n_cov) keep their slots' words (4 per slot), the largest row
  // prefix whose words fit the budget. Rows' slot ranges increase with the row, so the covered
  // slots are exactly [0, cov_slots).
  const int64_t budget_slots = std::max<int64_t>(mask_budget, 0) / 16;
  int64_t n_cov = NA, cov_slots = num_slots, blk_begin = total_blocks;
  for (int64_t b = 0; b < B; ++b) {
    if (m_slot[b + 1] <= budget_slots) continue;
    // m_slot[b] <= budget_slots < m_slot[b + 1], so this pair has rows and tc >= 1
    const int64_t rows = (budget_slots - m_slot[b]) / m_tc[b];  // < its row count
    n_cov = pa[b] + rows;
    cov_slots = m_slot[b] + rows * m_tc[b];
    blk_begin = m_blk[b] + (rows / kSBM) * m_tc[b];  // first tile holding an uncovered row
    break;
  }

  at::Tensor meta_d;
  const RadiusMeta M = upload_meta(P, dev, meta_d);

  const float r2 = static_cast<float>(r * r);
  const ScreenConsts sc = screen_consts(D, r2);
  const bool vec4 = (D % 4 == 0) && aligned16(xa.data_ptr()) && aligned16(xb.data_ptr());
  const at::Tensor& info = norms.info;
  const at::Tensor& sqa = norms.sqa;
  const at::Tensor& sqb = norms.sqb;

  at::Tensor slot_cp = at::empty({std::max<int64_t>(num_slots, 1)}, xa.options().dtype(at::kInt));
  at::Tensor mask = at::empty({std::max<int64_t>(4 * cov_slots, 4)}, xa.options().dtype(at::kInt));
  at::Tensor hits = at::empty({std::max<int64_t>(NA, 1)}, lopt);
  at::Tensor kept = at::empty({std::max<int64_t>(NA, 1)}, lopt);
  at::Tensor incl;
  uint32_t* mask_p = reinterpret_cast<uint32_t*>(mask.data_ptr<int>());

  auto set_attrs = [](auto kfn) { allow_dynamic_smem(kfn, kScreenSmem, /*max_carveout=*/true); };

  if (NA > 0) {
    if (total_blocks > 0) {
      auto kfn = vec4 ? radius_screen_kernel<false, true> : radius_screen_kernel<false, false>;
      set_attrs(kfn);
      kfn<<<static_cast<unsigned>(total_blocks), kSThreads, kScreenSmem, stream>>>(
          xa.data_ptr<float>(), xb.data_ptr<float>(), sqa.data_ptr<float>(),
          sqb.data_ptr<float>(), M, D, sc, n_cov, 0, slot_cp.data_ptr<int>(), mask_p, nullptr,
          nullptr, nullptr, k, nullptr, nullptr, nullptr);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
    radius_row_inplace_kernel<<<grid_for(NA, 8), 256, 0, stream>>>(
        slot_cp.data_ptr<int>(), M, NA, k, hits.data_ptr<int64_t>(), kept.data_ptr<int64_t>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    incl = at::cumsum(kept.narrow(0, 0, NA), 0);
  }
  const int64_t total = sync_and_allocate(
      info, NA > 0 ? incl.data_ptr<int64_t>() + (NA - 1) : nullptr, max_edges, xa, src, dst,
      dist);
  if (total == 0) return;

  if (n_cov > 0) {
    if (vec4 && D <= 32 * kMFK && radius_options().block_fill) {
      allow_dynamic_smem(radius_mask_fill_block_kernel, kMBSmem);
      radius_mask_fill_block_kernel<<<grid_for(n_cov, kMFWarps), kMFWarps * 32, kMBSmem,
                                      stream>>>(
          xa.data_ptr<float>(), xb.data_ptr<float>(), M, n_cov, D, mask_p,
          hits.data_ptr<int64_t>(), incl.data_ptr<int64_t>(), k, src.data_ptr<int64_t>(),
          dst.data_ptr<int64_t>(), dist.data_ptr<float>());
    } else {
      auto kfn = vec4 ? radius_mask_fill_kernel<true> : radius_mask_fill_kernel<false>;
      kfn<<<grid_for(n_cov, kMFWarps), kMFWarps * 32, 0, stream>>>(
          xa.data_ptr<float>(), xb.data_ptr<float>(), M, n_cov, D, mask_p,
          hits.data_ptr<int64_t>(), incl.data_ptr<int64_t>(), k, src.data_ptr<int64_t>(),
          dst.data_ptr<int64_t>(), dist.data_ptr<float>());
    }
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  if (n_cov < NA && blk_begin < total_blocks) {
    auto kfn = vec4 ? radius_screen_kernel<true, true> : radius_screen_kernel<true, false>;
    set_attrs(kfn);
    kfn<<<static_cast<unsigned>(total_blocks - blk_begin), kSThreads, kScreenSmem, stream>>>(
        xa.data_ptr<float>(), xb.data_ptr<float>(), sqa.data_ptr<float>(),
        sqb.data_ptr<float>(), M, D, sc, n_cov, blk_begin, nullptr, nullptr,
        slot_cp.data_ptr<int>(), hits.data_ptr<int64_t>(), incl.data_ptr<int64_t>(), k,
        src.data_ptr<int64_t>(), dst.data_ptr<int64_t>(), dist.data_ptr<float>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  if (k > 0 && max_nb > 0)
    launch_select<float>(xa, xb, M, NA, D, r2, hits, incl, k, max_nb, src, dst, dist, stream);
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> radius_edges_cuda(
    const at::Tensor& xa_in, const at::Tensor& xb_in, const at::Tensor& ptr_a,
    const at::Tensor& ptr_b, double r, int64_t max_neighbors, int64_t max_edges) {
  check_feature_tensor(xa_in, "xa", 2, 2);
  check_feature_tensor(xb_in, "xb", 2, 2);
  check_cuda_tensor(xa_in, "xa");
  check_same_device(xa_in, "xa", xb_in, "xb");
  TORCH_CHECK_TYPE(xa_in.scalar_type() == xb_in.scalar_type(),
                   "xa and xb must have the same dtype, got ", xa_in.scalar_type(), " and ",
                   xb_in.scalar_type());
  TORCH_CHECK_VALUE(xa_in.size(1) == xb_in.size(1), "xa and xb must have the same number of ",
                    "columns D, got ", xa_in.size(1), " and ", xb_in.size(1));
  TORCH_CHECK_VALUE(r >= 0, "r must be >= 0 and not NaN, got r=", r);
  TORCH_CHECK_VALUE(max_neighbors >= -1, "max_neighbors must be >= 0 (or -1 for None), got ",
                    max_neighbors);
  TORCH_CHECK_VALUE(max_edges >= -1, "max_edges must be >= 0 (or -1 for None), got ", max_edges);
  const RadiusOptions& opts = radius_options();
  TORCH_CHECK_VALUE(opts.error.empty(), opts.error);
  c10::cuda::CUDAGuard guard(xa_in.device());
  OffsetsCopy offsets(ptr_a, ptr_b);  // enqueued; read below

  const bool is_double = xa_in.scalar_type() == at::kDouble;
  const auto ct = is_double ? at::kDouble : at::kFloat;
  at::Tensor xa = xa_in.to(ct).contiguous();
  at::Tensor xb = xb_in.to(ct).contiguous();
  // new screen: 32-bit tile offsets
  const bool screen = !is_double && !opts.use_old && xa.size(1) < (int64_t{1} << 24);
  ScreenNorms norms;
  if (screen) norms = screen_norms(xa, xb);  // runs on the GPU while the host plans

  std::vector<int64_t> pa, pb;
  offsets.finish(pa, pb);
  TORCH_CHECK_VALUE(pa.size() == pb.size(), "ptr_a and ptr_b must have the same length (B+1), ",
                    "got ", pa.size(), " and ", pb.size());
  check_offsets(pa, "ptr_a", xa_in.size(0), "xa");
  check_offsets(pb, "ptr_b", xb_in.size(0), "xb");

  at::Tensor src, dst, dist;
  if (is_double)
    radius_impl<double>(xa, xb, pa, pb, r, max_neighbors, max_edges, src, dst, dist);
  else if (!screen)
    radius_impl<float>(xa, xb, pa, pb, r, max_neighbors, max_edges, src, dst, dist);
  else
    radius_screen_float(xa, xb, pa, pb, r, max_neighbors, max_edges, opts.mask_bytes, norms, src,
                        dst, dist);
  if (dist.scalar_type() != xa_in.scalar_type()) dist = dist.to(xa_in.scalar_type());
  return {src, dst, dist};
}

std::tuple<at::Tensor, at::Tensor> radius_edges_backward_cuda(
    const at::Tensor& grad_in, const at::Tensor& xa_in, const at::Tensor& xb_in,
    const at::Tensor& src_in, const at::Tensor& dst_in, const at::Tensor& dist_in) {
  check_feature_tensor(grad_in, "grad_dist", 1, 1);
  check_feature_tensor(xa_in, "xa", 2, 2);
  check_feature_tensor(xb_in, "xb", 2, 2);
  check_feature_tensor(dist_in, "dist", 1, 1);
  check_cuda_tensor(xa_in, "xa");
  check_same_device(xa_in, "xa", xb_in, "xb");
  check_same_device(xa_in, "xa", grad_in, "grad_dist");
  check_same_device(xa_in, "xa", src_in, "src");
  check_same_device(xa_in, "xa", dst_in, "dst");
  check_same_device(xa_in, "xa", dist_in, "dist");
  const auto st = xa_in.scalar_type();
  TORCH_CHECK_TYPE(xb_in.scalar_type() == st && grad_in.scalar_type() == st &&
                       dist_in.scalar_type() == st,
                   "grad_dist, xa, xb and dist must have the same dtype");
  TORCH_CHECK_TYPE(src_in.scalar_type() == at::kLong && dst_in.scalar_type() == at::kLong,
                   "src and dst must be int64");
  TORCH_CHECK_VALUE(xa_in.size(1) == xb_in.size(1), "xa and xb must have the same D");
  const int64_t E = src_in.numel();
  TORCH_CHECK_VALUE(src_in.dim() == 1 && dst_in.numel() == E && dist_in.numel() == E &&
                        grad_in.numel() == E,
                    "src, dst, dist and grad_dist must be 1-D of the same length, got ",
                    src_in.sizes(), ", ", dst_in.sizes(), ", ", dist_in.sizes(), ", ",
                    grad_in.sizes());
  c10::cuda::CUDAGuard guard(xa_in.device());
  cudaStream_t stream = at::cuda::getCurrentCUDAStream();
  auto g = grad_in.contiguous();
  auto xa = xa_in.contiguous();
  auto xb = xb_in.contiguous();
  auto src = src_in.contiguous();
  auto dst = dst_in.contiguous();
  auto dist = dist_in.contiguous();
  const int64_t NA = xa.size(0), NB = xb.size(0), D = xa.size(1);
  if (E == 0 || D == 0) return {at::zeros_like(xa), at::zeros_like(xb)};
  auto gxa = at::empty_like(xa);
  auto gxb = at::empty_like(xb);
  auto sorted = at::sort(dst, /*stable=*/true, /*dim=*/0, /*descending=*/false);
  at::Tensor sorted_dst = std::get<0>(sorted).contiguous();
  at::Tensor order = std::get<1>(sorted).contiguous();
  ESWN_DISPATCH_FEATURES(st, "radius_edges_backward_cuda", [&] {
    if (NA > 0) {  // xa: the edges are sorted by src
      radius_backward_side_kernel<scalar_t><<<grid_for(NA, 8), 256, 0, stream>>>(
          g.data_ptr<scalar_t>(), xa.data_ptr<scalar_t>(), xb.data_ptr<scalar_t>(),
          src.data_ptr<int64_t>(), nullptr, dst.data_ptr<int64_t>(), dist.data_ptr<scalar_t>(),
          gxa.data_ptr<scalar_t>(), NA, NB, E, D);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
    if (NB > 0) {  // xb: through the stable sort by dst
      radius_backward_side_kernel<scalar_t><<<grid_for(NB, 8), 256, 0, stream>>>(
          g.data_ptr<scalar_t>(), xb.data_ptr<scalar_t>(), xa.data_ptr<scalar_t>(),
          sorted_dst.data_ptr<int64_t>(), order.data_ptr<int64_t>(), src.data_ptr<int64_t>(),
          dist.data_ptr<scalar_t>(), gxb.data_ptr<scalar_t>(), NB, NA, E, D);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
  });
  return {gxa, gxb};
}

}  // namespace
}  // namespace cuda

TORCH_LIBRARY_IMPL(eswn_ops, CUDA, m) {
  m.impl("radius_edges", &cuda::radius_edges_cuda);
  m.impl("radius_edges_backward", &cuda::radius_edges_backward_cuda);
}

}  // namespace eswn_ops
