//! The `pfmarl` binary: output contract and errors on bad input.

use std::process::Command;

fn pfmarl(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_pfmarl"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn replay_of_the_fixtures_ends_with_the_summary_line() {
    let (code, stdout, _) = pfmarl(&["replay", "tests/fixtures/lbf"]);
    assert_eq!(code, 0, "{stdout}");
    let last = stdout.lines().last().unwrap();
    let steps: u64 = last
        .strip_prefix("replay: ")
        .and_then(|r| r.strip_suffix(" steps, 0 mismatches"))
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("unexpected last line: {last}"));
    assert!(steps > 3000);
}

#[test]
fn replay_of_a_missing_or_foreign_file_fails_clearly() {
    let (code, stdout, stderr) = pfmarl(&["replay", "tests/fixtures/does-not-exist.jsonl"]);
    assert_eq!(code, 2);
    assert!(
        stderr.contains("does-not-exist.jsonl: cannot read"),
        "{stderr}"
    );
    assert_eq!(stdout.lines().last(), Some("replay: 0 steps, 0 mismatches"));
    let (code, _, stderr) = pfmarl(&["replay", "Cargo.toml"]);
    assert_eq!(code, 2);
    assert!(stderr.contains("Cargo.toml:1:"), "{stderr}");
}

#[test]
fn demo_prints_a_table_and_refuses_unknown_ids() {
    let (code, stdout, _) = pfmarl(&["demo", "--episodes", "3"]);
    assert_eq!(code, 0);
    for kind in ["| H1 |", "| H2 |", "| H3 |", "| H4 |"] {
        assert!(stdout.contains(kind), "{stdout}");
    }
    let (code, _, stderr) = pfmarl(&["demo", "--env", "Foraging-20x20-2p-2f-v3"]);
    assert_eq!(code, 2);
    assert!(
        stderr.contains("Foraging[-2s]-{s}x{s}-{p}p-{f}f[-coop]-v3"),
        "{stderr}"
    );
    let (code, _, stderr) = pfmarl(&["demo", "--episodes", "0"]);
    assert_eq!(code, 2);
    assert!(stderr.contains("--episodes"), "{stderr}");
}
