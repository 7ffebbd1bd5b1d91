//! The batched SIMD kernels, lane by lane against the scalar reference path
//! (the exact env's `step` and observation) on random reachable states.

use pfmarl::envs::lbf::guide::{MAX_VIEW, ViewShape, view_into};
use pfmarl::envs::lbf::particles::{LbfColumns, LbfParticle};
use pfmarl::envs::lbf::{
    Action, LbfConfig, LbfEnv, LbfModel, LbfScalarModel, LbfSpec, LbfState, lbf_obs_layout,
};
use pfmarl::filter::{
    FilterConfig, Guided, InitMode, LogitKernel, Model, MutationRates, NoiseModel, ParticleFilter,
    Proposal, Variant,
};
use pfmarl::rng::stream;
use proptest::prelude::*;

fn config_strategy() -> impl Strategy<Value = LbfConfig> {
    (
        3usize..11,
        1usize..6,
        0usize..6,
        0usize..10,
        any::<[bool; 2]>(),
        1u32..3,
    )
        .prop_filter("players < cells", |(s, p, ..)| *p < s * s)
        .prop_map(|(side, players, food, sight, [coop, levels], spread)| {
            let mut c = LbfConfig::new(
                players,
                1,
                1 + spread,
                1,
                None,
                (side, side),
                food,
                sight,
                500,
                coop,
            );
            c.observe_agent_levels = levels;
            c
        })
}

/// Reachable states: resets of many seeds, each walked a few random steps.
fn reachable_states(spec: &LbfSpec, seed: u64, count: usize) -> Vec<LbfState> {
    let mut rng = stream(seed, 99);
    let n = spec.players();
    let mut states = Vec::with_capacity(count);
    let mut env = LbfEnv::new(spec.clone(), seed);
    while states.len() < count {
        if rand_step(&mut rng, 10) == 0 {
            env = LbfEnv::new(spec.clone(), seed.wrapping_add(states.len() as u64));
        }
        let actions: Vec<Action> = (0..n)
            .map(|_| Action::ALL[rand_step(&mut rng, 6)])
            .collect();
        env.step(&actions).unwrap();
        states.push(env.state());
    }
    states
}

fn rand_step(rng: &mut rand_xoshiro::Xoshiro256PlusPlus, k: usize) -> usize {
    pfmarl::rng::uniform_index(rng, k)
}

