//! The scheduled rebuild as it is installed (`deploy/`): `install.sh` writes systemd
//! units that `systemd-analyze verify` accepts without a warning and a cron line with
//! every placeholder filled; `rebuild.sh` maps pipeline's exit codes to what schedulers
//! alert on (0 built, 0 skipped while the previous rebuild holds the build root, 1 bad
//! input); the CI job definition is YAML that runs `rebuild.sh` on a schedule.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::support::{CHAIN, Case, pipeline_bin, repo_root};

#[test]
fn installed_units_verify_and_the_cron_line_is_filled_in() {
    let case = Case::new("deploy-units");
    let root = repo_root();
    let dest = case.dir.join("systemd");
    let o = Command::new("bash")
        .arg(root.join("deploy/install.sh"))
        .args(["-m", "manifests/demo.toml", "-u", "hp", "-p"])
        .arg(pipeline_bin())
        .arg("-d")
        .arg(&dest)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let units = [
        "hp-rebuild.service",
        "hp-rebuild.timer",
        "hp-rebuild-alert@.service",
    ];
    let service = std::fs::read_to_string(dest.join(units[0])).unwrap();
    for placeholder in ["@ROOT@", "@MANIFEST@", "@PIPELINE@", "@USER@"] {
        assert!(!service.contains(placeholder), "{placeholder}: {service}");
    }
    assert!(
        service.contains(&format!("ExecStart={}/deploy/rebuild.sh", root.display())),
        "{service}"
    );
    let analyze = which("systemd-analyze").expect(
        "systemd-analyze is missing: install Debian's `systemd` package (scripts/test.sh does)",
    );
    let o = Command::new(&analyze)
        .args(["verify", "--man=no"])
        .args(units.iter().map(|u| dest.join(u)))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "systemd-analyze verify: {stderr}");
    assert!(
        stderr.trim().is_empty(),
        "systemd-analyze verify warned: {stderr}"
    );
    // A unit it would reject is rejected (the check can fail).
    let broken = case.dir.join("broken");
    std::fs::create_dir_all(&broken).unwrap();
    std::fs::write(
        broken.join("hp-rebuild.service"),
        service.replace("ExecStart=/", "ExecStart=/nonexistent/"),
    )
    .unwrap();
    let o = Command::new(&analyze)
        .args(["verify", "--man=no"])
        .arg(broken.join("hp-rebuild.service"))
        .output()
        .unwrap();
    assert!(!o.status.success(), "a missing ExecStart binary passed");

    let cron = case.dir.join("cron");
    let o = Command::new("bash")
        .arg(root.join("deploy/install.sh"))
        .args(["-m", "manifests/demo.toml", "-u", "hp", "--cron", "-p"])
        .arg(pipeline_bin())
        .arg("-d")
        .arg(&cron)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let line = std::fs::read_to_string(cron.join("hp-rebuild")).unwrap();
    assert!(
        !line.contains("@ROOT@") && !line.contains("@USER@"),
        "{line}"
    );
    let job = line
        .lines()
        .find(|l| l.starts_with("0 2 * * * hp "))
        .unwrap_or_else(|| panic!("no nightly line for user hp: {line}"));
    assert!(job.contains("deploy/rebuild.sh -p /"), "{job}");
}

#[test]
fn rebuild_maps_exit_codes_to_alerts() {
    let case = Case::new("deploy-rebuild");
    case.episodes(3);
    let rebuild = |case: &Case| {
        let o = Command::new("bash")
            .arg(repo_root().join("deploy/rebuild.sh"))
            .arg("-p")
            .arg(pipeline_bin())
            .args(["-m", "m.toml"])
            .current_dir(&case.dir)
            .env_remove("PIPELINE_STAGE_PATH")
            .output()
            .unwrap();
        (
            o.status.code().unwrap_or(-1),
            String::from_utf8_lossy(&o.stderr).to_string(),
        )
    };
    case.manifest(CHAIN);
    let (code, err) = rebuild(&case);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("rebuild: ok"), "{err}");
    // Nothing new: still 0.
    let (code, err) = rebuild(&case);
    assert_eq!((code, err.contains("nothing to do")), (0, true), "{err}");
    // The previous rebuild still at work holds the build root: skipped, not an alert.
    case.manifest(&CHAIN.replace(
        "params = { factor = 2 }",
        "params = { factor = 3, sleep_ms = 3000 }",
    ));
    let mut first = case
        .command(&["run"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let tmp = case.dir.join("build/.hp/tmp");
    let start = Instant::now();
    while std::fs::read_dir(&tmp).map_or(true, |mut d| d.next().is_none()) {
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "the first run never started a stage"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let (code, err) = rebuild(&case);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("rebuild: skipped"), "{err}");
    assert!(first.wait().unwrap().success());
    // A bad manifest is bad input: 1, with pipeline's message naming the line.
    case.manifest(&CHAIN.replace("factor = 2", "factr = 2"));
    let (code, err) = rebuild(&case);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("m.toml:12:") && err.contains("rebuild: BAD INPUT"),
        "{err}"
    );
}

#[test]
fn the_ci_job_runs_the_rebuild_on_a_schedule() {
    let text = std::fs::read_to_string(repo_root().join("deploy/ci/dataset-rebuild.yml")).unwrap();
    let docs = yaml_rust2::YamlLoader::load_from_str(&text).expect("the CI job is YAML");
    let y = &docs[0];
    assert_eq!(
        y["on"]["schedule"][0]["cron"].as_str(),
        Some("0 2 * * *"),
        "{text}"
    );
    let steps = y["jobs"]["rebuild"]["steps"].as_vec().expect("steps");
    let runs: Vec<&str> = steps.iter().filter_map(|s| s["run"].as_str()).collect();
    assert!(
        runs.iter().any(|r| r.starts_with("deploy/rebuild.sh ")),
        "{runs:?}"
    );
    // The build root survives between runs (only new captures are processed).
    assert_eq!(steps[0]["with"]["clean"].as_bool(), Some(false));
}

fn which(name: &str) -> Option<std::path::PathBuf> {
    std::env::var_os("PATH").and_then(|p| {
        std::env::split_paths(&p)
            .map(|d| d.join(name))
            .find(|c| Path::new(c).is_file())
    })
}
