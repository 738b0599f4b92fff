//! The `Env` contract, checked for every registered environment: determinism, snapshot /
//! restore, batched cost == −reward, set-state-from-observation round trip, spaces.

use foresight_envs::{make, registry, Env, EnvError};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn random_action(env: &dyn Env, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let s = env.action_space();
    s.low
        .iter()
        .zip(&s.high)
        .map(|(&lo, &hi)| {
            // Sometimes out of bounds, to exercise clipping.
            let w = hi - lo;
            rng.random_range(lo - 0.2 * w..=hi + 0.2 * w)
        })
        .collect()
}

#[derive(Debug, Clone, PartialEq)]
struct Rec {
    obs: Vec<u32>,
    reward: u32,
    terminated: bool,
    truncated: bool,
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// Steps `env` with `actions`, recording bit patterns; stops at the episode's end.
fn rollout(env: &mut dyn Env, actions: &[Vec<f32>]) -> Vec<Rec> {
    let mut obs = vec![0.0; env.obs_dim()];
    let mut out = Vec::new();
    for a in actions {
        let info = env.step_into(a, &mut obs);
        out.push(Rec {
            obs: bits(&obs),
            reward: info.reward.to_bits(),
            terminated: info.terminated,
            truncated: info.truncated,
        });
        if info.terminated || info.truncated {
            break;
        }
    }
    out
}

fn actions(env: &dyn Env, n: usize, seed: u64) -> Vec<Vec<f32>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| random_action(env, &mut rng)).collect()
}

fn horizon(env: &dyn Env) -> usize {
    (env.max_episode_steps() as usize).min(120)
}

#[test]
fn every_env_is_deterministic() {
    for info in registry() {
        let mut a = make(info.name).unwrap();
        let mut b = make(info.name).unwrap();
        for seed in [0u64, 7, 12345] {
            let oa = a.reset(seed);
            let ob = b.reset(seed);
            assert_eq!(bits(&oa), bits(&ob), "{}: reset", info.name);
            let acts = actions(&*a, horizon(&*a), seed + 1);
            let ra = rollout(&mut *a, &acts);
            let rb = rollout(&mut *b, &acts);
            assert!(!ra.is_empty());
            assert_eq!(ra, rb, "{}: trajectories differ", info.name);
        }
        // Different seeds give different start states or trajectories (the seed is used).
        let o1 = a.reset(1);
        let o2 = a.reset(2);
        // (PointMass and NoisyPickPlace have fixed start states, as in the thesis.)
        if !["point_mass_1d", "point_mass_2d", "noisy_pick_place"].contains(&info.name) {
            assert_ne!(
                bits(&o1),
                bits(&o2),
                "{}: reset ignores the seed",
                info.name
            );
        }
    }
}

#[test]
fn every_env_snapshot_restore_continues_identically() {
    for info in registry() {
        let mut env = make(info.name).unwrap();
        env.reset(3);
        let pre = actions(&*env, 10, 99);
        let r = rollout(&mut *env, &pre);
        assert_eq!(r.len(), 10, "{}: episode ended too early", info.name);
        let snap = env.snapshot();
        let k = horizon(&*env).min(60);
        let acts = actions(&*env, k, 5);
        let first = rollout(&mut *env, &acts);
        env.restore(&snap).unwrap();
        let second = rollout(&mut *env, &acts);
        assert_eq!(first, second, "{}: restore in place", info.name);
        // Restoring into another instance (reset with another seed) gives the same, too.
        let mut other = make(info.name).unwrap();
        other.reset(77);
        let warm = actions(&*other, 3, 1);
        let _ = rollout(&mut *other, &warm);
        other.restore(&snap).unwrap();
        let third = rollout(&mut *other, &acts);
        assert_eq!(first, third, "{}: restore into another instance", info.name);
        // And a boxed clone continues identically.
        env.restore(&snap).unwrap();
        let mut c = env.boxed_clone();
        let fourth = rollout(&mut *c, &acts);
        assert_eq!(first, fourth, "{}: boxed clone", info.name);
        // Foreign snapshots are refused.
        let foreign: foresight_envs::Snapshot = Box::new(42u8);
        assert_eq!(env.restore(&foreign), Err(EnvError::ForeignSnapshot));
    }
}

#[test]
fn every_env_batched_cost_equals_minus_reward() {
    for info in registry() {
        let mut env = make(info.name).unwrap();
        let (od, ad) = (env.obs_dim(), env.act_dim());
        let (mut obs, mut act, mut next, mut rew) = (vec![], vec![], vec![], vec![]);
        for seed in 0..3u64 {
            let mut o = env.reset(seed);
            let acts = actions(&*env, env.max_episode_steps() as usize, seed + 10);
            let mut n = vec![0.0; od];
            for a in &acts {
                let i = env.step_into(a, &mut n);
                obs.extend_from_slice(&o);
                act.extend_from_slice(a);
                next.extend_from_slice(&n);
                rew.push(i.reward);
                o.copy_from_slice(&n);
                if i.terminated || i.truncated {
                    break;
                }
            }
        }
        let n = rew.len();
        assert_eq!(act.len(), n * ad);
        let mut cost = vec![f32::NAN; n];
        env.cost_batch(&obs, &act, &next, &mut cost);
        for i in 0..n {
            assert!(
                cost[i] == -rew[i],
                "{}: transition {i}: cost {} != -reward {}",
                info.name,
                cost[i],
                rew[i]
            );
        }
        // The rewards are not all equal (the cost is informative).
        assert!(
            rew.iter().any(|&r| r != rew[0]),
            "{}: constant reward",
            info.name
        );
    }
}

