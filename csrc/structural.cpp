// Structural matching cost of EPC++ (docs/method.md, section 4), per pixel:
//   s = mean_c [(1 - beta) |x - y| + beta clamp((1 - SSIM(x, y)) / 2, 0, 1)]
// with SSIM over 3x3 windows of the reflection-padded planes (C1 = 0.01^2,
// C2 = 0.03^2). The clamp is the one monodepth2 and its predecessors apply: it acts
// only where SSIM leaves [-1, 1] (rounding), so an anti-correlated window (SSIM < 0)
// keeps its cost above 1/2 and its gradient. One pass replaces the ~40 elementwise tensors of the PyTorch
// formula (epc_ops.reference.structural_cost), which were about a third of a
// default-run stage-1 training step (73 of ~250 ms). Float32 planes come in and go out
// in float32, with the arithmetic in double (a nearly flat window's variance is a
// difference of nearly equal moments).
//
// Each (b, c) plane is one thread's work (deterministic for any thread count).
// Window sums are separable: 3-sums along each padded row, then 3-sums of rows, made one
// output row at a time from a ring of three row-sum rows (both passes).
// The backward writes, per window, the derivative of its SSIM with respect to
// its five statistics (means, second moments, cross moment), sums those over
// the windows that hold each padded pixel (a zero-padded 3x3 box sum) and
// folds the padded pixels back onto the ones they reflect.
#include "common.h"

#include <vector>

