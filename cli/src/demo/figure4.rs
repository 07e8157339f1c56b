//! The paper's Fig. 4 for the demo's model: dE_S against dE_P on every
//! demonstration's final approach, with the thresholds read off it.

use anyhow::{Result, anyhow};
use plotters::prelude::*;
use vtp_edge::scenario::paper;
use vtp_proto::Model;

/// How far from the goal the figure reaches, mm: the final approach.
const REACH_MM: f64 = 20.0;

/// Colours of successive demonstrations.
const DEMONSTRATION_COLOURS: [RGBColor; 4] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
];

/// The figure as an SVG document; a model without a calibration has none.
pub fn svg(model: &Model) -> Option<Result<String>> {
    let calibration = model.calibration.as_ref()?;
    let t_s = model.termination.score_threshold as f64;
    let t_p = model.termination.position_threshold_mm as f64;
    let points: Vec<Vec<(f64, f64)>> = calibration
        .curves
        .iter()
        .map(|curve| {
            curve
                .position_errors_mm
                .iter()
                .zip(&curve.score_errors)
                .map(|(&p, &s)| (p as f64, s as f64))
                .filter(|(p, _)| *p <= REACH_MM)
                .collect()
        })
        .collect();
    let top = points
        .iter()
        .flatten()
        .map(|(_, s)| *s)
        .fold(t_s * 1.5, f64::max)
        * 1.05;
    let mut text = String::new();
    let root = SVGBackend::with_string(&mut text, (640, 420)).into_drawing_area();
    let plot = || -> Result<(), Box<dyn std::error::Error>> {
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(
                "Fig. 4: view error against hand distance on each final approach",
                ("sans-serif", 16),
            )
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0f64..REACH_MM, 0f64..top)?;
        chart
            .configure_mesh()
            .x_desc("dE_P: hand to the goal's hand (mm)")
            .y_desc("dE_S: RMS factor-score error (gray levels)")
            .draw()?;
        for (index, curve) in points.iter().enumerate() {
            let colour = DEMONSTRATION_COLOURS[index % DEMONSTRATION_COLOURS.len()];
            chart
                .draw_series(LineSeries::new(
                    curve.iter().copied(),
                    colour.stroke_width(2),
                ))?
                .label(format!("demonstration {}", index + 1))
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], colour));
            chart.draw_series(
                curve
                    .iter()
                    .map(|&point| Circle::new(point, 2, colour.filled())),
            )?;
        }
        let red = RGBColor(198, 40, 40);
        chart
            .draw_series(LineSeries::new(
                [(0.0, t_s), (REACH_MM, t_s)],
                red.stroke_width(1),
            ))?
            .label(format!("T_S = {t_s:.0} (paper: {})", paper::T_S))
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], red));
        let grey = RGBColor(90, 90, 90);
        chart
            .draw_series(LineSeries::new(
                [(t_p, 0.0), (t_p, top)],
                grey.stroke_width(1),
            ))?
            .label(format!("T_P = {t_p:.2} mm (paper: {})", paper::T_P_MM))
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], grey));
        super::figures::legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
        root.present()?;
        Ok(())
    };
    let drawn = plot().map_err(|error| anyhow!("drawing Fig. 4: {error}"));
    drop(root);
    Some(drawn.map(|()| text))
}
