// PWC cost volume (docs/operators.md, "cost_volume"):
//   out[b, (dy+d)(2d+1) + (dx+d), i, j] = (1/C) sum_c f1[b,c,i,j] f2[b,c,i+dy,j+dx]
// zero where (i+dy, j+dx) is outside.
//
// NOTE on structure. Work is split over rows (b, i); every output row,
// forward and backward, is written by exactly one thread (deterministic,
// no atomics). Per row, the needed rows of the other feature map are copied
// into a zero-padded scratch buffer (C x (W + 2d) values), so the inner loops
// have no bounds checks and whole blocks of VB pixels become SIMD registers:
// a "tile" of up to 9 displacements keeps TILE x VB accumulators in
// registers while the channel loop streams the inputs from L1/L2.
//   forward:    acc[t][v]  = sum_c f1[c][j+v] * f2pad[c][j+v+t]
//   backward:   acc_c[v]  += sum_t g[t][v]   * fpad[c][j+v+STEP*t]
// grad f1 sums over the 2d+1 shifts of f2 (STEP = +1); grad f2 is computed
// per output row of f2 by pulling g and f1 from the rows that reach it
// (STEP = -1), so it needs no scatter.
#include "common.h"

#include <algorithm>
#include <vector>

namespace epc {
namespace {

template <typename T>
constexpr int64_t kBlock = kSimdWidth<T>;  // pixels per SIMD block

int64_t round_up(int64_t n, int64_t m) { return (n + m - 1) / m * m; }

// Copies row `i` of every channel of a (C, H, W) map into dst (C rows of
// `pitch` values) at column offset `left`. The columns around it are never
// written, so a buffer that starts zeroed keeps its zero padding.
template <typename T>
void copy_rows(T* dst, const T* src, int64_t C, int64_t H, int64_t W, int64_t i, int64_t left,
               int64_t pitch) {
  for (int64_t c = 0; c < C; ++c)
    std::copy(src + (c * H + i) * W, src + (c * H + i) * W + W, dst + c * pitch + left);
}

// acc[t] = sum_c a[c*pitch_a + (0..VB)] * b[c*pitch_b + t + (0..VB)], t < TILE.
template <typename T, int TILE>
inline void correlate_tile(const T* a, int64_t pitch_a, const T* b, int64_t pitch_b, int64_t C,
                           Simd<T> (&acc)[TILE]) {
  for (int t = 0; t < TILE; ++t) acc[t] = Simd<T>{};
  for (int64_t c = 0; c < C; ++c) {
    const Simd<T> av = load(a + c * pitch_a);
    const T* bc = b + c * pitch_b;
    for (int t = 0; t < TILE; ++t) acc[t] += av * load(bc + t);
  }
}

// acc[c*pitch_acc + (0..VB)] += sum_t g[t] * f[c*pitch_f + STEP*t + (0..VB)], t < TILE.
template <typename T, int TILE, int STEP>
inline void accumulate_tile(const Simd<T> (&g)[TILE], const T* f, int64_t pitch_f, T* acc,
                            int64_t pitch_acc, int64_t C) {
  for (int64_t c = 0; c < C; ++c) {
    const T* fc = f + c * pitch_f;
    Simd<T> sum = g[0] * load(fc);
    for (int t = 1; t < TILE; ++t) sum += g[t] * load(fc + STEP * t);
    T* ac = acc + c * pitch_acc;
    store(ac, load(ac) + sum);
  }
}

// Calls body.template operator()<TILE>(t0) over displacement tiles covering
// [0, D): tiles of 9 (the PWC case d = 4 is one tile), then 3, then 1.
template <typename Body>
inline void for_each_tile(int64_t D, const Body& body) {
  int64_t t0 = 0;
  for (; t0 + 9 <= D; t0 += 9) body.template operator()<9>(t0);
  for (; t0 + 3 <= D; t0 += 3) body.template operator()<3>(t0);
  for (; t0 < D; ++t0) body.template operator()<1>(t0);
}

struct Geometry {
  int64_t B, C, H, W, d, D, Wv, pitch;
  Geometry(const at::Tensor& f, int64_t max_displacement, int64_t block)
      : B(f.size(0)), C(f.size(1)), H(f.size(2)), W(f.size(3)), d(max_displacement),
        D(2 * max_displacement + 1), Wv(round_up(W, block)), pitch(Wv + 2 * max_displacement) {}
};

template <typename T>
void cost_volume_forward_kernel(const T* f1, const T* f2, T* out, const Geometry& g) {
  constexpr int64_t VB = kBlock<T>;
  const int64_t HW = g.H * g.W, D = g.D;
  const T inv_c = T(1) / static_cast<T>(g.C);
  parallel_rows(g.B * g.H, g.C * g.W * D * D, [&](int64_t begin, int64_t end) {
    std::vector<T> f1row(g.C * g.Wv), f2rows(g.C * g.pitch);  // zeroed: padding stays 0
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / g.H, i = r % g.H;
      const T* f1b = f1 + b * g.C * HW;
      const T* f2b = f2 + b * g.C * HW;
      copy_rows(f1row.data(), f1b, g.C, g.H, g.W, i, 0, g.Wv);
      for (int64_t dy = -g.d; dy <= g.d; ++dy) {
        T* out_k0 = out + ((b * D * D + (dy + g.d) * D) * g.H + i) * g.W;  // (k = first dx)
        if (i + dy < 0 || i + dy >= g.H) {
          for (int64_t t = 0; t < D; ++t) std::fill(out_k0 + t * HW, out_k0 + t * HW + g.W, T(0));
          continue;
        }
        copy_rows(f2rows.data(), f2b, g.C, g.H, g.W, i + dy, g.d, g.pitch);
        for (int64_t jb = 0; jb < g.Wv; jb += VB) {
          const int64_t nv = std::min(VB, g.W - jb);
          for_each_tile(D, [&]<int TILE>(int64_t t0) {
            Simd<T> tile[TILE];
            correlate_tile<T, TILE>(f1row.data() + jb, g.Wv, f2rows.data() + jb + t0, g.pitch,
                                    g.C, tile);
            for (int t = 0; t < TILE; ++t) {
              T* o = out_k0 + (t0 + t) * HW + jb;
              const Simd<T> scaled = tile[t] * inv_c;
              if (nv == VB) store(o, scaled);
              else for (int64_t v = 0; v < nv; ++v) o[v] = scaled[v];
            }
          });
        }
      }
    }
  });
}

// grad_f1 row i = (1/C) sum_{dy,dx} g[k,i,j] f2[c,i+dy,j+dx]
template <typename T>
void cost_volume_grad_f1_kernel(const T* grad, const T* f2, T* grad_f1, const Geometry& g) {
  constexpr int64_t VB = kBlock<T>;
  const int64_t HW = g.H * g.W, D = g.D;
  const T inv_c = T(1) / static_cast<T>(g.C);
  parallel_rows(g.B * g.H, g.C * g.W * D * D, [&](int64_t begin, int64_t end) {
    std::vector<T> f2rows(g.C * g.pitch), acc(g.C * g.Wv), grows(D * g.Wv);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / g.H, i = r % g.H;
      std::fill(acc.begin(), acc.end(), T(0));
      for (int64_t dy = -g.d; dy <= g.d; ++dy) {
        if (i + dy < 0 || i + dy >= g.H) continue;
        copy_rows(f2rows.data(), f2 + b * g.C * HW, g.C, g.H, g.W, i + dy, g.d, g.pitch);
        // The D rows g[k, i, :] with k = (dy+d)D + t are planes t of a (D, H, W) map.
        copy_rows(grows.data(), grad + (b * D * D + (dy + g.d) * D) * HW, D, g.H, g.W, i, 0, g.Wv);
        for (int64_t jb = 0; jb < g.Wv; jb += VB) {
          for_each_tile(D, [&]<int TILE>(int64_t t0) {
            Simd<T> gt[TILE];
            for (int t = 0; t < TILE; ++t) gt[t] = load(grows.data() + (t0 + t) * g.Wv + jb);
            accumulate_tile<T, TILE, 1>(gt, f2rows.data() + jb + t0, g.pitch, acc.data() + jb,
                                        g.Wv, g.C);
          });
        }
      }
      for (int64_t c = 0; c < g.C; ++c) {
        T* dst = grad_f1 + ((b * g.C + c) * g.H + i) * g.W;
        for (int64_t j = 0; j < g.W; ++j) dst[j] = acc[c * g.Wv + j] * inv_c;
      }
    }
  });
}

