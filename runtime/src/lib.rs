//! The RSU runtime: everything that runs on the roadside unit.
//!
//! - [`wire`]: the frames exchanged over shared memory ([`wire::BevFrame`] in,
//!   [`wire::CommandFrame`] out).
//! - [`obs`]: the observation builder (paper eq. 1), the project's only observation code.
//! - [`geometry`]: the junction geometry the builder needs ([`geometry::JunctionGeometry`]).
//! - [`policy`]: the allocation-free role policy forward pass (MLP + masked multi-head
//!   self-attention + tanh head) and its f64 reference.
//! - [`controller`]: one tick, frame → observations → role policies → safety filter → commands.
//! - [`safety`]: the safety filter (constant-velocity prediction, brake when it still helps).
//! - [`deadline`]: the deadline monitor (deadlines, sequence checks, stale input) on a [`deadline::Clock`].
//! - [`service`]: the RSU service `rsu serve` (iceoryx2 I/O, RT and telemetry threads) and its
//!   client; [`telemetry`] its histograms and counters; [`os`] memory locking, RT priority,
//!   signals; [`mapfile`] the junction map file it reads.
//! - [`alloc_count`], [`rng`], [`synthetic`]: a counting allocator, the project's seeded RNG, and
//!   synthetic scenes for tests and benchmarks.
//!
//! Set-up (loading weights, sizing buffers) is separate from the hot path: after
//! [`controller::Controller::new`], [`controller::Controller::process`] computes into memory the
//! caller owns and never allocates.
//!
//! ```
//! use runtime::controller::Controller;
//! use runtime::policy::{random_weights, Architecture, Policy};
//! use runtime::synthetic;
//! use runtime::wire::CommandFrame;
//! use weights::Role;
//!
//! let arch = Architecture::default();
//! let policies = Role::ALL.map(|r| Policy::new(&random_weights(r, 1, &arch)).unwrap());
//! let mut rsu = Controller::new(synthetic::cross_map(), policies).unwrap();
//! let frame = synthetic::busy_frame(1, 3, 40, rsu.map());
//! let mut out = CommandFrame::EMPTY;
//! let summary = rsu.process(&frame, &mut out);
//! assert_eq!((summary.served, out.cav_count), (3, 3));
//! ```
#![warn(missing_docs)]

pub mod alloc_count;
pub mod controller;
pub mod deadline;
pub mod geometry;
pub mod mapfile;
pub mod obs;
pub mod os;
pub mod policy;
pub mod rng;
pub mod safety;
pub mod service;
pub mod synthetic;
pub mod telemetry;
pub mod wire;
