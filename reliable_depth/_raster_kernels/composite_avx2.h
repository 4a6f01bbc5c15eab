// The float32 compositing forward and backward of composite.cpp, eight pixels of a row at a time (AVX2 + FMA).
//
// The same rules and order as the scalar kernels (per pixel, front to back: skip sigma < 0 or alpha < 1/255, stop
// when the transmittance would fall to 1e-4 or below; backward from the last contributor with T recovered by
// division): each lane is one pixel and the decisions become lane masks, so no lane ever sees another pixel's
// state. Per-tile state is planar ([channel][pixel]) so a row's eight pixels are one load. Gradient sums over a
// Gaussian's pixels are taken lane-wise and then across the lanes in a fixed order: deterministic, though in another
// order than the scalar kernel (float32 rounding differs at the last bits). Only compiled with AVX2 and FMA.
#pragma once
#include <immintrin.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "common.h"

namespace rd_avx2 {

constexpr int64_t kMaxD = 8;  // channels handled here (RGB + depth = 4); more go to the scalar kernel

// exp(-s) of eight lanes: a Cephes-style expf (range reduction by ln 2, degree-5 polynomial), within 2 ulp.
inline __m256 exp_neg8(__m256 s) {
  const __m256 x = _mm256_max_ps(_mm256_sub_ps(_mm256_setzero_ps(), s), _mm256_set1_ps(-87.0f));
  const __m256 fn = _mm256_floor_ps(_mm256_fmadd_ps(x, _mm256_set1_ps(1.44269504088896341f), _mm256_set1_ps(0.5f)));
  __m256 r = _mm256_fnmadd_ps(fn, _mm256_set1_ps(0.693359375f), x);
  r = _mm256_fmadd_ps(fn, _mm256_set1_ps(2.12194440e-4f), r);
  __m256 p = _mm256_set1_ps(1.9875691500E-4f);
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.3981999507E-3f));
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(8.3334519073E-3f));
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(4.1665795894E-2f));
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(1.6666665459E-1f));
  p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(5.0000001201E-1f));
  const __m256 e = _mm256_add_ps(_mm256_fmadd_ps(p, _mm256_mul_ps(r, r), r), _mm256_set1_ps(1.0f));
  const __m256i k = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(fn), _mm256_set1_epi32(127)), 23);
  return _mm256_mul_ps(e, _mm256_castsi256_ps(k));
}


inline float hsum(__m256 v) {
  alignas(32) float t[8];
  _mm256_store_ps(t, v);
  return ((t[0] + t[1]) + (t[2] + t[3])) + ((t[4] + t[5]) + (t[6] + t[7]));
}

// Lanes t0 + [0, 8) that are inside a row of n pixels.
inline __m256 lane_mask(int64_t remaining) {
  const __m256i idx = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  return _mm256_castsi256_ps(_mm256_cmpgt_epi32(_mm256_set1_epi32((int32_t)std::min<int64_t>(remaining, 8)), idx));
}

struct Gauss {
  float mx, my, a, b, c, o, sigma_max;
};

// The pixels [x0, x1] of a row (offset dy) whose sigma can be <= sigma_max: the solutions of
// 0.5 a dx^2 + b dy dx + 0.5 c dy^2 <= sigma_max (dx = mx - px), widened by a pixel each side so rounding never
// drops a pixel the rules keep, and clipped to the Gaussian's rectangle. Outside them every pixel is skipped by
// the sigma > sigma_max rule anyway, so this only saves work (for a rotated, elongated Gaussian most of its
// rectangle). Returns false where the row has none.
inline bool row_span(const Gauss& g, float dy, int64_t ox, int64_t& x0, int64_t& x1) {
  if (!(g.a > 0)) return true;  // not an ellipse: keep the rectangle
  const double bdy = (double)g.b * dy;
  const double disc = bdy * bdy - (double)g.a * ((double)g.c * dy * dy - 2.0 * g.sigma_max);
  if (disc < 0) return false;
  const double root = std::sqrt(disc);
  const double dx_lo = (-bdy - root) / g.a, dx_hi = (-bdy + root) / g.a;
  x0 = std::max<int64_t>(x0, (int64_t)std::ceil(g.mx - dx_hi - 0.5 - ox) - 1);
  x1 = std::min<int64_t>(x1, (int64_t)std::floor(g.mx - dx_lo - 0.5 - ox) + 1);
  return x0 <= x1;
}

// sigma and exp(-sigma) of one Gaussian at eight pixel centres px (row offset dy).
inline void sigma_vis(const Gauss& g, __m256 px, float dy, __m256& dx, __m256& s, __m256& vis) {
  dx = _mm256_sub_ps(_mm256_set1_ps(g.mx), px);
  const __m256 cdy = _mm256_set1_ps(g.c * dy * dy), bdy = _mm256_set1_ps(g.b * dy);
  s = _mm256_fmadd_ps(bdy, dx,
                      _mm256_mul_ps(_mm256_set1_ps(0.5f), _mm256_fmadd_ps(_mm256_mul_ps(_mm256_set1_ps(g.a), dx), dx, cdy)));
  vis = exp_neg8(s);
}

