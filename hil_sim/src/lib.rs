//! The intersection plant the RSU is trained, tested and judged in.
//!
//! Not built yet: maps, vehicles, background traffic, pedestrians, sensors, the V2I channel and
//! episodes arrive with issue 3. The crate exists so the workspace has its final shape.
#![warn(missing_docs)]
