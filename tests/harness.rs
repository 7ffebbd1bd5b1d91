//! The experiment harness: determinism, and what the conditions must show.

use pfmarl::envs::lbf::heuristics::HeuristicKind;
use pfmarl::envs::lbf::parse_lbf_id;
use pfmarl::filter::{FilterConfig, NoiseModel};
use pfmarl::harness::{Condition, EstimateKind, EvalConfig, MaskSource, round_and_clip, run};

fn config(sigma: f32, threads: usize) -> EvalConfig {
    EvalConfig {
        env: "Foraging-2s-8x8-2p-2f-v3".into(),
        policies: vec![HeuristicKind::H1],
        noise: NoiseModel::gaussian(sigma),
        filter: FilterConfig {
            particles: 256,
            ..FilterConfig::default()
        },
        estimate: EstimateKind::Map,
        episodes: 24,
        seed: 5,
        threads,
        conditions: Condition::ALL.to_vec(),
        mask: MaskSource::Env,
        progress: false,
    }
}

#[test]
fn a_seed_gives_the_same_report_on_one_or_two_threads() {
    let a = run(&config(0.5, 1)).unwrap();
    let b = run(&config(0.5, 2)).unwrap();
    let c = run(&config(0.5, 2)).unwrap();
    assert_eq!(a, b);
    assert_eq!(b, c);
}

#[test]
fn the_observed_mask_changes_only_what_the_view_cannot_show() {
    // Without noise every condition sees the clean observation. With sight 8 on an
    // 8x8 grid the view shows every edge, so the observed mask is the env's and the
    // report is the same bit for bit; with sight 2 an unseen edge reads as open, and
    // the agents' random fallbacks may pick a move into it (a NONE step).
    let mut full = config(0.0, 2);
    full.env = "Foraging-8x8-2p-2f-v3".into();
    full.conditions = vec![Condition::Oracle, Condition::Rounded];
    let env_mask = run(&full).unwrap();
    full.mask = MaskSource::Observed;
    let observed = run(&full).unwrap();
    assert_eq!(observed.mask, MaskSource::Observed);
    assert_eq!(env_mask.conditions, observed.conditions);
    // Under noise the noisy agents' masks follow their readings: the returns move.
    let mut noisy = config(1.0, 2);
    noisy.conditions = vec![Condition::Noisy];
    let a = run(&noisy).unwrap();
    noisy.mask = MaskSource::Observed;
    let b = run(&noisy).unwrap();
    assert_ne!(a.conditions["noisy"], b.conditions["noisy"]);
}

#[test]
fn without_noise_noisy_and_rounded_equal_oracle() {
    let r = run(&config(0.0, 2)).unwrap();
    let oracle = &r.conditions["oracle"];
    assert_eq!(r.conditions["noisy"].mean_return, oracle.mean_return);
    assert_eq!(r.conditions["rounded"].mean_return, oracle.mean_return);
    assert_eq!(
        r.conditions["rounded"]
            .estimation
            .as_ref()
            .unwrap()
            .observation_exact_rate,
        1.0
    );
}

#[test]
fn strong_noise_hurts_and_the_filter_recovers() {
    // sigma 1.0: the noisy agents lose reward; acting on the filter's estimate wins
    // most of it back (docs/results.md has the 200-episode figures).
    let mut cfg = config(1.0, 2);
    cfg.episodes = 60;
    cfg.filter.particles = 512;
    let r = run(&cfg).unwrap();
    let (oracle, noisy, filtered) = (
        r.conditions["oracle"].mean_return,
        r.conditions["noisy"].mean_return,
        r.conditions["filtered"].mean_return,
    );
    assert!(noisy < 0.85 * oracle, "noisy {noisy} vs oracle {oracle}");
    assert!(
        filtered > noisy + 0.05,
        "filtered {filtered} vs noisy {noisy}"
    );
}

#[test]
fn rounding_clips_to_the_valid_ranges() {
    let spec = parse_lbf_id("Foraging-2s-8x8-2p-2f-v3")
        .unwrap()
        .validate()
        .unwrap();
    // Food triples (row, col, level) x 2, then agents (row, col, level) x 2.
    let noisy = [
        -3.2, 9.7, 7.4, 1.4, 2.6, -0.6, 2.2, 1.5, 3.9, 4.49, 4.51, 0.2,
    ];
    let mut out = [0.0f32; 12];
    round_and_clip(&spec, &noisy, &mut out);
    // Coordinates within -1..=4 (2*sight), food levels 0..=4 (sum of the 3 lowest max
    // player levels), agent levels 0..=2.
    assert_eq!(
        out,
        [-1.0, 4.0, 4.0, 1.0, 3.0, 0.0, 2.0, 2.0, 2.0, 4.0, 4.0, 0.0]
    );
}

