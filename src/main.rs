//! The `pfmarl` command line: `demo` (the default job) and `replay` (check recordings of LBF and RWARE).

use clap::{Parser, Subcommand};
use pfmarl::alloc_count::{CountingAllocator, allocations};
use pfmarl::benchmark::{self, BenchConfig};
use pfmarl::envs::lbf::heuristics::HeuristicKind;
use pfmarl::envs::lbf::{LbfSpec, parse_lbf_id};
use pfmarl::filter::{FilterConfig, NoiseModel};
use pfmarl::harness::{self, Condition, EstimateKind, EvalConfig};
use pfmarl::reference::{collect_files, replay_file};
use pfmarl::rollout::{EpisodeStats, run_lbf_episode};
use std::path::PathBuf;
use std::process::ExitCode;

/// Counts heap allocations so `pfmarl bench` can report allocations per update.
#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

/// Particle-filter state estimation for multi-agent RL, on exact ports of
/// Level-Based Foraging (lbforaging 2.0.0) and the Multi-Robot Warehouse (rware 2.0.0).
#[derive(Parser)]
#[command(name = "pfmarl", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
    /// The memory a run may use, e.g. 8G or 512M (default: the machine's available
    /// memory). Runs that would need more are refused before they allocate.
    #[arg(long, global = true, value_name = "SIZE")]
    max_memory: Option<String>,
}

