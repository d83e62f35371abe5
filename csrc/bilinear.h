// Bilinear taps and the three loops that warp and splat are made of.
//
// NOTE on structure. Backward warping samples x at p + flow(p) (a gather);
// forward splatting adds v(p) to the corners around p + flow(p) (a scatter).
// The two are adjoint, so each operator's backward is built from the other's
// forward loop plus one shared flow-derivative loop:
//   warp  forward  = gather(x)          splat forward  = scatter(v)
//   warp  d/dx     = scatter(grad)      splat d/dv     = gather(grad)
//   warp  d/dflow  = flow_gradient(a = grad, sampled = x)
//   splat d/dflow  = flow_gradient(a = v,    sampled = grad)
// Gathers and the flow gradient write one output pixel per input pixel and
// are parallel over rows. Scatters write anywhere in a plane, so they are
// parallel over (batch, channel-group) planes, each plane filled by one
// thread in row-major pixel order: no races and a result that does not
// depend on the thread count. Where a backward needs two of the loops at the
// same taps they share one pass: the splat's two gradients (gather +
// flow_gradient), and the warp's when a scatter task holds all channels of a
// batch item (scatter + flow_gradient); the sums are the same either way.
//
// The taps of a row are computed once and reused for every channel. They are
// kept as structure-of-arrays padded to whole SIMD blocks, so the gathers run
// a block of pixels at a time (AVX-512 masked gathers where available). A
// corner outside the image is never read (masked), not multiplied by a zero
// weight: a NaN or inf elsewhere in the plane must not leak into the result.
#pragma once

#include "common.h"

#include <algorithm>
#include <type_traits>
#include <vector>

#if defined(__AVX512F__) || defined(__AVX2__) || defined(__SSE2__)
#include <immintrin.h>
#endif

