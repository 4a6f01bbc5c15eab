// Projection of 3D Gaussians (pinhole) with its analytic backward, and spherical-harmonics colours with theirs.
//
// Mirrors gsplat 1.4.0 (Apache-2.0): cuda/_torch_impl.py `_quat_scale_to_covar_preci`, `_world_to_cam`,
// `_persp_proj`, `_fully_fused_projection` (the arithmetic the CPU rasterizer's torch path runs, including its
// clamped-tangent Jacobian, eps2d blur, det clamp at 1e-10, compensation and 3-sigma radius with the in-image test),
// and `_eval_sh_bases_fast` / `_spherical_harmonics` (Sloan's bases up to degree 3; colours + 0.5 clamped at 0 as
// rendering.py does). The vjps are those of gsplat's fully_fused_projection_bwd / spherical_harmonics_bwd kernels,
// written to reproduce torch autograd's results on the torch path: clamp passes gradients where its input lies
// within the bounds (inclusive), F.normalize's gradient is (v - n (n . v)) / |x|. One thread job per chunk of
// Gaussians; each writes only its Gaussians' outputs.
#include <cmath>
#include <cstdint>

#include "common.h"

namespace {

template <typename S>
struct Mat3 {
  S m[3][3];
};

template <typename S>
inline void quat_to_rotmat(const S* q, S qn[4], S& norm, S R[3][3]) {
  norm = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
  const S inv = S(1) / std::max(norm, (S)1e-12);
  for (int i = 0; i < 4; ++i) qn[i] = q[i] * inv;
  const S w = qn[0], x = qn[1], y = qn[2], z = qn[3];
  R[0][0] = 1 - 2 * (y * y + z * z);
  R[0][1] = 2 * (x * y - w * z);
  R[0][2] = 2 * (x * z + w * y);
  R[1][0] = 2 * (x * y + w * z);
  R[1][1] = 1 - 2 * (x * x + z * z);
  R[1][2] = 2 * (y * z - w * x);
  R[2][0] = 2 * (x * z - w * y);
  R[2][1] = 2 * (y * z + w * x);
  R[2][2] = 1 - 2 * (x * x + y * y);
}

// Everything the forward computes for one Gaussian and camera, kept for the backward.
template <typename S>
struct Proj {
  S qn[4], qnorm, R[3][3], M[3][3], Sig[3][3];  // world covariance Sig = M M^T, M = R diag(s)
  S mc[3], Sc[3][3];                              // camera-space mean and covariance
  S u, v, lim[4], txc, tyc, J[2][3];              // tangent, its bounds (-x, +x, -y, +y), clamped t, Jacobian
  S cov[2][2], det_orig, det, detc, comp;         // 2D covariance before eps2d; det after it, clamped
  S c2[2][2];                                     // after eps2d
  S mean2d[2], conic[3];
  int32_t radius;
};

template <typename S>
void project_one(const S* mean, const S* quat, const S* scale, const S* vm, const S* K, int64_t W, int64_t H,
                 S eps2d, S near_plane, S far_plane, Proj<S>& p) {
  quat_to_rotmat(quat, p.qn, p.qnorm, p.R);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) p.M[i][j] = p.R[i][j] * scale[j];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) p.Sig[i][j] = p.M[i][0] * p.M[j][0] + p.M[i][1] * p.M[j][1] + p.M[i][2] * p.M[j][2];
  S Rv[3][3], t[3];
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) Rv[i][j] = vm[4 * i + j];
    t[i] = vm[4 * i + 3];
  }
  for (int i = 0; i < 3; ++i) p.mc[i] = Rv[i][0] * mean[0] + Rv[i][1] * mean[1] + Rv[i][2] * mean[2] + t[i];
  S tmp[3][3];  // Rv Sig
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) tmp[i][j] = Rv[i][0] * p.Sig[0][j] + Rv[i][1] * p.Sig[1][j] + Rv[i][2] * p.Sig[2][j];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) p.Sc[i][j] = tmp[i][0] * Rv[j][0] + tmp[i][1] * Rv[j][1] + tmp[i][2] * Rv[j][2];
  const S fx = K[0], fy = K[4], cx = K[2], cy = K[5];
  const S tx = p.mc[0], ty = p.mc[1], tz = p.mc[2], tz2 = tz * tz;
  const S tan_fovx = S(0.5) * W / fx, tan_fovy = S(0.5) * H / fy;
  p.lim[0] = -(cx / fx + S(0.3) * tan_fovx);
  p.lim[1] = (W - cx) / fx + S(0.3) * tan_fovx;
  p.lim[2] = -(cy / fy + S(0.3) * tan_fovy);
  p.lim[3] = (H - cy) / fy + S(0.3) * tan_fovy;
  p.u = tx / tz;
  p.v = ty / tz;
  p.txc = tz * std::min(std::max(p.u, p.lim[0]), p.lim[1]);
  p.tyc = tz * std::min(std::max(p.v, p.lim[2]), p.lim[3]);
  p.J[0][0] = fx / tz;
  p.J[0][1] = 0;
  p.J[0][2] = -fx * p.txc / tz2;
  p.J[1][0] = 0;
  p.J[1][1] = fy / tz;
  p.J[1][2] = -fy * p.tyc / tz2;
  S JS[2][3];
  for (int i = 0; i < 2; ++i)
    for (int j = 0; j < 3; ++j) JS[i][j] = p.J[i][0] * p.Sc[0][j] + p.J[i][1] * p.Sc[1][j] + p.J[i][2] * p.Sc[2][j];
  for (int i = 0; i < 2; ++i)
    for (int j = 0; j < 2; ++j) p.cov[i][j] = JS[i][0] * p.J[j][0] + JS[i][1] * p.J[j][1] + JS[i][2] * p.J[j][2];
  p.mean2d[0] = (K[0] * tx + K[1] * ty + K[2] * tz) / tz;
  p.mean2d[1] = (K[3] * tx + K[4] * ty + K[5] * tz) / tz;
  p.det_orig = p.cov[0][0] * p.cov[1][1] - p.cov[0][1] * p.cov[1][0];
  p.c2[0][0] = p.cov[0][0] + eps2d;
  p.c2[0][1] = p.cov[0][1];
  p.c2[1][0] = p.cov[1][0];
  p.c2[1][1] = p.cov[1][1] + eps2d;
  p.det = p.c2[0][0] * p.c2[1][1] - p.c2[0][1] * p.c2[1][0];
  p.detc = std::max(p.det, (S)1e-10);
  p.comp = std::sqrt(std::max(p.det_orig / p.detc, S(0)));
  p.conic[0] = p.c2[1][1] / p.detc;
  p.conic[1] = -(p.c2[0][1] + p.c2[1][0]) / S(2) / p.detc;
  p.conic[2] = p.c2[0][0] / p.detc;
  const S b = (p.c2[0][0] + p.c2[1][1]) / 2;
  const S v1 = b + std::sqrt(std::max(b * b - p.detc, (S)0.01));
  S radius = std::ceil(S(3) * std::sqrt(v1));
  if (!(p.detc > 0 && tz > near_plane && tz < far_plane)) radius = 0;
  const bool inside = p.mean2d[0] + radius > 0 && p.mean2d[0] - radius < W && p.mean2d[1] + radius > 0 &&
                      p.mean2d[1] - radius < H;
  if (!inside) radius = 0;
  p.radius = (int32_t)radius;
}

