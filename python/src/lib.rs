//! `pfmarl._native`: the Rust half of the Python module.
//!
//! Thin classes over the core crate: [`Env`] (one exact env, for the PettingZoo
//! class), [`VectorEnv`] (the core's `VecRunner`), [`FilterBank`] (the core's bank on
//! numpy arrays) and [`Noise`] (the noise model, for the wrapper of the packages'
//! envs), and the experiment functions (a plan's cells, one cell's run, the
//! aggregate) that `pfmarl.experiment` and its Ray driver call. Every hot call writes into numpy buffers the caller preallocated and runs
//! with the GIL released; a Rust panic becomes a `RuntimeError`, never an abort.
//! Argument checks with friendly messages are the Python layer's; the checks here
//! are the last line (shapes, ranges), so bad input is a `ValueError`, never UB.

use numpy::{PyReadonlyArrayDyn, PyReadwriteArrayDyn, PyUntypedArrayMethods};
use pfmarl::budget::{Budget, BudgetError};
use pfmarl::envs::lbf::LbfModel;
use pfmarl::filter::{
    FilterBank as CoreBank, FilterConfig, Guided, InitMode, Model, MutationRates, NoiseModel,
    ObsLayout, Param, Variant,
};
use pfmarl::rng::stream;
use pfmarl::runner::{
    Condition, EstimateKind, MaskSource, PooledViews, StepBuffers, VecConfig, VecRunner,
    estimate_observation, estimate_observations, estimate_state,
};
use pfmarl::testbed::{AnyTestBed, Lbf, Rware, TestBed, resolve_with};
use pyo3::exceptions::{PyImportError, PyMemoryError, PyOSError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use rand_xoshiro::Xoshiro256PlusPlus;
use std::panic::{AssertUnwindSafe, catch_unwind};

/// One value per test-bed family, boxed (the variants are large and of unequal size).
enum Family<L, R> {
    Lbf(Box<L>),
    Rware(Box<R>),
}

/// Runs the same expression on whichever family a [`Family`] holds.
macro_rules! on_family {
    ($e:expr, $x:ident => $body:expr) => {
        match $e {
            Family::Lbf($x) => $body,
            Family::Rware($x) => $body,
        }
    };
}

fn value_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// A run that cannot fit: `MemoryError` for memory, `ValueError` for the rest.
fn budget_error(e: BudgetError) -> PyErr {
    match e {
        BudgetError::Memory { .. } => PyMemoryError::new_err(e.to_string()),
        other => PyValueError::new_err(other.to_string()),
    }
}

/// A vector run's error, with a refused budget as `MemoryError`.
fn runner_error(e: pfmarl::runner::VecRunnerError) -> PyErr {
    match e {
        pfmarl::runner::VecRunnerError::Budget(b) => budget_error(b),
        pfmarl::runner::VecRunnerError::Bank(pfmarl::filter::BankError::Budget(b)) => {
            budget_error(b)
        }
        other => value_error(other),
    }
}

/// `noise` checked for observations of `layout` ([`NoiseModel::validate_for`]), its
/// errors naming the keyword arguments.
fn noise_fits(noise: &NoiseModel, layout: &ObsLayout) -> PyResult<()> {
    use pfmarl::filter::noise::NoiseError;
    let Err(e) = noise.validate_for(layout) else {
        return Ok(());
    };
    Err(PyValueError::new_err(match e {
        NoiseError::Sigma(s) => format!("noise_sigma = {s} must be a finite number >= 0"),
        NoiseError::Miss(p) => format!("miss_prob = {p} must be in [0, 1]"),
        NoiseError::Flip(p) => format!("flip_prob = {p} must be in [0, 1]"),
        NoiseError::NothingToMiss(p) => format!(
            "miss_prob = {p}, but these observations have no entity slots to drop (RWARE's); use flip_prob"
        ),
        NoiseError::NothingToFlip(p) => format!(
            "flip_prob = {p}, but these observations have no binary features to invert (LBF's); use miss_prob"
        ),
    }))
}

/// The budget of a call: `max_memory` bytes, or the machine's available memory.
fn budget_of(max_memory: Option<u64>) -> Budget {
    max_memory.map_or_else(Budget::of_machine, Budget::with_memory)
}

/// Runs `f` with the GIL released; a panic inside becomes a `RuntimeError`.
fn detached<T: Send>(py: Python<'_>, f: impl FnOnce() -> T + Send) -> PyResult<T> {
    py.detach(|| catch_unwind(AssertUnwindSafe(f)))
        .map_err(|panic| {
            let what = panic
                .downcast_ref::<String>()
                .map(String::as_str)
                .or_else(|| panic.downcast_ref::<&str>().copied())
                .unwrap_or("a panic");
            PyRuntimeError::new_err(format!(
                "internal error in pfmarl (please report it): {what}"
            ))
        })
}

/// The test bed of `env_id` with the JSON object `overrides` laid over its config.
fn bed_of(env_id: &str, overrides: &str) -> PyResult<AnyTestBed> {
    let value: serde_json::Value = serde_json::from_str(overrides).map_err(value_error)?;
    let serde_json::Value::Object(map) = value else {
        return Err(PyValueError::new_err(
            "config overrides must be a JSON object",
        ));
    };
    resolve_with(env_id, &map).map_err(value_error)
}

/// Checks that an array of `got` values is C-contiguous and `len` long (rust-numpy
/// hands out Fortran-ordered arrays as slices too; their order would silently
/// permute the values).
fn check_buffer(name: &str, c_contiguous: bool, got: usize, len: usize) -> PyResult<()> {
    if !c_contiguous {
        return Err(PyValueError::new_err(format!(
            "{name} must be a C-contiguous array"
        )));
    }
    if got != len {
        return Err(PyValueError::new_err(format!(
            "{name} has {got} values but {len} are needed"
        )));
    }
    Ok(())
}

/// A C-contiguous buffer of exactly `len` values, as a slice to write.
fn out_slice<'a, T: numpy::Element>(
    a: &'a mut PyReadwriteArrayDyn<'_, T>,
    name: &str,
    len: usize,
) -> PyResult<&'a mut [T]> {
    check_buffer(name, a.is_c_contiguous(), a.len(), len)?;
    a.as_slice_mut()
        .map_err(|_| PyValueError::new_err(format!("{name} must be a C-contiguous array")))
}

