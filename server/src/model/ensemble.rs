//! The probabilistic ensemble: normalisation, one-step prediction and training.

use foresight_proto::EnsembleSpec;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

pub use super::kernel::Decode;
use super::kernel::{
    exp_approx, nll_grad, run_batched, AdamW, BatchWorkspace, Members, Mlp, MlpBuffers, PackedNets,
    TrainCache,
};
use super::ModelError;

/// Input and target statistics of the training data. The network sees
/// `(x − input_mean) / input_std` for `x = [obs, act]` and predicts the normalised target
/// `(y − target_mean) / target_std` for `y = [next_obs − obs, reward?]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    /// `obs_dim + act_dim`.
    pub input_mean: Vec<f32>,
    /// `obs_dim + act_dim`, strictly positive.
    pub input_std: Vec<f32>,
    /// `obs_dim (+1 with reward)`.
    pub target_mean: Vec<f32>,
    /// `obs_dim (+1 with reward)`, strictly positive.
    pub target_std: Vec<f32>,
}

impl Normalizer {
    /// Identity statistics.
    pub fn identity(input: usize, target: usize) -> Self {
        Self {
            input_mean: vec![0.0; input],
            input_std: vec![1.0; input],
            target_mean: vec![0.0; target],
            target_std: vec![1.0; target],
        }
    }
}

fn column_stats(data: &[f32], dim: usize, rows: &[usize]) -> (Vec<f32>, Vec<f32>) {
    let mut mean = vec![0.0f64; dim];
    let mut sq = vec![0.0f64; dim];
    for &r in rows {
        for d in 0..dim {
            mean[d] += data[r * dim + d] as f64;
        }
    }
    let n = rows.len().max(1) as f64;
    mean.iter_mut().for_each(|m| *m /= n);
    for &r in rows {
        for d in 0..dim {
            let v = data[r * dim + d] as f64 - mean[d];
            sq[d] += v * v;
        }
    }
    let std = sq
        .iter()
        .map(|s| {
            let s = (s / n).sqrt();
            if s < 1e-6 {
                1.0
            } else {
                s as f32
            }
        })
        .collect();
    (mean.into_iter().map(|m| m as f32).collect(), std)
}

/// Training transitions: row-major slices, `n` rows each.
#[derive(Debug, Clone, Copy)]
pub struct Transitions<'a> {
    /// `n × obs_dim`.
    pub obs: &'a [f32],
    /// `n × act_dim`.
    pub act: &'a [f32],
    /// `n × obs_dim`.
    pub next_obs: &'a [f32],
    /// `n` rewards; required iff the ensemble predicts the reward.
    pub reward: Option<&'a [f32]>,
}

/// How [`Ensemble::fit`] trains.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Upper bound on epochs (passes over the training split).
    pub max_epochs: usize,
    /// Minibatch rows per member.
    pub batch_size: usize,
    /// AdamW learning rate.
    pub learning_rate: f32,
    /// AdamW decoupled weight decay.
    pub weight_decay: f32,
    /// Fraction of the data held out for validation and early stopping (0 disables both).
    pub validation_fraction: f32,
    /// Stop when no member improved its validation NLL (by more than
    /// `max(1e-3, 0.5 %)`) for this many epochs; each member is then restored to the
    /// weights of its best validation NLL.
    pub patience: usize,
    /// Each member trains on its own bootstrap resample (with replacement) of the training
    /// split; otherwise on the split itself. Either way in its own shuffled order.
    pub bootstrap: bool,
    /// Clip each member's gradient to this Euclidean norm (0 = off).
    pub grad_clip: f32,
    /// Seed of the split, bootstrap and shuffling.
    pub seed: u64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self::from_spec(&EnsembleSpec::default())
    }
}

