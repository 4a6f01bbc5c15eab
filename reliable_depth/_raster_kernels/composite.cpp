// CPU tile compositing with gsplat 1.4.0's rules, forward and analytic backward.
//
// Mirrors gsplat/cuda/csrc/rasterize_to_pixels_fwd.cu and rasterize_to_pixels_bwd.cu (gsplat 1.4.0, Apache-2.0):
// per pixel, front to back over its tile's depth-sorted Gaussians, alpha = min(0.999, o * exp(-sigma)), skipped
// when sigma < 0 or alpha < 1/255, stop (exclusive) when the transmittance would fall to 1e-4 or below; the forward
// saves the final transmittance and one past the last contributing intersection per pixel, and the backward walks
// back from there, recovering each T by division as gsplat does. Threads take tiles one at a time from a shared
// counter (the caller orders them busiest first), and for each Gaussian visit only the pixels inside its footprint
// rectangle (float32 with AVX2: its opacity-aware ellipse): outside it alpha < 1/255, which the rules skip anyway;
// cull = 0 (tests) sends every pixel within the extents to the rules. Backgrounds are applied by the caller.
// Gradients are written per intersection (no races); the caller sums them per Gaussian. The AVX2 forward also
// writes each intersection's reach masks (which vectors of pixels its ellipse reaches), which its backward reads
// instead of computing them again; the scalar kernels leave that buffer alone.
//
// A plain C ABI over raw pointers (no torch headers): it compiles in seconds and is loaded with ctypes, which
// releases the GIL during the call. Layouts: means2d [N, 2], conics [N, 3], colors [N, D], opacities [N],
// extents [N, 2] (pixel half extents), tile_offsets [n_tiles + 1], flatten_ids [M] (depth-sorted per tile),
// order [n_order] (the tiles to process); images [H, W, (D)] row-major.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <type_traits>
#include <vector>

#include "common.h"

#if defined(__AVX2__) && defined(__FMA__)
#include "composite_avx2.h"
#define RD_AVX2 1
#endif

