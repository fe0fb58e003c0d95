//! Hints that let unchanged raw files skip rehashing: per file, its size, inode, mtime
//! and ctime when it was hashed, and its digest. A digest is trusted only while all four
//! still match; `--rehash` trusts none.
//!
//! `.hp/stat-cache.bin`: a magic line, then fixed 80-byte records in the order of their
//! key (the first 16 bytes of the BLAKE3 of the path): key, size, inode, mtime (ns),
//! ctime (ns) as little-endian, the digest. A run's files are looked up by sorting their
//! keys and reading the file alongside once, and a run that hashed anything writes the
//! merge of the two, as a stream, through a rename. Neither file is held in memory: the
//! JSON map it replaces was read whole and parsed into a map, 41 MB of a 100k-episode
//! no-op run's 63 MB peak heap, and over a third of its peak RSS.
//!
//! Hints for paths this run does not name are kept (another manifest over the same build
//! root may name them). A record whose file could not be read is dropped, so no hint
//! answers for it later. The first run after the upgrade reads the old
//! `.hp/stat-cache.json` once, if there is no `.bin` yet, and removes it after writing
//! the `.bin`.

use std::fs;
use std::io::{self, BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use hp_core::digest::{self, Digest};

use crate::store::Stamp;

const MAGIC: &[u8; 8] = b"hp-sc/1\n";
const REC: usize = 80;

type Key = [u8; 16];

/// One record: what the file was when hashed, and its digest.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
struct Rec {
    key: Key,
    hint: [u64; 4],
    digest: [u8; 32],
}

impl Rec {
    fn encode(&self, out: &mut [u8; REC]) {
        out[..16].copy_from_slice(&self.key);
        for (i, v) in self.hint.iter().enumerate() {
            out[16 + 8 * i..24 + 8 * i].copy_from_slice(&v.to_le_bytes());
        }
        out[48..].copy_from_slice(&self.digest);
    }

    fn decode(b: &[u8; REC]) -> Rec {
        let mut key = [0; 16];
        key.copy_from_slice(&b[..16]);
        let mut hint = [0u64; 4];
        for (i, v) in hint.iter_mut().enumerate() {
            let mut x = [0; 8];
            x.copy_from_slice(&b[16 + 8 * i..24 + 8 * i]);
            *v = u64::from_le_bytes(x);
        }
        let mut digest = [0; 32];
        digest.copy_from_slice(&b[48..]);
        Rec { key, hint, digest }
    }
}

fn key_of(path: &Path) -> Key {
    use std::os::unix::ffi::OsStrExt;
    let h = blake3::hash(path.as_os_str().as_bytes());
    let mut k = [0; 16];
    k.copy_from_slice(&h.as_bytes()[..16]);
    k
}

fn hint_of(s: &Stamp) -> [u64; 4] {
    [s.len, s.ino, s.mtime_ns as u64, s.ctime_ns as u64]
}

/// The records of a hints file in key order, read as a stream. A file that is not one
/// (no magic, a cut record, keys out of order) ends where it stops being one: the
/// hints after it are lost, never trusted.
struct Records {
    r: Option<Box<dyn Read>>,
    last: Option<Key>,
}

impl Records {
    fn open(path: &Path, legacy: &Path) -> Records {
        if let Ok(f) = fs::File::open(path) {
            let mut r = BufReader::with_capacity(64 << 10, f);
            let mut m = [0; 8];
            let ok = r.read_exact(&mut m).is_ok() && &m == MAGIC;
            return Records {
                r: ok.then(|| Box::new(r) as Box<dyn Read>),
                last: None,
            };
        }
        // Before the `.bin`: the JSON map, read once, as records in key order.
        let Some(recs) = read_legacy(legacy) else {
            return Records {
                r: None,
                last: None,
            };
        };
        let mut bytes = Vec::with_capacity(recs.len() * REC);
        let mut b = [0; REC];
        for r in &recs {
            r.encode(&mut b);
            bytes.extend_from_slice(&b);
        }
        Records {
            r: Some(Box::new(io::Cursor::new(bytes))),
            last: None,
        }
    }

    fn next(&mut self) -> Option<Rec> {
        let r = self.r.as_mut()?;
        let mut b = [0; REC];
        if r.read_exact(&mut b).is_err() {
            self.r = None;
            return None;
        }
        let rec = Rec::decode(&b);
        if self.last.is_some_and(|l| l >= rec.key) {
            self.r = None;
            return None;
        }
        self.last = Some(rec.key);
        Some(rec)
    }
}

/// The JSON map of the stat cache before `.bin` (`entries`: path → size, inode, mtime,
/// ctime, hex digest), sorted by key.
fn read_legacy(path: &Path) -> Option<Vec<Rec>> {
    #[derive(serde::Deserialize)]
    struct Legacy {
        #[serde(default)]
        entries: std::collections::BTreeMap<String, (u64, u64, i64, i64, String)>,
    }
    let f = fs::File::open(path).ok()?;
    let l: Legacy = serde_json::from_reader(BufReader::new(f)).ok()?;
    let mut recs: Vec<Rec> = l
        .entries
        .into_iter()
        .filter_map(|(p, (s, i, m, c, d))| {
            Some(Rec {
                key: key_of(Path::new(&p)),
                hint: [s, i, m as u64, c as u64],
                digest: Digest::from_hex(&d)?.0,
            })
        })
        .collect();
    recs.sort_by_key(|r| r.key);
    recs.dedup_by_key(|r| r.key);
    Some(recs)
}

/// A file to hash: its path, and its stamp if it was taken already (otherwise it is
/// taken now).
pub struct Query<'a> {
    pub path: std::borrow::Cow<'a, Path>,
    pub stamp: Option<Stamp>,
}

