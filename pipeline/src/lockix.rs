//! `.hp/lock.index`: the lock file as a run reads it, on disk rather than in memory.
//!
//! `pipeline.lock` stays the artifact (deterministic JSON, the same bytes as before); the
//! index is a derived copy in the build root's private folder, written beside every lock
//! the orchestrator commits. A run opens it instead of parsing the JSON: at 100k
//! episodes the parsed lock was ~70 MB of the orchestrator's heap and a quarter of a
//! no-op run's time. A run reads the old lock twice, both in each stage's name order:
//! once to find each task's old entry (a merge of the stage's sorted names with the
//! plan's sorted episodes, [`LockIndex::join`]), and once to write the new lock, entry
//! by entry (an unchanged entry's bytes are copied, not decoded). Between the two, a
//! task's old entry is read at its place ([`At`]), through a window of 64 KiB: tasks
//! become ready in name order, so lookups mostly hit the window.
//!
//! Why not SQLite (already in the workspace): 200k point lookups took 0.82 s, too slow
//! for a no-op run under 2 s; the index needs no lookup by name at all, only ordered
//! walks, which a flat file gives for the cost of reading it.
//!
//! Layout (little-endian):
//! ```text
//! header   magic "hp-lkix" 0x01 · version u32 · 0 u32
//!          stamp of the pipeline.lock it copies (size, inode, mtime ns, ctime ns: 4 × u64)
//!          BLAKE3 of everything after the header (32 bytes)
//! stages   per stage, its entries in name order: str name · u32 length · record
//! footer   str schema · u32 stages · per stage: str name · str uses · u32 version ·
//!          str params (JSON) · str binary · u64 offset · u64 length · u64 tasks
//! trailer  u64 footer offset
//! record   key [32] · u8 status · u32 n · n × (str port · [32]) outputs ·
//!          u8 has reason · (str reason) · u32 n · n × (str port · [32]) inputs ·
//!          u32 n · n × (str port · u32 m · m × (str episode · [32])) members
//! str      u32 length · UTF-8 bytes
//! ```
//! The index is trusted only while its stamp is the lock file's (the lock is only ever
//! replaced by a rename, and a hand edit changes its ctime) and its hash matches its
//! bytes; otherwise it is rebuilt from the JSON. It is written before the lock it
//! copies is renamed into place and renamed itself after, so a run killed between
//! leaves an index whose stamp does not match.

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use serde::ser::{Error as _, SerializeMap, SerializeStruct};
use serde::{Serialize, Serializer};
use serde_json::Value;

use hp_core::digest::Digest;
use hp_core::schema;

use crate::hex::Hex;
use crate::ports::Ports;
use crate::store::{LockFile, LockTask, TaskStatus};

const MAGIC: &[u8; 8] = b"hp-lkix\x01";
const VERSION: u32 = 1;
/// Magic, version, reserved, stamp, hash.
const HEADER: u64 = 8 + 4 + 4 + 32 + 32;
const STAMP_AT: u64 = 16;
/// Bytes read at a time, sequentially or around a lookup.
const WINDOW: usize = 64 << 10;

/// What identifies the lock file an index copies: size, inode, mtime and ctime.
pub type LockStamp = [u64; 4];

fn bad(what: impl Into<String>) -> io::Error {
    io::Error::new(io::ErrorKind::InvalidData, what.into())
}

/// Where an entry's record is in the index. A record is never empty, so an
/// `Option<At>` (one per task) is 12 bytes, aligned to 4 (the offset as two halves):
/// with a `u64` it was 16, and made a task 48 bytes rather than 40.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct At {
    off: [u32; 2],
    len: std::num::NonZeroU32,
}

impl At {
    fn new(off: u64, len: std::num::NonZeroU32) -> At {
        At {
            off: [off as u32, (off >> 32) as u32],
            len,
        }
    }

    fn off(self) -> u64 {
        u64::from(self.off[0]) | (u64::from(self.off[1]) << 32)
    }

    fn len(self) -> usize {
        self.len.get() as usize
    }
}

/// A stage of the old lock: its definition in memory, its entries on disk.
#[derive(Clone, Debug)]
pub struct IxStage {
    pub uses: String,
    pub version: u32,
    pub params: BTreeMap<String, Value>,
    pub binary: String,
    off: u64,
    len: u64,
    pub tasks: u64,
}

/// A task's entry, as lookups and the `out/` view need it.
#[derive(Debug)]
pub struct Head {
    pub key: Digest,
    pub status: TaskStatus,
    pub outputs: Ports<Hex>,
}

/// Bytes `[start, start + buf.len())` of a file.
struct Window {
    buf: Vec<u8>,
    start: u64,
}

impl Window {
    fn new() -> Window {
        Window {
            buf: Vec::new(),
            start: 0,
        }
    }

    fn get(&mut self, f: &File, end: u64, off: u64, len: usize) -> io::Result<&[u8]> {
        let stop = off
            .checked_add(len as u64)
            .filter(|&e| e <= end)
            .ok_or_else(|| bad(format!("a read of {len} bytes at {off} runs past the end")))?;
        if off < self.start || stop > self.start + self.buf.len() as u64 {
            let n = (len.max(WINDOW) as u64).min(end - off) as usize;
            if self.buf.capacity() > 16 * WINDOW && n <= WINDOW {
                // A big record (a reduce's members) was read: not kept for the rest.
                self.buf = Vec::new();
            }
            self.buf.resize(n, 0);
            if let Err(e) = f.read_exact_at(&mut self.buf, off) {
                // Nothing half read is served later.
                self.buf.clear();
                return Err(e);
            }
            self.start = off;
        }
        let s = (off - self.start) as usize;
        Ok(&self.buf[s..s + len])
    }
}

/// A few windows, the least recently used one moved when none holds a read. A run reads
/// the old lock at a few places at once, in name order at each: a task's own entry, and
/// the entry of the upstream task it reads from (a lock hit's outputs stay there). With
/// one window, each read moved it, and re-read 64 KiB for one entry.
struct Windows {
    wins: [Window; 4],
    used: [u64; 4],
    clock: u64,
}

impl Windows {
    fn new() -> Windows {
        Windows {
            wins: std::array::from_fn(|_| Window::new()),
            used: [0; 4],
            clock: 0,
        }
    }

    fn get(&mut self, f: &File, end: u64, off: u64, len: usize) -> io::Result<&[u8]> {
        self.clock += 1;
        let stop = off.saturating_add(len as u64);
        let i = self
            .wins
            .iter()
            .position(|w| off >= w.start && stop <= w.start + w.buf.len() as u64)
            .unwrap_or_else(|| {
                (0..self.wins.len())
                    .min_by_key(|&i| self.used[i])
                    .unwrap_or(0)
            });
        self.used[i] = self.clock;
        self.wins[i].get(f, end, off, len)
    }
}

