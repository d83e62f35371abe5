// The bilinear loops on pixel-major (channels-last) copies, for images of several channels.
//
// NOTE on why. In the plane-major loops of bilinear.h every channel reads (or, in a scatter,
// read-modify-writes) its own four corners: C random accesses per corner. With the channels
// of a pixel side by side, a corner is one run of C contiguous values, read or updated with a
// few vector operations for all channels at once, and the row's taps are used once per pixel
// instead of once per channel. The price is the copies into and out of that layout; they are
// streamed (a tile of pixels at a time) and cost less than the random accesses they save from
// kPixelMajorMinChannels on (docs/operators.md, "How the kernels work").
//
// Layout: one batch item is (H*W, Cp), Cp = C rounded up to whole 16-byte vectors, the
// padding channels 0. A scatter adds in pixel order, the corners 0..3 of a pixel before the
// next pixel, whatever the number of threads; the flow gradient's sum over channels is formed
// in vector lanes first, then across them.
#pragma once

#include "bilinear.h"

namespace epc {

// From this many channels on, the warp takes the pixel-major loops: below it the copies cost
// more than they save (AMD EPYC Zen 4, one thread: at 4 channels about even, at 8 the
// forward+backward 1.5x faster, at 32 1.8x, at 96 3.5x).
constexpr int64_t kPixelMajorMinChannels = 8;

template <typename T>
struct QuadOf {
  typedef T type __attribute__((vector_size(16)));
};
template <typename T>
using Quad = typename QuadOf<T>::type;
template <typename T>
constexpr int64_t kQuadWidth = 16 / sizeof(T);

template <typename T>
inline int64_t padded_channels(int64_t C) {
  return (C + kQuadWidth<T> - 1) / kQuadWidth<T> * kQuadWidth<T>;
}

// Scratch memory of the calling thread, kept from call to call (one buffer per slot, grown as
// needed): the pixel-major copies are megabytes, and fresh pages cost their page faults on
// every call, a fifth of a warp's backward. Only the calling thread asks for it; the
// parallel loops share what it got.
template <typename T>
T* scratch(int slot, int64_t n) {
  constexpr int kSlots = 3;
  thread_local std::vector<T> buffers[kSlots];
  TORCH_CHECK(slot >= 0 && slot < kSlots, "epc: scratch slot out of range");
  std::vector<T>& buffer = buffers[slot];
  if (static_cast<int64_t>(buffer.size()) < n) {
    buffer.clear();
    buffer.shrink_to_fit();
    buffer.resize(n);
  }
  return buffer.data();
}

template <typename V, typename T>
inline V load_vec(const T* p) {
  V v;
  std::memcpy(&v, p, sizeof(v));
  return v;
}
template <typename V, typename T>
inline void store_vec(T* p, const V& v) {
  std::memcpy(p, &v, sizeof(v));
}

// f(c, V{}) over the channels [0, n) of a pixel, n a multiple of kQuadWidth: whole SIMD
// registers first, then 16-byte ones.
template <typename T, typename F>
inline void for_channel_vectors(int64_t n, const F& f) {
  int64_t c = 0;
  if constexpr (kSimdWidth<T> > kQuadWidth<T>)
    for (; c + kSimdWidth<T> <= n; c += kSimdWidth<T>) f(c, Simd<T>{});
  for (; c < n; c += kQuadWidth<T>) f(c, Quad<T>{});
}

// dst[c] += w * src[c] for the n channels of one pixel.
template <typename T>
inline void add_scaled(T* dst, T w, const T* src, int64_t n) {
  for_channel_vectors<T>(n, [&](int64_t c, auto zero) {
    using V = decltype(zero);
    store_vec(dst + c, load_vec<V>(dst + c) + (zero + w) * load_vec<V>(src + c));
  });
}

// dst[j * ds + i] = rows[i][j] for i, j < kQuadWidth: a block transposed through registers
// (SSE2 is part of x86-64).
inline void transpose_quad(const float* const* rows, float* dst, int64_t ds) {
#if defined(__SSE2__)
  __m128 r0 = _mm_loadu_ps(rows[0]), r1 = _mm_loadu_ps(rows[1]), r2 = _mm_loadu_ps(rows[2]),
         r3 = _mm_loadu_ps(rows[3]);
  _MM_TRANSPOSE4_PS(r0, r1, r2, r3);
  _mm_storeu_ps(dst, r0), _mm_storeu_ps(dst + ds, r1), _mm_storeu_ps(dst + 2 * ds, r2),
      _mm_storeu_ps(dst + 3 * ds, r3);
#else
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) dst[j * ds + i] = rows[i][j];
#endif
}
inline void transpose_quad(const double* const* rows, double* dst, int64_t ds) {
#if defined(__SSE2__)
  const __m128d r0 = _mm_loadu_pd(rows[0]), r1 = _mm_loadu_pd(rows[1]);
  _mm_storeu_pd(dst, _mm_unpacklo_pd(r0, r1)), _mm_storeu_pd(dst + ds, _mm_unpackhi_pd(r0, r1));
#else
  dst[0] = rows[0][0], dst[1] = rows[1][0], dst[ds] = rows[0][1], dst[ds + 1] = rows[1][1];
#endif
}

