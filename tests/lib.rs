//! Cross-crate integration tests; the tests themselves are in `tests/tests/`.
