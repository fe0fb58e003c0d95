//! The build root: the content-addressed store, run records, the lock file, the
//! exclusive-run lock, the stat cache, and the output view.
//!
//! ```text
//! build/
//!   pipeline.lock                  what was built from what (deterministic JSON)
//!   .hp/lock.index                 the same, as a run reads it (`lockix.rs`)
//!   out/<stage>/<port>/<episode>   symbolic links into the store (map stages)
//!   out/<stage>/<port>             … (reduce stages)
//!   reports/last-run.json          the last run report
//!   logs/<stage>/<episode>.log     stderr of failed or quarantined executions
//!   .hp/objects/<ab>/<digest>/     committed artifact trees, immutable
//!   .hp/runs.log, .hp/runs.index   one record per executed cache key (the run cache,
//!                                  `runcache.rs`)
//!   .hp/tmp/                       work folders of running stages (never read back)
//!   .hp/stat-cache.bin             size/inode/mtime/ctime → digest hints for raw inputs
//!   .hp/binaries.json              the same for stage binaries
//!   .hp/RUN-LOCK                   held (flock) by the one `pipeline run` at work
//! ```

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::io::{self, Write};
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, OnceLock};

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::hex::Hex;
use crate::lockix::{LockIndex, LockStamp};
use crate::ports::Ports;
use crate::runcache::RunCache;
use hp_core::QuarantineItem;
use hp_core::digest::{self, Digest};
use hp_core::schema;

pub struct Store {
    pub root: PathBuf,
    /// Work folders of this run's finished local tasks, emptied down to an empty `out/`,
    /// for the next tasks' ([`Store::make_work_dir`]).
    work_pool: Mutex<Vec<PathBuf>>,
    /// Opened for appending by [`Store::prepare`], else for reading on first use.
    runs: OnceLock<RunCache>,
}

static TMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// How many emptied work folders a run keeps for its next tasks (a few per worker would
/// do; the rest are removed).
const WORK_POOL_MAX: usize = 256;

impl Store {
    pub fn new(root: &Path) -> Store {
        Store {
            root: root.to_path_buf(),
            work_pool: Mutex::new(Vec::new()),
            runs: OnceLock::new(),
        }
    }

    /// A work folder for a new local task, chosen when its job is made: a finished task's,
    /// emptied down to an empty `out/`, where the pool has one (`true`), else a new name.
    /// On a filesystem mounted with `discard` (ext4 here) a removed folder's block is
    /// discarded before `rmdir` returns: making and removing the two folders of each task
    /// cost ~230 µs of an episode's ~1.2 ms in `ingest`; reusing one under a new name
    /// cost a rename (~40 µs), reusing it under its own name costs nothing.
    pub fn work_dir_for(&self, key: &Digest) -> (PathBuf, bool) {
        match self.work_pool.lock().ok().and_then(|mut p| p.pop()) {
            Some(p) => (p, true),
            None => (self.tmp_dir(key), false),
        }
    }

    /// Make `tmp` a work folder holding an empty `out/` (a `pooled` one is one already).
    pub fn make_work_dir(&self, tmp: &Path, pooled: bool) -> io::Result<()> {
        if pooled {
            return Ok(());
        }
        fs::create_dir_all(tmp.join("out"))
    }

    /// Done with a local task's work folder (its process has ended): emptied (unless
    /// `clean`: known to hold only an empty `out/`, listed when its outputs were checked)
    /// and kept for the next task's, or removed.
    pub fn recycle_work_dir(&self, tmp: &Path, clean: bool) {
        if (clean || empty_work_dir(tmp).is_ok())
            && let Ok(mut pool) = self.work_pool.lock()
            && pool.len() < WORK_POOL_MAX
        {
            pool.push(tmp.to_path_buf());
            return;
        }
        let _ = fs::remove_dir_all(tmp);
    }

    /// Remove the emptied work folders kept for reuse (a run's end: it leaves no work
    /// folder behind).
    pub fn drain_work_pool(&self) {
        let pooled = match self.work_pool.lock() {
            Ok(mut p) => std::mem::take(&mut *p),
            Err(_) => return,
        };
        for p in pooled {
            let _ = fs::remove_dir_all(p);
        }
    }

    pub fn hp(&self) -> PathBuf {
        self.root.join(".hp")
    }

    pub fn lock_path(&self) -> PathBuf {
        self.root.join("pipeline.lock")
    }

    /// The lock file as a run reads it ([`crate::lockix`]).
    pub fn index_path(&self) -> PathBuf {
        self.hp().join("lock.index")
    }

    pub fn object_path(&self, d: &Digest) -> PathBuf {
        let h = d.to_hex();
        self.hp().join("objects").join(&h[..2]).join(h)
    }

    fn runs(&self) -> &RunCache {
        self.runs.get_or_init(|| RunCache::open(&self.hp()))
    }

    /// A resumable task's scratch folder: keyed by its cache key (not by the run), so a
    /// rerun after a kill finds what the killed one saved.
    pub fn scratch_dir(&self, key: &Digest) -> PathBuf {
        self.hp().join("scratch").join(key.to_hex())
    }

    /// The Slurm executor's work folders (`<key>/`), kept across runs until their task
    /// is committed: a killed run's rerun reattaches to the jobs in them.
    pub fn slurm_dir(&self) -> PathBuf {
        self.hp().join("slurm")
    }

    /// A file the planner writes for a task before its work folder exists (a members
    /// list), in `.hp/tmp` so that a killed run's are cleared with the rest.
    pub fn staged_path(&self, key: &Digest) -> PathBuf {
        let mut p = self.tmp_dir(key).into_os_string();
        p.push(".staged");
        PathBuf::from(p)
    }

    pub fn tmp_dir(&self, key: &Digest) -> PathBuf {
        let n = TMP_COUNTER.fetch_add(1, Ordering::Relaxed);
        self.hp().join("tmp").join(format!(
            "{}-{}-{n}",
            &key.to_hex()[..16],
            std::process::id()
        ))
    }