namespace epc {

// Integer lanes alongside Simd<T>: Int holds 32-bit indices (16 lanes for
// float, 8 for double), Mask is what comparing two Simd<T> gives.
template <typename T>
struct Lanes;
template <>
struct Lanes<float> {
  typedef int32_t Int __attribute__((vector_size(kVectorBytes)));
  typedef int32_t Mask __attribute__((vector_size(kVectorBytes)));
};
template <>
struct Lanes<double> {
  typedef int32_t Int __attribute__((vector_size(kVectorBytes / 2)));
  typedef int64_t Mask __attribute__((vector_size(kVectorBytes)));
};

// Values of plane[index[v]] where inside[v] != 0, else 0, from scalar loads: index is
// always inside the plane (RowTaps clamps it), so every lane is read and the outside
// ones are then selected to 0. On AMD EPYC (Zen 3) this beat AVX2's vgatherdps by
// 10-25% in the warp and its flow gradient.
template <typename T>
inline Simd<T> gather_select(const T* plane, const int32_t* index, const int32_t* inside) {
  Simd<T> r;
  for (int v = 0; v < kSimdWidth<T>; ++v) r[v] = plane[index[v]];
  typename Lanes<T>::Int in;
  std::memcpy(&in, inside, sizeof(in));
  return __builtin_convertvector(in, typename Lanes<T>::Mask) ? r : Simd<T>{};
}

// AVX-512's gather and scatter instructions beat pairs of loads and scalar read-modify-writes on
// Intel Xeon; on AMD EPYC (Zen 4) they lose (the warp of a 3-channel 256 x 832 image 1.4x slower
// forward+backward, the splat 1.2x), so AMD's AVX-512 builds take the AVX2 loops for the taps.
// GCC 12 names Zen 4 znver3 under -march=native.
#if defined(__AVX512F__) && !defined(__znver3__) && !defined(__znver4__) && !defined(__znver5__)
#define EPC_AVX512_GATHER_SCATTER 1
#endif

#if defined(__SSE2__)
// The pairs (plane[base[l]], plane[base[l] + 1]) of lanes l = 0, 1 in one 128-bit register.
inline __m128 two_pairs(const float* plane, const int32_t* base) {
  double first, second;   // memcpy: the pairs are only 4-byte aligned
  std::memcpy(&first, plane + base[0], sizeof(first));
  std::memcpy(&second, plane + base[1], sizeof(second));
  return _mm_castpd_ps(_mm_set_pd(second, first));
}
#endif

#if defined(__AVX2__)
// One 256-bit register of load_pairs (8 floats: one 64-bit load per lane, two shuffles).
inline void load_pairs256(const float* plane, const int32_t* base, __m256& lo, __m256& hi) {
  __m128 q[4];
  for (int h = 0; h < 4; ++h) q[h] = two_pairs(plane, base + 2 * h);
  // q[h] = (lo, hi) of lanes 2h, 2h + 1; 128-bit halves (q0, q2) and (q1, q3) give, per half,
  // lanes 0-3 and 4-7 in order after one shuffle.
  const __m256 a = _mm256_insertf128_ps(_mm256_castps128_ps256(q[0]), q[2], 1);
  const __m256 b = _mm256_insertf128_ps(_mm256_castps128_ps256(q[1]), q[3], 1);
  lo = _mm256_shuffle_ps(a, b, _MM_SHUFFLE(2, 0, 2, 0));
  hi = _mm256_shuffle_ps(a, b, _MM_SHUFFLE(3, 1, 3, 1));
}

// One 256-bit register of load_pairs (4 doubles: one 128-bit load per lane).
inline void load_pairs256(const double* plane, const int32_t* base, __m256d& lo, __m256d& hi) {
  const __m256d a = _mm256_insertf128_pd(_mm256_castpd128_pd256(_mm_loadu_pd(plane + base[0])),
                                         _mm_loadu_pd(plane + base[2]), 1);
  const __m256d b = _mm256_insertf128_pd(_mm256_castpd128_pd256(_mm_loadu_pd(plane + base[1])),
                                         _mm_loadu_pd(plane + base[3]), 1);
  lo = _mm256_unpacklo_pd(a, b);
  hi = _mm256_unpackhi_pd(a, b);
}
#endif

#if defined(__AVX512F__)
inline __m512 join(const __m256& low, const __m256& high) {
  return _mm512_castpd_ps(_mm512_insertf64x4(_mm512_castpd256_pd512(_mm256_castps_pd(low)),
                                             _mm256_castps_pd(high), 1));
}
inline __m512d join(const __m256d& low, const __m256d& high) {
  return _mm512_insertf64x4(_mm512_castpd256_pd512(low), high, 1);
}
#endif

// lo[v] = plane[base[v]], hi[v] = plane[base[v] + 1] for one SIMD block: the two
// horizontally adjacent corners of a bilinear tap in one 8- or 16-byte load per lane
// instead of two scalar loads (and half the index loads). With AVX-512, two 256-bit halves.
template <typename T>
inline void load_pairs(const T* plane, const int32_t* base, Simd<T>& lo, Simd<T>& hi) {
#if defined(__AVX2__)
  using Half = std::conditional_t<sizeof(T) == 4, __m256, __m256d>;
  Half l[2], h[2];
  load_pairs256(plane, base, l[0], h[0]);
#if defined(__AVX512F__)
  load_pairs256(plane, base + 32 / sizeof(T), l[1], h[1]);   // the second half's lanes
  lo = (Simd<T>)join(l[0], l[1]);
  hi = (Simd<T>)join(h[0], h[1]);
#else
  lo = (Simd<T>)l[0], hi = (Simd<T>)h[0];
#endif
#elif defined(__SSE2__)
  if constexpr (sizeof(T) == 4) {
    const __m128 q[2] = {two_pairs(plane, base), two_pairs(plane, base + 2)};
    lo = (Simd<T>)_mm_shuffle_ps(q[0], q[1], _MM_SHUFFLE(2, 0, 2, 0));
    hi = (Simd<T>)_mm_shuffle_ps(q[0], q[1], _MM_SHUFFLE(3, 1, 3, 1));
  } else {
    const __m128d a = _mm_loadu_pd(plane + base[0]), b = _mm_loadu_pd(plane + base[1]);
    lo = (Simd<T>)_mm_unpacklo_pd(a, b);
    hi = (Simd<T>)_mm_unpackhi_pd(a, b);
  }
#else
  for (int v = 0; v < kSimdWidth<T>; ++v) lo[v] = plane[base[v]], hi[v] = plane[base[v] + 1];
#endif
}

// Values of plane[index[v]] where inside[v] != 0, else 0, for one SIMD block.
inline Simd<float> masked_gather(const float* plane, const int32_t* index, const int32_t* inside) {
#if defined(EPC_AVX512_GATHER_SCATTER)
  const __m512i m = _mm512_loadu_si512(inside);
  return (Simd<float>)_mm512_mask_i32gather_ps(_mm512_setzero_ps(), _mm512_test_epi32_mask(m, m),
                                               _mm512_loadu_si512(index), plane, 4);
#else
  return gather_select(plane, index, inside);
#endif
}

inline Simd<double> masked_gather(const double* plane, const int32_t* index, const int32_t* inside) {
#if defined(EPC_AVX512_GATHER_SCATTER)
  const __m512i m = _mm512_cvtepi32_epi64(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(inside)));
  return (Simd<double>)_mm512_mask_i32gather_pd(
      _mm512_setzero_pd(), _mm512_test_epi64_mask(m, m),
      _mm256_loadu_si256(reinterpret_cast<const __m256i*>(index)), plane, 8);
#else
  return gather_select(plane, index, inside);
#endif
}

