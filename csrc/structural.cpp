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
// Both passes stream: window sums are separable (3-sums along each padded row, then
// 3-sums of rows), made one window row at a time from a ring of three row-sum rows, so
// nothing plane-sized is ever written but the outputs. Every inner loop runs over a
// contiguous row and is vectorised (`omp simd`), in double.
// - forward: one task per (b, band of rows), the channels summed in channel order, so
//   the result does not depend on the thread count;
// - backward: one task per (b, c) plane. Per window it forms the derivative of its
//   SSIM with respect to the window's statistics (means, second moments, cross moment),
//   box-sums those over the windows that hold each padded pixel (a zero-padded 3x3 sum,
//   again from a ring of three row sums), and folds each padded row onto the plane row
//   it reflects as soon as it is complete.
#include "common.h"

#include <limits>
#include <vector>

namespace epc {
namespace {

using A = double;   // the arithmetic type (see the header comment and the backward)

constexpr A kC1 = 0.01 * 0.01;
constexpr A kC2 = 0.03 * 0.03;

// The plane index that padded position k (k in [0, n + 2), padding 1 on each side)
// shows, on an axis of n >= 1 entries: reflection without repeating the edge
// (F.pad's "reflect"), the only entry when n == 1.
inline int64_t reflect(int64_t k, int64_t n) {
  if (n == 1) return 0;
  const int64_t i = k - 1;
  return i < 0 ? -i : (i >= n ? 2 * n - 2 - i : i);
}

// Padded row k of a plane (W + 2 entries) in double.
template <typename T>
inline void padded_row(const T* plane, int64_t k, int64_t H, int64_t W, A* out) {
  const T* row = plane + reflect(k, H) * W;
#pragma omp simd
  for (int64_t j = 0; j < W; ++j) out[j + 1] = A(row[j]);
  out[0] = A(row[reflect(0, W)]);
  out[W + 1] = A(row[reflect(W + 1, W)]);
}

// Asks for a row of an input plane ahead of its use, one cache line at a time: the first
// read of each input row from memory was about a tenth of the backward's time.
template <typename T>
inline void prefetch_row(const T* row, int64_t n) {
  for (int64_t j = 0; j < n; j += 64 / sizeof(T)) __builtin_prefetch(row + j);
}

// Window sums of x, y, x^2, y^2, xy of one plane pair, streamed one window row at a time
// from `first`. advance(i) makes window row i's three row-sum rows available:
// row_sum(k) for padded rows k = i .. i + 2 holds five rows of W row 3-sums (x, y, xx,
// yy, xy), so window row i's sums are row_sum(i) + row_sum(i + 1) + row_sum(i + 2) (not
// yet divided by 9), and padded_x(k), padded_y(k) are those padded rows in double. Both
// live in rings of three rows: a plane's statistics never leave the cache.
template <typename T>
class WindowSums {
 public:
  WindowSums(int64_t H, int64_t W) : H_(H), W_(W), sums_(3 * 5 * W), padded_(3 * 2 * (W + 2)) {}

  void start(const T* x, const T* y, int64_t first) {
    x_ = x, y_ = y;
    row_sums(first);
    row_sums(first + 1);
  }

  // Must be called for consecutive i from `first`.
  void advance(int64_t i) { row_sums(i + 2); }

  const A* row_sum(int64_t k) const { return &sums_[(k % 3) * 5 * W_]; }
  const A* padded_x(int64_t k) const { return &padded_[(k % 3) * 2 * (W_ + 2)]; }
  const A* padded_y(int64_t k) const { return padded_x(k) + W_ + 2; }

