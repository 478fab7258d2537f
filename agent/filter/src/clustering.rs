//! The paper's estimate (§2.7): greedy clusters around the heaviest particles.
//!
//! Take the heaviest remaining particle, gather the remaining particles within the radius (and,
//! with a map, in line of sight of it), make them a cluster with their weighted mean, covariance
//! and weight sum, remove them and repeat. The estimate is the heaviest cluster's mean. Clusters
//! are a first-class output: they are the compressed belief that cooperative agents exchange.

use crate::floor_map::FloorMap;
use coloc_types::P2;
use serde::{Deserialize, Serialize};

/// One cluster of particles (§2.7).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Cluster {
    /// Sum of the members' normalized weights.
    pub weight: f64,
    /// Weighted mean, m.
    pub mean_m: P2,
    /// Weighted covariance `[[xx, xy], [xy, yy]]`, m².
    pub cov_m2: [[f64; 2]; 2],
    /// Particles in the cluster.
    pub particles: u32,
}

/// Where a cluster starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ClusterSeed {
    /// At the heaviest remaining particle (the paper's §2.7). After a resampling every weight is
    /// equal and that is simply the first particle: an arbitrary point of the belief.
    HeaviestParticle,
    /// At the densest remaining place (the most weight within the radius, on a grid of cells
    /// of the radius), moved by three mean-shift steps (the weighted mean of the remaining
    /// particles within the radius) towards the mode.
    Densest,
}

/// Clusters of `positions` with normalized `weights`, heaviest first, at most `max_clusters`,
/// each starting where `seed_at` says. Particles left outside every cluster are simply not
/// summarized (their total weight is `1 − Σ cluster.weight`).
///
/// The particles are bucketed once on a grid of cells of the radius, so that each cluster looks
/// only at the cells around it instead of rescanning every particle several times per cluster.
/// Sums run in the grid's order (cell by cell), not in particle order: the result equals the
/// plain scan's up to rounding.
#[cfg(test)]
pub(crate) fn cluster_from(
    positions: &[P2],
    weights: &[f64],
    radius_m: f64,
    max_clusters: usize,
    map: Option<&FloorMap>,
    seed_at: ClusterSeed,
) -> Vec<Cluster> {
    cluster_with(
        &mut Grid::default(),
        positions,
        weights,
        (radius_m, max_clusters),
        map,
        seed_at,
    )
}

/// [`cluster_from`] on `grid`'s buffers (a filter keeps one from tick to tick, so that clustering
/// allocates nothing once they have grown); `limits` is (radius, most clusters).
pub(crate) fn cluster_with(
    grid: &mut Grid,
    positions: &[P2],
    weights: &[f64],
    (radius_m, max_clusters): (f64, usize),
    map: Option<&FloorMap>,
    seed_at: ClusterSeed,
) -> Vec<Cluster> {
    if !grid.fill(positions, weights, radius_m) {
        return Vec::new();
    }
    let r2 = radius_m * radius_m;
    let mut clusters = Vec::new();
    while clusters.len() < max_clusters && grid.remaining > 0 {
        grid.compact();
        // The densest place, or the heaviest particle; the nearest remaining particle to that
        // place always joins (even one sitting exactly on a wall), so every pass takes one.
        let (c, anchor) = match seed_at {
            ClusterSeed::HeaviestParticle => {
                let seed = grid.heaviest();
                (grid.pos(seed), seed)
            }
            ClusterSeed::Densest => {
                let c = grid.densest_mode();
                (c, grid.nearest(c))
            }
        };
        let (mut w, mut sx, mut sy, mut sxx, mut sxy, mut syy, mut n) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0u32);
        // Every particle within the radius (and in line of sight) joins. Whether one does is
        // what a branch predictor cannot guess: a 0/1 factor instead, as adding 0 leaves the sums
        // as they were.
        let mut take = |grid: &mut Grid, j: usize, joins: bool| {
            grid.take_if(j, joins);
            let (dx, dy) = (grid.x[j] - c[0], grid.y[j] - c[1]);
            let wi = if joins { grid.w[j] } else { 0.0 };
            // Moments relative to the seed keep the covariance accurate far from the origin.
            w += wi;
            sx += wi * dx;
            sy += wi * dy;
            sxx += wi * dx * dx;
            sxy += wi * dx * dy;
            syy += wi * dy * dy;
            n += u32::from(joins);
        };
        take(grid, anchor, true);
        let mut ranges = std::mem::take(&mut grid.query);
        ranges.clear();
        ranges.extend(grid.ranges(c, radius_m));
        for range in ranges.drain(..) {
            for j in range {
                let p = grid.pos(j);
                let (dx, dy) = (p[0] - c[0], p[1] - c[1]);
                let joins = !grid.taken[j] & (dx * dx + dy * dy <= r2);
                let joins = joins && map.is_none_or(|m| m.line_of_sight(c, p));
                take(grid, j, joins);
            }
        }
        grid.query = ranges;
        let (mx, my) = (sx / w, sy / w);
        clusters.push(Cluster {
            weight: w,
            mean_m: [c[0] + mx, c[1] + my],
            cov_m2: [
                [sxx / w - mx * mx, sxy / w - mx * my],
                [sxy / w - mx * my, syy / w - my * my],
            ],
            particles: n,
        });
    }
    clusters.sort_by(|a, b| b.weight.total_cmp(&a.weight));
    clusters
}