// True if none of p[0..n) is NaN or inf (0 * x is NaN exactly for those).
template <typename T>
inline bool all_finite(const T* p, int64_t n) {
  Simd<T> probe = {};
  for (int64_t j = 0; j < n; j += kSimdWidth<T>) probe += load_partial(p + j, n - j) * T(0);
  for (int64_t l = 0; l < kSimdWidth<T>; ++l)
    if (probe[l] != 0) return false;
  return true;
}

#if defined(EPC_AVX512_GATHER_SCATTER)
// plane[index[j]] += weight[j] * value[j] for j < n, in order. With AVX-512 a
// block of pixels whose indices strictly increase (so no two lanes hit one
// pixel: the usual case for smooth flows) is one gather, FMA and scatter;
// other blocks run lane by lane. Both paths compute each sum the same way.
// index must be readable one block past n (RowTaps pads it).
template <typename T>
inline void scatter_add_row(T* plane, const int32_t* index, const T* weight, const T* value,
                            int64_t n) {
  int64_t j = 0;
#if defined(__AVX512F__)
  constexpr int64_t N = kSimdWidth<T>;
  for (; j + N <= n; j += N) {
    bool distinct;
    if constexpr (sizeof(T) == 4) {
      const __m512i idx = _mm512_loadu_si512(index + j);
      distinct = (_mm512_cmpgt_epi32_mask(_mm512_loadu_si512(index + j + 1), idx) & 0x7FFF) == 0x7FFF;
      if (distinct) {
        const __m512 sum = _mm512_fmadd_ps(_mm512_loadu_ps(weight + j), _mm512_loadu_ps(value + j),
                                           _mm512_i32gather_ps(idx, plane, 4));
        _mm512_i32scatter_ps(plane, idx, sum, 4);
      }
    } else {
      const __m256i idx = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(index + j));
      const __m256i next = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(index + j + 1));
      distinct = (_mm512_cmpgt_epi64_mask(_mm512_cvtepi32_epi64(next), _mm512_cvtepi32_epi64(idx)) &
                  0x7F) == 0x7F;
      if (distinct) {
        const __m512d sum = _mm512_fmadd_pd(_mm512_loadu_pd(weight + j), _mm512_loadu_pd(value + j),
                                            _mm512_i32gather_pd(idx, plane, 8));
        _mm512_i32scatter_pd(plane, idx, sum, 8);
      }
    }
    if (!distinct)
      for (int64_t l = j; l < j + N; ++l) plane[index[l]] = std::fma(weight[l], value[l], plane[index[l]]);
  }
#endif
  for (; j < n; ++j) plane[index[j]] = std::fma(weight[j], value[j], plane[index[j]]);
}
#endif

template <typename Vec>
inline void store_lanes(int32_t* p, const Vec& v) {
  std::memcpy(p, &v, sizeof(v));
}

// Each lane clamped to [0, hi].
template <typename Vec>
inline Vec clamp_lanes(const Vec& a, int32_t hi) {
  const Vec zero = {};
  const Vec top = zero + hi;
  return a < zero ? zero : (a > top ? top : a);
}

// floor of lanes in [-2, 2^31): truncation of x + 2 (>= 0), then one down
// where x + 2 was rounded up to the next integer (x = -1e-30 gives 2.0f).
template <typename T>
inline typename Lanes<T>::Int floor_lanes(const Simd<T>& x) {
  using I = typename Lanes<T>::Int;
  I f = __builtin_convertvector(x + 2, I) - 2;
  const auto too_high = __builtin_convertvector(__builtin_convertvector(f, Simd<T>) > x, I);
  return f + too_high;  // mask lanes are -1
}

