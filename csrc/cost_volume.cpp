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
#include <utility>
#include <vector>

namespace epc {
namespace {

template <typename T>
constexpr int64_t kBlock = kSimdWidth<T>;  // pixels per SIMD block

int64_t round_up(int64_t n, int64_t m) { return (n + m - 1) / m * m; }

// A zeroed buffer of n values starting at a 64-byte boundary (with rows a whole number of
// SIMD blocks long, every block load is aligned), followed by one spare SIMD block:
// ShiftedBlocks reads up to a block past the last row's padding.
template <typename T>
class AlignedBuffer {
 public:
  explicit AlignedBuffer(int64_t n) : storage_(n + kSimdWidth<T> + 64 / sizeof(T)) {
    const auto address = reinterpret_cast<uintptr_t>(storage_.data());
    data_ = storage_.data() + ((64 - address % 64) % 64) / sizeof(T);
  }
  T* data() { return data_; }

 private:
  std::vector<T> storage_;
  T* data_;
};

// Copies row `i` of every channel of a (C, H, W) map into dst (C rows of
// `pitch` values) at column offset `left`. The columns around it are never
// written, so a buffer that starts zeroed keeps its zero padding. Row i + 1, the one the
// next output row copies, is requested from memory meanwhile: C short runs a plane apart
// are too short for the hardware prefetchers, and the copies waited on memory.
template <typename T>
void copy_rows(T* dst, const T* src, int64_t C, int64_t H, int64_t W, int64_t i, int64_t left,
               int64_t pitch) {
  for (int64_t c = 0; c < C; ++c) {
    const T* row = src + (c * H + i) * W;
    if (i + 1 < H)
      for (int64_t j = 0; j < W; j += 64 / sizeof(T)) __builtin_prefetch(row + W + j);
    std::copy(row, row + W, dst + c * pitch + left);
  }
}

// The SIMD blocks at p + t for t = 0, 1, ..., TILE - 1. With AVX-512 from whole blocks at
// p, p + VB, ... and in-register shifts (valignd / valignq): a 64-byte block at p + t for
// t not a multiple of VB straddles two cache lines, and a load that does costs two (with 9
// such loads per channel the cost volume's loops waited on loads rather than on
// multiplies); p + k VB is read for k <= (TILE - 1) / VB + 1. Narrower vectors load p + t
// directly: SSE2 has no such shift, and a 16-byte load crosses a line only one time in four.
template <typename T, int TILE>
struct ShiftedBlocks {
#if defined(__AVX512F__)
  static constexpr int VB = kSimdWidth<T>;
  static constexpr int kBlocks = (TILE - 1) / VB + 2;
  Simd<T> block[kBlocks];
  explicit ShiftedBlocks(const T* p) {
    for (int k = 0; k < kBlocks; ++k) block[k] = load(p + k * VB);
  }
// GCC 12's own header fills the shifts' unused merge operand with _mm512_undefined_*, which it
// then warns may be uninitialised: a false positive on every build.
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
  template <int t>
  Simd<T> at() const {
    constexpr int q = t / VB, r = t % VB;
    if constexpr (r == 0)
      return block[q];
    else if constexpr (sizeof(T) == 4)
      return (Simd<T>)_mm512_alignr_epi32((__m512i)block[q + 1], (__m512i)block[q], r);
    else
      return (Simd<T>)_mm512_alignr_epi64((__m512i)block[q + 1], (__m512i)block[q], r);
  }
#pragma GCC diagnostic pop
#else
  const T* p;
  explicit ShiftedBlocks(const T* at) : p(at) {}
  template <int t>
  Simd<T> at() const { return load(p + t); }
#endif
};

// acc[t] = sum_c a[c*pitch_a + (0..VB)] * b[c*pitch_b + t + (0..VB)], t < TILE.
template <typename T, int TILE>
inline void correlate_tile(const T* a, int64_t pitch_a, const T* b, int64_t pitch_b, int64_t C,
                           Simd<T> (&acc)[TILE]) {
  Simd<T> sum[TILE] = {};   // a local array, so that GCC keeps it in registers
  for (int64_t c = 0; c < C; ++c) {
    const Simd<T> av = load(a + c * pitch_a);
    const ShiftedBlocks<T, TILE> bc(b + c * pitch_b);
    [&]<size_t... t>(std::index_sequence<t...>) {
      ((sum[t] += av * bc.template at<t>()), ...);
    }(std::make_index_sequence<TILE>{});
  }
  for (int t = 0; t < TILE; ++t) acc[t] = sum[t];
}

// acc[c*pitch_acc + (0..VB)] += sum_t g[t] * f[c*pitch_f + STEP*t + (0..VB)], t < TILE.
template <typename T, int TILE, int STEP>
inline void accumulate_tile(const Simd<T> (&g)[TILE], const T* f, int64_t pitch_f, T* acc,
                            int64_t pitch_acc, int64_t C) {
  // STEP = -1 reads f - t: the blocks from f - (TILE - 1) up, as shifts of t' = TILE - 1 - t.
  constexpr int kOrigin = STEP > 0 ? 0 : TILE - 1;
  for (int64_t c = 0; c < C; ++c) {
    const ShiftedBlocks<T, TILE> fc(f + c * pitch_f - kOrigin);
    Simd<T> sum = g[0] * fc.template at<kOrigin>();
    [&]<size_t... t>(std::index_sequence<t...>) {
      ((sum += g[t + 1] * fc.template at<kOrigin + STEP * int(t + 1)>()), ...);
    }(std::make_index_sequence<TILE - 1>{});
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
        D(2 * max_displacement + 1), Wv(round_up(W, block)),
        pitch(round_up(Wv + 2 * max_displacement, block)) {}
};

// Padded copies (copy_rows, at column offset `left`) of the rows of a (B, C, H, W) map that
// a thread is working with: the D rows around an output row, kept in D slots by row index,
// so consecutive output rows copy one new row each instead of D (each row was copied once
// per displacement that reads it).
template <typename T>
class RowRing {
 public:
  RowRing(const T* map, const Geometry& g, int64_t left)
      : map_(map), g_(g), left_(left), rows_(g.D * g.C * g.pitch), held_(g.D, -1) {}
  // Row i of batch item b: C rows of g.pitch values.
  const T* row(int64_t b, int64_t i) {
    const int64_t slot = i % g_.D, key = b * g_.H + i;
    T* dst = rows_.data() + slot * g_.C * g_.pitch;
    if (held_[slot] != key) {
      copy_rows(dst, map_ + b * g_.C * g_.H * g_.W, g_.C, g_.H, g_.W, i, left_, g_.pitch);
      held_[slot] = key;
    }
    return dst;
  }

 private:
  const T* map_;
  const Geometry& g_;
  int64_t left_;
  AlignedBuffer<T> rows_;             // zeroed: the padding stays 0
  std::vector<int64_t> held_;   // which (b * H + i) each slot holds, -1 for none
};

template <typename T>
void cost_volume_forward_kernel(const T* f1, const T* f2, T* out, const Geometry& g) {
  constexpr int64_t VB = kBlock<T>;
  const int64_t HW = g.H * g.W, D = g.D;
  const T inv_c = T(1) / static_cast<T>(g.C);
  parallel_rows(g.B * g.H, g.C * g.W * D * D, [&](int64_t begin, int64_t end) {
    AlignedBuffer<T> f1row(g.C * g.Wv);  // zeroed: padding stays 0
    RowRing<T> f2rows(f2, g, g.d);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / g.H, i = r % g.H;
      // A copy, not reads in place: the planes of f1 lie a multiple of 4 KiB apart, and the
      // channel loop's reads of one column would all fall into the same L1 cache set.
      copy_rows(f1row.data(), f1 + b * g.C * HW, g.C, g.H, g.W, i, 0, g.Wv);
      for (int64_t dy = -g.d; dy <= g.d; ++dy) {
        T* out_k0 = out + ((b * D * D + (dy + g.d) * D) * g.H + i) * g.W;  // (k = first dx)
        if (i + dy < 0 || i + dy >= g.H) {
          for (int64_t t = 0; t < D; ++t) std::fill(out_k0 + t * HW, out_k0 + t * HW + g.W, T(0));
          continue;
        }
        const T* f2row = f2rows.row(b, i + dy);
        for (int64_t jb = 0; jb < g.Wv; jb += VB) {
          const int64_t nv = std::min(VB, g.W - jb);
          for_each_tile(D, [&]<int TILE>(int64_t t0) {
            Simd<T> tile[TILE];
            correlate_tile<T, TILE>(f1row.data() + jb, g.Wv, f2row + jb + t0, g.pitch, g.C, tile);
            for (int t = 0; t < TILE; ++t) {
              T* o = out_k0 + (t0 + t) * HW + jb;
              store_partial(o, tile[t] * inv_c, nv);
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
    AlignedBuffer<T> acc(g.C * g.Wv);
    RowRing<T> f2rows(f2, g, g.d);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / g.H, i = r % g.H;
      std::fill(acc.data(), acc.data() + g.C * g.Wv, T(0));
      for (int64_t dy = -g.d; dy <= g.d; ++dy) {
        if (i + dy < 0 || i + dy >= g.H) continue;
        const T* f2row = f2rows.row(b, i + dy);
        // The D rows g[k, i, :] with k = (dy+d)D + t are planes t of a (D, H, W) map.
        const T* grow = grad + ((b * D * D + (dy + g.d) * D) * g.H + i) * g.W;
        for (int64_t jb = 0; jb < g.Wv; jb += VB) {
          for_each_tile(D, [&]<int TILE>(int64_t t0) {
            Simd<T> gt[TILE];
            for (int t = 0; t < TILE; ++t) gt[t] = load_partial(grow + (t0 + t) * HW + jb, g.W - jb);
            accumulate_tile<T, TILE, 1>(gt, f2row + jb + t0, g.pitch, acc.data() + jb,
                                        g.Wv, g.C);
          });
        }
      }
      for (int64_t c = 0; c < g.C; ++c) {
        T* dst = grad_f1 + ((b * g.C + c) * g.H + i) * g.W;
        for (int64_t j = 0; j < g.W; ++j) dst[j] = acc.data()[c * g.Wv + j] * inv_c;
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
    AlignedBuffer<T> acc(g.C * g.Wv), grows(D * g.pitch);
    RowRing<T> f1rows(f1, g, d);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / g.H, ii = r % g.H;
      std::fill(acc.data(), acc.data() + g.C * g.Wv, T(0));
      for (int64_t dy = -d; dy <= d; ++dy) {
        const int64_t i = ii - dy;
        if (i < 0 || i >= g.H) continue;
        const T* f1row = f1rows.row(b, i);
        copy_rows(grows.data(), grad + (b * D * D + (dy + d) * D) * HW, D, g.H, g.W, i, d, g.pitch);
        // Output column jj pulls source column j = jj - dx = jj + d - t, i.e.
        // padded column jj + 2d - t: tile t0 starts at jj + 2d - t0, step -1.
        for (int64_t jb = 0; jb < g.Wv; jb += VB) {
          for_each_tile(D, [&]<int TILE>(int64_t t0) {
            const int64_t base = jb + 2 * d - t0;
            Simd<T> gt[TILE];
            for (int t = 0; t < TILE; ++t) gt[t] = load(grows.data() + (t0 + t) * g.pitch + base - t);
            accumulate_tile<T, TILE, -1>(gt, f1row + base, g.pitch, acc.data() + jb,
                                         g.Wv, g.C);
          });
        }
      }
      for (int64_t c = 0; c < g.C; ++c) {
        T* dst = grad_f2 + ((b * g.C + c) * g.H + ii) * g.W;
        for (int64_t j = 0; j < g.W; ++j) dst[j] = acc.data()[c * g.Wv + j] * inv_c;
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