namespace {

template <typename F>
void run_tiles(int64_t n_order, int64_t n_threads, F&& body) {
  rd::parallel_for(n_order, n_threads, body);
}

constexpr double kAlphaThreshold = 1.0 / 255.0;
constexpr double kMaxAlpha = 0.999;
constexpr double kTransmittanceEps = 1e-4;

struct Rect {
  int64_t x0, x1, y0, y1;  // inclusive local pixel bounds inside the tile; empty if x0 > x1 or y0 > y1
};

template <typename S>
inline Rect pixel_rect(S mx, S my, S hx, S hy, int64_t ox, int64_t oy, int64_t tw, int64_t th) {
  // Pixel centres ox + lx + 0.5 within [mx - hx, mx + hx].
  Rect r;
  r.x0 = std::max<int64_t>(0, (int64_t)std::ceil((double)mx - hx - 0.5 - ox));
  r.x1 = std::min<int64_t>(tw - 1, (int64_t)std::floor((double)mx + hx - 0.5 - ox));
  r.y0 = std::max<int64_t>(0, (int64_t)std::ceil((double)my - hy - 0.5 - oy));
  r.y1 = std::min<int64_t>(th - 1, (int64_t)std::floor((double)my + hy - 0.5 - oy));
  return r;
}

// Above this sigma, o * exp(-sigma) < exp(-1e-3) / 255 however exp rounds: the pair is skipped without evaluating
// exp. Below it the exact test decides, so the decisions are those of the plain rule.
template <typename S>
inline S skip_above(S o) {
  return (S)(std::log(std::max((double)o, 1e-30) * 255.0) + 1e-3);
}

// No cut (cull = 0, for tests): every pixel of the extents goes to the rules.
template <typename S>
inline S no_skip(S) {
  return std::numeric_limits<S>::infinity();
}

// sigma and exp(-sigma) of one Gaussian over the pixel centres px[0, n) of a row at offset dy (the buffers hold
// kLanes more). float32 with AVX2 runs composite_avx2.h instead; this scalar path keeps std::exp (float64: the
// precision the parity tests check the rules in).
constexpr int64_t kLanes = 8;

template <typename S>
inline void row_sigma(S mx, S dy, S a, S b, S c, const S* px, int64_t n, S* sig, S* vis) {
  for (int64_t t = 0; t < n; ++t) {
    const S dx = mx - px[t];
    sig[t] = S(0.5) * (a * dx * dx + c * dy * dy) + b * dx * dy;
    vis[t] = std::exp(-sig[t]);
  }
}


template <typename S>
void forward_impl(const S* xy, const S* con, const S* col, const S* op, const S* ext, const int64_t* offs,
                  const int64_t* ids, const int64_t* order, int64_t n_order, int64_t D, int64_t width, int64_t height,
                  int64_t tile_size, int64_t n_threads, S* oc, S* oT, int64_t* ol, uint32_t* reach, int64_t cull) {
  S (*const skip)(S) = cull ? skip_above<S> : no_skip<S>;
#ifdef RD_AVX2
  if constexpr (std::is_same_v<S, float>) {
    if (rd_avx2::covers(D, tile_size))
      return rd_avx2::forward<Rect>(xy, con, col, op, ext, offs, ids, order, n_order, D, width, height, tile_size,
                                    n_threads, oc, oT, ol, reach, pixel_rect<float>, skip);
  }
#endif
  const int64_t tiles_x = (width + tile_size - 1) / tile_size;
  run_tiles(n_order, n_threads, [&](int64_t j) {
    thread_local std::vector<S> T, acc, px, sig, vis;
    thread_local std::vector<int64_t> last;
    thread_local std::vector<char> done;
    {
      const int64_t tile = order[j];
      const int64_t ox = (tile % tiles_x) * tile_size, oy = (tile / tiles_x) * tile_size;
      const int64_t tw = std::min(tile_size, width - ox), th = std::min(tile_size, height - oy);
      const int64_t npix = tw * th;
      T.assign(npix, S(1));
      acc.assign(npix * D, S(0));
      last.assign(npix, offs[tile]);
      done.assign(npix, 0);
      px.resize(tw + kLanes);  // row_sigma may read and write up to kLanes - 1 past a row's end
      sig.resize(tw + kLanes);
      vis.resize(tw + kLanes);
      for (int64_t lx = 0; lx < tw + kLanes; ++lx) px[lx] = (S)(ox + lx + 0.5);
      // Plain pointers: thread_local vectors read in the loop would cost a TLS lookup per access.
      S *const T_ = T.data(), *const acc_ = acc.data(), *const px_ = px.data(), *const sig_ = sig.data();
      S* const vis_ = vis.data();
      int64_t* const last_ = last.data();
      char* const done_ = done.data();
      int64_t n_done = 0;
      for (int64_t i = offs[tile]; i < offs[tile + 1] && n_done < npix; ++i) {
        const int64_t g = ids[i];
        const S mx = xy[2 * g], my = xy[2 * g + 1];
        const S a = con[3 * g], b = con[3 * g + 1], c = con[3 * g + 2], o = op[g];
        const S sigma_max = skip(o);
        const Rect r = pixel_rect<S>(mx, my, ext[2 * g], ext[2 * g + 1], ox, oy, tw, th);
        const int64_t n = r.x1 - r.x0 + 1;
        for (int64_t ly = r.y0; ly <= r.y1; ++ly) {
          const S dy = my - (S)(oy + ly + 0.5);
          row_sigma<S>(mx, dy, a, b, c, px_ + r.x0, n, sig_, vis_);
          for (int64_t t = 0; t < n; ++t) {
            const int64_t p = ly * tw + r.x0 + t;
            if (done_[p]) continue;
            const S sigma = sig_[t];
            if (sigma < S(0) || sigma > sigma_max) continue;
            const S alpha = std::min((S)kMaxAlpha, o * vis_[t]);
            if (alpha < (S)kAlphaThreshold) continue;
            const S next_T = T_[p] * (S(1) - alpha);
            if (next_T <= (S)kTransmittanceEps) {
              done_[p] = 1;
              ++n_done;
              continue;
            }
            const S w = alpha * T_[p];
            for (int64_t k = 0; k < D; ++k) acc_[p * D + k] += w * col[g * D + k];
            T_[p] = next_T;
            last_[p] = i + 1;
          }
        }
      }
      for (int64_t ly = 0; ly < th; ++ly)
        for (int64_t lx = 0; lx < tw; ++lx) {
          const int64_t p = ly * tw + lx, q = (oy + ly) * width + ox + lx;
          oT[q] = T[p];
          ol[q] = last[p];
          for (int64_t k = 0; k < D; ++k) oc[q * D + k] = acc[p * D + k];
        }
    }
  });
}

template <typename S>
void backward_impl(const S* xy, const S* con, const S* col, const S* op, const S* ext, const int64_t* offs,
                   const int64_t* ids, const int64_t* order, int64_t n_order, int64_t D, int64_t width,
                   int64_t height, int64_t tile_size, int64_t n_threads, const S* Tf, const int64_t* ll, const S* vc,
                   const S* va, const uint32_t* reach, S* out, int64_t cull) {
  S (*const skip)(S) = cull ? skip_above<S> : no_skip<S>;
#ifdef RD_AVX2
  if constexpr (std::is_same_v<S, float>) {
    if (rd_avx2::covers(D, tile_size))
      return rd_avx2::backward<Rect>(xy, con, col, op, ext, offs, ids, order, n_order, D, width, height, tile_size,
                                     n_threads, Tf, ll, vc, va, reach, out, pixel_rect<float>, skip);
  }
#endif
  const int64_t K = 8 + D;  // per intersection: 2 xy + 3 conic + D colour + 1 opacity + 2 |xy|
  const int64_t tiles_x = (width + tile_size - 1) / tile_size;
  run_tiles(n_order, n_threads, [&](int64_t j) {
    thread_local std::vector<S> T, Tfin, buf, gc, ga, loc, px, sig, vis;
    thread_local std::vector<int64_t> last;
    loc.resize(K);
    {
      const int64_t tile = order[j];
      const int64_t ox = (tile % tiles_x) * tile_size, oy = (tile / tiles_x) * tile_size;
      const int64_t tw = std::min(tile_size, width - ox), th = std::min(tile_size, height - oy);
      const int64_t npix = tw * th;
      T.resize(npix);
      Tfin.resize(npix);
      last.resize(npix);
      ga.resize(npix);
      gc.resize(npix * D);
      buf.assign(npix * D, S(0));
      px.resize(tw + kLanes);  // row_sigma may read and write up to kLanes - 1 past a row's end
      sig.resize(tw + kLanes);
      vis.resize(tw + kLanes);
      for (int64_t lx = 0; lx < tw + kLanes; ++lx) px[lx] = (S)(ox + lx + 0.5);
      S *const T_ = T.data(), *const Tfin_ = Tfin.data(), *const buf_ = buf.data(), *const gc_ = gc.data();
      S *const ga_ = ga.data(), *const loc_ = loc.data(), *const px_ = px.data(), *const sig_ = sig.data();
      S* const vis_ = vis.data();
      int64_t* const last_ = last.data();
      int64_t max_last = offs[tile];
      for (int64_t ly = 0; ly < th; ++ly)
        for (int64_t lx = 0; lx < tw; ++lx) {
          const int64_t p = ly * tw + lx, q = (oy + ly) * width + ox + lx;
          T[p] = Tfin[p] = Tf[q];
          last[p] = ll[q];
          max_last = std::max(max_last, last[p]);
          ga[p] = va[q];
          for (int64_t k = 0; k < D; ++k) gc[p * D + k] = vc[q * D + k];
        }
      for (int64_t i = max_last - 1; i >= offs[tile]; --i) {
        const int64_t g = ids[i];
        const S mx = xy[2 * g], my = xy[2 * g + 1];
        const S a = con[3 * g], b = con[3 * g + 1], c = con[3 * g + 2], o = op[g];
        const S* cg = col + g * D;
        const S sigma_max = skip(o);
        const Rect r = pixel_rect<S>(mx, my, ext[2 * g], ext[2 * g + 1], ox, oy, tw, th);
        const int64_t n = r.x1 - r.x0 + 1;
        std::fill(loc_, loc_ + K, S(0));
        for (int64_t ly = r.y0; ly <= r.y1; ++ly) {
          const S dy = my - (S)(oy + ly + 0.5);
          row_sigma<S>(mx, dy, a, b, c, px_ + r.x0, n, sig_, vis_);
          for (int64_t t = 0; t < n; ++t) {
            const int64_t p = ly * tw + r.x0 + t;
            if (i >= last_[p]) continue;
            const S sigma = sig_[t];
            if (sigma < S(0) || sigma > sigma_max) continue;
            const S dx = mx - px_[r.x0 + t];
            const S vis_t = vis_[t];
            const S alpha = std::min((S)kMaxAlpha, o * vis_t);
            if (alpha < (S)kAlphaThreshold) continue;
            const S ra = S(1) / (S(1) - alpha);
            T_[p] *= ra;
            const S fac = alpha * T_[p];
            S v_alpha = Tfin_[p] * ra * ga_[p];
            for (int64_t k = 0; k < D; ++k) {
              loc_[5 + k] += fac * gc_[p * D + k];
              v_alpha += (cg[k] * T_[p] - buf_[p * D + k] * ra) * gc_[p * D + k];
              buf_[p * D + k] += cg[k] * fac;
            }
            if (o * vis_t <= (S)kMaxAlpha) {
              const S v_sigma = -o * vis_t * v_alpha;
              const S gx = v_sigma * (a * dx + b * dy), gy = v_sigma * (b * dx + c * dy);
              loc_[0] += gx;
              loc_[1] += gy;
              loc_[2] += S(0.5) * v_sigma * dx * dx;
              loc_[3] += v_sigma * dx * dy;
              loc_[4] += S(0.5) * v_sigma * dy * dy;
              loc_[5 + D] += vis_t * v_alpha;
              loc_[6 + D] += std::abs(gx);
              loc_[7 + D] += std::abs(gy);
            }
          }
        }
        std::copy(loc_, loc_ + K, out + i * K);
      }
    }
  });
}

}  // namespace

