// The float32 compositing forward and backward of composite.cpp, eight pixels of a tile row at a time (AVX2 + FMA).
//
// The same rules and order as the scalar kernels (per pixel, front to back: skip sigma < 0 or alpha < 1/255, stop
// when the transmittance would fall to 1e-4 or below; backward from the last contributor with T recovered by
// division): each lane is one pixel and the decisions become lane masks, so no lane ever sees another pixel's
// state. A tile row is split into aligned vectors of eight pixels (two for 16-pixel tiles); lanes past the tile's
// width never contribute. Only the vectors that a Gaussian's exact footprint reaches are visited (`reach_masks`:
// per row, the pixels whose sigma can pass the cut sigma <= ln(255 o), the opacity-aware ellipse, with a pixel of
// margin; every other pixel the rules skip anyway, so this changes no result, which
// tests/test_raster_kernels.py checks bit for bit against the uncut kernel, cull = 0). The channel count is a
// template parameter, so the per-pixel state and the per-Gaussian sums stay in registers; no branch depends on the
// lanes' decisions (only a stop, rare, is a branch), so the exps of consecutive Gaussians overlap.
//
// Forward: per vector of pixels, its state (T, colour sums, last contributor, stopped lanes) in registers while the
// tile's depth-sorted Gaussians that reach it go by. Backward: per Gaussian, back to front, its gradient sums in
// registers while it visits its vectors; per-tile pixel state is planar ([channel][pixel]), and of gsplat's buffer
// (the colour behind) only its dot product with dL/dcolour is kept, the one way it enters dL/dalpha. Sums over a
// Gaussian's pixels are taken lane-wise and then across the lanes in a fixed order: deterministic, though in another
// order than the scalar kernel (float32 rounding differs at the last bits). Only compiled with AVX2 and FMA.
#pragma once
#include <immintrin.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#include "common.h"

