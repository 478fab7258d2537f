//! The time-ordered merge of sensor batches: the one order in which every filter (an agent, one
//! user; the centralized filter, every user) consumes its samples.

use coloc_types::{AccelSample, MagSample, RangeReading, RfidReading, SensorBatch};

/// One sample of a batch.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Event<'a> {
    Accel(&'a AccelSample),
    Mag(&'a MagSample),
    Rfid(&'a RfidReading),
    Range(&'a RangeReading),
}

impl Event<'_> {
    pub(crate) fn stamp_ns(&self) -> u64 {
        match self {
            Event::Accel(s) => s.stamp_ns,
            Event::Mag(s) => s.stamp_ns,
            Event::Rfid(s) => s.stamp_ns,
            Event::Range(s) => s.stamp_ns,
        }
    }
}

/// Every sample of `batches` (tagged with their user's index), by time; ties go accelerometer,
/// magnetometer, radio, range, then by user, then in batch order.
pub(crate) fn merge<'a>(batches: impl IntoIterator<Item = (usize, &'a SensorBatch)>) -> Vec<(usize, Event<'a>)> {
    let mut events: Vec<(u64, u8, usize, Event<'a>)> = Vec::new();
    for (u, b) in batches {
        events.reserve(b.accel.len() + b.mag.len() + b.rfid.len() + b.ranges.len());
        events.extend(b.accel.iter().map(|s| (s.stamp_ns, 0, u, Event::Accel(s))));
        events.extend(b.mag.iter().map(|s| (s.stamp_ns, 1, u, Event::Mag(s))));
        events.extend(b.rfid.iter().map(|s| (s.stamp_ns, 2, u, Event::Rfid(s))));
        events.extend(b.ranges.iter().map(|s| (s.stamp_ns, 3, u, Event::Range(s))));
    }
    // Stable: samples of one kind, user and stamp keep their batch order.
    events.sort_by_key(|e| (e.0, e.1, e.2));
    events.into_iter().map(|(_, _, u, e)| (u, e)).collect()
}

/// The reading's RSS (the antennas' mean), `None` if no antenna heard the tag; a reading with a
/// NaN or infinite value is counted in `rejected` and gives `None`.
pub(crate) fn usable_rss_dbm(r: &RfidReading, rejected: &mut u32) -> Option<f64> {
    if r.rss_dbm.iter().flatten().any(|v| !v.is_finite()) {
        *rejected += 1;
        return None;
    }
    r.mean_rss_dbm()
}

#[cfg(test)]
mod tests {
    use super::*;
    use coloc_types::TagId;

    #[test]
    fn samples_come_out_by_time_then_kind_then_user() {
        let a = SensorBatch {
            stamp_ns: 10,
            accel: vec![
                AccelSample {
                    stamp_ns: 5,
                    accel_mps2: [0.0; 3],
                },
                AccelSample {
                    stamp_ns: 2,
                    accel_mps2: [1.0; 3],
                },
            ],
            rfid: vec![RfidReading {
                stamp_ns: 2,
                tag: TagId(1),
                rss_dbm: [None; 2],
            }],
            ..SensorBatch::default()
        };
        let b = SensorBatch {
            stamp_ns: 10,
            mag: vec![MagSample {
                stamp_ns: 2,
                mag_ut: [0.0; 3],
            }],
            ranges: vec![RangeReading {
                stamp_ns: 1,
                tag: TagId(2),
                range_m: 3.0,
            }],
            ..SensorBatch::default()
        };
        let order: Vec<(usize, u64, &str)> = merge([(0, &a), (1, &b)])
            .into_iter()
            .map(|(u, e)| match e {
                Event::Accel(s) => (u, s.stamp_ns, "accel"),
                Event::Mag(s) => (u, s.stamp_ns, "mag"),
                Event::Rfid(s) => (u, s.stamp_ns, "rfid"),
                Event::Range(s) => (u, s.stamp_ns, "range"),
            })
            .collect();
        assert_eq!(
            order,
            [
                (1, 1, "range"),
                (0, 2, "accel"),
                (1, 2, "mag"),
                (0, 2, "rfid"),
                (0, 5, "accel")
            ]
        );
    }
}
