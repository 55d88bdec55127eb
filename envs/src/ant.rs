//! Gymnasium's Ant-v5 (MuJoCo `ant.xml`) on rapier3d, and the thesis's
//! disabled ant (section 3.6.3: two legs shrunk and disabled, after AIRL's
//! `angry_ant_crippled`).
//!
//! The model, transcribed: a torso sphere (radius 0.25) at height 0.75 with
//! four legs along the diagonals; each leg is a fixed upper segment (part of
//! the torso), a hip link turning about z (range +-30 deg) and an ankle link
//! turning about the horizontal axis across the leg (ranges [30, 70] or
//! [-70, -30] deg); capsules of radius 0.08 and lengths 0.2 sqrt 2 (upper,
//! hip) and 0.4 sqrt 2 (ankle); density 5; armature 1 and damping 1 on every
//! hinge; motors with gear 150 in Gymnasium's actuator order (hip 4, ankle
//! 4, hip 1, ankle 1, hip 2, ankle 2, hip 3, ankle 3); friction 1; timestep
//! 0.01 with frame skip 5 (an env step is 0.05 s: [`REPS`] rapier pipeline
//! steps of 0.01 s). One rapier multibody: a 6-DoF free joint from the world
//! to the torso and the eight hinges, with MuJoCo's per-DoF armature and
//! damping; the geoms collide with the floor only.
//!
//! Joint limits and floor contacts are MuJoCo's soft ones by default
//! ([`AntSoftness`], the math in [`crate::soft`]): ant.xml keeps MuJoCo's
//! default solref (0.02, 1) and solimp (0.9, 0.95, 0.001) for both, and its
//! geoms' margins of 0.01 make every floor contact act from 0.02 apart (the
//! pair's `includemargin`). A limit is a joint motor set before each pipeline
//! step where it acts within the step, its target the velocity MuJoCo's
//! limit equation reaches over the step, followed by RK4 as ant.xml's
//! integrator follows it ([`MujocoSoft::motor_integrated`]), its damping from
//! MuJoCo's regulariser at the hinge's `dof_invweight0`; a floor contact
//! point gets, in a solver-contact hook, the separation at which rapier's
//! rigid bound is MuJoCo's soft-contact velocity. Rapier's rigid limits
//! stopped a hinge at its range in one step where MuJoCo's take several, and
//! the ankles, which start outside their ranges, stayed there: in 99 % of the
//! states the ant visits a hinge is within 0.05 rad of a range end, and
//! lifted clear of the floor and of every limit the one-step velocity error
//! was 1.2 % against 17 % with a limit engaged
//! (`scripts/compare_mujoco_dynamics.py --env ant`).
//!
//! Observation (27): `qpos[2..]` (torso height, orientation quaternion w x y
//! z, eight hinge angles in MuJoCo's joint order hip 1, ankle 1, ..., ankle 4)
//! then `qvel` (linear velocity in the world frame, angular velocity in the
//! torso frame, eight hinge rates). Action (8) in [-1, 1]. Reward: forward
//! velocity of the torso + 1 while healthy - 0.5 |a|^2 - contact cost.
//! Healthy: finite state and 0.2 <= height <= 1; terminated when unhealthy
//! (no healthy bonus on that step); truncated at 1000 steps. Reset: qpos
//! (quaternion included, then normalised) + U(-0.1, 0.1), qvel + 0.1 N(0, 1).
//!
//! `ant-disabled`: the back legs (3 and 4) have hip links of half length
//! (0.1 sqrt 2) and ankles of half length (0.2 sqrt 2), and their four motors
//! gear 1 instead of 150, as in AIRL's crippled ant; observation, reward and
//! termination as `ant`.
//!
//! Where it differs from MuJoCo: the observation leaves out Ant-v5's 78
//! clipped external contact forces (`include_cfrc_ext_in_observation=False`,
//! the 27-dimensional ant of model-based RL); the contact cost 5e-4 sum of
//! squared clipped contact forces is computed from rapier's normal contact
//! impulses on each body (force and torque about its centre of mass, friction
//! left out); friction is rapier's rigid Coulomb cone where MuJoCo's is soft;
//! rapier steps symplectic Euler ([`REPS`] steps of 0.01 s) where MuJoCo
//! steps RK4 at 0.01 s. AIRL's crippled ant also uses friction 1.5, a
//! different reward and no termination; here it keeps Ant-v5's.

use rapier3d::prelude::*;
use saferl_num::rng::Rng;

use crate::scene::{Color, Scene};
use crate::soft::{MujocoContact, MujocoSoft};
use crate::{Env, EnvSpec, Step};

