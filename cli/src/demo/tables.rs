//! The demo's summary as tables on the terminal, the paper's figures
//! beside ours.

use super::Summary;
use super::rows::Row;
use vtp_edge::scenario::paper;

fn print_rows(rows: &[Row]) {
    println!(
        "  {:<58} {:<9} {:<16} {:>9} {:>8} {:>6}",
        "start", "lamps", "terminated", "error mm", "err deg", "steps"
    );
    for row in rows {
        let ended = if row.result.false_success {
            "FALSE SUCCESS"
        } else if row.result.terminated {
            "yes"
        } else {
            row.result.cause.name()
        };
        println!(
            "  {:<58} {:<9} {:<16} {:>9.2} {:>8.1} {:>6}",
            format!(
                "{} ({:.0}, {:.0}, {:.0})",
                row.label, row.result.start[0], row.result.start[1], row.result.start[2]
            ),
            row.lamps.as_str(),
            ended,
            row.result.positional_error_mm,
            row.result.orientational_error_deg,
            row.result.steps
        );
    }
}

pub fn print_tables(summary: &Summary) {
    println!(
        "\nFig. 6-7: from the demonstrations' starts and their midpoint (paper: {} and {} mm; conventional {} mm)",
        paper::ERROR_DEMONSTRATION_STARTS_MM[0],
        paper::ERROR_DEMONSTRATION_STARTS_MM[1],
        paper::CONVENTIONAL_MM
    );
    print_rows(&summary.tables.demonstration_starts);
    println!("\nFig. 8: a spread of starts");
    print_rows(&summary.tables.spread);
    println!(
        "\nTable I: demonstration 1 only (paper, darker: none not terminated, normalization {} mm, diversification {} mm)",
        paper::NORMALIZE_DARKER_MM,
        paper::DIVERSIFY_DARKER_MM
    );
    print_rows(&summary.tables.lighting);
    println!(
        "\ntrust: {} seeded starts, blocks in x 255-275, y -20-50 mm, turned up to +-10 deg, half with the hand at home (200, 10)",
        summary.tables.trust.len()
    );
    print_rows(&summary.tables.trust);
    if let Some(model) = summary.models.first()
        && let Some(calibration) = &model.model.calibration
    {
        println!(
            "\neq. 3 calibrated from the demonstrations (Fig. 4): T_S = {:.0}, T_P = {:.2} mm (paper: {}, {} by hand); noise floor {:.1}; ends {} ticks after the closest view",
            model.model.termination.score_threshold,
            model.model.termination.position_threshold_mm,
            paper::T_S,
            paper::T_P_MM,
            calibration.noise_floor,
            calibration.settle_ticks
        );
    }
    println!(
        "\noffline timings (paper: PCA {} s, BPM {} s on a 2009 Core 2 Quad)",
        paper::PCA_SECONDS,
        paper::BPM_SECONDS
    );
    for model in &summary.models {
        println!(
            "  {:<16} {:>4} frames  PCA {:>6.2} s  BPM {:>6.2} s ({} epochs)  {}",
            model.name,
            model.frames,
            model.pca_seconds,
            model.bpm_seconds,
            model.epochs,
            model.file.display()
        );
    }
    println!(
        "\nfleet (registry key {}...; every cell runs only what it signed; every link QUIC with the fleet's certificates through the router's access control, every request and report signed)",
        &summary.fleet.registry_key[..16]
    );
    for step in &summary.fleet.steps {
        println!(
            "  {:<62} {:<8} {:<10} by {:<18} {:>5.2} s",
            step.what, step.version, step.outcome, step.asked_by, step.seconds
        );
    }
    print_rows(&summary.fleet_playback);
    println!("  history (what ran where, who asked):");
    for row in &summary.fleet.history {
        println!(
            "    {:<8} {:<8} rollout {:<3} {:<10} asked by {}",
            row.cell, row.version, row.rollout, row.state, row.requested_by
        );
    }
    println!("\ntargets");
    for target in &summary.targets {
        println!(
            "  [{}] {}: {} (target {})",
            if target.met { "met" } else { "NOT MET" },
            target.what,
            target.ours,
            target.target
        );
        if let Some(why) = &target.why_not {
            println!("      how those playbacks ended: {why}");
        }
    }
    println!(
        "\nreport: {} ({:.0} s in all)",
        summary.report.display(),
        summary.seconds
    );
}
