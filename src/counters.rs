//! Hardware performance counters of the calling thread (Linux `perf_event_open`,
//! through the `perf-event2` crate), for `pfmarl bench --profile`. Many VMs expose
//! no hardware counters; then [`ThreadCounters::open`] says why, and the profile
//! reports the in-process phase timers alone.

use serde::Serialize;
use thiserror::Error;

/// Why the hardware counters give no counts.
#[derive(Debug, Error)]
pub enum CounterError {
    /// The machine does not expose them (a VM without a virtual PMU,
    /// `perf_event_paranoid` too high, no permission).
    #[error("hardware counters are not available on this machine (perf_event_open: {0})")]
    Unavailable(std::io::Error),
    /// Opened, but an operation on them failed.
    #[error("the hardware counters could not {action}: {source}")]
    Failed {
        /// What was asked of them (enable, disable, read).
        action: &'static str,
        /// The system's error.
        source: std::io::Error,
    },
    /// The stretch they would have counted did not run.
    #[error("{0}")]
    NotRun(&'static str),
}

/// Counts over one measured stretch of the calling thread.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Counts {
    /// Instructions retired.
    pub instructions: u64,
    /// CPU cycles.
    pub cycles: u64,
    /// Last-level cache misses.
    pub cache_misses: u64,
}

/// Instructions, cycles and cache misses of the calling thread, enabled and
/// disabled together.
pub struct ThreadCounters {
    group: perf_event::Group,
    instructions: perf_event::Counter,
    cycles: perf_event::Counter,
    cache_misses: perf_event::Counter,
}

impl ThreadCounters {
    /// Opens the counters, or says why the machine does not give them (a VM without
    /// a virtual PMU, `perf_event_paranoid` too high, no permission).
    pub fn open() -> Result<Self, CounterError> {
        use perf_event::events::Hardware;
        use perf_event::{Builder, Group};
        let why = CounterError::Unavailable;
        let mut group = Group::new().map_err(why)?;
        let instructions = group
            .add(&Builder::new(Hardware::INSTRUCTIONS))
            .map_err(why)?;
        let cycles = group
            .add(&Builder::new(Hardware::CPU_CYCLES))
            .map_err(why)?;
        let cache_misses = group
            .add(&Builder::new(Hardware::CACHE_MISSES))
            .map_err(why)?;
        Ok(Self {
            group,
            instructions,
            cycles,
            cache_misses,
        })
    }

    /// Starts counting (counts add up over every enabled stretch).
    pub fn enable(&mut self) -> Result<(), CounterError> {
        self.group.enable().map_err(|source| CounterError::Failed {
            action: "be enabled",
            source,
        })
    }

    /// Stops counting.
    pub fn disable(&mut self) -> Result<(), CounterError> {
        self.group.disable().map_err(|source| CounterError::Failed {
            action: "be disabled",
            source,
        })
    }

    /// The counts so far.
    pub fn read(&mut self) -> Result<Counts, CounterError> {
        let c = self.group.read().map_err(|source| CounterError::Failed {
            action: "be read",
            source,
        })?;
        Ok(Counts {
            instructions: c[&self.instructions],
            cycles: c[&self.cycles],
            cache_misses: c[&self.cache_misses],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counters_count_work_or_say_why_not() {
        match ThreadCounters::open() {
            Ok(mut c) => {
                c.enable().unwrap();
                let sum: u64 = std::hint::black_box((0..100_000u64).map(|x| x ^ 3).sum());
                c.disable().unwrap();
                let counts = c.read().unwrap();
                assert!(sum > 0);
                // At least one instruction per iteration of the loop.
                assert!(counts.instructions >= 100_000, "{counts:?}");
                assert!(counts.cycles > 0, "{counts:?}");
            }
            Err(why) => {
                assert!(matches!(why, CounterError::Unavailable(_)), "{why}");
                assert!(why.to_string().contains("perf_event_open"), "{why}");
            }
        }
    }
}