#[derive(Parser, Clone)]
struct EvalArgs {
    /// A registered lbforaging id (Foraging-...) or rware id (rware-...).
    #[arg(long, default_value = "Foraging-2s-8x8-2p-2f-v3")]
    env: String,
    /// Heuristics, assigned to agents in turn (e.g. H1 or H1,H4), or the folder of a
    /// policy trained by `pfmarl train` (its policy.json).
    #[arg(long, default_value = "H1", value_delimiter = ',')]
    policy: Vec<String>,
    /// Gaussian noise sigma on every observation entry.
    #[arg(long, default_value_t = 0.5, allow_negative_numbers = true)]
    noise_sigma: f32,
    /// Probability that a visible entity is reported as unseen (LBF).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    miss_prob: f32,
    /// Probability that a binary observation feature is inverted (RWARE: all but x, y).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    flip_prob: f32,
    /// Particles per filter (J).
    #[arg(long, default_value_t = 1024)]
    particles: usize,
    /// Weight memory alpha of Eq. 3, in [0, 1).
    #[arg(long, default_value_t = 0.5, allow_negative_numbers = true)]
    alpha: f32,
    /// Fraction kept per update beta, in (0, 1].
    #[arg(long, default_value_t = 0.5, allow_negative_numbers = true)]
    beta: f32,
    /// The estimate the filtered agents act on: map or mode.
    #[arg(long, default_value = "map")]
    estimate: String,
    /// With a trained --policy DIR: what the filtered condition hands it, map or
    /// mean[:K] (default: what it was trained on).
    #[arg(long)]
    filtered_input: Option<String>,
    /// Episodes per condition.
    #[arg(long, default_value_t = 200)]
    episodes: usize,
    /// Seed (episode k resets with seed + k; noise, policies and filters derive from it).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Threads of the filter bank.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Conditions to run.
    #[arg(
        long,
        default_value = "oracle,noisy,filtered,rounded",
        value_delimiter = ','
    )]
    conditions: Vec<String>,
    /// Folder for results.json (created if missing).
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(Subcommand)]
enum Command {
    /// A short evaluation on Foraging-2s-8x8-2p-2f-v3: H1 agents acting on the clean,
    /// the noisy (sigma 0.5), the filtered and the rounded observation, as a table.
    ///
    /// The same as `pfmarl eval` with its defaults and 100 episodes; then a table
    /// of the four heuristics on clean observations.
    Demo {
        /// Episodes per condition.
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        /// Seed of the first episode (episode k resets with seed + k).
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Rewards of agents acting on the clean (oracle), noisy, filtered and rounded
    /// observation, on the same env seeds; prints a Markdown table, writes results.json.
    ///
    /// filtered: each agent acts on h_j(estimate), the exact observation of the
    /// filter's estimate (MAP or weighted mode); rounded: the noisy observation
    /// rounded and clipped to the valid range. Estimation quality is measured
    /// against the true state every step.
    Eval(EvalArgs),
    /// Runs `eval` for each value of one parameter and prints one table.
    ///
    /// --param sigma|particles|alpha|beta|step|attribute|redraw (the last three are the
    /// mutation rates) with --values (comma list); every other
    /// option is an `eval` option and stays fixed. Writes sweep.json with --out.
    Sweep {
        /// The parameter to sweep: sigma, particles, alpha, beta, or a mutation rate (step, attribute, redraw).
        #[arg(long)]
        param: String,
        /// Its values, comma separated.
        #[arg(long, value_delimiter = ',', required = true)]
        values: Vec<f64>,
        /// The fixed evaluation options.
        #[command(flatten)]
        eval: EvalArgs,
    },
    /// Measure particle-updates per second of a filter bank.
    ///
    /// The reference workload: 64 filters x 4096 particles on
    /// Foraging-2s-8x8-2p-2f-v3, sigma 0.5, on heuristic (H1) trajectories recorded
    /// first. The SIMD bank on --threads, the SIMD bank on 1 thread and the scalar
    /// reference path on 1 thread are alternated round by round, and with them
    /// --threads one-thread banks run side by side on plain threads (what the machine
    /// gives that many threads when they share nothing); medians are shown, with the
    /// spread of single bank-update times (a shared host slows some; the JSON also has
    /// every round's rate). The banks time their updates (two clock reads per filter
    /// update), so the report also splits a bank update's time: one filter update in
    /// each bank, the bank's own cost (hand-out, claiming, the wait for the last
    /// filter), and the share of time beyond the median update (updates a stalled vCPU
    /// held up).
    Bench {
        /// An LBF id (`Foraging-...`) or an RWARE id (`rware-...`); `pfmarl envs` lists them.
        #[arg(long, default_value = "Foraging-2s-8x8-2p-2f-v3")]
        env: String,
        /// Filters in the bank.
        #[arg(long, default_value_t = 64)]
        filters: usize,
        /// Particles per filter.
        #[arg(long, default_value_t = 4096)]
        particles: usize,
        /// Fraction of particles kept each update, in (0, 1]; 1 turns the refill
        /// off (the kernels, weights and selection alone). Default: the filter's.
        #[arg(long, default_value_t = pfmarl::filter::FilterConfig::default().beta)]
        beta: f32,
        /// Threads of the main variant.
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Observation noise sigma.
        #[arg(long, default_value_t = 0.5)]
        sigma: f32,
        /// Run exactly N bank updates of the main variant only (fixed work, to time the process from outside).
        #[arg(long)]
        updates: Option<usize>,
        /// Alternation rounds.
        #[arg(long, default_value_t = 5)]
        rounds: usize,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
        /// Also show where a filter update's time goes, phase by phase (motion and
        /// logits, blend, selection, compaction, refill), from in-process timers, and the
        /// hardware counters (instructions, cycles, cache misses per particle-update)
        /// of the one-thread bank where the machine gives them.
        #[arg(long)]
        profile: bool,
    },
    /// Train a shared PPO policy (independent PPO, agent one-hot in the input) on an
    /// LBF or RWARE id under one observation condition, over B envs in lock step with their
    /// filter bank. Writes curve.csv, curve.{png,svg}, policy.json (format pfmarl-ppo/1)
    /// and train.json (the curve, throughput and a final evaluation over held episodes).
    Train {
        /// A registered lbforaging or rware id.
        #[arg(long, default_value = "Foraging-2s-8x8-2p-2f-v3")]
        env: String,
        /// What the agents see: oracle, noisy, filtered or rounded.
        #[arg(long, default_value = "oracle")]
        condition: String,
        /// Gaussian noise sigma on every observation entry.
        #[arg(long, default_value_t = 0.5, allow_negative_numbers = true)]
        noise_sigma: f32,
        /// Total env steps (summed over the envs).
        #[arg(long, default_value_t = 200_000)]
        steps: u64,
        /// Envs stepped in lock step.
        #[arg(long, default_value_t = 16)]
        envs: usize,
        /// Particles per filter (filtered condition).
        #[arg(long, default_value_t = 1024)]
        particles: usize,
        /// What the filtered condition hands the policy: map (the MAP particle's exact
        /// observation) or mean[:K] (the weighted mean of the exact observations of the
        /// K heaviest particles; K = 32 by default).
        #[arg(long, default_value = "map")]
        filtered_input: String,
        /// Steps per env per PPO rollout.
        #[arg(long, default_value_t = 64)]
        rollout: usize,
        /// Adam step size.
        #[arg(long, default_value_t = 3e-4)]
        lr: f32,
        /// Held-out episodes of the final evaluation.
        #[arg(long, default_value_t = 100)]
        eval_episodes: usize,
        /// Seed (envs, noise, policy, filters).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Threads of the filter bank.
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Output folder (created if missing).
        #[arg(long)]
        out: PathBuf,
    },
    /// The paper's comparison in one command: train PPO under each condition with
    /// several seeds on each env, then write experiment.md (mean final return with a
    /// 95% interval over seeds, and the same policies acting on the filter's MAP input),
    /// experiment.json and curves_<env>.{png,svg} to --out.
    Experiment {
        /// Env ids, LBF or RWARE (the paper's three by default).
        #[arg(
            long,
            default_value = "Foraging-2s-8x8-2p-2f-v3,Foraging-2s-10x10-3p-3f-v3,rware-tiny-2ag-v2",
            value_delimiter = ','
        )]
        envs: Vec<String>,
        /// Conditions: oracle, noisy, filtered (the MAP particle's observation),
        /// filtered-mean[:K] (the weighted mean observation of the K heaviest
        /// particles, K = 32 by default) and rounded.
        #[arg(
            long,
            default_value = "oracle,noisy,filtered,rounded",
            value_delimiter = ','
        )]
        conditions: Vec<String>,
        /// Seeds per env and condition.
        #[arg(long, default_value_t = 3)]
        seeds: u64,
        /// Env steps per run on LBF ids.
        #[arg(long, default_value_t = 300_000)]
        steps: u64,
        /// Env steps per run on RWARE ids (sparse rewards: PPO needs about 2M to learn
        /// tiny-2ag from exact observations).
        #[arg(long, default_value_t = 3_000_000)]
        rware_steps: u64,
        /// Observation noise sigma.
        #[arg(long, default_value_t = 0.5, allow_negative_numbers = true)]
        noise_sigma: f32,
        /// Envs per run.
        #[arg(long, default_value_t = 16)]
        envs_per_run: usize,
        /// Particles per filter.
        #[arg(long, default_value_t = 1024)]
        particles: usize,
        /// Held episodes per final evaluation.
        #[arg(long, default_value_t = 200)]
        eval_episodes: usize,
        /// Threads of the filter bank.
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
    },
    /// Replay reference trajectories against the Rust env and report every mismatch.
    ///
    /// Accepts lbf-ref-jsonl-v1 files (scripts/record_lbf.py), rware-trajectory/1
    /// files and RWARE case files (scripts/record_rware.py), plain or gzip, and
    /// folders of them; the first line says which. Checks the map and the reset
    /// state against reset(seed), then every step from its recorded state_before:
    /// effective actions, rewards (bit-exact), flags, deliveries, the state
    /// after (numpy RNG state included) and every observation. The last line is
    /// `replay: <N> steps, <M> mismatches`. Exit status: 0 when nothing differs,
    /// 1 on mismatches, 2 when a file cannot be read or is malformed.
    Replay {
        /// Files or folders (every *.jsonl and *.jsonl.gz below a folder).
        #[arg(required = true)]
        paths: Vec<PathBuf>,
        /// Print only the summary, not each mismatch.
        #[arg(long)]
        quiet: bool,
    },
    /// List every registered env id with its agents, observation length and actions.
    ///
    /// These are the ids every command (and the Python module) accepts: lbforaging's
    /// vector-observation ids, then rware's. --family lbf|rware narrows the list.
    Envs {
        /// Only this family: lbf or rware.
        #[arg(long)]
        family: Option<String>,
    },
}

