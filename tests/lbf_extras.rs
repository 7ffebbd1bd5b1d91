//! Truths recorded from lbforaging 2.0.0 by scripts/record_lbf_extras.py:
//! repeated resets of one env object (stale positions, unseeded resets) and the
//! package's own H1-H4 decisions.

use pfmarl::envs::lbf::heuristics::{Decision, HeuristicKind, LbfView, decide};
use pfmarl::envs::lbf::{Action, LbfConfig, LbfEnv, LbfState};
use pfmarl::reference::JsonLines;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::Path;

fn read_all<T: for<'de> Deserialize<'de>>(path: &str) -> Vec<T> {
    let mut lines = JsonLines::open(Path::new(path)).unwrap();
    let mut out = Vec::new();
    while let Some((_, v)) = lines.next_as::<T>("fixture").unwrap() {
        out.push(v);
    }
    out
}

#[derive(Deserialize)]
struct ResetEpisode {
    seed: Option<u64>,
    state: LbfState,
    actions: Vec<Vec<u64>>,
}

#[derive(Deserialize)]
struct ResetSequence {
    name: String,
    config: LbfConfig,
    episodes: Vec<ResetEpisode>,
}

/// Plays every recorded sequence on one env as the package did: `before_reset` sees the
/// env as the previous episode left it, just before reset `k` (k >= 1, with that reset's
/// record), and `after_reset` sees it after every reset, before the episode's actions.
fn play_resets(
    sequences: &[ResetSequence],
    mut before_reset: impl FnMut(&LbfEnv, &ResetSequence, usize, &ResetEpisode),
    mut after_reset: impl FnMut(&LbfEnv, &ResetSequence, usize, &ResetEpisode),
) {
    for seq in sequences {
        let spec = seq.config.validate().unwrap();
        let first = seq.episodes[0].seed.expect("the first reset is seeded");
        let mut env = LbfEnv::new(spec, first);
        for (k, ep) in seq.episodes.iter().enumerate() {
            if k > 0 {
                before_reset(&env, seq, k, ep);
                env.reset(ep.seed);
            }
            after_reset(&env, seq, k, ep);
            for a in &ep.actions {
                let actions: Vec<Action> =
                    a.iter().map(|&c| Action::from_code(c).unwrap()).collect();
                env.step(&actions).unwrap();
            }
        }
    }
}

#[test]
fn repeated_resets_of_one_env_match_the_package() {
    let sequences: Vec<ResetSequence> = read_all("tests/fixtures/lbf_extras/resets.jsonl.gz");
    assert!(sequences.len() >= 60);
    let mut differs_from_fresh = 0;
    play_resets(
        &sequences,
        |_, seq, _, ep| {
            if let Some(seed) = ep.seed {
                let spec = seq.config.validate().unwrap();
                differs_from_fresh += usize::from(LbfEnv::new(spec, seed).state() != ep.state);
            }
        },
        |env, seq, k, ep| {
            assert_eq!(
                env.state(),
                ep.state,
                "{} reset {k} (seed {:?})",
                seq.name,
                ep.seed
            );
        },
    );
    // The recordings must exercise the stale-position rule, or this test proves little.
    assert!(
        differs_from_fresh >= 5,
        "only {differs_from_fresh} second resets differ from a fresh env"
    );
}

/// `respawn(seed)` on an env that has played episodes is a fresh env for `seed`, where
/// `reset(Some(seed))` is not (the stale positions): checked at every seeded reset of
/// the recorded sequences, in the state each one leaves the env in.
#[test]
fn a_respawned_env_is_a_fresh_one_whatever_it_played() {
    let sequences: Vec<ResetSequence> = read_all("tests/fixtures/lbf_extras/resets.jsonl.gz");
    let (mut checked, mut reset_differs) = (0, 0);
    play_resets(
        &sequences,
        |env, seq, k, ep| {
            let Some(seed) = ep.seed else { return };
            let spec = seq.config.validate().unwrap();
            let mut fresh = LbfEnv::new(spec.clone(), seed);
            let mut respawned = env.clone();
            respawned.respawn(seed);
            assert_eq!(respawned.state(), fresh.state(), "{} reset {k}", seq.name);
            reset_differs += usize::from(fresh.state() != ep.state);
            // The generators agree too: the same actions step both the same way.
            let none = vec![Action::None; spec.players()];
            respawned.step(&none).unwrap();
            fresh.step(&none).unwrap();
            assert_eq!(respawned.state(), fresh.state(), "{} reset {k}", seq.name);
            checked += 1;
        },
        |_, _, _, _| {},
    );
    assert!(checked >= 60, "{checked}");
    assert!(
        reset_differs >= 5,
        "only {reset_differs} resets differ from a fresh env"
    );
}

#[derive(Deserialize)]
#[serde(untagged)]
enum Recorded {
    Code(u64),
    Marker(String),
}

#[derive(Deserialize)]
struct HeuristicCase {
    name: String,
    config: LbfConfig,
    state: LbfState,
    agent: usize,
    decisions: BTreeMap<String, Recorded>,
}

#[test]
fn heuristic_decisions_match_the_package() {
    let cases: Vec<HeuristicCase> = read_all("tests/fixtures/lbf_extras/heuristics.jsonl.gz");
    assert!(cases.len() > 1000);
    let mut checked = [0usize; 2]; // [determined, random]
    for case in &cases {
        let spec = case.config.validate().unwrap();
        let mut env = LbfEnv::new(spec.clone(), 0);
        env.set_state(&case.state).unwrap();
        let view = LbfView::from_env(&env, case.agent);
        // With observed levels the view decoded from the observation vector is the same.
        if spec.config().observe_agent_levels {
            let mut obs = vec![0.0; spec.vector_obs_len()];
            env.vector_observation_into(case.agent, &mut obs);
            assert_eq!(LbfView::from_vector_obs(&obs, &spec), view, "{}", case.name);
        }
        for (name, recorded) in &case.decisions {
            let kind: HeuristicKind = name.parse().unwrap();
            let expected = match recorded {
                Recorded::Code(c) => Decision::Act(Action::from_code(*c).unwrap()),
                Recorded::Marker(m) => {
                    assert_eq!(m, "random");
                    Decision::Random
                }
            };
            let got = decide(kind, &view, env.valid_actions(case.agent));
            assert_eq!(
                got, expected,
                "{} {kind} agent {} state {:?}",
                case.name, case.agent, case.state
            );
            checked[usize::from(expected == Decision::Random)] += 1;
        }
    }
    assert!(checked[0] > 1000 && checked[1] > 1000, "{checked:?}");
}
