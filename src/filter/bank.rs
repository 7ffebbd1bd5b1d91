//! A bank of independent filters, one per env of a vectorised rollout, on the caller
//! and a crew of helper threads.

use super::config::{FilterConfig, FilterConfigError};
use super::crew::Crew;
use super::model::Model;
use super::particle_filter::{CopyCensus, ParticleFilter, Scratch};
use super::phases::PhaseTimes;
use crate::budget::Budget;
use std::marker::PhantomData;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;
use thiserror::Error;

/// Why a bank cannot be built or updated.
#[derive(Debug, Error, PartialEq)]
pub enum BankError {
    /// A bad filter config.
    #[error(transparent)]
    Config(#[from] FilterConfigError),
    /// `filters == 0` or `threads == 0`.
    #[error(
        "a filter bank needs at least one filter and one thread (got {filters} filters, {threads} threads)"
    )]
    Empty {
        /// Filters asked for.
        filters: usize,
        /// Threads asked for.
        threads: usize,
    },
    /// The helper threads could not start.
    #[error("cannot start {threads} threads: {message}")]
    Pool {
        /// Threads asked for.
        threads: usize,
        /// The operating system's error.
        message: String,
    },
    /// An observation value that is NaN or infinite: the logits would be NaN, and the
    /// weights and the selection with them.
    #[error("joint_obs[{index}] is {value}, but observations must be finite")]
    NonFinite {
        /// Where in the buffer.
        index: usize,
        /// The value.
        value: f32,
    },
    /// The bank would not fit the machine (memory or threads).
    #[error(transparent)]
    Budget(#[from] crate::budget::BudgetError),
    /// A joint action or observation buffer of the wrong length.
    #[error("{what} has {got} values but the bank needs {expected}")]
    Length {
        /// Which buffer.
        what: &'static str,
        /// Values needed.
        expected: usize,
        /// Values given.
        got: usize,
    },
}

/// B independent [`ParticleFilter`]s updated in parallel.
///
/// Filter b draws from stream `(config.seed, b)`, and filters share nothing, so
/// every result is bit-identical whatever the thread count.
///
/// The calling thread updates filters itself, beside `threads - 1` helper threads
/// (none for one thread) that the bank owns and keeps awake across short gaps
/// between updates (`crew.rs` says why not rayon).
pub struct FilterBank<M: Model> {
    filters: Vec<ParticleFilter<M>>,
    /// One per thread (the caller's first): the filters hold no scratch.
    per_thread: Vec<PerThread<M::Scratch>>,
    crew: Crew,
    threads: usize,
    /// Whether updates are timed, and the last timed one.
    timing: Option<UpdateTiming>,
    /// Whether [`FilterBank::update`] times each filter update's phases.
    profile: bool,
}

/// What one thread of the bank keeps between updates.
struct PerThread<T> {
    scratch: Scratch<T>,
    /// This thread's share of the update being timed.
    time: ThreadTime,
    /// The phases of this thread's filter updates, since profiling began.
    phases: PhaseTimes,
}

/// One thread's share of a timed update.
#[derive(Clone, Copy, Debug, Default)]
struct ThreadTime {
    filters: usize,
    busy_s: f64,
    done_s: f64,
}

/// Where the time of one bank update went ([`FilterBank::time_updates`]): to tell
/// the filter updates themselves from the bank's hand-out and wait, and a thread that
/// finished late (a stalled vCPU) from the others.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct UpdateTiming {
    /// Seconds from the update's start (after the input checks) to its end.
    pub wall_s: f64,
    /// Seconds inside filter updates, summed over the threads.
    pub busy_s: f64,
    /// Filters updated (all of them but the idle ones, [`FilterBank::update_except`]).
    pub filters: usize,
    /// Threads that could take filters: the caller and the workers woken.
    pub threads: usize,
    /// Seconds from the start to the end of the caller's last filter update (0 if it
    /// updated none).
    pub caller_done_s: f64,
    /// The same for the worker that finished last (`None` when no worker took part:
    /// one thread, or one filter).
    pub workers_done_s: Option<f64>,
}

impl UpdateTiming {
    /// Seconds of one filter update, on average over this update's.
    pub fn filter_s(&self) -> f64 {
        self.busy_s / self.filters.max(1) as f64
    }