impl TrainConfig {
    /// Learning rate, weight decay and batch size from `spec`; 50 epochs at most, 10 %
    /// validation, patience 5, bootstrap on, gradient clip 2 (thesis Table D.1), seed 0.
    pub fn from_spec(spec: &EnsembleSpec) -> Self {
        Self {
            max_epochs: 50,
            batch_size: spec.batch_size.max(1) as usize,
            learning_rate: spec.learning_rate,
            weight_decay: spec.weight_decay,
            validation_fraction: 0.1,
            patience: 5,
            bootstrap: true,
            grad_clip: 2.0,
            seed: 0,
        }
    }
}

/// What [`Ensemble::fit`] did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainReport {
    /// Epochs run.
    pub epochs: usize,
    /// Rows trained on / held out.
    pub train_rows: usize,
    /// Rows held out for validation.
    pub validation_rows: usize,
    /// Mean Gaussian NLL per row, summed over members, of each epoch (normalised units,
    /// without the constant ½·ln 2π per dimension).
    pub train_nll: Vec<f32>,
    /// Validation MSE of the normalised target, averaged over members, of each epoch.
    pub validation_mse: Vec<f32>,
    /// Validation Gaussian NLL per row, summed over members, of each epoch (the early
    /// stopping criterion).
    pub validation_nll: Vec<f32>,
    /// Each member's validation MSE at its best-NLL epoch (the weights kept).
    pub best_validation_mse: Vec<f32>,
    /// Whether early stopping ended training before `max_epochs`.
    pub stopped_early: bool,
}

/// One-step predictions of every member: `mean` and `var` are `[members, rows, dim]`
/// with `dim = obs_dim (+1)`: the next observation (`obs + delta`) and, with a reward
/// head, the reward last.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MemberPredictions {
    /// Ensemble members.
    pub members: usize,
    /// Rows predicted.
    pub rows: usize,
    /// Values per row: `obs_dim`, plus one with a reward head.
    pub dim: usize,
    /// Predicted means, `[members, rows, dim]`.
    pub mean: Vec<f32>,
    /// Predicted (aleatoric) variances, `[members, rows, dim]`.
    pub var: Vec<f32>,
}

impl MemberPredictions {
    fn at(&self, k: usize, r: usize) -> usize {
        (k * self.rows + r) * self.dim
    }

    /// Mean over members, `[rows, dim]`.
    pub fn ensemble_mean(&self) -> Vec<f32> {
        let mut out = vec![0.0; self.rows * self.dim];
        for k in 0..self.members {
            let s = &self.mean[self.at(k, 0)..self.at(k, self.rows)];
            out.iter_mut().zip(s).for_each(|(o, &v)| *o += v);
        }
        out.iter_mut().for_each(|o| *o /= self.members as f32);
        out
    }

    /// Aleatoric uncertainty per row and dimension: mean over members of the predicted
    /// variance (eq. 5.15 before summing over dimensions), `[rows, dim]`.
    pub fn aleatoric_var(&self) -> Vec<f32> {
        let mut out = vec![0.0; self.rows * self.dim];
        for k in 0..self.members {
            let s = &self.var[self.at(k, 0)..self.at(k, self.rows)];
            out.iter_mut().zip(s).for_each(|(o, &v)| *o += v);
        }
        out.iter_mut().for_each(|o| *o /= self.members as f32);
        out
    }

    /// Epistemic uncertainty per row and dimension: variance over members of the mean
    /// plus variance over members of the variance (eq. 5.16 before summing over
    /// dimensions; population variances), `[rows, dim]`.
    pub fn epistemic_var(&self) -> Vec<f32> {
        let e = self.members as f64;
        (0..self.rows * self.dim)
            .map(|j| {
                let (mut m1, mut m2, mut v1, mut v2) = (0.0f64, 0.0, 0.0, 0.0);
                for k in 0..self.members {
                    let i = k * self.rows * self.dim + j;
                    let (m, v) = (self.mean[i] as f64, self.var[i] as f64);
                    m1 += m;
                    m2 += m * m;
                    v1 += v;
                    v2 += v * v;
                }
                let vm = (m2 / e - (m1 / e).powi(2)).max(0.0);
                let vv = (v2 / e - (v1 / e).powi(2)).max(0.0);
                (vm + vv) as f32
            })
            .collect()
    }
}

