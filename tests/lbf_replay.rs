//! Every committed reference trajectory (recorded from lbforaging 2.0.0 with
//! scripts/record_lbf.py) replays against the Rust env with zero mismatches.

use pfmarl::reference::{ReplayError, collect_files, replay_file};
use std::io::Write;
use std::path::Path;

#[test]
fn every_lbf_fixture_replays_without_mismatch() {
    let files = collect_files(Path::new("tests/fixtures/lbf")).unwrap();
    assert!(
        files.len() >= 70,
        "expected the committed fixture set, found {} files",
        files.len()
    );
    let mut steps = 0;
    for file in &files {
        let report = replay_file(file).unwrap_or_else(|e| panic!("{e}"));
        assert!(report.steps > 0, "{}: no steps", file.display());
        for m in report.mismatches.iter().take(5) {
            eprintln!("{}: {m}", file.display());
        }
        assert!(
            report.mismatches.is_empty(),
            "{}: {} mismatches",
            file.display(),
            report.mismatches.len()
        );
        steps += report.steps;
    }
    assert!(steps > 3000, "only {steps} steps replayed");
}

/// Rewrites a fixture through `edit` (on its parsed lines) into a temporary plain file.
fn edited_fixture(
    name: &str,
    edit: impl FnOnce(&mut Vec<serde_json::Value>),
) -> tempfile_path::TempPath {
    let text = {
        use std::io::Read;
        let mut s = String::new();
        flate2::read::GzDecoder::new(
            std::fs::File::open(format!("tests/fixtures/lbf/{name}")).unwrap(),
        )
        .read_to_string(&mut s)
        .unwrap();
        s
    };
    let mut lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    edit(&mut lines);
    let path = tempfile_path::TempPath::new(name);
    let mut f = std::fs::File::create(&path.0).unwrap();
    for l in &lines {
        writeln!(f, "{l}").unwrap();
    }
    path
}

mod tempfile_path {
    /// A file under the target dir, removed on drop.
    pub struct TempPath(pub std::path::PathBuf);
    impl TempPath {
        pub fn new(name: &str) -> Self {
            let dir = std::env::temp_dir().join(format!("pfmarl-test-{}", std::process::id()));
            std::fs::create_dir_all(&dir).unwrap();
            TempPath(dir.join(name.replace(".gz", "")))
        }
    }
    impl Drop for TempPath {
        fn drop(&mut self) {
            let _ = std::fs::remove_file(&self.0);
        }
    }
}

#[test]
fn a_changed_reward_or_observation_is_reported_as_a_mismatch() {
    let path = edited_fixture("1s-12x12-4p-4f-pen-s7.jsonl.gz", |lines| {
        lines[4]["rewards"][3] = serde_json::json!(-0.0); // -0.0 must differ from 0.0
        lines[8]["obs"][1][0] = serde_json::json!(7);
    });
    let report = replay_file(&path.0).unwrap();
    let fields: Vec<(String, &str)> = report
        .mismatches
        .iter()
        .map(|m| (m.step.to_string(), m.field.as_str()))
        .collect();
    // The recorded returns are untouched, and ours (0.0, not -0.0, added in) still equal them.
    assert_eq!(
        fields,
        [
            ("step 3".to_string(), "rewards"),
            ("step 7".to_string(), "obs[1]")
        ]
    );
    assert_eq!(report.mismatches[0].expected, "[0.0, 0.0, 0.0, -0.0]");
}

#[test]
fn broken_files_are_errors_naming_the_line() {
    let gap = edited_fixture("2s-8x8-2p-2f-s1.jsonl.gz", |lines| {
        lines.remove(4);
    });
    match replay_file(&gap.0) {
        Err(ReplayError::Malformed {
            line: 5, message, ..
        }) => assert!(message.contains("was due"), "{message}"),
        other => panic!("expected a malformed-file error at line 5, got {other:?}"),
    }
    let cut = edited_fixture("2s-8x8-2p-2f-s7.jsonl.gz", |lines| {
        lines.pop();
    });
    match replay_file(&cut.0) {
        Err(ReplayError::Malformed { message, .. }) => {
            assert!(message.contains("without an end line"), "{message}")
        }
        other => panic!("expected a truncation error, got {other:?}"),
    }
    let bad_action = edited_fixture("2s-8x8-2p-2f-s42.jsonl.gz", |lines| {
        lines[2]["actions"][0] = serde_json::json!(6);
    });
    match replay_file(&bad_action.0) {
        Err(ReplayError::Malformed {
            line: 3, message, ..
        }) => assert!(message.contains("0..=5"), "{message}"),
        other => panic!("expected an action error at line 3, got {other:?}"),
    }
    // A gzip stream cut in the middle.
    let bytes = std::fs::read("tests/fixtures/lbf/3s-15x15-5p-6f-raw-s0.jsonl.gz").unwrap();
    let path = tempfile_path::TempPath::new("cut.jsonl.gz");
    std::fs::write(&path.0, &bytes[..bytes.len() / 2]).unwrap();
    match replay_file(&path.0) {
        Err(ReplayError::Malformed { message, .. }) => {
            assert!(message.contains("truncated"), "{message}")
        }
        other => panic!("expected a truncation error, got {other:?}"),
    }
}
