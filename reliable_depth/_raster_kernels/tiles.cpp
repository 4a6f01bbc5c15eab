// Gaussian-tile intersections of one camera, sorted by tile then depth: gsplat 1.4.0's isect_tiles order
// (cuda/_torch_impl.py `_isect_tiles`, Apache-2.0), as the rasterizer's torch `intersect_tiles` computes it.
//
// Each Gaussian covers the tiles [floor((m - h) / ts), ceil((m + h) / ts)) per axis, clamped to the grid (h: its
// half extent, none when either is 0). A counting sort replaces the sort by (tile, depth rank): the first call counts
// each tile's Gaussians, the second places the Gaussians tile by tile in their stable depth order, which is the
// same order without comparing M keys. Both are sequential: their cost is a few memory passes over M ids.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <numeric>
#include <vector>

namespace {

template <typename S>
inline bool tile_rect(const S* xy, const S* half, int64_t g, int64_t ts, int64_t tw, int64_t th, int64_t r[4]) {
  const S hx = half[2 * g], hy = half[2 * g + 1];
  if (!(hx > 0 && hy > 0)) return false;
  r[0] = std::min(std::max((int64_t)std::floor((xy[2 * g] - hx) / (S)ts), (int64_t)0), tw);
  r[1] = std::min(std::max((int64_t)std::ceil((xy[2 * g] + hx) / (S)ts), (int64_t)0), tw);
  r[2] = std::min(std::max((int64_t)std::floor((xy[2 * g + 1] - hy) / (S)ts), (int64_t)0), th);
  r[3] = std::min(std::max((int64_t)std::ceil((xy[2 * g + 1] + hy) / (S)ts), (int64_t)0), th);
  return r[1] > r[0] && r[3] > r[2];
}

template <typename S>
void count_tiles(const S* xy, const S* half, int64_t N, int64_t ts, int64_t tw, int64_t th, int64_t* counts) {
  std::fill(counts, counts + tw * th, 0);
  int64_t r[4];
  for (int64_t g = 0; g < N; ++g) {
    if (!tile_rect(xy, half, g, ts, tw, th, r)) continue;
    for (int64_t y = r[2]; y < r[3]; ++y)
      for (int64_t x = r[0]; x < r[1]; ++x) ++counts[y * tw + x];
  }
}

template <typename S>
void fill_tiles(const S* xy, const S* half, const S* depths, int64_t N, int64_t ts, int64_t tw, int64_t th,
                const int64_t* offsets, int64_t* ids) {
  std::vector<int64_t> order(N), next(offsets, offsets + tw * th);
  std::iota(order.begin(), order.end(), 0);
  // NaN depths last, as torch.argsort puts them (and a strict weak order for the sort).
  std::stable_sort(order.begin(), order.end(), [&](int64_t a, int64_t b) {
    return !std::isnan(depths[a]) && (std::isnan(depths[b]) || depths[a] < depths[b]);
  });
  int64_t r[4];
  for (int64_t g : order) {
    if (!tile_rect(xy, half, g, ts, tw, th, r)) continue;
    for (int64_t y = r[2]; y < r[3]; ++y)
      for (int64_t x = r[0]; x < r[1]; ++x) ids[next[y * tw + x]++] = g;
  }
}

}  // namespace

#define RD_TILES_EXPORT(S, SUFFIX)                                                                               \
  extern "C" void rd_count_tiles_##SUFFIX(const S* xy, const S* half, int64_t N, int64_t ts, int64_t tw,          \
                                          int64_t th, int64_t* counts) {                                        \
    count_tiles<S>(xy, half, N, ts, tw, th, counts);                                                             \
  }                                                                                                              \
  extern "C" void rd_fill_tiles_##SUFFIX(const S* xy, const S* half, const S* depths, int64_t N, int64_t ts,      \
                                         int64_t tw, int64_t th, const int64_t* offsets, int64_t* ids) {         \
    fill_tiles<S>(xy, half, depths, N, ts, tw, th, offsets, ids);                                                \
  }

RD_TILES_EXPORT(float, f32)
RD_TILES_EXPORT(double, f64)