namespace rd_avx2 {

constexpr int64_t kMaxD = 8;     // channels handled here (RGB + depth = 4); more go to the scalar kernel
constexpr int64_t kMaxTile = 16;  // tile sizes handled here (a row is at most two vectors); larger go to the scalar one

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

// The horizontal sums of eight vectors at once, each added as ((0 + 1) + (2 + 3)) + ((4 + 5) + (6 + 7)): a fixed order
// (the one a lane-by-lane sum of the stored vector had: the same bits; float addition commutes exactly).
inline __m256 hsum8(const __m256* v) {
  const __m256 a = _mm256_hadd_ps(_mm256_hadd_ps(v[0], v[1]), _mm256_hadd_ps(v[2], v[3]));
  const __m256 b = _mm256_hadd_ps(_mm256_hadd_ps(v[4], v[5]), _mm256_hadd_ps(v[6], v[7]));
  return _mm256_add_ps(_mm256_permute2f128_ps(a, b, 0x20), _mm256_permute2f128_ps(a, b, 0x31));
}

struct Gauss {
  float mx, my, a, b, c, o, sigma_max;
};

// Which vectors of eight pixels (aligned to the tile) the Gaussian reaches, as row masks: bit ly of m[v] is set
// when row ly has pixels in vector v whose sigma can be <= sigma_max. Per row, the pixels of the Gaussian's
// rectangle r solving 0.5 a dx^2 + b dy dx + 0.5 c dy^2 <= sigma_max (dx = mx - px, dy = my - py), in float64 and
// widened by a pixel each side so rounding never drops a pixel the rules keep; four rows per vector of doubles. Every
// pixel outside these vectors the rules skip anyway, so the masks only save work. A conic that is not an ellipse
// (a <= 0) keeps the rectangle.
template <typename Rect>
inline void reach_masks(const Gauss& g, const Rect& r, int64_t ox, int64_t oy, uint32_t m[2]) {
  m[0] = m[1] = 0;
  if (r.x0 > r.x1 || r.y0 > r.y1) return;
  const uint32_t rows = ((2u << r.y1) - 1u) & ~((1u << r.y0) - 1u);
  if (!(g.a > 0)) {
    for (int v = 0; v < 2; ++v) m[v] = (r.x0 <= 8 * v + 7 && r.x1 >= 8 * v) ? rows : 0u;
    return;
  }
  const __m256d b = _mm256_set1_pd(g.b), c = _mm256_set1_pd(g.c), a = _mm256_set1_pd(g.a);
  const __m256d inv_a = _mm256_set1_pd(1.0 / g.a), two_smax = _mm256_set1_pd(2.0 * g.sigma_max);
  const __m256d base = _mm256_set1_pd((double)g.mx - 0.5 - (double)ox), zero = _mm256_setzero_pd();
  const __m256d lo_rect = _mm256_set1_pd((double)r.x0), hi_rect = _mm256_set1_pd((double)r.x1);
  const __m256d one = _mm256_set1_pd(1.0), seven = _mm256_set1_pd(7.0), eight = _mm256_set1_pd(8.0);
  const __m256d fifteen = _mm256_set1_pd(15.0);
  for (int64_t ly = r.y0; ly <= r.y1; ly += 4) {
    alignas(16) float dyf[4];
    for (int q = 0; q < 4; ++q) dyf[q] = g.my - (float)(oy + ly + q + 0.5);
    const __m256d dy = _mm256_cvtps_pd(_mm_load_ps(dyf));
    const __m256d bdy = _mm256_mul_pd(b, dy);
    const __m256d disc = _mm256_sub_pd(_mm256_mul_pd(bdy, bdy),
                                       _mm256_mul_pd(a, _mm256_sub_pd(_mm256_mul_pd(_mm256_mul_pd(c, dy), dy), two_smax)));
    const __m256d root = _mm256_sqrt_pd(_mm256_max_pd(disc, zero));
    // dx_hi = (-bdy + root) / a, dx_lo = (-bdy - root) / a; px - 0.5 - ox in [mx - dx_hi, mx - dx_lo].
    const __m256d dx_hi = _mm256_mul_pd(_mm256_sub_pd(root, bdy), inv_a);
    const __m256d dx_lo = _mm256_mul_pd(_mm256_sub_pd(_mm256_sub_pd(zero, bdy), root), inv_a);
    const __m256d lo = _mm256_max_pd(
        _mm256_sub_pd(_mm256_round_pd(_mm256_sub_pd(base, dx_hi), _MM_FROUND_TO_POS_INF | _MM_FROUND_NO_EXC), one),
        lo_rect);
    const __m256d hi = _mm256_min_pd(
        _mm256_add_pd(_mm256_round_pd(_mm256_sub_pd(base, dx_lo), _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC), one),
        hi_rect);
    // disc < 0 or NaN: no pixel (sigma is NaN where the conic is, and the rules skip it).
    const __m256d row = _mm256_and_pd(_mm256_cmp_pd(disc, zero, _CMP_GE_OQ), _mm256_cmp_pd(lo, hi, _CMP_LE_OQ));
    const __m256d v0 = _mm256_and_pd(row, _mm256_cmp_pd(lo, seven, _CMP_LE_OQ));
    const __m256d v1 = _mm256_and_pd(row, _mm256_and_pd(_mm256_cmp_pd(lo, fifteen, _CMP_LE_OQ),
                                                        _mm256_cmp_pd(hi, eight, _CMP_GE_OQ)));
    m[0] |= (uint32_t)_mm256_movemask_pd(_mm256_and_pd(v0, _mm256_cmp_pd(hi, zero, _CMP_GE_OQ))) << ly;
    m[1] |= (uint32_t)_mm256_movemask_pd(v1) << ly;
  }
  m[0] &= rows;
  m[1] &= rows;
}

inline __m256 pixel_centres(int64_t x) {  // (float)(x + lane + 0.5) of the eight lanes
  return _mm256_add_ps(_mm256_cvtepi32_ps(_mm256_add_epi32(_mm256_set1_epi32((int32_t)x),
                                                           _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7))),
                       _mm256_set1_ps(0.5f));
}

