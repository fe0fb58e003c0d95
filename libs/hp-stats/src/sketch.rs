//! `episode-stats.bin`: one episode's statistics in a compact binary form — what it is
//! (its JSON: schema, episode, embodiment, labels, frames, duration), the moments and the
//! quantile sketches of state and action — in one file, so that writing, hashing and
//! reading an episode's statistics is one file each (a JSON beside the binary was a
//! second file to create, hash and open per episode in every pass).
//!
//! The sketches are most of an episode's statistics (one sorted `(bin, count)` list per
//! dimension, ~390 KB as JSON for a 300-frame episode) and `stats` reads them once per
//! quantile pass, so their parse speed is the reduce's speed. The moments come first, at
//! fixed offsets, then the JSON, so `stats`' first pass parses no float from text (as
//! JSON they were a fifth of the reduce's CPU). Layout (little-endian):
//!
//! | bytes | |
//! |---|---|
//! | 8 | magic `HPEPSTAT` |
//! | 1 | format version (1) |
//! | 8 | frames (u64): every dimension's counts sum to it, and it is both series' count |
//! | 2 | dimensions per series (u16, = 54) |
//! | 2 × 4 × 54 × 8 | for state then action: `mean`, `m2`, `min`, `max`, 54 `f64` each |
//! | 4 | the JSON's length (u32) |
//! | … | the JSON (UTF-8; its meaning is the caller's: [`crate::EpisodeStats`]) |
//! | … | for state then action, per dimension: the number of pairs (LEB128), then the pairs: the first bin as a zigzag LEB128 `i64`, each next bin as the LEB128 gap − 1 to the previous one (bins strictly increase), each count as LEB128 count − 1 |
//!
//! An episode with frames has finite mins and maxes with `min <= max`, and means and m2s
//! that are not NaN (those of values near ±1.8e308 may overflow to infinity); an empty
//! episode's moments are the empty summary's (0, 0, +inf, −inf). A file that is
//! truncated, has trailing bytes, other moments, a JSON longer than the file, unsorted
//! bins or counts that do not sum to its frames is refused with the byte offset, and no
//! size read from the file is allocated before the bytes that back it are known to be
//! there.

use hp_core::layout::DIM;

use crate::Summary;

pub const STATS_FILE: &str = "episode-stats.bin";
const MAGIC: &[u8; 8] = b"HPEPSTAT";
const VERSION: u8 = 1;
const HEADER_END: usize = 19;
/// Where the moments end and the JSON's length begins.
pub const MOMENTS_END: usize = HEADER_END + 2 * 4 * DIM * 8;

/// One series' sketch: per dimension, (bin, count) sorted by bin.
pub type Sketch = Vec<Vec<(i64, u64)>>;

#[derive(Debug, thiserror::Error)]
#[error("at byte {offset}: {what}")]
pub struct SketchError {
    pub offset: usize,
    pub what: String,
}

