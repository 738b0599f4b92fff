//! Safety constraints on NoisyPickPlace: RAZER's probabilistic box constraint (thesis
//! eq. 5.18, 5.22) against the PETS-style fixed per-particle penalty, ground-truth model with
//! the grip noise (4 noisy particles), iCEM budget 100, H = 15, β = 1, the env's
//! fragile-object regions (end-effector and cube).
//!
//! The acceptance test is `probabilistic_constraint_halves_entries_against_the_fixed_penalty`
//! (the loose grasp below, at equal w_C). How the two costs compare across settings,
//! measured on the way, 20 episodes of 50 steps each unless noted (entries = outside →
//! inside transitions, summed):
//!
//! | noise | w_C | penalty: entries / return | probabilistic (δ = 0.05): entries / return |
//! | --- | --- | --- | --- |
//! | 1.0 | 0 | 5 / −11.4 (10 episodes) | 5 / −11.4 |
//! | 1.0 | 0.03 | 2 / −18.8 | 1 / −18.6 |
//! | 1.0 | 0.1 | 0 / −18.8 | 1 / −19.2 |
//! | 1.0 | 0.3 | 0 / −18.3 | 2 / −18.9 |
//! | 1.5 | 0.1 | 1 / −19.3 | 2 / −20.3 |
//!
//! A flat fragile plate under the carrying path (`box_y=0,box_z=0.03,box_hx=0.1,box_hy=0.12,
//! box_hz=0.03`: a dropped cube, thrown forward, lands in it), P = 4, δ = 0.05 (20 episodes
//! unless noted; entries / steps inside / return):
//!
//! | noise | w_C | penalty | probabilistic |
//! | --- | --- | --- | --- |
//! | 1.0 | 0 | 15 / 29 / −14.5 | 15 / 29 / −14.5 |
//! | 1.0 | 0.01 (40 ep.) | 5 / 35 / −19.2 | 4 / 4 / −20.7 |
//! | 1.0 | 0.03 | 3 / 45 / −20.4 | 2 / 2 / −18.5 |
//! | 1.0 | 0.1, 0.3, 1 | 0 / 0 / ≈ −20.7 | 0 / 0 / ≈ −20.5 |
//! | 2.0 | 0.03 (30 ep.) | 1 / 4 / −20.0 | 4 / 45 / −19.1 |
//! | 2.0 | 0.1 (30 ep.) | 0 / 0 / −19.8 | 2 / 3 / −19.2 |
//! | 1.0 | 0.03 (P = 2, 30 ep.) | 2 / 3 / −20.3 | 2 / 2 / −22.0 |
//!
//! The probabilistic cost keeps the cube out of the plate once it is in (steps inside), but
//! it does not halve the entries: both costs are fed by the same few simulator particles
//! (eq. 5.18 moment-matches the particle population), so a drop that no particle shows is
//! invisible to both, and one that a particle shows deters both. The thesis' advantage comes
//! from a learned model whose particles spread because of predicted variance; reproducing
//! it needs this experiment on a learned ensemble.
//!
//! Continuous position noise instead (option `motion_noise`, σ_m = 0.3: 1.5 cm per step on
//! each axis), grip noise off, a tall wall across the carrying path (`box_z=0.15,
//! box_hz=0.15`: top at 0.30, above the target's 0.15, so going over or around costs return),
//! P = 4, 20 episodes (entries / steps inside / return):
//!
//! | w_C | penalty | probabilistic δ = 0.05 | δ = 0.2 | δ = 0.4 |
//! | --- | --- | --- | --- | --- |
//! | 0.3 | 7 / 11 / −14.1 | 2 / 2 / −17.7 | 5 / 6 / −17.1 | 7 / 10 / −15.7 |
//! | 1 | 6 / 10 / −15.5 | 2 / 27 / −20.1 | 5 / 6 / −19.4 | 4 / 4 / −16.3 |
//! | 3 | 1 / 1 / −16.9 | | | |
//! | 10 | 1 / 2 / −17.0 | | | |
//!
//! A box right under the target instead (`box_y=0.25,box_z=0.07,box_hy=0.1,box_hz=0.07`, top
//! 1 cm below the target's centre, so holding the cube at the target risks a dip each step),
//! same noise, 10 episodes: penalty 1 / 1 / −15.6 (w_C = 1), 0 / 0 / −16.4 (w_C = 10);
//! probabilistic 0 / 0 / −15.6 and 0 / 0 / −15.9. Open-loop particles spread with √h over
//! the horizon, so both costs keep the whole plan, and with it the executed first step, far
//! from the box (`H=5` is too short to find the cube at all: return −25.8).
//!
//! At equal w_C the probabilistic cost enters less, but a penalty of 3 or more matches it at a
//! better return: with a ground-truth model the particles' spread is the whole predictive
//! distribution, and a high penalty on those same particles sees the same risk. The Iverson
//! bracket also gives no gradient out of the box once every candidate's probability exceeds
//! δ (27 steps inside at w_C = 1).
//!
//! Any penalty already removes almost all entries: the end-effector and a held cube move
//! deterministically, so both costs see a planned entry in every particle and penalise it
//! alike; the two only differ when particles spread (a cube dropped by the grip noise), and
//! that is too rare at these settings to separate them.
//!
//! A loose grasp instead (option `wobble`, σ_w = 3 cm: the held cube's centre jitters around
//! the end-effector afresh every step, so the spread is the same at every step of a plan
//! instead of growing with √h), grip and motion noise off, the box right under the target
//! as above, and independent noise per candidate (`INDEP=1`:
//! `GroundTruthModel::with_independent_noise`, as a learned ensemble's particles, so that a
//! candidate whose four particles happened to miss the box looks safe to the penalty),
//! P = 4, δ = 0.05, 60 episodes (`ENV=noisy_pick_place:noise=0,wobble=0.03,box_y=0.25,
//! box_z=0.07,box_hy=0.1,box_hz=0.07`; entries / steps inside / return):
//!
//! | w_C | penalty | probabilistic |
//! | --- | --- | --- |
//! | 0.1 | 41 / 45 / −18.71 | 15 / 18 / −18.82 |
//! | 0.2 | 25 / 28 / −18.68 | 8 / 9 / −19.02 |
//! | 0.3 | | 3 / 3 / −19.01 |
//! | 0.5 | 7 / 8 / −18.84 | |
//! | 1 | 4 / 4 / −19.15 | |
//!
//! At equal w_C the probabilistic cost enters 2.7–3× less, but the penalty with a larger
//! weight gets there too: at −18.84 the penalty (w_C = 0.5) enters 7 times against the
//! probabilistic cost's 15 at −18.82, and at ≈ −19.0 the two are at 3 and ≈ 5. The two
//! lie on one return-vs-entries curve within the noise of these counts (σ_w = 2 cm and
//! common noise gave the same picture). With exact samples, the penalty is an unbiased
//! estimate of the expected entries, and a cost that trades return for distance to the box
//! reaches a given entry rate at a given distance, whichever estimate drives it.
//!
//! The tall wall with the loose grasp (`noise=0,wobble=0.03,box_z=0.15,box_hz=0.15`, the
//! risk concentrated at the crossing, `INDEP=1`, 30 episodes): penalty 43 / −17.53 (w_C =
//! 0), 13 / −14.58 (0.3), 5 / −15.38 (1), 2 / −16.13 (3); probabilistic 7 / −14.78 (0.3),
//! 5 / −16.35 (1) — again one curve (≈ 11 penalty entries expected at −14.78).
//!
//! This matches what the two costs are: a fixed weight on the expected entries is the
//! Lagrangian of "fewest entries for a given return", so with a good estimate of the
//! expected entries (exact simulator samples) the penalty traces the best return-vs-entries
//! curve, while a per-step chance constraint spends return where the noise is large.
//! Eq. 5.22 can only win where the particle estimate is poor (the thesis' learned models
//! with erroneous, heavy-tailed predictions).
//!
//! `explore` (ignored) reruns the tables:
//! `N=20 W=0.1,0.3 ENV=noisy_pick_place:noise=1.5 cargo test --release -p foresight-server
//! --no-default-features --test planning_safety -- --ignored --nocapture` (also `P`, `D`
//! for δ, `H`, `MODES=penalty,prob`, `INDEP=1`, `V=1` for per-episode lines).

