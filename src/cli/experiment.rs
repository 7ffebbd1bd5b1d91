//! `pfmarl experiment` (the paper's comparison as a plan of cells, run into a folder)
//! and `pfmarl aggregate` (cell folders merged into the tables and plots).

use super::{CliError, fail};
use clap::Args;
use pfmarl::filter::{FilterConfig, NoiseModel};
use pfmarl::rl::experiment::{Arm, ExperimentError, PLAN_FILE, Shard};
use pfmarl::rl::plan::{Axis, PLAN_FORMAT, Plan};
use pfmarl::rl::ppo::PpoConfig;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// The options of `pfmarl experiment`.
#[derive(Args, serde::Serialize, serde::Deserialize)]
pub(crate) struct ExperimentArgs {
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
    /// Probability that an entity drops out of an observation.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    miss_prob: f32,
    /// Probability that a binary entry flips.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    flip_prob: f32,
    /// A parameter to sweep (sigma, miss, flip, particles, beta, step, attribute,
    /// redraw, the guided filter's tempering, copy-weight, propose, propose-early,
    /// propose-burst, rebuild, misfit; with --variant paper alpha instead of those), with its
    /// --values; repeat both for a grid. Every point is crossed with every env,
    /// condition and seed.
    #[arg(long)]
    param: Vec<String>,
    /// The values of the --param at the same position, comma separated.
    /// (a list that starts with a negative value, such as -1,0.5, is read as values).
    #[arg(long, allow_hyphen_values = true)]
    values: Vec<String>,
    /// Envs per run.
    #[arg(long, default_value_t = 16)]
    envs_per_run: usize,
    /// Particles per filter.
    #[arg(long, default_value_t = 1024)]
    particles: usize,
    /// The filter of the filtered condition: guided (pfmarl's, its likelihood scaled to
    /// --noise-sigma) or paper (the paper's Algorithm 1, exactly).
    #[arg(long, value_enum, default_value_t = super::VariantArg::Guided)]
    variant: super::VariantArg,
    /// Held episodes per final evaluation.
    #[arg(long, default_value_t = 200)]
    eval_episodes: usize,
    /// Threads of the filter bank.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Output folder (required: here or as `out` in --config). It receives plan.json,
    /// a folder per finished cell under cells/, and, once every cell is finished,
    /// experiment.{md,json}, cells.csv, episodes.csv and curves_<env>.{png,svg}. When it
    /// already holds this plan, finished cells are kept and the rest run (resume); a
    /// folder of another plan is refused.
    #[arg(long)]
    out: Option<PathBuf>,
    /// A plan file (a plan.json that `experiment` wrote, or one written by hand)
    /// instead of the flags that make one.
    #[arg(long, value_name = "FILE", conflicts_with_all = [
        "envs", "conditions", "seeds", "steps", "rware_steps", "noise_sigma", "miss_prob",
        "flip_prob", "param", "values", "envs_per_run", "particles", "variant", "eval_episodes",
    ])]
    plan: Option<PathBuf>,
    /// Run only the cells with index % N == I - 1 (1 <= I <= N), e.g. one SLURM array
    /// task each; then `pfmarl aggregate` the folder(s).
    #[arg(long, value_name = "I/N")]
    shard: Option<String>,
    /// Write plan.json and list the cells (id, index, finished or not) without running any.
    #[arg(long)]
    #[serde(skip)]
    dry_run: bool,
    /// Options from a TOML file (keys are the long option names, e.g.
    /// `noise-sigma = 1.0`, `out = "runs/a"`); flags given here override it.
    #[arg(long, value_name = "FILE.toml")]
    #[serde(skip)]
    pub(crate) config: Option<PathBuf>,
}

impl ExperimentArgs {
    /// The plan the flags (or --plan) describe.
    fn plan(&self) -> Result<Plan, CliError> {
        if let Some(path) = &self.plan {
            return pfmarl::rl::experiment::read_plan(path)
                .map_err(|e| CliError::Flag(e.to_string()));
        }
        let flag = |e: ExperimentError| CliError::Flag(e.to_string());
        let conditions = (self.conditions.iter())
            .map(|name| name.parse::<Arm>())
            .collect::<Result<Vec<_>, _>>()
            .map_err(flag)?;
        let sweep = super::eval::grid_of(&self.param, &self.values)?
            .into_iter()
            .map(|(param, values)| Axis { param, values })
            .collect();
        let noise = NoiseModel {
            miss_prob: self.miss_prob,
            flip_prob: self.flip_prob,
            ..NoiseModel::gaussian(self.noise_sigma)
        };
        let plan = Plan {
            format: PLAN_FORMAT.into(),
            envs: self.envs.clone(),
            conditions,
            seeds: self.seeds,
            steps: self.steps,
            rware_steps: self.rware_steps,
            noise,
            filter: FilterConfig {
                particles: self.particles,
                variant: self.variant.variant(&noise),
                ..FilterConfig::default()
            },
            envs_per_run: self.envs_per_run,
            eval_episodes: self.eval_episodes,
            ppo: PpoConfig::default(),
            sweep,
        };
        plan.validate().map_err(|e| CliError::Flag(e.to_string()))?;
        Ok(plan)
    }