pub const DT: f32 = 0.01 * 5.0;
/// Pipeline steps per env step: MuJoCo's 0.01 s timestep, each one solver
/// substep, so that limit motors and contact targets follow every step.
pub const REPS: usize = 5;
const GRAVITY: f32 = -9.81;
/// ant.xml's armature and damping on every hinge.
const HINGE_ARMATURE: f32 = 1.0;
const HINGE_DAMPING: f32 = 1.0;
/// RK4 steps of a limit's own equation per pipeline step
/// ([`MujocoSoft::motor_integrated`]).
const SOFT_SUBSTEPS: usize = 8;
/// ant.xml's geom margin (0.01), summed over a contact's two geoms.
const CONTACT_MARGIN: f32 = 0.02;
const HORIZON: usize = 1000;
const DENSITY: f32 = 5.0;
const RADIUS: f32 = 0.08;
const GEAR: f32 = 150.0;
const CTRL_COST: f32 = 0.5;
const CONTACT_COST: f32 = 5e-4;
const HEALTHY_Z: [f32; 2] = [0.2, 1.0];
const RESET_NOISE: f64 = 0.1;
const TORSO_HEIGHT: f32 = 0.75;

/// Gymnasium's actuator order as MuJoCo joint indices (hip 1 = 0, ankle 1 = 1, ...).
const ACTUATED_JOINT: [usize; 8] = [6, 7, 0, 1, 2, 3, 4, 5];
/// The actuator of each MuJoCo joint: [`ACTUATED_JOINT`] inverted.
const ACTUATOR_OF_JOINT: [usize; 8] = {
    let mut inv = [0; 8];
    let mut k = 0;
    while k < 8 {
        inv[ACTUATED_JOINT[k]] = k;
        k += 1;
    }
    inv
};

/// Everything rapier keeps between steps, snapshotted for exact resets.
#[derive(Clone)]
struct World {
    params: IntegrationParameters,
    islands: IslandManager,
    broad_phase: BroadPhaseBvh,
    narrow_phase: NarrowPhase,
    bodies: RigidBodySet,
    colliders: ColliderSet,
    impulse_joints: ImpulseJointSet,
    multibody_joints: MultibodyJointSet,
    soft_bodies: SoftBodySet,
    ccd: CCDSolver,
}

impl World {
    fn step(&mut self, pipeline: &mut PhysicsPipeline, hooks: &dyn PhysicsHooks) {
        pipeline.step(
            Vector::new(0.0, 0.0, GRAVITY),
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
}

/// Which of MuJoCo's soft constraints the ant uses (`None`: rapier's rigid
/// one). The default is MuJoCo's, as ant.xml sets them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AntSoftness {
    pub limits: Option<MujocoSoft>,
    pub contacts: Option<MujocoContact>,
}

impl Default for AntSoftness {
    fn default() -> Self {
        AntSoftness {
            limits: Some(MujocoSoft::default()),
            contacts: Some(MujocoContact {
                soft: MujocoSoft::default(),
                margin: CONTACT_MARGIN,
                pyramid: false,
            }),
        }
    }
}

impl AntSoftness {
    /// Rapier's rigid limits and contacts (the ant before MuJoCo's).
    pub fn rigid() -> Self {
        AntSoftness {
            limits: None,
            contacts: None,
        }
    }
}

/// [`MujocoSoft::contact_dist`] on every floor contact point, before each
/// pipeline step's solve (the floor is the plane z = 0).
struct SoftFloor {
    contact: MujocoContact,
    floor: RigidBodyHandle,
    h: f32,
}

impl PhysicsHooks for SoftFloor {
    fn modify_solver_contacts(&self, ctx: &mut ContactModificationContext) {
        let bodies = ctx.bodies;
        let (robot, robot_second) = match (ctx.rigid_body1, ctx.rigid_body2) {
            (Some(a), Some(b)) if a == self.floor => (b, true),
            (Some(a), _) => (a, false),
            _ => return,
        };
        let body = &bodies[robot];
        let MujocoContact { soft, margin, .. } = self.contact;
        let Some(m) = ctx.rigid_mut() else { return };
        for c in m.solver_contacts.iter_mut() {
            let point = if robot_second { c.anchor2 } else { c.anchor1 };
            let vn = body.velocity_at_point(point).z;
            // Followed through the step as the limits are, the contact
            // was further from MuJoCo's (RK4) than this (one-step error of the
            // torso's vertical velocity 0.47 against 0.41 with a foot down).
            c.dist = soft.contact_dist(c.dist - margin, vn, GRAVITY, self.h);
        }
    }
}

/// A quadruped on a plane (MuJoCo Ant-v5, optionally disabled).
pub struct Ant {
    spec: EnvSpec,
    world: World,
    template: World,
    pipeline: PhysicsPipeline,
    floor: ColliderHandle,
    root: MultibodyJointHandle,
    /// Torso, then hip and ankle links of legs 1..4.
    bodies: Vec<RigidBodyHandle>,
    /// Multibody link id of each body.
    link_ids: Vec<usize>,
    /// Hinge axis of each joint (in MuJoCo's joint order) in its child's frame.
    axes: Vec<Vector>,
    gears: [f32; 8],
    /// MuJoCo's range of each hinge (joint order), radians.
    ranges: [[f32; 2]; 8],
    /// MuJoCo's soft limits, with each hinge's inverse inertia at qpos0.
    limits: Option<(MujocoSoft, [f32; 8])>,
    soft_floor: Option<SoftFloor>,
    /// Every capsule as (body index, end points in the body's frame), for drawing.
    capsules: Vec<(usize, Vector, Vector)>,
    x_before: f32,
    steps: usize,
    rng: Rng,
}

impl Ant {
    /// `disabled`: the thesis's transfer target (legs 3 and 4 shrunk, geared 1).
    pub fn new(disabled: bool) -> Self {
        Self::with_softness(disabled, AntSoftness::default())
    }

