//! CWYC's update loops allocate nothing of their own once their buffers have grown: a goal
//! network step makes no allocation at all; a SAC update and a forward-model step make at
//! most one per matrix product (the packing buffer `matrixmultiply` allocates inside each
//! sgemm call, as everywhere in the kernel's training path).
//!
//! The counting allocator sees every thread's allocations, so this binary holds a single test.

use foresight_server::cwyc::goal_proposal::{GoalNet, GoalNetConfig};
use foresight_server::cwyc::{ForwardModel, SacConfig, SacSkill, SurpriseConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

mod counting_alloc;
use counting_alloc::{allocations_in, assert_counting};

#[test]
fn cwyc_updates_allocate_at_most_the_sgemm_packing_buffers() {
    assert_counting();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let (low, high) = (vec![-10.0f32; 16], vec![10.0f32; 16]);
    let (alow, ahigh) = (vec![-1.0f32; 2], vec![1.0f32; 2]);

    // SAC, Table B.1 sizes (2 × 256, batch 64).
    let mut skill = SacSkill::new(
        &low,
        &high,
        &[0, 1],
        &alow,
        &ahigh,
        &SacConfig::default(),
        &mut rng,
    );
    for _ in 0..200 {
        let o: Vec<f32> = (0..16).map(|_| rng.random_range(-9.0..9.0)).collect();
        let a = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
        skill.push(&o, &[1.0, 2.0], &a, -1.0, &o, false);
    }
    skill.update(&mut rng).unwrap();
    let n = 10;
    let sac = allocations_in(|| {
        for _ in 0..n {
            skill.update(&mut rng).unwrap();
        }
    });
    // Per update: π forward + backward (3 + 5 products), Q on the policy's actions
    // (2 × 3) and their input gradients (2 × 3), V forward + backward (3 + 5), target V
    // (3), both Q forward + backward (2 × (3 + 5)).
    let products = 8 + 6 + 6 + 8 + 3 + 16;
    assert!(sac <= n * products, "{sac} allocations in {n} SAC updates");

    // Forward model, Table B.1 sizes (9 × 100, batch 64).
    let mut model = ForwardModel::new(
        &low,
        &high,
        &alow,
        &ahigh,
        vec![vec![0, 1]],
        &SurpriseConfig::default(),
        &mut rng,
    );
    for _ in 0..200 {
        let o: Vec<f32> = (0..16).map(|_| rng.random_range(-9.0..9.0)).collect();
        model.push(&o, &[0.5, 0.5], &o);
    }
    model.train_step(&mut rng).unwrap();
    let fm = allocations_in(|| {
        for _ in 0..n {
            model.train_step(&mut rng).unwrap();
        }
    });
    assert!(
        fm <= n * (10 + 10 + 9),
        "{fm} allocations in {n} forward-model steps"
    );

    // Goal network: none at all.
    let mut g = GoalNet::new(&low, &high, &GoalNetConfig::default(), &mut rng);
    let obs: Vec<f32> = (0..16 * 100).map(|_| rng.random_range(-9.0..9.0)).collect();
    let r: Vec<f32> = (0..100).map(|i| (i % 10 == 0) as u8 as f32).collect();
    g.add_trial(&obs, &r, 100);
    g.train_step(&mut rng).unwrap();
    let gn = allocations_in(|| {
        for _ in 0..n {
            g.train_step(&mut rng).unwrap();
        }
    });
    assert_eq!(gn, 0, "goal-network steps allocated");
    eprintln!(
        "allocations per step: SAC {}, forward model {}",
        sac / n,
        fm / n
    );
}
