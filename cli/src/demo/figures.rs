//! The report's charts, drawn with plotters as SVG: axes in mm with ticks,
//! legends, the goal and the demonstrations' starts marked, and the
//! paper's numbers beside ours where the paper has a figure.

use super::Summary;
use super::rows::{LampsName, NamedStart, Row, RowKind};
use anyhow::{Result, anyhow};
use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use vtp_edge::playback::COMPUTE_HISTOGRAM_BIN_MS;
use vtp_edge::scenario::{self, paper};

/// The table region the starts and paths figures show, mm (robot base
/// frame): the starts, the goal and the pushes between them.
const X_MM: std::ops::Range<f64> = 190.0..350.0;
const Y_MM: std::ops::Range<f64> = -60.0..80.0;
const SIZE: (u32, u32) = (640, 560);

const GREEN: RGBColor = RGBColor(30, 160, 60);
const AMBER: RGBColor = RGBColor(230, 160, 20);
const RED: RGBColor = RGBColor(210, 40, 40);
const GREY: RGBColor = RGBColor(150, 150, 150);
const BLUE: RGBColor = RGBColor(40, 90, 220);

pub type Plot<'a> = Result<(), Box<dyn std::error::Error + 'a>>;

/// Draws into an SVG document of `size`; `what` names the figure in an
/// error.
pub(crate) fn svg(
    size: (u32, u32),
    what: &str,
    draw: impl FnOnce(&DrawingArea<SVGBackend, Shift>) -> Plot<'static>,
) -> Result<String> {
    let mut text = String::new();
    {
        let root = SVGBackend::with_string(&mut text, size).into_drawing_area();
        root.fill(&WHITE)
            .map_err(|error| anyhow!("drawing {what}: {error}"))?;
        draw(&root).map_err(|error| anyhow!("drawing {what}: {error}"))?;
        root.present()
            .map_err(|error| anyhow!("drawing {what}: {error}"))?;
    }
    Ok(text)
}

/// The series' legend, boxed, at `position`.
pub fn legend<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
    position: SeriesLabelPosition,
) -> Plot<'static>
where
    DB::ErrorType: 'static,
{
    chart
        .configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()?;
    Ok(())
}

fn point(mm: [f32; 2]) -> (f64, f64) {
    (mm[0] as f64, mm[1] as f64)
}

fn legend_dot(colour: RGBColor) -> impl Fn((i32, i32)) -> Circle<(i32, i32), i32> {
    move |(x, y)| Circle::new((x + 8, y), 4, colour.filled())
}

fn legend_line(colour: RGBColor) -> impl Fn((i32, i32)) -> PathElement<(i32, i32)> {
    move |(x, y)| PathElement::new([(x, y), (x + 16, y)], colour.stroke_width(2))
}

/// The error classes the starts figure colours by.
const CLASSES: [(&str, RGBColor); 4] = [
    ("terminated within 1 mm", GREEN),
    ("terminated within 2 mm", AMBER),
    ("terminated, more than 2 mm off", RED),
    ("not terminated by eq. 3", GREY),
];

fn class(row: &Row) -> usize {
    if !row.result.terminated {
        3
    } else if row.result.positional_error_mm <= 1.0 {
        0
    } else if row.result.positional_error_mm <= 2.0 {
        1
    } else {
        2
    }
}

/// Marks the goal and the demonstrations' block starts on a table chart.
fn mark_goal_and_demonstrations<'a, DB: DrawingBackend + 'a>(
    chart: &mut ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
) -> Plot<'static>
where
    DB::ErrorType: 'static,
{
    chart
        .draw_series(std::iter::once(Cross::new(
            point(scenario::GOAL_MM),
            8,
            BLACK.stroke_width(2),
        )))?
        .label(format!(
            "goal ({:.0}, {:.0}) mm",
            scenario::GOAL_MM[0],
            scenario::GOAL_MM[1]
        ))
        .legend(|(x, y)| Cross::new((x + 8, y), 5, BLACK.stroke_width(2)));
    chart
        .draw_series(scenario::DEMONSTRATION_STARTS.iter().map(|start| {
            TriangleMarker::new(
                (start.block.x_mm as f64, start.block.y_mm as f64),
                9,
                BLACK.stroke_width(1),
            )
        }))?
        .label("the demonstrations' block starts")
        .legend(|(x, y)| TriangleMarker::new((x + 8, y), 6, BLACK.stroke_width(1)));
    Ok(())
}

