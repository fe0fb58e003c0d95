//! Robot log containers and schema-driven message decoding.
//!
//! Reads, streaming and without ROS installed:
//! - MCAP files (any profile; chunks uncompressed, zstd or lz4),
//! - ROS 2 bag folders (`metadata.yaml` + MCAP or sqlite3 `.db3` files),
//! - ROS 1 bags (format 2.0; chunks none, bz2 or lz4).
//!
//! Messages are decoded by the definition the file carries ([`msgdef`], [`decode`]); when a
//! file carries none (or one that does not match its data), a bundled standard definition
//! is used and the [`ReadReport`] says so. A damaged file yields every message that is still
//! readable; the report says what was lost and where.

pub mod bag1;
pub mod bag2;
pub mod builtin;
pub mod decode;
pub mod mcapcheck;
pub mod mcapfile;
pub mod msgdef;
pub mod typed;
pub mod value;
pub mod write;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

pub use msgdef::{Dialect, Registry};
pub use value::Value;

#[derive(Debug, thiserror::Error)]
pub enum LogError {
    #[error("{path}: {reason}")]
    Container { path: PathBuf, reason: String },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("message definition of `{msgtype}`: {reason}")]
    Schema { msgtype: String, reason: String },
    #[error("decoding `{msgtype}`: {reason}")]
    Decode { msgtype: String, reason: String },
}

impl LogError {
    pub(crate) fn container(path: &Path, reason: impl Into<String>) -> Self {
        LogError::Container {
            path: path.to_path_buf(),
            reason: reason.into(),
        }
    }

    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        LogError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// How the messages of a connection are serialised.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum MsgEncoding {
    Cdr,
    Ros1,
    /// Anything else (JSON, protobuf, …): passed through, not decoded here.
    Other,
}

/// A topic as the file declares it (an MCAP channel, a ROS 1 connection, a `.db3` topic).
#[derive(Clone, Debug, Serialize)]
pub struct Connection {
    pub id: u32,
    pub topic: String,
    /// `pkg/msg/Type` as ROS 2 prints it.
    pub msgtype: String,
    pub encoding: MsgEncoding,
    /// The definition text the file carries, if any.
    #[serde(skip)]
    pub definition: Option<String>,
}

/// One message, borrowed for the duration of the callback.
#[derive(Clone, Copy, Debug)]
pub struct RawMessage<'a> {
    pub conn: u32,
    pub log_time_ns: u64,
    pub data: &'a [u8],
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct TopicStats {
    pub msgtype: String,
    pub count: u64,
    pub first_log_time_ns: Option<u64>,
    pub last_log_time_ns: Option<u64>,
    /// What the file's own index or metadata says it holds, when it says.
    pub expected: Option<u64>,
}

impl TopicStats {
    /// Mean message rate over the topic's span (`mcap info`'s "Hz").
    pub fn rate_hz(&self) -> Option<f64> {
        match (self.first_log_time_ns, self.last_log_time_ns) {
            (Some(a), Some(b)) if b > a && self.count > 1 => {
                Some((self.count - 1) as f64 / ((b - a) as f64 * 1e-9))
            }
            _ => None,
        }
    }
}

/// What reading a log found: `mcap info` plus `mcap doctor`, for any container.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ReadReport {
    pub format: String,
    pub files: Vec<String>,
    pub messages: u64,
    /// By topic name (sorted).
    pub topics: BTreeMap<String, TopicStats>,
    /// Damage and inconsistencies, each naming the file and the byte or record.
    pub problems: Vec<String>,
    /// Messages the file's index or metadata promised but that could not be read.
    pub lost_messages: Option<u64>,
    /// True when reading stopped before the end of a file.
    pub truncated: bool,
    /// Chunks the file's header promises (ROS 1 bags) and chunks read whole.
    pub chunks_expected: Option<u64>,
    pub chunks_read: u64,
    pub start_ns: Option<u64>,
    pub end_ns: Option<u64>,
}

impl ReadReport {
    pub(crate) fn record(&mut self, conn: &Connection, t_ns: u64) {
        self.messages += 1;
        let s = self.topics.entry(conn.topic.clone()).or_default();
        if s.msgtype.is_empty() {
            s.msgtype = conn.msgtype.clone();
        }
        s.count += 1;
        s.first_log_time_ns = Some(s.first_log_time_ns.map_or(t_ns, |f| f.min(t_ns)));
        s.last_log_time_ns = Some(s.last_log_time_ns.map_or(t_ns, |l| l.max(t_ns)));
        self.start_ns = Some(self.start_ns.map_or(t_ns, |f| f.min(t_ns)));
        self.end_ns = Some(self.end_ns.map_or(t_ns, |l| l.max(t_ns)));
    }

    pub(crate) fn declare(&mut self, conn: &Connection) {
        let s = self.topics.entry(conn.topic.clone()).or_default();
        if s.msgtype.is_empty() {
            s.msgtype = conn.msgtype.clone();
        }
    }

    /// Fill `lost_messages` from the per-topic expectations.
    pub(crate) fn settle_expectations(&mut self) {
        let mut lost = 0u64;
        let mut any = false;
        for (topic, s) in &self.topics {
            if let Some(e) = s.expected {
                any = true;
                if e > s.count {
                    lost += e - s.count;
                    self.problems.push(format!(
                        "topic {topic}: {} of {e} messages readable ({} lost)",
                        s.count,
                        e - s.count
                    ));
                }
            }
        }
        if any {
            self.lost_messages = Some(lost);
        }
    }
}

/// What a callback tells the reader.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Flow {
    Continue,
    Stop,
}

