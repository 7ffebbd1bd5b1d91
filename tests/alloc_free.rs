//! A steady-state filter update allocates nothing (counted by a global allocator).

use pfmarl::alloc_count::{CountingAllocator, allocations, allocations_on_this_thread};
use pfmarl::envs::lbf::{Action, LbfEnv, LbfModel, lbf_obs_layout, parse_lbf_id};
use pfmarl::envs::rware::heuristic::RwareHeuristic;
use pfmarl::envs::rware::{
    Action as RwareAction, RwareCommand, RwareEnv, RwareModel, parse_rware_id,
};
use pfmarl::filter::{FilterBank, FilterConfig, NoiseModel, ObsLayout, ParticleFilter};
use pfmarl::rng::stream;

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn update_allocates_nothing_in_steady_state() {
    // The counters see allocations at all (else a zero below would prove nothing).
    // Updates on this thread are checked with its own count: the harness's other
    // threads allocate now and then, most when the machine is loaded (4 in 50 filter
    // updates, in 3 of 30 runs with both cores busy).
    let (before, mine) = (allocations(), allocations_on_this_thread());
    let probe = std::hint::black_box(vec![1u8; 10]);
    assert!(allocations() > before && allocations_on_this_thread() > mine);
    drop(probe);
    a_guided_update_allocates_nothing_on_either_refill_path();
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
    filter.update(&actions, &obs).unwrap();
    let before = allocations_on_this_thread();
    for _ in 0..50 {
        filter.update(&actions, &obs).unwrap();
    }
    assert_eq!(
        allocations_on_this_thread() - before,
        0,
        "allocations in 50 updates"
    );

    // The bank on one thread.
    let joint: Vec<f32> = obs.iter().cycle().take(4 * obs.len()).copied().collect();
    let all_actions: Vec<Action> = actions.iter().cycle().take(12).copied().collect();
    let mut bank = FilterBank::new(model.clone(), config, 4, 1, &joint).unwrap();
    bank.update(&all_actions, &joint).unwrap();
    let before = allocations_on_this_thread();
    for _ in 0..20 {
        bank.update(&all_actions, &joint).unwrap();
    }
    let per_update = (allocations_on_this_thread() - before) / 20;
    assert_eq!(per_update, 0, "allocations per bank update");

    // On two threads: each thread reads its own count after every filter it updates
    // (`update_and_then` runs the callback on the thread that updated the filter), so
    // the worker's allocations are counted apart from the harness's other threads.
    // 16 filters, so that the worker finds filters to update beside the caller.
    let joint: Vec<f32> = obs.iter().cycle().take(16 * obs.len()).copied().collect();
    let all_actions: Vec<Action> = actions.iter().cycle().take(48).copied().collect();
    let mut bank = FilterBank::new(model, config, 16, 2, &joint).unwrap();
    bank.update(&all_actions, &joint).unwrap();
    // Per thread: (count at its first callback, count at its latest, callbacks).
    let mut seen = [(0usize, 0usize, 0usize); 2];
    let note = |s: &mut (usize, usize, usize), _: usize, _: &ParticleFilter<LbfModel>| {
        let now = allocations_on_this_thread();
        if s.2 == 0 {
            s.0 = now;
        }
        s.1 = now;
        s.2 += 1;
    };
    let mine = allocations_on_this_thread();
    // At least 30 rounds, and more while the worker has updated few filters: on a
    // loaded machine the caller can claim every filter before the helper is scheduled,
    // for as long as the host keeps the other vCPU busy, so the bound is a time.
    let started = std::time::Instant::now();
    let mut rounds = 0;
    while rounds < 30 || (seen[1].2 <= 30 && started.elapsed().as_secs() < 60) {
        bank.update_and_then(&all_actions, &joint, &mut seen, note)
            .unwrap();
        bank.update(&all_actions, &joint).unwrap();
        rounds += 1;
    }
    assert_eq!(
        allocations_on_this_thread() - mine,
        0,
        "allocations on the caller in {} two-thread bank updates",
        2 * rounds
    );
    let (caller, worker) = (seen[0], seen[1]);
    assert_eq!(caller.2 + worker.2, rounds * 16);
    assert!(
        worker.2 > 30,
        "the worker updated {} filters in {rounds} updates",
        worker.2
    );
    assert_eq!(
        worker.1 - worker.0,
        0,
        "allocations on the worker between its first and last filter of the bank updates"
    );

    // RWARE: noisy observations of a heuristic episode on tiny-2ag. (One test
    // function, because the counter is global and tests run in parallel threads.)
    let spec = parse_rware_id("rware-tiny-2ag-v2")
        .unwrap()
        .build()
        .unwrap();
    let mut env = RwareEnv::new(spec.clone(), 1);
    let mut agent = RwareHeuristic::new();
    let (mut rng, mut noise_rng) = (stream(1, 2), stream(1, 3));
    let len = spec.obs_len();
    let (mut clean, mut noisy) = (vec![0.0f32; 2 * len], vec![0.0f32; 2 * len]);
    let mut observe = |env: &RwareEnv, noisy: &mut Vec<f32>| {
        env.joint_observation_into(&mut clean);
        NoiseModel::gaussian(0.5).apply_joint(
            &ObsLayout::default(),
            len,
            &clean,
            noisy,
            &mut noise_rng,
        );
    };
    observe(&env, &mut noisy);
    let (mut acts, mut obs) = (Vec::new(), vec![noisy.clone()]);
    let mut a = vec![RwareAction::Noop; 2];
    for _ in 0..150 {
        agent.act_into(&env, &mut rng, &mut a);
        env.step(&a).unwrap();
        observe(&env, &mut noisy);
        acts.push(a.iter().map(|&x| RwareCommand::from(x)).collect::<Vec<_>>());
        obs.push(noisy.clone());
    }
    let model = RwareModel::new(spec).unwrap();
    // The paper's update and the guided one (its proposals on every copy in the first
    // updates, on a tenth after).
    let guided = pfmarl::filter::Variant::Guided(pfmarl::filter::Guided::for_sigma(0.5));
    for variant in [config.variant, guided] {
        let config = FilterConfig {
            particles: 2048,
            variant,
            ..config
        };
        let mut filter = ParticleFilter::new(model.clone(), config, 0, &obs[0]).unwrap();
        // Warm up on the first steps only (the observation tables reach their size), then
        // measure on later ones: scratch that grows on a rare first event (a contest for
        // a cell, a tie) would show here.
        for k in 0..10 {
            filter.update(&acts[k], &obs[k + 1]).unwrap();
        }
        let before = allocations_on_this_thread();
        for k in 10..150 {
            filter.update(&acts[k], &obs[k + 1]).unwrap();
        }
        assert_eq!(
            allocations_on_this_thread() - before,
            0,
            "allocations in 140 RWARE updates, {} variant",
            variant.name()
        );
    }
}

