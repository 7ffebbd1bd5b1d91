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
fn demo_prints_the_condition_table() {
    let (code, stdout, _) = pfmarl(&["demo", "--episodes", "4"]);
    assert_eq!(code, 0, "{stdout}");
    for row in [
        "| oracle |",
        "| noisy |",
        "| filtered |",
        "| rounded |",
        "| H1 |",
        "| H4 |",
    ] {
        assert!(stdout.contains(row), "{row} missing in {stdout}");
    }
}

#[test]
fn eval_refuses_bad_input_with_a_clear_message() {
    let cases: [(&[&str], &str); 7] = [
        (
            &["--env", "Foraging-20x20-2p-2f-v3"],
            "Foraging[-2s]-{s}x{s}-{p}p-{f}f[-coop]-v3",
        ),
        (&["--noise-sigma", "-1"], "sigma"),
        (&["--particles", "0"], "particles (J) must be at least 1"),
        (&["--policy", "H9"], "unknown heuristic 'H9'"),
        (&["--out", "Cargo.toml/x"], "cannot write to --out"),
        (
            &["--variant", "paper", "--alpha", "1"],
            "alpha = 1 must be in [0, 1)",
        ),
        // The guided filter (the default) has no alpha to set: not silently ignored.
        (&["--alpha", "0.3"], "add --variant paper"),
    ];
    for (args, message) in cases {
        let mut all = vec!["eval", "--episodes", "2"];
        all.extend_from_slice(args);
        let (code, _, stderr) = pfmarl(&all);
        assert_eq!(code, 2, "{args:?}: {stderr}");
        assert!(stderr.contains(message), "{args:?}: {stderr}");
    }
}

#[test]
fn eval_writes_results_json() {
    let dir = std::env::temp_dir().join(format!("pfmarl-eval-{}", std::process::id()));
    let (code, stdout, stderr) = pfmarl(&[
        "eval",
        "--episodes",
        "3",
        "--particles",
        "64",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stdout}{stderr}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("results.json")).unwrap()).unwrap();
    assert_eq!(json["env"], "Foraging-2s-8x8-2p-2f-v3");
    assert_eq!(json["episodes"], 3);
    assert_eq!(json["seed"], 0);
    for c in ["oracle", "noisy", "filtered", "rounded"] {
        let r = &json["conditions"][c];
        assert!(
            r["mean_return"].is_number() && r["mean_length"].is_number(),
            "{c}: {r}"
        );
        let ci = r["ci95"].as_array().unwrap();
        assert!(ci[0].as_f64().unwrap() <= ci[1].as_f64().unwrap());
    }
    assert!(json["conditions"]["filtered"]["estimation"]["state_exact_rate"].is_number());
    assert!(json["conditions"]["oracle"].get("estimation").is_none());
    // The file says how it was made: schema, build, and the full config.
    assert_eq!(json["schema_version"], 1);
    assert_eq!(json["build"]["pfmarl_version"], env!("CARGO_PKG_VERSION"));
    assert!(!json["build"]["isa"].as_array().unwrap().is_empty());
    assert_eq!(json["config"]["noise"]["sigma"], 0.5);
    assert_eq!(json["config"]["filter"]["particles"], 64);
    assert_eq!(json["config"]["filter"]["mutation"]["step"], 0.5);
    assert_eq!(json["config"]["threads"], 2);
    assert_eq!(json["config"]["mask"], "env");
    // Per-episode returns, whose mean is the reported one.
    let returns = json["conditions"]["noisy"]["episode_returns"]
        .as_array()
        .unwrap();
    assert_eq!(returns.len(), 3);
    let mean = returns.iter().map(|r| r.as_f64().unwrap()).sum::<f64>() / 3.0;
    assert!((mean - json["conditions"]["noisy"]["mean_return"].as_f64().unwrap()).abs() < 1e-12);
    // The plots' font is bundled, so they are drawn on any machine.
    for f in [
        "returns.png",
        "returns.svg",
        "estimation.png",
        "estimation.svg",
    ] {
        let len = std::fs::metadata(dir.join(f)).map(|m| m.len()).unwrap_or(0);
        assert!(len > 1000, "{f}: {len} bytes");
    }
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn experiment_writes_its_table_and_refuses_unknown_conditions() {
    let dir = std::env::temp_dir().join(format!("pfmarl-exp-{}", std::process::id()));
    let out = dir.to_str().unwrap();
    let (code, stdout, stderr) = pfmarl(&[
        "experiment",
        "--envs",
        "Foraging-8x8-2p-2f-v3,rware-tiny-2ag-v2",
        "--conditions",
        "noisy,filtered-mean:4",
        "--seeds",
        "2",
        "--steps",
        "2048",
        "--rware-steps",
        "512",
        "--eval-episodes",
        "2",
        "--particles",
        "32",
        "--out",
        out,
    ]);
    assert_eq!(code, 0, "{stderr}");
    let md = std::fs::read_to_string(dir.join("experiment.md")).unwrap();
    assert!(
        md.starts_with("| env | condition | mean final return |"),
        "{md}"
    );
    assert!(md.contains("| acting on filtered (MAP) |"), "{md}");
    for row in [
        "| Foraging-8x8-2p-2f-v3 | noisy |",
        "| Foraging-8x8-2p-2f-v3 | filtered-mean:4 |",
    ] {
        assert!(
            md.contains(row) && stdout.contains(row),
            "{row} missing: {md}"
        );
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("experiment.json")).unwrap())
            .unwrap();
    assert_eq!(json["schema_version"], 1);
    assert_eq!(json["config"]["seeds"], 2);
    let cells = &json["rows"];
    assert_eq!(cells[1]["on_filtered"].as_array().unwrap().len(), 2);
    // Each env family trains for its own budget, in whole rollouts of 16 envs x 64 steps.
    assert_eq!(cells[0]["env_steps"], 2048);
    assert_eq!(cells[2]["env"], "rware-tiny-2ag-v2");
    assert_eq!(cells[2]["env_steps"], 1024);
    let _ = std::fs::remove_dir_all(&dir);

    let (code, _, stderr) = pfmarl(&["experiment", "--conditions", "oracle,psychic", "--out", out]);
    assert_eq!(code, 2);
    assert!(stderr.contains("unknown condition 'psychic'"), "{stderr}");
}