fn rware_config(sigma: f32, threads: usize) -> EvalConfig {
    EvalConfig {
        env: "rware-tiny-2ag-v2".into(),
        episodes: 6,
        ..config(sigma, threads)
    }
}

#[test]
fn rware_reports_are_deterministic_over_threads() {
    let a = run(&rware_config(0.5, 1)).unwrap();
    let b = run(&rware_config(0.5, 2)).unwrap();
    assert_eq!(a, b);
    assert_eq!(a.policies, ["rware-heuristic"]);
    for c in Condition::ALL {
        assert_eq!(a.conditions[c.name()].mean_length, 500.0, "{c}");
    }
}

#[test]
fn rware_without_noise_noisy_and_rounded_equal_oracle_and_the_filter_remembers_requests() {
    let r = run(&rware_config(0.0, 2)).unwrap();
    let oracle = &r.conditions["oracle"];
    assert_eq!(r.conditions["noisy"], *oracle);
    assert_eq!(r.conditions["rounded"], *oracle);
    // Clean observations put every robot at its true cell and heading.
    assert_eq!(
        oracle.estimation.as_ref().unwrap().mean_position_error,
        Some(0.0)
    );
    // The memoryless decoder forgets unseen requests; the particles do not, so the
    // robots deliver more on the filter's estimate than on the clean decoded view.
    let filtered = &r.conditions["filtered"];
    assert!(
        filtered.mean_foods > oracle.mean_foods,
        "{} vs {}",
        filtered.mean_foods,
        oracle.mean_foods
    );
}

#[test]
fn rware_decoding_reads_clean_observations_exactly_and_stays_valid() {
    use pfmarl::envs::rware::{RwareEnv, parse_rware_id};
    use pfmarl::harness::decode_rware_observation;
    let spec = parse_rware_id("rware-small-4ag-v2")
        .unwrap()
        .build()
        .unwrap();
    let mut rng = pfmarl::rng::stream(3, 3);
    for seed in 0..20 {
        let env = RwareEnv::new(spec.clone(), seed);
        let mut obs = vec![0.0f32; 4 * spec.obs_len()];
        env.joint_observation_into(&mut obs);
        let truth = env.state();
        let s = decode_rware_observation(&spec, &obs, &truth, &mut rng);
        s.validate(&spec).unwrap();
        for (a, t) in s.agents.iter().zip(&truth.agents) {
            assert_eq!((a.x, a.y, a.dir), (t.x, t.y, t.dir));
        }
        // Garbage in, a valid state out.
        let noisy: Vec<f32> = obs
            .iter()
            .enumerate()
            .map(|(i, v)| v + ((i * 7919) % 13) as f32 - 6.0)
            .collect();
        decode_rware_observation(&spec, &noisy, &truth, &mut rng)
            .validate(&spec)
            .unwrap();
    }
    let mut bad = rware_config(0.5, 1);
    bad.noise.miss_prob = 0.1;
    assert!(
        run(&bad)
            .unwrap_err()
            .to_string()
            .contains("no entity slots to drop (RWARE's); use the flip probability")
    );
}

/// Flips need binary features, which LBF's observations do not have: refused, as
/// RWARE refuses misses, rather than run as noise-free in that kind.
#[test]
fn a_noise_kind_the_observations_cannot_carry_is_refused() {
    let mut bad = config(0.5, 1);
    bad.noise.flip_prob = 0.1;
    let err = run(&bad).unwrap_err().to_string();
    assert!(
        err.contains("no binary features to invert (LBF's); use the miss probability"),
        "{err}"
    );
    // `check` refuses it as `run` does, before any episode.
    assert_eq!(pfmarl::harness::check(&bad).unwrap_err().to_string(), err);
    let mut fine = config(0.5, 1);
    fine.noise.miss_prob = 0.1;
    assert!(pfmarl::harness::check(&fine).is_ok());
    let mut rware = rware_config(0.5, 1);
    rware.noise.flip_prob = 0.1;
    assert!(pfmarl::harness::check(&rware).is_ok());
}

/// RWARE agents run the warehouse heuristic: an LBF heuristic asked for there is
/// refused, not silently replaced.
#[test]
fn an_lbf_heuristic_on_rware_is_refused() {
    let mut cfg = rware_config(0.5, 1);
    cfg.policies = vec![HeuristicKind::H1, HeuristicKind::H4];
    let err = pfmarl::harness::check(&cfg).unwrap_err().to_string();
    assert!(
        err.starts_with("--policy H1,H4: H1-H4 are Level-Based Foraging's"),
        "{err}"
    );
    assert!(pfmarl::harness::check(&rware_config(0.5, 1)).is_ok());
}
