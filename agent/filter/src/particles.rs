//! A weighted particle set in log-weights, and systematic resampling.
//!
//! A particle holds the positions of `users` pedestrians: one for an agent's own filter, all of
//! them for the centralized filter's whole tuples. `pos_m` is particle-major: particle `p`, user
//! `u` is at `pos_m[p * users + u]`. Each position carries its own compass heading bias, laid out
//! alike (zero unless the filter draws one).

use crate::fast_math;
use coloc_types::P2;
use rand::Rng;
use rand::seq::SliceRandom;
use rand_distr::{Distribution, StandardNormal};

#[derive(Debug, Clone)]
pub struct ParticleSet {
    pub users: usize,
    pub pos_m: Vec<P2>,
    /// The heading bias each hypothesis assumes for its user's compass, as `pos_m`.
    pub heading_bias_rad: Vec<f64>,
    /// The error of the step-length model each hypothesis assumes (a log factor on Weinberg's
    /// length), as `pos_m`.
    pub step_scale_ln: Vec<f64>,
    /// The velocity each hypothesis assumes for its user (the RSS-only variant's velocity state;
    /// zero while it is off), as `pos_m`.
    pub vel_mps: Vec<P2>,
    /// Log-weights, normalized so the largest is 0 after [`ParticleSet::normalize`]; `-inf` is dead.
    pub log_w: Vec<f64>,
}

impl ParticleSet {
    pub fn uniform<R: Rng>(n: usize, users: usize, bounds_m: [f64; 4], rng: &mut R) -> Self {
        let [x0, y0, x1, y1] = bounds_m;
        let pos_m: Vec<P2> = (0..n * users)
            .map(|_| {
                [
                    x0 + (x1 - x0) * rng.random::<f64>(),
                    y0 + (y1 - y0) * rng.random::<f64>(),
                ]
            })
            .collect();
        ParticleSet {
            users,
            heading_bias_rad: vec![0.0; pos_m.len()],
            step_scale_ln: vec![0.0; pos_m.len()],
            vel_mps: vec![[0.0, 0.0]; pos_m.len()],
            pos_m,
            log_w: vec![0.0; n],
        }
    }

    /// Gaussian around each user's centre (uniform over the bounds for a user without one),
    /// clamped into the bounds.
    pub fn around<R: Rng>(n: usize, centres_m: &[Option<P2>], sigma_m: f64, bounds_m: [f64; 4], rng: &mut R) -> Self {
        let [x0, y0, x1, y1] = bounds_m;
        let users = centres_m.len();
        let mut pos_m = Vec::with_capacity(n * users);
        for _ in 0..n {
            for c in centres_m {
                pos_m.push(match c {
                    Some(c) => {
                        let dx: f64 = StandardNormal.sample(rng);
                        let dy: f64 = StandardNormal.sample(rng);
                        [(c[0] + sigma_m * dx).clamp(x0, x1), (c[1] + sigma_m * dy).clamp(y0, y1)]
                    }
                    None => [
                        x0 + (x1 - x0) * rng.random::<f64>(),
                        y0 + (y1 - y0) * rng.random::<f64>(),
                    ],
                });
            }
        }
        ParticleSet {
            users,
            heading_bias_rad: vec![0.0; pos_m.len()],
            step_scale_ln: vec![0.0; pos_m.len()],
            vel_mps: vec![[0.0, 0.0]; pos_m.len()],
            pos_m,
            log_w: vec![0.0; n],
        }
    }

    /// The number of particles (joint hypotheses).
    pub fn len(&self) -> usize {
        self.log_w.len()
    }

    /// User `u`'s position in every particle.
    pub fn user_positions(&self, u: usize) -> Vec<P2> {
        self.pos_m.iter().skip(u).step_by(self.users).copied().collect()
    }

    /// Shifts log-weights so the largest is 0. Returns `false` when no particle has a finite
    /// weight (all dead, or NaN crept in): the caller must re-seed.
    pub fn normalize(&mut self) -> bool {
        // `f64::max` passes over NaN; four running maxima vectorize, and a maximum is exact in
        // any order.
        let mut lanes = [f64::NEG_INFINITY; 4];
        let chunks = self.log_w.chunks_exact(4);
        let rest = chunks.remainder().iter().copied().fold(f64::NEG_INFINITY, f64::max);
        for c in chunks {
            for (m, w) in lanes.iter_mut().zip(c) {
                *m = m.max(*w);
            }
        }
        self.normalize_by(lanes.into_iter().fold(rest, f64::max))
    }

