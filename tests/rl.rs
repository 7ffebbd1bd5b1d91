//! The learner: gradients against finite differences, Adam against a hand-computed
//! step, checkpoints, and a short seeded training run that clearly beats random play.

use pfmarl::filter::{FilterConfig, NoiseModel};
use pfmarl::harness::Condition;
use pfmarl::rl::adam::{Adam, clip_grad_norm};
use pfmarl::rl::mlp::{Mlp, MlpCache};
use pfmarl::rl::ppo::{Checkpoint, PpoAgent, PpoConfig, gae, policy_loss};
use pfmarl::rl::train::{FilteredInput, Runner, TrainConfig, evaluate, train};
use pfmarl::rng::stream;

/// Central differences in f64 of a scalar function of the parameters.
fn numeric_grad(params: &[f32], f: &dyn Fn(&[f32]) -> f64, h: f32) -> Vec<f64> {
    (0..params.len())
        .map(|k| {
            let mut p = params.to_vec();
            p[k] += h;
            let up = f(&p);
            p[k] -= 2.0 * h;
            let down = f(&p);
            (up - down) / (2.0 * f64::from(h))
        })
        .collect()
}

fn assert_close(analytic: &[f32], numeric: &[f64], tol: f64) {
    for (k, (a, n)) in analytic.iter().zip(numeric).enumerate() {
        let a = f64::from(*a);
        assert!(
            (a - n).abs() <= tol * (1.0 + n.abs()),
            "entry {k}: analytic {a}, numeric {n}"
        );
    }
}

#[test]
fn mlp_gradients_match_finite_differences() {
    let mut rng = stream(1, 1);
    let net = Mlp::new(&[5, 7, 6, 3], 1.0, &mut rng);
    let rows = 4;
    let x: Vec<f32> = (0..rows * 5)
        .map(|i| ((i * 37 % 11) as f32 - 5.0) / 4.0)
        .collect();
    let w: Vec<f32> = (0..rows * 3)
        .map(|i| ((i * 13 % 7) as f32 - 3.0) / 3.0)
        .collect();
    // Loss = sum_ij w_ij * out_ij, so dLoss/dout = w.
    let loss = |params: &[f32]| {
        let net = Mlp {
            sizes: net.sizes.clone(),
            params: params.to_vec(),
        };
        let mut cache = MlpCache::default();
        let out = net.forward(&x, rows, &mut cache);
        out.iter()
            .zip(&w)
            .map(|(o, w)| f64::from(*o) * f64::from(*w))
            .sum::<f64>()
    };
    let mut cache = MlpCache::default();
    net.forward(&x, rows, &mut cache);
    let mut grad = vec![0.0f32; net.n_params()];
    net.backward(&mut cache, &w, &mut grad);
    assert_close(&grad, &numeric_grad(&net.params, &loss, 1e-2), 2e-3);
}

#[test]
fn ppo_loss_gradient_matches_finite_differences() {
    let (rows, k) = (6, 4);
    let logits: Vec<f32> = (0..rows * k)
        .map(|i| ((i * 29 % 13) as f32 - 6.0) / 5.0)
        .collect();
    let actions = [0, 3, 1, 2, 2, 0];
    let adv = [1.0, -0.5, 2.0, -1.5, 0.3, 0.8];
    // Old log-probs near the current ones, some beyond the clip range, so both branches occur.
    let mut g = vec![0.0f32; rows * k];
    let old: Vec<f32> = {
        let mut tmp = vec![0.0f32; rows * k];
        policy_loss(&logits, &actions, &[0.0; 6], &adv, k, 0.2, 0.0, &mut tmp);
        (0..rows)
            .map(|r| {
                let z = &logits[r * k..(r + 1) * k];
                let lse = z.iter().map(|v| v.exp()).sum::<f32>().ln();
                z[actions[r]] - lse + [0.05, -0.4, 0.1, 0.5, -0.05, 0.0][r]
            })
            .collect()
    };
    let (_, _, clip_frac) = policy_loss(&logits, &actions, &old, &adv, k, 0.2, 0.01, &mut g);
    assert!(
        clip_frac > 0.0 && clip_frac < 1.0,
        "both branches are exercised ({clip_frac})"
    );
    let f = |z: &[f32]| {
        let mut scratch = vec![0.0f32; rows * k];
        f64::from(policy_loss(z, &actions, &old, &adv, k, 0.2, 0.01, &mut scratch).0)
    };
    assert_close(&g, &numeric_grad(&logits, &f, 1e-3), 5e-3);
}

