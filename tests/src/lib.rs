//! # foresight-e2e
//!
//! End-to-end tests (in `tests/`): the real `foresightd` and `foresight` binaries and
//! clients over real Zenoh. The library is empty; the helpers the tests share are the
//! `foresight-testkit` crate (`tests/testkit`), which the client's tests use too.