/// Called from `update_allocates_nothing_in_steady_state`, not a test of its own: tests run in parallel, and one
/// busy beside the two-thread bank could keep its helper from ever claiming a filter.
fn a_guided_update_allocates_nothing_on_either_refill_path() {
    let spec = parse_lbf_id("Foraging-2s-8x8-2p-2f-v3")
        .unwrap()
        .validate()
        .unwrap();
    let model = LbfModel::new(spec.clone()).unwrap();
    let env = LbfEnv::new(spec.clone(), 2);
    let len = spec.vector_obs_len();
    let mut obs = vec![0.0; 2 * len];
    let mut clean = vec![0.0; 2 * len];
    env.joint_vector_observation_into(&mut clean);
    NoiseModel::gaussian(0.5).apply_joint(
        &lbf_obs_layout(&spec),
        len,
        &clean,
        &mut obs,
        &mut stream(1, 2),
    );
    let actions = [Action::North, Action::West];
    for beta in [0.5, 0.25] {
        let config = FilterConfig {
            particles: 1000,
            beta,
            variant: pfmarl::filter::Variant::Guided(pfmarl::filter::Guided::for_sigma(0.5)),
            ..FilterConfig::default()
        };
        let mut filter = ParticleFilter::new(model.clone(), config, 0, &obs).unwrap();
        filter.update(&actions, &obs).unwrap();
        let before = allocations_on_this_thread();
        for _ in 0..50 {
            filter.update(&actions, &obs).unwrap();
        }
        assert_eq!(
            allocations_on_this_thread() - before,
            0,
            "allocations in 50 guided updates, beta {beta}"
        );
    }
}
