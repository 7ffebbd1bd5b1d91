//! How often the guided filter's estimate gives each agent its clean observation, step by
//! step into an episode, and which observation entries it gets wrong: where estimation
//! quality is lost (early steps, food coming into view, a lost frame).
//!
//!     cargo run --release --example estimate_by_step -- [ENV_ID SIGMA EPISODES
//!         TEMPERING PROPOSE COPY_WEIGHT]
//!
//! Defaults: Foraging-2s-8x8-2p-2f-v3, sigma 0.5, 200 episodes, the guided defaults
//! (`Guided::for_sigma`), J = 1024. The H1 agents act on their clean observation, so
//! every episode follows the same path whatever the filter does; with `ON_ESTIMATE` set
//! they act on the estimate's observation instead, as `pfmarl eval`'s filtered agents
//! do (with the env's masks). With `VERBOSE` set in
//! the environment, each wrong agent-step is printed with the truth and the estimate.
//!
//! With `CEILING` set, every particle's view is read as well (J views per agent-step,
//! slow), to say what a better choice among the particles could reach: how often a wrong
//! estimate had a particle with the clean view, and how close its weight came to the
//! largest; and how often the per-agent view of largest pooled weight is exact, the
//! weights raised to `1 / tempering` (the likelihood at its exact scale) and as they are.

use pfmarl::envs::lbf::heuristics::{HeuristicAgent, HeuristicKind, LbfView};
use pfmarl::envs::lbf::{Action, LbfEnv, LbfModel, lbf_obs_layout, parse_lbf_id};
use pfmarl::filter::{FilterConfig, Guided, Model, NoiseModel, ParticleFilter, Variant};
use pfmarl::rng::stream;
use std::collections::HashMap;

/// Steps past this one are counted together.
const LAST_STEP: usize = 40;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let arg = |i: usize, default: f32| args.get(i).and_then(|s| s.parse().ok()).unwrap_or(default);
    let id = args
        .get(1)
        .map_or("Foraging-2s-8x8-2p-2f-v3", String::as_str);
    let sigma = arg(2, 0.5);
    let episodes = arg(3, 200.0) as u64;
    let defaults = Guided::for_sigma(sigma);
    let tempering = arg(4, pfmarl::filter::tempering(sigma));
    let guided = Guided {
        copy_weight: arg(6, defaults.copy_weight),
        propose: arg(5, defaults.propose),
        ..Guided::with_tempering(tempering, sigma)
    };
    let verbose = std::env::var_os("VERBOSE").is_some();
    let on_estimate = std::env::var_os("ON_ESTIMATE").is_some();
    let particles = std::env::var("PARTICLES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(FilterConfig::default().particles);
    let mut ceiling = std::env::var_os("CEILING").map(|_| Ceiling {
        exact_power: 1.0 / tempering,
        ..Ceiling::default()
    });
    let spec = match parse_lbf_id(id).map(|c| c.validate()) {
        Ok(Ok(spec)) => spec,
        Ok(Err(e)) => return eprintln!("error: {e}"),
        Err(e) => return eprintln!("error: {e}"),
    };
    let len = spec.vector_obs_len();
    let noise = NoiseModel::gaussian(sigma);
    let layout = lbf_obs_layout(&spec);
    // (exact, total) agent-steps at each step of an episode, and wrong counts per entry.
    let mut by_step = vec![(0usize, 0usize); LAST_STEP + 1];
    let mut by_entry = vec![0usize; len];
    for seed in 0..episodes {
        let mut env = LbfEnv::new(spec.clone(), seed);
        let n = env.n_agents();
        let mut noise_rng = stream(seed, 1);
        let (mut clean, mut joint, mut seen) =
            (vec![0.0; n * len], vec![0.0; n * len], vec![0.0; n * len]);
        env.joint_vector_observation_into(&mut clean);
        noise.apply_joint(&layout, len, &clean, &mut joint, &mut noise_rng);
        let model = LbfModel::new(spec.clone()).expect("registered ids fit the kernels");
        let config = FilterConfig {
            seed,
            particles,
            variant: Variant::Guided(guided),
            ..FilterConfig::default()
        };
        let mut filter = match ParticleFilter::new(model, config, 0, &joint) {
            Ok(f) => f,
            Err(e) => return eprintln!("error: {e}"),
        };
        let mut agents: Vec<_> = (0..n)
            .map(|i| HeuristicAgent::new(HeuristicKind::H1, seed, i as u64))
            .collect();
        let mut view = LbfView::default();
        let mut estimate_env = LbfEnv::new(spec.clone(), 0);
        estimate_env
            .set_state(&filter.map_estimate())
            .expect("particles are reachable states");
        estimate_env.joint_vector_observation_into(&mut seen);
        for a in 0..n {
            let same = clean[a * len..(a + 1) * len] == seen[a * len..(a + 1) * len];
            by_step[0].0 += usize::from(same);
            by_step[0].1 += 1;
        }
        for step in 1.. {
            let acted_on = if on_estimate { &seen } else { &clean };
            let actions: Vec<Action> = (0..n)
                .map(|i| {
                    view.fill_from_vector_obs(&acted_on[i * len..(i + 1) * len], &spec);
                    agents[i].act(&view, env.valid_actions(i))
                })
                .collect();
            let done = env.step(&actions).expect("one action per agent").terminated;
            env.joint_vector_observation_into(&mut clean);
            noise.apply_joint(&layout, len, &clean, &mut joint, &mut noise_rng);
            filter
                .update(&actions, &joint)
                .expect("the env's observations are finite");
            let map = filter.map_estimate();
            if let Some(c) = &mut ceiling {
                c.tally(&filter, &mut estimate_env, &clean, n, len);
            }
            estimate_env
                .set_state(&map)
                .expect("particles are reachable states");
            estimate_env.joint_vector_observation_into(&mut seen);
            for a in 0..n {
                let (c, e) = (
                    &clean[a * len..(a + 1) * len],
                    &seen[a * len..(a + 1) * len],
                );
                let tally = &mut by_step[step.min(LAST_STEP)];
                tally.0 += usize::from(c == e);
                tally.1 += 1;
                for (k, wrong) in by_entry.iter_mut().enumerate() {
                    *wrong += usize::from(c[k] != e[k]);
                }
                if verbose && c != e {
                    println!("episode {seed}, step {step}, agent {a}");
                    println!("  clean    {c:?}\n  estimate {e:?}");
                    println!("  truth    {:?}\n  MAP      {map:?}", env.state());
                }
            }
            if done {
                break;
            }
        }
    }
    let (exact, total) = by_step
        .iter()
        .fold((0, 0), |acc, t| (acc.0 + t.0, acc.1 + t.1));
    println!(
        "{id}, sigma {sigma}, {episodes} episodes, J = {}: observation exact at {:.1}% of agent-steps",
        particles,
        100.0 * exact as f64 / total.max(1) as f64
    );
    println!("| step | exact | agent-steps |\n|---|---|---|");
    for (step, &(exact, total)) in by_step.iter().enumerate() {
        if total > 0 {
            let label = if step == LAST_STEP {
                format!("{LAST_STEP}+")
            } else {
                step.to_string()
            };
            println!(
                "| {label} | {:.1}% | {total} |",
                100.0 * exact as f64 / total as f64
            );
        }
    }
    println!("wrong agent-steps per observation entry: {by_entry:?}");
    if let Some(c) = ceiling {
        c.print(total);
    }
}

