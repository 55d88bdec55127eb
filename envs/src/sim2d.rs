//! A rapier2d world whose whole state can be snapshotted and restored, so
//! that `reset` returns to exactly the state of a freshly built world
//! (contact manifolds and solver warm starts included): same seed, same
//! trajectory, whatever the environment did before.

use rapier2d::prelude::*;

/// Everything rapier keeps between steps. The pipeline is kept apart: it
/// holds only workspace buffers, which do not influence results.
#[derive(Clone)]
pub struct World {
    pub gravity: Vector,
    pub params: IntegrationParameters,
    pub islands: IslandManager,
    pub broad_phase: BroadPhaseBvh,
    pub narrow_phase: NarrowPhase,
    pub bodies: RigidBodySet,
    pub colliders: ColliderSet,
    pub impulse_joints: ImpulseJointSet,
    pub multibody_joints: MultibodyJointSet,
    pub soft_bodies: SoftBodySet,
    pub ccd: CCDSolver,
}

impl World {
    /// An empty world with `gravity` and one pipeline step of `dt` split
    /// into `substeps` solver substeps.
    pub fn new(gravity: Vector, dt: f32, substeps: usize) -> Self {
        let params = IntegrationParameters {
            dt,
            num_solver_iterations: substeps,
            ..IntegrationParameters::default()
        };
        World {
            gravity,
            params,
            islands: IslandManager::new(),
            broad_phase: BroadPhaseBvh::default(),
            narrow_phase: NarrowPhase::new(),
            bodies: RigidBodySet::new(),
            colliders: ColliderSet::new(),
            impulse_joints: ImpulseJointSet::new(),
            multibody_joints: MultibodyJointSet::new(),
            soft_bodies: SoftBodySet::new(),
            ccd: CCDSolver::new(),
        }
    }

    pub fn step(&mut self, pipeline: &mut PhysicsPipeline) {
        self.step_with_hooks(pipeline, &());
    }

    /// One pipeline step whose contacts `hooks` may modify (colliders opt
    /// in with `ActiveHooks`).
    pub fn step_with_hooks(&mut self, pipeline: &mut PhysicsPipeline, hooks: &dyn PhysicsHooks) {
        pipeline.step(
            self.gravity,
            &self.params,
            &mut self.islands,
            &mut self.broad_phase,
            &mut self.narrow_phase,
            &mut self.bodies,
            &mut self.colliders,
            &mut self.impulse_joints,
            &mut self.multibody_joints,
            &mut self.soft_bodies,
            &mut self.ccd,
            hooks,
            &(),
        );
    }

    pub fn insert(&mut self, body: impl Into<RigidBody>) -> RigidBodyHandle {
        self.bodies.insert(body)
    }

    pub fn attach(
        &mut self,
        collider: impl Into<Collider>,
        body: RigidBodyHandle,
    ) -> ColliderHandle {
        self.colliders
            .insert_with_parent(collider, body, &mut self.bodies)
    }
}
