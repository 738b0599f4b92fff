//! Golden-byte tests: the wire layout of every message is pinned here. A change of any byte
//! is a protocol change (bump `PROTOCOL_VERSION`). The same vectors are written to
//! `tests/fixtures/golden.json`, which the Python client's tests decode and re-encode.
//!
//! Run with `FORESIGHT_BLESS=1` to rewrite the fixtures file after an intended change.

use foresight_proto::*;
use serde::Serialize;

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

struct Vector {
    name: &'static str,
    bytes: Vec<u8>,
    value: serde_json::Value,
}

fn vector<M: Message + Serialize + PartialEq + std::fmt::Debug>(
    name: &'static str,
    m: &M,
) -> Vector {
    let bytes = encode(m);
    let back: M = decode(&bytes).expect("golden message decodes");
    assert_eq!(&back, m, "{name} round trip");
    Vector {
        name,
        bytes,
        value: serde_json::to_value(m).unwrap(),
    }
}

fn transition(episode: u64, step: u32) -> Transition {
    Transition {
        episode,
        step,
        observation: vec![1.0, -0.5, 0.25],
        action: vec![2.0],
        reward: -1.5,
        next_observation: vec![0.5, 0.5, -8.0],
        terminated: false,
        truncated: true,
    }
}

fn full_spec() -> AgentSpec {
    AgentSpec {
        version: PROTOCOL_VERSION,
        name: "gym-pendulum".into(),
        env: None,
        obs_dim: 3,
        act_dim: 1,
        action_low: vec![-2.0],
        action_high: vec![2.0],
        model: ModelSpec::Ensemble(EnsembleSpec {
            members: 5,
            hidden_layers: 3,
            hidden_width: 128,
            activation: Activation::Silu,
            propagation: Propagation::Ts1,
            particles: 5,
            predict_reward: false,
            min_logvar: -10.0,
            max_logvar: 0.5,
            learning_rate: 0.001,
            weight_decay: 0.00005,
            batch_size: 256,
            aleatoric_at: AleatoricAt::Particles,
        }),
        planner: PlannerSpec {
            kind: PlannerKind::Icem,
            budget: 200,
            horizon: 25,
            ..PlannerSpec::default()
        },
        cost: CostSpec {
            task: TaskCost::Declarative(DeclarativeCost {
                terms: vec![
                    CostTerm::Angle {
                        cos_dim: 0,
                        sin_dim: 1,
                        weight: 1.0,
                        target: 0.0,
                    },
                    CostTerm::Quadratic {
                        dim: 2,
                        weight: 0.1,
                        center: 0.0,
                    },
                    CostTerm::Action { weight: 0.001 },
                    CostTerm::Goal {
                        dims: vec![0, 1],
                        weights: vec![1.0, 1.0],
                        target: vec![],
                    },
                    CostTerm::Linear {
                        dim: 2,
                        weight: -0.5,
                    },
                ],
                terminal_weight: 1.0,
            }),
            aleatoric_weight: 0.125,
            epistemic_weight: 0.0,
            safety_weight: 10.0,
            safety_delta: 0.05,
            safety_boxes: vec![SafetyBox {
                dims: vec![2],
                low: vec![6.0],
                high: vec![8.0],
            }],
            env_safety_regions: false,
        },
        training: TrainingSpec::default(),
        seed: 42,
        policy: Some(PolicySpec {
            variant: ApexVariant::GpsFixed,
            goal_dim: 2,
            ..PolicySpec::default()
        }),
        cwyc: None,
    }
}

