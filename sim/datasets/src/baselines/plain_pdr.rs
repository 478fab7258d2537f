//! Issue 13's plain step-and-heading dead reckoning on an xyz10 trace, implemented exactly as the
//! issue states it, with nothing of coloc's front-end:
//!
//! - steps: peaks of the accelerometer magnitude `|a|` after a 0.25 s moving average (centred,
//!   over the samples within ±0.125 s), of height ≥ g + 0.8 m/s², prominence ≥ 1.0 m/s², at least
//!   0.3 s apart (the rules and their order of `scipy.signal.find_peaks`: local maxima, height,
//!   distance with the higher peak kept, then prominence);
//! - length: Weinberg, `K·(a_max − a_min)^¼` of the smoothed magnitude over the step, a step
//!   being the samples from the previous peak (the first step: from the first sample) to its own;
//! - heading: Android's `SensorManager.getOrientation` azimuth of the `TYPE_ROTATION_VECTOR`
//!   quaternion (latest sample at or before the peak), clockwise from north; a step moves
//!   `L·(sin az, cos az)` in (east, north) = (x, y) of the site's frame;
//! - started at the first waypoint at its time; steps before it are detected (they bound the
//!   first step's window) but do not move the position.

use crate::xyz10::{RotationSample, Xyz10Trace};
use coloc_filter::{GRAVITY_MPS2, weinberg_step_length_m};

use super::Track;

/// Width of the moving average on the magnitude.
pub const SMOOTHING_S: f64 = 0.25;
/// A peak must reach `g` plus this.
pub const MIN_HEIGHT_ABOVE_G_MPS2: f64 = 0.8;
/// A peak's prominence (height above the higher of its two bases) must reach this.
pub const MIN_PROMINENCE_MPS2: f64 = 1.0;
/// Two peaks closer than this: the lower one is dropped.
pub const MIN_PEAK_DISTANCE_S: f64 = 0.3;

/// One step of the plain method.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlainStep {
    /// The peak's stamp.
    pub stamp_ns: u64,
    pub length_m: f64,
    /// `getOrientation` azimuth at the peak, radians clockwise from north.
    pub azimuth_rad: f64,
}

/// Centred moving average in time: the mean of the values whose stamps lie within
/// `±window_s / 2` of each sample's (fewer samples at the ends). `stamps_ns` must be sorted.
pub fn moving_average(stamps_ns: &[u64], values: &[f64], window_s: f64) -> Vec<f64> {
    let half_ns = (0.5 * window_s * 1e9).round() as u64;
    let (mut lo, mut hi, mut sum) = (0usize, 0usize, 0.0);
    let mut out = Vec::with_capacity(values.len());
    for (i, &t) in stamps_ns.iter().enumerate() {
        // `hi > i ≥ lo` even if the stamps were not sorted.
        while hi < values.len() && (hi <= i || stamps_ns[hi] <= t.saturating_add(half_ns)) {
            sum += values[hi];
            hi += 1;
        }
        while lo < i && stamps_ns[lo].saturating_add(half_ns) < t {
            sum -= values[lo];
            lo += 1;
        }
        out.push(sum / (hi - lo) as f64);
    }
    out
}

/// Local maxima of `x` (a plateau counts once, at its middle sample), as `find_peaks` finds them.
fn local_maxima(x: &[f64]) -> Vec<usize> {
    let mut peaks = Vec::new();
    let mut i = 1;
    while i + 1 < x.len() {
        if x[i - 1] < x[i] {
            let mut ahead = i + 1;
            while ahead + 1 < x.len() && x[ahead] == x[i] {
                ahead += 1;
            }
            if x[ahead] < x[i] {
                peaks.push((i + ahead - 1) / 2);
            }
            i = ahead;
        } else {
            i += 1;
        }
    }
    peaks
}

/// Prominence of the peak at `p`: its height above the higher of the lowest points between it and
/// the nearest higher sample on either side (or the signal's end).
pub fn prominence(x: &[f64], p: usize) -> f64 {
    let base = |range: &mut dyn Iterator<Item = usize>| {
        let mut low = x[p];
        for i in range {
            if x[i] > x[p] {
                break;
            }
            low = low.min(x[i]);
        }
        low
    };
    let left = base(&mut (0..p).rev());
    let right = base(&mut (p + 1..x.len()));
    x[p] - left.max(right)
}

