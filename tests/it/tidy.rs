//! Repository rules checked as tests.

use crate::support::repo_root;

/// Every crate of the workspace, by folder name (= package name).
fn crates() -> Vec<String> {
    let root = repo_root();
    let mut out = vec!["pipeline".to_string(), "tests".to_string()];
    let mut stages: Vec<String> = std::fs::read_dir(root.join("stages"))
        .unwrap()
        .flatten()
        .filter(|e| e.path().join("Cargo.toml").is_file())
        .map(|e| e.file_name().to_string_lossy().to_string())
        .collect();
    stages.sort();
    out.extend(stages);
    out
}

/// Crates the code map of ARCHITECTURE.md does not name (as `` `name/` ``).
fn missing_from_code_map(architecture: &str, crates: &[String]) -> Vec<String> {
    let map = architecture
        .split("## Code map")
        .nth(1)
        .map(|s| s.split("\n## ").next().unwrap_or(""))
        .unwrap_or("");
    crates
        .iter()
        .filter(|c| !map.contains(&format!("`{c}/`")) && !map.contains(&format!("`stages/{c}/`")))
        .cloned()
        .collect()
}

#[test]
fn architecture_md_names_every_crate() {
    let text = std::fs::read_to_string(repo_root().join("ARCHITECTURE.md")).unwrap();
    let missing = missing_from_code_map(&text, &crates());
    assert!(
        missing.is_empty(),
        "ARCHITECTURE.md's code map lacks: {missing:?}"
    );
    // The check itself fails on a crate it does not know about.
    let mut more = crates();
    more.push("no-such-crate".into());
    assert_eq!(
        missing_from_code_map(&text, &more),
        vec!["no-such-crate".to_string()]
    );
    for section in ["## Bird's-eye view", "## Code map", "## Invariants"] {
        assert!(text.contains(section), "ARCHITECTURE.md lacks {section}");
    }
}

#[test]
fn every_crate_uses_the_workspace_lints_and_edition() {
    let root = repo_root();
    for c in crates() {
        let dir = if c == "pipeline" || c == "tests" {
            root.join(&c)
        } else {
            root.join("stages").join(&c)
        };
        let toml = std::fs::read_to_string(dir.join("Cargo.toml")).unwrap();
        assert!(
            toml.contains("[lints]\nworkspace = true"),
            "{c}: no workspace lints"
        );
        assert!(
            toml.contains("edition.workspace = true"),
            "{c}: not on the workspace edition"
        );
        assert!(
            toml.contains(&format!("name = \"{c}\"")),
            "{c}: folder and package differ"
        );
    }
    let ws = std::fs::read_to_string(root.join("Cargo.toml")).unwrap();
    assert!(ws.contains("edition = \"2024\""));
}

#[test]
fn the_shared_library_stays_light() {
    let toml = std::fs::read_to_string(repo_root().join("stages/hp-core/Cargo.toml")).unwrap();
    for heavy in ["polars", "rerun", "candle", "hdf5", "re_sdk", "tokio"] {
        assert!(!toml.contains(heavy), "hp-core must not depend on {heavy}");
    }
}

#[test]
fn readme_test_command_is_what_ci_runs() {
    let root = repo_root();
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    let ci = std::fs::read_to_string(root.join(".ci/run")).unwrap();
    assert!(readme.contains("bash scripts/test.sh"));
    assert!(ci.contains("bash scripts/test.sh"));
}
