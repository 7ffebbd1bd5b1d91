//! A steady-state filter update allocates nothing (counted by a global allocator).

use pfmarl::alloc_count::{CountingAllocator, allocations};
use pfmarl::envs::lbf::{Action, LbfEnv, LbfModel, lbf_obs_layout, parse_lbf_id};
use pfmarl::filter::{FilterBank, FilterConfig, NoiseModel, ParticleFilter};
use pfmarl::rng::stream;

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn update_allocates_nothing_in_steady_state() {
    // The counter sees allocations at all (else a zero below would prove nothing).
    let before = allocations();
    let probe = std::hint::black_box(vec![1u8; 10]);
    assert!(allocations() > before);
    drop(probe);
    let spec = parse_lbf_id("Foraging-2s-10x10-3p-3f-v3")
        .unwrap()
        .validate()
        .unwrap();
    let model = LbfModel::new(spec.clone()).unwrap();
    let env = LbfEnv::new(spec.clone(), 4);
    let len = spec.vector_obs_len();
    let mut obs = vec![0.0; 3 * len];
    let mut clean = vec![0.0; 3 * len];
    env.joint_vector_observation_into(&mut clean);
    NoiseModel::gaussian(0.5).apply_joint(
        &lbf_obs_layout(&spec),
        len,
        &clean,
        &mut obs,
        &mut stream(1, 1),
    );
    let actions = [Action::North, Action::West, Action::Load];
    let config = FilterConfig {
        particles: 1000,
        ..FilterConfig::default()
    };
    let mut filter = ParticleFilter::new(model.clone(), config, 0, &obs).unwrap();
    filter.update(&actions, &obs);
    let before = allocations();
    for _ in 0..50 {
        filter.update(&actions, &obs);
    }
    assert_eq!(allocations() - before, 0, "allocations in 50 updates");

    // The bank on one thread too (rayon's own bookkeeping may allocate on other threads).
    let joint: Vec<f32> = obs.iter().cycle().take(4 * obs.len()).copied().collect();
    let all_actions: Vec<Action> = actions.iter().cycle().take(12).copied().collect();
    let mut bank = FilterBank::new(model, config, 4, 1, &joint).unwrap();
    bank.update(&all_actions, &joint).unwrap();
    let before = allocations();
    for _ in 0..20 {
        bank.update(&all_actions, &joint).unwrap();
    }
    let per_update = (allocations() - before) / 20;
    assert_eq!(per_update, 0, "allocations per bank update");
}
