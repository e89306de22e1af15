//! Training of the RSU's role policies.
//!
//! Not built yet: the offline stage (inD reader, CQL + BC) arrives with issue 5 and the online
//! stage (MAPPO) with issue 6. The crate exists so the workspace has its final shape.
#![warn(missing_docs)]
