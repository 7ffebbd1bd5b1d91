//! An experiment's plan: envs x swept points x conditions x seeds, expanded into
//! cells with stable ids. A cell is one training run and its evaluations; it depends
//! on nothing but the plan and its id, so any scheduler (one process, shards on a
//! SLURM array, Ray tasks) can run the cells in any order and the results agree.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::experiment::Arm;
use super::ppo::PpoConfig;
use super::train::TrainConfig;
use crate::filter::{FilterConfig, Guided, NoiseModel, ObsLayout, Param, ParamError, Variant};
use crate::testbed::{Family, TestBed, family_of};

/// The `format` of a plan file.
pub const PLAN_FORMAT: &str = "pfmarl-plan/1";

/// The most cells a plan may have: far beyond any experiment a cluster runs, and
/// small enough that listing the cells takes a moment.
pub const MAX_CELLS: u64 = 1_000_000;

/// One swept parameter and its values.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Axis {
    /// The parameter.
    pub param: Param,
    /// Its values, one point each (crossed with the other axes).
    pub values: Vec<f64>,
}

/// What an experiment runs (`plan.json`). The thread count is not part of it: a
/// cell's results are the same for any thread count.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Plan {
    /// [`PLAN_FORMAT`].
    pub format: String,
    /// Env ids, LBF or RWARE.
    pub envs: Vec<String>,
    /// The conditions trained under (the table's rows).
    pub conditions: Vec<Arm>,
    /// Seeds per (env, point, condition): `0..seeds`.
    pub seeds: u64,
    /// Env steps per run on LBF ids.
    pub steps: u64,
    /// Env steps per run on RWARE ids.
    pub rware_steps: u64,
    /// The observation noise (before the sweep's values are applied).
    pub noise: NoiseModel,
    /// The filter of the filtered conditions (its `seed` is replaced by the cell's).
    pub filter: FilterConfig,
    /// Envs stepped in lock step per run.
    pub envs_per_run: usize,
    /// Held episodes of each final evaluation.
    pub eval_episodes: usize,
    /// PPO hyper-parameters.
    pub ppo: PpoConfig,
    /// Swept parameters (empty: one point, the base noise and filter).
    #[serde(default)]
    pub sweep: Vec<Axis>,
}

impl Default for Plan {
    /// The paper's comparison as `pfmarl experiment` runs it by default: the two LBF
    /// envs and rware-tiny-2ag-v2, four conditions, 3 seeds, 300k env steps (3M on
    /// RWARE), sigma 0.5, the guided filter with J = 1024, 16 envs per run, 200 held
    /// episodes.
    fn default() -> Self {
        Plan {
            format: PLAN_FORMAT.into(),
            envs: [
                "Foraging-2s-8x8-2p-2f-v3",
                "Foraging-2s-10x10-3p-3f-v3",
                "rware-tiny-2ag-v2",
            ]
            .map(String::from)
            .to_vec(),
            conditions: ["oracle", "noisy", "filtered", "rounded"]
                .map(|c| c.parse().expect("a built-in condition"))
                .to_vec(),
            seeds: 3,
            steps: 300_000,
            rware_steps: 3_000_000,
            noise: NoiseModel::gaussian(0.5),
            filter: FilterConfig {
                variant: Variant::Guided(Guided::for_sigma(0.5)),
                ..FilterConfig::default()
            },
            envs_per_run: 16,
            eval_episodes: 200,
            ppo: PpoConfig::default(),
            sweep: Vec::new(),
        }
    }
}

/// One cell of a plan: a training run and its evaluations.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    /// Its position in the plan's order (env, point, condition, then seed): shards
    /// split on it.
    pub index: usize,
    /// Its stable id, also its folder's name: `<env>.<condition>[.<param>=<v>...].s<seed>`.
    pub id: String,
    /// The env id.
    pub env: String,
    /// The condition trained under.
    pub condition: Arm,
    /// The seed.
    pub seed: u64,
    /// The swept parameters' values at this cell, in the plan's axis order.
    pub point: Vec<(Param, f64)>,
}