    /// With MuJoCo's soft limits and contacts, or rapier's rigid ones.
    pub fn with_softness(disabled: bool, softness: AntSoftness) -> Self {
        let margin = softness.contacts.map_or(0.0, |c| c.margin);
        let mut world = World {
            params: IntegrationParameters {
                dt: DT / REPS as f32,
                num_solver_iterations: 1,
                // Contacts must be found from MuJoCo's margin on.
                normalized_prediction_distance: (margin + 0.01).max(0.02),
                ..IntegrationParameters::default()
            },
            islands: IslandManager::new(),
            broad_phase: BroadPhaseBvh::default(),
            narrow_phase: NarrowPhase::new(),
            bodies: RigidBodySet::new(),
            colliders: ColliderSet::new(),
            impulse_joints: ImpulseJointSet::new(),
            multibody_joints: MultibodyJointSet::new(),
            soft_bodies: SoftBodySet::new(),
            ccd: CCDSolver::new(),
        };
        let robot_groups =
            InteractionGroups::new(Group::GROUP_1, Group::GROUP_2, InteractionTestMode::And);
        let floor_groups =
            InteractionGroups::new(Group::GROUP_2, Group::GROUP_1, InteractionTestMode::And);
        let ground = world.bodies.insert(RigidBodyBuilder::fixed());
        let floor = world.colliders.insert_with_parent(
            ColliderBuilder::new(SharedShape::halfspace(Vector::Z))
                .friction(1.0)
                .collision_groups(floor_groups),
            ground,
            &mut world.bodies,
        );
        let hooks = if softness.contacts.is_some() {
            ActiveHooks::MODIFY_SOLVER_CONTACTS
        } else {
            ActiveHooks::empty()
        };
        let capsule = |a: Vector, b: Vector| {
            ColliderBuilder::capsule_from_endpoints(a, b, RADIUS)
                .density(DENSITY)
                .friction(1.0)
                .active_hooks(hooks)
                .collision_groups(robot_groups)
        };
        let dynamic = |at: Vector| {
            RigidBodyBuilder::dynamic()
                .translation(at)
                .can_sleep(false)
                .allow_fast_rotation(true)
        };
        let origin = Vector::new(0.0, 0.0, TORSO_HEIGHT);
        let torso = world.bodies.insert(dynamic(origin));
        world.colliders.insert_with_parent(
            ColliderBuilder::ball(0.25)
                .density(DENSITY)
                .friction(1.0)
                .active_hooks(hooks)
                .collision_groups(robot_groups),
            torso,
            &mut world.bodies,
        );
        // Legs 1..4: front left, front right, back, right back.
        let dirs = [(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)];
        let ankle_axes = [(-1.0, 1.0), (1.0, 1.0), (-1.0, 1.0), (1.0, 1.0)];
        let ankle_ranges = [
            [30.0f32, 70.0],
            [-70.0, -30.0],
            [-70.0, -30.0],
            [30.0, 70.0],
        ];
        let root = world
            .multibody_joints
            .insert(
                ground,
                torso,
                GenericJointBuilder::new(JointAxesMask::empty())
                    .local_anchor1(origin)
                    .local_anchor2(Vector::ZERO),
                true,
            )
            .expect("root");
        let mut bodies = vec![torso];
        let mut capsules = vec![];
        let mut axes = vec![];
        let mut gears = [GEAR; 8];
        let mut ranges = [[0.0f32; 2]; 8];
        let deg = std::f32::consts::PI / 180.0;
        // MuJoCo's soft limits replace rapier's rigid ones.
        let limited = |joint: RevoluteJointBuilder, [lo, hi]: [f32; 2]| {
            if softness.limits.is_some() {
                joint
            } else {
                joint.limits([lo, hi])
            }
        };
        for (leg, &(dx, dy)) in dirs.iter().enumerate() {
            let d = Vector::new(dx, dy, 0.0);
            let shrink = if disabled && leg >= 2 { 0.5 } else { 1.0 };
            // The fixed upper segment belongs to the torso.
            world.colliders.insert_with_parent(
                capsule(Vector::ZERO, 0.2 * d),
                torso,
                &mut world.bodies,
            );
            capsules.push((0, Vector::ZERO, 0.2 * d));
            let hip_at = origin + 0.2 * d;
            let hip = world.bodies.insert(dynamic(hip_at));
            world.colliders.insert_with_parent(
                capsule(Vector::ZERO, 0.2 * shrink * d),
                hip,
                &mut world.bodies,
            );
            ranges[2 * leg] = [-30.0 * deg, 30.0 * deg];
            world
                .multibody_joints
                .insert(
                    torso,
                    hip,
                    limited(
                        RevoluteJointBuilder::new(Vector::Z).local_anchor1(0.2 * d),
                        ranges[2 * leg],
                    ),
                    true,
                )
                .expect("hip");
            let ankle_at = hip_at + 0.2 * shrink * d;
            let ankle = world.bodies.insert(dynamic(ankle_at));
            world.colliders.insert_with_parent(
                capsule(Vector::ZERO, 0.4 * shrink * d),
                ankle,
                &mut world.bodies,
            );
            let (ax, ay) = ankle_axes[leg];
            let axis = Vector::new(ax, ay, 0.0).normalize();
            let r = ankle_ranges[leg];
            ranges[2 * leg + 1] = [r[0] * deg, r[1] * deg];
            world
                .multibody_joints
                .insert(
                    hip,
                    ankle,
                    limited(
                        RevoluteJointBuilder::new(axis).local_anchor1(0.2 * shrink * d),
                        ranges[2 * leg + 1],
                    ),
                    true,
                )
                .expect("ankle");
            capsules.push((bodies.len(), Vector::ZERO, 0.2 * shrink * d));
            capsules.push((bodies.len() + 1, Vector::ZERO, 0.4 * shrink * d));
            bodies.push(hip);
            bodies.push(ankle);
            axes.push(Vector::Z);
            axes.push(axis);
        }
        if disabled {
            // hip 3, ankle 3, hip 4, ankle 4 are actuators 6, 7, 0, 1.
            for a in [6, 7, 0, 1] {
                gears[a] = 1.0;
            }
        }
        let link_ids: Vec<usize> = bodies
            .iter()
            .map(|b| world.multibody_joints.rigid_body_link(*b).expect("link").id)
            .collect();
        let mut invweight0 = [0.0f32; 8];
        {
            let (mb, _) = world.multibody_joints.get_mut(root).expect("multibody");
            mb.forward_kinematics(&world.bodies, true);
            assert_eq!(mb.ndofs(), 14);
            mb.damping_mut().fill(0.0);
            mb.armature_mut().fill(0.0);
            for &id in &link_ids[1..] {
                let dof = mb.link(id).expect("link").assembly_id();
                mb.damping_mut()[dof] = HINGE_DAMPING;
                mb.armature_mut()[dof] = HINGE_ARMATURE;
            }
            if softness.limits.is_some() {
                // At qpos0, as MuJoCo's dof_invweight0; the links' masses come
                // from their colliders, which rapier otherwise folds in at the
                // first step (a scratch copy keeps the world as built).
                let mut scratch = world.bodies.clone();
                for b in &bodies {
                    scratch[*b].recompute_mass_properties_from_colliders(&world.colliders);
                }
                let diag = mb.dof_inverse_inertia(&scratch);
                for (j, &id) in link_ids[1..].iter().enumerate() {
                    invweight0[j] = diag[mb.link(id).expect("link").assembly_id()];
                }
            }
        }
        let inf = f32::INFINITY;
        let name = if disabled { "ant-disabled" } else { "ant" };
        Ant {
            spec: EnvSpec {
                name: name.into(),
                obs_dim: 27,
                act_dim: 8,
                obs_low: vec![-inf; 27],
                obs_high: vec![inf; 27],
                act_low: vec![-1.0; 8],
                act_high: vec![1.0; 8],
                horizon: HORIZON,
                has_cost: false,
            },
            template: world.clone(),
            world,
            pipeline: PhysicsPipeline::new(),
            floor,
            root,
            bodies,
            link_ids,
            axes,
            gears,
            ranges,
            limits: softness.limits.map(|l| (l, invweight0)),
            soft_floor: softness.contacts.map(|contact| SoftFloor {
                contact,
                floor: ground,
                h: DT / REPS as f32,
            }),
            capsules,
            x_before: 0.0,
            steps: 0,
            rng: Rng::new(0),
        }
    }

