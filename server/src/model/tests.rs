//! Tests of the ensemble model as a whole: the NLL gradient against finite differences,
//! calibration of the aleatoric variance, separation of aleatoric and epistemic
//! uncertainty, one-step accuracy on Pendulum and CartPole (also with a reward head),
//! reproducible training, and the rollout semantics (agreement with prediction, TS1 /
//! TS∞ propagation, the mean path, early stop, independence of the thread count,
//! workspace reuse, weight changes reaching the packed kernel). Checkpoint round trips
//! are tested in [`super::checkpoint`], the kernel's parts next to their code.

use std::sync::OnceLock;

use foresight_proto::{EnsembleSpec, Propagation};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::*;

fn small_spec(members: u32, layers: u32, width: u32) -> EnsembleSpec {
    EnsembleSpec {
        members,
        hidden_layers: layers,
        hidden_width: width,
        ..Default::default()
    }
}

/// Finite-difference check of the Gaussian NLL gradient through the whole ensemble:
/// normalised inputs, every member, SiLU layers, mean head and the soft-clamped
/// log-variance head (bounds narrow enough that the clamp is active).
#[test]
#[allow(clippy::needless_range_loop)]
fn nll_gradient_matches_finite_differences() {
    let spec = EnsembleSpec {
        members: 3,
        hidden_layers: 2,
        hidden_width: 12,
        predict_reward: true,
        min_logvar: -1.0,
        max_logvar: 0.3,
        ..Default::default()
    };
    let (od, ad, rows) = (2, 1, 7);
    let mut m = Ensemble::new(&spec, od, ad, 11).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    // Larger output weights push raw log-variances into both clamp regions.
    for net in m.networks_mut() {
        let last = net.layers.last_mut().unwrap();
        last.weight.iter_mut().for_each(|w| *w *= 6.0);
        for l in &mut net.layers {
            l.bias
                .iter_mut()
                .for_each(|b| *b = rng.random_range(-0.3..0.3));
        }
    }
    let e = m.members();
    let dim = m.target_dim();
    let x: Vec<f32> = (0..e * rows * (od + ad))
        .map(|_| rng.random_range(-1.5..1.5))
        .collect();
    let y: Vec<f32> = (0..e * rows * dim)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let (_, grads) = m.nll_and_grad(&x, &y, rows);
    let (mut num, mut den, mut count) = (0.0f64, 0.0f64, 0usize);
    for k in 0..e {
        for li in 0..m.networks()[k].layers.len() {
            let nw = m.networks()[k].layers[li].weight.len();
            let nb = m.networks()[k].layers[li].bias.len();
            for pi in 0..nw + nb {
                let h = 5e-3f32;
                let eval = |delta: f32, m: &mut Ensemble| {
                    let l = &mut m.networks_mut()[k].layers[li];
                    let p = if pi < nw {
                        &mut l.weight[pi]
                    } else {
                        &mut l.bias[pi - nw]
                    };
                    let orig = *p;
                    *p = orig + delta;
                    let v = m.nll_and_grad(&x, &y, rows).0;
                    let l = &mut m.networks_mut()[k].layers[li];
                    if pi < nw {
                        l.weight[pi] = orig;
                    } else {
                        l.bias[pi - nw] = orig;
                    }
                    v
                };
                let fd = (eval(h, &mut m) - eval(-h, &mut m)) / (2.0 * h as f64);
                let an = if pi < nw {
                    grads[k].weight[li][pi]
                } else {
                    grads[k].bias[li][pi - nw]
                } as f64;
                num += (fd - an).powi(2);
                den += fd.powi(2);
                count += 1;
            }
        }
    }
    let rel = (num / den).sqrt();
    assert!(count > 500);
    assert!(
        rel < 1e-2,
        "relative gradient error {rel} over {count} parameters"
    );
}

/// 1-D regression as a dynamics model: obs = x, no action, next_obs = x + y.
fn regression_data(
    n: usize,
    lo: f32,
    hi: f32,
    sigma: impl Fn(f32) -> f32,
    seed: u64,
) -> (Vec<f32>, Vec<f32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let x: Vec<f32> = (0..n).map(|_| rng.random_range(lo..hi)).collect();
    let next = x
        .iter()
        .map(|&x| {
            let eps: f32 = rng.sample(StandardNormal);
            x + x.sin() + sigma(x) * eps
        })
        .collect();
    (x, next)
}

fn fit_1d(sigma: fn(f32) -> f32, seed: u64) -> Ensemble {
    let (x, next) = regression_data(4000, -2.0, 2.0, sigma, seed);
    let mut m = Ensemble::new(&small_spec(5, 3, 64), 1, 0, seed).unwrap();
    let cfg = TrainConfig {
        max_epochs: 150,
        batch_size: 128,
        learning_rate: 2e-3,
        patience: 15,
        seed,
        ..Default::default()
    };
    let rep = m
        .fit(
            &Transitions {
                obs: &x,
                act: &[],
                next_obs: &next,
                reward: None,
            },
            &cfg,
        )
        .unwrap();
    assert!(rep.epochs > 5, "{rep:?}");
    m
}

fn hetero_sigma(x: f32) -> f32 {
    0.1 * (0.4 * x).exp()
}

fn homo_sigma(_x: f32) -> f32 {
    0.1
}

fn hetero_model() -> &'static Ensemble {
    static M: OnceLock<Ensemble> = OnceLock::new();
    M.get_or_init(|| fit_1d(hetero_sigma, 1))
}

fn homo_model() -> &'static Ensemble {
    static M: OnceLock<Ensemble> = OnceLock::new();
    M.get_or_init(|| fit_1d(homo_sigma, 2))
}

fn grid(lo: f32, hi: f32, n: usize) -> Vec<f32> {
    (0..n)
        .map(|i| lo + (hi - lo) * i as f32 / (n - 1) as f32)
        .collect()
}