#define RD_EXPORT(S, SUFFIX)                                                                                      \
  extern "C" void rd_composite_forward_##SUFFIX(                                                                \
      const S* xy, const S* con, const S* col, const S* op, const S* ext, const int64_t* offs, const int64_t* ids, \
      const int64_t* order, int64_t n_order, int64_t D, int64_t width, int64_t height, int64_t tile_size,        \
      int64_t n_threads, S* out_colors, S* out_T, int64_t* last_ids, uint32_t* reach, int64_t cull) {           \
    forward_impl<S>(xy, con, col, op, ext, offs, ids, order, n_order, D, width, height, tile_size, n_threads,   \
                    out_colors, out_T, last_ids, reach, cull);                                                  \
  }                                                                                                             \
  extern "C" void rd_composite_backward_##SUFFIX(                                                               \
      const S* xy, const S* con, const S* col, const S* op, const S* ext, const int64_t* offs, const int64_t* ids, \
      const int64_t* order, int64_t n_order, int64_t D, int64_t width, int64_t height, int64_t tile_size,        \
      int64_t n_threads, const S* T_final, const int64_t* last_ids, const S* v_colors, const S* v_alphas,        \
      const uint32_t* reach, S* v_isect, int64_t cull) {                                                        \
    backward_impl<S>(xy, con, col, op, ext, offs, ids, order, n_order, D, width, height, tile_size, n_threads,  \
                     T_final, last_ids, v_colors, v_alphas, reach, v_isect, cull);                              \
  }

RD_EXPORT(float, f32)
RD_EXPORT(double, f64)