#[test]
fn adam_takes_the_hand_computed_step() {
    let mut adam = Adam::new(2, 0.1);
    let mut p = [1.0f32, -2.0];
    adam.step(&mut p, &[0.5, -4.0]);
    // Step 1: m_hat = g, v_hat = g^2, so each parameter moves by lr * g / (|g| + eps).
    let expect = |p0: f32, g: f32| p0 - 0.1 * g / (g.abs() + 1e-5);
    assert!(
        (p[0] - expect(1.0, 0.5)).abs() < 1e-6 && (p[1] - expect(-2.0, -4.0)).abs() < 1e-6,
        "{p:?}"
    );
    // Step 2 with g = (1, 0): m = (0.9*0.5*0.1+0.1, -0.4*0.9), bias-corrected by 1 - 0.9^2 ...
    adam.step(&mut p, &[1.0, 0.0]);
    let m = [0.1 * 0.9 * 0.5 + 0.1 * 1.0f64, 0.1 * 0.9 * -4.0];
    let v = [0.001 * 0.999 * 0.25 + 0.001 * 1.0f64, 0.001 * 0.999 * 16.0];
    let (c1, c2) = (1.0 - 0.81f64, 1.0 - 0.999f64 * 0.999);
    let first = [f64::from(expect(1.0, 0.5)), f64::from(expect(-2.0, -4.0))];
    for i in 0..2 {
        let want = first[i] - 0.1 * (m[i] / c1) / ((v[i] / c2).sqrt() + 1e-5);
        assert!(
            (f64::from(p[i]) - want).abs() < 1e-5,
            "param {i}: {} vs {want}",
            p[i]
        );
    }
    let mut g = [3.0f32, 4.0];
    assert_eq!(clip_grad_norm(&mut g, 1.0), 5.0);
    assert!((g[0] - 0.6).abs() < 1e-6 && (g[1] - 0.8).abs() < 1e-6);
}

#[test]
fn gae_matches_a_hand_computed_case() {
    let (mut adv, mut ret) = ([0.0f32; 3], [0.0f32; 3]);
    gae(
        &[1.0, 0.0, 2.0],
        &[0.5, 0.5, 0.5],
        &[false, true, false],
        1.0,
        0.9,
        0.8,
        &mut adv,
        &mut ret,
    );
    // t=2: 2 + 0.9*1 - 0.5 = 2.4; t=1 (done): 0 - 0.5 = -0.5; t=0: 1 + 0.45 - 0.5 + 0.72*(-0.5) = 0.59.
    let want = [0.59f32, -0.5, 2.4];
    for t in 0..3 {
        assert!((adv[t] - want[t]).abs() < 1e-6, "{adv:?}");
        assert!((ret[t] - (want[t] + 0.5)).abs() < 1e-6);
    }
}

#[test]
fn checkpoints_round_trip() {
    let mut rng = stream(2, 2);
    let mut agent = PpoAgent::new(PpoConfig::default(), 9, 2, 6, &mut rng);
    agent.norm.update(&[1.0; 18], 9);
    let text =
        serde_json::to_string(&agent.checkpoint("Foraging-8x8-2p-2f-v3", "oracle", 10)).unwrap();
    let back: Checkpoint = serde_json::from_str(&text).unwrap();
    let mut restored = PpoAgent::from_checkpoint(&back).unwrap();
    let mut inputs = Vec::new();
    agent.inputs(&[0.5; 18], &[0, 1], &mut inputs);
    let mut inputs2 = Vec::new();
    restored.inputs(&[0.5; 18], &[0, 1], &mut inputs2);
    assert_eq!(inputs, inputs2);
    assert_eq!(agent.logits(&inputs, 2), restored.logits(&inputs2, 2));
    assert_eq!(agent.values(&inputs, 2), restored.values(&inputs2, 2));
    let mut bad = back.clone();
    bad.actor.params.pop();
    assert!(PpoAgent::from_checkpoint(&bad).is_err());
}

