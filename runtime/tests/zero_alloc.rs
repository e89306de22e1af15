//! The RT path never touches the heap: 10,000 ticks (observation + policy for 3 CAVs) after
//! warm-up, counted by a counting global allocator, make zero allocations and zero frees.
//!
//! This file is its own test binary so the allocator below is the global one; counts are per
//! thread, so the test harness's own threads do not disturb them.

use runtime::alloc_count::{self, CountingAllocator};
use runtime::controller::Controller;
use runtime::policy::{random_weights, Architecture, Policy};
use runtime::synthetic;
use runtime::wire::CommandFrame;
use weights::Role;

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

#[test]
fn ten_thousand_ticks_for_three_cavs_allocate_nothing() {
    // The counter works: a heap allocation on this thread is seen.
    let before = alloc_count::thread_counts();
    let v = std::hint::black_box(vec![1u8; 100]);
    drop(v);
    let seen = alloc_count::thread_counts().since(before);
    assert_eq!(
        (seen.allocs, seen.frees),
        (1, 1),
        "the counting allocator is live"
    );

    let arch = Architecture::default();
    let policies = Role::ALL.map(|r| Policy::new(&random_weights(r, 3, &arch)).unwrap());
    let map = synthetic::cross_map();
    // Frames with every role, with and without pedestrians, some with a bad CAV report and some
    // that fail validation, so the error paths are counted too.
    let mut frames: Vec<_> = (0..32)
        .map(|s| synthetic::busy_frame(s, 3, [3, 12, 40, 64][s as usize % 4], &map))
        .collect();
    frames[5].cavs[1].route_exit = 99;
    frames[9].objects[2].vx = f32::NAN;
    let mut rsu = Controller::new(map, policies).unwrap();
    let mut out = CommandFrame::EMPTY;
    for f in frames.iter().cycle().take(500) {
        rsu.process(f, &mut out);
    }

    let before = alloc_count::thread_counts();
    let mut served = 0u64;
    for f in frames.iter().cycle().take(10_000) {
        served += u64::from(rsu.process(std::hint::black_box(f), &mut out).served);
    }
    let counts = alloc_count::thread_counts().since(before);
    assert_eq!(counts.allocs, 0, "allocations in 10,000 ticks");
    assert_eq!(counts.frees, 0, "frees in 10,000 ticks");
    // And the ticks did the work: every CAV of every good frame was served by its policy.
    let expected: u64 = (0..10_000)
        .map(|i| match i % frames.len() {
            9 => 0, // refused frame
            5 => 2, // one bad report
            _ => 3,
        })
        .sum();
    assert_eq!(served, expected);
}
