//! The particle filter on LBF: a hand-computed J = 4 update, thread-count
//! independence of the bank, and tracking of real episodes.

use pfmarl::envs::lbf::heuristics::{HeuristicAgent, HeuristicKind, LbfView};
use pfmarl::envs::lbf::particles::LbfParticle;
use pfmarl::envs::lbf::{
    Action, Food, LbfConfig, LbfEnv, LbfModel, LbfState, Pos, lbf_obs_layout, parse_lbf_id,
};
use pfmarl::filter::{
    BankError, FilterBank, FilterConfig, InitMode, Model, MutationRates, NoiseModel,
    ParticleFilter, Phase, PhaseTimes, Scratch, UpdateError, UpdateTiming, Variant,
};
use pfmarl::rng::stream;

fn state(a0: (usize, usize), a1: (usize, usize), food: &[(usize, usize, u32)]) -> LbfState {
    LbfState {
        current_step: 0,
        positions: vec![Pos::new(a0.0, a0.1), Pos::new(a1.0, a1.1)],
        levels: vec![1, 1],
        food: food
            .iter()
            .map(|&(r, c, level)| Food {
                pos: Pos::new(r, c),
                level,
            })
            .collect(),
        food_spawned: 1,
        game_over: false,
    }
}

/// The hand-computed cases' world: 5x5, 2 players, 1 food, full sight (observations are
/// absolute, so distances are easy): the model, the true state and the clean
/// joint observation of it.
fn five_by_five() -> (LbfModel, LbfState, Vec<f32>) {
    let spec = LbfConfig::new(2, 1, 1, 1, None, (5, 5), 1, 4, 50, false)
        .validate()
        .unwrap();
    let model = LbfModel::new(spec.clone()).unwrap();
    let truth = state((0, 0), (4, 4), &[(2, 2, 1)]);
    let mut env = LbfEnv::new(spec.clone(), 0);
    env.set_state(&truth).unwrap();
    let mut obs = vec![0.0; 2 * spec.vector_obs_len()];
    env.joint_vector_observation_into(&mut obs);
    (model, truth, obs)
}

/// The hand-computed cases' filter: 4 particles, alpha 0.5, no mutation.
fn hand_config(beta: f32) -> FilterConfig {
    FilterConfig {
        particles: 4,
        alpha: 0.5,
        beta,
        mutation: MutationRates {
            step: 0.0,
            attribute: 0.0,
            redraw: 0.0,
        },
        init: InitMode::Prior,
        seed: 1,
        variant: Variant::Paper,
    }
}

/// A state as an estimate reports it (`food_spawned` is the food left, not estimated).
fn norm(s: &LbfState) -> LbfState {
    LbfState {
        food_spawned: s.food.iter().map(|f| f.level).sum(),
        ..s.clone()
    }
}