fn put(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// The JSON's length the format can hold.
pub const JSON_MAX: usize = u32::MAX as usize;

/// The file's bytes for an episode described by `json` (at most [`JSON_MAX`] bytes) and
/// summarised as `state` and `action` (of the same frames: `state.count`, which
/// `action.count` must equal).
pub fn encode(json: &[u8], state: &Summary, action: &Summary) -> Vec<u8> {
    debug_assert_eq!(state.count, action.count, "one episode's two series");
    let pairs: usize = state
        .sketch
        .iter()
        .chain(&action.sketch)
        .map(Vec::len)
        .sum();
    let mut out = Vec::with_capacity(MOMENTS_END + 4 + json.len() + 2 * DIM + 3 * pairs);
    out.extend_from_slice(MAGIC);
    out.push(VERSION);
    out.extend_from_slice(&state.count.to_le_bytes());
    out.extend_from_slice(&(DIM as u16).to_le_bytes());
    for s in [state, action] {
        for v in [&s.mean, &s.m2, &s.min, &s.max] {
            for k in 0..DIM {
                out.extend_from_slice(&v.get(k).copied().unwrap_or(0.0).to_le_bytes());
            }
        }
    }
    let len = u32::try_from(json.len()).expect("a JSON of at most JSON_MAX bytes");
    out.extend_from_slice(&len.to_le_bytes());
    out.extend_from_slice(json);
    for series in [&state.sketch, &action.sketch] {
        for k in 0..DIM {
            let dim = series.get(k).map_or(&[][..], Vec::as_slice);
            put(&mut out, dim.len() as u64);
            let mut prev: Option<i64> = None;
            for &(b, c) in dim {
                match prev {
                    None => put(&mut out, ((b << 1) ^ (b >> 63)) as u64),
                    // Sorted bins: the gap is ≥ 1 (a wrapping difference reads back exactly).
                    Some(p) => put(&mut out, (b.wrapping_sub(p) as u64).wrapping_sub(1)),
                }
                put(&mut out, c.saturating_sub(1));
                prev = Some(b);
            }
        }
    }
    out
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn fail(&self, what: impl Into<String>) -> SketchError {
        SketchError {
            offset: self.at,
            what: what.into(),
        }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], SketchError> {
        let end = self
            .at
            .checked_add(n)
            .filter(|&e| e <= self.bytes.len())
            .ok_or_else(|| self.fail("truncated"))?;
        let s = &self.bytes[self.at..end];
        self.at = end;
        Ok(s)
    }

    #[inline(always)]
    fn varint(&mut self) -> Result<u64, SketchError> {
        // Most gaps and counts fit in one byte.
        if let Some(&b) = self.bytes.get(self.at)
            && b < 0x80
        {
            self.at += 1;
            return Ok(u64::from(b));
        }
        self.varint_long()
    }

    #[cold]
    fn varint_long(&mut self) -> Result<u64, SketchError> {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let Some(&b) = self.bytes.get(self.at) else {
                return Err(self.fail("truncated"));
            };
            self.at += 1;
            let bits = u64::from(b & 0x7f);
            if shift == 63 && bits > 1 {
                return Err(self.fail("a number longer than 64 bits"));
            }
            v |= bits << shift;
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err(self.fail("a number longer than 64 bits"))
    }
}

/// The JSON and the (state, action) summaries of a file's bytes: moments and sketches.
pub fn decode(bytes: &[u8]) -> Result<(Vec<u8>, Summary, Summary), SketchError> {
    let (mut state, mut action, json) = head(bytes)?;
    let json = json.to_vec();
    state.sketch.clear();
    action.sketch.clear();
    decode_each(bytes, |s, _, pairs| {
        [&mut state, &mut action][s].sketch.push(pairs.to_vec())
    })?;
    Ok((json, state, action))
}

/// The frames a file's header states (the rest is not read).
pub fn frames(bytes: &[u8]) -> Result<u64, SketchError> {
    header(&mut Reader { bytes, at: 0 })
}

/// The (state, action) moments and the JSON of a file's head (the sketches after it are
/// not read): summaries whose count is the frames and whose sketches are empty, checked
/// as the module says.
pub fn head(bytes: &[u8]) -> Result<(Summary, Summary, &[u8]), SketchError> {
    let mut r = Reader { bytes, at: 0 };
    let frames = header(&mut r)?;
    let mut series = [Summary::default(), Summary::default()];
    for (i, s) in series.iter_mut().enumerate() {
        s.count = frames;
        for (j, v) in [&mut s.mean, &mut s.m2, &mut s.min, &mut s.max]
            .into_iter()
            .enumerate()
        {
            let at = r.at;
            let raw = r.take(DIM * 8)?;
            for (k, (x, b)) in v.iter_mut().zip(raw.chunks_exact(8)).enumerate() {
                *x = f64::from_le_bytes(b.try_into().expect("8 bytes"));
                let ok = if frames == 0 {
                    // The empty summary's: mean and m2 0, min +inf, max -inf.
                    x.to_bits() == [0.0, 0.0, f64::INFINITY, f64::NEG_INFINITY][j].to_bits()
                } else if j < 2 {
                    // Finite frames of up to ±1.8e308 can overflow a mean or an m2 to
                    // infinity, never to NaN.
                    !x.is_nan()
                } else {
                    x.is_finite()
                };
                if !ok {
                    return Err(SketchError {
                        offset: at + 8 * k,
                        what: format!(
                            "{} {} of dimension {k} is {x} in an episode of {frames} frames",
                            ["state", "action"][i],
                            ["mean", "m2", "min", "max"][j],
                        ),
                    });
                }
            }
        }
        if let Some(k) = (0..DIM).find(|&k| s.min[k] > s.max[k] && frames > 0) {
            return Err(r.fail(format!(
                "{} dimension {k}: min {} above max {}",
                ["state", "action"][i],
                s.min[k],
                s.max[k]
            )));
        }
    }
    let json = json(&mut r)?;
    let [state, action] = series;
    Ok((state, action, json))
}

/// The JSON after the moments (the reader is at [`MOMENTS_END`]).
fn json<'a>(r: &mut Reader<'a>) -> Result<&'a [u8], SketchError> {
    let len = u32::from_le_bytes(r.take(4)?.try_into().expect("4 bytes"));
    r.take(len as usize)
        .map_err(|_| r.fail(format!("a JSON of {len} bytes past the end of the file")))
}