fn table_chart<'a, DB: DrawingBackend + 'a>(
    root: &DrawingArea<DB, Shift>,
    caption: &str,
) -> Result<
    ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
    Box<dyn std::error::Error>,
>
where
    DB::ErrorType: 'static,
{
    let mut chart = ChartBuilder::on(root)
        .caption(caption, ("sans-serif", 16))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(X_MM, Y_MM)?;
    chart
        .configure_mesh()
        .x_desc("block x, robot base frame (mm)")
        .y_desc("block y (mm)")
        .draw()?;
    Ok(chart)
}

/// Fig. 8: every start of the model of both demonstrations, coloured by
/// where eq. 3 left the block; the demonstrations' starts carry our error
/// beside the paper's.
pub fn starts(summary: &Summary) -> Result<String> {
    let rows: Vec<&Row> = summary
        .tables
        .spread
        .iter()
        .chain(
            summary
                .tables
                .demonstration_starts
                .iter()
                .filter(|r| matches!(r.kind, RowKind::Played(_))),
        )
        .collect();
    let annotations: Vec<((f64, f64), String)> = summary
        .tables
        .demonstration_starts
        .iter()
        .filter_map(|row| match row.kind {
            RowKind::Played(NamedStart::Demonstration(index)) => Some((
                (row.result.start[0] as f64, row.result.start[1] as f64),
                format!(
                    "{:.2} mm (paper {} mm)",
                    row.result.positional_error_mm,
                    paper::ERROR_DEMONSTRATION_STARTS_MM
                        .get(index)
                        .copied()
                        .unwrap_or(f32::NAN)
                ),
            )),
            _ => None,
        })
        .collect();
    let by_class: Vec<Vec<(f64, f64)>> = (0..CLASSES.len())
        .map(|wanted| {
            rows.iter()
                .filter(|row| class(row) == wanted)
                .map(|row| (row.result.start[0] as f64, row.result.start[1] as f64))
                .collect()
        })
        .collect();
    svg(SIZE, "the starts figure", move |root| {
        let mut chart = table_chart(
            root,
            "Fig. 8: block starts, coloured by the error at the goal",
        )?;
        for ((name, colour), points) in CLASSES.iter().zip(by_class) {
            let colour = *colour;
            chart
                .draw_series(
                    points
                        .into_iter()
                        .map(move |p| Circle::new(p, 5, colour.filled())),
                )?
                .label(*name)
                .legend(legend_dot(colour));
        }
        mark_goal_and_demonstrations(&mut chart)?;
        chart.draw_series(
            annotations
                .into_iter()
                .map(|((x, y), text)| Text::new(text, (x + 12.0, y + 2.0), ("sans-serif", 12))),
        )?;
        legend(&mut chart, SeriesLabelPosition::LowerRight)?;
        Ok(())
    })
}

/// Fig. 12: the hand's paths while teaching, in playback from the
/// demonstrations' starts and under darker lamps with a lighting measure.
pub fn paths(summary: &Summary) -> Result<String> {
    let to_points = |path: &[[f32; 2]]| path.iter().map(|p| point(*p)).collect::<Vec<_>>();
    let teaching: Vec<Vec<(f64, f64)>> = summary
        .teaching_paths
        .iter()
        .map(|p| to_points(p))
        .collect();
    let played: Vec<Vec<(f64, f64)>> = summary
        .tables
        .demonstration_starts
        .iter()
        .filter(|r| matches!(r.kind, RowKind::Played(_)))
        .map(|r| to_points(&r.result.hand_path_mm))
        .collect();
    let darker: Vec<Vec<(f64, f64)>> = summary
        .tables
        .lighting
        .iter()
        .filter(|r| r.lamps == LampsName::Darker)
        .map(|r| to_points(&r.result.hand_path_mm))
        .collect();
    svg(SIZE, "the paths figure", move |root| {
        let mut chart = table_chart(root, "Fig. 12: hand paths")?;
        for (name, colour, paths) in [
            ("teaching", BLUE, teaching),
            (
                "playback from the demonstrations' starts and midpoint",
                RED,
                played,
            ),
            ("lighting models, darker lamps", AMBER, darker),
        ] {
            let mut first = true;
            for path in paths {
                let series = chart.draw_series(LineSeries::new(path, colour.stroke_width(1)))?;
                if first {
                    series.label(name).legend(legend_line(colour));
                    first = false;
                }
            }
        }
        mark_goal_and_demonstrations(&mut chart)?;
        legend(&mut chart, SeriesLabelPosition::LowerRight)?;
        Ok(())
    })
}