// dst[j * ds + i] = src[i * ss + j] for i < rows, j < cols, with rows rounded up to whole
// blocks of kQuadWidth (the rows past `rows` read as zeros: the padding channels of a
// pixel-major copy) or, with exact_rows, exactly `rows` rows written. The side with the long
// stride (the planes) is walked along its rows, a few rows at a time, so that it streams:
// planes a multiple of 4 KiB apart, touched all at once, would fight over the same L1 sets.
template <typename T>
inline void transpose(const T* src, int64_t ss, T* dst, int64_t ds, int64_t rows, int64_t cols,
                      bool exact_rows) {
  constexpr int64_t L = kQuadWidth<T>;
  static const T zeros[L] = {};
  const int64_t cq = cols / L * L;
  const int64_t blocks = exact_rows ? rows / L * L : (rows + L - 1) / L * L;
  auto block = [&](int64_t i, int64_t j) {
    const T* at[L];
    for (int64_t l = 0; l < L; ++l) at[l] = i + l < rows ? src + (i + l) * ss + j : zeros;
    transpose_quad(at, dst + j * ds + i, ds);
  };
  if (ds > ss) {   // dst rows (columns of src) outer
    for (int64_t j = 0; j < cq; j += L)
      for (int64_t i = 0; i < blocks; i += L) block(i, j);
  } else {
    for (int64_t i = 0; i < blocks; i += L)
      for (int64_t j = 0; j < cq; j += L) block(i, j);
  }
  for (int64_t j = cq; j < cols; ++j)
    for (int64_t i = 0; i < blocks; ++i) dst[j * ds + i] = i < rows ? src[i * ss + j] : T(0);
  for (int64_t i = blocks; i < rows; ++i)
    for (int64_t j = 0; j < cols; ++j) dst[j * ds + i] = src[i * ss + j];
}

// Copies between plane-major (B, C, HW) and pixel-major (B, HW, Cp), a tile of pixels at a
// time so that both sides stream: at 256 pixels a tile they run at memcpy's speed (64: 1.3x
// slower, the planes' runs too short for the prefetchers).
constexpr int64_t kTilePixels = 256;

template <typename F>
inline void for_pixel_tiles(int64_t B, int64_t HW, const F& f) {
  const int64_t tiles = (HW + kTilePixels - 1) / kTilePixels;
  at::parallel_for(0, B * tiles, 1, [&](int64_t begin, int64_t end) {
    for (int64_t t = begin; t < end; ++t) {
      const int64_t b = t / tiles, p0 = (t % tiles) * kTilePixels;
      f(b, p0, std::min(HW, p0 + kTilePixels) - p0);
    }
  });
}

