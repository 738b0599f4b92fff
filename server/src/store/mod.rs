//! Replay store.
