//! Property tests of the spec validator, the config-patch path and the resource model,
//! on specs with arbitrary field values (every integer up to its type's maximum, NaN and
//! ±∞ floats) around the built-in environments' defaults (the seed corpus). Whatever a
//! peer sends must be answered — `Ok` or a stable error code — without a panic, and what
//! the limits accept must be what planning then holds.

use foresight_proto::{
    validate, AgentSpec, ConfigPatch, EnsembleSpec, ErrorCode, ModelSpec, PlannerKind,
};
use foresight_server::agent::resolve_spec;
use foresight_server::planning::{
    EpisodeMemory, GroundTruthModel, PlanInput, Planner, RolloutModel,
};
use foresight_server::resources::{Limits, SpecCost};
use proptest::prelude::*;

const ENVS: [&str; 4] = ["pendulum", "cartpole", "reacher", "point_mass_2d"];
const KINDS: [PlannerKind; 6] = [
    PlannerKind::RandomShooting,
    PlannerKind::Cem,
    PlannerKind::CemMpc,
    PlannerKind::CemPets,
    PlannerKind::Icem,
    PlannerKind::Mppi,
];

/// Integers that matter: small, near the bounds and the type's maximum.
fn int() -> impl Strategy<Value = u32> {
    prop_oneof![
        0u32..64,
        64u32..5000,
        Just(u32::MAX),
        Just(1 << 31),
        any::<u32>()
    ]
}

fn float() -> impl Strategy<Value = f32> {
    prop_oneof![
        -2.0f32..4.0,
        Just(f32::NAN),
        Just(f32::INFINITY),
        Just(f32::NEG_INFINITY),
        Just(f32::MAX),
        any::<f32>()
    ]
}

prop_compose! {
    fn spec()(
        env in 0..ENVS.len(),
        kind in 0..KINDS.len(),
        ints in proptest::collection::vec(int(), 9),
        floats in proptest::collection::vec(float(), 6),
        ensemble in any::<bool>(),
        max_transitions in prop_oneof![Just(0u64), 1u64..10_000, Just(u64::MAX)],
    ) -> AgentSpec {
        let mut s = AgentSpec::for_env("fuzz", ENVS[env]);
        let p = &mut s.planner;
        p.kind = KINDS[kind];
        (p.budget, p.horizon, p.iterations, p.population, p.elites) =
            (ints[0], ints[1], ints[2], ints[3], ints[4]);
        p.ground_truth_particles = ints[5];
        (p.init_std, p.momentum, p.decay, p.keep_elites, p.beta, p.temperature) =
            (floats[0], floats[1], floats[2], floats[3], floats[4], floats[5]);
        if ensemble {
            s.model = ModelSpec::Ensemble(EnsembleSpec {
                members: ints[6],
                hidden_layers: ints[7] % 64,
                hidden_width: ints[8],
                particles: ints[5],
                ..EnsembleSpec::default()
            });
        }
        s.training.max_transitions = max_transitions;
        s
    }
}

const SPEC_CODES: [ErrorCode; 3] = [
    ErrorCode::InvalidSpec,
    ErrorCode::InvalidConfig,
    ErrorCode::UnknownAgent,
];

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 1024,
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    /// Validation answers every spec; the resource model prices every valid one with
    /// finite or saturated figures, and grows with the horizon (no wrap-around).
    #[test]
    fn every_spec_is_answered_and_priced(s in spec()) {
        let resolved = match resolve_spec(s) {
            Ok(r) => r,
            Err(e) => {
                prop_assert!(SPEC_CODES.contains(&e.code), "{e:?}");
                return Ok(());
            }
        };
        prop_assert!(validate::spec(&resolved).is_ok());
        let cost = SpecCost::of(&resolved);
        prop_assert!(cost.step_flops >= 0.0 && !cost.step_flops.is_nan(), "{cost:?}");
        let mut longer = resolved.clone();
        longer.planner.horizon = longer.planner.horizon.saturating_mul(2);
        let more = SpecCost::of(&longer);
        prop_assert!(more.step_flops >= cost.step_flops, "{cost:?} vs {more:?}");
        prop_assert!(more.workspace_bytes >= cost.workspace_bytes, "{cost:?} vs {more:?}");
        let limits = Limits::default();
        if let Err(e) = limits.check(&cost) {
            prop_assert!(e.cost > e.max, "{e}");
            prop_assert!(e.to_string().contains(e.limit), "{e}");
        } else {
            prop_assert!(cost.step_flops <= limits.max_step_flops);
            prop_assert!(
                cost.agent_bytes(limits.planning_threads, limits.max_live_episodes)
                    <= limits.max_agent_bytes
            );
        }
    }

    /// Any config patch on a valid spec is answered; what it accepts validates.
    #[test]
    fn every_config_patch_is_answered(
        env in 0..ENVS.len(),
        kind in proptest::option::of(0..KINDS.len()),
        budget in proptest::option::of(int()),
        horizon in proptest::option::of(int()),
        floats in proptest::collection::vec(proptest::option::of(float()), 6),
        every in proptest::option::of(int()),
    ) {
        let base = resolve_spec(AgentSpec::for_env("fuzz", ENVS[env])).unwrap();
        let patch = ConfigPatch {
            planner_kind: kind.map(|k| KINDS[k]),
            budget,
            horizon,
            beta: floats[0],
            aleatoric_weight: floats[1],
            epistemic_weight: floats[2],
            safety_weight: floats[3],
            safety_delta: floats[4],
            train_every_seconds: floats[5],
            train_every_episodes: every,
            ..ConfigPatch::default()
        };
        match validate::config_patch(&base, &patch) {
            Ok(next) => {
                prop_assert!(validate::spec(&next).is_ok());
                let _ = Limits::default().check(&SpecCost::of(&next));
            }
            Err(e) => prop_assert!(SPEC_CODES.contains(&e.code), "{e:?}"),
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 48,
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    /// The priced memory bounds what a planning step on a ground-truth model really
    /// holds, for small valid specs (the ones cheap enough to plan here).
    #[test]
    fn the_price_bounds_what_a_step_holds(
        kind in 0..KINDS.len(),
        budget in 1u32..600,
        horizon in 1u32..40,
        elites in 1u32..40,
        particles in 1u32..4,
    ) {
        let mut s = AgentSpec::for_env("fuzz", "pendulum");
        s.planner.kind = KINDS[kind];
        (s.planner.budget, s.planner.horizon, s.planner.elites) = (budget, horizon, elites);
        s.planner.ground_truth_particles = particles;
        let Ok(s) = resolve_spec(s) else { return Ok(()) };
        let cost = SpecCost::of(&s);
        let Ok(planner) = Planner::new(&s) else { return Ok(()) };
        let model = GroundTruthModel::new(foresight_envs::make("pendulum").unwrap())
            .unwrap()
            .with_particles(particles as usize);
        let mut mem = EpisodeMemory::default();
        for seed in 0..2 {
            let inp = PlanInput { observation: &[1.0, 0.0, 0.0], goal: None, deadline: None, seed };
            planner.plan(&model as &dyn RolloutModel, &inp, &mut mem).unwrap();
        }
        let priced = cost.workspace_bytes + cost.episode_bytes;
        prop_assert!(priced >= mem.bytes() as u64, "priced {priced} B, holds {} B", mem.bytes());
    }
}
