//! The RWARE batched kernels lane by lane against the scalar reference path
//! (the exact env's step and FLATTENED observation), on dense random states;
//! mutation validity; determinism over threads (no allocation: tests/alloc_free.rs).

use pfmarl::envs::rware::particles::RwareParticle;
use pfmarl::envs::rware::{
    Action, RewardType, RwareCommand, RwareConfig, RwareEnv, RwareModel, RwareScalarModel,
    RwareSpec, RwareState,
};
use pfmarl::filter::{
    FilterBank, FilterConfig, LogitKernel, Model, MutationRates, NoiseModel, ObsLayout,
    ParticleFilter, Proposal, copy_from_firsts, list_firsts,
};
use pfmarl::rng::{stream, uniform_index};
use proptest::prelude::*;

fn config_strategy() -> impl Strategy<Value = RwareConfig> {
    (
        prop_oneof![
            Just((3usize, 1usize)),
            Just((3, 2)),
            Just((1, 2)),
            Just((7, 1))
        ],
        3usize..9,
        1usize..9,
        1usize..5,
        0usize..3,
        // Sensor ranges 1 and 2 (the kernels compiled for them) and ranges whose window
        // rows are wider than a 32-bit word (the kernel for any range).
        prop_oneof![4 => 1usize..3, 1 => 15usize..19],
        0usize..3,
        any::<bool>(),
    )
        .prop_map(|((cols, rows), height, n, q, bits, r, reward, norm)| {
            let reward = [
                RewardType::Global,
                RewardType::Individual,
                RewardType::TwoStage,
            ][reward];
            let mut c =
                RwareConfig::new(cols, height, rows, n, bits, r, q, None, Some(500), reward);
            let shelves = 2 * height * cols * rows - 2 * height;
            c.request_queue_size = q.min(shelves.saturating_sub(1));
            c.normalised_coordinates = norm;
            c
        })
}

/// Dense states: agents packed around a random cell, some loaded under shelves,
/// some walked a few random steps (so carried shelves leave their homes).
fn dense_states(spec: &RwareSpec, seed: u64, count: usize) -> Vec<RwareState> {
    let mut rng = stream(seed, 5);
    let (w, h) = (spec.layout.width, spec.layout.height);
    let mut out = Vec::with_capacity(count);
    while out.len() < count {
        let mut env = RwareEnv::new(spec.clone(), seed + out.len() as u64);
        let mut state = env.state();
        let (cx, cy) = (uniform_index(&mut rng, w), uniform_index(&mut rng, h));
        let mut used: Vec<(usize, usize)> = Vec::new();
        for a in 0..state.agents.len() {
            let mut cell = (
                (cx + uniform_index(&mut rng, 3)).min(w - 1),
                (cy + uniform_index(&mut rng, 3)).min(h - 1),
            );
            while used.contains(&cell) {
                cell = (
                    (cell.0 + 1) % w,
                    if cell.0 + 1 == w {
                        (cell.1 + 1) % h
                    } else {
                        cell.1
                    },
                );
            }
            used.push(cell);
            state.agents[a].x = cell.0;
            state.agents[a].y = cell.1;
            let shelf = state.shelves.iter().position(|s| (s.x, s.y) == cell);
            state.agents[a].carrying = if uniform_index(&mut rng, 2) == 0 {
                shelf.map(|s| s + 1)
            } else {
                None
            };
        }
        env.set_state(&state).unwrap();
        for _ in 0..uniform_index(&mut rng, 6) {
            let acts: Vec<Action> = (0..state.agents.len())
                .map(|_| Action::ALL[uniform_index(&mut rng, 5)])
                .collect();
            env.step(&acts).unwrap();
        }
        out.push(env.state());
    }
    out
}

fn batch_of(
    model: &RwareModel,
    states: &[RwareState],
    seed: u64,
) -> pfmarl::envs::rware::particles::RwareColumns {
    let mut batch = model.new_batch(states.len());
    let mut rng = stream(seed, 11);
    for (i, s) in states.iter().enumerate() {
        let p = RwareParticle::from_state(
            s,
            &model.shape(),
            model.spec().layout.width,
            rand_u64(&mut rng),
        );
        batch.set(i, &p);
    }
    batch
}

fn rand_u64(rng: &mut rand_xoshiro::Xoshiro256PlusPlus) -> u64 {
    use rand_xoshiro::rand_core::Rng;
    rng.next_u64()
}