// What a loop reads of RowTaps: fill() writes only those arrays (writing all of them
// was about half of a one-channel splat's time).
enum TapUse : unsigned {
  kGather = 1,       // corners() and weight: the warp, the splat's value gradient
  kScatter = 2,      // index, inside and weight: the splat, the warp's input gradient
  kFlowGradient = 4, // corners(), fx, fy, moves_x, moves_y
  kPixelMajor = 8    // index, inside and weight, corners read by index (pixel_major.h)
};

// The bilinear taps of the sample points p + flow(p) along one image row.
// Corners k = 0..3 are (y0,x0), (y0,x1), (y1,x0), (y1,x1).
template <typename T>
struct RowTaps {
  int64_t W, Wv;                 // row width, padded to whole SIMD blocks
  std::vector<int32_t> index[4];  // in-plane offset, clamped into the plane
  std::vector<int32_t> inside[4]; // -1 if the corner lies in the image, else 0
  // Rows y0 and y1 read as pairs (x, x + 1) from x = clamp(x0, 0, W - 2) (W >= 2): the pair
  // holds both corners, or at x0 = -1 or W - 1 (shifted = -1) the one inside, swapped.
  std::vector<int32_t> pair[2];
  std::vector<int32_t> shifted;
  std::vector<T> weight[4];       // bilinear weight, 0 for a corner outside the image
  std::vector<T> fx, fy;          // fractional position between the corners
  std::vector<int32_t> moves_x, moves_y;  // -1 where the sample point follows the flow (not clamped/dropped)
  std::vector<T> valid;           // sample point inside [0,W-1] x [0,H-1]

  // corners() reads pairs of adjacent corners (AVX2 and older, W >= 2) or gathers by index.
  static constexpr bool kPairs =
#if defined(EPC_AVX512_GATHER_SCATTER)
      false;
#else
      true;
#endif

  RowTaps(int64_t width, unsigned uses)
      : W(width), Wv((width + kSimdWidth<T> - 1) / kSimdWidth<T> * kSimdWidth<T>),
        shifted(Wv, 0), fx(Wv), fy(Wv), moves_x(Wv), moves_y(Wv), valid(Wv),
        use_pairs_((reads_corners(uses) || (uses & kScatter) != 0) && (uses & kPixelMajor) == 0 && kPairs &&
                   width >= 2),
        use_index_((uses & kPixelMajor) != 0 || ((reads_corners(uses) || (uses & kScatter) != 0) && !use_pairs_)),
        use_weight_((uses & (kGather | kScatter | kPixelMajor)) != 0),
        use_fraction_((uses & kFlowGradient) != 0) {
    pair[0].assign(Wv, 0);
    pair[1].assign(Wv, 0);
    for (int k = 0; k < 4; ++k) {
      index[k].assign(Wv + kSimdWidth<T>, 0);  // one block more: scatter_add_row reads ahead
      inside[k].assign(Wv, 0);  // padding lanes stay outside forever
      weight[k].assign(Wv, T(0));
    }
  }

  // Row i of batch item b (flow_b = flow + b * 2 * H * W). Non-finite points,
  // and points whose every corner is outside (which keeps the integer
  // conversion in range for huge flows), get no corner at all. border: the
  // coordinates are clamped to the image first; as in grid_sample the border
  // itself counts as clamped, so the flow gradient there is zero. valid_row
  // (optional) gets 1 where the point is finite and inside [0,W-1] x [0,H-1].
  void fill(const T* flow_b, int64_t i, int64_t H, bool border, T* valid_row) {
    if (border) fill_impl<true>(flow_b, i, H);
    else fill_impl<false>(flow_b, i, H);
    if (valid_row) std::copy(valid.begin(), valid.begin() + W, valid_row);
  }

