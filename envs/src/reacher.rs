//! Gymnasium's Reacher-v5 (MuJoCo `reacher.xml`) on rapier2d, and the
//! thesis's fingertip-density variant (section 3.7.2).
//!
//! The arm, as MuJoCo compiles it: two hinges about z in the horizontal
//! plane (so gravity plays no part), link 0 a capsule from the base to 0.1,
//! link 1 a capsule from there to 0.2 with the fingertip sphere at 0.21,
//! radius 0.01 everywhere, density 1000; joint 1 limited to [-3, 3] rad,
//! armature 1 and damping 1 on both, motors with gear 200 and controls in
//! [-1, 1]; timestep 0.01 with frame skip 2 (an env step is 0.02 s). Both
//! hinges are one rapier multibody with MuJoCo's per-DoF armature and
//! damping; nothing collides (`contype="0"`).
//!
//! `reacher`: observation (10) cos(q0), cos(q1), sin(q0), sin(q1), target
//! (x, y), q0', q1', fingertip - target (x, y); reward minus the fingertip's
//! distance to the target (after the step) minus |a|^2 (v5's weights); 50
//! steps. Reset: joint angles U(-0.1, 0.1), velocities U(-0.005, 0.005), the
//! target uniform in the disc of radius 0.2 (rejection from [-0.2, 0.2]^2).
//!
//! `reacher-trace` (section 3.7.2): the same arm without a target;
//! observation (8) fingertip (x, y), cos(q0), cos(q1), sin(q0), sin(q1), q0',
//! q1' (the density domain is the first two entries); reward 0 (the IRL
//! reward model supplies it); 30 steps; the same reset.
//!
//! Where it differs from MuJoCo: rapier steps symplectic Euler with
//! [`SUBSTEPS`] substeps (MuJoCo: RK4 at 0.01 s), and its joint limit is a
//! stiff constraint where MuJoCo's is soft.

use rapier2d::prelude::*;
use saferl_num::rng::Rng;

use crate::mjcf::{self, Planar};
use crate::scene::{Color, Scene};
use crate::{Env, EnvSpec, Step};

pub const DT: f32 = 0.01 * 2.0;
pub const SUBSTEPS: usize = 4;
const LINK0: f64 = 0.1;
const FINGERTIP: f64 = 0.11;
const RADIUS: f64 = 0.01;
const GEAR: f32 = 200.0;
const ARMATURE: f32 = 1.0;
const DAMPING: f32 = 1.0;
const JOINT1_RANGE: f32 = 3.0;
const TARGET_RADIUS: f64 = 0.2;

/// What the arm is asked to do.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ReacherTask {
    /// Gymnasium's Reacher: bring the fingertip to a random target.
    Target,
    /// Section 3.7.2: no target; the fingertip's position is the density domain.
    Fingertip,
}

/// A two-link planar arm.
pub struct Reacher {
    spec: EnvSpec,
    task: ReacherTask,
    world: PhysicsWorld,
    base_joint: MultibodyJointHandle,
    links: [RigidBodyHandle; 2],
    target: [f32; 2],
    steps: usize,
    rng: Rng,
}