fn main() -> ExitCode {
    let missing = pfmarl::cpu::missing_features();
    if !missing.is_empty() {
        eprintln!("error: {}", pfmarl::cpu::refusal(&missing));
        return ExitCode::from(2);
    }
    let cli = Cli::parse();
    if let Some(text) = &cli.max_memory {
        match pfmarl::budget::parse_size(text) {
            Ok(bytes) => pfmarl::budget::set_memory_limit(Some(bytes)),
            Err(e) => return fail(&e.to_string()),
        }
    }
    match cli.command {
        Command::Demo { episodes, seed } => {
            let args = EvalArgs::parse_from([
                "eval",
                "--episodes",
                &episodes.to_string(),
                "--seed",
                &seed.to_string(),
            ]);
            let code = eval(&args);
            if code == ExitCode::SUCCESS {
                println!();
                heuristics_table("Foraging-2s-8x8-2p-2f-v3", 20, seed)
            } else {
                code
            }
        }
        Command::Eval(args) => eval(&args),
        Command::Sweep {
            param,
            values,
            eval,
        } => sweep(&param, &values, &eval),
        Command::Replay { paths, quiet } => replay(&paths, quiet),
        Command::Envs { family } => list_envs(family.as_deref()),
        Command::Experiment {
            envs,
            conditions,
            seeds,
            steps,
            rware_steps,
            noise_sigma,
            envs_per_run,
            particles,
            eval_episodes,
            threads,
            out,
        } => {
            let mut parsed = Vec::new();
            for name in &conditions {
                match name.parse::<pfmarl::rl::experiment::Arm>() {
                    Ok(arm) => parsed.push(arm),
                    Err(e) => return fail(&e),
                }
            }
            let cfg = pfmarl::rl::experiment::ExperimentConfig {
                envs,
                conditions: parsed,
                seeds,
                steps,
                rware_steps,
                sigma: noise_sigma,
                envs_per_run,
                threads,
                particles,
                eval_episodes,
                out,
            };
            let runs = (cfg.envs.len() * cfg.conditions.len()) as u64 * cfg.seeds;
            let bar = indicatif::ProgressBar::new(runs);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "experiment {bar:30} run {pos}/{len} {msg}",
                )
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            let start = std::time::Instant::now();
            let result = pfmarl::rl::experiment::run(&cfg, &|msg| {
                bar.set_message(msg.to_string());
                bar.inc(1);
            });
            bar.finish_and_clear();
            match result {
                Ok(md) => {
                    print!("{md}");
                    println!(
                        "({:.0} s; wrote {}/experiment.{{md,json}} and curves_<env>.{{png,svg}})",
                        start.elapsed().as_secs_f64(),
                        cfg.out.display()
                    );
                    ExitCode::SUCCESS
                }
                Err(e) => fail(&e),
            }
        }
        Command::Train {
            env,
            condition,
            noise_sigma,
            steps,
            envs,
            particles,
            filtered_input,
            rollout,
            lr,
            eval_episodes,
            seed,
            threads,
            out,
        } => {
            let Some(&condition) = Condition::ALL
                .iter()
                .find(|c| c.name() == condition.to_ascii_lowercase())
            else {
                return fail(&format!(
                    "unknown condition '{condition}': expected oracle, noisy, filtered or rounded"
                ));
            };
            let filtered_input = match filtered_input.parse::<pfmarl::rl::train::FilteredInput>() {
                Ok(i) => i,
                Err(e) => return fail(&e),
            };
            let cfg = pfmarl::rl::train::TrainConfig {
                env,
                condition,
                filtered_input,
                noise: NoiseModel::gaussian(noise_sigma),
                steps,
                envs,
                seed,
                threads,
                filter: FilterConfig {
                    particles,
                    ..FilterConfig::default()
                },
                ppo: pfmarl::rl::ppo::PpoConfig {
                    rollout,
                    lr,
                    ..Default::default()
                },
                eval_episodes,
                progress: true,
            };
            train(&cfg, &out)
        }
        Command::Bench {
            env,
            filters,
            particles,
            beta,
            threads,
            sigma,
            updates,
            rounds,
            json,
            profile,
        } => {
            let cfg = BenchConfig {
                env,
                filters,
                particles,
                beta,
                threads,
                sigma,
                updates,
                rounds,
                seed: 0,
                profile,
            };
            bench(&cfg, json)
        }
    }
}