    /// Seconds of the update not spent in filter updates, per thread: the hand-out,
    /// the claiming and the wait for the last filter (`wall_s - busy_s / threads`).
    /// With more threads than free cores it also holds the time threads wait for a
    /// core.
    pub fn overhead_s(&self) -> f64 {
        self.wall_s - self.busy_s / self.threads.max(1) as f64
    }

    /// Whether the caller finished its last filter after every worker (so the update
    /// waited on the caller's vCPU, which no hand-out can spare).
    pub fn caller_last(&self) -> bool {
        self.workers_done_s.is_some_and(|w| self.caller_done_s > w)
    }
}

impl<M: Model> FilterBank<M> {
    /// `filters` filters on `threads` threads (the caller and `threads - 1` pool
    /// workers); `first_obs` holds each filter's first joint observation, filter after
    /// filter.
    ///
    /// Refused before anything is allocated if it would not fit the machine
    /// ([`Budget::of_machine`]: its available memory, at most 4 threads per core).
    pub fn new(
        model: M,
        config: FilterConfig,
        filters: usize,
        threads: usize,
        first_obs: &[f32],
    ) -> Result<Self, BankError> {
        Self::with_budget(
            model,
            config,
            filters,
            threads,
            first_obs,
            &Budget::of_machine(),
        )
    }