impl Reacher {
    pub fn new(task: ReacherTask) -> Self {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::ZERO;
        world.integration_parameters.dt = DT;
        world.integration_parameters.num_solver_iterations = SUBSTEPS;
        let link0 = Planar::default().capsule([0.0, 0.0], [LINK0, 0.0], RADIUS, mjcf::DENSITY);
        // Link 1 carries the fingertip sphere (a jointless child body in MuJoCo).
        let link1 = Planar::default()
            .capsule([0.0, 0.0], [0.1, 0.0], RADIUS, mjcf::DENSITY)
            .sphere([FINGERTIP, 0.0], RADIUS, mjcf::DENSITY);
        let base = world.insert_body(RigidBodyBuilder::fixed());
        let body = |w: &mut PhysicsWorld, p: &Planar, x: f32| {
            w.insert_body(
                RigidBodyBuilder::dynamic()
                    .translation(Vector::new(x, 0.0))
                    .can_sleep(false)
                    .allow_fast_rotation(true)
                    .additional_mass_properties(MassProperties::new(
                        Vector::new(p.com[0] as f32, p.com[1] as f32),
                        p.mass as f32,
                        p.inertia as f32,
                    )),
            )
        };
        let b0 = body(&mut world, &link0, 0.0);
        let b1 = body(&mut world, &link1, LINK0 as f32);
        let base_joint = world
            .insert_multibody_joint(base, b0, RevoluteJointBuilder::new())
            .expect("joint0");
        world
            .insert_multibody_joint(
                b0,
                b1,
                RevoluteJointBuilder::new()
                    .local_anchor1(Vector::new(LINK0 as f32, 0.0))
                    .limits([-JOINT1_RANGE, JOINT1_RANGE]),
            )
            .expect("joint1");
        {
            let (mb, _) = world
                .multibody_joints
                .get_mut(base_joint)
                .expect("multibody");
            mb.forward_kinematics(&world.bodies, true);
            assert_eq!(mb.ndofs(), 2);
            mb.damping_mut().fill(DAMPING);
            mb.armature_mut().fill(ARMATURE);
        }
        let (name, obs_dim, horizon) = match task {
            ReacherTask::Target => ("reacher", 10, 50),
            ReacherTask::Fingertip => ("reacher-trace", 8, 30),
        };
        let inf = f32::INFINITY;
        Reacher {
            spec: EnvSpec {
                name: name.into(),
                obs_dim,
                act_dim: 2,
                obs_low: vec![-inf; obs_dim],
                obs_high: vec![inf; obs_dim],
                act_low: vec![-1.0; 2],
                act_high: vec![1.0; 2],
                horizon,
                has_cost: false,
            },
            task,
            world,
            base_joint,
            links: [b0, b1],
            target: [0.0; 2],
            steps: 0,
            rng: Rng::new(0),
        }
    }

    /// Joint angles and velocities `([q0, q1], [q0', q1'])`.
    pub fn joints(&self) -> ([f32; 2], [f32; 2]) {
        let (mb, _) = self
            .world
            .multibody_joints
            .get(self.base_joint)
            .expect("multibody");
        let q = |i: usize| mb.link(i).expect("link").joint().coords()[2];
        let v = mb.generalized_velocity();
        ([q(1), q(2)], [v[0], v[1]])
    }

    /// Set the joints exactly (MuJoCo's `set_state` for the arm).
    pub fn set_joints(&mut self, q: [f32; 2], qd: [f32; 2]) {
        let (cur, _) = self.joints();
        let (mb, _) = self
            .world
            .multibody_joints
            .get_mut(self.base_joint)
            .expect("multibody");
        // Through zero, so the coordinates become exactly `q`.
        mb.apply_displacements(&[-cur[0], -cur[1]]);
        mb.apply_displacements(&q);
        mb.generalized_velocity_mut().copy_from_slice(&qd);
        mb.forward_kinematics(&self.world.bodies, false);
        mb.update_rigid_bodies(&mut self.world.bodies, true);
    }

    /// The fingertip's position, from the joint angles.
    pub fn fingertip(&self) -> [f32; 2] {
        let ([q0, q1], _) = self.joints();
        let (l0, lf) = (LINK0 as f32, FINGERTIP as f32);
        [
            l0 * q0.cos() + lf * (q0 + q1).cos(),
            l0 * q0.sin() + lf * (q0 + q1).sin(),
        ]
    }

    pub fn target(&self) -> [f32; 2] {
        self.target
    }

    fn write_obs(&self, obs: &mut [f32]) {
        let ([q0, q1], [v0, v1]) = self.joints();
        let tip = self.fingertip();
        match self.task {
            ReacherTask::Target => obs.copy_from_slice(&[
                q0.cos(),
                q1.cos(),
                q0.sin(),
                q1.sin(),
                self.target[0],
                self.target[1],
                v0,
                v1,
                tip[0] - self.target[0],
                tip[1] - self.target[1],
            ]),
            ReacherTask::Fingertip => obs.copy_from_slice(&[
                tip[0],
                tip[1],
                q0.cos(),
                q1.cos(),
                q0.sin(),
                q1.sin(),
                v0,
                v1,
            ]),
        }
    }
}