 private:
  // Padded row k of x and y, and its row 3-sums of the five quantities, into slot k % 3.
  void row_sums(int64_t k) {
    A* px = &padded_[(k % 3) * 2 * (W_ + 2)];
    A* py = px + W_ + 2;
    padded_row(x_, k, H_, W_, px);
    padded_row(y_, k, H_, W_, py);
    const int64_t W = W_;
    if (k + 1 < H_ + 2) {
      prefetch_row(x_ + reflect(k + 1, H_) * W, W);
      prefetch_row(y_ + reflect(k + 1, H_) * W, W);
    }
    A* h = &sums_[(k % 3) * 5 * W];
    A *hx = h, *hy = h + W, *hxx = h + 2 * W, *hyy = h + 3 * W, *hxy = h + 4 * W;
#pragma omp simd
    for (int64_t j = 0; j < W; ++j) {
      const A a0 = px[j], a1 = px[j + 1], a2 = px[j + 2];
      const A b0 = py[j], b1 = py[j + 1], b2 = py[j + 2];
      hx[j] = a0 + a1 + a2;
      hy[j] = b0 + b1 + b2;
      hxx[j] = a0 * a0 + a1 * a1 + a2 * a2;
      hyy[j] = b0 * b0 + b1 * b1 + b2 * b2;
      hxy[j] = a0 * b0 + a1 * b1 + a2 * b2;
    }
  }

