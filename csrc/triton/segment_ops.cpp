// The forward segment ops of the Triton backend, host path in C++ (segment_ops.h).
//
// Each function plans exactly what its Python op body launches (same kernel, arguments in the
// kernel's order, constexprs, warps, grid); eswn_ops/triton/_native.py registers a kernel only
// after comparing that plan with the Python launch, and tests/test_triton_native.py compares
// the two plans over many shapes on the CPU. Anything but the plain case (non-contiguous or
// mismatched inputs, empty sizes, another device) is left to the Python path (kNotHandled),
// which raises the errors and handles the edge cases.
#include "triton/segment_ops.h"

#include <ATen/ops/empty.h>

#include <map>
#include <mutex>

#include "triton/launch.h"

namespace eswn_ops {
namespace triton_native {
namespace {

std::mutex config_mutex;
std::map<std::string, SegConfig>& configs() {
  static auto* m = new std::map<std::string, SegConfig>();
  return *m;
}

bool get_config(const std::string& name, SegConfig* out) {
  std::lock_guard<std::mutex> lock(config_mutex);
  auto it = configs().find(name);
  if (it == configs().end()) return false;
  *out = it->second;
  return true;
}

int64_t cdiv(int64_t a, int64_t b) { return (a + b - 1) / b; }

int64_t pow2(int64_t n) {
  int64_t p = 1;
  while (p < n) p <<= 1;
  return p;
}

// _utils.block_c: the channel block, next power of two of c capped at cap
int64_t block_c(int64_t c, int64_t cap) {
  return std::max<int64_t>(1, std::min(pow2(std::max<int64_t>(c, 1)), cap));
}

// _utils.fits_int32: the product of the extents (each at least 1) below 2**31
bool fits_int32(int64_t a, int64_t b) {
  const int64_t lim = int64_t(1) << 31;
  a = std::max<int64_t>(a, 1);
  b = std::max<int64_t>(b, 1);
  return a < lim && b < lim && a * b < lim;
}

struct Tile {
  int64_t segs, rows, cols, num_warps;
};

// _utils.seg_tile for concrete sizes (S > 0)
Tile seg_tile(const SegConfig& cfg, int64_t C, int64_t E, int64_t S, int64_t min_c) {
  const int64_t bc = std::max(min_c, block_c(C, cfg.max_c));
  const double avg = std::max(static_cast<double>(E) / static_cast<double>(S), 1.0);
  int64_t br = pow2(static_cast<int64_t>(avg * cfg.row_factor + 0.999));
  br = std::max(cfg.min_r, std::min(br, cfg.max_r));
  int64_t segs = std::max<int64_t>(1, std::min(cfg.max_segs, cfg.budget / (br * bc)));
  int64_t p = 1;
  while (p * 2 <= segs) p *= 2;  // the largest power of two <= segs
  segs = p;
  while (segs > 1 && cdiv(S, segs) < cfg.min_programs) segs /= 2;
  return {segs, br, bc, cfg.num_warps};
}

bool is_float(const at::Tensor& t) {
  const auto s = t.scalar_type();
  return s == at::kFloat || s == at::kDouble || s == at::kHalf || s == at::kBFloat16;
}

bool is_index(const at::Tensor& t, const at::Device& dev) {
  const auto s = t.scalar_type();
  return (s == at::kInt || s == at::kLong) && t.dim() == 1 && t.is_contiguous() &&
         t.device() == dev;
}

// the inputs every segment op shares, in the plain case; fills S and E
bool plain_segments(const at::Tensor& x, const at::Tensor& ptr,
                    const std::optional<at::Tensor>& perm, bool launch, int64_t* S,
                    int64_t* E) {
  if (!x.defined() || !ptr.defined() || (launch && !x.is_cuda())) return false;
  if (x.dim() != 2 || !is_float(x) || !x.is_contiguous()) return false;
  const at::Device dev = x.device();
  if (!is_index(ptr, dev) || ptr.numel() < 2) return false;
  *E = x.size(0);
  *S = ptr.numel() - 1;
  if (perm.has_value() && (!is_index(*perm, dev) || perm->numel() != *E)) return false;
  return *E > 0 && x.size(1) > 0;
}

// plan only (launch false), or look the planned kernel up, and on a hit allocate the output
// (options, shape) and the int64 arg output (s_arg >= 0), bind them to their slots and launch:
// kLaunched with the outputs on a hit, the plan on a miss, kNotHandled for a refused key (the
// Python path serves it)
Result with_outputs(Launch& l, bool launch, at::IntArrayRef shape, const at::TensorOptions& opt,
                    int s_out, int s_arg) {
  Result r;
  const Launch::Found f = launch ? l.find() : Launch::Found::kMissing;
  if (f == Launch::Found::kRefused) return r;
  if (f == Launch::Found::kMissing) {
    r.kind = Result::kMiss;
    r.check = l.check();
    return r;
  }
  r.kind = Result::kLaunched;
  at::Tensor out = at::empty(shape, opt);
  l.bind(s_out, out);
  r.outputs.push_back(out);
  if (s_arg >= 0) {
    at::Tensor arg = at::empty(shape, opt.dtype(at::kLong));
    l.bind(s_arg, arg);
    r.outputs.push_back(arg);
  }
  l.launch();
  return r;
}

// the CONFIG entry of op for this grouping: "<op>/<prefix>src" or "<op>/<prefix>perm"
std::string grouping(const char* op, const std::optional<at::Tensor>& perm,
                     const char* prefix = "") {
  return std::string(op) + "/" + prefix + (perm.has_value() ? "perm" : "src");
}

// the segment kernels' ptr and perm arguments (ptr stands in for perm without one: the kernel
// does not read it, HAS_PERM being false), as _utils.segment_index_args passes them
void index_args(Launch& l, const at::Tensor& ptr, const std::optional<at::Tensor>& perm) {
  l.tensor(ptr);
  l.tensor(perm.has_value() ? *perm : ptr);
}

// SEGS, BLOCK_R, BLOCK_C: the tile constexprs every v2 segment kernel ends with (before any
// op-specific ones)
void tile_constants(Launch& l, const Tile& t) {
  l.constant("SEGS", t.segs);
  l.constant("BLOCK_R", t.rows);
  l.constant("BLOCK_C", t.cols);
}

// the warps and the grid (cdiv(S, SEGS), cdiv(C, BLOCK_C)) of a v2 segment kernel
void tile_launch(Launch& l, const Tile& t, int64_t S, int64_t C) {
  l.warps(static_cast<int>(t.num_warps));
  l.grid(cdiv(S, t.segs), cdiv(C, t.cols));
}

}  // namespace

void set_config(const std::string& name, const SegConfig& cfg) {
  TORCH_CHECK(cfg.budget > 0 && cfg.min_r > 0 && cfg.max_r >= cfg.min_r && cfg.max_segs > 0 &&
                  cfg.num_warps > 0 && cfg.max_c > 0 && cfg.min_programs >= 0 &&
                  cfg.default_r > 0 && cfg.block_k > 0 && cfg.row_factor > 0,
              "eswn_ops: bad Triton tile settings for ", name);
  std::lock_guard<std::mutex> lock(config_mutex);
  configs()[name] = cfg;
}

Result segment_max(const at::Tensor& x, const at::Tensor& ptr,
                   const std::optional<at::Tensor>& perm, bool launch) {
  int64_t S = 0, E = 0;
  SegConfig cfg;
  if (!plain_segments(x, ptr, perm, launch, &S, &E) ||
      !get_config(grouping("segment_max", perm), &cfg))
    return {};
  const int64_t C = x.size(1);
  const bool has_perm = perm.has_value();
  const Tile t = seg_tile(cfg, C, E, S, 1);
  const bool idx64 = !(fits_int32(E, C) && fits_int32(S + 1, C));
  Launch l("_segment_max_fwd", x.device().index());
  l.tensor(x);
  index_args(l, ptr, perm);
  const int s_out = l.output(x.scalar_type());
  const int s_arg = l.output(at::kLong);
  l.integer(S);
  l.integer(E);
  l.constant("C", C);
  l.flag("HAS_PERM", has_perm);
  l.flag("IDX64", idx64);
  tile_constants(l, t);
  tile_launch(l, t, S, C);
  return with_outputs(l, launch, {S, C}, x.options(), s_out, s_arg);
}

Result linear_segment_max(const at::Tensor& x, const at::Tensor& weight, const at::Tensor& bias,
                          const at::Tensor& ptr, const std::optional<at::Tensor>& perm,
                          bool launch) {
  int64_t S = 0, E = 0;
  SegConfig cfg;
  if (!plain_segments(x, ptr, perm, launch, &S, &E) ||
      !get_config(grouping("linear_segment_max", perm), &cfg))
    return {};
  const int64_t CIN = x.size(1);
  if (!weight.defined() || !bias.defined() || weight.dim() != 2 || bias.dim() != 1 ||
      weight.scalar_type() != x.scalar_type() || bias.scalar_type() != x.scalar_type() ||
      weight.device() != x.device() || bias.device() != x.device() ||
      !weight.is_contiguous() || !bias.is_contiguous() || weight.size(1) != CIN ||
      bias.size(0) != weight.size(0) || weight.size(0) == 0)
    return {};
  const int64_t CMID = weight.size(0);
  const bool has_perm = perm.has_value();
  Tile t = seg_tile(cfg, CMID, E, S, 16);
  if (t.segs * t.rows < 16) t.segs = cdiv(16, t.rows);  // tl.dot needs M >= 16
  const int64_t bk = std::max<int64_t>(16, std::min(pow2(CIN), cfg.block_k));
  const bool idx64 = !(fits_int32(E, CIN) && fits_int32(S + 1, CMID));
  Launch l("_lsm_fwd", x.device().index());
  l.tensor(x);
  l.tensor(weight);
  l.tensor(bias);
  index_args(l, ptr, perm);
  const int s_out = l.output(x.scalar_type());
  const int s_arg = l.output(at::kLong);
  l.integer(S);
  l.integer(E);
  l.constant("CIN", CIN);
  l.constant("CMID", CMID);
  l.flag("HAS_PERM", has_perm);
  l.flag("IS_F64", x.scalar_type() == at::kDouble);
  l.flag("IDX64", idx64);
  tile_constants(l, t);
  l.constant("BLOCK_K", bk);
  l.text("DOT", cfg.dot);
  tile_launch(l, t, S, CMID);
  return with_outputs(l, launch, {S, CMID}, x.options(), s_out, s_arg);
}

namespace {

// segment_mean_gather and segment_softmax: an x-shaped output after x, the same arguments
// otherwise
Result rowwise(const std::string& config, const char* kernel, const at::Tensor& x,
               const at::Tensor& ptr, const std::optional<at::Tensor>& perm, const bool* log,
               bool launch) {
  int64_t S = 0, E = 0;
  SegConfig cfg;
  if (!plain_segments(x, ptr, perm, launch, &S, &E) || !get_config(config, &cfg)) return {};
  const int64_t C = x.size(1);
  const Tile t = seg_tile(cfg, C, E, S, 1);
  Launch l(kernel, x.device().index());
  l.tensor(x);
  index_args(l, ptr, perm);
  const int s_out = l.output(x.scalar_type());
  l.integer(S);
  l.integer(E);
  l.constant("C", C);
  l.flag("HAS_PERM", perm.has_value());
  if (log != nullptr) l.flag("LOG", *log);
  l.flag("IS_F64", x.scalar_type() == at::kDouble);
  l.flag("IDX64", !fits_int32(E, C));
  tile_constants(l, t);
  tile_launch(l, t, S, C);
  return with_outputs(l, launch, {E, C}, x.options(), s_out, -1);
}

}  // namespace

Result segment_mean_gather(const at::Tensor& x, const at::Tensor& ptr,
                           const std::optional<at::Tensor>& perm, bool launch) {
  return rowwise(grouping("segment_mean_gather", perm), "_mean_gather_kernel", x, ptr, perm, nullptr,
                 launch);
}

Result segment_softmax(const at::Tensor& x, const at::Tensor& ptr,
                       const std::optional<at::Tensor>& perm, bool log, bool launch) {
  return rowwise(grouping("segment_softmax", perm), "_softmax_fwd", x, ptr, perm, &log, launch);
}

}  // namespace triton_native
}  // namespace eswn_ops
