//! Repository rules checked as tests: the crate layering, the workspace conventions,
//! and that the docs name what exists.

use std::collections::BTreeMap;
use std::path::PathBuf;

use crate::support::repo_root;

/// What a crate is, by the folder it lives in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Role {
    /// `libs/*`: a library (`src/lib.rs`), used by stages and other libraries.
    Library,
    /// `stages/*`: one stage binary (or tool, `synth`, `kin`); never imported.
    Stage,
    /// `pipeline/`: the orchestrator binary.
    Orchestrator,
    /// `tests/`: the integration-test binary and its two tiny test stages.
    Tests,
}

#[derive(Clone, Debug)]
struct Crate {
    name: String,
    dir: PathBuf,
    role: Role,
    /// Every dependency (normal, dev, build) by package name.
    deps: Vec<String>,
    toml: String,
}

fn dep_names(table: Option<&toml::Value>) -> Vec<String> {
    let Some(t) = table.and_then(toml::Value::as_table) else {
        return Vec::new();
    };
    t.iter()
        .map(|(k, v)| {
            v.get("package")
                .and_then(toml::Value::as_str)
                .unwrap_or(k)
                .to_string()
        })
        .collect()
}

/// Every crate of the workspace: `pipeline`, `tests`, `libs/*`, `stages/*`.
fn crates() -> Vec<Crate> {
    let root = repo_root();
    let mut dirs = vec![
        (root.join("pipeline"), Role::Orchestrator),
        (root.join("tests"), Role::Tests),
    ];
    for (folder, role) in [("libs", Role::Library), ("stages", Role::Stage)] {
        let mut sub: Vec<PathBuf> = std::fs::read_dir(root.join(folder))
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.join("Cargo.toml").is_file())
            .collect();
        sub.sort();
        dirs.extend(sub.into_iter().map(|d| (d, role)));
    }
    dirs.into_iter()
        .map(|(dir, role)| {
            let text = std::fs::read_to_string(dir.join("Cargo.toml")).unwrap();
            let v: toml::Value = toml::from_str(&text).unwrap();
            let mut deps = Vec::new();
            for key in ["dependencies", "dev-dependencies", "build-dependencies"] {
                deps.extend(dep_names(v.get(key)));
            }
            Crate {
                name: v["package"]["name"].as_str().unwrap().to_string(),
                dir,
                role,
                deps,
                toml: text,
            }
        })
        .collect()
}

/// Every dependency that breaks the layering, named: a stage (or the orchestrator, or
/// the tests) depends only on libraries; a library never on a stage or the orchestrator.
fn layering_violations(crates: &[Crate]) -> Vec<String> {
    let role: BTreeMap<&str, Role> = crates.iter().map(|c| (c.name.as_str(), c.role)).collect();
    let mut out = Vec::new();
    for c in crates {
        for d in &c.deps {
            let Some(&target) = role.get(d.as_str()) else {
                continue; // not a workspace crate
            };
            if target != Role::Library {
                out.push(format!(
                    "{:?} `{}` depends on {:?} `{d}`: only libraries (libs/) may be depended on",
                    c.role, c.name, target
                ));
            }
        }
    }
    out
}

#[test]
fn stages_depend_only_on_libraries() {
    let all = crates();
    let bad = layering_violations(&all);
    assert!(bad.is_empty(), "layering:\n{}", bad.join("\n"));

    // The rule bites: a stage importing another stage (the old `visualize` -> `augment`)
    // is named, and so are a library importing a stage and the tests importing one.
    let mut broken = all.clone();
    let find = |cs: &mut Vec<Crate>, n: &str| cs.iter().position(|c| c.name == n).unwrap();
    let v = find(&mut broken, "visualize");
    broken[v].deps.push("augment".into());
    let l = find(&mut broken, "hp-episode");
    broken[l].deps.push("shard".into());
    let t = find(&mut broken, "tests");
    broken[t].deps.push("encode".into());
    assert_eq!(
        layering_violations(&broken),
        vec![
            "Tests `tests` depends on Stage `encode`: only libraries (libs/) may be depended on"
                .to_string(),
            "Library `hp-episode` depends on Stage `shard`: only libraries (libs/) may be depended on"
                .to_string(),
            "Stage `visualize` depends on Stage `augment`: only libraries (libs/) may be depended on"
                .to_string(),
        ]
    );
}

