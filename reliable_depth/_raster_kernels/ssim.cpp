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

// coef layout [3, Ho, Wo * C] (channels interleaved, as the images): every loop below runs over contiguous memory.
template <typename S>
void ssim_forward(const S* x, const S* y, int64_t H, int64_t W, int64_t C, const S* win, S c1, S c2,
                  int64_t n_threads, S* coef, S* row_sums) {
  const int64_t Ho = H - kWin + 1, Wo = W - kWin + 1, WC = W * C, WoC = Wo * C;
  rd::parallel_chunks(Ho, 8, n_threads, [&](int64_t begin, int64_t end) {
    std::vector<S> v(5 * WC), m(5 * WoC), map(WoC);  // vertical blurs [5][W*C], both blurs [5][Wo*C]
    for (int64_t i = begin; i < end; ++i) {
      std::fill(v.begin(), v.end(), S(0));
      S *__restrict__ v0 = v.data(), *__restrict__ v1 = v0 + WC, *__restrict__ v2 = v1 + WC;
      S *__restrict__ v3 = v2 + WC, *__restrict__ v4 = v3 + WC;
      for (int64_t k = 0; k < kWin; ++k) {
        const S g = win[k];
        const S* __restrict__ xr = x + (i + k) * WC;
        const S* __restrict__ yr = y + (i + k) * WC;
        for (int64_t q = 0; q < WC; ++q) {
          const S a = xr[q], b = yr[q];
          v0[q] += g * a;
          v1[q] += g * b;
          v2[q] += g * (a * a);
          v3[q] += g * (b * b);
          v4[q] += g * (a * b);
        }
      }
      std::fill(m.begin(), m.end(), S(0));
      for (int t = 0; t < 5; ++t) {
        const S* __restrict__ vt = v.data() + t * WC;
        S* __restrict__ mt = m.data() + t * WoC;
        for (int64_t k = 0; k < kWin; ++k) {
          const S g = win[k];
          const S* __restrict__ src = vt + k * C;
          for (int64_t q = 0; q < WoC; ++q) mt[q] += g * src[q];
        }
      }
      const S *m0 = m.data(), *m1 = m0 + WoC, *m2 = m1 + WoC, *m3 = m2 + WoC, *m4 = m3 + WoC;
      S* __restrict__ o0 = coef + i * WoC;
      S* __restrict__ o1 = o0 + Ho * WoC;
      S* __restrict__ o2 = o1 + Ho * WoC;
      S* __restrict__ mp = map.data();
      for (int64_t q = 0; q < WoC; ++q) {
        const S mx = m0[q], my = m1[q];
        const S mxx = mx * mx, myy = my * my, mxy = mx * my;
        const S sxx = m2[q] - mxx, syy = m3[q] - myy, sxy = m4[q] - mxy;
        const S a1 = 2 * mxy + c1, b1 = mxx + myy + c1, a2 = 2 * sxy + c2, b2 = sxx + syy + c2;
        const S l = a1 / b1, cs = a2 / b2;
        mp[q] = l * cs;
        // d map / d mu_y, d E[y^2], d E[xy]
        const S d_l = (2 * mx) / b1 - a1 * (2 * my) / (b1 * b1);
        const S d_cs_mu = (-2 * mx) / b2 + a2 * (2 * my) / (b2 * b2);
        o0[q] = d_l * cs + l * d_cs_mu;
        o1[q] = -l * a2 / (b2 * b2);
        o2[q] = l * 2 / b2;
      }
      S sum = 0;
      for (int64_t q = 0; q < WoC; ++q) sum += map[q];  // in order: the same sum whichever thread ran the row
      row_sums[i] = sum;
    }
  });
}

template <typename S>
void ssim_backward(const S* x, const S* y, int64_t H, int64_t W, int64_t C, const S* win, const S* coef, S scale,
                   int64_t n_threads, S* dy) {
  const int64_t Ho = H - kWin + 1, Wo = W - kWin + 1, WC = W * C, WoC = Wo * C;
  std::vector<S> h(3 * Ho * WC, S(0));  // the window's horizontal transpose of each coefficient map: [3, Ho, W*C]
  rd::parallel_chunks(Ho, 8, n_threads, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i)
      for (int t = 0; t < 3; ++t) {
        const S* __restrict__ src = coef + (t * Ho + i) * WoC;
        S* const dst = h.data() + (t * Ho + i) * WC;
        for (int64_t k = 0; k < kWin; ++k) {
          const S g = win[k];
          S* __restrict__ d = dst + k * C;
          for (int64_t q = 0; q < WoC; ++q) d[q] += g * src[q];
        }
      }
  });
  rd::parallel_chunks(H, 8, n_threads, [&](int64_t begin, int64_t end) {
    std::vector<S> g(3 * WC);
    for (int64_t r = begin; r < end; ++r) {
      std::fill(g.begin(), g.end(), S(0));
      const int64_t k0 = std::max<int64_t>(0, r - Ho + 1), k1 = std::min<int64_t>(kWin - 1, r);
      for (int t = 0; t < 3; ++t) {
        S* __restrict__ gt = g.data() + t * WC;
        for (int64_t k = k0; k <= k1; ++k) {
          const S w = win[k];
          const S* __restrict__ src = h.data() + (t * Ho + r - k) * WC;
          for (int64_t q = 0; q < WC; ++q) gt[q] += w * src[q];
        }
      }
      const S *g0 = g.data(), *g1 = g0 + WC, *g2 = g1 + WC;
      const S *xr = x + r * WC, *yr = y + r * WC;
      S* __restrict__ out = dy + r * WC;
      for (int64_t q = 0; q < WC; ++q) out[q] = scale * (g0[q] + 2 * yr[q] * g1[q] + xr[q] * g2[q]);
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