    /// Create the layout and clear work folders left by a killed run. Call with the run
    /// lock held.
    pub fn prepare(&self) -> Result<()> {
        let objects = self.hp().join("objects");
        fs::create_dir_all(&objects).with_context(|| format!("creating {}", objects.display()))?;
        // Work folders of a killed run: move them aside first (a stage process orphaned
        // by the kill may still be writing there), then delete what can be deleted.
        let tmp = self.hp().join("tmp");
        if tmp.exists() {
            let aside = self.hp().join(format!("tmp-stale-{}", std::process::id()));
            fs::rename(&tmp, &aside).with_context(|| format!("clearing {}", tmp.display()))?;
        }
        if let Ok(entries) = fs::read_dir(self.hp()) {
            for e in entries.flatten() {
                if e.file_name().to_string_lossy().starts_with("tmp-stale-") {
                    let _ = fs::remove_dir_all(e.path());
                }
            }
        }
        fs::create_dir_all(&tmp)?;
        // New lock indexes a killed run was writing.
        let prefix = tmp_prefix(&self.index_path());
        if let Ok(entries) = fs::read_dir(self.hp()) {
            for e in entries.flatten() {
                if e.file_name().to_string_lossy().starts_with(&prefix) {
                    let _ = fs::remove_file(e.path());
                }
            }
        }
        let runs = RunCache::open_for_run(&self.hp()).with_context(|| {
            format!(
                "opening the run cache {}",
                RunCache::log_path(&self.hp()).display()
            )
        })?;
        if self.runs.set(runs).is_err() {
            anyhow::bail!("internal: the run cache was read before the run prepared it");
        }
        Ok(())
    }

    /// Move a finished output folder into the store under its digest.
    pub fn commit_dir(&self, dir: &Path) -> Result<Digest> {
        let d = digest::hash_tree(dir).with_context(|| format!("hashing {}", dir.display()))?;
        let target = self.object_path(&d);
        // Renamed straight away (one system call where a check that the object is new
        // and the shard's `mkdir` were three more): a missing shard is made and the
        // rename tried again, and an object already there (the same content, committed
        // before or by another worker) refuses it unless it is an empty folder, which it
        // replaces with the same.
        let mut r = fs::rename(dir, &target);
        if matches!(&r, Err(e) if e.kind() == io::ErrorKind::NotFound) && dir.is_dir() {
            fs::create_dir_all(target.parent().expect("objects have a parent"))?;
            r = fs::rename(dir, &target);
        }
        if let Err(e) = r {
            if target.is_dir() {
                fs::remove_dir_all(dir)?;
            } else {
                return Err(e).with_context(|| format!("committing {}", target.display()));
            }
        }
        Ok(d)
    }

    pub fn has_object(&self, d: &Digest) -> bool {
        self.object_path(d).is_dir()
    }

    /// Of these objects (hex digests), the ones not in the store: one listing of each
    /// object shard they fall in rather than a `stat` each (a no-op run at 10k episodes
    /// spent 18 % of its time stat-ing the lock's 20k outputs one by one).
    pub fn missing_objects(&self, digests: impl IntoIterator<Item = Digest>) -> BTreeSet<Digest> {
        let mut wanted: Vec<Digest> = digests.into_iter().collect();
        wanted.sort_unstable();
        wanted.dedup();
        let shards: Vec<&[Digest]> = wanted.chunk_by(|a, b| a.0[0] == b.0[0]).collect();
        // The shards are listed on every core: 256 folders of ~800 entries at 100k.
        let missing = crate::par::map(&shards, 1, |shard| {
            // The shard's objects as digests, sorted: a name that is not a digest is no
            // object of ours.
            let ab = &shard[0].to_hex()[..2];
            let mut names: Vec<Digest> = match fs::read_dir(self.hp().join("objects").join(ab)) {
                Ok(rd) => rd
                    .filter_map(|e| e.ok())
                    .filter_map(|e| Some(Hex::parse(e.file_name().to_str()?)?.0))
                    .collect(),
                Err(_) => Vec::new(),
            };
            names.sort_unstable();
            shard
                .iter()
                .filter(|d| names.binary_search(d).is_err())
                .copied()
                .collect::<Vec<Digest>>()
        });
        missing.into_iter().flatten().collect()
    }

    /// Re-hash object `d`: `Ok(None)` when its bytes still have its digest, else what
    /// they hash to now (or why they cannot be read).
    pub fn check_object(&self, d: &Digest) -> Result<Option<String>, String> {
        match digest::hash_tree(&self.object_path(d)) {
            Ok(now) if now == *d => Ok(None),
            Ok(now) => Ok(Some(now.to_hex())),
            Err(e) => Err(e.to_string()),
        }
    }

    /// Move a damaged object out of the store (into `.hp/damaged/<digest>`, kept for
    /// inspection), so that no run serves it and the next one rebuilds it.
    pub fn set_aside(&self, d: &Digest) -> Result<PathBuf> {
        let dir = self.hp().join("damaged");
        fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let to = dir.join(d.to_hex());
        if to.exists() {
            fs::remove_dir_all(&to).with_context(|| format!("replacing {}", to.display()))?;
        }
        let from = self.object_path(d);
        fs::rename(&from, &to).with_context(|| format!("moving {} aside", from.display()))?;
        Ok(to)
    }

