// Bilinear backward warp (docs/operators.md, "warp"): y = x sampled at p + flow(p).
#include "pixel_major.h"

#include <torch/csrc/autograd/custom_function.h>

#include <optional>

namespace epc {
namespace {

bool parse_padding(c10::string_view padding_mode) {
  if (padding_mode == "zeros") return false;
  if (padding_mode == "border") return true;
  TORCH_CHECK(false, "epc.warp: argument 'padding_mode' must be 'zeros' or 'border', got '",
              std::string(padding_mode), "'");
}

void check_warp_inputs(const at::Tensor& x, const at::Tensor& flow) {
  check_float_cpu(x, "x");
  check_rank(x, 4, "x", "(B, C, H, W)");
  check_flow_like(flow, x, "x");
  check_plane_size(x.size(2), x.size(3), "epc.warp");
}

std::tuple<at::Tensor, at::Tensor> warp(const at::Tensor& x_in, const at::Tensor& flow_in,
                                        c10::string_view padding_mode) {
  check_warp_inputs(x_in, flow_in);
  const bool border = parse_padding(padding_mode);
  const at::Tensor x = x_in.contiguous(), flow = flow_in.contiguous();
  const int64_t B = x.size(0), C = x.size(1), H = x.size(2), W = x.size(3);
  at::Tensor y = at::empty({B, C, H, W}, x.options());
  at::Tensor valid = at::empty({B, 1, H, W}, x.options());
  if (B * H * W == 0) return {y, valid};
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "epc::warp", [&] {
    if (C >= kPixelMajorMinChannels) {
      const int64_t Cp = padded_channels<scalar_t>(C);
      scalar_t* xt = scratch<scalar_t>(0, B * H * W * Cp);
      to_pixel_major(x.data_ptr<scalar_t>(), xt, B, C, H * W, Cp);
      gather_pixel_major(xt, flow.data_ptr<scalar_t>(), y.data_ptr<scalar_t>(),
                         valid.data_ptr<scalar_t>(), B, C, Cp, H, W, border);
      return;
    }
    gather_planes(x.data_ptr<scalar_t>(), flow.data_ptr<scalar_t>(),
                  y.data_ptr<scalar_t>(), valid.data_ptr<scalar_t>(), B, C, H, W, border);
  });
  return {y, valid};
}

std::tuple<at::Tensor, at::Tensor> warp_backward(const at::Tensor& grad_y_in,
                                                 const at::Tensor& x_in,
                                                 const at::Tensor& flow_in,
                                                 c10::string_view padding_mode,
                                                 bool need_x, bool need_flow) {
  check_warp_inputs(x_in, flow_in);
  check_grad(grad_y_in, x_in.sizes(), "grad_y");
  check_same_dtype(grad_y_in, "grad_y", x_in, "x");
  const bool border = parse_padding(padding_mode);
  const at::Tensor x = x_in.contiguous(), flow = flow_in.contiguous();
  const at::Tensor grad_y = grad_y_in.contiguous();
  const int64_t B = x.size(0), C = x.size(1), H = x.size(2), W = x.size(3);
  const bool pixel_major = C >= kPixelMajorMinChannels;
  at::Tensor grad_x = !need_x ? no_grad_placeholder(x) : pixel_major ? at::empty_like(x) : at::zeros_like(x);
  at::Tensor grad_flow = need_flow ? at::empty_like(flow) : no_grad_placeholder(flow);
  if (B * H * W == 0) return {grad_x, grad_flow};
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "epc::warp_backward", [&] {
    const scalar_t* g = grad_y.data_ptr<scalar_t>();
    const scalar_t* f = flow.data_ptr<scalar_t>();
    const scalar_t* xs = x.data_ptr<scalar_t>();
    scalar_t* gf = need_flow ? grad_flow.data_ptr<scalar_t>() : nullptr;
    if (pixel_major) {
      const int64_t HW = H * W, Cp = padded_channels<scalar_t>(C), n = B * HW * Cp;
      scalar_t* gt = scratch<scalar_t>(0, n);
      to_pixel_major(g, gt, B, C, HW, Cp);
      scalar_t* xt = need_flow ? scratch<scalar_t>(2, n) : nullptr;
      if (need_flow) to_pixel_major(xs, xt, B, C, HW, Cp);
      if (need_x) {   // with the flow gradient from the same taps where it can
        scalar_t* sums = scratch<scalar_t>(1, n);
        std::fill(sums, sums + n, scalar_t(0));
        scatter_pixel_major(gt, f, sums, B, C, Cp, H, W, border, xt, gf);
        to_plane_major(sums, grad_x.data_ptr<scalar_t>(), B, C, HW, Cp);
      } else if (need_flow) {
        flow_gradient_pixel_major(gt, xt, f, gf, B, C, Cp, H, W, border);
      }
      return;
    }
    if (need_x)   // with the flow gradient from the same taps where it can
      scatter_planes(g, f, grad_x.data_ptr<scalar_t>(), B, C, H, W, border, xs, gf);
    else if (need_flow)
      flow_gradient(g, xs, f, gf, B, C, H, W, border);
  });
  return {grad_x, grad_flow};
}