fn eval(args: &EvalArgs) -> ExitCode {
    if let [dir] = args.policy.as_slice() {
        let path = std::path::Path::new(dir).join("policy.json");
        if path.exists() {
            return eval_trained(args, &path);
        }
    }
    if args.filtered_input.is_some() {
        return fail(
            "--filtered-input applies to a trained policy (--policy DIR with a policy.json); heuristics use --estimate",
        );
    }
    let cfg = match eval_config(args) {
        Ok(cfg) => cfg,
        Err(e) => return fail(&e),
    };
    if let Err(e) = check_out_dir(args.out.as_deref()) {
        return fail(&e);
    }
    let start = std::time::Instant::now();
    let report = match harness::run(&cfg) {
        Ok(r) => r,
        Err(e) => return fail(&e.to_string()),
    };
    println!(
        "{}: {} episodes per condition, policies {}, noise sigma {}, J = {}, alpha {}, beta {}, estimate {:?}, seed {}",
        report.env,
        report.episodes,
        report.policies.join(","),
        report.noise_sigma,
        report.particles,
        report.alpha,
        report.beta,
        report.estimate,
        report.seed
    );
    println!();
    print!("{}", harness::markdown_table(&report));
    println!();
    let meaning = if report.env.starts_with("rware-") {
        "return = team sum of rewards (INDIVIDUAL: one per delivery); the heuristic plans on a \
         state decoded from the observation (oracle, noisy, rounded) or on the filter's estimate"
    } else {
        "return = team sum of normalised rewards, 1.0 = all food collected"
    };
    println!("({:.1} s; {meaning})", start.elapsed().as_secs_f64());
    if let Some(out) = &args.out {
        let path = out.join("results.json");
        if let Err(e) = std::fs::write(
            &path,
            serde_json::to_string_pretty(&report).unwrap_or_default(),
        ) {
            return fail(&format!("cannot write {}: {e}", path.display()));
        }
        println!("wrote {}", path.display());
        match harness::plots::plot_eval(&report, out) {
            Ok(()) => println!(
                "wrote {}/returns.{{png,svg}} and estimation.{{png,svg}}",
                out.display()
            ),
            Err(e) => eprintln!("warning: plots not written: {e}"),
        }
    }
    ExitCode::SUCCESS
}

/// Creates `out` and checks it can be written, before any long run.
fn check_out_dir(out: Option<&std::path::Path>) -> Result<(), String> {
    let Some(out) = out else { return Ok(()) };
    let probe = out.join(".pfmarl-write-test");
    std::fs::create_dir_all(out)
        .and_then(|_| std::fs::write(&probe, b""))
        .map_err(|e| format!("cannot write to --out {}: {e}", out.display()))?;
    let _ = std::fs::remove_file(probe);
    Ok(())
}

