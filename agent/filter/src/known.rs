//! A reading of something at a known place (an anchor's RSS, a range to an anchor) as a value:
//! what the particles are weighed by, and what the evidence grid keeps to weigh its cells by
//! later, only if lost-track recovery ever needs them.

use crate::geometry::dist_m;
use crate::likelihood::{RangeLikelihood, RssLikelihood};
use coloc_types::P2;

#[derive(Debug, Clone, Copy)]
pub(crate) enum KnownReading {
    /// `rss_dbm` heard from a tag at `tag_m`, the log-likelihood times `scale` (the link's
    /// correlation weight).
    Rss {
        model: RssLikelihood,
        rss_dbm: f64,
        tag_m: P2,
        scale: f64,
    },
    /// `range_m` measured to an anchor at `anchor_m`, the log-likelihood times `scale`.
    Range {
        model: RangeLikelihood,
        range_m: f64,
        anchor_m: P2,
        scale: f64,
    },
    /// Any log-likelihood of the position, for tests.
    #[cfg(test)]
    Fn(fn(P2) -> f64),
}

impl KnownReading {
    /// The reading's log-likelihood at each of `positions`, into `out` (as long).
    pub(crate) fn ln_each(&self, positions: &[P2], out: &mut [f64]) {
        match *self {
            KnownReading::Rss {
                model,
                rss_dbm,
                tag_m,
                scale,
            } => model.ln_known_each(rss_dbm, tag_m, scale, positions, out),
            KnownReading::Range {
                model,
                range_m,
                anchor_m,
                scale,
            } => {
                for (o, p) in out.iter_mut().zip(positions) {
                    *o = scale * model.ln(range_m, dist_m(*p, anchor_m));
                }
            }
            #[cfg(test)]
            KnownReading::Fn(f) => {
                for (o, p) in out.iter_mut().zip(positions) {
                    *o = f(*p);
                }
            }
        }
    }
}
