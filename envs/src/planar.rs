//! Planar articulated bodies the way MuJoCo's half-cheetah, hopper and
//! walker2d are built, on one rapier2d multibody (reduced coordinates).
//!
//! A [`Model`] is the MJCF, transcribed: bodies with their positions in the
//! parent frame, hinges with MuJoCo's range, damping, stiffness, armature and
//! gear, and capsule geoms. [`PlanarBody`] simulates it:
//! - the root is MuJoCo's `rootx`/`rootz`/`rooty` triple as one 3-DoF rapier
//!   joint from the world to the torso, so the generalized coordinates and
//!   velocities are exactly MuJoCo's `qpos`/`qvel` (up to the sign of the
//!   angles: MuJoCo's x-z plane is rapier's x-y plane, and a rotation about
//!   MuJoCo's +y is a rotation about rapier's -z);
//! - masses and inertias come from the geoms as MuJoCo's `inertiafromgeom`
//!   computes them (scaled to `settotalmass` where the model sets it);
//! - hinge damping and armature are rapier's per-DoF multibody damping and
//!   armature; motors are generalized torques `gear * clip(ctrl, -1, 1)`;
//!   joint springs (rest angle 0) are generalized torques `-stiffness * q`
//!   from the angle at the start of each pipeline step, explicit as MuJoCo's
//!   passive forces are (rapier's own joint spring is implicit, which held the
//!   half-cheetah's joints 12-16 % short of MuJoCo's one-step response);
//! - geoms collide with the floor only (MuJoCo's `contype`/`conaffinity`
//!   leave these models without self-collision, hopper's non-adjacent links
//!   aside), with MuJoCo's pair friction, the larger of the two geoms';
//! - with [`MujocoContact::pyramid`] (the hopper and walker2d) the floor
//!   contacts and joint limits are MuJoCo's constraint problem itself, made
//!   and solved here before every pipeline step and applied as forces;
//!   otherwise rapier's contact with MuJoCo's soft normal (a contact hook)
//!   and joint motors for the limits.
//!
//! Reset restores a snapshot of the freshly built world and sets the
//! coordinates, so a seed determines the trajectory bit for bit.

use rapier2d::na::{Cholesky, DMatrix, DVector, Dyn, Matrix3, Vector3};
use rapier2d::prelude::*;

use crate::mjcf::Planar;
use crate::scene::{Color, Scene};
use crate::sim2d::World;
use crate::soft::{pyramid_force, ConstraintRows};
pub use crate::soft::{MujocoContact, MujocoSoft};

/// A capsule geom in its body's frame, in MuJoCo's (x, z) coordinates.
#[derive(Clone, Copy, Debug)]
pub struct Capsule {
    pub from: [f64; 2],
    pub to: [f64; 2],
    pub radius: f64,
    /// Friction against the floor (MuJoCo takes the pair's larger value).
    pub friction: f32,
}

impl Capsule {
    /// MuJoCo's `fromto`.
    pub fn fromto(from: [f64; 2], to: [f64; 2], radius: f64, friction: f32) -> Self {
        Capsule {
            from,
            to,
            radius,
            friction,
        }
    }

    /// MuJoCo's `pos` + `size="radius half_length"` rotated by `angle` about
    /// +y (`axisangle="0 1 0 angle"`): the capsule's axis is the rotated z.
    pub fn centred(
        pos: [f64; 2],
        angle: f64,
        half_length: f64,
        radius: f64,
        friction: f32,
    ) -> Self {
        let d = [half_length * angle.sin(), half_length * angle.cos()];
        Capsule {
            from: [pos[0] - d[0], pos[1] - d[1]],
            to: [pos[0] + d[0], pos[1] + d[1]],
            radius,
            friction,
        }
    }
}

/// A hinge about MuJoCo's y axis with its actuator.
#[derive(Clone, Copy, Debug)]
pub struct Hinge {
    /// Joint position in the child body's frame.
    pub pos: [f64; 2],
    /// +1 for `axis="0 1 0"`, -1 for `axis="0 -1 0"`.
    pub axis_y: f64,
    /// Range in radians, in MuJoCo's sign convention for this axis.
    pub range: [f64; 2],
    pub damping: f64,
    pub stiffness: f64,
    pub armature: f64,
    /// Motor gear (0: unactuated).
    pub gear: f64,
}

/// A body below the torso.
#[derive(Clone, Debug)]
pub struct Link {
    pub name: &'static str,
    /// 0 for the torso, `i + 1` for `links[i]`.
    pub parent: usize,
    /// Body position in the parent's frame.
    pub pos: [f64; 2],
    pub hinge: Hinge,
    pub geoms: Vec<Capsule>,
}

/// A planar MJCF model.
#[derive(Clone, Debug)]
pub struct Model {
    /// Height of the torso body at `qpos0`.
    pub torso_height: f64,
    /// `ref` of `rootz`: `qpos[1]` is this plus the torso's height change.
    pub rootz_ref: f64,
    pub torso: Vec<Capsule>,
    pub links: Vec<Link>,
    pub density: f64,
    /// MuJoCo's `settotalmass`: masses and inertias scaled to this total.
    pub total_mass: Option<f64>,
    /// One environment step: MuJoCo's timestep times the frame skip.
    pub dt: f32,
    /// Rapier pipeline steps per environment step (collision detection runs
    /// once per pipeline step).
    pub reps: usize,
    /// Solver substeps per pipeline step.
    pub substeps: usize,
    /// Compliance of the floor contacts and of the joint limits, as rapier's
    /// spring coefficients (natural frequency in Hz, damping ratio): MuJoCo's
    /// contacts and limits are soft constraints (`solref`/`solimp`), rapier's
    /// are nearly rigid by default.
    pub softness: Softness,
}

