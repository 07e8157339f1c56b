//! The demo's report: `index.html` with the tables and figures. The
//! charts (`figures.rs`, `figure4.rs`) are SVG drawn with plotters, with
//! axes, units and legends; the mean image and the principal components
//! are a PNG, as they are images, not charts. Every text from the run is
//! HTML-escaped on its way into the page.

use super::rows::{Row, RowKind};
use super::{ModelRole, Summary, figure4, figures};
use anyhow::{Context, Result};
use std::fmt::Write as _;
use std::path::Path;
use vtp_edge::playback::{COMPUTE_HISTOGRAM_BIN_MS, COMPUTE_HISTOGRAM_BINS};
use vtp_edge::scenario::paper;

fn save_png(
    path: &Path,
    width: usize,
    height: usize,
    color: png::ColorType,
    data: &[u8],
) -> Result<()> {
    let mut bytes = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut bytes, width as u32, height as u32);
        encoder.set_color(color);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header()?;
        writer.write_image_data(data)?;
    }
    Ok(vtp_files::write_atomically(
        path,
        &bytes,
        vtp_files::Access::Shared,
    )?)
}

/// The mean image and the first principal components, side by side.
fn pca_figure(summary: &Summary, path: &Path) -> Result<()> {
    let model = &summary.models[0].model;
    let (width, height) = (model.image.width as usize, model.image.height as usize);
    let pixels = width * height;
    let shown = 4.min(model.pca.component_count as usize);
    let (tile_w, tile_h) = (width / 2, height / 2);
    let mut out = vec![255u8; (shown + 1) * tile_w * tile_h];
    let stride = (shown + 1) * tile_w;
    let mut tile = |index: usize, values: &[f32], signed: bool| {
        let (lo, hi) = if signed {
            let m = values.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-12);
            (-m, m)
        } else {
            (0.0, 255.0)
        };
        for y in 0..tile_h {
            for x in 0..tile_w {
                let v = values[(y * 2) * width + x * 2];
                let g = ((v - lo) / (hi - lo) * 255.0).clamp(0.0, 255.0) as u8;
                out[y * stride + index * tile_w + x] = g;
            }
        }
    };
    tile(0, &model.pca.mean, false);
    for k in 0..shown {
        tile(
            k + 1,
            &model.pca.components[k * pixels..(k + 1) * pixels],
            true,
        );
    }
    save_png(path, stride, tile_h, png::ColorType::Grayscale, &out)
}

/// Every playback's per-tick computation times, summed bin by bin.
fn loop_histogram(summary: &Summary) -> Vec<u32> {
    let mut bins = vec![0u32; COMPUTE_HISTOGRAM_BINS];
    let played = summary
        .tables
        .demonstration_starts
        .iter()
        .filter(|row| matches!(row.kind, RowKind::Played(_)))
        .chain(&summary.tables.spread)
        .chain(&summary.tables.lighting)
        .chain(&summary.fleet_playback);
    for row in played {
        for (bin, count) in bins.iter_mut().zip(&row.result.compute_ms_histogram) {
            *bin += count;
        }
    }
    bins
}