template <typename S>
void project_forward(const S* means, const S* quats, const S* scales, const S* viewmats, const S* Ks, int64_t C,
                     int64_t N, int64_t W, int64_t H, S eps2d, S near_plane, S far_plane, int64_t n_threads,
                     int32_t* radii, S* means2d, S* depths, S* conics, S* comps) {
  rd::parallel_chunks(C * N, 4096, n_threads, [&](int64_t begin, int64_t end) {
    Proj<S> p;
    for (int64_t k = begin; k < end; ++k) {
      const int64_t c = k / N, n = k % N;
      project_one(means + 3 * n, quats + 4 * n, scales + 3 * n, viewmats + 16 * c, Ks + 9 * c, W, H, eps2d,
                  near_plane, far_plane, p);
      radii[k] = p.radius;
      means2d[2 * k] = p.mean2d[0];
      means2d[2 * k + 1] = p.mean2d[1];
      depths[k] = p.mc[2];
      for (int i = 0; i < 3; ++i) conics[3 * k + i] = p.conic[i];
      if (comps) comps[k] = p.comp;
    }
  });
}

// Gradients per camera and Gaussian [C, N, ...]; the caller sums over cameras (C = 1 in training).
template <typename S>
void project_backward(const S* means, const S* quats, const S* scales, const S* viewmats, const S* Ks, int64_t C,
                      int64_t N, int64_t W, int64_t H, S eps2d, S near_plane, S far_plane, int64_t n_threads,
                      const S* v_means2d, const S* v_depths, const S* v_conics, const S* v_comps, S* v_means,
                      S* v_quats, S* v_scales) {
  rd::parallel_chunks(C * N, 4096, n_threads, [&](int64_t begin, int64_t end) {
    Proj<S> p;
    for (int64_t k = begin; k < end; ++k) {
      const int64_t c = k / N, n = k % N;
      const S* vm = viewmats + 16 * c;
      const S* K = Ks + 9 * c;
      project_one(means + 3 * n, quats + 4 * n, scales + 3 * n, vm, K, W, H, eps2d, near_plane, far_plane, p);
      // conics and compensation -> 2D covariance after eps2d (entries A, Bx, By, D) and det_orig.
      const S vc0 = v_conics[3 * k], vc1 = v_conics[3 * k + 1], vc2 = v_conics[3 * k + 2];
      const S A = p.c2[0][0], Bx = p.c2[0][1], By = p.c2[1][0], D = p.c2[1][1], dc = p.detc;
      S v_detc = -(vc0 * D / (dc * dc)) - (vc1 * (-(Bx + By) / S(2)) / (dc * dc)) - (vc2 * A / (dc * dc));
      S v_det_orig = 0;
      if (v_comps) {
        const S r = p.det_orig / dc;
        if (r >= 0) {
          const S v_r = v_comps[k] * S(0.5) / std::sqrt(r);
          v_det_orig += v_r / dc;
          v_detc -= v_r * p.det_orig / (dc * dc);
        }
      }
      const S v_det = p.det >= (S)1e-10 ? v_detc : S(0);
      S vcov[2][2];
      vcov[0][0] = vc2 / dc + v_det * D + v_det_orig * p.cov[1][1];
      vcov[1][1] = vc0 / dc + v_det * A + v_det_orig * p.cov[0][0];
      vcov[0][1] = -vc1 / S(2) / dc - v_det * By - v_det_orig * p.cov[1][0];
      vcov[1][0] = -vc1 / S(2) / dc - v_det * Bx - v_det_orig * p.cov[0][1];
      // cov = J Sc J^T: v_J = vcov J Sc^T + vcov^T J Sc, v_Sc = J^T vcov J.
      S JS[2][3], vJ[2][3], vSc[3][3];
      for (int i = 0; i < 2; ++i)
        for (int j = 0; j < 3; ++j) JS[i][j] = p.J[i][0] * p.Sc[0][j] + p.J[i][1] * p.Sc[1][j] + p.J[i][2] * p.Sc[2][j];
      S JSt[2][3];  // J Sc^T
      for (int i = 0; i < 2; ++i)
        for (int j = 0; j < 3; ++j) JSt[i][j] = p.J[i][0] * p.Sc[j][0] + p.J[i][1] * p.Sc[j][1] + p.J[i][2] * p.Sc[j][2];
      for (int i = 0; i < 2; ++i)
        for (int j = 0; j < 3; ++j)
          vJ[i][j] = vcov[i][0] * JSt[0][j] + vcov[i][1] * JSt[1][j] + vcov[0][i] * JS[0][j] + vcov[1][i] * JS[1][j];
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
          S s = 0;
          for (int a = 0; a < 2; ++a)
            for (int b = 0; b < 2; ++b) s += p.J[a][i] * vcov[a][b] * p.J[b][j];
          vSc[i][j] = s;
        }
      const S fx = K[0], fy = K[4];
      const S tx = p.mc[0], ty = p.mc[1], tz = p.mc[2], tz2 = tz * tz, tz3 = tz2 * tz;
      S v_t[3] = {0, 0, 0};
      v_t[2] += -vJ[0][0] * fx / tz2 - vJ[1][1] * fy / tz2 + vJ[0][2] * 2 * fx * p.txc / tz3 +
                vJ[1][2] * 2 * fy * p.tyc / tz3;
      const S v_txc = -vJ[0][2] * fx / tz2, v_tyc = -vJ[1][2] * fy / tz2;
      // txc = tz * clamp(tx / tz, lo, hi)
      v_t[2] += v_txc * (p.txc / tz);
      if (p.u >= p.lim[0] && p.u <= p.lim[1]) {
        const S v_u = v_txc * tz;
        v_t[0] += v_u / tz;
        v_t[2] -= v_u * tx / tz2;
      }
      v_t[2] += v_tyc * (p.tyc / tz);
      if (p.v >= p.lim[2] && p.v <= p.lim[3]) {
        const S v_v = v_tyc * tz;
        v_t[1] += v_v / tz;
        v_t[2] -= v_v * ty / tz2;
      }
      // means2d = (K[:2] mc) / tz, depth = tz
      for (int r = 0; r < 2; ++r) {
        const S vm2 = v_means2d[2 * k + r];
        const S num = K[3 * r] * tx + K[3 * r + 1] * ty + K[3 * r + 2] * tz;
        const S v_num = vm2 / tz;
        v_t[0] += v_num * K[3 * r];
        v_t[1] += v_num * K[3 * r + 1];
        v_t[2] += v_num * K[3 * r + 2] - vm2 * num / tz2;
      }
      v_t[2] += v_depths[k];
      // mc = Rv m + t; Sc = Rv Sig Rv^T
      S Rv[3][3];
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) Rv[i][j] = vm[4 * i + j];
      S* vmean = v_means + 3 * k;
      for (int j = 0; j < 3; ++j) vmean[j] = Rv[0][j] * v_t[0] + Rv[1][j] * v_t[1] + Rv[2][j] * v_t[2];
      S tmp[3][3], vSig[3][3];  // Rv^T vSc Rv
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) tmp[i][j] = Rv[0][i] * vSc[0][j] + Rv[1][i] * vSc[1][j] + Rv[2][i] * vSc[2][j];
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) vSig[i][j] = tmp[i][0] * Rv[0][j] + tmp[i][1] * Rv[1][j] + tmp[i][2] * Rv[2][j];
      // Sig = M M^T: vM = (vSig + vSig^T) M; M = R diag(s)
      S vM[3][3];
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
          S s = 0;
          for (int a = 0; a < 3; ++a) s += (vSig[i][a] + vSig[a][i]) * p.M[a][j];
          vM[i][j] = s;
        }
      const S* sc = scales + 3 * n;
      S vR[3][3];
      for (int j = 0; j < 3; ++j) {
        S s = 0;
        for (int i = 0; i < 3; ++i) {
          vR[i][j] = vM[i][j] * sc[j];
          s += vM[i][j] * p.R[i][j];
        }
        v_scales[3 * k + j] = s;
      }
      const S w = p.qn[0], x = p.qn[1], y = p.qn[2], z = p.qn[3];
      S vq[4];
      vq[0] = 2 * (-z * vR[0][1] + y * vR[0][2] + z * vR[1][0] - x * vR[1][2] - y * vR[2][0] + x * vR[2][1]);
      vq[1] = 2 * (y * vR[0][1] + z * vR[0][2] + y * vR[1][0] - 2 * x * vR[1][1] - w * vR[1][2] + z * vR[2][0] +
                   w * vR[2][1] - 2 * x * vR[2][2]);
      vq[2] = 2 * (-2 * y * vR[0][0] + x * vR[0][1] + w * vR[0][2] + x * vR[1][0] + z * vR[1][2] - w * vR[2][0] +
                   z * vR[2][1] - 2 * y * vR[2][2]);
      vq[3] = 2 * (-2 * z * vR[0][0] - w * vR[0][1] + x * vR[0][2] + w * vR[1][0] - 2 * z * vR[1][1] +
                   y * vR[1][2] + x * vR[2][0] + y * vR[2][1]);
      // qn = q / max(|q|, 1e-12)
      const S denom = std::max(p.qnorm, (S)1e-12);
      const S dot = p.qnorm > (S)1e-12 ? (vq[0] * w + vq[1] * x + vq[2] * y + vq[3] * z) : S(0);
      for (int i = 0; i < 4; ++i) v_quats[4 * k + i] = (vq[i] - p.qn[i] * dot) / denom;
    }
  });
}