fn canonical(model: &LbfModel, batch: &<LbfModel as Model>::Batch, i: usize) -> LbfState {
    model.state(batch, i)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]

    #[test]
    fn motion_and_logits_equal_the_scalar_path(
        config in config_strategy(),
        seed in any::<u64>(),
        j in 1usize..70,
        codes in prop::collection::vec(0usize..6, 5),
        sigma in prop::sample::select(vec![0.0f32, 0.3, 1.0]),
    ) {
        check_motion_and_logits(&config, seed, j, &codes, sigma)?;
    }

    #[test]
    fn lane_refill_equals_the_scalar_refill(
        config in config_strategy(),
        seed in any::<u64>(),
        j in 2usize..90,
        rates in (0.0f32..=1.0, 0.0f32..=1.0, 0.0f32..=1.0),
        shape in 0usize..3,
    ) {
        check_refill(&config, seed, j, rates, shape)?;
    }

    #[test]
    fn guided_proposals_keep_particles_reachable(
        config in config_strategy(),
        seed in any::<u64>(),
        sigma in prop::sample::select(vec![0.0f32, 0.5, 2.0]),
        rebuild in prop::sample::select(vec![0.0f32, 0.5, 1.0]),
    ) {
        let spec = config.validate().unwrap();
        let model = LbfModel::new(spec.clone()).unwrap();
        let j = 48;
        let mut rng = stream(seed, 3);
        let mut batch = model.new_batch(j);
        model.sample_prior(&mut batch, &mut rng);
        let env = LbfEnv::new(spec.clone(), seed);
        let len = spec.vector_obs_len();
        let mut clean = vec![0.0; spec.players() * len];
        let mut joint = vec![0.0; spec.players() * len];
        env.joint_vector_observation_into(&mut clean);
        let layout = lbf_obs_layout(&spec);
        let mut sum = vec![0.0; joint.len()];
        for k in 0..30 {
            NoiseModel::gaussian(sigma).apply_joint(&layout, len, &clean, &mut joint, &mut rng);
            for (s, o) in sum.iter_mut().zip(&joint) {
                *s += o;
            }
            // Several proposals in turn, as a start makes them, rebuilds of the whole
            // particle and levels from the readings' mean keep it reachable too.
            let plan = Proposal { rebuild, readings: k + 1, ..Proposal::every_copy(3) };
            model.propose(&mut batch, 0..j, &joint, &sum, plan, &mut rng);
        }
        for i in 0..j {
            prop_assert!(model.is_reachable(&batch.get(i)), "{:?}", model.state(&batch, i));
        }
        // The lane mutation keeps the config's food range alone; the guided step after
        // it, even with no copy proposed, ties the food levels to the agents' again.
        let rates = MutationRates { step: 1.0, attribute: 1.0, redraw: 1.0 };
        let all: Vec<u32> = (0..j as u32).collect();
        let none = Proposal { share: 0.0, ..Proposal::every_copy(1) };
        for _ in 0..10 {
            model.refill(&mut batch, &all, 0, &rates, &mut rng);
            model.propose(&mut batch, 0..j, &joint, &sum, none, &mut rng);
        }
        for i in 0..j {
            prop_assert!(model.is_reachable(&batch.get(i)), "{:?}", model.state(&batch, i));
        }
        model.sample_guided(&mut batch, &joint, 1.0, &mut rng);
        for i in 0..j {
            prop_assert!(model.is_reachable(&batch.get(i)), "{:?}", model.state(&batch, i));
        }
    }

    #[test]
    fn a_proposals_view_of_a_particle_is_the_envs_observation(
        config in config_strategy(),
        seed in any::<u64>(),
    ) {
        let spec = config.validate().unwrap();
        let shape = ViewShape {
            agents: spec.players(),
            foods: spec.max_num_food(),
            levels: spec.config().observe_agent_levels,
        };
        let params = pfmarl::envs::lbf::mutation::MutationParams {
            rows: spec.rows() as i32,
            cols: spec.cols() as i32,
            sight: spec.sight().min(255) as i32,
            agent_levels: (1, 1),
            food_levels: (1, 1),
            food_rule: pfmarl::envs::lbf::mutation::FoodRule::Range,
            thresholds: [0; 3],
            dither: 1.0,
        };
        let len = spec.vector_obs_len();
        let mut env = LbfEnv::new(spec.clone(), 0);
        let (mut want, mut got) = (vec![0.0; len], vec![0.0; MAX_VIEW]);
        for state in reachable_states(&spec, seed, 12) {
            env.set_state(&state).unwrap();
            let p = LbfParticle::from_state(&state);
            for a in 0..spec.players() {
                env.vector_observation_into(a, &mut want);
                view_into(&params, shape, &p, a, &mut got);
                prop_assert_eq!(&got[..len], &want[..], "agent {} of {:?}", a, state);
            }
        }
    }

    #[test]
    fn mutation_and_init_keep_particles_reachable(config in config_strategy(), seed in any::<u64>()) {
        let spec = config.validate().unwrap();
        let model = LbfModel::new(spec.clone()).unwrap();
        let j = 40;
        let mut rng = stream(seed, 0);
        let mut batch = model.new_batch(j);
        model.sample_prior(&mut batch, &mut rng);
        let rates = MutationRates { step: 1.0, attribute: 1.0, redraw: 1.0 };
        let all: Vec<u32> = (0..j as u32).collect();
        for _ in 0..20 {
            model.refill(&mut batch, &all, 0, &rates, &mut rng);
        }
        // Copies onto other slots too.
        let from: Vec<u32> = (0..20).collect();
        model.refill(&mut batch, &from, 20, &rates, &mut rng);
        for i in 0..j {
            prop_assert!(model.is_valid(&batch.get(i)), "{:?}", model.state(&batch, i));
        }
        // Seeded from an observation (noisy, so rounding and clamping are exercised).
        let env = LbfEnv::new(spec.clone(), seed);
        let len = spec.vector_obs_len();
        let mut joint = vec![0.0; spec.players() * len];
        let mut clean = vec![0.0; spec.players() * len];
        env.joint_vector_observation_into(&mut clean);
        NoiseModel::gaussian(0.7).apply_joint(&lbf_obs_layout(&spec), len, &clean, &mut joint, &mut rng);
        model.sample_from_observation(&mut batch, &joint, &mut rng);
        for i in 0..j {
            prop_assert!(model.is_valid(&batch.get(i)), "{:?}", model.state(&batch, i));
        }
    }
}

