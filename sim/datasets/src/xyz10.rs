//! The `xyz10_site1_F1` traces (Indoor Location & Navigation 2020/21 sample data) and the floor plan
//! from its GeoJSON.
//!
//! A trace is tab-separated: `#` header lines, then `unix_ms<TAB>TYPE_*<TAB>values…`. Read:
//! `TYPE_ACCELEROMETER` (m/s²), `TYPE_MAGNETIC_FIELD` (µT), `TYPE_GYROSCOPE` (rad/s),
//! `TYPE_ROTATION_VECTOR` (x, y, z of the unit quaternion; w is recovered) and `TYPE_WAYPOINT`
//! (ground truth x, y in metres, floor frame). Every other type (WiFi, beacons, uncalibrated IMU,
//! …) is counted in [`Skipped`] by name.
//!
//! Floor plan: walls are every edge of the floor outline and of the 172 shop polygons; lon/lat
//! are mapped to the waypoint frame by `x = (lon − lon_min)·k·cos(lat_mid)`,
//! `y = (lat − lat_min)·k`, `k = π/180 · 6378137` m/deg, with `lon_min`, `lat_min` and
//! `lat_mid = (lat_min + lat_max)/2` over all coordinates of the file (the dataset README's
//! mapping; we take `lat_mid` as the midpoint of the range).
//!
//! **The positions of the iBeacons and WiFi APs heard in these traces are not given anywhere in
//! the dataset.** Nothing here invents them: the xyz10 evaluation uses the inertial sensors and
//! the map only.

use super::{ReadError, Skipped, parse_f64, parse_u64, read_text};
use coloc_types::{AccelSample, MagSample, P2};
use std::collections::HashMap;
use std::path::Path;

pub use coloc_agent::{FloorPlan, parse_floor_geojson, point_in_ring};

pub use super::getsensordata::GyroSample;

/// Android's rotation vector: the unit quaternion `(x, y, z, w)` from the phone frame to
/// East-North-Up.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RotationSample {
    pub stamp_ns: u64,
    pub quat_xyzw: [f64; 4],
}