/// Indices of the peaks of `x` (stamped by `stamps_ns`) that reach `min_height`, stand at least
/// `min_distance_s` from a higher kept peak, and have at least `min_prominence`: the rules of
/// `scipy.signal.find_peaks(x, height, distance, prominence)` in its order, with the distance in
/// time rather than in samples.
pub fn find_peaks(
    stamps_ns: &[u64],
    x: &[f64],
    min_height: f64,
    min_prominence: f64,
    min_distance_s: f64,
) -> Vec<usize> {
    let peaks: Vec<usize> = local_maxima(x).into_iter().filter(|&p| x[p] >= min_height).collect();
    let min_gap_ns = (min_distance_s * 1e9).round() as u64;
    let mut keep = vec![true; peaks.len()];
    // Highest first (ties: the later one first, as a stable argsort walked from its end).
    let mut order: Vec<usize> = (0..peaks.len()).collect();
    order.sort_by(|&a, &b| x[peaks[a]].total_cmp(&x[peaks[b]]));
    for &k in order.iter().rev() {
        if !keep[k] {
            continue;
        }
        let t = stamps_ns[peaks[k]];
        for j in (0..k).rev() {
            if t.abs_diff(stamps_ns[peaks[j]]) >= min_gap_ns {
                break;
            }
            keep[j] = false;
        }
        for j in k + 1..peaks.len() {
            if stamps_ns[peaks[j]].abs_diff(t) >= min_gap_ns {
                break;
            }
            keep[j] = false;
        }
    }
    peaks
        .into_iter()
        .zip(keep)
        .filter(|&(p, k)| k && prominence(x, p) >= min_prominence)
        .map(|(p, _)| p)
        .collect()
}

/// `SensorManager.getOrientation(getRotationMatrixFromVector(q))[0]`: the azimuth, radians
/// clockwise from north in (−π, π], `atan2(R[1], R[4])` of the row-major rotation matrix.
pub fn get_orientation_azimuth_rad(quat_xyzw: [f64; 4]) -> f64 {
    let [q1, q2, q3, q0] = quat_xyzw;
    let r1 = 2.0 * q1 * q2 - 2.0 * q3 * q0;
    let r4 = 1.0 - 2.0 * q1 * q1 - 2.0 * q3 * q3;
    r1.atan2(r4)
}

fn azimuth_at(rot: &[RotationSample], stamp_ns: u64) -> Option<f64> {
    let k = rot.partition_point(|r| r.stamp_ns <= stamp_ns);
    rot.get(k.checked_sub(1)?)
        .map(|r| get_orientation_azimuth_rad(r.quat_xyzw))
}

/// Every step the plain method finds in the trace (before the first waypoint too), with
/// Weinberg constant `weinberg_k`. A peak before the first rotation-vector sample has no heading
/// and is left out.
pub fn plain_steps(trace: &Xyz10Trace, weinberg_k: f64) -> Vec<PlainStep> {
    let stamps: Vec<u64> = trace.accel.iter().map(|a| a.stamp_ns).collect();
    let mag: Vec<f64> = trace
        .accel
        .iter()
        .map(|a| a.accel_mps2.iter().map(|v| v * v).sum::<f64>().sqrt())
        .collect();
    let smooth = moving_average(&stamps, &mag, SMOOTHING_S);
    let peaks = find_peaks(
        &stamps,
        &smooth,
        GRAVITY_MPS2 + MIN_HEIGHT_ABOVE_G_MPS2,
        MIN_PROMINENCE_MPS2,
        MIN_PEAK_DISTANCE_S,
    );
    let mut steps = Vec::with_capacity(peaks.len());
    let mut from = 0;
    for p in peaks {
        let window = &smooth[from..=p];
        from = p;
        let (lo, hi) = window.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
        let Some(azimuth_rad) = azimuth_at(&trace.rotation, stamps[p]) else {
            continue;
        };
        steps.push(PlainStep {
            stamp_ns: stamps[p],
            length_m: weinberg_step_length_m(weinberg_k, hi, lo),
            azimuth_rad,
        });
    }
    steps
}