#[test]
fn full_sight_clean_observation_seeds_the_true_state() {
    for seed in 0..20 {
        let mut c = LbfConfig::new(3, 1, 3, 1, None, (7, 7), 3, 6, 50, false);
        c.observe_agent_levels = true;
        let spec = c.validate().unwrap();
        let model = LbfModel::new(spec.clone()).unwrap();
        let env = LbfEnv::new(spec.clone(), seed);
        let len = spec.vector_obs_len();
        let mut joint = vec![0.0; 3 * len];
        env.joint_vector_observation_into(&mut joint);
        let mut batch = model.new_batch(16);
        model.sample_from_observation(&mut batch, &joint, &mut stream(seed, 3));
        let mut truth = env.state();
        truth.food_spawned = truth.food.iter().map(|f| f.level).sum();
        for i in 0..16 {
            assert_eq!(model.state(&batch, i), truth, "seed {seed} particle {i}");
        }
    }
}

/// The lane refill (on `i8` or `i16` lanes, as the config allows) against the scalar
/// one: in place, onto a whole prefix's copies, or from scattered sources (`shape` 0-2).
fn check_refill(
    config: &LbfConfig,
    seed: u64,
    j: usize,
    rates: (f32, f32, f32),
    shape: usize,
) -> Result<(), TestCaseError> {
    let spec = config.validate().unwrap();
    let simd = LbfModel::new(spec.clone()).unwrap();
    let scalar = LbfScalarModel::new(spec.clone()).unwrap();
    let states = reachable_states(&spec, seed, j);
    let mut a = simd.new_batch(j);
    for (i, s) in states.iter().enumerate() {
        a.set(i, &LbfParticle::from_state(s));
    }
    let mut b = a.clone();
    // Rates near 1 too, so every kind fires often.
    let rates = MutationRates {
        step: rates.0,
        attribute: rates.1,
        redraw: rates.2,
    };
    let half = j / 2;
    let (from, at): (Vec<u32>, usize) = match shape {
        0 => ((0..j as u32).collect(), 0),
        1 => ((0..half as u32).collect(), half),
        _ => (
            (0..j - half)
                .map(|t| (half - 1 - t % half) as u32)
                .collect(),
            half,
        ),
    };
    for round in 0..3u64 {
        let (mut ra, mut rb) = (stream(seed, round), stream(seed, round));
        simd.refill(&mut a, &from, at, &rates, &mut ra);
        scalar.refill(&mut b, &from, at, &rates, &mut rb);
        for i in 0..j {
            prop_assert_eq!(a.get(i), b.get(i), "round {} particle {}", round, i);
        }
    }
    for i in 0..j {
        prop_assert!(simd.is_valid(&a.get(i)), "{:?}", simd.state(&a, i));
    }
    Ok(())
}

#[test]
fn the_16_lane_refill_of_large_grids_and_levels_equals_the_scalar_refill() {
    // Beyond 127 the values no longer fit i8 lanes: a 130-row grid, 140 columns, and a
    // level range up to 200 take the i16 path. Rates 1 and 0.6 so every kind fires.
    let mut tall = LbfConfig::new(3, 1, 3, 1, None, (130, 9), 3, 4, 500, false);
    tall.observe_agent_levels = true;
    let wide_grid = LbfConfig::new(2, 1, 2, 1, None, (9, 140), 2, 200, 500, false);
    let levels = LbfConfig::new(1, 150, 200, 1, None, (8, 8), 2, 2, 500, false);
    for config in [tall, wide_grid, levels] {
        for seed in 0..6 {
            for (rates, shape) in [
                ((1.0, 1.0, 1.0), 0),
                ((0.6, 0.6, 0.6), 1),
                ((1.0, 0.5, 1.0), 2),
            ] {
                check_refill(&config, seed, 45, rates, shape).unwrap();
            }
        }
    }
}