    /// Re-hash every object the lock references (on all cores), in digest order: the
    /// ones whose bytes no longer match their digest, with the tasks that use them;
    /// `repair` sets them aside so that the next run rebuilds them. The lock is read
    /// through its index, entry by entry: only the objects' digests are held (32 bytes
    /// each), and the users of the few that fail are found by a second walk (the whole
    /// lock in memory with every user's name was ~0.6 KB an episode).
    pub fn verify(&self, lock: &LockIndex, repair: bool) -> Result<VerifyReport> {
        let mut digests: Vec<Digest> = Vec::new();
        lock_outputs(lock, |_, _, _, d| digests.push(d))?;
        digests.sort_unstable();
        digests.dedup();
        let list = &digests;
        let workers = std::thread::available_parallelism().map_or(2, |n| n.get());
        let next = std::sync::atomic::AtomicUsize::new(0);
        let results: Vec<std::sync::Mutex<Option<Checked>>> =
            list.iter().map(|_| std::sync::Mutex::new(None)).collect();
        std::thread::scope(|sc| {
            for _ in 0..workers.min(list.len()).max(1) {
                sc.spawn(|| {
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        let Some(d) = list.get(i) else { break };
                        let r = if !self.has_object(d) {
                            Checked::Missing
                        } else {
                            match self.check_object(d) {
                                Ok(None) => Checked::Intact(
                                    digest::tree_size(&self.object_path(d)).unwrap_or(0),
                                ),
                                Ok(Some(now)) => {
                                    Checked::Damaged(format!("its bytes hash to {now}"))
                                }
                                Err(e) => Checked::Damaged(format!("unreadable: {e}")),
                            }
                        };
                        if let Ok(mut slot) = results[i].lock() {
                            *slot = Some(r);
                        }
                    }
                });
            }
        });
        let mut report = VerifyReport::default();
        // The failed ones' users, in the lock's order (stage, then task, then port).
        let mut failed: Vec<Digest> = Vec::new();
        let mut checked: Vec<Checked> = Vec::with_capacity(list.len());
        for (d, r) in list.iter().zip(results) {
            match r.into_inner().ok().flatten() {
                Some(Checked::Intact(bytes)) => {
                    report.intact += 1;
                    report.bytes += bytes;
                }
                Some(c) => {
                    failed.push(*d);
                    checked.push(c);
                }
                None => anyhow::bail!("verifying {}: a worker stopped", d.to_hex()),
            }
        }
        let mut users: Vec<Vec<String>> = vec![Vec::new(); failed.len()];
        if !failed.is_empty() {
            lock_outputs(lock, |stage, task, port, d| {
                if let Ok(i) = failed.binary_search(&d) {
                    users[i].push(if task == REDUCE_TASK {
                        format!("{stage}/{port}")
                    } else {
                        format!("{stage}/{port}/{task}")
                    });
                }
            })?;
        }
        for ((d, c), used_by) in failed.iter().zip(checked).zip(users) {
            let digest = d.to_hex();
            match c {
                Checked::Missing => report.missing.push(ObjectProblem {
                    digest,
                    used_by,
                    problem: "missing from the store".into(),
                    set_aside: false,
                }),
                Checked::Damaged(problem) => {
                    let mut set_aside = false;
                    if repair {
                        self.set_aside(d)?;
                        set_aside = true;
                    }
                    report.damaged.push(ObjectProblem {
                        digest,
                        used_by,
                        problem,
                        set_aside,
                    });
                }
                Checked::Intact(_) => {}
            }
        }
        Ok(report)
    }

    pub fn read_run_record(&self, key: &Digest) -> Option<RunRecord> {
        self.runs().get(key)
    }

    pub fn write_run_record(&self, r: &RunRecord) -> Result<()> {
        let key = Digest::from_hex(&r.key).context("run record with a bad key")?;
        self.runs()
            .append(&key, r)
            .with_context(|| format!("appending to {}", RunCache::log_path(&self.hp()).display()))
    }

    /// The end of a run: what it appended to the run cache indexed.
    pub fn merge_runs(&self) -> Result<()> {
        self.runs()
            .merge()
            .with_context(|| format!("indexing {}", RunCache::index_path(&self.hp()).display()))
    }

    /// The lock a run starts from: its index if that copies the lock file there now,
    /// else one made from the file (not kept: only a run writes the index).
    pub fn read_old_lock(&self) -> Result<OldLock> {
        read_old_lock(&self.lock_path(), &self.index_path()).map(|(old, _)| old)
    }

    /// Start opening the old lock on another thread (when its index must be made from
    /// the JSON, that took a quarter of a no-op run at 100k episodes, and as long again
    /// planning, one core each). [`LockAhead::take`] serves it only if the lock file is
    /// still the one read.
    pub fn read_lock_ahead(&self) -> LockAhead {
        let (lock, index) = (self.lock_path(), self.index_path());
        LockAhead(std::thread::spawn(move || read_old_lock(&lock, &index)))
    }

    /// Commit a run's new lock: the JSON, when it changed or is gone, then its index,
    /// stamped with the file now in place. Returns the index, for [`Store::sync_view`].
    pub fn commit_lock(&self, mut new: NewLock, changed: bool) -> Result<LockIndex> {
        let path = self.lock_path();
        let write_json = changed || !path.is_file();
        if write_json {
            let index = &new.index;
            write_atomic_with(&path, |w| {
                serde_json::to_writer_pretty(&mut *w, &index.json())?;
                w.write_all(b"\n")
            })?;
        }
        if write_json || !new.old_on_disk {
            let stamp = Stamp::of(&fs::metadata(&path)?).lock_stamp();
            new.index
                .set_stamp(stamp)
                .with_context(|| format!("writing {}", new.tmp.display()))?;
            fs::rename(&new.tmp, self.index_path())
                .with_context(|| format!("renaming onto {}", self.index_path().display()))?;
        } else {
            // The old index copies the same lock.
            let _ = fs::remove_file(&new.tmp);
        }
        Ok(new.index)
    }

    /// Where a run writes its new lock index before [`Store::commit_lock`].
    pub fn new_index_path(&self) -> PathBuf {
        tmp_beside(&self.index_path())
    }

    /// Write a lock file held in memory (tests; a run commits its lock from its index,
    /// [`Store::commit_lock`]).
    #[cfg(test)]
    pub fn write_lock(&self, lock: &LockFile) -> Result<()> {
        write_atomic_with(&self.lock_path(), |w| {
            serde_json::to_writer_pretty(&mut *w, lock)?;
            w.write_all(b"\n")
        })
    }

    /// Point `out/` at the committed outputs of the stages in `lock`, stage by stage: a
    /// stage whose links are what its marker (`.hp/view/<stage>`, the digest of its
    /// links) says, with its folder in place, is not looked at again. A run that changed
    /// one stage re-links that stage only (a changed `stats` parameter used to re-read
    /// every link of every stage: 6,300 `readlink`s at 2,000 episodes).
    pub fn sync_view(&self, lock: &LockIndex, delta: &ViewDelta) -> Result<()> {
        let out = self.root.join("out");
        let markers = self.hp().join("view");
        fs::create_dir_all(&out)?;
        fs::create_dir_all(&markers)?;
        // The marker of the whole view, before it went per stage.
        let _ = fs::remove_file(self.hp().join("view.digest"));
        let io = |e: io::Error| anyhow::anyhow!("reading the new lock index: {e}");
        for stage in lock.stages.keys() {
            let mut view = ViewDigest::new();
            let mut entries = lock.entries(stage);
            while let Some((task, at)) = entries.next_entry().map_err(io)? {
                let h = entries.head(at).map_err(io)?;
                view.add(&task, h.status, &h.outputs);
            }
            let d = view.finish().to_hex();
            let marker = markers.join(stage);
            let dir = out.join(stage);
            let on_disk = fs::read_to_string(&marker).ok();
            // An empty stage (every task quarantined) has no folder, as before.
            if (view.links == 0 || dir.is_dir()) && on_disk.as_deref() == Some(d.as_str()) {
                continue;
            }
            // The marker goes first: a run killed while re-linking leaves a marker that
            // does not match, and the next run re-links the stage again.
            let _ = fs::remove_file(&marker);
            match delta.stages.get(stage) {
                // The links on disk are the old lock's (its marker says so): only the
                // tasks whose outputs changed are re-linked. One new episode at 100k
                // re-read 100k links of each of its stages before (2.6 s).
                Some(sd)
                    if sd.touched.list().is_some()
                        && dir.is_dir()
                        && on_disk.as_deref() == Some(sd.old.to_hex().as_str()) =>
                {
                    self.relink_tasks(stage, &dir, sd.touched.list().unwrap_or_default())?;
                }
                _ => {
                    let want = self.view_links(stage, lock).map_err(io)?;
                    fs::create_dir_all(&dir)?;
                    self.sync_stage_view(&dir, &want)?;
                }
            }
            if fs::read_dir(&dir)?.next().is_none() {
                fs::remove_dir(&dir)?;
            }
            write_atomic(&marker, d.as_bytes())?;
        }
        // The links of a stage no longer in the lock go (and the folders they leave
        // empty); files someone put in `out/` stay, as they always did.
        let mut entries: Vec<_> = fs::read_dir(&out)?.filter_map(|e| e.ok()).collect();
        entries.sort_by_key(|e| e.file_name());
        for e in entries {
            let name = e.file_name();
            if lock.stages.contains_key(&*name.to_string_lossy()) {
                continue;
            }
            let ft = e.file_type()?;
            if ft.is_symlink() {
                fs::remove_file(e.path())?;
            } else if ft.is_dir() {
                self.sync_stage_view(&e.path(), &BTreeMap::new())?;
                if fs::read_dir(e.path())?.next().is_none() {
                    fs::remove_dir(e.path())?;
                }
            }
            let _ = fs::remove_file(markers.join(&name));
        }
        Ok(())
    }

    /// Re-link these tasks of a stage whose other links are in place: each one's old
    /// links (at any of `ports`) go, its new ones are made.
    fn relink_tasks(&self, stage: &str, dir: &Path, touched: &[Touched]) -> Result<()> {
        let base = Path::new("out").join(stage);
        let mut removed = false;
        for Touched { task, ports, now } in touched {
            let rel_of = |port: &str| {
                let mut rel = PathBuf::from(port);
                if task != REDUCE_TASK {
                    rel.push(task);
                }
                rel
            };
            for port in ports {
                match fs::remove_file(dir.join(rel_of(port))) {
                    Ok(()) => removed = true,
                    Err(e) if e.kind() == io::ErrorKind::NotFound => {}
                    Err(e) => return Err(e).context(format!("re-linking {}", dir.display())),
                }
            }
            let Some(outputs) = now else {
                continue;
            };
            for (port, d) in outputs {
                let rel = rel_of(port);
                let full = dir.join(&rel);
                if let Some(parent) = full.parent() {
                    fs::create_dir_all(parent)?;
                }
                let target = relative_target(&base.join(&rel), &self.object_path(&d.0), &self.root);
                link_at(&target, &full).with_context(|| format!("linking {}", full.display()))?;
            }
        }
        if removed {
            remove_empty_dirs(dir)?;
        }
        Ok(())
    }

    /// A stage's links in `out/<stage>/`: (port/task, or port for a reduction) → object.
    fn view_links(&self, stage: &str, lock: &LockIndex) -> io::Result<BTreeMap<PathBuf, PathBuf>> {
        let mut want = BTreeMap::new();
        let base = Path::new("out").join(stage);
        let mut entries = lock.entries(stage);
        while let Some((task, at)) = entries.next_entry()? {
            let t = entries.head(at)?;
            if t.status != TaskStatus::Ok {
                continue;
            }
            for (port, d) in &t.outputs {
                let mut rel = PathBuf::from(port);
                if task != REDUCE_TASK {
                    rel.push(&task);
                }
                let target = relative_target(&base.join(&rel), &self.object_path(&d.0), &self.root);
                want.insert(rel, target);
            }
        }
        Ok(want)
    }

    /// Make `dir` hold exactly the links `want` names (relative path → link target).
    fn sync_stage_view(&self, dir: &Path, want: &BTreeMap<PathBuf, PathBuf>) -> Result<()> {
        let mut have = Vec::new();
        collect_links(dir, Path::new(""), &mut have)?;
        let mut kept: BTreeSet<&Path> = BTreeSet::new();
        for rel in &have {
            let full = dir.join(rel);
            match want.get(rel) {
                Some(target) if fs::read_link(&full).ok().as_ref() == Some(target) => {
                    kept.insert(rel);
                }
                _ => fs::remove_file(&full)?,
            }
        }
        // The links not kept were removed above, so a link is made in its place directly
        // (one syscall); only where something else sits there does it go through a
        // temporary link and a rename. Each folder is made once (links come in order).
        let mut made: Option<PathBuf> = None;
        for (rel, target) in want {
            if kept.contains(rel.as_path()) {
                continue;
            }
            let full = dir.join(rel);
            if let Some(parent) = full.parent()
                && made.as_deref() != Some(parent)
            {
                fs::create_dir_all(parent)?;
                made = Some(parent.to_path_buf());
            }
            link_at(target, &full)?;
        }
        remove_empty_dirs(dir)?;
        Ok(())
    }

    /// Remove store entries the lock does not reference. The lock is read through its
    /// index, entry by entry; what is kept is two sorted lists of digests (32 bytes an
    /// entry, where the lock parsed whole and sets of hex strings were ~0.7 KB an
    /// episode).
    pub fn gc(&self, lock: &LockIndex) -> Result<GcReport> {
        let mut keep_objects: Vec<Digest> = Vec::new();
        let mut keep_runs: Vec<Digest> = Vec::new();
        for stage in lock.stages.keys() {
            let mut e = lock.entries(stage);
            let io = |e: io::Error| anyhow::anyhow!("reading the lock index: {e}");
            while let Some((_, at)) = e.next_entry().map_err(io)? {
                let h = e.head(at).map_err(io)?;
                keep_runs.push(h.key);
                keep_objects.extend(h.outputs.values().map(|d| d.0));
            }
        }
        for v in [&mut keep_objects, &mut keep_runs] {
            v.sort_unstable();
            v.dedup();
        }
        let mut report = GcReport::default();
        // The run cache: a new log of the records the lock uses. (`gc` holds `RUN-LOCK`,
        // so a build root with the old layout's `.hp/runs/` folder is taken over first.)
        let runs = RunCache::open_for_run(&self.hp()).with_context(|| {
            format!(
                "opening the run cache {}",
                RunCache::log_path(&self.hp()).display()
            )
        })?;
        runs.merge()
            .and_then(|()| RunCache::open(&self.hp()).compact(&keep_runs))
            .map(|c| {
                report.runs = c.records;
                report.bytes += c.bytes;
            })
            .with_context(|| format!("compacting {}", RunCache::log_path(&self.hp()).display()))?;
        drop(runs);
        for (dir, keep) in [(self.hp().join("objects"), &keep_objects)] {
            let Ok(shards) = fs::read_dir(&dir) else {
                continue;
            };
            let mut shards: Vec<_> = shards.filter_map(|e| e.ok()).map(|e| e.path()).collect();
            shards.sort();
            for shard in shards {
                let mut entries: Vec<_> = fs::read_dir(&shard)?
                    .filter_map(|e| e.ok())
                    .map(|e| e.path())
                    .collect();
                entries.sort();
                for e in entries {
                    let name = e
                        .file_name()
                        .map(|n| n.to_string_lossy().to_string())
                        .unwrap_or_default();
                    // `<digest>`; anything else (a killed write's temporary) is no
                    // entry of the lock's.
                    let id = name.split('.').next().unwrap_or_default();
                    if Hex::parse(id).is_some_and(|h| keep.binary_search(&h.0).is_ok()) {
                        continue;
                    }
                    let bytes = digest::tree_size(&e).unwrap_or(0);
                    if e.is_dir() {
                        fs::remove_dir_all(&e)?;
                    } else {
                        fs::remove_file(&e)?;
                    }
                    report.bytes += bytes;
                    report.objects += 1;
                }
                let _ = fs::remove_dir(&shard);
            }
        }
        Ok(report)
    }
}