fn sweep(param: &str, values: &[f64], args: &EvalArgs) -> ExitCode {
    if let Err(e) = check_out_dir(args.out.as_deref()) {
        return fail(&e);
    }
    let base = match eval_config(args) {
        Ok(cfg) => cfg,
        Err(e) => return fail(&e),
    };
    let mut reports = Vec::new();
    let mut runs = Vec::new();
    println!(
        "{}: sweep of {param}, {} episodes per condition and value",
        base.env, base.episodes
    );
    println!();
    println!(
        "| {param} | oracle | noisy | filtered | rounded | filtered state exact | filtered obs exact | rounded obs exact |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for &v in values {
        let mut cfg = base.clone();
        match param {
            "sigma" => cfg.noise.sigma = v as f32,
            "particles" => cfg.filter.particles = v as usize,
            "alpha" => cfg.filter.alpha = v as f32,
            "beta" => cfg.filter.beta = v as f32,
            "step" => cfg.filter.mutation.step = v as f32,
            "attribute" => cfg.filter.mutation.attribute = v as f32,
            "redraw" => cfg.filter.mutation.redraw = v as f32,
            other => {
                return fail(&format!(
                    "unknown --param '{other}': expected sigma, particles, alpha, beta, step, attribute or redraw"
                ));
            }
        }
        cfg.progress = false;
        let report = match harness::run(&cfg) {
            Ok(r) => r,
            Err(e) => return fail(&format!("{param} = {v}: {e}")),
        };
        let cell = |name: &str| {
            report.conditions.get(name).map_or("-".to_string(), |r| {
                format!("{:.3} [{:.3}, {:.3}]", r.mean_return, r.ci95[0], r.ci95[1])
            })
        };
        let est = |name: &str, f: &dyn Fn(&harness::EstimationStats) -> Option<f64>| {
            report
                .conditions
                .get(name)
                .and_then(|r| r.estimation.as_ref())
                .and_then(f)
                .map_or("-".to_string(), |x| format!("{:.1}%", 100.0 * x))
        };
        println!(
            "| {v} | {} | {} | {} | {} | {} | {} | {} |",
            cell("oracle"),
            cell("noisy"),
            cell("filtered"),
            cell("rounded"),
            est("filtered", &|e| e.state_exact_rate),
            est("filtered", &|e| Some(e.observation_exact_rate)),
            est("rounded", &|e| Some(e.observation_exact_rate)),
        );
        reports.push(serde_json::json!({ "value": v, "report": &report }));
        runs.push((v, report));
    }
    if let Some(out) = &args.out {
        let path = out.join("sweep.json");
        let doc = serde_json::json!({ "param": param, "values": values, "runs": reports });
        if let Err(e) = std::fs::write(
            &path,
            serde_json::to_string_pretty(&doc).unwrap_or_default(),
        ) {
            return fail(&format!("cannot write {}: {e}", path.display()));
        }
        println!();
        println!("wrote {}", path.display());
        match harness::plots::plot_sweep(param, &runs, out) {
            Ok(()) => println!(
                "wrote {}/sweep_return.{{png,svg}} and sweep_estimation.{{png,svg}}",
                out.display()
            ),
            Err(e) => eprintln!("warning: plots not written: {e}"),
        }
    }
    ExitCode::SUCCESS
}

/// The evaluation config an `eval`/`sweep` command line asks for.
fn eval_config(args: &EvalArgs) -> Result<EvalConfig, String> {
    let policies = args
        .policy
        .iter()
        .map(|p| p.parse())
        .collect::<Result<Vec<HeuristicKind>, String>>()?;
    let estimate: EstimateKind = args.estimate.parse()?;
    let mut conditions = Vec::new();
    for name in &args.conditions {
        match Condition::ALL
            .iter()
            .find(|c| c.name() == name.to_ascii_lowercase())
        {
            Some(&c) => conditions.push(c),
            None => {
                return Err(format!(
                    "unknown condition '{name}': expected oracle, noisy, filtered or rounded"
                ));
            }
        }
    }
    Ok(EvalConfig {
        env: args.env.clone(),
        policies,
        noise: NoiseModel {
            sigma: args.noise_sigma,
            miss_prob: args.miss_prob,
            round: false,
            flip_prob: args.flip_prob,
        },
        filter: FilterConfig {
            particles: args.particles,
            alpha: args.alpha,
            beta: args.beta,
            ..FilterConfig::default()
        },
        estimate,
        episodes: args.episodes,
        seed: args.seed,
        threads: args.threads,
        conditions,
        progress: true,
    })
}