/// y = sin x + σ(x)·ε with σ(x) = 0.1·e^{0.4x} (0.045 … 0.22 on the training range): the
/// learned aleatoric σ is within 15 % of the truth, averaged over the range.
#[test]
fn heteroscedastic_aleatoric_sigma_is_calibrated() {
    let m = hetero_model();
    let xs = grid(-1.9, 1.9, 200);
    let p = m.predict(&xs, &[]).unwrap();
    let ale = p.aleatoric_var();
    let mean = p.ensemble_mean();
    let mut rel = 0.0;
    let mut mean_err = 0.0;
    for (i, &x) in xs.iter().enumerate() {
        rel += ((ale[i].sqrt() - hetero_sigma(x)) / hetero_sigma(x)).abs();
        mean_err += (mean[i] - x - x.sin()).abs();
    }
    rel /= xs.len() as f32;
    mean_err /= xs.len() as f32;
    eprintln!("mean relative σ error {rel:.4}, mean abs error of the mean {mean_err:.4}");
    assert!(
        rel < 0.15,
        "aleatoric σ off by {:.1} % on average",
        rel * 100.0
    );
    assert!(mean_err < 0.05, "mean off by {mean_err}");
}

/// Trained only on x ∈ [−2, 2]: epistemic variance at |x| ∈ [4, 6] is ≥ 5× its value
/// inside; the aleatoric variance (true noise constant) does not jump the same way.
#[test]
fn epistemic_grows_outside_training_range_aleatoric_does_not() {
    let m = homo_model();
    let inside = grid(-2.0, 2.0, 101);
    let mut outside = grid(-6.0, -4.0, 51);
    outside.extend(grid(4.0, 6.0, 51));
    let avg = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
    let pi = m.predict(&inside, &[]).unwrap();
    let po = m.predict(&outside, &[]).unwrap();
    let (ei, eo) = (avg(&pi.epistemic_var()), avg(&po.epistemic_var()));
    let (ai, ao) = (avg(&pi.aleatoric_var()), avg(&po.aleatoric_var()));
    let (er, ar) = (eo / ei, ao / ai);
    eprintln!("epistemic {ei:.3e} → {eo:.3e} (×{er:.1}); aleatoric {ai:.3e} → {ao:.3e} (×{ar:.2})");
    assert!(er >= 5.0, "epistemic only ×{er}");
    assert!(ar < 0.2 * er, "aleatoric jumps ×{ar} (epistemic ×{er})");
    // Inside, the aleatoric part dominates and matches the true noise variance 0.01.
    assert!(
        (ai.sqrt() - 0.1).abs() < 0.015,
        "aleatoric σ inside {}",
        ai.sqrt()
    );
    assert!(ei < ai);
}

/// Random-action transitions of an environment: `episodes` episodes of `steps` steps.
fn env_data(name: &str, episodes: u64, steps: usize, seed: u64) -> (usize, usize, [Vec<f32>; 3]) {
    let mut env = foresight_envs::make(name).unwrap();
    let od = env.observation_space().low.len();
    let ad = env.action_space().low.len();
    let (lo, hi) = (
        env.action_space().low.clone(),
        env.action_space().high.clone(),
    );
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut obs, mut act, mut next) = (vec![], vec![], vec![]);
    let mut o2 = vec![0.0; od];
    for ep in 0..episodes {
        let mut o = env.reset(seed * 1000 + ep);
        for _ in 0..steps {
            let a: Vec<f32> = (0..ad).map(|d| rng.random_range(lo[d]..=hi[d])).collect();
            let info = env.step_into(&a, &mut o2);
            obs.extend_from_slice(&o);
            act.extend_from_slice(&a);
            next.extend_from_slice(&o2);
            if info.terminated || info.truncated {
                o = env.reset(seed * 1000 + ep + 500_000 + obs.len() as u64);
            } else {
                o.copy_from_slice(&o2);
            }
        }
    }
    (od, ad, [obs, act, next])
}

/// One-step normalised MSE on held-out episodes: per dimension, MSE of the predicted
/// mean change over the variance of the true change, averaged over dimensions.
fn env_nmse(name: &str) -> f32 {
    let (od, ad, [obs, act, next]) = env_data(name, 24, 150, 1);
    let (_, _, [tobs, tact, tnext]) = env_data(name, 6, 150, 2);
    let mut m = Ensemble::new(&small_spec(5, 3, 128), od, ad, 5).unwrap();
    let cfg = TrainConfig {
        max_epochs: 60,
        batch_size: 128,
        learning_rate: 2e-3,
        patience: 8,
        ..Default::default()
    };
    let rep = m
        .fit(
            &Transitions {
                obs: &obs,
                act: &act,
                next_obs: &next,
                reward: None,
            },
            &cfg,
        )
        .unwrap();
    let p = m.predict(&tobs, &tact).unwrap();
    let mean = p.ensemble_mean();
    let n = tobs.len() / od;
    let mut nmse = 0.0;
    for d in 0..od {
        let delta: Vec<f32> = (0..n)
            .map(|i| tnext[i * od + d] - tobs[i * od + d])
            .collect();
        let mu = delta.iter().sum::<f32>() / n as f32;
        let var = delta.iter().map(|v| (v - mu).powi(2)).sum::<f32>() / n as f32;
        let mse = (0..n)
            .map(|i| (mean[i * od + d] - tnext[i * od + d]).powi(2))
            .sum::<f32>()
            / n as f32;
        nmse += mse / var.max(1e-12);
    }
    nmse /= od as f32;
    eprintln!(
        "{name}: held-out one-step NMSE {nmse:.5} after {} epochs",
        rep.epochs
    );
    nmse
}

#[test]
fn pendulum_one_step_nmse_below_005() {
    let nmse = env_nmse("pendulum");
    assert!(nmse < 0.05, "pendulum NMSE {nmse}");
}

#[test]
fn cartpole_one_step_nmse_below_005() {
    let nmse = env_nmse("cartpole");
    assert!(nmse < 0.05, "cartpole NMSE {nmse}");
}

/// Every propagation mode.
const PROPAGATIONS: [Propagation; 3] = [
    Propagation::Ts1,
    Propagation::TsInf,
    Propagation::Expectation,
];

