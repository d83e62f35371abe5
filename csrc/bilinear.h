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
// The taps of a row are computed once, a SIMD block of pixels at a time, and
// reused for every channel. The loops then take a pixel at a time with all of
// its channels, its four corners as two pairs of horizontal neighbours (Slots);
// Intel's AVX-512 and one-pixel-wide images take blocks of pixels by index
// instead (masked gathers). A corner outside the image never reaches the
// result (masked), not multiplied by a zero weight: a NaN or inf elsewhere in
// the plane must not leak into it.
#pragma once

#include "common.h"

#include <algorithm>
#include <type_traits>
#include <utility>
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

// The four corners of one pixel's tap as two pairs of horizontal neighbours, the "slots":
// (plane[p0], plane[p0 + 1], plane[p1], plane[p1 + 1]) with p0, p1 the pairs of image rows
// y0 and y1 (RowTaps::pair). A pixel is handled whole, all of its channels at once: its
// taps are read once, each channel's corners are two 2-lane loads at the same offsets, and
// the arithmetic is on 4-lane vectors. Against blocks of 16 pixels assembled lane by lane
// from the same pair loads (AMD EPYC, Zen 4, one thread) the warp of a 3-channel image took
// 0.71-0.76x the time forward+backward (its backward's scatter and flow gradient share each
// pixel's taps and reads), a 3-channel splat 0.79-0.85x, a one-channel splat 0.90-1.03x.
template <typename T>
struct Slots {
  typedef T Pair __attribute__((vector_size(2 * sizeof(T))));
  typedef T Quad __attribute__((vector_size(4 * sizeof(T))));
  using Bits = std::conditional_t<sizeof(T) == 4, int32_t, int64_t>;
  typedef Bits Keep __attribute__((vector_size(4 * sizeof(T))));   // all ones: the slot holds a corner

  static Quad load(const T* plane, int32_t p0, int32_t p1) {
    Pair top, bottom;   // memcpy: the pairs are only element-aligned
    std::memcpy(&top, plane + p0, sizeof(top));
    std::memcpy(&bottom, plane + p1, sizeof(bottom));
    return __builtin_shufflevector(top, bottom, 0, 1, 2, 3);
  }
  static Quad load4(const T* p) {
    Quad q;
    std::memcpy(&q, p, sizeof(q));
    return q;
  }
  static Keep load_keep(const Bits* p) {
    Keep k;
    std::memcpy(&k, p, sizeof(k));
    return k;
  }
  // The corners where the slot holds one, 0 elsewhere (a NaN in a slot without a corner
  // must not reach the result, so this is a select, not a product with a zero weight).
  static Quad kept(const Quad& q, const Keep& keep) { return (Quad)((Keep)q & keep); }
  // plane[p0, p0 + 1] += q[0, 1], then plane[p1, p1 + 1] += q[2, 3]: two read-modify-writes
  // in turn, since the two pairs are the same pair where a row is clamped (y0 = -1 or H - 1).
  static void add(T* plane, int32_t p0, int32_t p1, const Quad& q) {
    Pair sum;
    std::memcpy(&sum, plane + p0, sizeof(sum));
    sum += __builtin_shufflevector(q, q, 0, 1);
    std::memcpy(plane + p0, &sum, sizeof(sum));
    std::memcpy(&sum, plane + p1, sizeof(sum));
    sum += __builtin_shufflevector(q, q, 2, 3);
    std::memcpy(plane + p1, &sum, sizeof(sum));
  }
  // The bilinear sample: the slots' terms, row y0's and row y1's added first.
  static T sum(const Quad& terms) {
    const Pair s = __builtin_shufflevector(terms, terms, 0, 1) + __builtin_shufflevector(terms, terms, 2, 3);
    return s[0] + s[1];
  }
};