 private:
  // One SIMD block of pixels at a time, branch-free: comparisons give lane
  // masks, `mask ? a : b` selects per lane. The arrays are padded to whole
  // blocks; lanes past the row end fall outside the image (inside = 0).
  template <bool kBorder>
  void fill_impl(const T* flow_b, int64_t i, int64_t H) {
    using I = typename Lanes<T>::Int;
    constexpr int64_t N = kSimdWidth<T>;
    const T* u = flow_b + i * W;
    const T* v = flow_b + H * W + i * W;
    const int32_t w32 = static_cast<int32_t>(W), h32 = static_cast<int32_t>(H);
    const Simd<T> zero = {}, one = zero + 1, minus2 = zero - 2;
    const Simd<T> xmax = zero + static_cast<T>(W - 1), ymax = zero + static_cast<T>(H - 1);
    Simd<T> iota;
    for (int64_t l = 0; l < N; ++l) iota[l] = static_cast<T>(l);
    for (int64_t jb = 0; jb < W; jb += N) {
      Simd<T> x = iota + static_cast<T>(jb) + load_partial(u + jb, W - jb);
      Simd<T> y = static_cast<T>(i) + load_partial(v + jb, W - jb);
      store(valid.data() + jb, ((x >= 0) & (x <= xmax) & (y >= 0) & (y <= ymax)) ? one : zero);
      const auto finite = (x - x == 0) & (y - y == 0);  // false for NaN and +-inf
      auto mx = finite, my = finite;
      if constexpr (kBorder) {
        mx &= (x > 0) & (x < xmax);
        my &= (y > 0) & (y < ymax);
        x = x < zero ? zero : (x > xmax ? xmax : x);
        y = y < zero ? zero : (y > ymax ? ymax : y);
      }
      const auto active = finite & (x >= -1) & (x <= xmax + 1) & (y >= -1) & (y <= ymax + 1);
      x = active ? x : minus2;  // every corner outside
      y = active ? y : minus2;
      const I x0 = floor_lanes<T>(x), y0 = floor_lanes<T>(y);
      const Simd<T> ax = x - __builtin_convertvector(x0, Simd<T>);
      const Simd<T> ay = y - __builtin_convertvector(y0, Simd<T>);
      if (use_fraction_) {
        store(fx.data() + jb, ax);
        store(fy.data() + jb, ay);
        store_lanes(moves_x.data() + jb, __builtin_convertvector(mx & active, I));
        store_lanes(moves_y.data() + jb, __builtin_convertvector(my & active, I));
      }
      const I x1 = x0 + 1, y1 = y0 + 1;
      const I inx0 = (x0 >= 0) & (x0 < w32), inx1 = (x1 >= 0) & (x1 < w32);
      const I iny0 = (y0 >= 0) & (y0 < h32), iny1 = (y1 >= 0) & (y1 < h32);
      const I sx0 = clamp_lanes(x0, w32 - 1), sx1 = clamp_lanes(x1, w32 - 1);
      const I sy0 = clamp_lanes(y0, h32 - 1) * w32, sy1 = clamp_lanes(y1, h32 - 1) * w32;
      const I in[4] = {iny0 & inx0, iny0 & inx1, iny1 & inx0, iny1 & inx1};
      const I offset[4] = {sy0 + sx0, sy0 + sx1, sy1 + sx0, sy1 + sx1};
      const Simd<T> w[4] = {(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay};
      if (use_pairs_) {
        const I px = clamp_lanes(x0, std::max<int32_t>(w32 - 2, 0));
        store_lanes(pair[0].data() + jb, sy0 + px);
        store_lanes(pair[1].data() + jb, sy1 + px);
        store_lanes(shifted.data() + jb, x0 != px);
      }
      for (int k = 0; k < 4; ++k) {
        if (use_index_) store_lanes(index[k].data() + jb, offset[k]);
        store_lanes(inside[k].data() + jb, in[k]);
        if (use_weight_)
          store(weight[k].data() + jb, __builtin_convertvector(in[k], typename Lanes<T>::Mask) ? w[k] : zero);
      }
    }
  }

 public:
  Simd<T> corner(const T* plane, int k, int64_t jb) const {
    return masked_gather(plane, index[k].data() + jb, inside[k].data() + jb);
  }

  // The four corners' values of one block, 0 where a corner is outside the image.
  void corners(const T* plane, int64_t jb, Simd<T> (&v)[4]) const {
#if !defined(EPC_AVX512_GATHER_SCATTER)   // else Intel's masked gathers: faster than pairs of loads
    if (use_pairs_) {
      using Mask = typename Lanes<T>::Mask;
      const Mask swap = __builtin_convertvector(lanes_at(shifted, jb), Mask);
      for (int r = 0; r < 2; ++r) {
        Simd<T> lo, hi;
        load_pairs(plane, pair[r].data() + jb, lo, hi);
        const Mask in0 = __builtin_convertvector(lanes_at(inside[2 * r], jb), Mask);
        const Mask in1 = __builtin_convertvector(lanes_at(inside[2 * r + 1], jb), Mask);
        v[2 * r] = in0 ? (swap ? hi : lo) : Simd<T>{};
        v[2 * r + 1] = in1 ? (swap ? lo : hi) : Simd<T>{};
      }
      return;
    }
#endif
    for (int k = 0; k < 4; ++k) v[k] = corner(plane, k, jb);
  }

  // Whether the corners go through pair[] and shifted (else index[]).
  bool uses_pairs() const { return use_pairs_; }

  static typename Lanes<T>::Int lanes_at(const std::vector<int32_t>& a, int64_t jb) {
    typename Lanes<T>::Int r;
    std::memcpy(&r, a.data() + jb, sizeof(r));
    return r;
  }

 private:
  static bool reads_corners(unsigned uses) { return (uses & (kGather | kFlowGradient)) != 0; }

  bool use_pairs_, use_index_, use_weight_, use_fraction_;
};

// Offsets into a plane must fit the 32-bit indices of the gathers.
inline void check_plane_size(int64_t H, int64_t W, const char* op) {
  TORCH_CHECK(H * W <= INT32_MAX, op, ": images of more than 2^31 pixels are not supported, got ",
              H, " x ", W);
}

// The bilinear sample of one block from its four corner values.
template <typename T>
inline Simd<T> interpolate(const RowTaps<T>& taps, const Simd<T> (&v)[4], int64_t jb) {
  Simd<T> acc = load(taps.weight[0].data() + jb) * v[0];
  for (int k = 1; k < 4; ++k) acc += load(taps.weight[k].data() + jb) * v[k];
  return acc;
}

// out (B,C,H,W): out[b,c,p] = bilinear sample of src[b,c] at p + flow[b,:,p].
// valid (B,1,H,W) or nullptr.
template <typename T>
void gather_planes(const T* src, const T* flow, T* out, T* valid, int64_t B, int64_t C, int64_t H,
                   int64_t W, bool border) {
  constexpr int64_t VB = kSimdWidth<T>;
  const int64_t HW = H * W;
  parallel_rows(B * H, (C + 4) * W, [&](int64_t begin, int64_t end) {
    RowTaps<T> taps(W, kGather);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / H, i = r % H;
      taps.fill(flow + b * 2 * HW, i, H, border, valid ? valid + b * HW + i * W : nullptr);
      for (int64_t c = 0; c < C; ++c) {
        const T* plane = src + (b * C + c) * HW;
        T* dst = out + (b * C + c) * HW + i * W;
        for (int64_t jb = 0; jb < W; jb += VB) {
          Simd<T> v[4];
          taps.corners(plane, jb, v);
          store_partial(dst + jb, interpolate(taps, v, jb), W - jb);
        }
      }
    }
  });
}

