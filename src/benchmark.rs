//! The `pfmarl bench` report: particle-updates per second of a filter bank on the
//! reference workload (64 filters x 4096 particles on Foraging-2s-8x8-2p-2f-v3), with
//! the variants alternated in one run.

mod display;

use crate::counters::{CounterError, ThreadCounters};
use crate::envs::lbf::heuristics::{HeuristicAgent, HeuristicKind, LbfView};
use crate::envs::lbf::{Action, LbfScalarModel, LbfSpec};
use crate::envs::rware::heuristic::RwareHeuristic;
use crate::envs::rware::{Action as RwareAction, RwareCommand, RwareScalarModel, RwareSpec};
use crate::filter::{
    FilterBank, FilterConfig, Model, MutationRates, NoiseModel, Phase, PhaseTimes, Scratch,
    UpdateTiming, Variant,
};
use crate::rng::stream;
use crate::runner::LockStep;
use crate::testbed::{AnyTestBed, Lbf, Rware, TestBed, TestBedError, resolve};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use std::time::Instant;

/// What to measure.
#[derive(Clone, Debug)]
pub struct BenchConfig {
    /// An LBF id (`Foraging-...`) or an RWARE id (`rware-...`).
    pub env: String,
    /// Filters in the bank (one per env).
    pub filters: usize,
    /// Particles per filter.
    pub particles: usize,
    /// Fraction of particles kept each update (the rest are refilled), as in
    /// [`FilterConfig::beta`]; 1 turns the refill off, e.g. to measure the kernels alone.
    pub beta: f32,
    /// Threads of the main variant.
    pub threads: usize,
    /// Observation noise.
    pub sigma: f32,
    /// With `Some(n)`: run exactly n bank updates of the main variant and nothing else.
    pub updates: Option<usize>,
    /// Alternation rounds of the comparison (medians are reported).
    pub rounds: usize,
    /// Seed of the trajectories and filters.
    pub seed: u64,
    /// Also time each phase of the main bank's filter updates, and read the hardware
    /// counters over the one-thread bank's rounds where the machine gives them.
    pub profile: bool,
    /// The filter measured: the paper's or the guided variant.
    pub filter_variant: Variant,
    /// The refill's mutation rates (the filter's defaults unless given).
    pub mutation: MutationRates,
}

impl Default for BenchConfig {
    /// The reference workload.
    fn default() -> Self {
        Self {
            env: "Foraging-2s-8x8-2p-2f-v3".into(),
            filters: 64,
            particles: 4096,
            beta: FilterConfig::default().beta,
            threads: 2,
            sigma: 0.5,
            updates: None,
            rounds: 5,
            seed: 0,
            profile: false,
            filter_variant: Variant::Paper,
            mutation: FilterConfig::default().mutation,
        }
    }
}

/// The figures `pfmarl bench --json` prints.
#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    /// The env id.
    pub env: String,
    /// Particles per filter.
    pub particles: usize,
    /// Fraction kept each update.
    pub beta: f32,
    /// The filter measured: `paper` or `guided`.
    pub filter_variant: String,
    /// Filters in the bank.
    pub filters: usize,
    /// Threads of the main variant.
    pub threads: usize,
    /// The SIMD instruction set the build targets.
    pub isa: String,
    /// Particle-updates per second of the SIMD bank on `threads` threads (median).
    pub updates_per_s: f64,
    /// The same on one thread.
    pub updates_per_s_1t: Option<f64>,
    /// The scalar reference path on one thread.
    pub scalar_updates_per_s_1t: Option<f64>,
    /// `updates_per_s_1t / scalar_updates_per_s_1t`.
    pub ratio_simd_vs_scalar: Option<f64>,
    /// `updates_per_s / updates_per_s_1t`.
    pub ratio_2t_vs_1t: Option<f64>,
    /// What the machine gives `threads` threads with nothing shared: `threads`
    /// one-thread banks (the filters split between them) run at once, each on a plain
    /// thread of its own, for a fixed time; their rates summed. A rate below
    /// `threads` times `updates_per_s_1t` here is the machine's, not the bank's.
    pub side_by_side_updates_per_s: Option<f64>,
    /// `updates_per_s / side_by_side_updates_per_s`: near 1 when the bank loses
    /// nothing to its own threading.
    pub ratio_bank_vs_side_by_side: Option<f64>,
    /// Particle storage: state columns and weight (times two when the filter keeps a
    /// second buffer), and for a model with twins ([`crate::filter::Model::TWINS`]) the
    /// slot's first equal slot.
    pub bytes_per_particle: usize,
    /// The bank's per-update scratch per particle of the bank, rounded up:
    /// [`crate::filter::FilterBank::scratch_bytes`] / (filters x J). One
    /// [`crate::filter::Scratch`] per thread (logits, selection keys, the kept and
    /// copy-source indices, the slot numbers and the selection masks), plus the gather
    /// indices of each filter's second buffer when it has one.
    pub scratch_bytes_per_particle: usize,
    /// One thread's [`crate::filter::Scratch`] per particle of a filter, rounded up.
    pub scratch_bytes_per_thread_per_particle: usize,
    /// Heap allocations per bank update in the timed SIMD runs.
    pub allocations_per_update: f64,
    /// Share of the refilled copies identical to their source (a wasted particle each),
    /// over up to 20 one-thread bank updates run apart from the timed ones (none with
    /// `--updates`).
    pub identical_copy_share: Option<f64>,
    /// Bank updates timed for `updates_per_s`.
    pub bank_updates_timed: usize,
    /// Per-round rates of the main variant (particle-updates/s), for the spread.
    pub rounds_updates_per_s: Vec<f64>,
    /// Per-round rates of the one-thread bank, each round timed right after the main
    /// variant's round of the same index (empty with `--updates`).
    pub rounds_updates_per_s_1t: Vec<f64>,
    /// Wall time of one bank update of the main variant over every timed update, in
    /// microseconds: a shared host slows some updates, and the spread shows how much.
    pub update_us: Spread,
    /// The same for the one-thread bank (`None` with `--updates`).
    pub update_us_1t: Option<Spread>,
    /// `update_us_1t.p50 / update_us.p50`: the threads' gain on a typical update,
    /// without the updates a stalled vCPU made slower than usual.
    pub ratio_2t_vs_1t_median_update: Option<f64>,
    /// One filter update inside the main bank, in microseconds: the median over bank
    /// updates of their mean. Near `filter_us_1t` when the threads do not slow each
    /// other's filter updates (shared caches, memory bandwidth).
    pub filter_us: Option<f64>,
    /// The same inside the one-thread bank.
    pub filter_us_1t: Option<f64>,
    /// The same inside the side-by-side banks (over all their updates): what running
    /// at once does to a filter update when the threads share no filters.
    pub filter_us_side_by_side: Option<f64>,
    /// The main bank's own cost per update, in microseconds: the median of the update
    /// time less the time each thread spent in filter updates (on average), so the
    /// hand-out of work, the claiming and the wait for the last filter (with more
    /// threads than cores, also the time threads wait for a core).
    pub overhead_us: Option<f64>,
    /// The share of the main bank's time spent beyond its median update: what updates
    /// slower than usual cost. A bank update ends only when its last filter does, so a
    /// vCPU stalled by the host in one update holds up every thread.
    pub slow_update_share: Option<f64>,
    /// The same for the one-thread bank.
    pub slow_update_share_1t: Option<f64>,
    /// The part of `slow_update_share` from updates where the caller finished last:
    /// the update had to wait for the caller's own vCPU.
    pub slow_update_share_caller_last: Option<f64>,
    /// With `--profile`: where a filter update's time goes, phase by phase.
    pub profile: Option<Profile>,
}

