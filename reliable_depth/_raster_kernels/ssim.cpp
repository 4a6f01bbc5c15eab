// SSIM of two [H, W, C] images with pytorch_msssim 0.2's definition (ssim.py `_ssim`, MIT), and its gradient with
// respect to the second image: an 11-tap Gaussian window applied separably without padding (vertical, then
// horizontal, as its `gaussian_filter`), C1 = (0.01 R)^2, C2 = (0.03 R)^2, the map averaged over pixels and channels.
//
// Forward: per output row, the five blurred moments (mu_x, mu_y, E[x^2], E[y^2], E[xy]), the map, and the map's
// derivatives with respect to mu_y, E[y^2] and E[xy] (kept for the backward). The backward applies the window's
// transpose to those three maps (horizontal, then vertical) and combines them per pixel:
// dL/dy = G^T d_mu + 2 y G^T d_yy + x G^T d_xy. Rows are thread jobs; each writes its own rows, and the sum over the
// map is taken row by row in a fixed order, so results do not depend on the threads.
#include <cmath>
#include <cstdint>
#include <vector>

#include "common.h"

namespace {

constexpr int64_t kWin = 11;

template <typename S>
void ssim_forward(const S* x, const S* y, int64_t H, int64_t W, int64_t C, const S* win, S c1, S c2,
                  int64_t n_threads, S* coef, S* row_sums) {
  const int64_t Ho = H - kWin + 1, Wo = W - kWin + 1;
  rd::parallel_chunks(Ho, 8, n_threads, [&](int64_t begin, int64_t end) {
    std::vector<S> v(5 * W * C);  // vertical blurs of one row: mu_x, mu_y, xx, yy, xy, each [W, C]
    for (int64_t i = begin; i < end; ++i) {
      std::fill(v.begin(), v.end(), S(0));
      for (int64_t k = 0; k < kWin; ++k) {
        const S g = win[k];
        const S* xr = x + (i + k) * W * C;
        const S* yr = y + (i + k) * W * C;
        for (int64_t q = 0; q < W * C; ++q) {
          const S a = xr[q], b = yr[q];
          v[q] += g * a;
          v[W * C + q] += g * b;
          v[2 * W * C + q] += g * (a * a);
          v[3 * W * C + q] += g * (b * b);
          v[4 * W * C + q] += g * (a * b);
        }
      }
      S sum = 0;
      for (int64_t j = 0; j < Wo; ++j)
        for (int64_t c = 0; c < C; ++c) {
          S m[5] = {0, 0, 0, 0, 0};
          for (int64_t k = 0; k < kWin; ++k) {
            const int64_t q = (j + k) * C + c;
            for (int t = 0; t < 5; ++t) m[t] += win[k] * v[t * W * C + q];
          }
          const S mx = m[0], my = m[1];
          const S mxx = mx * mx, myy = my * my, mxy = mx * my;
          const S sxx = m[2] - mxx, syy = m[3] - myy, sxy = m[4] - mxy;
          const S a1 = 2 * mxy + c1, b1 = mxx + myy + c1, a2 = 2 * sxy + c2, b2 = sxx + syy + c2;
          const S l = a1 / b1, cs = a2 / b2;
          sum += l * cs;
          // d map / d mu_y, d E[y^2], d E[xy]
          const S d_l = (2 * mx) / b1 - a1 * (2 * my) / (b1 * b1);
          const S d_cs_mu = (-2 * mx) / b2 + a2 * (2 * my) / (b2 * b2);
          S* o = coef + ((c * 3) * Ho + i) * Wo + j;
          o[0] = d_l * cs + l * d_cs_mu;
          o[Ho * Wo] = -l * a2 / (b2 * b2);
          o[2 * Ho * Wo] = l * 2 / b2;
        }
      row_sums[i] = sum;
    }
  });
}

template <typename S>
void ssim_backward(const S* x, const S* y, int64_t H, int64_t W, int64_t C, const S* win, const S* coef, S scale,
                   int64_t n_threads, S* dy) {
  const int64_t Ho = H - kWin + 1, Wo = W - kWin + 1;
  std::vector<S> h(3 * C * Ho * W);  // the window's horizontal transpose of each coefficient map: [C, 3, Ho, W]
  rd::parallel_chunks(Ho, 8, n_threads, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i)
      for (int64_t c = 0; c < C; ++c)
        for (int t = 0; t < 3; ++t) {
          const S* src = coef + ((c * 3 + t) * Ho + i) * Wo;
          S* dst = h.data() + ((c * 3 + t) * Ho + i) * W;
          for (int64_t q = 0; q < W; ++q) {
            S s = 0;
            const int64_t k0 = std::max<int64_t>(0, q - Wo + 1), k1 = std::min<int64_t>(kWin - 1, q);
            for (int64_t k = k0; k <= k1; ++k) s += win[k] * src[q - k];
            dst[q] = s;
          }
        }
  });
  rd::parallel_chunks(H, 8, n_threads, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const int64_t k0 = std::max<int64_t>(0, r - Ho + 1), k1 = std::min<int64_t>(kWin - 1, r);
      for (int64_t q = 0; q < W; ++q)
        for (int64_t c = 0; c < C; ++c) {
          S g[3] = {0, 0, 0};
          for (int t = 0; t < 3; ++t) {
            const S* col = h.data() + (c * 3 + t) * Ho * W + q;
            for (int64_t k = k0; k <= k1; ++k) g[t] += win[k] * col[(r - k) * W];
          }
          const int64_t p = (r * W + q) * C + c;
          dy[p] = scale * (g[0] + 2 * y[p] * g[1] + x[p] * g[2]);
        }
    }
  });
}

}  // namespace

#define RD_SSIM_EXPORT(S, SUFFIX)                                                                                \
  extern "C" void rd_ssim_forward_##SUFFIX(const S* x, const S* y, int64_t H, int64_t W, int64_t C, const S* win, \
                                           double c1, double c2, int64_t n_threads, S* coef, S* row_sums) {     \
    ssim_forward<S>(x, y, H, W, C, win, (S)c1, (S)c2, n_threads, coef, row_sums);                               \
  }                                                                                                              \
  extern "C" void rd_ssim_backward_##SUFFIX(const S* x, const S* y, int64_t H, int64_t W, int64_t C,              \
                                            const S* win, const S* coef, double scale, int64_t n_threads,        \
                                            S* dy) {                                                             \
    ssim_backward<S>(x, y, H, W, C, win, coef, (S)scale, n_threads, dy);                                         \
  }

RD_SSIM_EXPORT(float, f32)
RD_SSIM_EXPORT(double, f64)