// Sloan's real SH bases at a unit direction (degree <= 3), gsplat's `_eval_sh_bases_fast` ordering.
template <typename S>
inline void sh_bases(int nb, S x, S y, S z, S* b) {
  b[0] = (S)0.2820947917738781;
  if (nb <= 1) return;
  const S fA = (S)-0.48860251190292;
  b[2] = -fA * z;
  b[3] = fA * x;
  b[1] = fA * y;
  if (nb <= 4) return;
  const S z2 = z * z, fB = (S)-1.092548430592079 * z, fA2 = (S)0.5462742152960395;
  const S fC1 = x * x - y * y, fS1 = 2 * x * y;
  b[6] = (S)0.9461746957575601 * z2 - (S)0.3153915652525201;
  b[7] = fB * x;
  b[5] = fB * y;
  b[8] = fA2 * fC1;
  b[4] = fA2 * fS1;
  if (nb <= 9) return;
  const S fC = (S)-2.285228997322329 * z2 + (S)0.4570457994644658, fB3 = (S)1.445305721320277 * z;
  const S fA3 = (S)-0.5900435899266435, fC2 = x * fC1 - y * fS1, fS2 = x * fS1 + y * fC1;
  b[12] = z * ((S)1.865881662950577 * z2 - (S)1.119528997770346);
  b[13] = fC * x;
  b[11] = fC * y;
  b[14] = fB3 * fC1;
  b[10] = fB3 * fS1;
  b[15] = fA3 * fC2;
  b[9] = fA3 * fS2;
}

