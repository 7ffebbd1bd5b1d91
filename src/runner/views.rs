//! The pooled-views estimate: each agent's view that the heaviest particles give the
//! most weight, pooled by agent.
//!
//! The MAP particle is one state, right or wrong as a whole; where two agents' views
//! depend on different entities, the heaviest particle can be wrong in one agent's
//! view while most of the weight agrees on it. Pooling the weight of the particles
//! that give an agent the same view, and handing each agent the view of largest total,
//! is the decision that maximises the chance each agent's view is right, under the
//! particles' approximation of the posterior.

use super::EstimateKind;
use crate::filter::{Model, ParticleFilter};
use crate::testbed::TestBed;

/// `f`'s `kind` state estimate: the MAP particle's (also for views, which pool
/// observations, not states) or the weighted mode's.
pub fn estimate_state<M: Model>(f: &ParticleFilter<M>, kind: EstimateKind) -> M::State {
    match kind {
        EstimateKind::Map | EstimateKind::Views => f.map_estimate(),
        EstimateKind::Mode => f.mode_estimate().0,
    }
}

/// `f`'s `kind` estimate observed (`h(estimate)`, or for [`EstimateKind::Views`] each
/// agent's pooled view) into `out`; returns the state estimate (the MAP's for views).
/// `scratch` is an env the estimates are loaded into.
pub fn estimate_observation<B: TestBed>(
    bed: &B,
    f: &ParticleFilter<B::Model>,
    kind: EstimateKind,
    scratch: &mut B::Env,
    pooled: &mut PooledViews,
    out: &mut [f32],
) -> <B::Model as Model>::State {
    let state = estimate_state(f, kind);
    if kind == EstimateKind::Views {
        pooled_views(bed, f, POOLED_PARTICLES, scratch, pooled, out);
    } else {
        bed.estimate_obs(scratch, &state, out);
    }
    state
}

/// Buffers [`pooled_views`] reuses between calls.
#[derive(Clone, Debug, Default)]
pub struct PooledViews {
    order: Vec<u32>,
    views: Vec<f32>,
    totals: Vec<f32>,
}

/// Particles whose views are pooled: the heaviest ones, which hold nearly all the
/// weight of a converged set.
pub const POOLED_PARTICLES: usize = 64;