#[test]
fn a_hand_computed_update_of_four_particles() {
    let (model, truth, obs) = five_by_five();
    let particles = [
        truth.clone(),                       // d = 0 for both agents: logit 2
        state((0, 0), (4, 4), &[(2, 3, 1)]), // food one column off: d^2 = 1 each: 2/sqrt(2)
        state((0, 0), (3, 3), &[(2, 2, 1)]), // agent 1 off by (1,1): d^2 = 2 each: 2/sqrt(3)
        state((0, 0), (4, 4), &[]),          // food missing: d^2 = 3^2+3^2+1 each: 2/sqrt(20)
    ];
    let mut batch = model.new_batch(4);
    for (i, p) in particles.iter().enumerate() {
        batch.set(i, &LbfParticle::from_state(p));
    }
    // Eq. 2 on the kernel.
    let mut logits = [0.0f32; 4];
    model.logits(&batch, &obs, &mut logits);
    let expected = [
        2.0,
        2.0 / 2f32.sqrt(),
        2.0 / 3f32.sqrt(),
        2.0 / 20f32.sqrt(),
    ];
    for (g, e) in logits.iter().zip(expected) {
        assert!((g - e).abs() < 1e-6, "{logits:?}");
    }
    // One update with NONE actions (the states do not move), alpha 0.5, beta 0.5, no mutation.
    let config = hand_config(0.5);
    let mut filter = ParticleFilter::with_particles(model.clone(), config, 0, batch).unwrap();
    filter.update(&[Action::None, Action::None], &obs).unwrap();
    // Eq. 3 from uniform weights: 0.5*0.25 + 0.5*softmax (numpy, float64).
    let w_all = [
        0.3525049855750723,
        0.2516447237052508,
        0.22269717964659574,
        0.17315311107308118,
    ];
    // Kept: particles 0 and 1 with their weights; refilled: copies of 0 and 1 at min_w = w_all[3].
    let mut got: Vec<(LbfState, f32)> = (0..4)
        .map(|i| (model.state(filter.particles(), i), filter.weights()[i]))
        .collect();
    got[..2].sort_by(|a, b| b.1.total_cmp(&a.1));
    assert_eq!(got[0].0, norm(&particles[0]));
    assert_eq!(got[1].0, norm(&particles[1]));
    assert!((f64::from(got[0].1) - w_all[0]).abs() < 1e-6);
    assert!((f64::from(got[1].1) - w_all[1]).abs() < 1e-6);
    let copies: Vec<&LbfState> = got[2..].iter().map(|g| &g.0).collect();
    assert!(copies.contains(&&norm(&particles[0])) && copies.contains(&&norm(&particles[1])));
    for g in &got[2..] {
        assert!(
            (f64::from(g.1) - w_all[3]).abs() < 1e-6,
            "refill weight {}",
            g.1
        );
    }
    assert_eq!(filter.map_estimate(), norm(&truth));

    // beta = 1/4 (K = 1 < M = 3): the new set goes through the second buffer:
    // the best particle kept, then copies of the 3 best at min_w.
    let mut batch = model.new_batch(4);
    for (i, p) in particles.iter().enumerate() {
        batch.set(i, &LbfParticle::from_state(p));
    }
    let mut low_beta = ParticleFilter::with_particles(
        model.clone(),
        FilterConfig {
            beta: 0.25,
            ..config
        },
        0,
        batch,
    )
    .unwrap();
    low_beta
        .update(&[Action::None, Action::None], &obs)
        .unwrap();
    assert_eq!(model.state(low_beta.particles(), 0), norm(&particles[0]));
    assert!((f64::from(low_beta.weights()[0]) - w_all[0]).abs() < 1e-6);
    let mut copies: Vec<LbfState> = (1..4)
        .map(|i| model.state(low_beta.particles(), i))
        .collect();
    copies.sort_by_key(|s| format!("{s:?}"));
    let mut best3: Vec<LbfState> = particles[..3].iter().map(norm).collect();
    best3.sort_by_key(|s| format!("{s:?}"));
    assert_eq!(copies, best3);
    assert!(
        low_beta.weights()[1..]
            .iter()
            .all(|&w| (f64::from(w) - w_all[3]).abs() < 1e-6)
    );
    let (mode, share) = filter.mode_estimate();
    assert_eq!(mode, norm(&truth));
    assert!(share > 0.4, "{share}");
}

#[test]
fn after_an_update_the_kept_lead_in_index_order_and_the_copies_follow() {
    // The four particles of the hand-computed case, shuffled: best first are the
    // truth (slot 2), then the food-off one (slot 1), then the agent-off one (slot 3).
    let (model, truth, obs) = five_by_five();
    let particles = [
        state((0, 0), (4, 4), &[]),
        state((0, 0), (4, 4), &[(2, 3, 1)]),
        truth.clone(),
        state((0, 0), (3, 3), &[(2, 2, 1)]),
    ];
    // (beta, the slots' particles afterwards): K = 2 keeps slots 1 and 2 and copies
    // both; K = 3 keeps slots 1, 2, 3 and copies the best (slot 2, now at 1); K = 4
    // keeps everything where it is.
    for (beta, want) in [
        (0.5, [1, 2, 1, 2]),
        (0.75, [1, 2, 3, 2]),
        (1.0, [0, 1, 2, 3]),
    ] {
        let mut batch = model.new_batch(4);
        for (i, p) in particles.iter().enumerate() {
            batch.set(i, &LbfParticle::from_state(p));
        }
        let config = hand_config(beta);
        let mut filter = ParticleFilter::with_particles(model.clone(), config, 0, batch).unwrap();
        filter.update(&[Action::None, Action::None], &obs).unwrap();
        for (slot, &from) in want.iter().enumerate() {
            assert_eq!(
                model.state(filter.particles(), slot),
                norm(&particles[from]),
                "beta {beta}, slot {slot}"
            );
        }
        let w = filter.weights();
        let kept = config.kept();
        if kept == 4 {
            // beta = 1: every particle stays in its slot with its blended weight.
            assert!(w[2] > w[1] && w[1] > w[3] && w[3] > w[0], "{w:?}");
            continue;
        }
        assert!(w[..kept].iter().all(|&x| x > w[kept]), "{w:?}");
        assert!(w[kept..].iter().all(|&x| x == w[kept]), "{w:?}");
        assert!(w[0] < w[1], "slot 1 holds the best: {w:?}");
    }
}

/// A heuristic episode of `id`: the joint actions and noisy joint observations per step.
struct Trajectory {
    states: Vec<LbfState>,
    actions: Vec<Vec<Action>>,
    obs: Vec<Vec<f32>>,
}

