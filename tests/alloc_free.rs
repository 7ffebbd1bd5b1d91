//! A steady-state filter update allocates nothing (counted by a global allocator).

use pfmarl::envs::lbf::{Action, LbfEnv, LbfModel, lbf_obs_layout, parse_lbf_id};
use pfmarl::filter::{FilterBank, FilterConfig, NoiseModel, ParticleFilter};
use pfmarl::rng::stream;
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator unchanged; only counts the calls.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: the caller upholds `alloc`'s contract, passed through as is.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System.alloc` with this layout (see `alloc`).
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: as for `alloc` and `dealloc`.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn update_allocates_nothing_in_steady_state() {
    let spec = parse_lbf_id("Foraging-2s-10x10-3p-3f-v3")
        .unwrap()
        .validate()
        .unwrap();
    let model = LbfModel::new(spec.clone()).unwrap();
    let env = LbfEnv::new(spec.clone(), 4);
    let len = spec.vector_obs_len();
    let mut obs = vec![0.0; 3 * len];
    let mut clean = vec![0.0; len];
    let mut rng = stream(1, 1);
    for a in 0..3 {
        env.vector_observation_into(a, &mut clean);
        NoiseModel::gaussian(0.5).apply(
            &lbf_obs_layout(&spec),
            &clean,
            &mut obs[a * len..(a + 1) * len],
            &mut rng,
        );
    }
    let actions = [Action::North, Action::West, Action::Load];
    let config = FilterConfig {
        particles: 1000,
        ..FilterConfig::default()
    };
    let mut filter = ParticleFilter::new(model.clone(), config, 0, &obs).unwrap();
    filter.update(&actions, &obs);
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    for _ in 0..50 {
        filter.update(&actions, &obs);
    }
    assert_eq!(
        ALLOCATIONS.load(Ordering::Relaxed) - before,
        0,
        "allocations in 50 updates"
    );

    // The bank on one thread too (rayon's own bookkeeping may allocate on other threads).
    let joint: Vec<f32> = obs.iter().cycle().take(4 * obs.len()).copied().collect();
    let all_actions: Vec<Action> = actions.iter().cycle().take(12).copied().collect();
    let mut bank = FilterBank::new(model, config, 4, 1, &joint).unwrap();
    bank.update(&all_actions, &joint).unwrap();
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    for _ in 0..20 {
        bank.update(&all_actions, &joint).unwrap();
    }
    let per_update = (ALLOCATIONS.load(Ordering::Relaxed) - before) / 20;
    assert_eq!(per_update, 0, "allocations per bank update");
}