/// The live particles bucketed on a lattice of square cells of the cluster radius (cell
/// `(⌊x / r⌋, ⌊y / r⌋)`), stored cell by cell (row-major over the particles' bounding box, in
/// particle order within a cell). Taken particles are moved out of their cell's live range
/// before each cluster, so later clusters do not wade through earlier ones.
#[derive(Debug, Clone, Default)]
pub(crate) struct Grid {
    cell_m: f64,
    ix0: i64,
    iy0: i64,
    nx: usize,
    ny: usize,
    /// The untaken members of cell `k` are `start[k]..end[k]` (after [`Grid::compact`]).
    start: Vec<usize>,
    end: Vec<usize>,
    /// The members' particle index, cell, position and weight.
    index: Vec<usize>,
    cell_of: Vec<usize>,
    x: Vec<f64>,
    y: Vec<f64>,
    w: Vec<f64>,
    taken: Vec<bool>,
    /// Per cell: the weight of its untaken members, and whether a particle was taken since.
    sum: Vec<f64>,
    dirty: Vec<bool>,
    remaining: usize,
    /// Scratch: the live particles' indices and cells while filling, a cluster's cell ranges.
    alive: Vec<usize>,
    cells: Vec<(i64, i64)>,
    query: Vec<std::ops::Range<usize>>,
}

/// Grid queries widen their box by this fraction of the cell, so that rounding at a cell's edge
/// never leaves out a particle that the exact test that follows would keep.
const QUERY_SLACK: f64 = 1e-9;

impl Grid {
    /// Buckets `positions` anew, reusing the buffers; `false` when no particle has a positive
    /// weight.
    fn fill(&mut self, positions: &[P2], weights: &[f64], cell_m: f64) -> bool {
        // Dead particles never join a cluster.
        self.alive.clear();
        self.alive
            .extend((0..positions.len()).filter(|&i| weights[i] > 0.0 && positions[i].iter().all(|v| v.is_finite())));
        let cell = |v: f64| (v / cell_m).floor() as i64;
        self.cells.clear();
        self.cells.extend(
            self.alive
                .iter()
                .map(|&i| (cell(positions[i][0]), cell(positions[i][1]))),
        );
        let cells = &self.cells;
        let (Some(ix0), Some(ix1)) = (cells.iter().map(|c| c.0).min(), cells.iter().map(|c| c.0).max()) else {
            return false;
        };
        let (Some(iy0), Some(iy1)) = (cells.iter().map(|c| c.1).min(), cells.iter().map(|c| c.1).max()) else {
            return false;
        };
        let (nx, ny) = ((ix1 - ix0 + 1) as usize, (iy1 - iy0 + 1) as usize);
        let id = |&(x, y): &(i64, i64)| (y - iy0) as usize * nx + (x - ix0) as usize;
        // A counting sort by cell keeps particle order within each cell.
        self.start.clear();
        self.start.resize(nx * ny + 1, 0);
        for c in cells {
            self.start[id(c) + 1] += 1;
        }
        for k in 0..nx * ny {
            self.start[k + 1] += self.start[k];
        }
        self.end.clear();
        self.end.extend_from_slice(&self.start[..nx * ny]);
        let n = self.alive.len();
        self.index.clear();
        self.index.resize(n, 0);
        self.cell_of.clear();
        self.cell_of.resize(n, 0);
        for (&i, c) in self.alive.iter().zip(cells) {
            let k = id(c);
            self.index[self.end[k]] = i;
            self.cell_of[self.end[k]] = k;
            self.end[k] += 1;
        }
        self.x.clear();
        self.x.extend(self.index.iter().map(|&i| positions[i][0]));
        self.y.clear();
        self.y.extend(self.index.iter().map(|&i| positions[i][1]));
        self.w.clear();
        self.w.extend(self.index.iter().map(|&i| weights[i]));
        self.taken.clear();
        self.taken.resize(n, false);
        self.sum.clear();
        self.sum.resize(nx * ny, 0.0);
        self.dirty.clear();
        self.dirty.resize(nx * ny, true);
        (self.cell_m, self.ix0, self.iy0, self.nx, self.ny, self.remaining) = (cell_m, ix0, iy0, nx, ny, n);
        true
    }

