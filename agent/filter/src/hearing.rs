//! Which peers an agent takes summaries from when its cooperation is local
//! (`filter.peer_max_fused` > 0): the peers whose tags it heard within `peer_max_age_s`, at most
//! `peer_max_fused` of them, the ones read strongest. Messages and fusion then grow with an
//! agent's neighbours, not with the crowd: in a crowd every reader hears hundreds of tags, and
//! the nearest peers carry most of the information (a reading's Fisher information about the
//! distance falls as 1/d²).
//!
//! The set is taken at the start of a step, from every reading before it and the step's own
//! batch: a peer heard for the first time is taken at once, as a subscriber that asks for the
//! publisher's last sample on joining would.

use std::collections::HashMap;

use coloc_types::{SensorBatch, TagId};

/// The peer tags an agent heard lately and how strong.
#[derive(Debug, Clone, Default)]
pub(crate) struct Hearing {
    /// Per tag: the stamp and RSS (dBm, the antennas' strongest) of its latest reading.
    latest: HashMap<TagId, (u64, f64)>,
    wanted: Vec<TagId>,
    /// The batch `wanted` was last taken for (its stamp and readings): a transport asks before
    /// the step, and the step asks again.
    taken_for: Option<(u64, usize)>,
}

impl Hearing {
    /// Takes the peer readings of `batch` (not `is_known`: anchors) and returns the at most
    /// `max_peers` tags heard within `max_age_ns` of the batch's end, strongest first (ties by
    /// tag).
    pub(crate) fn wanted(
        &mut self,
        batch: &SensorBatch,
        is_known: impl Fn(TagId) -> bool,
        max_age_ns: u64,
        max_peers: usize,
    ) -> &[TagId] {
        let key = Some((batch.stamp_ns, batch.rfid.len()));
        if self.taken_for == key {
            return &self.wanted;
        }
        self.taken_for = key;
        for r in &batch.rfid {
            let strongest = r
                .rss_dbm
                .iter()
                .flatten()
                .copied()
                .filter(|v| v.is_finite())
                .reduce(f64::max);
            if let Some(rss) = strongest
                && !is_known(r.tag)
            {
                let e = self.latest.entry(r.tag).or_insert((r.stamp_ns, rss));
                if r.stamp_ns >= e.0 {
                    *e = (r.stamp_ns, rss);
                }
            }
        }
        let now_ns = batch.stamp_ns;
        self.latest.retain(|_, (t, _)| now_ns.saturating_sub(*t) <= max_age_ns);
        let mut heard: Vec<(TagId, f64)> = self.latest.iter().map(|(&tag, &(_, rss))| (tag, rss)).collect();
        heard.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        self.wanted.clear();
        self.wanted.extend(heard.iter().take(max_peers).map(|h| h.0));
        &self.wanted
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use coloc_types::RfidReading;

    fn batch(stamp_ns: u64, readings: &[(u32, f64, u64)]) -> SensorBatch {
        SensorBatch {
            stamp_ns,
            rfid: readings
                .iter()
                .map(|&(tag, rss, at)| RfidReading {
                    stamp_ns: at,
                    tag: TagId(tag),
                    rss_dbm: [Some(rss), None],
                })
                .collect(),
            ..SensorBatch::default()
        }
    }

    #[test]
    fn the_strongest_recent_peers_are_wanted_and_anchors_and_old_ones_never() {
        let mut h = Hearing::default();
        let anchor = |t: TagId| t.0 == 1;
        let s = 1_000_000_000;
        let first = batch(s, &[(1, -40.0, s), (2, -70.0, s), (3, -60.0, s), (4, -80.0, s)]);
        assert_eq!(h.wanted(&first, anchor, 5 * s, 2), &[TagId(3), TagId(2)]);
        // Tag 4 comes closer; tag 3 is not heard again and ages out after 5 s.
        let later = batch(7 * s, &[(4, -50.0, 7 * s), (2, -75.0, 6 * s)]);
        assert_eq!(h.wanted(&later, anchor, 5 * s, 2), &[TagId(4), TagId(2)]);
        assert_eq!(h.wanted(&batch(7 * s, &[]), anchor, 5 * s, 1), &[TagId(4)]);
        // A reading with no finite value is not a hearing.
        let silent = SensorBatch {
            stamp_ns: 8 * s,
            rfid: vec![RfidReading {
                stamp_ns: 8 * s,
                tag: TagId(9),
                rss_dbm: [None, Some(f64::NAN)],
            }],
            ..SensorBatch::default()
        };
        assert_eq!(h.wanted(&silent, anchor, 5 * s, 5), &[TagId(4), TagId(2)]);
    }
}
