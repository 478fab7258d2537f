//! One real walk of each data set end to end, read from `$COLOC_DATASETS` (the folder holding
//! `xyz10_site1_F1/`, `rtt_two_phones/`, `uji_ble_db/` and `ble_phone_to_phone_static/`), and the
//! path-loss calibrations from the two static sets. Skipped, saying so, when the variable is unset.
//! The bands are generous margins around what `coloc-sim eval` measured (see the report in the
//! README's "Real data" section): they catch a broken reader, frame or filter, not a 10 % drift.

use coloc_datasets::baselines::{
    calibrate_phone, plain_dead_reckoning, rtt_multilateration, score_at_waypoints, weighted_centroid,
    xyz10_dead_reckoning,
};
use coloc_datasets::calibration::{self, FitRow};
use coloc_datasets::eval::{
    HeadingSource, PairSetup, RttTuning, calibrate_peer, load_xyz10, open_map, peer_readings, rtt_map,
    rtt_pair_filters, rtt_rss_filter, xyz10_filter_track,
};
use coloc_datasets::rtt_two_phones;
use coloc_filter::{Variant, dist_m};
use coloc_lab::metrics::error_stats;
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
    // Measured 2.10 / 3.09 m (61 steps; 2.13 / 3.16 m with steps stamped half a window late;
    // 3.43 / 4.96 m and 64 steps with the detector's default
    // 0.1 s smoothing).
    assert!(dr_err.p50_m > 1.0 && dr_err.p50_m < 4.0, "{dr_err:?}");

    // Issue 13's plain method: measured 62 steps, 2.47 / 3.53 m (the issue says 2.5 m).
    let (plain, plain_steps) = plain_dead_reckoning(trace, 0.45).expect("start");
    assert!(
        plain_steps.abs_diff(steps) <= 3,
        "{plain_steps} plain steps, {steps} coloc steps"
    );
    let plain_err = error_stats(&score_at_waypoints(trace, &plain));
    assert!(plain_err.p50_m > 1.0 && plain_err.p50_m < 4.0, "{plain_err:?}");

    let map = Arc::new(plan.floor_map(2.0).expect("map"));
    let mut p50s = Vec::new();
    for seed in 1..=2 {
        let track =
            xyz10_filter_track(trace, &map, Variant::PdrMap, HeadingSource::RotationVector, seed).expect("runs");
        let e = error_stats(&score_at_waypoints(trace, &track));
        assert!(e.p90_m.is_finite() && e.samples == 6, "{e:?}");
        p50s.push(e.p50_m);
    }
    // Measured 0.81 / 1.66 m (median of 5 seeds).
    let best = p50s.iter().copied().fold(f64::INFINITY, f64::min);
    assert!(best < 3.5, "pdr-map p50 per seed {p50s:?}");

    // PDR alone must not lose what its own dead reckoning knows: seed 1 was 4.64 m against the
    // dead reckoning's 2.13 m when the start was a pseudo-anchor heard by a uniform draw.
    let open = Arc::new(open_map(&plan.bounds_m).expect("open map"));
    for seed in 1..=2 {
        let track = xyz10_filter_track(trace, &open, Variant::Pdr, HeadingSource::RotationVector, seed).expect("runs");
        let e = error_stats(&score_at_waypoints(trace, &track));
        assert!(
            e.p50_m <= 2.0 * dr_err.p50_m,
            "seed {seed}: pdr {e:?}, dead reckoning {dr_err:?}"
        );
    }
}

