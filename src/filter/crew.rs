//! The bank's helper threads: a fixed crew that waits for each call by spinning
//! briefly, then yielding, then parking, while the calling thread works beside it.
//!
//! Why not a rayon pool: a bank update is one fork-join over whole filters, called
//! back to back (natively) or with tens of microseconds of Python between calls.
//! rayon's `Scope::spawn` boxes every job (the one allocation of a bank update), and
//! its idle workers park within microseconds, so a caller that returns after a
//! Python round trip pays a futex wake per update (docs/filter.md, Threads, has the
//! figures). The crew hands a call out with one atomic store per worker,
//! allocates nothing per call, and keeps its workers awake across short gaps.

use std::cell::UnsafeCell;
use std::panic::{self, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::{self, JoinHandle, Thread};
use std::time::{Duration, Instant};

/// A call's work with its borrow's lifetime erased while it is published; the
/// argument is the running thread's index (0 for the caller, 1.. for the workers).
type Work = dyn Fn(usize) + Sync + 'static;

/// What a worker runs once it sees its ticket: written by the caller only between
/// calls (when no worker is running), read by a worker only after its ticket.
struct Job {
    work: *const Work,
    /// Unparked by the worker that finishes last.
    caller: Option<Thread>,
}

/// A ticket on its own cache line, so that a worker spinning on its own does not
/// contend with the caller's stores to another's.
#[repr(align(64))]
struct Ticket(AtomicU64);

struct Shared {
    /// Per worker: the number of the last call handed to it.
    tickets: Box<[Ticket]>,
    job: UnsafeCell<Job>,
    /// Workers of the current call not yet done.
    pending: AtomicUsize,
    /// The first panic of a worker in the current call, re-raised by the caller.
    panic: Mutex<Option<Box<dyn std::any::Any + Send>>>,
    stop: AtomicBool,
}

// SAFETY: `job` is written by the caller only while no worker runs (before a call's
// tickets are stored, and after `pending` is back to 0), and read by a worker only
// between seeing its ticket (Acquire, pairing with the caller's Release store) and
// its `pending` decrement; the raw pointer it holds points at a `Sync` closure.
unsafe impl Sync for Shared {}
// SAFETY: as above; `Shared` is shared through an `Arc`, never moved between threads
// while in use.
unsafe impl Send for Shared {}

fn nothing(_: usize) {}

/// `workers` threads that run, with the calling thread, the work of each call.
pub(crate) struct Crew {
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
    /// Calls made so far (the last ticket handed out).
    calls: u64,
    /// The process that started the threads: a child made by `fork` has the crew's
    /// memory but none of its threads, so there the caller runs every call alone.
    process: u32,
}

impl Crew {
    /// Starts `workers` threads (none for a one-thread bank).
    pub(crate) fn new(workers: usize) -> std::io::Result<Self> {
        let shared = Arc::new(Shared {
            tickets: (0..workers).map(|_| Ticket(AtomicU64::new(0))).collect(),
            job: UnsafeCell::new(Job {
                work: &nothing as &Work,
                caller: None,
            }),
            pending: AtomicUsize::new(0),
            panic: Mutex::new(None),
            stop: AtomicBool::new(false),
        });
        let mut crew = Self {
            shared,
            threads: Vec::with_capacity(workers),
            calls: 0,
            process: std::process::id(),
        };
        for w in 0..workers {
            let shared = Arc::clone(&crew.shared);
            let handle = thread::Builder::new()
                .name(format!("pfmarl-bank-{}", w + 1))
                .spawn(move || serve(&shared, w))?;
            crew.threads.push(handle);
        }
        Ok(crew)
    }

    /// Worker threads (the caller not counted): none in a child made by `fork`.
    pub(crate) fn workers(&self) -> usize {
        if self.forked() { 0 } else { self.threads.len() }
    }

    /// Whether this is a child process made by `fork` after the threads started.
    fn forked(&self) -> bool {
        std::process::id() != self.process
    }

    /// Runs `work(0)` on the calling thread and `work(1)`..`work(helpers)` on the
    /// first `helpers` workers (at most all of them), each index on one thread, and
    /// returns when all are done. A panic in any of them is re-raised here, after
    /// every worker has finished.
    pub(crate) fn run(&mut self, helpers: usize, work: &(dyn Fn(usize) + Sync)) {
        let helpers = helpers.min(self.workers());
        if helpers == 0 {
            work(0);
            return;
        }
        // SAFETY: only the lifetime changes: `work` is borrowed for this call, and
        // the call does not return (nor unwind, see `WaitForWorkers`) before every
        // worker it hands the pointer to is done with it.
        let erased: *const Work =
            unsafe { std::mem::transmute::<*const (dyn Fn(usize) + Sync + '_), *const Work>(work) };
        let shared = &*self.shared;
        // SAFETY: no worker runs (the previous call waited for all of them), so none
        // reads the job while it is written; see `Shared`.
        unsafe {
            *shared.job.get() = Job {
                work: erased,
                caller: Some(thread::current()),
            };
        }
        shared.pending.store(helpers, Ordering::Release);
        self.calls += 1;
        for (ticket, handle) in shared.tickets.iter().zip(&self.threads).take(helpers) {
            ticket.0.store(self.calls, Ordering::Release);
            // An atomic swap, and a wake only if the worker has parked.
            handle.thread().unpark();
        }
        let wait = WaitForWorkers(shared);
        work(0);
        drop(wait);
        let panicked = shared
            .panic
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .take();
        if let Some(payload) = panicked {
            panic::resume_unwind(payload);
        }
    }
}

impl Drop for Crew {
    fn drop(&mut self) {
        if self.forked() {
            // The threads are the parent's: there is nothing here to stop or join.
            for handle in self.threads.drain(..) {
                std::mem::forget(handle);
            }
            return;
        }
        self.shared.stop.store(true, Ordering::Release);
        for handle in &self.threads {
            handle.thread().unpark();
        }
        for handle in self.threads.drain(..) {
            // A worker's panics are caught in `serve`; a join error cannot happen.
            let _ = handle.join();
        }
    }
}

/// Waits, when dropped (also while the caller's own work unwinds), until every
/// worker of the call is done, so that none still holds the borrowed work.
struct WaitForWorkers<'a>(&'a Shared);

impl Drop for WaitForWorkers<'_> {
    fn drop(&mut self) {
        let mut idle = Idle::new();
        while self.0.pending.load(Ordering::Acquire) != 0 {
            if !idle.pause() {
                // The last worker unparks the caller; a stale token only makes this
                // loop look once more.
                thread::park();
            }
        }
    }
}

/// A worker's life: wait for a ticket, run the job, signal, until the crew stops.
fn serve(shared: &Shared, w: usize) {
    let mut seen = 0;
    loop {
        let mut idle = Idle::new();
        let ticket = loop {
            let ticket = shared.tickets[w].0.load(Ordering::Acquire);
            if ticket != seen {
                break ticket;
            }
            if shared.stop.load(Ordering::Acquire) {
                return;
            }
            if !idle.pause() {
                thread::park();
            }
        };
        seen = ticket;
        // SAFETY: the caller wrote the job before this ticket (Release/Acquire) and
        // does not write it again before this worker's decrement below.
        let job = unsafe { &*shared.job.get() };
        // SAFETY: the work outlives the call, which waits for this worker.
        let work = unsafe { &*job.work };
        let caller = job.caller.clone();
        if let Err(payload) = panic::catch_unwind(AssertUnwindSafe(|| work(w + 1))) {
            shared
                .panic
                .lock()
                .unwrap_or_else(PoisonError::into_inner)
                .get_or_insert(payload);
        }
        if shared.pending.fetch_sub(1, Ordering::AcqRel) == 1
            && let Some(caller) = caller
        {
            caller.unpark();
        }
    }
}

/// How long a waiting thread spins before it yields: short, because a spinning
/// thread holds a core that another thread of the bank may need (more threads than
/// free cores), while a yielding one gives it up and still sees its ticket within
/// about a microsecond when the core is free.
const SPIN_FOR: Duration = Duration::from_micros(5);

/// How long a waiting thread keeps yielding before it parks: longer than a Python
/// round trip between two calls (tens of microseconds) with room to spare, so that
/// the next call finds its workers awake; parked, a worker costs a wake-up (tens of
/// microseconds on a VM) when the next call comes.
const YIELD_FOR: Duration = Duration::from_millis(2);

/// Pauses spent waiting: spin, then yield, then tell the caller to park.
struct Idle {
    since: Option<Instant>,
    pauses: u32,
}

impl Idle {
    fn new() -> Self {
        Self {
            since: None,
            pauses: 0,
        }
    }

    /// Pauses once; false once the waiter should park instead.
    fn pause(&mut self) -> bool {
        self.pauses = self.pauses.wrapping_add(1);
        // The clock is read once every 64 pauses (it costs tens of nanoseconds).
        if self.pauses % 64 != 1 {
            std::hint::spin_loop();
            return true;
        }
        let since = *self.since.get_or_insert_with(Instant::now);
        let waited = since.elapsed();
        if waited < SPIN_FOR {
            std::hint::spin_loop();
            true
        } else if waited < SPIN_FOR + YIELD_FOR {
            thread::yield_now();
            true
        } else {
            false
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_index_runs_once_per_call_on_its_own_thread() {
        let mut crew = Crew::new(3).unwrap();
        for helpers in [0, 1, 2, 3, 7] {
            for _ in 0..50 {
                let runs: Vec<AtomicUsize> = (0..4).map(|_| AtomicUsize::new(0)).collect();
                let ids = Mutex::new(Vec::new());
                crew.run(helpers, &|i| {
                    runs[i].fetch_add(1, Ordering::SeqCst);
                    ids.lock().unwrap().push((i, thread::current().id()));
                });
                let expected = helpers.min(3);
                for (i, r) in runs.iter().enumerate() {
                    let want = usize::from(i <= expected);
                    assert_eq!(
                        r.load(Ordering::SeqCst),
                        want,
                        "helpers {helpers}, index {i}"
                    );
                }
                let ids = ids.into_inner().unwrap();
                let me = thread::current().id();
                for &(i, id) in &ids {
                    assert_eq!(
                        i == 0,
                        id == me,
                        "index {i} on the caller's thread: {}",
                        id == me
                    );
                }
                let mut distinct: Vec<_> = ids.iter().map(|&(_, id)| id).collect();
                distinct.sort_by_key(|id| format!("{id:?}"));
                distinct.dedup();
                assert_eq!(distinct.len(), ids.len());
            }
        }
    }

    #[test]
    fn a_call_after_the_workers_parked_still_runs_on_them() {
        let mut crew = Crew::new(1).unwrap();
        let ran = AtomicUsize::new(0);
        crew.run(1, &|i| {
            ran.fetch_add(i, Ordering::SeqCst);
        });
        // Past the spin and the yields: the worker has parked.
        thread::sleep(SPIN_FOR + YIELD_FOR + Duration::from_millis(20));
        crew.run(1, &|i| {
            ran.fetch_add(i, Ordering::SeqCst);
        });
        assert_eq!(ran.load(Ordering::SeqCst), 2);
    }

    #[test]
    fn a_worker_panic_reaches_the_caller_after_every_worker_is_done() {
        let mut crew = Crew::new(2).unwrap();
        let done = AtomicUsize::new(0);
        let caught = panic::catch_unwind(AssertUnwindSafe(|| {
            crew.run(2, &|i| {
                if i == 1 {
                    panic!("worker one fails");
                }
                thread::sleep(Duration::from_millis(20));
                done.fetch_add(1, Ordering::SeqCst);
            })
        }));
        let message = caught.unwrap_err();
        assert_eq!(message.downcast_ref::<&str>(), Some(&"worker one fails"));
        assert_eq!(
            done.load(Ordering::SeqCst),
            2,
            "returned before the others ended"
        );
        // The crew still works.
        let ran = AtomicUsize::new(0);
        crew.run(2, &|_| {
            ran.fetch_add(1, Ordering::SeqCst);
        });
        assert_eq!(ran.load(Ordering::SeqCst), 3);
    }

    #[test]
    fn a_caller_panic_waits_for_the_workers() {
        let mut crew = Crew::new(1).unwrap();
        let done = AtomicUsize::new(0);
        let caught = panic::catch_unwind(AssertUnwindSafe(|| {
            crew.run(1, &|i| {
                if i == 0 {
                    panic!("caller fails");
                }
                thread::sleep(Duration::from_millis(30));
                done.fetch_add(1, Ordering::SeqCst);
            })
        }));
        assert!(caught.is_err());
        assert_eq!(
            done.load(Ordering::SeqCst),
            1,
            "unwound before the worker ended"
        );
    }
}