fn trajectory(id: &str, seed: u64, sigma: f32, steps: usize) -> Trajectory {
    let spec = parse_lbf_id(id).unwrap().validate().unwrap();
    let mut env = LbfEnv::new(spec.clone(), seed);
    let n = env.n_agents();
    let len = spec.vector_obs_len();
    let noise = NoiseModel::gaussian(sigma);
    let layout = lbf_obs_layout(&spec);
    let mut rng = stream(seed, 77);
    let mut agents: Vec<_> = (0..n)
        .map(|i| HeuristicAgent::new(HeuristicKind::H1, seed, i as u64))
        .collect();
    let observe = |env: &LbfEnv, rng: &mut _| {
        let mut joint = vec![0.0; n * len];
        let mut clean = vec![0.0; n * len];
        env.joint_vector_observation_into(&mut clean);
        noise.apply_joint(&layout, len, &clean, &mut joint, rng);
        joint
    };
    let mut t = Trajectory {
        states: vec![env.state()],
        actions: Vec::new(),
        obs: vec![observe(&env, &mut rng)],
    };
    for _ in 0..steps {
        let mut clean = vec![0.0; len];
        let actions: Vec<Action> = (0..n)
            .map(|i| {
                env.vector_observation_into(i, &mut clean);
                agents[i].act(
                    &LbfView::from_vector_obs(&clean, &spec),
                    env.valid_actions(i),
                )
            })
            .collect();
        let done = env.step(&actions).unwrap().terminated;
        t.actions.push(actions);
        t.states.push(env.state());
        t.obs.push(observe(&env, &mut rng));
        if done {
            break;
        }
    }
    t
}

/// The 8x8 model and `filters` heuristic trajectories of `steps` steps (sigma 0.5),
/// with their first joint observations, filter after filter: a bank's inputs.
fn bank_inputs(filters: usize, steps: usize) -> (LbfModel, Vec<Trajectory>, Vec<f32>) {
    let id = "Foraging-2s-8x8-2p-2f-v3";
    let spec = parse_lbf_id(id).unwrap().validate().unwrap();
    let trajs: Vec<Trajectory> = (0..filters as u64)
        .map(|b| trajectory(id, b, 0.5, steps))
        .collect();
    let first: Vec<f32> = trajs.iter().flat_map(|t| t.obs[0].clone()).collect();
    (LbfModel::new(spec).unwrap(), trajs, first)
}

/// Every filter's joint action at step `k` and joint observation after it, filter
/// after filter, as a bank update takes them.
fn bank_step(trajs: &[Trajectory], k: usize) -> (Vec<Action>, Vec<f32>) {
    let actions = trajs.iter().flat_map(|t| t.actions[k].clone()).collect();
    let obs = trajs.iter().flat_map(|t| t.obs[k + 1].clone()).collect();
    (actions, obs)
}

#[test]
fn one_two_and_three_threads_give_identical_banks() {
    let (model, trajs, first) = bank_inputs(6, 12);
    let steps = trajs.iter().map(|t| t.actions.len()).min().unwrap();
    let config = FilterConfig {
        particles: 300,
        seed: 9,
        ..FilterConfig::default()
    };
    // Three threads on this 2-core machine: more threads than cores changes nothing.
    let mut banks: Vec<FilterBank<LbfModel>> = [1, 2, 3]
        .iter()
        .map(|&threads| FilterBank::new(model.clone(), config, 6, threads, &first).unwrap())
        .collect();
    for k in 0..steps {
        let (actions, obs) = bank_step(&trajs, k);
        for bank in &mut banks {
            bank.update(&actions, &obs).unwrap();
        }
    }
    let bits =
        |f: &ParticleFilter<LbfModel>| f.weights().iter().map(|w| w.to_bits()).collect::<Vec<_>>();
    for other in &banks[1..] {
        for (f1, f2) in banks[0].filters().iter().zip(other.filters()) {
            assert_eq!(bits(f1), bits(f2));
            assert_eq!(f1.particles().bytes(), f2.particles().bytes());
            assert_eq!(f1.mode_estimate(), f2.mode_estimate());
        }
    }
}

