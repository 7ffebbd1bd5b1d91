//! `pfmarl eval`, `sweep` and `demo`: the four conditions side by side.

use super::{CliError, MaskArg, VariantArg, fail};
use clap::{Args, Parser, ValueEnum};
use pfmarl::envs::lbf::heuristics::HeuristicKind;
use pfmarl::envs::lbf::{LbfSpec, parse_lbf_id};
use pfmarl::filter::{FilterConfig, NoiseModel, Param};
use pfmarl::harness::{self, Condition, EstimateKind, EvalConfig};
use pfmarl::provenance::ResultFile;
use pfmarl::rollout::{EpisodeStats, run_lbf_episode};
use std::path::PathBuf;
use std::process::ExitCode;

/// The options of `pfmarl eval` (and the fixed options of `sweep`).
#[derive(Parser, Clone, serde::Serialize, serde::Deserialize)]
pub(crate) struct EvalArgs {
    /// A registered lbforaging id (Foraging-...) or rware id (rware-...).
    #[arg(long, default_value = "Foraging-2s-8x8-2p-2f-v3")]
    pub(crate) env: String,
    /// Heuristics, assigned to agents in turn (e.g. H1 or H1,H4), or the folder of a
    /// policy trained by `pfmarl train` (its policy.json).
    #[arg(long, default_value = "H1", value_delimiter = ',')]
    pub(crate) policy: Vec<String>,
    /// Gaussian noise sigma on every observation entry.
    #[arg(long, default_value_t = 0.5, allow_negative_numbers = true)]
    pub(crate) noise_sigma: f32,
    /// Probability that a visible entity is reported as unseen (LBF).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub(crate) miss_prob: f32,
    /// Probability that a binary observation feature is inverted (RWARE: all but x, y).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub(crate) flip_prob: f32,
    /// Particles per filter (J).
    #[arg(long, default_value_t = 1024)]
    pub(crate) particles: usize,
    /// Weight memory alpha of Eq. 3, in [0, 1), with --variant paper (the guided filter
    /// has none) [default: 0.5].
    #[arg(long, allow_negative_numbers = true)]
    pub(crate) alpha: Option<f32>,
    /// Fraction kept per update beta, in (0, 1].
    #[arg(long, default_value_t = 0.5, allow_negative_numbers = true)]
    pub(crate) beta: f32,
    /// The particle filter: guided (pfmarl's, its likelihood scaled to --noise-sigma) or
    /// paper (the paper's Algorithm 1, exactly) [default: guided; with a trained --policy,
    /// the variant it was trained on].
    #[arg(long, value_enum)]
    pub(crate) variant: Option<VariantArg>,
    /// Where the heuristics' valid-action masks come from: the env's (true state) or
    /// what each agent observes under its condition (RWARE has no invalid actions;
    /// a trained policy ignores masks).
    #[arg(long, value_enum, default_value_t = MaskArg::Env)]
    pub(crate) mask: MaskArg,
    /// The estimate the filtered agents act on: map (the highest-weight particle), mode
    /// (the weighted mode) or views (each agent the view of largest pooled weight among
    /// the 64 heaviest particles: exact more often than the MAP's, at 64 observations
    /// per filter and step; docs/filter.md, Estimates).
    #[arg(long, default_value = "map")]
    pub(crate) estimate: String,
    /// With a trained --policy DIR: what the filtered condition hands it, map or
    /// mean[:K] (default: what it was trained on).
    #[arg(long)]
    pub(crate) filtered_input: Option<String>,
    /// Episodes per condition.
    #[arg(long, default_value_t = 200)]
    pub(crate) episodes: usize,
    /// Seed: with heuristics episode k resets with seed + k; with a trained policy
    /// (--policy) episode k resets with the k-th seed keyed by it, as in `train` (whose
    /// final evaluation of seed s is keyed 2^40 + s). Noise, policies and filters
    /// derive from it.
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
    /// Threads of the filter bank.
    #[arg(long, default_value_t = 2)]
    pub(crate) threads: usize,
    /// Conditions to run.
    #[arg(
        long,
        default_value = "oracle,noisy,filtered,rounded",
        value_delimiter = ','
    )]
    pub(crate) conditions: Vec<String>,
    /// Folder for results.json (created if missing).
    #[arg(long)]
    pub(crate) out: Option<PathBuf>,
    /// Options from a TOML file (keys are the long option names, e.g.
    /// `noise-sigma = 1.0`); flags given here override it.
    #[arg(long, value_name = "FILE.toml")]
    #[serde(skip)]
    pub(crate) config: Option<PathBuf>,
}