/// Spring coefficients (natural frequency Hz, damping ratio) of the two kinds
/// of constraint MuJoCo makes soft; see [`Model::softness`]. `None` keeps
/// rapier's defaults for that kind.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Softness {
    pub contact: Option<[f32; 2]>,
    pub limit: Option<[f32; 2]>,
    /// Joint limits as MuJoCo solves them (overrides `limit`): see
    /// [`MujocoSoft`].
    pub mujoco_limit: Option<MujocoSoft>,
    /// Floor contacts' normal response as MuJoCo's soft contact (overrides
    /// `contact`): see [`MujocoSoft::contact_dist`].
    pub mujoco_contact: Option<MujocoContact>,
}

/// [`MujocoSoft::contact_dist`] on every floor contact of the robot's
/// geoms, before each pipeline step's solve (without
/// [`MujocoContact::pyramid`]).
struct SoftFloor {
    contact: MujocoContact,
    floor: RigidBodyHandle,
    /// The pipeline step.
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
            // The floor is the plane y = 0, its normal +y.
            let vn = body.velocity_at_point(point).y;
            // MuJoCo counts the distance from the margin. The free
            // acceleration is taken as gravity's: MuJoCo weighs it by 1 - d
            // (0.05-0.2), and the previous pipeline step's free acceleration
            // in its place changed the hopper's one-step error by under 1 %.
            c.dist = soft.contact_dist(c.dist - margin, vn, GRAVITY, self.h);
        }
    }
}

/// MuJoCo's floor contacts with its pyramidal cone ([`MujocoContact::pyramid`])
/// and, with `Softness::mujoco_limit`, its joint limits: found, solved and
/// applied by [`PlanarBody`] itself before each pipeline step
/// ([`PlanarBody::apply_mujoco_constraints`]); rapier's solver never sees them.
struct MujocoConstraints {
    contact: MujocoContact,
    /// MuJoCo's translational `body_invweight0` of each body (the mean of
    /// the diagonal of J M^-1 J^T over MuJoCo's three axes at qpos0, the
    /// lateral one 0 in a planar model), which scales the regulariser.
    invweight0: Vec<f32>,
}

/// The multibody's smooth dynamics at the current state, as MuJoCo's
/// constraint solver takes them.
struct FreeDynamics {
    /// Each body's centre-of-mass Jacobian (rows vx, vy, omega; 3 x nv).
    jacobians: Vec<DMatrix<f64>>,
    mass: Cholesky<f64, Dyn>,
    /// M^-1 (applied + passive forces - bias): MuJoCo's `qacc_smooth`.
    qacc: DVector<f64>,
    qvel: DVector<f64>,
}

impl Softness {
    /// Parse `"hz,zeta"` (as the `dynamics` example's overrides take it).
    pub fn parse_pair(text: &str) -> Result<[f32; 2], String> {
        let parts: Vec<&str> = text.split(',').map(str::trim).collect();
        match parts.as_slice() {
            [f, z] => match (f.parse::<f32>(), z.parse::<f32>()) {
                (Ok(f), Ok(z)) if f > 0.0 && z >= 0.0 => Ok([f, z]),
                _ => Err(format!(
                    "{text:?}: want a positive frequency (Hz) and a damping ratio >= 0"
                )),
            },
            _ => Err(format!("{text:?}: want \"hz,zeta\"")),
        }
    }
}

const GRAVITY: f32 = -9.81;

/// Floor and robot collision groups: robot geoms touch the floor only.
const ROBOT: Group = Group::GROUP_1;
const FLOOR: Group = Group::GROUP_2;

/// A [`Model`] simulated in rapier2d.
pub struct PlanarBody {
    world: World,
    template: World,
    pipeline: PhysicsPipeline,
    root: MultibodyJointHandle,
    reps: usize,
    /// Torso first, then the links in model order.
    bodies: Vec<RigidBodyHandle>,
    /// The multibody link id of each body.
    link_ids: Vec<usize>,
    parents: Vec<usize>,
    /// rapier angle = `signs[i] * MuJoCo angle` for hinge i.
    signs: Vec<f32>,
    gears: Vec<f32>,
    /// Joint spring stiffness per hinge (0: none).
    stiffness: Vec<f32>,
    rootz_ref: f32,
    /// Every geom with the index of its body, for rendering.
    geoms: Vec<(usize, Capsule)>,
    mujoco_limit: Option<MujocoSoft>,
    /// Each hinge's range in rapier's angle.
    ranges: Vec<[f32; 2]>,
    /// diag(M^-1) of each hinge at qpos0 (with `mujoco_limit` only).
    invweight0: Vec<f32>,
    damping: Vec<f32>,
    /// The solver's step (a motor's target holds for one pipeline step).
    pipeline_dt: f32,
    /// With `Softness::mujoco_contact`: MuJoCo's soft floor.
    soft_floor: Option<SoftFloor>,
    /// With [`MujocoContact::pyramid`]: MuJoCo's floor and limits, solved here.
    mujoco_constraints: Option<MujocoConstraints>,
    /// Mass and rotational inertia (about the centre of mass) of each body.
    masses: Vec<[f32; 2]>,
    /// Each hinge's position in its child's frame.
    hinge_anchors: Vec<Vector>,
}

fn v(p: [f64; 2]) -> Vector {
    Vector::new(p[0] as f32, p[1] as f32)
}

