//! Validation of messages against an agent's spec. The daemon runs these before it acts on
//! a message; each failure carries the stable [`ErrorCode`] to reply with.

use crate::codec::ProtoError;
use crate::keys::check_agent_name;
use crate::messages::*;
use crate::{MAX_BATCH_TRANSITIONS, MAX_BUDGET, MAX_DIM, MAX_HORIZON};

fn err(code: ErrorCode, msg: String) -> ProtoError {
    ProtoError::new(code, msg)
}

/// Checks that `v` has length `n` and only finite values.
pub fn vector(what: &str, v: &[f32], n: usize) -> Result<(), ProtoError> {
    if v.len() != n {
        return Err(err(
            ErrorCode::WrongLength,
            format!("{what} has length {}, expected {n}", v.len()),
        ));
    }
    finite(what, v)
}

/// Checks that every value of `v` is finite.
pub fn finite(what: &str, v: &[f32]) -> Result<(), ProtoError> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(err(
            ErrorCode::NonFinite,
            format!("{what}[{i}] is {} (values must be finite)", v[i]),
        )),
        None => Ok(()),
    }
}

/// Validates an `act` query for an agent with observation dimension `obs_dim`.
pub fn act_request(req: &ActRequest, obs_dim: usize) -> Result<(), ProtoError> {
    vector("observation", &req.observation, obs_dim)?;
    if let Some(g) = &req.goal {
        if g.values.len() > MAX_DIM {
            return Err(err(
                ErrorCode::TooLarge,
                format!("goal has {} values, the limit is {MAX_DIM}", g.values.len()),
            ));
        }
        finite("goal", &g.values)?;
    }
    Ok(())
}

/// Validates a transition batch for an agent with the given dimensions.
pub fn transition_batch(
    batch: &TransitionBatch,
    obs_dim: usize,
    act_dim: usize,
) -> Result<(), ProtoError> {
    let n = batch.transitions.len();
    if n > MAX_BATCH_TRANSITIONS {
        return Err(err(
            ErrorCode::TooLarge,
            format!("batch has {n} transitions, the limit is {MAX_BATCH_TRANSITIONS}"),
        ));
    }
    for (i, t) in batch.transitions.iter().enumerate() {
        let at = |f: &str| format!("transitions[{i}].{f}");
        vector(&at("observation"), &t.observation, obs_dim)?;
        vector(&at("action"), &t.action, act_dim)?;
        vector(&at("next_observation"), &t.next_observation, obs_dim)?;
        if !t.reward.is_finite() {
            return Err(err(
                ErrorCode::NonFinite,
                format!("{} is {} (values must be finite)", at("reward"), t.reward),
            ));
        }
    }
    Ok(())
}

fn spec_err(msg: String) -> ProtoError {
    err(ErrorCode::InvalidSpec, msg)
}

fn check_dim(what: &str, d: u32, obs_dim: usize) -> Result<(), ProtoError> {
    if (d as usize) < obs_dim {
        Ok(())
    } else {
        Err(spec_err(format!(
            "{what} refers to observation coordinate {d}, but obs_dim is {obs_dim}"
        )))
    }
}

fn in_range(what: &str, v: f32, lo: f32, hi: f32) -> Result<(), ProtoError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(spec_err(format!("{what} is {v}, must be in [{lo}, {hi}]")))
    }
}

/// Validates a *resolved* spec (dimensions and bounds filled in). The sections are checked
/// in this order and the first failure is returned.
pub fn spec(s: &AgentSpec) -> Result<(), ProtoError> {
    check_agent_name(&s.name)?;
    dimensions_and_bounds(s)?;
    planner(&s.planner)?;
    policy(s)?;
    cwyc(s)?;
    model(s)?;
    cost(s)?;
    training(&s.training)
}

/// `obs_dim`, `act_dim` and the action bounds.
fn dimensions_and_bounds(s: &AgentSpec) -> Result<(), ProtoError> {
    let (od, ad) = (s.obs_dim as usize, s.act_dim as usize);
    if od == 0 || od > MAX_DIM || ad == 0 || ad > MAX_DIM {
        return Err(spec_err(format!(
            "obs_dim {od} and act_dim {ad} must be in 1..={MAX_DIM} (give them or an env)"
        )));
    }
    for (what, b) in [
        ("action_low", &s.action_low),
        ("action_high", &s.action_high),
    ] {
        if b.len() != ad {
            return Err(spec_err(format!(
                "{what} has length {}, expected act_dim = {ad}",
                b.len()
            )));
        }
        finite(what, b).map_err(|e| spec_err(e.message))?;
    }
    if let Some(i) = (0..ad).find(|&i| s.action_low[i] >= s.action_high[i]) {
        return Err(spec_err(format!(
            "action_low[{i}] = {} is not below action_high[{i}] = {}",
            s.action_low[i], s.action_high[i]
        )));
    }
    Ok(())
}