/// The hints of a build root.
pub struct Hints {
    path: PathBuf,
    legacy: PathBuf,
}

impl Hints {
    pub fn new(hp: &Path) -> Hints {
        Hints {
            path: hp.join("stat-cache.bin"),
            legacy: hp.join("stat-cache.json"),
        }
    }

    /// Per query `0..n`, the file's content digest, or why it cannot be read: from its
    /// hint where it matches (and `use_hints`), else hashed, on every core. A folder is
    /// hashed as a tree, never hinted. With `save`, the hints are then brought up to
    /// date on disk.
    pub fn digests<'a>(
        &self,
        n: usize,
        query: impl Fn(usize) -> Query<'a> + Sync,
        use_hints: bool,
        save: bool,
    ) -> io::Result<Vec<Result<Digest, String>>> {
        let idx: Vec<u32> =
            (0..u32::try_from(n).map_err(|_| bad("more than 2^32 files"))?).collect();
        // (key, query), in key order: each path's queries together.
        let mut order: Vec<(Key, u32)> =
            crate::par::map(&idx, 1024, |&i| (key_of(&query(i as usize).path), i));
        drop(idx);
        order.sort_unstable();
        let mut out: Vec<Option<Result<Digest, String>>> = (0..n).map(|_| None).collect();
        // Per path to hash: its first query, its stamp and its key.
        let mut todo: Vec<(u32, Stamp, Key)> = Vec::new();
        let mut old = Records::open(&self.path, &self.legacy);
        let mut cur = old.next();
        let mut g = 0;
        while g < order.len() {
            let key = order[g].0;
            let end = g + order[g..].iter().take_while(|(k, _)| *k == key).count();
            let first = order[g].1;
            let q = query(first as usize);
            let stamp = match q.stamp {
                Some(s) => Ok(s),
                None => fs::metadata(&q.path).map(|m| Stamp::of(&m)),
            };
            while cur.is_some_and(|r| r.key < key) {
                cur = old.next();
            }
            let hint = cur.filter(|r| r.key == key);
            let got = match stamp {
                Err(e) => Some(Err(e.to_string())),
                Ok(s) if use_hints && s.is_file && hint.is_some_and(|h| h.hint == hint_of(&s)) => {
                    hint.map(|h| Ok(Digest(h.digest)))
                }
                Ok(s) => {
                    todo.push((first, s, key));
                    None
                }
            };
            if let Some(got) = got {
                for &(_, i) in &order[g..end] {
                    out[i as usize] = Some(got.clone());
                }
            }
            g = end;
        }
        drop(old);
        let hashed = crate::par::map(&todo, 8, |(i, s, _)| {
            let p = query(*i as usize).path;
            if s.is_dir {
                digest::hash_input_tree(&p)
            } else {
                digest::hash_file_bytes(&p).map(|(size, c)| digest::file_digest(size, &c))
            }
        });
        for ((_, _, key), r) in todo.iter().zip(&hashed) {
            let got = r.as_ref().map(|d| *d).map_err(|e| e.to_string());
            // Every query of this path.
            let at = order.partition_point(|(k, _)| k < key);
            for &(_, i) in order[at..].iter().take_while(|(k, _)| k == key) {
                out[i as usize] = Some(got.clone());
            }
        }
        drop(order);
        if save && (!todo.is_empty() || !self.path.exists()) {
            // The new hints (a record, or none where the file could not be read), in key
            // order as `todo` is: made as they are written (a list of them was 104 bytes
            // a file, 10 MB of a 100k `--rehash`).
            let fresh = todo
                .iter()
                .zip(&hashed)
                .filter(|((_, s, _), _)| !s.is_dir)
                .map(|((_, s, key), r)| {
                    let rec = r.as_ref().ok().map(|d| Rec {
                        key: *key,
                        hint: hint_of(s),
                        digest: d.0,
                    });
                    (*key, rec)
                });
            self.write_merged(fresh)?;
        }
        Ok(out
            .into_iter()
            .map(|r| r.unwrap_or_else(|| Err("internal: not hashed".into())))
            .collect())
    }

    /// The old records merged with `fresh` (sorted by key; `None`: the record leaves),
    /// written through a rename.
    fn write_merged(&self, fresh: impl IntoIterator<Item = (Key, Option<Rec>)>) -> io::Result<()> {
        const TMP: &str = ".stat-cache.bin.tmp-";
        let tmp = self
            .path
            .with_file_name(format!("{TMP}{}", std::process::id()));
        // What a run killed while writing left (runs on a build root take turns: none
        // is being written now).
        if let Some(dir) = self.path.parent()
            && let Ok(rd) = fs::read_dir(dir)
        {
            for e in rd.flatten() {
                if e.file_name().to_string_lossy().starts_with(TMP) {
                    let _ = fs::remove_file(e.path());
                }
            }
        }
        let written = (|| {
            let mut w = BufWriter::with_capacity(64 << 10, fs::File::create(&tmp)?);
            w.write_all(MAGIC)?;
            let mut b = [0; REC];
            let mut put = |r: &Rec, w: &mut BufWriter<fs::File>| {
                r.encode(&mut b);
                w.write_all(&b)
            };
            let mut old = Records::open(&self.path, &self.legacy);
            let mut cur = old.next();
            for (key, rec) in fresh {
                while let Some(r) = cur.filter(|r| r.key < key) {
                    put(&r, &mut w)?;
                    cur = old.next();
                }
                if cur.is_some_and(|r| r.key == key) {
                    cur = old.next();
                }
                if let Some(r) = rec {
                    put(&r, &mut w)?;
                }
            }
            while let Some(r) = cur {
                put(&r, &mut w)?;
                cur = old.next();
            }
            w.flush()
        })();
        if let Err(e) = written {
            let _ = fs::remove_file(&tmp);
            return Err(io::Error::new(
                e.kind(),
                format!("writing {}: {e}", tmp.display()),
            ));
        }
        fs::rename(&tmp, &self.path).map_err(|e| {
            io::Error::new(
                e.kind(),
                format!("renaming onto {}: {e}", self.path.display()),
            )
        })?;
        // The JSON it was made from, if any, is now in it.
        let _ = fs::remove_file(&self.legacy);
        Ok(())
    }
}