impl PlanarBody {
    pub fn new(model: &Model) -> Self {
        let mut world = World::new(
            Vector::new(0.0, GRAVITY),
            model.dt / model.reps as f32,
            model.substeps,
        );
        if let Some([f, z]) = model.softness.contact {
            // The robot touches only the fixed floor, so rapier applies the
            // static coefficients; the dynamic ones match them in case a
            // model ever adds another body.
            world.params.static_contact_softness = SpringCoefficients::new(f, z);
            world.params.contact_softness = SpringCoefficients::new(f, z);
        }
        let floor = world.insert(RigidBodyBuilder::fixed());
        world.attach(
            ColliderBuilder::new(SharedShape::halfspace(Vector::Y))
                .friction(0.0)
                .friction_combine_rule(CoefficientCombineRule::Max)
                .collision_groups(InteractionGroups::new(
                    FLOOR,
                    ROBOT,
                    InteractionTestMode::And,
                )),
            floor,
        );

        // Mass properties per body, MuJoCo-style, then the settotalmass scale.
        let mass_of = |geoms: &[Capsule]| {
            geoms.iter().fold(Planar::default(), |p, g| {
                p.capsule(g.from, g.to, g.radius, model.density)
            })
        };
        let mut props: Vec<Planar> = std::iter::once(mass_of(&model.torso))
            .chain(model.links.iter().map(|l| mass_of(&l.geoms)))
            .collect();
        if let Some(total) = model.total_mass {
            let scale = total / props.iter().map(|p| p.mass).sum::<f64>();
            for p in &mut props {
                p.mass *= scale;
                p.inertia *= scale;
            }
        }
        // World positions of the body frames at qpos0 (no body is rotated).
        let mut origins = vec![[0.0, model.torso_height]];
        for l in &model.links {
            let p = origins[l.parent];
            origins.push([p[0] + l.pos[0], p[1] + l.pos[1]]);
        }

        let all_geoms: Vec<(usize, Capsule)> = std::iter::once(&model.torso)
            .chain(model.links.iter().map(|l| &l.geoms))
            .enumerate()
            .flat_map(|(i, gs)| gs.iter().map(move |g| (i, *g)))
            .collect();
        let pyramid = model.softness.mujoco_contact.is_some_and(|c| c.pyramid);
        let hooked = model.softness.mujoco_contact.is_some() && !pyramid;
        let mut bodies = Vec::new();
        for (i, p) in props.iter().enumerate() {
            let body = world.insert(
                RigidBodyBuilder::dynamic()
                    .translation(v(origins[i]))
                    .can_sleep(false)
                    .allow_fast_rotation(true)
                    .additional_mass_properties(MassProperties::new(
                        v(p.com),
                        p.mass as f32,
                        p.inertia as f32,
                    )),
            );
            for (_, g) in all_geoms.iter().filter(|(b, _)| *b == i) {
                world.attach(
                    ColliderBuilder::capsule_from_endpoints(v(g.from), v(g.to), g.radius as f32)
                        .density(0.0)
                        .friction(g.friction)
                        .friction_combine_rule(CoefficientCombineRule::Max)
                        .restitution(0.0)
                        .active_hooks(if hooked {
                            ActiveHooks::MODIFY_SOLVER_CONTACTS
                        } else {
                            ActiveHooks::empty()
                        })
                        // The pyramidal floor is not rapier's to solve.
                        .collision_groups(InteractionGroups::new(
                            ROBOT,
                            if pyramid { Group::NONE } else { FLOOR },
                            InteractionTestMode::And,
                        )),
                    body,
                );
            }
            bodies.push(body);
        }

        // rootx, rootz, rooty: one joint with all three planar DoFs free.
        let root = world
            .multibody_joints
            .insert(
                floor,
                bodies[0],
                GenericJointBuilder::new(JointAxesMask::empty())
                    .local_anchor1(v(origins[0]))
                    .local_anchor2(Vector::ZERO),
                true,
            )
            .expect("root joint");
        let mut signs = Vec::new();
        let mut gears = Vec::new();
        let mut ranges = Vec::new();
        for (i, l) in model.links.iter().enumerate() {
            let h = &l.hinge;
            // Rotation about MuJoCo's +y is rotation about rapier's -z.
            let sign = -h.axis_y as f32;
            let (a, b) = (sign * h.range[0] as f32, sign * h.range[1] as f32);
            let parent_origin = origins[l.parent];
            let anchor = [
                origins[i + 1][0] + h.pos[0] - parent_origin[0],
                origins[i + 1][1] + h.pos[1] - parent_origin[1],
            ];
            let mut hinge = RevoluteJointBuilder::new()
                .local_anchor1(v(anchor))
                .local_anchor2(v(h.pos));
            ranges.push([a.min(b), a.max(b)]);
            if model.softness.mujoco_limit.is_some() {
                // The limit is the motor that `step` sets.
                hinge = hinge.motor_model(MotorModel::ForceBased);
            } else {
                hinge = hinge.limits([a.min(b), a.max(b)]);
            }
            if let Some([f, z]) = model.softness.limit {
                // A multibody hinge has no locked DoF: this softens its limits only.
                hinge = hinge.softness(SpringCoefficients::new(f, z));
            }
            world
                .multibody_joints
                .insert(bodies[l.parent], bodies[i + 1], hinge, true)
                .expect("hinge");
            signs.push(sign);
            gears.push(h.gear as f32);
        }

        let link_ids: Vec<usize> = bodies
            .iter()
            .map(|b| world.multibody_joints.rigid_body_link(*b).expect("link").id)
            .collect();
        let mut invweight0 = Vec::new();
        {
            let (mb, _) = world.multibody_joints.get_mut(root).expect("multibody");
            // The multibody assumes a free root until it sees the fixed floor.
            mb.forward_kinematics(&world.bodies, true);
            assert_eq!(mb.ndofs(), 3 + model.links.len());
            mb.damping_mut().fill(0.0);
            mb.armature_mut().fill(0.0);
            for (i, l) in model.links.iter().enumerate() {
                let link = mb.link(link_ids[i + 1]).expect("link");
                let dof = link.assembly_id();
                mb.damping_mut()[dof] = l.hinge.damping as f32;
                mb.armature_mut()[dof] = l.hinge.armature as f32;
            }
            if model.softness.mujoco_limit.is_some() {
                // At qpos0 (every coordinate 0), as MuJoCo's dof_invweight0;
                // the links' masses come from their colliders, which rapier
                // otherwise folds in at the first step (a scratch copy keeps
                // the world as built).
                let mut scratch = world.bodies.clone();
                for b in &bodies {
                    scratch[*b].recompute_mass_properties_from_colliders(&world.colliders);
                }
                let diag = mb.dof_inverse_inertia(&scratch);
                for i in 0..model.links.len() {
                    let dof = mb.link(link_ids[i + 1]).expect("link").assembly_id();
                    invweight0.push(diag[dof]);
                }
            }
        }

        let mut body = PlanarBody {
            template: world.clone(),
            world,
            pipeline: PhysicsPipeline::new(),
            root,
            reps: model.reps,
            bodies,
            link_ids,
            parents: model.links.iter().map(|l| l.parent).collect(),
            signs,
            gears,
            stiffness: model
                .links
                .iter()
                .map(|l| l.hinge.stiffness as f32)
                .collect(),
            rootz_ref: model.rootz_ref as f32,
            geoms: all_geoms,
            mujoco_limit: model.softness.mujoco_limit,
            ranges,
            invweight0,
            damping: model.links.iter().map(|l| l.hinge.damping as f32).collect(),
            pipeline_dt: model.dt / (model.reps * model.substeps) as f32,
            soft_floor: model
                .softness
                .mujoco_contact
                .filter(|c| !c.pyramid)
                .map(|contact| SoftFloor {
                    contact,
                    floor,
                    h: model.dt / model.reps as f32,
                }),
            mujoco_constraints: None,
            masses: props
                .iter()
                .map(|p| [p.mass as f32, p.inertia as f32])
                .collect(),
            hinge_anchors: model.links.iter().map(|l| v(l.hinge.pos)).collect(),
        };
        if let Some(contact) = model.softness.mujoco_contact.filter(|c| c.pyramid) {
            // MuJoCo's body_invweight0, at qpos0 as built.
            let free = body.free_dynamics();
            let invweight0 = free
                .jacobians
                .iter()
                .map(|j| {
                    let g = j * free.mass.solve(&j.transpose());
                    ((g[(0, 0)] + g[(1, 1)]) / 3.0) as f32
                })
                .collect();
            body.mujoco_constraints = Some(MujocoConstraints {
                contact,
                invweight0,
            });
        }
        body
    }