#[test]
fn filters_sharing_one_scratch_match_filters_with_their_own() {
    // A bank's filters share their thread's scratch; so does a hand loop here, whose
    // scratch starts sized for another J. Both must give what filters with scratch of
    // their own give, on all three selection paths (gather, in place with a prefix,
    // in place with the best listed).
    let (model, trajs, first) = bank_inputs(4, 10);
    let steps = trajs.iter().map(|t| t.actions.len()).min().unwrap();
    let per = first.len() / 4;
    for beta in [0.3, 0.5, 0.7] {
        let config = FilterConfig {
            particles: 264,
            beta,
            seed: 5,
            ..FilterConfig::default()
        };
        let own = |b: usize| {
            ParticleFilter::new(
                model.clone(),
                config,
                b as u64,
                &first[b * per..(b + 1) * per],
            )
            .unwrap()
        };
        let mut alone: Vec<_> = (0..4).map(own).collect();
        let mut shared: Vec<_> = (0..4).map(own).collect();
        let mut scratch = Scratch::new(17);
        let mut bank = FilterBank::new(model.clone(), config, 4, 2, &first).unwrap();
        for k in 0..steps {
            let (actions, obs) = bank_step(&trajs, k);
            for (b, (f, g)) in alone.iter_mut().zip(&mut shared).enumerate() {
                f.update(&actions[2 * b..2 * b + 2], &obs[b * per..(b + 1) * per])
                    .unwrap();
                g.update_with(
                    &mut scratch,
                    &actions[2 * b..2 * b + 2],
                    &obs[b * per..(b + 1) * per],
                )
                .unwrap();
            }
            bank.update(&actions, &obs).unwrap();
        }
        let bits = |f: &ParticleFilter<LbfModel>| {
            f.weights().iter().map(|w| w.to_bits()).collect::<Vec<_>>()
        };
        for ((f, g), h) in alone.iter().zip(&shared).zip(bank.filters()) {
            for other in [g, h] {
                assert_eq!(bits(f), bits(other), "beta {beta}");
                assert_eq!(
                    f.particles().bytes(),
                    other.particles().bytes(),
                    "beta {beta}"
                );
            }
        }
        // A filter cloned out of the bank has no scratch yet; its own update makes one
        // and goes on exactly as a filter that always had one.
        let mut clone = bank.filters()[0].clone();
        let (a0, o0) = (&trajs[0].actions[0], &trajs[0].obs[1]);
        clone.update(a0, o0).unwrap();
        alone[0].update(a0, o0).unwrap();
        assert_eq!(bits(&clone), bits(&alone[0]), "beta {beta}");
        assert_eq!(clone.particles().bytes(), alone[0].particles().bytes());
        // The bank's filters hold no scratch of their own (beyond a second buffer's
        // gather indices): one Scratch per thread does.
        let gather = if beta < 0.5 { 4 * 264 } else { 0 };
        assert!(bank.filters().iter().all(|f| f.scratch_bytes() == gather));
        assert_eq!(
            bank.scratch_bytes(),
            2 * Scratch::<()>::new(264).bytes() + 4 * gather
        );
    }
}

#[test]
fn the_filter_tracks_a_full_sight_episode() {
    // Full sight and little noise: the estimate should find the true state.
    let id = "Foraging-8x8-2p-2f-v3";
    let spec = parse_lbf_id(id).unwrap().validate().unwrap();
    let model = LbfModel::new(spec).unwrap();
    let (mut map_exact, mut mode_exact, mut total) = (0, 0, 0);
    for seed in 0..8 {
        let t = trajectory(id, seed, 0.3, 30);
        let config = FilterConfig {
            particles: 512,
            seed,
            ..FilterConfig::default()
        };
        let mut filter = ParticleFilter::new(model.clone(), config, 0, &t.obs[0]).unwrap();
        for k in 0..t.actions.len() {
            filter.update(&t.actions[k], &t.obs[k + 1]).unwrap();
            let mut truth = t.states[k + 1].clone();
            truth.current_step = 0;
            truth.food_spawned = truth.food.iter().map(|f| f.level).sum();
            truth.game_over = false;
            if k >= 10 {
                map_exact += usize::from(filter.map_estimate() == truth);
                mode_exact += usize::from(filter.mode_estimate().0 == truth);
                total += 1;
            }
        }
    }
    eprintln!("from step 10 on: MAP exact {map_exact}, mode exact {mode_exact} of {total}");
    assert!(
        mode_exact * 10 >= total * 8,
        "mode exact in {mode_exact} of {total} steps"
    );
}

#[test]
fn a_bank_refuses_non_finite_observations_and_wrong_lengths_unchanged() {
    let (model, trajs, first) = bank_inputs(3, 4);
    let config = FilterConfig {
        particles: 100,
        ..FilterConfig::default()
    };
    let actions: Vec<Action> = trajs.iter().flat_map(|t| t.actions[0].clone()).collect();
    let obs: Vec<f32> = trajs.iter().flat_map(|t| t.obs[1].clone()).collect();
    let mut bank = FilterBank::new(model, config, 3, 2, &first).unwrap();
    let before: Vec<Vec<u32>> = bank
        .filters()
        .iter()
        .map(|f| f.weights().iter().map(|w| w.to_bits()).collect())
        .collect();
    for bad in [f32::NAN, f32::INFINITY] {
        let mut noisy = obs.clone();
        noisy[7] = bad;
        let err = bank.update(&actions, &noisy).unwrap_err();
        assert!(
            matches!(err, BankError::NonFinite { index: 7, .. }),
            "{err}"
        );
    }
    let err = bank.update(&actions, &obs[1..]).unwrap_err();
    assert!(
        matches!(
            err,
            BankError::Length {
                what: "joint_obs",
                ..
            }
        ),
        "{err}"
    );
    let err = bank.update(&actions[1..], &obs).unwrap_err();
    assert!(
        matches!(
            err,
            BankError::Length {
                what: "joint_actions",
                ..
            }
        ),
        "{err}"
    );
    for (f, want) in bank.filters().iter().zip(&before) {
        let got: Vec<u32> = f.weights().iter().map(|w| w.to_bits()).collect();
        assert_eq!(&got, want, "a refused update changed a filter");
    }
    bank.update(&actions, &obs).unwrap();
}

