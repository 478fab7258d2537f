//! Where the latest anchor readings say the user is: a coarse grid over the floor holding the
//! decayed sum of their log-likelihoods. Lost-track recovery draws its fresh particles from it
//! (a sensor-based proposal, as in Mixture MCL: Thrun, Fox, Burgard & Dellaert, Artif. Intell.
//! 2001) rather than from the whole floor, where almost all of them would be wasted.
//!
//! The grid is only read when recovery draws from it, which a filter on track never does; so the
//! readings are kept and weighed over the cells then, not as they come (on a large floor the
//! cells outnumber the particles).

use crate::known::KnownReading;
use crate::rng::Stream;
use coloc_types::P2;
use rand::Rng;
use std::collections::VecDeque;

/// The grid never has more cells than this (coarser cells on a larger floor).
const MAX_CELLS: usize = 4096;
/// Nor cells finer than this.
const MIN_CELL_M: f64 = 1.0;
/// Readings older than about this no longer say where the user is: a walker has moved some 6 m,
/// the width of one reading's likelihood ring.
const MEMORY_S: f64 = 5.0;
/// Readings this much older than the newest are dropped unweighed: their share of the sum,
/// e^(−140 / 5) < 10⁻¹², is below the rounding of the cells' sums.
const HORIZON_NS: u64 = 140_000_000_000;

#[derive(Debug, Clone)]
pub(crate) struct EvidenceGrid {
    origin_m: P2,
    cell_m: f64,
    nx: usize,
    /// The decayed sum of the weighed readings' log-likelihoods, as of `last_ns`.
    ln: Vec<f64>,
    /// Each cell's centre, and the latest reading's log-likelihood there.
    centres_m: Vec<P2>,
    reading: Vec<f64>,
    readings: usize,
    last_ns: Option<u64>,
    /// The readings not yet weighed into `ln`, oldest first.
    pending: VecDeque<(u64, KnownReading)>,
}

impl EvidenceGrid {
    pub(crate) fn new(bounds_m: [f64; 4]) -> Self {
        let (w, h) = (
            (bounds_m[2] - bounds_m[0]).max(0.0),
            (bounds_m[3] - bounds_m[1]).max(0.0),
        );
        let cell_m = (w * h / MAX_CELLS as f64).sqrt().max(MIN_CELL_M);
        let nx = ((w / cell_m).ceil() as usize).max(1);
        let ny = ((h / cell_m).ceil() as usize).max(1);
        let mut grid = EvidenceGrid {
            origin_m: [bounds_m[0], bounds_m[1]],
            cell_m,
            nx,
            ln: vec![0.0; nx * ny],
            centres_m: Vec::new(),
            reading: vec![0.0; nx * ny],
            readings: 0,
            last_ns: None,
            pending: VecDeque::new(),
        };
        grid.centres_m = (0..nx * ny).map(|cell| grid.centre_m(cell)).collect();
        grid
    }

    fn centre_m(&self, cell: usize) -> P2 {
        let (ix, iy) = (cell % self.nx, cell / self.nx);
        [
            self.origin_m[0] + (ix as f64 + 0.5) * self.cell_m,
            self.origin_m[1] + (iy as f64 + 0.5) * self.cell_m,
        ]
    }

    /// Adds a reading taken at `stamp_ns`, to be weighed when the grid is next drawn from.
    pub(crate) fn add(&mut self, reading: KnownReading, stamp_ns: u64) {
        self.readings += 1;
        self.pending.push_back((stamp_ns, reading));
        let cutoff = stamp_ns.saturating_sub(HORIZON_NS);
        if self.last_ns.is_some_and(|t| t < cutoff) {
            self.ln.fill(0.0);
            self.last_ns = None;
        }
        while self.pending.front().is_some_and(|(t, _)| *t < cutoff) {
            self.pending.pop_front();
        }
    }

