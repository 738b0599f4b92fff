//! # Foresight wire protocol
//!
//! Everything two Foresight processes say to each other over Zenoh is defined in this crate:
//! the messages ([`messages`]), the key expressions they travel on ([`keys`]), the codec
//! ([`codec`]) and the validation the daemon applies before it trusts a message
//! ([`validate`]). The crate does no I/O, so a client in any language can be written from
//! these docs alone.
//!
//! ## Encoding
//!
//! Every payload is one message encoded with bincode 2 in its *legacy* configuration:
//! little-endian, fixed-width integers, no framing. The rules, which together with the field
//! order of each struct determine every byte:
//!
//! | Rust type | bytes on the wire |
//! | --- | --- |
//! | `u8`, `u16`, `u32`, `u64` | 1, 2, 4, 8 bytes, little-endian |
//! | `bool` | 1 byte, `0` or `1` |
//! | `f32` | 4 bytes, IEEE-754 binary32, little-endian |
//! | `String` | `u64` byte length, then UTF-8 bytes |
//! | `Vec<T>` | `u64` element count, then the elements |
//! | `Option<T>` | `u8` tag (`0` = none, `1` = some), then `T` if present |
//! | enum | `u32` variant index (the order in the docs, from 0), then the variant's fields |
//! | struct | its fields in declaration order, nothing in between |
//!
//! **Every message starts with `version: u16`** equal to [`PROTOCOL_VERSION`]. A receiver
//! reads those two bytes first and rejects a mismatch with
//! [`ErrorCode::VersionMismatch`] before decoding the rest. A payload must be consumed
//! exactly: trailing bytes are a decode error.
//!
//! ## Replies
//!
//! A successful query is answered with a Zenoh `reply` carrying the answer message; a failed
//! one with a Zenoh `reply_err` whose payload is an [`ErrorReply`]. Error codes are stable
//! ([`ErrorCode`]); new codes are only ever appended.
//!
//! The byte layout of every message is pinned by golden-byte tests in `tests/golden.rs`,
//! which also write `tests/fixtures/golden.json` for the Python client's own tests.

#![warn(missing_docs)]

pub mod codec;
pub mod keys;
pub mod messages;
pub mod validate;

pub use codec::{decode, encode, Message, ProtoError};
pub use keys::Keys;
pub use messages::*;

/// The protocol version every message carries in its first two bytes.
pub const PROTOCOL_VERSION: u16 = 5;

/// Largest payload, in bytes, the daemon accepts or a client should send (16 MiB).
pub const MAX_PAYLOAD_BYTES: usize = 16 * 1024 * 1024;

/// Largest number of transitions in one [`TransitionBatch`].
pub const MAX_BATCH_TRANSITIONS: usize = 4096;

/// Largest observation or action dimension an agent may declare.
pub const MAX_DIM: usize = 4096;

/// Largest planning horizon an agent may declare.
pub const MAX_HORIZON: u32 = 1000;

/// Largest planning budget (trajectories per step) an agent may declare.
pub const MAX_BUDGET: u32 = 100_000;
