//! The optimizer's preallocated buffers (kept in [`EpisodeMemory`](super::super::EpisodeMemory)
//! so that iterations and steps do not allocate) and what carries from one step of an
//! episode to the next.

use super::super::cost::CandidateCost;
use super::super::noise::NoiseScratch;
use super::Settings;

/// What carries from one step of an episode to the next.
#[derive(Debug, Clone)]
pub(crate) struct Carry {
    pub(super) horizon: usize,
    pub(super) act_dim: usize,
    /// The optimised mean, already shifted for the next step.
    pub(super) mean: Vec<f32>,
    /// The final elites (sorted, best first), not yet shifted: `n_elites × H × A`.
    pub(super) elites: Vec<f32>,
    /// Each elite's predicted last state (particle mean), `n_elites × obs_dim`: where the
    /// shifted sequence's new last action acts.
    pub(super) last_states: Vec<f32>,
    pub(super) n_elites: usize,
}

impl Carry {
    /// Bytes the carried mean and elites hold.
    pub(crate) fn bytes(&self) -> usize {
        (self.mean.capacity() + self.elites.capacity()) * std::mem::size_of::<f32>()
    }

    /// Stores what the next step starts from (eq. 4.9–4.10): the mean shifted by one time
    /// step with the variant's tail, and the step's final elites; if no iteration completed,
    /// the stored elites are aged by one step instead, so that the next shift lines up.
    /// Allocates only on an episode's first step.
    pub(super) fn advance(
        carry: &mut Option<Carry>,
        s: &Settings,
        tail: ShiftedTail,
        ws: &Workspace,
        iterations: u32,
    ) {
        let (a, seq) = (s.act_dim, s.horizon * s.act_dim);
        let c = carry.get_or_insert_with(|| Carry {
            horizon: s.horizon,
            act_dim: a,
            mean: vec![0.0; seq],
            elites: vec![0.0; s.elites * seq],
            last_states: vec![0.0; s.elites * s.obs_dim],
            n_elites: 0,
        });
        let mean = &ws.dist.mean;
        c.mean[..seq - a].copy_from_slice(&mean[a..seq]);
        for j in 0..a {
            let q = seq - a + j;
            c.mean[q] = match tail {
                ShiftedTail::Centre => s.centre(j),
                ShiftedTail::Repeat => mean[q],
            };
        }
        if iterations > 0 {
            let ne = ws.elites.n;
            c.elites[..ne * seq].copy_from_slice(&ws.elites.samples[..ne * seq]);
            let d = s.obs_dim;
            c.last_states[..ne * d].copy_from_slice(&ws.elites.last[..ne * d]);
            c.n_elites = ne;
        } else {
            for e in 0..c.n_elites {
                let el = &mut c.elites[e * seq..(e + 1) * seq];
                el.copy_within(a.., 0);
            }
        }
    }
}

/// The sampling distribution: per time step and action coordinate, `H × A`.
#[derive(Debug, Default)]
pub(crate) struct Gaussian {
    /// μ.
    pub(super) mean: Vec<f32>,
    /// σ.
    pub(super) std: Vec<f32>,
}

impl Gaussian {
    /// Alg. 2 lines 6–10: μ is the carried (already shifted) mean for variants that carry
    /// it, once an episode has one, else the centre of the bounds at every time step; σ is
    /// `init_std·(high − low)/2` per action coordinate.
    pub(super) fn start(&mut self, s: &Settings, start: Start, carry: Option<&Carry>) {
        let (h, a) = (s.horizon, s.act_dim);
        match (start, carry) {
            (Start::Carried, Some(c)) => self.mean[..h * a].copy_from_slice(&c.mean),
            _ => {
                for t in 0..h {
                    for j in 0..a {
                        self.mean[t * a + j] = s.centre(j);
                    }
                }
            }
        }
        for t in 0..h {
            for j in 0..a {
                self.std[t * a + j] = s.init_std * 0.5 * (s.high[j] - s.low[j]);
            }
        }
    }
}

/// The candidates of one iteration: `[new samples | shifted elites | mean]` are simulated,
/// then the kept elites of the previous iteration are appended with their known costs.
#[derive(Debug, Default)]
pub(crate) struct Population {
    /// `capacity × H × A` action sequences.
    pub(super) samples: Vec<f32>,
    /// Main cost J (and its parts) per candidate.
    pub(super) costs: Vec<CandidateCost>,
    /// Auxiliary costs, `capacity × n_aux`.
    pub(super) aux: Vec<f32>,
    /// J plus the weighted auxiliary costs: what candidates are ranked by.
    pub(super) combined: Vec<f32>,
    /// Candidate indices, best first after ranking.
    pub(super) order: Vec<usize>,
    /// Predicted last state (particle mean) per candidate, `capacity × obs_dim`.
    pub(super) last: Vec<f32>,
    /// The weights λ_j of the last ranking, one per auxiliary cost.
    pub(super) lambdas: Vec<f32>,
    /// MPPI weights.
    pub(super) weights: Vec<f64>,
}

