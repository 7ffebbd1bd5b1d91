//! Every committed RWARE recording (rware 2.0.0, scripts/record_rware.py)
//! replays with zero mismatches; edits are reported as mismatches, broken files as errors.

use pfmarl::envs::rware::{Action, RwareConfig, RwareEnv, RwareState};
use pfmarl::reference::{ReplayError, collect_files, replay_file};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

fn read_lines(path: &str) -> Vec<serde_json::Value> {
    let mut s = String::new();
    flate2::read::GzDecoder::new(std::fs::File::open(path).unwrap())
        .read_to_string(&mut s)
        .unwrap();
    s.lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// A plain temporary copy of a fixture after `edit`, removed on drop.
struct Edited(PathBuf);

impl Drop for Edited {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

fn edited(name: &str, tag: &str, edit: impl FnOnce(&mut Vec<serde_json::Value>)) -> Edited {
    let mut lines = read_lines(&format!("tests/fixtures/rware/{name}"));
    edit(&mut lines);
    let dir = std::env::temp_dir().join(format!("pfmarl-rware-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(format!("{tag}-{}", name.replace(".gz", "")));
    let mut f = std::fs::File::create(&path).unwrap();
    for l in &lines {
        writeln!(f, "{l}").unwrap();
    }
    Edited(path)
}

#[test]
fn every_rware_fixture_replays_without_mismatch() {
    let files = collect_files(Path::new("tests/fixtures/rware")).unwrap();
    assert!(files.len() >= 26, "found only {} files", files.len());
    let (mut steps, mut case_lines) = (0, 0);
    for file in &files {
        let report = replay_file(file).unwrap_or_else(|e| panic!("{e}"));
        for m in report.mismatches.iter().take(5) {
            eprintln!("{}: {m}", file.display());
        }
        assert!(
            report.mismatches.is_empty(),
            "{}: {} mismatches",
            file.display(),
            report.mismatches.len()
        );
        if file.to_string_lossy().contains("cases_") {
            case_lines += report.steps;
        } else {
            steps += report.steps;
        }
    }
    assert!(steps >= 4900, "only {steps} trajectory steps");
    assert!(case_lines >= 300, "only {case_lines} cases");
}

/// The cases where the recorder saw the set-order tie-break change the outcome
/// (versus plain insertion order) really go through the emulated set path here.
#[test]
fn set_order_cases_are_decided_by_the_emulated_set() {
    let lines = read_lines("tests/fixtures/rware/cases_random.jsonl.gz");
    let decisive: Vec<&serde_json::Value> = lines
        .iter()
        .filter(|c| c["set_order_decides"] == true)
        .collect();
    assert!(
        decisive.len() >= 10,
        "only {} decisive cases",
        decisive.len()
    );
    for case in decisive {
        let config: RwareConfig = serde_json::from_value(case["config"].clone()).unwrap();
        let mut env = RwareEnv::from_config(&config, 0).unwrap();
        let state: RwareState = serde_json::from_value(case["state_before"].clone()).unwrap();
        env.set_state(&state).unwrap();
        let bits = config.msg_bits;
        let (mut actions, mut msgs) = (Vec::new(), Vec::new());
        for a in case["actions"].as_array().unwrap() {
            let (code, rest) = if bits == 0 {
                (a.as_u64().unwrap(), vec![])
            } else {
                let v: Vec<u64> = serde_json::from_value(a.clone()).unwrap();
                (v[0], v[1..].to_vec())
            };
            actions.push(Action::from_code(code).unwrap());
            msgs.extend(rest.into_iter().map(|b| b as u8));
        }
        let before = env.tie_stats();
        env.step_with_messages(&actions, &msgs).unwrap();
        let after = env.tie_stats();
        assert!(
            after.set_order_differs > before.set_order_differs,
            "{}: the set order did not decide here",
            case["name"]
        );
        let expected: RwareState = serde_json::from_value(case["state_after"].clone()).unwrap();
        assert_eq!(env.state(), expected, "{}", case["name"]);
    }
}

#[test]
fn edits_are_reported_as_named_mismatches() {
    let f = edited("tiny-4ag-global_s3.jsonl.gz", "mm", |lines| {
        let old = lines[3]["rewards"][1].as_f64().unwrap();
        lines[3]["rewards"][1] = serde_json::json!(old + 0.5);
        let last = lines.len() - 1;
        let total = lines[last]["total_rewards"][1].as_f64().unwrap();
        lines[last]["total_rewards"][1] = serde_json::json!(total + 0.5); // keep the end line consistent
        lines[5]["obs"][2][9] = serde_json::json!(7);
        lines[6]["state_after"]["rng"]["uinteger"] = serde_json::json!(12345);
        lines[7]["state_before"] = lines[6]["state_after"].clone();
        lines[0]["initial_state"]["agents"][0]["dir"] = serde_json::json!(
            (lines[0]["initial_state"]["agents"][0]["dir"]
                .as_u64()
                .unwrap()
                + 1)
                % 4
        );
        lines[1]["state_before"] = lines[0]["initial_state"].clone();
    });
    let report = replay_file(&f.0).unwrap();
    let got: Vec<String> = report
        .mismatches
        .iter()
        .map(|m| format!("{}: {}", m.step, m.field))
        .collect();
    assert_eq!(
        got,
        [
            "initial: initial_state.agents[0]",
            // Step 0 starts from the edited state_before: its heading shows in obs and state.
            "step 0: obs[0][3]",
            "step 0: state_after.agents[0]",
            "step 2: rewards",
            "step 4: obs[2][9]",
            "step 5: state_after.rng.uinteger",
            // Step 6 loads the edited stale half-word, which no draw overwrites.
            "step 6: state_after.rng.uinteger",
        ]
    );
    assert!(
        report.mismatches[3].expected.contains("0.5"),
        "{}",
        report.mismatches[3].expected
    );
    assert!(
        !report.mismatches[3].got.contains("0.5"),
        "{}",
        report.mismatches[3].got
    );
}

#[test]
fn broken_files_are_errors_naming_the_line() {
    let expect = |f: &Edited, line: usize, needle: &str| match replay_file(&f.0) {
        Err(ReplayError::Malformed {
            line: l, message, ..
        }) => {
            assert_eq!(l, line, "{message}");
            assert!(message.contains(needle), "{message}");
        }
        other => panic!("expected a malformed-file error at line {line}, got {other:?}"),
    };
    expect(
        &edited("tiny-2ag_s0.jsonl.gz", "gap", |l| drop(l.remove(3))),
        4,
        "was due",
    );
    expect(
        &edited("tiny-2ag_s1.jsonl.gz", "cut", |l| drop(l.pop())),
        301,
        "without an end line",
    );
    expect(
        &edited("tiny-2ag_s2.jsonl.gz", "act", |l| {
            l[2]["actions"][0] = serde_json::json!(5)
        }),
        3,
        "not an action",
    );
    expect(
        &edited("tiny-2ag-msg2-r2_s9.jsonl.gz", "bits", |l| {
            l[2]["actions"][0] = serde_json::json!(1)
        }),
        3,
        "bits",
    );
    expect(
        &edited("tiny-1ag_s0.jsonl.gz", "end", |l| {
            let last = l.len() - 1;
            l[last]["deliveries"] = serde_json::json!(99);
        }),
        302,
        "end.deliveries",
    );
    expect(
        &edited("tiny-1ag_s1.jsonl.gz", "cfg", |l| {
            l[0]["config"]["shelf_colums"] = serde_json::json!(3)
        }),
        1,
        "shelf_colums",
    );
    expect(
        &edited("tiny-1ag-hard-empty-queue_s13.jsonl.gz", "chain", |l| {
            l[5]["state_before"]["cur_inactive_steps"] = serde_json::json!(0)
        }),
        6,
        "previous state",
    );
    expect(
        &edited("cases_hand.jsonl.gz", "dup", |l| {
            let first = l[0]["name"].clone();
            l[1]["name"] = first;
        }),
        2,
        "repeated",
    );
    expect(
        &edited("cases_hand.jsonl.gz", "overlap", |l| {
            let a0 = l[0]["state_before"]["agents"][0].clone();
            l[0]["state_before"]["agents"][1]["x"] = a0["x"].clone();
            l[0]["state_before"]["agents"][1]["y"] = a0["y"].clone();
        }),
        1,
        "share cell",
    );
    // A gzip stream cut in the middle.
    let bytes = std::fs::read("tests/fixtures/rware/small-4ag_s14.jsonl.gz").unwrap();
    let path =
        std::env::temp_dir().join(format!("pfmarl-rware-cut-{}.jsonl.gz", std::process::id()));
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let cut = Edited(path);
    match replay_file(&cut.0) {
        Err(ReplayError::Malformed { message, .. }) => {
            assert!(message.contains("truncated"), "{message}")
        }
        other => panic!("expected a truncation error, got {other:?}"),
    }
}