#[test]
fn a_filter_refuses_non_finite_observations_and_wrong_lengths_unchanged() {
    let (model, trajs, _) = bank_inputs(1, 4);
    let config = FilterConfig {
        particles: 100,
        ..FilterConfig::default()
    };
    let (actions, obs) = (&trajs[0].actions[0], &trajs[0].obs[1]);
    let mut filter = ParticleFilter::new(model, config, 0, &trajs[0].obs[0]).unwrap();
    filter.update(actions, obs).unwrap();
    let bits = |f: &ParticleFilter<LbfModel>| -> (Vec<u32>, LbfState) {
        (
            f.weights().iter().map(|w| w.to_bits()).collect(),
            f.map_estimate(),
        )
    };
    let before = bits(&filter);
    let mut scratch = Scratch::new(config.particles);
    for (index, bad) in [
        (0, f32::NAN),
        (5, f32::INFINITY),
        (obs.len() - 1, f32::NEG_INFINITY),
    ] {
        let mut noisy = obs.clone();
        noisy[index] = bad;
        let err = filter.update(actions, &noisy).unwrap_err();
        assert!(
            matches!(err, UpdateError::NonFinite { index: i, value } if i == index && value.to_bits() == bad.to_bits()),
            "{err}"
        );
        let err = filter
            .update_with(&mut scratch, actions, &noisy)
            .unwrap_err();
        assert!(matches!(err, UpdateError::NonFinite { .. }), "{err}");
    }
    assert_eq!(
        filter.update(actions, &obs[1..]).unwrap_err(),
        UpdateError::Length {
            what: "joint_obs",
            expected: obs.len(),
            got: obs.len() - 1
        }
    );
    assert_eq!(
        filter.update(&actions[1..], obs).unwrap_err(),
        UpdateError::Length {
            what: "joint_action",
            expected: 2,
            got: 1
        }
    );
    assert!(
        bits(&filter) == before,
        "a refused update changed the filter"
    );
    filter.update(actions, obs).unwrap();
}

#[test]
fn profiled_updates_time_each_phase_and_change_nothing() {
    let (model, trajs, first) = bank_inputs(5, 6);
    for beta in [0.5, 0.25, 0.75, 1.0] {
        let config = FilterConfig {
            particles: 200,
            beta,
            ..FilterConfig::default()
        };
        let mut plain = FilterBank::new(model.clone(), config, 5, 2, &first).unwrap();
        let mut profiled = FilterBank::new(model.clone(), config, 5, 2, &first).unwrap();
        profiled.time_phases(true);
        // Episodes may end before the steps asked for.
        let steps = trajs.iter().map(|t| t.actions.len()).min().unwrap();
        assert!(steps >= 3);
        for step in 0..steps {
            let actions: Vec<Action> = trajs.iter().flat_map(|t| t.actions[step].clone()).collect();
            let obs: Vec<f32> = trajs.iter().flat_map(|t| t.obs[step + 1].clone()).collect();
            plain.update(&actions, &obs).unwrap();
            profiled.update(&actions, &obs).unwrap();
        }
        for (a, b) in plain.filters().iter().zip(profiled.filters()) {
            let bits = |f: &ParticleFilter<LbfModel>| -> Vec<u32> {
                f.weights().iter().map(|w| w.to_bits()).collect()
            };
            assert_eq!(bits(a), bits(b), "beta {beta}");
            assert_eq!(a.map_estimate(), b.map_estimate(), "beta {beta}");
        }
        let times = profiled.phase_times();
        assert_eq!(times.updates, 5 * steps as u64, "beta {beta}");
        for phase in Phase::ALL {
            // Without a refill (beta = 1) only motion, logits and blend run.
            let runs = beta < 1.0 || matches!(phase, Phase::MotionLogits | Phase::Blend);
            assert_eq!(times.of(phase) > 0.0, runs, "beta {beta}, {phase:?}");
        }
        assert_eq!(plain.phase_times(), PhaseTimes::default());
        profiled.time_phases(false);
        assert_eq!(profiled.phase_times(), PhaseTimes::default());
    }
}