enum Checked {
    Intact(u64),
    Missing,
    Damaged(String),
}

/// Every task output of the lock, entry by entry: (stage, task, port, digest).
fn lock_outputs(lock: &LockIndex, mut each: impl FnMut(&str, &str, &str, Digest)) -> Result<()> {
    let io = |e: io::Error| anyhow::anyhow!("reading the lock index: {e}");
    for stage in lock.stages.keys() {
        let mut e = lock.entries(stage);
        while let Some((task, at)) = e.next_entry().map_err(io)? {
            for (port, d) in &e.head(at).map_err(io)?.outputs {
                each(stage, &task, port, d.0);
            }
        }
    }
    Ok(())
}

/// What `pipeline verify` found, in digest order.
#[derive(Debug, Default)]
pub struct VerifyReport {
    pub intact: u64,
    /// Bytes of the intact objects.
    pub bytes: u64,
    pub damaged: Vec<ObjectProblem>,
    pub missing: Vec<ObjectProblem>,
}

#[derive(Debug)]
pub struct ObjectProblem {
    pub digest: String,
    /// `stage/port/episode` (map) or `stage/port` (reduce) of every task output it is.
    pub used_by: Vec<String>,
    pub problem: String,
    /// Moved into `.hp/damaged/` (`--repair`).
    pub set_aside: bool,
}