// (a[0], b[0], a[1], b[1], ...) of the low (kHigh false) or high halves of a and b.
template <bool kHigh, typename V, size_t... I>
inline V zip(const V& a, const V& b, std::index_sequence<I...>) {
  constexpr size_t n = sizeof...(I);
  return __builtin_shufflevector(a, b, ((I % 2 ? n : 0) + (kHigh ? n / 2 : 0) + I / 2)...);
}

// Four SIMD blocks of per-pixel values, s[k][l] for pixel l, written pixel by pixel:
// out[4 * l + k] = s[k][l] (two rounds of zips: (s0, s2) and (s1, s3), then those).
template <typename V, typename E>
inline void store_interleaved(const V (&s)[4], E* out) {
  constexpr size_t n = sizeof(V) / sizeof(E);
  const auto lanes = std::make_index_sequence<n>{};
  const V e[2] = {zip<false>(s[0], s[2], lanes), zip<true>(s[0], s[2], lanes)};
  const V f[2] = {zip<false>(s[1], s[3], lanes), zip<true>(s[1], s[3], lanes)};
  for (int h = 0; h < 2; ++h) {
    const V lo = zip<false>(e[h], f[h], lanes), hi = zip<true>(e[h], f[h], lanes);
    std::memcpy(out + 2 * h * n, &lo, sizeof(V));
    std::memcpy(out + (2 * h + 1) * n, &hi, sizeof(V));
  }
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
  kGather = 1,       // the corners and their weights: the warp, the splat's value gradient
  kScatter = 2,      // the corners and their weights: the splat, the warp's input gradient
  kFlowGradient = 4, // the corners, fx, fy, moves_x, moves_y
  kPixelMajor = 8    // index, inside and weight, corners read by index (pixel_major.h)
};

// The bilinear taps of the sample points p + flow(p) along one image row.
// Corners k = 0..3 are (y0,x0), (y0,x1), (y1,x0), (y1,x1). A plane-major loop reads them
// through the slots (Slots<T>) where it can (uses_slots(): W >= 2, not Intel's AVX-512),
// otherwise by index.
template <typename T>
struct RowTaps {
  using Bits = typename Slots<T>::Bits;
  int64_t W, Wv;                 // row width, padded to whole SIMD blocks
  std::vector<int32_t> index[4];  // in-plane offset, clamped into the plane
  std::vector<int32_t> inside[4]; // -1 if the corner lies in the image, else 0
  std::vector<T> weight[4];       // bilinear weight, 0 for a corner outside the image
  // Slots: rows y0 and y1 read as pairs (x, x + 1) from x = clamp(x0, 0, W - 2): the pair
  // holds both corners, or at x0 = -1 or W - 1 (shifted = -1) the one inside, swapped.
  std::vector<int32_t> pair[2];
  std::vector<int32_t> shifted;
  std::vector<T> slot_weight;     // 4 per pixel: the weight of each slot's corner, 0 for none
  std::vector<Bits> slot_keep;    // 4 per pixel: all ones where the slot holds a corner inside
  std::vector<int32_t> whole;     // -1 where all four corners are inside (every slot kept)
  std::vector<T> fx, fy;          // fractional position between the corners
  std::vector<int32_t> moves_x, moves_y;  // -1 where the sample point follows the flow (not clamped/dropped)

  // Slots on AVX2 and older and on AMD's AVX-512; Intel's AVX-512 gathers by index.
  static constexpr bool kSlots =
#if defined(EPC_AVX512_GATHER_SCATTER)
      false;
#else
      true;
#endif

  RowTaps(int64_t width, unsigned uses)
      : W(width), Wv((width + kSimdWidth<T> - 1) / kSimdWidth<T> * kSimdWidth<T>),
        fx(Wv), fy(Wv), moves_x(Wv), moves_y(Wv),
        use_slots_((uses & (kGather | kScatter | kFlowGradient)) != 0 && (uses & kPixelMajor) == 0 &&
                   kSlots && width >= 2),
        use_index_((uses & kPixelMajor) != 0 || ((uses & (kGather | kScatter | kFlowGradient)) != 0 && !use_slots_)),
        use_weight_((uses & (kGather | kScatter | kPixelMajor)) != 0),
        use_fraction_((uses & kFlowGradient) != 0) {
    if (use_slots_) {
      pair[0].assign(Wv, 0);
      pair[1].assign(Wv, 0);
      shifted.assign(Wv, 0);
      whole.assign(Wv, 0);
      slot_keep.assign(4 * Wv, 0);
      if (use_weight_) slot_weight.assign(4 * Wv, T(0));
      return;
    }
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
    if (border) fill_impl<true>(flow_b, i, H, valid_row);
    else fill_impl<false>(flow_b, i, H, valid_row);
  }