fn commands(spec: &RwareSpec, rng: &mut rand_xoshiro::Xoshiro256PlusPlus) -> Vec<RwareCommand> {
    (0..spec.config.n_agents)
        .map(|_| {
            // FORWARD-heavy, so that trains, swaps and contests happen.
            let k = uniform_index(rng, 8);
            RwareCommand {
                action: if k >= 5 {
                    Action::Forward
                } else {
                    Action::ALL[k]
                },
                message: rand_u64(rng),
            }
        })
        .collect()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 120, ..ProptestConfig::default() })]

    /// Motion and logits equal the exact env lane by lane (motion exactly, logits bit for bit).
    #[test]
    fn kernels_equal_the_scalar_path(config in config_strategy(), seed in 0u64..1_000_000, lanes in 1usize..41) {
        let spec = config.build().unwrap();
        let model = RwareModel::new(spec.clone()).unwrap();
        let scalar = RwareScalarModel::new(spec.clone()).unwrap();
        let states = dense_states(&spec, seed, lanes);
        let mut fast = batch_of(&model, &states, seed);
        let mut slow = batch_of(&model, &states, seed);
        let mut rng = stream(seed, 3);
        let n = spec.config.n_agents;
        let len = spec.obs_len();
        let mut obs = vec![0.0f32; n * len];
        let noise = NoiseModel::gaussian(0.4);
        for _ in 0..6 {
            let cmds = commands(&spec, &mut rng);
            model.motion(&mut fast, &cmds);
            scalar.motion(&mut slow, &cmds);
            for i in 0..lanes {
                prop_assert_eq!(fast.get(i), slow.get(i), "lane {}", i);
                prop_assert!(model.is_valid(&fast.get(i)), "lane {} invalid", i);
            }
            // A noisy observation of some lane's exact state.
            let mut env = RwareEnv::new(spec.clone(), 0);
            env.set_state(&model.state(&fast, uniform_index(&mut rng, lanes))).unwrap();
            let mut clean = vec![0.0f32; n * len];
            env.joint_observation_into(&mut clean);
            noise.apply_joint(&ObsLayout::default(), len, &clean, &mut obs, &mut rng);
            let (mut lf, mut ls) = (vec![0.0f32; lanes], vec![0.0f32; lanes]);
            model.logits(&fast, &obs, &mut lf);
            scalar.logits(&slow, &obs, &mut ls);
            for i in 0..lanes {
                prop_assert_eq!(lf[i].to_bits(), ls[i].to_bits(), "lane {}: {} vs {}", i, lf[i], ls[i]);
            }
            // The guided copies' logits, slots `from..` only, are the whole batch's there.
            let neg = LogitKernel::NegSquaredDistance;
            let mut whole = vec![0.0f32; lanes];
            let mut scratch = model.new_scratch();
            model.logits_with(neg, &fast, &obs, &mut whole, &mut scratch);
            let from = uniform_index(&mut rng, lanes);
            let mut part = vec![f32::NAN; lanes];
            model.logits_from_with(neg, &fast, from, &obs, &mut part, &mut scratch);
            for i in from..lanes {
                prop_assert_eq!(part[i].to_bits(), whole[i].to_bits(), "from {} lane {}", from, i);
            }
        }
    }

    /// Loaded robots stepping onto (or standing on) a goal: the batched motion equals
    /// the exact step lane by lane, deliveries of requested shelves (their queue slots
    /// redrawn from the particle's stream) and carried unrequested ones alike.
    #[test]
    fn deliveries_in_the_batched_motion_equal_the_scalar_step(config in config_strategy(), seed in 0u64..1_000_000) {
        let spec = config.build().unwrap();
        let model = RwareModel::new(spec.clone()).unwrap();
        let scalar = RwareScalarModel::new(spec.clone()).unwrap();
        let goals = spec.layout.goals.clone();
        let mut rng = stream(seed, 21);
        let mut states = Vec::new();
        for (k, mut state) in dense_states(&spec, seed, 24).into_iter().enumerate() {
            // Robot 0 on a goal or the cell above it, heading down onto it.
            let goal = goals[uniform_index(&mut rng, goals.len())];
            let cell = if k % 3 == 0 || goal.y == 0 { goal } else { pfmarl::envs::rware::Cell { x: goal.x, y: goal.y - 1 } };
            if state.agents[1..].iter().any(|a| (a.x, a.y) == (cell.x, cell.y) || (a.x, a.y) == (goal.x, goal.y)) {
                continue;
            }
            // Carrying a requested shelf on every other lane, else an unrequested one.
            let want_requested = k % 2 == 0;
            let shelves = state.shelves.len();
            let Some(s) = (1..=shelves)
                .map(|t| 1 + (t + k) % shelves)
                .find(|s| state.request_queue.contains(s) == want_requested
                    && !state.shelves.iter().any(|c| (c.x, c.y) == (cell.x, cell.y)))
            else {
                continue;
            };
            for a in &mut state.agents[1..] {
                if a.carrying == Some(s) {
                    a.carrying = None;
                }
            }
            let a0 = &mut state.agents[0];
            (a0.x, a0.y, a0.dir, a0.carrying) = (cell.x, cell.y, pfmarl::envs::rware::Direction::Down, Some(s));
            state.shelves[s - 1] = cell;
            if RwareEnv::new(spec.clone(), 0).set_state(&state).is_ok() {
                states.push(state);
            }
        }
        prop_assume!(!states.is_empty());
        let lanes = states.len();
        let mut fast = batch_of(&model, &states, seed);
        let mut slow = batch_of(&model, &states, seed);
        let mut cmds = commands(&spec, &mut rng);
        cmds[0].action = Action::Forward;
        model.motion(&mut fast, &cmds);
        scalar.motion(&mut slow, &cmds);
        for i in 0..lanes {
            prop_assert_eq!(fast.get(i), slow.get(i), "lane {}", i);
            prop_assert!(model.is_valid(&fast.get(i)), "lane {} invalid", i);
        }
    }

    /// The refill says a copy is unchanged exactly when it equals its source (its own
    /// stream apart), the ground on which the filter copies logits between twins.
    #[test]
    fn the_refill_marks_exactly_the_copies_equal_to_their_source(config in config_strategy(), seed in 0u64..1_000_000) {
        let spec = config.build().unwrap();
        let model = RwareModel::new(spec.clone()).unwrap();
        let states = dense_states(&spec, seed, 24);
        let mut rng = stream(seed, 9);
        let mut batch = model.new_batch(72);
        for (i, s) in states.iter().enumerate() {
            let p = RwareParticle::from_state(s, &model.shape(), spec.layout.width, rand_u64(&mut rng));
            batch.set(i, &p);
        }
        // High rates, so that every kind fires and often finds nothing to change.
        let rates = MutationRates { step: 0.7, attribute: 0.6, redraw: 0.6 };
        let sources: Vec<u32> = (0..48).map(|_| uniform_index(&mut rng, 24) as u32).collect();
        let before = batch.clone();
        let mut unchanged = vec![false; 48];
        model.refill_marking(&mut batch, &sources, 24, &rates, &mut rng, &mut unchanged);
        for (t, &src) in sources.iter().enumerate() {
            let same = model.same_particle(&batch, 24 + t, &before, src as usize);
            prop_assert_eq!(unchanged[t], same, "copy {} of {}", t, src);
        }
        // The proposals keep the marks of the copies they leave as they were (a copy
        // changed back to its source may lose its mark: that is only a missed twin).
        let mut env = RwareEnv::new(spec.clone(), seed);
        env.set_state(&states[0]).unwrap();
        let mut obs = vec![0.0f32; spec.config.n_agents * spec.obs_len()];
        env.joint_observation_into(&mut obs);
        let plan = Proposal::every_copy(2);
        model.propose_marking(&mut batch, 24..72, &obs, &obs, plan, &mut rng, &mut unchanged);
        for (t, &src) in sources.iter().enumerate() {
            if unchanged[t] {
                prop_assert!(model.same_particle(&batch, 24 + t, &before, src as usize), "copy {}", t);
            }
        }
    }

    /// Logits computed once per twin class, after a motion that keeps the twins, equal
    /// every particle's own; a twin whose step drew from its stream is its own first.
    #[test]
    fn logits_over_twin_classes_equal_every_particles_own(config in config_strategy(), seed in 0u64..1_000_000, lanes in 1usize..41) {
        let spec = config.build().unwrap();
        let model = RwareModel::new(spec.clone()).unwrap();
        let states = dense_states(&spec, seed, lanes);
        let mut twins = batch_of(&model, &states, seed);
        let mut rng = stream(seed, 13);
        // About half the slots made equal to an earlier one, with a stream of their own.
        let mut first: Vec<u32> = (0..lanes as u32).collect();
        for i in 1..lanes {
            if uniform_index(&mut rng, 2) == 0 {
                let src = uniform_index(&mut rng, i);
                let mut p = twins.get(src);
                p.rng = rand_u64(&mut rng);
                twins.set(i, &p);
                first[i] = first[src];
            }
        }
        let mut plain = twins.clone();
        let n = spec.config.n_agents;
        let len = spec.obs_len();
        let noise = NoiseModel::gaussian(0.4);
        let mut scratch = model.new_scratch();
        for _ in 0..6 {
            let cmds = commands(&spec, &mut rng);
            let mut env = RwareEnv::new(spec.clone(), 0);
            env.set_state(&model.state(&twins, uniform_index(&mut rng, lanes))).unwrap();
            let mut clean = vec![0.0f32; n * len];
            env.joint_observation_into(&mut clean);
            let mut obs = vec![0.0f32; n * len];
            noise.apply_joint(&ObsLayout::default(), len, &clean, &mut obs, &mut rng);
            for kernel in [LogitKernel::Paper, LogitKernel::NegSquaredDistance] {
                let (mut a, mut b) = (twins.clone(), plain.clone());
                let (mut la, mut lb) = (vec![f32::NAN; lanes], vec![0.0f32; lanes]);
                let mut f = first.clone();
                model.motion_keeping_twins(&mut a, &cmds, &mut f);
                let mut firsts = vec![0u32; lanes];
                let n = list_firsts(&f, &mut firsts);
                model.logits_listed_with(kernel, &a, &firsts[..n], &obs, &mut la, &mut scratch);
                copy_from_firsts(&f, &mut la);
                model.motion_logits_with(kernel, &mut b, &cmds, &obs, &mut lb, &mut scratch);
                for i in 0..lanes {
                    prop_assert_eq!(a.get(i), b.get(i), "lane {}", i);
                    prop_assert_eq!(la[i].to_bits(), lb[i].to_bits(), "lane {}: {} vs {}", i, la[i], lb[i]);
                    let fi = f[i] as usize;
                    prop_assert!(fi <= i && f[fi] as usize == fi, "lane {}: first {}", i, fi);
                    prop_assert!(model.same_particle(&a, i, &a, fi), "lane {} and its first {}", i, fi);
                }
            }
            model.motion_keeping_twins(&mut twins, &cmds, &mut first);
            model.motion(&mut plain, &cmds);
        }
    }

    /// Mutation and both initialisations keep every particle a valid state.
    #[test]
    fn mutation_and_init_keep_particles_valid(config in config_strategy(), seed in 0u64..1_000_000) {
        let spec = config.build().unwrap();
        let model = RwareModel::new(spec.clone()).unwrap();
        let mut rng = stream(seed, 8);
        let mut batch = model.new_batch(64);
        model.sample_prior(&mut batch, &mut rng);
        let env = RwareEnv::new(spec.clone(), seed);
        let mut obs = vec![0.0f32; spec.config.n_agents * spec.obs_len()];
        env.joint_observation_into(&mut obs);
        // Heavy noise decodes agents onto shared cells; init must still separate them.
        let mut noisy = vec![0.0f32; obs.len()];
        NoiseModel::gaussian(2.0).apply_joint(&ObsLayout::default(), spec.obs_len(), &obs, &mut noisy, &mut rng);
        let mut from_obs = model.new_batch(64);
        model.sample_from_observation(&mut from_obs, &noisy, &mut rng);
        let rates = MutationRates { step: 0.9, attribute: 0.9, redraw: 0.9 };
        let idx: Vec<u32> = (0..64).collect();
        for b in [&mut batch, &mut from_obs] {
            for _ in 0..20 {
                model.refill(b, &idx, 0, &rates, &mut rng);
                for i in 0..64 {
                    prop_assert!(model.is_valid(&b.get(i)), "particle {} invalid: {:?}", i, model.state(b, i));
                }
            }
        }
    }

    /// The guided proposal keeps every particle valid, and on a clean reading (poses
    /// right) never takes any particle's views further from it.
    #[test]
    fn proposals_keep_particles_valid_and_never_move_away_from_a_clean_reading(config in config_strategy(), seed in 0u64..1_000_000) {
        let spec = config.build().unwrap();
        let model = RwareModel::new(spec.clone()).unwrap();
        let truth = dense_states(&spec, seed, 1).remove(0);
        let mut env = RwareEnv::new(spec.clone(), seed);
        env.set_state(&truth).unwrap();
        let mut obs = vec![0.0f32; spec.config.n_agents * spec.obs_len()];
        env.joint_observation_into(&mut obs);
        let mut batch = model.new_batch(16);
        for (i, p) in shelves_scrambled(&model, &truth, 16, seed).iter().enumerate() {
            batch.set(i, p);
        }
        let mut rng = stream(seed, 14);
        let mut before = distance_logits(&model, &batch, &obs);
        for _ in 0..5 {
            model.propose(&mut batch, 0..16, &obs, &obs, Proposal::every_copy(4), &mut rng);
            let after = distance_logits(&model, &batch, &obs);
            for i in 0..16 {
                prop_assert!(model.is_valid(&batch.get(i)), "particle {} invalid: {:?}", i, model.state(&batch, i));
                prop_assert!(after[i] >= before[i], "particle {}: {} -> {}", i, before[i], after[i]);
            }
            before = after;
        }
        // A noisy reading moves particles too, and they stay valid.
        let mut noisy = vec![0.0f32; obs.len()];
        NoiseModel::gaussian(1.0).apply_joint(&ObsLayout::default(), spec.obs_len(), &obs, &mut noisy, &mut rng);
        model.propose(&mut batch, 0..16, &noisy, &noisy, Proposal::every_copy(8), &mut rng);
        for i in 0..16 {
            prop_assert!(model.is_valid(&batch.get(i)), "particle {} invalid after a noisy reading", i);
        }
    }
}