    /// [`FreeDynamics`] at the current state. M is assembled from the
    /// bodies' Jacobians (the sum of J^T diag(m, m, I) J plus the hinges'
    /// armature) as MuJoCo's is; the forces are gravity, the bodies' applied
    /// forces and torques (motors, joint springs), the hinges' damping and
    /// the velocity-product (Coriolis and centrifugal) bias, which in the
    /// plane is each body's centre-of-mass acceleration at zero qacc:
    /// -omega^2 r along the chain from the root.
    fn free_dynamics(&self) -> FreeDynamics {
        let (mb, _) = self
            .world
            .multibody_joints
            .get(self.root)
            .expect("multibody");
        let n = mb.ndofs();
        let jacobians: Vec<DMatrix<f64>> = self
            .link_ids
            .iter()
            .map(|id| {
                mb.body_jacobian(*id)
                    .clone()
                    .cast::<f64>()
                    .resize(3, n, 0.0)
            })
            .collect();
        let qvel: DVector<f64> = mb.generalized_velocity().clone_owned().cast::<f64>();
        let mut mass = DMatrix::<f64>::from_diagonal(&mb.armature().clone().cast::<f64>());
        let mut force = DVector::<f64>::from_fn(n, |i, _| -(mb.damping()[i] as f64) * qvel[i]);
        let body = |i: usize| &self.world.bodies[self.bodies[i]];
        let d64 = |p: Vector| [p.x as f64, p.y as f64];
        // Centre-of-mass accelerations at zero qacc, root first (a parent
        // precedes its children).
        let mut bias = vec![[0.0f64; 2]; self.bodies.len()];
        let centripetal = |rb: &RigidBody, from: [f64; 2], to: [f64; 2]| {
            let w2 = (rb.angvel() as f64).powi(2);
            [-w2 * (to[0] - from[0]), -w2 * (to[1] - from[1])]
        };
        let torso = body(0);
        bias[0] = centripetal(torso, d64(torso.translation()), d64(torso.center_of_mass()));
        for (i, &p) in self.parents.iter().enumerate() {
            let (parent, child) = (body(p), body(i + 1));
            let joint = d64(child.position() * self.hinge_anchors[i]);
            let a = centripetal(parent, d64(parent.center_of_mass()), joint);
            let b = centripetal(child, joint, d64(child.center_of_mass()));
            bias[i + 1] = [bias[p][0] + a[0] + b[0], bias[p][1] + a[1] + b[1]];
        }
        for (i, (j, [m, inertia])) in jacobians.iter().zip(&self.masses).enumerate() {
            let (m, inertia) = (*m as f64, *inertia as f64);
            let rb = body(i);
            let w = Matrix3::from_diagonal(&Vector3::new(m, m, inertia));
            mass += j.transpose() * w * j;
            let f = rb.user_force();
            let wrench = Vector3::new(
                f.x as f64 - m * bias[i][0],
                f.y as f64 + m * (GRAVITY as f64 - bias[i][1]),
                rb.user_torque() as f64,
            );
            force += j.transpose() * wrench;
        }
        let mass = mass
            .cholesky()
            .expect("the mass matrix is positive definite");
        let qacc = mass.solve(&force);
        FreeDynamics {
            jacobians,
            mass,
            qacc,
            qvel,
        }
    }