/// Rollout outputs of the simulated candidates and the cost function's scratch.
#[derive(Debug, Default)]
pub(crate) struct Predictions {
    pub(super) states: Vec<f32>,
    pub(super) rewards: Vec<f32>,
    pub(super) alea: Vec<f32>,
    pub(super) epi: Vec<f32>,
    pub(super) scratch: Vec<f32>,
}

/// The elite set of the last completed iteration, best first.
#[derive(Debug, Default)]
pub(crate) struct Elites {
    /// `K × H × A`.
    pub(super) samples: Vec<f32>,
    pub(super) costs: Vec<CandidateCost>,
    /// `K × n_aux`.
    pub(super) aux: Vec<f32>,
    /// `K × obs_dim` predicted last states.
    pub(super) last: Vec<f32>,
    /// Elites held (≤ K).
    pub(super) n: usize,
}

/// Preallocated buffers of one planning step.
#[derive(Debug, Default)]
pub(crate) struct Workspace {
    pub(super) pop: Population,
    pub(super) pred: Predictions,
    pub(super) elites: Elites,
    pub(super) dist: Gaussian,
    /// The best sequence evaluated in the step.
    pub(super) best: Vec<f32>,
    /// Its auxiliary costs (`n_aux`).
    pub(super) best_aux: Vec<f32>,
    /// The policy's sequence of the warm start, `H × A`.
    pub(super) prior_seq: Vec<f32>,
    pub(super) noise: NoiseScratch,
}

fn grow<T: Clone + Default>(v: &mut Vec<T>, n: usize) {
    if v.len() < n {
        v.resize(n, T::default());
    }
}

impl Workspace {
    /// Bytes the buffers hold (their capacities), what the resource model prices.
    pub(crate) fn bytes(&self) -> usize {
        fn b<T>(v: &Vec<T>) -> usize {
            v.capacity() * std::mem::size_of::<T>()
        }
        let (p, d, e) = (&self.pop, &self.pred, &self.elites);
        b(&p.samples)
            + b(&p.costs)
            + b(&p.aux)
            + b(&p.combined)
            + b(&p.order)
            + b(&p.weights)
            + b(&d.states)
            + b(&d.rewards)
            + b(&d.alea)
            + b(&d.epi)
            + b(&d.scratch)
            + b(&e.samples)
            + b(&e.costs)
            + b(&e.aux)
            + b(&self.dist.mean)
            + b(&self.dist.std)
            + b(&self.best)
            + b(&p.last)
            + b(&p.lambdas)
            + b(&e.last)
            + b(&self.best_aux)
            + b(&self.prior_seq)
            + self.noise.bytes()
    }

    /// Grows the buffers to a population of at most `cap` candidates with `particles`
    /// particles each and `n_aux` auxiliary costs (`rewards`: the model predicts rewards).
    pub(super) fn ensure(
        &mut self,
        s: &Settings,
        cap: usize,
        particles: usize,
        n_aux: usize,
        rewards: bool,
    ) {
        let (h, a, d) = (s.horizon, s.act_dim, s.obs_dim);
        let seq = h * a;
        let pop = &mut self.pop;
        grow(&mut pop.samples, cap * seq);
        grow(&mut pop.costs, cap);
        grow(&mut pop.aux, cap * n_aux.max(1));
        grow(&mut pop.combined, cap);
        grow(&mut pop.order, cap);
        grow(&mut pop.last, cap * d);
        grow(&mut pop.lambdas, n_aux);
        let pred = &mut self.pred;
        grow(&mut pred.states, cap * particles * (h + 1) * d);
        if rewards {
            grow(&mut pred.rewards, cap * particles * h);
        }
        grow(&mut pred.alea, cap * h);
        grow(&mut pred.epi, cap * h);
        grow(&mut pred.scratch, cap * h);
        let el = &mut self.elites;
        grow(&mut el.samples, s.elites * seq);
        grow(&mut el.costs, s.elites);
        grow(&mut el.aux, s.elites * n_aux.max(1));
        grow(&mut el.last, s.elites * d);
        grow(&mut pop.weights, cap);
        self.ensure_distribution(s, n_aux);
    }

    /// Grows only the `H × A` buffers a reply needs (the distribution, the best sequence,
    /// the policy's sequence): what a step whose deadline has passed before it started uses.
    pub(super) fn ensure_distribution(&mut self, s: &Settings, n_aux: usize) {
        let seq = s.horizon * s.act_dim;
        grow(&mut self.best_aux, n_aux);
        grow(&mut self.prior_seq, seq);
        grow(&mut self.dist.mean, seq);
        grow(&mut self.dist.std, seq);
        grow(&mut self.best, seq);
    }
}

/// Where a step's mean starts (σ always starts at `init_std·(high − low)/2`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Start {
    /// The centre of the bounds at every step (random shooting, CEM).
    Centre,
    /// The previous step's mean, shifted (the centre on an episode's first step).
    Carried,
}

/// The last time step of the mean carried to the next step (eq. 4.9–4.10).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum ShiftedTail {
    /// The centre of the bounds (CEM_MPC, CEM_PETS).
    Centre,
    /// The mean's last time step, repeated (iCEM, MPPI).
    Repeat,
}