/// Reads at a place in the index file.
trait Get {
    fn get(&mut self, f: &File, end: u64, off: u64, len: usize) -> io::Result<&[u8]>;
}

impl Get for Window {
    fn get(&mut self, f: &File, end: u64, off: u64, len: usize) -> io::Result<&[u8]> {
        Window::get(self, f, end, off, len)
    }
}

impl Get for Windows {
    fn get(&mut self, f: &File, end: u64, off: u64, len: usize) -> io::Result<&[u8]> {
        Windows::get(self, f, end, off, len)
    }
}

/// The head of the entry at `at`: from the record's first bytes (a reduce's record holds
/// every member after them: 4.4 MB at 100k episodes), or the whole record where those do
/// not hold them.
fn head_via(w: &mut impl Get, f: &File, end: u64, at: At) -> io::Result<Head> {
    let first = at.len().min(4096);
    if let Ok(h) = decode_head(w.get(f, end, at.off(), first)?) {
        return Ok(h);
    }
    decode_head(w.get(f, end, at.off(), at.len())?)
}

/// Decodes fields from the front of a record.
struct Dec<'a>(&'a [u8]);

impl<'a> Dec<'a> {
    fn take(&mut self, n: usize) -> io::Result<&'a [u8]> {
        if self.0.len() < n {
            return Err(bad("a record ends early"));
        }
        let (a, b) = self.0.split_at(n);
        self.0 = b;
        Ok(a)
    }
    fn u8(&mut self) -> io::Result<u8> {
        Ok(self.take(1)?[0])
    }
    fn u32(&mut self) -> io::Result<u32> {
        Ok(u32::from_le_bytes(
            self.take(4)?.try_into().unwrap_or_default(),
        ))
    }
    fn u64(&mut self) -> io::Result<u64> {
        Ok(u64::from_le_bytes(
            self.take(8)?.try_into().unwrap_or_default(),
        ))
    }
    fn digest(&mut self) -> io::Result<Digest> {
        let mut d = [0u8; 32];
        d.copy_from_slice(self.take(32)?);
        Ok(Digest(d))
    }
    fn str(&mut self) -> io::Result<&'a str> {
        let n = self.u32()? as usize;
        std::str::from_utf8(self.take(n)?).map_err(|_| bad("a name is not UTF-8"))
    }
    /// A count of items of at least `min` bytes each, checked against what is left.
    fn count(&mut self, min: usize) -> io::Result<usize> {
        let n = self.u32()? as usize;
        if n.saturating_mul(min) > self.0.len() {
            return Err(bad("a count runs past the record"));
        }
        Ok(n)
    }
    fn ports(&mut self) -> io::Result<Ports<Hex>> {
        let n = self.count(36)?;
        let mut v = Vec::with_capacity(n);
        for _ in 0..n {
            let p = self.str()?.to_string();
            v.push((p, Hex(self.digest()?)));
        }
        Ok(Ports::from_pairs(v))
    }
}

fn status_of(b: u8) -> io::Result<TaskStatus> {
    match b {
        0 => Ok(TaskStatus::Ok),
        1 => Ok(TaskStatus::Quarantined),
        _ => Err(bad(format!("status {b}"))),
    }
}

fn head_of(d: &mut Dec<'_>) -> io::Result<Head> {
    Ok(Head {
        key: d.digest()?,
        status: status_of(d.u8()?)?,
        outputs: d.ports()?,
    })
}

/// A record's key, status and outputs.
pub fn decode_head(rec: &[u8]) -> io::Result<Head> {
    head_of(&mut Dec(rec))
}

/// A whole record.
pub fn decode_task(rec: &[u8]) -> io::Result<LockTask> {
    let mut d = Dec(rec);
    let h = head_of(&mut d)?;
    let reason = match d.u8()? {
        0 => None,
        _ => Some(d.str()?.to_string()),
    };
    let inputs = d.ports()?;
    let n = d.count(8)?;
    let mut members = BTreeMap::new();
    for _ in 0..n {
        let port = d.str()?.to_string();
        members.insert(port, d.ports()?);
    }
    if !d.0.is_empty() {
        return Err(bad("a record has bytes after its end"));
    }
    Ok(LockTask {
        key: Hex(h.key),
        status: h.status,
        inputs,
        members,
        outputs: h.outputs,
        reason,
    })
}

fn put_str(out: &mut Vec<u8>, s: &str) -> io::Result<()> {
    let n = u32::try_from(s.len()).map_err(|_| bad("a name longer than 4 GiB"))?;
    out.extend_from_slice(&n.to_le_bytes());
    out.extend_from_slice(s.as_bytes());
    Ok(())
}

fn put_len(out: &mut Vec<u8>, n: usize) -> io::Result<()> {
    let n = u32::try_from(n).map_err(|_| bad("more than 2^32 entries"))?;
    out.extend_from_slice(&n.to_le_bytes());
    Ok(())
}

fn put_ports(out: &mut Vec<u8>, p: &Ports<Hex>) -> io::Result<()> {
    put_len(out, p.len())?;
    for (k, d) in p {
        put_str(out, k)?;
        out.extend_from_slice(&d.0.0);
    }
    Ok(())
}

/// A record's members section (what [`encode_task`] writes last), made one member at a
/// time: a reduce's 100k members as a map of ids were 8.8 MB, these bytes 4.4.
pub struct MembersRec(Vec<u8>);

impl MembersRec {
    /// For this many collection ports, then each with [`Self::port`] and its members in
    /// id order. With room for `bytes` in all ([`Self::size`]): at 100k members
    /// a vector grown by doubling held 8.4 MB for 4.4, and 12.6 MB while it moved.
    pub fn with_capacity(ports: usize, bytes: usize) -> io::Result<MembersRec> {
        let mut b = Vec::with_capacity(bytes);
        put_len(&mut b, ports)?;
        Ok(MembersRec(b))
    }

    /// The bytes of a members section: its ports' names, and per port its members' ids.
    pub fn size<'a>(ports: impl IntoIterator<Item = (&'a str, usize)>, ids: usize) -> usize {
        let (n, names) = ports.into_iter().fold((0, 0), |(n, b), (name, members)| {
            (n + members, b + 8 + name.len())
        });
        4 + names + n * 36 + ids
    }

    pub fn port(&mut self, name: &str, members: usize) -> io::Result<()> {
        put_str(&mut self.0, name)?;
        put_len(&mut self.0, members)
    }

    pub fn member(&mut self, id: &str, d: &Hex) -> io::Result<()> {
        put_str(&mut self.0, id)?;
        self.0.extend_from_slice(&d.0.0);
        Ok(())
    }

    pub fn bytes(&self) -> &[u8] {
        &self.0
    }
}