/// A C-contiguous array of exactly `len` values, as a slice to read.
fn in_slice<'a, T: numpy::Element>(
    a: &'a PyReadonlyArrayDyn<'_, T>,
    name: &str,
    len: usize,
) -> PyResult<&'a [T]> {
    check_buffer(name, a.is_c_contiguous(), a.len(), len)?;
    a.as_slice()
        .map_err(|_| PyValueError::new_err(format!("{name} must be a C-contiguous array")))
}

/// Action indices from int64 values, each in `0..n_actions`.
fn picks_into(
    actions: &[i64],
    n_agents: usize,
    n_actions: usize,
    out: &mut Vec<usize>,
) -> PyResult<()> {
    out.clear();
    for (k, &a) in actions.iter().enumerate() {
        if a < 0 || a as u64 >= n_actions as u64 {
            let at = if actions.len() > n_agents {
                format!("[{}][{}]", k / n_agents, k % n_agents)
            } else {
                format!("[{k}]")
            };
            return Err(PyValueError::new_err(format!(
                "actions{at} = {a} is not an action: expected 0..{n_actions}"
            )));
        }
        out.push(a as usize);
    }
    Ok(())
}

fn threads_of(threads: Option<usize>, work: usize, budget: &Budget) -> PyResult<usize> {
    match threads {
        Some(0) => Err(PyValueError::new_err("threads must be at least 1")),
        Some(t) => {
            budget.check_threads(t, "threads").map_err(budget_error)?;
            Ok(t)
        }
        None => Ok(budget.cores.min(work.max(1))),
    }
}

#[allow(clippy::too_many_arguments)]
fn filter_config(
    particles: usize,
    alpha: Option<f32>,
    beta: f32,
    mutation: (f32, f32, f32),
    init: &str,
    seed: u64,
    variant: &str,
    noise: &NoiseModel,
    guided: &[(String, f64)],
) -> PyResult<FilterConfig> {
    let variant = match variant {
        "paper" => Variant::Paper,
        "guided" if alpha.is_some() => {
            return Err(PyValueError::new_err(
                "alpha is the paper filter's weight memory; the guided filter (the default) has none: pass variant=\"paper\"",
            ));
        }
        "guided" => {
            let sigma = noise.sigma;
            if !(sigma.is_finite() && sigma >= 0.0) {
                return Err(PyValueError::new_err(format!(
                    "noise_sigma = {sigma} must be a finite number >= 0"
                )));
            }
            Variant::Guided(Guided::for_noise(noise))
        }
        other => {
            return Err(PyValueError::new_err(format!(
                "variant = {other:?}: expected 'paper' or 'guided'"
            )));
        }
    };
    let init = match init {
        "observation" => InitMode::Observation,
        "prior" => InitMode::Prior,
        other => {
            return Err(PyValueError::new_err(format!(
                "init = {other:?}: expected 'observation' or 'prior'"
            )));
        }
    };
    let mut config = FilterConfig {
        particles,
        alpha: alpha.unwrap_or(FilterConfig::default().alpha),
        beta,
        mutation: MutationRates {
            step: mutation.0,
            attribute: mutation.1,
            redraw: mutation.2,
        },
        init,
        seed,
        variant,
    };
    set_guided(&mut config, noise, guided)?;
    config.validate().map_err(value_error)?;
    Ok(config)
}

