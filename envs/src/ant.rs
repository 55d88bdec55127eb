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
//! 0.01 with frame skip 5 (an env step is 0.05 s: [`REPS`] MuJoCo
//! timesteps). One rapier multibody: a 6-DoF free joint from the world to
//! the torso and the eight hinges, with MuJoCo's per-DoF armature and
//! damping; the geoms collide with the floor only.
//!
//! Joint limits and floor contacts are MuJoCo's own constraint problem by
//! default ([`AntSoftness`], [`MujocoContact::pyramid`]): before every
//! pipeline step the ant finds each sphere (the torso, every capsule end)
//! within the pair margin (0.02: ant.xml's geom margins of 0.01, summed) of
//! the floor and each hinge past a stop, makes MuJoCo's rows for them (a
//! contact is the pyramid's four edges n +- mu t, its first tangent the
//! capsule's axis in the plane as MuJoCo's capsule-plane test sets it; a
//! limit one row; the default solref (0.02, 1) and solimp (0.9, 0.95,
//! 0.001) that ant.xml keeps), solves MuJoCo's primal problem over them
//! with the mass matrix, Jacobians and free acceleration assembled from the
//! bodies ([`crate::soft::ConstraintRows`]), and applies the forces; rapier
//! integrates, four pipeline steps per MuJoCo timestep, as RK4 solves
//! MuJoCo's constraints four times a step. At 40 states the ant visits
//! the free and the constrained accelerations are MuJoCo's to 1e-3
//! (`testdata/ant-qacc.txt`); one env step's velocity error relative to
//! MuJoCo's change is 0.076 in contact, 0.061 without, 0.028 in the air
//! (`scripts/compare_mujoco_dynamics.py --env ant --policy ...`), against
//! 0.214, 0.179 and 0.062 for the construction it replaced, which
//! [`AntSoftness`] still offers: the limits as joint motors set before each
//! pipeline step ([`MujocoSoft::motor_integrated`]) and the floor as
//! rapier's contact with MuJoCo's soft-contact velocity as its separation
//! (a solver-contact hook, rigid friction).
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
//! squared clipped contact forces takes each MuJoCo body's floor forces of
//! the last pipeline step with their torque about the ant's centre of mass
//! (MuJoCo's `cfrc_ext`, from its last RK4 stage); the constraint forces
//! hold through a pipeline step (symplectic Euler, 2.5 ms) where MuJoCo
//! integrates RK4 at 0.01 s. AIRL's crippled ant also uses friction 1.5, a
//! different reward and no termination; here it keeps Ant-v5's.

use rapier3d::na::{Cholesky, DMatrix, DVector, Dyn, Matrix3, SMatrix, SVector, Vector3};
use rapier3d::prelude::*;
use saferl_num::rng::Rng;

use crate::scene::{Color, Scene};
use crate::soft::{pyramid_force, ConstraintRows, MujocoContact, MujocoSoft};
use crate::{Env, EnvSpec, Step};

pub const DT: f32 = 0.01 * 5.0;
/// MuJoCo timesteps (0.01 s) per env step; each is
/// [`AntSoftness::substeps`] rapier pipeline steps of one solver iteration,
/// so that the constraint forces, limit motors and contact targets follow
/// every step.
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
    /// Rapier pipeline steps per MuJoCo timestep (0.01 s). MuJoCo's RK4
    /// solves its constraints four times a step; held for a whole step, a
    /// limit's force (the ant's hinges sit at a stop in most states)
    /// overshoots: with [`MujocoContact::pyramid`], one substep left a
    /// one-step velocity error of 0.10 in the air, 2 0.042, 4 0.028, 8
    /// 0.027 (0.062 with the limits as integrated joint motors).
    pub substeps: usize,
}

impl Default for AntSoftness {
    fn default() -> Self {
        AntSoftness {
            limits: Some(MujocoSoft::default()),
            contacts: Some(MujocoContact {
                soft: MujocoSoft::default(),
                margin: CONTACT_MARGIN,
                pyramid: true,
            }),
            substeps: 4,
        }
    }
}

