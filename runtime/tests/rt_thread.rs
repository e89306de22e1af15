//! The RSU service's RT thread allocates nothing: 10,000 ticks through the real RT loop
//! ([`RtWorker::run`] on its own thread, fed and drained through `rtrb` rings as the I/O thread
//! does), counted by a counting global allocator and reported in the tick records that feed the
//! service's telemetry (`rt_allocations`).
//!
//! Its own test binary, so the allocator below is the global one.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use runtime::alloc_count::CountingAllocator;
use runtime::controller::Controller;
use runtime::deadline::{Clock, MonotonicClock};
use runtime::policy::{random_weights, Architecture, Policy};
use runtime::service::{RtAnswer, RtJob, RtWorker, TickRecord};
use runtime::synthetic;
use runtime::wire::flags;
use weights::Role;

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

#[test]
fn ten_thousand_rt_thread_ticks_allocate_nothing_and_answer_every_job_in_order() {
    assert!(runtime::alloc_count::is_installed());
    let arch = Architecture::default();
    let policies = Role::ALL.map(|r| Policy::new(&random_weights(r, 2, &arch)).unwrap());
    let map = synthetic::cross_map();
    let mut frames: Vec<_> = (0..32)
        .map(|s| synthetic::busy_frame(s, 3, [3, 12, 40, 64][s as usize % 4], &map))
        .collect();
    frames[5].cavs[1].route_exit = 99; // one bad report
    frames[9].objects[2].vx = f32::NAN; // a refused frame
    frames[13].map_id = 77; // another junction's frame
    let controller = Controller::new(map, policies).unwrap();
    let clock = MonotonicClock::new();
    let worker = RtWorker::new(controller, clock, 1, 0);

    let (mut jobs_tx, jobs_rx) = rtrb::RingBuffer::<RtJob>::new(8);
    let (answers_tx, mut answers_rx) = rtrb::RingBuffer::<RtAnswer>::new(8);
    let (records_tx, mut records_rx) = rtrb::RingBuffer::<TickRecord>::new(64);
    let stop = AtomicBool::new(false);
    let dropped = AtomicU64::new(0);
    let me = std::thread::current();
    let (warm, total) = (500u64, 10_500u64);
    let mut after_warmup = None;
    let mut last = None;
    std::thread::scope(|s| {
        let rt = s.spawn(|| worker.run(jobs_rx, answers_tx, records_tx, me, &stop, &dropped, None));
        for i in 0..total {
            let mut frame = frames[i as usize % frames.len()];
            frame.seq = i + 1;
            let job = RtJob {
                frame,
                deadline_ns: clock.now_ns() + 1_000_000_000,
                job: i + 1,
            };
            assert!(jobs_tx.push(job).is_ok());
            rt.thread().unpark();
            let answer = loop {
                if let Ok(a) = answers_rx.pop() {
                    break a;
                }
                std::thread::park_timeout(Duration::from_millis(10));
            };
            assert_eq!(
                (answer.cmd.seq, answer.job),
                (i + 1, i + 1),
                "answers come in order"
            );
            assert!(!answer.late);
            let invalid = answer.cmd.flags & flags::INVALID_INPUT != 0;
            assert_eq!(invalid, matches!(i as usize % frames.len(), 9 | 13));
            while let Ok(r) = records_rx.pop() {
                if r.seq == warm {
                    after_warmup = Some(r.allocs);
                }
                last = Some(r);
            }
        }
        stop.store(true, Ordering::Release);
        rt.thread().unpark();
        rt.join().unwrap();
    });
    while let Ok(r) = records_rx.pop() {
        last = Some(r);
    }
    let last = last.expect("tick records");
    assert_eq!(last.seq, total);
    assert_eq!(dropped.load(Ordering::Relaxed), 0, "no record was lost");
    let warm_counts = after_warmup.expect("the warm-up's last record");
    let timed = last.allocs.since(warm_counts);
    assert_eq!(
        (timed.allocs, timed.frees),
        (0, 0),
        "10,000 ticks after warm-up"
    );
    // Not even the warm-up allocated: the RT loop needs nothing after start-up.
    assert_eq!((last.allocs.allocs, last.allocs.frees), (0, 0));
}