impl Env for Reacher {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        if let Some(s) = seed {
            self.rng = Rng::new(s);
        }
        // Gymnasium's draw order: qpos noise, the target, qvel noise.
        let q = [
            self.rng.uniform_range(-0.1, 0.1) as f32,
            self.rng.uniform_range(-0.1, 0.1) as f32,
        ];
        self.target = match self.task {
            ReacherTask::Target => loop {
                let g = [
                    self.rng.uniform_range(-TARGET_RADIUS, TARGET_RADIUS),
                    self.rng.uniform_range(-TARGET_RADIUS, TARGET_RADIUS),
                ];
                if (g[0] * g[0] + g[1] * g[1]).sqrt() < TARGET_RADIUS {
                    break [g[0] as f32, g[1] as f32];
                }
            },
            ReacherTask::Fingertip => [0.0; 2],
        };
        let qd = [
            self.rng.uniform_range(-0.005, 0.005) as f32,
            self.rng.uniform_range(-0.005, 0.005) as f32,
        ];
        self.set_joints(q, qd);
        self.steps = 0;
        self.write_obs(obs);
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Step {
        let a = [action[0].clamp(-1.0, 1.0), action[1].clamp(-1.0, 1.0)];
        // Generalized torques: on each link, minus the same on its parent.
        let [b0, b1] = self.links;
        for b in [b0, b1] {
            self.world.bodies[b].reset_torques(false);
        }
        self.world.bodies[b0].add_torque(GEAR * a[0] - GEAR * a[1], false);
        self.world.bodies[b1].add_torque(GEAR * a[1], false);
        self.world.step();
        self.steps += 1;
        self.write_obs(obs);
        let reward = match self.task {
            ReacherTask::Target => {
                let tip = self.fingertip();
                let d =
                    ((tip[0] - self.target[0]).powi(2) + (tip[1] - self.target[1]).powi(2)).sqrt();
                -d - (a[0] * a[0] + a[1] * a[1])
            }
            ReacherTask::Fingertip => 0.0,
        };
        Step {
            reward,
            cost: 0.0,
            terminated: false,
            truncated: self.steps >= self.spec.horizon,
        }
    }

    fn control_dt(&self) -> Option<f32> {
        Some(DT)
    }