    /// [`FilterBank::new`] under the limits of `budget`.
    pub fn with_budget(
        model: M,
        config: FilterConfig,
        filters: usize,
        threads: usize,
        first_obs: &[f32],
        budget: &Budget,
    ) -> Result<Self, BankError> {
        config.validate()?;
        if filters == 0 || threads == 0 {
            return Err(BankError::Empty { filters, threads });
        }
        Self::check_fits(
            &model,
            &config,
            filters,
            threads,
            budget,
            "--particles or --filters",
        )?;
        let per = model.n_agents() * model.obs_len();
        check_len("first_obs", filters * per, first_obs.len())?;
        let mut crew = Crew::new(threads - 1).map_err(|e| BankError::Pool {
            threads,
            message: e.to_string(),
        })?;
        let mut built: Vec<Option<Result<ParticleFilter<M>, FilterConfigError>>> =
            (0..filters).map(|_| None).collect();
        for_each_shared(
            &mut crew,
            &mut built,
            &mut vec![(); threads],
            &mut vec![(); threads],
            |_, _, b, slot| {
                *slot = Some(
                    ParticleFilter::new(
                        model.clone(),
                        config,
                        b as u64,
                        &first_obs[b * per..(b + 1) * per],
                    )
                    .map(|mut f| {
                        f.release_scratch();
                        f
                    }),
                );
            },
        );
        let filters = built
            .into_iter()
            .map(|f| f.expect("for_each_shared visits every filter"))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            filters,
            per_thread: (0..threads)
                .map(|_| PerThread {
                    scratch: Scratch::for_model(&model, config.particles),
                    time: ThreadTime::default(),
                    phases: PhaseTimes::default(),
                })
                .collect(),
            crew,
            threads,
            timing: None,
            profile: false,
        })
    }

    /// Whether a bank of `filters` filters of `config` on `threads` threads fits
    /// `budget`; commands call it up front, before they allocate anything else, and
    /// name in `lower` the flags that set the filters and particles.
    pub fn check_fits(
        model: &M,
        config: &FilterConfig,
        filters: usize,
        threads: usize,
        budget: &Budget,
        lower: &str,
    ) -> Result<(), crate::budget::BudgetError> {
        budget.check_threads(threads, "--threads")?;
        budget.check_memory(
            Self::bytes_needed(model, config, filters, threads),
            &format!("{filters} filters x {} particles", config.particles),
            lower,
        )
    }

    /// Bytes a bank of `filters` filters of `config` on `threads` threads holds: each
    /// filter's particles (and second buffer when beta < 1/2) and weights, each
    /// thread's scratch, and the scratch each thread briefly holds while it makes
    /// filters: never below what a bank holds once made, and at most a quarter above
    /// (tests/budget.rs).
    pub fn bytes_needed(model: &M, config: &FilterConfig, filters: usize, threads: usize) -> u64 {
        let j = config.particles as u64;
        let kept = config.kept() as u64;
        // Batches pad their columns (LBF: to an odd multiple of 64 lanes, and aligned).
        let lanes = ((config.particles.div_ceil(64) | 1) * 64 + 64) as u64;
        let batch = model.bytes_per_particle() as u64 * lanes;
        let second = if j - kept > kept { batch + 8 * j } else { 0 };
        // A model with twins keeps each slot's first equal slot, and more scratch.
        let (twins, twin_scratch) = if M::TWINS {
            (4 * j, Scratch::twin_bytes_for(config.particles) as u64)
        } else {
            (0, 0)
        };
        let per_filter =
            batch + second + 4 * j + twins + std::mem::size_of::<ParticleFilter<M>>() as u64;
        let scratch = Scratch::bytes_for(config.particles) as u64 + twin_scratch;
        (filters as u64)
            .saturating_mul(per_filter)
            .saturating_add((threads as u64).saturating_mul(2 * scratch))
    }

    /// Updates every filter: `joint_actions` holds `n_agents` actions per filter and
    /// `joint_obs` one joint observation per filter, filter after filter. Refused,
    /// with no filter changed, if a length is wrong or an observation is not finite.
    pub fn update(
        &mut self,
        joint_actions: &[M::Action],
        joint_obs: &[f32],
    ) -> Result<(), BankError> {
        self.update_except(joint_actions, joint_obs, &[])
    }

    /// [`FilterBank::update`] of every filter but each filter b with `idle[b]` set,
    /// which is left as it is: a finished episode's filter that nothing reads again,
    /// or one about to restart, need not pay for an update (a lock-stepped run's
    /// episodes end at different steps). `idle` may be shorter than the bank (the
    /// filters past it update); every input is checked as `update` checks it.
    pub fn update_except(
        &mut self,
        joint_actions: &[M::Action],
        joint_obs: &[f32],
        idle: &[bool],
    ) -> Result<(), BankError> {
        let Some((n, per)) = self.check_inputs(joint_actions, joint_obs)? else {
            return Ok(());
        };
        // Untimed, an update reads no clock.
        let start = self.timing.is_some().then(|| {
            for t in &mut self.per_thread {
                t.time = ThreadTime::default();
            }
            Instant::now()
        });
        let profile = self.profile;
        let threads = for_each_shared(
            &mut self.crew,
            &mut self.filters,
            &mut self.per_thread,
            &mut vec![(); self.threads],
            |t, _, b, f| {
                if idle.get(b).copied().unwrap_or(false) {
                    return;
                }
                let began = start.is_some().then(Instant::now);
                f.step(
                    &mut t.scratch,
                    &joint_actions[b * n..(b + 1) * n],
                    &joint_obs[b * per..(b + 1) * per],
                    profile.then_some(&mut t.phases),
                );
                if let (Some(start), Some(began)) = (start, began) {
                    let now = Instant::now();
                    t.time.filters += 1;
                    t.time.busy_s += (now - began).as_secs_f64();
                    t.time.done_s = (now - start).as_secs_f64();
                }
            },
        );
        if let (Some(timing), Some(start)) = (&mut self.timing, start) {
            let wall_s = start.elapsed().as_secs_f64();
            let (caller, workers) = self.per_thread[..threads]
                .split_first()
                .expect("the caller is a thread");
            *timing = UpdateTiming {
                wall_s,
                busy_s: self.per_thread.iter().map(|t| t.time.busy_s).sum(),
                filters: self.per_thread.iter().map(|t| t.time.filters).sum(),
                threads,
                caller_done_s: caller.time.done_s,
                workers_done_s: workers.iter().map(|t| t.time.done_s).reduce(f64::max),
            };
        }
        Ok(())
    }

    /// [`FilterBank::update`], then `after(state, b, &filter_b)` for every filter on the
    /// thread that just updated it (while its particles are in that core's cache):
    /// reading estimates this way costs a share of the update on every thread instead
    /// of a pass over all filters on one. `states` holds one state per thread
    /// ([`FilterBank::threads`]). Results are those of `update`, bit for bit; updates
    /// made this way are not timed.
    pub fn update_and_then<S: Send>(
        &mut self,
        joint_actions: &[M::Action],
        joint_obs: &[f32],
        states: &mut [S],
        after: impl Fn(&mut S, usize, &ParticleFilter<M>) + Sync,
    ) -> Result<(), BankError> {
        let Some((n, per)) = self.check_inputs(joint_actions, joint_obs)? else {
            return Ok(());
        };
        if states.len() < self.threads {
            return Err(BankError::Length {
                what: "per-thread states",
                expected: self.threads,
                got: states.len(),
            });
        }
        for_each_shared(
            &mut self.crew,
            &mut self.filters,
            &mut self.per_thread,
            states,
            |t, s, b, f| {
                f.step(
                    &mut t.scratch,
                    &joint_actions[b * n..(b + 1) * n],
                    &joint_obs[b * per..(b + 1) * per],
                    None,
                );
                after(s, b, f);
            },
        );
        Ok(())
    }

    /// The agents and joint-observation length of an update's inputs, checked (None
    /// for a bank without filters).
    fn check_inputs(
        &self,
        joint_actions: &[M::Action],
        joint_obs: &[f32],
    ) -> Result<Option<(usize, usize)>, BankError> {
        let Some(first) = self.filters.first() else {
            return Ok(None);
        };
        let n = first.model().n_agents();
        let per = n * first.model().obs_len();
        check_len("joint_actions", self.filters.len() * n, joint_actions.len())?;
        check_len("joint_obs", self.filters.len() * per, joint_obs.len())?;
        if let Some(index) = joint_obs.iter().position(|x| !x.is_finite()) {
            return Err(BankError::NonFinite {
                index,
                value: joint_obs[index],
            });
        }
        Ok(Some((n, per)))
    }

    /// Times every later update (or stops timing): two clock reads per filter update,
    /// about 0.2% of a reference one. [`FilterBank::last_timing`] tells the last.
    pub fn time_updates(&mut self, on: bool) {
        self.timing = on.then(UpdateTiming::default);
    }

    /// Times the phases of every later filter update of [`FilterBank::update`] (or
    /// stops), from zero: five clock reads per filter update, about 0.5% of a reference
    /// one. [`FilterBank::phase_times`] sums them.
    pub fn time_phases(&mut self, on: bool) {
        self.profile = on;
        for t in &mut self.per_thread {
            t.phases = PhaseTimes::default();
        }
    }

    /// The phases' time over every filter update since [`FilterBank::time_phases`],
    /// summed over the threads.
    pub fn phase_times(&self) -> PhaseTimes {
        let mut sum = PhaseTimes::default();
        for t in &self.per_thread {
            sum.add(&t.phases);
        }
        sum
    }

    /// Where the last update's time went, when updates are timed (all zero before the
    /// first timed update).
    pub fn last_timing(&self) -> Option<UpdateTiming> {
        self.timing
    }

    /// Starts filter `b` afresh for a new episode from its first joint observation.
    ///
    /// Its stream is keyed by `(b, episode)`, so a run stays bit-identical whatever
    /// the thread count and whichever filters reset when.
    pub fn reset_filter(
        &mut self,
        b: usize,
        episode: u64,
        first_obs: &[f32],
    ) -> Result<(), BankError> {
        let Some(old) = self.filters.get(b) else {
            return Err(BankError::Length {
                what: "filter index",
                expected: self.filters.len(),
                got: b,
            });
        };
        let (model, config) = (old.model().clone(), *old.config());
        check_len(
            "first_obs",
            model.n_agents() * model.obs_len(),
            first_obs.len(),
        )?;
        self.filters[b] = fresh_filter(model, config, b, episode, first_obs)?;
        Ok(())
    }

    /// Starts afresh, as [`FilterBank::reset_filter`] does one at a time, every filter
    /// b with `restarts[b] = Some(episode)`, from its first joint observation in
    /// `first_obs` (every filter's, filter after filter, as [`FilterBank::update`]
    /// takes them; the others' are not read). The starts run on the bank's threads:
    /// a start costs dozens of updates, and in a vectorised rollout episodes end
    /// every step. The filters are the same, bit for bit, as one `reset_filter` each.
    /// Refused, with no filter changed, if a length is wrong.
    pub fn reset_filters(
        &mut self,
        restarts: &[Option<u64>],
        first_obs: &[f32],
    ) -> Result<(), BankError> {
        let Some(first) = self.filters.first() else {
            return Ok(());
        };
        check_len("restarts", self.filters.len(), restarts.len())?;
        let per = first.model().n_agents() * first.model().obs_len();
        check_len("first_obs", self.filters.len() * per, first_obs.len())?;
        if restarts.iter().all(Option::is_none) {
            return Ok(());
        }
        let mut failed: Vec<Option<FilterConfigError>> = (0..self.threads).map(|_| None).collect();
        for_each_shared(
            &mut self.crew,
            &mut self.filters,
            &mut failed,
            &mut vec![(); self.threads],
            |failed, _, b, f| {
                let Some(episode) = restarts[b] else { return };
                let obs = &first_obs[b * per..(b + 1) * per];
                match fresh_filter(f.model().clone(), *f.config(), b, episode, obs) {
                    Ok(fresh) => *f = fresh,
                    Err(e) => *failed = Some(e),
                }
            },
        );
        match failed.into_iter().flatten().next() {
            Some(e) => Err(e.into()),
            None => Ok(()),
        }
    }

    /// Starts (from zero) or stops counting, in every filter, the refilled copies that
    /// come out identical to their source ([`ParticleFilter::count_copies`]).
    pub fn count_copies(&mut self, on: bool) {
        for f in &mut self.filters {
            f.count_copies(on);
        }
    }

    /// The copies counted over every filter (`None` when not counting).
    pub fn copy_census(&self) -> Option<CopyCensus> {
        let mut sum: Option<CopyCensus> = None;
        for c in self.filters.iter().filter_map(|f| f.copy_census()) {
            sum.get_or_insert_with(CopyCensus::default).add(c);
        }
        sum
    }

    /// The filters, in order.
    pub fn filters(&self) -> &[ParticleFilter<M>] {
        &self.filters
    }

    /// Threads that update the filters: the caller's and the pool's.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Bytes of per-update scratch the bank holds: one [`Scratch`] per thread, and
    /// whatever its filters hold themselves (the gather indices of a second buffer).
    pub fn scratch_bytes(&self) -> usize {
        self.per_thread
            .iter()
            .map(|t| t.scratch.bytes())
            .sum::<usize>()
            + self
                .filters
                .iter()
                .map(ParticleFilter::scratch_bytes)
                .sum::<usize>()
    }
}

