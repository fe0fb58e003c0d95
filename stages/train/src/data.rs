//! Reading `hp.shards/2` for training: the index, each episode's normalized vectors and
//! image references (loaded on demand, kept in a bounded cache), and image-table rows.

use std::collections::{BTreeMap, VecDeque};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use hp_core::StageError;
use hp_core::layout::DIM;
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::{ListAccessor, Row, RowAccessor};
use serde_json::Value;

pub const SHARDS_SCHEMA: &str = "hp.shards/2";

/// An episode as the index describes it.
#[derive(Clone, Debug)]
pub struct EpisodeInfo {
    pub id: String,
    pub shard: usize,
    pub first_row: u64,
    pub frames: u64,
    pub embodiment: String,
    pub task: String,
    pub split: Option<String>,
    pub bgr: bool,
}

impl EpisodeInfo {
    pub fn is_human(&self) -> bool {
        self.embodiment.contains("human")
    }
}

/// One row of a shard's image table (`schemas/hp.shards.v2.md`).
pub struct ImageRow {
    /// The row of the episode's own `images.parquet` (= the `encode` stage's frame).
    pub source_image: i32,
    /// 0 = the stored image; k ≥ 1 = augment variant k − 1.
    pub variant: i32,
    pub left: Vec<u8>,
    pub right: Option<Vec<u8>>,
}

pub struct Index {
    pub episodes: Vec<EpisodeInfo>,
    /// Per shard: the frame and image table files.
    pub files: Vec<(PathBuf, PathBuf)>,
    pub stats_digest: String,
}

fn field<'a>(v: &'a Value, k: &str, path: &Path) -> Result<&'a Value, StageError> {
    v.get(k)
        .ok_or_else(|| StageError::bad_input(path, None, format!("index.json lacks `{k}`")))
}

pub fn read_index(dir: &Path) -> Result<Index, StageError> {
    let path = dir.join("index.json");
    let text = std::fs::read_to_string(&path).map_err(|e| StageError::io(&path, e))?;
    let v: Value = serde_json::from_str(&text)
        .map_err(|e| StageError::bad_input(&path, None, e.to_string()))?;
    let schema = field(&v, "schema", &path)?.as_str().unwrap_or_default();
    hp_core::schema::check_compatible(SHARDS_SCHEMA, schema)
        .map_err(|e| StageError::bad_input(&path, None, e))?;
    let norm = field(&v, "normalization", &path)?;
    let stats_digest = norm
        .get("stats_digest")
        .and_then(Value::as_str)
        .ok_or_else(|| {
            StageError::bad_input(
                &path,
                None,
                "the shards are not normalized: connect the stats artifact to `shard`",
            )
        })?
        .to_string();
    let mut files = Vec::new();
    for s in field(&v, "shards", &path)?.as_array().into_iter().flatten() {
        let f = |k: &str| -> Result<PathBuf, StageError> {
            let name = s[k]["file"].as_str().ok_or_else(|| {
                StageError::bad_input(&path, None, format!("a shard without `{k}.file`"))
            })?;
            Ok(dir.join(name))
        };
        files.push((f("frames")?, f("images")?));
    }
    let mut episodes = Vec::new();
    for e in field(&v, "episodes", &path)?
        .as_array()
        .into_iter()
        .flatten()
    {
        let s = |k: &str| e[k].as_str().map(str::to_string);
        let u = |k: &str| {
            e[k].as_u64().ok_or_else(|| {
                StageError::bad_input(&path, None, format!("an episode without `{k}`"))
            })
        };
        let info = EpisodeInfo {
            id: s("episode").unwrap_or_default(),
            shard: u("shard")? as usize,
            first_row: u("first_row")?,
            frames: u("frames")?,
            embodiment: s("embodiment").unwrap_or_default(),
            task: s("task").unwrap_or_else(|| "-".into()),
            split: e["labels"]["split"].as_str().map(str::to_string),
            bgr: e["channel_order"] == "bgr",
        };
        if info.shard >= files.len() {
            return Err(StageError::bad_input(
                &path,
                None,
                format!(
                    "episode `{}` names shard {} of {}",
                    info.id,
                    info.shard,
                    files.len()
                ),
            ));
        }
        episodes.push(info);
    }
    Ok(Index {
        episodes,
        files,
        stats_digest,
    })
}