/// The batched motion and logits (on `i8` or `i16` lanes, as the config allows) against
/// the scalar path, lane by lane and bit for bit.
fn check_motion_and_logits(
    config: &LbfConfig,
    seed: u64,
    j: usize,
    codes: &[usize],
    sigma: f32,
) -> Result<(), TestCaseError> {
    let spec = config.validate().unwrap();
    let simd = LbfModel::new(spec.clone()).unwrap();
    let scalar = LbfScalarModel::new(spec.clone()).unwrap();
    let n = spec.players();
    let states = reachable_states(&spec, seed, j);
    let mut a = simd.new_batch(j);
    for (i, s) in states.iter().enumerate() {
        a.set(i, &LbfParticle::from_state(s));
    }
    let mut b = a.clone();
    let mut fused = a.clone();
    let actions: Vec<Action> = codes[..n].iter().map(|&c| Action::ALL[c]).collect();
    simd.motion(&mut a, &actions);
    scalar.motion(&mut b, &actions);
    for i in 0..j {
        prop_assert_eq!(
            canonical(&simd, &a, i),
            canonical(&simd, &b, i),
            "lane {} of {}",
            i,
            j
        );
    }
    // A joint observation: the clean one of some state, with noise.
    let mut obs_env = LbfEnv::new(spec.clone(), seed ^ 1);
    obs_env.set_state(&states[j / 2]).unwrap();
    let len = spec.vector_obs_len();
    let mut joint = vec![0.0; n * len];
    let mut rng = stream(seed, 5);
    let mut clean = vec![0.0; n * len];
    obs_env.joint_vector_observation_into(&mut clean);
    NoiseModel::gaussian(sigma).apply_joint(
        &lbf_obs_layout(&spec),
        len,
        &clean,
        &mut joint,
        &mut rng,
    );
    let (mut la, mut lb) = (vec![0.0f32; j], vec![0.0f32; j]);
    simd.logits(&a, &joint, &mut la);
    scalar.logits(&b, &joint, &mut lb);
    for i in 0..j {
        prop_assert_eq!(
            la[i].to_bits(),
            lb[i].to_bits(),
            "lane {}: {} vs {}",
            i,
            la[i],
            lb[i]
        );
    }
    // The fused pass (what a filter update runs) against the two kernels in turn:
    // the same bytes, padding lanes included, and the same logit bits.
    let mut lf = vec![0.0f32; j];
    simd.motion_logits(&mut fused, &actions, &joint, &mut lf);
    prop_assert!(fused.bytes() == a.bytes(), "fused motion differs");
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    prop_assert_eq!(bits(&lf), bits(&la));
    // The guided variant's kernel, -sum_j d_j^2: lanes, fused pass and scalar path agree.
    let neg = LogitKernel::NegSquaredDistance;
    let (mut ga, mut gb, mut gf) = (vec![0.0f32; j], vec![0.0f32; j], vec![0.0f32; j]);
    simd.logits_with(neg, &a, &joint, &mut ga, &mut ());
    scalar.logits_with(neg, &b, &joint, &mut gb, &mut ());
    let mut fused2 = fused.clone();
    simd.motion_logits_with(
        neg,
        &mut fused2,
        &[Action::None; 8][..n],
        &joint,
        &mut gf,
        &mut (),
    );
    simd.logits_with(neg, &fused2, &joint, &mut lf, &mut ());
    prop_assert_eq!(bits(&ga), bits(&gb));
    prop_assert_eq!(bits(&gf), bits(&lf));
    prop_assert!(ga.iter().all(|&x| x <= 0.0));
    // The copies' logits (slots `from..`) are the whole batch's there.
    for from in [0, j / 3, j - 1] {
        let mut part = vec![f32::NAN; j];
        simd.logits_from_with(neg, &a, from, &joint, &mut part, &mut ());
        prop_assert_eq!(bits(&part[from..]), bits(&ga[from..]), "from {}", from);
    }
    // The listed particles' logits (a proposal's every k-th copy, a short last group, a
    // particle listed in lanes of its own) are the whole batch's there.
    for (start, step) in [(0, 1), (1, 3), (j / 2, 7), (j - 1, 1)] {
        let list: Vec<u32> = (start..j).step_by(step).map(|i| i as u32).collect();
        let mut part = vec![f32::NAN; j];
        simd.logits_listed_with(neg, &a, &list, &joint, &mut part, &mut ());
        for &i in &list {
            let i = i as usize;
            prop_assert_eq!(part[i].to_bits(), ga[i].to_bits(), "listed {}", i);
        }
        let unlisted = (0..j).filter(|i| !list.contains(&(*i as u32)));
        prop_assert!(
            unlisted.into_iter().all(|i| part[i].is_nan()),
            "an unlisted logit written"
        );
    }
    Ok(())
}