/// Particles with the truth's poses and loads but some standing shelves moved and
/// their queue redrawn at random (each change kept only if the particle stays valid):
/// what the guided proposal is there to repair.
fn shelves_scrambled(
    model: &RwareModel,
    truth: &RwareState,
    count: usize,
    seed: u64,
) -> Vec<RwareParticle> {
    let spec = model.spec();
    let (sh, w) = (model.shape(), spec.layout.width);
    let mut rng = stream(seed, 12);
    (0..count)
        .map(|_| {
            let mut p = RwareParticle::from_state(truth, &sh, w, rand_u64(&mut rng));
            for _ in 0..uniform_index(&mut rng, 4) {
                let s = uniform_index(&mut rng, sh.shelves);
                if p.carry[..sh.agents].contains(&(s as u8 + 1)) {
                    continue; // a carried shelf's record follows its carrier
                }
                let cell = uniform_index(&mut rng, w * spec.layout.height);
                let mut moved = p;
                (moved.sx[s], moved.sy[s]) = ((cell % w) as u8, (cell / w) as u8);
                moved.rebuild_grids(&sh, w);
                if model.is_valid(&moved) {
                    p = moved;
                }
            }
            let mut queued = p;
            let mut k = 0;
            while k < sh.queue {
                let id = 1 + uniform_index(&mut rng, sh.shelves) as u8;
                if !queued.queue[..k].contains(&id) {
                    queued.queue[k] = id;
                    k += 1;
                }
            }
            queued.rebuild_grids(&sh, w);
            if model.is_valid(&queued) { queued } else { p }
        })
        .collect()
}