    fn torso_pose(&self) -> Pose {
        *self.world.bodies[self.bodies[0]].position()
    }

    /// MuJoCo's `qpos`: x y z, quaternion (w x y z), eight hinge angles.
    pub fn qpos(&self) -> [f32; 15] {
        let p = self.torso_pose();
        let (mb, _) = self
            .world
            .multibody_joints
            .get(self.root)
            .expect("multibody");
        let mut q = [0.0; 15];
        q[0] = p.translation.x;
        q[1] = p.translation.y;
        q[2] = p.translation.z;
        let r = p.rotation;
        q[3..7].copy_from_slice(&[r.w, r.x, r.y, r.z]);
        for j in 0..8 {
            q[7 + j] = mb
                .link(self.link_ids[j + 1])
                .expect("link")
                .joint()
                .coords()[3];
        }
        q
    }

    /// MuJoCo's `qvel`: linear velocity (world), angular velocity (torso frame), hinge rates.
    pub fn qvel(&self) -> [f32; 14] {
        let (mb, _) = self
            .world
            .multibody_joints
            .get(self.root)
            .expect("multibody");
        let v = mb.generalized_velocity();
        let r = mb.link(self.link_ids[0]).expect("torso").assembly_id();
        let w_local =
            self.torso_pose().rotation.inverse() * Vector::new(v[r + 3], v[r + 4], v[r + 5]);
        let mut out = [0.0; 14];
        out[..3].copy_from_slice(&[v[r], v[r + 1], v[r + 2]]);
        out[3..6].copy_from_slice(&[w_local.x, w_local.y, w_local.z]);
        for j in 0..8 {
            out[6 + j] = v[mb.link(self.link_ids[j + 1]).expect("link").assembly_id()];
        }
        out
    }

