//! Where a simulated cell can start: the block on the table, where the
//! camera sees it and the arm reaches it, and the hand within the arm's
//! reach. A start outside is refused before the cell is built (with the
//! limit it broke), instead of running into a controller alarm, a camera
//! that gets no frames, or a block that falls off the table.

use crate::camera::{Camera, CameraConfig, HEIGHT, WIDTH};
use crate::controller::ControllerConfig;
use crate::lamps::Lamps;
use crate::world::{BLOCK_SIZE_MM, BlockPose, TABLE_EXTENT_MM};

/// Why a start cannot be simulated.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum StartError {
    #[error(
        "the block at {x:.0}, {y:.0} mm is not on the simulated table: its footprint must lie within x {:.0} to {:.0} mm and y {:.0} to {:.0} mm",
        TABLE_EXTENT_MM[0][0], TABLE_EXTENT_MM[0][1], TABLE_EXTENT_MM[1][0], TABLE_EXTENT_MM[1][1]
    )]
    OffTable { x: f32, y: f32 },
    #[error(
        "the block at {x:.0}, {y:.0} mm is {radius:.0} mm from the robot's base axis; the arm reaches {min:.0}-{max:.0} mm, so it could not push it (a start must be on the simulated table, x {:.0} to {:.0} mm and y {:.0} to {:.0} mm, within that reach)",
        TABLE_EXTENT_MM[0][0], TABLE_EXTENT_MM[0][1], TABLE_EXTENT_MM[1][0], TABLE_EXTENT_MM[1][1]
    )]
    BlockOutOfReach {
        x: f32,
        y: f32,
        radius: f32,
        min: f32,
        max: f32,
    },
    #[error(
        "the block at {x:.0}, {y:.0} mm is outside the simulated camera's view (it sees the table around 295, 15 mm)"
    )]
    OutOfView { x: f32, y: f32 },
    #[error(
        "the hand start {x:.0}, {y:.0} mm is {radius:.0} mm from the robot's base axis; the arm reaches {min:.0}-{max:.0} mm"
    )]
    HandOutOfReach {
        x: f32,
        y: f32,
        radius: f32,
        min: f32,
        max: f32,
    },
    #[error("the block's angle {0} degrees is not a sane angle (give -360 to 360)")]
    Angle(f32),
}

/// The block's corners on the table, mm.
fn corners(block: BlockPose) -> [[f32; 2]; 4] {
    let (sin, cos) = block.theta_rad.sin_cos();
    let [half_x, half_y] = [BLOCK_SIZE_MM[0] / 2.0, BLOCK_SIZE_MM[1] / 2.0];
    [[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]].map(|[sx, sy]| {
        let (dx, dy) = (sx * half_x, sy * half_y);
        [
            block.x_mm + dx * cos - dy * sin,
            block.y_mm + dx * sin + dy * cos,
        ]
    })
}

/// Checks a start of the default simulated cell (its camera, its
/// controller's reach): the block and the hand (x, y mm).
pub fn check_start(block: BlockPose, hand_mm: [f32; 2]) -> Result<(), StartError> {
    let degrees = block.theta_rad.to_degrees();
    if !(degrees.is_finite() && degrees.abs() <= 360.0) {
        return Err(StartError::Angle(degrees));
    }
    let (x, y) = (block.x_mm, block.y_mm);
    let [[min_x, max_x], [min_y, max_y]] = TABLE_EXTENT_MM;
    let on_table =
        |[cx, cy]: [f32; 2]| (min_x..=max_x).contains(&cx) && (min_y..=max_y).contains(&cy);
    if !corners(block).into_iter().all(on_table) {
        return Err(StartError::OffTable { x, y });
    }
    let reach = ControllerConfig::default();
    let (min, max) = (reach.min_reach_mm, reach.reach_mm);
    let radius = x.hypot(y);
    if !(min..=max).contains(&radius) {
        return Err(StartError::BlockOutOfReach {
            x,
            y,
            radius,
            min,
            max,
        });
    }
    let camera = Camera::new(CameraConfig::default(), Lamps::original());
    let in_view = corners(block).into_iter().all(|[cx, cy]| {
        camera
            .project([cx, cy, BLOCK_SIZE_MM[2]])
            .is_some_and(|([u, v], _)| {
                (0.0..WIDTH as f32).contains(&u) && (0.0..HEIGHT as f32).contains(&v)
            })
    });
    if !in_view {
        return Err(StartError::OutOfView { x, y });
    }
    let [hx, hy] = hand_mm;
    let radius = hx.hypot(hy);
    if !(min..=max).contains(&radius) {
        return Err(StartError::HandOutOfReach {
            x: hx,
            y: hy,
            radius,
            min,
            max,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn block(x: f32, y: f32, degrees: f32) -> BlockPose {
        BlockPose {
            x_mm: x,
            y_mm: y,
            theta_rad: degrees.to_radians(),
        }
    }

    #[test]
    fn the_paper_starts_are_accepted_and_the_probes_are_refused_with_the_limit() {
        // The demonstrations' starts, the goal and the README's example.
        for (x, y, hand) in [
            (265.0, -10.0, [200.0, -30.0]),
            (265.0, 40.0, [200.0, 50.0]),
            (
                crate::scenario::GOAL_MM[0],
                crate::scenario::GOAL_MM[1],
                [270.0, -5.0],
            ),
            (300.0, -10.0, [240.0, -20.0]),
        ] {
            assert_eq!(check_start(block(x, y, 0.0), hand), Ok(()), "{x}, {y}");
        }
        // The probe's start "1,2,3": by the base, out of the arm's reach.
        let error = check_start(block(1.0, 2.0, 3.0), [-64.0, -18.0]).unwrap_err();
        assert!(
            matches!(error, StartError::BlockOutOfReach { .. }),
            "{error}"
        );
        assert!(error.to_string().contains("120-418 mm"), "{error}");
        // Off the table: the table's extent in the message.
        let error = check_start(block(2000.0, 0.0, 0.0), [300.0, 0.0]).unwrap_err();
        assert!(matches!(error, StartError::OffTable { .. }), "{error}");
        assert!(
            error
                .to_string()
                .contains("x -200 to 800 mm and y -500 to 500 mm"),
            "{error}"
        );
        // On the table and in reach, but where the camera does not look.
        let error = check_start(block(0.0, -400.0, 0.0), [0.0, -330.0]).unwrap_err();
        assert!(matches!(error, StartError::OutOfView { .. }), "{error}");
        // The hand out of reach.
        let error = check_start(block(265.0, -10.0, 0.0), [600.0, -30.0]).unwrap_err();
        assert!(
            matches!(error, StartError::HandOutOfReach { .. }),
            "{error}"
        );
        assert!(matches!(
            check_start(block(265.0, -10.0, 1e30), [200.0, -30.0]),
            Err(StartError::Angle(_))
        ));
    }
}
