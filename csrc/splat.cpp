// Forward splatting (docs/operators.md, "splat"): every pixel adds its value to the four
// pixels around p + flow(p) with bilinear weights.
#include "bilinear.h"

namespace epc {
namespace {

void check_splat_inputs(const at::Tensor& values, const at::Tensor& flow) {
  check_float_cpu(values, "values");
  check_rank(values, 4, "values", "(B, C, H, W)");
  check_flow_like(flow, values, "values");
  check_plane_size(values.size(2), values.size(3), "epc.splat");
}

at::Tensor splat(const at::Tensor& values_in, const at::Tensor& flow_in) {
  check_splat_inputs(values_in, flow_in);
  const at::Tensor values = values_in.contiguous(), flow = flow_in.contiguous();
  const int64_t B = values.size(0), C = values.size(1), H = values.size(2),
                W = values.size(3);
  at::Tensor out = at::zeros({B, C, H, W}, values.options());
  if (out.numel() == 0) return out;
  AT_DISPATCH_FLOATING_TYPES(values.scalar_type(), "epc::splat", [&] {
    scatter_planes(values.data_ptr<scalar_t>(), flow.data_ptr<scalar_t>(),
                   out.data_ptr<scalar_t>(), B, C, H, W, /*border=*/false);
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor> splat_backward(const at::Tensor& grad_out_in,
                                                  const at::Tensor& values_in,
                                                  const at::Tensor& flow_in,
                                                  bool need_values, bool need_flow) {
  check_splat_inputs(values_in, flow_in);
  check_grad(grad_out_in, values_in.sizes(), "grad_out");
  check_same_dtype(grad_out_in, "grad_out", values_in, "values");
  const at::Tensor values = values_in.contiguous(), flow = flow_in.contiguous();
  const at::Tensor grad_out = grad_out_in.contiguous();
  const int64_t B = values.size(0), C = values.size(1), H = values.size(2),
                W = values.size(3);
  at::Tensor grad_values = need_values ? at::empty_like(values) : no_grad_placeholder(values);
  at::Tensor grad_flow = need_flow ? at::empty_like(flow) : no_grad_placeholder(flow);
  if (B * H * W == 0) return {grad_values, grad_flow};
  AT_DISPATCH_FLOATING_TYPES(values.scalar_type(), "epc::splat_backward", [&] {
    const scalar_t* g = grad_out.data_ptr<scalar_t>();
    const scalar_t* f = flow.data_ptr<scalar_t>();
    scalar_t* gv = need_values ? grad_values.data_ptr<scalar_t>() : nullptr;
    if (need_flow)   // one pass for both: the value gradient samples grad_out at the same taps
      flow_gradient(values.data_ptr<scalar_t>(), g, f, grad_flow.data_ptr<scalar_t>(), B, C,
                    H, W, /*border=*/false, gv);
    else if (need_values)
      gather_planes(g, f, gv, static_cast<scalar_t*>(nullptr), B, C, H, W, /*border=*/false);
  });
  return {grad_values, grad_flow};
}

}  // namespace

TORCH_LIBRARY_IMPL(epc, CPU, m) {
  m.impl("splat", &splat);
  m.impl("splat_backward", &splat_backward);
}

}  // namespace epc