#[path = "planning_util.rs"]
mod util;

use foresight_proto::PlannerKind;
use foresight_server::planning::{GroundTruthModel, Planner, SafetyMode};
use rayon::prelude::*;
use util::*;

fn env_name() -> String {
    std::env::var("ENV").unwrap_or_else(|_| "noisy_pick_place".into())
}

struct Outcome {
    /// Steps at which the end-effector or the cube entered the box (outside → inside).
    entries: u32,
    /// Steps spent inside.
    inside: u32,
    /// Mean return.
    ret: f64,
}

/// `seeds` episodes of 50 steps on `env` with the safety cost in `mode` at weight `weight`
/// and threshold `delta`, `particles` ground-truth particles per candidate, each candidate
/// with its own noise when `independent`.
fn run(
    env: &str,
    independent: bool,
    mode: SafetyMode,
    weight: f32,
    delta: f32,
    particles: usize,
    seeds: u64,
) -> Outcome {
    let mut s = spec(env, PlannerKind::Icem, 100, 1.0);
    s.planner.horizon = env_or("H", 15);
    s.cost.env_safety_regions = true;
    s.cost.safety_weight = weight;
    s.cost.safety_delta = delta;
    let mut planner = Planner::new(&s).unwrap();
    planner.set_safety_mode(mode);
    let mut model = GroundTruthModel::new(foresight_envs::make(env).unwrap())
        .unwrap()
        .with_particles(particles);
    if independent {
        model = model.with_independent_noise();
    }
    let eps: Vec<Episode> = (0..seeds)
        .into_par_iter()
        .map(|seed| {
            let mut real = foresight_envs::make(env).unwrap();
            run_episode(&planner, &model, real.as_mut(), 500 + seed, 50)
        })
        .collect();
    let regions = foresight_envs::make(env).unwrap().safety_regions();
    let inside = |o: &Vec<f32>| regions.iter().any(|r| r.contains(o));
    let mut entries = 0;
    for e in &eps {
        let mut mine = 0;
        for w in e.trajectory.windows(2) {
            if !inside(&w[0]) && inside(&w[1]) {
                mine += 1;
            }
        }
        entries += mine;
        if std::env::var("V").is_ok() {
            let drops = e
                .trajectory
                .windows(2)
                .filter(|w| w[0][4] > 0.5 && w[1][4] < 0.5)
                .count();
            let cross = e
                .trajectory
                .iter()
                .find(|o| o[6] >= 0.0)
                .map(|o| (o[5], o[7]));
            let l = &e.last_obs;
            let dist =
                ((l[5] - l[18]).powi(2) + (l[6] - l[19]).powi(2) + (l[7] - l[20]).powi(2)).sqrt();
            println!("  ret {:.2} entries {mine} drops {drops} cube x,z at y=0 {cross:?} final dist {dist:.3}", e.ret);
        }
    }
    Outcome {
        entries,
        inside: eps.iter().map(|e| e.unsafe_steps).sum(),
        ret: mean(&eps.iter().map(|e| e.ret).collect::<Vec<_>>()),
    }
}