/// One episode's training columns.
pub struct EpisodeData {
    pub state_norm: Vec<[f32; DIM]>,
    pub action_norm: Vec<[f32; DIM]>,
    pub image: Vec<Option<i32>>,
    pub variants: Vec<i32>,
}

impl EpisodeData {
    fn bytes(&self) -> usize {
        self.state_norm.len() * (2 * DIM * 4 + 12)
    }
}

/// Column positions in the frame table (`hp.shards/2`).
const STATE_NORM: usize = 12;
const ACTION_NORM: usize = 13;
const IMAGE: usize = 14;
const VARIANTS: usize = 15;

fn vec54(row: &Row, col: usize, what: &str) -> Result<[f32; DIM], String> {
    let l = row.get_list(col).map_err(|e| format!("{what}: {e}"))?;
    if l.len() != DIM {
        return Err(format!("{what} has {} values, not {DIM}", l.len()));
    }
    let mut out = [0.0; DIM];
    for (k, o) in out.iter_mut().enumerate() {
        *o = l.get_float(k).map_err(|e| format!("{what}: {e}"))?;
    }
    Ok(out)
}

/// Rows `first .. first + n` of a Parquet file, skipping whole row groups before them.
fn rows_range(path: &Path, first: u64, n: u64) -> Result<Vec<Row>, String> {
    let f = File::open(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let r = SerializedFileReader::new(f).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut out = Vec::with_capacity(n as usize);
    let mut at = 0u64;
    for g in 0..r.num_row_groups() {
        let len = r.metadata().row_group(g).num_rows() as u64;
        if at + len <= first {
            at += len;
            continue;
        }
        let group = r.get_row_group(g).map_err(|e| e.to_string())?;
        for row in group.get_row_iter(None).map_err(|e| e.to_string())? {
            if at >= first + n {
                return Ok(out);
            }
            if at >= first {
                out.push(row.map_err(|e| e.to_string())?);
            }
            at += 1;
        }
        if at >= first + n {
            break;
        }
    }
    if (out.len() as u64) < n {
        return Err(format!(
            "{}: rows {first}..{} asked for, the file has {at}",
            path.display(),
            first + n
        ));
    }
    Ok(out)
}

/// The row group of a Parquet file holding row `row`: its first row and all its rows.
fn row_group_of(path: &Path, row: u64) -> Result<(u64, Vec<Row>), String> {
    let f = File::open(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let r = SerializedFileReader::new(f).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut at = 0u64;
    for g in 0..r.num_row_groups() {
        let len = r.metadata().row_group(g).num_rows() as u64;
        if row < at + len {
            let group = r.get_row_group(g).map_err(|e| e.to_string())?;
            let rows = group
                .get_row_iter(None)
                .map_err(|e| e.to_string())?
                .collect::<Result<Vec<_>, _>>()
                .map_err(|e| e.to_string())?;
            if rows.len() as u64 != len {
                return Err(format!(
                    "{}: row group {g} holds {} rows, not {len}",
                    path.display(),
                    rows.len()
                ));
            }
            return Ok((at, rows));
        }
        at += len;
    }
    Err(format!(
        "{}: row {row} asked for, the file has {at}",
        path.display()
    ))
}

/// A cache with a byte budget, evicting the oldest insertions first.
pub struct Cache<K: Ord + Clone, V> {
    map: BTreeMap<K, (Arc<V>, usize)>,
    order: VecDeque<K>,
    bytes: usize,
    budget: usize,
    pub hits: u64,
    pub misses: u64,
}

impl<K: Ord + Clone, V> Cache<K, V> {
    pub fn new(budget: usize) -> Cache<K, V> {
        Cache {
            map: BTreeMap::new(),
            order: VecDeque::new(),
            bytes: 0,
            budget,
            hits: 0,
            misses: 0,
        }
    }

    pub fn get(&mut self, k: &K) -> Option<Arc<V>> {
        let v = self.map.get(k).map(|(v, _)| v.clone());
        if v.is_some() {
            self.hits += 1;
        } else {
            self.misses += 1;
        }
        v
    }

    pub fn insert(&mut self, k: K, v: Arc<V>, bytes: usize) {
        while self.bytes + bytes > self.budget {
            let Some(old) = self.order.pop_front() else {
                break;
            };
            if let Some((_, b)) = self.map.remove(&old) {
                self.bytes -= b;
            }
        }
        if bytes <= self.budget {
            self.bytes += bytes;
            self.order.push_back(k.clone());
            self.map.insert(k, (v, bytes));
        }
    }
}

pub struct Store {
    pub index: Index,
    episodes: Cache<usize, EpisodeData>,
    /// The last image-table row group read: (shard, its first row, its rows).
    image_group: Option<(usize, u64, Vec<Row>)>,
}

impl Store {
    pub fn new(index: Index, budget: usize) -> Store {
        Store {
            index,
            episodes: Cache::new(budget),
            image_group: None,
        }
    }

    pub fn episode(&mut self, i: usize) -> Result<Arc<EpisodeData>, StageError> {
        if let Some(d) = self.episodes.get(&i) {
            return Ok(d);
        }
        let e = &self.index.episodes[i];
        let path = &self.index.files[e.shard].0;
        let bad =
            |why: String| StageError::bad_input(path, None, format!("episode `{}`: {why}", e.id));
        let rows = rows_range(path, e.first_row, e.frames).map_err(bad)?;
        let mut d = EpisodeData {
            state_norm: Vec::with_capacity(rows.len()),
            action_norm: Vec::with_capacity(rows.len()),
            image: Vec::with_capacity(rows.len()),
            variants: Vec::with_capacity(rows.len()),
        };
        for (k, row) in rows.iter().enumerate() {
            let at = |what: &str| format!("frame {k} {what}");
            if row.get_string(0).map_err(|x| bad(x.to_string()))? != &e.id {
                return Err(bad(format!(
                    "row {} is not this episode's",
                    e.first_row + k as u64
                )));
            }
            d.state_norm
                .push(vec54(row, STATE_NORM, &at("state_norm")).map_err(bad)?);
            d.action_norm
                .push(vec54(row, ACTION_NORM, &at("action_norm")).map_err(bad)?);
            d.image.push(row.get_int(IMAGE).ok());
            d.variants
                .push(row.get_int(VARIANTS).map_err(|x| bad(x.to_string()))?);
        }
        let d = Arc::new(d);
        let bytes = d.bytes();
        self.episodes.insert(i, d.clone(), bytes);
        Ok(d)
    }

    /// The (left, right) JPEG bytes of row `row` of shard `shard`'s image table. The row
    /// group holding it stays decoded until another is needed: neighbouring rows (one
    /// image's variants, an episode's frames) cost no further reads.
    pub fn image(&mut self, shard: usize, row: i32) -> Result<ImageRow, StageError> {
        let path = &self.index.files[shard].1;
        let bad = |why: String| StageError::bad_input(path, None, why);
        let row = u64::try_from(row).map_err(|_| bad(format!("image row {row}")))?;
        let hit = self.image_group.as_ref().is_some_and(|(s, first, rows)| {
            *s == shard && (*first..*first + rows.len() as u64).contains(&row)
        });
        if !hit {
            let (first, rows) = row_group_of(path, row).map_err(bad)?;
            self.image_group = Some((shard, first, rows));
        }
        let (_, first, rows) = self.image_group.as_ref().expect("just set");
        let r = &rows[(row - first) as usize];
        let left = r
            .get_bytes(3)
            .map_err(|e| bad(e.to_string()))?
            .data()
            .to_vec();
        let right = r.get_bytes(4).ok().map(|b| b.data().to_vec());
        let int = |i: usize, what: &str| {
            r.get_int(i)
                .map_err(|e| bad(format!("image row {row}: `{what}`: {e}")))
        };
        Ok(ImageRow {
            source_image: int(1, "source_image")?,
            variant: int(2, "variant")?,
            left,
            right,
        })
    }
}