fn vectors() -> Vec<Vector> {
    let mut act = ActRequest::new(7, 3, vec![1.0, 0.0, -0.5]);
    let mut act_goal = act.clone();
    act_goal.goal = Some(Goal {
        task: 1,
        values: vec![0.5, 2.0],
    });
    act_goal.mode = ActMode::Plan;
    act_goal.deadline_us = Some(5000);
    act.mode = ActMode::Auto;
    vec![
        vector("ActRequest", &act),
        vector("ActRequest_goal_deadline", &act_goal),
        vector(
            "ActReply",
            &ActReply {
                version: PROTOCOL_VERSION,
                episode: 7,
                step: 3,
                action: vec![-2.0],
                controller: Controller::Planner,
                model_version: 4,
                planning_us: 1234,
                iterations: 3,
                predicted_cost: 12.5,
                aleatoric: 0.25,
                epistemic: 0.0,
                policy_version: 0,
                cwyc: None,
            },
        ),
        vector(
            "ActReply_cwyc",
            &ActReply {
                version: PROTOCOL_VERSION,
                episode: 8,
                step: 12,
                action: vec![0.25, -1.0],
                controller: Controller::Cwyc,
                model_version: 0,
                planning_us: 40,
                iterations: 0,
                predicted_cost: 0.0,
                aleatoric: 0.0,
                epistemic: 0.0,
                policy_version: 0,
                cwyc: Some(CwycStep {
                    trial: 3,
                    trial_step: 12,
                    final_task: 2,
                    goal: vec![1.5, -3.0],
                    task: 0,
                    sub_goal: vec![0.5, 0.5],
                    reached: false,
                    snapshot: 7,
                }),
            },
        ),
        vector(
            "ActReply_policy_reflex",
            &ActReply {
                version: PROTOCOL_VERSION,
                episode: 7,
                step: 4,
                action: vec![0.5],
                controller: Controller::PolicyReflex,
                model_version: 4,
                planning_us: 12,
                iterations: 0,
                predicted_cost: 0.0,
                aleatoric: 0.0,
                epistemic: 0.0,
                policy_version: 9,
                cwyc: None,
            },
        ),
        vector(
            "TransitionBatch",
            &TransitionBatch::new(vec![transition(7, 0), transition(7, 1)]),
        ),
        vector(
            "IngestAck",
            &IngestAck {
                version: PROTOCOL_VERSION,
                accepted: 2,
                duplicates: 1,
                stored_total: 99,
            },
        ),
        vector(
            "AgentStatus",
            &AgentStatus {
                version: PROTOCOL_VERSION,
                name: "pendulum".into(),
                model_version: 2,
                transitions: 400,
                episodes: 2,
                training: true,
                trainings_done: 1,
                last_train_loss: Some(-1.5),
                last_validation: None,
                last_error: Some("disk full".into()),
                acts: 400,
                act_p50_us: 900,
                act_p99_us: 2500,
                mean_iterations: 3.0,
                live_episodes: 1,
                episodes_finished: 3,
                episodes_trained: 2,
                episodes_evicted: 4,
                uptime_s: 60,
                policy_version: 3,
                policy_labels: 1200,
                policy_acts: 50,
                cwyc: None,
            },
        ),
        vector(
            "AgentStatus_cwyc",
            &AgentStatus {
                version: PROTOCOL_VERSION,
                name: "wh".into(),
                model_version: 0,
                transitions: 300,
                episodes: 3,
                training: false,
                trainings_done: 3,
                last_train_loss: None,
                last_validation: None,
                last_error: None,
                acts: 300,
                act_p50_us: 80,
                act_p99_us: 300,
                mean_iterations: 0.0,
                live_episodes: 0,
                episodes_finished: 3,
                episodes_trained: 3,
                episodes_evicted: 0,
                uptime_s: 5,
                policy_version: 0,
                policy_labels: 0,
                policy_acts: 0,
                cwyc: Some(CwycStatus {
                    tasks: vec!["robot".into(), "forklift".into()],
                    trials: 3,
                    env_steps: 300,
                    competence: 0.25,
                    success_rates: vec![0.5, 0.0],
                    probabilities: vec![0.75, 0.25],
                    planner: vec![0.5, 0.25, 0.25, 0.5, 0.25, 0.25],
                    skill_updates: 600,
                    snapshot: 7,
                    mastered: vec![false, false],
                }),
            },
        ),
        vector("AgentSpec_cwyc", &{
            let mut s = AgentSpec::for_env("wh", "warehouse");
            s.cwyc = Some(CwycSpec {
                config: r#"{"progress":{"window":20}}"#.into(),
                trial_steps: 200,
                ..CwycSpec::default()
            });
            s
        }),
        vector("AgentSpec_ground_truth", &{
            let mut s = AgentSpec::for_env("pendulum", "pendulum");
            s.planner.kind = PlannerKind::RandomShooting;
            s.planner.budget = 1000;
            s.planner.ground_truth_particles = 4;
            s
        }),
        vector("AgentSpec_ensemble_declarative", &full_spec()),
        vector(
            "AgentList",
            &AgentList {
                version: PROTOCOL_VERSION,
                agents: vec!["a".into(), "pendulum".into()],
            },
        ),
        vector(
            "DeleteAgent",
            &DeleteAgent {
                version: PROTOCOL_VERSION,
                name: "pendulum".into(),
                remove_data: true,
            },
        ),
        vector(
            "ConfigPatch",
            &ConfigPatch {
                budget: Some(100),
                aleatoric_weight: Some(0.5),
                training_enabled: Some(false),
                train_every_episodes: Some(2),
                ..ConfigPatch::default()
            },
        ),
        vector(
            "Event",
            &Event {
                version: PROTOCOL_VERSION,
                agent: "pendulum".into(),
                seq: 5,
                unix_ms: 1_700_000_000_000,
                kind: EventKind::ModelUpdated,
                model_version: 3,
                message: "val 0.5".into(),
            },
        ),
        vector(
            "Event_policy_updated",
            &Event {
                version: PROTOCOL_VERSION,
                agent: "pendulum".into(),
                seq: 6,
                unix_ms: 1_700_000_000_001,
                kind: EventKind::PolicyUpdated,
                model_version: 3,
                message: "policy v2".into(),
            },
        ),
        vector(
            "Event_task_mastered",
            &Event {
                version: PROTOCOL_VERSION,
                agent: "wh".into(),
                seq: 9,
                unix_ms: 1_700_000_000_002,
                kind: EventKind::TaskMastered,
                model_version: 0,
                message: "task 0 (robot) mastered".into(),
            },
        ),
        vector(
            "ErrorReply",
            &ErrorReply::new(
                ErrorCode::WrongLength,
                "observation has length 2, expected 3",
            ),
        ),
    ]
}