/// `planner.*`.
fn planner(p: &PlannerSpec) -> Result<(), ProtoError> {
    if p.budget == 0 || p.budget > MAX_BUDGET {
        return Err(spec_err(format!(
            "planner.budget is {}, must be in 1..={MAX_BUDGET}",
            p.budget
        )));
    }
    if p.horizon == 0 || p.horizon > MAX_HORIZON {
        return Err(spec_err(format!(
            "planner.horizon is {}, must be in 1..={MAX_HORIZON}",
            p.horizon
        )));
    }
    if p.elites == 0 {
        return Err(spec_err("planner.elites must be at least 1".into()));
    }
    if p.ground_truth_particles == 0 || p.ground_truth_particles > 1024 {
        return Err(spec_err(format!(
            "planner.ground_truth_particles is {}, must be 1..=1024",
            p.ground_truth_particles
        )));
    }
    in_range("planner.init_std", p.init_std, 1e-6, 10.0)?;
    in_range("planner.momentum", p.momentum, 0.0, 1.0)?;
    in_range("planner.decay", p.decay, 1.0, 100.0)?;
    in_range("planner.keep_elites", p.keep_elites, 0.0, 1.0)?;
    in_range("planner.beta", p.beta, 0.0, 8.0)?;
    in_range("planner.temperature", p.temperature, 1e-6, 1e6)
}

/// `model.*`: the ensemble's sizes and training parameters, or an env for ground truth.
fn model(s: &AgentSpec) -> Result<(), ProtoError> {
    let ModelSpec::Ensemble(e) = &s.model else {
        if s.env.is_none() {
            return Err(spec_err(
                "a ground-truth model needs an env; give one or use model = { ensemble = {} }"
                    .into(),
            ));
        }
        return Ok(());
    };
    if e.members == 0 || e.members > 64 {
        return Err(spec_err(format!(
            "model.members is {}, must be 1..=64",
            e.members
        )));
    }
    if e.hidden_layers == 0 || e.hidden_layers > 16 || e.hidden_width == 0 || e.hidden_width > 4096
    {
        return Err(spec_err(format!(
            "model has {} hidden layers of {} units; allowed 1..=16 layers of 1..=4096",
            e.hidden_layers, e.hidden_width
        )));
    }
    if e.particles == 0 || e.particles > 1024 {
        return Err(spec_err(format!(
            "model.particles is {}, must be 1..=1024",
            e.particles
        )));
    }
    let bounds_ok =
        e.min_logvar.is_finite() && e.max_logvar.is_finite() && e.min_logvar < e.max_logvar;
    if !bounds_ok {
        return Err(spec_err(
            "model.min_logvar must be below model.max_logvar".into(),
        ));
    }
    in_range("model.learning_rate", e.learning_rate, 1e-8, 1.0)?;
    in_range("model.weight_decay", e.weight_decay, 0.0, 1.0)?;
    if e.batch_size == 0 {
        return Err(spec_err("model.batch_size must be at least 1".into()));
    }
    Ok(())
}

/// `cost.*`: RAZER's weights, the safety boxes and the task cost.
fn cost(s: &AgentSpec) -> Result<(), ProtoError> {
    let c = &s.cost;
    for (what, v) in [
        ("cost.aleatoric_weight", c.aleatoric_weight),
        ("cost.epistemic_weight", c.epistemic_weight),
        ("cost.safety_weight", c.safety_weight),
    ] {
        in_range(what, v, 0.0, 1e9)?;
    }
    in_range("cost.safety_delta", c.safety_delta, 0.0, 1.0)?;
    safety_boxes(&c.safety_boxes, s.obs_dim as usize)?;
    match &c.task {
        TaskCost::Env => {
            if s.env.is_none() {
                return Err(spec_err(
                    "cost.task = env needs an env; give one or a declarative cost".into(),
                ));
            }
        }
        TaskCost::LearnedReward => match &s.model {
            ModelSpec::Ensemble(e) if e.predict_reward => {}
            _ => {
                return Err(spec_err(
                    "cost.task = learned_reward needs an ensemble with predict_reward = true"
                        .into(),
                ))
            }
        },
        TaskCost::Declarative(d) => declarative(d, s.obs_dim as usize)?,
    }
    Ok(())
}

/// `cost.safety_boxes`: matching lengths, coordinates below `obs_dim`, finite `low < high`.
fn safety_boxes(boxes: &[SafetyBox], od: usize) -> Result<(), ProtoError> {
    for (b, sb) in boxes.iter().enumerate() {
        if sb.dims.len() != sb.low.len() || sb.dims.len() != sb.high.len() || sb.dims.is_empty() {
            return Err(spec_err(format!(
                "cost.safety_boxes[{b}]: dims, low and high must have the same non-zero length"
            )));
        }
        for (j, &d) in sb.dims.iter().enumerate() {
            check_dim(&format!("cost.safety_boxes[{b}]"), d, od)?;
            let ok = sb.low[j].is_finite() && sb.high[j].is_finite() && sb.low[j] < sb.high[j];
            if !ok {
                return Err(spec_err(format!(
                    "cost.safety_boxes[{b}]: low[{j}] >= high[{j}]"
                )));
            }
        }
    }
    Ok(())
}