/// A task's record, appended to `out`.
pub fn encode_task(t: &LockTask, out: &mut Vec<u8>) -> io::Result<()> {
    encode_head_inputs(t, out)?;
    put_len(out, t.members.len())?;
    for (port, m) in &t.members {
        put_str(out, port)?;
        put_ports(out, m)?;
    }
    Ok(())
}

/// A task's record up to its members: with a [`MembersRec`] after it, the record.
pub fn encode_head_inputs(t: &LockTask, out: &mut Vec<u8>) -> io::Result<()> {
    out.extend_from_slice(&t.key.0.0);
    out.push(match t.status {
        TaskStatus::Ok => 0,
        TaskStatus::Quarantined => 1,
    });
    put_ports(out, &t.outputs)?;
    match &t.reason {
        None => out.push(0),
        Some(r) => {
            out.push(1);
            put_str(out, r)?;
        }
    }
    put_ports(out, &t.inputs)
}

/// The lock a run starts from.
pub struct LockIndex {
    file: Option<File>,
    end: u64,
    pub schema: String,
    pub stages: BTreeMap<String, IxStage>,
    stamp: LockStamp,
    /// For lookups at a place ([`LockIndex::head`], [`LockIndex::task`]).
    win: RefCell<Windows>,
}

impl LockIndex {
    /// No lock yet.
    pub fn empty() -> LockIndex {
        LockIndex {
            file: None,
            end: 0,
            schema: schema::LOCK.to_string(),
            stages: BTreeMap::new(),
            stamp: [0; 4],
            win: RefCell::new(Windows::new()),
        }
    }

    /// Open an index, checking its bytes against its hash.
    pub fn open(file: File) -> io::Result<LockIndex> {
        let end = file.metadata()?.len();
        if end < HEADER + 8 {
            return Err(bad("shorter than its header"));
        }
        let mut head = [0u8; HEADER as usize];
        file.read_exact_at(&mut head, 0)?;
        let mut d = Dec(&head);
        if d.take(8)? != MAGIC || d.u32()? != VERSION {
            return Err(bad("not a lock index of this version"));
        }
        d.u32()?;
        let mut stamp = [0u64; 4];
        for s in &mut stamp {
            *s = d.u64()?;
        }
        let want = d.digest()?;
        let mut hasher = blake3::Hasher::new();
        let mut buf = vec![0u8; 1 << 20];
        let mut off = HEADER;
        while off < end {
            let n = ((end - off) as usize).min(buf.len());
            file.read_exact_at(&mut buf[..n], off)?;
            hasher.update(&buf[..n]);
            off += n as u64;
        }
        if *hasher.finalize().as_bytes() != want.0 {
            return Err(bad("its bytes do not match its hash"));
        }
        let mut t = [0u8; 8];
        file.read_exact_at(&mut t, end - 8)?;
        let footer = u64::from_le_bytes(t);
        if footer < HEADER || footer > end - 8 {
            return Err(bad("its footer is out of place"));
        }
        let mut fb = vec![0u8; (end - 8 - footer) as usize];
        file.read_exact_at(&mut fb, footer)?;
        let mut d = Dec(&fb);
        let schema = d.str()?.to_string();
        let n = d.count(1)?;
        let mut stages = BTreeMap::new();
        for _ in 0..n {
            let name = d.str()?.to_string();
            let uses = d.str()?.to_string();
            let version = d.u32()?;
            let params: BTreeMap<String, Value> = serde_json::from_str(d.str()?)
                .map_err(|e| bad(format!("parameters of `{name}`: {e}")))?;
            let binary = d.str()?.to_string();
            let (off, len, tasks) = (d.u64()?, d.u64()?, d.u64()?);
            if off < HEADER || off.checked_add(len).is_none_or(|e| e > footer) {
                return Err(bad(format!("stage `{name}` is out of place")));
            }
            let st = IxStage {
                uses,
                version,
                params,
                binary,
                off,
                len,
                tasks,
            };
            if stages.insert(name.clone(), st).is_some() {
                return Err(bad(format!("stage `{name}` twice")));
            }
        }
        Ok(LockIndex {
            file: Some(file),
            end,
            schema,
            stages,
            stamp,
            win: RefCell::new(Windows::new()),
        })
    }

    /// The stamp of the lock file this index copies.
    pub fn stamp(&self) -> LockStamp {
        self.stamp
    }