impl AntSoftness {
    /// Rapier's rigid limits and contacts (the ant before MuJoCo's).
    pub fn rigid() -> Self {
        AntSoftness {
            limits: None,
            contacts: None,
            substeps: 1,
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

/// A sphere that touches the floor: the torso, or one end of a capsule.
#[derive(Clone, Copy)]
struct ContactSphere {
    /// Index into [`Ant::bodies`].
    body: usize,
    /// Its centre in the body's frame.
    centre: Vector,
    radius: f32,
    /// A capsule's axis in the body's frame (`None`: the torso's sphere).
    axis: Option<Vector>,
    /// The MuJoCo body of its geom (0 torso, 1-4 the legs' fixed upper
    /// segments, then hip and ankle of legs 1..4), which MuJoCo's
    /// `body_invweight0` and `cfrc_ext` are of.
    mujoco_body: usize,
}

/// MuJoCo's floor contacts (pyramidal cone) and joint limits as its own
/// constraint problem, made and solved by [`Ant`] before every pipeline
/// step ([`Ant::apply_mujoco_constraints`]); rapier's solver never sees them.
struct MujocoConstraints {
    contact: MujocoContact,
    spheres: Vec<ContactSphere>,
    /// MuJoCo's translational `body_invweight0` of each MuJoCo body (the
    /// mean of the diagonal of J M^-1 J' at its centre of mass, qpos0).
    invweight0: [f32; MUJOCO_BODIES],
    /// The floor's forces of the last pipeline step: (MuJoCo body, point,
    /// force), for the contact cost.
    forces: Vec<(usize, Vector, Vector)>,
}

/// The torso, four fixed upper leg segments, four hips, four ankles.
const MUJOCO_BODIES: usize = 13;

/// The ant's degrees of freedom: the free root's six and eight hinges.
const NV: usize = 14;

/// A body's centre-of-mass Jacobian (rows v, omega): fixed-size, so that
/// the mass matrix's small products run unrolled, without allocation or
/// a GEMM kernel's packing (they were a tenth of the ant's step).
type BodyJacobian = SMatrix<f64, 6, NV>;

/// The multibody's smooth dynamics at the current state, as MuJoCo's
/// constraint solver takes them.
struct FreeDynamics {
    /// Each body's centre-of-mass Jacobian.
    jacobians: Vec<BodyJacobian>,
    /// Each body's centre of mass (world).
    coms: Vec<Vector>,
    mass: Cholesky<f64, Dyn>,
    /// M^-1 (applied + passive forces - bias): MuJoCo's `qacc_smooth`.
    qacc: DVector<f64>,
    qvel: DVector<f64>,
}

fn na3(v: Vector) -> Vector3<f64> {
    Vector3::new(v.x as f64, v.y as f64, v.z as f64)
}

/// The row of a point's velocity along `dir` (world), the point `rel` from
/// its body's centre of mass: dir . v + (rel x dir) . omega.
fn point_row(jacobian: &BodyJacobian, rel: Vector, dir: Vector) -> Vec<f64> {
    let w = na3(rel.cross(dir));
    let d = na3(dir);
    (0..NV)
        .map(|k| {
            let c = jacobian.column(k);
            d.x * c[0] + d.y * c[1] + d.z * c[2] + w.x * c[3] + w.y * c[4] + w.z * c[5]
        })
        .collect()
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
    /// With [`MujocoContact::pyramid`]: MuJoCo's floor and limits, solved here.
    mujoco_constraints: Option<MujocoConstraints>,
    /// Rapier pipeline steps per env step.
    reps: usize,
    /// Each body's mass properties in its own frame (from its colliders).
    mprops: Vec<MassProperties>,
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
        let pyramid = softness.contacts.is_some_and(|c| c.pyramid);
        let reps = REPS * softness.substeps;
        let mut world = World {
            params: IntegrationParameters {
                dt: DT / reps as f32,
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
        // The pyramidal floor is not rapier's to solve.
        let robot_filter = if pyramid { Group::NONE } else { Group::GROUP_2 };
        let robot_groups =
            InteractionGroups::new(Group::GROUP_1, robot_filter, InteractionTestMode::And);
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
        let hooks = if softness.contacts.is_some() && !pyramid {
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
        let mut spheres = vec![ContactSphere {
            body: 0,
            centre: Vector::ZERO,
            radius: 0.25,
            axis: None,
            mujoco_body: 0,
        }];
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
            // MuJoCo's bodies leg by leg: the fixed segment, hip, ankle.
            for (k, &(body, a, b)) in capsules[capsules.len() - 3..].iter().enumerate() {
                for centre in [a, b] {
                    spheres.push(ContactSphere {
                        body,
                        centre,
                        radius: RADIUS,
                        axis: Some((b - a).normalize()),
                        mujoco_body: 1 + 3 * leg + k,
                    });
                }
            }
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
        // The links' masses from their colliders now (rapier would fold
        // them in at the first step), so that the Jacobians and mass matrix
        // of MuJoCo's constraint problem hold from the first step of every
        // episode on.
        for b in &bodies {
            world.bodies[*b].recompute_mass_properties_from_colliders(&world.colliders);
        }
        let mprops: Vec<MassProperties> = bodies
            .iter()
            .map(|b| world.bodies[*b].mass_properties().local_mprops)
            .collect();
        let mut invweight0 = [0.0f32; 8];
        {
            let (mb, _) = world.multibody_joints.get_mut(root).expect("multibody");
            mb.forward_kinematics(&world.bodies, true);
            mb.update_rigid_bodies(&mut world.bodies, true);
            assert_eq!(mb.ndofs(), NV);
            mb.damping_mut().fill(0.0);
            mb.armature_mut().fill(0.0);
            for &id in &link_ids[1..] {
                let dof = mb.link(id).expect("link").assembly_id();
                mb.damping_mut()[dof] = HINGE_DAMPING;
                mb.armature_mut()[dof] = HINGE_ARMATURE;
            }
            if softness.limits.is_some() {
                // At qpos0, as MuJoCo's dof_invweight0.
                let diag = mb.dof_inverse_inertia(&world.bodies);
                for (j, &id) in link_ids[1..].iter().enumerate() {
                    invweight0[j] = diag[mb.link(id).expect("link").assembly_id()];
                }
            }
        }
        let inf = f32::INFINITY;
        let name = if disabled { "ant-disabled" } else { "ant" };
        let mut ant = Ant {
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
            soft_floor: softness
                .contacts
                .filter(|c| !c.pyramid)
                .map(|contact| SoftFloor {
                    contact,
                    floor: ground,
                    h: DT / reps as f32,
                }),
            mujoco_constraints: None,
            reps,
            mprops,
            capsules,
            x_before: 0.0,
            steps: 0,
            rng: Rng::new(0),
        };
        if let Some(contact) = softness.contacts.filter(|c| c.pyramid) {
            // MuJoCo's body_invweight0, at qpos0 as built: each MuJoCo
            // body's centre of mass is its geom's centre.
            let free = ant.free_dynamics();
            let mut invweight0 = [0.0f32; MUJOCO_BODIES];
            for s in &spheres {
                let pose = ant.world.bodies[ant.bodies[s.body]].position();
                let centre = match s.mujoco_body {
                    0 => Vector::ZERO,
                    _ => {
                        let (_, a, b) = ant.capsules[s.mujoco_body - 1];
                        0.5 * (a + b)
                    }
                };
                let rel = *pose * centre - free.coms[s.body];
                let j = &free.jacobians[s.body];
                let rows: Vec<f64> = [Vector::X, Vector::Y, Vector::Z]
                    .into_iter()
                    .flat_map(|dir| point_row(j, rel, dir))
                    .collect();
                let jp = DMatrix::from_row_slice(3, NV, &rows);
                let g = &jp * free.mass.solve(&jp.transpose());
                invweight0[s.mujoco_body] = (g.trace() / 3.0) as f32;
            }
            ant.mujoco_constraints = Some(MujocoConstraints {
                contact,
                spheres,
                invweight0,
                forces: Vec::new(),
            });
        }
        ant
    }

    /// [`FreeDynamics`] at the current state. M is assembled from the
    /// bodies' Jacobians (the sum of J' diag(m, m, m, I) J plus the hinges'
    /// armature) as MuJoCo's is; the forces are gravity, the bodies' applied
    /// forces and torques (motors), the hinges' damping and the
    /// velocity-product bias: each body's gyroscopic torque omega x I omega
    /// and its accelerations at zero qacc, propagated down each leg from the
    /// torso (at a hinge: alpha += omega_parent x omega_joint, and the
    /// centripetal omega x (omega x r) of each lever).
    fn free_dynamics(&self) -> FreeDynamics {
        let mb = self.multibody();
        let jacobians: Vec<BodyJacobian> = self
            .link_ids
            .iter()
            .map(|id| {
                let j = mb.body_jacobian(*id);
                BodyJacobian::from_fn(|r, c| if c < j.ncols() { j[(r, c)] as f64 } else { 0.0 })
            })
            .collect();
        let v = mb.generalized_velocity();
        let qvel = SVector::<f64, NV>::from_fn(|i, _| v[i] as f64);
        let mut mass = SMatrix::<f64, NV, NV>::from_diagonal(&SVector::from_fn(|i, _| {
            mb.armature()[i] as f64
        }));
        let mut force = SVector::<f64, NV>::from_fn(|i, _| -(mb.damping()[i] as f64) * qvel[i]);
        let poses: Vec<Pose> = self
            .bodies
            .iter()
            .map(|b| *self.world.bodies[*b].position())
            .collect();
        let coms: Vec<Vector> = poses
            .iter()
            .zip(&self.mprops)
            .map(|(p, m)| *p * m.local_com)
            .collect();
        let omegas: Vec<Vector3<f64>> = jacobians
            .iter()
            .map(|j| j.fixed_rows::<3>(3) * qvel)
            .collect();
        // Linear (centre of mass) and angular accelerations at zero qacc.
        let mut bias = vec![(Vector3::<f64>::zeros(), Vector3::<f64>::zeros()); self.bodies.len()];
        let lever = |w: &Vector3<f64>, alpha: &Vector3<f64>, r: Vector3<f64>| {
            alpha.cross(&r) + w.cross(&w.cross(&r))
        };
        bias[0].0 = lever(
            &omegas[0],
            &Vector3::zeros(),
            na3(coms[0] - poses[0].translation),
        );
        for i in 1..self.bodies.len() {
            // Hips hang off the torso, ankles off their hips.
            let p = if i % 2 == 1 { 0 } else { i - 1 };
            let (a_p, alpha_p) = bias[p];
            let (w_p, w) = (omegas[p], omegas[i]);
            // The hinge sits at the child's origin.
            let joint = poses[i].translation;
            let alpha = alpha_p + w_p.cross(&(w - w_p));
            let a_joint = a_p + lever(&w_p, &alpha_p, na3(joint - coms[p]));
            bias[i] = (a_joint + lever(&w, &alpha, na3(coms[i] - joint)), alpha);
        }
        for i in 0..self.bodies.len() {
            let rb = &self.world.bodies[self.bodies[i]];
            let mp = &self.mprops[i];
            let m = 1.0 / mp.inv_mass as f64;
            let frame = poses[i].rotation * mp.principal_inertia_local_frame;
            let principal = mp
                .inv_principal_inertia
                .map(|x| if x > 0.0 { 1.0 / x } else { 0.0 });
            let inertia = Matrix3::from_columns(
                &[Vector::X, Vector::Y, Vector::Z]
                    .map(|e| na3(frame * (principal * (frame.inverse() * e)))),
            );
            // J' diag(m, m, m, I) J, by its two blocks.
            let (jv, jw) = (
                jacobians[i].fixed_rows::<3>(0),
                jacobians[i].fixed_rows::<3>(3),
            );
            mass += jv.transpose() * jv * m + jw.transpose() * (inertia * jw);
            let (a, alpha) = bias[i];
            let w = omegas[i];
            let gravity = Vector3::new(0.0, 0.0, GRAVITY as f64);
            let linear = na3(rb.user_force()) + m * (gravity - a);
            let angular = na3(rb.user_torque()) - inertia * alpha - w.cross(&(inertia * w));
            force += jv.transpose() * linear + jw.transpose() * angular;
        }
        // Dynamic from here on: the constraint rows are as many as touch.
        let mass = DMatrix::from_column_slice(NV, NV, mass.as_slice())
            .cholesky()
            .expect("the mass matrix is positive definite");
        let qacc = mass.solve(&DVector::from_column_slice(force.as_slice()));
        FreeDynamics {
            jacobians,
            coms,
            mass,
            qacc,
            qvel: DVector::from_column_slice(qvel.as_slice()),
        }
    }

    /// MuJoCo's floor contacts and joint limits for the next pipeline step,
    /// made and solved the way MuJoCo makes and solves them (as
    /// [`crate::planar::PlanarBody`]'s), and applied as forces at the
    /// contact points and torques on the hinges:
    /// 1. each sphere (the torso, a capsule's end) within the margin of the
    ///    plane z = 0 is a contact at the middle of the gap (MuJoCo's
    ///    sphere- and capsule-plane tests); each hinge past a stop a limit;
    /// 2. a contact is MuJoCo's pyramid, n +- mu t for its frame's two
    ///    tangents (a capsule's axis in the plane and the normal's cross
    ///    product with it, as MuJoCo's capsule-plane test sets them), a
    ///    limit one row;
    /// 3. the forces solve MuJoCo's primal problem ([`ConstraintRows`]).
    fn apply_mujoco_constraints(&mut self) {
        // The last step's force buffer, refilled (this runs twenty times an
        // env step).
        let mut forces = match &mut self.mujoco_constraints {
            Some(c) => std::mem::take(&mut c.forces),
            None => return,
        };
        forces.clear();
        let constraints = self.mujoco_constraints.as_ref().expect("matched above");
        let MujocoContact { soft, margin, .. } = constraints.contact;
        // (sphere, contact point, r < 0 inside the margin, first tangent)
        let mut contacts: Vec<(ContactSphere, Vector, f32, Vector)> = Vec::new();
        for s in &constraints.spheres {
            let pose = self.world.bodies[self.bodies[s.body]].position();
            let centre = *pose * s.centre;
            let dist = centre.z - s.radius;
            if dist < margin {
                // MuJoCo's frame: a capsule's first tangent is its axis in
                // the plane; otherwise (a sphere, an upright capsule)
                // mju_makeFrame's y for the normal z.
                let tangent = s
                    .axis
                    .map(|a| pose.rotation * a)
                    .map(|a| Vector::new(a.x, a.y, 0.0))
                    .filter(|a| a.length() > 1e-6)
                    .map_or(Vector::Y, |a| a.normalize());
                let at = Vector::new(centre.x, centre.y, 0.5 * dist);
                contacts.push((*s, at, dist - margin, tangent));
            }
        }
        // (hinge, rapier dof, +1 at the lower stop / -1 at the upper, r < 0)
        let mut limits: Vec<(usize, usize, f64, f32)> = Vec::new();
        if self.limits.is_some() {
            let mb = self.multibody();
            for (j, &[lo, hi]) in self.ranges.iter().enumerate() {
                let link = mb.link(self.link_ids[j + 1]).expect("link");
                let q = link.joint().coords()[3];
                if q < lo {
                    limits.push((j, link.assembly_id(), 1.0, q - lo));
                } else if q > hi {
                    limits.push((j, link.assembly_id(), -1.0, hi - q));
                }
            }
        }
        if !contacts.is_empty() || !limits.is_empty() {
            let free = self.free_dynamics();
            let n = free.qvel.len();
            let mut rows = ConstraintRows::new(&free.qvel, &free.qacc);
            let (normal, mu) = (Vector::Z, 1.0);
            for (s, at, r, t1) in &contacts {
                let t2 = normal.cross(*t1);
                let j = &free.jacobians[s.body];
                let rel = *at - free.coms[s.body];
                let [nr, t1r, t2r] = [normal, *t1, t2].map(|dir| point_row(j, rel, dir));
                let w = constraints.invweight0[s.mujoco_body];
                rows.push_pyramid(&nr, [&t1r, &t2r], mu, *r, w, &soft);
            }
            if let Some((limit, dof_invweight0)) = &self.limits {
                for &(j, dof, sign, r) in &limits {
                    let regulariser = limit.regulariser(-r, dof_invweight0[j]);
                    let row = (0..n).map(|k| if k == dof { sign } else { 0.0 });
                    rows.push(row, r, limit, regulariser);
                }
            }
            let f = rows.solve(&free.mass);
            for (k, (s, at, _, t1)) in contacts.iter().enumerate() {
                let [fn_, f1, f2] = pyramid_force(&f.as_slice()[4 * k..], mu);
                let t2 = normal.cross(*t1);
                let force = normal * fn_ as f32 + *t1 * f1 as f32 + t2 * f2 as f32;
                self.world.bodies[self.bodies[s.body]].add_force_at_point(force, *at, false);
                forces.push((s.mujoco_body, *at, force));
            }
            for (k, &(j, _, sign, _)) in limits.iter().enumerate() {
                let tau = (sign * f[4 * contacts.len() + k]) as f32;
                let (child, parent) = self.hinge_bodies(j);
                let axis = *self.world.bodies[child].rotation() * self.axes[j];
                self.world.bodies[child].add_torque(axis * tau, false);
                self.world.bodies[parent].add_torque(-axis * tau, false);
            }
        }
        if let Some(c) = &mut self.mujoco_constraints {
            c.forces = forces;
        }
    }

    /// The ant's one multibody (the free root and the eight hinges).
    fn multibody(&self) -> &Multibody {
        self.world
            .multibody_joints
            .get(self.root)
            .expect("multibody")
            .0
    }

    /// The child and parent body of MuJoCo joint `j` (hips hang off the
    /// torso, ankles off their hips).
    fn hinge_bodies(&self, j: usize) -> (RigidBodyHandle, RigidBodyHandle) {
        let parent = if j & 1 == 0 {
            self.bodies[0]
        } else {
            self.bodies[j]
        };
        (self.bodies[j + 1], parent)
    }

    fn torso_pose(&self) -> Pose {
        *self.world.bodies[self.bodies[0]].position()
    }

    /// MuJoCo's `qpos`: x y z, quaternion (w x y z), eight hinge angles.
    pub fn qpos(&self) -> [f32; 15] {
        let p = self.torso_pose();
        let mb = self.multibody();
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
        let mb = self.multibody();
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
            let (child, parent) = self.hinge_bodies(j);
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
        let h = DT / self.reps as f32;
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

    /// Gymnasium's contact cost, 5e-4 |clip(cfrc_ext, -1, 1)|^2.
    fn contact_cost(&self) -> f32 {
        let Some(constraints) = &self.mujoco_constraints else {
            return self.rapier_contact_cost();
        };
        // MuJoCo's cfrc_ext: each body's contact wrench (torque about the
        // ant's centre of mass, force) from the last solve.
        let (mut total, mut com) = (0.0f32, Vector::ZERO);
        for (b, m) in self.bodies.iter().zip(&self.mprops) {
            let mass = 1.0 / m.inv_mass;
            com += mass * (*self.world.bodies[*b].position() * m.local_com);
            total += mass;
        }
        com /= total;
        let mut wrench = [[0.0f32; 6]; MUJOCO_BODIES];
        for (b, at, f) in &constraints.forces {
            let t = (*at - com).cross(*f);
            for (k, x) in [t.x, t.y, t.z, f.x, f.y, f.z].into_iter().enumerate() {
                wrench[*b][k] += x;
            }
        }
        CONTACT_COST
            * wrench
                .iter()
                .flatten()
                .map(|x| x.clamp(-1.0, 1.0).powi(2))
                .sum::<f32>()
    }

    /// The contact cost from the floor's normal impulses on each body, when
    /// rapier solves the floor (friction left out).
    fn rapier_contact_cost(&self) -> f32 {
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
        for _ in 0..self.reps {
            // About each hinge's axis as it is at the start of the step.
            self.apply_torques(action);
            if self.mujoco_constraints.is_some() {
                self.apply_mujoco_constraints();
            } else {
                self.set_limit_motors(action);
            }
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
    fn control_dt(&self) -> Option<f32> {
        Some(DT)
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
        // MuJoCo 4.2.0 (Ant-v5, no noise): height 0.493, ankles pushed into
        // range and then 0.768 rad as its soft friction lets the feet slide
        // out; upright, not moving off. With MuJoCo's constraint problem:
        // 0.523 and 0.846, the feet creeping out less far, no drift. (With
        // rapier's rigid friction: 0.62, ankles 1.1-1.22, and a symmetric
        // start drifting 0.1 m in the 10 s.)
        assert!(q[2] > 0.45 && q[2] < 0.6, "{q:?}");
        assert!((q[3] - 1.0).abs() < 0.01, "upright: {q:?}");
        assert!(q[0].abs() < 0.01 && q[1].abs() < 0.01, "{q:?}");
        for ankle in [q[8], -q[10], -q[12], q[14]] {
            assert!(ankle > 0.7 && ankle < 0.95, "{q:?}");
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

    /// A fixture's lines (`#` comments skipped) as their '|'-separated parts.
    fn fixture(text: &str) -> Vec<Vec<Vec<f32>>> {
        text.lines()
            .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
            .map(|l| {
                l.split('|')
                    .map(|p| {
                        p.split_whitespace()
                            .map(|x| x.parse::<f32>().expect("number"))
                            .collect()
                    })
                    .collect()
            })
            .collect()
    }

    fn set_mujoco_state(env: &mut Ant, state: &[f32]) {
        env.set_state(
            state[..15].try_into().expect("qpos"),
            state[15..29].try_into().expect("qvel"),
        );
    }

    /// Generalized accelerations in MuJoCo's coordinates (the torso's
    /// angular acceleration in its own frame).
    fn mujoco_qacc(env: &Ant, qacc: &DVector<f64>) -> Vec<f64> {
        let mb = env.multibody();
        let r = mb.link(env.link_ids[0]).expect("torso").assembly_id();
        let alpha = env.torso_pose().rotation.inverse()
            * Vector::new(qacc[r + 3] as f32, qacc[r + 4] as f32, qacc[r + 5] as f32);
        let mut out = vec![qacc[r], qacc[r + 1], qacc[r + 2]];
        out.extend([alpha.x as f64, alpha.y as f64, alpha.z as f64]);
        for j in 0..8 {
            out.push(qacc[mb.link(env.link_ids[j + 1]).expect("link").assembly_id()]);
        }
        out
    }

    /// MuJoCo's Ant-v5 at 40 states it visits (20 with a floor contact):
    /// the free acceleration (`qacc_smooth`: mass matrix, gravity, motors,
    /// damping, Coriolis and gyroscopic terms) to 1e-3, and the
    /// acceleration under the constraint forces (`qacc`: every limit and
    /// floor contact, the pyramid's edges solved by projected Gauss-Seidel
    /// where MuJoCo runs Newton) to 1e-3 of MuJoCo's change, both before
    /// any integration. With the floor's tangents world y and -x instead of
    /// MuJoCo's capsule-aligned frame, the second was off by 2 %.
    #[test]
    fn the_ants_accelerations_are_mujocos() {
        let rows = fixture(include_str!("../testdata/ant-qacc.txt"));
        assert_eq!(rows.len(), 40);
        let mut env = Ant::new(false);
        let (mut err, mut scale) = (0.0f64, 0.0f64);
        for row in &rows {
            set_mujoco_state(&mut env, &row[0]);
            env.apply_torques(&row[1]);
            let smooth = mujoco_qacc(&env, &env.free_dynamics().qacc);
            for (got, want) in smooth.iter().zip(&row[2]) {
                let want = *want as f64;
                assert!(
                    (got - want).abs() < 1e-3 * (1.0 + want.abs()),
                    "{smooth:?} vs {:?}",
                    row[2]
                );
            }
            env.apply_mujoco_constraints();
            let total = mujoco_qacc(&env, &env.free_dynamics().qacc);
            for ((got, want), free) in total.iter().zip(&row[3]).zip(&row[2]) {
                err += (got - *want as f64).powi(2);
                scale += (*want as f64 - *free as f64).powi(2);
            }
        }
        let relative = (err / scale).sqrt();
        assert!(
            relative < 1e-3,
            "constraint accelerations off by {relative}"
        );
    }

    /// MuJoCo's regulariser scale, `body_invweight0` (translation) of
    /// Ant-v5's torso and of each leg's fixed segment, hip and ankle
    /// (MuJoCo 4.2.0).
    #[test]
    fn the_pyramidal_floor_knows_mujocos_body_invweight0() {
        let env = Ant::new(false);
        let got = env.mujoco_constraints.as_ref().expect("floor").invweight0;
        let leg = [1.180472f32, 1.808776, 3.984413];
        for (b, w) in got.iter().enumerate() {
            let want = if b == 0 { 1.101437 } else { leg[(b - 1) % 3] };
            assert!((w - want).abs() < 1e-3 * want, "{got:?}");
        }
    }

    /// One env step from 20 states that MuJoCo's Ant-v5 visits with a floor
    /// contact (`testdata/ant-contact-onestep.txt`): the velocity error
    /// relative to MuJoCo's own change, per DoF over the states. MuJoCo's
    /// constraint problem solved here, four pipeline steps a timestep,
    /// keeps it near a tenth on average; rapier's contact with MuJoCo's
    /// separation and the limits as joint motors (the ant before) were
    /// twice as far off.
    #[test]
    fn the_pyramidal_floor_steps_as_mujoco_does_in_contact() {
        let rows = fixture(include_str!("../testdata/ant-contact-onestep.txt"));
        assert_eq!(rows.len(), 20);
        let mean_error = |softness: AntSoftness| {
            let mut env = Ant::with_softness(false, softness);
            let (mut err, mut change) = ([0.0f32; 14], [0.0f32; 14]);
            let mut obs = [0.0f32; 27];
            for row in &rows {
                set_mujoco_state(&mut env, &row[0]);
                env.step(&row[1], &mut obs);
                let v = env.qvel();
                for i in 0..14 {
                    err[i] += (v[i] - row[2][15 + i]).powi(2);
                    change[i] += (row[2][15 + i] - row[0][15 + i]).powi(2);
                }
            }
            (0..14).map(|i| (err[i] / change[i]).sqrt()).sum::<f32>() / 14.0
        };
        let now = mean_error(AntSoftness::default());
        let mut before = AntSoftness::default();
        before.contacts = before.contacts.map(|c| MujocoContact {
            pyramid: false,
            ..c
        });
        before.substeps = 1;
        let before = mean_error(before);
        eprintln!("relative one-step velocity error: {now} now, {before} before");
        assert!(now < 0.12 && before > 1.5 * now, "{now} vs {before}");
    }
}