fn fleet_section(html: &mut String, summary: &Summary) {
    let fleet = &summary.fleet;
    let _ = write!(
        html,
        "<h2 id=\"fleet\">Fleet: registry, canary rollout, retraining, rollback</h2><p>The demo runs the secure setup a real fleet runs: its own fleet authority issued every member (trainer, registry, operator, fleet manager, each cell) a key and certificate; every link is QUIC with mutual TLS through a router whose access control lets each member use only its role's keys; every job, registration, rollout, rollback and cell report is signed, and the services record the signer. Every cell pinned the registry's public key <code>{}</code> and runs only what it signed. Each rollout step waits for the cells' reports: a cell reports Activated after verifying the signed order, fetching the artifact, checking its hash and passing the probe health check, between playbacks.</p><table><tr><th>step</th><th>version</th><th>rollout</th><th>outcome</th><th>asked by</th><th>seconds</th></tr>",
        html_escape(&fleet.registry_key)
    );
    for step in &fleet.steps {
        let _ = write!(
            html,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{:.2}</td></tr>",
            html_escape(&step.what),
            html_escape(&step.version),
            step.rollout.map_or("-".into(), |r| r.to_string()),
            html_escape(&step.outcome),
            html_escape(&step.asked_by),
            step.seconds
        );
    }
    html.push_str("</table>");
    if let Some(seconds) = fleet.rollback_seconds {
        let _ = write!(
            html,
            "<p>The rollback: {:.3} s from the command to the previous model active on cell-2 (from the cell's own disk; target 1 s).</p>",
            seconds
        );
    }
    rows_table(html, &summary.fleet_playback);
    html.push_str("<h3>Field results: every playback as the cells reported it</h3><p>After each playback the cell reports how it ended (signed, kept in its outbox until the registry acknowledges it, recorded once).</p><table><tr><th>version</th><th>cell</th><th>playbacks</th><th>reached the goal (eq. 3)</th><th>corrected</th></tr>");
    for row in &fleet.field {
        let _ = write!(
            html,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            html_escape(&row.version),
            html_escape(&row.cell),
            row.playbacks,
            row.reached_goal,
            row.corrected
        );
    }
    html.push_str("</table>");
    html.push_str("<h3>History: what ran where, since when, who asked</h3><table><tr><th>cell</th><th>version</th><th>rollout</th><th>asked by</th><th>state</th><th>since (ms since epoch)</th></tr>");
    for row in &fleet.history {
        let _ = write!(
            html,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            html_escape(&row.cell),
            html_escape(&row.version),
            row.rollout,
            html_escape(&row.requested_by),
            html_escape(&row.state),
            row.since_unix_ms
        );
    }
    let _ = write!(
        html,
        "</table><details><summary>The registry's audit history ({} entries)</summary><table><tr><th>#</th><th>who</th><th>what</th><th>subject</th><th>detail</th></tr>",
        fleet.audit.len()
    );
    for entry in &fleet.audit {
        let _ = write!(
            html,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            entry.id,
            html_escape(&entry.actor),
            html_escape(&entry.action),
            html_escape(&entry.subject),
            html_escape(&entry.detail)
        );
    }
    html.push_str("</table></details>");
}

fn rows_table(html: &mut String, rows: &[Row]) {
    html.push_str("<table><tr><th>start</th><th>x, y (mm)</th><th>lamps</th><th>terminated</th><th>error (mm)</th><th>error (deg)</th><th>steps</th><th>why it stopped</th></tr>");
    for row in rows {
        let _ = write!(
            html,
            "<tr><td>{}</td><td>{:.0}, {:.0}</td><td>{}</td><td>{}</td><td>{:.2}</td><td>{:.1}</td><td>{}</td><td>{}</td></tr>",
            html_escape(&row.label),
            row.result.start[0],
            row.result.start[1],
            row.lamps.as_str(),
            if row.result.terminated { "yes" } else { "no" },
            row.result.positional_error_mm,
            row.result.orientational_error_deg,
            row.result.steps,
            html_escape(&row.result.cause_text)
        );
    }
    html.push_str("</table>");
}

/// `text` as HTML text or attribute value: `&`, `<`, `>`, and both
/// quotes escaped.
fn html_escape(text: &str) -> String {
    let mut escaped = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '&' => escaped.push_str("&amp;"),
            '<' => escaped.push_str("&lt;"),
            '>' => escaped.push_str("&gt;"),
            '"' => escaped.push_str("&quot;"),
            '\'' => escaped.push_str("&#39;"),
            c => escaped.push(c),
        }
    }
    escaped
}

