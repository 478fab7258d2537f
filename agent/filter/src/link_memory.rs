//! Readings of one link (a tag heard by one reader) repeat part of the same shadowing while it
//! lasts (people and doors near the link, the reader standing still): counted as independent, a
//! few seconds of one link make the filter sure of the wrong place. With the shadowing an AR(1)
//! process of correlation `ρ` between a link's consecutive readings, each new reading carries
//! `(1 − ρ)/(1 + ρ)` of an independent reading's information about a position; its
//! log-likelihood is weighted by that. `ρ = exp(−Δt/τ)` for a shadowing that changes with time
//! only; with a decorrelation length `d` as well, half of it changes with time and half with the
//! distance the reader walked (Gudmundson's spatial model): `ρ = ½·exp(−Δt/τ) + ½·exp(−Δd/d)`,
//! so that a reader standing still keeps repeating its spatial half.

use coloc_types::TagId;
use std::collections::HashMap;

#[derive(Debug, Clone, Default)]
pub(crate) struct LinkMemory {
    /// Per link: when it was last read, and how far the reader had walked then.
    last: HashMap<(usize, TagId), (u64, f64)>,
}

/// How long and how far a link's shadowing persists (0: not at all), and how much of it does.
#[derive(Debug, Clone, Copy)]
pub struct Coherence {
    /// The coherence time of the part that changes with time (0: none).
    pub time_s: f64,
    /// The decorrelation length of the part that changes with the reader's walk (0: none).
    pub length_m: f64,
    /// The share of the shadowing that persists so (the rest is new with every reading).
    pub share: f64,
}

impl Coherence {
    /// The correlation of the persisting part between two readings of a link `dt_s` apart in
    /// time, the reader having walked `walked_m` between them (0 with no coherence at all).
    pub fn rho(&self, dt_s: f64, walked_m: f64) -> f64 {
        let in_time = || (-dt_s / self.time_s).exp();
        let in_space = || (-walked_m.abs() / self.length_m).exp();
        match (self.time_s > 0.0, self.length_m > 0.0) {
            (true, true) => 0.5 * (in_time() + in_space()),
            (true, false) => in_time(),
            (false, true) => in_space(),
            (false, false) => 0.0,
        }
    }
}

impl LinkMemory {
    /// The weight of a reading of `tag` by reader `reader` at `stamp_ns`, the reader having
    /// walked `walked_m` in all (no coherence: every reading counts in full); a link's first
    /// reading counts in full.
    pub(crate) fn weight(&mut self, reader: usize, tag: TagId, stamp_ns: u64, walked_m: f64, c: Coherence) -> f64 {
        if c.time_s <= 0.0 && c.length_m <= 0.0 {
            return 1.0;
        }
        let Some((prev_ns, prev_m)) = self.last.insert((reader, tag), (stamp_ns, walked_m)) else {
            return 1.0;
        };
        let rho = c.share * c.rho(stamp_ns.saturating_sub(prev_ns) as f64 * 1e-9, walked_m - prev_m);
        (1.0 - rho) / (1.0 + rho)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn close_readings_of_one_link_count_little_and_distant_ones_almost_in_full() {
        let mut m = LinkMemory::default();
        let s = 1_000_000_000;
        let c = |time_s, length_m| Coherence {
            time_s,
            length_m,
            share: 1.0,
        };
        let time = c(5.0, 0.0);
        assert_eq!(m.weight(0, TagId(1), 0, 0.0, time), 1.0, "first reading");
        // 2.5 s later: ρ = e^−0.5.
        let w = |rho: f64| (1.0 - rho) / (1.0 + rho);
        assert!((m.weight(0, TagId(1), 5 * s / 2, 0.0, time) - w((-0.5f64).exp())).abs() < 1e-12);
        assert_eq!(m.weight(0, TagId(2), 3 * s, 0.0, time), 1.0, "another link");
        assert_eq!(m.weight(1, TagId(1), 3 * s, 0.0, time), 1.0, "another reader");
        assert!(m.weight(0, TagId(1), 60 * s, 0.0, time) > 0.99, "a minute later");
        assert_eq!(m.weight(0, TagId(1), 61 * s, 0.0, c(0.0, 0.0)), 1.0, "off");
    }

    #[test]
    fn a_reader_standing_still_keeps_repeating_the_spatial_half_of_the_shadowing() {
        let mut m = LinkMemory::default();
        let s = 1_000_000_000;
        let both = Coherence {
            time_s: 5.0,
            length_m: 2.0,
            share: 1.0,
        };
        let w = |rho: f64| (1.0 - rho) / (1.0 + rho);
        m.weight(0, TagId(1), 0, 10.0, both);
        // A minute later without a step: the time half has decorrelated, the place has not.
        let still = m.weight(0, TagId(1), 60 * s, 10.0, both);
        assert!((still - w(0.5 * ((-12.0f64).exp() + 1.0))).abs() < 1e-12, "{still}");
        assert!(still < 0.34);
        // 2.5 s and 3 m later.
        let walking = m.weight(0, TagId(1), 125 * s / 2, 13.0, both);
        assert!((walking - w(0.5 * ((-0.5f64).exp() + (-1.5f64).exp()))).abs() < 1e-12);
        // Walked 40 m but half a second later: only the time half is still repeated.
        let far = m.weight(0, TagId(1), 63 * s, 53.0, both);
        assert!((far - w(0.5 * ((-0.1f64).exp() + (-20.0f64).exp()))).abs() < 1e-12);
    }

    #[test]
    fn only_the_persisting_share_of_the_shadowing_is_discounted() {
        let s = 1_000_000_000;
        let w = |rho: f64| (1.0 - rho) / (1.0 + rho);
        let weight_after_2_5_s = |share| {
            let c = Coherence {
                time_s: 5.0,
                length_m: 0.0,
                share,
            };
            let mut m = LinkMemory::default();
            m.weight(0, TagId(1), 0, 0.0, c);
            m.weight(0, TagId(1), 5 * s / 2, 0.0, c)
        };
        assert!((weight_after_2_5_s(1.0) - w((-0.5f64).exp())).abs() < 1e-12);
        assert!((weight_after_2_5_s(0.4) - w(0.4 * (-0.5f64).exp())).abs() < 1e-12);
        assert_eq!(weight_after_2_5_s(0.0), 1.0, "nothing persists: every reading in full");
    }
}