// Row i of batch item b of the flow gradient (taps filled for it): grad_flow[b,:,i,:] =
// sum over c of a[b,c] * d(bilinear sample of sampled[b,c])/dx, /dy, zero where the point
// does not move; gx, gy are scratch rows of taps.Wv. With `gathered` it also writes the
// bilinear samples of sampled[b,c] there (gather_planes), from the same corner reads
// (kGathered: a compile-time choice, so the plain flow gradient's loop has no branch).
template <bool kGathered, typename T>
inline void flow_gradient_row(const RowTaps<T>& taps, const T* a, const T* sampled, int64_t b,
                              int64_t i, int64_t C, int64_t HW, T* gx, T* gy, T* grad_flow,
                              T* gathered) {
  constexpr int64_t VB = kSimdWidth<T>;
  const int64_t W = taps.W;
  std::fill(gx, gx + taps.Wv, T(0));
  std::fill(gy, gy + taps.Wv, T(0));
  for (int64_t c = 0; c < C; ++c) {
    const T* plane = sampled + (b * C + c) * HW;
    const T* arow = a + (b * C + c) * HW + i * W;
    T* out = kGathered ? gathered + (b * C + c) * HW + i * W : nullptr;
    for (int64_t jb = 0; jb < W; jb += VB) {
      Simd<T> v[4];
      taps.corners(plane, jb, v);
      const Simd<T> v00 = v[0], v01 = v[1], v10 = v[2], v11 = v[3];
      const Simd<T> ax = load(taps.fx.data() + jb), ay = load(taps.fy.data() + jb);
      const Simd<T> weight = load_partial(arow + jb, W - jb);
      store(gx + jb, load(gx + jb) + weight * ((1 - ay) * (v01 - v00) + ay * (v11 - v10)));
      store(gy + jb, load(gy + jb) + weight * ((1 - ax) * (v10 - v00) + ax * (v11 - v01)));
      if constexpr (kGathered) store_partial(out + jb, interpolate(taps, v, jb), W - jb);
    }
  }
  T* gu = grad_flow + b * 2 * HW + i * W;
  T* gv = gu + HW;
  for (int64_t j = 0; j < W; ++j) {
    gu[j] = taps.moves_x[j] ? gx[j] : T(0);
    gv[j] = taps.moves_y[j] ? gy[j] : T(0);
  }
}