    /// Runs this shard's unfinished cells with a progress bar, then aggregates when
    /// every cell of the plan is finished.
    pub(crate) fn run(&self) -> ExitCode {
        let Some(out) = &self.out else {
            return fail("--out is required (or `out` in the --config file)");
        };
        let plan = match self.plan() {
            Ok(plan) => plan,
            Err(e) => return fail(e),
        };
        let shard = match self.shard.as_deref().map(str::parse::<Shard>).transpose() {
            Ok(shard) => shard.unwrap_or(Shard::ALL),
            Err(e) => return fail(e),
        };
        if let Err(e) =
            pfmarl::budget::Budget::of_machine().check_threads(self.threads, "--threads")
        {
            return fail(e);
        }
        if self.dry_run {
            return dry_run(&plan, out, shard);
        }
        let mine = plan.cells().into_iter().filter(|c| shard.has(c)).count();
        let todo = (pfmarl::rl::experiment::unfinished(&plan, out).iter())
            .filter(|c| shard.has(c))
            .count();
        let bar = indicatif::ProgressBar::new(todo as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template("experiment {bar:30} cell {pos}/{len} {msg}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        let start = std::time::Instant::now();
        let first = std::cell::Cell::new(true);
        let result = pfmarl::rl::experiment::run(&plan, out, shard, self.threads, &|cell| {
            if !first.replace(false) {
                bar.inc(1);
            }
            bar.set_message(cell.id.clone());
        });
        bar.finish_and_clear();
        let summary = match result {
            Ok(summary) => summary,
            Err(e) => return fail(e),
        };
        println!(
            "experiment: ran {} cells ({} of this shard's {mine} were already finished) in {:.0} s; {}/{} of the plan's cells are finished in {}",
            summary.ran.len(),
            summary.skipped,
            start.elapsed().as_secs_f64(),
            summary.finished,
            summary.total,
            out.display()
        );
        if summary.finished < summary.total {
            println!(
                "(the other shards' cells are not all finished; once they are: pfmarl aggregate {})",
                out.display()
            );
            return ExitCode::SUCCESS;
        }
        aggregate_into(std::slice::from_ref(out), out)
    }
}

/// `--dry-run`: writes plan.json and lists the cells.
fn dry_run(plan: &Plan, out: &Path, shard: Shard) -> ExitCode {
    if let Err(e) = pfmarl::rl::experiment::prepare(plan, out) {
        return fail(e);
    }
    let done = pfmarl::rl::cell::finished_ids(out);
    println!(
        "| index | cell | shard {}/{} | finished |",
        shard.index, shard.count
    );
    println!("|---|---|---|---|");
    for cell in plan.cells() {
        println!(
            "| {} | {} | {} | {} |",
            cell.index,
            cell.id,
            if shard.has(&cell) { "yes" } else { "no" },
            if done.contains(&cell.id) { "yes" } else { "no" }
        );
    }
    println!("(wrote {})", out.join(PLAN_FILE).display());
    ExitCode::SUCCESS
}

/// Aggregates `dirs` into `out` and prints the table.
fn aggregate_into(dirs: &[PathBuf], out: &Path) -> ExitCode {
    match pfmarl::rl::aggregate::aggregate(dirs, out) {
        Ok((_, md)) => {
            print!("{md}");
            println!(
                "(wrote {}/experiment.{{md,json}}, cells.csv, episodes.csv and curves_<env>.{{png,svg}})",
                out.display()
            );
            ExitCode::SUCCESS
        }
        Err(e) => fail(e),
    }
}

/// The options of `pfmarl aggregate`.
#[derive(Args)]
pub(crate) struct AggregateArgs {
    /// Experiment folders of one plan (one run, or the shards' folders); each cell is
    /// taken once, and a cell found in two folders must have the same results.
    #[arg(required = true, value_name = "DIR")]
    dirs: Vec<PathBuf>,
    /// Where the aggregate goes (default: the first DIR).
    #[arg(long)]
    out: Option<PathBuf>,
}

impl AggregateArgs {
    /// Merges the folders and writes the tables.
    pub(crate) fn run(&self) -> ExitCode {
        let out = self.out.clone().unwrap_or_else(|| self.dirs[0].clone());
        aggregate_into(&self.dirs, &out)
    }
}
