// C++ test of the eswn_ops library through its C++ API (csrc/include/eswn_ops/eswn_ops.h):
// every op (and its backward) on small hand-made inputs, compared with values computed by hand
// from docs/kernel_contract.md, plus bad inputs that must throw c10::Error. Run by ctest;
// returns non-zero on any failure.
#include <eswn_ops/eswn_ops.h>

#include <ATen/ATen.h>
#include <c10/util/Exception.h>

#include <cmath>
#include <cstdio>
#include <functional>
#include <iostream>
#include <limits>
#include <string>
#include <vector>

namespace {

int g_failures = 0;
int g_checks = 0;

void check(bool ok, const std::string& what) {
  ++g_checks;
  if (!ok) {
    ++g_failures;
    std::cerr << "FAIL: " << what << std::endl;
  }
}

at::Tensor ftensor(std::vector<double> v, std::vector<int64_t> shape, at::ScalarType dt) {
  return at::tensor(v, at::kDouble).reshape(shape).to(dt);
}

at::Tensor itensor(std::vector<int64_t> v, at::ScalarType dt = at::kLong) {
  return at::tensor(v, at::kLong).to(dt);
}

bool same_index(const at::Tensor& got, const at::Tensor& want) {
  return got.scalar_type() == at::kLong && got.sizes() == want.sizes() &&
         at::equal(got, want.to(at::kLong));
}

bool close(const at::Tensor& got, const at::Tensor& want, double tol = 1e-6) {
  if (got.sizes() != want.sizes()) return false;
  return at::allclose(got.to(at::kDouble), want.to(at::kDouble), tol, tol, /*equal_nan=*/true);
}

// Expects `fn` to throw c10::Error whose message contains `word`.
void expect_error(const std::function<void()>& fn, const std::string& word,
                  const std::string& what) {
  bool thrown = false;
  std::string msg;
  try {
    fn();
  } catch (const c10::Error& e) {
    thrown = true;
    msg = e.what_without_backtrace();
  }
  check(thrown, what + ": no c10::Error thrown");
  if (thrown) check(msg.find(word) != std::string::npos, what + ": message lacks '" + word +
                                                            "': " + msg.substr(0, 200));
}

std::string tag(const char* name, at::ScalarType dt, at::ScalarType it) {
  return std::string(name) + " [" + c10::toString(dt) + ", ptr " + c10::toString(it) + "]";
}

// ---------------------------------------------------------------------------------------------
void test_radius_edges(at::ScalarType dt, at::ScalarType it) {
  // pair 0: A = (0,0), (1,0); B = (0,0), (0,1), (1,1).  pair 1: A = (5,5); B = (5,6).
  const at::Tensor xa = ftensor({0, 0, 1, 0, 5, 5}, {3, 2}, dt);
  const at::Tensor xb = ftensor({0, 0, 0, 1, 1, 1, 5, 6}, {4, 2}, dt);
  const at::Tensor pa = itensor({0, 2, 3}, it);
  const at::Tensor pb = itensor({0, 3, 4}, it);

  auto [src, dst, dist] = eswn_ops::radius_edges(xa, xb, pa, pb, 1.0);
  check(same_index(src, itensor({0, 0, 1, 1, 2})), tag("radius_edges src", dt, it));
  check(same_index(dst, itensor({0, 1, 0, 2, 3})), tag("radius_edges dst", dt, it));
  check(dist.scalar_type() == dt && close(dist, ftensor({0, 1, 1, 1, 1}, {5}, at::kDouble)),
        tag("radius_edges dist", dt, it));

  // r = inf: every pair of the same pair b is an edge (3*2 + 1 = 7)
  auto all = eswn_ops::radius_edges(xa, xb, pa, pb, std::numeric_limits<double>::infinity());
  check(same_index(std::get<0>(all), itensor({0, 0, 0, 1, 1, 1, 2})) &&
            same_index(std::get<1>(all), itensor({0, 1, 2, 0, 1, 2, 3})),
        tag("radius_edges r=inf", dt, it));
  check(close(std::get<2>(all), ftensor({0, 1, std::sqrt(2.0), 1, std::sqrt(2.0), 1, 1}, {7},
                                        at::kDouble)),
        tag("radius_edges r=inf dist", dt, it));

  // max_neighbors = 1: node 1 has a tie (dst 0 and 2 at distance 1): the smaller dst wins
  auto k1 = eswn_ops::radius_edges(xa, xb, pa, pb, 1.0, /*max_neighbors=*/1);
  check(same_index(std::get<0>(k1), itensor({0, 1, 2})) &&
            same_index(std::get<1>(k1), itensor({0, 0, 3})),
        tag("radius_edges max_neighbors=1", dt, it));

  // r = 0: only coincident points
  auto r0 = eswn_ops::radius_edges(xa, xb, pa, pb, 0.0);
  check(same_index(std::get<0>(r0), itensor({0})) && same_index(std::get<1>(r0), itensor({0})),
        tag("radius_edges r=0", dt, it));

  // max_edges = 5 passes, 4 raises with the count
  check(std::get<0>(eswn_ops::radius_edges(xa, xb, pa, pb, 1.0, -1, 5)).numel() == 5,
        tag("radius_edges max_edges=5", dt, it));
  expect_error([&] { eswn_ops::radius_edges(xa, xb, pa, pb, 1.0, -1, 4); }, "max_edges",
               tag("radius_edges max_edges=4", dt, it));
  expect_error([&] { eswn_ops::radius_edges(xa, xb, pa, pb, 1.0, -1, 4); }, "5",
               tag("radius_edges max_edges=4 count", dt, it));

  // backward with grad_dist = 1: grad_xa[n] = sum (xa[n] - xb[m]) / d (0 for d = 0)
  auto [gxa, gxb] =
      eswn_ops::radius_edges_backward(at::ones({5}, xa.options()), xa, xb, src, dst, dist);
  check(gxa.scalar_type() == dt && close(gxa, ftensor({0, -1, 1, -1, 0, -1}, {3, 2}, at::kDouble)),
        tag("radius_edges_backward grad_xa", dt, it));
  check(close(gxb, ftensor({-1, 0, 0, 1, 0, 1, 0, 1}, {4, 2}, at::kDouble)),
        tag("radius_edges_backward grad_xb", dt, it));
}

void test_radius_edges_errors() {
  const at::Tensor xa = at::zeros({3, 2});
  const at::Tensor xb = at::zeros({4, 2});
  const at::Tensor pa = itensor({0, 2, 3});
  const at::Tensor pb = itensor({0, 3, 4});
  expect_error([&] { eswn_ops::radius_edges(xa, xb, pa, pb, -1.0); }, "r",
               "radius_edges r < 0");
  expect_error([&] { eswn_ops::radius_edges(xa, xb, pa, pb, std::nan("")); }, "r",
               "radius_edges r = NaN");
  expect_error([&] { eswn_ops::radius_edges(xa, xb, itensor({0, 2, 2}), pb, 1.0); }, "ptr_a",
               "radius_edges ptr_a[-1] != NA");
  expect_error([&] { eswn_ops::radius_edges(xa, xb, pa, itensor({0, 5, 4}), 1.0); }, "ptr_b",
               "radius_edges ptr_b not monotone");
  expect_error([&] { eswn_ops::radius_edges(xa, xb, pa, itensor({0, 4}), 1.0); }, "ptr_b",
               "radius_edges ptr lengths differ");
  at::Tensor bad = xa.clone();
  bad[1][1] = std::numeric_limits<float>::infinity();
  expect_error([&] { eswn_ops::radius_edges(bad, xb, pa, pb, 1.0); }, "xa",
               "radius_edges non-finite xa");
  expect_error([&] { eswn_ops::radius_edges(xa, xb.to(at::kDouble), pa, pb, 1.0); }, "dtype",
               "radius_edges dtype mismatch");
  expect_error([&] { eswn_ops::radius_edges(xa, xb, pa, pb, 1.0, -2); }, "max_neighbors",
               "radius_edges max_neighbors < -1");
}

// ---------------------------------------------------------------------------------------------
void test_segment_max(at::ScalarType dt, at::ScalarType it) {
  const at::Tensor x = ftensor({1, 5, 3, 2, 3, 7, 0, -1}, {4, 2}, dt);
  // segments: rows 0..2, (empty), row 3
  auto [out, arg] = eswn_ops::segment_max(x, itensor({0, 3, 3, 4}, it));
  check(close(out, ftensor({3, 7, 0, 0, 0, -1}, {3, 2}, at::kDouble)) && out.scalar_type() == dt,
        tag("segment_max out", dt, it));
  check(same_index(arg, itensor({1, 2, -1, -1, 3, 3}).view({3, 2})),
        tag("segment_max arg (first row on ties, -1 when empty)", dt, it));

  // perm: segment 0 = rows 2, 1, 0 -> on the tie in column 0 row 2 comes first
  auto [pout, parg] =
      eswn_ops::segment_max(x, itensor({0, 3, 3, 4}, it), itensor({2, 1, 0, 3}, it));
  check(close(pout, ftensor({3, 7, 0, 0, 0, -1}, {3, 2}, at::kDouble)),
        tag("segment_max perm out", dt, it));
  check(same_index(parg, itensor({2, 2, -1, -1, 3, 3}).view({3, 2})),
        tag("segment_max perm arg", dt, it));

  // NaN propagates and wins over +inf
  at::Tensor xn = ftensor({1, 2, 3}, {3, 1}, dt);
  xn[0][0] = std::numeric_limits<double>::infinity();
  xn[2][0] = std::nan("");
  auto [nout, narg] = eswn_ops::segment_max(xn, itensor({0, 3}, it));
  check(std::isnan(nout.to(at::kDouble).item<double>()) && narg.item<int64_t>() == 2,
        tag("segment_max NaN", dt, it));

  // backward: grad_x[arg[s,c], c] += grad_out[s,c]
  const at::Tensor go = ftensor({1, 2, 3, 4, 5, 6}, {3, 2}, dt);
  const at::Tensor gx = eswn_ops::segment_max_backward(go, arg, 4);
  check(close(gx, ftensor({0, 0, 1, 0, 0, 2, 5, 6}, {4, 2}, at::kDouble)),
        tag("segment_max_backward", dt, it));

  expect_error([&] { eswn_ops::segment_max(x, itensor({0, 3, 5}, it)); }, "ptr",
               tag("segment_max ptr[-1] != E", dt, it));
  expect_error([&] { eswn_ops::segment_max(x, itensor({0, 3, 2, 4}, it)); }, "ptr",
               tag("segment_max ptr not monotone", dt, it));
}

void test_linear_segment_max(at::ScalarType dt, at::ScalarType it) {
  const at::Tensor x = ftensor({1, 0, 0, 1, 1, 1}, {3, 2}, dt);
  const at::Tensor w = ftensor({1, -1, 2, 0}, {2, 2}, dt);
  const at::Tensor b = ftensor({0.5, -1}, {2}, dt);
  // y = x W^T + b = [[1.5, 1], [-0.5, -1], [0.5, 1]]; segments rows {0,1}, {2}
  auto [out, arg] = eswn_ops::linear_segment_max(x, w, b, itensor({0, 2, 3}, it));
  check(close(out, ftensor({1.5, 1, 0.5, 1}, {2, 2}, at::kDouble)) && out.scalar_type() == dt,
        tag("linear_segment_max out", dt, it));
  check(same_index(arg, itensor({0, 0, 2, 2}).view({2, 2})), tag("linear_segment_max arg", dt, it));
  // same with perm [2, 0, 1] and segments {2}, {0, 1}
  auto [pout, parg] =
      eswn_ops::linear_segment_max(x, w, b, itensor({0, 1, 3}, it), itensor({2, 0, 1}, it));
  check(close(pout, ftensor({0.5, 1, 1.5, 1}, {2, 2}, at::kDouble)) &&
            same_index(parg, itensor({2, 2, 0, 0}).view({2, 2})),
        tag("linear_segment_max perm", dt, it));

  const at::Tensor go = ftensor({1, 2, 3, 4}, {2, 2}, dt);
  auto [gx, gw, gb] = eswn_ops::linear_segment_max_backward(go, arg, x, w);
  check(close(gx, ftensor({5, -1, 0, 0, 11, -3}, {3, 2}, at::kDouble)),
        tag("linear_segment_max_backward grad_x", dt, it));
  check(close(gw, ftensor({4, 3, 6, 4}, {2, 2}, at::kDouble)),
        tag("linear_segment_max_backward grad_weight", dt, it));
  check(close(gb, ftensor({4, 6}, {2}, at::kDouble)),
        tag("linear_segment_max_backward grad_bias", dt, it));

  expect_error([&] { eswn_ops::linear_segment_max(x, w.narrow(1, 0, 1), b, itensor({0, 3}, it)); },
               "weight", tag("linear_segment_max weight shape", dt, it));
}

void test_segment_mean_gather(at::ScalarType dt, at::ScalarType it) {
  const at::Tensor x = ftensor({1, 2, 3, 10}, {4, 1}, dt);
  const at::Tensor out = eswn_ops::segment_mean_gather(x, itensor({0, 2, 2, 4}, it));
  check(close(out, ftensor({1.5, 1.5, 6.5, 6.5}, {4, 1}, at::kDouble)) && out.scalar_type() == dt,
        tag("segment_mean_gather", dt, it));
  const at::Tensor pout =
      eswn_ops::segment_mean_gather(x, itensor({0, 2, 4}, it), itensor({3, 0, 1, 2}, it));
  check(close(pout, ftensor({5.5, 2.5, 2.5, 5.5}, {4, 1}, at::kDouble)),
        tag("segment_mean_gather perm", dt, it));
  expect_error([&] { eswn_ops::segment_mean_gather(x, itensor({0, 2, 3}, it)); }, "ptr",
               tag("segment_mean_gather ptr[-1] != E", dt, it));
  expect_error(
      [&] { eswn_ops::segment_mean_gather(x, itensor({0, 2, 4}, it), itensor({0, 1, 2}, it)); },
      "perm", tag("segment_mean_gather perm length", dt, it));
}

void test_segment_softmax(at::ScalarType dt, at::ScalarType it) {
  const double e = std::exp(1.0);
  // 1-D input: segments {0, 1}, {2}
  const at::Tensor x1 = ftensor({0, 0, 1}, {3}, dt);
  const at::Tensor ptr = itensor({0, 2, 3}, it);
  const at::Tensor s1 = eswn_ops::segment_softmax(x1, ptr);
  check(s1.dim() == 1 && close(s1, ftensor({0.5, 0.5, 1}, {3}, at::kDouble)),
        tag("segment_softmax 1-D", dt, it));
  const at::Tensor l1 = eswn_ops::segment_softmax(x1, ptr, std::nullopt, /*log=*/true);
  check(close(l1, ftensor({std::log(0.5), std::log(0.5), 0}, {3}, at::kDouble)),
        tag("segment_softmax log 1-D", dt, it));

  // 2-D input, per channel
  const at::Tensor x2 = ftensor({0, 0, std::log(3.0), 1, 5, 5}, {3, 2}, dt);
  const at::Tensor s2 = eswn_ops::segment_softmax(x2, ptr);
  check(close(s2, ftensor({0.25, 1 / (1 + e), 0.75, e / (1 + e), 1, 1}, {3, 2}, at::kDouble)) &&
            s2.scalar_type() == dt,
        tag("segment_softmax 2-D", dt, it));
  // perm [2, 0, 1]: segments {2}, {0, 1} -> same values
  const at::Tensor s3 = eswn_ops::segment_softmax(x2, itensor({0, 1, 3}, it), itensor({2, 0, 1}, it));
  check(close(s3, s2), tag("segment_softmax perm", dt, it));

  // backward: softmax: out * (g - sum(g * out)); log: g - exp(out) * sum(g)
  const at::Tensor g = ftensor({1, 0, 2}, {3}, dt);
  check(close(eswn_ops::segment_softmax_backward(g, s1, ptr), ftensor({0.25, -0.25, 0}, {3}, at::kDouble)),
        tag("segment_softmax_backward", dt, it));
  check(close(eswn_ops::segment_softmax_backward(g, l1, ptr, std::nullopt, true),
              ftensor({0.5, -0.5, 0}, {3}, at::kDouble)),
        tag("segment_softmax_backward log", dt, it));

  expect_error([&] { eswn_ops::segment_softmax(x2, itensor({0, 2, 4}, it)); }, "ptr",
               tag("segment_softmax ptr[-1] != E", dt, it));
  expect_error([&] { eswn_ops::segment_softmax(x2, ptr.to(at::kFloat)); }, "ptr",
               "segment_softmax float ptr");
}

void run(const char* name, const std::function<void()>& fn) {
  const int before = g_failures;
  try {
    fn();
  } catch (const std::exception& ex) {
    ++g_failures;
    std::cerr << "FAIL: " << name << " threw unexpectedly: " << ex.what() << std::endl;
  }
  std::cout << (g_failures == before ? "[ ok ] " : "[FAIL] ") << name << std::endl;
}

}  // namespace

int main() {
  for (at::ScalarType dt : {at::kFloat, at::kDouble}) {
    for (at::ScalarType it : {at::kInt, at::kLong}) {
      const std::string sfx = std::string(" ") + c10::toString(dt) + "/" + c10::toString(it);
      run(("radius_edges" + sfx).c_str(), [&] { test_radius_edges(dt, it); });
      run(("segment_max" + sfx).c_str(), [&] { test_segment_max(dt, it); });
      run(("linear_segment_max" + sfx).c_str(), [&] { test_linear_segment_max(dt, it); });
      run(("segment_mean_gather" + sfx).c_str(), [&] { test_segment_mean_gather(dt, it); });
      run(("segment_softmax" + sfx).c_str(), [&] { test_segment_softmax(dt, it); });
    }
  }
  run("radius_edges errors", test_radius_edges_errors);
  std::cout << g_checks << " checks, " << g_failures << " failures" << std::endl;
  return g_failures == 0 ? 0 : 1;
}