#[test]
fn bench_json_reports_the_workload_and_refuses_a_bad_beta() {
    let args = [
        "bench",
        "--json",
        "--updates",
        "2",
        "--filters",
        "2",
        "--particles",
        "256",
        "--beta",
        "1",
    ];
    let (code, stdout, stderr) = pfmarl(&args);
    assert_eq!(code, 0, "{stderr}");
    let report: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(report["env"], "Foraging-2s-8x8-2p-2f-v3");
    assert_eq!(report["particles"], 256);
    assert_eq!(report["filters"], 2);
    assert_eq!(report["beta"], 1.0);
    assert!(report["updates_per_s"].as_f64().unwrap() > 0.0);
    // Fixed work times the main bank only: its update times, no one-thread figures.
    assert!(report["update_us"]["p50"].as_f64().unwrap() > 0.0);
    assert!(report["update_us_1t"].is_null());
    assert_eq!(report["rounds_updates_per_s_1t"], serde_json::json!([]));
    for bad in ["0", "1.5", "nan"] {
        let (code, _, stderr) = pfmarl(&["bench", "--updates", "1", "--beta", bad]);
        assert_eq!(code, 2, "beta {bad}");
        assert!(stderr.contains("beta"), "{stderr}");
    }
    // No update timed would report NaN rates: refused like the other empty counts.
    let (code, stdout, stderr) = pfmarl(&["bench", "--updates", "0"]);
    assert_eq!(code, 2, "{stdout}");
    assert!(stderr.contains("--updates must be at least 1"), "{stderr}");
}

