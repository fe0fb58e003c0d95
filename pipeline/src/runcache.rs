//! `.hp/runs.log` and `.hp/runs.index`: the run cache, one record per executed cache
//! key, as a log a run appends to and a sorted index of it.
//!
//! A record is what it was as a file of its own (`.hp/runs/<ab>/<key>.json`, the
//! `hp.run-record/1` JSON, now without indentation); the container changed because one
//! file per task was the largest single cost of committing one (a temporary file, its
//! write and a rename, ~80 µs of the orchestrator's ~0.45 ms per task at 10k episodes,
//! a fifth of its CPU in `perf`), and a build root of 100k episodes held 300k of them.
//! Appending a frame is one `write`.
//!
//! Layout (little-endian):
//! ```text
//! runs.log     magic "HPRUNLOG" · version u32 · generation u64
//!              frames: u32 n · key [32] · check [8] · n bytes of JSON
//!              (check: the first 8 bytes of BLAKE3(key ‖ JSON))
//! runs.index   magic "HPRUNIDX" · version u32 · bits u32 · generation u64 ·
//!              covered u64 (the log's bytes it indexes) · count u64
//!              count × (key [32] · offset u64), sorted by key, one per key
//!              2^bits × u32: the end of each bucket of keys by their first `bits` bits
//! ```
//! A lookup reads its key's bucket (a few entries: `bits` grows with the count) and
//! then its frame: two `pread`s, none for a key whose bucket is empty. The frames past
//! what the index covers (a run killed before it merged them, or the index gone or of
//! another generation) are scanned when the cache is opened and held, sorted, in memory;
//! a frame that is cut short or whose check fails ends the log there, and a run cuts
//! the log back to it before appending (it holds `RUN-LOCK`). Later frames of a key
//! supersede earlier ones. The end of a run merges what it appended into a new index
//! (written beside and renamed; a no-op run writes nothing); `gc` writes a new log of
//! the records it keeps, a generation on, then its index.
//!
//! Readers without `RUN-LOCK` (`status`, `run --dry-run`) read the same way and see the
//! frames that were complete when they opened it.

use std::fs::{self, File};
use std::io::{self, BufReader, BufWriter, Read, Seek, SeekFrom, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use hp_core::digest::Digest;
use hp_core::schema;

use crate::store::RunRecord;

const LOG_MAGIC: &[u8; 8] = b"HPRUNLOG";
const INDEX_MAGIC: &[u8; 8] = b"HPRUNIDX";
const VERSION: u32 = 1;
/// Magic, version, generation.
const LOG_HEAD: u64 = 8 + 4 + 8;
/// Magic, version, bits, generation, covered, count.
const INDEX_HEAD: u64 = 8 + 4 + 4 + 8 + 8 + 8;
/// Length, key, check.
const FRAME_HEAD: usize = 4 + 32 + 8;
const ENTRY: usize = 32 + 8;
/// No record is near this (a reduce's quarantine list of many episodes is the largest);
/// a longer length is damage.
const FRAME_MAX: u32 = 256 << 20;
/// At most this many keys per bucket on average (or one bucket).
const BUCKET_KEYS: u64 = 4;
const BITS_MAX: u32 = 16;

/// A frame's key and where it starts in the log.
type Entry = ([u8; 32], u64);

fn bad(what: impl Into<String>) -> io::Error {
    io::Error::new(io::ErrorKind::InvalidData, what.into())
}

fn check(key: &[u8; 32], json: &[u8]) -> [u8; 8] {
    let mut h = blake3::Hasher::new();
    h.update(key).update(json);
    let mut c = [0u8; 8];
    c.copy_from_slice(&h.finalize().as_bytes()[..8]);
    c
}

fn frame(key: &[u8; 32], json: &[u8]) -> io::Result<Vec<u8>> {
    let n = u32::try_from(json.len())
        .ok()
        .filter(|&n| n <= FRAME_MAX)
        .ok_or_else(|| bad(format!("a run record of {} bytes", json.len())))?;
    let mut f = Vec::with_capacity(FRAME_HEAD + json.len());
    f.extend_from_slice(&n.to_le_bytes());
    f.extend_from_slice(key);
    f.extend_from_slice(&check(key, json));
    f.extend_from_slice(json);
    Ok(f)
}

/// A log's header.
fn log_head(generation: u64) -> Vec<u8> {
    let mut h = Vec::with_capacity(LOG_HEAD as usize);
    h.extend_from_slice(LOG_MAGIC);
    h.extend_from_slice(&VERSION.to_le_bytes());
    h.extend_from_slice(&generation.to_le_bytes());
    h
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().expect("4 bytes"))
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().expect("8 bytes"))
}

