// What the kernels share: a fixed pool of worker threads over a shared counter (jobs are independent and each
// writes its own outputs, so results never depend on which thread ran what).
#pragma once
#include <algorithm>
#include <atomic>
#include <cstdint>
#include <thread>
#include <vector>

namespace rd {

template <typename F>
void parallel_for(int64_t n_jobs, int64_t n_threads, F&& body) {
  std::atomic<int64_t> next(0);
  auto worker = [&]() {
    for (int64_t j = next++; j < n_jobs; j = next++) body(j);
  };
  n_threads = std::max<int64_t>(1, std::min(n_threads, n_jobs));
  std::vector<std::thread> pool;
  for (int64_t t = 1; t < n_threads; ++t) pool.emplace_back(worker);
  worker();
  for (auto& th : pool) th.join();
}

// Jobs of `chunk` consecutive items each: [begin, end) ranges for the body.
template <typename F>
void parallel_chunks(int64_t n, int64_t chunk, int64_t n_threads, F&& body) {
  const int64_t n_jobs = (n + chunk - 1) / chunk;
  parallel_for(n_jobs, n_jobs > 1 ? n_threads : 1, [&](int64_t j) { body(j * chunk, std::min(n, (j + 1) * chunk)); });
}

}  // namespace rd