#[test]
fn envs_lists_every_registered_id_with_its_shape() {
    let (code, stdout, _) = pfmarl(&["envs"]);
    assert_eq!(code, 0);
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 1 + 1920 + 224);
    // Foraging-2s-8x8-2p-2f-v3: 2 agents, 3 x (2 food + 2 agents) entries, 6 actions.
    let row = lines
        .iter()
        .find(|l| l.starts_with("Foraging-2s-8x8-2p-2f-v3 "))
        .unwrap();
    assert_eq!(
        row.split_whitespace().collect::<Vec<_>>()[1..],
        ["2", "12", "6"]
    );
    // rware-tiny-2ag-v2: 7 self entries + 9 cells x (5 agent + 2 shelf) = 71, 5 actions.
    let (_, stdout, _) = pfmarl(&["envs", "--family", "rware"]);
    let row = stdout
        .lines()
        .find(|l| l.starts_with("rware-tiny-2ag-v2 "))
        .unwrap();
    assert_eq!(
        row.split_whitespace().collect::<Vec<_>>()[1..],
        ["2", "71", "5"]
    );
    assert_eq!(stdout.lines().count(), 1 + 224);
    let (code, _, stderr) = pfmarl(&["envs", "--family", "mujoco"]);
    assert_eq!(code, 2);
    assert!(stderr.contains("expected lbf or rware"), "{stderr}");
}

#[test]
fn runs_that_cannot_fit_the_machine_are_refused_at_once_with_the_need() {
    use std::time::{Duration, Instant};
    for (args, want) in [
        (
            &["bench", "--particles", "1000000000"][..],
            "64 filters x 1000000000 particles (4 banks) need about ",
        ),
        (
            &[
                "eval",
                "--env",
                "Foraging-2s-8x8-2p-2f-v3",
                "--particles",
                "100000000",
                "--episodes",
                "200",
            ][..],
            "200 filters x 100000000 particles need about ",
        ),
        (
            &[
                "eval",
                "--env",
                "Foraging-2s-8x8-2p-2f-v3",
                "--threads",
                "100000",
            ][..],
            "100000 threads is more than 4x this machine's",
        ),
        (
            &["bench", "--filters", "100000000"][..],
            "100000000 filters x 4096 particles (4 banks) need about ",
        ),
        (
            &[
                "train",
                "--env",
                "Foraging-2s-8x8-2p-2f-v3",
                "--threads",
                "100000",
                "--out",
                "/tmp/pfmarl-never",
            ][..],
            "100000 threads is more than 4x",
        ),
    ] {
        let t0 = Instant::now();
        let (code, _, stderr) = pfmarl(args);
        assert!(
            t0.elapsed() < Duration::from_secs(1),
            "{args:?} took {:?}",
            t0.elapsed()
        );
        assert_eq!(code, 2, "{args:?}: {stderr}");
        assert!(stderr.contains(want), "{args:?}: {stderr}");
        assert!(stderr.contains("lower --"), "{args:?}: {stderr}");
    }
    // --max-memory lowers the limit (and a bad size is refused).
    let (code, _, stderr) = pfmarl(&[
        "--max-memory",
        "1M",
        "bench",
        "--filters",
        "8",
        "--particles",
        "4096",
    ]);
    assert_eq!(code, 2);
    assert!(
        stderr.contains("the memory limit is 1.0 MB (--max-memory)"),
        "{stderr}"
    );
    let (code, _, stderr) = pfmarl(&["--max-memory", "lots", "envs"]);
    assert_eq!(code, 2);
    assert!(
        stderr.contains("cannot read the memory size 'lots'"),
        "{stderr}"
    );
}