fn heuristics_table(id: &str, episodes: u64, seed: u64) -> ExitCode {
    let spec: LbfSpec = match parse_lbf_id(id).map(|c| c.validate()) {
        Ok(Ok(spec)) => spec,
        Ok(Err(e)) => return fail(&e.to_string()),
        Err(e) => return fail(&e.to_string()),
    };
    if episodes == 0 {
        return fail("--episodes must be at least 1");
    }
    println!(
        "{id}: {episodes} episodes per heuristic, reset seeds {seed}..{}",
        seed + episodes - 1
    );
    println!();
    println!("| policy | mean return | mean steps | foods collected | all food collected |");
    println!("|---|---|---|---|---|");
    for kind in HeuristicKind::ALL {
        let runs: Vec<EpisodeStats> = (0..episodes)
            .map(|k| run_lbf_episode(&spec, &[kind], seed + k, seed + k, 10_000))
            .collect();
        let mean =
            |f: &dyn Fn(&EpisodeStats) -> f64| runs.iter().map(f).sum::<f64>() / runs.len() as f64;
        let collected: usize = runs.iter().map(|r| r.foods_collected).sum();
        let spawned: usize = runs.iter().map(|r| r.foods_spawned).sum();
        let cleared = runs
            .iter()
            .filter(|r| r.foods_collected == r.foods_spawned)
            .count();
        println!(
            "| {kind} | {:.3} | {:.1} | {collected}/{spawned} | {cleared}/{} |",
            mean(&|r| r.team_return),
            mean(&|r| r.steps as f64),
            runs.len()
        );
    }
    println!();
    println!("return: team sum of normalised rewards (1.0 = every food collected)");
    ExitCode::SUCCESS
}

/// `pfmarl eval --policy DIR`: a trained policy under each asked condition.
fn eval_trained(args: &EvalArgs, path: &std::path::Path) -> ExitCode {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) => return fail(&format!("cannot read {}: {e}", path.display())),
    };
    let checkpoint: pfmarl::rl::ppo::Checkpoint = match serde_json::from_str(&text) {
        Ok(c) => c,
        Err(e) => {
            return fail(&format!(
                "{}: not a pfmarl-ppo/1 checkpoint: {e}",
                path.display()
            ));
        }
    };
    let mut agent = match pfmarl::rl::ppo::PpoAgent::from_checkpoint(&checkpoint) {
        Ok(a) => a,
        Err(e) => return fail(&format!("{}: {e}", path.display())),
    };
    let cfg = match eval_config(&EvalArgs {
        policy: vec!["H1".into()],
        ..args.clone()
    }) {
        Ok(c) => c,
        Err(e) => return fail(&e),
    };
    // The filtered condition hands over what the policy was trained on, unless asked.
    let filtered_input: pfmarl::rl::train::FilteredInput = match &args.filtered_input {
        Some(asked) => match asked.parse() {
            Ok(i) => i,
            Err(e) => return fail(&e),
        },
        None => match checkpoint.filtered_input.parse() {
            Ok(i) => i,
            Err(e) => return fail(&format!("{}: {e}", path.display())),
        },
    };
    println!(
        "{}: policy trained on {} observations ({} env steps), filtered input {}, {} episodes per condition, noise sigma {}, seed {}",
        cfg.env,
        checkpoint.condition,
        checkpoint.env_steps,
        filtered_input.name(),
        cfg.episodes,
        cfg.noise.sigma,
        cfg.seed
    );
    println!();
    println!("| condition | mean return | 95% CI |");
    println!("|---|---|---|");
    for &c in &cfg.conditions {
        match pfmarl::rl::train::evaluate(
            &mut agent,
            &cfg.env,
            c,
            cfg.noise,
            cfg.filter,
            filtered_input,
            cfg.episodes,
            cfg.seed,
            cfg.threads,
        ) {
            Ok(r) => println!(
                "| {} | {:.3} | [{:.3}, {:.3}] |",
                c.name(),
                r.mean,
                r.ci95[0],
                r.ci95[1]
            ),
            Err(e) => return fail(&e),
        }
    }
    ExitCode::SUCCESS
}

