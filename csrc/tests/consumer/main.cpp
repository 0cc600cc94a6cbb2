// Uses the installed eswn_ops library: one radius_edges and one segment_max call.
#include <eswn_ops/eswn_ops.h>

#include <iostream>

int main() {
  const at::Tensor xa = at::tensor({0.0f, 0.0f, 1.0f, 0.0f}).view({2, 2});
  const at::Tensor xb = at::tensor({0.0f, 0.5f, 3.0f, 0.0f}).view({2, 2});
  const at::Tensor ptr = at::tensor({0, 2}, at::kLong);
  auto [src, dst, dist] = eswn_ops::radius_edges(xa, xb, ptr, ptr, 1.2);
  // edges: (0, 0) at 0.5 and (1, 0) at sqrt(1.25)
  const bool ok_edges = src.numel() == 2 && src[0].item<int64_t>() == 0 &&
                        src[1].item<int64_t>() == 1 && dst[0].item<int64_t>() == 0 &&
                        dst[1].item<int64_t>() == 0;
  auto [out, arg] = eswn_ops::segment_max(dist.view({2, 1}), at::tensor({0, 2}, at::kLong));
  const bool ok_max = arg.item<int64_t>() == 1;
  std::cout << "consumer: src " << src << " dst " << dst << " max arg " << arg.item<int64_t>()
            << (ok_edges && ok_max ? " OK" : " WRONG") << std::endl;
  return ok_edges && ok_max ? 0 : 1;
}