fn key_at(b: &[u8], at: usize) -> [u8; 32] {
    b[at..at + 32].try_into().expect("32 bytes")
}

/// The bucket of a key: its first `bits` bits.
fn bucket(key: &[u8; 32], bits: u32) -> usize {
    if bits == 0 {
        return 0;
    }
    (u32::from_be_bytes(key[..4].try_into().expect("4 bytes")) >> (32 - bits)) as usize
}

fn bits_for(count: u64) -> u32 {
    let mut bits = 0;
    while bits < BITS_MAX && (count >> bits) > BUCKET_KEYS {
        bits += 1;
    }
    bits
}

/// The frames of `r` from byte `from` on, as (key, offset) in log order, and where the
/// last whole frame ends.
fn scan(r: &File, from: u64, len: u64) -> io::Result<(Vec<Entry>, u64)> {
    let mut found = Vec::new();
    let mut rd = BufReader::with_capacity(256 << 10, r);
    rd.seek(SeekFrom::Start(from))?;
    let mut at = from;
    let mut head = [0u8; FRAME_HEAD];
    let mut json = Vec::new();
    loop {
        // (A file cut below where the scan starts reads as no frames.)
        if len.saturating_sub(at) < FRAME_HEAD as u64 {
            break;
        }
        rd.read_exact(&mut head)?;
        let n = u32_at(&head, 0);
        let end = at + FRAME_HEAD as u64 + u64::from(n);
        if n > FRAME_MAX || end > len {
            break;
        }
        json.resize(n as usize, 0);
        rd.read_exact(&mut json)?;
        let key = key_at(&head, 4);
        if head[36..44] != check(&key, &json) {
            break;
        }
        found.push((key, at));
        at = end;
    }
    Ok((found, at))
}

/// Sorted by key, the last (largest offset) of each key kept, in place.
fn sort_last(mut v: Vec<Entry>) -> Vec<Entry> {
    v.sort_unstable_by(|a, b| a.0.cmp(&b.0).then(b.1.cmp(&a.1)));
    v.dedup_by(|later, first| later.0 == first.0);
    v
}

struct Index {
    file: File,
    bits: u32,
    count: u64,
    covered: u64,
    /// The end of each bucket (entries).
    ends: Vec<u32>,
}

impl Index {
    fn open(path: &Path, generation: u64, log_len: u64) -> io::Result<Index> {
        let file = File::open(path)?;
        let mut head = [0u8; INDEX_HEAD as usize];
        file.read_exact_at(&mut head, 0)?;
        if &head[..8] != INDEX_MAGIC || u32_at(&head, 8) != VERSION {
            return Err(bad("not a run cache index of this version"));
        }
        let bits = u32_at(&head, 12);
        let (g, covered, count) = (u64_at(&head, 16), u64_at(&head, 24), u64_at(&head, 32));
        if g != generation {
            return Err(bad("an index of another generation of the log"));
        }
        if bits > BITS_MAX || covered < LOG_HEAD || covered > log_len || count > u32::MAX as u64 {
            return Err(bad("an index header out of range"));
        }
        let buckets = 1u64 << bits;
        let want = INDEX_HEAD + count * ENTRY as u64 + buckets * 4;
        if file.metadata()?.len() != want {
            return Err(bad("an index of the wrong length"));
        }
        let mut raw = vec![0u8; (buckets * 4) as usize];
        file.read_exact_at(&mut raw, INDEX_HEAD + count * ENTRY as u64)?;
        let ends: Vec<u32> = raw.chunks_exact(4).map(|c| u32_at(c, 0)).collect();
        if ends.windows(2).any(|w| w[0] > w[1]) || ends.last().map(|&e| e as u64) != Some(count) {
            return Err(bad("an index whose buckets do not add up"));
        }
        Ok(Index {
            file,
            bits,
            count,
            covered,
            ends,
        })
    }