    /// Restore the freshly built world and set MuJoCo's `qpos`/`qvel`.
    pub fn set_state(&mut self, qpos: &[f32; 15], qvel: &[f32; 14]) {
        self.world.clone_from(&self.template);
        let rot = Rotation::from_xyzw(qpos[4], qpos[5], qpos[6], qpos[3]).normalize();
        let w_world = rot * Vector::new(qvel[3], qvel[4], qvel[5]);
        let (mb, _) = self
            .world
            .multibody_joints
            .get_mut(self.root)
            .expect("multibody");
        let mut disp = [0.0f32; 14];
        let mut vel = [0.0f32; 14];
        let r = mb.link(self.link_ids[0]).expect("torso").assembly_id();
        let axis_angle = rot.to_scaled_axis();
        disp[r..r + 3].copy_from_slice(&[qpos[0], qpos[1], qpos[2] - TORSO_HEIGHT]);
        disp[r + 3..r + 6].copy_from_slice(&[axis_angle.x, axis_angle.y, axis_angle.z]);
        vel[r..r + 3].copy_from_slice(&qvel[..3]);
        vel[r + 3..r + 6].copy_from_slice(&[w_world.x, w_world.y, w_world.z]);
        for j in 0..8 {
            let d = mb.link(self.link_ids[j + 1]).expect("link").assembly_id();
            disp[d] = qpos[7 + j];
            vel[d] = qvel[6 + j];
        }
        // The template's coordinates are zero, so this sets them exactly.
        mb.apply_displacements(&disp);
        mb.generalized_velocity_mut().copy_from_slice(&vel);
        mb.forward_kinematics(&self.world.bodies, false);
        mb.update_rigid_bodies(&mut self.world.bodies, true);
        self.x_before = qpos[0];
    }

    fn write_obs(&self, obs: &mut [f32]) {
        let q = self.qpos();
        obs[..13].copy_from_slice(&q[2..]);
        obs[13..].copy_from_slice(&self.qvel());
    }