/// A probabilistic ensemble dynamics model (PETS / PETSUS, thesis 5.2.2): `members`
/// multi-layer perceptrons, each mapping the normalised `[obs, act]` to the mean and the
/// soft-clamped log-variance of a diagonal Gaussian over the normalised
/// `[next_obs − obs, reward?]`.
///
/// `clone` copies the weights (about 0.7 MB at the default size): share a published model
/// as `Arc<Ensemble>` and train a clone. Prediction and rollout take `&self`, so one
/// instance serves many threads, each with its own workspace.
#[derive(Debug, Clone, PartialEq)]
pub struct Ensemble {
    pub(crate) spec: EnsembleSpec,
    pub(crate) obs_dim: usize,
    pub(crate) act_dim: usize,
    /// The networks, with their packed copy for predictions and rollouts (dropped by every
    /// mutable access, so it cannot go stale).
    pub(crate) members: Members,
    pub(crate) norm: Normalizer,
    pub(crate) version: u64,
}

impl Ensemble {
    /// A freshly initialised ensemble for `obs_dim` observations and `act_dim` actions
    /// (identity normaliser until the first [`Ensemble::fit`]); weights drawn from `seed`.
    pub fn new(
        spec: &EnsembleSpec,
        obs_dim: usize,
        act_dim: usize,
        seed: u64,
    ) -> Result<Self, ModelError> {
        if spec.members == 0
            || spec.members > 64
            || spec.hidden_width == 0 && spec.hidden_layers > 0
        {
            return Err(ModelError::Config(
                "members must be in 1..=64 and hidden_width positive".into(),
            ));
        }
        if obs_dim == 0 {
            return Err(ModelError::Config("obs_dim must be positive".into()));
        }
        if spec.min_logvar >= spec.max_logvar
            || !spec.min_logvar.is_finite()
            || spec.max_logvar.is_nan()
        {
            return Err(ModelError::Config(format!(
                "need finite min_logvar < max_logvar, got {} and {}",
                spec.min_logvar, spec.max_logvar
            )));
        }
        let dim = obs_dim + spec.predict_reward as usize;
        let mut sizes = vec![obs_dim + act_dim];
        sizes.extend(std::iter::repeat_n(
            spec.hidden_width as usize,
            spec.hidden_layers as usize,
        ));
        sizes.push(2 * dim);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let members = Members::new(
            (0..spec.members)
                .map(|_| Mlp::new(&sizes, spec.activation, &mut rng))
                .collect(),
        );
        Ok(Self {
            spec: spec.clone(),
            obs_dim,
            act_dim,
            members,
            norm: Normalizer::identity(obs_dim + act_dim, dim),
            version: 0,
        })
    }

    /// The spec the ensemble was built from.
    pub fn spec(&self) -> &EnsembleSpec {
        &self.spec
    }

    /// Observation dimension.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Action dimension.
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// Number of members `E`.
    pub fn members(&self) -> usize {
        self.members.len()
    }

    /// Whether the last output is a reward.
    pub fn predicts_reward(&self) -> bool {
        self.spec.predict_reward
    }

    /// Values predicted per row: `obs_dim`, plus one with a reward head.
    pub fn target_dim(&self) -> usize {
        self.obs_dim + self.spec.predict_reward as usize
    }

    /// Model version (set by the trainer; stored in checkpoints).
    pub fn version(&self) -> u64 {
        self.version
    }

    /// Sets the model version.
    pub fn set_version(&mut self, version: u64) {
        self.version = version;
    }

    /// The normaliser statistics.
    pub fn normalizer(&self) -> &Normalizer {
        &self.norm
    }

    /// The members' networks (read-only).
    pub fn networks(&self) -> &[Mlp] {
        &self.members
    }

    /// The members' weights packed for the inference kernel (built on first use after the
    /// last change of the weights), or `None` on the generic path (no AVX2 + FMA, or forced).
    pub fn packed(&self) -> Option<&PackedNets> {
        self.members.packed()
    }

