// What the kernels share: jobs handed to threads one at a time (jobs are independent and each writes its own
// outputs, so results never depend on which thread ran what). Built with OpenMP, the threads are torch's own
// (its libgomp, already loaded, serves this library too): a second pool would compete with torch's threads, which
// spin for a while after each of torch's parallel ops, for the same cores. Without OpenMP, std::threads.
#pragma once
#include <algorithm>
#include <atomic>
#include <cstdint>
#include <thread>
#include <vector>

namespace rd {

template <typename F>
void parallel_for(int64_t n_jobs, int64_t n_threads, F&& body) {
#ifdef _OPENMP
  const int threads = (int)std::max<int64_t>(1, std::min(n_threads, n_jobs));
#pragma omp parallel for schedule(dynamic, 1) num_threads(threads)
  for (int64_t j = 0; j < n_jobs; ++j) body(j);
  return;
#endif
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
