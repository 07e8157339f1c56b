//! Diagnostic, not a test: how eq. 2 sees a part at the goal that is
//! turned or off, beside the goal views of a model.
//!
//!     cargo run --release -p vtp-tests --example goal_views -- MODEL.vtpm
//!
//! For the block at the goal (square, turned 3 to 13 deg, or moved 1 to 3 mm)
//! with the hand where each demonstration ended, prints dE_S against
//! that goal and the residual the components leave (RMS over pixels).

use vtp_sim::camera::{Camera, CameraConfig};
use vtp_sim::lamps::Lamps;
use vtp_sim::world::{BlockPose, World, WorldConfig};

fn main() {
    let path = std::env::args().nth(1).expect("a model file");
    let model = vtp_proto::Model::decode(&std::fs::read(&path).unwrap()).unwrap();
    let pca = &model.pca;
    let n = pca.component_count as usize;
    let d = pca.mean.len();
    let lamps: Lamps = std::env::var("LAMPS")
        .unwrap_or_else(|_| "original".into())
        .parse()
        .unwrap();
    let mut camera = Camera::new(CameraConfig::default(), lamps);
    let measure = |camera: &mut Camera, block: BlockPose, hand: [f32; 2]| {
        let world = World::new(&WorldConfig::default(), block, hand);
        let mut frame = camera.render(&world, 0);
        if model.preprocessing == vtp_proto::Preprocessing::Normalize {
            frame = vtp_policy::lighting::normalize(&frame);
        }
        let centred: Vec<f32> = frame
            .iter()
            .zip(&pca.mean)
            .map(|(&p, &m)| p as f32 - m)
            .collect();
        let scores: Vec<f32> = pca
            .components
            .chunks_exact(d)
            .map(|row| row.iter().zip(&centred).map(|(a, b)| a * b).sum())
            .collect();
        let total: f64 = centred.iter().map(|&c| (c as f64).powi(2)).sum();
        let explained: f64 = scores.iter().map(|&s| (s as f64).powi(2)).sum();
        let residual = ((total - explained).max(0.0) / d as f64).sqrt();
        (scores, residual)
    };
    println!(
        "T_S {:.0}  T_P {:.2} mm  {} goals  {n} components",
        model.termination.score_threshold,
        model.termination.position_threshold_mm,
        model.termination.goals.len()
    );
    if let Some(goal) = &model.goal_residual {
        println!(
            "goal residual: floor {:.2}, threshold {:.2}",
            goal.floor, goal.threshold
        );
    }
    for (index, goal) in model.termination.goals.iter().enumerate() {
        println!("goal {index}: hand {:?}", goal.hand_mm);
        for (label, dx, dy, deg) in [
            ("at goal", 0.0, 0.0, 0.0),
            ("turned 3", 0.0, 0.0, 3.0),
            ("turned 6", 0.0, 0.0, 6.0),
            ("turned 10", 0.0, 0.0, 10.0),
            ("turned 13", 0.0, 0.0, 13.0),
            ("turned -13", 0.0, 0.0, -13.0),
            ("x +1", 1.0, 0.0, 0.0),
            ("x +2", 2.0, 0.0, 0.0),
            ("y +2", 0.0, 2.0, 0.0),
            ("y +3", 0.0, 3.0, 0.0),
        ] {
            let block = BlockPose {
                x_mm: 335.0 + dx,
                y_mm: 15.0 + dy,
                theta_rad: (deg as f32).to_radians(),
            };
            let (scores, residual) = measure(&mut camera, block, goal.hand_mm);
            let de_s = vtp_policy::termination::score_error(&scores, &goal.scores);
            println!("  {label:12} dE_S {de_s:7.1}  residual {residual:6.2}");
        }
    }
}