    fn pos(&self, j: usize) -> P2 {
        [self.x[j], self.y[j]]
    }

    /// Takes particle `j` if `joins`.
    fn take_if(&mut self, j: usize, joins: bool) {
        debug_assert!(!(joins && self.taken[j]));
        self.taken[j] |= joins;
        self.remaining -= usize::from(joins);
        self.dirty[self.cell_of[j]] |= joins;
    }

    /// Moves the taken members out of the live range of every cell that lost one (keeping the
    /// others in particle order) and sums what is left of its weight.
    fn compact(&mut self) {
        for k in 0..self.sum.len() {
            if !self.dirty[k] {
                continue;
            }
            let mut keep = self.start[k];
            let mut sum = 0.0;
            for j in self.start[k]..self.end[k] {
                if self.taken[j] {
                    continue;
                }
                (self.index[keep], self.x[keep], self.y[keep], self.w[keep]) =
                    (self.index[j], self.x[j], self.y[j], self.w[j]);
                self.taken[keep] = false;
                sum += self.w[j];
                keep += 1;
            }
            self.end[k] = keep;
            self.sum[k] = sum;
            self.dirty[k] = false;
        }
    }

    /// The live member ranges of the cells that overlap the square `c ± half_m`.
    fn ranges(&self, c: P2, half_m: f64) -> impl Iterator<Item = std::ops::Range<usize>> + use<'_> {
        let half = half_m + QUERY_SLACK * self.cell_m;
        let span = |v: f64, lo: i64, n: usize| {
            let a = ((v - half) / self.cell_m).floor() as i64 - lo;
            let b = ((v + half) / self.cell_m).floor() as i64 - lo;
            a.max(0)..(b + 1).min(n as i64)
        };
        let (xs, ys) = (span(c[0], self.ix0, self.nx), span(c[1], self.iy0, self.ny));
        ys.flat_map(move |iy| xs.clone().map(move |ix| iy as usize * self.nx + ix as usize))
            .map(|k| self.start[k]..self.end[k])
    }

    /// Every cell's live member range.
    fn all(&self) -> impl Iterator<Item = usize> + use<'_> {
        (0..self.end.len()).flat_map(|k| self.start[k]..self.end[k])
    }

    /// The heaviest untaken particle (the lowest particle index among equals); call
    /// [`Grid::compact`] first.
    fn heaviest(&self) -> usize {
        self.all()
            .max_by(|&a, &b| self.w[a].total_cmp(&self.w[b]).then(self.index[b].cmp(&self.index[a])))
            .expect("called with particles remaining")
    }

    /// The untaken particle nearest to `c` (the lowest particle index among equals); call
    /// [`Grid::compact`] first.
    fn nearest(&self, c: P2) -> usize {
        let consider = |best: &mut Option<(f64, usize)>, j: usize| {
            let d2 = (self.x[j] - c[0]).powi(2) + (self.y[j] - c[1]).powi(2);
            if best.is_none_or(|(b2, b)| d2 < b2 || (d2 == b2 && self.index[j] < self.index[b])) {
                *best = Some((d2, j));
            }
        };
        let mut best = None;
        for j in self.ranges(c, self.cell_m).flatten() {
            consider(&mut best, j);
        }
        // Any particle outside the cells within one cell of `c` is more than a cell away.
        if let Some((d2, j)) = best
            && d2 <= self.cell_m * self.cell_m
        {
            return j;
        }
        for j in self.all() {
            consider(&mut best, j);
        }
        best.expect("called with particles remaining").1
    }

    /// The densest place among the untaken particles (call [`Grid::compact`] first): the cell
    /// whose 3×3 block holds the most weight (the smallest cell among equals), then three
    /// mean-shift steps from that block's weighted mean.
    fn densest_mode(&self) -> P2 {
        let (nx, ny) = (self.nx as i64, self.ny as i64);
        let block = |cx: i64, cy: i64| -> f64 {
            let mut s = 0.0;
            for x in cx - 1..=cx + 1 {
                for y in cy - 1..=cy + 1 {
                    if (0..nx).contains(&x) && (0..ny).contains(&y) {
                        s += self.sum[(y * nx + x) as usize];
                    }
                }
            }
            s
        };
        let best = (0..self.sum.len())
            .filter(|&k| self.end[k] > self.start[k])
            .map(|k| ((k as i64 % nx, k as i64 / nx), block(k as i64 % nx, k as i64 / nx)))
            .max_by(|a, b| a.1.total_cmp(&b.1).then(b.0.cmp(&a.0)))
            .map_or((0, 0), |(cell, _)| cell);
        let near = |c: P2, r: f64| {
            let mut sums = [0.0; 3];
            for range in self.ranges(c, r) {
                let part = weighted_sums_within(&self.x[range.clone()], &self.y[range.clone()], &self.w[range], c, r);
                for (s, p) in sums.iter_mut().zip(part) {
                    *s += p;
                }
            }
            let [w, sx, sy] = sums;
            (w > 0.0).then(|| [sx / w, sy / w])
        };
        let r = self.cell_m;
        let centre = [
            ((best.0 + self.ix0) as f64 + 0.5) * r,
            ((best.1 + self.iy0) as f64 + 0.5) * r,
        ];
        let mut c = near(centre, 1.5 * r).unwrap_or(centre);
        for _ in 0..3 {
            match near(c, r) {
                Some(next) => c = next,
                None => break,
            }
        }
        c
    }
}