#[test]
fn every_full_state_env_round_trips_through_its_observation() {
    for info in registry() {
        let mut env = make(info.name).unwrap();
        if !env.observation_is_state() {
            let o = env.reset(0);
            assert!(matches!(
                env.set_state_from_observation(&o),
                Err(EnvError::NotFullState(_))
            ));
            continue;
        }
        env.reset(4);
        let acts = actions(&*env, 15, 8);
        let r = rollout(&mut *env, &acts);
        let o: Vec<f32> = r
            .last()
            .unwrap()
            .obs
            .iter()
            .map(|&b| f32::from_bits(b))
            .collect();
        let mut other = make(info.name).unwrap();
        other.reset(1234);
        other.set_state_from_observation(&o).unwrap();
        let mut back = vec![0.0; o.len()];
        other.observe(&mut back);
        assert_eq!(
            bits(&back),
            bits(&o),
            "{}: observe after set_state",
            info.name
        );
        // Both continue nearly identically (the internal state may hold more precision
        // or contact caches (warm-start impulses) than the observation).
        env.reseed_noise(5);
        other.reseed_noise(5);
        let acts = actions(&*env, 3, 9);
        let (mut oa, mut ob) = (vec![0.0; o.len()], vec![0.0; o.len()]);
        for a in &acts {
            env.step_into(a, &mut oa);
            other.step_into(a, &mut ob);
            for (x, y) in oa.iter().zip(&ob) {
                assert!(
                    (x - y).abs() <= 1e-2 * (1.0 + x.abs()),
                    "{}: diverged after set_state: {oa:?} vs {ob:?}",
                    info.name
                );
            }
        }
        // A wrong length is refused.
        assert!(matches!(
            other.set_state_from_observation(&o[1..]),
            Err(EnvError::Length { .. })
        ));
    }
}

#[test]
fn every_env_respects_its_spaces_and_metadata() {
    for info in registry() {
        let mut env = make(info.name).unwrap();
        assert_eq!(env.name(), info.name);
        let o = env.reset(0);
        assert_eq!(o.len(), env.obs_dim());
        let acts = actions(&*env, horizon(&*env), 3);
        let mut obs = vec![0.0; env.obs_dim()];
        let space = env.observation_space().clone();
        for a in &acts {
            let i = env.step_into(a, &mut obs);
            for (d, &x) in obs.iter().enumerate() {
                assert!(x.is_finite(), "{}: obs[{d}] not finite", info.name);
                assert!(
                    x >= space.low[d] && x <= space.high[d],
                    "{}: obs[{d}] = {x} outside [{}, {}]",
                    info.name,
                    space.low[d],
                    space.high[d]
                );
            }
            assert!(i.reward.is_finite());
            if i.terminated || i.truncated {
                break;
            }
        }
        for t in env.task_spaces() {
            assert!(t.dims.iter().all(|&d| d < env.obs_dim()), "{}", info.name);
        }
        for s in env.safety_regions() {
            assert!(s.dims.iter().all(|&d| d < env.obs_dim()), "{}", info.name);
            assert_eq!(s.low.len(), s.dims.len());
            assert!(s.low.iter().zip(&s.high).all(|(l, h)| l <= h));
        }
        // An episode truncates at max_episode_steps unless it terminates earlier.
        let mut env = make(info.name).unwrap();
        env.reset(1);
        let zero = vec![0.0; env.act_dim()];
        let mut steps = 0;
        loop {
            let i = env.step_into(&zero, &mut obs);
            steps += 1;
            if i.truncated || i.terminated {
                if i.truncated {
                    assert_eq!(steps, env.max_episode_steps(), "{}", info.name);
                }
                break;
            }
            assert!(
                steps <= env.max_episode_steps(),
                "{}: no truncation",
                info.name
            );
        }
    }
}

#[test]
fn every_documented_option_string_is_accepted_and_is_the_default() {
    for info in registry() {
        let spec = format!("{}:{}", info.name, info.options);
        let mut a = make(&spec).unwrap_or_else(|e| panic!("{spec}: {e}"));
        let mut b = make(info.name).unwrap();
        assert_eq!(a.max_episode_steps(), b.max_episode_steps(), "{spec}");
        assert_eq!(bits(&a.reset(5)), bits(&b.reset(5)), "{spec}");
        let acts = actions(&*a, 30, 6);
        assert_eq!(rollout(&mut *a, &acts), rollout(&mut *b, &acts), "{spec}");
        assert_eq!(a.safety_regions(), b.safety_regions());
        assert!(!info.description.is_empty());
        let unknown = format!("{}:definitely_not_an_option=1", info.name);
        assert!(
            matches!(make(&unknown), Err(EnvError::Option(_))),
            "{unknown}"
        );
    }
}