/// Sets the guided filter's parameters named in `guided` (the CLI's `--param` names,
/// `_` read as `-`), in order, as a sweep sets them.
fn set_guided(
    config: &mut FilterConfig,
    noise: &NoiseModel,
    guided: &[(String, f64)],
) -> PyResult<()> {
    let names = || {
        Param::GUIDED
            .iter()
            .map(|p| p.name().replace('-', "_"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    if !guided.is_empty() && config.variant == Variant::Paper {
        return Err(PyValueError::new_err(format!(
            "guided sets the guided filter's parameters ({}); variant = \"paper\" has none",
            names()
        )));
    }
    let mut noise = *noise;
    for (name, value) in guided {
        let param = name
            .replace('_', "-")
            .parse::<Param>()
            .ok()
            .filter(|p| p.is_guided())
            .ok_or_else(|| {
                PyValueError::new_err(format!(
                    "guided: unknown parameter '{name}': expected one of {}",
                    names()
                ))
            })?;
        param
            .apply(*value, &mut noise, config)
            .map_err(|e| PyValueError::new_err(format!("guided: {e}")))?;
    }
    Ok(())
}

fn estimate_of(estimate: &str) -> PyResult<EstimateKind> {
    estimate.parse().map_err(PyValueError::new_err)
}

/// Every registered env id the module accepts.
#[pyfunction]
fn env_ids() -> Vec<String> {
    pfmarl::testbed::env_ids()
}

/// The x86 features the module was compiled to use.
#[pyfunction]
fn compiled_features() -> Vec<&'static str> {
    pfmarl::cpu::compiled_features()
}

/// Bytes of a size such as `8G` or `512M` (powers of 1024).
#[pyfunction]
fn parse_size(text: &str) -> PyResult<u64> {
    pfmarl::budget::parse_size(text).map_err(value_error)
}

/// What a test bed is: `(family, config_json, n_agents, obs_len, n_actions, low, high)`.
#[pyfunction]
#[pyo3(signature = (env_id, overrides = "{}"))]
#[allow(clippy::type_complexity)]
fn describe(
    env_id: &str,
    overrides: &str,
) -> PyResult<(String, String, usize, usize, usize, Vec<f32>, Vec<f32>)> {
    let bed = bed_of(env_id, overrides)?;
    let (low, high) = pfmarl::on_testbed!(&bed, b => b.obs_bounds());
    Ok((
        bed.family().into(),
        bed.config_json(),
        bed.n_agents(),
        bed.obs_len(),
        bed.n_actions(),
        low,
        high,
    ))
}

// ---------------------------------------------------------------- one exact env

struct OneEnv<B: TestBed> {
    bed: B,
    /// Made by the first reset: a fresh env's first reset differs from a later one
    /// (LBF keeps the last episode's player cells out of the spawn).
    env: Option<B::Env>,
    picks: Vec<usize>,
}

type AnyEnv = Family<OneEnv<Lbf>, OneEnv<Rware>>;

impl<B: TestBed> OneEnv<B> {
    fn env(&self) -> PyResult<&B::Env> {
        self.env
            .as_ref()
            .ok_or_else(|| PyRuntimeError::new_err("call reset() before step()"))
    }

    fn observe(&self, obs: &mut [f32], mask: &mut [bool]) -> PyResult<()> {
        let env = self.env()?;
        self.bed.observe(env, obs);
        let a = self.bed.n_actions();
        for (i, m) in mask.chunks_exact_mut(a).enumerate() {
            self.bed.action_mask(env, i, m);
        }
        Ok(())
    }
}

/// One exact env (the engine of `pfmarl.parallel_env`).
#[pyclass(module = "pfmarl._native")]
struct Env {
    inner: AnyEnv,
}

#[pymethods]
impl Env {
    #[new]
    #[pyo3(signature = (env_id, overrides = "{}"))]
    fn new(env_id: &str, overrides: &str) -> PyResult<Self> {
        let inner = match bed_of(env_id, overrides)? {
            AnyTestBed::Lbf(bed) => Family::Lbf(Box::new(OneEnv {
                env: None,
                bed,
                picks: Vec::new(),
            })),
            AnyTestBed::Rware(bed) => Family::Rware(Box::new(OneEnv {
                env: None,
                bed,
                picks: Vec::new(),
            })),
        };
        Ok(Self { inner })
    }

    /// `reset(seed)` (None continues the env's generator; the first reset needs a
    /// seed); writes the observation `(agents, obs_len)` and the mask `(agents, actions)`.
    #[pyo3(signature = (seed, obs, mask))]
    fn reset(
        &mut self,
        seed: Option<u64>,
        mut obs: PyReadwriteArrayDyn<'_, f32>,
        mut mask: PyReadwriteArrayDyn<'_, bool>,
    ) -> PyResult<()> {
        on_family!(&mut self.inner, e => {
            let (n, len, a) = (e.bed.n_agents(), e.bed.obs_len(), e.bed.n_actions());
            let obs = out_slice(&mut obs, "obs", n * len)?;
            let mask = out_slice(&mut mask, "mask", n * a)?;
            match (&mut e.env, seed) {
                (Some(env), seed) => e.bed.reset(env, seed),
                (None, Some(seed)) => e.env = Some(e.bed.make_env(seed)),
                (None, None) => {
                    return Err(PyValueError::new_err("the first reset needs a seed"));
                }
            }
            e.observe(obs, mask)
        })
    }

    /// One step with `actions` (int64, one per agent); writes observation, rewards
    /// and mask, returns `(terminated, truncated, package_done)`.
    fn step(
        &mut self,
        actions: PyReadonlyArrayDyn<'_, i64>,
        mut obs: PyReadwriteArrayDyn<'_, f32>,
        mut rewards: PyReadwriteArrayDyn<'_, f32>,
        mut mask: PyReadwriteArrayDyn<'_, bool>,
    ) -> PyResult<(bool, bool, bool)> {
        on_family!(&mut self.inner, e => {
            let (n, len, a) = (e.bed.n_agents(), e.bed.obs_len(), e.bed.n_actions());
            let actions = in_slice(&actions, "actions", n)?;
            picks_into(actions, n, a, &mut e.picks)?;
            let obs = out_slice(&mut obs, "obs", n * len)?;
            let rewards = out_slice(&mut rewards, "rewards", n)?;
            let mask = out_slice(&mut mask, "mask", n * a)?;
            let env = e
                .env
                .as_mut()
                .ok_or_else(|| PyRuntimeError::new_err("call reset() before step()"))?;
            let (_, end) = e.bed.step(env, &e.picks, rewards).map_err(value_error)?;
            e.observe(obs, mask)?;
            Ok((end.terminated, end.truncated, end.done()))
        })
    }

    /// The env's state as JSON (the reference files' state object).
    fn state_json(&self) -> PyResult<String> {
        on_family!(&self.inner, e => serde_json::to_string(&e.bed.state(e.env()?)).map_err(value_error))
    }
}

// ---------------------------------------------------------------- vector env

type AnyRunner = Family<VecRunner<Lbf>, VecRunner<Rware>>;

/// B envs in lock step under one condition (the engine of `pfmarl.vector_env`).
#[pyclass(module = "pfmarl._native")]
struct VectorEnv {
    inner: AnyRunner,
    picks: Vec<usize>,
}

/// The step buffers of a vector env, checked and borrowed as slices.
/// Passed from Python as one tuple: `(obs, clean, rewards, terminated, truncated, mask)`.
#[derive(FromPyObject)]
struct Buffers<'py> {
    #[pyo3(item(0))]
    obs: PyReadwriteArrayDyn<'py, f32>,
    #[pyo3(item(1))]
    clean: PyReadwriteArrayDyn<'py, f32>,
    #[pyo3(item(2))]
    rewards: PyReadwriteArrayDyn<'py, f32>,
    #[pyo3(item(3))]
    terminated: PyReadwriteArrayDyn<'py, bool>,
    #[pyo3(item(4))]
    truncated: PyReadwriteArrayDyn<'py, bool>,
    #[pyo3(item(5))]
    mask: PyReadwriteArrayDyn<'py, bool>,
}

impl Buffers<'_> {
    fn views(&mut self, b: usize, n: usize, len: usize, a: usize) -> PyResult<StepBuffers<'_>> {
        Ok(StepBuffers {
            obs: out_slice(&mut self.obs, "obs", b * n * len)?,
            clean: out_slice(&mut self.clean, "clean_obs", b * n * len)?,
            rewards: out_slice(&mut self.rewards, "rewards", b * n)?,
            terminated: out_slice(&mut self.terminated, "terminations", b)?,
            truncated: out_slice(&mut self.truncated, "truncations", b)?,
            action_mask: out_slice(&mut self.mask, "action_mask", b * n * a)?,
        })
    }
}

