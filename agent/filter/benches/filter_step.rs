//! One filter tick of the agent: PDR prediction by one step, the RSS updates of all 7 anchors, map
//! matching and the clustered estimate, at 1 000 and 10 000 particles, with the default lost-track
//! detection and without it.
//!
//! The inputs are synthetic and built here (no simulator): a 50 m × 30 m floor with a corridor and
//! ten rooms, 7 anchors, and a user walking back and forth along the corridor at 1.2 m/s with the
//! phone held flat. A tick is 0.5 s: 25 accelerometer and 25 magnetometer samples at 50 Hz (one
//! vertical bounce, i.e. one step) and one RFID reading per anchor.
//!
//! Run with `cargo bench -p coloc-filter --bench filter_step`; criterion's `thrpt` is particle·reading
//! evaluations per second (particles × 7 readings per tick), on one core. `benches/compare.sh
//! OLD_REV` runs it beside an older revision's and beside the plain numpy filter of
//! `benches/numpy_filter.py`, alternated, on a machine whose speed drifts.

#![allow(clippy::disallowed_methods, reason = "a benchmark measures wall time")]

use coloc_filter::{
    Agent, AgentConfig, FilterConfig, FloorMap, GRAVITY_MPS2, PathLossModel, StepDetectorConfig, Variant, dist_m,
};
use coloc_types::{AccelSample, MagSample, P2, RfidReading, SensorBatch, TagId, UserId};
use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use std::f64::consts::{PI, TAU};
use std::hint::black_box;
use std::sync::Arc;
use std::time::{Duration, Instant};

const TICK_NS: u64 = 500_000_000;
const SAMPLE_NS: u64 = 20_000_000;
const SAMPLES_PER_TICK: u64 = TICK_NS / SAMPLE_NS;
const TICKS: usize = 400;
const WARM_TICKS: usize = 20;
const SPEED_MPS: f64 = 1.2;
/// One bounce per tick: the step length is the distance walked in one tick.
const STEP_LENGTH_M: f64 = SPEED_MPS * TICK_NS as f64 * 1e-9;
const BOUNCE_MPS2: f64 = 3.0;
/// The step detector's moving average (5 samples of a 25-sample period) shrinks the bounce.
const SMOOTHING_SAMPLES: usize = 5;
const BH_UT: f64 = 22.0;
const BV_UT: f64 = -40.0;
const NORTH_MAP_RAD: f64 = 1.1;
const CORRIDOR_Y_M: f64 = 15.0;
const WALK_X_M: [f64; 2] = [3.0, 47.0];
const TRUE_MODEL: PathLossModel = PathLossModel {
    p0_dbm: -45.0,
    exponent: 2.2,
    sigma_db: 4.0,
};
const ANCHORS_M: [P2; 7] = [
    [5.0, 15.0],
    [25.0, 15.0],
    [45.0, 15.0],
    [15.0, 5.0],
    [35.0, 5.0],
    [15.0, 25.0],
    [35.0, 25.0],
];

/// A 50 m × 30 m floor: the outline, a corridor between y = 13 and y = 17 with a 1 m door into each
/// of the five rooms on either side, and the walls between the rooms. 24 segments.
fn floor() -> FloorMap {
    let mut walls: Vec<[P2; 2]> = vec![
        [[0.0, 0.0], [50.0, 0.0]],
        [[50.0, 0.0], [50.0, 30.0]],
        [[50.0, 30.0], [0.0, 30.0]],
        [[0.0, 30.0], [0.0, 0.0]],
    ];
    for y in [13.0, 17.0] {
        // Doors at x ∈ [4, 5] + 10 k.
        let mut x = 0.0;
        for k in 0..5 {
            let door = 4.0 + 10.0 * k as f64;
            walls.push([[x, y], [door, y]]);
            x = door + 1.0;
        }
        walls.push([[x, y], [50.0, y]]);
    }
    for k in 1..5 {
        let x = 10.0 * k as f64;
        walls.push([[x, 0.0], [x, 13.0]]);
        walls.push([[x, 17.0], [x, 30.0]]);
    }
    FloorMap::new(walls, [0.0, 0.0, 50.0, 30.0], 2.0).expect("valid floor map")
}

