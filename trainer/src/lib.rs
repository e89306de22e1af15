//! Training of the RSU's role policies.
//!
//! - [`ind`]: the reader of inD-format recordings (the real dataset, and hil_sim's synthetic
//!   ones), the first step of the offline stage (issue 5).
//! - [`frames`]: tracks resampled to 10 Hz, vehicles' roles from their paths, and the BEV frames
//!   the runtime's observation builder reads.
//! - [`nn`]: the layer library on `ndarray` (Linear, ReLU, tanh, MSE, Huber, Adam so far), each
//!   layer with its backward pass and a finite-difference gradient test.
//! - [`transitions`]: actions estimated from consecutive states, the route a track follows, and
//!   its observations built with the runtime's builder.
//!
//! Still to come: transitions, CQL + BC (issue 5) and the online MAPPO stage (issue 6).
#![warn(missing_docs)]

pub mod cql;
pub mod frames;
pub mod ind;
pub mod nn;
pub mod plot;
pub mod scenes;
pub mod transitions;
