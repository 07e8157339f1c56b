use super::*;

const START: BlockPose = BlockPose {
    x_mm: 300.0,
    y_mm: 0.0,
    theta_rad: 0.0,
};

/// Pushes along +x from behind the block's short face, offset `lateral_mm`
/// from its centre line, for `frames` frames at `speed_mm` per frame.
fn push(config: &WorldConfig, lateral_mm: f32, frames: usize, speed_mm: f32) -> World {
    let [x, _] = world_start();
    push_world(World::new(config, START, [x, lateral_mm]), frames, speed_mm)
}

/// The hand 3 mm behind touching the block's back face with its flares.
fn world_start() -> [f32; 2] {
    [
        START.x_mm - BLOCK_SIZE_MM[0] / 2.0 - hand_reach_mm() - 3.0,
        0.0,
    ]
}

fn push_world(mut world: World, frames: usize, speed_mm: f32) -> World {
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
    // The hand travelled 120 mm and touched the back plate after 3 plus
    // the flares' reach beyond it.
    let expected = 120.0 - 3.0 - (hand_reach_mm() - HAND_THICKNESS_MM / 2.0);
    assert!(
        (travelled - expected).abs() < 1.0,
        "travelled {travelled} mm: {block:?}"
    );
    assert!(block.y_mm.abs() < 2.0, "{block:?}");
    assert!(block.theta_rad.abs().to_degrees() < 3.0, "{block:?}");
}

#[test]
fn a_block_met_off_centre_is_centred_and_squared_up_by_the_cradle() {
    // 4 mm off: inside the flares' reach; the block's end slides down a
    // flare into the slot (1 mm play each side) and sits flat on the plate.
    let world = push(&WorldConfig::default(), 4.0, 120, 1.0);
    let block = world.block();
    let across = block.y_mm - world.hand_mm()[1];
    assert!(across.abs() <= 1.1, "{across} mm across: {block:?}");
    assert!(block.theta_rad.abs().to_degrees() < 0.5, "{block:?}");
    let turned = World::new(
        &WorldConfig::default(),
        BlockPose {
            theta_rad: 5f32.to_radians(),
            ..START
        },
        world_start(),
    );
    let squared = push_world(turned, 120, 1.0).block();
    assert!(squared.theta_rad.abs().to_degrees() < 0.5, "{squared:?}");
}

#[test]
fn a_block_met_outside_the_flares_turns() {
    let world = push(&WorldConfig::default(), 9.0, 120, 1.0);
    let block = world.block();
    assert!(block.theta_rad.abs().to_degrees() > 10.0, "{block:?}");
}

#[test]
fn the_cradle_carries_the_block_sideways_by_its_flare_not_by_friction() {
    // A push 20 degrees off straight ahead, as the demonstrations' are:
    // the block goes with the hand, whether the contact is slippery or not
    // (up to twice the default friction; far grippier, the block sticks
    // to a flare and turns a little).
    let diagonal = |friction: f32| {
        let mut world = World::new(
            &WorldConfig {
                hand_block_friction: friction,
                ..WorldConfig::default()
            },
            START,
            world_start(),
        );
        let mut hand = world.hand_mm();
        let (sin, cos) = 20f32.to_radians().sin_cos();
        for _ in 0..120 {
            hand = [hand[0] + cos, hand[1] + sin];
            world.step(hand);
        }
        (world.block(), world.hand_mm())
    };
    for friction in [0.05, 0.15, 0.3] {
        let (block, hand) = diagonal(friction);
        let across = block.y_mm - hand[1];
        assert!(
            across.abs() <= 1.1,
            "friction {friction}: {across} mm: {block:?}"
        );
        assert!(block.y_mm > 30.0, "friction {friction}: {block:?}");
        assert!(
            block.theta_rad.abs().to_degrees() < 1.0,
            "friction {friction}: {block:?}"
        );
    }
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

#[test]
fn a_block_put_back_rests_where_it_was_put_and_is_pushed_as_before() {
    let pushed = push(&WorldConfig::default(), 0.0, 120, 1.0);
    let mut world = pushed;
    let back = BlockPose {
        x_mm: 265.0,
        y_mm: -12.0,
        theta_rad: 0.1,
    };
    // The hand moved clear first, as a person would have it.
    world.step([150.0, 100.0]);
    world.put_block(back);
    for _ in 0..30 {
        world.step([150.0, 100.0]);
    }
    let rested = world.block();
    assert!(rested.distance_mm(&back) < 0.05, "{rested:?}");
    assert!(
        (rested.theta_rad - back.theta_rad).abs() < 0.002,
        "{rested:?}"
    );
    assert!(
        (world.block_height_mm() - 15.0).abs() < 0.6,
        "{}",
        world.block_height_mm()
    );
}