template <typename T>
void to_pixel_major(const T* src, T* dst, int64_t B, int64_t C, int64_t HW, int64_t Cp) {
  for_pixel_tiles(B, HW, [&](int64_t b, int64_t p0, int64_t n) {
    transpose(src + b * C * HW + p0, HW, dst + (b * HW + p0) * Cp, Cp, C, n, /*exact_rows=*/false);
  });
}

template <typename T>
void to_plane_major(const T* src, T* dst, int64_t B, int64_t C, int64_t HW, int64_t Cp) {
  for_pixel_tiles(B, HW, [&](int64_t b, int64_t p0, int64_t n) {
    transpose(src + (b * HW + p0) * Cp, Cp, dst + b * C * HW + p0, HW, n, C, /*exact_rows=*/true);
  });
}

// One row of W pixel-major pixels (row, stride Cp) written to C plane-major rows (dst, planes HW apart).
template <typename T>
inline void row_to_planes(const T* row, int64_t W, int64_t C, int64_t Cp, T* dst, int64_t HW) {
  transpose(row, Cp, dst, HW, W, C, /*exact_rows=*/true);
}

// The bilinear sample of pixel j of a row at all channels, into out (Cp values): corners
// outside the image are not read. The sum is kept in registers, corner after corner.
template <typename T>
inline void sample_pixel(const RowTaps<T>& taps, const T* src_b, int64_t Cp, int64_t j, T* out) {
  const T* corner[4];
  T weight[4];
  int n = 0;
  for (int k = 0; k < 4; ++k)
    if (taps.inside[k][j]) corner[n] = src_b + int64_t(taps.index[k][j]) * Cp, weight[n++] = taps.weight[k][j];
  for_channel_vectors<T>(Cp, [&](int64_t c, auto zero) {
    using V = decltype(zero);
    V acc = zero;
    for (int m = 0; m < n; ++m) acc += weight[m] * load_vec<V>(corner[m] + c);
    store_vec(out + c, acc);
  });
}

// gather_planes on a pixel-major src (B, HW, Cp); out (B, C, H, W) plane-major.
template <typename T>
void gather_pixel_major(const T* src, const T* flow, T* out, T* valid, int64_t B, int64_t C,
                        int64_t Cp, int64_t H, int64_t W, bool border) {
  const int64_t HW = H * W;
  parallel_rows(B * H, (C + 4) * W, [&](int64_t begin, int64_t end) {
    RowTaps<T> taps(W, kPixelMajor);
    std::vector<T> row(W * Cp);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / H, i = r % H;
      taps.fill(flow + b * 2 * HW, i, H, border, valid ? valid + b * HW + i * W : nullptr);
      for (int64_t j = 0; j < W; ++j) sample_pixel(taps, src + b * HW * Cp, Cp, j, row.data() + j * Cp);
      row_to_planes(row.data(), W, C, Cp, out + b * C * HW + i * W, HW);
    }
  });
}

// The flow gradient of pixel j of a row (taps filled for it): the sums over channels of
// a * d(bilinear sample of sampled)/dx and /dy, into gu and gv (0 where the point does not
// move); a_pixel is the pixel's Cp values of a, sampled_b the batch item's pixel-major plane.
template <typename T>
inline void flow_gradient_pixel(const RowTaps<T>& taps, const T* sampled_b, const T* a_pixel, int64_t Cp,
                                int64_t j, T* gu, T* gv) {
  const T* corner[4];
  for (int k = 0; k < 4; ++k) corner[k] = taps.inside[k][j] ? sampled_b + int64_t(taps.index[k][j]) * Cp : nullptr;
  const T ax = taps.fx[j], ay = taps.fy[j];
  Simd<T> sx = {}, sy = {};
  Quad<T> qx = {}, qy = {};
  for_channel_vectors<T>(Cp, [&](int64_t c, auto zero) {
    using V = decltype(zero);
    V v[4];
    for (int k = 0; k < 4; ++k) v[k] = corner[k] ? load_vec<V>(corner[k] + c) : zero;
    const V g = load_vec<V>(a_pixel + c);
    const V dx = g * ((1 - ay) * (v[1] - v[0]) + ay * (v[3] - v[2]));
    const V dy = g * ((1 - ax) * (v[2] - v[0]) + ax * (v[3] - v[1]));
    if constexpr (sizeof(V) == sizeof(Quad<T>)) qx += dx, qy += dy;
    else sx += dx, sy += dy;
  });
  T tx = 0, ty = 0;
  if constexpr (kSimdWidth<T> > kQuadWidth<T>)
    for (int64_t l = 0; l < kSimdWidth<T>; ++l) tx += sx[l], ty += sy[l];
  for (int64_t l = 0; l < kQuadWidth<T>; ++l) tx += qx[l], ty += qy[l];
  gu[j] = taps.moves_x[j] ? tx : T(0);
  gv[j] = taps.moves_y[j] ? ty : T(0);
}