    /// Multiply-adds of one row through one member.
    pub fn macs_per_row(&self) -> usize {
        self.members[0].macs_per_row()
    }

    pub(crate) fn decoder(&self) -> Decode<'_> {
        Decode {
            dim: self.target_dim(),
            lo: self.spec.min_logvar,
            hi: self.spec.max_logvar,
            target_mean: &self.norm.target_mean,
            target_std: &self.norm.target_std,
        }
    }

    /// Writes the normalised network input of `(obs, act)` into `dst`.
    #[inline(always)]
    pub(crate) fn normalize_input(&self, obs: &[f32], act: &[f32], dst: &mut [f32]) {
        let (m, s) = (&self.norm.input_mean, &self.norm.input_std);
        let o = self.obs_dim;
        let (dst_o, dst_a) = dst.split_at_mut(o);
        for (((y, &x), &m), &s) in dst_o.iter_mut().zip(obs).zip(&m[..o]).zip(&s[..o]) {
            *y = (x - m) / s;
        }
        for (((y, &x), &m), &s) in dst_a.iter_mut().zip(act).zip(&m[o..]).zip(&s[o..]) {
            *y = (x - m) / s;
        }
    }

    fn check_rows(&self, obs: &[f32], act: &[f32]) -> Result<usize, ModelError> {
        let n = obs.len() / self.obs_dim;
        if obs.len() != n * self.obs_dim || act.len() != n * self.act_dim {
            return Err(ModelError::Shape(format!(
                "obs has {} values and act {}, not n×{} and n×{}",
                obs.len(),
                act.len(),
                self.obs_dim,
                self.act_dim
            )));
        }
        Ok(n)
    }

    /// One-step prediction of every member for `n` rows (`obs`: `n × obs_dim`, `act`:
    /// `n × act_dim`). Allocates its result; see [`Ensemble::predict_into`] for the
    /// allocation-free form.
    pub fn predict(&self, obs: &[f32], act: &[f32]) -> Result<MemberPredictions, ModelError> {
        let mut ws = BatchWorkspace::default();
        let mut out = MemberPredictions::default();
        self.predict_into(obs, act, &mut ws, &mut out)?;
        Ok(out)
    }

    /// [`Ensemble::predict`] into reusable buffers (allocates only when they grow).
    pub fn predict_into(
        &self,
        obs: &[f32],
        act: &[f32],
        ws: &mut BatchWorkspace,
        out: &mut MemberPredictions,
    ) -> Result<(), ModelError> {
        let n = self.check_rows(obs, act)?;
        let e = self.members();
        let dim = self.target_dim();
        let counts = [n; 64];
        ws.reserve(&self.members, n);
        let dec = self.decoder();
        let (od, ad, ind) = (self.obs_dim, self.act_dim, self.obs_dim + self.act_dim);
        run_batched(
            &self.members,
            self.packed(),
            &counts[..e],
            ws,
            Some(&dec),
            |_, r0, inp| {
                for (j, row) in inp.chunks_exact_mut(ind).enumerate() {
                    let r = r0 + j;
                    self.normalize_input(
                        &obs[r * od..(r + 1) * od],
                        &act[r * ad..(r + 1) * ad],
                        row,
                    );
                }
            },
            |_, _, _| {},
        );
        out.members = e;
        out.rows = n;
        out.dim = dim;
        out.mean.resize(e * n * dim, 0.0);
        out.var.resize(e * n * dim, 0.0);
        for k in 0..e {
            let o = ws.output(&self.members, k);
            for r in 0..n {
                let src = &o[r * 2 * dim..(r + 1) * 2 * dim];
                let at = (k * n + r) * dim;
                out.mean[at..at + dim].copy_from_slice(&src[..dim]);
                out.var[at..at + dim].copy_from_slice(&src[dim..]);
                for d in 0..self.obs_dim {
                    out.mean[at + d] += obs[r * od + d];
                }
            }
        }
        Ok(())
    }

    fn check_transitions(&self, data: &Transitions<'_>) -> Result<usize, ModelError> {
        let n = self.check_rows(data.obs, data.act)?;
        if data.next_obs.len() != data.obs.len() {
            return Err(ModelError::Shape(
                "next_obs and obs differ in length".into(),
            ));
        }
        match (self.predicts_reward(), data.reward) {
            (true, None) => return Err(ModelError::Shape("reward head needs rewards".into())),
            (true, Some(r)) if r.len() != n => {
                return Err(ModelError::Shape(format!(
                    "{} rewards for {n} rows",
                    r.len()
                )))
            }
            _ => {}
        }
        let finite = |s: &[f32]| s.iter().all(|x| x.is_finite());
        if !finite(data.obs)
            || !finite(data.act)
            || !finite(data.next_obs)
            || !data.reward.is_none_or(finite)
        {
            return Err(ModelError::Data("non-finite value in transitions".into()));
        }
        Ok(n)
    }

    /// Trains on `data` (continuing from the current weights): recomputes the normaliser
    /// from the training split, then runs AdamW on the Gaussian NLL summed over members,
    /// each member on its own shuffled (bootstrapped) minibatches, with early stopping on
    /// the held-out split. Deterministic for a given `cfg.seed`. CPU-bound and parallel
    /// (rayon); call it from a training thread, then publish the new model.
    pub fn fit(
        &mut self,
        data: &Transitions<'_>,
        cfg: &TrainConfig,
    ) -> Result<TrainReport, ModelError> {
        let n = self.check_transitions(data)?;
        if n < 2 {
            return Err(ModelError::Data(format!(
                "need at least 2 transitions, got {n}"
            )));
        }
        let (val_idx, train_idx) = split_rows(n, cfg);
        let (x, y) = self.fit_normalizer(data, n, &train_idx);
        let bs = cfg.batch_size.max(1).min(train_idx.len());
        let n_batches = train_idx.len().div_ceil(bs);
        let mut states = self.member_trainers(cfg, &train_idx, bs);
        let mut report = TrainReport {
            epochs: 0,
            train_rows: train_idx.len(),
            validation_rows: val_idx.len(),
            train_nll: vec![],
            validation_mse: vec![],
            validation_nll: vec![],
            best_validation_mse: vec![],
            stopped_early: false,
        };
        let mut since_improvement = 0usize;
        let mut ws = BatchWorkspace::default();
        for _epoch in 0..cfg.max_epochs {
            let loss = self.train_epoch(&mut states, &x, &y, bs, n_batches, cfg.grad_clip);
            report.epochs += 1;
            report
                .train_nll
                .push((loss / train_idx.len() as f64) as f32);
            if val_idx.is_empty() {
                continue;
            }
            let scores = self.validation_scores(&x, &y, &val_idx, &mut ws);
            report
                .validation_mse
                .push(scores.iter().map(|s| s.0).sum::<f32>() / self.members() as f32);
            report
                .validation_nll
                .push(scores.iter().map(|s| s.1).sum::<f32>());
            if self.keep_best(&mut states, &scores) {
                since_improvement = 0;
            } else {
                since_improvement += 1;
                if since_improvement >= cfg.patience.max(1) {
                    report.stopped_early = report.epochs < cfg.max_epochs;
                    break;
                }
            }
        }
        for (k, st) in states.iter_mut().enumerate() {
            if let Some(best) = st.best.take() {
                self.members[k] = best;
            }
        }
        report.best_validation_mse = states.iter().map(|s| s.best_mse).collect();
        Ok(report)
    }

    /// The network inputs `[obs, act]` (`n × (obs_dim + act_dim)`) and targets
    /// `[next_obs − obs, reward?]` (`n × target_dim`) of the rows of `data`, standardised
    /// with statistics of the rows `train_idx`, which become the normaliser.
    fn fit_normalizer(
        &mut self,
        data: &Transitions<'_>,
        n: usize,
        train_idx: &[usize],
    ) -> (Vec<f32>, Vec<f32>) {
        let (od, ad) = (self.obs_dim, self.act_dim);
        let ind = od + ad;
        let dim = self.target_dim();
        let mut x = vec![0.0f32; n * ind];
        let mut y = vec![0.0f32; n * dim];
        for r in 0..n {
            x[r * ind..r * ind + od].copy_from_slice(&data.obs[r * od..(r + 1) * od]);
            x[r * ind + od..(r + 1) * ind].copy_from_slice(&data.act[r * ad..(r + 1) * ad]);
            for d in 0..od {
                y[r * dim + d] = data.next_obs[r * od + d] - data.obs[r * od + d];
            }
            if let Some(rw) = data.reward {
                y[r * dim + od] = rw[r];
            }
        }
        let (im, is) = column_stats(&x, ind, train_idx);
        let (tm, ts) = column_stats(&y, dim, train_idx);
        self.norm = Normalizer {
            input_mean: im,
            input_std: is,
            target_mean: tm,
            target_std: ts,
        };
        standardize(&mut x, ind, &self.norm.input_mean, &self.norm.input_std);
        standardize(&mut y, dim, &self.norm.target_mean, &self.norm.target_std);
        (x, y)
    }

    /// Per-member training state for [`Ensemble::fit`]: AdamW, buffers for minibatches of
    /// `bs` rows, and the member's row order (its bootstrap resample of `train_idx`, or
    /// `train_idx` itself), each member with its own generator derived from `cfg.seed`.
    fn member_trainers(
        &self,
        cfg: &TrainConfig,
        train_idx: &[usize],
        bs: usize,
    ) -> Vec<MemberTrainer> {
        let (ind, dim) = (self.obs_dim + self.act_dim, self.target_dim());
        (0..self.members())
            .map(|k| {
                let mut mrng = ChaCha8Rng::seed_from_u64(cfg.seed ^ (0x9E37_79B9 + k as u64));
                let order = if cfg.bootstrap {
                    (0..train_idx.len())
                        .map(|_| train_idx[mrng.random_range(0..train_idx.len())])
                        .collect()
                } else {
                    train_idx.to_vec()
                };
                MemberTrainer {
                    opt: AdamW::new(&self.members[k], cfg.learning_rate, cfg.weight_decay),
                    grads: MlpBuffers::zeros_like(&self.members[k]),
                    cache: TrainCache::default(),
                    xb: vec![0.0; bs * ind],
                    yb: vec![0.0; bs * dim],
                    dout: vec![0.0; bs * 2 * dim],
                    order,
                    rng: mrng,
                    loss: 0.0,
                    best_mse: f32::INFINITY,
                    best_nll: f32::INFINITY,
                    best: None,
                }
            })
            .collect()
    }

    /// One pass over the training split: every member reshuffles its row order, then
    /// takes `n_batches` AdamW steps on minibatches of `bs` rows of the standardised `x`,
    /// `y`, with its gradient clipped to norm `clip` (0 = off); members run in parallel.
    /// Returns the summed NLL of all rows of all members.
    fn train_epoch(
        &mut self,
        states: &mut [MemberTrainer],
        x: &[f32],
        y: &[f32],
        bs: usize,
        n_batches: usize,
        clip: f32,
    ) -> f64 {
        let (ind, dim) = (self.obs_dim + self.act_dim, self.target_dim());
        let (lo, hi) = (self.spec.min_logvar, self.spec.max_logvar);
        states.iter_mut().for_each(|s| {
            let MemberTrainer { order, rng, .. } = s;
            order.shuffle(rng);
            s.loss = 0.0;
        });
        // Members are independent, so there is no barrier per minibatch: each worker
        // repeatedly takes a free member with the fewest minibatches done, runs its next
        // one and releases it. With E members on T threads a barrier per minibatch would
        // idle threads whenever T does not divide E (5 on 2: one sixth of the time); here
        // all members finish within about one minibatch of each other. A member's
        // minibatches still run in order, one thread at a time, so the result does not
        // depend on the schedule or the thread count.
        let slots: Vec<std::sync::Mutex<(&mut Mlp, &mut MemberTrainer)>> = self
            .members
            .iter_mut()
            .zip(states.iter_mut())
            .map(std::sync::Mutex::new)
            .collect();
        let done: Vec<std::sync::atomic::AtomicUsize> = (0..slots.len())
            .map(|_| std::sync::atomic::AtomicUsize::new(0))
            .collect();
        let worker = || {
            use std::sync::atomic::Ordering::Relaxed;
            let mut order: Vec<usize> = (0..slots.len()).collect();
            loop {
                order.sort_by_key(|&k| (done[k].load(Relaxed), k));
                let Some((k, mut slot)) = order.iter().find_map(|&k| {
                    if done[k].load(Relaxed) >= n_batches {
                        return None;
                    }
                    let g = slots[k].try_lock().ok()?;
                    (done[k].load(Relaxed) < n_batches).then_some((k, g))
                }) else {
                    // Every unfinished member is running on another worker.
                    return;
                };
                let (mlp, st) = &mut *slot;
                let r0 = done[k].load(Relaxed) * bs;
                let rows = (st.order.len() - r0).min(bs);
                for j in 0..rows {
                    let r = st.order[r0 + j];
                    st.xb[j * ind..(j + 1) * ind].copy_from_slice(&x[r * ind..(r + 1) * ind]);
                    st.yb[j * dim..(j + 1) * dim].copy_from_slice(&y[r * dim..(r + 1) * dim]);
                }
                mlp.forward_train(rows, &st.xb, &mut st.cache);
                st.loss +=
                    nll_grad(&st.cache.out, &st.yb, rows, dim, lo, hi, &mut st.dout) * rows as f64;
                mlp.backward(&mut st.cache, &mut st.dout, &mut st.grads);
                let mut scale = 1.0;
                if clip > 0.0 {
                    let norm = st.grads.norm();
                    if norm > clip {
                        scale = clip / norm;
                    }
                }
                st.opt.step_scaled(mlp, &st.grads, scale);
                // Under the lock: whoever takes the member next sees the new count.
                done[k].fetch_add(1, Relaxed);
            }
        };
        let workers = rayon::current_num_threads().min(slots.len()).max(1);
        rayon::scope(|sc| {
            for _ in 1..workers {
                sc.spawn(|_| worker());
            }
            worker();
        });
        drop(slots);
        states.iter().map(|s| s.loss).sum::<f64>()
    }

    /// Early-stopping bookkeeping after a validation pass with per-member `(MSE, NLL)`
    /// `scores`: a member at its best NLL so far keeps a copy of its weights (restored at
    /// the end of [`Ensemble::fit`]). Returns whether any member improved on its previous
    /// best by more than `max(1e-3, 0.5 %)` (or had none).
    fn keep_best(&self, states: &mut [MemberTrainer], scores: &[(f32, f32)]) -> bool {
        let mut improved = false;
        for (k, st) in states.iter_mut().enumerate() {
            let (mse, nll) = scores[k];
            let margin = 1e-3f32.max(0.005 * st.best_nll.abs());
            if !st.best_nll.is_finite() || nll < st.best_nll - margin {
                improved = true;
            }
            if nll < st.best_nll {
                st.best_nll = nll;
                st.best_mse = mse;
                st.best = Some(self.members[k].clone());
            }
        }
        improved
    }

    /// Per-member `(MSE, NLL)` of the normalised prediction on rows `idx` of `x`/`y`.
    fn validation_scores(
        &self,
        x: &[f32],
        y: &[f32],
        idx: &[usize],
        ws: &mut BatchWorkspace,
    ) -> Vec<(f32, f32)> {
        let ind = self.obs_dim + self.act_dim;
        let dim = self.target_dim();
        let e = self.members();
        let n = idx.len();
        ws.reserve(&self.members, n);
        let counts = vec![n; e];
        // Validation runs between training batches, on weights that change every epoch:
        // sgemm (packing would be rebuilt for each evaluation).
        run_batched(
            &self.members,
            None,
            &counts,
            ws,
            None,
            |_, r0, inp| {
                for (j, row) in inp.chunks_exact_mut(ind).enumerate() {
                    let r = idx[r0 + j];
                    row.copy_from_slice(&x[r * ind..(r + 1) * ind]);
                }
            },
            |_, _, _| {},
        );
        let dec = self.decoder();
        (0..e)
            .map(|k| {
                let o = ws.output(&self.members, k);
                let (mut se, mut nll) = (0.0f64, 0.0f64);
                for (j, &r) in idx.iter().enumerate() {
                    for d in 0..dim {
                        let err = o[j * 2 * dim + d] - y[r * dim + d];
                        let lv = dec.clamp_logvar(o[j * 2 * dim + dim + d]);
                        se += (err * err) as f64;
                        nll += 0.5 * (err * err * exp_approx(-lv) + lv) as f64;
                    }
                }
                ((se / (n * dim) as f64) as f32, (nll / n as f64) as f32)
            })
            .collect()
    }

    /// Gaussian NLL (mean over rows, summed over members and dimensions, normalised units,
    /// without ½·ln 2π) of normalised inputs `x` (`[members, rows, in]`, one batch per
    /// member) against normalised targets `y` (`[members, rows, dim]`), and its gradient
    /// with respect to every member's parameters. For gradient checks and diagnostics.
    pub fn nll_and_grad(&self, x: &[f32], y: &[f32], rows: usize) -> (f64, Vec<MlpBuffers>) {
        let ind = self.obs_dim + self.act_dim;
        let dim = self.target_dim();
        let (lo, hi) = (self.spec.min_logvar, self.spec.max_logvar);
        let mut total = 0.0;
        let mut grads = vec![];
        for (k, mlp) in self.members.iter().enumerate() {
            let mut cache = TrainCache::default();
            mlp.forward_train(rows, &x[k * rows * ind..(k + 1) * rows * ind], &mut cache);
            let mut d = vec![0.0; rows * 2 * dim];
            total += nll_grad(
                &cache.out,
                &y[k * rows * dim..(k + 1) * rows * dim],
                rows,
                dim,
                lo,
                hi,
                &mut d,
            );
            let mut g = MlpBuffers::zeros_like(mlp);
            mlp.backward(&mut cache, &mut d, &mut g);
            grads.push(g);
        }
        (total, grads)
    }

    /// Mutable access to the members' networks (for tests and custom initialisation).
    /// Drops the packed copy, which is rebuilt from the changed weights on next use.
    pub fn networks_mut(&mut self) -> &mut [Mlp] {
        &mut self.members
    }
}