    /// Where the frame of `key` is, if the index has it.
    fn find(&self, key: &[u8; 32]) -> io::Result<Option<u64>> {
        let b = bucket(key, self.bits);
        let start = if b == 0 { 0 } else { self.ends[b - 1] as u64 };
        let end = self.ends[b] as u64;
        if start == end {
            return Ok(None);
        }
        let mut raw = vec![0u8; ((end - start) as usize) * ENTRY];
        self.file
            .read_exact_at(&mut raw, INDEX_HEAD + start * ENTRY as u64)?;
        let found = raw
            .chunks_exact(ENTRY)
            .find(|e| e[..32] == key[..])
            .map(|e| u64_at(e, 32));
        Ok(found)
    }

    /// Each key's newest entry, in key order: this index's (if any) merged with `newer`
    /// (sorted, one per key), whose entry wins where both have a key.
    fn newest(
        index: Option<&Index>,
        newer: impl IntoIterator<Item = Entry>,
        mut f: impl FnMut(Entry) -> io::Result<()>,
    ) -> io::Result<()> {
        let mut newer = newer.into_iter().peekable();
        if let Some(index) = index {
            for e in index.entries()? {
                let (k, off) = e?;
                while let Some(n) = newer.next_if(|n| n.0 < k) {
                    f(n)?;
                }
                f(newer.next_if(|n| n.0 == k).unwrap_or((k, off)))?;
            }
        }
        newer.try_for_each(f)
    }

    /// Every entry, in key order.
    fn entries(&self) -> io::Result<impl Iterator<Item = io::Result<Entry>> + '_> {
        let mut rd = BufReader::with_capacity(256 << 10, &self.file);
        rd.seek(SeekFrom::Start(INDEX_HEAD))?;
        let mut left = self.count;
        Ok(std::iter::from_fn(move || {
            if left == 0 {
                return None;
            }
            left -= 1;
            let mut e = [0u8; ENTRY];
            Some(
                rd.read_exact(&mut e)
                    .map(|()| (key_at(&e, 0), u64_at(&e, 32))),
            )
        }))
    }
}

/// Writes an index, entry by entry in key order, then its buckets and header.
struct IndexWriter {
    w: BufWriter<File>,
    tmp: PathBuf,
    count: u64,
    /// Entries per bucket of the most bits, folded to the chosen bits at the end.
    per: Vec<u32>,
}

impl IndexWriter {
    fn new(tmp: PathBuf) -> io::Result<IndexWriter> {
        let mut w = BufWriter::with_capacity(256 << 10, File::create(&tmp)?);
        w.write_all(&[0u8; INDEX_HEAD as usize])?;
        Ok(IndexWriter {
            w,
            tmp,
            count: 0,
            per: vec![0; 1 << BITS_MAX],
        })
    }

    fn push(&mut self, key: &[u8; 32], off: u64) -> io::Result<()> {
        self.w.write_all(key)?;
        self.w.write_all(&off.to_le_bytes())?;
        self.per[bucket(key, BITS_MAX)] += 1;
        self.count += 1;
        Ok(())
    }

    /// Finish and rename onto `path`.
    fn commit(mut self, path: &Path, generation: u64, covered: u64) -> io::Result<()> {
        if self.count > u32::MAX as u64 {
            return Err(bad("more than 2^32 run records"));
        }
        let bits = bits_for(self.count);
        let fold = 1usize << (BITS_MAX - bits);
        let mut end = 0u32;
        for chunk in self.per.chunks(fold) {
            end += chunk.iter().sum::<u32>();
            self.w.write_all(&end.to_le_bytes())?;
        }
        let mut head = Vec::with_capacity(INDEX_HEAD as usize);
        head.extend_from_slice(INDEX_MAGIC);
        head.extend_from_slice(&VERSION.to_le_bytes());
        head.extend_from_slice(&bits.to_le_bytes());
        head.extend_from_slice(&generation.to_le_bytes());
        head.extend_from_slice(&covered.to_le_bytes());
        head.extend_from_slice(&self.count.to_le_bytes());
        let f = self.w.into_inner().map_err(|e| e.into_error())?;
        f.write_all_at(&head, 0)?;
        drop(f);
        fs::rename(&self.tmp, path)
    }
}

fn tmp_of(path: &Path) -> PathBuf {
    let mut p = path.as_os_str().to_owned();
    p.push(format!(".tmp-{}", std::process::id()));
    PathBuf::from(p)
}

