// The operator schemas, all in one place, and the Python module entry point.
//
// Each operator has one schema for its forward and one for its backward; the
// backward takes need_* flags so that it skips a gradient nobody asked for
// (returning a zero-element tensor in its place). CPU kernels are registered
// in the operator files, autograd and fake kernels from Python (epc_ops/ops.py), except
// the warp's autograd formula (csrc/warp.cpp).
#include <Python.h>
#include <torch/library.h>

TORCH_LIBRARY(epc, m) {
  m.def("warp(Tensor x, Tensor flow, str padding_mode) -> (Tensor, Tensor)");
  m.def(
      "warp_backward(Tensor grad_y, Tensor x, Tensor flow, str padding_mode, "
      "bool need_x, bool need_flow) -> (Tensor, Tensor)");
  m.def("splat(Tensor values, Tensor flow) -> Tensor");
  m.def(
      "splat_backward(Tensor grad_out, Tensor values, Tensor flow, bool need_values, "
      "bool need_flow) -> (Tensor, Tensor)");
  m.def("cost_volume(Tensor f1, Tensor f2, int max_displacement) -> Tensor");
  m.def(
      "cost_volume_backward(Tensor grad_out, Tensor f1, Tensor f2, int max_displacement, "
      "bool need_f1, bool need_f2) -> (Tensor, Tensor)");
  m.def("rigid_flow(Tensor depth, Tensor K, Tensor T, float min_depth) -> (Tensor, Tensor)");
  m.def(
      "rigid_flow_backward(Tensor grad_flow, Tensor grad_z, Tensor depth, Tensor K, "
      "Tensor T, float min_depth, bool need_depth, bool need_K, bool need_T) "
      "-> (Tensor, Tensor, Tensor)");
  m.def("structural_cost(Tensor image, Tensor synthesized, float beta) -> Tensor");
  m.def(
      "structural_cost_backward(Tensor grad, Tensor image, Tensor synthesized, float beta, "
      "bool need_image, bool need_synthesized) -> (Tensor, Tensor)");
}

// `import epc_ops._C` loads this library, which runs the registrations above;
// the module itself holds nothing.
static struct PyModuleDef epc_module = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, nullptr};
PyMODINIT_FUNC PyInit__C(void) { return PyModule_Create(&epc_module); }
