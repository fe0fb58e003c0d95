//! ROS 2 bag folders: `metadata.yaml` and its storage files (MCAP or sqlite3 `.db3`).
//! The metadata's per-topic message counts are what the files are checked against.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rusqlite::OpenFlags;
use yaml_rust2::{Yaml, YamlLoader};

use crate::msgdef::{normalise_type_name, ros2_type_name};
use crate::{Connection, Flow, LogError, MsgEncoding, RawMessage, ReadReport, mcapfile};

/// What `metadata.yaml` says about a bag.
#[derive(Clone, Debug, Default)]
pub struct BagMetadata {
    pub version: i64,
    pub storage_identifier: String,
    pub relative_file_paths: Vec<String>,
    pub message_count: Option<u64>,
    /// topic → (type, serialization format, message count).
    pub topics: BTreeMap<String, (String, String, u64)>,
    pub compression_mode: String,
    pub compression_format: String,
}

pub fn read_metadata(path: &Path) -> Result<BagMetadata, LogError> {
    let text = std::fs::read_to_string(path).map_err(|e| LogError::io(path, e))?;
    let docs = YamlLoader::load_from_str(&text)
        .map_err(|e| LogError::container(path, format!("not YAML: {e}")))?;
    let info = docs
        .first()
        .map(|d| &d["rosbag2_bagfile_information"])
        .filter(|y| !y.is_badvalue())
        .ok_or_else(|| LogError::container(path, "no `rosbag2_bagfile_information` key"))?;
    let str_of = |y: &Yaml| y.as_str().map(str::to_string).unwrap_or_default();
    let mut meta = BagMetadata {
        version: info["version"].as_i64().unwrap_or(0),
        storage_identifier: str_of(&info["storage_identifier"]),
        message_count: info["message_count"].as_i64().map(|n| n.max(0) as u64),
        compression_mode: str_of(&info["compression_mode"]),
        compression_format: str_of(&info["compression_format"]),
        ..Default::default()
    };
    if let Some(files) = info["relative_file_paths"].as_vec() {
        meta.relative_file_paths = files
            .iter()
            .filter_map(|f| f.as_str())
            .map(str::to_string)
            .collect();
    }
    if meta.relative_file_paths.is_empty() {
        return Err(LogError::container(path, "`relative_file_paths` is empty"));
    }
    // Files stay inside the bag folder (the content digest covers only the folder): no
    // absolute paths, no `..`.
    for (i, f) in meta.relative_file_paths.iter().enumerate() {
        use std::path::Component;
        let inside = Path::new(f)
            .components()
            .all(|c| matches!(c, Component::Normal(_) | Component::CurDir))
            && Path::new(f)
                .components()
                .any(|c| matches!(c, Component::Normal(_)));
        if !inside {
            return Err(LogError::container(
                path,
                format!(
                    "relative_file_paths[{i}] `{f}` leaves the bag folder (absolute, empty or with `..`)"
                ),
            ));
        }
    }
    if let Some(topics) = info["topics_with_message_count"].as_vec() {
        for t in topics {
            let m = &t["topic_metadata"];
            let name = str_of(&m["name"]);
            if name.is_empty() {
                return Err(LogError::container(path, "a topic without a name"));
            }
            meta.topics.insert(
                name,
                (
                    str_of(&m["type"]),
                    str_of(&m["serialization_format"]),
                    t["message_count"].as_i64().unwrap_or(0).max(0) as u64,
                ),
            );
        }
    }
    Ok(meta)
}

