//! Properties of the RWARE port on random states and actions, the CPython set
//! emulation against recorded CPython sets, and the heuristic agent.

use pfmarl::envs::rware::heuristic::RwareHeuristic;
use pfmarl::envs::rware::pyset::{PySetOrder, tuple_hash};
use pfmarl::envs::rware::{Action, RewardType, RwareConfig, RwareEnv};
use pfmarl::rng::stream;
use proptest::prelude::*;
use std::io::Read;

#[test]
fn emulated_set_order_equals_cpython() {
    let mut text = String::new();
    flate2::read::GzDecoder::new(
        std::fs::File::open("tests/data/cpython_set_orders.jsonl.gz").unwrap(),
    )
    .read_to_string(&mut text)
    .unwrap();
    let mut checked = 0;
    for line in text.lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        let keys: Vec<(u64, u64)> = serde_json::from_value(v["inserted"].clone()).unwrap();
        let order: Vec<(u64, u64)> = serde_json::from_value(v["order"].clone()).unwrap();
        let reinserted: Vec<(u64, u64)> =
            serde_json::from_value(v["reinserted_order"].clone()).unwrap();
        let mut s1 = PySetOrder::new();
        for (i, &(x, y)) in keys.iter().enumerate() {
            s1.insert(tuple_hash(x, y), i as u32);
        }
        let got1: Vec<(u64, u64)> = s1.iter().map(|(_, k)| keys[k as usize]).collect();
        assert_eq!(got1, order, "insertion order of {keys:?}");
        let mut s2 = PySetOrder::new();
        for (h, k) in s1.iter() {
            s2.insert(h, k);
        }
        let got2: Vec<(u64, u64)> = s2.iter().map(|(_, k)| keys[k as usize]).collect();
        assert_eq!(got2, reinserted, "re-insertion of {keys:?}");
        checked += 1;
    }
    assert!(checked >= 400);
}