#[test]
fn rtt_two_phones_walk_end_to_end() {
    let Some(root) = datasets() else { return };
    let lab = root.join("rtt_two_phones").join("Laboratory");
    let table = rtt_two_phones::load_ap_table(&lab).expect("AP table");
    assert_eq!(table.aps.len(), 8);
    let c1 = rtt_two_phones::load_walk(&lab, 1).expect("circle 1");
    let c2 = rtt_two_phones::load_walk(&lab, 2).expect("circle 2");
    let sel = rtt_two_phones::select_aps(&table, &[&c1.m1, &c1.m2, &c2.m1, &c2.m2], &lab).expect("APs");
    let aps = sel.used;
    assert_eq!(aps.len(), 6, "AP3/AP4 (at 0,0) are never heard: {:?}", sel.dropped);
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
    let pts = rtt_rss_filter(&c2.m2, &aps, cal.rss.model, None, &map, RttTuning::random_walk(0.1), 1).expect("runs");
    let e = error_stats(&pts.iter().map(|p| dist_m(p.1, p.2)).collect::<Vec<_>>());
    assert_eq!(e.samples, 687);
    // Measured 1.42 / 2.29 m (median of 5 seeds).
    assert!(e.p50_m < 2.8 && e.p90_m < 5.0, "{e:?}");

    // With the RTT ranges too (the error model fitted on circle 1: a Gaussian core plus an
    // exponential NLOS excess, measured 0.49 m, σ 0.7 m, excess mean 2.25 m).
    let ranging = cal.rtt_model;
    assert!(
        ranging.nlos_mean_m > 1.0 && ranging.bias_m < cal.rtt_bias_m,
        "{ranging:?}"
    );
    let pts = rtt_rss_filter(
        &c2.m2,
        &aps,
        cal.rss.model,
        Some(ranging),
        &map,
        RttTuning::random_walk(0.4),
        1,
    )
    .expect("runs");
    let e = error_stats(&pts.iter().map(|p| dist_m(p.1, p.2)).collect::<Vec<_>>());
    // The bar for filters that use RTT is a 1.3 m median; measured 1.04 / 1.71 m on this
    // walk in `coloc-sim eval` (5 seeds, the motion it chooses on circle 1).
    assert!(e.p50_m < 1.3 && e.p90_m < 2.5, "{e:?}");
}

fn fit<'a>(fits: &'a [FitRow], name: &str) -> &'a FitRow {
    fits.iter()
        .find(|f| f.name == name)
        .unwrap_or_else(|| panic!("no fit `{name}`"))
}

#[test]
fn path_loss_from_the_static_sets() {
    let Some(root) = datasets() else { return };
    let uji = calibration::calibrate_uji(&root.join("uji_ble_db")).expect("uji_ble_db reads and fits");
    assert_eq!(uji.fits.len(), 3);
    // Measured: lib P0 -59.8 dBm, n 2.67, sigma 9.6 dB (25419 pairs); geo -60.6, 1.69, 7.7 (19808).
    let lib = fit(&uji.fits, "lib");
    assert_eq!((lib.pairs, lib.near_field_pairs), (25419, 0));
    assert!((2.2..3.2).contains(&lib.model.exponent), "{lib:?}");
    assert!((-64.0..-56.0).contains(&lib.model.p0_dbm), "{lib:?}");
    assert!((7.0..12.0).contains(&lib.model.sigma_db), "{lib:?}");
    let geo = fit(&uji.fits, "geo");
    assert!((1.2..2.2).contains(&geo.model.exponent), "{geo:?}");
    assert!(lib.residual_mean_db.abs() < 1e-6 && lib.residual_max_abs_db > lib.model.sigma_db);
    // The RSS columns follow the deployment's rows (measured 22 of 24 and 22 of 22 columns).
    for (zone, min) in [("lib", 20), ("geo", 20)] {
        let m = uji.notes[zone]["column_order_check"]["columns_matching"]
            .as_u64()
            .expect("a count");
        assert!(m >= min, "{zone}: {m} columns match");
    }

    let p2p = calibration::calibrate_p2p(&root.join("ble_phone_to_phone_static")).expect("p2p reads and fits");
    assert_eq!(p2p.fits.len(), 7, "six carry positions and all");
    let all = fit(&p2p.fits, "all");
    // Measured: P0 -83.8 dBm, n 1.34, sigma 10.6 dB over 105535 pairs (18183 closer than 0.5 m).
    assert_eq!(all.pairs + all.near_field_pairs, 123_718);
    assert!((0.8..2.0).contains(&all.model.exponent), "{all:?}");
    assert!((9.0..12.5).contains(&all.model.sigma_db), "{all:?}");
    assert_eq!(all.by_distance.len(), 13, "0.2 … 2.0 m, 3, 4, 5 m");
    let hh = fit(&p2p.fits, "hand-hand");
    // Hand-to-hand has the clearest distance law (n 1.96); pocket-backpack none (n -0.25).
    assert!((1.5..2.5).contains(&hh.model.exponent), "{hh:?}");
    assert!(fit(&p2p.fits, "pocket-backpack").model.exponent < 0.5);
}