// Lanes where the pair passes the rules' skips (sigma in [0, sigma_max], alpha >= 1/255), and alpha.
inline __m256 contributes(const Gauss& g, __m256 s, __m256 vis, __m256& alpha) {
  alpha = _mm256_min_ps(_mm256_set1_ps(0.999f), _mm256_mul_ps(_mm256_set1_ps(g.o), vis));
  __m256 m = _mm256_and_ps(_mm256_cmp_ps(s, _mm256_setzero_ps(), _CMP_GE_OQ),
                           _mm256_cmp_ps(s, _mm256_set1_ps(g.sigma_max), _CMP_LE_OQ));
  return _mm256_and_ps(m, _mm256_cmp_ps(alpha, _mm256_set1_ps((float)(1.0 / 255.0)), _CMP_GE_OQ));
}

template <typename Rect, typename RectFn, typename SkipFn>
void forward(const float* xy, const float* con, const float* col, const float* op, const float* ext,
             const int64_t* offs, const int64_t* ids, const int64_t* order, int64_t n_order, int64_t D, int64_t width,
             int64_t height, int64_t tile_size, int64_t n_threads, float* oc, float* oT, int64_t* ol, RectFn rect_of,
             SkipFn skip_above) {
  const int64_t tiles_x = (width + tile_size - 1) / tile_size;
  rd::parallel_for(n_order, n_threads, [&](int64_t j) {
    const int64_t tile = order[j];
    const int64_t ox = (tile % tiles_x) * tile_size, oy = (tile / tiles_x) * tile_size;
    const int64_t tw = std::min(tile_size, width - ox), th = std::min(tile_size, height - oy);
    const int64_t npix = tw * th, stride = npix + 8;  // padded: a row's last vector may run 7 lanes past its end
    std::vector<float> T(stride, 1.0f), acc(D * stride, 0.0f), px(tw + 8);
    std::vector<int32_t> last(stride, 0), done(stride, 0);
    for (int64_t lx = 0; lx < tw + 8; ++lx) px[lx] = (float)(ox + lx + 0.5);
    const __m256 eps = _mm256_set1_ps((float)1e-4), one = _mm256_set1_ps(1.0f);
    int64_t n_done = 0;
    for (int64_t i = offs[tile]; i < offs[tile + 1] && n_done < npix; ++i) {
      const int64_t gid = ids[i];
      const Gauss g{xy[2 * gid], xy[2 * gid + 1], con[3 * gid], con[3 * gid + 1], con[3 * gid + 2], op[gid],
                    skip_above(op[gid])};
      const Rect r = rect_of(g.mx, g.my, ext[2 * gid], ext[2 * gid + 1], ox, oy, tw, th);
      const __m256i rel = _mm256_set1_epi32((int32_t)(i + 1 - offs[tile]));
      __m256 cg[kMaxD];
      for (int64_t k = 0; k < D; ++k) cg[k] = _mm256_set1_ps(col[gid * D + k]);
      for (int64_t ly = r.y0; ly <= r.y1; ++ly) {
        const float dy = g.my - (float)(oy + ly + 0.5);
        int64_t x0 = r.x0, x1 = r.x1;
        if (!row_span(g, dy, ox, x0, x1)) continue;
        for (int64_t x = x0; x <= x1; x += 8) {
          const int64_t p = ly * tw + x;
          __m256 dx, s, vis, alpha;
          sigma_vis(g, _mm256_loadu_ps(px.data() + x), dy, dx, s, vis);
          const __m256 not_done = _mm256_castsi256_ps(
              _mm256_cmpeq_epi32(_mm256_loadu_si256((const __m256i*)(done.data() + p)), _mm256_setzero_si256()));
          const __m256 valid = _mm256_and_ps(_mm256_and_ps(lane_mask(x1 + 1 - x), not_done), contributes(g, s, vis, alpha));
          if (_mm256_movemask_ps(valid) == 0) continue;
          const __m256 Tv = _mm256_loadu_ps(T.data() + p);
          const __m256 next_T = _mm256_mul_ps(Tv, _mm256_sub_ps(one, alpha));
          const __m256 stop = _mm256_and_ps(valid, _mm256_cmp_ps(next_T, eps, _CMP_LE_OQ));
          const __m256 use = _mm256_andnot_ps(stop, valid);
          const int stop_bits = _mm256_movemask_ps(stop);
          if (stop_bits) {
            n_done += __builtin_popcount(stop_bits);
            const __m256i d = _mm256_loadu_si256((const __m256i*)(done.data() + p));
            _mm256_storeu_si256((__m256i*)(done.data() + p), _mm256_or_si256(d, _mm256_castps_si256(stop)));
          }
          const __m256 w = _mm256_mul_ps(alpha, Tv);
          for (int64_t k = 0; k < D; ++k) {
            float* ak = acc.data() + k * stride + p;
            const __m256 av = _mm256_loadu_ps(ak);
            _mm256_storeu_ps(ak, _mm256_blendv_ps(av, _mm256_add_ps(av, _mm256_mul_ps(w, cg[k])), use));
          }
          _mm256_storeu_ps(T.data() + p, _mm256_blendv_ps(Tv, next_T, use));
          const __m256i lv = _mm256_loadu_si256((const __m256i*)(last.data() + p));
          _mm256_storeu_si256((__m256i*)(last.data() + p),
                              _mm256_castps_si256(_mm256_blendv_ps(_mm256_castsi256_ps(lv), _mm256_castsi256_ps(rel), use)));
        }
      }
    }
    for (int64_t ly = 0; ly < th; ++ly)
      for (int64_t lx = 0; lx < tw; ++lx) {
        const int64_t p = ly * tw + lx, q = (oy + ly) * width + ox + lx;
        oT[q] = T[p];
        ol[q] = offs[tile] + last[p];
        for (int64_t k = 0; k < D; ++k) oc[q * D + k] = acc[k * stride + p];
      }
  });
}