#[test]
fn motion_and_logits_at_the_edges_of_the_lane_ranges_equal_the_scalar_path() {
    // Beyond 127 the values no longer fit i8 lanes: the first three configs and the
    // last take the i16 path.
    let mut tall = LbfConfig::new(3, 1, 3, 1, None, (130, 9), 3, 4, 500, false);
    tall.observe_agent_levels = true;
    let wide_grid = LbfConfig::new(2, 1, 2, 1, None, (9, 140), 2, 200, 500, false);
    let levels = LbfConfig::new(1, 150, 200, 1, None, (8, 8), 2, 2, 500, false);
    // And one that stays on i8 lanes with levels up to 120: three loaders sum to more
    // than 127, so the loading group's sum must saturate, not wrap.
    let heavy = LbfConfig::new(
        3,
        90,
        120,
        100,
        Some(120u32.into()),
        (5, 5),
        2,
        2,
        500,
        true,
    );
    // A tall grid seen through a sight of 2 with small levels: the i16 lanes' table path.
    let mut tall_near = LbfConfig::new(2, 1, 2, 1, None, (130, 7), 2, 2, 500, false);
    tall_near.observe_agent_levels = true;
    for config in [tall, wide_grid, levels, heavy, tall_near] {
        for seed in 0..8 {
            let codes: Vec<usize> = (0..5).map(|k| (seed as usize + 2 * k) % 6).collect();
            check_motion_and_logits(&config, seed, 69, &codes, 0.3).unwrap();
            // Everyone loads: groups of two and three loaders.
            check_motion_and_logits(&config, seed, 69, &[5; 5], 0.3).unwrap();
        }
    }
}

#[test]
fn whole_updates_of_the_simd_and_scalar_filters_agree_particle_for_particle() {
    // Motion, logits, weights, selection, compaction (by mask on the SIMD model, by index
    // list on the scalar one) and refill, end to end: the same particles in the same
    // slots, byte for byte, with bit-equal weights after every update. J = 300 leaves partial lane
    // groups and chunks; beta 0.25 takes the second buffer, 0.75 the best-of-kept path;
    // the 130-row grid the i16 lanes.
    let small = LbfConfig::new(2, 1, 2, 1, None, (8, 8), 2, 2, 50, false);
    let tall = LbfConfig::new(2, 1, 2, 1, None, (130, 7), 2, 2, 50, false);
    let guided = Variant::Guided(Guided::for_sigma(0.5));
    // Proposing at every late update, whatever the misfit: the listed path every time.
    let always = Variant::Guided(Guided {
        misfit: None,
        ..Guided::for_sigma(0.5)
    });
    for (config, beta, variant) in [
        (small.clone(), 0.5, Variant::Paper),
        (small.clone(), 0.25, Variant::Paper),
        (tall.clone(), 0.75, Variant::Paper),
        (tall.clone(), 0.5, Variant::Paper),
        (small.clone(), 0.5, guided),
        (small.clone(), 0.5, always),
        (small, 0.25, always),
        (tall.clone(), 0.75, guided),
        (tall, 0.75, always),
    ] {
        let spec = config.validate().unwrap();
        let simd = LbfModel::new(spec.clone()).unwrap();
        let scalar = LbfScalarModel::new(spec.clone()).unwrap();
        let mut env = LbfEnv::new(spec.clone(), 3);
        let len = spec.vector_obs_len();
        let n = spec.players();
        let mut clean = vec![0.0; n * len];
        let mut obs = vec![0.0; n * len];
        let mut rng = stream(11, 0);
        env.joint_vector_observation_into(&mut clean);
        let noise = NoiseModel::gaussian(0.5);
        noise.apply_joint(&lbf_obs_layout(&spec), len, &clean, &mut obs, &mut rng);
        let config = FilterConfig {
            particles: 300,
            beta,
            init: InitMode::Observation,
            seed: 5,
            variant,
            ..FilterConfig::default()
        };
        let mut a = ParticleFilter::new(simd.clone(), config, 0, &obs).unwrap();
        let mut b = ParticleFilter::new(scalar, config, 0, &obs).unwrap();
        // Past the guided filter's first 16 updates, its proposals reach only some
        // copies, and only those are weighed at once (the listed logits).
        for step in 0..20 {
            let actions: Vec<Action> = (0..n).map(|k| Action::ALL[(step + 2 * k) % 6]).collect();
            env.step(&actions).unwrap();
            env.joint_vector_observation_into(&mut clean);
            noise.apply_joint(&lbf_obs_layout(&spec), len, &clean, &mut obs, &mut rng);
            a.update(&actions, &obs).unwrap();
            b.update(&actions, &obs).unwrap();
            for i in 0..300 {
                assert_eq!(
                    a.particles().get(i),
                    b.particles().get(i),
                    "beta {beta} step {step} slot {i}"
                );
                assert_eq!(
                    a.weights()[i].to_bits(),
                    b.weights()[i].to_bits(),
                    "weight {i}"
                );
            }
        }
    }
}