    /// MuJoCo's floor contacts and joint limits for the next pipeline step,
    /// made and solved the way MuJoCo makes and solves them, and applied as
    /// forces at the contact points and torques on the hinges:
    /// 1. each capsule end within the margin of the plane y = 0 is a contact
    ///    (MuJoCo's capsule-plane test) at the middle of the gap; each hinge
    ///    past a stop of its range is a limit (with `mujoco_limit`);
    /// 2. a contact is four pyramid edges n +- mu t (and n twice for the
    ///    lateral tangent, which no planar DoF moves), a limit one row; each
    ///    with MuJoCo's regulariser, reference acceleration -b (J v) - k d r
    ///    and free acceleration J qacc_smooth;
    /// 3. the row forces f >= 0 minimise 1/2 f'(A + R) f + f'(a_free - a_ref),
    ///    A = J M^-1 J' over all rows (MuJoCo's primal problem), by projected
    ///    Gauss-Seidel.
    ///
    /// The forces then hold for the pipeline step, as MuJoCo's hold for its
    /// step.
    fn apply_mujoco_constraints(&mut self) {
        let Some(floor) = &self.mujoco_constraints else {
            return;
        };
        let MujocoContact { soft, margin, .. } = floor.contact;
        struct Contact {
            body: usize,
            at: Vector,
            r: f32,
            mu: f32,
        }
        let mut contacts = Vec::new();
        for (b, g) in &self.geoms {
            let pose = self.world.bodies[self.bodies[*b]].position();
            for end in [g.from, g.to] {
                let centre = *pose * v(end);
                let dist = centre.y - g.radius as f32;
                if dist < margin {
                    contacts.push(Contact {
                        body: *b,
                        at: Vector::new(centre.x, 0.5 * dist),
                        r: dist - margin,
                        mu: g.friction,
                    });
                }
            }
        }
        // (hinge, rapier dof, +1 at the lower stop / -1 at the upper, r < 0)
        let mut limits: Vec<(usize, usize, f64, f32)> = Vec::new();
        if self.mujoco_limit.is_some() {
            let (mb, _) = self
                .world
                .multibody_joints
                .get(self.root)
                .expect("multibody");
            for (i, &[lo, hi]) in self.ranges.iter().enumerate() {
                let link = mb.link(self.link_ids[i + 1]).expect("link");
                let q = link.joint().coords()[2];
                if q < lo {
                    limits.push((i, link.assembly_id(), 1.0f64, q - lo));
                } else if q > hi {
                    limits.push((i, link.assembly_id(), -1.0, hi - q));
                }
            }
        }
        if contacts.is_empty() && limits.is_empty() {
            return;
        }
        let free = self.free_dynamics();
        let n = free.qvel.len();
        let mut rows = ConstraintRows::new(&free.qvel, &free.qacc);
        for c in &contacts {
            let j = &free.jacobians[c.body];
            let rel = c.at - self.world.bodies[self.bodies[c.body]].center_of_mass();
            // Velocity along +y: vy + omega r_x; along +x: vx - omega r_y.
            let normal: Vec<f64> = (0..n)
                .map(|k| j[(1, k)] + j[(2, k)] * rel.x as f64)
                .collect();
            let tangent: Vec<f64> = (0..n)
                .map(|k| j[(0, k)] - j[(2, k)] * rel.y as f64)
                .collect();
            let lateral = vec![0.0; n];
            let invweight0 = floor.invweight0[c.body];
            rows.push_pyramid(&normal, [&tangent, &lateral], c.mu, c.r, invweight0, &soft);
        }
        if let Some(limit) = &self.mujoco_limit {
            for &(i, dof, sign, r) in &limits {
                let regulariser = limit.regulariser(-r, self.invweight0[i]);
                let j = (0..n).map(|k| if k == dof { sign } else { 0.0 });
                rows.push(j, r, limit, regulariser);
            }
        }
        let f = rows.solve(&free.mass);
        for (k, c) in contacts.iter().enumerate() {
            let [normal, tangent, _] = pyramid_force(&f.as_slice()[4 * k..], c.mu);
            let force = Vector::new(tangent as f32, normal as f32);
            self.world.bodies[self.bodies[c.body]].add_force_at_point(force, c.at, false);
        }
        for (k, &(i, _, sign, _)) in limits.iter().enumerate() {
            // A generalized torque on the hinge: equal and opposite torques
            // on the child and its parent (as the motors').
            let tau = (sign * f[4 * contacts.len() + k]) as f32;
            self.world.bodies[self.bodies[i + 1]].add_torque(tau, false);
            self.world.bodies[self.bodies[self.parents[i]]].add_torque(-tau, false);
        }
    }

    /// Number of generalized coordinates (= velocities): 3 root + one per hinge.
    pub fn nq(&self) -> usize {
        3 + self.signs.len()
    }

    /// MuJoCo's `qpos`: rootx, rootz, rooty, then the hinges in model order.
    pub fn qpos(&self, out: &mut [f32]) {
        let (mb, _) = self
            .world
            .multibody_joints
            .get(self.root)
            .expect("multibody");
        let c = mb.link(self.link_ids[0]).expect("torso").joint().coords();
        out[0] = c[0];
        out[1] = c[1] + self.rootz_ref;
        out[2] = -c[2];
        for (i, s) in self.signs.iter().enumerate() {
            out[3 + i] = mb
                .link(self.link_ids[i + 1])
                .expect("link")
                .joint()
                .coords()[2]
                * s;
        }
    }

    /// MuJoCo's `qvel`, in the order of [`Self::qpos`].
    pub fn qvel(&self, out: &mut [f32]) {
        let (mb, _) = self
            .world
            .multibody_joints
            .get(self.root)
            .expect("multibody");
        let v = mb.generalized_velocity();
        let dof = |id: usize| mb.link(id).expect("link").assembly_id();
        let r = dof(self.link_ids[0]);
        out[0] = v[r];
        out[1] = v[r + 1];
        out[2] = -v[r + 2];
        for (i, s) in self.signs.iter().enumerate() {
            out[3 + i] = v[dof(self.link_ids[i + 1])] * s;
        }
    }

