//! Gymnasium's InvertedPendulum-v5 (MuJoCo `inverted_pendulum.xml`) on
//! rapier2d: a cart on a rail with a pole hinged on it, pushed by a force.
//!
//! The model, as MuJoCo compiles it (`inertiafromgeom`, density 1000):
//! - slider joint on x, range [-1, 1], damping 1; the cart is a capsule of
//!   radius 0.1 and half-length 0.1 (10.472 kg);
//! - hinge joint on y at the cart's origin, range [-90, 90] deg, damping 1; the
//!   pole is a capsule of radius 0.049 from (0, 0, 0) to (0.001, 0, 0.6)
//!   (5.019 kg, centre of mass at (0.0005, 0.3));
//! - one motor on the slider, gear 100, control clipped to [-3, 3];
//! - gravity 9.81, timestep 0.02, frame skip 2 (an env step is 0.04 s).
//!
//! Both joints are one rapier multibody (reduced coordinates) with MuJoCo's
//! per-DoF damping; nothing collides (MuJoCo's geoms have `contype="0"`).
//! Observation: `[cart x, pole angle, cart velocity, pole angular velocity]`
//! (qpos then qvel; the angle is positive when the pole leans towards +x).
//! Reward: 1 per step while the pole is upright, 0 on the step that ends the
//! episode (v5's fix). Terminated when |angle| > 0.2 or the state is not finite;
//! truncated at 1000 steps. Reset: qpos and qvel each U(-0.01, 0.01).
//!
//! Where it differs from MuJoCo: rapier integrates semi-implicitly
//! (symplectic Euler with implicit damping, [`SUBSTEPS`] substeps per env
//! step, 5 ms each) where MuJoCo uses RK4 at 0.02 s, and rapier's joint
//! limits are stiff constraints where MuJoCo's are soft (solref 0.02). The
//! test `follows_the_cart_pole_ode` bounds the first difference: over a fall
//! to the edge of the healthy range the rapier pole is within 2.5 mrad and
//! 0.025 rad/s of the exact ODE (it falls about 2 % fast).

use rapier2d::prelude::*;
use saferl_num::rng::Rng;

use crate::mjcf::{self, Planar};
use crate::scene::{Color, Scene};
use crate::{Env, EnvSpec, Step};

/// MuJoCo's timestep times the frame skip: the length of one env step.
pub const DT: f32 = 0.02 * 2.0;
/// Rapier substeps per env step (each one re-evaluates the multibody dynamics).
pub const SUBSTEPS: usize = 8;
const GEAR: f32 = 100.0;
const CTRL_LIMIT: f32 = 3.0;
const JOINT_DAMPING: f32 = 1.0;
const SLIDER_RANGE: f32 = 1.0;
const HINGE_RANGE: f32 = std::f32::consts::FRAC_PI_2;
const HEALTHY_ANGLE: f32 = 0.2;
const RESET_NOISE: f64 = 0.01;
const HORIZON: usize = 1000;
const GRAVITY: f32 = 9.81;

/// The compiled model's physical parameters (f64, as MuJoCo computes them).
#[derive(Clone, Copy, Debug)]
pub struct CartPoleParams {
    pub cart_mass: f64,
    pub pole_mass: f64,
    /// Pole centre of mass in the pole frame (x along the rail, z up).
    pub pole_com: [f64; 2],
    /// Pole inertia about its centre of mass, about the hinge axis.
    pub pole_inertia: f64,
    pub damping: f64,
    pub gravity: f64,
    pub gear: f64,
}

impl CartPoleParams {
    pub fn mujoco() -> Self {
        let cart = Planar::default().capsule([-0.1, 0.0], [0.1, 0.0], 0.1, mjcf::DENSITY);
        let pole = Planar::default().capsule([0.0, 0.0], [0.001, 0.6], 0.049, mjcf::DENSITY);
        CartPoleParams {
            cart_mass: cart.mass,
            pole_mass: pole.mass,
            pole_com: pole.com,
            pole_inertia: pole.inertia,
            damping: JOINT_DAMPING as f64,
            gravity: GRAVITY as f64,
            gear: GEAR as f64,
        }
    }
}

/// Balance a pole on a cart by pushing the cart (MuJoCo InvertedPendulum-v5).
pub struct InvertedPendulum {
    spec: EnvSpec,
    world: PhysicsWorld,
    cart: RigidBodyHandle,
    slider: MultibodyJointHandle,
    steps: usize,
    rng: Rng,
}

impl Default for InvertedPendulum {
    fn default() -> Self {
        Self::new()
    }
}

