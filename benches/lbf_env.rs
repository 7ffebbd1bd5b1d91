//! The exact LBF env on the reference configs: `step` + every agent's observation,
//! the scalar path the particle filter's batched kernels are measured against.

use criterion::{BatchSize, Criterion, Throughput, criterion_group, criterion_main};
use pfmarl::envs::lbf::heuristics::{HeuristicAgent, HeuristicKind, LbfView};
use pfmarl::envs::lbf::{Action, LbfEnv, LbfState, parse_lbf_id};
use std::hint::black_box;

/// States and joint actions from a heuristic rollout: realistic inputs, fixed seed.
fn recorded_steps(id: &str, count: usize) -> (LbfEnv, Vec<(LbfState, Vec<Action>)>) {
    let spec = parse_lbf_id(id).unwrap().validate().unwrap();
    let mut env = LbfEnv::new(spec.clone(), 0);
    let n = env.n_agents();
    let mut agents: Vec<_> = (0..n)
        .map(|i| HeuristicAgent::new(HeuristicKind::H1, 1, i as u64))
        .collect();
    let mut obs = vec![0.0; spec.vector_obs_len()];
    let mut out = Vec::with_capacity(count);
    let mut seed = 0;
    while out.len() < count {
        let actions: Vec<Action> = (0..n)
            .map(|i| {
                env.vector_observation_into(i, &mut obs);
                agents[i].act(&LbfView::from_vector_obs(&obs, &spec), env.valid_actions(i))
            })
            .collect();
        out.push((env.state(), actions.clone()));
        if env.step(&actions).unwrap().terminated {
            seed += 1;
            env.reset(Some(seed));
        }
    }
    (env, out)
}

fn step_and_observe(c: &mut Criterion) {
    let mut group = c.benchmark_group("lbf_env");
    for id in ["Foraging-2s-8x8-2p-2f-v3", "Foraging-2s-10x10-3p-3f-v3"] {
        let (env, steps) = recorded_steps(id, 1024);
        let obs_len = env.spec().vector_obs_len();
        group.throughput(Throughput::Elements(steps.len() as u64));
        group.bench_function(format!("set_state+step+observe/{id}"), |b| {
            b.iter_batched_ref(
                || (env.clone(), vec![0.0f32; obs_len]),
                |(env, obs)| {
                    for (state, actions) in &steps {
                        env.set_state(state).unwrap();
                        env.step(actions).unwrap();
                        for i in 0..env.n_agents() {
                            env.vector_observation_into(i, obs);
                        }
                        black_box(&obs);
                    }
                },
                BatchSize::LargeInput,
            )
        });
        group.bench_function(format!("reset/{id}"), |b| {
            let mut env = env.clone();
            let mut seed = 0u64;
            b.iter(|| {
                seed += 1;
                env.reset(Some(seed));
                black_box(env.food_spawned())
            })
        });
    }
    group.finish();
}

criterion_group! {
    name = benches;
    // No HTML plots: plotters is built with our ab_glyph text backend, which has no font registered here.
    config = Criterion::default().without_plots();
    targets = step_and_observe
}
criterion_main!(benches);