#[test]
fn rtt_two_phones_cooperative_walk() {
    let Some(root) = datasets() else { return };
    let lab = root.join("rtt_two_phones").join("Laboratory");
    let table = rtt_two_phones::load_ap_table(&lab).expect("AP table");
    let c1 = rtt_two_phones::load_walk(&lab, 1).expect("circle 1");
    let c5 = rtt_two_phones::load_walk(&lab, 5).expect("circle 5");
    let aps = rtt_two_phones::select_aps(&table, &[&c1.m1, &c1.m2, &c5.m1, &c5.m2], &lab)
        .expect("APs")
        .used;
    let cal = [
        calibrate_phone(&c1.m1).expect("M1 on circle 1"),
        calibrate_phone(&c1.m2).expect("M2 on circle 1"),
    ];
    let exponent = (cal[0].rss.model.exponent + cal[1].rss.model.exponent) / 2.0;
    let c1_peer = peer_readings(&c1);
    assert_eq!(c1_peer.len(), 278);
    let peer = calibrate_peer(&c1_peer, exponent).expect("peer fit");
    // Measured: P0 -54.7 dBm at n 2.28 (held), sigma 3.9 dB, 4.83-5.05 m.
    assert!(peer.dist_min_m > 4.8 && peer.dist_max_m < 5.1, "{peer:?}");
    assert!((-60.0..-50.0).contains(&peer.model.p0_dbm), "{peer:?}");
    assert!((2.5..5.5).contains(&peer.model.sigma_db), "{peer:?}");

    let readings = peer_readings(&c5);
    assert_eq!(readings.len(), 493);
    let map = rtt_map(&aps, &[&c1, &c5]).expect("bounds");
    // The random-walk sigmas `coloc-sim eval` chooses on circle 1 (M1 1.0, M2 0.1 m/sqrt s).
    let base = PairSetup {
        aps: &aps,
        models: [cal[0].rss.model, cal[1].rss.model],
        motion: [RttTuning::random_walk(1.0), RttTuning::random_walk(0.1)],
        map: &map,
        ranging: None,
        peer: None,
    };
    let individual = rtt_pair_filters(&c5, &base, 1).expect("runs");
    let coop_setup = PairSetup {
        peer: Some((peer.model, &readings)),
        ..base
    };
    let cooperative = rtt_pair_filters(&c5, &coop_setup, 1).expect("runs");
    for side in &cooperative.phones {
        assert!(side.peer_updates >= 490 && side.unused_readings <= 1, "{side:?}");
    }
    assert!(individual.phones.iter().all(|s| s.peer_updates == 0));
    let stats = |r: &coloc_datasets::eval::PairRun, i: usize| {
        error_stats(&r.phones[i].points.iter().map(|p| dist_m(p.1, p.2)).collect::<Vec<_>>())
    };
    let (ind_m2, coop_m2) = (stats(&individual, 1), stats(&cooperative, 1));
    assert_eq!((ind_m2.samples, coop_m2.samples), (784, 784));
    // Measured (5 seeds): M2 individual 2.17 / 3.35 m, cooperative 1.21 / 2.19 m; M1 3.03 / 6.17
    // and 2.76 / 5.03 m.
    assert!(ind_m2.p50_m > 1.6 && ind_m2.p50_m < 2.8, "{ind_m2:?}");
    assert!(
        coop_m2.p50_m < ind_m2.p50_m - 0.3,
        "individual {ind_m2:?}, cooperative {coop_m2:?}"
    );
    let (ind_m1, coop_m1) = (stats(&individual, 0), stats(&cooperative, 0));
    assert!(
        coop_m1.p50_m < ind_m1.p50_m + 0.1,
        "individual {ind_m1:?}, cooperative {coop_m1:?}"
    );
    // The individual estimates sit too far apart (measured 8.1 m against 5.1 m, median over the
    // ticks); cooperating pulls them together (measured 4.2 m: the circle-1 peer model, 6 dB
    // weaker than circle 5's readings, says the peer is closer than it is).
    let (ind_sep, truth) = individual.median_separation_m();
    let (coop_sep, _) = cooperative.median_separation_m();
    assert!(ind_sep > truth + 1.0, "individual {ind_sep} m, true {truth} m");
    assert!(
        (coop_sep - truth).abs() < (ind_sep - truth).abs() - 1.0,
        "cooperative {coop_sep} m, individual {ind_sep} m, true {truth} m"
    );
}

