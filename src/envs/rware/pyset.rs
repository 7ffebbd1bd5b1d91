//! Iteration order of a CPython `set` of `(int, int)` tuples (CPython 3.8–3.13, 64-bit).
//!
//! rware's collision tie-break leaks this order through networkx (its
//! `step`), so the exact port needs it: the tuple hash (xxHash-style), open
//! addressing with 9 linear probes then perturbed jumps, and the resize rule.
//! Checked against real CPython sets recorded by `scripts/record_rware.py --pysets`.

const P1: u64 = 11_400_714_785_074_694_791;
const P2: u64 = 14_029_467_366_897_019_727;
const P5: u64 = 2_870_177_450_012_600_261;
const LINEAR_PROBES: usize = 9;
const PERTURB_SHIFT: u32 = 5;
const MIN_SIZE: usize = 8;

/// `hash((x, y))` for small non-negative ints, as an unsigned word.
pub fn tuple_hash(x: u64, y: u64) -> u64 {
    let mut acc = P5;
    for lane in [x, y] {
        acc = acc.wrapping_add(lane.wrapping_mul(P2));
        acc = acc.rotate_left(31);
        acc = acc.wrapping_mul(P1);
    }
    acc = acc.wrapping_add(2 ^ (P5 ^ 3_527_539));
    if acc == u64::MAX { 1_546_275_796 } else { acc }
}

/// An emulated set of distinct keys: only the slot layout matters, not lookups.
#[derive(Clone, Debug)]
pub struct PySetOrder {
    /// `(hash, key)` per slot.
    table: Vec<Option<(u64, u32)>>,
    /// The previous table during a resize (kept, so resizes stop allocating once warm).
    spare: Vec<Option<(u64, u32)>>,
    used: usize,
}

impl Default for PySetOrder {
    fn default() -> Self {
        Self::new()
    }
}

impl PySetOrder {
    /// An empty set (8 slots).
    pub fn new() -> Self {
        Self {
            table: vec![None; MIN_SIZE],
            spare: Vec::new(),
            used: 0,
        }
    }

    /// An empty set whose tables never reallocate while it holds at most `keys` keys.
    pub fn with_room(keys: usize) -> Self {
        // CPython resizes at 3/5 fill to 4x the used count: 8 * keys + 8 slots bound every table.
        let slots = 8 * keys + MIN_SIZE;
        let mut set = Self::new();
        set.table.reserve(slots);
        set.spare.reserve(slots);
        set
    }

    /// Empties the set, back to 8 slots.
    pub fn clear(&mut self) {
        self.table.clear();
        self.table.resize(MIN_SIZE, None);
        self.used = 0;
    }

    /// `set.add(key)` where `hash` is the key's Python hash. Keys must be distinct per hash.
    pub fn insert(&mut self, hash: u64, key: u32) {
        if !Self::place(&mut self.table, hash, key) {
            return;
        }
        // No deletions ever happen, so fill == used.
        self.used += 1;
        let mask = self.table.len() - 1;
        if self.used * 5 >= mask * 3 {
            let mut size = MIN_SIZE;
            while size <= 4 * self.used {
                size <<= 1;
            }
            std::mem::swap(&mut self.table, &mut self.spare);
            self.table.clear();
            self.table.resize(size, None);
            for &(h, k) in self.spare.iter().flatten() {
                Self::place(&mut self.table, h, k);
            }
        }
    }

    /// The probe sequence of `set_add_entry`; false when the key is already there.
    fn place(table: &mut [Option<(u64, u32)>], hash: u64, key: u32) -> bool {
        let mask = table.len() - 1;
        let mut i = hash as usize & mask;
        let mut perturb = hash;
        loop {
            let probes = if i + LINEAR_PROBES <= mask {
                LINEAR_PROBES
            } else {
                0
            };
            for slot in &mut table[i..=i + probes] {
                match slot {
                    None => {
                        *slot = Some((hash, key));
                        return true;
                    }
                    Some((h, k)) if *h == hash && *k == key => return false,
                    _ => {}
                }
            }
            perturb >>= PERTURB_SHIFT;
            i = (i
                .wrapping_mul(5)
                .wrapping_add(1)
                .wrapping_add(perturb as usize))
                & mask;
        }
    }

    /// Keys in iteration order (slot order).
    pub fn iter(&self) -> impl Iterator<Item = (u64, u32)> + '_ {
        self.table.iter().flatten().copied()
    }

    /// Number of keys.
    pub fn len(&self) -> usize {
        self.used
    }

    /// Whether the set is empty.
    pub fn is_empty(&self) -> bool {
        self.used == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tuple_hashes_match_cpython() {
        // Printed by CPython 3.11: hash((0, 0)), hash((3, 7)), hash((9, 10)) as unsigned.
        assert_eq!(tuple_hash(0, 0), (-8_458_139_203_682_520_985_i64) as u64);
        assert_eq!(tuple_hash(3, 7), 4_803_095_124_130_366_729);
        assert_eq!(tuple_hash(9, 10), 4_001_662_073_422_813_760);
    }
}
