//! Resource limits: a bank's memory estimate against what it really allocates, the
//! refusals, and a flat memory profile over many episodes with resets.

use pfmarl::alloc_count::{CountingAllocator, live_bytes};
use pfmarl::budget::{Budget, BudgetError};
use pfmarl::envs::lbf::{LbfModel, parse_lbf_id};
use pfmarl::envs::rware::{RwareModel, parse_rware_id};
use pfmarl::filter::{BankError, FilterBank, FilterConfig, Model, NoiseModel};
use pfmarl::runner::{Condition, EstimateKind, StepBuffers, VecConfig, VecRunner};
use pfmarl::testbed::{Lbf, TestBed};
use std::sync::Mutex;

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

/// The tests measure process-wide bytes, so they take turns.
static SERIAL: Mutex<()> = Mutex::new(());

fn lbf_model() -> LbfModel {
    LbfModel::new(
        parse_lbf_id("Foraging-2s-8x8-2p-2f-v3")
            .unwrap()
            .validate()
            .unwrap(),
    )
    .unwrap()
}

/// Live bytes a bank adds, against its estimate: never below, at most 25% above
/// (the estimate also counts the scratch each thread holds while it makes filters).
fn estimate_holds<M: Model>(model: M, config: FilterConfig, filters: usize, threads: usize) {
    let per = model.n_agents() * model.obs_len();
    let obs = vec![0.0f32; filters * per];
    let want = FilterBank::bytes_needed(&model, &config, filters, threads) as f64;
    let before = live_bytes();
    let bank = FilterBank::new(model, config, filters, threads, &obs).unwrap();
    let got = (live_bytes() - before) as f64;
    drop(bank);
    assert!(
        (1.0..=1.25).contains(&(want / got)),
        "estimate {want} against {got} allocated ({filters} x {}, beta {})",
        config.particles,
        config.beta
    );
}

#[test]
fn the_bank_estimate_covers_its_allocation_within_a_quarter() {
    let _turn = SERIAL.lock().unwrap();
    for (particles, beta) in [(4096, 0.5), (1000, 0.25), (65536, 0.75)] {
        let config = FilterConfig {
            particles,
            beta,
            ..FilterConfig::default()
        };
        estimate_holds(lbf_model(), config, 16, 1);
        estimate_holds(lbf_model(), config, 16, 2);
        let rware = parse_rware_id("rware-tiny-2ag-v2")
            .unwrap()
            .build()
            .unwrap();
        estimate_holds(RwareModel::new(rware).unwrap(), config, 8, 2);
    }
}

#[test]
fn a_bank_that_cannot_fit_is_refused_before_it_allocates() {
    let _turn = SERIAL.lock().unwrap();
    let config = FilterConfig {
        particles: 1_000_000_000,
        ..FilterConfig::default()
    };
    let before = live_bytes();
    let err = FilterBank::new(lbf_model(), config, 64, 2, &vec![0.0; 64 * 24])
        .err()
        .unwrap();
    assert!(
        live_bytes() < before + (1 << 20),
        "it allocated before refusing"
    );
    let text = err.to_string();
    assert!(
        text.starts_with("64 filters x 1000000000 particles need about ")
            && text.contains("available; lower --particles or --filters"),
        "{text}"
    );
    let small = Budget::with_memory(1 << 20);
    let err = FilterBank::with_budget(
        lbf_model(),
        FilterConfig::default(),
        64,
        1,
        &vec![0.0; 64 * 24],
        &small,
    )
    .err()
    .unwrap();
    assert!(
        matches!(
            err,
            BankError::Budget(BudgetError::Memory {
                overridden: true,
                ..
            })
        ),
        "{err}"
    );
    assert!(
        err.to_string()
            .contains("the memory limit is 1.0 MB (--max-memory)"),
        "{err}"
    );
    let err = FilterBank::new(
        lbf_model(),
        FilterConfig::default(),
        4,
        100_000,
        &vec![0.0; 4 * 24],
    )
    .err()
    .unwrap();
    assert!(
        err.to_string().contains("100000 threads is more than 4x"),
        "{err}"
    );
}

#[test]
fn memory_stays_flat_over_many_episodes_with_resets() {
    let _turn = SERIAL.lock().unwrap();
    let mut o = serde_json::Map::new();
    o.insert("max_episode_steps".into(), 6.into());
    let pfmarl::testbed::AnyTestBed::Lbf(bed) =
        pfmarl::testbed::resolve_with("Foraging-2s-8x8-2p-2f-v3", &o).unwrap()
    else {
        panic!("not LBF")
    };
    let bed: Lbf = bed;
    let (b, n, len, a) = (8, bed.n_agents(), bed.obs_len(), bed.n_actions());
    let mut runner = VecRunner::new(
        bed,
        VecConfig {
            envs: b,
            condition: Condition::Filtered,
            noise: NoiseModel::gaussian(0.5),
            filter: FilterConfig {
                particles: 512,
                ..FilterConfig::default()
            },
            estimate: EstimateKind::Map,
            mask: pfmarl::runner::MaskSource::Env,
            seed: 3,
            threads: 2,
            max_memory: None,
        },
    )
    .unwrap();
    let (mut obs, mut clean) = (vec![0.0; b * n * len], vec![0.0; b * n * len]);
    let (mut rewards, mut term, mut trunc) = (vec![0.0; b * n], vec![false; b], vec![false; b]);
    let mut mask = vec![false; b * n * a];
    let mut out = StepBuffers {
        obs: &mut obs,
        clean: &mut clean,
        rewards: &mut rewards,
        terminated: &mut term,
        truncated: &mut trunc,
        action_mask: &mut mask,
    };
    runner.reset(Some(3), &mut out).unwrap();
    let picks: Vec<usize> = (0..b * n).map(|k| k % a).collect();
    let mut episodes = 0;
    let mut warm = 0;
    // 7 steps per episode (6 and the reset step): 2100 steps are 300 episodes per env.
    for step in 0..2100 {
        runner.step(&picks, &mut out).unwrap();
        episodes += out
            .truncated
            .iter()
            .chain(out.terminated.iter())
            .filter(|&&e| e)
            .count();
        if step == 210 {
            warm = live_bytes();
        }
    }
    let end = live_bytes();
    assert!(episodes >= 8 * 250, "{episodes} episodes");
    assert!(
        end.abs_diff(warm) < 64 * 1024,
        "live bytes moved from {warm} to {end} over {episodes} episodes"
    );
}
