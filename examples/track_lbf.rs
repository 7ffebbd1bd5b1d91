//! Tracks one LBF episode with the particle filter and prints, step by step, the
//! true state beside the filter's MAP and weighted-mode estimates.
//!
//!     cargo run --release --example track_lbf [-- ENV_ID SIGMA SEED]
//!
//! Grids: digits are agents (their index), `*` a food (its level follows in the
//! listing), `.` empty. Agents see only their own noisy partial observation;
//! the filter sees the joint one.

use pfmarl::envs::lbf::heuristics::{HeuristicAgent, HeuristicKind, LbfView};
use pfmarl::envs::lbf::{
    Action, LbfEnv, LbfModel, LbfSpec, LbfState, lbf_obs_layout, parse_lbf_id,
};
use pfmarl::filter::{FilterConfig, NoiseModel, ParticleFilter};
use pfmarl::rng::stream;

fn grid(spec: &LbfSpec, s: &LbfState) -> Vec<String> {
    let mut rows = vec![vec!['.'; spec.cols()]; spec.rows()];
    for f in &s.food {
        rows[f.pos.row][f.pos.col] = '*';
    }
    for (i, p) in s.positions.iter().enumerate() {
        rows[p.row][p.col] = char::from_digit(i as u32 % 10, 10).unwrap_or('?');
    }
    rows.into_iter().map(|r| r.into_iter().collect()).collect()
}

fn same(a: &LbfState, b: &LbfState) -> bool {
    a.positions == b.positions && a.levels == b.levels && a.food == b.food
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let id = args
        .get(1)
        .map_or("Foraging-2s-8x8-2p-2f-v3", String::as_str);
    let sigma: f32 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(0.5);
    let seed: u64 = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(3);
    let spec = match parse_lbf_id(id).map(|c| c.validate()) {
        Ok(Ok(spec)) => spec,
        Ok(Err(e)) => return eprintln!("error: {e}"),
        Err(e) => return eprintln!("error: {e}"),
    };
    let mut env = LbfEnv::new(spec.clone(), seed);
    let n = env.n_agents();
    let len = spec.vector_obs_len();
    let noise = NoiseModel::gaussian(sigma);
    let layout = lbf_obs_layout(&spec);
    let mut noise_rng = stream(seed, 1);
    let mut clean = vec![0.0; n * len];
    let mut joint = vec![0.0; n * len];
    let mut observe = |env: &LbfEnv, joint: &mut [f32], rng: &mut _| {
        env.joint_vector_observation_into(&mut clean);
        noise.apply_joint(&layout, len, &clean, joint, rng);
    };
    observe(&env, &mut joint, &mut noise_rng);
    let model = LbfModel::new(spec.clone()).expect("registered ids fit the kernels");
    let config = FilterConfig {
        particles: 4096,
        seed,
        ..FilterConfig::default()
    };
    let mut filter =
        ParticleFilter::new(model, config, 0, &joint).expect("the default config is valid");
    let mut agents: Vec<_> = (0..n)
        .map(|i| HeuristicAgent::new(HeuristicKind::H1, seed, i as u64))
        .collect();
    let mut view = LbfView::default();
    let (mut map_hits, mut mode_hits, mut steps) = (0, 0, 0);
    println!("{id}, sigma {sigma}, seed {seed}, J = {}", config.particles);
    loop {
        // Agents act on their own noisy observation.
        let actions: Vec<Action> = (0..n)
            .map(|i| {
                view.fill_from_vector_obs(&joint[i * len..(i + 1) * len], &spec);
                agents[i].act(&view, env.valid_actions(i))
            })
            .collect();
        let done = env.step(&actions).expect("one action per agent").terminated;
        observe(&env, &mut joint, &mut noise_rng);
        filter.update(&actions, &joint).unwrap();
        steps += 1;
        let truth = env.state();
        let map = filter.map_estimate();
        let (mode, share) = filter.mode_estimate();
        map_hits += usize::from(same(&map, &truth));
        mode_hits += usize::from(same(&mode, &truth));
        println!();
        println!(
            "step {steps}: actions {:?}  MAP {}  mode {} ({:.0}% of the weight)",
            actions.iter().map(|a| a.name()).collect::<Vec<_>>(),
            if same(&map, &truth) { "exact" } else { "off" },
            if same(&mode, &truth) { "exact" } else { "off" },
            share * 100.0
        );
        println!(
            "{:<w$}   {:<w$}   {:<w$}",
            "truth",
            "MAP",
            "mode",
            w = spec.cols()
        );
        for ((t, m), o) in grid(&spec, &truth)
            .iter()
            .zip(grid(&spec, &map))
            .zip(grid(&spec, &mode))
        {
            println!("{t}   {m}   {o}");
        }
        let levels = |s: &LbfState| {
            format!(
                "{:?} food {:?}",
                s.levels,
                s.food.iter().map(|f| f.level).collect::<Vec<_>>()
            )
        };
        println!(
            "levels: {}   {}   {}",
            levels(&truth),
            levels(&map),
            levels(&mode)
        );
        if done {
            break;
        }
    }
    println!();
    println!("exact estimates: MAP {map_hits}/{steps} steps, mode {mode_hits}/{steps} steps");
}