/// Runs `f(a, b, i, &mut items[i])` for every item, on the calling thread and on
/// the crew's workers, each claiming the next unclaimed item as it comes free; `a`
/// and `b` are the running thread's entries of `per_thread_a` and `per_thread_b`
/// (the caller's first). `f` must do the same to an item whichever thread (and
/// states) runs it.
///
/// # Panics
/// If a `per_thread` slice has fewer entries than the threads that take part.
///
/// Returns the threads that took part: the caller and the workers handed the call
/// (none beyond `items.len() - 1`).
///
/// Claiming one item at a time balances the threads to within one item, however late
/// a worker starts or however slow its vCPU runs. Each thread claims from its own
/// part of the items first ([`Claims`]), so from one call to the next a thread mostly
/// runs the same items, and neighbouring items (whose ends may share a cache line)
/// mostly run on one thread.
fn for_each_shared<T: Send, A: Send, B: Send>(
    crew: &mut Crew,
    items: &mut [T],
    per_thread_a: &mut [A],
    per_thread_b: &mut [B],
    f: impl Fn(&mut A, &mut B, usize, &mut T) + Sync,
) -> usize {
    // A worker beyond the items would only be handed nothing to do, and the caller
    // would wait for it to arrive.
    let threads = 1 + crew.workers().min(items.len().saturating_sub(1));
    let fewest = per_thread_a.len().min(per_thread_b.len());
    assert!(fewest >= threads, "{fewest} states for {threads} threads");
    let claims = Claims::new(items.len(), threads);
    let items = SharedSlots::new(items);
    let (a, b) = (
        SharedSlots::new(per_thread_a),
        SharedSlots::new(per_thread_b),
    );
    crew.run(threads - 1, &|thread| {
        // SAFETY: the crew runs each thread index on one thread, once per call.
        let (a, b) = unsafe { (a.get(thread), b.get(thread)) };
        while let Some(i) = claims.next(thread) {
            // SAFETY: `Claims::next` hands each index out once, to one thread.
            let item = unsafe { items.get(i) };
            f(a, b, i, item);
        }
    });
    threads
}