// sigma = 0.5 (a dx^2 + c dy^2) + b dx dy and exp(-sigma) of one Gaussian at eight pixel centres px, given 0.5 a,
// 0.5 c dy^2 and b dy of its row (halving is exact: the same bits as halving the sum).
inline void sigma_vis(__m256 mx, __m256 ha, __m256 px, __m256 hcdy, __m256 bdy, __m256& dx, __m256& s, __m256& vis) {
  dx = _mm256_sub_ps(mx, px);
  s = _mm256_fmadd_ps(bdy, dx, _mm256_fmadd_ps(_mm256_mul_ps(ha, dx), dx, hcdy));
  vis = exp_neg8(s);
}

// Lanes where the pair passes the rules' skips (sigma >= 0, alpha >= 1/255), and alpha. Where sigma > sigma_max,
// alpha < 1/255 however exp rounds (composite.cpp's skip_above), so the sigma cut needs no test of its own.
inline __m256 contributes(__m256 o, __m256 s, __m256 vis, __m256& alpha) {
  alpha = _mm256_min_ps(_mm256_set1_ps(0.999f), _mm256_mul_ps(o, vis));
  return _mm256_and_ps(_mm256_cmp_ps(s, _mm256_setzero_ps(), _CMP_GE_OQ),
                       _mm256_cmp_ps(alpha, _mm256_set1_ps((float)(1.0 / 255.0)), _CMP_GE_OQ));
}

template <typename SkipFn>
inline Gauss gauss_of(const float* xy, const float* con, const float* op, int64_t gid, SkipFn skip_above) {
  return Gauss{xy[2 * gid], xy[2 * gid + 1], con[3 * gid], con[3 * gid + 1], con[3 * gid + 2], op[gid],
               skip_above(op[gid])};
}

// Per row ly of a tile (pixel centres py): c dy^2 / 2 and b dy (dy = my - py[ly]) and dy itself where asked,
// eight rows at a time; as the scalar float products (c * dy) * dy and b * dy.
inline void row_terms(const Gauss& g, const float* py, float* hcdy, float* bdy, float* dys) {
  const __m256 c = _mm256_set1_ps(g.c), b = _mm256_set1_ps(g.b), my = _mm256_set1_ps(g.my);
  for (int64_t ly = 0; ly < kMaxTile; ly += 8) {
    const __m256 dy = _mm256_sub_ps(my, _mm256_load_ps(py + ly));
    _mm256_storeu_ps(hcdy + ly, _mm256_mul_ps(_mm256_set1_ps(0.5f), _mm256_mul_ps(_mm256_mul_ps(c, dy), dy)));
    _mm256_storeu_ps(bdy + ly, _mm256_mul_ps(b, dy));
    if (dys) _mm256_storeu_ps(dys + ly, dy);
  }
}