/// A TS1 request with the mean path, seed 0.
fn ts1_request<'a>(
    start_obs: &'a [f32],
    actions: &'a [f32],
    n_seq: usize,
    horizon: usize,
    particles: usize,
) -> RolloutRequest<'a> {
    RolloutRequest {
        start_obs,
        actions,
        n_seq,
        horizon,
        particles,
        propagation: Propagation::Ts1,
        uncertainty: true,
        seed: 0,
    }
}

fn rollout_model() -> Ensemble {
    let spec = EnsembleSpec {
        members: 4,
        hidden_layers: 2,
        hidden_width: 24,
        predict_reward: true,
        ..Default::default()
    };
    let mut m = Ensemble::new(&spec, 3, 2, 9).unwrap();
    // Larger initial weights so members disagree visibly.
    for net in m.networks_mut() {
        for l in &mut net.layers {
            l.weight.iter_mut().for_each(|w| *w *= 3.0);
        }
    }
    m
}

/// The rollout's first step agrees with one-step prediction: the mean path of member k
/// is member k's predicted mean, the uncertainties are the documented reductions of the
/// members' predictions, expectation particles are mean-path states, and rollouts are
/// reproducible from the seed.
#[test]
fn rollout_matches_prediction_and_is_reproducible() {
    let m = rollout_model();
    let (ns, hz, p) = (5usize, 4usize, 6usize);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let start = [0.3f32, -0.2, 0.5];
    let actions: Vec<f32> = (0..ns * hz * 2)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let mk = |prop, seed| RolloutRequest {
        start_obs: &start,
        actions: &actions,
        n_seq: ns,
        horizon: hz,
        particles: p,
        propagation: prop,
        uncertainty: true,
        seed,
    };
    let e = m.members();
    for prop in [
        Propagation::Ts1,
        Propagation::TsInf,
        Propagation::Expectation,
    ] {
        let t = m.rollout_collect(&mk(prop, 1)).unwrap();
        assert_eq!(t.states.len(), hz * ns * p * 3);
        assert_eq!(t.reward.len(), hz * ns * p);
        assert_eq!(t.aleatoric_var.len(), hz * ns);
        assert!(t.states.iter().all(|v| v.is_finite()));
        // Reproducible.
        assert_eq!(t, m.rollout_collect(&mk(prop, 1)).unwrap());
        if prop != Propagation::Expectation {
            assert_ne!(t.states, m.rollout_collect(&mk(prop, 2)).unwrap().states);
        }
        // Step 0 against predict().
        for s in 0..ns {
            let a0 = &actions[s * hz * 2..s * hz * 2 + 2];
            let pr = m.predict(&start, a0).unwrap();
            let (mut ale, mut epi) = (0.0f32, 0.0f32);
            let ale_d = pr.aleatoric_var();
            let epi_d = pr.epistemic_var();
            for d in 0..3 {
                ale += ale_d[d];
                epi += epi_d[d];
            }
            assert!((t.aleatoric_var[s] - ale).abs() <= 1e-5 * ale.abs().max(1.0));
            assert!(
                (t.epistemic_var[s] - epi).abs() <= 1e-4 * epi.abs().max(1e-3),
                "{} {}",
                t.epistemic_var[s],
                epi
            );
            for k in 0..e {
                for d in 0..3 {
                    let mp = t.mean_path[(s * e + k) * 3 + d];
                    assert_eq!(mp, pr.mean[k * 4 + d], "mean path member {k}");
                }
            }
            if prop == Propagation::Expectation {
                for j in 0..p {
                    for d in 0..3 {
                        assert_eq!(
                            t.states[(s * p + j) * 3 + d],
                            t.mean_path[(s * e + j % e) * 3 + d]
                        );
                    }
                }
            }
        }
    }
    // Entropy forms are finite, and the mean path of a later step feeds each member its
    // own previous mean: check step 1 of member 0 against a manual two-step prediction.
    let t = m.rollout_collect(&mk(Propagation::Ts1, 1)).unwrap();
    assert!(t
        .aleatoric_entropy
        .iter()
        .chain(&t.epistemic_entropy)
        .all(|v| v.is_finite()));
    let s = 2;
    for k in 0..e {
        let s1 = &t.mean_path[(s * e + k) * 3..(s * e + k + 1) * 3];
        let a1 = &actions[(s * hz + 1) * 2..(s * hz + 2) * 2];
        let pr = m.predict(s1, a1).unwrap();
        let s2 = &t.mean_path[((ns + s) * e + k) * 3..((ns + s) * e + k + 1) * 3];
        assert_eq!(s2, &pr.mean[k * 4..k * 4 + 3]);
    }
}

/// TS1 particles spread like the ensemble's predictive mixture: at step 0 the particle
/// variance matches aleatoric + variance of the member means (law of total variance).
#[test]
fn ts1_particles_follow_the_predictive_mixture() {
    let m = rollout_model();
    let start = [0.1f32, 0.4, -0.3];
    let (ns, p) = (1usize, 20_000usize);
    let actions = vec![0.2f32, -0.5];
    let t = m
        .rollout_collect(&RolloutRequest {
            start_obs: &start,
            actions: &actions,
            n_seq: ns,
            horizon: 1,
            particles: p,
            propagation: Propagation::Ts1,
            uncertainty: true,
            seed: 3,
        })
        .unwrap();
    let pr = m.predict(&start, &actions).unwrap();
    let e = m.members() as f32;
    for d in 0..3 {
        let xs: Vec<f64> = (0..p).map(|j| t.states[j * 3 + d] as f64).collect();
        let mu = xs.iter().sum::<f64>() / p as f64;
        let var = xs.iter().map(|x| (x - mu).powi(2)).sum::<f64>() / p as f64;
        let mut mm = 0.0;
        let mut al = 0.0;
        for k in 0..m.members() {
            mm += pr.mean[k * 4 + d] / e;
            al += pr.var[k * 4 + d] / e;
        }
        let vm: f32 = (0..m.members())
            .map(|k| (pr.mean[k * 4 + d] - mm).powi(2))
            .sum::<f32>()
            / e;
        let want = (al + vm) as f64;
        assert!(
            (mu - mm as f64).abs() < 4.0 * (want / p as f64).sqrt() + 1e-6,
            "mean dim {d}"
        );
        assert!(
            (var - want).abs() < 0.05 * want,
            "var dim {d}: {var} vs {want}"
        );
    }
}

