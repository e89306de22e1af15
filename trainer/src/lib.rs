//! Training of the RSU's role policies.
//!
//! The offline stage (issue 5), in data-flow order:
//!
//! - [`ind`]: the reader of inD-format recordings (the real dataset, and hil_sim's synthetic
//!   ones).
//! - [`frames`]: tracks resampled to 10 Hz, vehicles' roles from their paths, and the BEV frames
//!   the runtime's observation builder reads.
//! - [`transitions`]: actions estimated from consecutive states, the route a track follows, and
//!   observations built with the runtime's builder.
//! - [`scenes`]: one recorded vehicle's pass through the junction with the reward of every step
//!   (hil_sim's reward function), and the log-replay in which a policy drives it instead.
//! - [`nn`]: the layer library on `ndarray` (Linear, LayerNorm, masked multi-head attention,
//!   ReLU, tanh, MSE, Huber, logsumexp, softmax, Gaussian log-probability and entropy, Adam),
//!   each layer with its backward pass and a finite-difference gradient test.
//! - [`cql`]: conservative Q-learning with behaviour cloning for one role (paper eqs. 5–6).
//! - [`offline`]: the stage end to end — data split, training, export to weight files, and
//!   `reward_vs_dataset_pct`; [`plot`] draws its curves. The binary `rsu-train offline` runs it.
//!
//! The online stage (issue 6):
//!
//! - [`mappo`]: multi-agent PPO with role actors, a shared centralised critic, self-attention
//!   and prioritized replay, on hil_sim's RL interface.
//! - [`online`]: the stage end to end (curriculum, rollouts, updates, log rows); the binary
//!   `rsu-train online` runs it.
//!
//! Ours, between the two: [`dagger`] (imitation of the plant's privileged expert on the states
//! the actors' own driving visits; `rsu-train dagger`).
//!
//! Evaluation: [`eval`] judges a policy on the deployed code path (the runtime in-process as
//! the controller of seeded hil_sim episodes, over threads); `rsu-train eval` runs it.
#![warn(missing_docs)]

pub mod cql;
pub mod dagger;
pub mod eval;
pub mod frames;
pub mod ind;
pub mod mappo;
pub mod nn;
pub mod offline;
pub mod online;
pub mod plot;
pub mod scenes;
pub mod transitions;