    /// The motors' torques, equal and opposite on each hinge's child and parent.
    fn apply_torques(&mut self, action: &[f32]) {
        for b in &self.bodies {
            let rb = &mut self.world.bodies[*b];
            rb.reset_forces(false);
            rb.reset_torques(false);
        }
        for (k, a) in action.iter().enumerate() {
            // Actuator k drives MuJoCo joint j: body j + 1, its parent one
            // up the leg (hips hang off the torso).
            let j = ACTUATED_JOINT[k];
            let child = self.bodies[j + 1];
            let parent = if j & 1 == 0 {
                self.bodies[0]
            } else {
                self.bodies[j]
            };
            let axis = *self.world.bodies[child].rotation() * self.axes[j];
            let tau = axis * (self.gears[k] * a.clamp(-1.0, 1.0));
            self.world.bodies[child].add_torque(tau, false);
            self.world.bodies[parent].add_torque(-tau, false);
        }
    }

    /// MuJoCo's soft limit ([`MujocoSoft::motor_integrated`]) as each hinge's
    /// motor for the next pipeline step: on where the limit pushes within
    /// the step, off elsewhere.
    fn set_limit_motors(&mut self, action: &[f32]) {
        let Some((limit, invweight0)) = self.limits else {
            return;
        };
        let h = DT / REPS as f32;
        let (mb, _) = self
            .world
            .multibody_joints
            .get_mut(self.root)
            .expect("multibody");
        for (j, &[lo, hi]) in self.ranges.iter().enumerate() {
            let id = self.link_ids[j + 1];
            let dof = mb.link(id).expect("link").assembly_id();
            let v = mb.generalized_velocity()[dof];
            let joint = &mut mb.link_mut(id).expect("link").joint;
            let q = joint.coords()[3];
            // The free acceleration from this hinge's motor and damping at
            // its qpos0 inertia (gravity and the other joints left out):
            // enough to tell a joint driven out of its limit from one
            // pressed in.
            let k = ACTUATOR_OF_JOINT[j];
            let ctrl = action.get(k).copied().unwrap_or(0.0).clamp(-1.0, 1.0);
            let w = invweight0[j];
            let a_free = w * (self.gears[k] * ctrl - HINGE_DAMPING * v);
            // ant.xml integrates by RK4: the limit followed through the step.
            let motor = limit
                .motor_integrated([q, v], a_free, hi, true, w, h, SOFT_SUBSTEPS)
                .or_else(|| limit.motor_integrated([q, v], a_free, lo, false, w, h, SOFT_SUBSTEPS));
            match motor {
                Some((target, damping)) => {
                    joint
                        .data
                        .set_motor(JointAxis::AngX, 0.0, target, 0.0, damping);
                }
                None => joint.data.motor_axes.remove(JointAxesMask::ANG_X),
            }
        }
    }

    /// Gymnasium's contact cost from the floor's normal impulses on each body.
    fn contact_cost(&self) -> f32 {
        let dt = self.world.params.dt / self.world.params.num_solver_iterations as f32;
        let mut wrench = vec![[0.0f32; 6]; self.bodies.len()];
        for pair in self.world.narrow_phase.contact_pairs_with(self.floor) {
            let (other, sign) = if pair.collider1 == self.floor {
                (pair.collider2, 1.0)
            } else {
                (pair.collider1, -1.0)
            };
            let Some(parent) = self.world.colliders[other].parent() else {
                continue;
            };
            let Some(i) = self.bodies.iter().position(|b| *b == parent) else {
                continue;
            };
            let rb = &self.world.bodies[parent];
            let collider_pose = self.world.colliders[pair.collider1].position();
            for m in pair.manifolds() {
                for p in &m.points {
                    let f = m.data.normal * (sign * p.data.impulse / dt);
                    let at = *collider_pose * p.local_p1;
                    let t = (at - rb.center_of_mass()).cross(f);
                    for (k, x) in [t.x, t.y, t.z, f.x, f.y, f.z].into_iter().enumerate() {
                        wrench[i][k] += x;
                    }
                }
            }
        }
        CONTACT_COST
            * wrench
                .iter()
                .flatten()
                .map(|x| x.clamp(-1.0, 1.0).powi(2))
                .sum::<f32>()
    }