    /// Restore the freshly built world and set MuJoCo's `qpos`/`qvel`.
    pub fn set_state(&mut self, qpos: &[f32], qvel: &[f32]) {
        self.world.clone_from(&self.template);
        let n = self.nq();
        let mut disp = vec![0.0f32; n];
        let mut vel = vec![0.0f32; n];
        let (mb, _) = self
            .world
            .multibody_joints
            .get_mut(self.root)
            .expect("multibody");
        let r = mb.link(self.link_ids[0]).expect("torso").assembly_id();
        disp[r] = qpos[0];
        disp[r + 1] = qpos[1] - self.rootz_ref;
        disp[r + 2] = -qpos[2];
        vel[r] = qvel[0];
        vel[r + 1] = qvel[1];
        vel[r + 2] = -qvel[2];
        for (i, s) in self.signs.iter().enumerate() {
            let d = mb.link(self.link_ids[i + 1]).expect("link").assembly_id();
            disp[d] = qpos[3 + i] * s;
            vel[d] = qvel[3 + i] * s;
        }
        // The template's coordinates are all zero, so this sets them exactly.
        mb.apply_displacements(&disp);
        mb.generalized_velocity_mut().copy_from_slice(&vel);
        mb.forward_kinematics(&self.world.bodies, false);
        mb.update_rigid_bodies(&mut self.world.bodies, true);
    }

    /// One environment step with motor controls `ctrl` (clipped to [-1, 1]).
    pub fn step(&mut self, ctrl: &[f32]) {
        let springs = self.stiffness.iter().any(|k| *k != 0.0);
        for rep in 0..self.reps {
            // Motor torques hold for the whole step; springs follow the
            // angles at the start of each pipeline step.
            // The constraint forces change every pipeline step, so with
            // them the applied forces are rebuilt every pipeline step.
            let constraints = self.mujoco_constraints.is_some();
            if rep == 0 || springs || constraints {
                self.apply_torques(ctrl);
            }
            if constraints {
                self.apply_mujoco_constraints();
            } else if self.mujoco_limit.is_some() {
                self.set_limit_motors(ctrl);
            }
            match &self.soft_floor {
                Some(hooks) => self.world.step_with_hooks(&mut self.pipeline, hooks),
                None => self.world.step(&mut self.pipeline),
            }
        }
    }

    /// MuJoCo's soft limit ([`MujocoSoft`]) as each hinge's motor for the
    /// next pipeline step: on past a limit, off inside the range.
    fn set_limit_motors(&mut self, ctrl: &[f32]) {
        let Some(limit) = self.mujoco_limit else {
            return;
        };
        let h = self.pipeline_dt;
        let ctrl_of = |i: usize| ctrl.get(i).copied().unwrap_or(0.0).clamp(-1.0, 1.0);
        let (mb, _) = self
            .world
            .multibody_joints
            .get_mut(self.root)
            .expect("multibody");
        for (i, &[lo, hi]) in self.ranges.iter().enumerate() {
            let id = self.link_ids[i + 1];
            let dof = mb.link(id).expect("link").assembly_id();
            let v = mb.generalized_velocity()[dof];
            let joint = &mut mb.link_mut(id).expect("link").joint;
            let q = joint.coords()[2];
            let data = &mut joint.data;
            // The free acceleration, from this hinge's own torques and its
            // qpos0 inertia (gravity and the other joints left out): enough
            // to tell a joint driven out of its limit from one pressed in.
            let torque = self.signs[i] * self.gears[i] * ctrl_of(i)
                - self.stiffness[i] * q
                - self.damping[i] * v;
            let a_free = self.invweight0[i] * torque;
            let w = self.invweight0[i];
            let motor = limit
                .motor([q, v], a_free, hi, true, w, h)
                .or_else(|| limit.motor([q, v], a_free, lo, false, w, h));
            match motor {
                Some((target, damping)) => {
                    data.set_motor(JointAxis::AngX, 0.0, target, 0.0, damping);
                }
                None => data.motor_axes.remove(JointAxesMask::ANG_X),
            }
        }
    }

    /// Motor and joint-spring torques as generalized torques on the hinges:
    /// equal and opposite torques on each child and its parent.
    fn apply_torques(&mut self, ctrl: &[f32]) {
        let World {
            bodies,
            multibody_joints,
            ..
        } = &mut self.world;
        let (mb, _) = multibody_joints.get(self.root).expect("multibody");
        for b in &self.bodies {
            bodies[*b].reset_forces(false);
            bodies[*b].reset_torques(false);
        }
        for (i, a) in ctrl.iter().enumerate() {
            let k = self.stiffness[i];
            // Rapier's angle: the spring torque has the angle's sign.
            let spring = if k != 0.0 {
                -k * mb
                    .link(self.link_ids[i + 1])
                    .expect("link")
                    .joint()
                    .coords()[2]
            } else {
                0.0
            };
            let tau = self.signs[i] * self.gears[i] * a.clamp(-1.0, 1.0) + spring;
            bodies[self.bodies[i + 1]].add_torque(tau, false);
            bodies[self.bodies[self.parents[i]]].add_torque(-tau, false);
        }
    }

    /// Pose of body `i` (0 = torso) in MuJoCo's frame: (x, z, angle about +y).
    pub fn body_pose(&self, i: usize) -> [f32; 3] {
        let p = self.world.bodies[self.bodies[i]].position();
        [p.translation.x, p.translation.y, -p.rotation.angle()]
    }

    /// Every geom with the index of its body, in the body's frame.
    pub fn geoms(&self) -> &[(usize, Capsule)] {
        &self.geoms
    }

    /// A side view following the torso: every geom placed by its body's pose.
    pub fn scene(&self, height: f32, span: f32) -> Scene {
        let torso = self.body_pose(0);
        let mut s = Scene::side([torso[0], height], span);
        for (b, g) in &self.geoms {
            let [x, z, angle] = self.body_pose(*b);
            // A rotation by `angle` about MuJoCo's +y, in the x-z plane.
            let (c, sn) = (angle.cos(), angle.sin());
            let world = |p: [f64; 2]| {
                let (px, pz) = (p[0] as f32, p[1] as f32);
                [x + c * px + sn * pz, z - sn * px + c * pz]
            };
            let color = if *b == 0 {
                Color::BODY_DARK
            } else {
                Color::BODY
            };
            s.capsule(world(g.from), world(g.to), g.radius as f32, color);
        }
        s
    }

