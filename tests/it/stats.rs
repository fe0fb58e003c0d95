//! `episode-stats` + `stats` on the PH2D fixtures against numpy on the same HDF5 files
//! (`scripts/stats_fixtures.py`: h5py + numpy, independent of our reader): moments to
//! 1e-9 relative, inverted-CDF quantiles within the stated bound; adding an episode
//! recomputes only its own statistics and merges to the same bytes as a fresh build.

use serde_json::Value as J;

use crate::support::{Case, repo_root};

fn manifest(glob: &str) -> String {
    format!(
        r#"schema = "hp.manifest/1"
[inputs.ph2d]
glob = {glob:?}
schema = "raw.human-capture/1"
# The authors' statistics are over the stored values: the H1_2 file's raw-qpos state
# stays as stored (zeros in the 54-D slots), not its FK.
[stages.ingest]
uses = "ingest-human"
inputs = {{ captures = "inputs.ph2d" }}
params = {{ qpos_state = "keep" }}
[stages.episode-stats]
uses = "episode-stats"
inputs = {{ episodes = "ingest.episodes" }}
[stages.stats]
uses = "stats"
inputs = {{ stats = "episode-stats.stats" }}
"#
    )
}

fn close(a: f64, b: f64, rel: f64) -> bool {
    (a - b).abs() <= rel * b.abs().max(1e-3)
}

#[test]
fn stats_equal_numpy_and_merge_like_a_recompute() {
    let want: J = serde_json::from_str(
        &std::fs::read_to_string(repo_root().join("tests/data/stats/numpy.json")).unwrap(),
    )
    .unwrap();
    let ph2d = repo_root().join("tests/data/ph2d");
    let case = Case::new("stats");
    case.manifest(&manifest(&format!(
        "{}/*/processed_episode_*.hdf5",
        ph2d.display()
    )));
    case.pipeline(&["run"]).ok();
    let got: J = serde_json::from_str(&case.read("build/out/stats/report/stats.json")).unwrap();
    let bound = got["quantile_abs_error"].as_f64().unwrap();
    assert!(bound <= 1e-4);
    for g in ["human", "robot", "all"] {
        let (w, o) = (&want["groups"][g], &got["groups"][g]);
        assert_eq!(w["episodes"], o["episodes"], "{g}");
        assert_eq!(w["frames"], o["frames"], "{g}");
        for kind in ["state", "action"] {
            for k in 0..54 {
                let at = |t: &J, key: &str| t[kind][key][k].as_f64().unwrap();
                assert_eq!(at(w, "count"), o[kind]["count"].as_f64().unwrap());
                for key in ["mean", "std_n1", "std_clipped"] {
                    assert!(
                        close(at(o, key), at(w, key), 1e-9),
                        "{g} {kind}[{k}] {key}: {} vs {}",
                        at(o, key),
                        at(w, key)
                    );
                }
                for key in ["min", "max"] {
                    assert_eq!(at(o, key), at(w, key), "{g} {kind}[{k}] {key}");
                }
                for key in ["q01", "q10", "q50", "q90", "q99"] {
                    let d = (at(o, key) - at(w, key)).abs();
                    assert!(d <= bound + 1e-12, "{g} {kind}[{k}] {key}: off by {d}");
                }
            }
        }
    }
    let report = case.read("build/out/stats/report/report.md");
    crate::support::assert_snapshot(&case, "stats_report_md", &report);

    // With no memory for dense counters the quantiles take radix passes (each episode
    // counted into every group, the histograms in the first pass): the same files, byte
    // for byte, as the one dense pass above.
    let radix = Case::new("stats-radix");
    radix.manifest(
        &manifest(&format!("{}/*/processed_episode_*.hdf5", ph2d.display())).replace(
            "inputs = { stats = \"episode-stats.stats\" }",
            "inputs = { stats = \"episode-stats.stats\" }\nparams = { dense_mib = 0 }",
        ),
    );
    radix.pipeline(&["run"]).ok();
    let passes = |c: &Case| c.report().stage("stats")["counters"]["quantile_passes"].clone();
    assert_eq!(
        passes(&case),
        1,
        "the fixtures' ranges fit the dense counters"
    );
    assert_eq!(
        passes(&radix),
        2,
        "ranges up to 6.5 units: two radix passes"
    );
    for f in ["stats.json", "histograms.json", "report.md"] {
        let at = format!("build/out/stats/report/{f}");
        // Not assert_eq: a difference would print two 100 KB files.
        assert!(
            radix.read(&at) == case.read(&at),
            "{f}: radix and dense differ"
        );
    }

    // Incremental: one episode first missing, then added: only it is summarised again,
    // and the merge equals the fresh build byte for byte.
    let inc = Case::new("stats-incremental");
    let dir = inc.dir.join("raw");
    for (i, e) in want["inputs"].as_array().unwrap().iter().enumerate() {
        let rel = e["path"]
            .as_str()
            .unwrap()
            .trim_start_matches("tests/data/ph2d/");
        if i == 0 {
            continue;
        }
        let dst = dir.join(rel);
        std::fs::create_dir_all(dst.parent().unwrap()).unwrap();
        std::fs::copy(ph2d.join(rel), dst).unwrap();
    }
    inc.manifest(&manifest("raw/*/processed_episode_*.hdf5"));
    inc.pipeline(&["run"]).ok();
    let first = want["inputs"][0]["path"]
        .as_str()
        .unwrap()
        .trim_start_matches("tests/data/ph2d/");
    std::fs::create_dir_all(dir.join(first).parent().unwrap()).unwrap();
    std::fs::copy(ph2d.join(first), dir.join(first)).unwrap();
    inc.pipeline(&["run"]).ok();
    assert_eq!(inc.report().ran_cached("episode-stats"), (1, 4));
    assert_eq!(
        inc.read("build/out/stats/report/stats.json"),
        case.read("build/out/stats/report/stats.json")
    );
}
