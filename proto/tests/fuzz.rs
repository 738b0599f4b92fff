//! Property tests of every decoder and of the request validators, seeded with the golden
//! vectors (`tests/fixtures/golden.json`, the corpus: one valid encoding of each message)
//! and mutated from there: flipped and overwritten bytes, truncations, extensions, forged
//! lengths, wrong versions, and random bytes. The decoders must answer every input with a
//! value or a `ProtoError` of a decoding code — never a panic, never a large allocation —
//! and what they accept must re-encode to the same bytes. Runs in the normal test command
//! (`PROPTEST_CASES` raises the case count for a longer session).

use foresight_proto::*;
use proptest::prelude::*;

fn unhex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}

/// The seed corpus: (message name, its golden encoding).
fn corpus() -> Vec<(String, Vec<u8>)> {
    let text = include_str!("fixtures/golden.json");
    let json: serde_json::Value = serde_json::from_str(text).unwrap();
    json["vectors"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| {
            let name = v["name"].as_str().unwrap();
            let base = name.split('_').next().unwrap().to_string();
            (base, unhex(v["hex"].as_str().unwrap()))
        })
        .collect()
}

const DECODE_CODES: [ErrorCode; 3] = [
    ErrorCode::Decode,
    ErrorCode::VersionMismatch,
    ErrorCode::TooLarge,
];

/// Decodes `bytes` as `M`: an error must carry a decoding code; a value must re-encode to
/// the same bytes (the encoding is canonical: nothing is accepted that would not be sent).
fn check<M: Message + PartialEq + std::fmt::Debug>(bytes: &[u8]) -> Result<(), TestCaseError> {
    match decode::<M>(bytes) {
        Ok(m) => prop_assert_eq!(encode(&m), bytes, "{} re-encodes differently", M::NAME),
        Err(e) => prop_assert!(DECODE_CODES.contains(&e.code), "{}: {e:?}", M::NAME),
    }
    Ok(())
}

/// Every decoder the daemon and the clients run, on the same bytes.
fn check_all(bytes: &[u8]) -> Result<(), TestCaseError> {
    check::<ActRequest>(bytes)?;
    check::<ActReply>(bytes)?;
    check::<TransitionBatch>(bytes)?;
    check::<IngestAck>(bytes)?;
    check::<AgentStatus>(bytes)?;
    check::<AgentSpec>(bytes)?;
    check::<AgentList>(bytes)?;
    check::<DeleteAgent>(bytes)?;
    check::<ConfigPatch>(bytes)?;
    check::<Event>(bytes)?;
    check::<ErrorReply>(bytes)?;
    Ok(())
}

/// A mutation of a corpus entry.
#[derive(Debug, Clone)]
enum Mutation {
    Flip {
        at: usize,
        bit: u8,
    },
    Set {
        at: usize,
        value: u8,
    },
    Truncate {
        len: usize,
    },
    Extend {
        tail: Vec<u8>,
    },
    /// Eight bytes overwritten with a forged little-endian length (a `Vec`/`String` prefix
    /// somewhere in the message).
    Length {
        at: usize,
        value: u64,
    },
    Version {
        value: u16,
    },
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        (any::<usize>(), 0u8..8).prop_map(|(at, bit)| Mutation::Flip { at, bit }),
        (any::<usize>(), any::<u8>()).prop_map(|(at, value)| Mutation::Set { at, value }),
        any::<usize>().prop_map(|len| Mutation::Truncate { len }),
        proptest::collection::vec(any::<u8>(), 1..16).prop_map(|tail| Mutation::Extend { tail }),
        (
            any::<usize>(),
            prop_oneof![Just(u64::MAX), Just(1u64 << 40), Just(1 << 24), 0u64..64]
        )
            .prop_map(|(at, value)| Mutation::Length { at, value }),
        any::<u16>().prop_map(|value| Mutation::Version { value }),
    ]
}

fn apply(mut b: Vec<u8>, m: &Mutation) -> Vec<u8> {
    let n = b.len();
    if n < 2 && !matches!(m, Mutation::Extend { .. }) {
        return b;
    }
    match m {
        Mutation::Flip { at, bit } => b[at % n] ^= 1 << bit,
        Mutation::Set { at, value } => b[at % n] = *value,
        Mutation::Truncate { len } => b.truncate(len % n),
        Mutation::Extend { tail } => b.extend_from_slice(tail),
        Mutation::Length { at, value } => {
            let at = at % n.saturating_sub(8).max(1);
            for (i, x) in value.to_le_bytes().iter().enumerate() {
                if let Some(y) = b.get_mut(at + i) {
                    *y = *x;
                }
            }
        }
        Mutation::Version { value } => b[..2].copy_from_slice(&value.to_le_bytes()),
    }
    b
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 2048,
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn mutated_messages_decode_or_fail_cleanly(
        pick in any::<prop::sample::Index>(),
        muts in proptest::collection::vec(mutation(), 1..4),
    ) {
        let corpus = corpus();
        let (_, seed) = &corpus[pick.index(corpus.len())];
        let bytes = muts.iter().fold(seed.clone(), apply);
        check_all(&bytes)?;
    }

    #[test]
    fn random_bytes_decode_or_fail_cleanly(
        bytes in proptest::collection::vec(any::<u8>(), 0..512),
        version in any::<bool>(),
    ) {
        let mut bytes = bytes;
        if version && bytes.len() >= 2 {
            // Past the version check, into the fields.
            bytes[..2].copy_from_slice(&PROTOCOL_VERSION.to_le_bytes());
        }
        check_all(&bytes)?;
    }

    /// Requests that decode are validated: any observation/transition values (NaN, ±∞,
    /// any length) get `Ok` or a validation code, never a panic.
    #[test]
    fn validators_answer_any_request(
        obs in proptest::collection::vec(any::<f32>(), 0..8),
        act in proptest::collection::vec(any::<f32>(), 0..4),
        goal in proptest::option::of(proptest::collection::vec(any::<f32>(), 0..8)),
        n in 0usize..4,
        obs_dim in 0usize..8,
        act_dim in 0usize..4,
    ) {
        let req = ActRequest {
            goal: goal.map(|values| Goal { task: 0, values }),
            observation: obs.clone(),
            ..ActRequest::new(1, 0, vec![])
        };
        let codes = [ErrorCode::WrongLength, ErrorCode::NonFinite, ErrorCode::TooLarge, ErrorCode::Decode];
        if let Err(e) = validate::act_request(&req, obs_dim) {
            prop_assert!(codes.contains(&e.code), "{e:?}");
        } else {
            prop_assert_eq!(req.observation.len(), obs_dim);
            prop_assert!(req.observation.iter().all(|x| x.is_finite()));
        }
        let t = Transition {
            episode: 1,
            step: 0,
            observation: obs.clone(),
            action: act,
            reward: obs.first().copied().unwrap_or(0.0),
            next_observation: obs,
            terminated: false,
            truncated: false,
        };
        let batch = TransitionBatch { version: PROTOCOL_VERSION, transitions: vec![t; n] };
        if let Err(e) = validate::transition_batch(&batch, obs_dim, act_dim) {
            prop_assert!(codes.contains(&e.code), "{e:?}");
        }
    }
}