    /// Kinetic energy of the whole body (for sanity checks).
    pub fn kinetic_energy(&self) -> f32 {
        self.bodies
            .iter()
            .map(|b| {
                let rb = &self.world.bodies[*b];
                let m = rb.mass();
                let i = rb.mass_properties().effective_angular_inertia();
                0.5 * m * rb.linvel().length_squared() + 0.5 * i * rb.angvel() * rb.angvel()
            })
            .sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `model` with its floor through rapier's contact and the hook, and
    /// joint motors for its limits (`MujocoContact::pyramid` off).
    fn hooked(mut model: Model) -> Model {
        model.softness.mujoco_contact = model.softness.mujoco_contact.map(|c| MujocoContact {
            pyramid: false,
            ..c
        });
        model
    }

    /// The walker lifted clear of the floor, its right thigh (range [-150, 0]
    /// deg) set past its upper stop at (angle, rate, control): its rate after
    /// one env step against MuJoCo 4.1.0's Walker2d-v5 from the same state
    /// (the other hinges clear of their limits but the right leg's and the
    /// left thigh's and leg's at -0.5 rad). The limit is MuJoCo's row of the
    /// constraint problem, its force held for each pipeline step (Euler)
    /// where MuJoCo integrates by RK4 at 2 ms: within 15 % of MuJoCo's change
    /// at 2 ms, 5 % at the walker's 1 ms, and within 3 % at 0.125 ms, where
    /// the integrators agree.
    #[test]
    fn mujoco_limits_give_mujocos_one_step_response_at_a_stop() {
        let model = crate::walker2d::model();
        assert!(model.softness.mujoco_limit.is_some());
        assert_eq!(model.reps, 8, "the walker steps at 1 ms");
        let mut coarse = model.clone();
        coarse.reps = 4;
        let mut fine = model.clone();
        fine.reps *= 8;
        for (model, tolerance) in [(coarse, 0.15), (model, 0.05), (fine, 0.03)] {
            let mut body = PlanarBody::new(&model);
            // MuJoCo's dof_invweight0 of the thigh, leg and foot.
            for (w, want) in body.invweight0.iter().zip([12.106, 9.595, 18.211]) {
                assert!((w - want).abs() < 1e-2, "{:?}", body.invweight0);
            }
            let n = body.nq();
            // (angle, rate, control on the thigh) -> MuJoCo's rate after one step.
            let cases = [
                (0.01, 0.0, 0.0, -0.133),
                (0.01, 0.0, 1.0, 0.190),
                (0.0005, 0.0, 1.0, 0.343),
                (0.01, 2.0, 0.0, 0.676),
                (0.01, -2.0, 0.0, -2.021),
                (0.05, 0.0, 1.0, -0.344),
            ];
            for (q0, v0, u, mujoco) in cases {
                let mut q = vec![0.0f32; n];
                q[1] = 2.25;
                q[3] = q0;
                for i in [4, 6, 7] {
                    q[i] = -0.5;
                }
                let mut v = vec![0.0f32; n];
                v[3] = v0;
                body.set_state(&q, &v);
                let mut ctrl = vec![0.0f32; n - 3];
                ctrl[0] = u;
                body.step(&ctrl);
                body.qvel(&mut v);
                let change: f32 = mujoco - v0;
                assert!(
                    (v[3] - mujoco).abs() <= tolerance * change.abs() + 0.005,
                    "reps {}, from ({q0}, {v0}, {u}): {} where MuJoCo reaches {mujoco}",
                    model.reps,
                    v[3]
                );
            }
        }
    }

    /// The initial pose lowered to 1 mm short of MuJoCo's first contact
    /// (rootz -3.7 cm for the hopper, whose pair margin is 2 mm; -3.9 cm for
    /// the walker, margin 0) and dropped at 1 m/s with zero
    /// control: rootz's velocity after each of four 8 ms steps against
    /// MuJoCo 4.1.0's (`compare_mujoco_dynamics.py --only impact`). MuJoCo's
    /// soft contact spreads the landing over its time constant; rapier's
    /// rigid one stops it within the first step.
    #[test]
    fn mujoco_contacts_spread_a_landing_as_mujocos_do() {
        let landing = |model: &Model, offset: f32| {
            let mut body = PlanarBody::new(model);
            let n = body.nq();
            let mut q = vec![0.0f32; n];
            q[1] = 1.25 + offset;
            let mut v = vec![0.0f32; n];
            v[1] = -1.0;
            body.set_state(&q, &v);
            let ctrl = vec![0.0f32; n - 3];
            [0; 6].map(|_| {
                body.step(&ctrl);
                body.qvel(&mut v);
                v[1]
            })
        };
        // MuJoCo's measured velocities (0.318 is not 1/pi). The pyramidal
        // floor to 0.04 (the hopper) and 0.05 (the walker) over six steps,
        // the rebound included; rapier's contact with MuJoCo's separation
        // (the half-cheetah's floor) to 0.1 over the first four, as it
        // cannot push out.
        #[allow(clippy::approx_constant)]
        let cases = [
            (
                crate::hopper::model(),
                -0.037,
                [-0.706, -0.429, -0.219, -0.067, 0.037, 0.103],
                6,
                0.04,
            ),
            (
                crate::walker2d::model(),
                -0.039,
                [-0.636, -0.318, -0.104, 0.030, 0.107, 0.144],
                6,
                0.05,
            ),
            (
                hooked(crate::hopper::model()),
                -0.037,
                [-0.706, -0.429, -0.219, -0.067, 0.037, 0.103],
                4,
                0.1,
            ),
            (
                hooked(crate::walker2d::model()),
                -0.039,
                [-0.636, -0.318, -0.104, 0.030, 0.107, 0.144],
                4,
                0.1,
            ),
        ];
        for (model, offset, mujoco, steps, tolerance) in cases {
            assert!(model.softness.mujoco_contact.is_some());
            let soft = landing(&model, offset);
            for (s, m) in soft.iter().zip(mujoco).take(steps) {
                assert!(
                    (s - m).abs() < tolerance,
                    "{soft:?} where MuJoCo gives {mujoco:?}"
                );
            }
            let mut rigid = model.clone();
            rigid.softness.mujoco_contact = None;
            let stopped = landing(&rigid, offset);
            assert!(stopped[0].abs() < 0.05, "rigid: {stopped:?}");
        }
    }

    /// One env step from 40 states that MuJoCo's Hopper-v5 visits with a
    /// floor contact (`testdata/hopper-contact-onestep.txt`, under the
    /// SB3-trained probe policy): the velocity error relative to MuJoCo's
    /// own velocity change, per DoF over the states. MuJoCo's pyramidal
    /// floor solved here keeps it under a tenth on average (rootz, the
    /// contact's own direction, under 5 %); rapier's contact with MuJoCo's
    /// separation (no rebound, rigid friction) missed rootz's change entirely.
    #[test]
    fn the_pyramidal_floor_steps_as_mujoco_does_in_contact() {
        let fixture = include_str!("../testdata/hopper-contact-onestep.txt");
        let rows: Vec<[Vec<f32>; 3]> = fixture
            .lines()
            .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
            .map(|l| {
                let mut parts = l.split('|').map(|p| {
                    p.split_whitespace()
                        .map(|x| x.parse::<f32>().expect("number"))
                        .collect::<Vec<f32>>()
                });
                std::array::from_fn(|_| parts.next().expect("three parts"))
            })
            .collect();
        assert_eq!(rows.len(), 40);
        let relative_errors = |model: &Model| -> Vec<f32> {
            let mut body = PlanarBody::new(model);
            let n = body.nq();
            let (mut err, mut change) = (vec![0.0f32; n], vec![0.0f32; n]);
            let mut v = vec![0.0f32; n];
            for [before, ctrl, after] in &rows {
                body.set_state(&before[..n], &before[n..]);
                body.step(ctrl);
                body.qvel(&mut v);
                for i in 0..n {
                    err[i] += (v[i] - after[n + i]).powi(2);
                    change[i] += (after[n + i] - before[n + i]).powi(2);
                }
            }
            (0..n).map(|i| (err[i] / change[i]).sqrt()).collect()
        };
        let model = crate::hopper::model();
        assert!(model.softness.mujoco_contact.is_some_and(|c| c.pyramid));
        let pyramid = relative_errors(&model);
        let mean = pyramid.iter().sum::<f32>() / pyramid.len() as f32;
        assert!(mean < 0.1 && pyramid[1] < 0.05, "{pyramid:?}");
        let old = relative_errors(&hooked(model));
        assert!(old[1] > 0.5, "{old:?}");
    }

    /// MuJoCo's regulariser scale, `body_invweight0` (translation) of
    /// Hopper-v5's torso, thigh, leg and foot (MuJoCo 4.2.0), from the
    /// bodies' Jacobians and the assembled mass matrix at qpos0.
    #[test]
    fn the_pyramidal_floor_knows_mujocos_body_invweight0() {
        let model = crate::hopper::model();
        let mut model = model;
        let contact = model.softness.mujoco_contact.expect("soft floor");
        model.softness.mujoco_contact = Some(contact.pyramidal());
        let body = PlanarBody::new(&model);
        let got = &body.mujoco_constraints.as_ref().expect("floor").invweight0;
        for (w, want) in got.iter().zip([0.08492, 0.05192, 0.04960, 0.06690]) {
            assert!((w - want).abs() < 1e-3 * want + 1e-4, "{got:?}");
        }
    }

    /// The hopper lifted clear of the floor, its leg hinge (range [-150, 0]
    /// deg) swinging into the upper stop at 5 rad/s: where the hinge is after
    /// one step and how fast it still moves.
    fn leg_after_hitting_its_stop(softness: Softness) -> (f32, f32) {
        let mut model = crate::hopper::model();
        model.softness = softness;
        let mut body = PlanarBody::new(&model);
        let n = body.nq();
        let mut q = vec![0.0f32; n];
        q[1] = 2.0;
        q[4] = -0.01;
        let mut qd = vec![0.0f32; n];
        qd[4] = 5.0;
        body.set_state(&q, &qd);
        body.step(&[0.0; 3]);
        body.qpos(&mut q);
        body.qvel(&mut qd);
        (q[4], qd[4])
    }

    #[test]
    fn limit_softness_lets_a_hinge_overshoot_its_stop() {
        let (rigid_q, rigid_v) = leg_after_hitting_its_stop(Softness::default());
        let (soft_q, soft_v) = leg_after_hitting_its_stop(Softness {
            limit: Some([8.0, 1.0]),
            ..Softness::default()
        });
        // Rigid: stopped at the limit within the step.
        assert!(
            rigid_q < 0.005 && rigid_v.abs() < 0.5,
            "{rigid_q} {rigid_v}"
        );
        // Soft: past the stop, still moving into it or being pushed back.
        assert!(soft_q > rigid_q + 0.005, "{soft_q} vs {rigid_q}");
        assert!((soft_v - rigid_v).abs() > 0.5, "{soft_v} vs {rigid_v}");
    }

    #[test]
    fn softness_pairs_parse_or_say_what_is_wanted() {
        assert_eq!(Softness::parse_pair(" 8, 2").unwrap(), [8.0, 2.0]);
        for bad in ["8", "8,2,1", "x,1", "-1,1", "8,-1"] {
            let e = Softness::parse_pair(bad).unwrap_err();
            assert!(e.contains("hz") || e.contains("frequency"), "{bad}: {e}");
        }
    }
}
