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
// depend on the thread count.
#pragma once

#include "common.h"

#include <vector>

namespace epc {

template <typename T>
struct BilinearTap {
  int64_t offset[4];  // in-plane offsets of corners (y0,x0) (y0,x1) (y1,x0) (y1,x1)
  T weight[4];        // bilinear weights
  bool inside[4];     // corner lies in the image; outside corners are skipped
  T fx, fy;           // fractional position between the corners
  bool moves_x, moves_y;  // the sample point follows the flow (not clamped, not dropped)
};

// Tap for the sample point (x, y) in a H x W plane. Non-finite points, and
// points whose every corner is outside (which also keeps the integer
// conversion in range for huge flows), get a tap with no corner at all.
// border: coordinates are clamped to the image first; as in grid_sample the
// image border counts as clamped, so the gradient there is zero.
template <typename T>
inline BilinearTap<T> make_tap(T x, T y, int64_t H, int64_t W, bool border) {
  BilinearTap<T> t{};
  if (!std::isfinite(x) || !std::isfinite(y)) return t;
  t.moves_x = t.moves_y = true;
  if (border) {
    const T xmax = static_cast<T>(W - 1), ymax = static_cast<T>(H - 1);
    if (x <= 0) { x = 0; t.moves_x = false; }
    else if (x >= xmax) { x = xmax; t.moves_x = false; }
    if (y <= 0) { y = 0; t.moves_y = false; }
    else if (y >= ymax) { y = ymax; t.moves_y = false; }
  }
  if (x < -1 || x > static_cast<T>(W) || y < -1 || y > static_cast<T>(H)) {
    t.moves_x = t.moves_y = false;
    return t;
  }
  const T x0f = std::floor(x), y0f = std::floor(y);
  const int64_t x0 = static_cast<int64_t>(x0f), y0 = static_cast<int64_t>(y0f);
  t.fx = x - x0f;
  t.fy = y - y0f;
  const bool in_x0 = x0 >= 0 && x0 < W, in_x1 = x0 + 1 >= 0 && x0 + 1 < W;
  const bool in_y0 = y0 >= 0 && y0 < H, in_y1 = y0 + 1 >= 0 && y0 + 1 < H;
  const bool in[4] = {in_y0 && in_x0, in_y0 && in_x1, in_y1 && in_x0, in_y1 && in_x1};
  const int64_t off[4] = {y0 * W + x0, y0 * W + x0 + 1, (y0 + 1) * W + x0,
                          (y0 + 1) * W + x0 + 1};
  const T w[4] = {(1 - t.fx) * (1 - t.fy), t.fx * (1 - t.fy), (1 - t.fx) * t.fy,
                  t.fx * t.fy};
  for (int k = 0; k < 4; ++k) {
    t.inside[k] = in[k];
    t.offset[k] = in[k] ? off[k] : 0;
    t.weight[k] = w[k];
  }
  return t;
}

// Taps of row i of batch item b; valid_row (optional) gets 1 where the sample
// point is finite and inside [0, W-1] x [0, H-1] before any clamping.
template <typename T>
inline void fill_row_taps(BilinearTap<T>* taps, T* valid_row, const T* flow_b,
                          int64_t i, int64_t H, int64_t W, bool border) {
  const T* u = flow_b + i * W;
  const T* v = flow_b + H * W + i * W;
  const T xmax = static_cast<T>(W - 1), ymax = static_cast<T>(H - 1);
  for (int64_t j = 0; j < W; ++j) {
    const T x = static_cast<T>(j) + u[j], y = static_cast<T>(i) + v[j];
    taps[j] = make_tap(x, y, H, W, border);
    if (valid_row) valid_row[j] = (x >= 0 && x <= xmax && y >= 0 && y <= ymax) ? 1 : 0;
  }
}

template <typename T>
inline T corner(const BilinearTap<T>& t, const T* plane, int k) {
  return t.inside[k] ? plane[t.offset[k]] : T(0);
}

// out (B,C,H,W): out[b,c,p] = bilinear sample of src[b,c] at p + flow[b,:,p].
// valid (B,1,H,W) or nullptr.
template <typename T>
void gather_planes(const T* src, const T* flow, T* out, T* valid, int64_t B,
                   int64_t C, int64_t H, int64_t W, bool border) {
  const int64_t HW = H * W;
  parallel_rows(B * H, (C + 1) * W, [&](int64_t begin, int64_t end) {
    std::vector<BilinearTap<T>> taps(W);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / H, i = r % H;
      fill_row_taps(taps.data(), valid ? valid + b * HW + i * W : nullptr,
                    flow + b * 2 * HW, i, H, W, border);
      for (int64_t c = 0; c < C; ++c) {
        const T* plane = src + (b * C + c) * HW;
        T* dst = out + (b * C + c) * HW + i * W;
        for (int64_t j = 0; j < W; ++j) {
          const BilinearTap<T>& t = taps[j];
          T acc = 0;
          for (int k = 0; k < 4; ++k) acc += t.weight[k] * corner(t, plane, k);
          dst[j] = acc;
        }
      }
    }
  });
}

