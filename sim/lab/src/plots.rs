//! SVG plots of simulation results: error CDFs and floor maps with tracks.
//!
//! plotters is built without `ttf`/`ab_glyph`, so it falls back to its naive text metrics:
//! layout never needs a font file, and the SVG keeps text as `<text>` elements that the
//! viewer renders with its own fonts.

use std::io;
use std::ops::Range;
use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::coord::ranged1d::{AsRangedCoord, ValueFormatter};
use plotters::coord::types::RangedCoordf64;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

const FONT: &str = "sans-serif";
const TITLE_PX: u32 = 40;
const MARGIN_PX: u32 = 15;
const X_LABEL_PX: u32 = 45;
const Y_LABEL_PX: u32 = 60;
const MAP_MAX_PLOT_PX: f64 = 900.0;
// Keeps a long corridor from collapsing into a sliver: the short axis gets empty space instead.
const MAP_MIN_PLOT_PX: u32 = 200;

/// One labelled series of 2-D errors, for the CDF plot.
#[derive(Debug, Clone, Copy)]
pub struct ErrorSeries<'a> {
    pub label: &'a str,
    pub errors_m: &'a [f64],
}

/// One user's path on the floor map.
#[derive(Debug, Clone, Copy)]
pub struct Track<'a> {
    pub label: &'a str,
    pub points_m: &'a [[f64; 2]],
}

/// Everything drawn on the floor map; all coordinates in metres.
#[derive(Debug, Clone, Copy)]
pub struct MapPlot<'a> {
    pub title: &'a str,
    /// Wall segments `[[x0, y0], [x1, y1]]`.
    pub walls_m: &'a [[[f64; 2]; 2]],
    /// Label and position of each anchor, drawn as a labelled marker.
    pub anchors_m: &'a [(&'a str, [f64; 2])],
    /// Drawn as solid lines.
    pub true_tracks: &'a [Track<'a>],
    /// Drawn thinner and dashed, in the colour of the true track with the same index.
    pub estimated_tracks: &'a [Track<'a>],
}

#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The drawing failed (the cause is the source).
    #[error("cannot draw plot {}", .path.display())]
    Draw {
        /// The plot's file.
        path: PathBuf,
        /// Why.
        source: DrawingAreaErrorKind<io::Error>,
    },
    /// The file could not be written.
    #[error("cannot write plot {}", .path.display())]
    Io {
        /// The plot's file.
        path: PathBuf,
        /// Why.
        source: io::Error,
    },
}

type DrawResult<T = ()> = Result<T, DrawingAreaErrorKind<io::Error>>;
type Root<'b> = DrawingArea<SVGBackend<'b>, Shift>;

/// Writes an empirical CDF (x: 2-D error, m; y: fraction of estimates) with one line per
/// series, a legend and a title. Non-finite errors are skipped; a series left empty draws
/// no line but keeps its legend entry.
pub fn write_error_cdf_svg(path: &Path, title: &str, series: &[ErrorSeries<'_>]) -> Result<(), PlotError> {
    let sorted: Vec<Vec<f64>> = series.iter().map(|s| sorted_finite(s.errors_m)).collect();
    let (lo, hi) = (sorted.iter().flatten()).fold((0.0_f64, 0.0_f64), |(lo, hi), &e| (lo.min(e), hi.max(e)));
    // At least 1 m wide, so a degenerate or empty set still gets a usable axis.
    let x_end = lo + (1.05 * (hi - lo)).max(1.0);
    render(path, (800, 600), |root| {
        let desc = ["2-D error [m]", "fraction of estimates"];
        let mut chart = titled_chart(root, title, lo..x_end, 0.0..1.0, desc)?;
        for (i, (s, errors)) in series.iter().zip(&sorted).enumerate() {
            let style = Palette99::pick(i).stroke_width(2);
            chart
                .draw_series(LineSeries::new(cdf_steps(errors, x_end), style))?
                .label(s.label)
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], style));
        }
        draw_legend(&mut chart, SeriesLabelPosition::LowerRight)
    })
}