/// Rollouts and predictions do not depend on the number of threads (which changes how
/// rows are split into tasks).
#[test]
fn results_do_not_depend_on_thread_count() {
    let m = rollout_model();
    let (ns, hz, p) = (40usize, 3usize, 10usize);
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let start = [0.3f32, -0.2, 0.5];
    let actions: Vec<f32> = (0..ns * hz * 2)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let req = RolloutRequest {
        start_obs: &start,
        actions: &actions,
        n_seq: ns,
        horizon: hz,
        particles: p,
        propagation: Propagation::Ts1,
        uncertainty: true,
        seed: 5,
    };
    let obs: Vec<f32> = (0..900 * 3).map(|_| rng.random_range(-1.0..1.0)).collect();
    let act: Vec<f32> = (0..900 * 2).map(|_| rng.random_range(-1.0..1.0)).collect();
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            (
                m.rollout_collect(&req).unwrap(),
                m.predict(&obs, &act).unwrap(),
            )
        })
    };
    let (t1, p1) = run(1);
    let (t4, p4) = run(4);
    assert_eq!(t1, t4);
    assert_eq!(p1, p4);
}

/// TSinf keeps particle j with member j mod E for the whole horizon, TS1 reassigns: with
/// (almost) no aleatoric noise, TSinf particles coincide with their member's mean path,
/// TS1 particles leave it.
#[test]
fn tsinf_keeps_members_ts1_reassigns() {
    let spec = EnsembleSpec {
        members: 4,
        hidden_layers: 2,
        hidden_width: 24,
        min_logvar: -30.0,
        max_logvar: -29.0,
        ..Default::default()
    };
    let mut m = Ensemble::new(&spec, 3, 2, 9).unwrap();
    for net in m.networks_mut() {
        for l in &mut net.layers {
            l.weight.iter_mut().for_each(|w| *w *= 3.0);
        }
    }
    let (ns, hz, p) = (3usize, 6usize, 8usize);
    let e = m.members();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let start = [0.3f32, -0.2, 0.5];
    let actions: Vec<f32> = (0..ns * hz * 2)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let run = |prop| {
        m.rollout_collect(&RolloutRequest {
            start_obs: &start,
            actions: &actions,
            n_seq: ns,
            horizon: hz,
            particles: p,
            propagation: prop,
            uncertainty: true,
            seed: 1,
        })
        .unwrap()
    };
    let max_dev = |t: &Trajectories| {
        let mut worst = 0.0f32;
        for h in 0..hz {
            for s in 0..ns {
                for j in 0..p {
                    for d in 0..3 {
                        let x = t.states[((h * ns + s) * p + j) * 3 + d];
                        let mp = t.mean_path[((h * ns + s) * e + j % e) * 3 + d];
                        worst = worst.max((x - mp).abs());
                    }
                }
            }
        }
        worst
    };
    let (inf, ts1) = (
        max_dev(&run(Propagation::TsInf)),
        max_dev(&run(Propagation::Ts1)),
    );
    assert!(
        inf < 1e-3,
        "TSinf particles leave their member's mean path by {inf}"
    );
    assert!(
        ts1 > 1e-2,
        "TS1 particles stay on one member's mean path ({ts1})"
    );
}

/// The reward head learns Pendulum's reward (one-step normalised MSE < 0.05).
#[test]
fn pendulum_reward_head_learns_reward() {
    let mut env = foresight_envs::make("pendulum").unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (mut obs, mut act, mut next, mut rew) = (vec![], vec![], vec![], vec![]);
    let mut o2 = vec![0.0; 3];
    for ep in 0..30 {
        let mut o = env.reset(ep);
        for _ in 0..100 {
            let a = [rng.random_range(-2.0f32..=2.0)];
            let info = env.step_into(&a, &mut o2);
            obs.extend_from_slice(&o);
            act.extend_from_slice(&a);
            next.extend_from_slice(&o2);
            rew.push(info.reward);
            o.copy_from_slice(&o2);
        }
    }
    let n = rew.len();
    let split = n * 5 / 6;
    let spec = EnsembleSpec {
        predict_reward: true,
        ..small_spec(3, 3, 64)
    };
    let mut m = Ensemble::new(&spec, 3, 1, 2).unwrap();
    let cfg = TrainConfig {
        max_epochs: 60,
        batch_size: 128,
        learning_rate: 2e-3,
        patience: 8,
        ..Default::default()
    };
    m.fit(
        &Transitions {
            obs: &obs[..split * 3],
            act: &act[..split],
            next_obs: &next[..split * 3],
            reward: Some(&rew[..split]),
        },
        &cfg,
    )
    .unwrap();
    let p = m.predict(&obs[split * 3..], &act[split..]).unwrap();
    let mean = p.ensemble_mean();
    let held = &rew[split..];
    let mu = held.iter().sum::<f32>() / held.len() as f32;
    let var = held.iter().map(|r| (r - mu).powi(2)).sum::<f32>() / held.len() as f32;
    let mse = held
        .iter()
        .enumerate()
        .map(|(i, r)| (mean[i * 4 + 3] - r).powi(2))
        .sum::<f32>()
        / held.len() as f32;
    eprintln!("pendulum reward NMSE {:.5}", mse / var);
    assert!(mse / var < 0.05, "reward NMSE {}", mse / var);
}