// plane[0] += lo and plane[1] += hi as one two-lane read-modify-write.
template <typename T>
inline void add_pair(T* plane, T lo, T hi) {
  typedef T Pair __attribute__((vector_size(2 * sizeof(T))));
  Pair sum;
  std::memcpy(&sum, plane, sizeof(sum));
  sum += Pair{lo, hi};
  std::memcpy(plane, &sum, sizeof(sum));
}

// Without a vector scatter (AVX2 and older): the four corner terms of a block of
// pixels are formed in SIMD registers, a corner outside the image selected to 0 (not
// multiplied by its zero weight, which would turn a non-finite value into NaN), then
// added pixel by pixel: targets that collide (neighbours landing on one pixel) need no
// special path, since the adds are in program order. Without pairs (W = 1) each corner is one
// scalar add. With pairs (W >= 2) each image row's two corners are one two-lane add at the
// clamped pair (a slot without a corner adds +0, which changes no sum), and the block's
// even pixels go before its odd ones: along a smooth flow neighbours' pairs overlap by
// one element, and a read of a pair that the store just before it half wrote waits for
// that store (store-to-load forwarding fails), while pixels two apart never overlap.
template <typename T>
inline void scatter_block(T* plane, const RowTaps<T>& taps, const T* val, int64_t jb, int64_t n) {
  constexpr int64_t N = kSimdWidth<T>;
  using Int = typename Lanes<T>::Int;
  using Mask = typename Lanes<T>::Mask;
  const Simd<T> v = load_partial(val + jb, n);
  const Simd<T> zero = {};
  const int64_t lanes = std::min<int64_t>(n, N);
  Simd<T> term[4];
  for (int k = 0; k < 4; ++k) {
    Int in;
    std::memcpy(&in, taps.inside[k].data() + jb, sizeof(in));
    term[k] = __builtin_convertvector(in, Mask) ? load(taps.weight[k].data() + jb) * v : zero;
  }
  if (taps.uses_pairs()) {
    // Corners (x0, x1) of row r into the pair's (low, high) slots, swapped where the pair
    // was shifted to stay inside the row (the corner inside then sits in the other slot).
    const Mask swap = __builtin_convertvector(RowTaps<T>::lanes_at(taps.shifted, jb), Mask);
    T lo[2][N], hi[2][N];
    for (int r = 0; r < 2; ++r) {
      store(lo[r], swap ? term[2 * r + 1] : term[2 * r]);
      store(hi[r], swap ? term[2 * r] : term[2 * r + 1]);
    }
    const int32_t* p0 = taps.pair[0].data() + jb;
    const int32_t* p1 = taps.pair[1].data() + jb;
    for (int64_t parity = 0; parity < 2; ++parity)
      for (int64_t l = parity; l < lanes; l += 2) {
        add_pair(plane + p0[l], lo[0][l], hi[0][l]);
        add_pair(plane + p1[l], lo[1][l], hi[1][l]);
      }
    return;
  }
  T add[4][N];
  for (int k = 0; k < 4; ++k) store(add[k], term[k]);
  const int32_t* i0 = taps.index[0].data() + jb;
  const int32_t* i1 = taps.index[1].data() + jb;
  const int32_t* i2 = taps.index[2].data() + jb;
  const int32_t* i3 = taps.index[3].data() + jb;
  for (int64_t l = 0; l < lanes; ++l) {
    plane[i0[l]] += add[0][l];
    plane[i1[l]] += add[1][l];
    plane[i2[l]] += add[2][l];
    plane[i3[l]] += add[3][l];
  }
}

template <typename T>
void flow_gradient(const T* a, const T* sampled, const T* flow, T* grad_flow, int64_t B, int64_t C,
                   int64_t H, int64_t W, bool border, T* gathered = nullptr);