#[pymethods]
impl VectorEnv {
    #[new]
    #[pyo3(signature = (env_id, overrides, num_envs, condition, noise, filter, estimate, seed, threads, max_memory = None, variant = "guided", mask = "env", guided = Vec::new()))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        env_id: &str,
        overrides: &str,
        num_envs: usize,
        condition: &str,
        noise: (f32, f32, f32),
        filter: (usize, Option<f32>, f32, (f32, f32, f32), String),
        estimate: &str,
        seed: u64,
        threads: Option<usize>,
        max_memory: Option<u64>,
        variant: &str,
        mask: &str,
        guided: Vec<(String, f64)>,
    ) -> PyResult<Self> {
        let budget = budget_of(max_memory);
        let mask: MaskSource = mask.parse().map_err(PyValueError::new_err)?;
        let condition: Condition = condition.parse().map_err(PyValueError::new_err)?;
        let noise = NoiseModel {
            sigma: noise.0,
            miss_prob: noise.1,
            flip_prob: noise.2,
            round: false,
        };
        let bed = bed_of(env_id, overrides)?;
        noise_fits(&noise, &pfmarl::on_testbed!(&bed, b => b.layout()))?;
        let cfg = VecConfig {
            envs: num_envs,
            condition,
            noise,
            filter: filter_config(
                filter.0, filter.1, filter.2, filter.3, &filter.4, seed, variant, &noise, &guided,
            )?,
            estimate: estimate_of(estimate)?,
            mask,
            seed,
            threads: threads_of(threads, num_envs, &budget)?,
            max_memory,
        };
        let inner = match bed {
            AnyTestBed::Lbf(bed) => {
                Family::Lbf(Box::new(VecRunner::new(bed, cfg).map_err(runner_error)?))
            }
            AnyTestBed::Rware(bed) => {
                Family::Rware(Box::new(VecRunner::new(bed, cfg).map_err(runner_error)?))
            }
        };
        Ok(Self {
            inner,
            picks: Vec::new(),
        })
    }

    /// Resets every env (see `VecRunner::reset`) into the buffers.
    fn reset(&mut self, py: Python<'_>, seed: Option<u64>, mut bufs: Buffers<'_>) -> PyResult<()> {
        on_family!(&mut self.inner, r => {
            let bed = r.bed();
            let (n, len, a) = (bed.n_agents(), bed.obs_len(), bed.n_actions());
            let mut views = bufs.views(r.config().envs, n, len, a)?;
            detached(py, || r.reset(seed, &mut views))?.map_err(runner_error)
        })
    }

    /// Steps every env with `actions` (int64, `(envs, agents)`) into the buffers.
    fn step(
        &mut self,
        py: Python<'_>,
        actions: PyReadonlyArrayDyn<'_, i64>,
        mut bufs: Buffers<'_>,
    ) -> PyResult<()> {
        let picks = &mut self.picks;
        on_family!(&mut self.inner, r => {
            let bed = r.bed();
            let (b, n, len, a) = (r.config().envs, bed.n_agents(), bed.obs_len(), bed.n_actions());
            let actions = in_slice(&actions, "actions", b * n)?;
            picks_into(actions, n, a, picks)?;
            let mut views = bufs.views(b, n, len, a)?;
            let picks = &*picks;
            detached(py, || r.step(picks, &mut views))?.map_err(runner_error)
        })
    }

    /// The envs' true states as a JSON list.
    fn states_json(&self) -> PyResult<String> {
        on_family!(&self.inner, r => serde_json::to_string(&r.states()).map_err(value_error))
    }
}

