//! The estimates a filter hands out: the MAP particle (the paper's) and the weighted
//! mode. They read the filter through its accessors only, apart from the update.

use super::model::Model;
use super::particle_filter::ParticleFilter;
use super::weights::first_max_index;

impl<M: Model> ParticleFilter<M> {
    /// The index of the highest-weight particle (ties: lower index).
    pub fn map_index(&self) -> usize {
        first_max_index(self.weights())
    }

    /// The MAP estimate: the highest-weight particle (the paper's).
    pub fn map_estimate(&self) -> M::State {
        self.model().state(self.particles(), self.map_index())
    }

    /// The weighted mode: identical particles pooled, their weights summed; the
    /// state of largest total (ties: the one whose first particle has the lower index).
    pub fn mode_estimate(&self) -> (M::State, f32) {
        let j = self.config().particles;
        let mut keys = Vec::new();
        let mut bounds = Vec::with_capacity(j + 1);
        bounds.push(0);
        for i in 0..j {
            self.model().key(self.particles(), i, &mut keys);
            bounds.push(keys.len());
        }
        let key = |i: usize| &keys[bounds[i]..bounds[i + 1]];
        let mut idx: Vec<usize> = (0..j).collect();
        idx.sort_by(|&a, &b| key(a).cmp(key(b)).then(a.cmp(&b)));
        let (mut best, mut best_w) = (idx[0], f32::NEG_INFINITY);
        let mut start = 0;
        while start < j {
            let mut end = start;
            let mut total = 0.0f64;
            while end < j && key(idx[end]) == key(idx[start]) {
                total += f64::from(self.weights()[idx[end]]);
                end += 1;
            }
            let first = idx[start]; // the lowest index of the group
            let total = total as f32;
            if total > best_w || (total == best_w && first < best) {
                best = first;
                best_w = total;
            }
            start = end;
        }
        let sum: f32 = self.weights().iter().sum();
        (self.model().state(self.particles(), best), best_w / sum)
    }
}