// d(sum_k g_k b_k)/d(x, y, z) for the bases above.
template <typename S>
inline void sh_bases_vjp(int nb, S x, S y, S z, const S* g, S* v) {
  v[0] = v[1] = v[2] = 0;
  if (nb <= 1) return;
  const S fA = (S)-0.48860251190292;
  v[1] += fA * g[1];
  v[2] += -fA * g[2];
  v[0] += fA * g[3];
  if (nb <= 4) return;
  const S cB = (S)-1.092548430592079, fA2 = (S)0.5462742152960395;
  v[2] += 2 * (S)0.9461746957575601 * z * g[6];
  v[2] += cB * x * g[7] + cB * y * g[5];
  v[0] += cB * z * g[7] + fA2 * 2 * x * g[8] + fA2 * 2 * y * g[4];
  v[1] += cB * z * g[5] - fA2 * 2 * y * g[8] + fA2 * 2 * x * g[4];
  if (nb <= 9) return;
  const S z2 = z * z, fC = (S)-2.285228997322329 * z2 + (S)0.4570457994644658, cB3 = (S)1.445305721320277;
  const S fA3 = (S)-0.5900435899266435, fC1 = x * x - y * y, fS1 = 2 * x * y;
  v[2] += (3 * (S)1.865881662950577 * z2 - (S)1.119528997770346) * g[12];
  v[0] += fC * g[13];
  v[1] += fC * g[11];
  v[2] += 2 * (S)-2.285228997322329 * z * (x * g[13] + y * g[11]);
  v[2] += cB3 * (fC1 * g[14] + fS1 * g[10]);
  v[0] += cB3 * z * (2 * x * g[14] + 2 * y * g[10]);
  v[1] += cB3 * z * (-2 * y * g[14] + 2 * x * g[10]);
  const S d_xx = 3 * x * x - 3 * y * y, d_xy = 6 * x * y;
  v[0] += fA3 * (d_xx * g[15] + d_xy * g[9]);
  v[1] += fA3 * (-d_xy * g[15] + d_xx * g[9]);
}

