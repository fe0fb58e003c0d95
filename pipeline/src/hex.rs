//! `Hex`: a digest held as its 32 bytes and written as 64 lowercase hex characters.
//!
//! The lock file names a few digests per task (its key, inputs and outputs). Held as
//! `String`s they cost ~100 bytes each and an allocation apiece when the lock is parsed;
//! at 100k episodes that was most of a no-op run's parse time and ~60 MB of its peak.
//! The JSON is the same as before: a digest string.

use std::fmt;

use serde::de::{self, Visitor};
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use hp_core::digest::Digest;

#[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Hex(pub Digest);

/// Each byte's value as a lowercase hex digit, or 0xff.
const NIBBLE: [u8; 256] = {
    let mut t = [0xffu8; 256];
    let mut c = 0;
    while c < 10 {
        t[b'0' as usize + c] = c as u8;
        c += 1;
    }
    let mut c = 0;
    while c < 6 {
        t[b'a' as usize + c] = 10 + c as u8;
        c += 1;
    }
    t
};

impl Hex {
    /// [`Digest::from_hex`] by table (the lock of a large build holds ~400k digests;
    /// the match per character was 9 % of a no-op run at 100k episodes).
    pub fn parse(s: &str) -> Option<Hex> {
        let s: &[u8; 64] = s.as_bytes().try_into().ok()?;
        let mut out = [0u8; 32];
        let mut bad = 0u8;
        for (o, pair) in out.iter_mut().zip(s.chunks_exact(2)) {
            let (hi, lo) = (NIBBLE[usize::from(pair[0])], NIBBLE[usize::from(pair[1])]);
            bad |= hi | lo;
            *o = (hi << 4) | (lo & 15);
        }
        // A digit is at most 15; any 0xff sets the high bits.
        (bad < 16).then_some(Hex(Digest(out)))
    }

    /// The 64 hex characters, without allocating.
    pub fn write_to<'a>(&self, buf: &'a mut [u8; 64]) -> &'a str {
        const HEX: &[u8; 16] = b"0123456789abcdef";
        for (i, b) in self.0.0.iter().enumerate() {
            buf[2 * i] = HEX[usize::from(b >> 4)];
            buf[2 * i + 1] = HEX[usize::from(b & 15)];
        }
        // Only ASCII hex digits were written.
        std::str::from_utf8(buf).unwrap_or_default()
    }
}

impl fmt::Display for Hex {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.write_to(&mut [0; 64]))
    }
}

impl fmt::Debug for Hex {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:?}", self.0)
    }
}

impl Serialize for Hex {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.write_to(&mut [0; 64]))
    }
}

impl<'de> Deserialize<'de> for Hex {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl Visitor<'_> for V {
            type Value = Hex;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a digest (64 lowercase hex characters)")
            }
            fn visit_str<E: de::Error>(self, s: &str) -> Result<Hex, E> {
                Hex::parse(s).ok_or_else(|| E::invalid_value(de::Unexpected::Str(s), &self))
            }
        }
        d.deserialize_str(V)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_digest_reads_back_and_a_damaged_one_is_named() {
        let d = Hex(hp_core::digest::KeyBuilder::new("t").finish());
        let json = serde_json::to_string(&d).unwrap();
        assert_eq!(json, format!("\"{}\"", d.0.to_hex()));
        assert_eq!(serde_json::from_str::<Hex>(&json).unwrap(), d);
        assert_eq!(d.to_string(), d.0.to_hex());
        // The table agrees with `Digest::from_hex` on every character in every place.
        let hex = d.0.to_hex();
        for i in 0..64 {
            for c in 0..=255u8 {
                let mut b = hex.clone().into_bytes();
                b[i] = c;
                if let Ok(t) = std::str::from_utf8(&b) {
                    assert_eq!(Hex::parse(t).map(|h| h.0), Digest::from_hex(t), "{t}");
                }
            }
        }
        assert_eq!(Hex::parse(&hex[..63]), None);
        for bad in ["\"\"", "\"xyz\"", &json.to_uppercase(), "12"] {
            let err = serde_json::from_str::<Hex>(bad).unwrap_err().to_string();
            assert!(err.contains("a digest"), "{bad}: {err}");
        }
    }
}