/// Training is reproducible from its seeds (also across thread counts), and a different
/// seed gives a different model.
#[test]
fn training_is_reproducible() {
    let (x, next) = regression_data(600, -2.0, 2.0, homo_sigma, 7);
    let data = Transitions {
        obs: &x,
        act: &[],
        next_obs: &next,
        reward: None,
    };
    let train = |seed: u64, threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut m = Ensemble::new(&small_spec(3, 2, 16), 1, 0, 1).unwrap();
            let cfg = TrainConfig {
                max_epochs: 4,
                batch_size: 64,
                seed,
                ..Default::default()
            };
            let rep = m.fit(&data, &cfg).unwrap();
            (m, rep)
        })
    };
    let (a, ra) = train(3, 1);
    let (b, rb) = train(3, 3);
    assert_eq!(a, b);
    assert_eq!(ra, rb);
    let (c, _) = train(4, 2);
    assert_ne!(a, c);
}

/// One workspace can serve ensembles of different shapes one after the other (the planner
/// keeps workspaces across model updates and config changes).
#[test]
fn workspace_survives_a_change_of_architecture() {
    // Same members and input/output widths, wider hidden layers.
    let small = Ensemble::new(&small_spec(5, 1, 8), 3, 2, 1).unwrap();
    let big = Ensemble::new(&small_spec(5, 3, 40), 3, 2, 1).unwrap();
    let start = [0.1f32, 0.2, 0.3];
    let actions = vec![0.5f32; 4 * 3 * 2];
    let req = RolloutRequest {
        start_obs: &start,
        actions: &actions,
        n_seq: 4,
        horizon: 3,
        particles: 5,
        propagation: Propagation::Ts1,
        uncertainty: true,
        seed: 2,
    };
    let mut ws = RolloutWorkspace::default();
    let collect = |m: &Ensemble, ws: &mut RolloutWorkspace| {
        let mut v = vec![];
        m.rollout(&req, ws, |s| v.extend_from_slice(s.next_states))
            .unwrap();
        v
    };
    for m in [&small, &big, &small] {
        let fresh = collect(m, &mut RolloutWorkspace::default());
        assert_eq!(collect(m, &mut ws), fresh);
    }
}

/// `rollout_until` stops after the step whose callback breaks, reports it, and the steps
/// it did run equal those of a full rollout.
#[test]
fn rollout_until_stops_early() {
    let m = rollout_model();
    let (ns, hz, p) = (4usize, 6usize, 5usize);
    let start = [0.3f32, -0.2, 0.5];
    let actions: Vec<f32> = (0..ns * hz * 2).map(|i| (i as f32 * 0.37).sin()).collect();
    let req = RolloutRequest {
        start_obs: &start,
        actions: &actions,
        n_seq: ns,
        horizon: hz,
        particles: p,
        propagation: Propagation::Ts1,
        uncertainty: true,
        seed: 11,
    };
    let full = m.rollout_collect(&req).unwrap();
    let mut ws = RolloutWorkspace::default();
    // Reported (step, first sequence, next states) of every task.
    let seen = std::sync::Mutex::new(Vec::new());
    let done = m
        .rollout_until(&req, &mut ws, |st| {
            seen.lock()
                .unwrap()
                .push((st.h, st.seq0, st.n_seq, st.next_states.to_vec()));
            if st.h == 2 {
                std::ops::ControlFlow::Break(())
            } else {
                std::ops::ControlFlow::Continue(())
            }
        })
        .unwrap();
    assert!(!done);
    let seen = seen.into_inner().unwrap();
    assert!(seen.iter().all(|(h, ..)| *h <= 2));
    assert!(seen.iter().any(|(h, ..)| *h == 2));
    for (h, s0, m, states) in &seen {
        let at = (h * ns + s0) * p * 3;
        assert_eq!(states[..], full.states[at..at + m * p * 3]);
    }
    // Never breaking runs every step of every sequence.
    let steps = std::sync::atomic::AtomicUsize::new(0);
    let done = m
        .rollout_until(&req, &mut ws, |st| {
            steps.fetch_add(st.n_seq, std::sync::atomic::Ordering::Relaxed);
            std::ops::ControlFlow::Continue(())
        })
        .unwrap();
    assert!(done);
    assert_eq!(steps.into_inner(), hz * ns);
}

/// The whole-horizon rollout tasks give the same results with 1 and 2 rayon threads (and
/// more), for every propagation, with an uneven number of sequences, through both
/// `rollout` and the concurrent `rollout_until` callback; a break on the last step still
/// counts as complete.
#[test]
fn rollout_tasks_do_not_depend_on_thread_count() {
    let m = rollout_model();
    let (ns, hz, p) = (37usize, 4usize, 7usize);
    let start = [0.3f32, -0.2, 0.5];
    let actions: Vec<f32> = (0..ns * hz * 2).map(|i| (i as f32 * 0.61).sin()).collect();
    for prop in PROPAGATIONS {
        for uncertainty in [true, false] {
            let req = RolloutRequest {
                start_obs: &start,
                actions: &actions,
                n_seq: ns,
                horizon: hz,
                particles: p,
                propagation: prop,
                uncertainty,
                seed: 21,
            };
            let run = |threads: usize| {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                pool.install(|| {
                    let t = m.rollout_collect(&req).unwrap();
                    let mut ws = RolloutWorkspace::default();
                    let out = std::sync::Mutex::new(vec![0.0f32; hz * ns * p * 3]);
                    let done = m
                        .rollout_until(&req, &mut ws, |st| {
                            let at = (st.h * ns + st.seq0) * p * 3;
                            out.lock().unwrap()[at..at + st.next_states.len()]
                                .copy_from_slice(st.next_states);
                            if st.h + 1 == hz {
                                std::ops::ControlFlow::Break(())
                            } else {
                                std::ops::ControlFlow::Continue(())
                            }
                        })
                        .unwrap();
                    assert!(done);
                    let out = out.into_inner().unwrap();
                    assert_eq!(out, t.states);
                    t
                })
            };
            let t1 = run(1);
            assert_eq!(t1.states.len(), hz * ns * p * 3);
            assert_eq!(t1, run(2), "{prop:?} uncertainty {uncertainty}");
            assert_eq!(t1, run(3), "{prop:?} uncertainty {uncertainty}");
        }
    }
}

