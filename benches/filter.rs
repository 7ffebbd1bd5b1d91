//! Criterion benches of the filter on LBF: each kernel and a whole update, on the
//! reference configs, J in {256, 1024, 4096, 16384}, with real noisy observations.

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use pfmarl::envs::lbf::{Action, LbfEnv, LbfModel, lbf_obs_layout, parse_lbf_id};
use pfmarl::filter::{
    FilterConfig, Kept, Model, MutationRates, NoiseModel, ParticleFilter, blend_weights, select_top,
};
use pfmarl::rng::stream;
use std::hint::black_box;

const ENVS: [&str; 2] = ["Foraging-2s-8x8-2p-2f-v3", "Foraging-2s-10x10-3p-3f-v3"];
const SIZES: [usize; 4] = [256, 1024, 4096, 16384];

/// A model, a noisy joint observation of a reset state, and a filter initialised from it.
fn setup(id: &str, j: usize) -> (LbfModel, Vec<f32>, ParticleFilter<LbfModel>) {
    let spec = parse_lbf_id(id).unwrap().validate().unwrap();
    let model = LbfModel::new(spec.clone()).unwrap();
    let env = LbfEnv::new(spec.clone(), 3);
    let len = spec.vector_obs_len();
    let n = spec.players();
    let mut obs = vec![0.0; n * len];
    let mut clean = vec![0.0; n * len];
    env.joint_vector_observation_into(&mut clean);
    NoiseModel::gaussian(0.5).apply_joint(
        &lbf_obs_layout(&spec),
        len,
        &clean,
        &mut obs,
        &mut stream(5, 5),
    );
    let config = FilterConfig {
        particles: j,
        ..FilterConfig::default()
    };
    let filter = ParticleFilter::new(model.clone(), config, 0, &obs).unwrap();
    (model, obs, filter)
}

fn kernels(c: &mut Criterion) {
    for id in ENVS {
        let mut group = c.benchmark_group(format!("lbf_kernels/{id}"));
        for j in SIZES {
            let (model, obs, filter) = setup(id, j);
            let n = model.n_agents();
            let actions: Vec<Action> = [Action::North, Action::East, Action::Load]
                .into_iter()
                .cycle()
                .take(n)
                .collect();
            group.throughput(Throughput::Elements(j as u64));
            let mut batch = filter.particles().clone();
            group.bench_with_input(BenchmarkId::new("motion", j), &j, |b, _| {
                b.iter(|| model.motion(black_box(&mut batch), &actions))
            });
            let mut logits = vec![0.0; j];
            group.bench_with_input(BenchmarkId::new("logits", j), &j, |b, _| {
                b.iter(|| model.logits(black_box(&batch), &obs, &mut logits))
            });
            // What an update runs: the two above as one pass.
            group.bench_with_input(BenchmarkId::new("motion_logits", j), &j, |b, _| {
                b.iter(|| model.motion_logits(black_box(&mut batch), &actions, &obs, &mut logits))
            });
            let mut weights = vec![1.0 / j as f32; j];
            group.bench_with_input(BenchmarkId::new("blend_weights", j), &j, |b, _| {
                b.iter(|| {
                    let mut l = logits.clone();
                    blend_weights(black_box(&mut weights), &mut l, 0.5)
                })
            });
            let mut order = vec![0u32; j];
            let mut keys = vec![0u64; j];
            let kept = (j * 3) / 4;
            group.bench_with_input(BenchmarkId::new("select_top", j), &j, |b, _| {
                b.iter(|| select_top(black_box(&weights), &mut keys, &mut order, kept, j - kept))
            });
            let idx: Vec<u32> = (0..j as u32).rev().collect();
            let mut dst = model.new_batch(j);
            group.bench_with_input(BenchmarkId::new("gather", j), &j, |b, _| {
                b.iter(|| model.gather(black_box(&batch), &idx, &mut dst))
            });
            let mut rng = stream(1, 2);
            let rates = MutationRates::default();
            let from: Vec<u32> = (0..(j - kept) as u32).collect();
            group.bench_with_input(BenchmarkId::new("refill_quarter", j), &j, |b, _| {
                b.iter(|| model.refill(black_box(&mut dst), &from, kept, &rates, &mut rng))
            });
            // A compaction keeping every other particle.
            let mask = vec![0x5555_5555_5555_5555u64; j.div_ceil(64)];
            let indices: Vec<u32> = (0..j as u32).step_by(2).collect();
            let half = Kept {
                mask: &mask,
                len: indices.len(),
                indices: &indices,
            };
            group.bench_with_input(BenchmarkId::new("compact_half", j), &j, |b, _| {
                b.iter(|| model.compact(black_box(&mut dst), &half))
            });
            let mut f = filter.clone();
            group.bench_with_input(BenchmarkId::new("update", j), &j, |b, _| {
                b.iter(|| f.update(&actions, &obs))
            });
        }
        group.finish();
    }
}

criterion_group! {
    name = benches;
    // No HTML plots: plotters is built with our ab_glyph text backend, which has no font registered here.
    config = Criterion::default().without_plots().sample_size(20).measurement_time(std::time::Duration::from_secs(1)).warm_up_time(std::time::Duration::from_millis(300));
    targets = kernels
}
criterion_main!(benches);
