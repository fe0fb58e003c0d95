//! Schema ids of the on-disk artifacts of the stage protocol.
//!
//! An id is `name/major`. Readers accept their own major version and reject a newer one
//! with a clear error; the files that describe each id live in `schemas/` at the
//! repository root (`schemas/<name>.v<major>.schema.json`).

/// The job file `pipeline` writes for one stage execution.
pub const JOB: &str = "hp.job/2";
/// Many job files of one map stage for one process (`run --batch`), and the results
/// lines it appends (`$defs/result`).
pub const JOB_BATCH: &str = "hp.job-batch/2";
/// What `<stage> describe` prints.
pub const STAGE_DESCRIPTION: &str = "hp.stage-description/1";
/// The structured report a stage writes next to its outputs.
pub const STAGE_REPORT: &str = "hp.stage-report/1";
/// The lock file in the build root.
pub const LOCK: &str = "hp.lock/1";
/// The run report `pipeline run` writes.
pub const RUN_REPORT: &str = "hp.run-report/1";
/// A cached execution record (`.hp/runs/<key>.json`).
pub const RUN_RECORD: &str = "hp.run-record/1";
/// The TOML manifest format.
pub const MANIFEST: &str = "hp.manifest/1";

/// The 54-D unified space (`schemas/hp.unified-space.v1.json`).
pub const UNIFIED_SPACE: &str = "hp.unified-space/1";

/// Every protocol schema id, for the tests that keep `schemas/` in step with the code.
pub const ALL: &[&str] = &[
    JOB,
    JOB_BATCH,
    STAGE_DESCRIPTION,
    STAGE_REPORT,
    LOCK,
    RUN_REPORT,
    RUN_RECORD,
    MANIFEST,
];

/// Split `name/major` into its parts.
pub fn parse_id(id: &str) -> Option<(&str, u32)> {
    let (name, major) = id.rsplit_once('/')?;
    if name.is_empty()
        || !name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "._-".contains(c))
    {
        return None;
    }
    Some((name, major.parse().ok()?))
}

/// Check that `found` is readable by a reader of `expected` (same name, same major).
pub fn check_compatible(expected: &str, found: &str) -> Result<(), String> {
    let (en, em) = parse_id(expected).ok_or_else(|| format!("bad schema id `{expected}`"))?;
    let (fnm, fm) = parse_id(found).ok_or_else(|| format!("bad schema id `{found}`"))?;
    if en != fnm {
        return Err(format!("expected schema `{expected}`, found `{found}`"));
    }
    if fm > em {
        return Err(format!(
            "`{found}` is newer than this reader understands (`{expected}`); upgrade the tool"
        ));
    }
    if fm < em {
        return Err(format!(
            "`{found}` is an older major version than `{expected}` and has no reader here"
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_parse_and_compare() {
        assert_eq!(parse_id("hp.job/1"), Some(("hp.job", 1)));
        assert_eq!(parse_id("nojob"), None);
        assert_eq!(parse_id("a b/1"), None);
        assert!(check_compatible("hp.job/1", "hp.job/1").is_ok());
        assert!(
            check_compatible("hp.job/1", "hp.job/2")
                .unwrap_err()
                .contains("newer")
        );
        assert!(check_compatible("hp.job/1", "hp.lock/1").is_err());
    }
}