/// A plan that cannot run, or a cell it does not have.
#[derive(Debug, Error, PartialEq)]
pub enum PlanError {
    /// Not a plan of this format.
    #[error("plan format '{0}': expected '{PLAN_FORMAT}'")]
    Format(String),
    /// Nothing to run.
    #[error("the plan has no {0}: give at least one")]
    Empty(&'static str),
    /// An axis given twice or with no values.
    #[error("sweep axis '{0}' is repeated or has no values")]
    Axis(Param),
    /// A swept value the parameter cannot take.
    #[error(transparent)]
    Param(#[from] ParamError),
    /// An env id, a noise model or a filter the run would refuse, at a point.
    #[error("at {at}: {reason}")]
    Point {
        /// The env and point.
        at: String,
        /// Why.
        reason: String,
    },
    /// More cells than [`MAX_CELLS`].
    #[error("the plan has more than {MAX_CELLS} cells (envs x points x conditions x seeds)")]
    TooLarge,
    /// An id the plan does not have.
    #[error("the plan has no cell '{0}'")]
    NoCell(String),
}

impl Plan {
    /// The plan's cells in order: env, then point, then condition, then seed (call
    /// [`Plan::validate`] first: it bounds their number).
    pub fn cells(&self) -> Vec<Cell> {
        let mut cells = Vec::new();
        for env in &self.envs {
            for point in self.points() {
                for &condition in &self.conditions {
                    for seed in 0..self.seeds {
                        let mut id = format!("{env}.{}", condition.label());
                        for (p, v) in &point {
                            id.push_str(&format!(".{p}={v}"));
                        }
                        id.push_str(&format!(".s{seed}"));
                        cells.push(Cell {
                            index: cells.len(),
                            id: folder_safe(&id),
                            env: env.clone(),
                            condition,
                            seed,
                            point: point.clone(),
                        });
                    }
                }
            }
        }
        cells
    }

    /// The cell with id `id`.
    pub fn cell(&self, id: &str) -> Result<Cell, PlanError> {
        self.cells()
            .into_iter()
            .find(|c| c.id == id)
            .ok_or_else(|| PlanError::NoCell(id.to_string()))
    }

    /// Every point of the sweep, the first axis varying slowest (one empty point
    /// when nothing is swept).
    pub fn points(&self) -> Vec<Vec<(Param, f64)>> {
        let mut points = vec![Vec::new()];
        for axis in &self.sweep {
            points = points
                .iter()
                .flat_map(|p| {
                    axis.values.iter().map(move |&v| {
                        let mut q = p.clone();
                        q.push((axis.param, v));
                        q
                    })
                })
                .collect();
        }
        points
    }

    /// Refuses a plan whose cells would not run, before any of them starts: an empty
    /// list, a bad axis, an unknown env, or a point's noise or filter out of range.
    pub fn validate(&self) -> Result<(), PlanError> {
        if self.format != PLAN_FORMAT {
            return Err(PlanError::Format(self.format.clone()));
        }
        for (what, empty) in [
            ("envs", self.envs.is_empty()),
            ("conditions", self.conditions.is_empty()),
            ("seeds", self.seeds == 0),
            ("steps", self.steps == 0 || self.rware_steps == 0),
            ("envs per run", self.envs_per_run == 0),
            ("evaluation episodes", self.eval_episodes == 0),
        ] {
            if empty {
                return Err(PlanError::Empty(what));
            }
        }
        for (k, axis) in self.sweep.iter().enumerate() {
            if axis.values.is_empty() || self.sweep[..k].iter().any(|a| a.param == axis.param) {
                return Err(PlanError::Axis(axis.param));
            }
        }
        let sizes = [
            self.envs.len() as u64,
            self.conditions.len() as u64,
            self.seeds,
        ];
        let count = (self.sweep.iter().map(|a| a.values.len() as u64))
            .chain(sizes)
            .try_fold(1u64, u64::checked_mul);
        if count.is_none_or(|n| n > MAX_CELLS) {
            return Err(PlanError::TooLarge);
        }
        for env in &self.envs {
            for point in self.points() {
                let at = || {
                    let mut at = env.clone();
                    for (p, v) in &point {
                        at.push_str(&format!(", {p} = {v}"));
                    }
                    at
                };
                let fail = |reason: String| PlanError::Point { at: at(), reason };
                family_of(env).map_err(|e| fail(e.to_string()))?;
                let (noise, filter) = self.at_point(&point)?;
                noise.validate().map_err(|e| fail(e.to_string()))?;
                filter.validate().map_err(|e| fail(e.to_string()))?;
            }
        }
        // A kind of noise that none of the envs' observations can carry would run as
        // if it were 0. A plan of both families may set both kinds, each env taking
        // the kinds its observations have.
        let layouts = self
            .envs
            .iter()
            .map(|env| layout_of(env))
            .collect::<Result<Vec<ObsLayout>, PlanError>>()?;
        // Every env's observations at once: each kind needs one env that carries it.
        let union = ObsLayout {
            groups: layouts.iter().flat_map(|l| l.groups.clone()).collect(),
            binary: layouts.iter().flat_map(|l| l.binary.clone()).collect(),
        };
        for point in self.points() {
            let (noise, _) = self.at_point(&point)?;
            noise.validate_for(&union).map_err(|e| PlanError::Point {
                at: std::iter::once(self.envs.join(", "))
                    .chain(point.iter().map(|(p, v)| format!("{p} = {v}")))
                    .collect::<Vec<_>>()
                    .join(", "),
                reason: e.to_string(),
            })?;
        }
        Ok(())
    }

    /// The noise and filter at `point`.
    fn at_point(&self, point: &[(Param, f64)]) -> Result<(NoiseModel, FilterConfig), PlanError> {
        let (mut noise, mut filter) = (self.noise, self.filter);
        for &(p, v) in point {
            p.apply(v, &mut noise, &mut filter)?;
        }
        Ok((noise, filter))
    }

    /// The training run of `cell`, its filter bank on `threads` threads.
    pub fn train_config(&self, cell: &Cell, threads: usize) -> Result<TrainConfig, PlanError> {
        let (mut noise, mut filter) = self.at_point(&cell.point)?;
        // Each env takes the kinds of noise its observations carry (`Plan::validate`):
        // a kind they cannot carry is 0 in the cell, in the noise and in the guided
        // filter's model of it, so that the cell's config says what it runs.
        let layout = layout_of(&cell.env)?;
        if !layout.can_miss() {
            noise.miss_prob = 0.0;
            if let Variant::Guided(g) = &mut filter.variant {
                g.miss_prob = 0.0;
            }
        }
        if !layout.can_flip() {
            noise.flip_prob = 0.0;
        }
        let steps = if family_of(&cell.env) == Ok(Family::Rware) {
            self.rware_steps
        } else {
            self.steps
        };
        Ok(TrainConfig {
            env: cell.env.clone(),
            condition: cell.condition.condition,
            filtered_input: cell.condition.input,
            noise,
            steps,
            envs: self.envs_per_run,
            seed: cell.seed,
            threads,
            filter: FilterConfig {
                seed: cell.seed,
                ..filter
            },
            ppo: self.ppo.clone(),
            eval_episodes: self.eval_episodes,
            progress: false,
        })
    }
}

/// The observation layout of env `env`: which kinds of noise it can carry.
fn layout_of(env: &str) -> Result<ObsLayout, PlanError> {
    let bed = crate::testbed::resolve(env).map_err(|e| PlanError::Point {
        at: env.to_string(),
        reason: e.to_string(),
    })?;
    Ok(crate::on_testbed!(&bed, b => b.layout()))
}

/// `id` with every character outside `[A-Za-z0-9._=-]` replaced by `-`, so that it
/// names a folder on any file system (`filtered-mean:8` becomes `filtered-mean-8`).
fn folder_safe(id: &str) -> String {
    id.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "._=-".contains(c) {
                c
            } else {
                '-'
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan() -> Plan {
        Plan {
            format: PLAN_FORMAT.into(),
            envs: vec![
                "Foraging-2s-8x8-2p-2f-v3".into(),
                "rware-tiny-2ag-v2".into(),
            ],
            conditions: vec![
                "oracle".parse().unwrap(),
                "filtered-mean:8".parse().unwrap(),
            ],
            seeds: 2,
            steps: 1000,
            rware_steps: 2000,
            noise: NoiseModel::gaussian(0.5),
            filter: FilterConfig::default(),
            envs_per_run: 4,
            eval_episodes: 4,
            ppo: PpoConfig::default(),
            sweep: vec![Axis {
                param: Param::Sigma,
                values: vec![0.5, 1.0],
            }],
        }
    }

    #[test]
    fn cells_cross_envs_points_conditions_and_seeds_with_unique_folder_ids() {
        let plan = plan();
        plan.validate().unwrap();
        let cells = plan.cells();
        assert_eq!(cells.len(), 2 * 2 * 2 * 2);
        assert_eq!(cells[0].id, "Foraging-2s-8x8-2p-2f-v3.oracle.sigma=0.5.s0");
        assert_eq!(
            cells[3].id,
            "Foraging-2s-8x8-2p-2f-v3.filtered-mean-8.sigma=0.5.s1"
        );
        assert_eq!(cells[15].id, "rware-tiny-2ag-v2.filtered-mean-8.sigma=1.s1");
        let mut ids: Vec<&str> = cells.iter().map(|c| c.id.as_str()).collect();
        ids.sort_unstable();
        ids.dedup();
        assert_eq!(ids.len(), cells.len());
        assert!(cells.iter().enumerate().all(|(k, c)| c.index == k));
        assert_eq!(plan.cell(&cells[9].id), Ok(cells[9].clone()));
        assert!(plan.cell("nope").is_err());
    }

    #[test]
    fn a_cell_trains_at_its_point_with_its_seed_and_family_steps() {
        let plan = plan();
        let cell = plan
            .cell("rware-tiny-2ag-v2.filtered-mean-8.sigma=1.s1")
            .unwrap();
        let cfg = plan.train_config(&cell, 2).unwrap();
        assert_eq!((cfg.noise.sigma, cfg.seed, cfg.filter.seed), (1.0, 1, 1));
        assert_eq!((cfg.steps, cfg.threads, cfg.envs), (2000, 2, 4));
        assert_eq!(cfg.filtered_input.name(), "mean:8");
    }

    #[test]
    fn the_default_plan_is_valid_and_has_36_cells() {
        let plan = Plan::default();
        plan.validate().unwrap();
        assert_eq!(plan.cells().len(), 3 * 4 * 3);
    }

    #[test]
    fn the_plan_file_reads_back_equal_and_bad_plans_are_refused() {
        let plan = plan();
        let json = serde_json::to_string(&plan).unwrap();
        assert_eq!(serde_json::from_str::<Plan>(&json).unwrap(), plan);
        let mut bad = plan.clone();
        bad.envs.push("CartPole-v1".into());
        assert!(matches!(bad.validate(), Err(PlanError::Point { .. })));
        let mut bad = plan.clone();
        bad.sweep[0].values.push(-1.0);
        assert!(matches!(bad.validate(), Err(PlanError::Point { .. })));
        let mut bad = plan.clone();
        bad.sweep.push(bad.sweep[0].clone());
        assert_eq!(bad.validate(), Err(PlanError::Axis(Param::Sigma)));
        let mut bad = plan.clone();
        bad.seeds = 0;
        assert_eq!(bad.validate(), Err(PlanError::Empty("seeds")));
        let mut bad = plan;
        bad.seeds = u64::MAX;
        assert_eq!(bad.validate(), Err(PlanError::TooLarge));
        assert!(serde_json::from_str::<Plan>(&json.replace("\"seeds\"", "\"seedz\"")).is_err());
    }

    /// Each env takes the noise kinds its observations carry: a plan of both families
    /// may ask for misses (LBF's) and flips (RWARE's) at once, one family alone not
    /// for the other's kind, fixed or swept.
    #[test]
    fn a_noise_kind_needs_an_env_of_the_plan_that_carries_it() {
        let mut both = plan();
        (both.noise.miss_prob, both.noise.flip_prob) = (0.1, 0.05);
        both.filter.variant = Variant::Guided(Guided::for_noise(&both.noise));
        both.validate().unwrap();
        // Each cell runs, and records, the kinds its env carries.
        let kinds = |id: &str| {
            let cfg = both.train_config(&both.cell(id).unwrap(), 1).unwrap();
            let Variant::Guided(g) = cfg.filter.variant else {
                panic!("{id}: not the guided filter");
            };
            (cfg.noise.miss_prob, cfg.noise.flip_prob, g.miss_prob)
        };
        assert_eq!(
            kinds("Foraging-2s-8x8-2p-2f-v3.oracle.sigma=0.5.s0"),
            (0.1, 0.0, 0.1)
        );
        assert_eq!(
            kinds("rware-tiny-2ag-v2.oracle.sigma=0.5.s0"),
            (0.0, 0.05, 0.0)
        );
        let mut lbf = both.clone();
        lbf.envs.truncate(1);
        let Err(PlanError::Point { at, reason }) = lbf.validate() else {
            panic!("flips on LBF alone were accepted");
        };
        assert_eq!(at, "Foraging-2s-8x8-2p-2f-v3, sigma = 0.5");
        assert!(reason.contains("no binary features"), "{reason}");
        let mut rware = plan();
        rware.envs.remove(0);
        rware.sweep.push(Axis {
            param: Param::Miss,
            values: vec![0.0, 0.1],
        });
        let Err(PlanError::Point { at, reason }) = rware.validate() else {
            panic!("misses on RWARE alone were accepted");
        };
        assert_eq!(at, "rware-tiny-2ag-v2, sigma = 0.5, miss = 0.1");
        assert!(reason.contains("no entity slots"), "{reason}");
    }
}