/// The Gaussian logits (minus the squared distance of every agent's view) of `batch`.
fn distance_logits(
    model: &RwareModel,
    batch: &pfmarl::envs::rware::particles::RwareColumns,
    obs: &[f32],
) -> Vec<f32> {
    let mut logits = vec![0.0f32; batch.len()];
    let mut scratch = model.new_scratch();
    model.logits_with(
        LogitKernel::NegSquaredDistance,
        batch,
        obs,
        &mut logits,
        &mut scratch,
    );
    logits
}

/// rware-tiny-2ag-v2's model and `count` dense states with their clean joint readings.
fn tiny_states_and_readings(
    seed: u64,
    count: usize,
) -> (RwareSpec, RwareModel, Vec<(RwareState, Vec<f32>)>) {
    let spec = pfmarl::envs::rware::parse_rware_id("rware-tiny-2ag-v2")
        .unwrap()
        .build()
        .unwrap();
    let model = RwareModel::new(spec.clone()).unwrap();
    let cases = dense_states(&spec, seed, count)
        .into_iter()
        .map(|truth| {
            let mut env = RwareEnv::new(spec.clone(), 0);
            env.set_state(&truth).unwrap();
            let mut obs = vec![0.0f32; 2 * spec.obs_len()];
            env.joint_observation_into(&mut obs);
            (truth, obs)
        })
        .collect();
    (spec, model, cases)
}