    /// [`ParticleSet::normalize`] when the largest log-weight, `max`, is known.
    pub fn normalize_by(&mut self, max: f64) -> bool {
        if !max.is_finite() {
            return false;
        }
        for w in &mut self.log_w {
            *w = if w.is_nan() { f64::NEG_INFINITY } else { *w - max };
        }
        true
    }

    /// Adds `ln` to the log-weights, in one pass that also returns Σ e^w of the new weights
    /// (in [`fast_math::sum`]'s order, so the same bits), the largest e^w (at least 0) and the
    /// largest new log-weight (for [`ParticleSet::normalize_by`]).
    pub fn add_ln_summing_exp(&mut self, ln: &[f64]) -> (f64, f64, f64) {
        let (mut sum, mut top, mut max) = ([0.0; 8], [0.0f64; 8], [f64::NEG_INFINITY; 8]);
        let mut ws = self.log_w.chunks_exact_mut(8);
        let mut ls = ln.chunks_exact(8);
        for (w8, l8) in (&mut ws).zip(&mut ls) {
            for i in 0..8 {
                let w = w8[i] + l8[i];
                w8[i] = w;
                let e = fast_math::exp(w);
                sum[i] += e;
                top[i] = top[i].max(e);
                max[i] = max[i].max(w);
            }
        }
        let mut rest = [0.0; 8];
        let (ws, ls) = (ws.into_remainder(), ls.remainder());
        for ((w, l), r) in ws.iter_mut().zip(ls).zip(&mut rest) {
            *w += l;
            *r = fast_math::exp(*w);
        }
        let rest = &rest[..ws.len()];
        let top = rest.iter().chain(&top).copied().fold(0.0, f64::max);
        let max = ws.iter().chain(&max).copied().fold(f64::NEG_INFINITY, f64::max);
        (sum.iter().sum::<f64>() + rest.iter().sum::<f64>(), top, max)
    }

    /// Adds `ln` to the log-weights; returns the largest new one.
    pub fn add_ln(&mut self, ln: &[f64]) -> f64 {
        let mut max = [f64::NEG_INFINITY; 4];
        let mut ws = self.log_w.chunks_exact_mut(4);
        let mut ls = ln.chunks_exact(4);
        for (w4, l4) in (&mut ws).zip(&mut ls) {
            for i in 0..4 {
                w4[i] += l4[i];
                max[i] = max[i].max(w4[i]);
            }
        }
        let ws = ws.into_remainder();
        for (w, l) in ws.iter_mut().zip(ls.remainder()) {
            *w += l;
        }
        ws.iter().chain(&max).copied().fold(f64::NEG_INFINITY, f64::max)
    }

    /// Normalized linear weights (sum 1). Call after a successful [`ParticleSet::normalize`].
    pub fn weights(&self) -> Vec<f64> {
        let mut w = Vec::with_capacity(self.len());
        self.weights_into(&mut w);
        w
    }

    /// [`ParticleSet::weights`] into `w`'s buffer.
    pub fn weights_into(&self, w: &mut Vec<f64>) {
        w.clear();
        w.extend(self.log_w.iter().map(|l| fast_math::exp(*l)));
        let s = fast_math::sum(w);
        for v in w.iter_mut() {
            *v /= s;
        }
    }

    pub fn ess(weights: &[f64]) -> f64 {
        1.0 / weights.iter().map(|w| w * w).sum::<f64>()
    }

    /// [`ParticleSet::resample_systematic_with`] on buffers of its own.
    #[cfg(test)]
    pub fn resample_systematic<R: Rng>(&mut self, weights: &[f64], rng: &mut R) {
        self.resample_systematic_with(weights, rng, &mut Spare::default());
    }

