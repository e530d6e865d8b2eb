//! The framing of a saved state: a format tag, the postcard payload and a CRC-32 of
//! both, so that a damaged state (a flipped bit, a truncated or spliced file) is
//! refused before it is decoded, instead of decoding to another valid-looking state.
//!
//! ```
//! use scara_fault::codec::{seal, unseal};
//! let sealed = seal(b"payload");
//! assert_eq!(unseal(&sealed).unwrap(), b"payload");
//! let mut bad = sealed.clone();
//! bad[6] ^= 0x10;
//! assert!(unseal(&bad).is_err());
//! ```

use crate::error::{Error, Result};

/// The first bytes of every saved state of this format (`SFS` and the format number).
pub const MAGIC: [u8; 4] = *b"SFS\x05";

/// `MAGIC`, `payload`, then the CRC-32 (IEEE, little-endian) of everything before it.
pub fn seal(payload: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(payload.len() + 8);
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(payload);
    let crc = crc32fast::hash(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    out
}

/// The payload of a sealed state; [`Error::State`] when the tag or the checksum does
/// not match (a damaged state, or one saved by another format version).
pub fn unseal(bytes: &[u8]) -> Result<&[u8]> {
    if bytes.len() < MAGIC.len() + 4 {
        return Err(Error::State(format!("{} bytes is too short for a saved state", bytes.len())));
    }
    if bytes[..3] != MAGIC[..3] {
        return Err(Error::State("not a scara-fault saved state (no SFS tag)".into()));
    }
    if bytes[3] != MAGIC[3] {
        return Err(Error::State(format!(
            "saved by state format {}, this kernel reads format {} (save it again with this version)",
            bytes[3], MAGIC[3]
        )));
    }
    let (body, tail) = bytes.split_at(bytes.len() - 4);
    let want = u32::from_le_bytes([tail[0], tail[1], tail[2], tail[3]]);
    let got = crc32fast::hash(body);
    if got != want {
        return Err(Error::State(format!(
            "checksum mismatch (stored {want:08x}, computed {got:08x}): the state is damaged"
        )));
    }
    Ok(&body[MAGIC.len()..])
}

/// `value` serialised with postcard and sealed (what `Env::to_bytes` and
/// `Sim::to_bytes` save); a value postcard cannot encode is an [`Error::State`] (none of
/// the kernel's states is one, but an error is not turned into an empty state).
pub(crate) fn encode<T: serde::Serialize>(value: &T) -> Result<Vec<u8>> {
    postcard::to_stdvec(value)
        .map(|body| seal(&body))
        .map_err(|e| Error::State(format!("cannot encode the state: {e}")))
}

/// The value of a state saved with [`encode`]: unsealed, then decoded; either failure
/// is an [`Error::State`].
pub(crate) fn decode<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T> {
    postcard::from_bytes(unseal(bytes)?).map_err(|e| Error::State(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::{seal, unseal};

    /// Every single-bit flip of a sealed state is refused (a CRC-32 detects them all).
    #[test]
    fn every_single_bit_flip_is_refused() {
        let payload: Vec<u8> = (0..300u32).map(|i| (i * 37 % 251) as u8).collect();
        let sealed = seal(&payload);
        assert_eq!(unseal(&sealed).unwrap(), &payload[..]);
        for at in 0..sealed.len() {
            for bit in 0..8 {
                let mut b = sealed.clone();
                b[at] ^= 1 << bit;
                assert!(unseal(&b).is_err(), "byte {at} bit {bit}");
            }
        }
        for cut in 0..sealed.len() {
            assert!(unseal(&sealed[..cut]).is_err(), "truncated to {cut}");
        }
    }
}