// ---------------------------------------------------------------- filter bank

/// One thread's part of reading the estimates after an update: an env to load
/// estimates into, and the observations it made (filter indices and values).
struct EstimateSlot<E> {
    env: E,
    filters: Vec<usize>,
    obs: Vec<f32>,
    pooled: PooledViews,
}

struct Bank<B: TestBed> {
    bed: B,
    slots: Vec<EstimateSlot<B::Env>>,
    model: B::Model,
    config: FilterConfig,
    filters: usize,
    threads: usize,
    estimate: EstimateKind,
    budget: Budget,
    bank: Option<CoreBank<B::Model>>,
    scratch: B::Env,
    commands: Vec<<B::Model as Model>::Action>,
    picks: Vec<usize>,
}

type AnyBank = Family<Bank<Lbf>, Bank<Rware>>;

impl<B: TestBed> Bank<B> {
    fn new(
        bed: B,
        config: FilterConfig,
        filters: usize,
        threads: usize,
        estimate: EstimateKind,
        budget: Budget,
    ) -> PyResult<Self> {
        if filters == 0 {
            return Err(PyValueError::new_err("filters must be at least 1"));
        }
        let model = bed.model().map_err(value_error)?;
        // Refused here, before reset() allocates the particles.
        CoreBank::check_fits(
            &model,
            &config,
            filters,
            threads,
            &budget,
            "particles or filters",
        )
        .map_err(budget_error)?;
        let per = bed.n_agents() * bed.obs_len();
        Ok(Self {
            budget,
            slots: (0..threads)
                .map(|_| EstimateSlot {
                    env: bed.make_env(0),
                    filters: Vec::with_capacity(filters),
                    obs: Vec::with_capacity(filters * per),
                    pooled: PooledViews::default(),
                })
                .collect(),
            scratch: bed.make_env(0),
            model,
            bed,
            config,
            filters,
            threads,
            estimate,
            bank: None,
            commands: Vec::new(),
            picks: Vec::new(),
        })
    }

    fn per(&self) -> usize {
        self.bed.n_agents() * self.bed.obs_len()
    }