// out (B,C,H,W), zero-initialised by the caller: out[b,c,corners of
// p + flow[b,:,p]] += weight * values[b,c,p].
template <typename T>
void scatter_planes(const T* values, const T* flow, T* out, int64_t B, int64_t C,
                    int64_t H, int64_t W, bool border) {
  const int64_t HW = H * W;
  if (C == 0) return;
  // Enough (b, channel-group) tasks to keep every thread busy; any grouping
  // gives the same bits, since a plane is always filled in pixel order.
  const int64_t groups = std::min<int64_t>(
      C, std::max<int64_t>(1, (2 * at::get_num_threads() + B - 1) / B));
  const int64_t group_size = (C + groups - 1) / groups;
  at::parallel_for(0, B * groups, 1, [&](int64_t begin, int64_t end) {
    std::vector<BilinearTap<T>> taps(W);
    for (int64_t task = begin; task < end; ++task) {
      const int64_t b = task / groups, g = task % groups;
      const int64_t c_begin = g * group_size, c_end = std::min(C, c_begin + group_size);
      if (c_begin >= c_end) continue;
      for (int64_t i = 0; i < H; ++i) {
        fill_row_taps(taps.data(), static_cast<T*>(nullptr), flow + b * 2 * HW, i,
                      H, W, border);
        for (int64_t c = c_begin; c < c_end; ++c) {
          const T* val = values + (b * C + c) * HW + i * W;
          T* plane = out + (b * C + c) * HW;
          for (int64_t j = 0; j < W; ++j) {
            const BilinearTap<T>& t = taps[j];
            for (int k = 0; k < 4; ++k)
              if (t.inside[k]) plane[t.offset[k]] += t.weight[k] * val[j];
          }
        }
      }
    }
  });
}

// grad_flow (B,2,H,W) = d/dflow of sum_{c,p} a[b,c,p] * sample(sampled[b,c])(p + flow).
// Exactly zero wherever the sample point does not follow the flow.
template <typename T>
void flow_gradient(const T* a, const T* sampled, const T* flow, T* grad_flow,
                   int64_t B, int64_t C, int64_t H, int64_t W, bool border) {
  const int64_t HW = H * W;
  parallel_rows(B * H, (C + 1) * W, [&](int64_t begin, int64_t end) {
    std::vector<BilinearTap<T>> taps(W);
    std::vector<T> gx(W), gy(W);
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / H, i = r % H;
      fill_row_taps(taps.data(), static_cast<T*>(nullptr), flow + b * 2 * HW, i, H,
                    W, border);
      std::fill(gx.begin(), gx.end(), T(0));
      std::fill(gy.begin(), gy.end(), T(0));
      for (int64_t c = 0; c < C; ++c) {
        const T* plane = sampled + (b * C + c) * HW;
        const T* arow = a + (b * C + c) * HW + i * W;
        for (int64_t j = 0; j < W; ++j) {
          const BilinearTap<T>& t = taps[j];
          const T v00 = corner(t, plane, 0), v01 = corner(t, plane, 1);
          const T v10 = corner(t, plane, 2), v11 = corner(t, plane, 3);
          gx[j] += arow[j] * ((1 - t.fy) * (v01 - v00) + t.fy * (v11 - v10));
          gy[j] += arow[j] * ((1 - t.fx) * (v10 - v00) + t.fx * (v11 - v01));
        }
      }
      T* gu = grad_flow + b * 2 * HW + i * W;
      T* gv = gu + HW;
      for (int64_t j = 0; j < W; ++j) {
        gu[j] = taps[j].moves_x ? gx[j] : T(0);
        gv[j] = taps[j].moves_y ? gy[j] : T(0);
      }
    }
  });
}

}  // namespace epc
