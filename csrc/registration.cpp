// The one schema block of the graphfit operator library. Kernels live in one file per op and
// register their CPU implementations with TORCH_LIBRARY_IMPL.
#include <Python.h>
#include <torch/library.h>

#include "kdtree.h"

// `import graphfit._C` only has to load this shared library, which runs the registrations below;
// the module itself is empty, so the library does not link libtorch_python or pybind11.
// It refuses to load on a CPU that lacks the instructions it was compiled for (GRAPHFIT_ARCH in
// CMakeLists.txt), with the way out, instead of dying of an illegal instruction in a kernel.
extern "C" PyObject* PyInit__C() {
  __builtin_cpu_init();
  const char* missing = nullptr;
#if defined(__AVX512F__)
  if (!__builtin_cpu_supports("avx512f")) missing = "AVX-512";
#endif
#if defined(__AVX2__) && defined(__FMA__)
  if (!__builtin_cpu_supports("avx2") || !__builtin_cpu_supports("fma")) missing = "AVX2 and FMA";
#endif
  if (missing != nullptr) {
    PyErr_Format(PyExc_ImportError,
                 "graphfit._C was compiled for CPUs with %s, which this CPU lacks; reinstall "
                 "graphfit for any x86-64 CPU: pip install --no-build-isolation . -C "
                 "cmake.define.GRAPHFIT_ARCH=x86-64",
                 missing);
    return nullptr;
  }
  static PyModuleDef module = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, nullptr};
  return PyModule_Create(&module);
}

TORCH_LIBRARY(graphfit, m) {
  // Neighbours and patches of a point cloud: see kdtree.h. Outputs are data, not differentiable.
  m.def("knn(Tensor points, Tensor center_idx, int k) -> (Tensor idx, Tensor sqdist)");
  m.def("extract_patches(Tensor points, Tensor center_idx, int k) -> "
        "(Tensor idx, Tensor patches, Tensor rotation, Tensor scale)");
  // Feature-space kNN: see feature_knn.h.
  m.def("feature_knn(Tensor features, int k) -> Tensor idx");
  // A shared MLP over kNN edges, max-pooled per point, for inference: see edge_mlp.h.
  m.def("edge_mlp_max(Tensor per_neighbor, Tensor per_center, Tensor idx, Tensor[] weights, "
        "Tensor[] shifts, float negative_slope) -> Tensor");
  // Its training form, BatchNorm on the batch's statistics, and its backward: see edge_mlp_train.h.
  m.def("edge_mlp_max_train(Tensor per_neighbor, Tensor per_center, Tensor idx, Tensor[] weights, "
        "Tensor[] shifts, Tensor[] gammas, Tensor[] betas, float eps, float negative_slope) -> "
        "(Tensor out, Tensor argmax, Tensor[] pre_activations, Tensor[] means, "
        "Tensor[] variances)");
  m.def("_edge_mlp_max_train_backward(Tensor grad_out, Tensor per_neighbor, Tensor per_center, "
        "Tensor idx, Tensor[] weights, Tensor[] gammas, Tensor[] betas, Tensor argmax, "
        "Tensor[] pre_activations, Tensor[] means, Tensor[] variances, float eps, "
        "float negative_slope) -> (Tensor grad_per_neighbor, Tensor grad_per_center, "
        "Tensor[] grad_weights, Tensor[] grad_shifts, Tensor[] grad_gammas, Tensor[] grad_betas)");
  // Weighted least-squares jets: see jet_fit.h.
  m.def("jet_fit(Tensor points, Tensor weights, int order) -> "
        "(Tensor beta, Tensor normal, Tensor neighbor_normals, Tensor fitted_order)");
  m.def("_jet_fit_backward(Tensor grad_beta, Tensor grad_normal, Tensor grad_neighbor_normals, "
        "Tensor points, Tensor weights, Tensor fitted_order, int order) -> "
        "(Tensor grad_points, Tensor grad_weights)");

  m.class_<graphfit::KDTree>("KDTree")
      .def(torch::init<at::Tensor>())
      .def("knn", &graphfit::KDTree::knn)
      .def("extract_patches", &graphfit::KDTree::extract_patches)
      .def("points", &graphfit::KDTree::points)
      .def("size", &graphfit::KDTree::size);
}