    /// A stage's entries in name order (none for a stage not in the lock).
    pub fn entries(&self, stage: &str) -> Entries<'_> {
        let (pos, end) = self
            .stages
            .get(stage)
            .map_or((0, 0), |s| (s.off, s.off + s.len));
        Entries {
            ix: self,
            win: Window::new(),
            pos,
            end,
            peeked: None,
        }
    }

    /// The key, status and outputs of the entry at `at`: from the record's first bytes
    /// (a reduce's record holds every member after them: 4.4 MB at 100k episodes),
    /// or the whole record where those do not hold them.
    pub fn head(&self, at: At) -> io::Result<Head> {
        let file = self.file.as_ref().ok_or_else(|| bad("no entries"))?;
        head_via(&mut *self.win.borrow_mut(), file, self.end, at)
    }

    /// Whether the entry at `at` is `parts` end to end, byte for byte: compared a window
    /// at a time.
    pub fn same_record(&self, at: At, parts: &[&[u8]]) -> io::Result<bool> {
        if at.len() != parts.iter().map(|p| p.len()).sum::<usize>() {
            return Ok(false);
        }
        let file = self.file.as_ref().ok_or_else(|| bad("no entries"))?;
        let mut w = self.win.borrow_mut();
        let mut off = at.off();
        for rec in parts {
            let mut done = 0;
            while done < rec.len() {
                let n = (rec.len() - done).min(WINDOW);
                if w.get(file, self.end, off, n)? != &rec[done..done + n] {
                    return Ok(false);
                }
                done += n;
                off += n as u64;
            }
        }
        Ok(true)
    }

    /// The whole entry at `at`.
    pub fn task(&self, at: At) -> io::Result<LockTask> {
        let file = self.file.as_ref().ok_or_else(|| bad("no entries"))?;
        let mut w = self.win.borrow_mut();
        decode_task(w.get(file, self.end, at.off(), at.len())?)
    }

    /// Per name of `names` (sorted, unique), the place of its entry in `stage`.
    #[cfg(test)]
    pub fn join<'n>(
        &self,
        stage: &str,
        names: impl IntoIterator<Item = &'n str>,
    ) -> io::Result<Vec<Option<At>>> {
        let mut out = Vec::new();
        self.join_with(stage, names, |at| out.push(at))?;
        Ok(out)
    }

    /// [`Self::join`], each place handed to `f` in turn rather than listed.
    pub fn join_with<'n>(
        &self,
        stage: &str,
        names: impl IntoIterator<Item = &'n str>,
        mut f: impl FnMut(Option<At>),
    ) -> io::Result<()> {
        let mut e = self.entries(stage);
        for name in names {
            while e.peek_name()?.is_some_and(|k| k < name) {
                e.next_entry()?;
            }
            f(if e.peek_name()? == Some(name) {
                e.next_entry()?.map(|(_, at)| at)
            } else {
                None
            });
        }
        Ok(())
    }

    /// Build an index of `lock` at `path` and open it.
    pub fn write(lock: &LockFile, path: &Path, stamp: LockStamp) -> io::Result<LockIndex> {
        let mut w = Writer::create(path)?;
        for (name, st) in &lock.stages {
            w.stage(name, &st.uses, st.version, &st.params, &st.binary)?;
            for (task, t) in &st.tasks {
                w.task(task, t)?;
            }
        }
        let mut ix = w.finish(&lock.schema)?;
        ix.set_stamp(stamp)?;
        Ok(ix)
    }

    /// Build an index of the lock file read from `r` as a stream, never held whole (85 MB
    /// of JSON at 100k episodes, ~70 MB parsed), at `path`, and open it. Refused where
    /// a stage's tasks are not in strict name order (a hand-edited file: the caller then
    /// parses it whole, as before); the schema is the caller's to check.
    pub fn write_json(r: impl io::Read, path: &Path, stamp: LockStamp) -> io::Result<LockIndex> {
        let mut w = Writer::create(path)?;
        let mut de = serde_json::Deserializer::from_reader(io::BufReader::with_capacity(WINDOW, r));
        let schema = serde::de::DeserializeSeed::deserialize(json_in::File(&mut w), &mut de)
            .and_then(|s| de.end().map(|()| s))
            .map_err(|e| bad(e.to_string()))?;
        let mut ix = w.finish(&schema)?;
        ix.set_stamp(stamp)?;
        Ok(ix)
    }

    /// Record the stamp of the lock file this index copies (once that file is in place).
    pub fn set_stamp(&mut self, stamp: LockStamp) -> io::Result<()> {
        let f = self.file.as_ref().ok_or_else(|| bad("no file"))?;
        let mut b = [0u8; 32];
        for (c, s) in b.chunks_exact_mut(8).zip(stamp) {
            c.copy_from_slice(&s.to_le_bytes());
        }
        f.write_all_at(&b, STAMP_AT)?;
        self.stamp = stamp;
        Ok(())
    }

    /// The lock file's JSON, streamed from the index (`serde_json::to_writer_pretty` of
    /// it gives the bytes the [`LockFile`] it copies would).
    pub fn json(&self) -> Json<'_> {
        Json(self)
    }

    /// The whole lock in memory (tests).
    #[cfg(test)]
    pub fn to_lock(&self) -> io::Result<LockFile> {
        let mut lock = LockFile {
            schema: self.schema.clone(),
            stages: BTreeMap::new(),
        };
        for (name, st) in &self.stages {
            let mut tasks = Vec::new();
            let mut e = self.entries(name);
            while let Some((k, at)) = e.next_entry()? {
                tasks.push((k, decode_task(e.record(at)?)?));
            }
            lock.stages.insert(
                name.clone(),
                crate::store::LockStage {
                    uses: st.uses.clone(),
                    version: st.version,
                    params: st.params.clone(),
                    binary: st.binary.clone(),
                    tasks: Ports::from_pairs(tasks),
                },
            );
        }
        Ok(lock)
    }
}

/// A stage's entries, read in order.
pub struct Entries<'a> {
    ix: &'a LockIndex,
    win: Window,
    pos: u64,
    end: u64,
    peeked: Option<(String, At)>,
}

impl Entries<'_> {
    fn read_entry(&mut self) -> io::Result<Option<(String, At)>> {
        if self.pos >= self.end {
            return Ok(None);
        }
        let file = self.ix.file.as_ref().ok_or_else(|| bad("no entries"))?;
        let mut d = Dec(self.win.get(file, self.end, self.pos, 4)?);
        let n = d.u32()? as usize;
        let name = self.win.get(file, self.end, self.pos + 4, n)?;
        let name = std::str::from_utf8(name)
            .map_err(|_| bad("a task name is not UTF-8"))?
            .to_string();
        let at_len = self.pos + 4 + n as u64;
        let mut d = Dec(self.win.get(file, self.end, at_len, 4)?);
        let len = std::num::NonZeroU32::new(d.u32()?)
            .ok_or_else(|| bad(format!("the entry of `{name}` is empty")))?;
        let at = At::new(at_len + 4, len);
        self.pos = at.off() + u64::from(len.get());
        if self.pos > self.end {
            return Err(bad(format!("the entry of `{name}` runs past its stage")));
        }
        Ok(Some((name, at)))
    }

    /// The next entry's name and place.
    pub fn next_entry(&mut self) -> io::Result<Option<(String, At)>> {
        match self.peeked.take() {
            Some(e) => Ok(Some(e)),
            None => self.read_entry(),
        }
    }

    /// The next entry's name, left to be taken.
    pub fn peek_name(&mut self) -> io::Result<Option<&str>> {
        if self.peeked.is_none() {
            self.peeked = self.read_entry()?;
        }
        Ok(self.peeked.as_ref().map(|(k, _)| k.as_str()))
    }

    /// The record at `at` (one of this stage's).
    pub fn record(&mut self, at: At) -> io::Result<&[u8]> {
        let file = self.ix.file.as_ref().ok_or_else(|| bad("no entries"))?;
        self.win.get(file, self.end, at.off(), at.len())
    }

    /// The key, status and outputs of the entry at `at`, as [`LockIndex::head`] reads
    /// them: from the record's first bytes where they hold them.
    pub fn head(&mut self, at: At) -> io::Result<Head> {
        let file = self.ix.file.as_ref().ok_or_else(|| bad("no entries"))?;
        head_via(&mut self.win, file, self.end, at)
    }
}

/// Writes what it is given and hashes it.
struct Hashing {
    w: BufWriter<File>,
    hasher: blake3::Hasher,
    pos: u64,
}

impl Hashing {
    fn put(&mut self, b: &[u8]) -> io::Result<()> {
        self.w.write_all(b)?;
        self.hasher.update(b);
        self.pos += b.len() as u64;
        Ok(())
    }
}

struct StageMeta {
    name: String,
    uses: String,
    version: u32,
    params: String,
    binary: String,
    off: u64,
    len: u64,
    tasks: u64,
    last: Option<String>,
}

/// A new index, written stage by stage, each stage's entries in name order.
pub struct Writer {
    path: PathBuf,
    out: Hashing,
    stages: Vec<StageMeta>,
    /// An entry's name and length, as written before its record.
    buf: Vec<u8>,
    /// A record [`Writer::task`] encodes.
    rec: Vec<u8>,
}