#[derive(Debug, Default)]
pub struct GcReport {
    pub objects: u64,
    pub runs: u64,
    pub bytes: u64,
}

/// A link at `full` to `target`: made in place (one system call), or, where something
/// else sits there, through a temporary link and a rename.
fn link_at(target: &Path, full: &Path) -> io::Result<()> {
    match std::os::unix::fs::symlink(target, full) {
        Err(e) if e.kind() == io::ErrorKind::AlreadyExists => {
            let tmp = full.with_extension(format!("tmp-link-{}", std::process::id()));
            let _ = fs::remove_file(&tmp);
            std::os::unix::fs::symlink(target, &tmp)?;
            fs::rename(&tmp, full)
        }
        r => r,
    }
}

fn relative_target(link: &Path, target: &Path, root: &Path) -> PathBuf {
    let rel_link = link.strip_prefix(root).unwrap_or(link);
    let depth = rel_link.components().count().saturating_sub(1);
    let mut p = PathBuf::new();
    for _ in 0..depth {
        p.push("..");
    }
    p.push(target.strip_prefix(root).unwrap_or(target));
    p
}

fn collect_links(base: &Path, rel: &Path, out: &mut Vec<PathBuf>) -> io::Result<()> {
    let dir = base.join(rel);
    let mut entries: Vec<_> = fs::read_dir(&dir)?.filter_map(|e| e.ok()).collect();
    entries.sort_by_key(|e| e.file_name());
    for e in entries {
        let ft = e.file_type()?;
        let r = rel.join(e.file_name());
        if ft.is_symlink() {
            out.push(r);
        } else if ft.is_dir() {
            collect_links(base, &r, out)?;
        }
    }
    Ok(())
}

fn remove_empty_dirs(dir: &Path) -> io::Result<bool> {
    let mut empty = true;
    for e in fs::read_dir(dir)? {
        let e = e?;
        if e.file_type()?.is_dir() && !e.file_type()?.is_symlink() {
            if !remove_empty_dirs(&e.path())? {
                empty = false;
            } else {
                fs::remove_dir(e.path())?;
            }
        } else {
            empty = false;
        }
    }
    Ok(empty)
}