#[test]
fn timed_bank_updates_account_for_every_filter_and_change_nothing() {
    let (model, trajs, first) = bank_inputs(8, 6);
    let steps = trajs.iter().map(|t| t.actions.len()).min().unwrap();
    let config = FilterConfig {
        particles: 256,
        seed: 4,
        ..FilterConfig::default()
    };
    let mut plain = FilterBank::new(model.clone(), config, 8, 2, &first).unwrap();
    let mut timed = FilterBank::new(model.clone(), config, 8, 2, &first).unwrap();
    let mut single = FilterBank::new(model, config, 8, 1, &first).unwrap();
    assert_eq!(plain.last_timing(), None);
    timed.time_updates(true);
    single.time_updates(true);
    for k in 0..steps {
        let (actions, obs) = bank_step(&trajs, k);
        plain.update(&actions, &obs).unwrap();
        timed.update(&actions, &obs).unwrap();
        single.update(&actions, &obs).unwrap();
        // Each update's own filters, not a running count.
        let t = timed.last_timing().unwrap();
        assert_eq!((t.filters, t.threads), (8, 2), "update {k}");
        assert!(t.busy_s > 0.0 && t.busy_s <= 2.0 * t.wall_s, "{t:?}");
        let workers = t.workers_done_s.unwrap();
        assert!(t.caller_done_s <= t.wall_s && workers <= t.wall_s, "{t:?}");
        assert_eq!(t.caller_last(), t.caller_done_s > workers);
        let s = single.last_timing().unwrap();
        assert_eq!((s.filters, s.threads, s.workers_done_s), (8, 1, None));
        assert!(!s.caller_last() && s.busy_s <= s.wall_s && s.caller_done_s <= s.wall_s);
        assert!(s.overhead_s() >= 0.0, "{s:?}");
    }
    assert_eq!(plain.last_timing(), None);
    for (a, b) in plain.filters().iter().zip(timed.filters()) {
        assert_eq!(a.weights(), b.weights());
        assert_eq!(a.particles().bytes(), b.particles().bytes());
    }
    timed.time_updates(false);
    assert_eq!(timed.last_timing(), None);
}

#[test]
fn an_update_timing_splits_filter_time_from_the_banks_own() {
    // Two threads, 10 filters in 1.8 ms of filter updates over a 1 ms update: 0.18 ms a
    // filter, and 1 - 1.8 / 2 = 0.1 ms of the bank's own per thread.
    let t = UpdateTiming {
        wall_s: 1.0e-3,
        busy_s: 1.8e-3,
        filters: 10,
        threads: 2,
        caller_done_s: 0.95e-3,
        workers_done_s: Some(0.9e-3),
    };
    assert!((t.filter_s() - 0.18e-3).abs() < 1e-12);
    assert!((t.overhead_s() - 0.1e-3).abs() < 1e-12);
    assert!(t.caller_last());
    let worker_last = UpdateTiming {
        workers_done_s: Some(0.97e-3),
        ..t
    };
    assert!(!worker_last.caller_last());
}

#[test]
fn update_and_then_is_update_with_every_filter_visited_once_on_its_thread() {
    let spec = pfmarl::envs::lbf::parse_lbf_id("Foraging-2s-8x8-2p-2f-v3")
        .unwrap()
        .validate()
        .unwrap();
    let model = LbfModel::new(spec.clone()).unwrap();
    let (filters, per) = (9, 24);
    let mut env_obs = vec![0.0f32; filters * per];
    for b in 0..filters {
        LbfEnv::new(spec.clone(), b as u64)
            .joint_vector_observation_into(&mut env_obs[b * per..(b + 1) * per]);
    }
    let config = FilterConfig {
        particles: 300,
        ..FilterConfig::default()
    };
    let mut plain = FilterBank::new(model.clone(), config, filters, 2, &env_obs).unwrap();
    let mut fused = FilterBank::new(model, config, filters, 2, &env_obs).unwrap();
    let actions: Vec<Action> = (0..filters * 2).map(|k| Action::ALL[k % 6]).collect();
    for _ in 0..5 {
        plain.update(&actions, &env_obs).unwrap();
        let mut seen: Vec<Vec<(usize, usize)>> = vec![Vec::new(); 2];
        fused
            .update_and_then(&actions, &env_obs, &mut seen, |s, b, f| {
                s.push((b, f.map_index()))
            })
            .unwrap();
        let mut all: Vec<(usize, usize)> = seen.concat();
        all.sort_unstable();
        assert_eq!(
            all.iter().map(|p| p.0).collect::<Vec<_>>(),
            (0..filters).collect::<Vec<_>>()
        );
        for (b, (p, f)) in plain.filters().iter().zip(fused.filters()).enumerate() {
            assert_eq!(p.weights(), f.weights(), "filter {b}");
            assert_eq!(all[b].1, p.map_index());
        }
    }
    let mut too_few: Vec<()> = vec![()];
    assert!(
        fused
            .update_and_then(&actions, &env_obs, &mut too_few, |_, _, _| ())
            .is_err()
    );
}