/// The xyz10 reader on a trimmed copy of the real layout: the first 40 s of one walk with its
/// floor plan is evaluated; the same copy with a line cut short, a waypoint off the floor, a
/// stamp that runs backwards or its second half missing is refused in one line naming the file
/// (and the line).
#[test]
fn xyz10_trimmed_copy_runs_and_a_truncated_line_is_refused() {
    let Some(root) = datasets() else { return };
    let src = root.join("xyz10_site1_F1");
    let dir = std::env::temp_dir().join(format!("coloc-xyz10-trim-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("path_data_files")).expect("dir");
    std::fs::copy(src.join("geojson_map.json"), dir.join("geojson_map.json")).expect("plan");
    let name = "5dda02189191710006b57110.txt";
    let text = std::fs::read_to_string(src.join("path_data_files").join(name)).expect("trace");
    let t0: Option<u64> = text.lines().find_map(|l| l.split('\t').next()?.parse().ok());
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| {
            let t: Option<u64> = l.split('\t').next().and_then(|t| t.parse().ok());
            t.is_none_or(|t| t <= t0.unwrap_or(0) + 40_000)
        })
        .collect();
    let trace = dir.join("path_data_files").join(name);
    std::fs::write(&trace, kept.join("\n")).expect("trimmed");
    let opts = coloc_datasets::EvalOptions {
        dataset: coloc_datasets::Dataset::Xyz10,
        path: dir.clone(),
        seed: 1,
        runs: 1,
        calibrate_on: None,
        logs: Vec::new(),
    };
    let report = coloc_datasets::eval::run(&opts).expect("the trimmed walk evaluates");
    let pooled = report
        .summary
        .rows
        .iter()
        .find(|r| r.walk == "all" && r.method == "pdr-map (rv)")
        .expect("pdr-map row");
    assert!(pooled.samples >= 3 && pooled.p50_m.is_finite(), "{pooled:?}");
    // Cut an accelerometer line after its second value.
    let at = kept
        .iter()
        .position(|l| l.contains("TYPE_ACCELEROMETER\t"))
        .expect("an ACCE line");
    let mut broken: Vec<String> = kept.iter().map(|l| l.to_string()).collect();
    broken[at] = broken[at].split('\t').take(4).collect::<Vec<_>>().join("\t");
    let refused = |lines: &[String]| {
        std::fs::write(&trace, lines.join("\n")).expect("broken");
        let err = coloc_datasets::eval::run(&opts).expect_err("refused");
        let mut msg = err.to_string();
        let mut src_err = std::error::Error::source(&err);
        while let Some(e) = src_err {
            msg.push_str(&format!(": {e}"));
            src_err = e.source();
        }
        assert!(!msg.contains('\n'), "{msg}");
        msg
    };
    let msg = refused(&broken);
    assert!(msg.contains(&format!("{name}:{}:", at + 1)), "{msg}");
    // A waypoint far off the floor, one stamped 2147483647 ms (before the walk), and the walk
    // cut halfway: each refused at its line.
    let wp = kept
        .iter()
        .rposition(|l| l.contains("TYPE_WAYPOINT\t"))
        .expect("a waypoint");
    let fields: Vec<&str> = kept[wp].split('\t').collect();
    let mut off: Vec<String> = kept.iter().map(|l| l.to_string()).collect();
    off[wp] = format!("{}\tTYPE_WAYPOINT\t1e300\t{}", fields[0], fields[3]);
    let msg = refused(&off);
    assert!(
        msg.contains(&format!("{name}:{}: waypoint (1e300,", wp + 1)) && msg.contains("off the floor"),
        "{msg}"
    );
    let mut early = off.clone();
    early[wp] = format!("2147483647\tTYPE_WAYPOINT\t{}\t{}", fields[2], fields[3]);
    let msg = refused(&early);
    assert!(
        msg.contains(&format!("{name}:{}:", wp + 1)) && msg.contains("runs backwards"),
        "{msg}"
    );
    let half: Vec<String> = kept[..kept.len() / 2].iter().map(|l| l.to_string()).collect();
    let msg = refused(&half);
    assert!(msg.contains("cut short"), "{msg}");
    let _ = std::fs::remove_dir_all(&dir);
}
