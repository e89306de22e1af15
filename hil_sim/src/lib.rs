//! The intersection plant the RSU is trained, tested and judged in: an unsignalized junction
//! where corner buildings and other vehicles hide conflicting traffic from a car's own sensors,
//! while the RSU's bird's-eye view sees everything.
//!
//! - [`map`]: the map model (lanes, movements, conflict zones, right-of-way, crosswalks,
//!   buildings), the built-in `cross4` and `skew`, and [`sumo`] networks (CARLA's towns built
//!   in, e.g. `town03:730`, or a file); [`map::load`] takes `--map`.
//! - [`vehicle`] (kinematic bicycle, IDM, pure pursuit), [`world`] (human drivers, pedestrians,
//!   collisions), [`sensors`] (BEV → `runtime::wire::BevFrame`, onboard views with occlusion),
//!   [`v2i`] (latency, loss, watchdog).
//! - [`scenario`] (seeded episode schedules), [`controllers`] (`rule`, `rule-bev`, `aim`),
//!   [`episode`] (the runner, outcomes and metrics, batches over threads and their summary),
//!   [`reward`] (the paper's terms), [`env`](mod@env) (the RL interface: reset / step over N
//!   environments with `runtime::obs` observations).
//! - [`sil`]: the RSU runtime as a controller, in-process (`policy`) or as an `rsu serve`
//!   process over iceoryx2 (software in the loop).
//! - [`record`], [`render`] (SVG) and [`dataset`] (inD-format CSV).
//! - [`progress`]: the progress every long command shows on stderr (a bar on a terminal, a
//!   line now and then in logs, nothing with `--json`).
//!
//! ```
//! use hil_sim::{config::SimConfig, controllers, episode, map};
//!
//! let setup = episode::Setup::new(map::load("cross4").unwrap(), SimConfig::default());
//! let mut rule = controllers::by_name("rule").unwrap();
//! let (result, _) = episode::run(&setup, rule.as_mut(), 1, 7, false);
//! assert!(result.vehicle_steps > 0);
//! ```
#![warn(missing_docs)]

pub mod config;
pub mod controllers;
pub mod dataset;
pub mod env;
pub mod episode;
pub mod geom;
pub mod map;
pub mod progress;
pub mod record;
pub mod render;
pub mod reward;
pub mod scenario;
pub mod sensors;
pub mod sil;
pub mod stats;
pub mod sumo;
pub mod v2i;
pub mod vehicle;
pub mod world;