/// Filter `b` of a bank started afresh for episode `episode`, on stream
/// `(episode << 32) | b`: keyed by both, so a run is bit-identical whatever the
/// thread count and whichever filters restart when.
fn fresh_filter<M: Model>(
    model: M,
    config: FilterConfig,
    b: usize,
    episode: u64,
    first_obs: &[f32],
) -> Result<ParticleFilter<M>, FilterConfigError> {
    let stream_index = (episode << 32) | b as u64;
    let mut fresh = ParticleFilter::new(model, config, stream_index, first_obs)?;
    fresh.release_scratch();
    Ok(fresh)
}

/// The most parts [`Claims`] splits the items into; more threads share parts.
const PARTS: usize = 16;

/// A part's cursor on a cache line of its own, so that threads claiming from their
/// own parts do not contend for one line.
#[repr(align(64))]
struct Cursor(AtomicUsize);

/// The items `0..len` in contiguous parts, one per thread (up to [`PARTS`]): a thread
/// claims the next item of its own part and, once that has run out, of the others in
/// turn. Each index is handed out once.
struct Claims {
    cursors: [Cursor; PARTS],
    ends: [usize; PARTS],
    parts: usize,
}

impl Claims {
    fn new(len: usize, threads: usize) -> Self {
        let parts = threads.clamp(1, PARTS);
        Self {
            cursors: std::array::from_fn(|p| Cursor(AtomicUsize::new(p.min(parts) * len / parts))),
            ends: std::array::from_fn(|p| (p + 1).min(parts) * len / parts),
            parts,
        }
    }

