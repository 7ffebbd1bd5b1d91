//! The `pfmarl` command line: the commands and their help; each command lives in
//! its own file under `cli/`.

mod cli;

use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};
use cli::bench::BenchArgs;
use cli::config::layered;
use cli::envs::EnvsArgs;
use cli::eval::{DemoArgs, EvalArgs, SweepArgs};
use cli::experiment::{AggregateArgs, ExperimentArgs};
use cli::fail;
use cli::replay::ReplayArgs;
use cli::train::TrainArgs;
use pfmarl::alloc_count::{CountingAllocator, allocations};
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

#[derive(Subcommand)]
enum Command {
    /// A short evaluation on Foraging-2s-8x8-2p-2f-v3: H1 agents acting on the clean,
    /// the noisy (sigma 0.5), the filtered and the rounded observation, as a table.
    ///
    /// The same as `pfmarl eval` with its defaults and 100 episodes; then a table
    /// of the four heuristics on clean observations.
    Demo(DemoArgs),
    /// Rewards of agents acting on the clean (oracle), noisy, filtered and rounded
    /// observation, on the same env seeds; prints a Markdown table, writes results.json.
    ///
    /// filtered: each agent acts on h_j(estimate), the exact observation of the
    /// filter's estimate (MAP or weighted mode); rounded: the noisy observation
    /// rounded and clipped to the valid range. Estimation quality is measured
    /// against the true state every step.
    Eval(EvalArgs),
    /// Runs `eval` for each value of one parameter, or each point of a grid, and prints one table.
    ///
    /// --param sigma|miss|flip|particles|beta|step|attribute|redraw (step, attribute and
    /// redraw are the mutation rates),
    /// tempering|copy-weight|propose|propose-early|propose-burst|rebuild|misfit|dither (the
    /// guided filter's likelihood tempering, copies' weight, proposal share, early
    /// proposals, proposals per copy at a start, share of proposals that rebuild the
    /// whole particle, the misfit past which a late update proposes, and the width of
    /// its dithered readings, max(1, 4 sigma - 1) unless set), or with --variant paper
    /// alpha, with
    /// --values
    /// (comma list); repeat both for a grid of every
    /// combination (--param sigma --values 0.5,1 --param particles --values 256,1024).
    /// Every other option is an `eval` option and stays fixed. Writes sweep.json with --out.
    #[command(mut_arg("policy", |a| a.help(
        "Heuristics, assigned to agents in turn (e.g. H1 or H1,H4). A trained policy is evaluated by `pfmarl eval --policy DIR`"
    )))]
    Sweep(SweepArgs),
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
    Bench(BenchArgs),
    /// Train a shared PPO policy (independent PPO, agent one-hot in the input) on an
    /// LBF or RWARE id under one observation condition, over B envs in lock step with their
    /// filter bank. Writes curve.csv, curve.{png,svg}, policy.json (format pfmarl-ppo/1)
    /// and train.json (the curve, throughput and a final evaluation over held episodes).
    /// The run saves its state to OUT/resume/ as it goes: killed at any point, it goes on
    /// with `--resume OUT` (or the same command again) to the same files, bit for bit.
    Train(TrainArgs),
    /// The paper's comparison: train PPO under each condition with several seeds on
    /// each env (and each point of a sweep), then write experiment.md (mean final
    /// return with a 95% interval over seeds, and the same policies acting on the
    /// filter's MAP input), experiment.json, cells.csv, episodes.csv and
    /// curves_<env>.{png,svg} to --out.
    ///
    /// The experiment is a plan (--out/plan.json) of independent cells, one training
    /// run each, written to --out/cells/<id>/ as each finishes. Run again on the same
    /// folder to resume (finished cells are kept); --shard I/N runs one part (SLURM
    /// arrays, several machines), `pfmarl aggregate` merges the parts.
    Experiment(ExperimentArgs),
    /// Merge the finished cells of one or several experiment folders (one plan) into
    /// experiment.md, experiment.json, cells.csv, episodes.csv and the curve plots.
    Aggregate(AggregateArgs),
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
    Replay(ReplayArgs),
    /// List every registered env id with its agents, observation length and actions.
    ///
    /// These are the ids every command (and the Python module) accepts: lbforaging's
    /// vector-observation ids, then rware's. --family lbf|rware narrows the list.
    Envs(EnvsArgs),
}

/// Restores the default action of SIGPIPE, which the Rust runtime ignores: output piped
/// into a reader that stops early (`pfmarl envs | head -1`) then ends the process quietly,
/// as it does any Unix tool, instead of a panic in `println!`.
fn restore_sigpipe() {
    #[cfg(unix)]
    // SAFETY: `signal` with SIG_DFL installs no handler (no code runs in signal
    // context), and it runs first in `main`, before any other thread exists.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn main() -> ExitCode {
    restore_sigpipe();
    let missing = pfmarl::cpu::missing_features();
    if !missing.is_empty() {
        eprintln!("error: {}", pfmarl::cpu::refusal(&missing));
        return ExitCode::from(2);
    }
    let matches = Cli::command().get_matches();
    let cli = match Cli::from_arg_matches(&matches) {
        Ok(cli) => cli,
        Err(e) => e.exit(),
    };
    let sub = matches.subcommand().map(|(_, m)| m);
    if let Some(text) = &cli.max_memory {
        match pfmarl::budget::parse_size(text) {
            Ok(bytes) => pfmarl::budget::set_memory_limit(Some(bytes)),
            Err(e) => return fail(e),
        }
    }
    // `--config FILE.toml` fills what the command line left out.
    macro_rules! configured {
        ($args:expr, $file:expr, $name:literal) => {
            match ($file.clone(), sub) {
                (Some(path), Some(m)) => match layered(&$args, m, &path, $name) {
                    Ok(args) => args,
                    Err(e) => return fail(e),
                },
                _ => $args,
            }
        };
    }
    match cli.command {
        Command::Demo(args) => args.run(),
        Command::Eval(args) => cli::eval::eval(&configured!(args, args.config, "eval")),
        Command::Sweep(args) => configured!(args, args.eval.config, "sweep").run(),
        Command::Bench(args) => args.run(),
        Command::Train(args) => configured!(args, args.config, "train").run(),
        Command::Experiment(args) => configured!(args, args.config, "experiment").run(),
        Command::Aggregate(args) => args.run(),
        Command::Replay(args) => args.run(),
        Command::Envs(args) => args.run(),
    }
}