/// A declarative task cost: at least one term, each term well-formed.
fn declarative(d: &DeclarativeCost, od: usize) -> Result<(), ProtoError> {
    if d.terms.is_empty() {
        return Err(spec_err("declarative cost has no terms".into()));
    }
    in_range("cost.terminal_weight", d.terminal_weight, 0.0, 1e9)?;
    for (i, t) in d.terms.iter().enumerate() {
        cost_term(&format!("cost.terms[{i}]"), t, od)?;
    }
    Ok(())
}

/// One declarative cost term, named `w` in messages.
fn cost_term(w: &str, t: &CostTerm, od: usize) -> Result<(), ProtoError> {
    let finite = |v: &[f32]| finite(w, v).map_err(|e| spec_err(e.message));
    match t {
        CostTerm::Goal {
            dims,
            weights,
            target,
        } => {
            if dims.is_empty() || dims.len() != weights.len() {
                return Err(spec_err(format!(
                    "{w}: goal needs dims and as many weights"
                )));
            }
            if !target.is_empty() && target.len() != dims.len() {
                return Err(spec_err(format!(
                    "{w}: goal target has {} values for {} dims",
                    target.len(),
                    dims.len()
                )));
            }
            for &d in dims {
                check_dim(w, d, od)?;
            }
            finite(weights)?;
            finite(target)
        }
        CostTerm::Linear { dim, weight } => {
            check_dim(w, *dim, od)?;
            finite(&[*weight])
        }
        CostTerm::Quadratic {
            dim,
            weight,
            center,
        } => {
            check_dim(w, *dim, od)?;
            finite(&[*weight, *center])
        }
        CostTerm::Angle {
            cos_dim,
            sin_dim,
            weight,
            target,
        } => {
            check_dim(w, *cos_dim, od)?;
            check_dim(w, *sin_dim, od)?;
            finite(&[*weight, *target])
        }
        CostTerm::Action { weight } => finite(&[*weight]),
    }
}

/// `cwyc.*`: what the wire can check (the environment's task spaces and the JSON of
/// `cwyc.config` are the daemon's to check).
fn cwyc(s: &AgentSpec) -> Result<(), ProtoError> {
    let Some(c) = &s.cwyc else {
        return Ok(());
    };
    if s.env.is_none() {
        return Err(spec_err(
            "cwyc: a CWYC agent needs an env with task spaces (e.g. env = \"warehouse\")".into(),
        ));
    }
    if s.policy.is_some() {
        return Err(spec_err(
            "cwyc and policy exclude each other: a CWYC agent acts with its own skills".into(),
        ));
    }
    in_range("cwyc.mastery", c.mastery, 0.0, 1.0)?;
    if c.config.len() > 1 << 16 {
        return Err(spec_err("cwyc.config is over 64 KiB".into()));
    }
    Ok(())
}

/// `policy.*`: the network's size and training settings, and what APEX needs of the agent
/// (a model to plan on, iCEM for the warm start and the GPS cost).
fn policy(s: &AgentSpec) -> Result<(), ProtoError> {
    let Some(p) = &s.policy else {
        return Ok(());
    };
    if matches!(s.model, ModelSpec::GroundTruth) && s.env.is_none() {
        return Err(spec_err(
            "policy: APEX learns from the planner, which needs a model: give an env (ground-truth model) or model = { ensemble = {} }"
                .into(),
        ));
    }
    if p.variant.guides() && s.planner.kind != PlannerKind::Icem {
        return Err(spec_err(format!(
            "policy.variant {:?} warm-starts the planner and adds the GPS cost, which needs planner.kind = icem (it is {:?})",
            p.variant, s.planner.kind
        )));
    }
    if p.hidden_layers == 0 || p.hidden_layers > 8 || p.hidden_width == 0 || p.hidden_width > 1024 {
        return Err(spec_err(format!(
            "policy has {} hidden layers of {} units; allowed 1..=8 layers of 1..=1024",
            p.hidden_layers, p.hidden_width
        )));
    }
    if p.goal_dim as usize > MAX_DIM {
        return Err(spec_err(format!(
            "policy.goal_dim is {}, the limit is {MAX_DIM}",
            p.goal_dim
        )));
    }
    if p.batch_size == 0 || p.batch_size > 65_536 || p.iterations > 1_000_000 {
        return Err(spec_err(format!(
            "policy.batch_size is {} (1..=65536) and policy.iterations {} (≤ 1000000)",
            p.batch_size, p.iterations
        )));
    }
    if p.planner_episodes == 0 || p.max_labels == 0 || p.train_every_labels == 0 {
        return Err(spec_err(
            "policy.planner_episodes, policy.max_labels and policy.train_every_labels must be at least 1"
                .into(),
        ));
    }
    in_range("policy.learning_rate", p.learning_rate, 1e-8, 1.0)?;
    in_range("policy.l1", p.l1, 0.0, 1.0)?;
    in_range("policy.l2", p.l2, 0.0, 1.0)?;
    in_range("policy.guidance_scale", p.guidance_scale, 0.0, 1e6)?;
    in_range("policy.fixed_lambda", p.fixed_lambda, 0.0, 1e6)
}