/// On rware-tiny-2ag-v2, proposals on the clean reading repair scrambled shelves and
/// queues: over 64 particles of 8 states, many views that were wrong become exact.
#[test]
fn proposals_repair_what_the_windows_show() {
    let (_, model, cases) = tiny_states_and_readings(7, 8);
    let (mut wrong, mut repaired) = (0, 0);
    for (seed, (truth, obs)) in cases.iter().enumerate() {
        let particles = shelves_scrambled(&model, truth, 8, seed as u64);
        let mut batch = model.new_batch(8);
        for (i, p) in particles.iter().enumerate() {
            batch.set(i, p);
        }
        let before = distance_logits(&model, &batch, obs);
        model.propose(
            &mut batch,
            0..8,
            obs,
            obs,
            Proposal::every_copy(40),
            &mut stream(seed as u64, 13),
        );
        let after = distance_logits(&model, &batch, obs);
        for (b, a) in before.iter().zip(&after) {
            wrong += usize::from(*b < 0.0);
            repaired += usize::from(*b < 0.0 && *a == 0.0);
        }
    }
    assert!(
        wrong >= 16,
        "the scrambling showed in only {wrong} particles"
    );
    assert!(
        4 * repaired >= 3 * wrong,
        "{repaired} of {wrong} wrong particles repaired"
    );
}