/// The weight, and the weighted sums of x and y, of the particles within `r` of `c`, in four
/// interleaved partial sums (independent additions, which vectorize), in a fixed order.
fn weighted_sums_within(xs: &[f64], ys: &[f64], ws: &[f64], c: P2, r: f64) -> [f64; 3] {
    let mut acc = [[0.0f64; 4]; 3];
    let mut add = |lane: usize, x: f64, y: f64, w: f64| {
        let (dx, dy) = (x - c[0], y - c[1]);
        // A 0/1 factor rather than a branch: which particles fall inside is what a branch
        // predictor cannot guess. Adding 0 leaves the sums as they were.
        let w = if dx * dx + dy * dy <= r * r { w } else { 0.0 };
        acc[0][lane] += w;
        acc[1][lane] += w * x;
        acc[2][lane] += w * y;
    };
    let (xc, yc, wc) = (xs.chunks_exact(4), ys.chunks_exact(4), ws.chunks_exact(4));
    let rest = (xc.remainder(), yc.remainder(), wc.remainder());
    for ((x, y), w) in xc.zip(yc).zip(wc) {
        for lane in 0..4 {
            add(lane, x[lane], y[lane], w[lane]);
        }
    }
    for (lane, ((x, y), w)) in rest.0.iter().zip(rest.1).zip(rest.2).enumerate() {
        add(lane, *x, *y, *w);
    }
    acc.map(|lanes| lanes.iter().sum())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_made_particle_set() {
        // Two groups 10 m apart: a light tight one holding the single heaviest particle, and a
        // heavier spread one. The estimate must be the heavier *cluster*, not the heaviest particle.
        let positions = vec![
            [0.0, 0.0],
            [0.5, 0.0],
            [10.0, 0.0],
            [11.0, 0.0],
            [10.0, 1.0],
            [9.0, 0.0],
            [30.0, 30.0],
        ];
        let weights = vec![0.3, 0.05, 0.15, 0.15, 0.15, 0.15, 0.05];
        let c = cluster_from(&positions, &weights, 3.0, 8, None, ClusterSeed::HeaviestParticle);
        assert_eq!(c.len(), 3);
        assert!((c[0].weight - 0.6).abs() < 1e-12);
        assert_eq!(c[0].particles, 4);
        assert!(
            (c[0].mean_m[0] - 10.0).abs() < 1e-12 && (c[0].mean_m[1] - 0.25).abs() < 1e-12,
            "{:?}",
            c[0]
        );
        assert!((c[0].cov_m2[0][0] - 0.5).abs() < 1e-12, "{:?}", c[0].cov_m2);
        assert!((c[1].weight - 0.35).abs() < 1e-12);
        assert!((c[1].mean_m[0] - 0.5 * 0.05 / 0.35).abs() < 1e-12);
        assert_eq!(c[2].particles, 1);
    }

    #[test]
    fn line_of_sight_splits_clusters_across_a_wall() {
        let map = FloorMap::new(vec![[[5.0, -5.0], [5.0, 5.0]]], [-10.0, -10.0, 20.0, 20.0], 2.0).expect("map");
        let positions = vec![[4.0, 0.0], [6.0, 0.0], [4.5, 0.5]];
        let weights = vec![0.5, 0.3, 0.2];
        assert_eq!(
            cluster_from(&positions, &weights, 3.0, 8, None, ClusterSeed::HeaviestParticle).len(),
            1
        );
        let c = cluster_from(&positions, &weights, 3.0, 8, Some(&map), ClusterSeed::HeaviestParticle);
        assert_eq!(c.len(), 2);
        assert!((c[0].weight - 0.7).abs() < 1e-12 && (c[1].weight - 0.3).abs() < 1e-12);
    }

    #[test]
    fn a_particle_on_a_wall_still_forms_a_cluster() {
        let map = FloorMap::new(vec![[[0.0, 0.0], [10.0, 0.0]]], [0.0, 0.0, 10.0, 10.0], 2.0).expect("map");
        let c = cluster_from(
            &[[5.0, 0.0], [5.0, 1.0]],
            &[0.6, 0.4],
            3.0,
            8,
            Some(&map),
            ClusterSeed::HeaviestParticle,
        );
        assert!(c.iter().all(|c| c.particles >= 1 && c.mean_m[0].is_finite()), "{c:?}");
        assert!((c[0].weight - 0.6).abs() < 1e-12);
    }

    #[test]
    fn respects_the_cluster_budget_and_skips_dead_particles() {
        let positions: Vec<P2> = (0..20).map(|i| [i as f64 * 10.0, 0.0]).collect();
        let mut weights = vec![0.05; 20];
        weights[3] = 0.0;
        let c = cluster_from(&positions, &weights, 3.0, 4, None, ClusterSeed::HeaviestParticle);
        assert_eq!(c.len(), 4);
        assert!(c.iter().all(|c| c.particles == 1 && c.mean_m != [30.0, 0.0]));
    }

    /// After a resampling every weight is equal: the heaviest "particle" is the first one, here
    /// a straggler. The densest seed finds the mode where the particles crowd.
    #[test]
    fn the_densest_seed_finds_the_mode_when_weights_are_equal() {
        let mut positions = vec![[40.0, 40.0]];
        positions.extend((0..60).map(|i| [5.0 + 0.05 * f64::from(i % 10), 5.0 + 0.05 * f64::from(i / 10)]));
        positions.extend((0..30).map(|i| [20.0 + 0.1 * f64::from(i % 5), 20.0 + 0.1 * f64::from(i / 5)]));
        let weights = vec![1.0 / positions.len() as f64; positions.len()];
        let heaviest = cluster_from(&positions, &weights, 3.0, 1, None, ClusterSeed::HeaviestParticle);
        assert_eq!(heaviest[0].mean_m, [40.0, 40.0], "the paper's seed: particle 0");
        let densest = cluster_from(&positions, &weights, 3.0, 1, None, ClusterSeed::Densest);
        let [x, y] = densest[0].mean_m;
        assert!((x - 5.225).abs() < 0.01 && (y - 5.125).abs() < 0.01, "{:?}", densest[0]);
        assert_eq!(densest[0].particles, 60);
        // Every particle ends in some cluster, the mode's first.
        let all = cluster_from(&positions, &weights, 3.0, 8, None, ClusterSeed::Densest);
        assert_eq!(all.iter().map(|c| c.particles).sum::<u32>(), 91);
        assert_eq!(all[0].particles, 60);
    }

    /// The plain scans the grid replaced (every particle, in particle order, several times per
    /// cluster): the oracle the grid is checked against.
    mod plain_scan {
        use super::super::{Cluster, ClusterSeed, FloorMap};
        use coloc_types::P2;

        pub(super) fn cluster_from(
            positions: &[P2],
            weights: &[f64],
            radius_m: f64,
            max_clusters: usize,
            map: Option<&FloorMap>,
            seed_at: ClusterSeed,
        ) -> Vec<Cluster> {
            // Dead particles never join a cluster.
            let mut taken: Vec<bool> = weights.iter().map(|w| w.is_nan() || *w <= 0.0).collect();
            let r2 = radius_m * radius_m;
            let mut clusters = Vec::new();
            while clusters.len() < max_clusters {
                // A scan per cluster (at most `max_clusters` of them) is cheaper than sorting every
                // particle; ties go to the lowest index, so the result is deterministic.
                let mut seed = None;
                for (i, &w) in weights.iter().enumerate() {
                    if !taken[i] && seed.is_none_or(|s: usize| w > weights[s]) {
                        seed = Some(i);
                    }
                }
                let Some(seed) = seed else { break };
                // The densest place, or the heaviest particle; the nearest remaining particle to that
                // place always joins (even one sitting exactly on a wall), so every pass takes one.
                let (c, anchor) = match seed_at {
                    ClusterSeed::HeaviestParticle => (positions[seed], seed),
                    ClusterSeed::Densest => {
                        let c = densest_mode(positions, weights, &taken, radius_m);
                        let d2 = |i: usize| (positions[i][0] - c[0]).powi(2) + (positions[i][1] - c[1]).powi(2);
                        let nearest = (0..positions.len())
                            .filter(|&i| !taken[i])
                            .min_by(|&a, &b| d2(a).total_cmp(&d2(b)))
                            .unwrap_or(seed);
                        (c, nearest)
                    }
                };
                let (mut w, mut sx, mut sy, mut sxx, mut sxy, mut syy, mut n) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0u32);
                for (i, &p) in positions.iter().enumerate() {
                    if taken[i] {
                        continue;
                    }
                    let (dx, dy) = (p[0] - c[0], p[1] - c[1]);
                    if i != anchor && (dx * dx + dy * dy > r2 || map.is_some_and(|m| !m.line_of_sight(c, p))) {
                        continue;
                    }
                    taken[i] = true;
                    let wi = weights[i];
                    // Moments relative to the seed keep the covariance accurate far from the origin.
                    w += wi;
                    sx += wi * dx;
                    sy += wi * dy;
                    sxx += wi * dx * dx;
                    sxy += wi * dx * dy;
                    syy += wi * dy * dy;
                    n += 1;
                }
                let (mx, my) = (sx / w, sy / w);
                clusters.push(Cluster {
                    weight: w,
                    mean_m: [c[0] + mx, c[1] + my],
                    cov_m2: [
                        [sxx / w - mx * mx, sxy / w - mx * my],
                        [sxy / w - mx * my, syy / w - my * my],
                    ],
                    particles: n,
                });
            }
            clusters.sort_by(|a, b| b.weight.total_cmp(&a.weight));
            clusters
        }

        /// The densest place among the particles not `taken`: the grid cell (side `radius_m`) whose 3×3
        /// block holds the most weight, then three mean-shift steps from that block's weighted mean.
        fn densest_mode(positions: &[P2], weights: &[f64], taken: &[bool], radius_m: f64) -> P2 {
            use std::collections::HashMap;
            let cell = |p: P2| ((p[0] / radius_m).floor() as i64, (p[1] / radius_m).floor() as i64);
            let mut cells: HashMap<(i64, i64), f64> = HashMap::new();
            for (i, &p) in positions.iter().enumerate() {
                if !taken[i] {
                    *cells.entry(cell(p)).or_default() += weights[i];
                }
            }
            let block = |(cx, cy): (i64, i64)| -> f64 {
                (-1..=1)
                    .flat_map(|dx| (-1..=1).map(move |dy| (cx + dx, cy + dy)))
                    .map(|k| cells.get(&k).copied().unwrap_or(0.0))
                    .sum()
            };
            // Ties go to the smallest cell index, so the result does not depend on hashing order.
            let best = cells
                .keys()
                .copied()
                .max_by(|a, b| block(*a).total_cmp(&block(*b)).then(b.cmp(a)))
                .unwrap_or((0, 0));
            let near = |c: P2, r: f64| {
                let (mut w, mut sx, mut sy) = (0.0, 0.0, 0.0);
                for (i, &p) in positions.iter().enumerate() {
                    if !taken[i] && (p[0] - c[0]).abs() <= r && (p[1] - c[1]).abs() <= r {
                        let d2 = (p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2);
                        if d2 <= r * r {
                            w += weights[i];
                            sx += weights[i] * p[0];
                            sy += weights[i] * p[1];
                        }
                    }
                }
                (w > 0.0).then(|| [sx / w, sy / w])
            };
            let centre = [(best.0 as f64 + 0.5) * radius_m, (best.1 as f64 + 0.5) * radius_m];
            let mut c = near(centre, 1.5 * radius_m).unwrap_or(centre);
            for _ in 0..3 {
                match near(c, radius_m) {
                    Some(next) => c = next,
                    None => break,
                }
            }
            c
        }
    }

    /// The grid gives the plain scans' clusters, up to the rounding of sums taken in another
    /// order, on beliefs of every shape: one tight mode, several, a broad one, equal weights
    /// (after a resampling) and uneven ones, some dead particles, with and without walls.
    #[test]
    fn the_grid_gives_the_plain_scans_clusters() {
        use rand::Rng;
        use rand_distr::{Distribution, StandardNormal};
        let map = FloorMap::new(
            vec![[[20.0, 0.0], [20.0, 25.0]], [[0.0, 15.0], [14.0, 15.0]]],
            [0.0, 0.0, 40.0, 30.0],
            2.0,
        )
        .expect("map");
        let mut rng = crate::rng::stream(3, "test", 0);
        let mut compared = 0;
        for case in 0..60 {
            let n = [50, 500, 3000][case % 3];
            let modes: Vec<(P2, f64)> = (0..1 + case % 4)
                .map(|_| {
                    (
                        [rng.random::<f64>() * 40.0, rng.random::<f64>() * 30.0],
                        [0.3, 2.0, 8.0][case % 3],
                    )
                })
                .collect();
            let positions: Vec<P2> = (0..n)
                .map(|i| {
                    let (m, s) = modes[i % modes.len()];
                    let (dx, dy): (f64, f64) = (StandardNormal.sample(&mut rng), StandardNormal.sample(&mut rng));
                    [(m[0] + s * dx).clamp(0.0, 40.0), (m[1] + s * dy).clamp(0.0, 30.0)]
                })
                .collect();
            let mut weights: Vec<f64> = (0..n)
                .map(|i| match case % 5 {
                    0 => 1.0,
                    1 if i % 7 == 0 => 0.0,
                    _ => rng.random::<f64>(),
                })
                .collect();
            let total: f64 = weights.iter().sum();
            weights.iter_mut().for_each(|w| *w /= total);
            for seed in [ClusterSeed::Densest, ClusterSeed::HeaviestParticle] {
                for walls in [None, Some(&map)] {
                    let got = cluster_from(&positions, &weights, 3.0, 8, walls, seed);
                    let want = plain_scan::cluster_from(&positions, &weights, 3.0, 8, walls, seed);
                    assert_eq!(got.len(), want.len(), "case {case} {seed:?}");
                    for (g, w) in got.iter().zip(&want) {
                        assert_eq!(g.particles, w.particles, "case {case} {seed:?}: {g:?} vs {w:?}");
                        let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * (1.0 + b.abs());
                        assert!(close(g.weight, w.weight), "case {case}: {g:?} vs {w:?}");
                        assert!(
                            close(g.mean_m[0], w.mean_m[0]) && close(g.mean_m[1], w.mean_m[1]),
                            "case {case}: {g:?} vs {w:?}"
                        );
                        for (a, b) in g.cov_m2.iter().flatten().zip(w.cov_m2.iter().flatten()) {
                            assert!(close(*a, *b), "case {case}: {g:?} vs {w:?}");
                        }
                        compared += 1;
                    }
                }
            }
        }
        assert!(compared > 500, "{compared}");
    }
}