impl Writer {
    pub fn create(path: &Path) -> io::Result<Writer> {
        let f = File::options()
            .read(true)
            .write(true)
            .create(true)
            .truncate(true)
            .open(path)?;
        let mut w = BufWriter::with_capacity(WINDOW, f);
        w.write_all(&[0u8; HEADER as usize])?;
        Ok(Writer {
            path: path.to_path_buf(),
            out: Hashing {
                w,
                hasher: blake3::Hasher::new(),
                pos: HEADER,
            },
            stages: Vec::new(),
            buf: Vec::new(),
            rec: Vec::new(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn close_stage(&mut self) {
        if let Some(s) = self.stages.last_mut() {
            s.len = self.out.pos - s.off;
        }
    }

    /// Begin a stage (its entries follow).
    pub fn stage(
        &mut self,
        name: &str,
        uses: &str,
        version: u32,
        params: &BTreeMap<String, Value>,
        binary: &str,
    ) -> io::Result<()> {
        self.close_stage();
        if self.stages.iter().any(|s| s.name == name) {
            return Err(bad(format!("stage `{name}` written twice")));
        }
        self.stages.push(StageMeta {
            name: name.to_string(),
            uses: uses.to_string(),
            version,
            params: serde_json::to_string(params).map_err(io::Error::other)?,
            binary: binary.to_string(),
            off: self.out.pos,
            len: 0,
            tasks: 0,
            last: None,
        });
        Ok(())
    }

    /// An entry of the current stage: its name and its record's bytes (one encoded by
    /// [`encode_task`], or an old index's, copied).
    pub fn raw(&mut self, name: &str, rec: &[u8]) -> io::Result<()> {
        self.raw_parts(name, &[rec])
    }

    /// An entry whose record is `parts` end to end.
    pub fn raw_parts(&mut self, name: &str, parts: &[&[u8]]) -> io::Result<()> {
        self.begin(name, parts.iter().map(|p| p.len()).sum())?;
        for p in parts {
            self.out.put(p)?;
        }
        Ok(())
    }

    /// The entry at `at` of the stage `from` walks, copied as it is: through its window,
    /// or a window at a time where it is bigger than one (a reduce's record, 4.4 MB at
    /// 100k members, is never held whole).
    pub fn keep(&mut self, name: &str, from: &mut Entries<'_>, at: At) -> io::Result<()> {
        if at.len() <= WINDOW {
            let rec = from.record(at)?;
            self.begin(name, rec.len())?;
            return self.out.put(rec);
        }
        let from = from.ix;
        let file = from.file.as_ref().ok_or_else(|| bad("no entries"))?;
        if at.off().saturating_add(at.len() as u64) > from.end {
            return Err(bad("an entry runs past the end"));
        }
        self.begin(name, at.len())?;
        let mut buf = vec![0u8; at.len().min(WINDOW)];
        let mut off = at.off();
        let end = at.off() + at.len() as u64;
        while off < end {
            let n = ((end - off) as usize).min(buf.len());
            file.read_exact_at(&mut buf[..n], off)?;
            self.out.put(&buf[..n])?;
            off += n as u64;
        }
        Ok(())
    }

    /// An entry's name and length, checked; its record follows.
    fn begin(&mut self, name: &str, len: usize) -> io::Result<()> {
        let st = self
            .stages
            .last_mut()
            .ok_or_else(|| bad("an entry before any stage"))?;
        if st.last.as_deref().is_some_and(|l| l >= name) {
            return Err(bad(format!(
                "stage `{}`: entry `{name}` out of name order",
                st.name
            )));
        }
        if len == 0 {
            return Err(bad(format!("stage `{}`: entry `{name}` is empty", st.name)));
        }
        st.last = Some(name.to_string());
        st.tasks += 1;
        self.buf.clear();
        put_str(&mut self.buf, name)?;
        put_len(&mut self.buf, len)?;
        self.out.put(&self.buf)
    }

    /// An entry of the current stage from a [`LockTask`].
    pub fn task(&mut self, name: &str, t: &LockTask) -> io::Result<()> {
        // Both buffers are kept for the next entry (a lock of 200k entries is written
        // through them).
        let mut rec = std::mem::take(&mut self.rec);
        rec.clear();
        let r = encode_task(t, &mut rec).and_then(|()| self.raw(name, &rec));
        self.rec = rec;
        r
    }

    /// The current stage's definition, where it was not known when it began (a lock
    /// file read as a stream may give it after the tasks).
    fn set_meta(
        &mut self,
        uses: String,
        version: u32,
        params: &BTreeMap<String, Value>,
        binary: String,
    ) -> io::Result<()> {
        let st = self
            .stages
            .last_mut()
            .ok_or_else(|| bad("no stage to describe"))?;
        st.uses = uses;
        st.version = version;
        st.params = serde_json::to_string(params).map_err(io::Error::other)?;
        st.binary = binary;
        Ok(())
    }

    /// A whole stage of an old index, as it is.
    pub fn copy_stage(&mut self, from: &LockIndex, name: &str) -> io::Result<()> {
        let st = from
            .stages
            .get(name)
            .ok_or_else(|| bad(format!("no stage `{name}` to copy")))?;
        self.stage(name, &st.uses, st.version, &st.params, &st.binary)?;
        let file = from.file.as_ref().ok_or_else(|| bad("no entries"))?;
        let mut buf = vec![0u8; WINDOW];
        let mut off = st.off;
        let end = st.off + st.len;
        while off < end {
            let n = ((end - off) as usize).min(buf.len());
            file.read_exact_at(&mut buf[..n], off)?;
            self.out.put(&buf[..n])?;
            off += n as u64;
        }
        if let Some(s) = self.stages.last_mut() {
            s.tasks = st.tasks;
        }
        Ok(())
    }

    /// The footer and the hash; the index, open (its stamp still to be set).
    pub fn finish(mut self, schema: &str) -> io::Result<LockIndex> {
        self.close_stage();
        let footer = self.out.pos;
        let mut b = Vec::new();
        put_str(&mut b, schema)?;
        put_len(&mut b, self.stages.len())?;
        self.stages.sort_by(|a, b| a.name.cmp(&b.name));
        for s in &self.stages {
            put_str(&mut b, &s.name)?;
            put_str(&mut b, &s.uses)?;
            b.extend_from_slice(&s.version.to_le_bytes());
            put_str(&mut b, &s.params)?;
            put_str(&mut b, &s.binary)?;
            for v in [s.off, s.len, s.tasks] {
                b.extend_from_slice(&v.to_le_bytes());
            }
        }
        b.extend_from_slice(&footer.to_le_bytes());
        self.out.put(&b)?;
        let hash = self.out.hasher.finalize();
        let f = self.out.w.into_inner().map_err(|e| e.into_error())?;
        let mut h = Vec::with_capacity(HEADER as usize);
        h.extend_from_slice(MAGIC);
        h.extend_from_slice(&VERSION.to_le_bytes());
        h.extend_from_slice(&[0u8; 4 + 32]);
        h.extend_from_slice(hash.as_bytes());
        f.write_all_at(&h, 0)?;
        LockIndex::open(f)
    }
}

/// The lock file's JSON read into a [`Writer`] as a stream ([`LockIndex::write_json`]):
/// the fields as `LockFile`, `LockStage` and `LockTask` derive them, in any order.
mod json_in {
    use std::collections::BTreeMap;
    use std::fmt;

    use serde::de::{self, DeserializeSeed, IgnoredAny, MapAccess, Visitor};
    use serde_json::Value;

    use super::Writer;
    use crate::store::LockTask;

    /// The whole file; gives its schema.
    pub struct File<'w>(pub &'w mut Writer);
    struct Stages<'w>(&'w mut Writer);
    struct Stage<'w>(&'w mut Writer);
    struct Tasks<'w>(&'w mut Writer);

