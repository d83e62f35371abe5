// Shared by every operator file: argument checks and the parallel loop.
//
// Only light ATen headers are included here (no torch/extension.h): each
// translation unit that includes torch headers costs 20-40 s to compile on
// two cores, and the full header set roughly doubles that.
#pragma once

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/empty_like.h>
#include <ATen/ops/zeros.h>
#include <ATen/ops/zeros_like.h>
#include <c10/util/irange.h>
#include <torch/library.h>

#include <cmath>
#if defined(__AVX512F__)
#include <immintrin.h>
#endif
#include <cstdint>
#include <cstring>
#include <string>

namespace epc {

// The Python layer validates arguments with friendlier messages; these checks
// guard direct callers of torch.ops.epc.* so that no kernel ever sees a tensor
// it could read out of bounds.
inline void check_float_cpu(const at::Tensor& t, const char* name) {
  TORCH_CHECK(t.defined(), "epc: argument '", name, "' is undefined");
  TORCH_CHECK(t.device().is_cpu(), "epc: argument '", name,
              "' must be a CPU tensor for the C++ kernel, got ", t.device());
  TORCH_CHECK(t.scalar_type() == at::kFloat || t.scalar_type() == at::kDouble,
              "epc: argument '", name, "' must be float32 or float64, got ",
              t.scalar_type());
}

inline void check_rank(const at::Tensor& t, int64_t rank, const char* name,
                       const char* layout) {
  TORCH_CHECK(t.dim() == rank, "epc: argument '", name, "' must have shape ",
              layout, " (", rank, " dimensions), got ", t.sizes());
}

inline void check_same_dtype(const at::Tensor& a, const char* an,
                             const at::Tensor& b, const char* bn) {
  TORCH_CHECK(a.scalar_type() == b.scalar_type(), "epc: arguments '", an,
              "' and '", bn, "' must have the same dtype, got ",
              a.scalar_type(), " and ", b.scalar_type());
}

// flow (B,2,H,W) matching the batch and spatial size of `other` (B,*,H,W).
inline void check_flow_like(const at::Tensor& flow, const at::Tensor& other,
                            const char* other_name) {
  check_float_cpu(flow, "flow");
  check_rank(flow, 4, "flow", "(B, 2, H, W)");
  TORCH_CHECK(flow.size(1) == 2,
              "epc: argument 'flow' must have exactly 2 channels (u, v), got ",
              flow.size(1));
  TORCH_CHECK(flow.size(0) == other.size(0) && flow.size(2) == other.size(2) &&
                  flow.size(3) == other.size(3),
              "epc: argument 'flow' must have the batch and spatial size of '",
              other_name, "' ", other.sizes(), ", got ", flow.sizes());
  check_same_dtype(other, other_name, flow, "flow");
}

// Gradient tensors arriving from autograd have the output's shape.
inline void check_grad(const at::Tensor& grad, at::IntArrayRef sizes,
                       const char* name) {
  check_float_cpu(grad, name);
  TORCH_CHECK(grad.sizes() == sizes, "epc: argument '", name,
              "' must have shape ", sizes, ", got ", grad.sizes());
}

// Placeholder returned by a backward operator for a gradient nobody asked
// for: a zero-element tensor (the Python layer turns it into None).
inline at::Tensor no_grad_placeholder(const at::Tensor& like) {
  return at::empty({0}, like.options());
}

// The widest vector register of the target as a GCC/Clang vector type: 64 bytes with
// AVX-512, 32 with AVX2, 16 otherwise (the portable x86-64 baseline, SSE2). A vector
// wider than the registers is legal but GCC lowers many of its integer and select
// operations to scalar code through the stack (it made the bilinear taps 10x slower on
// AVX2), so the width follows the target. load/store are unaligned.
#if defined(__AVX512F__)
constexpr int kVectorBytes = 64;
#elif defined(__AVX2__)
constexpr int kVectorBytes = 32;
#else
constexpr int kVectorBytes = 16;
#endif
template <typename T>
struct SimdOf;
template <>
struct SimdOf<float> {
  typedef float type __attribute__((vector_size(kVectorBytes)));
};
template <>
struct SimdOf<double> {
  typedef double type __attribute__((vector_size(kVectorBytes)));
};
template <typename T>
using Simd = typename SimdOf<T>::type;
template <typename T>
constexpr int64_t kSimdWidth = kVectorBytes / sizeof(T);

template <typename T>
inline Simd<T> load(const T* p) {
  Simd<T> v;
  std::memcpy(&v, p, sizeof(v));
  return v;
}
template <typename T>
inline void store(T* p, const Simd<T>& v) {
  std::memcpy(p, &v, sizeof(v));
}

// First n values of p, zeros after (a block at the end of a row). AVX-512 has masked loads
// (the lanes masked off are not read); elsewhere, and in AddressSanitizer builds (whose checks
// would take a masked load for a full one), element by element.
template <typename T>
inline Simd<T> load_partial(const T* p, int64_t n) {
  if (n >= kSimdWidth<T>) return load(p);
  if (n <= 0) return Simd<T>{};
#if defined(__AVX512F__) && !defined(__SANITIZE_ADDRESS__)
  const auto mask = static_cast<uint16_t>((1u << n) - 1);
  if constexpr (sizeof(T) == 4) return (Simd<T>)_mm512_maskz_loadu_ps(mask, p);
  else return (Simd<T>)_mm512_maskz_loadu_pd(static_cast<uint8_t>(mask), p);
#else
  Simd<T> r = {};
  for (int64_t v = 0; v < n; ++v) r[v] = p[v];
  return r;
#endif
}

// The first n lanes of value to p (masked stores as load_partial's loads).
template <typename T>
inline void store_partial(T* p, const Simd<T>& value, int64_t n) {
  if (n >= kSimdWidth<T>) return store(p, value);
  if (n <= 0) return;
#if defined(__AVX512F__) && !defined(__SANITIZE_ADDRESS__)
  const auto mask = static_cast<uint16_t>((1u << n) - 1);
  if constexpr (sizeof(T) == 4) _mm512_mask_storeu_ps(p, mask, (__m512)value);
  else _mm512_mask_storeu_pd(p, static_cast<uint8_t>(mask), (__m512d)value);
#else
  for (int64_t v = 0; v < n; ++v) p[v] = value[v];
#endif
}

// Rows (b, i) of a (B, *, H, W) problem, split over threads. Chunks of at
// least `grain` rows keep the per-chunk scratch buffers amortised.
template <typename F>
inline void parallel_rows(int64_t rows, int64_t work_per_row, const F& body) {
  const int64_t grain = std::max<int64_t>(1, 32768 / std::max<int64_t>(1, work_per_row));
  at::parallel_for(0, rows, grain, body);
}

}  // namespace epc