    fn scene(&self) -> Option<Scene> {
        let ([q0, q1], _) = self.joints();
        let mut s = Scene::flat([0.0, 0.0], 0.7);
        let wall = Color(230, 100, 150, 1.0);
        for (a, b) in [
            ([-0.3, -0.3], [0.3, -0.3]),
            ([0.3, -0.3], [0.3, 0.3]),
            ([0.3, 0.3], [-0.3, 0.3]),
            ([-0.3, 0.3], [-0.3, -0.3]),
        ] {
            s.capsule(a, b, 0.02, wall);
        }
        let l0 = LINK0 as f32;
        let elbow = [l0 * q0.cos(), l0 * q0.sin()];
        let link1_end = [
            elbow[0] + 0.1 * (q0 + q1).cos(),
            elbow[1] + 0.1 * (q0 + q1).sin(),
        ];
        s.capsule([0.0, 0.0], elbow, RADIUS as f32, Color(0, 100, 150, 1.0));
        s.capsule(elbow, link1_end, RADIUS as f32, Color(0, 100, 150, 1.0));
        s.disc(self.fingertip(), RADIUS as f32, Color(0, 200, 150, 1.0));
        if self.task == ReacherTask::Target {
            s.disc(self.target, 0.009, Color(230, 50, 50, 1.0));
        }
        Some(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The arm's joint-space dynamics: M(q) q'' = tau - d q' - c(q, q'), with
    /// MuJoCo's link masses, inertias and armature, integrated finely.
    fn arm_accel(q1: f64, v: [f64; 2], tau: [f64; 2]) -> [f64; 2] {
        let l0 = Planar::default().capsule([0.0, 0.0], [LINK0, 0.0], RADIUS, mjcf::DENSITY);
        let l1 = Planar::default()
            .capsule([0.0, 0.0], [0.1, 0.0], RADIUS, mjcf::DENSITY)
            .sphere([FINGERTIP, 0.0], RADIUS, mjcf::DENSITY);
        let (m1, c1, i1) = (l1.mass, l1.com[0], l1.inertia);
        let i0 = l0.inertia + l0.mass * l0.com[0] * l0.com[0];
        let a = ARMATURE as f64;
        let h = m1 * LINK0 * c1 * q1.cos();
        let m11 = i0 + i1 + m1 * (LINK0 * LINK0 + c1 * c1) + 2.0 * h + a;
        let m12 = i1 + m1 * c1 * c1 + h;
        let m22 = i1 + m1 * c1 * c1 + a;
        let s = m1 * LINK0 * c1 * q1.sin();
        let f1 = tau[0] - DAMPING as f64 * v[0] + s * (2.0 * v[0] * v[1] + v[1] * v[1]);
        let f2 = tau[1] - DAMPING as f64 * v[1] - s * v[0] * v[0];
        let det = m11 * m22 - m12 * m12;
        [(m22 * f1 - m12 * f2) / det, (m11 * f2 - m12 * f1) / det]
    }

    #[test]
    fn follows_the_two_link_ode() {
        let mut env = Reacher::new(ReacherTask::Target);
        let mut obs = [0.0f32; 10];
        env.reset(Some(0), &mut obs);
        env.set_joints([0.3, -0.5], [0.0, 0.0]);
        let (mut q, mut v) = ([0.3f64, -0.5], [0.0f64, 0.0]);
        let mut worst = [0.0f64; 2];
        for t in 0..25 {
            let a = [0.3 * (t as f64 * 0.4).sin(), -0.05];
            env.step(&[a[0] as f32, a[1] as f32], &mut obs);
            let tau = [200.0 * a[0], 200.0 * a[1]];
            for _ in 0..2000 {
                let acc = arm_accel(q[1], v, tau);
                for i in 0..2 {
                    v[i] += acc[i] * 1e-5;
                    q[i] += v[i] * 1e-5;
                }
            }
            let (qr, _) = env.joints();
            for i in 0..2 {
                worst[i] = worst[i].max((qr[i] as f64 - q[i]).abs());
            }
        }
        // 0.5 s of motion spanning about a radian: first-order error at 5 ms.
        eprintln!("worst {worst:?}; ode {q:?}");
        assert!(worst[0] < 0.02 && worst[1] < 0.02, "{worst:?}; ode {q:?}");
    }

    #[test]
    fn reward_is_minus_distance_minus_control_and_target_is_in_the_disc() {
        let mut env = Reacher::new(ReacherTask::Target);
        let mut obs = [0.0f32; 10];
        for seed in 0..50 {
            env.reset(Some(seed), &mut obs);
            let t = env.target();
            assert!((t[0] * t[0] + t[1] * t[1]).sqrt() < 0.2);
            assert!(
                obs[0] > 0.99 && obs[1] > 0.99,
                "joints start near 0: {obs:?}"
            );
        }
        let s = env.step(&[0.5, -1.5], &mut obs);
        let d = (obs[8] * obs[8] + obs[9] * obs[9]).sqrt();
        assert!((s.reward - (-d - 0.25 - 1.0)).abs() < 1e-5);
        for t in 2..=50 {
            assert_eq!(env.step(&[0.0, 0.0], &mut obs).truncated, t == 50);
        }
    }

    #[test]
    fn trace_variant_observes_the_fingertip_for_30_steps() {
        let mut env = Reacher::new(ReacherTask::Fingertip);
        let mut obs = [0.0f32; 8];
        env.reset(Some(2), &mut obs);
        // At q ~ 0 the fingertip is near (0.21, 0).
        assert!(
            (obs[0] - 0.21).abs() < 0.01 && obs[1].abs() < 0.03,
            "{obs:?}"
        );
        let mut rng = Rng::new(1);
        for t in 1..=30 {
            let s = env.step(
                &[rng.uniform_f32(-1.0, 1.0), rng.uniform_f32(-1.0, 1.0)],
                &mut obs,
            );
            assert_eq!(s.reward, 0.0);
            assert_eq!(s.truncated, t == 30);
            let r = (obs[0] * obs[0] + obs[1] * obs[1]).sqrt();
            assert!(
                (0.0099..=0.2101).contains(&r),
                "the fingertip stays in the annulus: {r}"
            );
        }
    }

    #[test]
    fn full_torque_spins_up_without_blowing_up() {
        let mut env = Reacher::new(ReacherTask::Target);
        let mut obs = [0.0f32; 10];
        env.reset(Some(3), &mut obs);
        for _ in 0..500 {
            env.step(&[1.0, 0.0], &mut obs);
            assert!(obs.iter().all(|x| x.is_finite()));
        }
        // Terminal speed of joint 0 is gear / damping = 200 rad/s; it gets near.
        assert!(obs[6] > 100.0 && obs[6] < 210.0, "{obs:?}");
    }
}
