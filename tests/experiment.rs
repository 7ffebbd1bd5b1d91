//! Experiments as plans of cells: one process, two shards aggregated, and a run killed
//! with SIGKILL then resumed agree bit for bit on every number of `experiment.json`.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const PLAN: [&str; 18] = [
    "--envs",
    "Foraging-2s-8x8-2p-2f-v3,rware-tiny-2ag-v2",
    "--conditions",
    "oracle,filtered",
    "--seeds",
    "2",
    "--steps",
    "4096",
    "--rware-steps",
    "2048",
    "--envs-per-run",
    "4",
    "--particles",
    "64",
    "--eval-episodes",
    "4",
    "--threads",
    "1",
];

fn pfmarl() -> Command {
    Command::new(env!("CARGO_BIN_EXE_pfmarl"))
}

fn run(args: &[&str]) -> String {
    let out = pfmarl().args(args).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{args:?}: {stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

fn experiment(out: &Path, extra: &[&str]) -> String {
    let mut args: Vec<&str> = vec!["experiment", "--out", out.to_str().unwrap()];
    args.extend(PLAN);
    args.extend(extra);
    run(&args)
}

/// `experiment.json` without its `timing` (wall time differs from run to run).
fn numbers(dir: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("experiment.json")).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert!(v["timing"].as_object().is_some_and(|t| t.len() == 8), "{v}");
    v.as_object_mut().unwrap().remove("timing");
    v
}

/// Finished cells: folders with a `cell.json`, not the `.tmp-*` folder being written.
fn finished(dir: &Path) -> usize {
    std::fs::read_dir(dir.join("cells")).map_or(0, |entries| {
        entries
            .flatten()
            .filter(|e| !e.file_name().to_string_lossy().starts_with('.'))
            .filter(|e| e.path().join("cell.json").is_file())
            .count()
    })
}

/// Whether an unfinished cell has saved its training state (`cells/.train-<id>/`).
fn training_saved(dir: &Path) -> bool {
    std::fs::read_dir(dir.join("cells")).is_ok_and(|entries| {
        entries.flatten().any(|e| {
            e.file_name().to_string_lossy().starts_with(".train-")
                && e.path().join("state.json").is_file()
        })
    })
}

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("pfmarl-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[test]
fn one_process_two_shards_and_a_killed_resumed_run_agree_bit_for_bit() {
    let (whole, a, b, killed) = (
        temp("whole"),
        temp("shard1"),
        temp("shard2"),
        temp("killed"),
    );
    experiment(&whole, &[]);
    let reference = numbers(&whole);
    assert_eq!(reference["rows"].as_array().unwrap().len(), 4);
    assert_eq!(finished(&whole), 8);

    // Two shards in two processes at once, each in its own folder, then aggregated.
    let shard = |dir: &Path, s: &str| {
        let mut args: Vec<String> = ["experiment", "--out", dir.to_str().unwrap(), "--shard", s]
            .iter()
            .map(|x| x.to_string())
            .collect();
        args.extend(PLAN.iter().map(|x| x.to_string()));
        pfmarl().args(&args).stdout(Stdio::null()).spawn().unwrap()
    };
    let (mut first, mut second) = (shard(&a, "1/2"), shard(&b, "2/2"));
    assert!(first.wait().unwrap().success() && second.wait().unwrap().success());
    assert_eq!((finished(&a), finished(&b)), (4, 4));
    assert!(
        !a.join("experiment.json").exists(),
        "a shard alone does not aggregate"
    );
    run(&[
        "aggregate",
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        "--out",
        a.to_str().unwrap(),
    ]);
    assert_eq!(numbers(&a), reference);

    // Killed (SIGKILL) after some cells, then resumed: finished cells are kept.
    let mut args: Vec<String> = ["experiment", "--out", killed.to_str().unwrap()]
        .iter()
        .map(|x| x.to_string())
        .collect();
    args.extend(PLAN.iter().map(|x| x.to_string()));
    let mut child = pfmarl()
        .args(&args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    // Killed once 3 cells are finished and a fourth has saved its training state, so
    // the resumed run goes on from inside a cell as well as from between cells.
    while (finished(&killed) < 3 || !training_saved(&killed))
        && start.elapsed() < Duration::from_secs(600)
        && child.try_wait().unwrap().is_none()
    {
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let before = finished(&killed);
    assert!(
        (3..8).contains(&before),
        "{before} cells finished before the kill"
    );
    let stdout = experiment(&killed, &[]);
    assert!(
        stdout.contains(&format!(
            "ran {} cells ({before} of this shard's 8 were already finished)",
            8 - before
        )),
        "{stdout}"
    );
    assert_eq!(numbers(&killed), reference);

    // A different plan in the same folder is refused, with the field that differs.
    let mut args: Vec<&str> = vec!["experiment", "--out", killed.to_str().unwrap()];
    args.extend(PLAN);
    args.extend(["--flip-prob", "0.05"]);
    let out = pfmarl().args(&args).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("holds another experiment: its plan has noise ="),
        "{stderr}"
    );

    // The tidy files: a row per cell, and a row per held episode and input.
    let cells = std::fs::read_to_string(whole.join("cells.csv")).unwrap();
    assert_eq!(cells.lines().count(), 1 + 8);
    let episodes = std::fs::read_to_string(whole.join("episodes.csv")).unwrap();
    assert_eq!(episodes.lines().count(), 1 + 8 * 2 * 4);
    for dir in [whole, a, b, killed] {
        let _ = std::fs::remove_dir_all(dir);
    }
}

#[test]
fn aggregate_refuses_folders_that_lack_cells_or_hold_another_plan() {
    let (a, b) = (temp("agg-a"), temp("agg-b"));
    experiment(&a, &["--shard", "1/2"]);
    let out = pfmarl()
        .args(["aggregate", a.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("4 of the plan's 8 cells are not finished"),
        "{stderr}"
    );
    run(&[
        "experiment",
        "--out",
        b.to_str().unwrap(),
        "--dry-run",
        "--seeds",
        "1",
    ]);
    let out = pfmarl()
        .args(["aggregate", a.to_str().unwrap(), b.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("not the plan of"));
    for dir in [a, b] {
        let _ = std::fs::remove_dir_all(dir);
    }
}