/// The run cache of one build root, opened once per process.
pub struct RunCache {
    log_path: PathBuf,
    index_path: PathBuf,
    /// Read handle; `None` where there is no log (or no usable one).
    log: Option<File>,
    generation: u64,
    /// Where the last whole frame ended when it was opened.
    log_len: u64,
    index: Option<Index>,
    /// Frames past the index's coverage: (key, offset), sorted, the last of each key.
    tail: Vec<Entry>,
    /// Set by [`RunCache::open_for_run`].
    append: Option<Mutex<File>>,
}

/// What [`RunCache::compact`] removed.
#[derive(Debug, Default, PartialEq)]
pub struct Compacted {
    pub records: u64,
    pub bytes: u64,
}

impl RunCache {
    pub fn log_path(hp: &Path) -> PathBuf {
        hp.join("runs.log")
    }

    pub fn index_path(hp: &Path) -> PathBuf {
        hp.join("runs.index")
    }

    /// Open for reading. A missing log is an empty cache; a damaged one is read up to its
    /// damage (a cache: what is lost is rerun).
    pub fn open(hp: &Path) -> RunCache {
        let mut c = RunCache {
            log_path: Self::log_path(hp),
            index_path: Self::index_path(hp),
            log: None,
            generation: 0,
            log_len: LOG_HEAD,
            index: None,
            tail: Vec::new(),
            append: None,
        };
        if let Err(e) = c.load() {
            if e.kind() != io::ErrorKind::NotFound {
                tracing::warn!("run cache {}: {e}; read as empty", c.log_path.display());
            }
            c.log = None;
            c.index = None;
            c.tail.clear();
            c.log_len = LOG_HEAD;
        }
        c
    }

    fn load(&mut self) -> io::Result<()> {
        let log = File::open(&self.log_path)?;
        let len = log.metadata()?.len();
        let mut head = [0u8; LOG_HEAD as usize];
        log.read_exact_at(&mut head, 0)
            .map_err(|_| bad("shorter than its header"))?;
        if &head[..8] != LOG_MAGIC || u32_at(&head, 8) != VERSION {
            return Err(bad("not a run cache log of this version"));
        }
        self.generation = u64_at(&head, 12);
        self.index = match Index::open(&self.index_path, self.generation, len) {
            Ok(i) => Some(i),
            Err(e) => {
                if e.kind() != io::ErrorKind::NotFound {
                    tracing::warn!(
                        "run cache index {}: {e}; the log is read instead",
                        self.index_path.display()
                    );
                }
                None
            }
        };
        let from = self.index.as_ref().map_or(LOG_HEAD, |i| i.covered);
        let (found, end) = scan(&log, from, len)?;
        self.tail = sort_last(found);
        self.log_len = end;
        self.log = Some(log);
        Ok(())
    }

    /// Open for a run (with `RUN-LOCK` held): as [`RunCache::open`], then the log cut
    /// back to its last whole frame (or made), ready to append, and the records of an
    /// older build root's `.hp/runs/` folder taken over.
    pub fn open_for_run(hp: &Path) -> io::Result<RunCache> {
        // Temporaries of a killed run's merge or `gc`.
        if let Ok(entries) = fs::read_dir(hp) {
            for e in entries.flatten() {
                let n = e.file_name();
                let n = n.to_string_lossy();
                if n.starts_with("runs.log.tmp-") || n.starts_with("runs.index.tmp-") {
                    let _ = fs::remove_file(e.path());
                }
            }
        }
        let mut c = Self::open(hp);
        let mut f = match &c.log {
            Some(_) => {
                let f = fs::OpenOptions::new().write(true).open(&c.log_path)?;
                if f.metadata()?.len() != c.log_len {
                    tracing::warn!(
                        "run cache {}: cut back to its last whole record at byte {}",
                        c.log_path.display(),
                        c.log_len
                    );
                    f.set_len(c.log_len)?;
                }
                f
            }
            None => {
                // None, or unreadable: a new log (a new generation, so that no old
                // index is trusted with it).
                let generation = c.generation.wrapping_add(1);
                let tmp = tmp_of(&c.log_path);
                fs::write(&tmp, log_head(generation))?;
                fs::rename(&tmp, &c.log_path)?;
                c.generation = generation;
                c.log_len = LOG_HEAD;
                c.index = None;
                c.tail.clear();
                c.log = Some(File::open(&c.log_path)?);
                fs::OpenOptions::new().write(true).open(&c.log_path)?
            }
        };
        f.seek(SeekFrom::End(0))?;
        c.append = Some(Mutex::new(f));
        c.take_over_files(&hp.join("runs"))?;
        Ok(c)
    }