#[test]
fn filters_restarted_together_are_those_restarted_one_by_one_on_any_thread_count() {
    let (model, trajs, first) = bank_inputs(6, 12);
    let steps = trajs.iter().map(|t| t.actions.len()).min().unwrap();
    let at = steps / 2;
    let per = first.len() / 6;
    let bits =
        |f: &ParticleFilter<LbfModel>| f.weights().iter().map(|w| w.to_bits()).collect::<Vec<_>>();
    let guided = Variant::Guided(pfmarl::filter::Guided::for_sigma(0.5));
    for variant in [Variant::Paper, guided] {
        let config = FilterConfig {
            particles: 256,
            seed: 5,
            variant,
            ..FilterConfig::default()
        };
        // Filters 1, 4 and 5 start new episodes halfway: one by one on one thread, and
        // together on 1, 2 and 3 threads.
        let restarts = [None, Some(3), None, None, Some(1), Some(7)];
        let mut one_by_one = FilterBank::new(model.clone(), config, 6, 1, &first).unwrap();
        let mut together: Vec<FilterBank<LbfModel>> = [1, 2, 3]
            .iter()
            .map(|&threads| FilterBank::new(model.clone(), config, 6, threads, &first).unwrap())
            .collect();
        for k in 0..steps {
            let (actions, obs) = bank_step(&trajs, k);
            for bank in together.iter_mut().chain([&mut one_by_one]) {
                bank.update(&actions, &obs).unwrap();
            }
            if k == at {
                for (b, episode) in restarts.iter().enumerate() {
                    if let Some(e) = episode {
                        one_by_one
                            .reset_filter(b, *e, &obs[b * per..(b + 1) * per])
                            .unwrap();
                    }
                }
                for bank in &mut together {
                    // Wrong lengths are refused with no filter changed.
                    let before: Vec<_> = bank.filters().iter().map(bits).collect();
                    assert!(matches!(
                        bank.reset_filters(&restarts[..5], &obs),
                        Err(BankError::Length {
                            what: "restarts",
                            ..
                        })
                    ));
                    assert!(matches!(
                        bank.reset_filters(&restarts, &obs[1..]),
                        Err(BankError::Length {
                            what: "first_obs",
                            ..
                        })
                    ));
                    let after: Vec<_> = bank.filters().iter().map(bits).collect();
                    assert_eq!(before, after);
                    bank.reset_filters(&restarts, &obs).unwrap();
                }
                // A restarted filter is a fresh one on stream (episode << 32) | b.
                let obs5 = &obs[5 * per..6 * per];
                let fresh =
                    ParticleFilter::new(model.clone(), config, (7 << 32) | 5, obs5).unwrap();
                assert_eq!(bits(&one_by_one.filters()[5]), bits(&fresh));
                assert_eq!(one_by_one.filters()[5].updates(), 0);
            }
        }
        for bank in &together {
            for (f1, f2) in one_by_one.filters().iter().zip(bank.filters()) {
                assert_eq!(bits(f1), bits(f2), "{variant:?}");
                assert_eq!(f1.particles().bytes(), f2.particles().bytes());
                assert_eq!(f1.updates(), f2.updates());
            }
        }
    }
}

#[test]
fn an_update_except_the_idle_leaves_them_as_they_are_and_updates_the_rest() {
    let (model, trajs, first) = bank_inputs(4, 3);
    let config = FilterConfig {
        particles: 128,
        seed: 2,
        ..FilterConfig::default()
    };
    let [mut some, mut all, fresh] =
        [0, 1, 2].map(|_| FilterBank::new(model.clone(), config, 4, 2, &first).unwrap());
    let (actions, obs) = bank_step(&trajs, 0);
    // `idle` shorter than the bank: the filters past it update.
    some.update_except(&actions, &obs, &[true, false]).unwrap();
    all.update(&actions, &obs).unwrap();
    let bits =
        |f: &ParticleFilter<LbfModel>| f.weights().iter().map(|w| w.to_bits()).collect::<Vec<_>>();
    let (idle, started) = (&some.filters()[0], &fresh.filters()[0]);
    assert_eq!(idle.updates(), 0);
    assert_eq!(bits(idle), bits(started));
    assert_eq!(idle.particles().bytes(), started.particles().bytes());
    for b in 1..4 {
        let (f, g) = (&some.filters()[b], &all.filters()[b]);
        assert_eq!(f.updates(), 1);
        assert_eq!(bits(f), bits(g));
        assert_eq!(f.particles().bytes(), g.particles().bytes());
    }
    assert_ne!(
        all.filters()[0].particles().bytes(),
        started.particles().bytes()
    );
}