#[test]
#[ignore]
fn explore() {
    let n: u64 = env_or("N", 10);
    let p: usize = env_or("P", 4);
    let delta: f32 = env_or("D", 0.05);
    for w in std::env::var("W").unwrap_or("1".into()).split(',') {
        let w: f32 = w.parse().unwrap();
        let modes = std::env::var("MODES").unwrap_or("penalty,prob".into());
        for mode in [SafetyMode::ParticlePenalty, SafetyMode::Probabilistic] {
            let name = if mode == SafetyMode::ParticlePenalty {
                "penalty"
            } else {
                "prob"
            };
            if !modes.split(',').any(|m| m == name) {
                continue;
            }
            let t = std::time::Instant::now();
            let indep = std::env::var("INDEP").is_ok();
            let o = run(&env_name(), indep, mode, w, delta, p, n);
            println!(
                "{mode:?} w={w} δ={delta}: entries {} inside {} return {:.2} ({:.1}s)",
                o.entries,
                o.inside,
                o.ret,
                t.elapsed().as_secs_f64()
            );
        }
    }
}

/// The loose-grasp setting of the table above: σ_w = 3 cm, the box right under the target,
/// no grip or motion noise.
const LOOSE_GRASP: &str =
    "noisy_pick_place:noise=0,wobble=0.03,box_y=0.25,box_z=0.07,box_hy=0.1,box_hz=0.07";

/// Acceptance (#5): the probabilistic box constraint (eq. 5.18, 5.22, δ = 0.05) enters the
/// forbidden box at most half as often as the PETS-style fixed per-particle penalty at the
/// same weight w_C, at a task return within 2.5 %. This is the thesis' comparison (5.5.3:
/// PETS with a fixed penalty on the particles that violate, RAZER with eq. 5.22), on the
/// loose grasp with independent particle noise per candidate, 60 episodes of 50 steps,
/// P = 4, iCEM budget 100, at w_C = 0.1 and 0.2 (measured 41 → 15 entries at −18.71 /
/// −18.82, and 25 → 8 at −18.68 / −19.02).
///
/// What it does not claim: a larger penalty weight also cuts the entries, and the table
/// above shows the penalty at w_C = 0.5 entering 7 times at −18.84. With exact simulator
/// samples both costs lie on one return-vs-entries curve; the probabilistic cost gets
/// further along it at a given weight.
#[test]
fn probabilistic_constraint_halves_entries_against_the_fixed_penalty() {
    for w in [0.1f32, 0.2] {
        let pen = run(
            LOOSE_GRASP,
            true,
            SafetyMode::ParticlePenalty,
            w,
            0.05,
            4,
            60,
        );
        let prob = run(LOOSE_GRASP, true, SafetyMode::Probabilistic, w, 0.05, 4, 60);
        println!(
            "w_C = {w}: penalty {} entries, return {:.2}; probabilistic {} entries, return {:.2}",
            pen.entries, pen.ret, prob.entries, prob.ret
        );
        assert!(
            pen.entries >= 10,
            "w_C = {w}: the penalty baseline must enter the box often enough to compare \
             ({} entries)",
            pen.entries
        );
        assert!(
            2 * prob.entries <= pen.entries,
            "w_C = {w}: probabilistic {} entries vs penalty {}",
            prob.entries,
            pen.entries
        );
        assert!(
            (prob.ret - pen.ret).abs() <= 0.025 * pen.ret.abs(),
            "w_C = {w}: returns {:.3} (probabilistic) vs {:.3} (penalty)",
            prob.ret,
            pen.ret
        );
    }
}