// flow_gradient on pixel-major a and sampled (B, HW, Cp); grad_flow (B, 2, H, W).
template <typename T>
void flow_gradient_pixel_major(const T* a, const T* sampled, const T* flow, T* grad_flow, int64_t B,
                               int64_t C, int64_t Cp, int64_t H, int64_t W, bool border) {
  const int64_t HW = H * W;
  parallel_rows(B * H, (C + 4) * W, [&](int64_t begin, int64_t end) {
    RowTaps<T> taps(W, kPixelMajor | kFlowGradient);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / H, i = r % H;
      taps.fill(flow + b * 2 * HW, i, H, border, nullptr);
      T* gu = grad_flow + b * 2 * HW + i * W;
      for (int64_t j = 0; j < W; ++j)
        flow_gradient_pixel(taps, sampled + b * HW * Cp, a + (b * HW + i * W + j) * Cp, Cp, j, gu, gu + HW);
    }
  });
}

// scatter_planes on pixel-major values and out (B, HW, Cp), out zero-initialised by the
// caller. Tasks are (batch item, group of channel vectors); each fills its part of the item
// in pixel order. With grad_flow it also writes flow_gradient_pixel_major(values, sampled)
// there, in the same pass where one task holds all of an item's channels.
template <typename T>
void scatter_pixel_major(const T* values, const T* flow, T* out, int64_t B, int64_t C, int64_t Cp,
                         int64_t H, int64_t W, bool border, const T* sampled = nullptr,
                         T* grad_flow = nullptr) {
  const int64_t HW = H * W;
  const int64_t vectors = Cp / kQuadWidth<T>;
  const int64_t groups =
      std::min<int64_t>(vectors, std::max<int64_t>(1, (2 * at::get_num_threads() + B - 1) / B));
  const int64_t group_size = (vectors + groups - 1) / groups * kQuadWidth<T>;
  if (grad_flow && groups != 1) {
    scatter_pixel_major(values, flow, out, B, C, Cp, H, W, border);
    flow_gradient_pixel_major(values, sampled, flow, grad_flow, B, C, Cp, H, W, border);
    return;
  }
  at::parallel_for(0, B * groups, 1, [&](int64_t begin, int64_t end) {
    RowTaps<T> taps(W, kPixelMajor | (grad_flow ? kFlowGradient : 0u));
    for (int64_t task = begin; task < end; ++task) {
      const int64_t b = task / groups, c0 = (task % groups) * group_size;
      const int64_t n = std::min(Cp, c0 + group_size) - c0;
      if (n <= 0) continue;
      for (int64_t i = 0; i < H; ++i) {
        taps.fill(flow + b * 2 * HW, i, H, border, nullptr);
        T* gu = grad_flow ? grad_flow + b * 2 * HW + i * W : nullptr;
        for (int64_t j = 0; j < W; ++j) {
          const T* v = values + (b * HW + i * W + j) * Cp;
          for (int k = 0; k < 4; ++k)
            if (taps.inside[k][j])
              add_scaled(out + (b * HW + int64_t(taps.index[k][j])) * Cp + c0, taps.weight[k][j], v + c0, n);
          if (grad_flow) flow_gradient_pixel(taps, sampled + b * HW * Cp, v, Cp, j, gu, gu + HW);
        }
      }
    }
  });
}

}  // namespace epc