    /// The `hp.run-record/1` files of `.hp/runs/<ab>/<key>.json` (the layout before this
    /// log), appended in name order, then the folder removed.
    fn take_over_files(&mut self, dir: &Path) -> io::Result<()> {
        let Ok(shards) = fs::read_dir(dir) else {
            return Ok(());
        };
        let mut files = Vec::new();
        for s in shards.flatten() {
            if let Ok(entries) = fs::read_dir(s.path()) {
                files.extend(entries.flatten().map(|e| e.path()));
            }
        }
        files.sort();
        let mut n = 0usize;
        for p in &files {
            let Some(key) = p
                .file_name()
                .and_then(|n| n.to_str())
                .and_then(|n| n.strip_suffix(".json"))
                .and_then(Digest::from_hex)
            else {
                continue;
            };
            let Ok(text) = fs::read_to_string(p) else {
                continue;
            };
            match serde_json::from_str::<RunRecord>(&text) {
                Ok(r) if r.schema == schema::RUN_RECORD && r.key == key.to_hex() => {
                    self.append(&key, &r)?;
                    n += 1;
                }
                _ => {}
            }
        }
        fs::remove_dir_all(dir)?;
        if n > 0 {
            tracing::info!(
                "run cache: took over {n} run records from {}",
                dir.display()
            );
        }
        Ok(())
    }

    /// The record of `key`, if the cache has a whole one.
    pub fn get(&self, key: &Digest) -> Option<RunRecord> {
        let k = &key.0;
        let at = match self.tail.binary_search_by(|e| e.0.cmp(k)) {
            Ok(i) => self.tail[i].1,
            Err(_) => self.index.as_ref()?.find(k).ok()??,
        };
        let json = self.read_frame(k, at).ok()?;
        let r: RunRecord = serde_json::from_slice(&json).ok()?;
        (r.schema == schema::RUN_RECORD && r.key == key.to_hex()).then_some(r)
    }

    /// The JSON of the frame at `at`, checked to be `key`'s.
    fn read_frame(&self, key: &[u8; 32], at: u64) -> io::Result<Vec<u8>> {
        let log = self.log.as_ref().ok_or_else(|| bad("no log"))?;
        if at < LOG_HEAD || at > self.log_len.saturating_sub(FRAME_HEAD as u64) {
            return Err(bad("an offset past the log"));
        }
        let mut head = [0u8; FRAME_HEAD];
        log.read_exact_at(&mut head, at)?;
        let n = u32_at(&head, 0);
        if n > FRAME_MAX || at + FRAME_HEAD as u64 + u64::from(n) > self.log_len {
            return Err(bad("a frame past the log"));
        }
        let mut json = vec![0u8; n as usize];
        log.read_exact_at(&mut json, at + FRAME_HEAD as u64)?;
        if key_at(&head, 4) != *key || head[36..44] != check(key, &json) {
            return Err(bad("a frame that is not its key's"));
        }
        Ok(json)
    }

    /// Append the record of `key` (one `write`; workers call this concurrently).
    pub fn append(&self, key: &Digest, r: &RunRecord) -> io::Result<()> {
        let json = serde_json::to_vec(r).map_err(io::Error::other)?;
        let f = frame(&key.0, &json)?;
        let Some(a) = &self.append else {
            return Err(io::Error::other(
                "internal: the run cache was not opened for a run",
            ));
        };
        let mut a = a
            .lock()
            .map_err(|_| io::Error::other("run cache poisoned"))?;
        a.write_all(&f)
    }

    /// The end of a run: the frames appended since the index was written merged into a
    /// new one (nothing written where there are none).
    pub fn merge(&self) -> io::Result<()> {
        let Some(log) = &self.log else {
            return Ok(());
        };
        let covered = self.index.as_ref().map_or(LOG_HEAD, |i| i.covered);
        let len = log.metadata()?.len();
        let (found, end) = scan(log, covered, len)?;
        if found.is_empty() {
            return Ok(());
        }
        let mut w = IndexWriter::new(tmp_of(&self.index_path))?;
        Index::newest(self.index.as_ref(), sort_last(found), |(k, off)| {
            w.push(&k, off)
        })?;
        w.commit(&self.index_path, self.generation, end)
    }