// colors[c, n, :] = max(sum_k b_k(normalize(means[n] - campos[c])) coeffs[c?, n, k, :] + 0.5, 0), D = 3.
// coeffs [N or C*N, K, 3] (coeff_stride_c = 0 when shared by the cameras); only the first nb = (degree + 1)^2
// of the K bases are used.
template <typename S>
void sh_forward(int64_t C, int64_t N, int64_t K, int64_t nb, const S* coeffs, int64_t coeff_stride_c,
                const S* means, const S* campos, int64_t n_threads, S* colors) {
  rd::parallel_chunks(C * N, 4096, n_threads, [&](int64_t begin, int64_t end) {
    S b[16];
    for (int64_t k = begin; k < end; ++k) {
      const int64_t c = k / N, n = k % N;
      S d[3];
      for (int i = 0; i < 3; ++i) d[i] = means[3 * n + i] - campos[3 * c + i];
      const S inv = S(1) / std::max(std::sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]), (S)1e-12);
      sh_bases<S>((int)nb, d[0] * inv, d[1] * inv, d[2] * inv, b);
      const S* co = coeffs + c * coeff_stride_c + n * K * 3;
      for (int ch = 0; ch < 3; ++ch) {
        S s = 0;
        for (int64_t j = 0; j < nb; ++j) s += b[j] * co[3 * j + ch];
        colors[3 * k + ch] = std::max(s + S(0.5), S(0));
      }
    }
  });
}