/// The temporary file beside `path` that [`write_atomic`] renames onto it.
fn tmp_beside(path: &Path) -> PathBuf {
    let n = TMP_COUNTER.fetch_add(1, Ordering::Relaxed);
    path.with_file_name(format!("{}{}-{n}", tmp_prefix(path), std::process::id()))
}

/// How the names of [`tmp_beside`]'s files for `path` begin.
fn tmp_prefix(path: &Path) -> String {
    let name = path.file_name().map(|f| f.to_string_lossy());
    format!(".{}.tmp-", name.unwrap_or_default())
}

/// The lock file (an empty lock when there is none).
/// The lock file `f` (at `path`), parsed and its schema checked.
fn parse_lock(f: &fs::File, path: &Path) -> Result<LockFile> {
    // Parsed from its bytes (85 MB at 100k episodes), which go before the run's peak:
    // parsing from a reader took 0.2–0.3 s longer at 100k.
    let mut bytes = Vec::new();
    io::Seek::seek(&mut &*f, io::SeekFrom::Start(0))
        .with_context(|| format!("reading {}", path.display()))?;
    io::Read::read_to_end(&mut &*f, &mut bytes)
        .with_context(|| format!("reading {}", path.display()))?;
    let lock: LockFile =
        serde_json::from_slice(&bytes).with_context(|| format!("reading {}", path.display()))?;
    schema::check_compatible(schema::LOCK, &lock.schema)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok(lock)
}

/// The lock a run starts from.
pub struct OldLock {
    pub index: LockIndex,
    /// `.hp/lock.index` copies the lock file: unless the lock changes, a run need not
    /// write a new one.
    pub on_disk: bool,
}

/// A run's new lock, as an index not yet in place ([`Store::commit_lock`]).
pub struct NewLock {
    pub index: LockIndex,
    pub tmp: PathBuf,
    /// [`OldLock::on_disk`] of the lock the run started from.
    pub old_on_disk: bool,
}

/// The old lock at `lock` and, when the file exists, the open file and its stamp: the
/// index at `index` if it copies that file, else one made from the file's JSON in a
/// temporary file (removed at once; the open handle keeps it).
fn read_old_lock(lock: &Path, index: &Path) -> Result<ReadOld> {
    let f = match fs::File::open(lock) {
        Ok(f) => f,
        Err(e) if e.kind() == io::ErrorKind::NotFound => {
            let old = OldLock {
                index: LockIndex::empty(),
                on_disk: false,
            };
            return Ok((old, None));
        }
        Err(e) => return Err(e).with_context(|| format!("reading {}", lock.display())),
    };
    let stamp = Stamp::of(
        &f.metadata()
            .with_context(|| format!("reading {}", lock.display()))?,
    )
    .lock_stamp();
    match fs::File::open(index).map(LockIndex::open) {
        Ok(Ok(ix)) if ix.stamp() == stamp => {
            return Ok((
                OldLock {
                    index: ix,
                    on_disk: true,
                },
                Some((f, stamp)),
            ));
        }
        Ok(Ok(_)) => tracing::debug!("{} is not of this lock file: made again", index.display()),
        Ok(Err(e)) => tracing::info!("{} is damaged ({e}): made again", index.display()),
        Err(_) => {}
    }
    // Beside the real one, or where temporary files go when `.hp` is not there.
    let tmp = if index.parent().is_some_and(Path::is_dir) {
        tmp_beside(index)
    } else {
        let n = TMP_COUNTER.fetch_add(1, Ordering::Relaxed);
        std::env::temp_dir().join(format!("hp-lock-index-{}-{n}", std::process::id()))
    };
    // Read as a stream; a file that cannot be (tasks out of name order after a hand
    // edit, or not JSON at all) is parsed whole, which names what is wrong with it.
    let ix = match LockIndex::write_json(&f, &tmp, stamp) {
        Ok(ix) => schema::check_compatible(schema::LOCK, &ix.schema)
            .map(|()| ix)
            .map_err(|e| anyhow::anyhow!("{}: {e}", lock.display())),
        Err(e) => {
            tracing::debug!("{}: not read as a stream ({e}): read whole", lock.display());
            parse_lock(&f, lock).and_then(|parsed| {
                LockIndex::write(&parsed, &tmp, stamp)
                    .with_context(|| format!("writing {}", tmp.display()))
            })
        }
    };
    let _ = fs::remove_file(&tmp);
    let old = OldLock {
        index: ix?,
        on_disk: false,
    };
    Ok((old, Some((f, stamp))))
}

/// The lock a run starts from, being opened ahead ([`Store::read_lock_ahead`]).
pub struct LockAhead(std::thread::JoinHandle<Result<ReadOld>>);

/// The old lock, and the lock file it was read from with that file's stamp.
type ReadOld = (OldLock, Option<(fs::File, LockStamp)>);

impl LockAhead {
    /// The lock read ahead, if `build/pipeline.lock` is still that file; else it is read
    /// again. The lock is only ever replaced by a rename (a new inode), and the file read
    /// is held open until here, so its inode cannot have been reused: a run that held the
    /// build root meanwhile (while this one waited for it) is always seen.
    pub fn take(self, store: &Store) -> Result<OldLock> {
        let read = self
            .0
            .join()
            .map_err(|_| anyhow::anyhow!("reading the lock file: the thread panicked"))?;
        let now = fs::metadata(store.lock_path())
            .ok()
            .map(|m| Stamp::of(&m).lock_stamp());
        match read {
            Ok((old, Some((f, stamp)))) => {
                let then = f.metadata().ok().map(|m| Stamp::of(&m).lock_stamp());
                if then == Some(stamp) && now == Some(stamp) {
                    return Ok(old);
                }
            }
            Ok((old, None)) if now.is_none() => return Ok(old),
            _ => {}
        }
        // Changed, or unreadable (read again, so that the error is about the file there
        // now).
        store.read_old_lock()
    }
}