  int64_t H_, W_;
  const T* x_ = nullptr;
  const T* y_ = nullptr;
  std::vector<A> sums_, padded_;
};

constexpr A ninth = A(1) / A(9);

// SSIM of one window from its five sums (the backward spells the same terms out).
inline A ssim_of(A sx, A sy, A sxx, A syy, A sxy) {
  const A mx = sx * ninth, my = sy * ninth;
  const A xx = sxx * ninth, yy = syy * ninth, xy = sxy * ninth;
  const A n1 = 2 * mx * my + kC1, n2 = 2 * (xy - mx * my) + kC2;
  const A d1 = mx * mx + my * my + kC1, d2 = (xx - mx * mx) + (yy - my * my) + kC2;
  return n1 * n2 * (A(1) / (d1 * d2));
}

// NaN stays NaN, as torch.clamp. Two selects, both always evaluated: vector code (with the
// build's -fno-trapping-math, GCC vectorises comparison-guarded selects).
inline A clamp01(A v) {
  const A low = v < A(0) ? A(0) : v;
  return low > A(1) ? A(1) : low;
}

inline A sign_of(A v) {  // torch.sign: 0 at 0 and at NaN
  return A((v > A(0)) - (v < A(0)));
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

// One (b, band of rows) task per call of the body; out (B, 1, H, W).
template <typename T>
void structural_forward(const T* xp, const T* yp, T* op, int64_t B, int64_t C, int64_t H,
                        int64_t W, double beta) {
  // Bands of rows whose channel sums stay in the cache; each band restarts the ring
  // (two extra row sums), so not much smaller.
  const int64_t band = std::max<int64_t>(8, 16384 / W);
  const int64_t bands = (H + band - 1) / band;
  const A l1_weight = 1 - beta, ssim_weight = beta, channel_mean = A(1) / A(C);
  const int64_t n = H * W;
  at::parallel_for(0, B * bands, 1, [&](int64_t begin, int64_t end) {
    WindowSums<T> sums(H, W);
    std::vector<A> total(band * W);   // the band's channel sum so far
    for (int64_t task = begin; task < end; ++task) {
      const int64_t b = task / bands, first = (task % bands) * band;
      const int64_t last = std::min(H, first + band);
      for (int64_t c = 0; c < C; ++c) {
        const T* xs = xp + (b * C + c) * n;
        const T* ys = yp + (b * C + c) * n;
        sums.start(xs, ys, first);
        for (int64_t i = first; i < last; ++i) {
          sums.advance(i);
          const A *h0 = sums.row_sum(i), *h1 = sums.row_sum(i + 1), *h2 = sums.row_sum(i + 2);
          const A* xr = sums.padded_x(i + 1) + 1;   // plane row i
          const A* yr = sums.padded_y(i + 1) + 1;
          const auto cost = [&](int64_t j) {
            const A ssim = ssim_of(h0[j] + h1[j] + h2[j], h0[W + j] + h1[W + j] + h2[W + j],
                                   h0[2 * W + j] + h1[2 * W + j] + h2[2 * W + j],
                                   h0[3 * W + j] + h1[3 * W + j] + h2[3 * W + j],
                                   h0[4 * W + j] + h1[4 * W + j] + h2[4 * W + j]);
            return l1_weight * std::abs(xr[j] - yr[j]) + ssim_weight * clamp01((A(1) - ssim) / 2);
          };
          // The first channel starts the band's sum, the last one writes the mean.
          A* t = &total[(i - first) * W];
          T* o = op + b * n + i * W;
          if (C == 1) {
#pragma omp simd
            for (int64_t j = 0; j < W; ++j) o[j] = T(cost(j));
          } else if (c == 0) {
#pragma omp simd
            for (int64_t j = 0; j < W; ++j) t[j] = cost(j);
          } else if (c < C - 1) {
#pragma omp simd
            for (int64_t j = 0; j < W; ++j) t[j] += cost(j);
          } else {
#pragma omp simd
            for (int64_t j = 0; j < W; ++j) o[j] = T((t[j] + cost(j)) * channel_mean);
          }
        }
      }
    }
  });
}

at::Tensor structural_cost(const at::Tensor& image_in, const at::Tensor& synthesized_in,
                           double beta) {
  check_inputs(image_in, synthesized_in);
  const at::Tensor x = image_in.contiguous(), y = synthesized_in.contiguous();
  const int64_t B = x.size(0), C = x.size(1), H = x.size(2), W = x.size(3);
  at::Tensor out = at::empty({B, 1, H, W}, x.options());
  if (out.numel() == 0) return out;
  if (C == 0) return out.fill_(std::numeric_limits<double>::quiet_NaN());   // a mean over no channel
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "epc::structural_cost", [&] {
    structural_forward(x.data_ptr<scalar_t>(), y.data_ptr<scalar_t>(), out.data_ptr<scalar_t>(),
                       B, C, H, W, beta);
  });
  return out;
}

// One (b, c) plane per task; gx or gy may be null (that gradient is not wanted).
template <typename T>
void structural_backward(const T* gp, const T* xp, const T* yp, T* gxp, T* gyp, int64_t B,
                         int64_t C, int64_t H, int64_t W, double beta) {
  // double even for float32 planes: a nearly flat window's variance is a difference of nearly
  // equal moments and its gradient a difference of nearly equal terms (a 1x1 plane is one
  // pixel nine times). In float32 arithmetic these missed the float64 reference by up to 3e-4
  // relative where the float32 PyTorch formula did not; in double, by 3e-8.
  //
  // Padded row r (of H + 2) folds onto plane row reflect(r): plane row k is summed from
  // padded rows shown_first[k] .. shown_last[k] (row 1 also shows padded row 0, row H - 2
  // padded row H + 1). At most three plane rows are being summed at once: a ring of four.
  std::vector<int64_t> shown_first(H, -1), shown_last(H);
  for (int64_t r = 0; r < H + 2; ++r) {
    const int64_t k = reflect(r, H);
    if (shown_first[k] < 0) shown_first[k] = r;
    shown_last[k] = r;
  }
  const A l1_weight = (1 - beta) / C, ssim_weight = -beta / (2 * C);
  const int64_t n = H * W, Wp = W + 2;
  at::parallel_for(0, B * C, 1, [&](int64_t begin, int64_t end) {
    WindowSums<T> sums(H, W);
    // Per window row, zero-padded by two on each side: dS/dmean_x, dS/dmean_y,
    // dS/d(second moment) (the same for x^2 and y^2), dS/d(cross moment), each times
    // the window's output gradient and 1/9.
    std::vector<A> coef(4 * (W + 4), A(0));
    std::vector<A> ring(3 * 4 * Wp);        // their row 3-sums, at padded columns
    std::vector<A> pending(4 * 2 * W);      // plane rows of grad x, grad y being summed
    const A ssim_scale = ssim_weight / A(9) * 2;   // locals, not loads through the capture:
    const A l1_scale = l1_weight;                  // those keep GCC from vectorising
    for (int64_t plane = begin; plane < end; ++plane) {
      const int64_t b = plane / C, offset = plane * n;
      const T* xs = xp + offset;
      const T* ys = yp + offset;
      const T* g = gp + b * n;
      sums.start(xs, ys, 0);
      for (int64_t r = 0; r < H + 2; ++r) {
        if (r < H) {   // window row r: its coefficients and their row 3-sums
          sums.advance(r);
          const A *h0 = sums.row_sum(r), *h1 = sums.row_sum(r + 1), *h2 = sums.row_sum(r + 2);
          const T* gr = g + r * W;
          if (r + 1 < H) prefetch_row(gr + W, W);
          A *cmx = &coef[2], *cmy = cmx + (W + 4), *csq = cmy + (W + 4), *cxy = csq + (W + 4);
#pragma omp simd
          for (int64_t j = 0; j < W; ++j) {
            // ssim_of's terms, spelled out: a struct local keeps GCC's omp simd from vectorising.
            const A mx = (h0[j] + h1[j] + h2[j]) * ninth;
            const A my = (h0[W + j] + h1[W + j] + h2[W + j]) * ninth;
            const A xx = (h0[2 * W + j] + h1[2 * W + j] + h2[2 * W + j]) * ninth;
            const A yy = (h0[3 * W + j] + h1[3 * W + j] + h2[3 * W + j]) * ninth;
            const A xy = (h0[4 * W + j] + h1[4 * W + j] + h2[4 * W + j]) * ninth;
            const A n1 = 2 * mx * my + kC1, n2 = 2 * (xy - mx * my) + kC2;
            const A d1 = mx * mx + my * my + kC1, d2 = (xx - mx * mx) + (yy - my * my) + kC2;
            const A inverse = A(1) / (d1 * d2), ssim = n1 * n2 * inverse;
            // The clamp of (1 - SSIM) / 2 passes the gradient on [0, 1] (as torch.clamp),
            // nothing elsewhere or at NaN.
            const A dissimilarity = (A(1) - ssim) / 2;
            const bool passes = dissimilarity >= A(0) && dissimilarity <= A(1);
            const A scale = A(gr[j]) * ssim_scale * inverse;
            const A dn = n2 - n1, dd = d2 - d1;
            cmx[j] = passes ? scale * (my * dn - ssim * mx * dd) : A(0);
            cmy[j] = passes ? scale * (mx * dn - ssim * my * dd) : A(0);
            csq[j] = passes ? scale * (-ssim * d1) : A(0);   // d/dx_q of x_q^2 is 2 x_q
            cxy[j] = passes ? scale * n1 : A(0);
          }
          A* h = &ring[(r % 3) * 4 * Wp];
          for (int64_t q = 0; q < 4; ++q) {
            const A* cq = &coef[q * (W + 4)];
            A* hq = h + q * Wp;
#pragma omp simd
            for (int64_t col = 0; col < Wp; ++col) hq[col] = cq[col] + cq[col + 1] + cq[col + 2];
          }
        }
        // Padded row r sums window rows r - 2 .. r (those inside the plane).
        const int64_t lo = std::max<int64_t>(0, r - 2), hi = std::min(H - 1, r);
        const A* rows[3];
        int64_t count = 0;
        for (int64_t i = lo; i <= hi; ++i) rows[count++] = &ring[(i % 3) * 4 * Wp];
        const A* px = sums.padded_x(r);
        const A* py = sums.padded_y(r);
        // This padded row's pull on the pixels it shows (box sums of the coefficients, with
        // x_q, y_q the padded pixel's values), folded onto plane row k.
        const int64_t k = reflect(r, H);
        const auto pull = [&](int64_t col, A& gx, A& gy) {
          A bmx = 0, bmy = 0, bsq = 0, bxy = 0;
          for (int64_t t = 0; t < count; ++t) {
            bmx += rows[t][col], bmy += rows[t][Wp + col];
            bsq += rows[t][2 * Wp + col], bxy += rows[t][3 * Wp + col];
          }
          gx = bmx + px[col] * bsq + py[col] * bxy;
          gy = bmy + py[col] * bsq + px[col] * bxy;
        };
        const A* xr = sums.padded_x(k + 1) + 1;   // plane row k (still in the ring)
        const A* yr = sums.padded_y(k + 1) + 1;
        const T* gr = g + k * W;
        const int64_t edge0 = reflect(0, W), edge1 = reflect(W + 1, W);
        if (count == 3 && shown_first[k] == r && shown_last[k] == r) {
          // The common row: padded row r alone shows plane row k. Write it out directly
          // with the L1 term, then redo the (at most two) columns the padded edges fold onto.
          const A *a = rows[0], *bb = rows[1], *cc = rows[2];
          if (gxp) {
            T* o = gxp + offset + k * W;
#pragma omp simd
            for (int64_t j = 0; j < W; ++j) {
              const int64_t col = j + 1;
              const A bmx = a[col] + bb[col] + cc[col];
              const A bsq = a[2 * Wp + col] + bb[2 * Wp + col] + cc[2 * Wp + col];
              const A bxy = a[3 * Wp + col] + bb[3 * Wp + col] + cc[3 * Wp + col];
              o[j] = T(bmx + px[col] * bsq + py[col] * bxy +
                       A(gr[j]) * l1_scale * sign_of(xr[j] - yr[j]));
            }
          }
          if (gyp) {
            T* o = gyp + offset + k * W;
#pragma omp simd
            for (int64_t j = 0; j < W; ++j) {
              const int64_t col = j + 1;
              const A bmy = a[Wp + col] + bb[Wp + col] + cc[Wp + col];
              const A bsq = a[2 * Wp + col] + bb[2 * Wp + col] + cc[2 * Wp + col];
              const A bxy = a[3 * Wp + col] + bb[3 * Wp + col] + cc[3 * Wp + col];
              o[j] = T(bmy + py[col] * bsq + px[col] * bxy -
                       A(gr[j]) * l1_scale * sign_of(xr[j] - yr[j]));
            }
          }
          const auto redo = [&](int64_t j) {
            A gx, gy, ex, ey;
            pull(j + 1, gx, gy);
            if (edge0 == j) pull(0, ex, ey), gx += ex, gy += ey;
            if (edge1 == j) pull(W + 1, ex, ey), gx += ex, gy += ey;
            const A l1 = A(gr[j]) * l1_scale * sign_of(xr[j] - yr[j]);
            if (gxp) gxp[offset + k * W + j] = T(gx + l1);
            if (gyp) gyp[offset + k * W + j] = T(gy - l1);
          };
          redo(edge0);
          if (edge1 != edge0) redo(edge1);
          continue;
        }
        // A plane row shown by more than one padded row (rows 1 and H - 2, and small planes):
        // summed in `pending` until its last padded row.
        A* gx_row = &pending[(k % 4) * 2 * W];
        A* gy_row = gx_row + W;
        if (shown_first[k] == r) std::fill(gx_row, gx_row + 2 * W, A(0));
        for (int64_t col = 0; col < W + 2; ++col) {
          const int64_t to = col == 0 ? edge0 : (col == W + 1 ? edge1 : col - 1);
          A gx, gy;
          pull(col, gx, gy);
          gx_row[to] += gx;
          gy_row[to] += gy;
        }
        if (shown_last[k] != r) continue;
        for (int64_t j = 0; j < W; ++j) {
          const A l1 = A(gr[j]) * l1_scale * sign_of(xr[j] - yr[j]);
          if (gxp) gxp[offset + k * W + j] = T(gx_row[j] + l1);
          if (gyp) gyp[offset + k * W + j] = T(gy_row[j] - l1);
        }
      }
    }
  });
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
    structural_backward(grad.data_ptr<T>(), x.data_ptr<T>(), y.data_ptr<T>(),
                        need_image ? grad_x.data_ptr<T>() : nullptr,
                        need_synthesized ? grad_y.data_ptr<T>() : nullptr, B, C, H, W, beta);
  });
  return {grad_x, grad_y};
}

}  // namespace

TORCH_LIBRARY_IMPL(epc, CPU, m) {
  m.impl("structural_cost", &structural_cost);
  m.impl("structural_cost_backward", &structural_cost_backward);
}

}  // namespace epc