template <int D, typename Rect, typename RectFn, typename SkipFn>
void forward_d(const float* xy, const float* con, const float* col, const float* op, const float* ext,
               const int64_t* offs, const int64_t* ids, const int64_t* order, int64_t n_order, int64_t width,
               int64_t height, int64_t tile_size, int64_t n_threads, float* oc, float* oT, int64_t* ol, uint32_t* reach,
               RectFn rect_of, SkipFn skip_above) {
  const int64_t tiles_x = (width + tile_size - 1) / tile_size;
  // Per Gaussian of a tile: mx, a / 2, o, its index + 1 (int32 bits), colour, c dy^2 / 2 and b dy per row.
  constexpr int64_t P = 4 + D + 2 * kMaxTile;
  rd::parallel_for(n_order, n_threads, [&](int64_t j) {
    thread_local std::vector<float> par;
    // Per vector of pixels (row ly, column v: list k = 16 v + ly), the tile's Gaussians that reach it, in depth order:
    // a vector visits only those, never skipping past the ones that reach other rows (small Gaussians reach few).
    thread_local std::vector<int32_t> lists;
    const int64_t tile = order[j];
    const int64_t ox = (tile % tiles_x) * tile_size, oy = (tile / tiles_x) * tile_size;
    const int64_t tw = std::min(tile_size, width - ox), th = std::min(tile_size, height - oy);
    const int64_t nv = (tw + 7) / 8, start = offs[tile], n = offs[tile + 1] - start;
    par.resize(P * n);
    float* const pr = par.data();
    uint32_t* const ms = reach + 2 * start;  // the reach masks, kept for the backward
    int64_t heads[2 * kMaxTile + 1] = {0};
    alignas(32) float py[kMaxTile];
    for (int64_t ly = 0; ly < kMaxTile; ++ly) py[ly] = (float)(oy + ly + 0.5);
    for (int64_t i = 0; i < n; ++i) {
      const int64_t gid = ids[start + i];
      const Gauss g = gauss_of(xy, con, op, gid, skip_above);
      uint32_t* m = ms + 2 * i;
      reach_masks(g, rect_of(g.mx, g.my, ext[2 * gid], ext[2 * gid + 1], ox, oy, tw, th), ox, oy, m);
      if (!(m[0] | m[1])) continue;
      float* p = pr + P * i;
      const int32_t next = (int32_t)(i + 1);
      p[0] = g.mx, p[1] = 0.5f * g.a, p[2] = g.o;
      std::memcpy(p + 3, &next, sizeof(next));
      for (int k = 0; k < D; ++k) p[4 + k] = col[gid * D + k];
      row_terms(g, py, p + 4 + D, p + 4 + D + kMaxTile, nullptr);
      for (int v = 0; v < 2; ++v)
        for (uint32_t bits = m[v]; bits; bits &= bits - 1) ++heads[1 + kMaxTile * v + __builtin_ctz(bits)];
    }
    for (int64_t k = 0; k < 2 * kMaxTile; ++k) heads[k + 1] += heads[k];
    lists.resize(heads[2 * kMaxTile]);
    int32_t* const ls = lists.data();
    {
      int64_t fill[2 * kMaxTile];
      std::copy(heads, heads + 2 * kMaxTile, fill);
      for (int64_t i = 0; i < n; ++i)
        for (int v = 0; v < 2; ++v)
          for (uint32_t bits = ms[2 * i + v]; bits; bits &= bits - 1)
            ls[fill[kMaxTile * v + __builtin_ctz(bits)]++] = (int32_t)i;
    }
    const __m256 eps = _mm256_set1_ps((float)1e-4), one = _mm256_set1_ps(1.0f), zero = _mm256_setzero_ps();
    for (int64_t ly = 0; ly < th; ++ly) {
      for (int64_t v = 0; v < nv; ++v) {
        const __m256 px = pixel_centres(ox + 8 * v);
        // Lanes past the tile's width start stopped: they never contribute.
        const __m256 inside = _mm256_castsi256_ps(_mm256_cmpgt_epi32(
            _mm256_set1_epi32((int32_t)(tw - 8 * v)), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7)));
        __m256 T = one, done = _mm256_xor_ps(inside, _mm256_castsi256_ps(_mm256_set1_epi32(-1)));
        __m256 acc[D];
        for (int k = 0; k < D; ++k) acc[k] = zero;
        __m256 last = zero;  // int32 bits
        const int64_t k_list = kMaxTile * v + ly;
        // No branch on the lanes' decisions (only on a stop, rare): the next Gaussians' exp overlap this one's.
        for (int64_t t = heads[k_list]; t < heads[k_list + 1]; ++t) {
          const float* p = pr + P * ls[t];
          __m256 dx, s, vis, alpha;
          sigma_vis(_mm256_broadcast_ss(p), _mm256_broadcast_ss(p + 1), px, _mm256_broadcast_ss(p + 4 + D + ly),
                    _mm256_broadcast_ss(p + 4 + D + kMaxTile + ly), dx, s, vis);
          const __m256 valid = _mm256_andnot_ps(done, contributes(_mm256_broadcast_ss(p + 2), s, vis, alpha));
          const __m256 next_T = _mm256_mul_ps(T, _mm256_sub_ps(one, alpha));
          const __m256 stop = _mm256_and_ps(valid, _mm256_cmp_ps(next_T, eps, _CMP_LE_OQ));
          const __m256 use = _mm256_andnot_ps(stop, valid);
          // w = 0 on the other lanes: acc + 0 * c is acc (colours are finite), as the rule's skip leaves it.
          const __m256 w = _mm256_and_ps(use, _mm256_mul_ps(alpha, T));
          for (int k = 0; k < D; ++k) acc[k] = _mm256_add_ps(acc[k], _mm256_mul_ps(w, _mm256_broadcast_ss(p + 4 + k)));
          T = _mm256_blendv_ps(T, next_T, use);
          last = _mm256_blendv_ps(last, _mm256_broadcast_ss(p + 3), use);
          if (_mm256_movemask_ps(stop)) {
            done = _mm256_or_ps(done, stop);
            if (_mm256_movemask_ps(done) == 0xFF) break;
          }
        }
        alignas(32) float Ts[8], as[D][8];
        alignas(32) int32_t Ls[8];
        _mm256_store_ps(Ts, T);
        _mm256_store_si256((__m256i*)Ls, _mm256_castps_si256(last));
        for (int k = 0; k < D; ++k) _mm256_store_ps(as[k], acc[k]);
        for (int64_t t = 0; t < 8 && 8 * v + t < tw; ++t) {
          const int64_t q = (oy + ly) * width + ox + 8 * v + t;
          oT[q] = Ts[t];
          ol[q] = start + Ls[t];
          for (int k = 0; k < D; ++k) oc[q * D + k] = as[k][t];
        }
      }
    }
  });
}