#[test]
fn a_short_training_run_beats_random_play() {
    let cfg = TrainConfig {
        env: "Foraging-8x8-2p-2f-v3".into(),
        condition: Condition::Oracle,
        noise: NoiseModel::gaussian(0.0),
        steps: 60_000,
        envs: 16,
        seed: 3,
        threads: 1,
        filter: FilterConfig::default(),
        filtered_input: FilteredInput::Map,
        ppo: PpoConfig::default(),
        eval_episodes: 64,
        progress: false,
    };
    let (_, report) = train(&cfg).unwrap();
    let mut untrained = PpoAgent::new(
        PpoConfig::default(),
        report_obs_len(),
        2,
        6,
        &mut stream(9, 9),
    );
    let random = evaluate(
        &mut untrained,
        &cfg.env,
        Condition::Oracle,
        cfg.noise,
        cfg.filter,
        FilteredInput::Map,
        64,
        1 << 41,
        1,
    )
    .map(|returns| pfmarl::harness::stats::MeanCi::of(&returns))
    .unwrap();
    eprintln!(
        "trained {} {:?}, untrained {} {:?}",
        report.final_return, report.final_ci95, random.mean, random.ci95
    );
    assert!(
        report.final_ci95[0] > random.ci95[1],
        "trained {:?} vs random {:?}",
        report.final_ci95,
        random.ci95
    );
    assert!(report.final_return > 2.0 * random.mean);
    // The same seed gives the same run.
    let (_, again) = train(&cfg).unwrap();
    assert_eq!(again.final_return, report.final_return);
    assert_eq!(again.curve.len(), report.curve.len());
}

fn report_obs_len() -> usize {
    pfmarl::envs::lbf::parse_lbf_id("Foraging-8x8-2p-2f-v3")
        .unwrap()
        .validate()
        .unwrap()
        .vector_obs_len()
}

#[test]
fn rware_training_runs_and_repeats_under_the_filter() {
    let cfg = TrainConfig {
        env: "rware-tiny-2ag-v2".into(),
        condition: Condition::Filtered,
        noise: NoiseModel::gaussian(0.5),
        steps: 4_096,
        envs: 4,
        seed: 1,
        threads: 2,
        filter: FilterConfig {
            particles: 64,
            ..FilterConfig::default()
        },
        filtered_input: FilteredInput::Mean(8),
        ppo: PpoConfig {
            rollout: 32,
            ..PpoConfig::default()
        },
        eval_episodes: 2,
        progress: false,
    };
    let (agent, a) = train(&cfg).unwrap();
    let (_, b) = train(&TrainConfig {
        threads: 1,
        ..cfg.clone()
    })
    .unwrap();
    assert_eq!(agent.n_actions, 5);
    assert_eq!(a.env_steps, 4_096);
    let curve = |r: &pfmarl::rl::train::TrainReport| {
        r.curve
            .iter()
            .map(|p| (p.stats.policy_loss.to_bits(), p.stats.value_loss.to_bits()))
            .collect::<Vec<_>>()
    };
    assert_eq!(curve(&a), curve(&b), "1 and 2 threads train identically");
    assert_eq!(a.final_return, b.final_return);
}

/// Policy inputs of `steps` lock steps of a filtered runner under fixed random actions.
fn filtered_inputs(id: &str, input: FilteredInput, steps: usize) -> Vec<Vec<f32>> {
    let filter = FilterConfig {
        particles: 128,
        ..FilterConfig::default()
    };
    let noise = NoiseModel::gaussian(0.7);
    let mut runner = Runner::new(id, Condition::Filtered, noise, filter, input, 3, 1, 5).unwrap();
    let rows = 3 * runner.n_agents();
    let mut obs = vec![0.0f32; rows * runner.obs_len()];
    let (mut rewards, mut dones, mut finished) = (vec![0.0; rows], vec![false; 3], Vec::new());
    let mut out = Vec::new();
    for t in 0..steps {
        runner.policy_obs(&mut obs);
        out.push(obs.clone());
        let picks: Vec<usize> = (0..rows)
            .map(|r| (t * 7 + r * 3) % runner.n_actions())
            .collect();
        runner
            .step(&picks, &mut rewards, &mut dones, &mut finished)
            .unwrap();
    }
    out
}

#[test]
fn the_mean_input_of_one_particle_is_the_map_input() {
    for id in ["Foraging-2s-8x8-2p-2f-v3", "rware-tiny-2ag-v2"] {
        let map = filtered_inputs(id, FilteredInput::Map, 30);
        assert_eq!(filtered_inputs(id, FilteredInput::Mean(1), 30), map, "{id}");
        // More particles give a different, softer input: some entries fall between
        // the values an exact observation can take.
        let mean = filtered_inputs(id, FilteredInput::Mean(16), 30);
        assert_ne!(mean, map, "{id}");
        assert!(
            mean.iter().flatten().any(|v| v.fract() != 0.0),
            "{id}: no averaged entry"
        );
    }
}