template <typename Rect, typename RectFn, typename SkipFn>
void backward(const float* xy, const float* con, const float* col, const float* op, const float* ext,
              const int64_t* offs, const int64_t* ids, const int64_t* order, int64_t n_order, int64_t D,
              int64_t width, int64_t height, int64_t tile_size, int64_t n_threads, const float* Tf, const int64_t* ll,
              const float* vc, const float* va, float* out, RectFn rect_of, SkipFn skip_above) {
  const int64_t K = 8 + D;
  const int64_t tiles_x = (width + tile_size - 1) / tile_size;
  rd::parallel_for(n_order, n_threads, [&](int64_t j) {
    const int64_t tile = order[j];
    const int64_t ox = (tile % tiles_x) * tile_size, oy = (tile / tiles_x) * tile_size;
    const int64_t tw = std::min(tile_size, width - ox), th = std::min(tile_size, height - oy);
    const int64_t npix = tw * th, stride = npix + 8;
    std::vector<float> T(stride, 1.0f), Tfin(stride, 1.0f), ga(stride, 0.0f), gc(D * stride, 0.0f);
    std::vector<float> buf(D * stride, 0.0f), px(tw + 8);
    std::vector<int32_t> last(stride, 0);
    for (int64_t lx = 0; lx < tw + 8; ++lx) px[lx] = (float)(ox + lx + 0.5);
    int64_t max_last = offs[tile];
    for (int64_t ly = 0; ly < th; ++ly)
      for (int64_t lx = 0; lx < tw; ++lx) {
        const int64_t p = ly * tw + lx, q = (oy + ly) * width + ox + lx;
        T[p] = Tfin[p] = Tf[q];
        last[p] = (int32_t)(ll[q] - offs[tile]);
        max_last = std::max(max_last, ll[q]);
        ga[p] = va[q];
        for (int64_t k = 0; k < D; ++k) gc[k * stride + p] = vc[q * D + k];
      }
    const __m256 one = _mm256_set1_ps(1.0f), half = _mm256_set1_ps(0.5f);
    const __m256 sign = _mm256_set1_ps(-0.0f);
    for (int64_t i = max_last - 1; i >= offs[tile]; --i) {
      const int64_t gid = ids[i];
      const Gauss g{xy[2 * gid], xy[2 * gid + 1], con[3 * gid], con[3 * gid + 1], con[3 * gid + 2], op[gid],
                    skip_above(op[gid])};
      const Rect r = rect_of(g.mx, g.my, ext[2 * gid], ext[2 * gid + 1], ox, oy, tw, th);
      const __m256i rel = _mm256_set1_epi32((int32_t)(i - offs[tile]));
      __m256 cg[kMaxD], lcol[kMaxD];
      for (int64_t k = 0; k < D; ++k) {
        cg[k] = _mm256_set1_ps(col[gid * D + k]);
        lcol[k] = _mm256_setzero_ps();
      }
      __m256 l0 = _mm256_setzero_ps(), l1 = l0, l2 = l0, l3 = l0, l4 = l0, lop = l0, la0 = l0, la1 = l0;
      const __m256 vo = _mm256_set1_ps(g.o), va_ = _mm256_set1_ps(g.a), vb = _mm256_set1_ps(g.b);
      const __m256 vcc = _mm256_set1_ps(g.c);
      for (int64_t ly = r.y0; ly <= r.y1; ++ly) {
        const float dyf = g.my - (float)(oy + ly + 0.5);
        const __m256 dy = _mm256_set1_ps(dyf);
        int64_t x0 = r.x0, x1 = r.x1;
        if (!row_span(g, dyf, ox, x0, x1)) continue;
        for (int64_t x = x0; x <= x1; x += 8) {
          const int64_t p = ly * tw + x;
          __m256 dx, s, vis, alpha;
          sigma_vis(g, _mm256_loadu_ps(px.data() + x), dyf, dx, s, vis);
          const __m256 before_last = _mm256_castsi256_ps(
              _mm256_cmpgt_epi32(_mm256_loadu_si256((const __m256i*)(last.data() + p)), rel));
          const __m256 valid =
              _mm256_and_ps(_mm256_and_ps(lane_mask(x1 + 1 - x), before_last), contributes(g, s, vis, alpha));
          if (_mm256_movemask_ps(valid) == 0) continue;
          const __m256 ra = _mm256_div_ps(one, _mm256_sub_ps(one, alpha));
          const __m256 Told = _mm256_loadu_ps(T.data() + p);
          const __m256 Tn = _mm256_mul_ps(Told, ra);
          _mm256_storeu_ps(T.data() + p, _mm256_blendv_ps(Told, Tn, valid));
          const __m256 fac = _mm256_mul_ps(alpha, Tn);
          __m256 v_alpha = _mm256_mul_ps(_mm256_mul_ps(_mm256_loadu_ps(Tfin.data() + p), ra), _mm256_loadu_ps(ga.data() + p));
          for (int64_t k = 0; k < D; ++k) {
            const __m256 gk = _mm256_loadu_ps(gc.data() + k * stride + p);
            float* bp = buf.data() + k * stride + p;
            const __m256 bk = _mm256_loadu_ps(bp);
            lcol[k] = _mm256_add_ps(lcol[k], _mm256_and_ps(valid, _mm256_mul_ps(fac, gk)));
            v_alpha = _mm256_add_ps(v_alpha, _mm256_mul_ps(_mm256_sub_ps(_mm256_mul_ps(cg[k], Tn), _mm256_mul_ps(bk, ra)), gk));
            _mm256_storeu_ps(bp, _mm256_blendv_ps(bk, _mm256_add_ps(bk, _mm256_mul_ps(cg[k], fac)), valid));
          }
          const __m256 raw = _mm256_mul_ps(vo, vis);
          const __m256 m = _mm256_and_ps(valid, _mm256_cmp_ps(raw, _mm256_set1_ps(0.999f), _CMP_LE_OQ));
          const __m256 v_sigma = _mm256_xor_ps(sign, _mm256_mul_ps(raw, v_alpha));
          const __m256 gx = _mm256_mul_ps(v_sigma, _mm256_fmadd_ps(va_, dx, _mm256_mul_ps(vb, dy)));
          const __m256 gy = _mm256_mul_ps(v_sigma, _mm256_fmadd_ps(vb, dx, _mm256_mul_ps(vcc, dy)));
          l0 = _mm256_add_ps(l0, _mm256_and_ps(m, gx));
          l1 = _mm256_add_ps(l1, _mm256_and_ps(m, gy));
          l2 = _mm256_add_ps(l2, _mm256_and_ps(m, _mm256_mul_ps(_mm256_mul_ps(half, v_sigma), _mm256_mul_ps(dx, dx))));
          l3 = _mm256_add_ps(l3, _mm256_and_ps(m, _mm256_mul_ps(v_sigma, _mm256_mul_ps(dx, dy))));
          l4 = _mm256_add_ps(l4, _mm256_and_ps(m, _mm256_mul_ps(_mm256_mul_ps(half, v_sigma), _mm256_mul_ps(dy, dy))));
          lop = _mm256_add_ps(lop, _mm256_and_ps(m, _mm256_mul_ps(vis, v_alpha)));
          la0 = _mm256_add_ps(la0, _mm256_and_ps(m, _mm256_andnot_ps(sign, gx)));
          la1 = _mm256_add_ps(la1, _mm256_and_ps(m, _mm256_andnot_ps(sign, gy)));
        }
      }
      float* o = out + i * K;
      o[0] = hsum(l0);
      o[1] = hsum(l1);
      o[2] = hsum(l2);
      o[3] = hsum(l3);
      o[4] = hsum(l4);
      for (int64_t k = 0; k < D; ++k) o[5 + k] = hsum(lcol[k]);
      o[5 + D] = hsum(lop);
      o[6 + D] = hsum(la0);
      o[7 + D] = hsum(la1);
    }
  });
}

}  // namespace rd_avx2
