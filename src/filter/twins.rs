//! Which particles are known to hold the same state as an earlier one, so that an
//! update computes the logits once per distinct state and copies them to the rest.
//!
//! The paper's refill copies the best and mutates each copy, and about half the
//! copies come out unchanged (no mutation kind fired, or the one that fired found no
//! reachable change). Equal particles stay equal through the motion (it is a function
//! of the state and the joint action; a model says where a step drew from a
//! particle's own stream), so they have equal logits, and on RWARE at steady state a
//! set of 4096 holds about 1200 distinct states. [`Twins`] keeps, for every slot, the
//! first slot known to hold the same state: the relation the refill, the compaction
//! and the motion preserve, and what [`crate::filter::Model::motion_keeping_twins`]
//! reads. It is a subset of equality (a slot may be its own first although an earlier
//! one is equal): a missed twin costs time, never a result.

use super::select::left_pack;
use wide::u32x8;

/// For each slot `i`, `first[i]`: the lowest slot known to hold the same state, with
/// `first[i] <= i` and `first[first[i]] == first[i]`.
#[derive(Clone, Debug, Default)]
pub struct Twins {
    first: Vec<u32>,
    /// False until a refill has said which copies are unchanged (a new filter, or
    /// after a refill that does not: then every slot is taken as its own).
    known: bool,
}

impl Twins {
    /// Twins for `particles` slots, none known yet.
    pub fn new(particles: usize) -> Self {
        Self {
            first: (0..particles as u32).collect(),
            known: false,
        }
    }

    /// The first equal slot of every slot, when a refill has said it.
    pub fn known(&mut self) -> Option<&mut [u32]> {
        self.known.then_some(&mut self.first[..])
    }

    /// Forgets every twin (a refill that does not report them, or a changed set).
    pub fn forget(&mut self) {
        self.known = false;
    }

    /// Follows the selection's move (slot t gets slot `kept[t]`, `kept` ascending): a
    /// kept slot's first equal is the new slot of the first kept one of its class.
    pub fn compact(&mut self, kept: &[u32], classes: &mut ClassSlots) {
        if !self.known {
            // Every slot is its own; the refill writes so.
            return;
        }
        let (table, stamp) = classes.fresh(self.first.len());
        for (t, &p) in kept.iter().enumerate() {
            // p >= t, so slot p has not been written yet.
            let class = self.first[p as usize] as usize;
            let entry = table[class];
            let slot = if (entry >> 32) as u32 == stamp {
                entry as u32
            } else {
                t as u32
            };
            table[class] = (u64::from(stamp) << 32) | u64::from(slot);
            self.first[t] = slot;
        }
    }

    /// Follows the refill: slot `at + t` is a copy of slot `sources[t]`, equal to it
    /// where `unchanged[t]`. Every other slot from `at` on is its own, and when no
    /// twin was known every slot below `at` too.
    pub fn refill(&mut self, sources: &[u32], at: usize, unchanged: &[bool]) {
        if !self.known {
            for (t, f) in self.first[..at].iter_mut().enumerate() {
                *f = t as u32;
            }
        }
        let (kept, copies) = self.first.split_at_mut(at);
        let m = sources.len().min(unchanged.len());
        if m <= kept.len() && super::model::is_run(&sources[..m], 0) {
            // The paper's copies of a prefix, copy t of slot t: one select per slot.
            let pairs = copies
                .iter_mut()
                .zip(unchanged[..m].iter().zip(kept.iter()));
            for (t, (f, (&same, &class))) in pairs.enumerate() {
                *f = if same { class } else { (at + t) as u32 };
            }
        } else {
            let copied = copies.iter_mut().zip(sources).zip(unchanged);
            for (t, ((f, &src), &same)) in copied.enumerate() {
                // A source at or past `at` is a slot mutated in place: equal to nothing known.
                *f = match kept.get(src as usize) {
                    Some(&class) if same => class,
                    _ => (at + t) as u32,
                };
            }
        }
        for (t, f) in copies.iter_mut().enumerate().skip(m) {
            *f = (at + t) as u32;
        }
        self.known = true;
    }
}

/// The slots that are their class's first (`first[i] == i`), ascending, into `out` (at
/// least `first.len()` long); returns how many. Eight slots per compare and left-pack.
///
/// # Panics
/// If `out` is shorter than `first`.
pub fn list_firsts(first: &[u32], out: &mut [u32]) -> usize {
    assert!(out.len() >= first.len(), "room for every slot");
    debug_assert!(
        first
            .iter()
            .enumerate()
            .all(|(i, &f)| f as usize <= i && first[f as usize] == f),
        "every slot's first comes before it and is its own"
    );
    let iota = u32x8::from([0, 1, 2, 3, 4, 5, 6, 7]);
    let (groups, tail) = first.as_chunks::<8>();
    let mut count = 0;
    for (g, group) in groups.iter().enumerate() {
        let slots = iota + u32x8::splat(8 * g as u32);
        let own = u32x8::from(*group).simd_eq(slots);
        // count <= 8 g, so the 8-lane store ends by 8 g + 8 <= first.len().
        count += left_pack(&mut out[count..], slots, own.to_bitmask());
    }
    for (k, &f) in tail.iter().enumerate() {
        let i = 8 * groups.len() + k;
        out[count] = i as u32;
        count += usize::from(f as usize == i);
    }
    count
}

