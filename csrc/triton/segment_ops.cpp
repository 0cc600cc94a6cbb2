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
#include <ATen/ops/zeros.h>

#include <initializer_list>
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

// _utils.block_rows: rows per tile so that BLOCK_R * BLOCK_C stays near budget
int64_t block_rows(int64_t bc, int64_t budget, int64_t cap) {
  const int64_t r = std::max<int64_t>(1, budget / std::max<int64_t>(bc, 1));
  return std::max<int64_t>(1, std::min(pow2(r), cap));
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

// plan only (launch false), or look the planned kernels up: kLaunched when every one is
// registered (the caller allocates the outputs and launches), the plans on a miss (one per
// line), kNotHandled where any was refused (the Python path serves it)
Result finish(std::initializer_list<Launch*> launches, bool launch) {
  Result r;
  bool missing = !launch;
  if (launch) {
    for (Launch* l : launches) {
      const Launch::Found f = l->find();
      if (f == Launch::Found::kRefused) return r;
      missing = missing || f == Launch::Found::kMissing;
    }
  }
  if (!missing) {
    r.kind = Result::kLaunched;
    return r;
  }
  r.kind = Result::kMiss;
  for (Launch* l : launches) {
    if (!r.check.empty()) r.check += '\n';
    r.check += l->check();
  }
  return r;
}

// finish(), and on a hit: the output (options, shape) and the int64 arg output (s_arg >= 0)
// allocated, bound to their slots and the kernel launched
Result with_outputs(Launch& l, bool launch, at::IntArrayRef shape, const at::TensorOptions& opt,
                    int s_out, int s_arg, bool zero = false) {
  Result r = finish({&l}, launch);
  if (r.kind != Result::kLaunched) return r;
  at::Tensor out = zero ? at::zeros(shape, opt) : at::empty(shape, opt);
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

// segment_mean_gather, segment_softmax and its backward: an x-shaped output after the
// inputs (x; or grad_out and out), the same arguments otherwise
Result rowwise(const std::string& config, const char* kernel,
               std::initializer_list<const at::Tensor*> inputs, const at::Tensor& x,
               const at::Tensor& ptr, const std::optional<at::Tensor>& perm, const bool* log,
               bool launch) {
  int64_t S = 0, E = 0;
  SegConfig cfg;
  if (!plain_segments(x, ptr, perm, launch, &S, &E) || !get_config(config, &cfg)) return {};
  const int64_t C = x.size(1);
  const Tile t = seg_tile(cfg, C, E, S, 1);
  Launch l(kernel, x.device().index());
  for (const at::Tensor* in : inputs) l.tensor(*in);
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

Result segment_max_backward(const at::Tensor& grad_out, const at::Tensor& arg, int64_t num_rows,
                            bool launch) {
  if (!grad_out.defined() || !arg.defined() || (launch && !grad_out.is_cuda())) return {};
  if (grad_out.dim() != 2 || !is_float(grad_out) || !grad_out.is_contiguous()) return {};
  if (arg.scalar_type() != at::kLong || !arg.is_contiguous() || arg.sizes() != grad_out.sizes() ||
      arg.device() != grad_out.device())
    return {};
  const int64_t S = grad_out.size(0), C = grad_out.size(1);
  if (S == 0 || C == 0 || num_rows <= 0) return {};
  const int64_t bc = block_c(C, 128);
  const int64_t bs = block_rows(bc, 4096, 128);
  Launch l("_segment_max_bwd", grad_out.device().index());
  l.tensor(grad_out);
  l.tensor(arg);
  const int s_gx = l.output(grad_out.scalar_type());
  l.integer(S);
  l.integer(C);
  l.integer(num_rows);
  l.constant("BLOCK_S", bs);
  l.constant("BLOCK_C", bc);
  l.warps(4);
  l.grid(cdiv(S, bs), cdiv(C, bc));
  return with_outputs(l, launch, {num_rows, C}, grad_out.options(), s_gx, -1, /*zero=*/true);
}

Result segment_softmax_backward(const at::Tensor& grad_out, const at::Tensor& out,
                                const at::Tensor& ptr, const std::optional<at::Tensor>& perm,
                                bool log, bool launch) {
  if (!grad_out.defined() || !out.defined() || grad_out.scalar_type() != out.scalar_type() ||
      grad_out.sizes() != out.sizes() || !grad_out.is_contiguous() ||
      grad_out.device() != out.device())
    return {};
  return rowwise(grouping("segment_softmax", perm, "bwd_"), "_softmax_bwd", {&grad_out, &out},
                 out, ptr, perm, &log, launch);
}

Result linear_segment_max_backward(const at::Tensor& grad_out, const at::Tensor& arg,
                                   const at::Tensor& x, const at::Tensor& weight, bool launch) {
  if (!grad_out.defined() || !arg.defined() || !x.defined() || !weight.defined() ||
      (launch && !grad_out.is_cuda()))
    return {};
  const at::Device dev = grad_out.device();
  if (grad_out.dim() != 2 || !is_float(grad_out) || !grad_out.is_contiguous() || x.dim() != 2 ||
      weight.dim() != 2 || x.scalar_type() != grad_out.scalar_type() ||
      weight.scalar_type() != grad_out.scalar_type() || !x.is_contiguous() ||
      !weight.is_contiguous() || x.device() != dev || weight.device() != dev ||
      arg.scalar_type() != at::kLong || !arg.is_contiguous() || arg.sizes() != grad_out.sizes() ||
      arg.device() != dev)
    return {};
  const int64_t S = grad_out.size(0), CMID = grad_out.size(1);
  const int64_t E = x.size(0), CIN = x.size(1);
  if (S == 0 || CMID == 0 || CIN == 0 || E == 0 || weight.size(0) != CMID ||
      weight.size(1) != CIN)
    return {};
  const bool f64 = x.scalar_type() == at::kDouble;
  const c10::ScalarType acc = f64 ? at::kDouble : at::kFloat;
  const c10::DeviceIndex di = dev.index();
  // grad_x: the whole Cmid in one block
  const int64_t bcf = block_c(CMID, int64_t(1) << 30);
  const int64_t bk = block_c(CIN, std::max<int64_t>(1, std::min<int64_t>(64, 4096 / bcf)));
  Launch lx("_lsm_bwd_x", di);
  lx.tensor(grad_out);
  lx.tensor(arg);
  lx.tensor(weight);
  const int s_gx = lx.output(x.scalar_type());
  lx.integer(E);
  lx.integer(CIN);
  lx.integer(CMID);
  lx.flag("IS_F64", f64);
  lx.constant("BLOCK_C", bcf);
  lx.constant("BLOCK_K", bk);
  lx.warps(4);
  lx.grid(S, cdiv(CIN, bk));
  // the weight and bias partials: nch chunks of segments, then summed in chunk order
  int64_t nch = std::max<int64_t>(1, std::min<int64_t>(cdiv(S, 16), 256));
  const int64_t chunk = cdiv(S, nch);
  nch = cdiv(S, chunk);
  const int64_t bc = block_c(CMID, 32);
  const int64_t bk2 = block_c(CIN, 64);
  Launch lw("_lsm_bwd_w_partial", di);
  lw.tensor(grad_out);
  lw.tensor(arg);
  lw.tensor(x);
  const int s_pw = lw.output(acc);
  const int s_pb = lw.output(acc);
  lw.integer(S);
  lw.integer(E);
  lw.integer(CIN);
  lw.integer(CMID);
  lw.integer(chunk);
  lw.flag("IS_F64", f64);
  lw.constant("BLOCK_C", bc);
  lw.constant("BLOCK_K", bk2);
  lw.warps(4);
  lw.grid(nch, cdiv(CMID, bc), cdiv(CIN, bk2));
  Launch sw("_sum_chunks", di), sb("_sum_chunks", di);
  const int s_sw_in = sw.output(acc), s_sw_out = sw.output(weight.scalar_type());
  const int s_sb_in = sb.output(acc), s_sb_out = sb.output(weight.scalar_type());
  for (auto* l : {&sw, &sb}) {
    l->integer(nch);
    l->integer(l == &sw ? CMID * CIN : CMID);
    l->constant("BLOCK", 256);
    l->warps(4);
    l->grid(cdiv(l == &sw ? CMID * CIN : CMID, 256));
  }
  Result r = finish({&lx, &lw, &sw, &sb}, launch);
  if (r.kind != Result::kLaunched) return r;
  const at::TensorOptions opt = x.options();
  at::Tensor grad_x = at::zeros({E, CIN}, opt);
  at::Tensor pw = at::empty({nch, CMID, CIN}, opt.dtype(acc));
  at::Tensor pb = at::empty({nch, CMID}, opt.dtype(acc));
  at::Tensor grad_w = at::empty({CMID, CIN}, weight.options());
  at::Tensor grad_b = at::empty({CMID}, weight.options());
  lx.bind(s_gx, grad_x);
  lw.bind(s_pw, pw);
  lw.bind(s_pb, pb);
  sw.bind(s_sw_in, pw);
  sw.bind(s_sw_out, grad_w);
  sb.bind(s_sb_in, pb);
  sb.bind(s_sb_out, grad_b);
  for (Launch* l : {&lx, &lw, &sw, &sb}) l->launch();
  r.outputs = {grad_x, grad_w, grad_b};
  return r;
}

Result segment_mean_gather(const at::Tensor& x, const at::Tensor& ptr,
                           const std::optional<at::Tensor>& perm, bool launch) {
  return rowwise(grouping("segment_mean_gather", perm), "_mean_gather_kernel", {&x}, x, ptr, perm,
                 nullptr, launch);
}

Result segment_softmax(const at::Tensor& x, const at::Tensor& ptr,
                       const std::optional<at::Tensor>& perm, bool log, bool launch) {
  return rowwise(grouping("segment_softmax", perm), "_softmax_fwd", {&x}, x, ptr, perm, &log,
                 launch);
}

}  // namespace triton_native
}  // namespace eswn_ops