/// The plain method's track from the first waypoint (one point per step at its peak) and the
/// number of steps taken from there; `None` without a waypoint.
pub fn plain_dead_reckoning(trace: &Xyz10Trace, weinberg_k: f64) -> Option<(Track, usize)> {
    let start = trace.waypoints.first()?;
    let mut pos = start.pos_m;
    let mut track = vec![(start.stamp_ns, pos)];
    for s in plain_steps(trace, weinberg_k)
        .into_iter()
        .filter(|s| s.stamp_ns >= start.stamp_ns)
    {
        let (east, north) = s.azimuth_rad.sin_cos();
        pos = [pos[0] + s.length_m * east, pos[1] + s.length_m * north];
        track.push((s.stamp_ns, pos));
    }
    let steps = track.len() - 1;
    Some((track, steps))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::xyz10::Waypoint;
    use coloc_types::AccelSample;
    use std::f64::consts::{FRAC_PI_2, PI};

    const MS: u64 = 1_000_000;

    #[test]
    fn moving_average_is_centred_in_time() {
        let t: Vec<u64> = (0..5).map(|i| i * 100 * MS).collect();
        let v = [0.0, 0.0, 3.0, 0.0, 0.0];
        // ±0.1 s: three samples inside, two at the ends.
        assert_eq!(moving_average(&t, &v, 0.2), vec![0.0, 1.0, 1.0, 1.0, 0.0]);
        assert_eq!(moving_average(&t, &v, 0.0), v.to_vec());
    }

    #[test]
    fn peaks_follow_height_distance_and_prominence() {
        // 10 ms samples.
        let x = [
            0.0, 5.0, 0.0, // 1: a clear peak
            0.0, 0.0, 4.0, 3.9, 4.5, 0.0, // 5 and 7 are 20 ms apart: only the higher (7) stays
            0.0, 0.5, 0.2, // 10: below the height
            2.0, 2.0, 2.0, 0.0, // 12–14: a plateau, counted at its middle (13)
            9.0, 8.5, 9.0, 0.0, // 16 and 18 tie in height 20 ms apart: one survives
        ];
        let t: Vec<u64> = (0..x.len() as u64).map(|i| i * 10 * MS).collect();
        assert_eq!(find_peaks(&t, &x, 1.0, 0.0, 0.0), vec![1, 5, 7, 13, 16, 18]);
        assert_eq!(find_peaks(&t, &x, 1.0, 0.0, 0.025), vec![1, 7, 13, 18]);
        // Prominence: 5 sits on the shoulder of the higher 7 (base 3.9 on its right); 7 reaches
        // down to 0 on both sides; an equal neighbour (16 and 18) does not bound a peak's base.
        assert!((prominence(&x, 5) - 0.1).abs() < 1e-12);
        assert!((prominence(&x, 7) - 4.5).abs() < 1e-12);
        assert!((prominence(&x, 13) - 2.0).abs() < 1e-12);
        assert!((prominence(&x, 16) - 9.0).abs() < 1e-12);
        assert_eq!(find_peaks(&t, &x, 1.0, 1.0, 0.0), vec![1, 7, 13, 16, 18]);
        assert_eq!(find_peaks(&t, &x, 1.0, 4.2, 0.0), vec![1, 7, 16, 18]);
    }

    /// A walk of `n` bounces of `amp` about g, one every `period_s`, sampled at 50 Hz.
    fn bounces(n: usize, period_s: f64, amp: f64) -> Vec<AccelSample> {
        let dt = 0.02;
        let total = (1.0 + n as f64 * period_s + 1.0) / dt;
        (0..total as u64)
            .map(|i| {
                let t = i as f64 * dt;
                let walking = (1.0..1.0 + n as f64 * period_s).contains(&t);
                // A bounce peaking at the middle of each period.
                let phase = 2.0 * PI * (t - 1.0) / period_s - FRAC_PI_2;
                let v = GRAVITY_MPS2 + if walking { amp * phase.sin() } else { 0.0 };
                AccelSample {
                    stamp_ns: i * 20 * MS,
                    accel_mps2: [0.0, 0.6 * v, 0.8 * v],
                }
            })
            .collect()
    }

    #[test]
    fn counts_known_steps_and_measures_their_swing() {
        // Bounces of ±3 m/s² every 0.5 s, phone facing east.
        let accel = bounces(20, 0.5, 3.0);
        let rotation = accel
            .iter()
            .map(|a| RotationSample {
                stamp_ns: a.stamp_ns,
                // −90° about z: the top edge points east.
                quat_xyzw: [0.0, 0.0, -(PI / 4.0).sin(), (PI / 4.0).cos()],
            })
            .collect();
        let trace = Xyz10Trace {
            accel,
            rotation,
            waypoints: vec![Waypoint {
                stamp_ns: 0,
                pos_m: [10.0, 20.0],
                line: 1,
            }],
            ..Xyz10Trace::default()
        };
        let steps = plain_steps(&trace, 0.45);
        assert_eq!(steps.len(), 20);
        for (i, s) in steps.iter().enumerate() {
            let expected_ms = 1000 + 250 + 500 * i as u64;
            assert!(
                s.stamp_ns.abs_diff(expected_ms * MS) <= 20 * MS,
                "step {i} at {}",
                s.stamp_ns
            );
            assert!((s.azimuth_rad - FRAC_PI_2).abs() < 1e-9);
        }
        // The 0.25 s average (13 samples at 50 Hz) of a 0.5 s sine keeps this much of its swing
        // (about 0.61); Weinberg then sees the swing of the smoothed signal.
        let kept = (-6..=6)
            .map(|k| (2.0 * PI * f64::from(k) * 0.02 / 0.5).cos())
            .sum::<f64>()
            / 13.0;
        let l = steps[5].length_m;
        assert!((l - 0.45 * (6.0 * kept).powf(0.25)).abs() < 1e-3, "{l}, kept {kept}");
        let (track, n) = plain_dead_reckoning(&trace, 0.45).expect("a waypoint");
        assert_eq!(n, 20);
        let end = track.last().expect("steps").1;
        let walked: f64 = steps.iter().map(|s| s.length_m).sum();
        assert!(
            (end[0] - 10.0 - walked).abs() < 1e-9 && (end[1] - 20.0).abs() < 1e-9,
            "{end:?}"
        );
    }

    #[test]
    fn quiet_or_small_bounces_are_no_steps() {
        let trace = |amp: f64| Xyz10Trace {
            rotation: vec![RotationSample {
                stamp_ns: 0,
                quat_xyzw: [0.0, 0.0, 0.0, 1.0],
            }],
            accel: bounces(10, 0.5, amp),
            ..Xyz10Trace::default()
        };
        assert_eq!(plain_steps(&trace(0.0), 0.45).len(), 0);
        // ±0.8 m/s² smoothed stays below g + 0.8.
        assert_eq!(plain_steps(&trace(0.8), 0.45).len(), 0);
        assert_eq!(plain_steps(&trace(2.0), 0.45).len(), 10);
    }

    #[test]
    fn azimuth_follows_get_orientation() {
        let about_z = |deg: f64| {
            let h = deg.to_radians() / 2.0;
            [0.0, 0.0, h.sin(), h.cos()]
        };
        assert_eq!(get_orientation_azimuth_rad([0.0, 0.0, 0.0, 1.0]), 0.0);
        // +90° about the up axis (counter-clockwise seen from above): the top edge points west,
        // and getOrientation's azimuth is clockwise from north, so −90°.
        assert!((get_orientation_azimuth_rad(about_z(90.0)) + FRAC_PI_2).abs() < 1e-12);
        assert!((get_orientation_azimuth_rad(about_z(-90.0)) - FRAC_PI_2).abs() < 1e-12);
        assert!((get_orientation_azimuth_rad(about_z(180.0)).abs() - PI).abs() < 1e-12);
        // Any orientation: coloc's reader yaw (counter-clockwise from east) is the same heading.
        let (s, c) = (0.3f64.sin(), 0.3f64.cos());
        let tilted = [
            s * (PI / 8.0).cos(),
            s * (PI / 8.0).sin(),
            c * (PI / 8.0).sin(),
            c * (PI / 8.0).cos(),
        ];
        let yaw = RotationSample {
            stamp_ns: 0,
            quat_xyzw: tilted,
        }
        .yaw_rad();
        assert!((FRAC_PI_2 - get_orientation_azimuth_rad(tilted) - yaw).abs() < 1e-12);
    }
}
