// CPU kernel of graphfit::knn: builds a kd-tree for the call and queries it. Callers that query
// one cloud many times hold a graphfit::KDTree instead (see kdtree.h for the contract).
#include <torch/library.h>

#include "kdtree.h"

namespace graphfit {
namespace {

KnnTensors knn_cpu(const at::Tensor& points, const at::Tensor& center_idx, int64_t k) {
  return KDTree(points).knn(center_idx, k);
}

}  // namespace

TORCH_LIBRARY_IMPL(graphfit, CPU, m) { m.impl("knn", &knn_cpu); }

}  // namespace graphfit