/// Writes the floor map at equal x/y scale (1 m is the same number of pixels on both axes):
/// walls in black, anchors as labelled triangles, one colour per user. Non-finite points
/// are skipped.
pub fn write_map_svg(path: &Path, plot: &MapPlot<'_>) -> Result<(), PlotError> {
    let tracks = plot.true_tracks.iter().chain(plot.estimated_tracks);
    let points = (plot.walls_m.iter().flatten())
        .chain(plot.anchors_m.iter().map(|(_, p)| p))
        .chain(tracks.flat_map(|t| t.points_m));
    let MapLayout { x, y, size } = map_layout(points);
    render(path, size, |root| {
        let mut chart = titled_chart(root, plot.title, x, y, ["x [m]", "y [m]"])?;
        let walls = plot.walls_m.iter().filter(|w| w.iter().all(is_finite));
        chart.draw_series(
            walls.map(|&[[x0, y0], [x1, y1]]| PathElement::new([(x0, y0), (x1, y1)], BLACK.stroke_width(3))),
        )?;
        for (i, t) in plot.true_tracks.iter().enumerate() {
            let style = Palette99::pick(i).stroke_width(2);
            chart
                .draw_series(LineSeries::new(finite_xy(t.points_m), style))?
                .label(t.label)
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], style));
        }
        for (i, t) in plot.estimated_tracks.iter().enumerate() {
            let style = Palette99::pick(i).mix(0.7).stroke_width(1);
            chart
                .draw_series(DashedLineSeries::new(finite_xy(t.points_m), 6, 4, style))?
                .label(t.label)
                .legend(move |(x, y)| DashedPathElement::new([(x, y), (x + 20, y)], 6, 4, style));
        }
        let anchors = plot.anchors_m.iter().filter(|(_, p)| is_finite(p));
        chart.draw_series(anchors.map(|&(label, [x, y])| {
            EmptyElement::at((x, y))
                + TriangleMarker::new((0, 0), 7, RGBColor(60, 60, 60).filled())
                // Owned: plotters needs a composed element's text to outlive every borrow.
                + Text::new(label.to_owned(), (9, -16), (FONT, 14))
        }))?;
        draw_legend(&mut chart, SeriesLabelPosition::UpperRight)
    })
}

/// One labelled curve of (x, y) points, for [`write_curves_svg`].
#[derive(Debug, Clone)]
pub struct Curve {
    pub label: String,
    pub points: Vec<(f64, f64)>,
}

/// Writes curves of a quantity against a positive x on a logarithmic x axis (one colour and
/// marker per curve, a legend and a title), y from 0 (or from its smallest value if negative).
/// Non-finite points are skipped.
pub fn write_curves_svg(
    path: &Path,
    title: &str,
    [x_desc, y_desc]: [&str; 2],
    curves: &[Curve],
) -> Result<(), PlotError> {
    let finite = |c: &Curve| -> Vec<(f64, f64)> {
        (c.points.iter().copied())
            .filter(|(x, y)| x.is_finite() && *x > 0.0 && y.is_finite())
            .collect()
    };
    let points: Vec<Vec<(f64, f64)>> = curves.iter().map(finite).collect();
    let all = || points.iter().flatten();
    let (x_lo, x_hi) = all().fold((f64::INFINITY, 0.0_f64), |(lo, hi), p| (lo.min(p.0), hi.max(p.0)));
    let (x_lo, x_hi) = if x_lo.is_finite() {
        (x_lo / 1.2, x_hi * 1.2)
    } else {
        (1.0, 10.0)
    };
    let (y_lo, y_hi) = all().fold((0.0_f64, 0.0_f64), |(lo, hi), p| (lo.min(p.1), hi.max(p.1)));
    let y_hi = y_lo + (1.1 * (y_hi - y_lo)).max(1e-9);
    render(path, (800, 600), |root| {
        let mut chart = titled_chart(root, title, (x_lo..x_hi).log_scale(), y_lo..y_hi, [x_desc, y_desc])?;
        for (i, (c, pts)) in curves.iter().zip(&points).enumerate() {
            let style = Palette99::pick(i).stroke_width(2);
            chart
                .draw_series(LineSeries::new(pts.iter().copied(), style))?
                .label(c.label.as_str())
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], style));
            chart.draw_series(pts.iter().map(|&p| Circle::new(p, 4, style.filled())))?;
        }
        draw_legend(&mut chart, SeriesLabelPosition::UpperLeft)
    })
}