  // Whether the loops go through the slots (else index, inside and weight).
  bool uses_slots() const { return use_slots_; }

 private:
  // One SIMD block of pixels at a time, branch-free: comparisons give lane
  // masks, `mask ? a : b` selects per lane. The arrays are padded to whole
  // blocks; lanes past the row end fall outside the image (inside = 0).
  template <bool kBorder>
  void fill_impl(const T* flow_b, int64_t i, int64_t H, T* valid_row) {
    using I = typename Lanes<T>::Int;
    typedef uint32_t U __attribute__((vector_size(sizeof(I))));
    const I zero_i = {};
    using Mask = typename Lanes<T>::Mask;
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
      if (valid_row)
        store_partial(valid_row + jb, ((x >= 0) & (x <= xmax) & (y >= 0) & (y <= ymax)) ? one : zero, W - jb);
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
      // 0 <= x0 < W as one unsigned comparison (a negative x0 wraps to a large value).
      const I inx0 = (U)x0 < (U)(zero_i + w32), inx1 = (U)x1 < (U)(zero_i + w32);
      const I iny0 = (U)y0 < (U)(zero_i + h32), iny1 = (U)y1 < (U)(zero_i + h32);
      const I sy0 = clamp_lanes(y0, h32 - 1) * w32, sy1 = clamp_lanes(y1, h32 - 1) * w32;
      const I in[4] = {iny0 & inx0, iny0 & inx1, iny1 & inx0, iny1 & inx1};
      Simd<T> w[4] = {(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay};
      Mask keep[4];
      for (int k = 0; k < 4; ++k) {
        keep[k] = __builtin_convertvector(in[k], Mask);
        w[k] = keep[k] ? w[k] : zero;
      }
      if (use_slots_) {
        const I px = clamp_lanes(x0, w32 - 2);
        const I swap = x0 != px;
        store_lanes(pair[0].data() + jb, sy0 + px);
        store_lanes(pair[1].data() + jb, sy1 + px);
        store_lanes(shifted.data() + jb, swap);
        store_lanes(whole.data() + jb, in[0] & in[1] & in[2] & in[3]);
        // Corner (row r, x0) goes to slot 2r, (r, x1) to 2r + 1; swapped where shifted.
        const Mask swapped = __builtin_convertvector(swap, Mask);
        Mask slot_keep_block[4];
        Simd<T> slot_weight_block[4];
        for (int r = 0; r < 2; ++r)
          for (int side = 0; side < 2; ++side) {
            const int k = 2 * r + side, other = 2 * r + 1 - side;
            slot_keep_block[k] = swapped ? keep[other] : keep[k];
            slot_weight_block[k] = swapped ? w[other] : w[k];
          }
        static_assert(sizeof(Bits) == sizeof(T), "a slot's mask has its value's width");
        store_interleaved(slot_keep_block, slot_keep.data() + 4 * jb);
        if (use_weight_) store_interleaved(slot_weight_block, slot_weight.data() + 4 * jb);
        continue;
      }
      const I sx0 = clamp_lanes(x0, w32 - 1), sx1 = clamp_lanes(x1, w32 - 1);
      const I offset[4] = {sy0 + sx0, sy0 + sx1, sy1 + sx0, sy1 + sx1};
      for (int k = 0; k < 4; ++k) {
        if (use_index_) store_lanes(index[k].data() + jb, offset[k]);
        store_lanes(inside[k].data() + jb, in[k]);
        if (use_weight_) store(weight[k].data() + jb, w[k]);
      }
    }
  }

