//! A thin wrapper around rapier3d for the physics environments.
//!
//! [`PhysicsState`] holds everything rapier needs to continue a simulation bit-identically
//! (bodies, colliders, joints, islands, broad phase with its BVH, narrow phase with its
//! contact caches and warm-start impulses, CCD state); it is `Clone`, and cloning a tiny scene
//! takes a few microseconds, so it is what an environment's snapshot holds. The
//! [`PhysicsPipeline`] is workspace only (rapier documents it as such) and stays with the
//! environment instance. Gravity is −z (z is up) in all our scenes.

use rapier3d::prelude::*;

/// The cloneable part of a rapier world.
#[derive(Clone, Default)]
pub struct PhysicsState {
    /// Rigid bodies.
    pub bodies: RigidBodySet,
    /// Colliders.
    pub colliders: ColliderSet,
    /// Island manager (sleeping / active sets).
    pub islands: IslandManager,
    /// Broad phase.
    pub broad_phase: BroadPhaseBvh,
    /// Narrow phase (contact pairs, manifolds, warm-start impulses).
    pub narrow_phase: NarrowPhase,
    /// Impulse joints.
    pub impulse_joints: ImpulseJointSet,
    /// Multibody joints.
    pub multibody_joints: MultibodyJointSet,
    /// Soft bodies (unused, required by the pipeline).
    pub soft_bodies: SoftBodySet,
    /// CCD solver state.
    pub ccd: CCDSolver,
}

/// A rapier world: cloneable state plus the pipeline workspace and fixed parameters.
pub struct Physics {
    /// The state (what a snapshot copies).
    pub state: PhysicsState,
    /// Integration parameters (fixed per environment).
    pub params: IntegrationParameters,
    /// Gravity.
    pub gravity: Vector,
    pipeline: PhysicsPipeline,
}

impl Clone for Physics {
    fn clone(&self) -> Self {
        Self {
            state: self.state.clone(),
            params: self.params,
            gravity: self.gravity,
            pipeline: quiet_pipeline(),
        }
    }
}

/// A pipeline with its timing counters off (they cost time on every step).
fn quiet_pipeline() -> PhysicsPipeline {
    let mut pipeline = PhysicsPipeline::new();
    pipeline.counters.disable();
    pipeline
}

impl Physics {
    /// An empty world with time step `dt`, `iterations` solver iterations and gravity −z.
    pub fn new(dt: f32, iterations: usize) -> Self {
        let params = IntegrationParameters {
            dt,
            num_solver_iterations: iterations,
            ..IntegrationParameters::default()
        };
        Self {
            state: PhysicsState::default(),
            params,
            gravity: Vector::new(0.0, 0.0, -9.81),
            pipeline: quiet_pipeline(),
        }
    }

    /// Inserts a body with one collider attached.
    pub fn insert(&mut self, body: RigidBodyBuilder, collider: ColliderBuilder) -> RigidBodyHandle {
        let s = &mut self.state;
        let h = s.bodies.insert(body);
        s.colliders.insert_with_parent(collider, h, &mut s.bodies);
        h
    }

    /// Inserts a collider attached to nothing (static geometry).
    pub fn insert_static(&mut self, collider: ColliderBuilder) {
        self.state.colliders.insert(collider);
    }

    /// Advances one time step.
    pub fn step(&mut self) {
        let s = &mut self.state;
        self.pipeline.step(
            self.gravity,
            &self.params,
            &mut s.islands,
            &mut s.broad_phase,
            &mut s.narrow_phase,
            &mut s.bodies,
            &mut s.colliders,
            &mut s.impulse_joints,
            &mut s.multibody_joints,
            &mut s.soft_bodies,
            &mut s.ccd,
            &(),
            &(),
        );
    }

    /// The body `h`.
    pub fn body(&self, h: RigidBodyHandle) -> &RigidBody {
        &self.state.bodies[h]
    }

    /// The body `h`, mutably.
    pub fn body_mut(&mut self, h: RigidBodyHandle) -> &mut RigidBody {
        &mut self.state.bodies[h]
    }
}