/// On rware-tiny-2ag-v2, proposals on the clean reading put a robot that a particle
/// holds on the wrong cell and heading back where its own block says it is.
#[test]
fn proposals_repair_a_robots_own_cell_and_heading() {
    let (spec, model, cases) = tiny_states_and_readings(9, 8);
    let (sh, w) = (model.shape(), spec.layout.width);
    let (mut moved, mut repaired) = (0, 0);
    for (seed, (truth, obs)) in cases.iter().enumerate() {
        let mut rng = stream(seed as u64, 15);
        let mut batch = model.new_batch(8);
        for i in 0..8 {
            let mut p = RwareParticle::from_state(truth, &sh, w, rand_u64(&mut rng));
            let mut off = p;
            off.x[0] = (off.x[0] + 1 + uniform_index(&mut rng, 2) as u8).min(w as u8 - 1);
            off.dir[0] = (off.dir[0] + 1) % 4;
            if off.carry[0] != 0 {
                (
                    off.sx[off.carry[0] as usize - 1],
                    off.sy[off.carry[0] as usize - 1],
                ) = (off.x[0], off.y[0]);
            }
            off.rebuild_grids(&sh, w);
            if model.is_valid(&off) && off.x[0] != p.x[0] {
                p = off;
                moved += 1;
            }
            batch.set(i, &p);
        }
        model.propose(
            &mut batch,
            0..8,
            obs,
            obs,
            Proposal::every_copy(40),
            &mut rng,
        );
        for i in 0..8 {
            let p = batch.get(i);
            let t = &truth.agents[0];
            repaired += usize::from(
                (p.x[0] as usize, p.y[0] as usize, p.dir[0]) == (t.x, t.y, t.dir as u8),
            );
        }
    }
    assert!(moved >= 16, "only {moved} particles displaced");
    assert!(
        repaired >= 56,
        "{repaired} of 64 particles hold robot 0 where it is ({moved} were displaced)"
    );
}

#[test]
fn observation_init_reads_the_agents_off_a_clean_observation() {
    let spec = pfmarl::envs::rware::parse_rware_id("rware-tiny-4ag-v2")
        .unwrap()
        .build()
        .unwrap();
    let model = RwareModel::new(spec.clone()).unwrap();
    let env = RwareEnv::new(spec.clone(), 3);
    let mut obs = vec![0.0f32; 4 * spec.obs_len()];
    env.joint_observation_into(&mut obs);
    let mut batch = model.new_batch(32);
    model.sample_from_observation(&mut batch, &obs, &mut stream(1, 1));
    let truth = env.state();
    // Even particles are the unperturbed reading: every agent's cell and heading exact.
    for i in (0..32).step_by(2) {
        let s = model.state(&batch, i);
        for (a, t) in s.agents.iter().zip(&truth.agents) {
            assert_eq!((a.x, a.y, a.dir), (t.x, t.y, t.dir), "particle {i}");
        }
    }
}

