//! Encode/decode cost per message kind, at realistic sizes: a belief summary of 8 clusters, a
//! sensor batch of 0.5 s at 50 Hz (25 accelerometer + 25 magnetometer samples) with 4 RFID
//! readings, an estimate with 3 clusters, a tick.
//!
//! `cargo bench -p coloc-proto --bench codec`

#![allow(clippy::unwrap_used)]

use std::hint::black_box;

use coloc_proto::{
    Control, EstimateReport, Header, Message, MessageKey, Origin, Sensors, SummaryRef, decode, encode_into, encoded_len,
};
use coloc_types::{
    AccelSample, BeliefSummary, Estimate, MagSample, RfidReading, SensorBatch, SummaryCluster, TagId, UserId,
};
use criterion::{Criterion, criterion_group, criterion_main};

fn cluster(i: u32) -> SummaryCluster {
    let f = i as f32;
    SummaryCluster {
        weight: 0.1 + 0.01 * f,
        mean_m: [12.3 + f, 4.56 - f],
        cov_m2: [0.81, -0.02 * f, 1.21],
    }
}

fn messages() -> Vec<(&'static str, Message)> {
    let t0 = 1_700_000_000_000_000_000u64;
    let batch = SensorBatch {
        stamp_ns: t0 + 500_000_000,
        accel: (0..25)
            .map(|i| AccelSample {
                stamp_ns: t0 + i * 20_000_000,
                accel_mps2: [0.12 * i as f64, -0.31, 9.81 + 0.5 * (i as f64).sin()],
            })
            .collect(),
        mag: (0..25)
            .map(|i| MagSample {
                stamp_ns: t0 + i * 20_000_000 + 7,
                mag_ut: [21.7, -3.52, 40.1 + 0.1 * i as f64],
            })
            .collect(),
        rfid: (0..4)
            .map(|i| RfidReading {
                stamp_ns: t0 + i * 120_000_000,
                tag: TagId(1000 + i as u32),
                rss_dbm: [Some(-61.0 - i as f64), if i % 2 == 0 { None } else { Some(-70.5) }],
            })
            .collect(),
        ranges: Vec::new(),
    };
    vec![
        (
            "sensors",
            Message::Sensors(Sensors {
                tick: 7,
                active: true,
                batch,
            }),
        ),
        (
            "belief",
            Message::Belief(BeliefSummary {
                user: UserId(3),
                tags: vec![TagId(104)],
                seq: 1234,
                stamp_ns: t0,
                clusters: (0..8).map(cluster).collect(),
            }),
        ),
        (
            "estimate",
            Message::Estimate(EstimateReport {
                estimate: Estimate {
                    user: UserId(3),
                    stamp_ns: t0,
                    position_m: [12.25, 4.5],
                    credible90_m: 3.5,
                    heading_rad: Some(0.5),
                    clusters: (0..3).map(cluster).collect(),
                },
                steps: 1,
                recoveries: 0,
                rejected_samples: 0,
                peer_updates: 2,
                unused_readings: 0,
                summary_bytes: 233,
                filter_ns: 812_000,
                peer_summaries: (1..3)
                    .map(|u| SummaryRef {
                        agent: UserId(u),
                        seq: 1233,
                        stamp_ns: t0,
                    })
                    .collect(),
            }),
        ),
        (
            "control",
            Message::Control(Control::Tick {
                stamp_ns: t0,
                tick: 4321,
            }),
        ),
    ]
}

fn bench(c: &mut Criterion) {
    let key = MessageKey::generate().unwrap();
    for (name, msg) in messages() {
        let header = Header::for_message(&msg, Origin::Agent(UserId(3)), 1234, 1_700_000_000_000_000_000);
        let mut buf = Vec::with_capacity(4096);
        encode_into(&header, &msg, &key, &mut buf).unwrap();
        eprintln!("{name}: {} bytes encoded", encoded_len(&msg).unwrap());
        c.bench_function(&format!("encode/{name}"), |b| {
            b.iter(|| {
                buf.clear();
                encode_into(black_box(&header), black_box(&msg), &key, &mut buf).unwrap();
                black_box(buf.len())
            })
        });
        let bytes = buf.clone();
        c.bench_function(&format!("decode/{name}"), |b| {
            b.iter(|| decode(black_box(&bytes), &key).unwrap())
        });
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(50).measurement_time(std::time::Duration::from_secs(2)).warm_up_time(std::time::Duration::from_millis(500));
    targets = bench
}
criterion_main!(benches);