/// What a rollout through [`Ensemble::rollout_until`] on [`rollout_model`] reported: each
/// call's (step, first sequence, count), the next states and the mean-path epistemic
/// variances at their places.
struct Reports {
    ns: usize,
    hz: usize,
    seen: std::sync::Mutex<Vec<(usize, usize, usize)>>,
    states: std::sync::Mutex<Vec<f32>>,
    epistemic: std::sync::Mutex<Vec<f32>>,
}

impl Reports {
    fn new(ns: usize, hz: usize, p: usize) -> Self {
        Self {
            ns,
            hz,
            seen: Default::default(),
            states: std::sync::Mutex::new(vec![0.0; hz * ns * p * 3]),
            epistemic: std::sync::Mutex::new(vec![0.0; hz * ns]),
        }
    }

    fn record(&self, st: &RolloutStep<'_>) -> std::ops::ControlFlow<()> {
        self.seen.lock().unwrap().push((st.h, st.seq0, st.n_seq));
        let at = (st.h * self.ns + st.seq0) * st.next_states.len() / st.n_seq;
        self.states.lock().unwrap()[at..at + st.next_states.len()].copy_from_slice(st.next_states);
        if let Some(u) = &st.uncertainty {
            let u = u.epistemic_var;
            self.epistemic.lock().unwrap()[st.h * self.ns + st.seq0..][..u.len()]
                .copy_from_slice(u);
        }
        std::ops::ControlFlow::Continue(())
    }

    /// Asserts the states are `want`'s, every (step, sequence) was reported once and in
    /// step order per sequence, the first step by `tasks` tasks, and some sequences
    /// changed hands (a range reported that is none of the tasks' ranges at the first
    /// step); returns the epistemic variances.
    fn check(self, want: &Trajectories, tasks: usize, what: &str) -> Vec<f32> {
        assert_eq!(self.states.into_inner().unwrap(), want.states, "{what}");
        let seen = self.seen.into_inner().unwrap();
        let ns = self.ns;
        let mut count = vec![0usize; self.hz * ns];
        let mut last = vec![None; ns];
        for &(h, s0, n) in &seen {
            for s in s0..s0 + n {
                count[h * ns + s] += 1;
                assert!(
                    last[s].is_none_or(|l| l < h),
                    "{what}: steps of {s} out of order"
                );
                last[s] = Some(h);
            }
        }
        assert!(
            count.iter().all(|&c| c == 1),
            "{what}: every (step, sequence) once"
        );
        let first: Vec<_> = seen
            .iter()
            .filter(|r| r.0 == 0)
            .map(|r| (r.1, r.2))
            .collect();
        assert_eq!(first.len(), tasks, "{what}: tasks");
        assert!(
            seen.iter().any(|&(_, s0, n)| !first.contains(&(s0, n))),
            "{what}: no sequences changed hands: {seen:?}"
        );
        self.epistemic.into_inner().unwrap()
    }
}

/// A pool of two threads, the handoff tests' setting.
fn two_threads() -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap()
}

/// Actions of `ns` sequences × `hz` steps for [`rollout_model`] (2 action coordinates).
fn wave_actions(ns: usize, hz: usize) -> Vec<f32> {
    (0..ns * hz * 2).map(|i| (i as f32 * 0.43).sin()).collect()
}