    /// Torso height and finiteness (Gymnasium's `is_healthy`).
    fn healthy(q: &[f32], v: &[f32]) -> bool {
        q.iter().chain(v).all(|x| x.is_finite()) && q[2] >= HEALTHY_Z[0] && q[2] <= HEALTHY_Z[1]
    }
}

impl Env for Ant {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        if let Some(s) = seed {
            self.rng = Rng::new(s);
        }
        let mut qpos = [0.0f32; 15];
        qpos[2] = TORSO_HEIGHT;
        qpos[3] = 1.0;
        for q in qpos.iter_mut() {
            *q += self.rng.uniform_range(-RESET_NOISE, RESET_NOISE) as f32;
        }
        let mut qvel = [0.0f32; 14];
        for v in qvel.iter_mut() {
            *v = (RESET_NOISE * self.rng.normal()) as f32;
        }
        self.set_state(&qpos, &qvel);
        self.steps = 0;
        self.write_obs(obs);
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Step {
        let ctrl_cost: f32 = action.iter().map(|a| a.clamp(-1.0, 1.0).powi(2)).sum();
        for _ in 0..REPS {
            // About each hinge's axis as it is at the start of the step.
            self.apply_torques(action);
            self.set_limit_motors(action);
            match &self.soft_floor {
                Some(hooks) => self.world.step(&mut self.pipeline, hooks),
                None => self.world.step(&mut self.pipeline, &()),
            }
        }
        self.steps += 1;
        let q = self.qpos();
        let v = self.qvel();
        let x_velocity = (q[0] - self.x_before) / DT;
        self.x_before = q[0];
        let healthy = Self::healthy(&q, &v);
        let reward = x_velocity + if healthy { 1.0 } else { 0.0 }
            - CTRL_COST * ctrl_cost
            - self.contact_cost();
        self.write_obs(obs);
        Step {
            reward,
            cost: 0.0,
            terminated: !healthy,
            truncated: healthy && self.steps >= HORIZON,
        }
    }