/// Read a bag folder: every storage file in order, checked against the metadata.
pub fn read_folder(
    dir: &Path,
    on_connection: &mut dyn FnMut(&Connection),
    on_message: &mut dyn FnMut(&Connection, RawMessage<'_>) -> Flow,
) -> Result<ReadReport, LogError> {
    let meta_path = dir.join("metadata.yaml");
    let meta = read_metadata(&meta_path)?;
    if !meta.compression_mode.is_empty() && meta.compression_mode != "NONE" {
        return Err(LogError::container(
            &meta_path,
            format!(
                "compressed bags ({} {}) are not supported; decompress with `ros2 bag convert` first",
                meta.compression_mode, meta.compression_format
            ),
        ));
    }
    let mut report = ReadReport {
        format: format!("rosbag2/{}", meta.storage_identifier),
        ..Default::default()
    };
    for (topic, (ty, _, n)) in &meta.topics {
        let s = report.topics.entry(topic.clone()).or_default();
        s.msgtype = ros2_type_name(ty);
        s.expected = Some(*n);
    }
    for (i, rel) in meta.relative_file_paths.iter().enumerate() {
        let file = dir.join(rel);
        report.files.push(file.display().to_string());
        if !file.is_file() {
            report.truncated = true;
            report.problems.push(format!(
                "{}: listed in metadata.yaml but missing",
                file.display()
            ));
            continue;
        }
        let id_base = (i as u32) << 16;
        match meta.storage_identifier.as_str() {
            "mcap" => {
                mcapfile::stream(&file, id_base, &mut report, on_connection, on_message)?;
            }
            "sqlite3" => stream_db3(
                &file,
                id_base,
                Some(&meta),
                &mut report,
                on_connection,
                on_message,
            )?,
            other => {
                return Err(LogError::container(
                    &meta_path,
                    format!("storage `{other}` is not supported (mcap, sqlite3)"),
                ));
            }
        }
    }
    report.settle_expectations();
    Ok(report)
}

/// Read a lone `.db3` file (no metadata: nothing to check counts against).
pub fn read_db3(
    path: &Path,
    meta: Option<&BagMetadata>,
    on_connection: &mut dyn FnMut(&Connection),
    on_message: &mut dyn FnMut(&Connection, RawMessage<'_>) -> Flow,
) -> Result<ReadReport, LogError> {
    let mut report = ReadReport {
        format: "rosbag2/sqlite3".into(),
        files: vec![path.display().to_string()],
        ..Default::default()
    };
    stream_db3(path, 0, meta, &mut report, on_connection, on_message)?;
    report.settle_expectations();
    Ok(report)
}

fn sql_err(path: &Path, what: &str, e: rusqlite::Error) -> String {
    format!("{}: {what}: {e}", path.display())
}

fn stream_db3(
    path: &Path,
    id_base: u32,
    meta: Option<&BagMetadata>,
    report: &mut ReadReport,
    on_connection: &mut dyn FnMut(&Connection),
    on_message: &mut dyn FnMut(&Connection, RawMessage<'_>) -> Flow,
) -> Result<(), LogError> {
    let db = rusqlite::Connection::open_with_flags(
        path,
        OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
    )
    .map_err(|e| LogError::container(path, format!("not a readable sqlite3 database: {e}")))?;
    let tables: Vec<String> = match db
        .prepare("SELECT name FROM sqlite_master WHERE type = 'table'")
        .and_then(|mut s| s.query_map([], |r| r.get::<_, String>(0))?.collect())
    {
        Ok(t) => t,
        Err(e) => {
            return Err(LogError::container(
                path,
                format!("not a readable sqlite3 database: {e}"),
            ));
        }
    };
    for need in ["topics", "messages"] {
        if !tables.iter().any(|t| t == need) {
            return Err(LogError::container(
                path,
                format!("no `{need}` table: not a rosbag2 sqlite3 file"),
            ));
        }
    }
    // Definitions by type, when this rosbag2 version stores them.
    let mut defs: BTreeMap<String, String> = BTreeMap::new();
    if tables.iter().any(|t| t == "message_definitions") {
        let rows: Result<Vec<(String, String, String)>, _> = db
            .prepare(
                "SELECT topic_type, encoding, encoded_message_definition FROM message_definitions",
            )
            .and_then(|mut s| {
                s.query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))?
                    .collect()
            });
        match rows {
            Ok(rows) => {
                for (ty, enc, text) in rows {
                    if enc == "ros2msg" {
                        defs.insert(normalise_type_name(&ty), text);
                    }
                }
            }
            Err(e) => report
                .problems
                .push(sql_err(path, "message_definitions", e)),
        }
    }
    let topics: Vec<(i64, String, String, String)> = db
        .prepare("SELECT id, name, type, serialization_format FROM topics ORDER BY id")
        .and_then(|mut s| {
            s.query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?)))?
                .collect()
        })
        .map_err(|e| LogError::container(path, format!("topics table: {e}")))?;
    let mut conns: BTreeMap<i64, Connection> = BTreeMap::new();
    for (id, name, ty, fmt) in topics {
        let conn = Connection {
            id: id_base + (id as u32 & 0xffff),
            topic: name,
            msgtype: ros2_type_name(&ty),
            encoding: if fmt == "cdr" {
                MsgEncoding::Cdr
            } else {
                MsgEncoding::Other
            },
            definition: defs.get(&normalise_type_name(&ty)).cloned(),
        };
        if let Some(m) = meta
            && let Some((mty, _, _)) = m.topics.get(&conn.topic)
            && normalise_type_name(mty) != normalise_type_name(&ty)
        {
            report.problems.push(format!(
                "{}: topic {} is {} here but {} in metadata.yaml",
                path.display(),
                conn.topic,
                ty,
                mty
            ));
        }
        report.declare(&conn);
        on_connection(&conn);
        conns.insert(id, conn);
    }
    let mut stmt = db
        .prepare("SELECT topic_id, timestamp, data FROM messages ORDER BY timestamp, id")
        .map_err(|e| LogError::container(path, format!("messages table: {e}")))?;
    let mut rows = match stmt.query([]) {
        Ok(r) => r,
        Err(e) => {
            report.truncated = true;
            report.problems.push(sql_err(path, "messages", e));
            return Ok(());
        }
    };
    let mut orphans = 0u64;
    loop {
        let row = match rows.next() {
            Ok(Some(row)) => row,
            Ok(None) => break,
            Err(e) => {
                report.truncated = true;
                report
                    .problems
                    .push(sql_err(path, "reading stopped in the messages table", e));
                break;
            }
        };
        let parsed: Result<(i64, i64, &[u8]), rusqlite::Error> = (|| {
            Ok((
                row.get(0)?,
                row.get(1)?,
                row.get_ref(2)?.as_blob().map_err(rusqlite::Error::from)?,
            ))
        })();
        let (topic_id, t, data) = match parsed {
            Ok(p) => p,
            Err(e) => {
                report.problems.push(sql_err(path, "a message row", e));
                continue;
            }
        };
        let Some(conn) = conns.get(&topic_id) else {
            orphans += 1;
            continue;
        };
        let t = t.max(0) as u64;
        report.record(conn, t);
        if on_message(
            conn,
            RawMessage {
                conn: conn.id,
                log_time_ns: t,
                data,
            },
        ) == Flow::Stop
        {
            return Ok(());
        }
    }
    if orphans > 0 {
        report.problems.push(format!(
            "{}: {orphans} messages refer to topics that are not in the topics table (skipped)",
            path.display()
        ));
    }
    Ok(())
}

/// The storage files a bag folder lists (for hashing and for tests).
pub fn storage_files(dir: &Path) -> Result<Vec<PathBuf>, LogError> {
    let meta = read_metadata(&dir.join("metadata.yaml"))?;
    Ok(meta
        .relative_file_paths
        .iter()
        .map(|p| dir.join(p))
        .collect())
}