/// Blocks until `flag` is set (at most 20 s).
fn wait_for(flag: &std::sync::atomic::AtomicBool) {
    let until = std::time::Instant::now() + std::time::Duration::from_secs(20);
    while !flag.load(std::sync::atomic::Ordering::SeqCst) {
        assert!(
            std::time::Instant::now() < until,
            "the other task never began"
        );
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
}

/// A worker that finishes first takes over half of a slower worker's remaining sequences
/// at a step boundary: with the first worker's callback slowed down, the other one
/// reports ranges that neither started with, every (step, sequence) is reported exactly
/// once and in step order, and the results are those of a one-thread rollout, for every
/// propagation, twice through one workspace.
#[test]
fn idle_workers_take_over_sequences() {
    let m = rollout_model();
    let (ns, hz, p) = (40usize, 12usize, 3usize);
    let start = [0.3f32, -0.2, 0.5];
    let actions = wave_actions(ns, hz);
    let pool = two_threads();
    for prop in PROPAGATIONS {
        let req = RolloutRequest {
            propagation: prop,
            seed: 5,
            ..ts1_request(&start, &actions, ns, hz, p)
        };
        let want = m.rollout_collect(&req).unwrap();
        let mut ws = RolloutWorkspace::default();
        for _ in 0..2 {
            let reports = Reports::new(ns, hz, p);
            let done = pool.install(|| {
                m.rollout_until(&req, &mut ws, |st| {
                    // The first worker's sequences are slow to report.
                    if st.seq0 == 0 {
                        std::thread::sleep(std::time::Duration::from_millis(3));
                    }
                    reports.record(st)
                })
                .unwrap()
            });
            assert!(done);
            let epistemic = reports.check(&want, 2, &format!("{prop:?}"));
            assert_eq!(epistemic, want.epistemic_var, "{prop:?}");
        }
    }
}

/// Steps longer than the base handoff wait (large models or batches) do not stop an idle
/// worker from helping: the asker's steps take 120 ms each, and the asked worker reaches
/// its next boundary 150 ms after the asker has finished; the asker still gets part of
/// its sequences, and the results are a one-thread rollout's.
#[test]
fn idle_workers_wait_for_long_steps() {
    use std::time::{Duration, Instant};
    let m = rollout_model();
    let (ns, hz, p) = (40usize, 4usize, 3usize);
    let start = [0.3f32, -0.2, 0.5];
    let actions = wave_actions(ns, hz);
    let req = ts1_request(&start, &actions, ns, hz, p);
    let want = m.rollout_collect(&req).unwrap();
    let mut ws = RolloutWorkspace::default();
    let reports = Reports::new(ns, hz, p);
    let asker_done = std::sync::Mutex::new(None::<Instant>);
    let first_began = std::sync::atomic::AtomicBool::new(false);
    let done = two_threads().install(|| {
        m.rollout_until(&req, &mut ws, |st| {
            if st.seq0 == 0 {
                // The first task's first step ends 150 ms after the other task's last.
                if st.h == 0 {
                    first_began.store(true, std::sync::atomic::Ordering::SeqCst);
                    let until = Instant::now() + Duration::from_secs(20);
                    while asker_done
                        .lock()
                        .unwrap()
                        .is_none_or(|t| t.elapsed() < Duration::from_millis(150))
                    {
                        assert!(Instant::now() < until, "the other task never finished");
                        std::thread::sleep(Duration::from_millis(2));
                    }
                }
            } else {
                wait_for(&first_began);
                std::thread::sleep(Duration::from_millis(120));
                if st.h + 1 == hz {
                    asker_done.lock().unwrap().get_or_insert_with(Instant::now);
                }
            }
            reports.record(st)
        })
        .unwrap()
    });
    assert!(done);
    reports.check(&want, 2, "long steps");
}

/// Several idle workers help several busy ones at once: of four tasks, the last two finish
/// while the first two are held in their second step, so both ask at once; the one that
/// finds the busiest worker already asked asks the next busiest instead of giving up, and
/// each of the two fast workers (told apart by thread) runs sequences that were not its
/// own.
#[test]
fn idle_workers_spread_over_busy_ones() {
    use std::sync::atomic::{AtomicUsize, Ordering::SeqCst};
    use std::time::{Duration, Instant};
    let m = rollout_model();
    let (ns, hz, p) = (80usize, 6usize, 3usize);
    let start = [0.3f32, -0.2, 0.5];
    let actions = wave_actions(ns, hz);
    let req = ts1_request(&start, &actions, ns, hz, p);
    let want = m.rollout_collect(&req).unwrap();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(4)
        .build()
        .unwrap();
    let mut ws = RolloutWorkspace::default();
    let reports = Reports::new(ns, hz, p);
    let threads = std::sync::Mutex::new(Vec::new());
    let (begun, fast_done) = (AtomicUsize::new(0), AtomicUsize::new(0));
    let wait_until = |what: &str, cond: &dyn Fn() -> bool| {
        let until = Instant::now() + Duration::from_secs(20);
        while !cond() {
            assert!(Instant::now() < until, "{what}");
            std::thread::sleep(Duration::from_millis(1));
        }
    };
    let done = pool.install(|| {
        m.rollout_until(&req, &mut ws, |st| {
            let own_task = st.seq0 % (ns / 4) == 0 && st.n_seq == ns / 4;
            if st.h == 0 && own_task {
                // Every task on its own thread: all four begin before any goes on.
                begun.fetch_add(1, SeqCst);
                wait_until("four tasks at once", &|| begun.load(SeqCst) == 4);
            }
            if st.seq0 < ns / 2 && own_task && st.h == 1 {
                // The slow tasks answer only once both fast ones have finished.
                wait_until("the fast tasks finish", &|| fast_done.load(SeqCst) == 2);
                std::thread::sleep(Duration::from_millis(10));
            } else if st.seq0 >= ns / 2 {
                // Steps long enough for the slow tasks to be held before anyone asks.
                std::thread::sleep(Duration::from_millis(20));
            }
            threads
                .lock()
                .unwrap()
                .push((std::thread::current().id(), st.h, st.seq0));
            if st.seq0 >= ns / 2 && st.h + 1 == hz {
                fast_done.fetch_add(1, SeqCst);
            }
            reports.record(st)
        })
        .unwrap()
    });
    assert!(done);
    reports.check(&want, 4, "four tasks");
    let threads = threads.into_inner().unwrap();
    for own in [ns / 2, 3 * ns / 4] {
        let (id, _, _) = *threads
            .iter()
            .find(|&&(_, h, s0)| h == 0 && s0 == own)
            .expect("the fast task's first step");
        assert!(
            threads.iter().any(|&(t, _, s0)| t == id && s0 < ns / 2),
            "the worker of task {own} took over nothing: {threads:?}"
        );
    }
}

/// A rollout whose callback panics propagates the panic, and leaves its workspace as
/// usable as a fresh one: the panicking worker had asked the other ahead and never read
/// the answer, yet the next rollout through the workspace still hands sequences over
/// (and gives a one-thread rollout's results).
#[test]
fn a_panicking_rollout_leaves_its_workspace_usable() {
    let m = rollout_model();
    let (ns, hz, p) = (40usize, 6usize, 3usize);
    let start = [0.3f32, -0.2, 0.5];
    let actions = wave_actions(ns, hz);
    let pool = two_threads();
    let req = ts1_request(&start, &actions, ns, hz, p);
    let want = m.rollout_collect(&req).unwrap();
    let mut ws = RolloutWorkspace::default();
    // The first task is slow; the second begins once the first has.
    let first_began = std::sync::atomic::AtomicBool::new(false);
    let pace = |st: &RolloutStep<'_>| {
        if st.seq0 == 0 {
            first_began.store(true, std::sync::atomic::Ordering::SeqCst);
            std::thread::sleep(std::time::Duration::from_millis(5));
        } else {
            wait_for(&first_began);
        }
    };
    let panicked = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        pool.install(|| {
            m.rollout_until(&req, &mut ws, |st| {
                pace(st);
                // The second task's last step: it has just asked the first one ahead.
                assert!(st.h + 1 < hz || st.seq0 == 0, "callback fails");
                std::ops::ControlFlow::Continue(())
            })
        })
    }));
    assert!(panicked.is_err(), "the callback's panic reaches the caller");
    first_began.store(false, std::sync::atomic::Ordering::SeqCst);
    let reports = Reports::new(ns, hz, p);
    let done = pool.install(|| {
        m.rollout_until(&req, &mut ws, |st| {
            pace(st);
            reports.record(st)
        })
        .unwrap()
    });
    assert!(done);
    reports.check(&want, 2, "after the panic");
}

