//! `pfmarl train` killed with SIGKILL midway and resumed (on another thread count)
//! ends with the same policy, curve and evaluation, bit for bit, as a run never
//! interrupted; a save that does not fit is refused, never resumed wrongly.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

/// A filtered run (the filter bank's state must survive too) of 235 updates.
const RUN: [&str; 14] = [
    "--condition",
    "filtered",
    "--particles",
    "64",
    "--steps",
    "30000",
    "--envs",
    "4",
    "--rollout",
    "32",
    "--eval-episodes",
    "8",
    "--save-every",
    "1",
];

fn pfmarl(args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_pfmarl"));
    c.args(args);
    c
}

fn ok(args: &[&str]) -> Output {
    let out = pfmarl(args).output().unwrap();
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn refused(args: &[&str]) -> String {
    let out = pfmarl(args).output().unwrap();
    assert_eq!(out.status.code(), Some(2), "{args:?} was not refused");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("pfmarl-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// `train.json` without what differs between runs of one config: wall time, the
/// build and the thread count.
fn numbers(dir: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("train.json")).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let o = v.as_object_mut().unwrap();
    for key in ["seconds", "env_steps_per_s", "build"] {
        assert!(o.remove(key).is_some(), "no {key} in train.json");
    }
    o["config"].as_object_mut().unwrap().remove("threads");
    v
}

fn saved_updates(dir: &Path) -> Option<u64> {
    let text = std::fs::read_to_string(dir.join("resume/state.json")).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    v["updates"].as_u64()
}

#[test]
fn a_train_run_killed_and_resumed_ends_bit_for_bit_as_one_never_interrupted() {
    let (whole, killed) = (temp("train-whole"), temp("train-killed"));
    let with = |out: &Path, threads: &str| -> Vec<String> {
        let mut args: Vec<String> = RUN.iter().map(|s| s.to_string()).collect();
        args.extend(["--threads".into(), threads.into()]);
        args.extend(["--out".into(), out.to_str().unwrap().into()]);
        args
    };
    let args = with(&whole, "2");
    let mut train: Vec<&str> = vec!["train"];
    train.extend(args.iter().map(String::as_str));
    ok(&train);
    assert!(
        !whole.join("resume").exists(),
        "a finished run leaves no save"
    );

    // Killed once a few updates are saved, well before the last of 235.
    let args = with(&killed, "2");
    let mut child = pfmarl(&["train"])
        .args(&args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while saved_updates(&killed).is_none_or(|u| u < 3) && start.elapsed() < Duration::from_secs(600)
    {
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let at = saved_updates(&killed).expect("the run saved its state before the kill");
    assert!((3..235).contains(&at), "killed after {at} of 235 updates");
    assert!(!killed.join("policy.json").exists());

    // A save that does not fit its actions is refused, naming the file.
    let broken = temp("train-broken");
    std::fs::create_dir_all(broken.join("resume")).unwrap();
    for file in ["state.json", "actions.bin"] {
        std::fs::copy(
            killed.join("resume").join(file),
            broken.join("resume").join(file),
        )
        .unwrap();
    }
    std::fs::write(broken.join("resume/actions.bin"), [0u8; 3]).unwrap();
    let err = refused(&["train", "--resume", broken.to_str().unwrap()]);
    assert!(err.contains("actions.bin"), "{err}");
    // The same folder asked for with another config is refused with the field.
    let mut other = with(&killed, "2");
    other.extend(["--seed".into(), "5".into()]);
    let mut train: Vec<&str> = vec!["train"];
    train.extend(other.iter().map(String::as_str));
    let err = refused(&train);
    assert!(err.contains("seed"), "{err}");

    // Resumed on one thread: the same files as the uninterrupted run on two.
    ok(&[
        "train",
        "--resume",
        killed.to_str().unwrap(),
        "--threads",
        "1",
    ]);
    assert_eq!(
        std::fs::read(whole.join("policy.json")).unwrap(),
        std::fs::read(killed.join("policy.json")).unwrap(),
        "the final policies differ"
    );
    assert_eq!(
        std::fs::read(whole.join("curve.csv")).unwrap(),
        std::fs::read(killed.join("curve.csv")).unwrap()
    );
    assert_eq!(numbers(&whole), numbers(&killed));
    assert!(!killed.join("resume").exists());

    // Nothing left to resume, and --resume takes no config flags.
    let err = refused(&["train", "--resume", killed.to_str().unwrap()]);
    assert!(err.contains("no saved run"), "{err}");
    let out = pfmarl(&["train", "--resume", "x", "--seed", "1"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot be used with"));
    for dir in [whole, killed, broken] {
        std::fs::remove_dir_all(dir).unwrap();
    }
}
