//! `pfmarl train`: PPO on one test bed under one observation condition.

use super::fail;
use clap::Args;
use pfmarl::filter::{FilterConfig, NoiseModel};
use pfmarl::harness::{self, Condition};
use pfmarl::rl::ppo::TimeLimit;
use pfmarl::rl::resume::Saving;
use pfmarl::rl::train::{FilteredInput, TrainConfig, TrainError};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// The options of `pfmarl train`.
#[derive(Args, serde::Serialize, serde::Deserialize)]
pub(crate) struct TrainArgs {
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
    /// The filter of the filtered condition: guided (pfmarl's, its likelihood scaled to
    /// --noise-sigma) or paper (the paper's Algorithm 1, exactly).
    #[arg(long, value_enum, default_value_t = super::VariantArg::Guided)]
    variant: super::VariantArg,
    /// What the filtered condition hands the policy: map (the MAP particle's exact
    /// observation) or mean[:K] (the weighted mean of the exact observations of the
    /// K heaviest particles; K = 32 by default).
    #[arg(long, default_value = "map")]
    filtered_input: String,
    /// What GAE makes of an episode cut by the time limit: bootstrap from the final
    /// state's value, or end the return there (terminal). Default: terminal on LBF
    /// (lbforaging ends its step limit with done), bootstrap on RWARE (the warehouse
    /// has no terminal state).
    #[arg(long, value_enum)]
    time_limit: Option<TimeLimitArg>,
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
    /// Output folder, created if missing (required: here or as `out` in --config). A
    /// run saves its state to OUT/resume/ as it goes; run the same command again
    /// after a kill and it goes on from the last save (or use --resume OUT).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Save the run's state to OUT/resume/ after every this many PPO updates (and
    /// after the last, before the final evaluation); 0: only then. A resumed run ends
    /// with the same policy and curve, bit for bit, as one never interrupted.
    #[arg(long, default_value_t = 10)]
    save_every: usize,
    /// Go on with the run saved in DIR/resume/ (killed, or stopped), with its config;
    /// only --threads, --save-every and --max-memory may be given beside it (results do
    /// not depend on the thread count). Writes the run's files to DIR.
    #[arg(
        long,
        value_name = "DIR",
        conflicts_with_all = [
            "env", "condition", "noise_sigma", "steps", "envs", "particles", "variant",
            "filtered_input", "time_limit", "rollout", "lr", "eval_episodes", "seed",
            "out", "config",
        ]
    )]
    #[serde(skip)]
    resume: Option<PathBuf>,
    /// Options from a TOML file (keys are the long option names, e.g.
    /// `noise-sigma = 1.0`, `out = "runs/a"`); flags given here override it.
    #[arg(long, value_name = "FILE.toml")]
    #[serde(skip)]
    pub(crate) config: Option<PathBuf>,
}

/// `--time-limit`.
#[derive(Clone, Copy, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub(crate) enum TimeLimitArg {
    /// Bootstrap from the final state's value (the cut is not part of the task).
    Bootstrap,
    /// End the return at the cut.
    Terminal,
}

impl From<TimeLimitArg> for TimeLimit {
    fn from(a: TimeLimitArg) -> Self {
        match a {
            TimeLimitArg::Bootstrap => TimeLimit::Bootstrap,
            TimeLimitArg::Terminal => TimeLimit::Terminal,
        }
    }
}

impl TryFrom<&TrainArgs> for TrainConfig {
    type Error = TrainError;

    fn try_from(a: &TrainArgs) -> Result<Self, TrainError> {
        let Some(&condition) = Condition::ALL
            .iter()
            .find(|c| c.name() == a.condition.to_ascii_lowercase())
        else {
            return Err(TrainError::Condition(a.condition.clone()));
        };
        Ok(TrainConfig {
            env: a.env.clone(),
            condition,
            filtered_input: a.filtered_input.parse::<FilteredInput>()?,
            noise: NoiseModel::gaussian(a.noise_sigma),
            steps: a.steps,
            envs: a.envs,
            seed: a.seed,
            threads: a.threads,
            filter: FilterConfig {
                particles: a.particles,
                variant: a.variant.variant(&NoiseModel::gaussian(a.noise_sigma)),
                ..FilterConfig::default()
            },
            ppo: pfmarl::rl::ppo::PpoConfig {
                rollout: a.rollout,
                lr: a.lr,
                time_limit: a.time_limit.map(TimeLimit::from),
                ..Default::default()
            },
            eval_episodes: a.eval_episodes,
            progress: true,
        })
    }
}

impl TrainArgs {
    /// Trains and writes the run's files.
    pub(crate) fn run(&self) -> ExitCode {
        if let Some(dir) = &self.resume {
            return resume(dir, self.threads, self.save_every);
        }
        let Some(out) = &self.out else {
            return fail("--out is required (or `out` in the --config file)");
        };
        match TrainConfig::try_from(self) {
            Ok(cfg) => train(&cfg, out, self.save_every),
            Err(e) => fail(&e),
        }
    }
}

/// The save folder of a run writing to `out`.
fn save_dir(out: &Path) -> PathBuf {
    out.join("resume")
}

/// `--resume DIR`: the saved run's config, on `threads`.
fn resume(dir: &Path, threads: usize, save_every: usize) -> ExitCode {
    let saved = match pfmarl::rl::resume::load(&save_dir(dir)) {
        Ok(Some(saved)) => saved,
        Ok(None) => {
            return fail(format!(
                "{} holds no saved run (no {}): nothing to resume",
                dir.display(),
                save_dir(dir).join(pfmarl::rl::resume::STATE_FILE).display()
            ));
        }
        Err(e) => return fail(&e),
    };
    let cfg = TrainConfig {
        threads,
        progress: true,
        ..saved.state.config
    };
    train(&cfg, dir, save_every)
}

fn train(cfg: &TrainConfig, out: &Path, save_every: usize) -> ExitCode {
    if let Err(e) = std::fs::create_dir_all(out) {
        return fail(format!("cannot create {}: {e}", out.display()));
    }
    let saving = Saving {
        dir: save_dir(out),
        every: save_every,
    };
    let (agent, report) = match pfmarl::rl::train::train_saving(cfg, Some(&saving)) {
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
    checkpoint.filter_variant = cfg.trained_variant();
    let writes = [
        ("curve.csv", csv),
        (
            "policy.json",
            serde_json::to_string(&checkpoint).unwrap_or_default(),
        ),
        (
            "train.json",
            pfmarl::provenance::ResultFile::new(cfg, &report)
                .to_json()
                .unwrap_or_default(),
        ),
    ];
    for (name, text) in writes {
        if let Err(e) = pfmarl::files::write_file(&out.join(name), &text) {
            return fail(format!("cannot write {}: {e}", out.join(name).display()));
        }
    }
    // The run's files are in place: its saved state has done its job.
    if let Err(e) = pfmarl::rl::resume::clear(&saving.dir) {
        eprintln!("warning: {e}");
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
    println!("{report}");
    println!(
        "wrote {}/{{curve.csv,curve.png,curve.svg,policy.json,train.json}}",
        out.display()
    );
    ExitCode::SUCCESS
}