// out (B,C,H,W), zero-initialised by the caller: out[b,c,corners of
// p + flow[b,:,p]] += weight * values[b,c,p]. With `grad_flow` it also writes
// flow_gradient(values, sampled) there (the warp's backward), from the same taps when
// one task holds all of a batch item's channels.
template <typename T>
void scatter_planes(const T* values, const T* flow, T* out, int64_t B, int64_t C, int64_t H,
                    int64_t W, bool border, const T* sampled = nullptr, T* grad_flow = nullptr) {
  const int64_t HW = H * W;
  // Enough (b, channel-group) tasks to keep every thread busy; any grouping
  // gives the same bits, since a plane is always filled in pixel order.
  const int64_t groups =
      std::min<int64_t>(C, std::max<int64_t>(1, (2 * at::get_num_threads() + B - 1) / B));
  const int64_t group_size = groups > 0 ? (C + groups - 1) / groups : 0;
  // The flow gradient sums over all channels: split into groups, or with no channel (it is
  // then 0), it takes its own pass.
  if (grad_flow && groups != 1) {
    scatter_planes(values, flow, out, B, C, H, W, border);
    flow_gradient(values, sampled, flow, grad_flow, B, C, H, W, border);
    return;
  }
  if (C == 0) return;
  at::parallel_for(0, B * groups, 1, [&](int64_t begin, int64_t end) {
    RowTaps<T> taps(W, kScatter | (grad_flow ? kFlowGradient : 0u));
    std::vector<T> gx(grad_flow ? taps.Wv : 0), gy(grad_flow ? taps.Wv : 0);
    for (int64_t task = begin; task < end; ++task) {
      const int64_t b = task / groups, g = task % groups;
      const int64_t c_begin = g * group_size, c_end = std::min(C, c_begin + group_size);
      for (int64_t i = 0; c_begin < c_end && i < H; ++i) {
        taps.fill(flow + b * 2 * HW, i, H, border, nullptr);
        for (int64_t c = c_begin; c < c_end; ++c) {
          const T* val = values + (b * C + c) * HW + i * W;
          T* plane = out + (b * C + c) * HW;
#if defined(EPC_AVX512_GATHER_SCATTER)
          // A corner outside the image has weight 0 and a clamped in-image index:
          // adding 0 there keeps the loop free of branches. Only a non-finite
          // value would turn 0 * value into NaN; such rows take the select.
          const bool finite_row = all_finite(val, W);
          for (int k = 0; k < 4; ++k) {
            const int32_t* index = taps.index[k].data();
            const int32_t* inside = taps.inside[k].data();
            const T* weight = taps.weight[k].data();
            if (finite_row)
              scatter_add_row(plane, index, weight, val, W);
            else
              for (int64_t j = 0; j < W; ++j) plane[index[j]] += inside[j] ? weight[j] * val[j] : T(0);
          }
#else
          for (int64_t jb = 0; jb < W; jb += kSimdWidth<T>) scatter_block(plane, taps, val, jb, W - jb);
#endif
        }
        if (grad_flow)   // as flow_gradient, with a = values
          flow_gradient_row<false>(taps, values, sampled, b, i, C, HW, gx.data(), gy.data(),
                                   grad_flow, static_cast<T*>(nullptr));
      }
    }
  });
}

// grad_flow (B,2,H,W) = d/dflow of sum_{c,p} a[b,c,p] * sample(sampled[b,c])(p + flow).
// Exactly zero wherever the sample point does not follow the flow. With `gathered`
// (B,C,H,W) it also writes gather_planes(sampled) there from the same taps and corner
// reads: the splat's backward needs both.
template <typename T>
void flow_gradient(const T* a, const T* sampled, const T* flow, T* grad_flow, int64_t B, int64_t C,
                   int64_t H, int64_t W, bool border, T* gathered) {
  const int64_t HW = H * W;
  parallel_rows(B * H, (C + 4) * W, [&](int64_t begin, int64_t end) {
    RowTaps<T> taps(W, kFlowGradient | (gathered ? kGather : 0u));
    std::vector<T> gx(taps.Wv), gy(taps.Wv);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / H, i = r % H;
      taps.fill(flow + b * 2 * HW, i, H, border, nullptr);
      if (gathered)
        flow_gradient_row<true>(taps, a, sampled, b, i, C, HW, gx.data(), gy.data(), grad_flow, gathered);
      else
        flow_gradient_row<false>(taps, a, sampled, b, i, C, HW, gx.data(), gy.data(), grad_flow, gathered);
    }
  });
}

}  // namespace epc