pub fn tiny_trajectory(seed: u64, steps: usize) -> (Vec<Vec<RwareCommand>>, Vec<Vec<f32>>) {
    let spec = pfmarl::envs::rware::parse_rware_id("rware-tiny-2ag-v2")
        .unwrap()
        .build()
        .unwrap();
    let mut env = RwareEnv::new(spec.clone(), seed);
    let mut agent = pfmarl::envs::rware::heuristic::RwareHeuristic::new();
    let mut rng = stream(seed, 2);
    let mut noise_rng = stream(seed, 3);
    let len = spec.obs_len();
    let noise = NoiseModel::gaussian(0.5);
    let mut clean = vec![0.0f32; 2 * len];
    let mut noisy = vec![0.0f32; 2 * len];
    let (mut acts, mut obs) = (Vec::new(), Vec::new());
    env.joint_observation_into(&mut clean);
    noise.apply_joint(
        &ObsLayout::default(),
        len,
        &clean,
        &mut noisy,
        &mut noise_rng,
    );
    obs.push(noisy.clone());
    let mut a = vec![Action::Noop; 2];
    for _ in 0..steps {
        agent.act_into(&env, &mut rng, &mut a);
        env.step(&a).unwrap();
        env.joint_observation_into(&mut clean);
        noise.apply_joint(
            &ObsLayout::default(),
            len,
            &clean,
            &mut noisy,
            &mut noise_rng,
        );
        acts.push(a.iter().map(|&x| RwareCommand::from(x)).collect());
        obs.push(noisy.clone());
    }
    (acts, obs)
}

#[test]
fn one_and_two_threads_give_identical_banks() {
    let spec = pfmarl::envs::rware::parse_rware_id("rware-tiny-2ag-v2")
        .unwrap()
        .build()
        .unwrap();
    let model = RwareModel::new(spec).unwrap();
    let trajs: Vec<_> = (0..5).map(|s| tiny_trajectory(s, 15)).collect();
    let config = FilterConfig {
        particles: 200,
        seed: 4,
        ..FilterConfig::default()
    };
    let first: Vec<f32> = trajs.iter().flat_map(|t| t.1[0].clone()).collect();
    let mut banks: Vec<FilterBank<RwareModel>> = [1, 2]
        .iter()
        .map(|&th| FilterBank::new(model.clone(), config, 5, th, &first).unwrap())
        .collect();
    for k in 0..15 {
        let actions: Vec<RwareCommand> = trajs.iter().flat_map(|t| t.0[k].clone()).collect();
        let obs: Vec<f32> = trajs.iter().flat_map(|t| t.1[k + 1].clone()).collect();
        for bank in &mut banks {
            bank.update(&actions, &obs).unwrap();
        }
    }
    for (f1, f2) in banks[0].filters().iter().zip(banks[1].filters()) {
        let bits = |f: &ParticleFilter<RwareModel>| {
            f.weights().iter().map(|w| w.to_bits()).collect::<Vec<_>>()
        };
        assert_eq!(bits(f1), bits(f2));
        for i in 0..200 {
            assert_eq!(f1.particles().get(i), f2.particles().get(i));
        }
        assert_eq!(f1.mode_estimate(), f2.mode_estimate());
    }
}

/// Filters of `config` on the batched model and on the scalar reference model, run
/// along one tiny trajectory: weights bit for bit and particles after every update.
fn assert_filters_agree(config: FilterConfig, seed: u64, steps: usize) {
    let spec = pfmarl::envs::rware::parse_rware_id("rware-tiny-2ag-v2")
        .unwrap()
        .build()
        .unwrap();
    let model = RwareModel::new(spec.clone()).unwrap();
    let scalar = RwareScalarModel::new(spec).unwrap();
    let (acts, obs) = tiny_trajectory(seed, steps);
    let mut fast = ParticleFilter::new(model, config, 0, &obs[0]).unwrap();
    let mut slow = ParticleFilter::new(scalar, config, 0, &obs[0]).unwrap();
    let bits = |w: &[f32]| w.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    for k in 0..acts.len() {
        fast.update(&acts[k], &obs[k + 1]).unwrap();
        slow.update(&acts[k], &obs[k + 1]).unwrap();
        assert_eq!(
            bits(fast.weights()),
            bits(slow.weights()),
            "seed {seed}, update {k}"
        );
        for i in 0..config.particles {
            let (f, s) = (fast.particles().get(i), slow.particles().get(i));
            assert_eq!(f, s, "seed {seed}, update {k}, particle {i}");
        }
    }
}

/// Whole paper-variant filters on the batched model, which computes the logits once per
/// twin class, equal those on the scalar reference model, which computes every one,
/// with the copies' sources a prefix (beta 1/2) and a list of the best (beta 0.7), over
/// trajectories with deliveries.
#[test]
fn paper_filters_over_twin_classes_equal_the_scalar_models() {
    for (seed, beta, particles) in [(0u64, 0.5f32, 203usize), (1, 0.7, 256), (2, 0.5, 64)] {
        let config = FilterConfig {
            particles,
            beta,
            seed,
            ..FilterConfig::default()
        };
        assert_filters_agree(config, seed, 60);
    }
}