/// With a noise-free observation, a proposal only ever sets an entry to the truth's
/// reading: copies of the truth with one visible food's level off come back to the
/// truth, and copies shifted one column from it near the left edge come to states
/// whose every view is the truth's.
#[test]
fn guided_proposals_on_a_clean_observation_lead_back_to_the_truth() {
    let (spec, model) = reference_model();
    let len = spec.vector_obs_len();
    let same = |a: &LbfState, b: &LbfState| {
        a.positions == b.positions && a.levels == b.levels && a.food == b.food
    };
    let mut tried = 0;
    for seed in 0..500u64 {
        let env = LbfEnv::new(spec.clone(), seed);
        let truth = env.state();
        let base = LbfParticle::from_state(&truth);
        let seen = (0..2).find(|&f| {
            base.fl[f] > 0
                && (i32::from(base.fr[f]) - i32::from(base.ar[0])).abs() <= 2
                && (i32::from(base.fc[f]) - i32::from(base.ac[0])).abs() <= 2
        });
        let (Some(f), true) = (seen, truth.positions.iter().any(|p| p.col < 2)) else {
            continue;
        };
        let mut level_off = base;
        level_off.fl[f] = if base.fl[f] > 1 {
            base.fl[f] - 1
        } else {
            base.fl[f] + 1
        };
        let mut shifted = base;
        for k in 0..2 {
            shifted.ac[k] += 1;
            shifted.fc[k] += 1;
        }
        if !model.is_valid(&level_off) || !model.is_valid(&shifted) {
            continue;
        }
        tried += 1;
        let mut clean = vec![0.0; 2 * len];
        env.joint_vector_observation_into(&mut clean);
        let mut batch = model.new_batch(64);
        for i in 0..64 {
            batch.set(i, if i % 2 == 0 { &level_off } else { &shifted });
        }
        let mut rng = stream(seed, 9);
        for _ in 0..300 {
            model.propose(
                &mut batch,
                0..64,
                &clean,
                &clean,
                Proposal::every_copy(1),
                &mut rng,
            );
        }
        let mut view = LbfEnv::new(spec.clone(), 0);
        let mut seen = vec![0.0; 2 * len];
        for i in 0..64 {
            let got = model.state(&batch, i);
            // The level is in view: back to the truth exactly. A shifted copy may stay
            // shifted where no view pins it, but every view agrees with the truth's.
            if i % 2 == 0 {
                assert!(
                    same(&got, &truth),
                    "seed {seed} slot {i}: {got:?} vs {truth:?}"
                );
            }
            view.set_state(&got).unwrap();
            view.joint_vector_observation_into(&mut seen);
            assert_eq!(seen, clean, "seed {seed} slot {i}: {got:?} vs {truth:?}");
        }
        if tried == 5 {
            return;
        }
    }
    panic!("only {tried} seeds had the case");
}

/// The guided start places an agent that another agent sees where that agent sees it;
/// the paper's start draws each agent's unpinned coordinates on their own. On clean
/// observations in which agent 0 sees agent 1, the share of particles with agent 1 at
/// its true offset from agent 0: every in-grid placement is exact (the view's reading
/// is an integer, so its stochastic rounding keeps it), so the guided share is the
/// share of placements inside the grid, far above the paper start's chance agreement.
#[test]
fn guided_start_places_a_seen_agent_where_the_other_sees_it() {
    let (spec, model) = reference_model();
    let len = spec.vector_obs_len();
    let mut joint = vec![0.0; 2 * len];
    let (mut starts, mut guided, mut paper, mut total) = (0, 0usize, 0usize, 0usize);
    let j = 512;
    for seed in 0..200 {
        let env = LbfEnv::new(spec.clone(), seed);
        let truth = env.state();
        let (a, b) = (truth.positions[0], truth.positions[1]);
        if a.row.abs_diff(b.row) > 2 || a.col.abs_diff(b.col) > 2 {
            continue; // agent 0 does not see agent 1
        }
        starts += 1;
        env.joint_vector_observation_into(&mut joint);
        let offset = |p: &LbfParticle| {
            (
                i32::from(p.ar[1]) - i32::from(p.ar[0]),
                i32::from(p.ac[1]) - i32::from(p.ac[0]),
            )
        };
        let want = (b.row as i32 - a.row as i32, b.col as i32 - a.col as i32);
        for (batch, count) in both_starts(&model, &joint, seed, j)
            .iter()
            .zip([&mut guided, &mut paper])
        {
            *count += (0..j).filter(|&i| offset(&batch.get(i)) == want).count();
        }
        total += j;
    }
    assert!(
        starts >= 20,
        "only {starts} seeds where agent 0 sees agent 1"
    );
    let (guided, paper) = (guided as f64 / total as f64, paper as f64 / total as f64);
    assert!(
        guided >= 0.5,
        "guided start: {guided:.3} at the true offset"
    );
    assert!(paper <= 0.25, "paper start: {paper:.3} at the true offset");
    eprintln!("{starts} starts: guided {guided:.3}, paper {paper:.3}");
}

