"""The plain numpy particle filter issue 17 compares the Rust filter step with.

The `rss` tick of `filter_step.rs` without what numpy would not do: a random walk of the
particles (1.5 m/sqrt(s) over 0.5 s, clamped to the floor), 7 anchor readings weighed by the
log-normal path-loss model with a 5 % uniform outlier floor, systematic resampling when the
effective sample size falls below half, and the weighted mean as the estimate (no clusters, no
credible radius, no lost-track detection). The same floor, anchors, walker and readings as the
Rust bench.

    python3 agent/filter/benches/numpy_filter.py [PARTICLES] [TICKS]

prints the median wall time of a tick and particle-reading evaluations per second (one core:
run it with OMP_NUM_THREADS=1 / OPENBLAS_NUM_THREADS=1; numpy's element-wise loops are
single-threaded anyway).
"""

import math
import sys
import time

import numpy as np

P0_DBM, EXPONENT, SIGMA_DB = -45.0, 2.2, 4.0
OUTLIER_PROB, OUTLIER_SPAN_DB = 0.05, 60.0
ANCHORS_M = np.array([[5, 15], [25, 15], [45, 15], [15, 5], [35, 5], [15, 25], [35, 25]], float)
BOUNDS_M = (0.0, 0.0, 50.0, 30.0)
TICK_S, SPEED_MPS, WALK_X_M, CORRIDOR_Y_M = 0.5, 1.2, (3.0, 47.0), 15.0
RANDOM_WALK_M_PER_SQRT_S = 1.5


def walker(t_s):
    length = WALK_X_M[1] - WALK_X_M[0]
    s = (SPEED_MPS * t_s) % (2 * length)
    x = WALK_X_M[0] + s if s < length else WALK_X_M[1] - (s - length)
    return np.array([x, CORRIDOR_Y_M])


def readings(rng, t_s):
    truth = walker(t_s)
    d = np.maximum(np.hypot(*(ANCHORS_M - truth).T), 0.5)
    return P0_DBM - 10 * EXPONENT * np.log10(d) + rng.normal(0, SIGMA_DB, len(d))


def tick(pos, log_w, rss, rng):
    n = len(pos)
    pos += rng.normal(0, RANDOM_WALK_M_PER_SQRT_S * math.sqrt(TICK_S), pos.shape)
    np.clip(pos[:, 0], BOUNDS_M[0], BOUNDS_M[2], out=pos[:, 0])
    np.clip(pos[:, 1], BOUNDS_M[1], BOUNDS_M[3], out=pos[:, 1])
    inlier = (1 - OUTLIER_PROB) / (SIGMA_DB * math.sqrt(2 * math.pi))
    outlier = OUTLIER_PROB / OUTLIER_SPAN_DB
    for a, r in zip(ANCHORS_M, rss):
        d2 = np.maximum((pos[:, 0] - a[0]) ** 2 + (pos[:, 1] - a[1]) ** 2, 0.25)
        mean = P0_DBM - 5 * EXPONENT / math.log(10) * np.log(d2)
        z = (r - mean) / SIGMA_DB
        log_w += np.log(inlier * np.exp(-0.5 * z * z) + outlier)
    log_w -= log_w.max()
    w = np.exp(log_w)
    w /= w.sum()
    estimate = w @ pos
    if 1.0 / (w @ w) < 0.5 * n:
        u = (rng.random() + np.arange(n)) / n
        idx = np.minimum(np.searchsorted(np.cumsum(w), u), n - 1)
        pos[:] = pos[idx]
        log_w[:] = 0.0
    return estimate


def main():
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 10_000
    ticks = int(sys.argv[2]) if len(sys.argv) > 2 else 400
    rng = np.random.default_rng(42)
    pos = np.column_stack([rng.uniform(BOUNDS_M[0], BOUNDS_M[2], n), rng.uniform(BOUNDS_M[1], BOUNDS_M[3], n)])
    log_w = np.zeros(n)
    times, errors = [], []
    for k in range(ticks):
        t_s = 1.0 + (k + 1) * TICK_S
        rss = readings(rng, t_s)
        t0 = time.perf_counter()
        est = tick(pos, log_w, rss, rng)
        times.append(time.perf_counter() - t0)
        errors.append(float(np.hypot(*(est - walker(t_s)))))
    med = sorted(times[20:])[len(times[20:]) // 2]
    print(f"numpy filter, {n} particles x {len(ANCHORS_M)} readings: median tick {med * 1e3:.3f} ms, "
          f"{n * len(ANCHORS_M) / med / 1e6:.1f} M evaluations/s; median error {sorted(errors)[len(errors) // 2]:.2f} m")


if __name__ == "__main__":
    main()