#[test]
fn a_trained_policy_evaluates_into_a_results_file() {
    let dir = std::env::temp_dir().join(format!("pfmarl-trained-{}", std::process::id()));
    let (train_dir, eval_dir) = (dir.join("train"), dir.join("eval"));
    let (code, _, stderr) = pfmarl(&[
        "train",
        "--env",
        "Foraging-8x8-2p-2f-v3",
        "--condition",
        "noisy",
        "--steps",
        "1024",
        "--envs",
        "16",
        "--out",
        train_dir.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stderr}");
    let train: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(train_dir.join("train.json")).unwrap())
            .unwrap();
    assert_eq!(train["schema_version"], 1);
    assert_eq!(train["config"]["condition"], "noisy");
    assert_eq!(train["config"]["steps"], 1024);
    let (code, _, stderr) = pfmarl(&[
        "eval",
        "--env",
        "Foraging-8x8-2p-2f-v3",
        "--policy",
        train_dir.to_str().unwrap(),
        "--episodes",
        "3",
        "--particles",
        "32",
        "--conditions",
        "oracle,filtered",
        "--out",
        eval_dir.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stderr}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(eval_dir.join("results.json")).unwrap())
            .unwrap();
    assert_eq!(json["trained_on"], "noisy");
    assert_eq!(json["trained_env_steps"], 1024);
    assert_eq!(json["config"]["episodes"], 3);
    for c in ["oracle", "filtered"] {
        let r = &json["conditions"][c];
        assert_eq!(r["episodes"], 3, "{c}: {r}");
        let (lo, mean, hi) = (
            r["ci95"][0].as_f64().unwrap(),
            r["mean_return"].as_f64().unwrap(),
            r["ci95"][1].as_f64().unwrap(),
        );
        assert!(lo <= mean && mean <= hi, "{c}: {r}");
        let returns = r["episode_returns"].as_array().unwrap();
        assert_eq!(returns.len(), 3, "{c}: {r}");
        let sum: f64 = returns.iter().map(|x| x.as_f64().unwrap()).sum();
        assert!((sum / 3.0 - mean).abs() < 1e-12, "{c}: {r}");
    }
    // A policy trained without a filter is evaluated with the default one.
    assert!(
        json["config"]["filter"]["variant"]["guided"].is_object(),
        "{}",
        json["config"]["filter"]
    );
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn a_policy_trained_on_a_filter_is_evaluated_on_that_filter_unless_asked() {
    let dir = std::env::temp_dir().join(format!("pfmarl-trained-on-{}", std::process::id()));
    let train_dir = dir.join("train");
    let (code, _, stderr) = pfmarl(&[
        "train",
        "--env",
        "Foraging-8x8-2p-2f-v3",
        "--condition",
        "filtered",
        "--variant",
        "paper",
        "--particles",
        "32",
        "--steps",
        "512",
        "--envs",
        "8",
        "--eval-episodes",
        "2",
        "--out",
        train_dir.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stderr}");
    let policy: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(train_dir.join("policy.json")).unwrap())
            .unwrap();
    assert_eq!(policy["filter_variant"], "paper");
    for (asked, want) in [(None, "paper"), (Some("guided"), "guided")] {
        let out = dir.join(format!("eval-{want}"));
        let mut args = vec![
            "eval",
            "--env",
            "Foraging-8x8-2p-2f-v3",
            "--policy",
            train_dir.to_str().unwrap(),
            "--episodes",
            "2",
            "--particles",
            "32",
            "--conditions",
            "filtered",
            "--out",
            out.to_str().unwrap(),
        ];
        if let Some(v) = asked {
            args.extend(["--variant", v]);
        }
        let (code, stdout, stderr) = pfmarl(&args);
        assert_eq!(code, 0, "{stderr}");
        assert!(stdout.contains(&format!("{want} filter")), "{stdout}");
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap())
                .unwrap();
        let variant = &json["config"]["filter"]["variant"];
        let name = variant.as_str().or_else(|| {
            variant
                .as_object()
                .and_then(|o| o.keys().next())
                .map(|k| k.as_str())
        });
        assert_eq!(name, Some(want), "{variant}");
    }
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn sweep_runs_every_point_of_a_grid_and_refuses_a_lopsided_one() {
    let dir = std::env::temp_dir().join(format!("pfmarl-grid-{}", std::process::id()));
    let (code, stdout, stderr) = pfmarl(&[
        "sweep",
        "--param",
        "sigma",
        "--values",
        "0.5,1",
        "--param",
        "particles",
        "--values",
        "32,64",
        "--variant",
        "guided",
        "--episodes",
        "2",
        "--conditions",
        "filtered",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{stderr}");
    assert!(
        stdout.contains("| sigma | particles | oracle |"),
        "{stdout}"
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("sweep.json")).unwrap()).unwrap();
    assert_eq!(json["params"], serde_json::json!(["sigma", "particles"]));
    let runs = json["runs"].as_array().unwrap();
    let points: Vec<(f64, u64)> = runs
        .iter()
        .map(|r| {
            let c = &r["config"];
            // Each run's config is its point, and sigma rescales the guided likelihood:
            // scale = 0.25 / (2 sigma^2).
            let sigma = c["noise"]["sigma"].as_f64().unwrap();
            let scale = c["filter"]["variant"]["guided"]["scale"].as_f64().unwrap();
            assert!((scale - 0.125 / (sigma * sigma)).abs() < 1e-6, "{c}");
            (sigma, c["filter"]["particles"].as_u64().unwrap())
        })
        .collect();
    assert_eq!(points, [(0.5, 32), (0.5, 64), (1.0, 32), (1.0, 64)]);
    let _ = std::fs::remove_dir_all(dir);
    let (code, _, stderr) = pfmarl(&[
        "sweep", "--param", "sigma", "--values", "1", "--param", "beta",
    ]);
    assert_eq!(code, 2, "{stderr}");
    assert!(
        stderr.contains("give each --param its own --values"),
        "{stderr}"
    );
    // A guided parameter with the paper variant, alpha with the guided one (the
    // default), or a bad value at any point, is refused before the first run prints
    // anything.
    for (args, want) in [
        (
            &[
                "--variant",
                "paper",
                "--param",
                "tempering",
                "--values",
                "0.5",
            ][..],
            "tempering is a parameter of the guided variant",
        ),
        (
            &["--param", "alpha", "--values", "0.5"][..],
            "alpha is a parameter of the paper variant",
        ),
        (
            &[
                "--variant",
                "guided",
                "--param",
                "sigma",
                "--values",
                "0.5,1",
                "--param",
                "propose-early",
                "--values",
                "4,1.5",
            ][..],
            "propose-early = 1.5: expected a whole number",
        ),
        // Out of its range (checked by the filter's validation, not the parameter).
        (
            &["--param", "dither", "--values", "0.5,-1"][..],
            "dither = -1: guided variant: dither = -1 must be finite and >= 0",
        ),
        // More memory than the machine has.
        (
            &["--param", "particles", "--values", "500,2e9"][..],
            "particles = 2000000000: 2 filters x 2000000000 particles need",
        ),
    ] {
        let (code, stdout, stderr) = pfmarl(&[&["sweep", "--episodes", "2"][..], args].concat());
        assert_ne!(code, 0, "{args:?}");
        assert!(stderr.contains(want), "{args:?}: {stderr}");
        // A row holds its rates in percent; the header does not.
        assert!(!stdout.contains('%'), "{args:?} ran a point: {stdout}");
    }
}

#[test]
fn a_config_file_sets_options_and_flags_override_it() {
    let dir = std::env::temp_dir().join(format!("pfmarl-cli-config-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("eval");
    let file = dir.join("eval.toml");
    std::fs::write(
        &file,
        format!(
            "episodes = 7\nnoise-sigma = 1.25\nconditions = [\"oracle\", \"filtered\"]\nparticles = 128\nout = {:?}\n",
            out.display().to_string()
        ),
    )
    .unwrap();
    let (code, stdout, stderr) = pfmarl(&[
        "eval",
        "--config",
        file.to_str().unwrap(),
        "--episodes",
        "3",
    ]);
    assert_eq!(code, 0, "{stderr}");
    assert!(stdout.contains("3 episodes per condition"), "{stdout}");
    // The header says the guided filter's settings for the noise, by hand: at sigma 1.25
    // the tempering is 0.25 x 1.25 (0.313 to three places) and the dither 4 x 1.25 - 1.
    assert!(
        stdout.contains("guided filter (tempering 0.313, dither 4), J = 128"),
        "{stdout}"
    );
    let doc: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    assert_eq!(doc["config"]["episodes"], 3, "the flag wins");
    assert_eq!(
        doc["config"]["noise"]["sigma"], 1.25,
        "the file fills the rest"
    );
    assert_eq!(doc["config"]["filter"]["particles"], 128);
    let mut conditions: Vec<&str> = doc["conditions"]
        .as_object()
        .unwrap()
        .keys()
        .map(String::as_str)
        .collect();
    conditions.sort_unstable();
    assert_eq!(conditions, ["filtered", "oracle"]);
    // A misspelt key and a value of the wrong type name the file and the key.
    std::fs::write(&file, "epsiodes = 3\n").unwrap();
    let (code, _, stderr) = pfmarl(&["eval", "--config", file.to_str().unwrap()]);
    assert_eq!(code, 2);
    assert!(
        stderr.contains("eval.toml: 'epsiodes' is not an option of `pfmarl eval`"),
        "{stderr}"
    );
    std::fs::write(&file, "steps = \"many\"\n").unwrap();
    let (code, _, stderr) = pfmarl(&["train", "--config", file.to_str().unwrap()]);
    assert_eq!(code, 2);
    assert!(stderr.contains("bad value for 'steps'"), "{stderr}");
    // A required option may come from the file.
    let (code, _, stderr) = pfmarl(&["train", "--steps", "10"]);
    assert_eq!(code, 2);
    assert!(stderr.contains("--out is required"), "{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn experiment_flags_default_to_the_default_plan() {
    let dir = std::env::temp_dir().join(format!("pfmarl-plan-{}", std::process::id()));
    let (code, stdout, stderr) =
        pfmarl(&["experiment", "--dry-run", "--out", dir.to_str().unwrap()]);
    assert_eq!(code, 0, "{stderr}");
    assert!(
        stdout.contains("| 35 | rware-tiny-2ag-v2.rounded.s2 | yes | no |"),
        "{stdout}"
    );
    let text = std::fs::read_to_string(dir.join("plan.json")).unwrap();
    let plan: pfmarl::rl::plan::Plan = serde_json::from_str(&text).unwrap();
    assert_eq!(plan, pfmarl::rl::plan::Plan::default());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn output_into_a_reader_that_stops_early_ends_quietly() {
    use std::io::Read;
    use std::process::Stdio;
    let mut child = Command::new(env!("CARGO_BIN_EXE_pfmarl"))
        .args(["experiment", "--dry-run", "--seeds", "2000", "--out"])
        .arg(std::env::temp_dir().join(format!("pfmarl-pipe-{}", std::process::id())))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Read one chunk of the 24,000-line listing, then close the pipe.
    let mut first = [0u8; 64];
    let n = child.stdout.as_mut().unwrap().read(&mut first).unwrap();
    assert!(n > 0);
    drop(child.stdout.take());
    let mut stderr = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut stderr)
        .unwrap();
    child.wait().unwrap();
    assert!(!stderr.contains("panicked"), "{stderr}");
    let _ = std::fs::remove_dir_all(
        std::env::temp_dir().join(format!("pfmarl-pipe-{}", std::process::id())),
    );
}

#[test]
fn a_policy_folder_is_named_in_the_error_and_sweep_refuses_a_trained_one() {
    let dir = std::env::temp_dir().join(format!("pfmarl-policy-dir-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let d = dir.to_str().unwrap();
    let (code, _, stderr) = pfmarl(&["eval", "--policy", d, "--episodes", "1"]);
    assert_eq!(code, 2);
    assert!(
        stderr.contains("the folder holds no policy.json"),
        "{stderr}"
    );
    // Sweep runs heuristics only; a checkpoint is refused before anything runs, not
    // read as an unknown heuristic.
    std::fs::write(dir.join("policy.json"), "{}").unwrap();
    let args = [
        "sweep", "--policy", d, "--param", "sigma", "--values", "0.5",
    ];
    let (code, stdout, stderr) = pfmarl(&args);
    assert_eq!(code, 2, "{stdout}");
    assert!(stderr.contains("sweep runs the heuristics"), "{stderr}");
    assert!(!stderr.contains("unknown heuristic"), "{stderr}");
    let (code, _, stderr) = pfmarl(&["eval", "--policy", "H7", "--episodes", "1"]);
    assert_eq!(code, 2);
    assert!(
        stderr.contains("expected one of H1, H2, H3, H4, or the folder of a policy"),
        "{stderr}"
    );
    let _ = std::fs::remove_dir_all(dir);
}