/// The packed weights belong to a model snapshot and can never be stale: after the
/// weights change (direct mutation or training) predictions and rollouts use the new
/// weights, exactly as a fresh copy of the changed model (packed anew) does.
#[test]
fn packed_weights_follow_weight_changes() {
    let mut m = Ensemble::new(&small_spec(3, 2, 24), 2, 1, 5).unwrap();
    let obs = [0.3f32, -0.2, 0.1, 0.4];
    let act = [0.5f32, -0.5];
    let start = [0.3f32, -0.2];
    let actions = vec![0.25f32; 2 * 3];
    let req = RolloutRequest {
        start_obs: &start,
        actions: &actions,
        n_seq: 2,
        horizon: 3,
        particles: 4,
        propagation: Propagation::Ts1,
        uncertainty: true,
        seed: 8,
    };
    let run = |m: &Ensemble| {
        (
            m.predict(&obs, &act).unwrap(),
            m.rollout_collect(&req).unwrap(),
        )
    };
    let before = run(&m);
    // A fresh copy (no packed weights yet) agrees.
    assert_eq!(run(&m.clone()), before);
    for net in m.networks_mut() {
        net.layers[0].weight.iter_mut().for_each(|w| *w *= 1.5);
    }
    let changed = run(&m);
    assert_ne!(changed.0, before.0, "the change is seen");
    assert_eq!(run(&m.clone()), changed);
    let (x, next) = regression_data(200, -1.0, 1.0, homo_sigma, 3);
    let x2: Vec<f32> = x.iter().flat_map(|&v| [v, 0.5 * v]).collect();
    let next2: Vec<f32> = next.iter().flat_map(|&v| [v, 0.5 * v]).collect();
    let acts = vec![0.1f32; x.len()];
    m.fit(
        &Transitions {
            obs: &x2,
            act: &acts,
            next_obs: &next2,
            reward: None,
        },
        &TrainConfig {
            max_epochs: 2,
            ..Default::default()
        },
    )
    .unwrap();
    let trained = run(&m);
    assert_ne!(trained.0, changed.0, "training is seen");
    assert_eq!(run(&m.clone()), trained);
}

/// 𝔄 at the sampled particles (eq. 5.13 in variance form): at step 0 every particle
/// starts at the start state, so with `P` a multiple of `E` it equals the mean-path value
/// (eq. 5.15); at a later step it is the mean over particles of the variance each
/// particle's member predicts at the particle's own state (checked with TS∞, where
/// particle `j` stays on member `j mod E`), which differs from the mean path's once the
/// particles have spread; with expectation propagation the particles are the mean paths,
/// so both agree at every step.
#[test]
fn aleatoric_at_the_sampled_particles() {
    let m = rollout_model();
    let (e, dim) = (m.members(), m.target_dim());
    let start = [0.1f32, 0.4, -0.3];
    let (ns, hz, p) = (2usize, 3usize, 8usize);
    let actions: Vec<f32> = (0..ns * hz * 2)
        .map(|i| ((i * 7 % 11) as f32 / 5.5) - 1.0)
        .collect();
    let mk = |propagation| RolloutRequest {
        start_obs: &start,
        actions: &actions,
        n_seq: ns,
        horizon: hz,
        particles: p,
        propagation,
        uncertainty: true,
        seed: 5,
    };
    let close = |a: f32, b: f32| (a - b).abs() <= 1e-4 * a.abs().max(b.abs()).max(1e-3);
    let t = m.rollout_collect(&mk(Propagation::TsInf)).unwrap();
    assert_eq!(t.aleatoric_particles.len(), hz * ns);
    for s in 0..ns {
        assert!(
            close(t.aleatoric_particles[s], t.aleatoric_var[s]),
            "step 0"
        );
    }
    let mut differs = false;
    for s in 0..ns {
        let a1 = &actions[(s * hz + 1) * 2..(s * hz + 2) * 2];
        let mut want = 0.0f32;
        for j in 0..p {
            let st = &t.states[(s * p + j) * 3..(s * p + j + 1) * 3];
            let pr = m.predict(st, a1).unwrap();
            let k = j % e;
            want += pr.var[k * dim..k * dim + 3].iter().sum::<f32>();
        }
        want /= p as f32;
        let got = t.aleatoric_particles[ns + s];
        assert!(close(got, want), "step 1, sequence {s}: {got} vs {want}");
        differs |= !close(got, t.aleatoric_var[ns + s]);
    }
    assert!(
        differs,
        "spread particles see other variances than the mean path"
    );
    let t = m.rollout_collect(&mk(Propagation::Expectation)).unwrap();
    for (a, b) in t.aleatoric_particles.iter().zip(&t.aleatoric_var) {
        assert!(close(*a, *b), "expectation: {a} vs {b}");
    }
}

/// The thread-count and split independence of predictions, rollouts and training, the
/// fused training pass's equivalence and the packing's dispatch hold on every lower path
/// this CPU has too: the test binary re-runs those tests with `FORESIGHT_ISA` forced to
/// each (AVX2 and generic on an AVX-512 machine, generic on an AVX2 one). The packed
/// kernels' equivalence is checked in-process for every kernel the CPU has
/// (`packed_forward_matches_sgemm_and_f64_on_every_kernel`).
#[test]
fn determinism_holds_on_every_lower_path() {
    use super::kernel::dispatch::ISA_ENV;
    use super::kernel::{isa, Isa};
    if std::env::var_os(ISA_ENV).is_some() {
        return; // a forced run (possibly this test's own re-run) covers one path only
    }
    let tests = [
        "model::tests::results_do_not_depend_on_thread_count",
        "model::tests::rollout_tasks_do_not_depend_on_thread_count",
        "model::kernel::packed::tests::packing_follows_the_dispatched_path",
        "model::tests::training_is_reproducible",
        "model::kernel::mlp::tests::training_pass_matches_the_unfused_path",
    ];
    for lower in [Isa::Avx2, Isa::Generic].into_iter().filter(|&l| l < isa()) {
        let out = std::process::Command::new(std::env::current_exe().unwrap())
            .env(ISA_ENV, lower.name())
            .arg("--exact")
            .args(tests)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success() && stdout.contains(&format!("{} passed", tests.len())),
            "on {lower:?}:\n{stdout}\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}