#[test]
fn libraries_and_stages_are_what_their_folder_says() {
    for c in crates() {
        let (lib, main) = (
            c.dir.join("src/lib.rs").is_file(),
            c.dir.join("src/main.rs").is_file(),
        );
        match c.role {
            Role::Library => assert!(lib && !main, "{}: a library has src/lib.rs only", c.name),
            Role::Stage | Role::Orchestrator => {
                assert!(
                    main && !lib,
                    "{}: a binary crate has src/main.rs only",
                    c.name
                )
            }
            Role::Tests => {}
        }
        assert_eq!(
            c.dir.file_name().unwrap().to_string_lossy(),
            c.name,
            "folder = package"
        );
    }
}

/// Crates the code map of ARCHITECTURE.md does not name (as `` `libs/name/` `` etc.).
fn missing_from_code_map(architecture: &str, crates: &[Crate]) -> Vec<String> {
    let map = architecture
        .split("## Code map")
        .nth(1)
        .map(|s| s.split("\n## ").next().unwrap_or(""))
        .unwrap_or("");
    let root = repo_root();
    crates
        .iter()
        .filter(|c| {
            let rel = c.dir.strip_prefix(&root).unwrap().display().to_string();
            !map.contains(&format!("`{rel}/`"))
        })
        .map(|c| c.name.clone())
        .collect()
}

#[test]
fn architecture_md_names_every_crate() {
    let text = std::fs::read_to_string(repo_root().join("ARCHITECTURE.md")).unwrap();
    let all = crates();
    let missing = missing_from_code_map(&text, &all);
    assert!(
        missing.is_empty(),
        "ARCHITECTURE.md's code map lacks: {missing:?}"
    );
    // The check itself fails on a crate it does not know about.
    let mut more = all.clone();
    more.push(Crate {
        name: "no-such-crate".into(),
        dir: repo_root().join("stages/no-such-crate"),
        role: Role::Stage,
        deps: vec![],
        toml: String::new(),
    });
    assert_eq!(
        missing_from_code_map(&text, &more),
        vec!["no-such-crate".to_string()]
    );
    for section in [
        "## Bird's-eye view",
        "## Code map",
        "## Invariants",
        "## Layering",
        "## Adding a stage",
    ] {
        assert!(text.contains(section), "ARCHITECTURE.md lacks {section}");
    }
}

#[test]
fn every_crate_uses_the_workspace_lints_and_edition() {
    for c in crates() {
        assert!(
            c.toml.contains("[lints]\nworkspace = true"),
            "{}: no workspace lints",
            c.name
        );
        assert!(
            c.toml.contains("edition.workspace = true"),
            "{}: not on the workspace edition",
            c.name
        );
    }
    let ws = std::fs::read_to_string(repo_root().join("Cargo.toml")).unwrap();
    assert!(ws.contains("edition = \"2024\""));
}