fn header(r: &mut Reader) -> Result<u64, SketchError> {
    if r.take(MAGIC.len())? != MAGIC {
        return Err(SketchError {
            offset: 0,
            what: "not an episode-stats.bin (bad magic)".into(),
        });
    }
    let version = r.take(1)?[0];
    if version != VERSION {
        return Err(r.fail(format!(
            "format version {version}; this reader knows {VERSION}"
        )));
    }
    let frames = u64::from_le_bytes(r.take(8)?.try_into().expect("8 bytes"));
    let dims = u16::from_le_bytes(r.take(2)?.try_into().expect("2 bytes"));
    if usize::from(dims) != DIM {
        return Err(r.fail(format!("{dims} dimensions per series, expected {DIM}")));
    }
    Ok(frames)
}

/// Decode a file's bytes one dimension at a time, without allocating per dimension:
/// `each(series, dimension, pairs)` (series 0 = state, 1 = action; pairs sorted by bin)
/// for every dimension in file order, each checked as [`decode`] checks it before it is
/// handed over (the moments and the JSON are skipped: [`head`] reads them). Returns the
/// frames. On an error, the dimensions before it were handed over already: a caller
/// that counts them must drop its counts.
pub fn decode_each(
    bytes: &[u8],
    mut each: impl FnMut(usize, usize, &[(i64, u64)]),
) -> Result<u64, SketchError> {
    let mut r = Reader { bytes, at: 0 };
    let frames = header(&mut r)?;
    // The moments and the JSON are read by [`head`].
    r.take(MOMENTS_END - HEADER_END)?;
    json(&mut r)?;
    let mut dim: Vec<(i64, u64)> = Vec::new();
    for s in 0..2 {
        for k in 0..DIM {
            let n = r.varint()?;
            // Each pair takes at least two bytes: more pairs than bytes left is a lie.
            let left = (bytes.len() - r.at) as u64;
            if n > left / 2 {
                return Err(r.fail(format!("dimension {k} claims {n} pairs in {left} bytes")));
            }
            dim.clear();
            dim.reserve(n as usize);
            let mut sum = 0u64;
            let mut prev: Option<i64> = None;
            for _ in 0..n {
                let v = r.varint()?;
                let b = match prev {
                    None => ((v >> 1) as i64) ^ -((v & 1) as i64),
                    Some(p) => {
                        // The exact gap wraps back to the bin; past i64::MAX it lands at or
                        // below the previous one.
                        let b = p.wrapping_add(v.wrapping_add(1) as i64);
                        if b <= p {
                            return Err(r.fail("bins beyond the i64 range"));
                        }
                        b
                    }
                };
                let c = r
                    .varint()?
                    .checked_add(1)
                    .ok_or_else(|| r.fail("a count beyond u64"))?;
                sum = sum
                    .checked_add(c)
                    .ok_or_else(|| r.fail("counts beyond u64"))?;
                dim.push((b, c));
                prev = Some(b);
            }
            if sum != frames && !(n == 0 && frames == 0) {
                return Err(r.fail(format!(
                    "dimension {k}'s counts sum to {sum}, not to its {frames} frames"
                )));
            }
            each(s, k, &dim);
        }
    }
    if r.at != bytes.len() {
        return Err(r.fail(format!("{} trailing bytes", bytes.len() - r.at)));
    }
    Ok(frames)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Summary;

    fn rows(n: usize) -> Vec<[f64; DIM]> {
        (0..n)
            .map(|i| std::array::from_fn(|k| ((i * 31 + k * 7) % 97) as f64 * 3e-3 - 0.1))
            .collect()
    }

    const JSON: &[u8] = br#"{"episode":"e"}"#;

    #[test]
    fn round_trips_bin_for_bin() {
        let mut r = rows(300);
        r[3][0] = -1e300;
        r[4][1] = 1e300;
        r[5][2] = 0.0;
        let (s, a) = (Summary::of(&r), Summary::of(&r[..200]));
        let bytes = encode(JSON, &s, &s);
        assert_eq!(
            decode(&bytes).unwrap(),
            (JSON.to_vec(), s.clone(), s.clone())
        );
        // The moments and the JSON alone, from the head of the file, bit for bit.
        let (ms, _, json) = head(&bytes[..MOMENTS_END + 4 + JSON.len()]).unwrap();
        assert_eq!((ms.count, &ms.mean, &ms.m2), (300, &s.mean, &s.m2));
        assert_eq!((&ms.min, &ms.max, json), (&s.min, &s.max, JSON));
        assert!(ms.sketch.iter().all(Vec::is_empty));
        assert_eq!(frames(&bytes).unwrap(), 300);
        // Action with fewer frames than state is refused (counts must sum to frames).
        let mut short = a.clone();
        short.count = 300;
        assert!(decode(&encode(JSON, &s, &short)).is_err());
        let empty = Summary::of(&[]);
        assert_eq!(
            decode(&encode(b"", &empty, &empty)).unwrap(),
            (Vec::new(), empty.clone(), empty)
        );
    }

    #[test]
    fn damaged_files_are_refused_not_trusted() {
        let s = Summary::of(&rows(50));
        let bytes = encode(JSON, &s, &s);
        let sketches = MOMENTS_END + 4 + JSON.len();
        for cut in [
            0,
            5,
            9,
            18,
            MOMENTS_END - 1,
            MOMENTS_END + 2,
            sketches - 1,
            bytes.len() - 1,
        ] {
            assert!(decode(&bytes[..cut]).is_err(), "cut at {cut}");
        }
        let mut extra = bytes.clone();
        extra.push(0);
        assert!(decode(&extra).unwrap_err().what.contains("trailing"));
        // A JSON or a pair count far beyond the file: refused before allocating.
        let mut long = bytes.clone();
        long[MOMENTS_END..MOMENTS_END + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        let e = head(&long).unwrap_err();
        assert!(e.what.contains("past the end"), "{}", e.what);
        let mut huge = bytes[..sketches].to_vec();
        huge.extend_from_slice(&[0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x7f]);
        assert!(decode(&huge).unwrap_err().what.contains("claims"));
        let mut frames = bytes.clone();
        frames[9] ^= 1;
        assert!(decode(&frames).unwrap_err().what.contains("sum to"));
        // Moments that cannot be an episode's: NaN, min above max, an empty episode's
        // moments that are not the empty summary's. Each names its byte.
        let mut nan = bytes.clone();
        let at = HEADER_END + DIM * 8 + 3 * 8; // state m2 of dimension 3
        nan[at..at + 8].copy_from_slice(&f64::NAN.to_le_bytes());
        let e = head(&nan).unwrap_err();
        assert_eq!(e.offset, at);
        assert!(e.what.contains("state m2 of dimension 3"), "{}", e.what);
        let mut flip = bytes.clone();
        let (lo, hi) = (HEADER_END + 2 * DIM * 8, HEADER_END + 3 * DIM * 8);
        flip[lo..lo + 8].copy_from_slice(&1.0f64.to_le_bytes());
        flip[hi..hi + 8].copy_from_slice(&0.0f64.to_le_bytes());
        assert!(head(&flip).unwrap_err().what.contains("above max"));
        let empty = Summary::of(&[]);
        let mut e0 = encode(JSON, &empty, &empty);
        e0[HEADER_END..HEADER_END + 8].copy_from_slice(&1.0f64.to_le_bytes());
        assert!(head(&e0).unwrap_err().what.contains("0 frames"));
        // Every single-byte flip either decodes or is refused: never a panic.
        for i in 0..bytes.len() {
            let mut b = bytes.clone();
            b[i] ^= 0x55;
            let _ = decode(&b);
        }
    }
}