 public:
  Simd<T> corner(const T* plane, int k, int64_t jb) const {
    return masked_gather(plane, index[k].data() + jb, inside[k].data() + jb);
  }

  // The four corners' values of one block by index, 0 where a corner is outside the image.
  void corners(const T* plane, int64_t jb, Simd<T> (&v)[4]) const {
    for (int k = 0; k < 4; ++k) v[k] = corner(plane, k, jb);
  }

  static typename Lanes<T>::Int lanes_at(const std::vector<int32_t>& a, int64_t jb) {
    typename Lanes<T>::Int r;
    std::memcpy(&r, a.data() + jb, sizeof(r));
    return r;
  }

 private:
  bool use_slots_, use_index_, use_weight_, use_fraction_;
};

// Offsets into a plane must fit the 32-bit indices of the gathers.
inline void check_plane_size(int64_t H, int64_t W, const char* op) {
  TORCH_CHECK(H * W <= INT32_MAX, op, ": images of more than 2^31 pixels are not supported, got ",
              H, " x ", W);
}

// The bilinear sample of one block from its four corner values (by index).
template <typename T>
inline Simd<T> interpolate(const RowTaps<T>& taps, const Simd<T> (&v)[4], int64_t jb) {
  Simd<T> acc = load(taps.weight[0].data() + jb) * v[0];
  for (int k = 1; k < 4; ++k) acc += load(taps.weight[k].data() + jb) * v[k];
  return acc;
}

// One pixel's slots (taps filled with uses_slots()).
template <typename T>
struct PixelSlots {
  int32_t p0, p1;
  typename Slots<T>::Keep keep;
  PixelSlots(const RowTaps<T>& taps, int64_t j)
      : p0(taps.pair[0][j]), p1(taps.pair[1][j]), keep(Slots<T>::load_keep(taps.slot_keep.data() + 4 * j)) {}
  typename Slots<T>::Quad corners(const T* plane) const { return Slots<T>::kept(Slots<T>::load(plane, p0, p1), keep); }
};

// body(std::integral_constant<int64_t, C>) for C = 1..4, else body(integral_constant 0): the
// per-pixel loops over channels unrolled for the usual counts (with the count known only
// at run time a one-channel splat took 1.2x longer), kC = 0 meaning "C, at run time".
template <typename F>
inline void with_channel_count(int64_t C, const F& body) {
  switch (C) {
    case 1: return body(std::integral_constant<int64_t, 1>{});
    case 2: return body(std::integral_constant<int64_t, 2>{});
    case 3: return body(std::integral_constant<int64_t, 3>{});
    case 4: return body(std::integral_constant<int64_t, 4>{});
    default: return body(std::integral_constant<int64_t, 0>{});
  }
}