    fn custom<E: de::Error>(e: std::io::Error) -> E {
        E::custom(e)
    }

    /// Each reads a JSON object, by its own `Visitor`.
    macro_rules! map_seed {
        ($($t:ident -> $v:ty),*) => {$(
            impl<'de> DeserializeSeed<'de> for $t<'_> {
                type Value = $v;
                fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<$v, D::Error> {
                    d.deserialize_map(self)
                }
            }
        )*};
    }
    map_seed!(File -> String, Stages -> (), Stage -> (), Tasks -> ());

    impl<'de> Visitor<'de> for File<'_> {
        type Value = String;
        fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            f.write_str("a lock file")
        }
        fn visit_map<A: MapAccess<'de>>(self, mut a: A) -> Result<String, A::Error> {
            let (mut schema, mut stages) = (None, false);
            while let Some(k) = a.next_key::<String>()? {
                match k.as_str() {
                    "schema" => schema = Some(a.next_value::<String>()?),
                    "stages" => {
                        a.next_value_seed(Stages(&mut *self.0))?;
                        stages = true;
                    }
                    _ => {
                        a.next_value::<IgnoredAny>()?;
                    }
                }
            }
            if !stages {
                return Err(de::Error::missing_field("stages"));
            }
            schema.ok_or_else(|| de::Error::missing_field("schema"))
        }
    }

    impl<'de> Visitor<'de> for Stages<'_> {
        type Value = ();
        fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            f.write_str("a map of stages")
        }
        fn visit_map<A: MapAccess<'de>>(self, mut a: A) -> Result<(), A::Error> {
            while let Some(name) = a.next_key::<String>()? {
                self.0
                    .stage(&name, "", 0, &BTreeMap::new(), "")
                    .map_err(custom)?;
                a.next_value_seed(Stage(&mut *self.0))?;
            }
            Ok(())
        }
    }

    impl<'de> Visitor<'de> for Stage<'_> {
        type Value = ();
        fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            f.write_str("a stage")
        }
        fn visit_map<A: MapAccess<'de>>(self, mut a: A) -> Result<(), A::Error> {
            let (mut uses, mut version, mut params, mut binary, mut tasks) =
                (None, None, None, None, false);
            while let Some(k) = a.next_key::<String>()? {
                match k.as_str() {
                    "uses" => uses = Some(a.next_value::<String>()?),
                    "version" => version = Some(a.next_value::<u32>()?),
                    "params" => params = Some(a.next_value::<BTreeMap<String, Value>>()?),
                    "binary" => binary = Some(a.next_value::<String>()?),
                    "tasks" => {
                        a.next_value_seed(Tasks(&mut *self.0))?;
                        tasks = true;
                    }
                    _ => {
                        a.next_value::<IgnoredAny>()?;
                    }
                }
            }
            let missing = de::Error::missing_field;
            if !tasks {
                return Err(missing("tasks"));
            }
            self.0
                .set_meta(
                    uses.ok_or_else(|| missing("uses"))?,
                    version.ok_or_else(|| missing("version"))?,
                    &params.ok_or_else(|| missing("params"))?,
                    binary.ok_or_else(|| missing("binary"))?,
                )
                .map_err(custom)
        }
    }

    impl<'de> Visitor<'de> for Tasks<'_> {
        type Value = ();
        fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            f.write_str("a map of tasks")
        }
        fn visit_map<A: MapAccess<'de>>(self, mut a: A) -> Result<(), A::Error> {
            while let Some(name) = a.next_key::<String>()? {
                let t: LockTask = a.next_value()?;
                self.0.task(&name, &t).map_err(custom)?;
            }
            Ok(())
        }
    }
}

/// [`LockIndex::json`].
pub struct Json<'a>(&'a LockIndex);
struct JsonStages<'a>(&'a LockIndex);
struct JsonStage<'a>(&'a LockIndex, &'a str, &'a IxStage);
struct JsonTasks<'a>(&'a LockIndex, &'a str);

// Field by field as `LockFile`, `LockStage` and `LockTask` derive it (a unit test holds
// the bytes equal).
impl Serialize for Json<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut st = s.serialize_struct("LockFile", 2)?;
        st.serialize_field("schema", &self.0.schema)?;
        st.serialize_field("stages", &JsonStages(self.0))?;
        st.end()
    }
}

impl Serialize for JsonStages<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.0.stages.len()))?;
        for (name, st) in &self.0.stages {
            m.serialize_entry(name, &JsonStage(self.0, name, st))?;
        }
        m.end()
    }
}

impl Serialize for JsonStage<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let st = self.2;
        let mut m = s.serialize_struct("LockStage", 5)?;
        m.serialize_field("uses", &st.uses)?;
        m.serialize_field("version", &st.version)?;
        m.serialize_field("params", &st.params)?;
        m.serialize_field("binary", &st.binary)?;
        m.serialize_field("tasks", &JsonTasks(self.0, self.1))?;
        m.end()
    }
}

impl Serialize for JsonTasks<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        // No length: serde_json writes `{}` at once for a length of 0, and the
        // entries are read as they are written (the bytes are the same either way).
        let mut m = s.serialize_map(None)?;
        let mut e = self.0.entries(self.1);
        let io = |e: io::Error| S::Error::custom(format!("reading the lock index: {e}"));
        while let Some((k, at)) = e.next_entry().map_err(io)? {
            m.serialize_entry(&k, &JsonRecord(e.record(at).map_err(io)?))?;
        }
        m.end()
    }
}

