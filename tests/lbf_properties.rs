//! Properties of the exact LBF env on random configs and action sequences.

use pfmarl::envs::lbf::{Action, ActionMask, LbfConfig, LbfEnv, LbfSpec, LevelSpec, Pos};
use proptest::prelude::*;

fn config_strategy() -> impl Strategy<Value = LbfConfig> {
    (
        3usize..12,
        3usize..12,
        1usize..7,
        0usize..7,
        0usize..12,
        any::<[bool; 3]>(),
        0usize..3,
        1u32..4,
        0u32..3,
    )
        .prop_filter("players < cells", |(r, c, p, ..)| p < &(r * c))
        .prop_map(
            |(rows, cols, players, food, sight, [coop, norm, levels], pen, min_pl, spread)| {
                let mut c = LbfConfig::new(
                    players,
                    min_pl,
                    min_pl + spread,
                    1,
                    None,
                    (rows, cols),
                    food,
                    sight,
                    30,
                    coop,
                );
                c.normalize_reward = norm;
                c.observe_agent_levels = levels;
                c.penalty = [0.0, 0.1, 0.5][pen];
                c
            },
        )
}

/// The masking rules of lbforaging's `_is_valid_action`, written again from scratch.
fn mask_by_rules(spec: &LbfSpec, env: &LbfEnv, player: usize) -> ActionMask {
    let Pos { row, col } = env.positions()[player];
    let food = |r: usize, c: usize| env.food().any(|f| f.pos == Pos::new(r, c));
    let mut m = ActionMask::default();
    m.insert(Action::None);
    let rules = [
        (Action::North, row > 0 && !food(row.wrapping_sub(1), col)),
        (Action::South, row + 1 < spec.rows() && !food(row + 1, col)),
        (Action::West, col > 0 && !food(row, col.wrapping_sub(1))),
        (Action::East, col + 1 < spec.cols() && !food(row, col + 1)),
        (
            Action::Load,
            env.food()
                .any(|f| f.pos.is_orthogonal_neighbour(Pos::new(row, col))),
        ),
    ];
    for (a, ok) in rules {
        if ok {
            m.insert(a);
        }
    }
    m
}