/// Renders into memory first: plotters' file backend writes on drop and loses I/O errors,
/// and this keeps drawing and writing failures apart.
fn render(path: &Path, size: (u32, u32), draw: impl FnOnce(&Root<'_>) -> DrawResult) -> Result<(), PlotError> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
        let drawn = root
            .fill(&WHITE)
            .and_then(|()| draw(&root))
            .and_then(|()| root.present());
        drawn.map_err(|source| PlotError::Draw {
            path: path.to_owned(),
            source,
        })?;
    }
    std::fs::write(path, svg).map_err(|source| PlotError::Io {
        path: path.to_owned(),
        source,
    })
}

/// The title gets its own strip instead of a plotters caption, whose height would come from
/// estimated text metrics: the map needs the plotting area's exact pixel size.
fn titled_chart<'a, 'b, X>(
    root: &Root<'b>,
    title: &str,
    x: X,
    y: Range<f64>,
    [x_desc, y_desc]: [&str; 2],
) -> DrawResult<ChartContext<'a, SVGBackend<'b>, Cartesian2d<X::CoordDescType, RangedCoordf64>>>
where
    X: AsRangedCoord<Value = f64>,
    X::CoordDescType: ValueFormatter<f64>,
{
    let body = below_title(root, title)?;
    let mut chart = ChartBuilder::on(&body)
        .margin(MARGIN_PX)
        .x_label_area_size(X_LABEL_PX)
        .y_label_area_size(Y_LABEL_PX)
        .build_cartesian_2d(x, y)?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .label_style((FONT, 14))
        .axis_desc_style((FONT, 16))
        // A fine grid would compete with walls and CDF steps.
        .light_line_style(TRANSPARENT)
        .draw()?;
    Ok(chart)
}

/// Draws the title in a strip of its own at the top; returns the area below it.
fn below_title<'b>(root: &Root<'b>, title: &str) -> DrawResult<Root<'b>> {
    let (title_area, body) = root.split_vertically(TITLE_PX);
    let centre = (title_area.dim_in_pixel().0 as i32 / 2, TITLE_PX as i32 / 2);
    let title_style = TextStyle::from((FONT, 24)).pos(Pos::new(HPos::Center, VPos::Center));
    title_area.draw_text(title, &title_style, centre)?;
    Ok(body)
}

fn draw_legend<'a, 'b: 'a, X: Ranged<ValueType = f64>>(
    chart: &mut ChartContext<'a, SVGBackend<'b>, Cartesian2d<X, RangedCoordf64>>,
    position: SeriesLabelPosition,
) -> DrawResult {
    (chart.configure_series_labels().position(position))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font((FONT, 16))
        .draw()
}

fn sorted_finite(values: &[f64]) -> Vec<f64> {
    let mut v: Vec<f64> = values.iter().copied().filter(|e| e.is_finite()).collect();
    v.sort_by(f64::total_cmp);
    v
}

/// Staircase through the sorted errors, carried on to `x_end` so a curve that reaches 1
/// early stays visible up to the right edge.
fn cdf_steps(sorted: &[f64], x_end: f64) -> Vec<(f64, f64)> {
    let n = sorted.len() as f64;
    let mut steps: Vec<(f64, f64)> = (sorted.iter().enumerate())
        .flat_map(|(i, &e)| [(e, i as f64 / n), (e, (i + 1) as f64 / n)])
        .collect();
    if !steps.is_empty() {
        steps.push((x_end, 1.0));
    }
    steps
}

fn is_finite(p: &[f64; 2]) -> bool {
    p.iter().all(|c| c.is_finite())
}

