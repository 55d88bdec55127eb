//! The one place that knows the byte encoding (bincode 2.0.1 through serde).
//!
//! bincode is flagged unmaintained (RUSTSEC-2025-0141); everything else in
//! saferl calls these four functions, so swapping it touches only this file.

use serde::{de::DeserializeOwned, Serialize};

/// Largest payload accepted from the wire. A hostile length prefix cannot make
/// the decoder reserve more than this.
pub const MAX_PAYLOAD: usize = 256 << 20;

fn config() -> impl bincode::config::Config {
    bincode::config::standard().with_limit::<MAX_PAYLOAD>()
}

/// Append the encoding of `value` to `out`.
pub fn encode_into<T: Serialize>(value: &T, out: &mut Vec<u8>) -> Result<(), String> {
    bincode::serde::encode_into_std_write(value, out, config())
        .map(|_| ())
        .map_err(|e| e.to_string())
}

pub fn encode<T: Serialize>(value: &T) -> Result<Vec<u8>, String> {
    let mut out = Vec::new();
    encode_into(value, &mut out)?;
    Ok(out)
}

/// Decode a value from the front of `bytes`; returns it and the bytes consumed.
pub fn decode_prefix<T: DeserializeOwned>(bytes: &[u8]) -> Result<(T, usize), String> {
    if bytes.len() > MAX_PAYLOAD {
        return Err(format!(
            "payload of {} bytes exceeds {MAX_PAYLOAD}",
            bytes.len()
        ));
    }
    bincode::serde::decode_from_slice(bytes, config()).map_err(|e| e.to_string())
}

/// Decode a value that must fill `bytes` exactly.
pub fn decode_exact<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, String> {
    let (v, used) = decode_prefix(bytes)?;
    if used != bytes.len() {
        return Err(format!("{} trailing bytes", bytes.len() - used));
    }
    Ok(v)
}