/// Whole guided filters on the batched model, whose refill weighs only the copies its
/// mutation and proposals changed and whose logits run once per twin class, equal those
/// on the scalar reference model, through the early updates' bursts of proposals and
/// the later ones.
#[test]
fn guided_filters_over_twin_classes_equal_the_scalar_models() {
    // With the default misfit, and proposing at every late update whatever the misfit.
    let guided = pfmarl::filter::Guided::for_sigma(0.5);
    let always = pfmarl::filter::Guided {
        misfit: None,
        ..guided
    };
    for (seed, particles, g) in [(3u64, 203usize, guided), (4, 256, guided), (4, 256, always)] {
        let config = FilterConfig {
            particles,
            seed,
            variant: pfmarl::filter::Variant::Guided(g),
            ..FilterConfig::default()
        };
        assert_filters_agree(config, seed, 40);
    }
}

/// Hand-built collision patterns on tiny-4ag (all agents FORWARD, unloaded), batched
/// against the exact env: a 4-cycle rotates, a swap with a follower freezes, a train
/// into a free cell moves, a queue behind a standing agent stays, a contest is decided.
#[test]
fn batched_motion_resolves_hand_built_collision_patterns() {
    use pfmarl::envs::rware::Direction::{Down, Left, Right, Up};
    let spec = pfmarl::envs::rware::parse_rware_id("rware-tiny-4ag-v2")
        .unwrap()
        .build()
        .unwrap();
    let model = RwareModel::new(spec.clone()).unwrap();
    let scalar = RwareScalarModel::new(spec.clone()).unwrap();
    let base = RwareEnv::new(spec.clone(), 0).state();
    type Pose = (usize, usize, pfmarl::envs::rware::Direction);
    type Pattern = (&'static str, [Pose; 4], [(usize, usize); 4]);
    let patterns: [Pattern; 5] = [
        (
            "4-cycle",
            [(4, 4, Right), (5, 4, Down), (5, 5, Left), (4, 5, Up)],
            [(5, 4), (5, 5), (4, 5), (4, 4)],
        ),
        (
            "swap with a follower",
            [(4, 4, Right), (5, 4, Left), (3, 4, Right), (8, 8, Up)],
            [(4, 4), (5, 4), (3, 4), (8, 7)],
        ),
        (
            "train into a free cell",
            [(4, 4, Right), (5, 4, Right), (6, 4, Right), (3, 4, Right)],
            [(5, 4), (6, 4), (7, 4), (4, 4)],
        ),
        (
            "queue behind a standing agent",
            [(4, 4, Right), (5, 4, Right), (6, 4, Up), (1, 1, Down)],
            [(5, 4), (6, 4), (6, 3), (1, 2)],
        ),
        (
            "contest for one cell",
            [(4, 4, Right), (6, 4, Left), (5, 3, Down), (5, 5, Up)],
            [(0, 0), (0, 0), (0, 0), (0, 0)],
        ),
    ];
    for (name, poses, want) in patterns {
        let mut state = base.clone();
        for (agent, &(x, y, dir)) in state.agents.iter_mut().zip(&poses) {
            (agent.x, agent.y, agent.dir, agent.carrying) = (x, y, dir, None);
        }
        let mut fast = batch_of(&model, std::slice::from_ref(&state), 1);
        let mut slow = batch_of(&model, std::slice::from_ref(&state), 1);
        let mut cmds = vec![RwareCommand::from(Action::Forward); 4];
        if name == "queue behind a standing agent" {
            cmds[2] = RwareCommand::from(Action::Noop); // agent 2 stands: 0 and 1 queue behind it
        }
        model.motion(&mut fast, &cmds);
        scalar.motion(&mut slow, &cmds);
        assert_eq!(fast.get(0), slow.get(0), "{name}");
        let p = fast.get(0);
        let got: Vec<(usize, usize)> = (0..4).map(|a| (p.x[a] as usize, p.y[a] as usize)).collect();
        if name == "queue behind a standing agent" {
            assert_eq!(got, [(4, 4), (5, 4), (6, 4), (1, 2)], "{name}");
        } else if name != "contest for one cell" {
            assert_eq!(got, want, "{name}");
        } else {
            // Exactly one of the four contenders enters (5, 4).
            assert_eq!(
                got.iter().filter(|&&c| c == (5, 4)).count(),
                1,
                "{name}: {got:?}"
            );
        }
    }
}