/// [`write_atomic`] for bytes made by a writer, streamed through a buffer.
fn write_atomic_with(
    path: &Path,
    emit: impl FnOnce(&mut dyn Write) -> io::Result<()>,
) -> Result<()> {
    let tmp = tmp_beside(path);
    {
        let f = fs::File::create(&tmp).with_context(|| format!("writing {}", tmp.display()))?;
        let mut w = io::BufWriter::with_capacity(64 << 10, f);
        if let Err(e) = emit(&mut w).and_then(|()| w.flush()) {
            drop(w);
            let _ = fs::remove_file(&tmp);
            return Err(e).with_context(|| format!("writing {}", tmp.display()));
        }
    }
    fs::rename(&tmp, path).with_context(|| format!("renaming onto {}", path.display()))?;
    Ok(())
}

/// Empty a work folder down to an empty `out/` (made if it is gone).
fn empty_work_dir(tmp: &Path) -> io::Result<()> {
    let remove = |e: &fs::DirEntry| {
        if e.file_type()?.is_dir() {
            fs::remove_dir_all(e.path())
        } else {
            fs::remove_file(e.path())
        }
    };
    let mut out = false;
    for e in fs::read_dir(tmp)? {
        let e = e?;
        if e.file_name() == "out" && e.file_type()?.is_dir() {
            for o in fs::read_dir(e.path())? {
                remove(&o?)?;
            }
            out = true;
        } else {
            remove(&e)?;
        }
    }
    if out {
        Ok(())
    } else {
        fs::create_dir(tmp.join("out"))
    }
}

/// Write through a temporary file and a rename, so readers see the old or the new bytes.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = tmp_beside(path);
    {
        let mut f = fs::File::create(&tmp).with_context(|| format!("writing {}", tmp.display()))?;
        f.write_all(bytes)
            .with_context(|| format!("writing {}", tmp.display()))?;
    }
    fs::rename(&tmp, path).with_context(|| format!("renaming onto {}", path.display()))?;
    Ok(())
}

/// The digest of a stage's links in `out/` (its marker in `.hp/view/`), made from the
/// lock's entries (no paths built for it): each `ok` task's outputs in name order.
pub struct ViewDigest {
    k: digest::KeyBuilder,
    pub links: usize,
}

impl ViewDigest {
    pub fn new() -> Self {
        ViewDigest {
            k: digest::KeyBuilder::new("hp-view-stage/2"),
            links: 0,
        }
    }

    pub fn add(&mut self, task: &str, status: TaskStatus, outputs: &Ports<Hex>) {
        if status == TaskStatus::Ok {
            for (port, d) in outputs {
                self.k.str(task).str(port).digest(&d.0);
                self.links += 1;
            }
        }
    }

    pub fn finish(&self) -> Digest {
        self.k.finish()
    }
}

/// What a run changed in the stages it ran, for re-linking `out/` by difference.
#[derive(Default)]
pub struct ViewDelta {
    pub stages: BTreeMap<String, StageDelta>,
}

pub struct StageDelta {
    /// The [`ViewDigest`] of the stage's entries in the old lock.
    pub old: Digest,
    /// The tasks whose links differ from the old lock's.
    pub touched: Touches,
}

/// The tasks of a stage whose links change, up to [`Touches::CAP`] of them: past that
/// the stage is re-linked whole, as a first build's is. A run that changed every task of
/// a stage held one of these per task (a first build at 100k episodes: ~50 MB, its
/// peak), only to re-link the stage whole.
pub struct Touches(Option<Vec<Touched>>);

impl Default for Touches {
    fn default() -> Self {
        Touches(Some(Vec::new()))
    }
}

impl Touches {
    pub const CAP: usize = 4096;

    pub fn push(&mut self, t: Touched) {
        if let Some(v) = &mut self.0 {
            if v.len() < Self::CAP {
                v.push(t);
            } else {
                self.0 = None;
            }
        }
    }

    /// The list, unless it went past the cap.
    pub fn list(&self) -> Option<&[Touched]> {
        self.0.as_deref()
    }
}

/// A task whose links in `out/` change.
pub struct Touched {
    pub task: String,
    /// The ports of its old and new links.
    pub ports: Vec<String>,
    /// Its new links' objects (none when it has no links now).
    pub now: Option<Ports<Hex>>,
}

/// The key under which a reduce stage's one task appears in the lock file.
pub const REDUCE_TASK: &str = "*";

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TaskStatus {
    Ok,
    Quarantined,
}

/// `build/pipeline.lock`: what was built from what. Deterministic: sorted maps, no times.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LockFile {
    pub schema: String,
    pub stages: BTreeMap<String, LockStage>,
}