impl InvertedPendulum {
    pub fn new() -> Self {
        let p = CartPoleParams::mujoco();
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(0.0, -GRAVITY);
        world.integration_parameters.dt = DT;
        world.integration_parameters.num_solver_iterations = SUBSTEPS;

        let anchor = world.insert_body(RigidBodyBuilder::fixed());
        // The cart cannot rotate (the slider locks it), so its rotational
        // inertia never enters the dynamics; MuJoCo's value is used anyway.
        let cart_geom = Planar::default().capsule([-0.1, 0.0], [0.1, 0.0], 0.1, mjcf::DENSITY);
        let cart = world.insert_body(
            RigidBodyBuilder::dynamic()
                .can_sleep(false)
                .additional_mass_properties(MassProperties::new(
                    Vector::ZERO,
                    p.cart_mass as f32,
                    cart_geom.inertia as f32,
                )),
        );
        let pole = world.insert_body(
            RigidBodyBuilder::dynamic()
                .can_sleep(false)
                .additional_mass_properties(MassProperties::new(
                    Vector::new(p.pole_com[0] as f32, p.pole_com[1] as f32),
                    p.pole_mass as f32,
                    p.pole_inertia as f32,
                )),
        );
        let slider = world
            .insert_multibody_joint(
                anchor,
                cart,
                PrismaticJointBuilder::new(Vector::X).limits([-SLIDER_RANGE, SLIDER_RANGE]),
            )
            .expect("slider joint");
        world
            .insert_multibody_joint(
                cart,
                pole,
                RevoluteJointBuilder::new().limits([-HINGE_RANGE, HINGE_RANGE]),
            )
            .expect("hinge joint");
        {
            let (mb, _) = world.multibody_joints.get_mut(slider).expect("multibody");
            // Let the multibody see that its root is fixed (it assumes a free root
            // until then), so that its DoFs are exactly slider and hinge.
            mb.forward_kinematics(&world.bodies, true);
            assert_eq!(mb.ndofs(), 2, "slider + hinge");
            mb.damping_mut().fill(JOINT_DAMPING);
            mb.armature_mut().fill(0.0);
        }

        let inf = f32::INFINITY;
        InvertedPendulum {
            spec: EnvSpec {
                name: "inverted-pendulum".into(),
                obs_dim: 4,
                act_dim: 1,
                obs_low: vec![-inf; 4],
                obs_high: vec![inf; 4],
                act_low: vec![-CTRL_LIMIT],
                act_high: vec![CTRL_LIMIT],
                horizon: HORIZON,
                has_cost: false,
            },
            world,
            cart,
            slider,
            steps: 0,
            rng: Rng::new(0),
        }
    }

    /// MuJoCo's generalized state: `([x, angle], [x_dot, angle_dot])`, the
    /// angle positive towards +x (rapier's rotation is the opposite sign).
    pub fn state(&self) -> ([f32; 2], [f32; 2]) {
        let (mb, _) = self
            .world
            .multibody_joints
            .get(self.slider)
            .expect("multibody");
        let link = |i: usize| mb.link(i).expect("link").joint().coords();
        let v = mb.generalized_velocity();
        // Link 0 is the fixed anchor, 1 the cart (coordinate x), 2 the pole (angle).
        ([link(1)[0], -link(2)[2]], [v[0], -v[1]])
    }

    /// Set the generalized state exactly (MuJoCo's `set_state`).
    pub fn set_state(&mut self, qpos: [f32; 2], qvel: [f32; 2]) {
        let (cur, _) = self.state();
        let (mb, _) = self
            .world
            .multibody_joints
            .get_mut(self.slider)
            .expect("multibody");
        // Displacements add to the coordinates: going through zero makes the
        // result exact (c + -c == 0, 0 + q == q) whatever came before.
        mb.apply_displacements(&[-cur[0], cur[1]]);
        mb.apply_displacements(&[qpos[0], -qpos[1]]);
        mb.generalized_velocity_mut()
            .copy_from_slice(&[qvel[0], -qvel[1]]);
        mb.forward_kinematics(&self.world.bodies, false);
        mb.update_rigid_bodies(&mut self.world.bodies, true);
    }

    fn write_obs(&self, obs: &mut [f32]) {
        let (q, v) = self.state();
        obs.copy_from_slice(&[q[0], q[1], v[0], v[1]]);
    }
}