    /// The next unclaimed index for `thread`, None once every one is claimed. An
    /// index is claimed by one atomic add on its part's cursor, which only grows, so
    /// no index is handed out twice; ordering is not needed for that (one location's
    /// read-modify-writes are totally ordered), and the items' data is published by
    /// the crew's call and its return.
    fn next(&self, thread: usize) -> Option<usize> {
        let home = thread % self.parts;
        (0..self.parts).find_map(|k| {
            let p = (home + k) % self.parts;
            let cursor = &self.cursors[p].0;
            // A part that has run out stays so: a read spares its line a write.
            if cursor.load(Ordering::Relaxed) >= self.ends[p] {
                return None;
            }
            let i = cursor.fetch_add(1, Ordering::Relaxed);
            (i < self.ends[p]).then_some(i)
        })
    }
}

/// Entries of a slice handed out to threads that run at the same time, each entry
/// to one thread at a time (a thread's own state, or an item it claimed).
struct SharedSlots<'a, S> {
    first: *mut S,
    len: usize,
    slice: PhantomData<&'a mut [S]>,
}

// SAFETY: each entry is reached by one thread at a time (the contract of `get`), so
// sharing the slots is sending `&mut S` to that thread, which `S: Send` allows.
unsafe impl<S: Send> Sync for SharedSlots<'_, S> {}

impl<'a, S> SharedSlots<'a, S> {
    fn new(slice: &'a mut [S]) -> Self {
        Self {
            first: slice.as_mut_ptr(),
            len: slice.len(),
            slice: PhantomData,
        }
    }

    /// Entry `i`.
    ///
    /// # Safety
    /// No other thread may hold entry `i` while the returned borrow lives.
    #[allow(clippy::mut_from_ref)]
    unsafe fn get(&self, i: usize) -> &mut S {
        assert!(i < self.len, "entry {i} of {}", self.len);
        // SAFETY: in bounds (checked), the slice is borrowed mutably for 'a, and the
        // caller guarantees this entry is not shared.
        unsafe { &mut *self.first.add(i) }
    }
}