fn finite_xy(points: &[[f64; 2]]) -> Vec<(f64, f64)> {
    points.iter().filter(|p| is_finite(p)).map(|&[x, y]| (x, y)).collect()
}

#[derive(Debug)]
struct MapLayout {
    x: Range<f64>,
    y: Range<f64>,
    /// Whole SVG canvas in pixels.
    size: (u32, u32),
}

/// Picks one pixels-per-metre scale for both axes, rounds the plotting area to whole pixels,
/// then sets the metre ranges from those pixels so the rounding cannot skew the scale.
fn map_layout<'p>(points: impl IntoIterator<Item = &'p [f64; 2]>) -> MapLayout {
    let (min, max) = points
        .into_iter()
        .filter(|p| is_finite(p))
        .fold(([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]), |(lo, hi), p| {
            ([lo[0].min(p[0]), lo[1].min(p[1])], [hi[0].max(p[0]), hi[1].max(p[1])])
        });
    let (min, max) = if min[0] <= max[0] {
        (min, max)
    } else {
        ([0.0; 2], [1.0; 2])
    };
    // Padding keeps markers and labels at the outermost points inside the plot.
    let pad = (0.05 * (max[0] - min[0]).max(max[1] - min[1])).max(0.5);
    let span = [0, 1].map(|a| max[a] - min[a] + 2.0 * pad);
    let px_per_m = (MAP_MAX_PLOT_PX / span[0]).min(MAP_MAX_PLOT_PX / span[1]);
    let plot_px = span.map(|s| ((s * px_per_m).round() as u32).max(MAP_MIN_PLOT_PX));
    // plotters maps a range onto pixels 0..=n-1 of an n-pixel area.
    let range = |a: usize| {
        let half = f64::from(plot_px[a] - 1) / px_per_m / 2.0;
        let mid = (min[a] + max[a]) / 2.0;
        mid - half..mid + half
    };
    let size = (
        plot_px[0] + 2 * MARGIN_PX + Y_LABEL_PX,
        plot_px[1] + 2 * MARGIN_PX + X_LABEL_PX + TITLE_PX,
    );
    MapLayout {
        x: range(0),
        y: range(1),
        size,
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    const RECT: [[f64; 2]; 5] = [[0.0, 0.0], [20.0, 0.0], [20.0, 5.0], [0.0, 5.0], [0.0, 0.0]];

    /// Unique per process and test, so parallel tests and concurrent runs never share a file.
    fn temp_path(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join("coloc-sim-plots");
        std::fs::create_dir_all(&dir).unwrap();
        dir.join(format!("{}-{name}", std::process::id()))
    }

    fn read_svg(path: &Path, texts: &[&str]) -> String {
        let svg = std::fs::read_to_string(path).unwrap();
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"), "{svg}");
        for text in texts {
            assert!(svg.contains(&format!("\n{text}\n</text>")), "no <text> {text:?}");
        }
        std::fs::remove_file(path).unwrap();
        svg
    }

    fn map(name: &str, true_track: &[[f64; 2]]) -> String {
        let path = temp_path(name);
        let plot = MapPlot {
            title: "Floor 2",
            walls_m: &[[[0.0, 0.0], [20.0, 0.0]], [[20.0, 0.0], [20.0, f64::NAN]]],
            anchors_m: &[("A1", [0.0, 5.0]), ("A2", [20.0, 5.0])],
            true_tracks: &[Track {
                label: "alice",
                points_m: true_track,
            }],
            estimated_tracks: &[Track {
                label: "alice est.",
                points_m: &[[1.0, 1.0], [f64::NAN, 2.0], [3.0, 1.5]],
            }],
        };
        write_map_svg(&path, &plot).unwrap();
        read_svg(&path, &["Floor 2", "A1", "A2", "alice", "alice est.", "x [m]", "y [m]"])
    }

    #[test]
    fn cdf_svg_has_title_axis_labels_and_legend() {
        let path = temp_path("cdf.svg");
        let series = [
            ErrorSeries {
                label: "fused",
                errors_m: &[0.5, 1.0, f64::NAN, 2.0],
            },
            ErrorSeries {
                label: "pdr only",
                errors_m: &[1.0, 3.0, 4.5],
            },
            ErrorSeries {
                label: "no fixes",
                errors_m: &[],
            },
        ];
        write_error_cdf_svg(&path, "Error CDF", &series).unwrap();
        let texts = [
            "Error CDF",
            "fused",
            "pdr only",
            "no fixes",
            "2-D error [m]",
            "fraction of estimates",
        ];
        read_svg(&path, &texts);
    }

    #[test]
    fn cdf_of_nan_only_or_no_series_is_still_drawn() {
        let nan = [ErrorSeries {
            label: "nan",
            errors_m: &[f64::NAN, f64::INFINITY],
        }];
        write_error_cdf_svg(&temp_path("nan.svg"), "NaN", &nan).unwrap();
        read_svg(&temp_path("nan.svg"), &["NaN", "nan"]);
        write_error_cdf_svg(&temp_path("none.svg"), "none", &[]).unwrap();
        read_svg(&temp_path("none.svg"), &["none"]);
    }

    #[test]
    fn cdf_steps_reach_one() {
        let steps = cdf_steps(&sorted_finite(&[2.0, f64::NAN, 1.0]), 3.0);
        assert_eq!(steps, [(1.0, 0.0), (1.0, 0.5), (2.0, 0.5), (2.0, 1.0), (3.0, 1.0)]);
        assert!(cdf_steps(&[], 1.0).is_empty());
    }

    #[test]
    fn map_layout_has_equal_scale_on_non_square_floors() {
        for (w, h) in [(20.0, 5.0), (3.0, 40.0), (100.0, 1.0), (0.0, 0.0)] {
            let layout = map_layout(&[[0.0, 0.0], [w, h]]);
            let plot_w = layout.size.0 - 2 * MARGIN_PX - Y_LABEL_PX;
            let plot_h = layout.size.1 - 2 * MARGIN_PX - X_LABEL_PX - TITLE_PX;
            let sx = f64::from(plot_w - 1) / (layout.x.end - layout.x.start);
            let sy = f64::from(plot_h - 1) / (layout.y.end - layout.y.start);
            assert!((sx / sy - 1.0).abs() < 1e-9, "{w}x{h}: {sx} vs {sy}");
            assert!(layout.x.start < 0.0 && layout.x.end > w && layout.y.start < 0.0 && layout.y.end > h);
        }
    }

    #[test]
    fn map_draws_a_20_by_5_m_rectangle_4_to_1_in_pixels() {
        let svg = map("map.svg", &RECT);
        // The true track is the only 5-point polyline of width 2.
        let points = (svg.lines())
            .filter(|l| l.starts_with("<polyline") && l.contains("stroke-width=\"2\""))
            .filter_map(|l| l.split("points=\"").nth(1)?.split('"').next())
            .find(|pts| pts.split_whitespace().count() == RECT.len())
            .unwrap();
        let px: Vec<(f64, f64)> = (points.split_whitespace())
            .map(|p| p.split_once(',').unwrap())
            .map(|(x, y)| (x.parse().unwrap(), y.parse().unwrap()))
            .collect();
        let (w, h) = (px[1].0 - px[0].0, px[1].1 - px[2].1);
        assert!(w > 800.0 && (w / h - 4.0).abs() < 0.02, "{w} x {h}");
    }

    #[test]
    fn map_with_nothing_finite_is_still_drawn() {
        map("nan-map.svg", &[[f64::NAN, 0.0]]);
    }

    #[test]
    fn errors_name_the_path_and_cross_threads() {
        fn send_sync<T: Send + Sync + 'static>(_: &T) {}
        let path = temp_path("missing-dir").join("cdf.svg");
        let err = write_error_cdf_svg(&path, "t", &[]).unwrap_err();
        send_sync(&err);
        assert!(
            matches!(err, PlotError::Io { .. }) && err.to_string().contains("missing-dir"),
            "{err}"
        );
    }
}
