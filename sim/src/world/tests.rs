use super::*;

const START: BlockPose = BlockPose {
    x_mm: 300.0,
    y_mm: 0.0,
    theta_rad: 0.0,
};

/// Pushes along +x from behind the block's short face, offset `lateral_mm`
/// from its centre line, for `frames` frames at `speed_mm` per frame.
fn push(config: &WorldConfig, lateral_mm: f32, frames: usize, speed_mm: f32) -> World {
    let contact_x = START.x_mm - BLOCK_SIZE_MM[0] / 2.0 - HAND_RADIUS_MM - 3.0;
    let mut world = World::new(config, START, [contact_x, lateral_mm]);
    let mut hand = world.hand_mm();
    for _ in 0..frames {
        hand[0] += speed_mm;
        world.step(hand);
    }
    world
}

#[test]
fn an_unpushed_block_stays_put() {
    let mut world = World::new(&WorldConfig::default(), START, [150.0, 100.0]);
    for _ in 0..90 {
        world.step([150.0, 100.0]);
    }
    let block = world.block();
    assert!(block.distance_mm(&START) < 0.05, "{block:?}");
    assert!(block.theta_rad.abs() < 0.002, "{block:?}");
    assert!(
        (world.block_height_mm() - 15.0).abs() < 0.6,
        "{}",
        world.block_height_mm()
    );
}

#[test]
fn a_push_through_the_centre_travels_without_turning_much() {
    let world = push(&WorldConfig::default(), 0.0, 120, 1.0);
    let block = world.block();
    let travelled = block.x_mm - START.x_mm;
    // The hand travelled 120 mm and touched after 3: the block went ~117.
    assert!(
        (travelled - 117.0).abs() < 3.0,
        "travelled {travelled} mm: {block:?}"
    );
    assert!(block.y_mm.abs() < 2.0, "{block:?}");
    assert!(block.theta_rad.abs().to_degrees() < 3.0, "{block:?}");
}

#[test]
fn a_push_off_centre_turns_the_block() {
    let world = push(&WorldConfig::default(), 9.0, 120, 1.0);
    let block = world.block();
    assert!(block.theta_rad.abs().to_degrees() > 10.0, "{block:?}");
}

#[test]
fn friction_changes_the_outcome() {
    let slippery = push(&WorldConfig::default(), 9.0, 120, 1.0).block();
    let grippy = push(
        &WorldConfig {
            hand_block_friction: 0.8,
            ..WorldConfig::default()
        },
        9.0,
        120,
        1.0,
    )
    .block();
    let difference = slippery.angle_error_rad(&grippy).to_degrees();
    assert!(
        difference > 2.0,
        "slippery {slippery:?} vs grippy {grippy:?}"
    );
}

#[test]
fn deterministic() {
    let a = push(&WorldConfig::default(), 5.0, 60, 1.2).block();
    let b = push(&WorldConfig::default(), 5.0, 60, 1.2).block();
    assert_eq!(a, b);
}

#[test]
fn variation_is_seeded_and_bounded() {
    assert_eq!(Variation::of(3), Variation::of(3));
    assert_ne!(Variation::of(3), Variation::of(4));
    for seed in 0..200 {
        let variation = Variation::of(seed);
        assert!((0.85..=1.15).contains(&variation.block_table_factor));
        assert!((0.85..=1.15).contains(&variation.hand_block_factor));
        let placed = variation.place(START);
        assert!(placed.distance_mm(&START) <= 1.0);
        assert!(placed.angle_error_rad(&START).to_degrees() <= 0.71);
    }
    // Different friction, different outcome of the same push.
    let a = push(
        &Variation::of(1).apply(&WorldConfig::default()),
        9.0,
        120,
        1.0,
    )
    .block();
    let b = push(
        &Variation::of(2).apply(&WorldConfig::default()),
        9.0,
        120,
        1.0,
    )
    .block();
    assert_ne!(a, b);
}