/// The layout of one message derived by hand from the crate docs, byte by byte.
#[test]
fn act_request_layout_from_the_docs() {
    let bytes = encode(&ActRequest {
        version: 1,
        episode: 7,
        step: 3,
        observation: vec![1.0],
        goal: None,
        mode: ActMode::Policy,
        deadline_us: Some(5000),
    });
    let mut want = Vec::new();
    want.extend(1u16.to_le_bytes()); // version
    want.extend(7u64.to_le_bytes()); // episode
    want.extend(3u32.to_le_bytes()); // step
    want.extend(1u64.to_le_bytes()); // observation length
    want.extend(1.0f32.to_le_bytes()); // observation[0]
    want.push(0); // goal: none
    want.extend(1u32.to_le_bytes()); // mode: policy = variant 1
    want.push(1); // deadline: some
    want.extend(5000u64.to_le_bytes());
    assert_eq!(hex(&bytes), hex(&want));
}

#[test]
fn golden_bytes_are_pinned() {
    let vs = vectors();
    let pinned: std::collections::BTreeMap<_, _> = include_str!("fixtures/golden.json")
        .parse::<serde_json::Value>()
        .ok()
        .and_then(|v| v.get("vectors").cloned())
        .and_then(|v| v.as_array().cloned())
        .unwrap_or_default()
        .into_iter()
        .filter_map(|v| {
            Some((
                v["name"].as_str()?.to_string(),
                v["hex"].as_str()?.to_string(),
            ))
        })
        .collect();
    let bless = std::env::var_os("FORESIGHT_BLESS").is_some();
    if bless {
        let json = serde_json::json!({
            "protocol_version": PROTOCOL_VERSION,
            "error_codes": ErrorCode::ALL.iter().map(|c| serde_json::json!({"code": c.as_u16(), "name": c.name()})).collect::<Vec<_>>(),
            "vectors": vs.iter().map(|v| serde_json::json!({"name": v.name, "hex": hex(&v.bytes), "value": v.value})).collect::<Vec<_>>(),
        });
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/golden.json");
        std::fs::write(path, serde_json::to_string_pretty(&json).unwrap() + "\n").unwrap();
        return;
    }
    assert_eq!(
        pinned.len(),
        vs.len(),
        "fixtures file out of date: run with FORESIGHT_BLESS=1"
    );
    for v in &vs {
        assert_eq!(
            pinned.get(v.name).map(String::as_str),
            Some(hex(&v.bytes).as_str()),
            "wire bytes of {} changed (a protocol change: bump PROTOCOL_VERSION, then bless)",
            v.name
        );
    }
}