/// The walker at time `t_s`: position and walking direction (map frame), back and forth along the
/// corridor.
fn walker(t_s: f64) -> (P2, f64) {
    let len = WALK_X_M[1] - WALK_X_M[0];
    let s = (SPEED_MPS * t_s).rem_euclid(2.0 * len);
    if s < len {
        ([WALK_X_M[0] + s, CORRIDOR_Y_M], 0.0)
    } else {
        ([WALK_X_M[1] - (s - len), CORRIDOR_Y_M], PI)
    }
}

/// Deterministic pseudo-noise: SplitMix64 of `key`, mapped to an approximately standard normal
/// value (sum of four uniforms, rescaled to unit variance).
fn noise(key: u64) -> f64 {
    let mut x = key;
    let mut sum = 0.0;
    for _ in 0..4 {
        x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = x;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        sum += (z >> 11) as f64 / (1u64 << 53) as f64;
    }
    (sum - 2.0) * 3f64.sqrt()
}

/// Tick `k` covers `(k·0.5 s, (k+1)·0.5 s]`; the first tick starts at 1 s.
fn tick(k: u64) -> SensorBatch {
    let start_ns = TICK_NS * (k + 2);
    let mut input = SensorBatch {
        stamp_ns: start_ns + TICK_NS,
        ..SensorBatch::default()
    };
    for i in 1..=SAMPLES_PER_TICK {
        let stamp_ns = start_ns + i * SAMPLE_NS;
        let phase = TAU * (i as f64) / SAMPLES_PER_TICK as f64;
        let bounce = BOUNCE_MPS2 * phase.sin();
        input.accel.push(AccelSample {
            stamp_ns,
            accel_mps2: [0.0, 0.0, GRAVITY_MPS2 + bounce],
        });
        let (_, psi) = walker(stamp_ns as f64 * 1e-9);
        let a = NORTH_MAP_RAD - psi;
        input.mag.push(MagSample {
            stamp_ns,
            mag_ut: [-BH_UT * a.sin(), BH_UT * a.cos(), BV_UT],
        });
    }
    for (j, anchor) in ANCHORS_M.iter().enumerate() {
        // Staggered over the tick, as beacons arrive.
        let stamp_ns = start_ns + (j as u64 + 1) * TICK_NS / (ANCHORS_M.len() as u64 + 1);
        let (p, _) = walker(stamp_ns as f64 * 1e-9);
        let rss = TRUE_MODEL.expected_rss_dbm(dist_m(p, *anchor));
        let key = (k << 8 | j as u64) << 1;
        let shadow = TRUE_MODEL.sigma_db * 0.8 * noise(key);
        input.rfid.push(RfidReading {
            stamp_ns,
            tag: TagId(100 + j as u32),
            rss_dbm: [
                Some(rss + shadow + 1.0 * noise(key | 1)),
                Some(rss + shadow - 1.0 * noise(key | 1)),
            ],
        });
    }
    input
}

fn config(variant: Variant, particles: usize, map: &Arc<FloorMap>) -> AgentConfig {
    let defaults = FilterConfig::default();
    // Weinberg's K calibrated to the walker: the detector sees the smoothed swing.
    let smoothing = (PI * SMOOTHING_SAMPLES as f64 / SAMPLES_PER_TICK as f64).sin()
        / (SMOOTHING_SAMPLES as f64 * (PI / SAMPLES_PER_TICK as f64).sin());
    let swing = 2.0 * BOUNCE_MPS2 * smoothing;
    let filter = FilterConfig {
        particles,
        weinberg_k: STEP_LENGTH_M / swing.powf(0.25),
        step_detector: StepDetectorConfig {
            smoothing_samples: SMOOTHING_SAMPLES,
            ..defaults.step_detector
        },
        ..defaults
    };
    AgentConfig {
        user: UserId(1),
        variant,
        filter,
        path_loss: TRUE_MODEL,
        anchors: ANCHORS_M
            .iter()
            .enumerate()
            .map(|(j, p)| (TagId(100 + j as u32), *p))
            .collect(),
        map: Arc::clone(map),
        magnetic_north_map_rad: NORTH_MAP_RAD,
        seed: 42,
        cooperation: None,
        ranging: None,
        rss_floor_dbm: None,
    }
}