    fn bank(&self) -> PyResult<&CoreBank<B::Model>> {
        self.bank
            .as_ref()
            .ok_or_else(|| PyRuntimeError::new_err("call reset(obs) before using the bank"))
    }
}

/// B particle filters of one test bed (the engine of `pfmarl.FilterBank`).
#[pyclass(module = "pfmarl._native")]
struct FilterBank {
    inner: AnyBank,
}

#[pymethods]
impl FilterBank {
    #[new]
    #[pyo3(signature = (env_id, overrides, filters, particles, alpha, beta, mutation, init, seed, threads, estimate, max_memory = None, variant = "guided", noise_sigma = 0.5, miss_prob = 0.0, guided = Vec::new()))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        env_id: &str,
        overrides: &str,
        filters: usize,
        particles: usize,
        alpha: Option<f32>,
        beta: f32,
        mutation: (f32, f32, f32),
        init: &str,
        seed: u64,
        threads: Option<usize>,
        estimate: &str,
        max_memory: Option<u64>,
        variant: &str,
        noise_sigma: f32,
        miss_prob: f32,
        guided: Vec<(String, f64)>,
    ) -> PyResult<Self> {
        let noise = NoiseModel {
            miss_prob,
            ..NoiseModel::gaussian(noise_sigma)
        };
        // The noise the observations carry: misses only where they can happen.
        let bed = bed_of(env_id, overrides)?;
        noise_fits(&noise, &pfmarl::on_testbed!(&bed, b => b.layout()))?;
        let config = filter_config(
            particles, alpha, beta, mutation, init, seed, variant, &noise, &guided,
        )?;
        let budget = budget_of(max_memory);
        let threads = threads_of(threads, filters, &budget)?;
        let estimate = estimate_of(estimate)?;
        let inner = match bed {
            AnyTestBed::Lbf(bed) => Family::Lbf(Box::new(Bank::new(
                bed, config, filters, threads, estimate, budget,
            )?)),
            AnyTestBed::Rware(bed) => Family::Rware(Box::new(Bank::new(
                bed, config, filters, threads, estimate, budget,
            )?)),
        };
        Ok(Self { inner })
    }

    /// Starts every filter from its first joint observation (`filters x agents x obs_len`).
    fn reset(&mut self, py: Python<'_>, obs: PyReadonlyArrayDyn<'_, f32>) -> PyResult<()> {
        on_family!(&mut self.inner, s => {
            let obs = in_slice(&obs, "obs", s.filters * s.per())?;
            if let Some(k) = obs.iter().position(|v| !v.is_finite()) {
                return Err(PyValueError::new_err(format!(
                    "obs holds {} at flat index {k}; observations must be finite", obs[k]
                )));
            }
            let (model, config, filters, threads) = (s.model.clone(), s.config, s.filters, s.threads);
            let budget = s.budget;
            let bank = detached(py, || CoreBank::with_budget(model, config, filters, threads, obs, &budget))?
                .map_err(|e| match e {
                    pfmarl::filter::BankError::Budget(b) => budget_error(b),
                    other => value_error(other),
                })?;
            s.bank = Some(bank);
            Ok(())
        })
    }

    /// One update of every filter, then `h_j(estimate)` of each into `out`.
    fn update(
        &mut self,
        py: Python<'_>,
        actions: PyReadonlyArrayDyn<'_, i64>,
        obs: PyReadonlyArrayDyn<'_, f32>,
        mut out: PyReadwriteArrayDyn<'_, f32>,
    ) -> PyResult<()> {
        on_family!(&mut self.inner, s => {
            let (n, a, per) = (s.bed.n_agents(), s.bed.n_actions(), s.per());
            let actions = in_slice(&actions, "actions", s.filters * n)?;
            let obs = in_slice(&obs, "obs", s.filters * per)?;
            let out = out_slice(&mut out, "out", s.filters * per)?;
            picks_into(actions, n, a, &mut s.picks)?;
            let Some(bank) = s.bank.as_mut() else {
                return Err(PyRuntimeError::new_err("call reset(obs) before update()"));
            };
            s.commands.clear();
            s.commands.extend(s.picks.iter().map(|&p| s.bed.command(p)));
            let (bed, commands, slots, estimate) = (&s.bed, &s.commands, &mut s.slots, s.estimate);
            detached(py, move || {
                for slot in slots.iter_mut() {
                    slot.filters.clear();
                    slot.obs.clear();
                }
                // Each thread reads the estimates of the filters it just updated.
                bank.update_and_then(commands, obs, slots, |slot, b, f| {
                    let at = slot.obs.len();
                    slot.obs.resize(at + per, 0.0);
                    estimate_observation(
                        bed,
                        f,
                        estimate,
                        &mut slot.env,
                        &mut slot.pooled,
                        &mut slot.obs[at..],
                    );
                    slot.filters.push(b);
                })?;
                for slot in slots.iter() {
                    for (k, &b) in slot.filters.iter().enumerate() {
                        out[b * per..(b + 1) * per].copy_from_slice(&slot.obs[k * per..(k + 1) * per]);
                    }
                }
                Ok::<(), pfmarl::filter::BankError>(())
            })?
            .map_err(value_error)
        })
    }

    /// `h_j(estimate)` of every filter into `out`, without an update.
    fn estimate_obs(
        &mut self,
        py: Python<'_>,
        mut out: PyReadwriteArrayDyn<'_, f32>,
    ) -> PyResult<()> {
        on_family!(&mut self.inner, s => {
            let out = out_slice(&mut out, "out", s.filters * s.per())?;
            let bank = s.bank.as_ref().ok_or_else(|| PyRuntimeError::new_err("call reset(obs) first"))?;
            let (bed, scratch, estimate) = (&s.bed, &mut s.scratch, s.estimate);
            detached(py, move || estimate_observations(bed, bank, estimate, scratch, out))
        })
    }

    /// Every filter's weights into `out` (`filters x particles`).
    fn weights(&self, mut out: PyReadwriteArrayDyn<'_, f32>) -> PyResult<()> {
        on_family!(&self.inner, s => {
            let bank = s.bank()?;
            let j = s.config.particles;
            let out = out_slice(&mut out, "out", s.filters * j)?;
            for (o, f) in out.chunks_exact_mut(j).zip(bank.filters()) {
                o.copy_from_slice(&f.weights()[..j]);
            }
            Ok(())
        })
    }

    /// Every filter's estimated state (MAP or mode, as configured), as a JSON list.
    fn states_json(&self) -> PyResult<String> {
        on_family!(&self.inner, s => {
            let bank = s.bank()?;
            let states: Vec<_> = bank
                .filters()
                .iter()
                .map(|f| estimate_state(f, s.estimate))
                .collect();
            serde_json::to_string(&states).map_err(value_error)
        })
    }

    /// LBF only: per filter, the weighted probability of food and of each agent on
    /// each cell, into `food` (`filters x rows x cols`) and `agents`
    /// (`filters x agents x rows x cols`).
    fn marginals(
        &self,
        py: Python<'_>,
        mut food: PyReadwriteArrayDyn<'_, f64>,
        mut agents: PyReadwriteArrayDyn<'_, f64>,
    ) -> PyResult<()> {
        let Family::Lbf(s) = &self.inner else {
            return Err(PyValueError::new_err(
                "marginals() is defined for LBF filters only",
            ));
        };
        let bank = s.bank()?;
        let spec = s.bed.spec();
        let cells = spec.rows() * spec.cols();
        let n = spec.players();
        let food = out_slice(&mut food, "food", s.filters * cells)?;
        let agents = out_slice(&mut agents, "agents", s.filters * n * cells)?;
        let model: &LbfModel = &s.model;
        detached(py, move || {
            for ((f, fo), ao) in bank
                .filters()
                .iter()
                .zip(food.chunks_exact_mut(cells))
                .zip(agents.chunks_exact_mut(n * cells))
            {
                let m = model.marginals(f.particles(), f.weights());
                fo.copy_from_slice(&m.food);
                for (dst, src) in ao.chunks_exact_mut(cells).zip(&m.agents) {
                    dst.copy_from_slice(src);
                }
            }
        })
    }
}