fn bad(m: &str) -> io::Error {
    io::Error::new(io::ErrorKind::InvalidData, m.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn own(p: &Path) -> Digest {
        let (n, c) = digest::hash_file_bytes(p).unwrap();
        digest::file_digest(n, &c)
    }

    /// Digests from hints are the files' own; a wrong hint is trusted with hints and
    /// replaced without; a file that cannot be read leaves no hint; a path asked twice
    /// is hashed once; hints for other paths are kept; a damaged file is no hint.
    #[test]
    fn hinted_digests_are_the_files_own() {
        let dir = std::env::temp_dir().join(format!("hp-hints-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(dir.join("hp")).unwrap();
        let paths: Vec<PathBuf> = (0..40).map(|i| dir.join(format!("f{i}"))).collect();
        for (i, p) in paths.iter().enumerate() {
            fs::write(p, vec![i as u8; 1000 + i]).unwrap();
        }
        let hints = Hints::new(&dir.join("hp"));
        let stamp = |p: &Path| Stamp::of(&fs::metadata(p).unwrap());
        let ask = |ps: &[PathBuf], use_hints: bool, save: bool| {
            hints
                .digests(
                    ps.len(),
                    |i| Query {
                        path: ps[i].as_path().into(),
                        // Half with a stamp taken, half taken by the call.
                        stamp: (i % 2 == 0).then(|| stamp(&ps[i])),
                    },
                    use_hints,
                    save,
                )
                .unwrap()
        };
        let got = ask(&paths, true, true);
        for (p, d) in paths.iter().zip(&got) {
            assert_eq!(d.as_ref().unwrap(), &own(p));
        }
        // A wrong hint (record 3 given file 4's digest), written as a run would.
        let mut recs = Vec::new();
        let mut r = Records::open(&hints.path, &hints.legacy);
        while let Some(x) = r.next() {
            recs.push(x);
        }
        assert_eq!(recs.len(), 40);
        let k3 = key_of(&paths[3]);
        let wrong = own(&paths[4]);
        let fresh: Vec<(Key, Option<Rec>)> = recs
            .iter()
            .filter(|x| x.key == k3)
            .map(|x| {
                (
                    x.key,
                    Some(Rec {
                        digest: wrong.0,
                        ..*x
                    }),
                )
            })
            .collect();
        hints.write_merged(fresh).unwrap();
        assert_eq!(ask(&paths, true, false)[3].as_ref().unwrap(), &wrong);
        assert_eq!(
            ask(&paths, false, true)[3].as_ref().unwrap(),
            &own(&paths[3])
        );
        assert_eq!(
            ask(&paths, true, false)[3].as_ref().unwrap(),
            &own(&paths[3])
        );
        // A killed run's temporary file is swept by the next write.
        let left = dir.join("hp/.stat-cache.bin.tmp-999999");
        fs::write(&left, b"half").unwrap();
        // Only a few asked: the others' hints stay.
        let few = vec![paths[7].clone(), paths[7].clone(), paths[8].clone()];
        fs::write(&paths[7], b"changed").unwrap();
        let got = ask(&few, true, true);
        assert_eq!(got[0].as_ref().unwrap(), &own(&paths[7]));
        assert_eq!(got[0], got[1]);
        let mut n = 0;
        let mut r = Records::open(&hints.path, &hints.legacy);
        while r.next().is_some() {
            n += 1;
        }
        assert_eq!(n, 40);
        assert!(!left.exists());
        // Gone: an error, and its hint leaves.
        fs::remove_file(&paths[5]).unwrap();
        let with_stamp = |i: usize, s: Stamp| {
            hints
                .digests(
                    1,
                    |_| Query {
                        path: paths[i].as_path().into(),
                        stamp: Some(s),
                    },
                    false,
                    true,
                )
                .unwrap()
                .remove(0)
        };
        let s5 = Stamp {
            len: 1005,
            ino: 1,
            mtime_ns: 0,
            ctime_ns: 0,
            is_dir: false,
            is_file: true,
        };
        assert!(with_stamp(5, s5).is_err());
        let mut left = Vec::new();
        let mut r = Records::open(&hints.path, &hints.legacy);
        while let Some(x) = r.next() {
            left.push(x.key);
        }
        assert_eq!(left.len(), 39);
        assert!(!left.contains(&key_of(&paths[5])));
        // A damaged file: what follows the damage is not trusted, nothing panics.
        let mut bytes = fs::read(&hints.path).unwrap();
        bytes.truncate(8 + REC * 10 + 7);
        fs::write(&hints.path, &bytes).unwrap();
        let got = ask(&paths[10..12], true, true);
        assert_eq!(got[0].as_ref().unwrap(), &own(&paths[10]));
        fs::write(&hints.path, b"not hints").unwrap();
        let got = ask(&paths[10..12], true, false);
        assert_eq!(got[1].as_ref().unwrap(), &own(&paths[11]));
        let _ = fs::remove_dir_all(&dir);
    }

    /// The JSON stat cache of before is read once into the `.bin`, then removed.
    #[test]
    fn the_json_hints_of_before_are_taken_over() {
        let dir = std::env::temp_dir().join(format!("hp-hints-json-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(dir.join("hp")).unwrap();
        let p = dir.join("f");
        fs::write(&p, b"abc").unwrap();
        let s = Stamp::of(&fs::metadata(&p).unwrap());
        // A hint with a digest no hash of the file gives: served only if taken over.
        let fake = "ab".repeat(32);
        let json = serde_json::json!({
            "entries": { p.to_string_lossy(): [s.len, s.ino, s.mtime_ns, s.ctime_ns, fake] },
            "binaries": {}
        });
        fs::write(dir.join("hp/stat-cache.json"), json.to_string()).unwrap();
        let hints = Hints::new(&dir.join("hp"));
        let q = |_| Query {
            path: p.as_path().into(),
            stamp: Some(s),
        };
        let got = hints.digests(1, q, true, true).unwrap();
        assert_eq!(got[0].as_ref().unwrap().to_hex(), fake);
        assert!(dir.join("hp/stat-cache.bin").exists());
        assert!(!dir.join("hp/stat-cache.json").exists());
        let got = hints.digests(1, q, true, false).unwrap();
        assert_eq!(got[0].as_ref().unwrap().to_hex(), fake);
        let _ = fs::remove_dir_all(&dir);
    }
}
