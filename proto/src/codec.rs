//! Encoding and decoding of messages (see the [crate-level layout](crate#encoding)).

use serde::{de::DeserializeOwned, Serialize};

use crate::messages::*;
use crate::{MAX_PAYLOAD_BYTES, PROTOCOL_VERSION};

/// The bincode configuration of the wire: little-endian, fixed-width integers, with an
/// allocation limit equal to the payload limit.
pub fn config() -> impl bincode::config::Config {
    bincode::config::legacy().with_limit::<MAX_PAYLOAD_BYTES>()
}

/// A wire message: every message begins with its `version: u16`.
pub trait Message: Serialize + DeserializeOwned {
    /// The message's name, for error texts.
    const NAME: &'static str;
}

macro_rules! message {
    ($($t:ty),* $(,)?) => { $(impl Message for $t { const NAME: &'static str = stringify!($t); })* };
}
message!(
    ActRequest,
    ActReply,
    TransitionBatch,
    IngestAck,
    AgentStatus,
    AgentSpec,
    AgentList,
    DeleteAgent,
    ConfigPatch,
    Event,
    ErrorReply,
);

/// A message that could not be decoded or validated, with the stable code to reply with.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{} ({}): {message}", .code.name(), .code.as_u16())]
pub struct ProtoError {
    /// The stable error code.
    pub code: ErrorCode,
    /// What was wrong.
    pub message: String,
}

impl ProtoError {
    /// A new error.
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        Self {
            code,
            message: message.into(),
        }
    }

    /// The error as the payload of a `reply_err`.
    pub fn to_reply(&self) -> ErrorReply {
        ErrorReply::new(self.code, self.message.clone())
    }
}

impl From<ErrorReply> for ProtoError {
    fn from(r: ErrorReply) -> Self {
        let code = ErrorCode::from_u16(r.code).unwrap_or(ErrorCode::Internal);
        ProtoError::new(code, r.message)
    }
}

/// Encodes a message.
pub fn encode<M: Message>(msg: &M) -> Vec<u8> {
    // Serialising plain data into a Vec cannot fail except past the size limit, which only a
    // programming error (a message larger than 16 MiB built by ourselves) can reach.
    bincode::serde::encode_to_vec(msg, config())
        .unwrap_or_else(|e| panic!("encoding {} failed: {e}", M::NAME))
}

/// Reads the protocol version from the first two bytes of a payload.
pub fn peek_version(bytes: &[u8]) -> Option<u16> {
    (bytes.len() >= 2).then(|| u16::from_le_bytes([bytes[0], bytes[1]]))
}

/// Decodes a message, checking size, version and that every byte is consumed.
pub fn decode<M: Message>(bytes: &[u8]) -> Result<M, ProtoError> {
    if bytes.len() > MAX_PAYLOAD_BYTES {
        return Err(ProtoError::new(
            ErrorCode::TooLarge,
            format!(
                "{} payload is {} bytes, the limit is {MAX_PAYLOAD_BYTES}",
                M::NAME,
                bytes.len()
            ),
        ));
    }
    match peek_version(bytes) {
        None => {
            return Err(ProtoError::new(
                ErrorCode::Decode,
                format!(
                    "{} payload is {} bytes, too short for a version header",
                    M::NAME,
                    bytes.len()
                ),
            ))
        }
        Some(v) if v != PROTOCOL_VERSION => {
            return Err(ProtoError::new(
                ErrorCode::VersionMismatch,
                format!(
                    "{} has protocol version {v}, this daemon speaks version {PROTOCOL_VERSION}",
                    M::NAME
                ),
            ))
        }
        Some(_) => {}
    }
    let (msg, used) = bincode::serde::decode_from_slice::<M, _>(bytes, config()).map_err(|e| {
        ProtoError::new(
            ErrorCode::Decode,
            format!("payload does not decode as {}: {e}", M::NAME),
        )
    })?;
    if used != bytes.len() {
        return Err(ProtoError::new(
            ErrorCode::Decode,
            format!(
                "{} decoded from {used} bytes but the payload has {} (trailing bytes)",
                M::NAME,
                bytes.len()
            ),
        ));
    }
    Ok(msg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_errors() {
        let req = ActRequest::new(7, 3, vec![1.0, 2.0, 3.0]);
        let bytes = encode(&req);
        assert_eq!(decode::<ActRequest>(&bytes).unwrap(), req);

        let mut wrong = bytes.clone();
        wrong[0] = 99;
        assert_eq!(
            decode::<ActRequest>(&wrong).unwrap_err().code,
            ErrorCode::VersionMismatch
        );
        let mut trailing = bytes.clone();
        trailing.push(0);
        assert_eq!(
            decode::<ActRequest>(&trailing).unwrap_err().code,
            ErrorCode::Decode
        );
        assert_eq!(
            decode::<ActRequest>(&bytes[..bytes.len() - 1])
                .unwrap_err()
                .code,
            ErrorCode::Decode
        );
        assert_eq!(
            decode::<ActRequest>(&[1]).unwrap_err().code,
            ErrorCode::Decode
        );
        // A huge declared vector length must not allocate: it fails as a decode error.
        let mut huge = encode(&req);
        let len_at = 2 + 8 + 4;
        huge[len_at..len_at + 8].copy_from_slice(&u64::MAX.to_le_bytes());
        assert_eq!(
            decode::<ActRequest>(&huge).unwrap_err().code,
            ErrorCode::Decode
        );
    }
}