/// Where the main bank's filter updates spend their time (`--profile`), from the
/// in-process phase timers (five clock reads per filter update, about 0.5% of a
/// reference one), and the hardware counters of the one-thread bank when the
/// machine gives them.
#[derive(Clone, Debug, Serialize)]
pub struct Profile {
    /// Filter updates timed.
    pub filter_updates: u64,
    /// The phases, in update order.
    pub phases: Vec<PhaseShare>,
    /// Hardware counters over the one-thread bank's timed rounds, per particle-update
    /// (`None` with `--updates`, which runs no one-thread bank, or when unavailable).
    pub hardware: Option<HardwarePerParticle>,
    /// Why there are no hardware counters, when there are none.
    pub hardware_unavailable: Option<String>,
}

/// One phase's part of a filter update.
#[derive(Clone, Debug, Serialize)]
pub struct PhaseShare {
    /// The phase.
    pub phase: Phase,
    /// Its name in reports.
    pub name: &'static str,
    /// Its share of the time in filter updates.
    pub share: f64,
    /// Microseconds per filter update.
    pub us_per_filter_update: f64,
    /// Nanoseconds per particle-update.
    pub ns_per_particle: f64,
}

/// Hardware counts per particle-update.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct HardwarePerParticle {
    /// Instructions retired.
    pub instructions: f64,
    /// CPU cycles.
    pub cycles: f64,
    /// Instructions per cycle.
    pub ipc: f64,
    /// Last-level cache misses.
    pub cache_misses: f64,
}

impl Profile {
    fn of(
        times: &PhaseTimes,
        particles: usize,
        hardware: Result<HardwarePerParticle, CounterError>,
    ) -> Self {
        let total = times.total().max(f64::MIN_POSITIVE);
        let n = times.updates.max(1) as f64;
        let phases = Phase::ALL
            .iter()
            .map(|&phase| PhaseShare {
                phase,
                name: phase.name(),
                share: times.of(phase) / total,
                us_per_filter_update: times.of(phase) / n * 1e6,
                ns_per_particle: times.of(phase) / n / particles as f64 * 1e9,
            })
            .collect();
        let (hardware, hardware_unavailable) = match hardware {
            Ok(h) => (Some(h), None),
            Err(why) => (None, Some(why.to_string())),
        };
        Self {
            filter_updates: times.updates,
            phases,
            hardware,
            hardware_unavailable,
        }
    }
}

/// Nearest-rank quantiles of a sample.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Spread {
    /// The 10th percentile.
    pub p10: f64,
    /// The median.
    pub p50: f64,
    /// The 90th percentile.
    pub p90: f64,
    /// The largest.
    pub max: f64,
}

impl Spread {
    /// The quantiles of `sample` (all zero when it is empty); sorts it.
    pub fn of(sample: &mut [f64]) -> Self {
        sample.sort_by(f64::total_cmp);
        let rank = |q: f64| match sample.len() {
            0 => 0.0,
            n => sample[((q * n as f64).ceil() as usize).clamp(1, n) - 1],
        };
        Self {
            p10: rank(0.1),
            p50: rank(0.5),
            p90: rank(0.9),
            max: rank(1.0),
        }
    }
}