/// Heavy dependencies stay in the crates that need them.
#[test]
fn heavy_dependencies_stay_where_they_are_needed() {
    let allowed: &[(&str, &[&str])] = &[
        (
            "candle-core",
            &["hp-dinov2", "hp-policy", "encode", "train", "evaluate"],
        ),
        ("candle-nn", &["hp-dinov2"]),
        ("rerun", &["visualize"]),
        ("re_sdk", &["visualize"]),
        ("re_sdk_types", &["visualize"]),
        (
            "hdf5-metno",
            &[
                "hp-capture",
                "ingest-human",
                "ingest-robot",
                "export-ph2d",
                "synth",
                "tests",
            ],
        ),
        ("polars", &[]),
        ("tokio", &[]),
    ];
    for c in crates() {
        for (dep, who) in allowed {
            if c.deps.iter().any(|d| d == dep) {
                assert!(
                    who.contains(&c.name.as_str()),
                    "{} must not depend on {dep}",
                    c.name
                );
            }
        }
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

/// Each package's feature sets in `cargo tree` of the workspace, with or without the
/// dev-dependencies: package (name and version) → the feature lists it is built with.
fn feature_sets(edges: &str) -> BTreeMap<String, std::collections::BTreeSet<String>> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = std::process::Command::new(cargo)
        .current_dir(repo_root())
        .args([
            "tree",
            "--workspace",
            "--locked",
            "--offline",
            "--prefix",
            "none",
        ])
        .args(["-e", edges, "-f", "{p}|{f}"])
        .output()
        .expect("cargo tree runs");
    assert!(
        out.status.success(),
        "cargo tree: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut sets: BTreeMap<String, std::collections::BTreeSet<String>> = BTreeMap::new();
    for line in String::from_utf8(out.stdout).unwrap().lines() {
        let Some((pkg, features)) = line.split_once('|') else {
            continue;
        };
        let pkg: Vec<&str> = pkg.split_whitespace().take(2).collect();
        let features = features.trim_end_matches(" (*)").trim();
        sets.entry(pkg.join(" "))
            .or_default()
            .insert(features.to_string());
    }
    sets
}

/// `cargo build --workspace --bins` (the demo) and `--bins --tests` (the test suite)
/// build every shared crate with the same features, so neither rebuilds what the other
/// built (the features dev-dependencies add are named in `tests/Cargo.toml`).
#[test]
fn bins_and_tests_share_one_feature_set() {
    let bins = feature_sets("normal,build");
    let tests = feature_sets("normal,build,dev");
    let differ: Vec<String> = bins
        .iter()
        .filter_map(|(pkg, f)| {
            let t = tests.get(pkg)?;
            (t != f).then(|| format!("{pkg}: bins {f:?}, tests {t:?}"))
        })
        .collect();
    assert!(
        differ.is_empty(),
        "dev-dependencies change the features of shared crates (add them to \
         tests/Cargo.toml's [dependencies]):\n{}",
        differ.join("\n")
    );
    // Read, not empty: the workspace builds a few hundred packages.
    assert!(
        bins.len() > 100,
        "cargo tree listed {} packages",
        bins.len()
    );
}

/// Every package the dev profile names (`[profile.dev.package.NAME]`, the opt-level lists
/// that keep a cold build short) is one the lock file holds: after an upgrade renames or
/// drops a dependency its line would match nothing (cargo only warns), and the crate it
/// meant would quietly go back to opt-level 2.
#[test]
fn every_package_the_dev_profile_names_is_in_the_lock_file() {
    let root = repo_root();
    let read = |name: &str| -> toml::Value {
        toml::from_str(&std::fs::read_to_string(root.join(name)).unwrap()).unwrap()
    };
    let (manifest, lock) = (read("Cargo.toml"), read("Cargo.lock"));
    let locked: std::collections::BTreeSet<&str> = lock["package"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|p| p["name"].as_str())
        .collect();
    let named = manifest["profile"]["dev"]["package"].as_table().unwrap();
    let stale: Vec<&String> = named
        .keys()
        .filter(|k| *k != "*" && !locked.contains(k.as_str()))
        .collect();
    // Read, not empty: the lists name well over a hundred packages.
    assert!(named.len() > 100, "{} names", named.len());
    assert!(
        stale.is_empty(),
        "Cargo.toml's dev profile names packages Cargo.lock does not hold: {stale:?}"
    );
}

/// `cargo build` of a scratch package (its own workspace, no dependencies) through
/// `scripts/rustc-lint.sh` as the workspace wrapper: (exit success, stderr).
fn build_through_the_lint_wrapper(dir: &std::path::Path, lint: bool) -> (bool, String) {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let mut cmd = std::process::Command::new(cargo);
    cmd.current_dir(dir)
        .args(["build", "--tests", "--offline", "--target-dir"])
        .arg(dir.join("target"))
        .env(
            "RUSTC_WORKSPACE_WRAPPER",
            repo_root().join("scripts/rustc-lint.sh"),
        )
        .env_remove("HP_LINT");
    if lint {
        cmd.env("HP_LINT", "1");
    }
    let out = cmd.output().expect("cargo runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// The lints ride along with the build (`scripts/rustc-lint.sh`, which `.cargo/config.toml`
/// names and `scripts/test.sh` turns on with HP_LINT=1 on a cold target/): with HP_LINT=1
/// a clippy finding fails the build, in the library and in its `#[cfg(test)]` code alike,
/// naming the lint; without it the same code builds. And what that build covers is what
/// `cargo clippy --all-targets` would: no workspace package has benches or examples.
#[test]
fn clippy_lints_fail_the_build_through_the_wrapper() {
    let config = std::fs::read_to_string(repo_root().join(".cargo/config.toml")).unwrap();
    assert!(
        config.contains("rustc-workspace-wrapper = \"scripts/rustc-lint.sh\""),
        "{config}"
    );
    let test_sh = std::fs::read_to_string(repo_root().join("scripts/test.sh")).unwrap();
    assert!(
        test_sh.contains("HP_LINT=1"),
        "test.sh never lints in the build"
    );
    let case = crate::support::Case::new("lint-wrapper");
    case.write(
        "Cargo.toml",
        "[package]\nname = \"probe\"\nversion = \"0.1.0\"\nedition = \"2024\"\n\n[workspace]\n",
    );
    let clean = "pub fn id(x: bool) -> bool {\n    x\n}\n";
    for (code, lint) in [
        (
            format!("{clean}pub fn flagged(x: bool) -> bool {{\n    x == true\n}}\n"),
            "bool_comparison",
        ),
        (
            format!(
                "{clean}#[cfg(test)]\nmod tests {{\n    #[test]\n    fn t() {{\n        let v = vec![1];\n        assert_eq!(v.iter().count(), 1);\n    }}\n}}\n"
            ),
            "iter_count",
        ),
    ] {
        case.write("src/lib.rs", &code);
        let (ok, stderr) = build_through_the_lint_wrapper(&case.dir, true);
        assert!(!ok, "HP_LINT=1 built code clippy flags ({lint}):\n{stderr}");
        assert!(stderr.contains(lint), "{lint} not named:\n{stderr}");
        let (ok, stderr) = build_through_the_lint_wrapper(&case.dir, false);
        assert!(ok, "without HP_LINT the same code must build:\n{stderr}");
    }
    case.write("src/lib.rs", clean);
    let (ok, stderr) = build_through_the_lint_wrapper(&case.dir, true);
    assert!(ok, "clean code failed the lint:\n{stderr}");

    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = std::process::Command::new(cargo)
        .current_dir(repo_root())
        .args([
            "metadata",
            "--no-deps",
            "--format-version",
            "1",
            "--offline",
        ])
        .output()
        .expect("cargo metadata runs");
    assert!(out.status.success());
    let meta: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let mut kinds = std::collections::BTreeSet::new();
    for p in meta["packages"].as_array().unwrap() {
        for t in p["targets"].as_array().unwrap() {
            for k in t["kind"].as_array().unwrap() {
                kinds.insert(k.as_str().unwrap().to_string());
            }
        }
    }
    assert!(kinds.contains("bin") && kinds.contains("test"), "{kinds:?}");
    for k in ["bench", "example"] {
        assert!(
            !kinds.contains(k),
            "a {k} target: `cargo build --bins --tests` no longer lints every target"
        );
    }
}