/// `training.*`.
fn training(t: &TrainingSpec) -> Result<(), ProtoError> {
    in_range(
        "training.validation_fraction",
        t.validation_fraction,
        0.0,
        0.5,
    )?;
    in_range("training.every_seconds", t.every_seconds, 0.0, 1e7)?;
    if t.threads == 0 || t.threads > 256 {
        return Err(spec_err(format!(
            "training.threads is {}, must be 1..=256",
            t.threads
        )));
    }
    if t.max_transitions == 0 {
        return Err(spec_err(
            "training.max_transitions must be at least 1".into(),
        ));
    }
    Ok(())
}

/// Applies a config patch to a copy of `current` and validates the result.
pub fn config_patch(current: &AgentSpec, patch: &ConfigPatch) -> Result<AgentSpec, ProtoError> {
    let mut next = current.clone();
    patch.apply(&mut next);
    spec(&next).map_err(|e| err(ErrorCode::InvalidConfig, e.message))?;
    Ok(next)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn resolved() -> AgentSpec {
        let mut s = AgentSpec::for_env("p", "pendulum");
        s.obs_dim = 3;
        s.act_dim = 1;
        s.action_low = vec![-2.0];
        s.action_high = vec![2.0];
        s
    }

    #[test]
    fn act_request_checks() {
        let mut r = ActRequest::new(1, 0, vec![0.0; 3]);
        assert!(act_request(&r, 3).is_ok());
        assert_eq!(act_request(&r, 4).unwrap_err().code, ErrorCode::WrongLength);
        r.observation[1] = f32::NAN;
        let e = act_request(&r, 3).unwrap_err();
        assert_eq!(e.code, ErrorCode::NonFinite);
        assert!(e.message.contains("observation[1]"), "{}", e.message);
    }

    #[test]
    fn batch_checks() {
        let t = Transition {
            episode: 0,
            step: 0,
            observation: vec![0.0; 3],
            action: vec![0.0],
            reward: 0.0,
            next_observation: vec![0.0; 3],
            terminated: false,
            truncated: false,
        };
        let b = TransitionBatch::new(vec![t.clone(); 3]);
        assert!(transition_batch(&b, 3, 1).is_ok());
        assert_eq!(
            transition_batch(&b, 3, 2).unwrap_err().code,
            ErrorCode::WrongLength
        );
        let big = TransitionBatch::new(vec![t.clone(); MAX_BATCH_TRANSITIONS + 1]);
        assert_eq!(
            transition_batch(&big, 3, 1).unwrap_err().code,
            ErrorCode::TooLarge
        );
        let mut inf = b.clone();
        inf.transitions[2].reward = f32::INFINITY;
        assert_eq!(
            transition_batch(&inf, 3, 1).unwrap_err().code,
            ErrorCode::NonFinite
        );
    }

    #[test]
    fn spec_checks() {
        assert!(spec(&resolved()).is_ok());
        let mut s = resolved();
        s.action_low = vec![3.0];
        assert_eq!(spec(&s).unwrap_err().code, ErrorCode::InvalidSpec);
        let mut s = resolved();
        s.cost.task = TaskCost::Declarative(DeclarativeCost {
            terms: vec![CostTerm::Quadratic {
                dim: 7,
                weight: 1.0,
                center: 0.0,
            }],
            terminal_weight: 1.0,
        });
        assert!(spec(&s).unwrap_err().message.contains("coordinate 7"));
        let mut s = resolved();
        s.cost.task = TaskCost::LearnedReward;
        assert!(spec(&s).is_err());
        let patch = ConfigPatch {
            budget: Some(0),
            ..Default::default()
        };
        assert_eq!(
            config_patch(&resolved(), &patch).unwrap_err().code,
            ErrorCode::InvalidConfig
        );
        let patch = ConfigPatch {
            budget: Some(1000),
            ..Default::default()
        };
        assert_eq!(
            config_patch(&resolved(), &patch).unwrap().planner.budget,
            1000
        );
    }
}