/// What the particles held at each agent-step (`CEILING`).
#[derive(Default)]
struct Ceiling {
    /// Agent-steps whose MAP view was wrong.
    wrong: usize,
    /// Of them, with a particle whose view is the clean one.
    present: usize,
    /// Of those, with such a particle at more than half the largest weight.
    near: usize,
    /// Agent-steps where the view of largest pooled weight is exact: weights at the
    /// exact likelihood scale, and as the filter holds them.
    pooled_exact_scale: usize,
    pooled_as_held: usize,
    /// The power that takes the held weights to the exact likelihood scale.
    exact_power: f32,
}

impl Ceiling {
    fn tally(
        &mut self,
        filter: &ParticleFilter<LbfModel>,
        env: &mut LbfEnv,
        clean: &[f32],
        n: usize,
        len: usize,
    ) {
        let w = filter.weights();
        let top = w.iter().copied().fold(0.0f32, f32::max);
        let exact_power = self.exact_power;
        let map = filter.map_index();
        let mut views = vec![0.0; n * len];
        // Per agent: view (as bits) -> pooled weight at the exact scale, as held.
        let mut pooled: Vec<HashMap<Vec<u32>, (f64, f64)>> = vec![HashMap::new(); n];
        let (mut truth_weight, mut map_exact) = (vec![None::<f32>; n], vec![false; n]);
        for (i, &wi) in w.iter().enumerate() {
            let state = filter.model().state(filter.particles(), i);
            env.set_state(&state)
                .expect("particles are reachable states");
            env.joint_vector_observation_into(&mut views);
            for a in 0..n {
                let (view, truth) = (
                    &views[a * len..(a + 1) * len],
                    &clean[a * len..(a + 1) * len],
                );
                let share = f64::from(wi / top);
                let entry = pooled[a]
                    .entry(view.iter().map(|v| v.to_bits()).collect())
                    .or_default();
                entry.0 += share.powf(f64::from(exact_power));
                entry.1 += share;
                if view == truth {
                    let best = truth_weight[a].get_or_insert(0.0);
                    *best = best.max(wi / top);
                    map_exact[a] |= i == map;
                }
            }
        }
        for a in 0..n {
            let truth: Vec<u32> = clean[a * len..(a + 1) * len]
                .iter()
                .map(|v| v.to_bits())
                .collect();
            let best_by = |pick: fn(&(f64, f64)) -> f64| {
                pooled[a]
                    .iter()
                    .max_by(|x, y| pick(x.1).total_cmp(&pick(y.1)))
                    .is_some_and(|(view, _)| *view == truth)
            };
            self.pooled_exact_scale += usize::from(best_by(|t| t.0));
            self.pooled_as_held += usize::from(best_by(|t| t.1));
            if !map_exact[a] {
                self.wrong += 1;
                if let Some(tw) = truth_weight[a] {
                    self.present += 1;
                    self.near += usize::from(tw > 0.5);
                }
            }
        }
    }

    fn print(&self, total: usize) {
        let pct = |k: usize, of: usize| 100.0 * k as f64 / of.max(1) as f64;
        println!(
            "wrong MAP views: {}; a particle had the clean view at {:.1}% of them, at more than \
             half the largest weight at {:.1}%",
            self.wrong,
            pct(self.present, self.wrong),
            pct(self.near, self.wrong)
        );
        println!(
            "the per-agent view of largest pooled weight is exact at {:.1}% of agent-steps \
             (weights at the exact scale), {:.1}% (as held)",
            pct(self.pooled_exact_scale, total),
            pct(self.pooled_as_held, total)
        );
    }
}
