// HMP projection (docs/operators.md, "rigid_flow"): the rigid flow and projected depth of a
// depth map moved by T_{t->s}.
//
// NOTE on structure. With M = K R K^-1 and k = K t (3x3 and 3-vector per batch
// item, computed once with Eigen in double precision), every pixel p = (j, i)
// with depth D needs only
//   P = D * M h(p) + k,   z = max(P_z, min_depth),   p' = (P_x, P_y) / z,
//   flow = p' - p,        z_out = z,
// so one fused pass over the pixels replaces back-projection, transform and
// projection with their (B, 3, H*W) temporaries. Backward: per pixel
// dL/dP (which also gives dL/dD = dL/dP . M h), and per batch item
// G_M = sum_p dL/dP (D h)^T and G_k = sum_p dL/dP, which Eigen turns into the
// gradients for K, R and t. Those sums are formed per row and added in row
// order, so the result does not depend on the thread count.
#include "common.h"

#include <Eigen/Dense>

#include <array>
#include <vector>

namespace epc {
namespace {

using Mat3 = Eigen::Matrix3d;
using Vec3 = Eigen::Vector3d;

template <typename T>
Mat3 load_mat3(const T* p, int64_t row_stride) {
  Mat3 m;
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) m(r, c) = static_cast<double>(p[r * row_stride + c]);
  return m;
}

template <typename Vec>
double lane_sum(const Vec& v) {
  double sum = 0;
  for (size_t l = 0; l < sizeof(Vec) / sizeof(v[0]); ++l) sum += static_cast<double>(v[l]);
  return sum;
}

struct Camera {
  Mat3 K, K_inv, R, M;  // M = K R K^-1
  Vec3 t, k;            // k = K t
};

template <typename T>
Camera make_camera(const T* K, const T* T_mat) {
  Camera cam;
  cam.K = load_mat3(K, 3);
  cam.K_inv = cam.K.inverse();
  cam.R = load_mat3(T_mat, 4);
  cam.t = Vec3(T_mat[3], T_mat[7], T_mat[11]);
  cam.M = cam.K * cam.R * cam.K_inv;
  cam.k = cam.K * cam.t;
  return cam;
}

void check_rigid_flow_inputs(const at::Tensor& depth, const at::Tensor& K, const at::Tensor& T) {
  check_float_cpu(depth, "depth");
  check_float_cpu(K, "K");
  check_float_cpu(T, "T");
  check_rank(depth, 4, "depth", "(B, 1, H, W)");
  TORCH_CHECK(depth.size(1) == 1, "epc.rigid_flow: argument 'depth' must have 1 channel, got ",
              depth.sizes());
  const int64_t B = depth.size(0);
  TORCH_CHECK(K.dim() == 3 && K.size(0) == B && K.size(1) == 3 && K.size(2) == 3,
              "epc.rigid_flow: argument 'K' must have shape (B, 3, 3) with B = ", B, ", got ",
              K.sizes());
  TORCH_CHECK(T.dim() == 3 && T.size(0) == B && (T.size(1) == 3 || T.size(1) == 4) &&
                  T.size(2) == 4,
              "epc.rigid_flow: argument 'T' must have shape (B, 3, 4) or (B, 4, 4) with B = ", B,
              ", got ", T.sizes());
  check_same_dtype(depth, "depth", K, "K");
  check_same_dtype(depth, "depth", T, "T");
}

std::tuple<at::Tensor, at::Tensor> rigid_flow(const at::Tensor& depth_in, const at::Tensor& K_in,
                                              const at::Tensor& T_in, double min_depth) {
  check_rigid_flow_inputs(depth_in, K_in, T_in);
  const at::Tensor depth = depth_in.contiguous(), K = K_in.contiguous(), Tm = T_in.contiguous();
  const int64_t B = depth.size(0), H = depth.size(2), W = depth.size(3), HW = H * W;
  at::Tensor flow = at::empty({B, 2, H, W}, depth.options());
  at::Tensor z = at::empty({B, 1, H, W}, depth.options());
  if (depth.numel() == 0) return {flow, z};
  AT_DISPATCH_FLOATING_TYPES(depth.scalar_type(), "epc::rigid_flow", [&] {
    using T = scalar_t;
    std::vector<Camera> cams(B);
    for (int64_t b = 0; b < B; ++b)
      cams[b] = make_camera(K.data_ptr<T>() + b * 9, Tm.data_ptr<T>() + b * Tm.size(1) * 4);
    const T* dp = depth.data_ptr<T>();
    T* fp = flow.data_ptr<T>();
    T* zp = z.data_ptr<T>();
    const T zmin = static_cast<T>(min_depth);
    parallel_rows(B * H, W * 8, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) {
        const int64_t b = r / H, i = r % H;
        const Eigen::Matrix<T, 3, 3> M = cams[b].M.template cast<T>();
        const Eigen::Matrix<T, 3, 1> k = cams[b].k.template cast<T>();
        const T* drow = dp + b * HW + i * W;
        T* u = fp + b * 2 * HW + i * W;
        T* v = u + HW;
        T* zr = zp + b * HW + i * W;
        // M h(p) is affine in j along the row: base + j * M.col(0).
        const Eigen::Matrix<T, 3, 1> base = M.col(1) * static_cast<T>(i) + M.col(2);
        for (int64_t j = 0; j < W; ++j) {
          const Eigen::Matrix<T, 3, 1> P = drow[j] * (base + M.col(0) * static_cast<T>(j)) + k;
          const T zc = std::max(P(2), zmin);
          u[j] = P(0) / zc - static_cast<T>(j);
          v[j] = P(1) / zc - static_cast<T>(i);
          zr[j] = zc;
        }
      }
    });
  });
  return {flow, z};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> rigid_flow_backward(
    const at::Tensor& grad_flow_in, const at::Tensor& grad_z_in, const at::Tensor& depth_in,
    const at::Tensor& K_in, const at::Tensor& T_in, double min_depth, bool need_depth,
    bool need_K, bool need_T) {
  check_rigid_flow_inputs(depth_in, K_in, T_in);
  const int64_t B = depth_in.size(0), H = depth_in.size(2), W = depth_in.size(3), HW = H * W;
  check_grad(grad_flow_in, {B, 2, H, W}, "grad_flow");
  check_grad(grad_z_in, {B, 1, H, W}, "grad_z");
  check_same_dtype(grad_flow_in, "grad_flow", depth_in, "depth");
  check_same_dtype(grad_z_in, "grad_z", depth_in, "depth");
  const at::Tensor depth = depth_in.contiguous(), K = K_in.contiguous(), Tm = T_in.contiguous();
  const at::Tensor gflow = grad_flow_in.contiguous(), gz = grad_z_in.contiguous();
  at::Tensor grad_depth = need_depth ? at::empty_like(depth) : no_grad_placeholder(depth);
  at::Tensor grad_K = need_K ? at::zeros_like(K) : no_grad_placeholder(K);
  at::Tensor grad_T = need_T ? at::zeros_like(Tm) : no_grad_placeholder(Tm);
  if (depth.numel() == 0) return {grad_depth, grad_K, grad_T};
  const bool need_camera = need_K || need_T;
  AT_DISPATCH_FLOATING_TYPES(depth.scalar_type(), "epc::rigid_flow_backward", [&] {
    using T = scalar_t;
    std::vector<Camera> cams(B);
    for (int64_t b = 0; b < B; ++b)
      cams[b] = make_camera(K.data_ptr<T>() + b * 9, Tm.data_ptr<T>() + b * Tm.size(1) * 4);
    // Per row: G_M (9 values, row-major) then G_k (3 values), in double.
    std::vector<std::array<double, 12>> row_sums(need_camera ? B * H : 0);
    const T* dp = depth.data_ptr<T>();
    const T* gfp = gflow.data_ptr<T>();
    const T* gzp = gz.data_ptr<T>();
    T* gdp = need_depth ? grad_depth.data_ptr<T>() : nullptr;
    const T zmin = static_cast<T>(min_depth);
    // One SIMD block of pixels at a time; the G_M / G_k partial sums stay in
    // 12 vector accumulators for the row and are reduced to double once.
    constexpr int64_t N = kSimdWidth<T>;
    Simd<T> iota;
    for (int64_t l = 0; l < N; ++l) iota[l] = static_cast<T>(l);
    parallel_rows(B * H, W * 16, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) {
        const int64_t b = r / H, i = r % H;
        const Mat3& M = cams[b].M;
        const Vec3& k = cams[b].k;
        const T fi = static_cast<T>(i);
        // M h(p) is affine in j along the row: base + j * M.col(0).
        const T base[3] = {static_cast<T>(M(0, 1) * fi + M(0, 2)), static_cast<T>(M(1, 1) * fi + M(1, 2)),
                           static_cast<T>(M(2, 1) * fi + M(2, 2))};
        const T col0[3] = {static_cast<T>(M(0, 0)), static_cast<T>(M(1, 0)), static_cast<T>(M(2, 0))};
        const T kt[3] = {static_cast<T>(k(0)), static_cast<T>(k(1)), static_cast<T>(k(2))};
        const T* drow = dp + b * HW + i * W;
        const T* gu = gfp + b * 2 * HW + i * W;
        const T* gv = gu + HW;
        const T* gzr = gzp + b * HW + i * W;
        Simd<T> G_M[3][3] = {}, G_k[3] = {};
        for (int64_t jb = 0; jb < W; jb += N) {
          const int64_t n = W - jb;  // lanes past the row end read zeros and add nothing
          const Simd<T> j = iota + static_cast<T>(jb);
          const Simd<T> d = load_partial(drow + jb, n);
          Simd<T> Mh[3], P[3];
          for (int a = 0; a < 3; ++a) {
            Mh[a] = base[a] + col0[a] * j;
            P[a] = d * Mh[a] + kt[a];
          }
          const auto clamped = P[2] < zmin;  // clamp passes the gradient at equality, as torch
          const Simd<T> zc = clamped ? Simd<T>{} + zmin : P[2];
          const Simd<T> gx = load_partial(gu + jb, n) / zc, gy = load_partial(gv + jb, n) / zc;
          const Simd<T> gzc = load_partial(gzr + jb, n) - (gx * P[0] + gy * P[1]) / zc;
          const Simd<T> gP[3] = {gx, gy, clamped ? Simd<T>{} : gzc};
          if (gdp) store_partial(gdp + b * HW + i * W + jb, gP[0] * Mh[0] + gP[1] * Mh[1] + gP[2] * Mh[2], n);
          if (need_camera) {
            const Simd<T> Dh[3] = {d * j, d * fi, d};
            for (int a = 0; a < 3; ++a) {
              for (int c = 0; c < 3; ++c) G_M[a][c] += gP[a] * Dh[c];
              G_k[a] += gP[a];
            }
          }
        }
        if (need_camera) {
          auto& s = row_sums[r];
          for (int a = 0; a < 3; ++a) {
            for (int c = 0; c < 3; ++c) s[a * 3 + c] = lane_sum(G_M[a][c]);
            s[9 + a] = lane_sum(G_k[a]);
          }
        }
      }
    });
    if (!need_camera) return;
    for (int64_t b = 0; b < B; ++b) {
      Mat3 G_M = Mat3::Zero();
      Vec3 G_k = Vec3::Zero();
      for (int64_t i = 0; i < H; ++i) {
        const auto& s = row_sums[b * H + i];
        for (int a = 0; a < 3; ++a) {
          for (int c = 0; c < 3; ++c) G_M(a, c) += s[a * 3 + c];
          G_k(a) += s[9 + a];
        }
      }
      const Camera& cam = cams[b];
      // M = K R K^-1, k = K t:
      //   dL/dR = K^T G_M K^-T,  dL/dt = K^T G_k,
      //   dL/dK = G_M (R K^-1)^T - K^-T (K R)^T G_M K^-T + G_k t^T.
      if (need_T) {
        const Mat3 gR = cam.K.transpose() * G_M * cam.K_inv.transpose();
        const Vec3 gt = cam.K.transpose() * G_k;
        T* gT = grad_T.data_ptr<T>() + b * Tm.size(1) * 4;
        for (int a = 0; a < 3; ++a) {
          for (int c = 0; c < 3; ++c) gT[a * 4 + c] = static_cast<T>(gR(a, c));
          gT[a * 4 + 3] = static_cast<T>(gt(a));
        }
      }
      if (need_K) {
        const Mat3 gK = G_M * (cam.R * cam.K_inv).transpose() -
                        cam.K_inv.transpose() * (cam.K * cam.R).transpose() * G_M *
                            cam.K_inv.transpose() +
                        G_k * cam.t.transpose();
        T* gKp = grad_K.data_ptr<T>() + b * 9;
        for (int a = 0; a < 3; ++a)
          for (int c = 0; c < 3; ++c) gKp[a * 3 + c] = static_cast<T>(gK(a, c));
      }
    }
  });
  return {grad_depth, grad_K, grad_T};
}

}  // namespace

TORCH_LIBRARY_IMPL(epc, CPU, m) {
  m.impl("rigid_flow", &rigid_flow);
  m.impl("rigid_flow_backward", &rigid_flow_backward);
}

}  // namespace epc