/// Why the bench cannot run.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// A count that must be at least 1.
    #[error("--filters, --particles, --threads, --rounds and --updates must be at least 1")]
    Empty,
    /// The env id, or its filter model.
    #[error(transparent)]
    TestBed(#[from] crate::testbed::TestBedError),
    /// A bad noise sigma.
    #[error(transparent)]
    Noise(#[from] crate::filter::noise::NoiseError),
    /// The filter bank refused its config.
    #[error(transparent)]
    Bank(#[from] crate::filter::BankError),
    /// The run would not fit the machine.
    #[error(transparent)]
    Budget(#[from] crate::budget::BudgetError),
    /// The env refused a recorded step.
    #[error(transparent)]
    Step(#[from] crate::testbed::StepError),
    /// The hardware counters failed after they opened.
    #[error(transparent)]
    Counters(#[from] CounterError),
}

/// Pre-recorded joint actions and noisy joint observations for every filter.
struct Workload<A> {
    steps: usize,
    /// `actions[k]`: every filter's joint action of step k, filter after filter.
    actions: Vec<Vec<A>>,
    /// `obs[k]`: every filter's joint observation after step k (`obs[0]` at reset).
    obs: Vec<Vec<f32>>,
}

/// Heuristic (H1) episodes, one per filter, continued past their ends with a new
/// seeded reset so every filter has `steps` steps; each agent acts on its clean view.
fn record_lbf(
    spec: &LbfSpec,
    filters: usize,
    steps: usize,
    sigma: f32,
    seed: u64,
) -> Result<Workload<Action>, BenchError> {
    let n = spec.players();
    let mut agents: Vec<Vec<HeuristicAgent>> = (0..filters)
        .map(|b| {
            (0..n)
                .map(|i| HeuristicAgent::new(HeuristicKind::H1, seed + b as u64, i as u64))
                .collect()
        })
        .collect();
    let mut view = LbfView::default();
    let act =
        |agents: &mut Vec<HeuristicAgent>, lock: &mut LockStep<Lbf>, b, picks: &mut [usize]| {
            let len = lock.bed().obs_len();
            for (i, pick) in picks.iter_mut().enumerate() {
                view.fill_from_vector_obs(&lock.clean(b)[i * len..(i + 1) * len], spec);
                *pick = agents[i].act(&view, lock.env(b).valid_actions(i)) as usize;
            }
        };
    let bed = Lbf::from_spec(spec.clone());
    record(bed, &mut agents, steps, sigma, seed, act, |_| {})
}

/// Episodes of pfmarl's RWARE heuristic, one per filter, reset when done; the
/// heuristic draws from its env's noise stream.
fn record_rware(
    spec: &RwareSpec,
    filters: usize,
    steps: usize,
    sigma: f32,
    seed: u64,
) -> Result<Workload<RwareCommand>, BenchError> {
    let mut agents: Vec<RwareHeuristic> = (0..filters).map(|_| RwareHeuristic::new()).collect();
    let mut actions = vec![RwareAction::Noop; spec.n_agents()];
    let act = |agent: &mut RwareHeuristic, lock: &mut LockStep<Rware>, b, picks: &mut [usize]| {
        let (env, rng) = lock.env_and_stream(b);
        agent.act_into(env, rng, &mut actions);
        for (p, &a) in picks.iter_mut().zip(&actions) {
            *p = a as usize;
        }
    };
    let bed = Rware::from_spec(spec.clone());
    record(
        bed,
        &mut agents,
        steps,
        sigma,
        seed,
        act,
        RwareHeuristic::reset,
    )
}

/// The workload of `agents.len()` envs of `bed` in lock step under Gaussian noise
/// `sigma`: env b starts from seed `seed + b` with noise stream `(seed, 1000 + b)`,
/// and its r-th reset takes seed `seed + r * filters + b` (the stream continues).
/// `act` picks env b's joint action from its agents' state; `restarted` tells them
/// of a reset.
fn record<B: TestBed, P>(
    bed: B,
    agents: &mut [P],
    steps: usize,
    sigma: f32,
    seed: u64,
    mut act: impl FnMut(&mut P, &mut LockStep<B>, usize, &mut [usize]),
    restarted: impl Fn(&mut P),
) -> Result<Workload<<B::Model as Model>::Action>, BenchError> {
    let noise = NoiseModel::gaussian(sigma);
    noise.validate()?;
    let (filters, n) = (agents.len(), bed.n_agents());
    let envs = (0..filters)
        .map(|b| bed.make_env(seed + b as u64))
        .collect();
    let rngs = (0..filters)
        .map(|b| stream(seed, 1000 + b as u64))
        .collect();
    let mut lock = LockStep::new(bed, noise, envs, rngs);
    let mut w = Workload {
        steps,
        actions: Vec::with_capacity(steps),
        obs: Vec::with_capacity(steps + 1),
    };
    w.obs.push(lock.noisy_all().to_vec());
    let mut resets = vec![0usize; filters];
    let (mut picks, mut rewards) = (vec![0usize; n], vec![0.0f32; n]);
    for _ in 0..steps {
        let mut joint = Vec::with_capacity(filters * n);
        for b in 0..filters {
            act(&mut agents[b], &mut lock, b, &mut picks);
            joint.extend(picks.iter().map(|&p| lock.bed().command(p)));
            let (_, end) = lock.step_env(b, &picks, &mut rewards)?;
            if end.done() {
                resets[b] += 1;
                lock.reset_env(b, Some(seed + (resets[b] * filters + b) as u64));
                restarted(&mut agents[b]);
            }
            lock.observe(b);
        }
        w.actions.push(joint);
        w.obs.push(lock.noisy_all().to_vec());
    }
    Ok(w)
}

/// What a timed run keeps of every bank update.
#[derive(Default)]
struct Record {
    /// Each update's wall time, in microseconds (not kept for side-by-side banks).
    times_us: Vec<f64>,
    /// Where each update's time went, when the bank times its updates.
    timings: Vec<UpdateTiming>,
}

impl Record {
    /// Room for `updates` updates, reserved now: the main variant's allocations are
    /// counted.
    fn with_capacity(updates: usize) -> Self {
        Self {
            times_us: Vec::with_capacity(updates),
            timings: Vec::with_capacity(updates),
        }
    }
}

/// Runs `count` bank updates cycling over the workload; returns the seconds taken and,
/// given `record`, records each update there.
fn run_updates<M: Model>(
    bank: &mut FilterBank<M>,
    w: &Workload<M::Action>,
    count: usize,
    mut record: Option<&mut Record>,
) -> f64 {
    let start = Instant::now();
    let mut last = start;
    for k in 0..count {
        update_step(bank, w, k);
        let now = Instant::now();
        if let Some(record) = record.as_mut() {
            record.times_us.push((now - last).as_secs_f64() * 1e6);
            record.timings.extend(bank.last_timing());
        }
        last = now;
    }
    last.duration_since(start).as_secs_f64()
}

/// The share of the summed update time spent beyond the median update, in the
/// updates `counts` picks: what updates slower than usual (a stalled vCPU) cost.
fn slow_share(timings: &[UpdateTiming], counts: impl Fn(&UpdateTiming) -> bool) -> f64 {
    let mut walls: Vec<f64> = timings.iter().map(|t| t.wall_s).collect();
    let typical = median(&mut walls);
    let total: f64 = timings.iter().map(|t| t.wall_s).sum();
    let beyond: f64 = timings
        .iter()
        .filter(|t| counts(t))
        .map(|t| (t.wall_s - typical).max(0.0))
        .sum();
    if total > 0.0 { beyond / total } else { 0.0 }
}

/// The median of `f` over the timings, in microseconds.
fn median_us(timings: &[UpdateTiming], f: impl Fn(&UpdateTiming) -> f64) -> f64 {
    let mut v: Vec<f64> = timings.iter().map(|t| f(t) * 1e6).collect();
    median(&mut v)
}

/// Bank update `k` of the workload (it cycles). A bank of fewer filters than the
/// workload uses the first ones.
fn update_step<M: Model>(bank: &mut FilterBank<M>, w: &Workload<M::Action>, k: usize) {
    let b = bank.filters().len();
    let model = bank.filters()[0].model();
    let (per_a, per_o) = (model.n_agents(), model.n_agents() * model.obs_len());
    let step = k % w.steps;
    // Lengths are consistent by construction, so the update cannot fail.
    let _ = bank.update(&w.actions[step][..per_a * b], &w.obs[step + 1][..per_o * b]);
}

/// The filters of each side-by-side bank: one bank per thread (at most one per
/// filter), the filters split as evenly as they go.
fn split_filters(filters: usize, threads: usize) -> Vec<usize> {
    (0..threads.min(filters))
        .map(|i| filters / threads + usize::from(i < filters % threads))
        .collect()
}

/// Runs every bank on a thread of its own (the caller's for the first) until `secs`
/// have passed; returns their particle-updates per second, summed. A fixed time, not
/// a fixed count, so that every bank runs while the others do.
fn run_side_by_side<M: Model>(
    banks: &mut [(FilterBank<M>, Record)],
    w: &Workload<M::Action>,
    secs: f64,
) -> f64 {
    let start = Instant::now();
    let until = |(bank, record): &mut (FilterBank<M>, Record)| {
        let mut k = 0;
        let elapsed = loop {
            update_step(bank, w, k);
            record.timings.extend(bank.last_timing());
            k += 1;
            let elapsed = start.elapsed().as_secs_f64();
            if elapsed >= secs {
                break elapsed;
            }
        };
        let particles = bank.filters().len() * bank.filters()[0].config().particles;
        (particles * k) as f64 / elapsed
    };
    let Some((first, rest)) = banks.split_first_mut() else {
        return 0.0;
    };
    std::thread::scope(|scope| {
        let others: Vec<_> = rest
            .iter_mut()
            .map(|bank| scope.spawn(|| until(bank)))
            .collect();
        let mine = until(first);
        // A panic in an update is a bug; re-raise it.
        mine + others
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
            .sum::<f64>()
    })
}

/// The median (0 for an empty sample, as in [`Spread::of`]); sorts the sample.
fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let m = v.len() / 2;
    if v.is_empty() {
        0.0
    } else if v.len() % 2 == 1 {
        v[m]
    } else {
        (v[m - 1] + v[m]) / 2.0
    }
}

/// The instruction set `wide` compiled to.
pub fn isa() -> &'static str {
    if cfg!(all(target_feature = "avx2", target_feature = "fma")) {
        "x86-64-v3 (AVX2+FMA)"
    } else if cfg!(target_feature = "avx") {
        "AVX"
    } else if cfg!(target_feature = "sse4.1") {
        "SSE4.1"
    } else if cfg!(target_arch = "x86_64") {
        "SSE2"
    } else if cfg!(target_arch = "aarch64") {
        "NEON"
    } else {
        "scalar"
    }
}

/// Refuses a workload that cannot fit, before it is recorded: the report holds up to
/// four banks at once (the main one, one thread, the scalar path, the side-by-side
/// banks) and the recorded observations.
fn check_fits<M: Model>(cfg: &BenchConfig, model: &M, steps: usize) -> Result<(), BenchError> {
    let budget = crate::budget::Budget::of_machine();
    budget.check_threads(cfg.threads, "--threads")?;
    let filter = FilterConfig {
        particles: cfg.particles,
        beta: cfg.beta,
        variant: cfg.filter_variant,
        mutation: cfg.mutation,
        ..FilterConfig::default()
    };
    let bank = FilterBank::bytes_needed(model, &filter, cfg.filters, cfg.threads);
    let workload = (cfg.filters as u64)
        .saturating_mul((steps + 1) as u64)
        .saturating_mul(4 * (model.n_agents() * (model.obs_len() + 1)) as u64);
    budget
        .check_memory(
            bank.saturating_mul(4).saturating_add(workload),
            &format!(
                "{} filters x {} particles (4 banks)",
                cfg.filters, cfg.particles
            ),
            "--particles or --filters",
        )
        .map_err(BenchError::from)
}

/// Measures the bank. `allocations` reads a process-wide allocation counter (or 0).
pub fn run(cfg: &BenchConfig, allocations: &dyn Fn() -> usize) -> Result<BenchReport, BenchError> {
    let counts = [cfg.filters, cfg.particles, cfg.threads, cfg.rounds];
    if counts.contains(&0) || cfg.updates == Some(0) {
        return Err(BenchError::Empty);
    }
    let steps = 48;
    let no_model = |e: String| TestBedError::Model(e);
    match resolve(&cfg.env)? {
        AnyTestBed::Rware(bed) => {
            let model = bed.model()?;
            check_fits(cfg, &model, steps)?;
            let w = record_rware(bed.spec(), cfg.filters, steps, cfg.sigma, cfg.seed)?;
            let scalar =
                RwareScalarModel::new(bed.spec().clone()).map_err(|e| no_model(e.to_string()))?;
            measure(cfg, model, scalar, &w, allocations)
        }
        AnyTestBed::Lbf(bed) => {
            let model = bed.model()?;
            check_fits(cfg, &model, steps)?;
            let w = record_lbf(bed.spec(), cfg.filters, steps, cfg.sigma, cfg.seed)?;
            let scalar =
                LbfScalarModel::new(bed.spec().clone()).map_err(|e| no_model(e.to_string()))?;
            measure(cfg, model, scalar, &w, allocations)
        }
    }
}

/// The timed comparison for one model and its scalar reference path.
fn measure<M: Model, S: Model<Action = M::Action>>(
    cfg: &BenchConfig,
    model: M,
    scalar_model: S,
    w: &Workload<M::Action>,
    allocations: &dyn Fn() -> usize,
) -> Result<BenchReport, BenchError> {
    let filter_cfg = FilterConfig {
        particles: cfg.particles,
        beta: cfg.beta,
        seed: cfg.seed,
        variant: cfg.filter_variant,
        mutation: cfg.mutation,
        ..FilterConfig::default()
    };
    let work = (cfg.filters * cfg.particles) as f64;
    // The second buffer exists only when beta < 1/2 (see ParticleFilter::update).
    let kept = filter_cfg.kept();
    let buffers = if filter_cfg.particles - kept > kept {
        2
    } else {
        1
    };
    // A model with twins keeps each slot's first equal slot too (4 bytes).
    let twins = if M::TWINS { 4 } else { 0 };
    let bytes = buffers * (model.bytes_per_particle() + 4) + twins;

    let mut main = FilterBank::new(
        model.clone(),
        filter_cfg,
        cfg.filters,
        cfg.threads,
        &w.obs[0],
    )?;
    let scratch = main
        .scratch_bytes()
        .div_ceil(cfg.filters * filter_cfg.particles);
    let thread_scratch = Scratch::for_model(&model, filter_cfg.particles)
        .bytes()
        .div_ceil(filter_cfg.particles);
    // Warm up and size the timed runs to about 0.3 s each.
    let t1 = run_updates(&mut main, w, 2, None) / 2.0;
    let per_round = ((0.3 / t1.max(1e-6)).ceil() as usize).clamp(3, 10_000);

    if let Some(n) = cfg.updates {
        let mut record = Record::with_capacity(n);
        main.time_phases(cfg.profile);
        let before = allocations();
        let secs = run_updates(&mut main, w, n, Some(&mut record));
        let allocs = (allocations() - before) as f64 / n.max(1) as f64;
        let profile = cfg.profile.then(|| {
            Profile::of(
                &main.phase_times(),
                cfg.particles,
                Err(CounterError::NotRun("the hardware counters are read over the one-thread bank, which --updates does not run")),
            )
        });
        return Ok(BenchReport {
            env: cfg.env.clone(),
            particles: cfg.particles,
            beta: cfg.beta,
            filter_variant: cfg.filter_variant.name().into(),
            filters: cfg.filters,
            threads: cfg.threads,
            isa: isa().into(),
            updates_per_s: work * n as f64 / secs,
            updates_per_s_1t: None,
            scalar_updates_per_s_1t: None,
            ratio_simd_vs_scalar: None,
            ratio_2t_vs_1t: None,
            side_by_side_updates_per_s: None,
            ratio_bank_vs_side_by_side: None,
            bytes_per_particle: bytes,
            scratch_bytes_per_particle: scratch,
            scratch_bytes_per_thread_per_particle: thread_scratch,
            allocations_per_update: allocs,
            identical_copy_share: None,
            bank_updates_timed: n,
            rounds_updates_per_s: vec![work * n as f64 / secs],
            rounds_updates_per_s_1t: Vec::new(),
            update_us: Spread::of(&mut record.times_us),
            update_us_1t: None,
            ratio_2t_vs_1t_median_update: None,
            filter_us: None,
            filter_us_1t: None,
            filter_us_side_by_side: None,
            overhead_us: None,
            slow_update_share: None,
            slow_update_share_1t: None,
            slow_update_share_caller_last: None,
            profile,
        });
    }

    let mut single = FilterBank::new(model.clone(), filter_cfg, cfg.filters, 1, &w.obs[0])?;
    // The scalar path is far slower: a few filters suffice, the rate is per particle.
    let scalar_filters = cfg.filters.min(4);
    let mut scalar = FilterBank::new(
        scalar_model,
        filter_cfg,
        scalar_filters,
        1,
        &w.obs[0][..w.obs[0].len() / cfg.filters * scalar_filters],
    )?;
    let scalar_work = (scalar_filters * cfg.particles) as f64;
    let per_filter_obs = w.obs[0].len() / cfg.filters;
    let mut side_by_side = split_filters(cfg.filters, cfg.threads)
        .into_iter()
        .map(|filters| {
            let first_obs = &w.obs[0][..per_filter_obs * filters];
            let mut bank = FilterBank::new(model.clone(), filter_cfg, filters, 1, first_obs)?;
            bank.time_updates(true);
            // A side-by-side bank holds 1/T of the filters for a round's time, so it
            // makes about T times the main bank's updates; room for them, within
            // reason (more only allocates, and these banks' allocations are not
            // counted).
            let updates = (cfg.threads * cfg.rounds * per_round).min(1 << 16);
            let record = Record {
                times_us: Vec::new(),
                timings: Vec::with_capacity(updates),
            };
            Ok::<_, BenchError>((bank, record))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let round_secs = per_round as f64 * t1;
    // Warm up the one-thread bank as the main one was (the first touches of its scratch).
    run_updates(&mut single, w, 2, None);
    let ts = run_updates(&mut scalar, w, 1, None);
    let scalar_per_round = ((0.3 / ts.max(1e-6)).ceil() as usize).clamp(1, 1000);

    let bar = ProgressBar::new(cfg.rounds as u64);
    bar.set_style(
        ProgressStyle::with_template("bench {bar:30} round {pos}/{len} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let (mut rate_main, mut rate_1t, mut rate_scalar) = (Vec::new(), Vec::new(), Vec::new());
    let mut rate_side = Vec::new();
    let (mut allocs, mut timed) = (0usize, 0usize);
    let mut record_main = Record::with_capacity(cfg.rounds * per_round);
    let mut record_1t = Record::with_capacity(cfg.rounds * per_round);
    main.time_updates(true);
    single.time_updates(true);
    main.time_phases(cfg.profile);
    let mut counters = if cfg.profile {
        ThreadCounters::open().map(Some)
    } else {
        Ok(None)
    };
    for _ in 0..cfg.rounds {
        let before = allocations();
        let s = run_updates(&mut main, w, per_round, Some(&mut record_main));
        allocs += allocations() - before;
        timed += per_round;
        rate_main.push(work * per_round as f64 / s);
        if let Ok(Some(c)) = &mut counters {
            c.enable()?;
        }
        let s = run_updates(&mut single, w, per_round, Some(&mut record_1t));
        if let Ok(Some(c)) = &mut counters {
            c.disable()?;
        }
        rate_1t.push(work * per_round as f64 / s);
        rate_side.push(run_side_by_side(&mut side_by_side, w, round_secs));
        let s = run_updates(&mut scalar, w, scalar_per_round, None);
        rate_scalar.push(scalar_work * scalar_per_round as f64 / s);
        bar.set_message(format!(
            "{:.1} M/s",
            rate_main.last().copied().unwrap_or(0.0) / 1e6
        ));
        bar.inc(1);
    }
    bar.finish_and_clear();
    single.count_copies(true);
    run_updates(&mut single, w, per_round.min(20), None);
    let identical_copy_share = single.copy_census().map(|c| c.identical_share());
    single.count_copies(false);
    let profile = match counters {
        Ok(None) => None,
        counters => {
            let particle_updates = (cfg.rounds * per_round * cfg.filters * cfg.particles) as f64;
            let hardware = counters.and_then(|c| {
                let counts = c.expect("profiling").read()?;
                Ok(HardwarePerParticle {
                    instructions: counts.instructions as f64 / particle_updates,
                    cycles: counts.cycles as f64 / particle_updates,
                    ipc: counts.instructions as f64 / counts.cycles.max(1) as f64,
                    cache_misses: counts.cache_misses as f64 / particle_updates,
                })
            });
            Some(Profile::of(&main.phase_times(), cfg.particles, hardware))
        }
    };
    let (rounds, rounds_1t) = (rate_main.clone(), rate_1t.clone());
    let update_us = Spread::of(&mut record_main.times_us);
    let update_us_1t = Spread::of(&mut record_1t.times_us);
    let (m, one, sc, side) = (
        median(&mut rate_main),
        median(&mut rate_1t),
        median(&mut rate_scalar),
        median(&mut rate_side),
    );
    Ok(BenchReport {
        env: cfg.env.clone(),
        particles: cfg.particles,
        beta: cfg.beta,
        filter_variant: cfg.filter_variant.name().into(),
        filters: cfg.filters,
        threads: cfg.threads,
        isa: isa().into(),
        updates_per_s: m,
        updates_per_s_1t: Some(one),
        scalar_updates_per_s_1t: Some(sc),
        ratio_simd_vs_scalar: Some(one / sc),
        ratio_2t_vs_1t: Some(m / one),
        side_by_side_updates_per_s: Some(side),
        ratio_bank_vs_side_by_side: Some(m / side),
        bytes_per_particle: bytes,
        scratch_bytes_per_particle: scratch,
        scratch_bytes_per_thread_per_particle: thread_scratch,
        allocations_per_update: allocs as f64 / timed.max(1) as f64,
        identical_copy_share,
        bank_updates_timed: timed,
        rounds_updates_per_s: rounds,
        rounds_updates_per_s_1t: rounds_1t,
        ratio_2t_vs_1t_median_update: Some(update_us_1t.p50 / update_us.p50),
        update_us,
        update_us_1t: Some(update_us_1t),
        filter_us: Some(median_us(&record_main.timings, UpdateTiming::filter_s)),
        filter_us_1t: Some(median_us(&record_1t.timings, UpdateTiming::filter_s)),
        filter_us_side_by_side: Some({
            let all: Vec<UpdateTiming> = side_by_side
                .iter()
                .flat_map(|(_, record)| record.timings.iter().copied())
                .collect();
            median_us(&all, UpdateTiming::filter_s)
        }),
        overhead_us: Some(median_us(&record_main.timings, UpdateTiming::overhead_s)),
        slow_update_share: Some(slow_share(&record_main.timings, |_| true)),
        slow_update_share_1t: Some(slow_share(&record_1t.timings, |_| true)),
        slow_update_share_caller_last: (cfg.threads > 1)
            .then(|| slow_share(&record_main.timings, UpdateTiming::caller_last)),
        profile,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::lbf::{LbfModel, parse_lbf_id};

    #[test]
    fn spread_takes_nearest_rank_quantiles() {
        // 1..=20 shuffled: p10 is the 2nd value, p50 the 10th, p90 the 18th.
        let mut sample: Vec<f64> = (1..=20).map(|i| ((i * 7) % 20 + 1) as f64).collect();
        let s = Spread::of(&mut sample);
        assert_eq!((s.p10, s.p50, s.p90, s.max), (2.0, 10.0, 18.0, 20.0));
        // Seven values: ranks ceil(0.7) = 1, ceil(3.5) = 4, ceil(6.3) = 7.
        let s = Spread::of(&mut [70.0, 10.0, 40.0, 20.0, 60.0, 30.0, 50.0]);
        assert_eq!((s.p10, s.p50, s.p90, s.max), (10.0, 40.0, 70.0, 70.0));
        let one = Spread::of(&mut [3.5]);
        assert_eq!((one.p10, one.p50, one.p90, one.max), (3.5, 3.5, 3.5, 3.5));
        let none = Spread::of(&mut []);
        assert_eq!(none.max, 0.0);
    }

    fn small() -> BenchConfig {
        BenchConfig {
            filters: 2,
            particles: 64,
            rounds: 3,
            ..BenchConfig::default()
        }
    }

    #[test]
    fn a_profile_splits_every_timed_filter_update_into_its_phases() {
        for updates in [None, Some(4)] {
            let cfg = BenchConfig {
                updates,
                profile: true,
                ..small()
            };
            let r = run(&cfg, &|| 0).unwrap();
            let p = r.profile.expect("--profile gives a profile");
            // Every filter update of the main bank, and no other bank's.
            assert_eq!(
                p.filter_updates as usize,
                r.bank_updates_timed * cfg.filters
            );
            let names: Vec<_> = p.phases.iter().map(|s| s.phase).collect();
            assert_eq!(names, Phase::ALL);
            let shares: f64 = p.phases.iter().map(|s| s.share).sum();
            assert!((shares - 1.0).abs() < 1e-9, "shares sum to {shares}");
            assert!(
                p.phases.iter().all(|s| s.us_per_filter_update > 0.0),
                "{:?}",
                p.phases
            );
            for s in &p.phases {
                let ns = s.us_per_filter_update * 1e3 / cfg.particles as f64;
                assert!((s.ns_per_particle / ns - 1.0).abs() < 1e-9);
            }
            // Either counts or the reason there are none.
            assert!(p.hardware.is_some() != p.hardware_unavailable.is_some());
        }
        let plain = run(&small(), &|| 0).unwrap();
        assert!(plain.profile.is_none());
    }

    #[test]
    fn without_mutation_every_copy_is_its_source_and_with_it_most_are_not() {
        // The paper's copies are the best particles' copies, mutated: with every rate
        // at 0 each copy is identical to its source; step 1 moves an entity of each.
        let share = |mutation: MutationRates| {
            let cfg = BenchConfig {
                mutation,
                ..small()
            };
            run(&cfg, &|| 0).unwrap().identical_copy_share.unwrap()
        };
        let none = MutationRates {
            step: 0.0,
            attribute: 0.0,
            redraw: 0.0,
        };
        assert_eq!(share(none), 1.0);
        let always_step = MutationRates { step: 1.0, ..none };
        let default = share(MutationRates::default());
        assert!(share(always_step) < default && default < 1.0, "{default}");
    }

    #[test]
    fn one_timed_update_gives_the_same_time_as_rate_and_as_spread() {
        let cfg = BenchConfig {
            updates: Some(1),
            ..small()
        };
        let r = run(&cfg, &|| 0).unwrap();
        let secs_from_rate = (cfg.filters * cfg.particles) as f64 / r.updates_per_s;
        let us = r.update_us;
        assert_eq!((us.p10, us.p50, us.p90), (us.max, us.max, us.max));
        assert!(
            (us.max / (secs_from_rate * 1e6) - 1.0).abs() < 1e-9,
            "{us:?} against {secs_from_rate} s"
        );
        assert!(r.update_us_1t.is_none() && r.rounds_updates_per_s_1t.is_empty());
    }

    #[test]
    fn side_by_side_banks_split_the_filters_evenly() {
        assert_eq!(split_filters(64, 2), [32, 32]);
        assert_eq!(split_filters(5, 2), [3, 2]);
        assert_eq!(split_filters(7, 3), [3, 2, 2]);
        assert_eq!(split_filters(2, 3), [1, 1]);
        assert_eq!(split_filters(1, 1), [1]);
    }

    #[test]
    fn side_by_side_runs_every_bank_until_the_time_is_up() {
        let cfg = small();
        let spec = parse_lbf_id(&cfg.env).unwrap().validate().unwrap();
        let w = record_lbf(&spec, cfg.filters, 4, cfg.sigma, cfg.seed).unwrap();
        let model = LbfModel::new(spec).unwrap();
        let filter_cfg = FilterConfig {
            particles: cfg.particles,
            ..FilterConfig::default()
        };
        let per = w.obs[0].len() / cfg.filters;
        let mut banks: Vec<_> = (0..3)
            .map(|_| {
                let bank = FilterBank::new(model.clone(), filter_cfg, 1, 1, &w.obs[0][..per]);
                (bank.unwrap(), Record::default())
            })
            .collect();
        let secs = 0.05;
        let start = Instant::now();
        let rate = run_side_by_side(&mut banks, &w, secs);
        let elapsed = start.elapsed().as_secs_f64();
        assert!(elapsed >= secs, "{elapsed} s");
        let updates: Vec<u64> = banks.iter().map(|b| b.0.filters()[0].updates()).collect();
        assert!(updates.iter().all(|&u| u > 0), "{updates:?}");
        // The summed rate counts every bank's updates, over (at most) the time taken.
        let counted = updates.iter().sum::<u64>() as f64 * cfg.particles as f64 / elapsed;
        assert!(rate >= counted, "{rate} against {counted}");
    }

    #[test]
    fn alternated_rounds_report_both_banks_per_round() {
        let cfg = small();
        let r = run(&cfg, &|| 0).unwrap();
        assert_eq!(r.rounds_updates_per_s.len(), cfg.rounds);
        assert_eq!(r.rounds_updates_per_s_1t.len(), cfg.rounds);
        // Three rounds: the reported rates are the rounds' medians.
        let mut one = r.rounds_updates_per_s_1t.clone();
        assert_eq!(Some(median(&mut one)), r.updates_per_s_1t);
        let mut main = r.rounds_updates_per_s.clone();
        assert_eq!(median(&mut main), r.updates_per_s);
        let side = r.side_by_side_updates_per_s.unwrap();
        assert!(side > 0.0);
        assert_eq!(r.ratio_bank_vs_side_by_side, Some(r.updates_per_s / side));
        for s in [r.update_us, r.update_us_1t.unwrap()] {
            assert!(0.0 < s.p10 && s.p10 <= s.p50 && s.p50 <= s.p90 && s.p90 <= s.max);
        }
        // Every round's mean update time lies within the sample's range.
        let work = (cfg.filters * cfg.particles) as f64;
        let slowest_round = r
            .rounds_updates_per_s
            .iter()
            .copied()
            .fold(f64::MAX, f64::min);
        assert!(work / slowest_round * 1e6 <= r.update_us.max);
        // The time split: a filter update takes less than a bank update, and the bank's
        // own cost is what is left of the median update.
        let (p50, p50_1t) = (r.update_us.p50, r.update_us_1t.unwrap().p50);
        assert_eq!(r.ratio_2t_vs_1t_median_update, Some(p50_1t / p50));
        // Each filter update lies inside its bank update, so the typical one is at most
        // the slowest bank update (comparing across banks would time the host instead).
        for (f, bank) in [
            (r.filter_us, r.update_us),
            (r.filter_us_1t, r.update_us_1t.unwrap()),
        ] {
            assert!(
                f.is_some_and(|f| 0.0 < f && f <= bank.max),
                "{f:?} {bank:?}"
            );
        }
        assert!(r.filter_us_side_by_side.is_some_and(|f| f > 0.0));
        assert!(
            r.overhead_us.is_some_and(|o| o < p50),
            "{:?}",
            r.overhead_us
        );
        let (all, caller) = (
            r.slow_update_share.unwrap(),
            r.slow_update_share_caller_last,
        );
        assert!((0.0..1.0).contains(&all) && caller.is_some_and(|c| (0.0..=all).contains(&c)));
        assert!(
            r.slow_update_share_1t
                .is_some_and(|s| (0.0..1.0).contains(&s))
        );
    }

    fn timing(wall_s: f64, caller_last: bool) -> UpdateTiming {
        UpdateTiming {
            wall_s,
            busy_s: wall_s,
            filters: 2,
            threads: 2,
            caller_done_s: if caller_last { wall_s } else { 0.0 },
            workers_done_s: Some(if caller_last { 0.0 } else { wall_s }),
        }
    }

    #[test]
    fn slow_share_counts_the_time_beyond_the_median_update() {
        // Updates of 1, 1, 1, 3 and 4 ms: the median is 1 ms, so 2 + 3 of the 10 ms are
        // beyond it; the 4 ms one had the caller last.
        let t: Vec<UpdateTiming> = [
            (1.0, false),
            (3.0, false),
            (1.0, true),
            (4.0, true),
            (1.0, false),
        ]
        .iter()
        .map(|&(ms, caller)| timing(ms * 1e-3, caller))
        .collect();
        assert!((slow_share(&t, |_| true) - 0.5).abs() < 1e-12);
        assert!((slow_share(&t, UpdateTiming::caller_last) - 0.3).abs() < 1e-12);
        assert_eq!(slow_share(&[], |_| true), 0.0);
        let median_wall = median_us(&t, |t| t.wall_s);
        assert!((median_wall - 1000.0).abs() < 1e-9);
    }
}