    fn is_terminal(&self, obs: &[f32]) -> bool {
        let finite = obs.iter().all(|x| x.is_finite());
        !(finite && obs[0] >= HEALTHY_Z[0] && obs[0] <= HEALTHY_Z[1])
    }
    /// Side view (looking along +y): x to the right, z up.
    fn scene(&self) -> Option<Scene> {
        let torso = self.torso_pose();
        let mut s = Scene::side([torso.translation.x, 0.5], 3.0);
        let xz = |p: Vector| [p.x, p.z];
        // Far capsules (larger y) first, so that the near ones cover them.
        let mut caps: Vec<(f32, [f32; 2], [f32; 2], bool)> = self
            .capsules
            .iter()
            .map(|(b, a, e)| {
                let pose = self.world.bodies[self.bodies[*b]].position();
                let (wa, we) = (*pose * *a, *pose * *e);
                (
                    wa.y + we.y - 2.0 * torso.translation.y,
                    xz(wa),
                    xz(we),
                    *b == 0,
                )
            })
            .collect();
        caps.sort_by(|x, y| y.0.total_cmp(&x.0));
        let color = |torso: bool| if torso { Color::BODY_DARK } else { Color::BODY };
        for (_, a, b, t) in caps.iter().filter(|c| c.0 > 0.0) {
            s.capsule(*a, *b, RADIUS, color(*t));
        }
        s.disc(xz(torso.translation), 0.25, Color::BODY_DARK);
        for (_, a, b, t) in caps.iter().filter(|c| c.0 <= 0.0) {
            s.capsule(*a, *b, RADIUS, color(*t));
        }
        Some(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rest(env: &mut Ant, steps: usize) -> [f32; 15] {
        let mut q = [0.0f32; 15];
        q[2] = TORSO_HEIGHT;
        q[3] = 1.0;
        env.set_state(&q, &[0.0; 14]);
        let mut obs = [0.0f32; 27];
        for _ in 0..steps {
            let s = env.step(&[0.0; 8], &mut obs);
            assert!(!s.terminated, "{obs:?}");
        }
        env.qpos()
    }

    #[test]
    fn zero_action_stands_like_mujoco() {
        let mut env = Ant::new(false);
        let mut obs = [0.0f32; 27];
        env.reset(Some(0), &mut obs);
        let q = rest(&mut env, 200);
        eprintln!("ant after 200 zero-action steps: {q:?}");
        // MuJoCo (Ant-v5, no noise): height 0.49, ankles pushed into range
        // (1.17 rad after 6 steps, 0.77 after 200 as its soft friction lets
        // the feet slide out); upright, not moving off. Rapier's rigid
        // friction holds the feet: height 0.62, ankles 1.1-1.22, and its
        // sequential solver lets even a symmetric start drift 0.1 m in the
        // 10 s (MuJoCo's stays put).
        assert!(q[2] > 0.3 && q[2] < 0.7, "{q:?}");
        assert!((q[3] - 1.0).abs() < 0.01, "upright: {q:?}");
        assert!(q[0].abs() < 0.15 && q[1].abs() < 0.15, "{q:?}");
        for ankle in [q[8], -q[10], -q[12], q[14]] {
            assert!(ankle > 0.5 && ankle < 1.25, "{q:?}");
        }
    }

    /// MuJoCo 4.1.0 (Ant-v5, RK4): one step from the initial pose at rest
    /// with zero control, the ankles (which start 0.52 rad outside their
    /// ranges) pushed in at 9.365 rad/s; `dof_invweight0` of the hinges
    /// 0.9826 (hips) and 0.9951 (ankles). Rapier's rigid limits held them.
    #[test]
    fn mujocos_soft_limits_push_the_ankles_in_as_mujoco_does() {
        for (softness, expect) in [
            (AntSoftness::default(), 9.365f32),
            (AntSoftness::rigid(), 0.0),
        ] {
            let mut env = Ant::with_softness(false, softness);
            let mut q = [0.0f32; 15];
            q[2] = TORSO_HEIGHT;
            q[3] = 1.0;
            env.set_state(&q, &[0.0; 14]);
            let mut obs = [0.0f32; 27];
            env.step(&[0.0; 8], &mut obs);
            let v = env.qvel();
            for (j, sign) in [(7, 1.0f32), (9, -1.0), (11, -1.0), (13, 1.0)] {
                let got = sign * v[j];
                if expect > 0.0 {
                    assert!(
                        (got - expect).abs() < 0.1 * expect,
                        "dof {j}: {got} vs {expect}"
                    );
                } else {
                    assert!(got.abs() < 0.5, "rigid, dof {j}: {got}");
                }
            }
        }
        let env = Ant::new(false);
        let (_, w) = env.limits.expect("MuJoCo's limits");
        for (j, &w) in w.iter().enumerate() {
            let mujoco = if j % 2 == 0 { 0.9826 } else { 0.9951 };
            assert!(
                (w - mujoco).abs() < 0.02 * mujoco,
                "hinge {j}: {w} vs {mujoco}"
            );
        }
    }

    #[test]
    fn energy_stays_bounded_and_the_disabled_legs_do_little() {
        for disabled in [false, true] {
            let mut env = Ant::new(disabled);
            let mut obs = [0.0f32; 27];
            env.reset(Some(4), &mut obs);
            let mut rng = Rng::new(5);
            let mut worst = 0.0f32;
            for _ in 0..1000 {
                let a: Vec<f32> = (0..8).map(|_| rng.uniform_f32(-1.0, 1.0)).collect();
                let s = env.step(&a, &mut obs);
                assert!(obs.iter().all(|x| x.is_finite()));
                worst = worst.max(obs[13..].iter().map(|x| x.abs()).fold(0.0, f32::max));
                if s.terminated || s.truncated {
                    env.reset(None, &mut obs);
                }
            }
            // MuJoCo's ant reaches |qvel| of about 17 under random actions.
            assert!(worst < 60.0, "disabled {disabled}: max |qvel| {worst}");
        }
        // Disabled: full torque on leg 4's hip (actuator 0) barely moves it.
        let mut env = Ant::new(true);
        let mut obs = [0.0f32; 27];
        env.reset(Some(1), &mut obs);
        let before = env.qpos()[13];
        for _ in 0..10 {
            env.step(&[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], &mut obs);
        }
        assert!((env.qpos()[13] - before).abs() < 0.1);
    }

    #[test]
    fn quaternion_and_angular_velocity_round_trip() {
        let mut env = Ant::new(false);
        let r = Rotation::from_axis_angle(Vector::new(1.0, 2.0, 0.5).normalize(), 0.4);
        let mut q = [0.0f32; 15];
        q[2] = 0.6;
        q[3..7].copy_from_slice(&[r.w, r.x, r.y, r.z]);
        q[7] = 0.2;
        q[8] = 0.7;
        let mut v = [0.0f32; 14];
        v[3..6].copy_from_slice(&[0.3, -0.2, 0.1]);
        v[6] = 1.5;
        env.set_state(&q, &v);
        let (q2, v2) = (env.qpos(), env.qvel());
        for i in 0..15 {
            assert!((q[i] - q2[i]).abs() < 1e-5, "qpos {i}: {q:?} vs {q2:?}");
        }
        for i in 0..14 {
            assert!((v[i] - v2[i]).abs() < 1e-5, "qvel {i}: {v:?} vs {v2:?}");
        }
    }
}