/// `pfmarl sweep`: one parameter over its values, or a grid of several, every other
/// option fixed.
#[derive(Args, serde::Serialize, serde::Deserialize)]
pub(crate) struct SweepArgs {
    /// A parameter to sweep: sigma, miss, flip (the noise's probabilities), particles,
    /// beta, a mutation rate (step, attribute, redraw), the guided filter's tempering,
    /// copy-weight, propose, propose-early, propose-burst, rebuild, misfit or dither, or with --variant
    /// paper alpha. Repeat it (each with its --values) for a grid of every combination.
    #[arg(long)]
    param: Vec<String>,
    /// The values of the --param at the same position, comma separated.
    /// (a list that starts with a negative value, such as -1,0.5, is read as values).
    #[arg(long, allow_hyphen_values = true)]
    values: Vec<String>,
    /// The fixed evaluation options.
    #[command(flatten)]
    #[serde(flatten)]
    pub(crate) eval: EvalArgs,
}

impl SweepArgs {
    /// Runs the sweep.
    pub(crate) fn run(&self) -> ExitCode {
        if self.param.is_empty() {
            return fail(
                "--param and --values are required (or `param` and `values` in the --config file)",
            );
        }
        if let [dir] = self.eval.policy.as_slice()
            && std::path::Path::new(dir).join("policy.json").exists()
        {
            return fail(format!(
                "--policy {dir}: sweep runs the heuristics; evaluate a trained policy with `pfmarl eval --policy {dir}` at each value, or train and evaluate over a grid with `pfmarl experiment --param`"
            ));
        }
        match grid_of(&self.param, &self.values) {
            Ok(axes) => sweep(&axes, &self.eval),
            Err(e) => fail(&e),
        }
    }
}

/// Pairs each --param with its --values, refusing unknown names, repeats, a count
/// mismatch and values that are not numbers.
pub(crate) fn grid_of(
    params: &[String],
    values: &[String],
) -> Result<Vec<(Param, Vec<f64>)>, CliError> {
    let flag = CliError::Flag;
    if params.len() != values.len() {
        return Err(flag(format!(
            "{} --param but {} --values: give each --param its own --values",
            params.len(),
            values.len()
        )));
    }
    let mut axes: Vec<(Param, Vec<f64>)> = Vec::new();
    for (p, v) in params.iter().zip(values) {
        let param = p
            .parse::<Param>()
            .map_err(|e| flag(format!("--param: {e}")))?;
        if axes.iter().any(|(q, _)| *q == param) {
            return Err(flag(format!("--param {p} is given twice")));
        }
        let parsed = v
            .split(',')
            .map(|x| {
                x.trim()
                    .parse::<f64>()
                    .ok()
                    .filter(|f| f.is_finite())
                    .ok_or_else(|| flag(format!("--values for {p}: '{x}' is not a number")))
            })
            .collect::<Result<Vec<f64>, CliError>>()?;
        axes.push((param, parsed));
    }
    Ok(axes)
}

/// Every point of the grid, the first axis varying slowest.
fn grid_points(axes: &[(Param, Vec<f64>)]) -> Vec<Vec<f64>> {
    let mut points = vec![Vec::new()];
    for (_, values) in axes {
        points = points
            .iter()
            .flat_map(|p| {
                values.iter().map(move |&v| {
                    let mut q = p.clone();
                    q.push(v);
                    q
                })
            })
            .collect();
    }
    points
}