// ---------------------------------------------------------------- noise

/// The observation noise model of one env id, on its own seeded streams.
#[pyclass(module = "pfmarl._native")]
struct Noise {
    model: NoiseModel,
    layout: ObsLayout,
    obs_len: usize,
    n_agents: usize,
    seed: u64,
    rng: Xoshiro256PlusPlus,
}

#[pymethods]
impl Noise {
    #[new]
    #[pyo3(signature = (env_id, overrides, sigma, miss_prob, flip_prob, seed))]
    fn new(
        env_id: &str,
        overrides: &str,
        sigma: f32,
        miss_prob: f32,
        flip_prob: f32,
        seed: u64,
    ) -> PyResult<Self> {
        let model = NoiseModel {
            sigma,
            miss_prob,
            flip_prob,
            round: false,
        };
        let bed = bed_of(env_id, overrides)?;
        let layout = pfmarl::on_testbed!(&bed, b => b.layout());
        noise_fits(&model, &layout)?;
        Ok(Self {
            model,
            layout,
            obs_len: bed.obs_len(),
            n_agents: bed.n_agents(),
            seed,
            rng: stream(seed, 0),
        })
    }

    /// Restarts the stream for episode `index` (stream `(seed, index)`).
    fn restart(&mut self, index: u64) {
        self.rng = stream(self.seed, index);
    }

