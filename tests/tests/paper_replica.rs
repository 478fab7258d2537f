//! The paper's ordering and bands on `paper-replica` over 10 seeds (scenarios/README.md).

use coloc_agent::Variant;
use coloc_sim::experiment::{RunOptions, run};
use coloc_sim::scenario::Scenario;
use std::path::Path;

#[test]
fn individual_medians_follow_the_paper() {
    let sc = Scenario::load(Path::new("../scenarios/paper-replica.toml")).expect("valid");
    let out = std::env::temp_dir().join(format!("coloc-paper-replica-{}", std::process::id()));
    let jobs = std::thread::available_parallelism().map_or(1, |n| n.get());
    let opts = RunOptions {
        runs: 10,
        seed: 1,
        out: out.clone(),
        jobs,
        variants: Variant::ALL.to_vec(),
    };
    let report = run(&sc, &opts, &|| {}).expect("run");
    let _ = std::fs::remove_dir_all(&out);
    let p50 = |v: Variant| {
        let e = report
            .summary
            .results
            .iter()
            .find(|e| e.variant == v.name())
            .expect("every variant reported");
        assert_eq!(e.non_finite_estimates, 0, "{}: NaN estimates", e.variant);
        assert_eq!(e.samples, 10 * 4 * 705, "{}: one estimate per user and tick", e.variant);
        assert!(
            e.crlb_m.is_finite() && e.crlb_m > 0.0 && e.crlb_m < e.rmse_m,
            "{}: bound {} vs rmse {}",
            e.variant,
            e.crlb_m,
            e.rmse_m
        );
        e.p50_m
    };
    let [rss, raw, pdr, map] = Variant::ALL.map(p50);
    eprintln!("p50: rss {rss:.2}, pdr-raw {raw:.2}, pdr {pdr:.2}, pdr-map {map:.2}");
    assert!(
        rss > raw && raw > pdr && pdr > map,
        "ordering rss > pdr-raw > pdr > pdr-map broken: {rss:.2} {raw:.2} {pdr:.2} {map:.2}"
    );
    assert!((4.0..=8.0).contains(&rss), "rss median {rss:.2} m outside 4–8 m");
    assert!(
        (1.2..=2.5).contains(&map),
        "pdr-map median {map:.2} m outside 1.2–2.5 m"
    );
    let pdr = &report.summary.pdr;
    let ratio = pdr.steps_detected as f64 / pdr.steps_true as f64;
    assert!(
        (0.98..=1.02).contains(&ratio),
        "step detection on the simulated walks: {ratio:.4}"
    );
}