/// Into `out` (a joint observation), for each agent the view of largest total weight
/// among `f`'s `k` heaviest particles (ties to the lower index, like the filter's
/// selection; between views of equal total, the one whose heaviest particle is
/// heavier). With `k = 1` it is the MAP particle's joint observation.
pub fn pooled_views<B: TestBed>(
    bed: &B,
    f: &ParticleFilter<B::Model>,
    k: usize,
    scratch: &mut B::Env,
    buf: &mut PooledViews,
    out: &mut [f32],
) {
    let w = f.weights();
    let k = k.clamp(1, w.len());
    let per = out.len();
    let len = bed.obs_len();
    buf.order.clear();
    buf.order.extend(0..w.len() as u32);
    let heavier = |a: &u32, b: &u32| w[*b as usize].total_cmp(&w[*a as usize]).then(a.cmp(b));
    if k < w.len() {
        buf.order.select_nth_unstable_by(k - 1, heavier);
    }
    buf.order[..k].sort_unstable_by(heavier);
    buf.views.resize(k * per, 0.0);
    for (t, &i) in buf.order[..k].iter().enumerate() {
        let state = f.model().state(f.particles(), i as usize);
        bed.estimate_obs(scratch, &state, &mut buf.views[t * per..(t + 1) * per]);
    }
    buf.totals.resize(k, 0.0);
    for (agent, o) in out.chunks_exact_mut(len).enumerate() {
        let view = |t: usize| &buf.views[t * per + agent * len..t * per + (agent + 1) * len];
        // Each particle's weight goes to the first (heaviest) particle with its view.
        for t in 0..k {
            buf.totals[t] = 0.0;
            let first = (0..=t).find(|&u| view(u) == view(t)).unwrap_or(t);
            let wt = w[buf.order[t] as usize];
            buf.totals[first] += wt;
        }
        let best = (0..k).fold(0, |best, t| {
            if buf.totals[t] > buf.totals[best] {
                t
            } else {
                best
            }
        });
        o.copy_from_slice(view(best));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::envs::lbf::particles::LbfParticle;
    use crate::filter::FilterConfig;
    use crate::testbed::Lbf;

    /// Agent 0 at (1, 1) or (1, 2) and agent 1 at (6, 6) never see each other on the
    /// 8x8 grid (sight 2); one food at (2, 3) by agent 0, one by agent 1.
    fn particle(agent0_col: u8, food1: (u8, u8)) -> LbfParticle {
        let mut p = LbfParticle::default();
        (p.ar[0], p.ac[0], p.al[0]) = (1, agent0_col, 1);
        (p.ar[1], p.ac[1], p.al[1]) = (6, 6, 1);
        (p.fr[0], p.fc[0], p.fl[0]) = (2, 3, 1);
        (p.fr[1], p.fc[1], p.fl[1]) = (food1.0, food1.1, 1);
        p
    }

    /// Three particles at equal weight: the first (the MAP, by the lower index) gives
    /// agent 0 a view the other two share, and each gives agent 1 a view of its own.
    /// Pooled, agent 0 gets the shared view (two thirds of the weight) and agent 1 the
    /// first particle's (a three-way tie, to the heaviest's, then the lower index); with
    /// K = 1 both get the MAP's.
    #[test]
    fn each_agent_gets_the_view_of_largest_pooled_weight() {
        let config = crate::envs::lbf::parse_lbf_id("Foraging-2s-8x8-2p-2f-v3").unwrap();
        let bed = Lbf::new("Foraging-2s-8x8-2p-2f-v3", config).unwrap();
        let model = bed.model().unwrap();
        let particles = [
            particle(2, (5, 6)),
            particle(1, (5, 5)),
            particle(1, (4, 5)),
        ];
        let mut batch = model.new_batch(3);
        for (i, p) in particles.iter().enumerate() {
            assert!(model.is_valid(p), "particle {i}");
            batch.set(i, p);
        }
        let config = FilterConfig {
            particles: 3,
            beta: 1.0,
            ..FilterConfig::default()
        };
        let f = ParticleFilter::with_particles(model.clone(), config, 0, batch).unwrap();
        let (per, len) = (2 * bed.obs_len(), bed.obs_len());
        let mut scratch = bed.make_env(0);
        let mut views = vec![vec![0.0; per]; 3];
        for (i, v) in views.iter_mut().enumerate() {
            bed.estimate_obs(&mut scratch, &model.state(f.particles(), i), v);
        }
        // The hand-built views differ where the case says.
        assert_ne!(views[0][..len], views[1][..len]);
        assert_eq!(views[1][..len], views[2][..len]);
        for (a, b) in [(0, 1), (0, 2), (1, 2)] {
            assert_ne!(views[a][len..], views[b][len..]);
        }
        let mut buf = PooledViews::default();
        let mut out = vec![0.0; per];
        pooled_views(&bed, &f, 3, &mut scratch, &mut buf, &mut out);
        assert_eq!(out[..len], views[1][..len]);
        assert_eq!(out[len..], views[0][len..]);
        pooled_views(&bed, &f, 1, &mut scratch, &mut buf, &mut out);
        assert_eq!(out, views[0]);
        // The estimate kinds: views pools, map hands over the MAP's, and both report
        // the MAP state.
        let state = estimate_observation(
            &bed,
            &f,
            EstimateKind::Views,
            &mut scratch,
            &mut buf,
            &mut out,
        );
        assert_eq!(out[..len], views[1][..len]);
        assert_eq!(state.positions, f.map_estimate().positions);
        estimate_observation(
            &bed,
            &f,
            EstimateKind::Map,
            &mut scratch,
            &mut buf,
            &mut out,
        );
        assert_eq!(out, views[0]);
    }
}