/// Writes `DIR/index.html` and its figures.
pub fn write(dir: &Path, summary: &Summary) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let svg = |name: &str, text: String| {
        vtp_files::write_atomically(&dir.join(name), text.as_bytes(), vtp_files::Access::Shared)
    };
    svg("starts.svg", figures::starts(summary)?)?;
    svg("paths.svg", figures::paths(summary)?)?;
    pca_figure(summary, &dir.join("pca.png"))?;
    let curve = summary
        .models
        .first()
        .map_or(&[][..], |model| &model.residual_curve[..]);
    svg("residual.svg", figures::residual(curve)?)?;
    let calibrated = match summary.models.first().map(|m| figure4::svg(&m.model)) {
        Some(Some(text)) => {
            svg("fig4.svg", text?)?;
            true
        }
        _ => false,
    };
    let loop_bins = loop_histogram(summary);
    svg("loop.svg", figures::loop_timing(&loop_bins)?)?;
    let mut html = String::from(
        "<!doctype html><html><head><meta charset=\"utf-8\"><title>vtp demo report</title><style>\
         body{font-family:sans-serif;max-width:1000px;margin:2em auto;color:#222}\
         table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:3px 8px;font-size:90%}\
         .met{color:#1a7f37}.not{color:#c62828}figure{display:inline-block;margin:1em}figcaption{font-size:85%;max-width:640px}\
         </style></head><body><h1>vtp demo: view-based teaching/playback on simulated cells</h1>",
    );
    html.push_str("<h2>Targets</h2><ul>");
    for target in &summary.targets {
        let _ = write!(
            html,
            "<li class=\"{}\"><b>{}</b> {}: {} (target: {}){}</li>",
            if target.met { "met" } else { "not" },
            if target.met { "met" } else { "NOT MET" },
            html_escape(&target.what),
            html_escape(&target.ours),
            html_escape(&target.target),
            target.why_not.as_ref().map_or(String::new(), |why| format!(
                "<br><small>how those playbacks ended: {}</small>",
                html_escape(why)
            ))
        );
    }
    html.push_str("</ul>");
    let _ = write!(
        html,
        "<h2>Fig. 6 and 7: from the demonstrations' starts and their midpoint</h2><p>The paper: {} and {} mm from the demonstrations' starts; conventional teaching/playback {} mm.</p>",
        paper::ERROR_DEMONSTRATION_STARTS_MM[0],
        paper::ERROR_DEMONSTRATION_STARTS_MM[1],
        paper::CONVENTIONAL_MM
    );
    rows_table(&mut html, &summary.tables.demonstration_starts);
    html.push_str("<h2>Fig. 8: a spread of starts</h2>");
    rows_table(&mut html, &summary.tables.spread);
    html.push_str("<figure><img src=\"starts.svg\"><figcaption>Where each playback of the two-demonstration model started (the block's centre), coloured by where eq. 3 left it; the goal and the demonstrations' starts are marked, the latter with our error beside the paper's.</figcaption></figure>");
    let _ = write!(
        html,
        "<h2>Table I: lighting, demonstration 1 only</h2><p>The paper, darker light: without measures not terminated; normalization {} mm; diversification {} mm.</p>",
        paper::NORMALIZE_DARKER_MM,
        paper::DIVERSIFY_DARKER_MM
    );
    rows_table(&mut html, &summary.tables.lighting);
    html.push_str("<h2 id=\"trust\">Trust: seeded starts turned up to 10 deg, half from the home pose</h2><p>What false successes and stops are counted on (with every other closed-loop playback above).</p>");
    rows_table(&mut html, &summary.tables.trust);
    if calibrated && let Some(model) = summary.models.first() {
        let _ = write!(
            html,
            "<h2 id=\"fig4\">Fig. 4: eq. 3 calibrated from the demonstrations</h2><figure><img src=\"fig4.svg\"><figcaption>Every frame of each demonstration's final approach of the two-demonstration model: its view error dE_S against its hand distance dE_P from where that demonstration ended. T_P is the tolerance ({:.2} mm); T_S ({:.0}) is where the approaches cross it. Playback ends at the view's closest approach inside both, not at the first crossing. The paper chose T_S = {} and T_P = {} mm by hand from such curves.</figcaption></figure>",
            model.model.termination.position_threshold_mm,
            model.model.termination.score_threshold,
            paper::T_S,
            paper::T_P_MM
        );
    }
    html.push_str("<figure><img src=\"paths.svg\"><figcaption>Fig. 12: the hand's paths, same frame as above: teaching (every demonstration, cell 2's included), playback of the two-demonstration model from the demonstrations' starts and their midpoint, and the lighting models under darker lamps.</figcaption></figure>");
    html.push_str("<h2>The model</h2><figure><img src=\"pca.png\"><figcaption>The mean image and the first four principal components of the two-demonstration model (half resolution; components scaled symmetrically, mid-grey is zero).</figcaption></figure>");
    html.push_str("<figure><img src=\"residual.svg\"><figcaption>The BPM residual of the two-demonstration model against epochs, as the training job reported it.</figcaption></figure>");
    let _ = write!(
        html,
        "<h2 id=\"timings\">Offline timings</h2><p>The paper: PCA {} s and BPM {} s on a 2009 Core 2 Quad.</p><table><tr><th>model</th><th>lighting</th><th>frames</th><th>PCA (s)</th><th>BPM (s)</th><th>epochs</th><th>playback tick median / p99 (ms)</th></tr>",
        paper::PCA_SECONDS,
        paper::BPM_SECONDS
    );
    for model in &summary.models {
        let ticks: Vec<&Row> = match model.role {
            ModelRole::BothDemonstrations => summary
                .tables
                .demonstration_starts
                .iter()
                .filter(|r| matches!(r.kind, RowKind::Played(_)))
                .collect(),
            ModelRole::DemonstrationOne => summary
                .tables
                .lighting
                .iter()
                .filter(|r| r.kind == RowKind::Lighting(model.lighting))
                .collect(),
            ModelRole::Retrained => summary.fleet_playback.iter().collect(),
        };
        let timing = ticks.first().map_or("-".into(), |r| {
            format!(
                "{:.2} / {:.2}",
                r.result.compute_ms_median, r.result.compute_ms_p99
            )
        });
        let _ = write!(
            html,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{:.2}</td><td>{:.2}</td><td>{}</td><td>{}</td></tr>",
            html_escape(&model.name),
            model.lighting.as_str(),
            model.frames,
            model.pca_seconds,
            model.bpm_seconds,
            model.epochs,
            timing
        );
    }
    html.push_str("</table>");
    let ticks: u32 = loop_bins.iter().sum();
    let _ = write!(
        html,
        "<figure><img src=\"loop.svg\"><figcaption>Loop timing: computation per playback tick (frame to factor scores to network to clamped target), {} ticks of every playback above, in {} ms bins; the red bar counts every longer tick ({}). The 30 Hz period is 33.3 ms.</figcaption></figure>",
        ticks,
        COMPUTE_HISTOGRAM_BIN_MS,
        loop_bins.last().copied().unwrap_or(0)
    );
    fleet_section(&mut html, summary);
    let _ = write!(
        html,
        "<p>Streaming: {} records stored at the trainer ({} by back-fill, {} duplicates dropped).</p></body></html>",
        summary.ingest.records_committed,
        summary.ingest.records_backfilled,
        summary.ingest.duplicates_dropped
    );
    Ok(vtp_files::write_atomically(
        &dir.join("index.html"),
        html.as_bytes(),
        vtp_files::Access::Shared,
    )?)
}

#[cfg(test)]
mod tests {
    #[test]
    fn html_escape_leaves_no_markup_and_no_open_attribute() {
        assert_eq!(
            super::html_escape(r#"<b a="x" b='y'>&amp;"#),
            "&lt;b a=&quot;x&quot; b=&#39;y&#39;&gt;&amp;amp;"
        );
        assert_eq!(super::html_escape("cell-1: 0.26 mm"), "cell-1: 0.26 mm");
    }
}