// v_coeffs [C*N or N... per camera: C, N, K, 3] (zero beyond nb) and v_means [C, N, 3]; caller sums cameras.
template <typename S>
void sh_backward(int64_t C, int64_t N, int64_t K, int64_t nb, const S* coeffs, int64_t coeff_stride_c,
                 const S* means, const S* campos, const S* v_colors, int64_t n_threads, S* v_coeffs, S* v_means) {
  rd::parallel_chunks(C * N, 4096, n_threads, [&](int64_t begin, int64_t end) {
    S b[16], g[16];
    for (int64_t k = begin; k < end; ++k) {
      const int64_t c = k / N, n = k % N;
      S d[3];
      for (int i = 0; i < 3; ++i) d[i] = means[3 * n + i] - campos[3 * c + i];
      const S norm = std::sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
      const S denom = std::max(norm, (S)1e-12), inv = S(1) / denom;
      const S x = d[0] * inv, y = d[1] * inv, z = d[2] * inv;
      sh_bases<S>((int)nb, x, y, z, b);
      const S* co = coeffs + c * coeff_stride_c + n * K * 3;
      S vc[3];
      for (int ch = 0; ch < 3; ++ch) {
        S s = 0;
        for (int64_t j = 0; j < nb; ++j) s += b[j] * co[3 * j + ch];
        vc[ch] = s + S(0.5) >= 0 ? v_colors[3 * k + ch] : S(0);
      }
      S* vco = v_coeffs + k * K * 3;
      for (int64_t j = 0; j < K; ++j)
        for (int ch = 0; ch < 3; ++ch) vco[3 * j + ch] = j < nb ? b[j] * vc[ch] : S(0);
      for (int64_t j = 0; j < nb; ++j) g[j] = co[3 * j] * vc[0] + co[3 * j + 1] * vc[1] + co[3 * j + 2] * vc[2];
      S vdir[3];
      sh_bases_vjp<S>((int)nb, x, y, z, g, vdir);
      const S dot = norm > (S)1e-12 ? vdir[0] * x + vdir[1] * y + vdir[2] * z : S(0);
      const S u[3] = {x, y, z};
      for (int i = 0; i < 3; ++i) v_means[3 * k + i] = (vdir[i] - u[i] * dot) / denom;
    }
  });
}

}  // namespace

#define RD_PROJECT_EXPORT(S, SUFFIX)                                                                            \
  extern "C" void rd_project_forward_##SUFFIX(const S* means, const S* quats, const S* scales, const S* viewmats, \
                                              const S* Ks, int64_t C, int64_t N, int64_t W, int64_t H, double eps2d, \
                                              double near_plane, double far_plane, int64_t n_threads,          \
                                              int32_t* radii, S* means2d, S* depths, S* conics, S* comps) {     \
    project_forward<S>(means, quats, scales, viewmats, Ks, C, N, W, H, (S)eps2d, (S)near_plane, (S)far_plane,    \
                       n_threads, radii, means2d, depths, conics, comps);                                       \
  }                                                                                                             \
  extern "C" void rd_project_backward_##SUFFIX(                                                                 \
      const S* means, const S* quats, const S* scales, const S* viewmats, const S* Ks, int64_t C, int64_t N,     \
      int64_t W, int64_t H, double eps2d, double near_plane, double far_plane, int64_t n_threads,               \
      const S* v_means2d, const S* v_depths, const S* v_conics, const S* v_comps, S* v_means, S* v_quats,        \
      S* v_scales) {                                                                                            \
    project_backward<S>(means, quats, scales, viewmats, Ks, C, N, W, H, (S)eps2d, (S)near_plane, (S)far_plane,   \
                        n_threads, v_means2d, v_depths, v_conics, v_comps, v_means, v_quats, v_scales);         \
  }                                                                                                             \
  extern "C" void rd_sh_forward_##SUFFIX(int64_t C, int64_t N, int64_t K, int64_t nb, const S* coeffs,           \
                                         int64_t coeff_stride_c, const S* means, const S* campos,              \
                                         int64_t n_threads, S* colors) {                                        \
    sh_forward<S>(C, N, K, nb, coeffs, coeff_stride_c, means, campos, n_threads, colors);                        \
  }                                                                                                             \
  extern "C" void rd_sh_backward_##SUFFIX(int64_t C, int64_t N, int64_t K, int64_t nb, const S* coeffs,          \
                                          int64_t coeff_stride_c, const S* means, const S* campos,             \
                                          const S* v_colors, int64_t n_threads, S* v_coeffs, S* v_means) {      \
    sh_backward<S>(C, N, K, nb, coeffs, coeff_stride_c, means, campos, v_colors, n_threads, v_coeffs, v_means);  \
  }

RD_PROJECT_EXPORT(float, f32)
RD_PROJECT_EXPORT(double, f64)
