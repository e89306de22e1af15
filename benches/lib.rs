//! Benchmarks of the RSU; see `policy.rs` (criterion) and `peers/` (ONNX Runtime comparison).