fn config_strategy() -> impl Strategy<Value = RwareConfig> {
    (
        prop_oneof![
            Just((3usize, 1usize)),
            Just((3, 2)),
            Just((5, 2)),
            Just((1, 2))
        ],
        2usize..9,
        1usize..13,
        1usize..6,
        0usize..3,
        1usize..3,
        0usize..3,
    )
        .prop_map(|((cols, rows), height, n, q, bits, r, reward)| {
            let reward = [
                RewardType::Global,
                RewardType::Individual,
                RewardType::TwoStage,
            ][reward];
            let mut c =
                RwareConfig::new(cols, height, rows, n, bits, r, q, None, Some(500), reward);
            let shelves = 2 * height * cols * rows - 2 * height;
            c.request_queue_size = q.min(shelves.saturating_sub(1));
            c
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]

    /// Dense random starts (agents packed in a window, some loaded) and
    /// forward-heavy random actions keep every invariant of play.
    #[test]
    fn random_play_keeps_the_invariants(
        config in config_strategy(),
        seed in any::<u64>(),
        window in (0usize..30, 0usize..30),
        picks in proptest::collection::vec((0usize..16, any::<bool>()), 1..13),
        actions in proptest::collection::vec(proptest::collection::vec(0u8..8, 13), 40),
    ) {
        let mut env = RwareEnv::from_config(&config, seed).unwrap();
        let spec = env.spec().clone();
        let (w, h) = (spec.layout.width, spec.layout.height);
        // Pack the agents into a 4x4 window (where it fits), loading some under shelves.
        let mut state = env.state();
        let (wx, wy) = (window.0 % w.saturating_sub(3).max(1), window.1 % h.saturating_sub(3).max(1));
        let mut used = Vec::new();
        for (i, agent) in state.agents.iter_mut().enumerate() {
            let (k, load) = picks[i % picks.len()];
            let mut cell = ((wx + k % 4).min(w - 1), (wy + k / 4).min(h - 1));
            while used.contains(&cell) {
                cell = ((cell.0 + 1) % w, if cell.0 + 1 == w { (cell.1 + 1) % h } else { cell.1 });
            }
            used.push(cell);
            agent.x = cell.0;
            agent.y = cell.1;
            let shelf = state.shelves.iter().position(|s| (s.x, s.y) == cell);
            agent.carrying = if load { shelf.map(|s| s + 1) } else { None };
        }
        env.set_state(&state).unwrap();
        let n = env.n_agents();
        for joint in &actions {
            // Codes 5..7 also mean FORWARD, so that moves (and collisions) dominate.
            let acts: Vec<Action> = joint[..n]
                .iter()
                .map(|&a| if a >= 5 { Action::Forward } else { Action::from_code(u64::from(a)).unwrap() })
                .collect();
            let before = env.state();
            let outcome = env.step(&acts).unwrap();
            let after = env.state();
            // Agents on distinct cells, shelves on distinct cells, no standing shelf
            // on a highway, distinct queue entries, carried shelves at their carriers.
            prop_assert!(after.validate(&spec).is_ok(), "{:?}", after.validate(&spec));
            for (i, &asked) in acts.iter().enumerate() {
                let eff = env.effective_actions()[i];
                prop_assert!(eff == asked || (asked == Action::Forward && eff == Action::Noop));
                let (b, a) = (&before.agents[i], &after.agents[i]);
                let moved = b.x.abs_diff(a.x) + b.y.abs_diff(a.y);
                prop_assert!(moved <= 1);
                prop_assert!(moved == 0 || eff == Action::Forward);
            }
            let total: f64 = env.rewards().iter().sum();
            prop_assert!(env.rewards().iter().all(|r| *r >= 0.0 && (r * 2.0).fract() == 0.0));
            match spec.config.reward_type {
                RewardType::Global => prop_assert_eq!(total, (n * outcome.deliveries) as f64),
                RewardType::Individual => prop_assert_eq!(total, outcome.deliveries as f64),
                RewardType::TwoStage => prop_assert!(total >= 0.5 * outcome.deliveries as f64),
            }
            // The state is complete: a fresh env loaded with it continues identically.
            let mut copy = RwareEnv::from_config(&config, 0).unwrap();
            copy.set_state(&after).unwrap();
            prop_assert_eq!(copy.state(), after.clone());
            prop_assert_eq!(copy.observations(), env.observations());
        }
    }
}

fn run_heuristic(seed: u64, steps: usize) -> (Vec<Vec<Action>>, f64) {
    let config = pfmarl::envs::rware::parse_rware_id("rware-tiny-2ag-v2").unwrap();
    let mut env = RwareEnv::from_config(&config, seed).unwrap();
    let mut rng = stream(seed, 0);
    let mut agent = RwareHeuristic::new();
    let (mut log, mut total) = (Vec::new(), 0.0);
    let mut acts = vec![Action::Noop; env.n_agents()];
    for _ in 0..steps {
        agent.act_into(&env, &mut rng, &mut acts);
        env.step(&acts).unwrap();
        total += env.rewards().iter().sum::<f64>();
        log.push(acts.clone());
    }
    (log, total)
}

#[test]
fn the_heuristic_delivers_and_is_reproducible() {
    let mut totals = Vec::new();
    for seed in 0..5 {
        let (log, total) = run_heuristic(seed, 500);
        assert_eq!(
            run_heuristic(seed, 500).0,
            log,
            "seed {seed} is not reproducible"
        );
        totals.push(total);
    }
    // Uniform random play on tiny-2ag delivers about once per 500 steps or less;
    // the heuristic with its deadlock escape keeps delivering in every episode.
    eprintln!("heuristic deliveries per 500 steps: {totals:?}");
    assert!(totals.iter().all(|&t| t >= 15.0), "{totals:?}");
    let config = pfmarl::envs::rware::parse_rware_id("rware-tiny-2ag-v2").unwrap();
    let mut random_total = 0.0;
    for seed in 0..5 {
        let mut env = RwareEnv::from_config(&config, seed).unwrap();
        let mut rng = stream(seed, 1);
        for _ in 0..500 {
            let acts: Vec<Action> = (0..2)
                .map(|_| Action::ALL[pfmarl::rng::uniform_index(&mut rng, 5)])
                .collect();
            env.step(&acts).unwrap();
            random_total += env.rewards().iter().sum::<f64>();
        }
    }
    eprintln!("random deliveries over 5 x 500 steps: {random_total}");
    assert!(
        random_total * 5.0 < totals.iter().sum::<f64>(),
        "random {random_total} vs {totals:?}"
    );
}