#[test]
fn filtered_inputs_parse_and_refuse_bad_ones() {
    assert_eq!("map".parse::<FilteredInput>(), Ok(FilteredInput::Map));
    assert_eq!("MEAN".parse::<FilteredInput>(), Ok(FilteredInput::Mean(32)));
    assert_eq!(
        "mean:5".parse::<FilteredInput>(),
        Ok(FilteredInput::Mean(5))
    );
    for bad in ["mean:0", "mean:", "mean:x", "mode", ""] {
        let err = bad.parse::<FilteredInput>().unwrap_err().to_string();
        assert!(err.contains("expected map, mean or mean:K"), "{bad}: {err}");
    }
    assert_eq!(FilteredInput::Mean(5).name(), "mean:5");
}

/// A truncated episode's final input is the observation of the env's final state,
/// kept before the env resets: checked against the same env stepped on its own.
#[test]
fn a_truncated_episode_keeps_its_final_input() {
    use pfmarl::testbed::{AnyTestBed, TestBed, resolve};
    let id = "rware-tiny-2ag-v2";
    let Ok(AnyTestBed::Rware(bed)) = resolve(id) else {
        panic!("{id} resolves to the warehouse")
    };
    let noise = NoiseModel::gaussian(0.0);
    let mut runner = Runner::new(
        id,
        Condition::Oracle,
        noise,
        FilterConfig::default(),
        FilteredInput::Map,
        2,
        1,
        7,
    )
    .unwrap();
    runner.keep_final_inputs(true);
    let (n, len) = (runner.n_agents(), runner.obs_len());
    let mut alone: Vec<_> = (0..2)
        .map(|e| bed.make_env(pfmarl::rng::episode_seed(7, e)))
        .collect();
    let (mut rewards, mut dones, mut finished) = (vec![0.0; 2 * n], vec![false; 2], Vec::new());
    let mut own = vec![0.0; n];
    let mut obs = vec![0.0f32; 2 * n * len];
    let limit = bed.max_episode_steps();
    for t in 0..limit {
        let picks: Vec<usize> = (0..2 * n).map(|r| (t * 3 + r) % 5).collect();
        runner
            .step(&picks, &mut rewards, &mut dones, &mut finished)
            .unwrap();
        for (e, env) in alone.iter_mut().enumerate() {
            let (_, end) = bed.step(env, &picks[e * n..(e + 1) * n], &mut own).unwrap();
            assert_eq!(runner.last_ends()[e], end, "step {t}");
        }
    }
    let mut want = vec![0.0f32; n * len];
    runner.policy_obs(&mut obs);
    for (e, env) in alone.iter().enumerate() {
        let end = runner.last_ends()[e];
        assert!(
            end.truncated && !end.terminated,
            "the warehouse's limit is a cut"
        );
        bed.observe(env, &mut want);
        let per = n * len;
        assert_eq!(runner.final_inputs()[e * per..(e + 1) * per], want[..]);
        // The runner has moved on to the next episode.
        assert_ne!(obs[e * per..(e + 1) * per], want[..]);
    }
}

/// The time-limit rule: LBF's default is terminal (bit for bit the explicit rule),
/// RWARE's is bootstrap, and the other rule trains differently on each.
#[test]
fn the_time_limit_rule_defaults_by_family_and_changes_training() {
    use pfmarl::rl::ppo::TimeLimit;
    let curve = |r: &pfmarl::rl::train::TrainReport| {
        r.curve
            .iter()
            .map(|p| (p.stats.policy_loss.to_bits(), p.stats.value_loss.to_bits()))
            .collect::<Vec<_>>()
    };
    for (id, steps, default) in [
        ("Foraging-8x8-2p-2f-v3", 4_096, TimeLimit::Terminal),
        ("rware-tiny-2ag-v2", 4_096, TimeLimit::Bootstrap),
    ] {
        let cfg = |time_limit| TrainConfig {
            env: id.into(),
            condition: Condition::Oracle,
            noise: NoiseModel::gaussian(0.0),
            steps,
            envs: 4,
            seed: 2,
            threads: 1,
            filter: FilterConfig::default(),
            filtered_input: FilteredInput::Map,
            ppo: PpoConfig {
                rollout: 32,
                time_limit,
                ..PpoConfig::default()
            },
            eval_episodes: 2,
            progress: false,
        };
        let (_, by_default) = train(&cfg(None)).unwrap();
        let (_, same) = train(&cfg(Some(default))).unwrap();
        let other = match default {
            TimeLimit::Terminal => TimeLimit::Bootstrap,
            TimeLimit::Bootstrap => TimeLimit::Terminal,
        };
        let (_, changed) = train(&cfg(Some(other))).unwrap();
        assert_eq!(by_default.time_limit, default, "{id}");
        assert_eq!(curve(&by_default), curve(&same), "{id}");
        assert_ne!(curve(&by_default), curve(&changed), "{id}");
    }
}
