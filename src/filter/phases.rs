//! The phases of a filter update, and the in-process clock that times them
//! (`pfmarl bench --profile`): a profiling study sees where an update's time goes
//! without running valgrind.

use serde::Serialize;
use std::time::Instant;

/// One phase of [`crate::filter::ParticleFilter::update`], in the order it runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// The motion model and the inverse observation with the logits (Eq. 2): one
    /// fused kernel per test bed, so the two are timed together.
    MotionLogits,
    /// The weight blend (Eq. 3) with its maximum and minimum.
    Blend,
    /// The top-beta selection: the threshold key, the kept set, the copies' sources.
    Select,
    /// Moving the kept particles and their weights to the front (in place), or
    /// gathering the new set into the second buffer (beta < 1/2).
    Compact,
    /// Copying the best onto the refilled slots and mutating the copies.
    Refill,
}

impl Phase {
    /// Every phase, in update order.
    pub const ALL: [Phase; 5] = [
        Phase::MotionLogits,
        Phase::Blend,
        Phase::Select,
        Phase::Compact,
        Phase::Refill,
    ];

    /// The phase's name in reports.
    pub fn name(self) -> &'static str {
        match self {
            Phase::MotionLogits => "motion + inverse observation + logits",
            Phase::Blend => "weight blend",
            Phase::Select => "selection",
            Phase::Compact => "compaction",
            Phase::Refill => "refill (copies + mutation)",
        }
    }
}

/// Seconds spent in each phase, summed over the updates (and threads) timed.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PhaseTimes {
    /// Seconds per phase, indexed as [`Phase::ALL`].
    pub seconds: [f64; 5],
    /// Filter updates timed.
    pub updates: u64,
}

impl PhaseTimes {
    /// Seconds in `phase`.
    pub fn of(&self, phase: Phase) -> f64 {
        self.seconds[phase as usize]
    }

    /// Seconds in all phases.
    pub fn total(&self) -> f64 {
        self.seconds.iter().sum()
    }

    /// Adds `other`'s time and updates.
    pub fn add(&mut self, other: &PhaseTimes) {
        for (s, o) in self.seconds.iter_mut().zip(other.seconds) {
            *s += o;
        }
        self.updates += other.updates;
    }
}

/// A stopwatch over one update's phases that reads no clock when there is nothing
/// to time it into.
pub(super) struct Lap<'a> {
    into: Option<(&'a mut PhaseTimes, Instant)>,
}

impl<'a> Lap<'a> {
    /// Starts timing into `into` (or not at all).
    pub(super) fn start(into: Option<&'a mut PhaseTimes>) -> Self {
        Self {
            into: into.map(|t| (t, Instant::now())),
        }
    }

    /// Charges the time since the last mark to `phase`.
    #[inline]
    pub(super) fn end(&mut self, phase: Phase) {
        if let Some((times, last)) = &mut self.into {
            let now = Instant::now();
            times.seconds[phase as usize] += (now - *last).as_secs_f64();
            *last = now;
        }
    }

    /// Counts the update as timed.
    pub(super) fn finish(self) {
        if let Some((times, _)) = self.into {
            times.updates += 1;
        }
    }
}