#[derive(Debug, Default)]
struct WarmStats {
    steps: u32,
    rss_updates: u32,
    recoveries: usize,
    last_error_m: f64,
}

/// A fresh agent stepped through the first `WARM_TICKS` ticks.
fn warm_agent(cfg: &AgentConfig, ticks: &[SensorBatch]) -> (Agent, WarmStats) {
    let mut agent = Agent::new(cfg.clone()).expect("valid agent config");
    let mut stats = WarmStats::default();
    for input in &ticks[..WARM_TICKS] {
        let out = agent.step(input, &[]);
        stats.steps += out.steps;
        stats.rss_updates += out.rss_updates;
        stats.recoveries += out.recoveries.len();
        let (truth, _) = walker(input.stamp_ns as f64 * 1e-9);
        stats.last_error_m = dist_m(out.estimate_m, truth);
    }
    (agent, stats)
}

fn filter_step(c: &mut Criterion) {
    let map = Arc::new(floor());
    let ticks: Vec<SensorBatch> = (0..TICKS as u64).map(tick).collect();
    for variant in [Variant::PdrMap, Variant::Rss] {
        let mut group = c.benchmark_group(format!("filter_step/{}", variant.name()));
        group.sample_size(20);
        group.warm_up_time(Duration::from_secs(2));
        group.measurement_time(Duration::from_secs(5));
        // `tick`: the defaults; `tick-no-lost-track`: lost-track detection and its evidence-grid
        // proposal off, to see what they cost.
        for (particles, label, lost_track) in [
            (1_000usize, "tick", true),
            (1_000, "tick-no-lost-track", false),
            (10_000, "tick", true),
            (10_000, "tick-no-lost-track", false),
        ] {
            let mut cfg = config(variant, particles, &map);
            if !lost_track {
                cfg.filter.lost_track_slow_rate = 0.0;
                cfg.filter.lost_track_fast_rate = 0.0;
            }
            let (agent, stats) = warm_agent(&cfg, &ticks);
            eprintln!(
                "{} {label} / {particles} particles, warm-up of {WARM_TICKS} ticks: {} steps, {} RSS updates, \
                 {} recoveries, error at the end {:.2} m",
                variant.name(),
                stats.steps,
                stats.rss_updates,
                stats.recoveries,
                stats.last_error_m
            );
            assert!(stats.steps > 0, "the warm-up detected no steps: {stats:?}");
            assert!(stats.rss_updates > 0, "the warm-up did no RSS update: {stats:?}");
            assert_eq!(
                stats.rss_updates as usize,
                WARM_TICKS * ANCHORS_M.len(),
                "every reading is an update"
            );
            let mut agent = agent;
            let mut next = WARM_TICKS;
            // Throughput in particle·reading evaluations (issue 17's unit): each tick weighs every
            // particle by each anchor's reading.
            group.throughput(Throughput::Elements((particles * ANCHORS_M.len()) as u64));
            group.bench_function(BenchmarkId::new(label, particles), |b| {
                b.iter_custom(|iters| {
                    let mut total = Duration::ZERO;
                    for _ in 0..iters {
                        if next == ticks.len() {
                            // Out of ticks: start over with a fresh agent so time only moves forward.
                            agent = warm_agent(&cfg, &ticks).0;
                            next = WARM_TICKS;
                        }
                        let input = &ticks[next];
                        let t0 = Instant::now();
                        let out = agent.step(black_box(input), black_box(&[]));
                        total += t0.elapsed();
                        black_box(out);
                        next += 1;
                    }
                    total
                });
            });
        }
        group.finish();
    }
}

criterion_group!(benches, filter_step);
criterion_main!(benches);