impl Env for InvertedPendulum {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        if let Some(s) = seed {
            self.rng = Rng::new(s);
        }
        let mut noise = || self.rng.uniform_range(-RESET_NOISE, RESET_NOISE) as f32;
        let qpos = [noise(), noise()];
        let qvel = [noise(), noise()];
        self.set_state(qpos, qvel);
        self.steps = 0;
        self.write_obs(obs);
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Step {
        let force = GEAR * action[0].clamp(-CTRL_LIMIT, CTRL_LIMIT);
        let cart = &mut self.world.bodies[self.cart];
        cart.reset_forces(false);
        cart.add_force(Vector::new(force, 0.0), false);
        self.world.step();
        self.steps += 1;
        self.write_obs(obs);
        let terminated = self.is_terminal(obs);
        Step {
            reward: if terminated { 0.0 } else { 1.0 },
            cost: 0.0,
            terminated,
            truncated: !terminated && self.steps >= HORIZON,
        }
    }

    fn is_terminal(&self, obs: &[f32]) -> bool {
        !obs.iter().all(|x| x.is_finite()) || obs[1].abs() > HEALTHY_ANGLE
    }

    fn control_dt(&self) -> Option<f32> {
        Some(DT)
    }

    fn scene(&self) -> Option<Scene> {
        let ([x, angle], _) = self.state();
        let mut s = Scene::flat([0.0, 0.2], 2.6);
        s.capsule([-1.0, 0.0], [1.0, 0.0], 0.02, Color::RAIL);
        s.capsule([x - 0.1, 0.0], [x + 0.1, 0.0], 0.1, Color::BODY_DARK);
        let tip = [x + 0.6 * angle.sin(), 0.6 * angle.cos()];
        s.capsule([x, 0.0], tip, 0.049, Color::BODY);
        Some(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The cart-pole's equations of motion in MuJoCo's coordinates, with the
    /// same masses, inertia, offset centre of mass and joint damping:
    /// `M(q) qdd = F - b qd + (Coriolis and gravity)`, returned as qdd.
    fn cart_pole_accel(p: &CartPoleParams, q: [f64; 2], v: [f64; 2], force: f64) -> [f64; 2] {
        let (a, l) = (p.pole_com[0], p.pole_com[1]);
        let d = (a * a + l * l).sqrt();
        let psi = q[1] + a.atan2(l);
        let (mc, mp) = (p.cart_mass, p.pole_mass);
        let m11 = mc + mp;
        let m12 = mp * d * psi.cos();
        let m22 = p.pole_inertia + mp * d * d;
        let f1 = force - p.damping * v[0] + mp * d * psi.sin() * v[1] * v[1];
        let f2 = -p.damping * v[1] + mp * p.gravity * d * psi.sin();
        let det = m11 * m22 - m12 * m12;
        [(m22 * f1 - m12 * f2) / det, (m11 * f2 - m12 * f1) / det]
    }

    /// Integrate the ODE with RK4 at `h` for `duration` under a constant force.
    fn integrate(p: &CartPoleParams, state: &mut [f64; 4], force: f64, duration: f64, h: f64) {
        let f = |s: [f64; 4]| {
            let acc = cart_pole_accel(p, [s[0], s[1]], [s[2], s[3]], force);
            [s[2], s[3], acc[0], acc[1]]
        };
        let n = (duration / h).round() as usize;
        for _ in 0..n {
            let s = *state;
            let add = |s: [f64; 4], k: [f64; 4], c: f64| std::array::from_fn(|i| s[i] + c * k[i]);
            let k1 = f(s);
            let k2 = f(add(s, k1, h / 2.0));
            let k3 = f(add(s, k2, h / 2.0));
            let k4 = f(add(s, k3, h));
            for i in 0..4 {
                state[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
            }
        }
    }

    #[test]
    fn follows_the_cart_pole_ode() {
        let p = CartPoleParams::mujoco();
        let mut env = InvertedPendulum::new();
        let mut obs = [0.0f32; 4];
        env.reset(Some(0), &mut obs);
        let q0 = [0.05f32, 0.03];
        let v0 = [-0.1f32, 0.2];
        env.set_state(q0, v0);
        let mut ode = [q0[0] as f64, q0[1] as f64, v0[0] as f64, v0[1] as f64];
        let mut worst = [0.0f64; 4];
        let mut steps = 0;
        // The pole falls from 0.03 rad to the edge of the healthy range while
        // the cart is pushed back and forth (about 0.5 s).
        while ode[1].abs() < HEALTHY_ANGLE as f64 {
            let action = 0.2 * ((steps as f32) * 0.7).sin();
            env.step(&[action], &mut obs);
            integrate(&p, &mut ode, p.gear * action as f64, DT as f64, 1e-4);
            for i in 0..4 {
                worst[i] = worst[i].max((obs[i] as f64 - ode[i]).abs());
            }
            steps += 1;
        }
        eprintln!("{steps} steps; worst |rapier - ode|: {worst:?}; final ode {ode:?}");
        assert!(steps > 5, "{steps}");
        // Symplectic Euler at 5 ms is first order: the fall is about 2 % fast
        // by the edge of the range (0.0014 rad of 0.2, 0.016 rad/s of 0.78).
        assert!(worst[0] < 1e-3 && worst[1] < 2.5e-3, "{worst:?}");
        assert!(worst[2] < 3e-3 && worst[3] < 2.5e-2, "{worst:?}");
    }

    #[test]
    fn same_seed_same_trajectory_even_after_history() {
        let run = |env: &mut InvertedPendulum| {
            let mut obs = [0.0f32; 4];
            env.reset(Some(7), &mut obs);
            let mut out = vec![obs.map(f32::to_bits)];
            for t in 0..50 {
                let s = env.step(&[((t * 13 % 7) as f32 - 3.0) * 0.05], &mut obs);
                out.push(obs.map(f32::to_bits));
                if s.terminated {
                    break;
                }
            }
            out
        };
        let mut fresh = InvertedPendulum::new();
        let mut used = InvertedPendulum::new();
        let mut obs = [0.0f32; 4];
        used.reset(Some(1), &mut obs);
        for _ in 0..200 {
            if used.step(&[3.0], &mut obs).terminated {
                used.reset(None, &mut obs);
            }
        }
        assert_eq!(run(&mut fresh), run(&mut used));
    }

    #[test]
    fn zero_force_pole_falls_and_terminates() {
        let mut env = InvertedPendulum::new();
        let mut obs = [0.0f32; 4];
        env.reset(Some(3), &mut obs);
        env.set_state([0.0, 0.02], [0.0, 0.0]);
        let mut steps = 0;
        loop {
            let s = env.step(&[0.0], &mut obs);
            steps += 1;
            assert!(!s.truncated);
            if s.terminated {
                assert_eq!(s.reward, 0.0);
                break;
            }
            assert_eq!(s.reward, 1.0);
            assert!(steps < 100, "the pole should fall within 4 s");
        }
        assert!(obs[1] > 0.2, "it falls the way it leaned: {obs:?}");
        // The cart recoils the other way.
        assert!(obs[0] < 0.0, "{obs:?}");
        assert!(env.is_terminal(&obs));
        assert!(!env.is_terminal(&[0.0, 0.1, 0.0, 0.0]));
        assert!(env.is_terminal(&[f32::NAN, 0.0, 0.0, 0.0]));
    }

    #[test]
    fn a_linear_controller_balances_for_the_whole_episode() {
        let mut env = InvertedPendulum::new();
        let mut obs = [0.0f32; 4];
        env.reset(Some(11), &mut obs);
        let mut ret = 0.0;
        for t in 1..=HORIZON {
            // Discrete LQR gains for the linearised model (Q = diag(1, 10, 0.1, 0.1), R = 1).
            let a = 0.72 * obs[0] + 6.83 * obs[1] + 0.92 * obs[2] + 1.08 * obs[3];
            let s = env.step(&[a], &mut obs);
            ret += s.reward;
            assert!(!s.terminated, "fell at step {t}: {obs:?}");
            assert_eq!(s.truncated, t == HORIZON);
        }
        assert_eq!(ret, 1000.0);
        assert!(obs[0].abs() < 0.1 && obs[1].abs() < 0.02, "{obs:?}");
    }

    #[test]
    fn slider_stops_at_its_range() {
        let mut env = InvertedPendulum::new();
        let mut obs = [0.0f32; 4];
        env.reset(Some(0), &mut obs);
        // Push hard with the pole held upright by resetting it each step.
        for _ in 0..50 {
            env.step(&[3.0], &mut obs);
            let (q, v) = env.state();
            env.set_state([q[0], 0.0], [v[0], 0.0]);
        }
        assert!(obs[0] > 0.9 && obs[0] < 1.05, "{obs:?}");
    }

    #[test]
    fn reset_noise_is_small_and_seeded() {
        let mut env = InvertedPendulum::new();
        let mut a = [0.0f32; 4];
        let mut b = [0.0f32; 4];
        env.reset(Some(5), &mut a);
        assert!(a.iter().all(|x| x.abs() <= 0.01));
        env.reset(None, &mut b);
        assert_ne!(a, b);
        env.reset(Some(5), &mut b);
        assert_eq!(a, b);
    }
}