#[test]
fn the_guided_variant_gives_identical_banks_on_one_and_two_threads() {
    let (model, trajs, first) = bank_inputs(5, 12);
    let steps = trajs.iter().map(|t| t.actions.len()).min().unwrap();
    // Both refill paths: in place (beta 0.5) and through the second buffer (0.3).
    for beta in [0.5, 0.3] {
        let config = FilterConfig {
            particles: 256,
            beta,
            seed: 4,
            variant: Variant::Guided(pfmarl::filter::Guided::for_sigma(0.5)),
            ..FilterConfig::default()
        };
        let mut banks: Vec<FilterBank<LbfModel>> = [1, 2]
            .iter()
            .map(|&threads| FilterBank::new(model.clone(), config, 5, threads, &first).unwrap())
            .collect();
        for k in 0..steps {
            let (actions, obs) = bank_step(&trajs, k);
            for bank in &mut banks {
                bank.update(&actions, &obs).unwrap();
            }
        }
        let bits = |f: &ParticleFilter<LbfModel>| {
            f.weights().iter().map(|w| w.to_bits()).collect::<Vec<_>>()
        };
        for (f1, f2) in banks[0].filters().iter().zip(banks[1].filters()) {
            assert_eq!(bits(f1), bits(f2), "beta {beta}");
            assert_eq!(
                f1.particles().bytes(),
                f2.particles().bytes(),
                "beta {beta}"
            );
            // The guided weights are normalised to a largest weight of 1.
            assert_eq!(f1.weights()[f1.map_index()], 1.0);
        }
    }
}

#[test]
fn the_copy_census_counts_copies_identical_to_their_source() {
    let (model, trajs, first) = bank_inputs(3, 8);
    let per = first.len() / 3;
    let steps = trajs.iter().map(|t| t.actions.len()).min().unwrap();
    // No mutation: every copy is its source (both refill paths); with the defaults,
    // some copies change.
    let still = MutationRates {
        step: 0.0,
        attribute: 0.0,
        redraw: 0.0,
    };
    for (beta, mutation, all_identical) in [
        (0.5, still, true),
        (0.25, still, true),
        (0.5, MutationRates::default(), false),
        (0.25, MutationRates::default(), false),
    ] {
        let config = FilterConfig {
            particles: 200,
            beta,
            mutation,
            seed: 2,
            ..FilterConfig::default()
        };
        let mut f = ParticleFilter::new(model.clone(), config, 0, &first[..per]).unwrap();
        assert_eq!(f.copy_census(), None);
        f.count_copies(true);
        for k in 0..steps {
            f.update(&trajs[0].actions[k], &trajs[0].obs[k + 1])
                .unwrap();
        }
        let c = f.copy_census().unwrap();
        let refill = (200 - config.kept()) as u64;
        assert_eq!(c.copies, refill * steps as u64, "beta {beta}");
        if all_identical {
            assert_eq!(c.identical, c.copies, "beta {beta}");
        } else {
            // No kind fires on about 28% of copies (0.5 x 0.8 x 0.7), and some tries fail.
            assert!(
                c.identical > 0 && c.identical < c.copies,
                "beta {beta}: {c:?}"
            );
        }
    }
}

/// Past the early updates the guided filter proposes only at an update whose best
/// particle misses the reading by more than `misfit` standard deviations: a threshold
/// above any reading's misfit proposes at no late update (as a share of 0 does), one
/// below every reading's at each (as no threshold does), and the default at some.
#[test]
fn late_updates_propose_only_where_the_best_particle_misses_the_reading() {
    use pfmarl::filter::Guided;
    let (model, trajs, first) = bank_inputs(1, 25);
    let t = &trajs[0];
    // Every update but the first is late, and one that proposes reaches every copy.
    let base = Guided {
        propose_early: 1,
        propose: 1.0,
        ..Guided::for_sigma(0.5)
    };
    let run = |g: Guided| {
        let config = FilterConfig {
            particles: 256,
            seed: 9,
            variant: Variant::Guided(g),
            ..FilterConfig::default()
        };
        let mut f = ParticleFilter::new(model.clone(), config, 0, &first).unwrap();
        for (k, actions) in t.actions.iter().enumerate() {
            f.update(actions, &t.obs[k + 1]).unwrap();
        }
        let bits: Vec<u32> = f.weights().iter().map(|w| w.to_bits()).collect();
        (bits, f.particles().bytes().to_vec())
    };
    let never = run(Guided {
        misfit: Some(1e6),
        ..base
    });
    let no_share = run(Guided {
        misfit: None,
        propose: 0.0,
        ..base
    });
    assert!(
        never == no_share,
        "a misfit no reading reaches proposes late"
    );
    let always = run(Guided {
        misfit: None,
        ..base
    });
    let below = run(Guided {
        misfit: Some(-1e6),
        ..base
    });
    assert!(
        always == below,
        "a misfit every reading passes skips a proposal"
    );
    assert!(always != never);
    let default = run(base);
    assert!(
        default != always && default != never,
        "the default proposes at some updates"
    );
}
