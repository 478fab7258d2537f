//! One real walk of each data set end to end, read from `$COLOC_DATASETS` (the folder holding
//! `xyz10_site1_F1/` and `rtt_two_phones/`). Skipped, saying so, when the variable is unset.
//! The bands are generous margins around what `coloc-sim eval` measured (see the report in the
//! README's "Real data" section): they catch a broken reader, frame or filter, not a 10 % drift.

use coloc_agent::Variant;
use coloc_agent::geometry::dist_m;
use coloc_sim::datasets::baselines::{
    calibrate_phone, rtt_multilateration, score_at_waypoints, weighted_centroid, xyz10_dead_reckoning,
};
use coloc_sim::datasets::rtt_two_phones;
use coloc_sim::eval::{HeadingSource, load_xyz10, rtt_map, rtt_rss_filter, xyz10_filter_track};
use coloc_sim::metrics::error_stats;
use std::path::PathBuf;
use std::sync::Arc;

fn datasets() -> Option<PathBuf> {
    match std::env::var_os("COLOC_DATASETS") {
        Some(p) if !p.is_empty() => Some(PathBuf::from(p)),
        _ => {
            println!("skipped: COLOC_DATASETS not set");
            None
        }
    }
}

#[test]
fn xyz10_walk_end_to_end() {
    let Some(root) = datasets() else { return };
    let (plan, traces) = load_xyz10(&root.join("xyz10_site1_F1")).expect("xyz10 reads");
    assert_eq!(traces.len(), 3);
    assert!(plan.walls_m.len() > 1000, "{} walls", plan.walls_m.len());
    let (_, trace) = traces
        .iter()
        .find(|(n, _)| n == "5dda02189191710006b57110")
        .expect("the 42 s walk");
    assert_eq!(trace.waypoints.len(), 7);
    assert!(trace.accel.len() > 2000 && trace.rotation.len() == trace.accel.len());
    assert!(trace.skipped.get("TYPE_WIFI") > 1000, "{:?}", trace.skipped);
    assert!(trace.waypoints.iter().all(|w| plan.walkable(w.pos_m)));

    let (dr, steps) = xyz10_dead_reckoning(trace, 0.45).expect("start");
    assert!((50..80).contains(&steps), "{steps} steps over 41 m");
    let dr_err = error_stats(&score_at_waypoints(trace, &dr));
    assert_eq!(dr_err.samples, 6);
    // Measured 3.43 / 4.96 m.
    assert!(dr_err.p50_m > 1.5 && dr_err.p50_m < 6.0, "{dr_err:?}");

    let map = Arc::new(plan.floor_map(2.0).expect("map"));
    let mut p50s = Vec::new();
    for seed in 1..=2 {
        let track =
            xyz10_filter_track(trace, &map, Variant::PdrMap, HeadingSource::RotationVector, seed).expect("runs");
        let e = error_stats(&score_at_waypoints(trace, &track));
        assert!(e.p90_m.is_finite() && e.samples == 6, "{e:?}");
        p50s.push(e.p50_m);
    }
    // Measured 1.69 / 2.33 m (median of 5 seeds).
    let best = p50s.iter().copied().fold(f64::INFINITY, f64::min);
    assert!(best < 3.5, "pdr-map p50 per seed {p50s:?}");
}

#[test]
fn rtt_two_phones_walk_end_to_end() {
    let Some(root) = datasets() else { return };
    let lab = root.join("rtt_two_phones").join("Laboratory");
    let aps = rtt_two_phones::load_aps(&lab).expect("AP table");
    assert_eq!(aps.len(), 6, "AP3/AP4 are 0,0 = unused: {aps:?}");
    let c1 = rtt_two_phones::load_walk(&lab, 1).expect("circle 1");
    let c2 = rtt_two_phones::load_walk(&lab, 2).expect("circle 2");
    assert_eq!((c2.m1.scans.len(), c2.m2.scans.len()), (1327, 687));
    assert_eq!(c2.m2.user, Some(2));
    let al = c2.alignment.expect("Laboratory logs have real_distance");
    assert!(al.rms_m < 0.05 && al.offset_ms.abs() <= 1000.0, "{al:?}");

    let cal = calibrate_phone(&c1.m2).expect("fit on circle 1");
    assert!((1.5..3.5).contains(&cal.rss.model.exponent), "{cal:?}");
    assert!((1.0..4.0).contains(&cal.rtt_bias_m), "{cal:?}");

    let scans = c2.m2.fresh_scans();
    let err = |f: &dyn Fn(&rtt_two_phones::PhoneScan) -> Option<[f64; 2]>| {
        let e: Vec<f64> = scans
            .iter()
            .filter_map(|s| f(s).map(|p| dist_m(p, s.truth_m)))
            .collect();
        error_stats(&e)
    };
    let rtt = err(&|s| rtt_multilateration(s, &aps, cal.rtt_bias_m));
    // Measured 1.32 m (with fixes clamped to the area; unclamped here, so only the median).
    assert!(rtt.p50_m < 2.0, "{rtt:?}");
    let wc = err(&|s| weighted_centroid(s, &aps, &cal.rss.model));
    assert!(wc.p50_m < 3.0, "{wc:?}");

    let map = rtt_map(&aps, &[&c1, &c2]).expect("bounds");
    let pts = rtt_rss_filter(&c2.m2, &aps, cal.rss.model, &map, 0.1, 1).expect("runs");
    let e = error_stats(&pts.iter().map(|p| dist_m(p.1, p.2)).collect::<Vec<_>>());
    assert_eq!(e.samples, 687);
    // Measured 1.42 / 2.29 m (median of 5 seeds).
    assert!(e.p50_m < 2.8 && e.p90_m < 5.0, "{e:?}");
}