fn check_len(what: &'static str, expected: usize, got: usize) -> Result<(), BankError> {
    if expected == got {
        Ok(())
    } else {
        Err(BankError::Length {
            what,
            expected,
            got,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn claims_hand_out_every_index_once_own_part_first() {
        for threads in [1, 2, 3, 16, 20] {
            for len in [0, 1, 5, 64, 100] {
                let claims = Claims::new(len, threads);
                let parts = threads.min(PARTS);
                // Each thread's first claim is the start of its own part (while the part
                // has items).
                for t in 0..parts {
                    let (start, end) = (t * len / parts, (t + 1) * len / parts);
                    if start < end {
                        assert_eq!(claims.next(t), Some(start), "{threads} threads, {len}");
                    }
                }
                // Then the threads in a scrambled order until none is left.
                let mut seen = vec![0u32; len];
                for t in 0..parts {
                    let start = t * len / parts;
                    if start < (t + 1) * len / parts {
                        seen[start] += 1;
                    }
                }
                let mut k = 0usize;
                while let Some(i) = claims.next(k * 7 % threads) {
                    seen[i] += 1;
                    k += 1;
                }
                assert!(
                    seen.iter().all(|&c| c == 1),
                    "{threads} threads, {len}: {seen:?}"
                );
                assert!((0..threads).all(|t| claims.next(t).is_none()));
            }
        }
    }

    #[test]
    fn for_each_shared_visits_every_item_once_with_its_index() {
        for workers in [0, 1, 3] {
            let mut crew = Crew::new(workers).unwrap();
            for len in [0, 1, 7, 100] {
                // Each item counts its visits and records the index it was given.
                let mut items: Vec<(usize, usize)> = vec![(0, usize::MAX); len];
                // Each thread's states count the items it ran.
                let (mut ran, mut ran_too) = (vec![0usize; workers + 1], vec![0u32; workers + 1]);
                let threads = for_each_shared(
                    &mut crew,
                    &mut items,
                    &mut ran,
                    &mut ran_too,
                    |ran, ran_too, i, item| {
                        *ran += 1;
                        *ran_too += 1;
                        item.0 += 1;
                        item.1 = i;
                    },
                );
                for (i, &(visits, index)) in items.iter().enumerate() {
                    assert_eq!((visits, index), (1, i), "len {len}, item {i}");
                }
                assert_eq!(ran.iter().sum::<usize>(), len);
                assert!(ran.iter().map(|&r| r as u32).eq(ran_too.iter().copied()));
                assert_eq!(threads, 1 + workers.min(len.saturating_sub(1)));
                assert!(ran[threads..].iter().all(|&r| r == 0));
            }
        }
    }

    #[test]
    fn one_item_runs_on_the_caller_alone() {
        let mut crew = Crew::new(1).unwrap();
        let mut items = [None; 1];
        let threads = for_each_shared(
            &mut crew,
            &mut items,
            &mut [()],
            &mut [()],
            |_, _, _, item| *item = Some(std::thread::current().id()),
        );
        assert_eq!((threads, items), (1, [Some(std::thread::current().id())]));
    }

    #[test]
    fn for_each_shared_uses_the_workers() {
        // Items that each take a while: with one worker beside the caller, both
        // threads should take some (the claiming balances them).
        let mut crew = Crew::new(1).unwrap();
        let mut items: Vec<Option<std::thread::ThreadId>> = vec![None; 40];
        // Each state records the threads that used it: one each, the caller's first.
        let mut users: Vec<Vec<std::thread::ThreadId>> = vec![Vec::new(); 2];
        for_each_shared(
            &mut crew,
            &mut items,
            &mut users,
            &mut [(), ()],
            |users, _, _, item| {
                std::thread::sleep(std::time::Duration::from_millis(2));
                let me = std::thread::current().id();
                *item = Some(me);
                if !users.contains(&me) {
                    users.push(me);
                }
            },
        );
        let caller = std::thread::current().id();
        let by_caller = items.iter().filter(|t| **t == Some(caller)).count();
        assert!(items.iter().all(Option::is_some));
        assert!(
            by_caller > 0 && by_caller < items.len(),
            "{by_caller} of {} items on the caller",
            items.len()
        );
        assert_eq!(users[0], [caller]);
        assert_eq!(users[1].len(), 1);
        assert_ne!(users[1][0], caller);
    }
}