    /// `gc`: a new log holding only the records of `keep` (sorted), in key order, a
    /// generation on, and its index. Nothing is written where nothing would go.
    pub fn compact(&self, keep: &[Digest]) -> io::Result<Compacted> {
        let Some(log) = &self.log else {
            return Ok(Compacted::default());
        };
        let len = log.metadata()?.len();
        // Every key's newest frame, in key order: the index's merged with the tail's.
        let mut total = 0u64;
        let mut kept: Vec<Entry> = Vec::new();
        Index::newest(self.index.as_ref(), self.tail.iter().copied(), |e| {
            total += 1;
            if keep.binary_search_by(|d| d.0.cmp(&e.0)).is_ok() {
                kept.push(e);
            }
            Ok(())
        })?;
        let removed = total - kept.len() as u64;
        if removed == 0 {
            // Nothing to drop: rewritten only where superseded frames take room, i.e.
            // where the kept frames (their lengths read, not their JSON) fall short of
            // the log.
            let mut live = Some(LOG_HEAD);
            let mut n = [0u8; 4];
            for (_, at) in &kept {
                live = match (live, log.read_exact_at(&mut n, *at)) {
                    (Some(l), Ok(())) => {
                        Some(l + (FRAME_HEAD + u32::from_le_bytes(n) as usize) as u64)
                    }
                    _ => None,
                };
            }
            if live == Some(len) {
                return Ok(Compacted::default());
            }
        }
        let generation = self.generation.wrapping_add(1);
        let tmp = tmp_of(&self.log_path);
        let mut out = BufWriter::with_capacity(256 << 10, File::create(&tmp)?);
        out.write_all(&log_head(generation))?;
        let mut w = IndexWriter::new(tmp_of(&self.index_path))?;
        let mut at = LOG_HEAD;
        // A record that cannot be read back whole (damage) is dropped, not kept failing.
        let mut unreadable = 0u64;
        for (k, old) in &kept {
            let Ok(json) = self.read_frame(k, *old) else {
                unreadable += 1;
                continue;
            };
            let f = frame(k, &json)?;
            out.write_all(&f)?;
            w.push(k, at)?;
            at += f.len() as u64;
        }
        out.flush()?;
        drop(out);
        // The log first: killed between the two, the old index is of another
        // generation and is not trusted with the new log.
        fs::rename(&tmp, &self.log_path)?;
        w.commit(&self.index_path, generation, at)?;
        Ok(Compacted {
            records: removed + unreadable,
            bytes: len.saturating_sub(at),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::TaskStatus;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("hp-runcache-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        fs::create_dir_all(&d).unwrap();
        d
    }

    fn key(i: u32) -> Digest {
        hp_core::digest::KeyBuilder::new("test")
            .str(&i.to_string())
            .finish()
    }

    fn rec(k: &Digest, stage: &str) -> RunRecord {
        RunRecord {
            schema: schema::RUN_RECORD.to_string(),
            key: k.to_hex(),
            stage: stage.to_string(),
            version: 1,
            status: TaskStatus::Ok,
            outputs: Default::default(),
            quarantined: Vec::new(),
            counters: Default::default(),
            warnings: Vec::new(),
        }
    }

    /// A cache opened for a run with the records of `keys` appended (stage names by
    /// `stage`), not merged.
    fn appended(d: &Path, keys: std::ops::Range<u32>, stage: impl Fn(u32) -> String) -> RunCache {
        let c = RunCache::open_for_run(d).unwrap();
        for i in keys {
            c.append(&key(i), &rec(&key(i), &stage(i))).unwrap();
        }
        c
    }

    fn stage_of(c: &RunCache, k: &Digest) -> Option<String> {
        c.get(k).map(|r| r.stage)
    }

    #[test]
    fn appended_records_are_found_before_and_after_the_merge() {
        let d = dir("merge");
        let c = appended(&d, 0..300, |i| format!("s{i}"));
        // Not merged (a killed run): found from the log's tail.
        let r = RunCache::open(&d);
        assert!(r.index.is_none());
        assert_eq!(r.tail.len(), 300);
        assert_eq!(stage_of(&r, &key(7)).as_deref(), Some("s7"));
        c.merge().unwrap();
        let r = RunCache::open(&d);
        assert!(r.index.is_some() && r.tail.is_empty());
        for i in 0..300 {
            assert_eq!(stage_of(&r, &key(i)), Some(format!("s{i}")));
        }
        assert_eq!(stage_of(&r, &key(300)), None);
        assert!(r.index.as_ref().unwrap().bits > 0);
        // A second run supersedes one record and adds one; both merged again.
        let c = RunCache::open_for_run(&d).unwrap();
        c.append(&key(5), &rec(&key(5), "again")).unwrap();
        c.append(&key(400), &rec(&key(400), "new")).unwrap();
        assert_eq!(
            stage_of(&RunCache::open(&d), &key(5)).as_deref(),
            Some("again")
        );
        c.merge().unwrap();
        let r = RunCache::open(&d);
        assert!(r.tail.is_empty());
        assert_eq!(r.index.as_ref().unwrap().count, 301);
        assert_eq!(stage_of(&r, &key(5)).as_deref(), Some("again"));
        assert_eq!(stage_of(&r, &key(400)).as_deref(), Some("new"));
        assert_eq!(stage_of(&r, &key(6)).as_deref(), Some("s6"));
        // A run that appends nothing writes no index.
        let before = fs::metadata(RunCache::index_path(&d))
            .unwrap()
            .modified()
            .unwrap();
        RunCache::open_for_run(&d).unwrap().merge().unwrap();
        let after = fs::metadata(RunCache::index_path(&d))
            .unwrap()
            .modified()
            .unwrap();
        assert_eq!(before, after);
        fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_torn_frame_ends_the_log_and_a_run_cuts_it_back() {
        let d = dir("torn");
        let c = appended(&d, 0..3, |_| "a".into());
        drop(c);
        let log = RunCache::log_path(&d);
        let len = fs::metadata(&log).unwrap().len();
        // Killed mid-write: the last frame cut short.
        let f = fs::OpenOptions::new().write(true).open(&log).unwrap();
        f.set_len(len - 5).unwrap();
        drop(f);
        let r = RunCache::open(&d);
        assert!(r.get(&key(1)).is_some());
        assert!(r.get(&key(2)).is_none());
        // A run cuts it back, and what it appends after is found.
        let c = RunCache::open_for_run(&d).unwrap();
        c.append(&key(9), &rec(&key(9), "after")).unwrap();
        let r = RunCache::open(&d);
        assert_eq!(stage_of(&r, &key(9)).as_deref(), Some("after"));
        assert!(r.get(&key(0)).is_some() && r.get(&key(2)).is_none());
        fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_log_cut_below_its_index_is_read_up_to_the_cut() {
        let d = dir("cut");
        let c = appended(&d, 0..10, |_| "a".into());
        c.merge().unwrap();
        drop(c);
        let log = RunCache::log_path(&d);
        let len = fs::metadata(&log).unwrap().len();
        let f = fs::OpenOptions::new().write(true).open(&log).unwrap();
        f.set_len(len / 2).unwrap();
        drop(f);
        let r = RunCache::open(&d);
        assert!(r.index.is_none(), "an index past its log is not trusted");
        let found = (0..10).filter(|&i| r.get(&key(i)).is_some()).count();
        assert!((1..10).contains(&found), "{found}");
        // A run merges what is left into a new index, and nothing panics on the way.
        let c = RunCache::open_for_run(&d).unwrap();
        c.merge().unwrap();
        let r = RunCache::open(&d);
        assert_eq!((0..10).filter(|&i| r.get(&key(i)).is_some()).count(), found);
        fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn damage_is_never_a_panic_and_never_a_wrong_record() {
        let d = dir("flip");
        let c = appended(&d, 0..40, |i| format!("s{i}"));
        c.merge().unwrap();
        drop(c);
        for path in [RunCache::log_path(&d), RunCache::index_path(&d)] {
            let good = fs::read(&path).unwrap();
            for at in (0..good.len()).step_by(7) {
                let mut b = good.clone();
                b[at] ^= 0x41;
                fs::write(&path, &b).unwrap();
                let r = RunCache::open(&d);
                for i in 0..40 {
                    if let Some(s) = stage_of(&r, &key(i)) {
                        assert_eq!(s, format!("s{i}"), "flip at {at} of {}", path.display());
                    }
                }
            }
            fs::write(&path, &good).unwrap();
        }
        // A log of another generation than its index: the index is not trusted, and the
        // whole log is read instead.
        let log = RunCache::log_path(&d);
        let mut b = fs::read(&log).unwrap();
        b[12] ^= 1;
        fs::write(&log, &b).unwrap();
        let r = RunCache::open(&d);
        assert!(r.index.is_none());
        assert_eq!(r.tail.len(), 40);
        fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn gc_keeps_what_it_is_told_in_a_new_generation() {
        let d = dir("gc");
        let c = appended(&d, 0..50, |i| format!("s{i}"));
        c.merge().unwrap();
        // Superseded and unmerged frames too.
        let c = RunCache::open_for_run(&d).unwrap();
        c.append(&key(3), &rec(&key(3), "newer")).unwrap();
        c.append(&key(60), &rec(&key(60), "tail")).unwrap();
        drop(c);
        let mut keep: Vec<Digest> = [3, 4, 60].iter().map(|&i| key(i)).collect();
        keep.sort_unstable();
        let len = fs::metadata(RunCache::log_path(&d)).unwrap().len();
        let c = RunCache::open(&d);
        let g = c.generation;
        let done = c.compact(&keep).unwrap();
        assert_eq!(done.records, 48);
        let after = fs::metadata(RunCache::log_path(&d)).unwrap().len();
        assert_eq!(done.bytes, len - after);
        let r = RunCache::open(&d);
        assert_eq!(r.generation, g + 1);
        assert!(r.tail.is_empty(), "the new index covers the new log");
        assert_eq!(stage_of(&r, &key(3)).as_deref(), Some("newer"));
        assert_eq!(stage_of(&r, &key(4)).as_deref(), Some("s4"));
        assert_eq!(stage_of(&r, &key(60)).as_deref(), Some("tail"));
        assert_eq!(stage_of(&r, &key(5)), None);
        // Again: nothing to remove, nothing written.
        assert_eq!(r.compact(&keep).unwrap(), Compacted::default());
        assert_eq!(RunCache::open(&d).generation, g + 1);
        fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn gc_drops_a_damaged_record_rather_than_failing() {
        let d = dir("gc-damaged");
        let c = appended(&d, 0..3, |i| format!("s{i}"));
        c.merge().unwrap();
        drop(c);
        let log = RunCache::log_path(&d);
        let at = RunCache::open(&d)
            .index
            .as_ref()
            .unwrap()
            .find(&key(1).0)
            .unwrap()
            .unwrap() as usize;
        let mut b = fs::read(&log).unwrap();
        b[at + FRAME_HEAD + 3] ^= 0x20;
        fs::write(&log, &b).unwrap();
        // Key 0 goes, 1 (damaged) and 2 are kept: the rewrite drops 1 too.
        let mut keep: Vec<Digest> = (1..3).map(key).collect();
        keep.sort_unstable();
        let done = RunCache::open(&d).compact(&keep).unwrap();
        assert_eq!(done.records, 2);
        let r = RunCache::open(&d);
        assert_eq!(stage_of(&r, &key(0)), None);
        assert_eq!(stage_of(&r, &key(1)), None);
        assert_eq!(stage_of(&r, &key(2)).as_deref(), Some("s2"));
        fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn the_files_of_an_older_build_root_are_taken_over() {
        let d = dir("take");
        let k = key(1);
        let h = k.to_hex();
        let shard = d.join("runs").join(&h[..2]);
        fs::create_dir_all(&shard).unwrap();
        fs::write(
            shard.join(format!("{h}.json")),
            serde_json::to_vec_pretty(&rec(&k, "old")).unwrap(),
        )
        .unwrap();
        // A file under another key's name is not taken.
        let other = key(2).to_hex();
        fs::write(
            shard.join(format!("{other}.json")),
            serde_json::to_vec_pretty(&rec(&k, "mislabelled")).unwrap(),
        )
        .unwrap();
        let c = RunCache::open_for_run(&d).unwrap();
        c.merge().unwrap();
        assert!(!d.join("runs").exists());
        let r = RunCache::open(&d);
        assert_eq!(stage_of(&r, &k).as_deref(), Some("old"));
        assert_eq!(stage_of(&r, &key(2)), None);
        fs::remove_dir_all(&d).unwrap();
    }
}