fn train(cfg: &pfmarl::rl::train::TrainConfig, out: &std::path::Path) -> ExitCode {
    if let Err(e) = std::fs::create_dir_all(out) {
        return fail(&format!("cannot create {}: {e}", out.display()));
    }
    let (agent, report) = match pfmarl::rl::train::train(cfg) {
        Ok(r) => r,
        Err(e) => return fail(&e),
    };
    let mut csv = String::from(
        "env_steps,update,episodes,mean_return,policy_loss,value_loss,entropy,clip_fraction\n",
    );
    for p in &report.curve {
        csv.push_str(&format!(
            "{},{},{},{},{},{},{},{}\n",
            p.env_steps,
            p.update,
            p.episodes,
            p.mean_return,
            p.stats.policy_loss,
            p.stats.value_loss,
            p.stats.entropy,
            p.stats.clip_fraction
        ));
    }
    let mut checkpoint = agent.checkpoint(&report.env, &report.condition, report.env_steps);
    checkpoint.filtered_input = report.filtered_input.clone();
    let writes = [
        ("curve.csv", csv),
        (
            "policy.json",
            serde_json::to_string(&checkpoint).unwrap_or_default(),
        ),
        (
            "train.json",
            serde_json::to_string_pretty(&report).unwrap_or_default(),
        ),
    ];
    for (name, text) in writes {
        if let Err(e) = std::fs::write(out.join(name), text) {
            return fail(&format!("cannot write {}: {e}", out.join(name).display()));
        }
    }
    let points: Vec<(f64, f64)> = report
        .curve
        .iter()
        .filter(|p| p.mean_return.is_finite())
        .map(|p| (p.env_steps as f64, p.mean_return))
        .collect();
    if let Err(e) = harness::plots::plot_curves(
        &out.join("curve"),
        &format!("{}: PPO on {} observations", report.env, report.condition),
        &[(cfg.condition, report.condition.clone(), points)],
    ) {
        eprintln!("warning: plot not written: {e}");
    }
    println!(
        "{} / {}: {} env steps in {:.1} s ({:.0} env steps/s); final return over {} held episodes {:.3} [{:.3}, {:.3}]",
        report.env,
        report.condition,
        report.env_steps,
        report.seconds,
        report.env_steps_per_s,
        cfg.eval_episodes,
        report.final_return,
        report.final_ci95[0],
        report.final_ci95[1]
    );
    println!(
        "wrote {}/{{curve.csv,curve.png,curve.svg,policy.json,train.json}}",
        out.display()
    );
    ExitCode::SUCCESS
}

fn replay(paths: &[PathBuf], quiet: bool) -> ExitCode {
    let mut files = Vec::new();
    let mut errors = 0usize;
    for path in paths {
        match collect_files(path) {
            Ok(found) if found.is_empty() => {
                eprintln!(
                    "error: {}: no *.jsonl or *.jsonl.gz files in this folder",
                    path.display()
                );
                errors += 1;
            }
            Ok(found) => files.extend(found),
            Err(e) => {
                eprintln!("error: {}: {e}", path.display());
                errors += 1;
            }
        }
    }
    let (mut steps, mut mismatches) = (0u64, 0usize);
    for file in &files {
        match replay_file(file) {
            Ok(report) => {
                steps += report.steps;
                mismatches += report.mismatches.len();
                if !quiet {
                    for m in &report.mismatches {
                        println!("{}: {m}", file.display());
                    }
                }
            }
            Err(e) => {
                eprintln!("error: {e}");
                errors += 1;
            }
        }
    }
    if errors > 0 {
        println!("replay: {errors} input(s) could not be replayed (see the errors above)");
    }
    println!("replay: {steps} steps, {mismatches} mismatches");
    if errors > 0 {
        ExitCode::from(2)
    } else if mismatches > 0 {
        ExitCode::from(1)
    } else {
        ExitCode::SUCCESS
    }
}