// grad_f2 row ii = (1/C) sum_{dy,dx} g[k, ii-dy, jj-dx] f1[c, ii-dy, jj-dx]
template <typename T>
void cost_volume_grad_f2_kernel(const T* grad, const T* f1, T* grad_f2, const Geometry& g) {
  constexpr int64_t VB = kBlock<T>;
  const int64_t HW = g.H * g.W, D = g.D, d = g.d;
  const T inv_c = T(1) / static_cast<T>(g.C);
  parallel_rows(g.B * g.H, g.C * g.W * D * D, [&](int64_t begin, int64_t end) {
    std::vector<T> f1rows(g.C * g.pitch), acc(g.C * g.Wv), grows(D * g.pitch);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / g.H, ii = r % g.H;
      std::fill(acc.begin(), acc.end(), T(0));
      for (int64_t dy = -d; dy <= d; ++dy) {
        const int64_t i = ii - dy;
        if (i < 0 || i >= g.H) continue;
        copy_rows(f1rows.data(), f1 + b * g.C * HW, g.C, g.H, g.W, i, d, g.pitch);
        copy_rows(grows.data(), grad + (b * D * D + (dy + d) * D) * HW, D, g.H, g.W, i, d, g.pitch);
        // Output column jj pulls source column j = jj - dx = jj + d - t, i.e.
        // padded column jj + 2d - t: tile t0 starts at jj + 2d - t0, step -1.
        for (int64_t jb = 0; jb < g.Wv; jb += VB) {
          for_each_tile(D, [&]<int TILE>(int64_t t0) {
            const int64_t base = jb + 2 * d - t0;
            Simd<T> gt[TILE];
            for (int t = 0; t < TILE; ++t) gt[t] = load(grows.data() + (t0 + t) * g.pitch + base - t);
            accumulate_tile<T, TILE, -1>(gt, f1rows.data() + base, g.pitch, acc.data() + jb,
                                         g.Wv, g.C);
          });
        }
      }
      for (int64_t c = 0; c < g.C; ++c) {
        T* dst = grad_f2 + ((b * g.C + c) * g.H + ii) * g.W;
        for (int64_t j = 0; j < g.W; ++j) dst[j] = acc[c * g.Wv + j] * inv_c;
      }
    }
  });
}