/// `values[i] = values[first[i]]` for every slot: each takes its class first's value
/// (a first's own is unchanged), 8 slots per gather. Only firsts are read, and no first
/// takes a new value, so the order of the groups does not matter.
///
/// # Panics
/// If `values` is shorter than `first`.
pub fn copy_from_firsts(first: &[u32], values: &mut [f32]) {
    let values = &mut values[..first.len()];
    let (groups, tail) = first.as_chunks::<8>();
    for (g, group) in groups.iter().enumerate() {
        let idx = bytemuck::cast::<[u32; 8], wide::i32x8>(*group);
        let v = crate::simd::gather_words(bytemuck::cast_slice(values), idx);
        values[8 * g..8 * g + 8].copy_from_slice(bytemuck::cast_slice(&v.to_array()));
    }
    let done = 8 * groups.len();
    for (i, &f) in tail.iter().enumerate() {
        values[done + i] = values[f as usize];
    }
}

/// Per class first, its new slot in the compaction under way: scratch, stamped per use
/// so that it is never cleared (a stale entry has an older stamp).
#[derive(Clone, Debug, Default)]
pub struct ClassSlots {
    table: Vec<u64>,
    stamp: u32,
}

impl ClassSlots {
    /// Bytes the table holds.
    pub fn bytes(&self) -> usize {
        8 * self.table.len()
    }

    /// Sizes the table for `j` slots (allocates only for another J).
    pub fn fit(&mut self, j: usize) {
        if self.table.len() != j {
            self.table = vec![0; j];
            self.stamp = 0;
        }
    }

    /// The table for `j` slots and a stamp none of its entries has.
    fn fresh(&mut self, j: usize) -> (&mut [u64], u32) {
        if self.table.len() < j || self.stamp == u32::MAX {
            self.table = vec![0; j.max(self.table.len())];
            self.stamp = 0;
        }
        self.stamp += 1;
        (&mut self.table[..j], self.stamp)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A state per slot; `first` must point at an equal state, its class's lowest.
    fn check(first: &[u32], states: &[u32]) {
        for (i, &f) in first.iter().enumerate() {
            let f = f as usize;
            assert!(f <= i, "first[{i}] = {f}");
            assert_eq!(first[f] as usize, f, "first of first at {i}");
            assert_eq!(states[f], states[i], "slot {i} and its first {f}");
        }
    }

    fn list(kept: &[usize]) -> Vec<u32> {
        kept.iter().map(|&k| k as u32).collect()
    }

    #[test]
    fn compaction_moves_each_class_to_its_first_kept_member() {
        // Slots 0..8 with states; classes {0, 3, 5}, {1, 6}, {2}, {4, 7}.
        let states = [10, 11, 12, 10, 14, 10, 11, 14];
        let mut twins = Twins {
            first: vec![0, 1, 2, 0, 4, 0, 1, 4],
            known: true,
        };
        check(&twins.first, &states);
        // Keep 1, 3, 5, 6, 7: the class of 0 now starts at 3 (new slot 1), that of 4 at 7.
        let kept = [1, 3, 5, 6, 7];
        let mut scratch = ClassSlots::default();
        twins.compact(&list(&kept), &mut scratch);
        let moved: Vec<u32> = kept.iter().map(|&k| states[k]).collect();
        assert_eq!(&twins.first[..5], &[0, 1, 1, 0, 4]);
        check(&twins.first[..5], &moved);
    }

    #[test]
    fn copies_join_their_source_class_only_when_unchanged() {
        let mut twins = Twins::new(8);
        let mut scratch = ClassSlots::default();
        // Nothing known: the kept are their own.
        twins.compact(&list(&[0, 2, 4, 6]), &mut scratch);
        assert!(twins.known().is_none());
        twins.refill(&[0, 1, 0, 3], 4, &[true, false, true, true]);
        assert_eq!(twins.known().unwrap(), &[0, 1, 2, 3, 0, 5, 0, 3]);
        // A copy of a copy's class goes to the class's first.
        twins.compact(&list(&[1, 3, 4, 6, 7]), &mut scratch);
        let moved = [2, 4, 1, 1, 4];
        check(&twins.first[..5], &moved);
        twins.refill(&[2, 3, 4], 5, &[true, true, false]);
        let states2 = [2, 4, 1, 1, 4, 1, 1, 99];
        check(twins.known().unwrap(), &states2);
        assert_eq!(twins.first, [0, 1, 2, 2, 1, 2, 2, 7]);
    }

    #[test]
    fn the_firsts_are_listed_in_slot_order() {
        for j in [0usize, 1, 7, 8, 9, 30, 64, 67] {
            let first: Vec<u32> = (0..j as u32)
                .map(|i| if i % 3 == 1 { i - 1 } else { i })
                .collect();
            let mut out = vec![u32::MAX; j];
            let n = list_firsts(&first, &mut out);
            let expect: Vec<u32> = (0..j as u32).filter(|&i| first[i as usize] == i).collect();
            assert_eq!(&out[..n], &expect[..], "j = {j}");
        }
    }

    #[test]
    fn every_slot_takes_its_class_firsts_value() {
        for j in [1usize, 7, 8, 9, 30, 67] {
            let first: Vec<u32> = (0..j as u32).map(|i| i - i % 3).collect();
            let mut values: Vec<f32> = (0..j).map(|i| i as f32 * 1.5).collect();
            copy_from_firsts(&first, &mut values);
            let expect: Vec<f32> = first.iter().map(|&f| f as f32 * 1.5).collect();
            assert_eq!(values, expect, "j = {j}");
        }
    }

    #[test]
    fn a_forgotten_set_starts_again_from_its_own_slots() {
        let mut twins = Twins::new(4);
        twins.refill(&[0, 0], 2, &[true, true]);
        assert_eq!(twins.known().unwrap(), &[0, 1, 0, 0]);
        twins.forget();
        assert!(twins.known().is_none());
        twins.compact(&list(&[2, 3]), &mut ClassSlots::default());
        twins.refill(&[1, 0], 2, &[false, true]);
        assert_eq!(twins.known().unwrap(), &[0, 1, 2, 0]);
    }
}