fn bench(cfg: &BenchConfig, json: bool) -> ExitCode {
    let report = match benchmark::run(cfg, &allocations) {
        Ok(r) => r,
        Err(e) => return fail(&e.to_string()),
    };
    if json {
        println!("{}", serde_json::to_string(&report).unwrap_or_default());
        return ExitCode::SUCCESS;
    }
    let opt =
        |v: Option<f64>, scale: f64| v.map_or("-".to_string(), |x| format!("{:.2}", x / scale));
    println!(
        "{}: {} filters x {} particles, beta {}, {} ({} bank updates timed)",
        report.env,
        report.filters,
        report.particles,
        report.beta,
        report.isa,
        report.bank_updates_timed
    );
    println!();
    let rate = |r: Option<f64>| {
        r.map_or("-".to_string(), |x| {
            format!("{:.2} M particle-updates/s", x / 1e6)
        })
    };
    let spread = |s: &benchmark::Spread| {
        format!(
            "{:.0} / {:.0} / {:.0} / {:.0} us",
            s.p10, s.p50, s.p90, s.max
        )
    };
    let t = report.threads;
    let threads = |n: usize| format!("{n} thread{}", if n == 1 { "" } else { "s" });
    // The side-by-side banks: one per thread, at most one per filter.
    let banks = t.min(report.filters);
    let mut rows = vec![
        (
            format!("SIMD bank, {}", threads(t)),
            rate(Some(report.updates_per_s)),
        ),
        ("SIMD bank, 1 thread".into(), rate(report.updates_per_s_1t)),
        (
            "scalar reference, 1 thread".into(),
            rate(report.scalar_updates_per_s_1t),
        ),
        (
            "SIMD / scalar (1 thread)".into(),
            opt(report.ratio_simd_vs_scalar, 1.0),
        ),
        (
            format!("{} / 1 thread", threads(t)),
            opt(report.ratio_2t_vs_1t, 1.0),
        ),
        (
            format!(
                "{banks} one-thread bank{} side by side (the machine's {banks}-thread rate)",
                if banks == 1 { "" } else { "s" }
            ),
            rate(report.side_by_side_updates_per_s),
        ),
        (
            "bank / side by side".into(),
            opt(report.ratio_bank_vs_side_by_side, 1.0),
        ),
        (
            "particle storage".into(),
            format!(
                "{} bytes/particle (+{} scratch: {} per particle of one filter, per thread)",
                report.bytes_per_particle,
                report.scratch_bytes_per_particle,
                report.scratch_bytes_per_thread_per_particle
            ),
        ),
        (
            "allocations per bank update".into(),
            format!("{:.2}", report.allocations_per_update),
        ),
        (
            format!("bank update time, {} (p10 / p50 / p90 / max)", threads(t)),
            spread(&report.update_us),
        ),
    ];
    if let Some(one) = &report.update_us_1t {
        rows.push((
            "bank update time, 1 thread (p10 / p50 / p90 / max)".into(),
            spread(one),
        ));
    }
    let us = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.1} us"));
    let share = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{:.1}%", 100.0 * x));
    if report.filter_us.is_some() {
        rows.extend([
            (
                format!("{} / 1 thread, median updates", threads(t)),
                opt(report.ratio_2t_vs_1t_median_update, 1.0),
            ),
            (
                format!(
                    "one filter update: bank, {} / 1 thread / side by side",
                    threads(t)
                ),
                format!(
                    "{} / {} / {}",
                    us(report.filter_us),
                    us(report.filter_us_1t),
                    us(report.filter_us_side_by_side)
                ),
            ),
            (
                format!("the bank's own cost per update, {}", threads(t)),
                us(report.overhead_us),
            ),
            (
                format!(
                    "time beyond the median update, {} (caller last) / 1 thread",
                    threads(t)
                ),
                format!(
                    "{} ({}) / {}",
                    share(report.slow_update_share),
                    share(report.slow_update_share_caller_last),
                    share(report.slow_update_share_1t)
                ),
            ),
        ]);
    }
    println!("| figure | value |");
    println!("|---|---|");
    for (figure, value) in rows {
        println!("| {figure} | {value} |");
    }
    if let Some(profile) = &report.profile {
        print_profile(profile, report.threads);
    }
    ExitCode::SUCCESS
}

/// The `--profile` tables: time by phase, then the hardware counters or why not.
fn print_profile(profile: &benchmark::Profile, threads: usize) {
    println!();
    println!(
        "Phases of the {threads}-thread bank's filter updates ({} timed):",
        profile.filter_updates
    );
    println!();
    println!("| phase | share of time | us per filter update | ns per particle |");
    println!("|---|---|---|---|");
    for p in &profile.phases {
        println!(
            "| {} | {:.1}% | {:.2} | {:.2} |",
            p.name,
            100.0 * p.share,
            p.us_per_filter_update,
            p.ns_per_particle
        );
    }
    println!();
    match (&profile.hardware, &profile.hardware_unavailable) {
        (Some(h), _) => println!(
            "Hardware counters, one-thread bank, per particle-update: {:.1} instructions, \
             {:.1} cycles (IPC {:.2}), {:.3} cache misses",
            h.instructions, h.cycles, h.ipc, h.cache_misses
        ),
        (None, Some(why)) => println!("No hardware counters: {why}."),
        (None, None) => {}
    }
    println!(
        "Instructions per phase: scripts/phase_instructions.py (callgrind; each phase is a \
         function of its own)."
    );
}

fn fail(message: &str) -> ExitCode {
    eprintln!("error: {message}");
    ExitCode::from(2)
}

/// `pfmarl envs`: one line per registered id.
fn list_envs(family: Option<&str>) -> ExitCode {
    if let Some(f) = family.filter(|f| !matches!(*f, "lbf" | "rware")) {
        return fail(&format!("unknown family '{f}': expected lbf or rware"));
    }
    use std::io::Write;
    // A closed pipe (`pfmarl envs | head`) ends the listing quietly.
    let mut out = std::io::stdout().lock();
    let header = writeln!(
        out,
        "{:<36} {:>6} {:>8} {:>8}",
        "id", "agents", "obs_len", "actions"
    );
    if header.is_err() {
        return ExitCode::SUCCESS;
    }
    for id in pfmarl::testbed::env_ids() {
        let Ok(bed) = pfmarl::testbed::resolve(&id) else {
            continue;
        };
        if family.is_some_and(|f| f != bed.family()) {
            continue;
        }
        let line = writeln!(
            out,
            "{id:<36} {:>6} {:>8} {:>8}",
            bed.n_agents(),
            bed.obs_len(),
            bed.n_actions()
        );
        if line.is_err() {
            break;
        }
    }
    ExitCode::SUCCESS
}