    /// Systematic resampling: one uniform draw, N evenly spaced pointers; low variance and O(N).
    /// Whole tuples are copied, so the users' positions stay correlated as the weights made them.
    /// They are gathered into `spare`'s buffers, which then trade places with the set's: a filter
    /// that keeps `spare` allocates nothing to resample.
    pub(crate) fn resample_systematic_with<R: Rng>(&mut self, weights: &[f64], rng: &mut R, spare: &mut Spare) {
        systematic_ancestors_into(weights, weights.len(), rng, &mut spare.ancestors);
        let (ancestors, users) = (&spare.ancestors, self.users);
        gather_into(&self.pos_m, ancestors, users, &mut spare.pos_m);
        std::mem::swap(&mut self.pos_m, &mut spare.pos_m);
        gather_into(&self.vel_mps, ancestors, users, &mut spare.vel_mps);
        std::mem::swap(&mut self.vel_mps, &mut spare.vel_mps);
        for v in [&mut self.heading_bias_rad, &mut self.step_scale_ln] {
            gather_into(v, ancestors, users, &mut spare.scalar);
            std::mem::swap(v, &mut spare.scalar);
        }
        self.log_w.iter_mut().for_each(|w| *w = 0.0);
    }

    /// KLD-sampling (D. Fox, "Adapting the sample size in particle filters through KLD-sampling",
    /// IJRR 22(12), 2003), for one user's sets: draws from the weights until the sample is large
    /// enough that, with probability 1 − δ (δ = 0.01), its KL divergence from the belief stays
    /// below `kld.epsilon`, given the number k of `kld.bin_m` cells it occupies, and at least
    /// `min` particles: a broad or multimodal belief keeps many, a tight one few. At most `max`.
    pub fn resample_kld<R: Rng>(&mut self, weights: &[f64], kld: Kld, rng: &mut R) {
        debug_assert_eq!(self.users, 1, "whole tuples keep their count");
        let max = kld.max.max(kld.min).max(1);
        // Systematic draws of the largest sample, in random order: any prefix is a fair sample.
        let mut pool = systematic_ancestors_n(weights, max, rng);
        pool.shuffle(rng);
        let mut cells = std::collections::HashSet::new();
        let mut take = pool.len();
        for (n, &j) in pool.iter().enumerate() {
            let p = self.pos_m[j];
            cells.insert(((p[0] / kld.bin_m).floor() as i64, (p[1] / kld.bin_m).floor() as i64));
            if n + 1 >= kld.min && (n + 1) as f64 >= kld_sample_size(cells.len(), kld.epsilon) {
                take = n + 1;
                break;
            }
        }
        pool.truncate(take);
        self.pos_m = gather_tuples(&self.pos_m, &pool, 1);
        self.heading_bias_rad = gather_tuples(&self.heading_bias_rad, &pool, 1);
        self.step_scale_ln = gather_tuples(&self.step_scale_ln, &pool, 1);
        self.vel_mps = gather_tuples(&self.vel_mps, &pool, 1);
        self.log_w = vec![0.0; take];
    }

    /// As many particle indices as `weights`, drawn from them, in random order: a sample of this
    /// set's belief to pair with another set's particles. Systematic draws (low variance), then
    /// shuffled, because systematic draws come out sorted and would pair neighbours.
    pub fn sample_indices<R: Rng>(weights: &[f64], rng: &mut R) -> Vec<usize> {
        let mut idx = systematic_ancestors(weights, rng);
        idx.shuffle(rng);
        idx
    }
}

fn gather_tuples<T: Copy>(v: &[T], ancestors: &[usize], users: usize) -> Vec<T> {
    let mut out = Vec::with_capacity(ancestors.len() * users);
    gather_into(v, ancestors, users, &mut out);
    out
}

/// The tuples of `v` (of `users` each) at `ancestors`, in order, into `out`.
fn gather_into<T: Copy>(v: &[T], ancestors: &[usize], users: usize, out: &mut Vec<T>) {
    out.clear();
    if users == 1 {
        // One user's sets (every agent's): a plain gather, which a flat map of one-element
        // slices does not compile to.
        out.extend(ancestors.iter().map(|&j| v[j]));
    } else {
        out.extend(
            ancestors
                .iter()
                .flat_map(|&j| v[j * users..(j + 1) * users].iter().copied()),
        );
    }
}

/// Buffers a filter keeps for resampling (see [`ParticleSet::resample_systematic_with`]).
#[derive(Debug, Clone, Default)]
pub(crate) struct Spare {
    ancestors: Vec<usize>,
    pos_m: Vec<P2>,
    vel_mps: Vec<P2>,
    scalar: Vec<f64>,
}

/// KLD-sampling's settings (see [`ParticleSet::resample_kld`]).
#[derive(Debug, Clone, Copy)]
pub struct Kld {
    pub epsilon: f64,
    pub bin_m: f64,
    pub min: usize,
    pub max: usize,
}