fn check_invariants(spec: &LbfSpec, env: &LbfEnv) -> Result<(), TestCaseError> {
    let foods: Vec<_> = env.food().collect();
    prop_assert!(foods.len() <= spec.max_num_food());
    for f in &foods {
        prop_assert!(
            f.pos.row >= 1 && f.pos.row + 1 < spec.rows(),
            "food on a border row: {f:?}"
        );
        prop_assert!(
            f.pos.col >= 1 && f.pos.col + 1 < spec.cols(),
            "food on a border col: {f:?}"
        );
        prop_assert!(
            !env.positions().contains(&f.pos),
            "an agent stands on food {f:?}"
        );
    }
    for (i, a) in foods.iter().enumerate() {
        for b in &foods[i + 1..] {
            let d = a.pos.row.abs_diff(b.pos.row) + a.pos.col.abs_diff(b.pos.col);
            prop_assert!(d > 2, "foods {a:?} {b:?} too close");
        }
    }
    for i in 0..env.n_agents() {
        let p = env.positions()[i];
        prop_assert!(p.row < spec.rows() && p.col < spec.cols());
        prop_assert_eq!(
            env.valid_actions(i),
            mask_by_rules(spec, env, i),
            "player {}",
            i
        );
        // The observer is always the first agent slot, at its clipped local position.
        let mut obs = vec![0.0; spec.vector_obs_len()];
        env.vector_observation_into(i, &mut obs);
        let slot = 3 * spec.max_num_food();
        let s = spec.sight();
        prop_assert_eq!(obs[slot], s.min(p.row) as f32);
        prop_assert_eq!(obs[slot + 1], s.min(p.col) as f32);
    }
    prop_assert_eq!(env.state().validate(spec), Ok(()));
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 400, ..ProptestConfig::default() })]

    #[test]
    fn episodes_keep_the_invariants(
        config in config_strategy(),
        seed in any::<u64>(),
        codes in prop::collection::vec(prop::collection::vec(0u64..6, 7), 0..40),
    ) {
        let spec = config.validate().unwrap();
        let mut env = LbfEnv::new(spec.clone(), seed);
        let n = env.n_agents();
        let spawned = env.food_spawned();
        prop_assert_eq!(spawned, env.food().map(|f| f.level).sum::<u32>());
        check_invariants(&spec, &env)?;
        let levels = env.levels().to_vec();
        for step in &codes {
            let before: Vec<_> = env.food().collect();
            let actions: Vec<Action> = step[..n].iter().map(|&c| Action::from_code(c).unwrap()).collect();
            let outcome = env.step(&actions).unwrap();
            let after: Vec<_> = env.food().collect();
            prop_assert!(after.iter().all(|f| before.contains(f)), "food appeared");
            let eaten: Vec<_> = before.iter().filter(|f| !after.contains(f)).collect();
            let gained: f64 = env.rewards().iter().filter(|&&r| r > 0.0).sum();
            if config.normalize_reward {
                // A successful group shares exactly food / food_spawned (lbforaging's reward rule).
                let expected: f64 = eaten.iter().map(|f| f64::from(f.level) / f64::from(spawned)).sum();
                prop_assert!((gained - expected).abs() < 1e-12, "gained {gained}, expected {expected}");
            } else {
                prop_assert_eq!(gained == 0.0, eaten.is_empty());
            }
            for &r in env.rewards() {
                prop_assert!(r >= 0.0 || r == -config.penalty, "reward {r}");
                prop_assert!(r.to_bits() != (-0.0f64).to_bits(), "a -0.0 reward");
            }
            prop_assert_eq!(outcome.terminated, after.is_empty() || env.current_step() >= 30);
            prop_assert!(!outcome.truncated);
            prop_assert_eq!(env.levels(), &levels[..]);
            check_invariants(&spec, &env)?;
            // Setting the state back into a fresh env reproduces the observations.
            let mut copy = LbfEnv::new(spec.clone(), 0);
            copy.set_state(&env.state()).unwrap();
            prop_assert_eq!(copy.observations(), env.observations());
        }
    }

    #[test]
    fn impossible_level_lists_are_refused(players in 1usize..6, extra in 1usize..3) {
        let mut c = LbfConfig::new(players, 1, 2, 1, None, (8, 8), 2, 2, 50, false);
        c.max_player_level = LevelSpec::PerEntity(vec![2; players + extra]);
        prop_assert!(c.validate().is_err());
    }
}

#[test]
fn grid_observation_follows_the_layout() {
    // 6x6, sight 1: player 0 at (0, 0) sees the corner with out-of-grid cells as zeros.
    let mut c = LbfConfig::new(2, 1, 1, 1, None, (6, 6), 1, 1, 50, false);
    c.grid_observation = true;
    let spec = c.validate().unwrap();
    let mut env = LbfEnv::new(spec.clone(), 0);
    let state = pfmarl::envs::lbf::LbfState {
        current_step: 0,
        positions: vec![Pos::new(0, 0), Pos::new(1, 0)],
        levels: vec![1, 2],
        food: vec![pfmarl::envs::lbf::Food {
            pos: Pos::new(1, 1),
            level: 2,
        }],
        food_spawned: 2,
        game_over: false,
    };
    env.set_state(&state).unwrap();
    let mut g = vec![0.0; spec.grid_obs_len()];
    env.grid_observation_into(0, &mut g);
    let (side, plane) = (3, 9);
    let at = |ch: usize, u: usize, v: usize| g[ch * plane + u * side + v];
    // Row u = 0 and column v = 0 are outside the grid: 0 in every channel.
    for ch in 0..3 {
        for k in 0..3 {
            assert_eq!(at(ch, 0, k), 0.0);
            assert_eq!(at(ch, k, 0), 0.0);
        }
    }
    assert_eq!(at(0, 1, 1), 1.0); // self, level 1
    assert_eq!(at(0, 2, 1), 2.0); // player 1 below, level 2
    assert_eq!(at(1, 2, 2), 2.0); // food level 2 at (1, 1)
    assert_eq!(
        [at(2, 1, 1), at(2, 2, 1), at(2, 2, 2), at(2, 1, 2)],
        [0.0, 0.0, 0.0, 1.0]
    );
    assert_eq!(env.observations()[0], g);
}