/// The container kinds [`read`] understands.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    Mcap,
    Ros2Bag,
    Sqlite3,
    Ros1Bag,
}

/// Decide the container of `path` by its content (folders: by `metadata.yaml`).
pub fn sniff(path: &Path) -> Result<Format, LogError> {
    if path.is_dir() {
        if path.join("metadata.yaml").is_file() {
            return Ok(Format::Ros2Bag);
        }
        return Err(LogError::container(
            path,
            "a folder without metadata.yaml is not a ROS 2 bag",
        ));
    }
    use std::io::Read;
    let mut head = [0u8; 16];
    let mut f = std::fs::File::open(path).map_err(|e| LogError::io(path, e))?;
    let n = f.read(&mut head).map_err(|e| LogError::io(path, e))?;
    let head = &head[..n];
    if head.starts_with(b"\x89MCAP") {
        Ok(Format::Mcap)
    } else if head.starts_with(b"#ROSBAG V2.0") {
        Ok(Format::Ros1Bag)
    } else if head.starts_with(b"SQLite format 3\0") {
        Ok(Format::Sqlite3)
    } else if head.starts_with(b"#ROSBAG") {
        Err(LogError::container(
            path,
            "ROS 1 bag of a version other than 2.0",
        ))
    } else if n == 0 {
        Err(LogError::container(path, "empty file"))
    } else {
        Err(LogError::container(
            path,
            "not an MCAP file, ROS 1 bag, or sqlite3 database (unknown magic bytes)",
        ))
    }
}

/// Stream every readable message of the log at `path` (file or ROS 2 bag folder), in file
/// order, to `on_message`. `on_connection` sees each connection before its first message.
/// Damage is reported in the returned report, not as an error; errors mean nothing could
/// be read (unknown format, unreadable file).
pub fn read(
    path: &Path,
    on_connection: &mut dyn FnMut(&Connection),
    on_message: &mut dyn FnMut(&Connection, RawMessage<'_>) -> Flow,
) -> Result<ReadReport, LogError> {
    match sniff(path)? {
        Format::Mcap => mcapfile::read(path, on_connection, on_message),
        Format::Ros2Bag => bag2::read_folder(path, on_connection, on_message),
        Format::Sqlite3 => bag2::read_db3(path, None, on_connection, on_message),
        Format::Ros1Bag => bag1::read(path, on_connection, on_message),
    }
}

/// Decodes the messages of one connection, choosing the definition once.
pub struct Decoder {
    file_reg: Option<Result<Registry, LogError>>,
    bundled: Option<Registry>,
    /// Set after the file's definition failed on real data and the bundled one worked.
    use_bundled: bool,
    pub notes: Vec<String>,
}

impl Decoder {
    pub fn new(conn: &Connection) -> Decoder {
        let dialect = match conn.encoding {
            MsgEncoding::Ros1 => Dialect::Ros1,
            _ => Dialect::Ros2,
        };
        let fallback = |n: &str| builtin::definition(n, dialect);
        let file_reg = conn
            .definition
            .as_deref()
            .map(|t| Registry::parse(&conn.msgtype, t, dialect, Some(&fallback)));
        let bundled = builtin::registry(&conn.msgtype, dialect);
        let mut notes = Vec::new();
        if file_reg.is_none() {
            notes.push(format!(
                "{}: the file carries no definition of {}; {}",
                conn.topic,
                conn.msgtype,
                if bundled.is_some() {
                    "using the bundled standard definition"
                } else {
                    "no bundled definition either, messages cannot be decoded"
                }
            ));
        }
        Decoder {
            use_bundled: file_reg.is_none(),
            file_reg,
            bundled,
            notes,
        }
    }

    /// The definition in use (for constants and field lists).
    pub fn registry(&self) -> Option<&Registry> {
        if self.use_bundled {
            self.bundled.as_ref()
        } else {
            self.file_reg.as_ref().and_then(|r| r.as_ref().ok())
        }
    }

    pub fn decode(&mut self, topic: &str, data: &[u8]) -> Result<Value, LogError> {
        if !self.use_bundled {
            let first = match &self.file_reg {
                Some(Ok(reg)) => decode::decode(reg, data),
                Some(Err(e)) => Err(LogError::Schema {
                    msgtype: String::new(),
                    reason: e.to_string(),
                }),
                None => unreachable!("use_bundled is set when the file has no definition"),
            };
            match first {
                Ok(v) => return Ok(v),
                Err(e) => {
                    let Some(b) = &self.bundled else {
                        return Err(e);
                    };
                    let v = decode::decode(b, data).map_err(|_| e.clone_msg())?;
                    self.notes.push(format!(
                        "{topic}: the file's definition does not fit its data ({e}); the bundled standard definition does and is used"
                    ));
                    self.use_bundled = true;
                    return Ok(v);
                }
            }
        }
        match &self.bundled {
            Some(b) => decode::decode(b, data),
            None => Err(LogError::Schema {
                msgtype: topic.to_string(),
                reason: "no definition in the file and none bundled".into(),
            }),
        }
    }
}

impl LogError {
    fn clone_msg(&self) -> LogError {
        match self {
            LogError::Decode { msgtype, reason } => LogError::Decode {
                msgtype: msgtype.clone(),
                reason: reason.clone(),
            },
            LogError::Schema { msgtype, reason } => LogError::Schema {
                msgtype: msgtype.clone(),
                reason: reason.clone(),
            },
            other => LogError::Decode {
                msgtype: String::new(),
                reason: other.to_string(),
            },
        }
    }
}