namespace epc {
namespace {

constexpr double kC1 = 0.01 * 0.01;
constexpr double kC2 = 0.03 * 0.03;

// The plane index that padded position k (k in [0, n + 2), padding 1 on each side)
// shows, on an axis of n >= 1 entries: reflection without repeating the edge
// (F.pad's "reflect"), the only entry when n == 1.
inline int64_t reflect(int64_t k, int64_t n) {
  if (n == 1) return 0;
  const int64_t i = k - 1;
  return i < 0 ? -i : (i >= n ? 2 * n - 2 - i : i);
}

// The window means of x, y, x^2, y^2, xy of one plane, one output row at a time:
// row_fn(i, m) gets m[q * W + j] for quantity q (mean x, mean y, mean x^2, mean y^2,
// mean xy) at pixel (i, j). Row 3-sums of the padded rows live in a ring of three rows,
// so a plane's statistics never leave the cache (they were five plane-sized arrays of
// doubles, written once and read back, per pass). A: the arithmetic type.
template <typename A>
struct StatsScratch {
  std::vector<A> ring, means, px, py;
  std::vector<int64_t> cols;
};

template <typename T, typename A, typename F>
void for_each_stats_row(const T* x, const T* y, int64_t H, int64_t W, StatsScratch<A>& s,
                        const F& row_fn) {
  const int64_t Wp = W + 2;
  s.ring.resize(3 * 5 * W);
  s.means.resize(5 * W);
  s.px.resize(Wp);
  s.py.resize(Wp);
  s.cols.resize(Wp);
  for (int64_t k = 0; k < Wp; ++k) s.cols[k] = reflect(k, W);
  // Row 3-sums of the five quantities of padded row k, into ring slot k % 3.
  const auto row_sums = [&](int64_t k) {
    const T* xr = x + reflect(k, H) * W;
    const T* yr = y + reflect(k, H) * W;
    A* px = s.px.data();
    A* py = s.py.data();
    for (int64_t j = 0; j < Wp; ++j) px[j] = xr[s.cols[j]], py[j] = yr[s.cols[j]];
    A* h = &s.ring[(k % 3) * 5 * W];
    A* hx = h;
    A* hy = h + W;
    A* hxx = h + 2 * W;
    A* hyy = h + 3 * W;
    A* hxy = h + 4 * W;
    for (int64_t j = 0; j < W; ++j) {
      const A a0 = px[j], a1 = px[j + 1], a2 = px[j + 2];
      const A b0 = py[j], b1 = py[j + 1], b2 = py[j + 2];
      hx[j] = a0 + a1 + a2;
      hy[j] = b0 + b1 + b2;
      hxx[j] = a0 * a0 + a1 * a1 + a2 * a2;
      hyy[j] = b0 * b0 + b1 * b1 + b2 * b2;
      hxy[j] = a0 * b0 + a1 * b1 + a2 * b2;
    }
  };
  const A ninth = A(1) / A(9);
  row_sums(0);
  row_sums(1);
  for (int64_t i = 0; i < H; ++i) {
    row_sums(i + 2);
    const A* h0 = &s.ring[(i % 3) * 5 * W];
    const A* h1 = &s.ring[((i + 1) % 3) * 5 * W];
    const A* h2 = &s.ring[((i + 2) % 3) * 5 * W];
    A* m = s.means.data();
    for (int64_t q = 0; q < 5 * W; ++q) m[q] = (h0[q] + h1[q] + h2[q]) * ninth;
    row_fn(i, static_cast<const A*>(m));
  }
}

// SSIM of one window and its parts (the backward needs them).
template <typename T>
struct Ssim {
  T n1, n2, d1, d2, value;
};

template <typename T>
inline Ssim<T> ssim_of(T mx, T my, T xx, T yy, T xy) {
  Ssim<T> s;
  s.n1 = 2 * mx * my + T(kC1);
  s.n2 = 2 * (xy - mx * my) + T(kC2);
  s.d1 = mx * mx + my * my + T(kC1);
  s.d2 = (xx - mx * mx) + (yy - my * my) + T(kC2);
  s.value = s.n1 * s.n2 / (s.d1 * s.d2);
  return s;
}

template <typename T>
inline T clamp01(T v) {  // NaN stays NaN, as torch.clamp
  return v < T(0) ? T(0) : (v > T(1) ? T(1) : v);
}

template <typename T>
inline T sign_of(T v) {  // torch.sign: 0 at 0 and at NaN
  return T((v > T(0)) - (v < T(0)));
}

void check_inputs(const at::Tensor& image, const at::Tensor& synthesized) {
  check_float_cpu(image, "image");
  check_rank(image, 4, "image", "(B, C, H, W)");
  check_float_cpu(synthesized, "synthesized");
  TORCH_CHECK(synthesized.sizes() == image.sizes(),
              "epc: argument 'synthesized' must have the shape of 'image' ", image.sizes(),
              ", got ", synthesized.sizes());
  check_same_dtype(image, "image", synthesized, "synthesized");
}

at::Tensor structural_cost(const at::Tensor& image_in, const at::Tensor& synthesized_in,
                           double beta) {
  check_inputs(image_in, synthesized_in);
  const at::Tensor x = image_in.contiguous(), y = synthesized_in.contiguous();
  const int64_t B = x.size(0), C = x.size(1), H = x.size(2), W = x.size(3);
  at::Tensor out = at::empty({B, 1, H, W}, x.options());
  if (out.numel() == 0) return out;
  at::Tensor per_channel = at::empty({B, C, H, W}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "epc::structural_cost", [&] {
    using T = scalar_t;
    const T* xp = x.data_ptr<T>();
    const T* yp = y.data_ptr<T>();
    T* cp = per_channel.data_ptr<T>();
    using A = double;   // as the backward (see there)
    const A l1_weight = 1 - beta, ssim_weight = beta;
    at::parallel_for(0, B * C, 1, [&](int64_t begin, int64_t end) {
      StatsScratch<A> s;
      for (int64_t plane = begin; plane < end; ++plane) {
        const int64_t offset = plane * H * W;
        const T* xs = xp + offset;
        const T* ys = yp + offset;
        for_each_stats_row(xs, ys, H, W, s, [&](int64_t i, const A* m) {
          for (int64_t j = 0; j < W; ++j) {
            const int64_t p = i * W + j;
            const A ssim = ssim_of(m[j], m[W + j], m[2 * W + j], m[3 * W + j], m[4 * W + j]).value;
            cp[offset + p] = T(l1_weight * std::abs(A(xs[p]) - A(ys[p])) +
                               ssim_weight * clamp01((A(1) - ssim) / 2));
          }
        });
      }
    });
    // Mean over channels, in channel order.
    T* op = out.data_ptr<T>();
    const int64_t n = H * W;
    at::parallel_for(0, B * n, 4096, [&](int64_t begin, int64_t end) {
      for (int64_t k = begin; k < end;) {
        const int64_t b = k / n, stop = std::min(end, (b + 1) * n);   // one division per run
        const T* base = cp + b * C * n;
        for (; k < stop; ++k) {
          const int64_t p = k - b * n;
          T sum = 0;
          for (int64_t c = 0; c < C; ++c) sum += base[c * n + p];
          op[k] = sum / T(C);
        }
      }
    });
  });
  return out;
}

// Zero-padded 3x3 box sum of `plane` (H, W) at every padded position (H + 2, W + 2):
// out(r, c) = sum of plane(i, j) over i in [r - 2, r], j in [c - 2, c] inside the plane,
// i.e. over the windows (by their output pixel) that contain padded pixel (r, c).
// `rows` holds the row sums with two zero rows above and below.
template <typename T>
void full_box_sum(const T* plane, int64_t H, int64_t W, std::vector<T>& rows, std::vector<T>& line,
                  std::vector<T>& out) {
  const int64_t Wp = W + 2;
  rows.assign((H + 4) * Wp, T(0));
  line.assign(W + 4, T(0));
  for (int64_t i = 0; i < H; ++i) {
    std::copy(plane + i * W, plane + (i + 1) * W, line.begin() + 2);
    T* row = &rows[(i + 2) * Wp];
    for (int64_t c = 0; c < Wp; ++c) row[c] = line[c] + line[c + 1] + line[c + 2];
  }
  out.resize((H + 2) * Wp);
  for (int64_t r = 0; r < H + 2; ++r) {
    const T* a = &rows[r * Wp];
    const T* b = a + Wp;
    const T* c = b + Wp;
    T* o = &out[r * Wp];
    for (int64_t k = 0; k < Wp; ++k) o[k] = a[k] + b[k] + c[k];
  }
}

// Adds each padded position's value to the plane pixel it reflects: (H + 2, W + 2) -> (H, W).
// Only the first and last padded row and column land elsewhere than one step up-left.
template <typename T>
void fold_padding(const std::vector<T>& padded, int64_t H, int64_t W, std::vector<T>& cols,
                  std::vector<T>& out) {
  const int64_t Wp = W + 2;
  cols.resize((H + 2) * W);
  for (int64_t r = 0; r < H + 2; ++r) {
    const T* p = &padded[r * Wp];
    T* o = &cols[r * W];
    std::copy(p + 1, p + 1 + W, o);
    o[reflect(0, W)] += p[0];
    o[reflect(W + 1, W)] += p[W + 1];
  }
  out.assign(cols.begin() + W, cols.begin() + (H + 1) * W);
  const T* first = &cols[0];
  const T* last = &cols[(H + 1) * W];
  T* top = &out[reflect(0, H) * W];
  T* bottom = &out[reflect(H + 1, H) * W];
  for (int64_t j = 0; j < W; ++j) top[j] += first[j];
  for (int64_t j = 0; j < W; ++j) bottom[j] += last[j];
}

std::tuple<at::Tensor, at::Tensor> structural_cost_backward(
    const at::Tensor& grad_in, const at::Tensor& image_in, const at::Tensor& synthesized_in,
    double beta, bool need_image, bool need_synthesized) {
  check_inputs(image_in, synthesized_in);
  const at::Tensor x = image_in.contiguous(), y = synthesized_in.contiguous();
  const int64_t B = x.size(0), C = x.size(1), H = x.size(2), W = x.size(3);
  check_grad(grad_in, {B, 1, H, W}, "grad");
  check_same_dtype(grad_in, "grad", image_in, "image");
  const at::Tensor grad = grad_in.contiguous();
  at::Tensor grad_x = need_image ? at::empty_like(x) : no_grad_placeholder(x);
  at::Tensor grad_y = need_synthesized ? at::empty_like(y) : no_grad_placeholder(y);
  if (B * C * H * W == 0 || !(need_image || need_synthesized)) return {grad_x, grad_y};
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "epc::structural_cost_backward", [&] {
    using T = scalar_t;
    // double even for float32 planes: a nearly flat window's variance is a difference of nearly
    // equal moments and its gradient a difference of nearly equal terms (a 1x1 plane is one
    // pixel nine times). In float32 arithmetic these missed the float64 reference by up to 3e-4
    // relative where the float32 PyTorch formula did not; in double, by 3e-8.
    using A = double;
    const T* xp = x.data_ptr<T>();
    const T* yp = y.data_ptr<T>();
    const T* gp = grad.data_ptr<T>();
    T* gxp = need_image ? grad_x.data_ptr<T>() : nullptr;
    T* gyp = need_synthesized ? grad_y.data_ptr<T>() : nullptr;
    const A l1_weight = (1 - beta) / C, ssim_weight = -beta / (2 * C);
    const A ninth = A(1) / A(9);
    at::parallel_for(0, B * C, 1, [&](int64_t begin, int64_t end) {
      StatsScratch<A> s;
      const int64_t n = H * W;
      // Per window: dS/dmean_x, dS/dmean_y, dS/d(second moment) (the same for x^2 and y^2),
      // dS/d(cross moment), each times the window's output gradient and 1/9.
      std::vector<A> dmx(n), dmy(n), dsq(n), dxy(n), rows, line, boxed, cols;
      std::vector<A> f_mx, f_my, f_sq, f_xy;
      for (int64_t plane = begin; plane < end; ++plane) {
        const int64_t b = plane / C, offset = plane * n;
        const T* xs = xp + offset;
        const T* ys = yp + offset;
        const T* g = gp + b * n;
        for_each_stats_row(xs, ys, H, W, s, [&](int64_t i, const A* m) {
          for (int64_t j = 0; j < W; ++j) {
            const int64_t p = i * W + j;
            const A mx = m[j], my = m[W + j];
            const Ssim<A> w = ssim_of(mx, my, m[2 * W + j], m[3 * W + j], m[4 * W + j]);
            // The clamp of (1 - SSIM) / 2 passes the gradient on [0, 1] (as torch.clamp), nothing
            // elsewhere or at NaN.
            const A dissimilarity = (A(1) - w.value) / 2;
            if (!(dissimilarity >= A(0) && dissimilarity <= A(1))) {
              dmx[p] = dmy[p] = dsq[p] = dxy[p] = A(0);
              continue;
            }
            const A scale = A(g[p]) * ssim_weight * ninth / (w.d1 * w.d2);
            const A dn = w.n2 - w.n1, dd = w.d2 - w.d1;
            dmx[p] = scale * 2 * (my * dn - w.value * mx * dd);
            dmy[p] = scale * 2 * (mx * dn - w.value * my * dd);
            dsq[p] = scale * 2 * (-w.value * w.d1);   // d/dx_q of x_q^2 is 2 x_q
            dxy[p] = scale * 2 * w.n1;
          }
        });
        // Sum over the windows holding each padded pixel, fold onto the plane.
        const std::pair<std::vector<A>*, std::vector<A>*> parts[4] = {
            {&dmx, &f_mx}, {&dmy, &f_my}, {&dsq, &f_sq}, {&dxy, &f_xy}};
        for (const auto& part : parts) {
          full_box_sum(part.first->data(), H, W, rows, line, boxed);
          fold_padding(boxed, H, W, cols, *part.second);
        }
        for (int64_t p = 0; p < n; ++p) {
          const A xv = xs[p], yv = ys[p];
          const A l1 = A(g[p]) * l1_weight * sign_of(xv - yv);
          if (gxp) gxp[offset + p] = T(f_mx[p] + xv * f_sq[p] + yv * f_xy[p] + l1);
          if (gyp) gyp[offset + p] = T(f_my[p] + yv * f_sq[p] + xv * f_xy[p] - l1);
        }
      }
    });
  });
  return {grad_x, grad_y};
}

}  // namespace

TORCH_LIBRARY_IMPL(epc, CPU, m) {
  m.impl("structural_cost", &structural_cost);
  m.impl("structural_cost_backward", &structural_cost_backward);
}

}  // namespace epc