template <int D, typename Rect, typename RectFn, typename SkipFn>
void backward_d(const float* xy, const float* con, const float* col, const float* op, const float* ext,
                const int64_t* offs, const int64_t* ids, const int64_t* order, int64_t n_order, int64_t width,
                int64_t height, int64_t tile_size, int64_t n_threads, const float* Tf, const int64_t* ll,
                const float* vc, const float* va, const uint32_t* reach, float* out, SkipFn skip_above) {
  constexpr int64_t K = 8 + D, S = kMaxTile * kMaxTile;  // planar state: pixel (ly, lx) at ly * kMaxTile + lx
  const int64_t tiles_x = (width + tile_size - 1) / tile_size;
  rd::parallel_for(n_order, n_threads, [&](int64_t j) {
    const int64_t tile = order[j];
    const int64_t ox = (tile % tiles_x) * tile_size, oy = (tile / tiles_x) * tile_size;
    const int64_t tw = std::min(tile_size, width - ox), th = std::min(tile_size, height - oy);
    const int64_t start = offs[tile];
    // T (recovered back to front), Tfin * dL/dalpha, dL/dcolour, last (relative) and, of the colour behind the
    // Gaussian (gsplat's buffer), only its dot product with dL/dcolour: the one way the buffer enters dL/dalpha.
    // Lanes outside the tile keep last = 0, so they never pass the "before the last contributor" test.
    alignas(32) float T[S], TG[S], gc[D][S], bdot[S];
    alignas(32) int32_t last[S];
    int64_t max_last = start;
    for (int64_t p = 0; p < S; ++p) {
      T[p] = 1.0f, TG[p] = 0.0f, bdot[p] = 0.0f, last[p] = 0;
      for (int k = 0; k < D; ++k) gc[k][p] = 0.0f;
    }
    for (int64_t ly = 0; ly < th; ++ly)
      for (int64_t lx = 0; lx < tw; ++lx) {
        const int64_t p = ly * kMaxTile + lx, q = (oy + ly) * width + ox + lx;
        T[p] = Tf[q];
        TG[p] = Tf[q] * va[q];
        last[p] = (int32_t)(ll[q] - start);
        max_last = std::max(max_last, ll[q]);
        for (int k = 0; k < D; ++k) gc[k][p] = vc[q * D + k];
      }
    const __m256 one = _mm256_set1_ps(1.0f), sign = _mm256_set1_ps(-0.0f), thr = _mm256_set1_ps(0.999f);
    alignas(32) float py[kMaxTile], hcdy[kMaxTile], bdy[kMaxTile], dys[kMaxTile];
    for (int64_t ly = 0; ly < kMaxTile; ++ly) py[ly] = (float)(oy + ly + 0.5);
    const __m256 px[2] = {pixel_centres(ox), pixel_centres(ox + 8)};
    for (int64_t i = max_last - 1; i >= start; --i) {
      const int64_t gid = ids[i];
      const Gauss g = gauss_of(xy, con, op, gid, skip_above);
      const uint32_t* const m = reach + 2 * i;  // the forward's
      if (!(m[0] | m[1])) continue;  // reaches no pixel of the tile: its gradients stay the caller's zeros
      const __m256i rel = _mm256_set1_epi32((int32_t)(i - start));
      __m256 cg[D], lcol[D];
      for (int k = 0; k < D; ++k) {
        cg[k] = _mm256_set1_ps(col[gid * D + k]);
        lcol[k] = _mm256_setzero_ps();
      }
      // Sums of gx, gy, vs * dx^2, vs * dx * dy, vs * dy^2 (vs = dL/dsigma), vis * dL/dalpha, |gx|, |gy|.
      __m256 gxs = _mm256_setzero_ps(), gys = gxs, sxx = gxs, sxy = gxs, syy = gxs, sop = gxs, sgx = gxs, sgy = gxs;
      const __m256 vo = _mm256_set1_ps(g.o), mx = _mm256_set1_ps(g.mx), va_ = _mm256_set1_ps(g.a);
      const __m256 ha = _mm256_set1_ps(0.5f * g.a);
      row_terms(g, py, hcdy, bdy, dys);
      const __m256 vb = _mm256_set1_ps(g.b), vcc = _mm256_set1_ps(g.c);
      int32_t vec_p[kMaxTile * 2];  // the vectors it reaches (their first pixel)
      int64_t n_vec = 0;
      for (int v = 0; v < 2; ++v)
        for (uint32_t bits = m[v]; bits; bits &= bits - 1) vec_p[n_vec++] = __builtin_ctz(bits) * kMaxTile + 8 * v;
      {
        for (int64_t e = 0; e < n_vec; ++e) {
          const int64_t p = vec_p[e], ly = p / kMaxTile;
          const __m256 dy = _mm256_broadcast_ss(dys + ly);
          __m256 dx, s, vis, alpha;
          sigma_vis(mx, ha, px[(p / 8) & 1], _mm256_broadcast_ss(hcdy + ly), _mm256_broadcast_ss(bdy + ly), dx, s, vis);
          const __m256 before_last =
              _mm256_castsi256_ps(_mm256_cmpgt_epi32(_mm256_load_si256((const __m256i*)(last + p)), rel));
          const __m256 valid = _mm256_and_ps(before_last, contributes(vo, s, vis, alpha));
          const __m256 ra = _mm256_div_ps(one, _mm256_sub_ps(one, alpha));
          const __m256 Tn = _mm256_mul_ps(_mm256_load_ps(T + p), _mm256_blendv_ps(one, ra, valid));
          _mm256_store_ps(T + p, Tn);
          const __m256 fac = _mm256_and_ps(valid, _mm256_mul_ps(alpha, Tn));
          __m256 dot_c = _mm256_setzero_ps();
          for (int k = 0; k < D; ++k) {
            const __m256 gk = _mm256_load_ps(gc[k] + p);
            lcol[k] = _mm256_fmadd_ps(fac, gk, lcol[k]);
            dot_c = _mm256_fmadd_ps(cg[k], gk, dot_c);
          }
          // dL/dalpha = Tfin dL/dA / (1 - alpha) + sum_k (c_k T - buf_k / (1 - alpha)) dL/dC_k
          const __m256 bd = _mm256_load_ps(bdot + p);
          const __m256 v_alpha = _mm256_fmadd_ps(Tn, dot_c, _mm256_mul_ps(ra, _mm256_sub_ps(_mm256_load_ps(TG + p), bd)));
          _mm256_store_ps(bdot + p, _mm256_fmadd_ps(fac, dot_c, bd));  // buf_k += c_k fac (+ 0 on the other lanes)
          const __m256 raw = _mm256_mul_ps(vo, vis);
          const __m256 m = _mm256_and_ps(valid, _mm256_cmp_ps(raw, thr, _CMP_LE_OQ));  // alpha not clamped
          const __m256 vs = _mm256_and_ps(m, _mm256_xor_ps(sign, _mm256_mul_ps(raw, v_alpha)));
          const __m256 u = _mm256_mul_ps(vs, dx), w = _mm256_mul_ps(vs, dy);
          sxx = _mm256_fmadd_ps(u, dx, sxx);
          sxy = _mm256_fmadd_ps(u, dy, sxy);
          syy = _mm256_fmadd_ps(w, dy, syy);
          sop = _mm256_add_ps(sop, _mm256_and_ps(m, _mm256_mul_ps(vis, v_alpha)));
          const __m256 gx = _mm256_fmadd_ps(va_, u, _mm256_mul_ps(vb, w));
          const __m256 gy = _mm256_fmadd_ps(vb, u, _mm256_mul_ps(vcc, w));
          sgx = _mm256_add_ps(sgx, _mm256_andnot_ps(sign, gx));
          sgy = _mm256_add_ps(sgy, _mm256_andnot_ps(sign, gy));
          gxs = _mm256_add_ps(gxs, gx);
          gys = _mm256_add_ps(gys, gy);
        }
      }
      const __m256 z = _mm256_setzero_ps();
      __m256 v[16] = {gxs, gys, sxx, sxy, syy, z, z, z, z, z, z, z, z, z, z, z};
      for (int k = 0; k < D; ++k) v[5 + k] = lcol[k];
      v[5 + D] = sop, v[6 + D] = sgx, v[7 + D] = sgy;
      alignas(32) float sums[16];
      _mm256_store_ps(sums, hsum8(v));
      if (K > 8) _mm256_store_ps(sums + 8, hsum8(v + 8));
      sums[2] *= 0.5f, sums[4] *= 0.5f;
      std::memcpy(out + i * K, sums, K * sizeof(float));
    }
  });
}