    /// Weighs the pending readings into `ln`, in order, each after fading what came before.
    fn catch_up(&mut self) {
        for (stamp_ns, reading) in self.pending.drain(..) {
            let keep = self
                .last_ns
                .map_or(1.0, |t| (-(stamp_ns.saturating_sub(t) as f64 * 1e-9) / MEMORY_S).exp());
            self.last_ns = Some(stamp_ns);
            reading.ln_each(&self.centres_m, &mut self.reading);
            for (cell, l) in self.ln.iter_mut().zip(&self.reading) {
                *cell = keep * *cell + if l.is_finite() { *l } else { -1e3 };
            }
        }
    }

    /// `n` positions drawn in proportion to the evidence (uniform within a cell); none before the
    /// first reading.
    pub(crate) fn draw(&mut self, n: usize, rng: &mut Stream) -> Vec<P2> {
        if self.readings == 0 {
            return Vec::new();
        }
        self.catch_up();
        let top = self.ln.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let mut cumulative = Vec::with_capacity(self.ln.len());
        let mut total = 0.0;
        for l in &self.ln {
            total += (l - top).exp();
            cumulative.push(total);
        }
        (0..n)
            .map(|_| {
                let u = rng.random::<f64>() * total;
                let cell = cumulative.partition_point(|&c| c < u).min(self.ln.len() - 1);
                let c = self.centre_m(cell);
                [
                    c[0] + (rng.random::<f64>() - 0.5) * self.cell_m,
                    c[1] + (rng.random::<f64>() - 0.5) * self.cell_m,
                ]
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::stream;

    #[test]
    fn draws_land_where_the_readings_point_and_old_readings_fade() {
        let mut g = EvidenceGrid::new([0.0, 0.0, 40.0, 20.0]);
        let mut rng = stream(1, "test", 0);
        assert!(g.draw(10, &mut rng).is_empty(), "nothing to go by yet");
        let near_a = KnownReading::Fn(|p| -((p[0] - 30.0).powi(2) + (p[1] - 5.0).powi(2)) / 8.0);
        let near_b = KnownReading::Fn(|p| -((p[0] - 5.0).powi(2) + (p[1] - 15.0).powi(2)) / 8.0);
        g.add(near_a, 0);
        let drawn = g.draw(500, &mut rng);
        let close = drawn.iter().filter(|p| (p[0] - 30.0).hypot(p[1] - 5.0) < 6.0).count();
        assert!(close > 450, "{close} of 500 within 6 m");
        // A minute later the old reading has faded: the new one decides.
        g.add(near_b, 60_000_000_000);
        let drawn = g.draw(500, &mut rng);
        let close = drawn.iter().filter(|p| (p[0] - 5.0).hypot(p[1] - 15.0) < 6.0).count();
        assert!(close > 450, "{close} of 500 within 6 m of the new reading");
        assert!(
            drawn
                .iter()
                .all(|p| (0.0..=40.0).contains(&p[0]) && (0.0..=20.0).contains(&p[1]))
        );
    }

    /// Weighing the readings only when drawing gives the grid that weighing each as it comes
    /// gives: the same bits within the horizon, and within rounding once old readings are dropped.
    #[test]
    fn weighing_late_is_weighing_as_they_come() {
        let bounds = [0.0, 0.0, 40.0, 20.0];
        let reading = |k: u64| {
            let fs: [fn(P2) -> f64; 3] = [
                |p| -p[0] / 3.0,
                |p| -(p[1] - 10.0).abs(),
                |p| f64::from(p[0] > p[1]) - 0.5,
            ];
            KnownReading::Fn(fs[(k % 3) as usize])
        };
        let s = 1_000_000_000;
        let (mut late, mut each) = (EvidenceGrid::new(bounds), EvidenceGrid::new(bounds));
        let mut rng = stream(1, "test", 0);
        for k in 0..800 {
            late.add(reading(k), k * s / 2);
            each.add(reading(k), k * s / 2);
            each.draw(1, &mut rng);
            if k == 200 {
                late.catch_up();
                assert_eq!(late.ln, each.ln, "100 s: nothing dropped yet");
            }
        }
        assert!(late.pending.len() < 300, "{} kept", late.pending.len());
        late.catch_up();
        let worst = late
            .ln
            .iter()
            .zip(&each.ln)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-9, "{worst}");
    }
}