impl Default for LockFile {
    fn default() -> Self {
        LockFile {
            schema: schema::LOCK.to_string(),
            stages: BTreeMap::new(),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LockStage {
    pub uses: String,
    pub version: u32,
    pub params: BTreeMap<String, Value>,
    /// BLAKE3 of the stage binary: provenance only, never part of a key.
    pub binary: String,
    /// In name order ([`Ports`]: a sorted `Vec`).
    pub tasks: Ports<LockTask>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LockTask {
    pub key: Hex,
    pub status: TaskStatus,
    /// Per input port: the digest of what arrived (episode + labels, artifact, or set).
    pub inputs: Ports<Hex>,
    /// Reduce stages: per collection port, each member episode's input digest.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub members: BTreeMap<String, Ports<Hex>>,
    pub outputs: Ports<Hex>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}

/// One executed cache key: enough to reuse its outcome without running it again.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunRecord {
    pub schema: String,
    pub key: String,
    pub stage: String,
    pub version: u32,
    pub status: TaskStatus,
    pub outputs: Ports<String>,
    #[serde(default)]
    pub quarantined: Vec<QuarantineItem>,
    #[serde(default)]
    pub counters: BTreeMap<String, u64>,
    #[serde(default)]
    pub warnings: Vec<String>,
}

/// Held for the whole of a `pipeline run` or `gc`: a second one waits or gives up.
pub struct RunLock {
    _file: fs::File,
}

pub enum LockOutcome {
    Acquired(RunLock),
    Busy(String),
}

impl RunLock {
    pub fn acquire(build: &Path, wait: bool) -> Result<LockOutcome> {
        let hp = build.join(".hp");
        fs::create_dir_all(&hp).with_context(|| format!("creating {}", hp.display()))?;
        let path = hp.join("RUN-LOCK");
        let mut file = fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(fs::TryLockError::WouldBlock) => {
                let holder = fs::read_to_string(&path).unwrap_or_default();
                let msg = format!(
                    "build root {} is in use by another pipeline run ({})",
                    build.display(),
                    holder.trim()
                );
                if !wait {
                    return Ok(LockOutcome::Busy(msg));
                }
                eprintln!(
                    "pipeline: {msg}; waiting for it to finish (use --no-wait to exit instead)"
                );
                file.lock()
                    .with_context(|| format!("locking {}", path.display()))?;
            }
            Err(fs::TryLockError::Error(e)) => {
                return Err(e).with_context(|| format!("locking {}", path.display()));
            }
        }
        file.set_len(0)?;
        write!(file, "pid {}", std::process::id())?;
        Ok(LockOutcome::Acquired(RunLock { _file: file }))
    }
}

/// Hints that let unchanged stage binaries skip rehashing (raw files have theirs in
/// [`crate::hints`]): the digest is trusted only while size, inode, mtime and ctime all
/// match; `--rehash` ignores it. A few entries: one per stage binary.
#[derive(Default, Serialize, Deserialize)]
pub struct StatCache {
    binaries: BTreeMap<String, (u64, u64, i64, i64, String)>,
    #[serde(skip)]
    dirty: bool,
}

/// What a hint must match: size, inode, mtime and ctime (ns); and the file's kind.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Stamp {
    pub len: u64,
    pub ino: u64,
    pub mtime_ns: i64,
    pub ctime_ns: i64,
    pub is_dir: bool,
    pub is_file: bool,
}

impl Stamp {
    pub fn of(meta: &fs::Metadata) -> Stamp {
        Stamp {
            len: meta.len(),
            ino: meta.ino(),
            // Saturating: a file dated past the year 2262 must not overflow (a panic in a
            // debug build); such stamps still differ in size, inode or the other time.
            mtime_ns: meta
                .mtime()
                .saturating_mul(1_000_000_000)
                .saturating_add(meta.mtime_nsec()),
            ctime_ns: meta
                .ctime()
                .saturating_mul(1_000_000_000)
                .saturating_add(meta.ctime_nsec()),
            is_dir: meta.is_dir(),
            is_file: meta.is_file(),
        }
    }

    fn hint(&self) -> (u64, u64, i64, i64) {
        (self.len, self.ino, self.mtime_ns, self.ctime_ns)
    }

    /// The same four as a lock index keeps them ([`crate::lockix`]).
    pub fn lock_stamp(&self) -> LockStamp {
        [
            self.len,
            self.ino,
            self.mtime_ns as u64,
            self.ctime_ns as u64,
        ]
    }
}

impl StatCache {
    pub fn load(store: &Store) -> StatCache {
        fs::read(store.hp().join("binaries.json"))
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok())
            .unwrap_or_default()
    }

    pub fn save(&self, store: &Store) -> Result<()> {
        if self.dirty {
            fs::create_dir_all(store.hp())?;
            write_atomic(
                &store.hp().join("binaries.json"),
                &serde_json::to_vec(self)?,
            )?;
        }
        Ok(())
    }
}

impl StatCache {
    /// BLAKE3 of a stage binary's bytes, for provenance in the lock file (never part of
    /// a key), trusted from the hints as raw files are: each run hashed every selected
    /// stage's binary twice before, ~80 % of a no-op demo run in a debug build (its
    /// binaries are ~300 MB).
    pub fn binary_digest(&mut self, path: &Path, use_hints: bool) -> Result<String> {
        let meta = fs::metadata(path).with_context(|| format!("hashing {}", path.display()))?;
        let key = path.to_string_lossy().to_string();
        let stamp = Stamp::of(&meta).hint();
        if use_hints
            && let Some((s, i, m, c, d)) = self.binaries.get(&key)
            && (*s, *i, *m, *c) == stamp
        {
            return Ok(d.clone());
        }
        let (_, d) =
            digest::hash_file_bytes(path).with_context(|| format!("hashing {}", path.display()))?;
        let d = d.to_hex();
        self.binaries
            .insert(key, (stamp.0, stamp.1, stamp.2, stamp.3, d.clone()));
        self.dirty = true;
        Ok(d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lock_with(stage: &str) -> LockFile {
        let mut lock = LockFile::default();
        lock.stages.insert(
            stage.to_string(),
            LockStage {
                uses: "hp-test-map".into(),
                version: 1,
                params: BTreeMap::new(),
                binary: "b".into(),
                tasks: Ports::new(),
            },
        );
        lock
    }

    /// The lock read ahead is served only while the file is the one read: a lock written
    /// meanwhile (a run that held the build root while this one waited) is read again,
    /// and so are a lock made or removed meanwhile.
    #[test]
    fn a_lock_replaced_while_read_ahead_is_read_again() {
        let dir = std::env::temp_dir().join(format!("hp-lock-ahead-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        let store = Store::new(&dir);
        let stages = |l: OldLock| l.index.stages.into_keys().collect::<Vec<_>>();

        store.write_lock(&lock_with("a")).unwrap();
        let ahead = store.read_lock_ahead();
        assert_eq!(
            stages(ahead.take(&store).unwrap()),
            ["a"],
            "unchanged: served"
        );

        for (before, after) in [(Some("a"), Some("b")), (None, Some("c")), (Some("d"), None)] {
            let _ = fs::remove_file(store.lock_path());
            if let Some(s) = before {
                store.write_lock(&lock_with(s)).unwrap();
            }
            let ahead = store.read_lock_ahead();
            // Long enough for the thread to have read the file as it was.
            std::thread::sleep(std::time::Duration::from_millis(100));
            match after {
                Some(s) => store.write_lock(&lock_with(s)).unwrap(),
                None => fs::remove_file(store.lock_path()).unwrap(),
            }
            let want: Vec<String> = after.into_iter().map(String::from).collect();
            assert_eq!(
                stages(ahead.take(&store).unwrap()),
                want,
                "{before:?} -> {after:?}"
            );
        }
        let _ = fs::remove_dir_all(&dir);
    }
}