    /// A noisy joint observation of `clean` (`agents x obs_len`) into `out`.
    fn apply(
        &mut self,
        clean: PyReadonlyArrayDyn<'_, f32>,
        mut out: PyReadwriteArrayDyn<'_, f32>,
    ) -> PyResult<()> {
        let len = self.n_agents * self.obs_len;
        let clean = in_slice(&clean, "clean", len)?;
        let out = out_slice(&mut out, "out", len)?;
        self.model
            .apply_joint(&self.layout, self.obs_len, clean, out, &mut self.rng);
        Ok(())
    }
}

/// An experiment error as a Python exception: a bad plan or folder is a
/// `ValueError`, a file that cannot be written an `OSError`.
fn experiment_error(e: pfmarl::rl::experiment::ExperimentError) -> PyErr {
    match e {
        pfmarl::rl::experiment::ExperimentError::Write { .. } => PyOSError::new_err(e.to_string()),
        other => value_error(other),
    }
}

/// The plan in the JSON text `plan` (`origin` names it in errors).
fn plan_of(plan: &str, origin: &str) -> PyResult<pfmarl::rl::plan::Plan> {
    pfmarl::rl::experiment::parse_plan(plan, std::path::Path::new(origin)).map_err(experiment_error)
}

/// Makes `out_dir` the folder of the plan (writes plan.json, or checks the one
/// there) and returns the ids of its unfinished cells, in the plan's order.
#[pyfunction]
fn experiment_prepare(plan: &str, origin: &str, out_dir: &str) -> PyResult<Vec<String>> {
    let plan = plan_of(plan, origin)?;
    let dir = std::path::Path::new(out_dir);
    pfmarl::rl::experiment::prepare(&plan, dir).map_err(experiment_error)?;
    Ok(pfmarl::rl::experiment::unfinished(&plan, dir)
        .into_iter()
        .map(|c| c.id)
        .collect())
}

/// The default plan's JSON (`pfmarl experiment`'s defaults).
#[pyfunction]
fn experiment_default_plan() -> String {
    serde_json::to_string(&pfmarl::rl::plan::Plan::default()).unwrap_or_default()
}

/// Every cell id of the plan, in its order.
#[pyfunction]
fn experiment_cells(plan: &str, origin: &str) -> PyResult<Vec<String>> {
    Ok(plan_of(plan, origin)?
        .cells()
        .into_iter()
        .map(|c| c.id)
        .collect())
}

/// Runs one cell into `out_dir` with the GIL released; returns its record's path.
#[pyfunction]
fn experiment_run_cell(
    py: Python<'_>,
    plan: &str,
    origin: &str,
    cell_id: &str,
    out_dir: &str,
    threads: usize,
) -> PyResult<String> {
    let plan = plan_of(plan, origin)?;
    let cell = plan.cell(cell_id).map_err(value_error)?;
    let dir = std::path::PathBuf::from(out_dir);
    pfmarl::budget::Budget::of_machine()
        .check_threads(threads, "threads")
        .map_err(budget_error)?;
    detached(py, || {
        pfmarl::rl::experiment::prepare(&plan, &dir)?;
        pfmarl::rl::cell::run_cell(&plan, &cell, threads, &dir)
    })?
    .map_err(experiment_error)?;
    Ok(pfmarl::rl::cell::record_path(&dir, &cell.id)
        .to_string_lossy()
        .into_owned())
}

/// Merges the cells of `dirs` into `out_dir`; returns the Markdown table.
#[pyfunction]
fn experiment_aggregate(py: Python<'_>, dirs: Vec<String>, out_dir: &str) -> PyResult<String> {
    let dirs: Vec<std::path::PathBuf> = dirs.into_iter().map(Into::into).collect();
    let out = std::path::PathBuf::from(out_dir);
    detached(py, || pfmarl::rl::aggregate::aggregate(&dirs, &out))?
        .map(|(_, md)| md)
        .map_err(experiment_error)
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let missing = pfmarl::cpu::missing_features();
    if !missing.is_empty() {
        return Err(PyImportError::new_err(pfmarl::cpu::refusal(&missing)));
    }
    m.add_function(wrap_pyfunction!(env_ids, m)?)?;
    m.add_function(wrap_pyfunction!(compiled_features, m)?)?;
    m.add_function(wrap_pyfunction!(describe, m)?)?;
    m.add_function(wrap_pyfunction!(parse_size, m)?)?;
    m.add_function(wrap_pyfunction!(experiment_prepare, m)?)?;
    m.add_function(wrap_pyfunction!(experiment_cells, m)?)?;
    m.add_function(wrap_pyfunction!(experiment_default_plan, m)?)?;
    m.add_function(wrap_pyfunction!(experiment_run_cell, m)?)?;
    m.add_function(wrap_pyfunction!(experiment_aggregate, m)?)?;
    m.add_class::<Env>()?;
    m.add_class::<VectorEnv>()?;
    m.add_class::<FilterBank>()?;
    m.add_class::<Noise>()?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
