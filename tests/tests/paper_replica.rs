//! The paper's table on `paper-replica` over 10 seeds (bands in scenarios/README.md): the
//! individual ordering and bands, and what cooperation must deliver.

use coloc_filter::Variant;
use coloc_lab::Mode;
use coloc_lab::ResultEntry;
use coloc_tests::{assert_decentralized_near_centralized, ten_seeds_every_mode};
use std::path::Path;

#[test]
fn the_paper_table_in_three_modes() {
    let report = ten_seeds_every_mode(Path::new("../scenarios/paper-replica.toml"));
    let entry = |m: Mode, v: Variant| -> &ResultEntry {
        let e = coloc_tests::entry(&report, m, v);
        assert_eq!(e.non_finite_estimates, 0, "{} {}: NaN estimates", e.mode, e.variant);
        assert_eq!(
            e.samples,
            10 * 4 * 705,
            "{} {}: one estimate per user and tick",
            e.mode,
            e.variant
        );
        // The bound counts the step-length error as white per step; the part of it that lasts
        // (a walker's stride against the configured K) is learnt by the filter's step-length
        // factor, so the RMSE may touch the bound (pdr-map: 2.424 against 2.425 m), not fall
        // far under it.
        assert!(
            e.crlb_m.is_finite() && e.crlb_m > 0.0 && e.crlb_m < 1.05 * e.rmse_m,
            "{} {}: bound {} vs rmse {}",
            e.mode,
            e.variant,
            e.crlb_m,
            e.rmse_m
        );
        e
    };
    let p50 = |m: Mode, v: Variant| entry(m, v).p50_m;

    // Individual: the paper's ordering (the two PDR variants may tie) and bands.
    let [rss, raw, pdr, map] = Variant::ALL.map(|v| p50(Mode::Individual, v));
    eprintln!("individual p50: rss {rss:.2}, pdr-raw {raw:.2}, pdr {pdr:.2}, pdr-map {map:.2}");
    assert!(
        rss > raw && rss > pdr && raw > map && pdr > map,
        "ordering rss > pdr-raw, pdr > pdr-map broken: {rss:.2} {raw:.2} {pdr:.2} {map:.2}"
    );
    // The paper measured 6.1 m; the densest-mode estimate took this unchanged world from 4.31
    // to 3.83 m, so the floor (a world far easier than the paper's) sits at 3 m.
    assert!((3.0..=8.0).contains(&rss), "rss median {rss:.2} m outside 3–8 m");
    // The paper measured 1.8 m; issue 12's filter (densest-mode estimate, lost-track
    // detection, a wider compass-bias prior) reached 1.15 m on the same world, so the band's
    // floor guards against a world far easier than the paper's, not against a better filter.
    assert!(
        (1.0..=2.5).contains(&map),
        "pdr-map median {map:.2} m outside 1.0–2.5 m"
    );
    let steps = &report.summary.pdr;
    let ratio = steps.steps_detected as f64 / steps.steps_true as f64;
    assert!(
        (0.98..=1.02).contains(&ratio),
        "step detection on the simulated walks: {ratio:.4}"
    );

    // Decentralized: never worse than alone, consistent, within its byte budget.
    for v in Variant::ALL {
        let (alone, dec) = (entry(Mode::Individual, v), entry(Mode::Decentralized, v));
        eprintln!(
            "{}: decentralized p50 {:.2} vs individual {:.2}, coverage90 {:.3}",
            v.name(),
            dec.p50_m,
            alone.p50_m,
            dec.coverage90
        );
        assert!(
            dec.p50_m <= alone.p50_m,
            "{}: cooperation made the median worse",
            v.name()
        );
        assert!(
            (0.80..=0.97).contains(&dec.coverage90),
            "{}: decentralized coverage90 {:.3}",
            v.name(),
            dec.coverage90
        );
        let mean = dec.summary_bytes_mean.expect("decentralized reports bytes");
        // The envelope's header and tag, ids and stamps, then 24 bytes per cluster, at most 8
        // clusters.
        let envelope = (coloc_proto::HEADER_LEN + coloc_proto::TAG_LEN) as f64;
        assert!(
            mean > envelope + 24.0 && mean <= envelope + 24.0 + 24.0 * 8.0,
            "{mean} bytes per summary"
        );
        assert!(dec.peer_updates > 0 && alone.peer_updates == 0 && alone.unused_readings > 0);
    }
    // Centralized (per-user resampling, one particle set per user as the agents have): never
    // worse than alone either.
    for v in Variant::ALL {
        let (alone, c) = (entry(Mode::Individual, v), entry(Mode::Centralized, v));
        eprintln!(
            "{}: centralized p50 {:.2}, coverage90 {:.3}",
            v.name(),
            c.p50_m,
            c.coverage90
        );
        assert!(c.p50_m <= alone.p50_m, "{}: centralized worse than alone", v.name());
        assert_decentralized_near_centralized(&report, v);
        assert!(c.peer_updates > 0 && c.particles_total == alone.particles_total);
    }
}