/// The validation rows and the training rows of [`Ensemble::fit`]: a shuffle of `0..n`
/// seeded by `cfg.seed`, its first `validation_fraction` (at most half, and at least one
/// training row left) held out.
fn split_rows(n: usize, cfg: &TrainConfig) -> (Vec<usize>, Vec<usize>) {
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut idx: Vec<usize> = (0..n).collect();
    idx.shuffle(&mut rng);
    let n_val =
        ((n as f64 * cfg.validation_fraction.clamp(0.0, 0.5) as f64).round() as usize).min(n - 1);
    let train_idx = idx.split_off(n_val);
    (idx, train_idx)
}

/// `(v − mean) / std` per column of the row-major `data` (`width` columns), in place.
fn standardize(data: &mut [f32], width: usize, mean: &[f32], std: &[f32]) {
    for row in data.chunks_exact_mut(width) {
        for ((v, &m), &s) in row.iter_mut().zip(mean).zip(std) {
            *v = (*v - m) / s;
        }
    }
}

/// One member's state during [`Ensemble::fit`].
struct MemberTrainer {
    opt: AdamW,
    grads: MlpBuffers,
    cache: TrainCache,
    xb: Vec<f32>,
    yb: Vec<f32>,
    dout: Vec<f32>,
    order: Vec<usize>,
    rng: ChaCha8Rng,
    loss: f64,
    best_mse: f32,
    best_nll: f32,
    best: Option<Mlp>,
}