/// Fox's bound: the sample size that keeps the KL divergence below `epsilon` with probability
/// 0.99 when the belief occupies `k` cells (the Wilson–Hilferty approximation of χ²(k − 1)).
fn kld_sample_size(k: usize, epsilon: f64) -> f64 {
    if k < 2 {
        return 1.0;
    }
    const Z_99: f64 = 2.326_347_874;
    let a = 2.0 / (9.0 * (k - 1) as f64);
    (k - 1) as f64 / (2.0 * epsilon) * (1.0 - a + a.sqrt() * Z_99).powi(3)
}

/// The ancestor of each of the N new particles under systematic resampling.
fn systematic_ancestors<R: Rng>(weights: &[f64], rng: &mut R) -> Vec<usize> {
    systematic_ancestors_n(weights, weights.len(), rng)
}

/// `count` systematic draws from `weights` (sorted by ancestor).
fn systematic_ancestors_n<R: Rng>(weights: &[f64], count: usize, rng: &mut R) -> Vec<usize> {
    let mut out = Vec::with_capacity(count);
    systematic_ancestors_into(weights, count, rng, &mut out);
    out
}

/// [`systematic_ancestors_n`] into `out`.
fn systematic_ancestors_into<R: Rng>(weights: &[f64], count: usize, rng: &mut R, out: &mut Vec<usize>) {
    let n = weights.len();
    let step = 1.0 / count as f64;
    let mut u = rng.random::<f64>() * step;
    let mut cum = weights.first().copied().unwrap_or(0.0);
    let mut j = 0;
    out.clear();
    for _ in 0..count {
        while u > cum && j + 1 < n {
            j += 1;
            cum += weights[j];
        }
        out.push(j);
        u += step;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The one-pass forms give the separate passes' bits: Σ e^w in `fast_math::sum`'s order,
    /// the largest e^w, the largest log-weight (NaN passed over), for lengths with and without
    /// a remainder of the 8 and 4 lanes.
    #[test]
    fn adding_in_one_pass_is_adding_in_several() {
        for n in [0, 1, 7, 8, 13, 1003, 2000] {
            let set = ParticleSet::around(
                n,
                &[None],
                1.0,
                [0.0, 0.0, 1.0, 1.0],
                &mut crate::rng::stream(7, "test", 0),
            );
            let mut state = 0x9E37_79B9_7F4A_7C15u64;
            let mut next = || {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state >> 11) as f64 / (1u64 << 53) as f64
            };
            let mut w0: Vec<f64> = (0..n).map(|_| -30.0 * next()).collect();
            let ln: Vec<f64> = (0..n).map(|_| -8.0 * next()).collect();
            if n > 3 {
                (w0[1], w0[2]) = (f64::NAN, f64::NEG_INFINITY);
            }
            let plain: Vec<f64> = w0.iter().zip(&ln).map(|(w, l)| w + l).collect();
            let exps: Vec<f64> = plain.iter().map(|w| fast_math::exp(*w)).collect();
            let max = plain.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let top = exps.iter().copied().fold(0.0, f64::max);

            let mut a = ParticleSet {
                log_w: w0.clone(),
                ..set.clone()
            };
            let (sum, top_a, max_a) = a.add_ln_summing_exp(&ln);
            assert_eq!(sum.to_bits(), fast_math::sum(&exps).to_bits(), "n = {n}");
            assert_eq!(
                (top_a.to_bits(), max_a.to_bits()),
                (top.to_bits(), max.to_bits()),
                "n = {n}"
            );
            let mut b = ParticleSet { log_w: w0, ..set };
            assert_eq!(b.add_ln(&ln).to_bits(), max.to_bits(), "n = {n}");
            for s in [&a, &b] {
                assert!(
                    s.log_w.iter().zip(&plain).all(|(x, y)| x.to_bits() == y.to_bits()),
                    "n = {n}"
                );
            }
        }
    }

    #[test]
    fn systematic_resampling_keeps_proportions() {
        let mut set = ParticleSet {
            users: 1,
            pos_m: vec![[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]],
            heading_bias_rad: vec![0.0, 0.1, 0.2, 0.3],
            step_scale_ln: vec![0.0; 4],
            vel_mps: vec![[0.0, 0.0]; 4],
            log_w: vec![0.0; 4],
        };
        set.log_w = vec![0.5f64.ln(), 0.25f64.ln(), f64::NEG_INFINITY, 0.25f64.ln()];
        assert!(set.normalize());
        let w = set.weights();
        assert!((ParticleSet::ess(&w) - 1.0 / (0.25 + 0.0625 * 2.0)).abs() < 1e-12);
        let mut rng = crate::rng::stream(1, "test", 0);
        set.resample_systematic(&w, &mut rng);
        let xs: Vec<f64> = set.pos_m.iter().map(|p| p[0]).collect();
        assert_eq!(xs, vec![0.0, 0.0, 1.0, 3.0]);
        assert_eq!(
            set.heading_bias_rad,
            vec![0.0, 0.0, 0.1, 0.3],
            "biases travel with their positions"
        );
    }

    #[test]
    fn joint_particles_resample_as_whole_tuples() {
        let mut set = ParticleSet {
            users: 2,
            pos_m: vec![[0.0, 0.0], [0.0, 1.0], [1.0, 0.0], [1.0, 1.0]],
            heading_bias_rad: vec![0.0; 4],
            step_scale_ln: vec![0.0; 4],
            vel_mps: vec![[0.0, 0.0]; 4],
            log_w: vec![f64::NEG_INFINITY, 0.0],
        };
        assert!(set.normalize());
        let w = set.weights();
        set.resample_systematic(&w, &mut crate::rng::stream(1, "test", 0));
        assert_eq!(set.pos_m, vec![[1.0, 0.0], [1.0, 1.0], [1.0, 0.0], [1.0, 1.0]]);
        assert_eq!(set.user_positions(1), vec![[1.0, 1.0], [1.0, 1.0]]);
    }

    #[test]
    fn kld_sampling_keeps_many_particles_for_a_broad_belief_and_few_for_a_tight_one() {
        let mut rng = crate::rng::stream(7, "test", 0);
        let kld = Kld {
            epsilon: 0.05,
            bin_m: 0.5,
            min: 50,
            max: 20_000,
        };
        let mut broad = ParticleSet::uniform(5000, 1, [0.0, 0.0, 80.0, 20.0], &mut rng);
        let w = vec![1.0 / 5000.0; 5000];
        broad.resample_kld(&w, kld, &mut rng);
        let mut tight = ParticleSet::uniform(5000, 1, [0.0, 0.0, 1.0, 1.0], &mut rng);
        tight.resample_kld(&w, kld, &mut rng);
        // 4 cells: Fox's bound is 3/(2·0.05)·(1 − 2/27 + √(2/27)·2.326)³ = 113.7.
        assert_eq!(tight.len(), 114);
        // Up to 6400 cells: the bound exceeds the cap.
        assert_eq!(broad.len(), 20_000);
        assert_eq!(broad.pos_m.len(), 20_000);
        assert!(broad.log_w.iter().all(|w| *w == 0.0));
        // Two tight modes (8 cells) need more than one: Fox's bound 185.
        let mut two = ParticleSet::uniform(5000, 1, [0.0, 0.0, 1.0, 1.0], &mut rng);
        for p in two.pos_m.iter_mut().skip(2500) {
            p[0] += 40.0;
        }
        let mut one = ParticleSet::uniform(5000, 1, [0.0, 0.0, 1.0, 1.0], &mut rng);
        one.resample_kld(&w, kld, &mut rng);
        two.resample_kld(&w, kld, &mut rng);
        assert_eq!((one.len(), two.len()), (114, 186));
        assert!(two.pos_m.iter().any(|p| p[0] > 40.0) && two.pos_m.iter().any(|p| p[0] < 1.0));
    }

    #[test]
    fn all_dead_or_nan_is_reported() {
        let mut set = ParticleSet {
            users: 1,
            pos_m: vec![[0.0, 0.0]; 3],
            heading_bias_rad: vec![0.0; 3],
            step_scale_ln: vec![0.0; 3],
            vel_mps: vec![[0.0, 0.0]; 3],
            log_w: vec![f64::NEG_INFINITY, f64::NAN, f64::NEG_INFINITY],
        };
        assert!(!set.normalize());
        set.log_w[1] = -3.0;
        assert!(set.normalize());
        assert_eq!(set.log_w, vec![f64::NEG_INFINITY, 0.0, f64::NEG_INFINITY]);
    }
}