/// A record as its `LockTask` serialises, read from its bytes as it is written: a
/// reduce's members (100k episodes) were decoded into a map first, 8.8 MB at once, the
/// peak of a one-new-episode run at 100k.
struct JsonRecord<'a>(&'a [u8]);

/// A ports section's bytes (`u32 n · n × (str · [32])`) as the map `Ports<Hex>` writes,
/// its names already in strictly increasing order (else it is decoded, as
/// `Ports::from_pairs` orders it).
struct JsonPorts<'a>(&'a [u8]);

/// A members section's ports: (port, its ports section), in port order.
struct JsonMembers<'a>(Vec<(&'a str, &'a [u8])>);

/// The length of the ports section at the start of `bytes`, and whether its names
/// strictly increase.
fn ports_extent(bytes: &[u8]) -> io::Result<(usize, bool)> {
    let mut d = Dec(bytes);
    let n = d.count(36)?;
    let mut sorted = true;
    let mut prev: Option<&str> = None;
    for _ in 0..n {
        let name = d.str()?;
        d.take(32)?;
        sorted &= prev.is_none_or(|p| p < name);
        prev = Some(name);
    }
    Ok((bytes.len() - d.0.len(), sorted))
}

impl Serialize for JsonPorts<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let io = |e: io::Error| S::Error::custom(format!("reading the lock index: {e}"));
        let (_, sorted) = ports_extent(self.0).map_err(io)?;
        let mut d = Dec(self.0);
        if !sorted {
            return d.ports().map_err(io)?.serialize(s);
        }
        let n = d.count(36).map_err(io)?;
        let mut m = s.serialize_map(Some(n))?;
        for _ in 0..n {
            let name = d.str().map_err(io)?;
            m.serialize_entry(name, &Hex(d.digest().map_err(io)?))?;
        }
        m.end()
    }
}

impl Serialize for JsonMembers<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (port, bytes) in &self.0 {
            m.serialize_entry(port, &JsonPorts(bytes))?;
        }
        m.end()
    }
}