/// `j` particles from the guided start and from the paper's, on one stream.
fn both_starts(model: &LbfModel, joint: &[f32], seed: u64, j: usize) -> [LbfColumns; 2] {
    [true, false].map(|guide| {
        let mut batch = model.new_batch(j);
        let mut rng = stream(seed, 7);
        if guide {
            model.sample_guided(&mut batch, joint, 1.0, &mut rng);
        } else {
            model.sample_from_observation(&mut batch, joint, &mut rng);
        }
        batch
    })
}

/// The reference workload's spec and its model.
fn reference_model() -> (LbfSpec, LbfModel) {
    let spec = pfmarl::envs::lbf::parse_lbf_id("Foraging-2s-8x8-2p-2f-v3")
        .unwrap()
        .validate()
        .unwrap();
    let model = LbfModel::new(spec.clone()).unwrap();
    (spec, model)
}

/// The clean joint observation of particle `truth`.
fn clean_joint_observation(spec: &LbfSpec, model: &LbfModel, truth: &LbfParticle) -> Vec<f32> {
    let mut one = model.new_batch(1);
    one.set(0, truth);
    let mut view = LbfEnv::new(spec.clone(), 0);
    view.set_state(&model.state(&one, 0)).unwrap();
    let mut clean = vec![0.0; spec.players() * spec.vector_obs_len()];
    view.joint_vector_observation_into(&mut clean);
    clean
}

/// How many particles of `batch` are `truth` (cells, levels and food).
fn copies_at(model: &LbfModel, batch: &LbfColumns, truth: &LbfParticle) -> usize {
    let mut one = model.new_batch(1);
    one.set(0, truth);
    let want = model.state(&one, 0);
    (0..batch.len())
        .filter(|&i| {
            let got = model.state(batch, i);
            (&got.positions, &got.levels, &got.food) == (&want.positions, &want.levels, &want.food)
        })
        .count()
}

/// A food a view shows on the grid's border, where none spawns, says the particle's
/// frame is off (views away from the top and left edges show relative positions only).
/// The truth has agent 0 at (3, 4) seeing food at (1, 3) and (5, 6); the particle is
/// the truth one row up, with the first food out of every view, so its views differ
/// only there, and placing that food where agent 0 reads it, row 0, breaks the spawn
/// rule. Clean proposals bring copies to the truth exactly: the whole frame moves down
/// a row with the food, which no agent's own view sees.
#[test]
fn a_food_read_on_the_border_moves_the_particles_frame() {
    let (spec, model) = reference_model();
    let mut truth = LbfParticle::default();
    (truth.ar[0], truth.ac[0], truth.al[0]) = (3, 4, 2);
    (truth.ar[1], truth.ac[1], truth.al[1]) = (6, 1, 1);
    (truth.fr[0], truth.fc[0], truth.fl[0]) = (1, 3, 1);
    (truth.fr[1], truth.fc[1], truth.fl[1]) = (5, 6, 2);
    let mut off = truth;
    for k in 0..2 {
        off.ar[k] -= 1;
    }
    off.fr[1] -= 1;
    (off.fr[0], off.fc[0]) = (6, 5);
    assert!(model.is_valid(&truth) && model.is_valid(&off));
    let j = 64;
    let clean = clean_joint_observation(&spec, &model, &truth);
    let mut batch = model.new_batch(j);
    for i in 0..j {
        batch.set(i, &off);
    }
    let mut rng = stream(11, 9);
    for _ in 0..300 {
        model.propose(
            &mut batch,
            0..j,
            &clean,
            &clean,
            Proposal::every_copy(1),
            &mut rng,
        );
    }
    let exact = copies_at(&model, &batch, &truth);
    assert!(exact >= j / 2, "{exact} of {j} copies reached the truth");
}