// dst[c * HW + j] = bilinear sample of src[c * HW + ...] for the row's pixels j and channels
// c < C (kC: with_channel_count). A pixel with all four corners inside the image skips the
// select: its two pairs are both corners.
template <int64_t kC, typename T>
inline void gather_row_slots(const RowTaps<T>& taps, const T* src, int64_t C, int64_t HW, T* dst) {
  using Pair = typename Slots<T>::Pair;
  const int64_t n = kC ? kC : C;
  for (int64_t j = 0; j < taps.W; ++j) {
    const auto w = Slots<T>::load4(taps.slot_weight.data() + 4 * j);
    if (taps.whole[j]) {
      const int32_t p0 = taps.pair[0][j], p1 = taps.pair[1][j];
      const Pair w_top = __builtin_shufflevector(w, w, 0, 1), w_bottom = __builtin_shufflevector(w, w, 2, 3);
      for (int64_t c = 0; c < n; ++c) {
        Pair top, bottom;
        std::memcpy(&top, src + c * HW + p0, sizeof(top));
        std::memcpy(&bottom, src + c * HW + p1, sizeof(bottom));
        const Pair s = top * w_top + bottom * w_bottom;
        dst[c * HW + j] = s[0] + s[1];
      }
      continue;
    }
    const PixelSlots<T> px(taps, j);
    for (int64_t c = 0; c < n; ++c) dst[c * HW + j] = Slots<T>::sum(px.corners(src + c * HW) * w);
  }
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
      if (taps.uses_slots()) {
        with_channel_count(C, [&](auto kC) {
          gather_row_slots<kC()>(taps, src + b * C * HW, C, HW, out + b * C * HW + i * W);
        });
        continue;
      }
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

// Elements 0, 2, 4, ... (kOdd false) or 1, 3, 5, ... of a followed by b.
template <bool kOdd, typename V, size_t... I>
inline V unzip(const V& a, const V& b, std::index_sequence<I...>) {
  return __builtin_shufflevector(a, b, (2 * I + (kOdd ? 1 : 0))...);
}

// The per-pixel values at[4 * (jb + l) + k] of one block of pixels, one vector per slot k.
template <typename T>
inline void load_unzipped(const T* at, Simd<T> (&s)[4]) {
  constexpr int64_t N = kSimdWidth<T>;
  const auto lanes = std::make_index_sequence<N>{};
  Simd<T> q[4];
  for (int h = 0; h < 4; ++h) q[h] = load(at + h * N);
  const Simd<T> even[2] = {unzip<false>(q[0], q[1], lanes), unzip<false>(q[2], q[3], lanes)};
  const Simd<T> odd[2] = {unzip<true>(q[0], q[1], lanes), unzip<true>(q[2], q[3], lanes)};
  s[0] = unzip<false>(even[0], even[1], lanes);
  s[1] = unzip<false>(odd[0], odd[1], lanes);
  s[2] = unzip<true>(even[0], even[1], lanes);
  s[3] = unzip<true>(odd[0], odd[1], lanes);
}

// grad_flow's row from sums[4 * j ...], the slots' values weighted by the a of every
// channel and summed over channels: d/dx and d/dy of the bilinear form at (fx, fy), the
// slots put back in corner order where shifted, zero where the point does not move. A
// block of pixels at a time, the sums unzipped into one vector per slot. sums must be
// readable to 4 * taps.Wv. With a_row (one channel) the sums are the slots' values alone,
// multiplied by a here, and `gathered` (if given) gets their bilinear sample.
template <typename T>
inline void flow_gradient_from_sums(const RowTaps<T>& taps, const T* sums, T* gu, T* gv,
                                    const T* a_row = nullptr, T* gathered = nullptr) {
  using Mask = typename Lanes<T>::Mask;
  constexpr int64_t N = kSimdWidth<T>;
  for (int64_t jb = 0; jb < taps.W; jb += N) {
    const int64_t n = taps.W - jb;
    Simd<T> s[4];
    load_unzipped(sums + 4 * jb, s);
    if (a_row) {
      if (gathered) {
        Simd<T> w[4];
        load_unzipped(taps.slot_weight.data() + 4 * jb, w);
        store_partial(gathered + jb, (w[0] * s[0] + w[2] * s[2]) + (w[1] * s[1] + w[3] * s[3]), n);
      }
      const Simd<T> a = load_partial(a_row + jb, n);
      for (int k = 0; k < 4; ++k) s[k] *= a;
    }
    const Mask swap = __builtin_convertvector(RowTaps<T>::lanes_at(taps.shifted, jb), Mask);
    for (int r = 0; r < 2; ++r) {
      const Simd<T> lo = s[2 * r], hi = s[2 * r + 1];
      s[2 * r] = swap ? hi : lo;
      s[2 * r + 1] = swap ? lo : hi;
    }
    const Simd<T> ax = load(taps.fx.data() + jb), ay = load(taps.fy.data() + jb);
    const Simd<T> du = (1 - ay) * (s[1] - s[0]) + ay * (s[3] - s[2]);
    const Simd<T> dv = (1 - ax) * (s[2] - s[0]) + ax * (s[3] - s[1]);
    const Mask mx = __builtin_convertvector(RowTaps<T>::lanes_at(taps.moves_x, jb), Mask);
    const Mask my = __builtin_convertvector(RowTaps<T>::lanes_at(taps.moves_y, jb), Mask);
    store_partial(gu + jb, mx ? du : Simd<T>{}, n);
    store_partial(gv + jb, my ? dv : Simd<T>{}, n);
  }
}

// sums[4 * j ...] = sum over channels c < C of a_row[c * HW + j] * the slots of
// sampled[c * HW + ...] at pixel j (flow_gradient_from_sums turns them into the flow
// gradient); with kGathered also gathered[c * HW + j] = the bilinear sample, from the same
// corner reads.
template <bool kGathered, int64_t kC, typename T>
inline void flow_sums_row_slots(const RowTaps<T>& taps, const T* a_row, const T* sampled, int64_t C,
                                int64_t HW, T* sums, T* gathered) {
  const int64_t n = kC ? kC : C;
  for (int64_t j = 0; j < taps.W; ++j) {
    const PixelSlots<T> px(taps, j);
    typename Slots<T>::Quad sum = {}, w = {};
    if constexpr (kGathered) w = Slots<T>::load4(taps.slot_weight.data() + 4 * j);
    for (int64_t c = 0; c < n; ++c) {
      const auto v = px.corners(sampled + c * HW);
      sum += a_row[c * HW + j] * v;
      if constexpr (kGathered) gathered[c * HW + j] = Slots<T>::sum(v * w);
    }
    std::memcpy(sums + 4 * j, &sum, sizeof(sum));
  }
}

// Row i of batch item b of the flow gradient (taps filled for it): grad_flow[b,:,i,:] =
// sum over c of a[b,c] * d(bilinear sample of sampled[b,c])/dx, /dy, zero where the point
// does not move; gx, gy are scratch rows of taps.Wv (4 * taps.Wv with slots). With
// `gathered` it also writes the bilinear samples of sampled[b,c] there (gather_planes), from
// the same corner reads (kGathered: a compile-time choice, so the plain flow gradient's
// loop has no branch).
template <bool kGathered, typename T>
inline void flow_gradient_row(const RowTaps<T>& taps, const T* a, const T* sampled, int64_t b,
                              int64_t i, int64_t C, int64_t HW, T* gx, T* gy, T* grad_flow,
                              T* gathered) {
  constexpr int64_t VB = kSimdWidth<T>;
  const int64_t W = taps.W;
  T* gu = grad_flow + b * 2 * HW + i * W;
  T* gv = gu + HW;
  if (taps.uses_slots() && C == 1) {   // the corners alone per pixel, the rest in SIMD blocks
    const T* plane = sampled + b * HW;
    for (int64_t j = 0; j < W; ++j) {
      const auto v = PixelSlots<T>(taps, j).corners(plane);
      std::memcpy(gx + 4 * j, &v, sizeof(v));
    }
    flow_gradient_from_sums(taps, gx, gu, gv, a + b * HW + i * W, kGathered ? gathered + b * HW + i * W : nullptr);
    return;
  }
  if (taps.uses_slots()) {
    with_channel_count(C, [&](auto kC) {
      flow_sums_row_slots<kGathered, kC()>(taps, a + b * C * HW + i * W, sampled + b * C * HW, C, HW,
                                           gx, kGathered ? gathered + b * C * HW + i * W : nullptr);
    });
    flow_gradient_from_sums(taps, gx, gu, gv);
    return;
  }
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
  for (int64_t j = 0; j < W; ++j) {
    gu[j] = taps.moves_x[j] ? gx[j] : T(0);
    gv[j] = taps.moves_y[j] ? gy[j] : T(0);
  }
}

// Row i of planes c_begin..c_begin + C of batch item b scattered through the slots:
// out[c, corners] += weight * values[c, p] (kC: with_channel_count). A pixel's terms are
// formed as one 4-lane vector, a slot without a corner selected to 0 (not multiplied by its
// zero weight, which would turn a non-finite value into NaN), and added as two pair
// read-modify-writes. In each block of 16 pixels the even ones go before the odd ones:
// along a smooth flow neighbours' pairs overlap by one element, and a read of a pair that
// the store just before it half wrote waits for that store (store-to-load forwarding
// fails), while pixels two apart never overlap. With kSums it also forms the flow
// gradient's sums (flow_sums_row_slots, a = values) from sampled's corners.
template <bool kSums, int64_t kC, typename T>
inline void scatter_row_slots(const RowTaps<T>& taps, const T* values, T* out, int64_t C, int64_t HW,
                              int64_t i, const T* sampled, T* sums) {
  const int64_t W = taps.W, n = kC ? kC : C;
  constexpr int64_t kBlock = 16;
  for (int64_t jb = 0; jb < W; jb += kBlock)
    for (int64_t parity = 0; parity < 2; ++parity)
      for (int64_t j = jb + parity; j < std::min(W, jb + kBlock); j += 2) {
        const PixelSlots<T> px(taps, j);
        const auto w = Slots<T>::load4(taps.slot_weight.data() + 4 * j);
        typename Slots<T>::Quad sum = {};
        for (int64_t c = 0; c < n; ++c) {
          const T value = values[c * HW + i * W + j];
          Slots<T>::add(out + c * HW, px.p0, px.p1, Slots<T>::kept(value * w, px.keep));
          if constexpr (kSums) sum += value * px.corners(sampled + c * HW);
        }
        if constexpr (kSums) std::memcpy(sums + 4 * j, &sum, sizeof(sum));
      }
}

// Without a vector scatter, by index (W = 1): each corner's term formed in SIMD registers,
// a corner outside the image selected to 0, then added pixel by pixel in program order.
template <typename T>
inline void scatter_block(T* plane, const RowTaps<T>& taps, const T* val, int64_t jb, int64_t n) {
  constexpr int64_t N = kSimdWidth<T>;
  using Int = typename Lanes<T>::Int;
  using Mask = typename Lanes<T>::Mask;
  const Simd<T> v = load_partial(val + jb, n);
  const Simd<T> zero = {};
  const int64_t lanes = std::min<int64_t>(n, N);
  T add[4][N];
  for (int k = 0; k < 4; ++k) {
    Int in;
    std::memcpy(&in, taps.inside[k].data() + jb, sizeof(in));
    store(add[k], __builtin_convertvector(in, Mask) ? load(taps.weight[k].data() + jb) * v : zero);
  }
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
    std::vector<T> gx(grad_flow ? 4 * taps.Wv : 0), gy(grad_flow ? taps.Wv : 0);
    for (int64_t task = begin; task < end; ++task) {
      const int64_t b = task / groups, g = task % groups;
      const int64_t c_begin = g * group_size, c_end = std::min(C, c_begin + group_size);
      for (int64_t i = 0; c_begin < c_end && i < H; ++i) {
        taps.fill(flow + b * 2 * HW, i, H, border, nullptr);
        if (taps.uses_slots()) {   // with the flow gradient's sums from the same corner reads
          const int64_t offset = (b * C + c_begin) * HW;
          with_channel_count(c_end - c_begin, [&](auto kC) {
            if (grad_flow)
              scatter_row_slots<true, kC()>(taps, values + offset, out + offset, c_end - c_begin, HW, i,
                                            sampled + offset, gx.data());
            else
              scatter_row_slots<false, kC()>(taps, values + offset, out + offset, c_end - c_begin, HW, i,
                                             static_cast<const T*>(nullptr), static_cast<T*>(nullptr));
          });
          if (grad_flow) {
            T* gu = grad_flow + b * 2 * HW + i * W;
            flow_gradient_from_sums(taps, gx.data(), gu, gu + HW);
          }
          continue;
        }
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
    std::vector<T> gx(4 * taps.Wv), gy(taps.Wv);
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