/// `pfmarl demo`: `eval` with its defaults on fewer episodes, then the heuristics.
#[derive(Args)]
pub(crate) struct DemoArgs {
    /// Episodes per condition.
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Seed of the first episode (episode k resets with seed + k).
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

impl DemoArgs {
    /// Runs the demo.
    pub(crate) fn run(&self) -> ExitCode {
        // `eval`'s defaults, as its flags declare them.
        let args = EvalArgs {
            episodes: self.episodes,
            seed: self.seed,
            ..EvalArgs::parse_from(["eval"])
        };
        let code = eval(&args);
        if code == ExitCode::SUCCESS {
            println!();
            heuristics_table("Foraging-2s-8x8-2p-2f-v3", 20, self.seed)
        } else {
            code
        }
    }
}

pub(crate) fn eval(args: &EvalArgs) -> ExitCode {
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
        Err(e) => return fail(e),
    };
    // alpha is the paper variant's alone; the guided one's settings that follow the
    // noise are said, so that a table says which filter made it.
    let alpha = match cfg.filter.variant {
        pfmarl::filter::Variant::Paper => format!(", alpha {}", report.alpha),
        pfmarl::filter::Variant::Guided(g) => {
            // Rounded to three places: the scale is stored, the tempering derived.
            let tempering = (g.tempering_factor() * 1000.0).round() / 1000.0;
            // RWARE's filter does not read the dither's width.
            let rware =
                pfmarl::testbed::family_of(&report.env) == Ok(pfmarl::testbed::Family::Rware);
            let dither = if rware {
                String::new()
            } else {
                format!(", dither {}", g.dither_width())
            };
            format!(" (tempering {tempering}{dither})")
        }
    };
    println!(
        "{}: {} episodes per condition, policies {}, noise sigma {}, {} filter{alpha}, J = {}, beta {}, estimate {}, {} mask, seed {}",
        report.env,
        report.episodes,
        report.policies.join(","),
        report.noise_sigma,
        report.variant,
        report.particles,
        report.beta,
        report.estimate,
        report.mask,
        report.seed
    );
    println!();
    print!("{report}");
    println!();
    let meaning = if pfmarl::testbed::family_of(&report.env) == Ok(pfmarl::testbed::Family::Rware) {
        "return = team sum of rewards (INDIVIDUAL: one per delivery); the heuristic plans on a \
         state decoded from the observation (oracle, noisy, rounded) or on the filter's estimate"
    } else {
        "return = team sum of normalised rewards, 1.0 = all food collected"
    };
    println!("({:.1} s; {meaning})", start.elapsed().as_secs_f64());
    if let Some(out) = &args.out {
        let path = out.join("results.json");
        let file = ResultFile::new(&cfg, &report).to_json().unwrap_or_default();
        if let Err(e) = std::fs::write(&path, file) {
            return fail(format!("cannot write {}: {e}", path.display()));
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
pub(crate) fn check_out_dir(out: Option<&std::path::Path>) -> Result<(), CliError> {
    let Some(out) = out else { return Ok(()) };
    let probe = out.join(".pfmarl-write-test");
    std::fs::create_dir_all(out)
        .and_then(|_| std::fs::write(&probe, b""))
        .map_err(|source| CliError::OutDir {
            dir: out.to_path_buf(),
            source,
        })?;
    let _ = std::fs::remove_file(probe);
    Ok(())
}

pub(crate) fn sweep(axes: &[(Param, Vec<f64>)], args: &EvalArgs) -> ExitCode {
    if let Err(e) = check_out_dir(args.out.as_deref()) {
        return fail(&e);
    }
    let base = match eval_config(args) {
        Ok(cfg) => cfg,
        Err(e) => return fail(&e),
    };
    let names: Vec<&str> = axes.iter().map(|(p, _)| p.name()).collect();
    let points = grid_points(axes);
    // Every point's config is made and checked (its ranges, the memory it takes)
    // before the first runs, so that a bad last point does not end a long sweep.
    let mut configs = Vec::with_capacity(points.len());
    for point in &points {
        let mut cfg = base.clone();
        for ((param, _), &v) in axes.iter().zip(point) {
            if let Err(e) = param.apply(v, &mut cfg.noise, &mut cfg.filter) {
                return fail(format!("--values: {e}"));
            }
        }
        if let Err(e) = harness::check(&cfg) {
            return fail(format!("{}: {e}", point_name(&names, point)));
        }
        cfg.progress = false;
        configs.push(cfg);
    }
    let mut reports = Vec::new();
    let mut runs = Vec::new();
    println!(
        "{}: sweep of {}, {} episodes per condition and point ({} points)",
        base.env,
        names.join(" x "),
        base.episodes,
        points.len()
    );
    println!();
    println!(
        "| {} | oracle | noisy | filtered | rounded | filtered state exact | filtered obs exact | rounded obs exact |",
        names.join(" | ")
    );
    println!(
        "|{}---|---|---|---|---|---|---|",
        "---|".repeat(names.len())
    );
    for (point, cfg) in points.iter().zip(&configs) {
        let report = match harness::run(cfg) {
            Ok(r) => r,
            Err(e) => return fail(format!("{}: {e}", point_name(&names, point))),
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
        let shown: Vec<String> = point.iter().map(|v| v.to_string()).collect();
        println!(
            "| {} | {} | {} | {} | {} | {} | {} | {} |",
            shown.join(" | "),
            cell("oracle"),
            cell("noisy"),
            cell("filtered"),
            cell("rounded"),
            est("filtered", &|e| e.state_exact_rate),
            est("filtered", &|e| Some(e.observation_exact_rate)),
            est("rounded", &|e| Some(e.observation_exact_rate)),
        );
        reports.push(serde_json::json!({ "point": point, "config": cfg, "report": &report }));
        runs.push((point[0], report));
    }
    if let Some(out) = &args.out {
        let path = out.join("sweep.json");
        let values: Vec<&Vec<f64>> = axes.iter().map(|(_, v)| v).collect();
        let doc = serde_json::json!({ "params": names, "values": values, "runs": reports });
        let file = ResultFile::new(&base, &doc).to_json().unwrap_or_default();
        if let Err(e) = std::fs::write(&path, file) {
            return fail(format!("cannot write {}: {e}", path.display()));
        }
        println!();
        println!("wrote {}", path.display());
        if let [(param, _)] = axes {
            match harness::plots::plot_sweep(param.name(), &runs, out) {
                Ok(()) => println!(
                    "wrote {}/sweep_return.{{png,svg}} and sweep_estimation.{{png,svg}}",
                    out.display()
                ),
                Err(e) => eprintln!("warning: plots not written: {e}"),
            }
        } else {
            println!("(a grid of several parameters has no plot; sweep.json holds every point)");
        }
    }
    ExitCode::SUCCESS
}

/// A sweep point as its errors name it: `sigma = 1, particles = 256`.
fn point_name(names: &[&str], point: &[f64]) -> String {
    let at: Vec<String> = names
        .iter()
        .zip(point)
        .map(|(n, v)| format!("{n} = {v}"))
        .collect();
    at.join(", ")
}

/// The evaluation config an `eval`/`sweep` command line asks for.
pub(crate) fn eval_config(args: &EvalArgs) -> Result<EvalConfig, CliError> {
    let policies = args
        .policy
        .iter()
        .map(|p| {
            p.parse::<HeuristicKind>().map_err(|e| {
                CliError::Flag(if std::path::Path::new(p).is_dir() {
                    format!("--policy {p}: the folder holds no policy.json (`pfmarl train --out {p}` writes one)")
                } else {
                    format!("{e}, or the folder of a policy trained by `pfmarl train`")
                })
            })
        })
        .collect::<Result<Vec<_>, CliError>>()?;
    let estimate: EstimateKind = args.estimate.parse().map_err(CliError::Flag)?;
    let variant = args.variant.unwrap_or_default();
    if variant != VariantArg::Paper && args.alpha.is_some() {
        return Err(CliError::AlphaWithGuided);
    }
    let mut conditions = Vec::new();
    for name in &args.conditions {
        match Condition::ALL
            .iter()
            .find(|c| c.name() == name.to_ascii_lowercase())
        {
            Some(&c) => conditions.push(c),
            None => {
                return Err(CliError::Condition(name.clone()));
            }
        }
    }
    let noise = NoiseModel {
        sigma: args.noise_sigma,
        miss_prob: args.miss_prob,
        round: false,
        flip_prob: args.flip_prob,
    };
    Ok(EvalConfig {
        env: args.env.clone(),
        policies,
        noise,
        filter: FilterConfig {
            particles: args.particles,
            alpha: args.alpha.unwrap_or(FilterConfig::default().alpha),
            beta: args.beta,
            variant: variant.variant(&noise),
            ..FilterConfig::default()
        },
        estimate,
        episodes: args.episodes,
        seed: args.seed,
        threads: args.threads,
        conditions,
        mask: args.mask.into(),
        progress: true,
    })
}

pub(crate) fn heuristics_table(id: &str, episodes: u64, seed: u64) -> ExitCode {
    let spec: LbfSpec = match parse_lbf_id(id).map(|c| c.validate()) {
        Ok(Ok(spec)) => spec,
        Ok(Err(e)) => return fail(e),
        Err(e) => return fail(e),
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
pub(crate) fn eval_trained(args: &EvalArgs, path: &std::path::Path) -> ExitCode {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) => return fail(format!("cannot read {}: {e}", path.display())),
    };
    let checkpoint: pfmarl::rl::ppo::Checkpoint = match serde_json::from_str(&text) {
        Ok(c) => c,
        Err(e) => {
            return fail(format!(
                "{}: not a pfmarl-ppo/1 checkpoint: {e}",
                path.display()
            ));
        }
    };
    let mut agent = match pfmarl::rl::ppo::PpoAgent::from_checkpoint(&checkpoint) {
        Ok(a) => a,
        Err(e) => return fail(format!("{}: {e}", path.display())),
    };
    // The filtered condition runs the filter the policy learned from, unless asked.
    let variant = match (args.variant, checkpoint.filter_variant.as_deref()) {
        (Some(asked), _) => asked,
        (None, None) => VariantArg::default(),
        (None, Some(name)) => match VariantArg::from_str(name, true) {
            Ok(v) => v,
            Err(_) => {
                return fail(format!(
                    "{}: filter_variant = {name:?}: expected \"paper\" or \"guided\"",
                    path.display()
                ));
            }
        },
    };
    let cfg = match eval_config(&EvalArgs {
        policy: vec!["H1".into()],
        variant: Some(variant),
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
            Err(e) => return fail(format!("{}: {e}", path.display())),
        },
    };
    println!(
        "{}: policy trained on {} observations ({} env steps), filtered input {}, {} filter, {} episodes per condition, noise sigma {}, seed {}",
        cfg.env,
        checkpoint.condition,
        checkpoint.env_steps,
        filtered_input.name(),
        cfg.filter.variant.name(),
        cfg.episodes,
        cfg.noise.sigma,
        cfg.seed
    );
    if let Err(e) = check_out_dir(args.out.as_deref()) {
        return fail(&e);
    }
    println!();
    println!("| condition | mean return | 95% CI |");
    println!("|---|---|---|");
    let mut results = serde_json::Map::new();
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
            Ok(returns) => {
                let r = pfmarl::harness::stats::MeanCi::of(&returns);
                println!(
                    "| {} | {:.3} | [{:.3}, {:.3}] |",
                    c.name(),
                    r.mean,
                    r.ci95[0],
                    r.ci95[1]
                );
                results.insert(
                    c.name().into(),
                    serde_json::json!({
                        "mean_return": r.mean,
                        "ci95": r.ci95,
                        "episodes": r.n,
                        "episode_returns": returns,
                    }),
                );
            }
            Err(e) => return fail(&e),
        }
    }
    if let Some(out) = &args.out {
        let path = out.join("results.json");
        let doc = serde_json::json!({
            "policy": &args.policy[0],
            "trained_on": checkpoint.condition,
            "trained_env_steps": checkpoint.env_steps,
            "filtered_input": filtered_input.name(),
            "conditions": results,
        });
        let file = ResultFile::new(&cfg, &doc).to_json().unwrap_or_default();
        if let Err(e) = std::fs::write(&path, file) {
            return fail(format!("cannot write {}: {e}", path.display()));
        }
        println!();
        println!("wrote {}", path.display());
    }
    ExitCode::SUCCESS
}