/// A rebuild moves every entity a view ties together at once. The truth has agent 0
/// at (1, 1) seeing agent 1 at (2, 3) and food at (1, 3) and (3, 1); the particle has
/// the whole cluster one row down and agent 1's and a food's levels off, five entries
/// wrong in agent 0's view alone. One rebuild on a clean observation gives the truth
/// in every copy; one single-entry proposal, which fixes one entry, in none.
#[test]
fn one_rebuild_repairs_a_displaced_cluster_that_one_proposal_cannot() {
    let (spec, model) = reference_model();
    let mut truth = LbfParticle::default();
    (truth.ar[0], truth.ac[0], truth.al[0]) = (1, 1, 2);
    (truth.ar[1], truth.ac[1], truth.al[1]) = (2, 3, 1);
    (truth.fr[0], truth.fc[0], truth.fl[0]) = (1, 3, 1);
    (truth.fr[1], truth.fc[1], truth.fl[1]) = (3, 1, 2);
    let mut off = truth;
    for k in 0..2 {
        off.ar[k] += 1;
        off.fr[k] += 1;
    }
    off.al[1] = 2;
    off.fl[0] = 2;
    assert!(model.is_valid(&truth) && model.is_valid(&off));
    let j = 64;
    let clean = clean_joint_observation(&spec, &model, &truth);
    let exact_after = |plan: Proposal, seed: u64| {
        let mut batch = model.new_batch(j);
        for i in 0..j {
            batch.set(i, &off);
        }
        model.propose(&mut batch, 0..j, &clean, &clean, plan, &mut stream(seed, 9));
        copies_at(&model, &batch, &truth)
    };
    let rebuild = Proposal {
        rebuild: 1.0,
        ..Proposal::every_copy(1)
    };
    for seed in 0..4 {
        assert_eq!(exact_after(rebuild, seed), j, "seed {seed}");
        assert_eq!(exact_after(Proposal::every_copy(1), seed), 0, "seed {seed}");
    }
}

/// A proposed copy takes each agent's level as its own readings' mean, rounded into
/// the config's range (levels 1 to 2 on the reference workload): three readings of
/// agent 0's level summing to 6.6 (mean 2.2) and of agent 1's to 0.3 (mean 0.1) give
/// levels 2 and 1 in every copy, whatever the copy held and the last reading says.
#[test]
fn proposed_copies_take_the_levels_their_readings_average_to() {
    let (spec, model) = reference_model();
    let len = spec.vector_obs_len();
    let env = LbfEnv::new(spec.clone(), 3);
    let mut clean = vec![0.0; 2 * len];
    env.joint_vector_observation_into(&mut clean);
    let level = |a: usize| a * len + 3 * 2 + 2;
    let mut sum: Vec<f32> = clean.iter().map(|o| 3.0 * o).collect();
    (sum[level(0)], sum[level(1)]) = (6.6, 0.3);
    // The last reading says otherwise.
    (clean[level(0)], clean[level(1)]) = (1.0, 2.0);
    let j = 32;
    let mut batch = model.new_batch(j);
    model.sample_prior(&mut batch, &mut stream(5, 1));
    let plan = Proposal {
        readings: 3,
        rebuild: 0.5,
        ..Proposal::every_copy(2)
    };
    model.propose(&mut batch, 0..j, &clean, &sum, plan, &mut stream(5, 2));
    for i in 0..j {
        let got = model.state(&batch, i);
        assert_eq!(got.levels, [2, 1], "copy {i}");
        assert!(model.is_valid(&batch.get(i)));
    }
}

/// The guided start keeps every food the episode spawned: a prior food that lands in
/// an agent's view is drawn again out of every view instead of dropped, so each
/// particle holds as many live foods as the truth (the paper's start, kept as it is,
/// drops them). Clean first observations on the reference workload.
#[test]
fn guided_start_keeps_every_food_the_episode_spawned() {
    let (spec, model) = reference_model();
    let len = spec.vector_obs_len();
    let mut joint = vec![0.0; 2 * len];
    let j = 256;
    let (mut guided, mut paper, mut total) = (0usize, 0usize, 0usize);
    for seed in 0..100 {
        let env = LbfEnv::new(spec.clone(), seed);
        let foods = env.state().food.len();
        env.joint_vector_observation_into(&mut joint);
        for (batch, count) in both_starts(&model, &joint, seed, j)
            .iter()
            .zip([&mut guided, &mut paper])
        {
            *count += (0..j)
                .filter(|&i| model.state(batch, i).food.len() == foods)
                .count();
        }
        total += j;
    }
    let (guided, paper) = (guided as f64 / total as f64, paper as f64 / total as f64);
    eprintln!("particles with every food: guided {guided:.4}, paper {paper:.4}");
    assert!(guided >= 0.99, "guided start: {guided:.4} keep every food");
    assert!(paper < guided, "paper start: {paper:.4}");
}