impl Serialize for JsonRecord<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let io = |e: io::Error| S::Error::custom(format!("reading the lock index: {e}"));
        let mut d = Dec(self.0);
        let h = head_of(&mut d).map_err(io)?;
        let reason = match d.u8().map_err(io)? {
            0 => None,
            _ => Some(d.str().map_err(io)?),
        };
        let inputs = d.ports().map_err(io)?;
        let n = d.count(8).map_err(io)?;
        // Each port's section located (one pass), then ordered as the `BTreeMap` that
        // `decode_task` fills would be: by port, the last of equal names kept.
        let mut members: Vec<(&str, &[u8])> = Vec::with_capacity(n);
        for _ in 0..n {
            let port = d.str().map_err(io)?;
            let (len, _) = ports_extent(d.0).map_err(io)?;
            members.push((port, d.take(len).map_err(io)?));
        }
        if !d.0.is_empty() {
            return Err(io(bad("a record has bytes after its end")));
        }
        if !members.windows(2).all(|w| w[0].0 < w[1].0) {
            members.sort_by(|a, b| a.0.cmp(b.0));
            let mut kept: Vec<(&str, &[u8])> = Vec::with_capacity(members.len());
            for e in members {
                match kept.last_mut() {
                    Some(l) if l.0 == e.0 => *l = e,
                    _ => kept.push(e),
                }
            }
            members = kept;
        }
        // Field by field as `LockTask` derives it: its length counts the fields written.
        let len = 4 + usize::from(!members.is_empty()) + usize::from(reason.is_some());
        let mut st = s.serialize_struct("LockTask", len)?;
        st.serialize_field("key", &Hex(h.key))?;
        st.serialize_field("status", &h.status)?;
        st.serialize_field("inputs", &inputs)?;
        if members.is_empty() {
            st.skip_field("members")?;
        } else {
            st.serialize_field("members", &JsonMembers(members))?;
        }
        st.serialize_field("outputs", &h.outputs)?;
        match reason {
            Some(r) => st.serialize_field("reason", r)?,
            None => st.skip_field("reason")?,
        }
        st.end()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::LockStage;

    fn d(n: u8) -> Hex {
        Hex(Digest([n; 32]))
    }

    fn sample() -> LockFile {
        let mut lock = LockFile::default();
        let task = |i: u8, ok: bool| LockTask {
            key: d(i),
            status: if ok {
                TaskStatus::Ok
            } else {
                TaskStatus::Quarantined
            },
            inputs: [("episode".to_string(), d(i + 1))].into_iter().collect(),
            members: BTreeMap::new(),
            outputs: if ok {
                [("out".to_string(), d(i + 2)), ("a".to_string(), d(i + 3))]
                    .into_iter()
                    .collect()
            } else {
                Ports::new()
            },
            reason: (!ok).then(|| "bad \"input\" — ünïcode\n".to_string()),
        };
        let map: Vec<(String, LockTask)> = (0..40u8)
            .map(|i| (format!("ep_{i:03}"), task(i, i % 7 != 3)))
            .collect();
        let mut params = BTreeMap::new();
        params.insert("alpha".to_string(), serde_json::json!(0.1 + 0.2));
        params.insert("list".to_string(), serde_json::json!([1e-300, "x", null]));
        lock.stages.insert(
            "m".into(),
            LockStage {
                uses: "hp-test-map".into(),
                version: 3,
                params,
                binary: "b".repeat(64),
                tasks: Ports::from_pairs(map.clone()),
            },
        );
        let mut reduce = task(9, true);
        reduce.members.insert(
            "episodes".into(),
            map.iter()
                .map(|(k, t)| (k.clone(), t.inputs["episode"]))
                .collect(),
        );
        lock.stages.insert(
            "r".into(),
            LockStage {
                uses: "hp-test-reduce".into(),
                version: 1,
                params: BTreeMap::new(),
                binary: "c".repeat(64),
                tasks: [("*".to_string(), reduce)].into_iter().collect(),
            },
        );
        lock.stages.insert(
            "empty".into(),
            LockStage {
                uses: "e".into(),
                version: 1,
                params: BTreeMap::new(),
                binary: String::new(),
                tasks: Ports::new(),
            },
        );
        lock
    }

    fn tmp(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("hp-lockix-{name}-{}", std::process::id()))
    }

    /// The index gives back the lock it copies, and its JSON is that lock's, byte for
    /// byte; a stage copied whole into a new index is the same too.
    #[test]
    fn an_index_is_its_lock() {
        let lock = sample();
        let p = tmp("same");
        let ix = LockIndex::write(&lock, &p, [1, 2, 3, 4]).unwrap();
        assert_eq!(ix.stamp(), [1, 2, 3, 4]);
        assert_eq!(ix.to_lock().unwrap(), lock);
        let want = serde_json::to_string_pretty(&lock).unwrap();
        assert_eq!(serde_json::to_string_pretty(&ix.json()).unwrap(), want);
        // Reopened from disk.
        let again = LockIndex::open(File::open(&p).unwrap()).unwrap();
        assert_eq!(again.stamp(), [1, 2, 3, 4]);
        assert_eq!(again.to_lock().unwrap(), lock);

        let p2 = tmp("copy");
        let mut w = Writer::create(&p2).unwrap();
        for name in ["r", "m", "empty"] {
            w.copy_stage(&again, name).unwrap();
        }
        let copied = w.finish(&lock.schema).unwrap();
        assert_eq!(copied.to_lock().unwrap(), lock);

        // Joined against names: each one's place, or none.
        let names = ["a", "ep_000", "ep_0005", "ep_005", "ep_039", "zz"];
        let at = again.join("m", names).unwrap();
        let got: Vec<Option<Digest>> = at
            .iter()
            .map(|a| a.map(|a| again.head(a).unwrap().key))
            .collect();
        assert_eq!(
            got,
            [None, Some(d(0).0), None, Some(d(5).0), Some(d(39).0), None]
        );
        assert_eq!(
            again.task(at[3].unwrap()).unwrap(),
            lock.stages["m"].tasks["ep_005"]
        );
        assert!(
            again
                .join("nope", names)
                .unwrap()
                .iter()
                .all(Option::is_none)
        );
        let _ = std::fs::remove_file(p);
        let _ = std::fs::remove_file(p2);
    }

    /// A record is written to JSON from its bytes as `decode_task`'s `LockTask` writes
    /// it, also where its names are out of order or repeated (records are written in
    /// order; one made otherwise still gives what decoding it gives).
    #[test]
    fn a_record_writes_the_json_of_its_task() {
        let rec = |members: &[(&str, &[(&str, u8)])], reason: Option<&str>| {
            let mut out = Vec::new();
            out.extend_from_slice(&d(1).0.0);
            out.push(u8::from(reason.is_some()));
            put_ports(&mut out, &Ports::from_pairs(vec![("o".into(), d(2))])).unwrap();
            match reason {
                Some(r) => {
                    out.push(1);
                    put_str(&mut out, r).unwrap();
                }
                None => out.push(0),
            }
            put_ports(&mut out, &Ports::from_pairs(vec![("in".into(), d(3))])).unwrap();
            put_len(&mut out, members.len()).unwrap();
            for (port, eps) in members {
                put_str(&mut out, port).unwrap();
                put_len(&mut out, eps.len()).unwrap();
                for (ep, n) in *eps {
                    put_str(&mut out, ep).unwrap();
                    out.extend_from_slice(&d(*n).0.0);
                }
            }
            out
        };
        let cases = [
            rec(&[], None),
            rec(
                &[("a", &[("e1", 4), ("e2", 5)]), ("b", &[])],
                Some("why \"\n"),
            ),
            rec(
                &[
                    ("b", &[("e2", 5), ("e1", 4), ("e2", 6)]),
                    ("a", &[("x", 7)]),
                    ("a", &[("y", 8)]),
                ],
                None,
            ),
        ];
        for r in &cases {
            let want = serde_json::to_string_pretty(&decode_task(r).unwrap()).unwrap();
            assert_eq!(serde_json::to_string_pretty(&JsonRecord(r)).unwrap(), want);
        }
        let mut long = cases[1].clone();
        long.push(0);
        assert!(serde_json::to_string(&JsonRecord(&long)).is_err());
        assert!(serde_json::to_string(&JsonRecord(&cases[1][..40])).is_err());
    }

    /// A lock file read as a stream gives the index of the lock it holds, with its fields
    /// in any order (a file rewritten by a tool that sorts keys) and unknown ones
    /// ignored; tasks out of name order are refused (the caller then reads it whole).
    #[test]
    fn a_lock_file_is_indexed_as_a_stream() {
        let lock = sample();
        let p = tmp("stream");
        let pretty = serde_json::to_string_pretty(&lock).unwrap();
        let ix = LockIndex::write_json(pretty.as_bytes(), &p, [7; 4]).unwrap();
        assert_eq!(ix.stamp(), [7; 4]);
        assert_eq!(ix.to_lock().unwrap(), lock);
        assert_eq!(serde_json::to_string_pretty(&ix.json()).unwrap(), pretty);
        // Keys sorted (`binary` before `uses`, `tasks` before `version`), and one more.
        let mut v: Value = serde_json::from_str(&pretty).unwrap();
        v["stages"]["m"]["note"] = serde_json::json!({"any": [1, 2]});
        v["extra"] = Value::Bool(true);
        let sorted = serde_json::to_string(&v).unwrap();
        assert!(sorted.find("\"binary\"") < sorted.find("\"uses\""));
        let ix = LockIndex::write_json(sorted.as_bytes(), &p, [7; 4]).unwrap();
        assert_eq!(ix.to_lock().unwrap(), lock);
        // Out of order, twice the same name, or not a lock: refused.
        let swapped = pretty.replacen("ep_000", "ep_zzz", 1);
        assert!(LockIndex::write_json(swapped.as_bytes(), &p, [0; 4]).is_err());
        let twice = pretty.replacen("ep_001", "ep_000", 1);
        assert!(LockIndex::write_json(twice.as_bytes(), &p, [0; 4]).is_err());
        assert!(LockIndex::write_json(&b"{\"schema\": 1}"[..], &p, [0; 4]).is_err());
        assert!(LockIndex::write_json(&pretty.as_bytes()[..100], &p, [0; 4]).is_err());
        let _ = std::fs::remove_file(p);
    }

    /// A damaged or cut index is refused, never half read; entries out of order are
    /// refused when written.
    #[test]
    fn a_damaged_index_is_refused() {
        let lock = sample();
        let p = tmp("bad");
        drop(LockIndex::write(&lock, &p, [0; 4]).unwrap());
        let bytes = std::fs::read(&p).unwrap();
        for (what, b) in [
            ("flipped", {
                let mut b = bytes.clone();
                let i = b.len() / 2;
                b[i] ^= 1;
                b
            }),
            ("cut", bytes[..bytes.len() - 9].to_vec()),
            ("empty", Vec::new()),
        ] {
            std::fs::write(&p, &b).unwrap();
            let r = LockIndex::open(File::open(&p).unwrap());
            assert!(r.is_err(), "{what}");
        }
        let mut w = Writer::create(&p).unwrap();
        w.stage("s", "u", 1, &BTreeMap::new(), "b").unwrap();
        w.raw("b", &[1]).unwrap();
        assert!(w.raw("a", &[1]).is_err());
        assert!(w.raw("b", &[1]).is_err());
        assert!(w.raw("c", &[]).is_err());
        let _ = std::fs::remove_file(p);
    }
}