void check_cost_volume_inputs(const at::Tensor& f1, const at::Tensor& f2,
                              int64_t max_displacement) {
  check_float_cpu(f1, "f1");
  check_float_cpu(f2, "f2");
  check_rank(f1, 4, "f1", "(B, C, H, W)");
  check_rank(f2, 4, "f2", "(B, C, H, W)");
  TORCH_CHECK(f1.sizes() == f2.sizes(), "epc.cost_volume: arguments 'f1' and 'f2' must have ",
              "the same shape, got ", f1.sizes(), " and ", f2.sizes());
  check_same_dtype(f1, "f1", f2, "f2");
  TORCH_CHECK(max_displacement >= 0, "epc.cost_volume: argument 'max_displacement' must be ",
              ">= 0, got ", max_displacement);
}

at::Tensor cost_volume(const at::Tensor& f1_in, const at::Tensor& f2_in,
                       int64_t max_displacement) {
  check_cost_volume_inputs(f1_in, f2_in, max_displacement);
  const at::Tensor f1 = f1_in.contiguous(), f2 = f2_in.contiguous();
  const int64_t D = 2 * max_displacement + 1;
  at::Tensor out = at::empty({f1.size(0), D * D, f1.size(2), f1.size(3)}, f1.options());
  if (out.numel() == 0) return out;
  if (f1.size(1) == 0) return out.fill_(std::numeric_limits<double>::quiet_NaN());  // 0/0, as mean()
  AT_DISPATCH_FLOATING_TYPES(f1.scalar_type(), "epc::cost_volume", [&] {
    cost_volume_forward_kernel(f1.data_ptr<scalar_t>(), f2.data_ptr<scalar_t>(),
                               out.data_ptr<scalar_t>(),
                               Geometry(f1, max_displacement, kBlock<scalar_t>));
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor> cost_volume_backward(const at::Tensor& grad_in,
                                                        const at::Tensor& f1_in,
                                                        const at::Tensor& f2_in,
                                                        int64_t max_displacement, bool need_f1,
                                                        bool need_f2) {
  check_cost_volume_inputs(f1_in, f2_in, max_displacement);
  const int64_t D = 2 * max_displacement + 1;
  check_grad(grad_in, {f1_in.size(0), D * D, f1_in.size(2), f1_in.size(3)}, "grad_out");
  check_same_dtype(grad_in, "grad_out", f1_in, "f1");
  const at::Tensor f1 = f1_in.contiguous(), f2 = f2_in.contiguous();
  const at::Tensor grad = grad_in.contiguous();
  at::Tensor grad_f1 = need_f1 ? at::empty_like(f1) : no_grad_placeholder(f1);
  at::Tensor grad_f2 = need_f2 ? at::empty_like(f2) : no_grad_placeholder(f2);
  if (f1.numel() == 0) return {grad_f1, grad_f2};
  AT_DISPATCH_FLOATING_TYPES(f1.scalar_type(), "epc::cost_volume_backward", [&] {
    const Geometry geo(f1, max_displacement, kBlock<scalar_t>);
    if (need_f1)
      cost_volume_grad_f1_kernel(grad.data_ptr<scalar_t>(), f2.data_ptr<scalar_t>(),
                                 grad_f1.data_ptr<scalar_t>(), geo);
    if (need_f2)
      cost_volume_grad_f2_kernel(grad.data_ptr<scalar_t>(), f1.data_ptr<scalar_t>(),
                                 grad_f2.data_ptr<scalar_t>(), geo);
  });
  return {grad_f1, grad_f2};
}

}  // namespace

TORCH_LIBRARY_IMPL(epc, CPU, m) {
  m.impl("cost_volume", &cost_volume);
  m.impl("cost_volume_backward", &cost_volume_backward);
}

}  // namespace epc
