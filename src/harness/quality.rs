//! The estimation tally of one condition, shared by the LBF and RWARE evaluations:
//! each family says which parts of its state an estimate got right, this counts them
//! per env-step and per agent observation and turns the counts into
//! [`EstimationStats`].

use super::report::EstimationStats;

/// Which parts of one env-step's estimated state equal the true state.
#[derive(Clone, Copy, Debug)]
pub(super) struct StateMatch {
    /// Every agent's pose (LBF: cells; RWARE: cells, headings and loads).
    pub agents: bool,
    /// The objects (LBF: food cells and levels; RWARE: shelf cells and the request
    /// queue as a set).
    pub objects: bool,
    /// The whole state (LBF: agents, objects and agent levels).
    pub whole: bool,
}

/// Counts of one condition's estimates against the truth.
#[derive(Default)]
pub(super) struct Quality {
    steps: usize,
    state_exact: usize,
    agents_exact: usize,
    objects_exact: usize,
    position_error: f64,
    position_count: usize,
    obs_total: usize,
    obs_exact: usize,
    /// (whole states exact, env-steps) by step index.
    by_step: Vec<(usize, usize)>,
}

impl Quality {
    /// One env-step's estimate at episode step `step`: what matched, and each agent's
    /// position error as (row or x, column or y) differences in cells.
    pub fn state(
        &mut self,
        step: usize,
        matched: StateMatch,
        errors: impl Iterator<Item = (f64, f64)>,
    ) {
        self.steps += 1;
        self.state_exact += usize::from(matched.whole);
        self.agents_exact += usize::from(matched.agents);
        self.objects_exact += usize::from(matched.objects);
        for (d0, d1) in errors {
            self.position_error += (d0 * d0 + d1 * d1).sqrt();
            self.position_count += 1;
        }
        if self.by_step.len() <= step {
            self.by_step.resize(step + 1, (0, 0));
        }
        self.by_step[step].0 += usize::from(matched.whole);
        self.by_step[step].1 += 1;
    }

    /// One agent observation handed to a policy: whether it equals the clean one.
    pub fn observation(&mut self, exact: bool) {
        self.obs_total += 1;
        self.obs_exact += usize::from(exact);
    }

    /// The rates; the state's are `None` when the condition has no state estimate
    /// (`has_state` false: LBF's rounded condition hands over observations only).
    pub fn finish(&self, has_state: bool) -> EstimationStats {
        let rate = |k: usize| (has_state && self.steps > 0).then(|| k as f64 / self.steps as f64);
        EstimationStats {
            state_exact_rate: rate(self.state_exact),
            agent_position_exact_rate: rate(self.agents_exact),
            food_exact_rate: rate(self.objects_exact),
            mean_position_error: (has_state && self.position_count > 0)
                .then(|| self.position_error / self.position_count as f64),
            observation_exact_rate: self.obs_exact as f64 / self.obs_total.max(1) as f64,
            state_exact_by_step: self
                .by_step
                .iter()
                .map(|&(x, t)| x as f64 / t.max(1) as f64)
                .collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_and_the_mean_error_by_hand() {
        let mut q = Quality::default();
        let all = StateMatch {
            agents: true,
            objects: true,
            whole: true,
        };
        let agents_only = StateMatch {
            objects: false,
            whole: false,
            ..all
        };
        // Step 0: exact, no error; step 1: objects wrong, one agent 3-4-5 off; step 1
        // again (another episode): exact.
        q.state(0, all, [(0.0, 0.0), (0.0, 0.0)].into_iter());
        q.state(1, agents_only, [(3.0, 4.0), (0.0, 0.0)].into_iter());
        q.state(1, all, [(0.0, 0.0), (0.0, 0.0)].into_iter());
        for exact in [true, true, false, true] {
            q.observation(exact);
        }
        let s = q.finish(true);
        assert_eq!(s.state_exact_rate, Some(2.0 / 3.0));
        assert_eq!(s.agent_position_exact_rate, Some(1.0));
        assert_eq!(s.food_exact_rate, Some(2.0 / 3.0));
        assert_eq!(s.mean_position_error, Some(5.0 / 6.0));
        assert_eq!(s.observation_exact_rate, 0.75);
        assert_eq!(s.state_exact_by_step, vec![1.0, 0.5]);
        // Without a state estimate only the observations count.
        let s = q.finish(false);
        assert_eq!(
            (s.state_exact_rate, s.food_exact_rate, s.mean_position_error),
            (None, None, None)
        );
        assert_eq!(s.observation_exact_rate, 0.75);
    }
}