/// The BPM residual of the model of both demonstrations against epochs,
/// on a log scale, as the job's progress reported it.
pub fn residual(curve: &[(u32, f32)]) -> Result<String> {
    let points: Vec<(f64, f64)> = curve
        .iter()
        .map(|&(epoch, residual)| (epoch as f64, (residual as f64).max(1e-9)))
        .collect();
    let last = points.iter().map(|p| p.0).fold(1.0, f64::max);
    let (lo, hi) = points.iter().fold((f64::MAX, f64::MIN), |(lo, hi), p| {
        (lo.min(p.1), hi.max(p.1))
    });
    let (lo, hi) = if points.is_empty() {
        (1e-3, 1.0)
    } else {
        (lo / 2.0, hi * 2.0)
    };
    svg((640, 360), "the residual figure", move |root| {
        let mut chart = ChartBuilder::on(root)
            .caption("BPM: training residual against epochs", ("sans-serif", 16))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0f64..last, (lo..hi).log_scale())?;
        chart
            .configure_mesh()
            .x_desc("epoch")
            .y_desc("residual (standardised MSE, log)")
            .y_label_formatter(&|v| format!("{v:.0e}"))
            .draw()?;
        chart
            .draw_series(LineSeries::new(points.clone(), BLUE.stroke_width(2)))?
            .label("as the training job reported it")
            .legend(legend_line(BLUE));
        chart.draw_series(points.into_iter().map(|p| Circle::new(p, 2, BLUE.filled())))?;
        legend(&mut chart, SeriesLabelPosition::UpperRight)?;
        Ok(())
    })
}

/// The playback loop's computation per tick: ticks per bin of
/// [`COMPUTE_HISTOGRAM_BIN_MS`], on a log scale; the last bin (red) holds
/// every longer tick.
pub fn loop_timing(bins: &[u32]) -> Result<String> {
    let width = COMPUTE_HISTOGRAM_BIN_MS;
    let end = bins.len() as f64 * width;
    let top = bins.iter().copied().max().unwrap_or(1).max(1) as f64 * 2.0;
    let bars: Vec<(f64, u32, bool)> = bins
        .iter()
        .enumerate()
        .filter(|(_, count)| **count > 0)
        .map(|(index, &count)| (index as f64 * width, count, index + 1 == bins.len()))
        .collect();
    svg((640, 360), "the loop timing figure", move |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(
                "Playback: computation per 30 Hz tick (period 33.3 ms)",
                ("sans-serif", 16),
            )
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0f64..end, (0.5f64..top).log_scale())?;
        chart
            .configure_mesh()
            .x_desc("computation of one tick: frame to scores to network to target (ms)")
            .y_desc("ticks (log)")
            .y_label_formatter(&|v| format!("{v:.0}"))
            .draw()?;
        for (longer, colour, name) in [
            (false, BLUE, format!("ticks per {width} ms bin")),
            (
                true,
                RED,
                format!("ticks longer than {:.2} ms", end - width),
            ),
        ] {
            chart
                .draw_series(
                    bars.iter()
                        .filter(|bar| bar.2 == longer)
                        .map(|&(x, count, _)| {
                            Rectangle::new(
                                [(x, 0.5), (x + width * 0.9, count as f64)],
                                colour.filled(),
                            )
                        }),
                )?
                .label(name)
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 4), (x + 12, y + 4)], colour.filled())
                });
        }
        legend(&mut chart, SeriesLabelPosition::UpperRight)?;
        Ok(())
    })
}