// FN<D, ...>(args) for the call's channel count D in [1, kMaxD].
#define RD_AVX2_BY_D(FN, ...)                              \
  switch (D) {                                             \
    case 1: return FN<1, Rect, RectFn, SkipFn>(__VA_ARGS__); \
    case 2: return FN<2, Rect, RectFn, SkipFn>(__VA_ARGS__); \
    case 3: return FN<3, Rect, RectFn, SkipFn>(__VA_ARGS__); \
    case 4: return FN<4, Rect, RectFn, SkipFn>(__VA_ARGS__); \
    case 5: return FN<5, Rect, RectFn, SkipFn>(__VA_ARGS__); \
    case 6: return FN<6, Rect, RectFn, SkipFn>(__VA_ARGS__); \
    case 7: return FN<7, Rect, RectFn, SkipFn>(__VA_ARGS__); \
    default: return FN<8, Rect, RectFn, SkipFn>(__VA_ARGS__); \
  }

// Whether these kernels cover the call (else the caller runs the scalar kernel).
inline bool covers(int64_t D, int64_t tile_size) { return D >= 1 && D <= kMaxD && tile_size <= kMaxTile; }

template <typename Rect, typename RectFn, typename SkipFn>
void forward(const float* xy, const float* con, const float* col, const float* op, const float* ext,
             const int64_t* offs, const int64_t* ids, const int64_t* order, int64_t n_order, int64_t D, int64_t width,
             int64_t height, int64_t tile_size, int64_t n_threads, float* oc, float* oT, int64_t* ol, uint32_t* reach,
             RectFn rect_of, SkipFn skip_above) {
  RD_AVX2_BY_D(forward_d, xy, con, col, op, ext, offs, ids, order, n_order, width, height, tile_size, n_threads, oc, oT,
               ol, reach, rect_of, skip_above)
}

template <typename Rect, typename RectFn, typename SkipFn>
void backward(const float* xy, const float* con, const float* col, const float* op, const float* ext,
              const int64_t* offs, const int64_t* ids, const int64_t* order, int64_t n_order, int64_t D,
              int64_t width, int64_t height, int64_t tile_size, int64_t n_threads, const float* Tf, const int64_t* ll,
              const float* vc, const float* va, const uint32_t* reach, float* out, RectFn, SkipFn skip_above) {
  RD_AVX2_BY_D(backward_d, xy, con, col, op, ext, offs, ids, order, n_order, width, height, tile_size, n_threads, Tf, ll,
               vc, va, reach, out, skip_above)
}

}  // namespace rd_avx2
