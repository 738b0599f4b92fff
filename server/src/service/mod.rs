//! Zenoh service.