impl RotationSample {
    /// Direction of the phone's +y axis (its top edge) projected on the floor, radians
    /// counter-clockwise from east (= +x of the waypoint frame, whose y is north).
    pub fn yaw_rad(&self) -> f64 {
        let [x, y, z, w] = self.quat_xyzw;
        // Second column of the rotation matrix: R·(0, 1, 0).
        let east = 2.0 * (x * y - w * z);
        let north = 1.0 - 2.0 * (x * x + z * z);
        north.atan2(east)
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Waypoint {
    pub stamp_ns: u64,
    pub pos_m: P2,
    /// The trace's line it was read from.
    pub line: usize,
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct Xyz10Trace {
    /// `startTime` from the header (Unix ms), if present.
    pub start_ms: Option<u64>,
    pub accel: Vec<AccelSample>,
    pub mag: Vec<MagSample>,
    pub gyro: Vec<GyroSample>,
    pub rotation: Vec<RotationSample>,
    pub waypoints: Vec<Waypoint>,
    pub skipped: Skipped,
}

impl Xyz10Trace {
    /// The accelerometer's mean sample rate (samples − 1 over the time they span); `None` with
    /// fewer than two samples or no time between them.
    pub fn accel_rate_hz(&self) -> Option<f64> {
        let (first, last) = (self.accel.first()?, self.accel.last()?);
        let span_s = last.stamp_ns.checked_sub(first.stamp_ns)? as f64 * 1e-9;
        (span_s > 0.0).then(|| (self.accel.len() - 1) as f64 / span_s)
    }
}

/// Reads one trace file. Stamps are Unix time in nanoseconds.
pub fn read_trace(path: &Path) -> Result<Xyz10Trace, ReadError> {
    parse_trace(&read_text(path)?, path)
}

/// Parses a trace. Besides each line's own form: each sensor's timestamps never run backwards
/// (the logger writes each stream in order, though the streams interleave out of order), and a
/// trace with a `startTime` header ends with its `endTime` one (without it, the file was cut).
pub fn parse_trace(text: &str, path: &Path) -> Result<Xyz10Trace, ReadError> {
    let mut tr = Xyz10Trace::default();
    let mut last: HashMap<&str, (u64, usize)> = HashMap::new();
    let (mut ended, mut lines) = (false, 0);
    for (i, raw) in text.lines().enumerate() {
        let line_no = i + 1;
        lines = line_no;
        let line = raw.trim_end_matches('\r');
        if line.trim().is_empty() {
            tr.skipped.blank += 1;
            continue;
        }
        if line.starts_with('#') {
            tr.skipped.comments += 1;
            let header = |key: &str| line.split('\t').find_map(|f| f.trim().strip_prefix(key).map(str::trim));
            if let Some(v) = header("startTime:") {
                tr.start_ms = v.parse().ok();
            }
            ended |= header("endTime:").is_some();
            continue;
        }
        let bad = |msg| ReadError::malformed(path, line_no, msg);
        let (ms, kind) = parse_line(line, line_no, &mut tr).map_err(bad)?;
        if let Some(&(prev, prev_line)) = last.get(kind)
            && ms < prev
        {
            return Err(bad(format!(
                "{kind} at {ms} ms runs backwards (line {prev_line} was at {prev} ms)"
            )));
        }
        last.insert(kind, (ms, line_no));
    }
    if tr.start_ms.is_some() && !ended {
        return Err(ReadError::malformed(
            path,
            lines,
            "no `endTime` header after the `startTime` one: the trace was cut short",
        ));
    }
    Ok(tr)
}

/// Parses one data line into `tr`; returns its timestamp (ms) and type.
fn parse_line<'l>(line: &'l str, line_no: usize, tr: &mut Xyz10Trace) -> Result<(u64, &'l str), String> {
    let f: Vec<&str> = line.split('\t').collect();
    if f.len() < 2 {
        return Err("expected `unix_ms<TAB>TYPE_…<TAB>values`".into());
    }
    let ms = parse_u64(f[0], "timestamp (ms)")?;
    let stamp_ns = ms
        .checked_mul(1_000_000)
        .ok_or_else(|| format!("timestamp {ms} ms is out of range"))?;
    let kind = f[1].trim();
    let vals = |n: usize, names: &[&str]| -> Result<Vec<f64>, String> {
        if f.len() < 2 + n {
            return Err(format!("{kind} has {} values, expected {n}", f.len() - 2));
        }
        (0..n).map(|k| parse_f64(f[2 + k], names[k])).collect()
    };
    match kind {
        "TYPE_ACCELEROMETER" => {
            let v = vals(3, &["x", "y", "z"])?;
            tr.accel.push(AccelSample {
                stamp_ns,
                accel_mps2: [v[0], v[1], v[2]],
            });
        }
        "TYPE_MAGNETIC_FIELD" => {
            let v = vals(3, &["x", "y", "z"])?;
            tr.mag.push(MagSample {
                stamp_ns,
                mag_ut: [v[0], v[1], v[2]],
            });
        }
        "TYPE_GYROSCOPE" => {
            let v = vals(3, &["x", "y", "z"])?;
            tr.gyro.push(GyroSample {
                stamp_ns,
                gyro_radps: [v[0], v[1], v[2]],
            });
        }
        "TYPE_ROTATION_VECTOR" => {
            let v = vals(3, &["x", "y", "z"])?;
            let s = v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
            if s > 1.0 + 1e-6 {
                return Err(format!("rotation vector norm² {s} exceeds 1"));
            }
            tr.rotation.push(RotationSample {
                stamp_ns,
                quat_xyzw: [v[0], v[1], v[2], (1.0 - s).max(0.0).sqrt()],
            });
        }
        "TYPE_WAYPOINT" => {
            let v = vals(2, &["x", "y"])?;
            tr.waypoints.push(Waypoint {
                stamp_ns,
                pos_m: [v[0], v[1]],
                line: line_no,
            });
        }
        other if other.starts_with("TYPE_") => tr.skipped.add(other),
        other => return Err(format!("unknown line type `{other}` (expected TYPE_…)")),
    }
    Ok((ms, kind))
}

/// Reads `geojson_map.json`: the `floor` MultiPolygon and every other polygon as a shop, in the
/// waypoints' frame (origin at the plan's south-west corner).
pub fn read_floor_plan(path: &Path) -> Result<FloorPlan, ReadError> {
    let text = read_text(path)?;
    parse_floor_geojson(&text, None).map_err(|e| match e.line {
        Some(line) => ReadError::malformed(path, line, e.message),
        None => ReadError::invalid(path, e.message),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_a_small_trace() {
        let text = "#\tstartTime:1000\n\
            #\tSiteID:x\n\
            1000\tTYPE_WAYPOINT\t1.5\t2.5\n\
            1001\tTYPE_ACCELEROMETER\t0.1\t0.2\t9.8\t3\n\
            1001\tTYPE_MAGNETIC_FIELD\t-30\t5\t-20\t3\n\
            1001\tTYPE_GYROSCOPE\t0.01\t0.02\t0.03\t3\n\
            1001\tTYPE_ROTATION_VECTOR\t0\t0\t0.70710678\t3\n\
            1002\tTYPE_WIFI\tssid\taa:bb\t-60\t2412\t999\n\
            1002\tTYPE_BEACON\tu\t0\t0\t-56\t-78\t11.6\tmac\t1002\n\
            1003\tTYPE_WIFI\tssid\taa:bb\t-61\t2412\t999\n\
            #\tendTime:1003\n";
        let tr = parse_trace(text, Path::new("t.txt")).expect("valid");
        assert_eq!(tr.start_ms, Some(1000));
        assert_eq!(
            tr.waypoints,
            vec![Waypoint {
                stamp_ns: 1_000_000_000,
                pos_m: [1.5, 2.5],
                line: 3,
            }]
        );
        assert_eq!(tr.accel[0].stamp_ns, 1_001_000_000);
        assert_eq!(tr.mag[0].mag_ut, [-30.0, 5.0, -20.0]);
        assert_eq!(tr.gyro.len(), 1);
        // A 90° turn about z: the phone's top edge points west.
        let yaw = tr.rotation[0].yaw_rad();
        assert!((yaw - std::f64::consts::PI).abs() < 1e-6, "{yaw}");
        assert_eq!(tr.skipped.get("TYPE_WIFI"), 2);
        assert_eq!(tr.skipped.get("TYPE_BEACON"), 1);
        assert_eq!(tr.skipped.comments, 3);
        // Streams interleave out of order; each one alone may not run backwards, and a trace
        // whose `endTime` is missing was cut.
        let interleaved = "5\tTYPE_WAYPOINT\t1\t2\n3\tTYPE_ACCELEROMETER\t0\t0\t9.8\n";
        assert!(parse_trace(interleaved, Path::new("t.txt")).is_ok());
        let cut = text.rsplit_once("#\tendTime").expect("end").0;
        let e = parse_trace(cut, Path::new("t.txt")).expect_err("cut");
        assert!(
            e.to_string().starts_with("t.txt:10: ") && e.to_string().contains("cut short"),
            "{e}"
        );
    }

    #[test]
    fn malformed_lines_name_the_line() {
        let cases = [
            ("1\tTYPE_ACCELEROMETER\t1\t2\n", 1, "values"),
            ("#h\n1\tTYPE_WAYPOINT\t1\tnorth\n", 2, "y"),
            ("x\tTYPE_WAYPOINT\t1\t2\n", 1, "timestamp"),
            (
                "1\tTYPE_ACCELEROMETER\t1\t2\t3\n2\tGARBAGE\t1\n",
                2,
                "unknown line type",
            ),
            ("1\tTYPE_ROTATION_VECTOR\t1\t1\t1\n", 1, "norm"),
            (
                "9\tTYPE_WAYPOINT\t1\t2\n4\tTYPE_ACCELEROMETER\t0\t0\t9.8\n2147483647\tTYPE_WAYPOINT\t1\t2\n5\tTYPE_WAYPOINT\t1\t2\n",
                4,
                "TYPE_WAYPOINT at 5 ms runs backwards (line 3 was at 2147483647 ms)",
            ),
        ];
        for (text, line, what) in cases {
            let e = parse_trace(text, Path::new("trace.txt")).expect_err(text);
            assert_eq!(e.line(), Some(line), "{e}");
            assert!(e.to_string().starts_with(&format!("trace.txt:{line}: ")), "{e}");
            assert!(e.to_string().contains(what), "{e}");
        }
    }

    #[test]
    fn yaw_of_identity_is_north() {
        let r = RotationSample {
            stamp_ns: 0,
            quat_xyzw: [0.0, 0.0, 0.0, 1.0],
        };
        assert!((r.yaw_rad() - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn geojson_errors_name_the_file_and_line() {
        let dir = std::env::temp_dir().join(format!("coloc-geojson-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("tmp");
        let path = dir.join("plan.json");
        std::fs::write(&path, "{\"features\": [}").expect("write");
        let err = read_floor_plan(&path).expect_err("bad json");
        std::fs::remove_dir_all(&dir).ok();
        assert_eq!(err.line(), Some(1));
        assert!(err.to_string().contains("plan.json"), "{err}");
    }
}
