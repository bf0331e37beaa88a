//! The one `encode` / `decode` pair of the protocol.

use serde::{de::DeserializeOwned, Deserialize, Serialize};

/// Version of the wire protocol; travels in every [`Frame`].
pub const PROTOCOL_VERSION: u16 = 14;

/// Envelope of every message on the wire: the protocol version, then the body.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Frame<T> {
    pub version: u16,
    pub body: T,
}

/// Why a payload was refused.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum DecodeError {
    #[error("malformed payload ({len} bytes): {reason}")]
    Malformed { len: usize, reason: String },
    #[error("protocol version {found}, this build speaks {PROTOCOL_VERSION}")]
    Version { found: u16 },
    #[error("{extra} trailing bytes after a complete message")]
    Trailing { extra: usize },
    #[error("payload of {len} bytes over this message's cap of {cap}")]
    TooLarge { len: usize, cap: usize },
}

/// Encodes `body` in a [`Frame`] of the current protocol version.
pub fn encode<T: Serialize>(body: &T) -> Vec<u8> {
    #[derive(Serialize)]
    struct FrameRef<'a, T> {
        version: u16,
        body: &'a T,
    }
    // Serialising our own plain data types into a Vec cannot fail: postcard only errors
    // on unsupported serde features (maps with non-fixed keys are fine too).
    postcard::to_stdvec(&FrameRef {
        version: PROTOCOL_VERSION,
        body,
    })
    .unwrap_or_default()
}

/// The largest payload of each kind of message, bytes: [`decode_within`] refuses a
/// larger one before it decodes anything. Each is far above what the protocol sends
/// (a beacon is about 100 bytes, a perception under 4 KiB, a command with its decision
/// record and prompts under 64 KiB) and far below Zenoh's own limit, which the
/// sessions set to [`caps::ANY`].
pub mod caps {
    const KIB: usize = 1024;
    pub const BEACON: usize = 4 * KIB;
    pub const CONTROL: usize = 4 * KIB;
    /// A claim's answer may carry a certificate and its key (an enrolment).
    pub const CLAIM: usize = 16 * KIB;
    pub const PERCEPTION: usize = 256 * KIB;
    pub const READY: usize = 256 * KIB;
    pub const FLEET: usize = 1024 * KIB;
    /// A command carries its decision record (the prompt and the model's answer).
    pub const COMMAND: usize = 2 * 1024 * KIB;
    /// Memory queries and replies carry experiences (each text capped at 256 KiB).
    pub const MEMORY: usize = 16 * 1024 * KIB;
    /// A step report carries every CAV's row and the step's decisions.
    pub const REPORT: usize = 64 * 1024 * KIB;
    /// The largest of all: Zenoh's message size limit on every link.
    pub const ANY: usize = REPORT;
}

/// [`decode`], after refusing a payload longer than `cap` (one of [`caps`]).
pub fn decode_within<T: DeserializeOwned>(bytes: &[u8], cap: usize) -> Result<T, DecodeError> {
    if bytes.len() > cap {
        return Err(DecodeError::TooLarge {
            len: bytes.len(),
            cap,
        });
    }
    decode(bytes)
}

/// Decodes a payload written by [`encode`]; refuses other versions and trailing bytes.
pub fn decode<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, DecodeError> {
    let malformed = |e: postcard::Error| DecodeError::Malformed {
        len: bytes.len(),
        reason: e.to_string(),
    };
    let (version, rest): (u16, &[u8]) = postcard::take_from_bytes(bytes).map_err(malformed)?;
    if version != PROTOCOL_VERSION {
        return Err(DecodeError::Version { found: version });
    }
    let (body, rest): (T, &[u8]) = postcard::take_from_bytes(rest).map_err(malformed)?;
    if !rest.is_empty() {
        return Err(DecodeError::Trailing { extra: rest.len() });
    }
    Ok(body)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msg::Control;

    #[test]
    fn round_trip_and_golden_bytes() {
        let bytes = encode(&Control::Shutdown);
        // version 14 as a varint, then variant index 0.
        assert_eq!(bytes, vec![0x0e, 0x00]);
        assert_eq!(decode::<Control>(&bytes), Ok(Control::Shutdown));
    }

    #[test]
    fn refuses_trailing_bytes_other_versions_and_garbage() {
        let mut bytes = encode(&Control::Shutdown);
        bytes.push(7);
        assert_eq!(
            decode::<Control>(&bytes),
            Err(DecodeError::Trailing { extra: 1 })
        );
        assert_eq!(
            decode::<Control>(&[0x02, 0x00]),
            Err(DecodeError::Version { found: 2 })
        );
        assert!(matches!(
            decode::<Control>(&[0x0e, 0x55]),
            Err(DecodeError::Malformed { .. })
        ));
        assert!(matches!(
            decode::<Control>(&[]),
            Err(DecodeError::Malformed { .. })
        ));
    }

    #[test]
    fn a_payload_over_its_cap_is_refused_before_decoding() {
        let bytes = encode(&Control::Shutdown);
        assert_eq!(
            decode_within::<Control>(&bytes, caps::CONTROL),
            Ok(Control::Shutdown)
        );
        let huge = vec![0u8; caps::CONTROL + 1];
        assert_eq!(
            decode_within::<Control>(&huge, caps::CONTROL),
            Err(DecodeError::TooLarge {
                len: caps::CONTROL + 1,
                cap: caps::CONTROL
            })
        );
    }
}