// The autograd formula, in C++ rather than Python (epc_ops/ops.py holds the other
// operators'): at the coarse PWC-Net levels a Python formula's own cost per forward+backward
// was larger than the kernels' (docs/operators.md). Both calls go through the dispatcher, so
// the fake kernels trace them for torch.compile.
class WarpFunction : public torch::autograd::Function<WarpFunction> {
 public:
  static torch::autograd::variable_list forward(torch::autograd::AutogradContext* ctx,
                                                const at::Tensor& x, const at::Tensor& flow,
                                                c10::string_view padding_mode) {
    at::AutoDispatchBelowADInplaceOrView below_autograd;
    static const auto op = c10::Dispatcher::singleton()
                               .findSchemaOrThrow("epc::warp", "")
                               .typed<decltype(warp)>();
    auto [y, valid] = op.call(x, flow, padding_mode);
    ctx->save_for_backward({x, flow});
    ctx->saved_data["padding_mode"] = std::string(padding_mode);
    ctx->mark_non_differentiable({valid});
    return {y, valid};
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    static const auto op = c10::Dispatcher::singleton()
                               .findSchemaOrThrow("epc::warp_backward", "")
                               .typed<decltype(warp_backward)>();
    const auto saved = ctx->get_saved_variables();
    const bool need_x = ctx->needs_input_grad(0), need_flow = ctx->needs_input_grad(1);
    const std::string padding_mode = ctx->saved_data["padding_mode"].toStringRef();
    // Below autograd unless the gradient is itself being differentiated (create_graph): only
    // then is warp_backward's autograd kernel, the refusal, needed, and it runs in Python.
    std::optional<at::AutoDispatchBelowADInplaceOrView> below_autograd;
    if (!at::GradMode::is_enabled()) below_autograd.emplace();
    auto [grad_x, grad_flow] = op.call(grads[0], saved[0], saved[1], padding_mode, need_x, need_flow);
    return {need_x ? grad_x : at::Tensor(), need_flow ? grad_flow : at::Tensor(), at::Tensor()};
  }
};

std::tuple<at::Tensor, at::Tensor> warp_autograd(const at::Tensor& x, const at::Tensor& flow,
                                                 c10::string_view padding_mode) {
  const auto out = WarpFunction::apply(x, flow, padding_mode);
  return {out[0], out[1]};
}

}  // namespace

TORCH_LIBRARY_IMPL(epc, CPU, m) {
  m.impl("warp", &warp);
  m.impl("warp_backward", &warp_backward);
}

TORCH_LIBRARY_IMPL(epc, Autograd, m) { m.impl("warp", &warp_autograd); }

}  // namespace epc
