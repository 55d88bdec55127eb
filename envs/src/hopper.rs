//! Gymnasium's Hopper-v5 (MuJoCo `hopper.xml`) on rapier2d.
//!
//! The model, transcribed: a torso capsule (radius 0.05, half-length 0.2)
//! at height 1.25, thigh, leg and foot below it with MuJoCo's positions,
//! ranges (thigh and leg [-150, 0] deg, foot [-45, 45] deg), armature 1,
//! damping 1 and gear 200; friction 1 against the floor (2 for the foot);
//! masses from the geoms at density 1000; timestep 0.002 with frame skip 4
//! (an env step is 0.008 s).
//!
//! Observation (11): `qpos[1..]` (torso height, torso angle, three joint
//! angles) then `qvel` (6) clipped to [-10, 10]. Action (3) in [-1, 1].
//! Reward: forward velocity + 1 while healthy - 0.001 |a|^2. Healthy: the
//! height above 0.7, |angle| below 0.2 and every entry of the state but x
//! and z inside (-100, 100); the episode terminates when unhealthy (no
//! healthy bonus on that step) and is truncated at 1000 steps. Reset: qpos
//! and qvel + U(-5e-3, 5e-3).
//!
//! Joint limits and floor contacts are MuJoCo's soft constraints
//! ([`crate::planar::MujocoSoft`]: limits with MuJoCo's default solref and
//! solimp, contacts with hopper.xml's solimp .8 .8 .01 and the pair margin 0.002),
//! emulated on rapier's rigid ones (see [`model`]). Where it differs from
//! MuJoCo: rapier's friction is rigid Coulomb where MuJoCo's is soft too,
//! and a contact's push back out after a landing is rapier's penetration
//! correction, without MuJoCo's rebound velocity; rapier steps symplectic
//! Euler ([`REPS`] pipeline steps of 2 ms) where MuJoCo steps RK4 at 2 ms; the
//! hopper's geoms do not collide with each other (MuJoCo's non-adjacent
//! self-contacts, e.g. foot against thigh, are absent). [`Env::is_terminal`]
//! sees clipped velocities, so it cannot apply the |v| < 100 part.

use saferl_num::rng::Rng;

use crate::planar::{Capsule, Hinge, Link, Model, MujocoContact, MujocoSoft, PlanarBody, Softness};
use crate::{Env, EnvSpec, Step};

pub const DT: f32 = 0.002 * 4.0;
/// Pipeline steps of 2 ms per env step (one solver substep each): the
/// limits' motors and the contacts' targets are set from the state every
/// 2 ms, as MuJoCo's solver sees it.
pub const REPS: usize = 4;
const HORIZON: usize = 1000;
const CTRL_COST: f32 = 1e-3;
const HEALTHY_REWARD: f32 = 1.0;
const RESET_NOISE: f64 = 5e-3;
const VEL_CLIP: f32 = 10.0;
// What the soft constraints were measured to do (issue 12;
// `scripts/compare_mujoco_dynamics.py --env hopper --only onestep impact
// --n 500`, mean relative one-step velocity errors with a floor contact /
// none / lifted 1 m): rigid limits 0.5 with a joint at a limit; compliant
// limits (a 20 Hz / damping ratio 1 spring, the hopper's before; 300
// states) 0.54 / 0.46 / 0.17; MuJoCo's limits 0.43 / 0.43 / 0.05; with
// MuJoCo's contacts too 0.36 / 0.10 / 0.05. Dropped onto the floor at 1 m/s,
// MuJoCo's hopper slows to -0.71, -0.43, -0.22, -0.07 m/s over four 8 ms
// steps; rapier's rigid contact stopped it within the first, these soft
// contacts give -0.62, -0.33, -0.12, 0.0.

/// The MJCF of `hopper.xml` (Hopper-v5).
pub fn model() -> Model {
    let deg = std::f64::consts::PI / 180.0;
    let hinge = |pos: [f64; 2], range_deg: [f64; 2]| Hinge {
        pos,
        axis_y: -1.0,
        range: [range_deg[0] * deg, range_deg[1] * deg],
        damping: 1.0,
        stiffness: 0.0,
        armature: 1.0,
        gear: 200.0,
    };
    // MuJoCo takes the larger friction of a pair: the floor's default 1
    // beats the body geoms' 0.9; the foot's 2 beats the floor's.
    let body_friction = 1.0;
    Model {
        torso_height: 1.25,
        rootz_ref: 1.25,
        torso: vec![Capsule::centred([0.0, 0.0], 0.0, 0.2, 0.05, body_friction)],
        links: vec![
            Link {
                name: "thigh",
                parent: 0,
                pos: [0.0, -0.2],
                hinge: hinge([0.0, 0.0], [-150.0, 0.0]),
                geoms: vec![Capsule::centred(
                    [0.0, -0.225],
                    0.0,
                    0.225,
                    0.05,
                    body_friction,
                )],
            },
            Link {
                name: "leg",
                parent: 1,
                pos: [0.0, -0.7],
                hinge: hinge([0.0, 0.25], [-150.0, 0.0]),
                geoms: vec![Capsule::centred([0.0, 0.0], 0.0, 0.25, 0.04, body_friction)],
            },
            Link {
                name: "foot",
                parent: 2,
                pos: [0.13, -0.35],
                hinge: hinge([-0.13, 0.1], [-45.0, 45.0]),
                // quat="0.7071 0 -0.7071 0": turned -90 deg about y, lying along -x.
                geoms: vec![Capsule::centred(
                    [-0.065, 0.1],
                    -std::f64::consts::FRAC_PI_2,
                    0.195,
                    0.06,
                    2.0,
                )],
            },
        ],
        density: crate::mjcf::DENSITY,
        total_mass: None,
        dt: DT,
        reps: REPS,
        substeps: 1,
        softness: Softness {
            mujoco_limit: Some(MujocoSoft::default()),
            // hopper.xml's solimp; MuJoCo's pair margin: the sum of the
            // floor's and the geom's 0.001 (its contacts' `includemargin`
            // reads 0.002).
            mujoco_contact: Some(MujocoContact::new([0.8, 0.8, 0.01], 0.002).pyramidal()),
            ..Softness::default()
        },
    }
}

/// Hop forward on one leg without falling (MuJoCo Hopper-v5).
pub struct Hopper {
    spec: EnvSpec,
    body: PlanarBody,
    qpos: Vec<f32>,
    qvel: Vec<f32>,
    steps: usize,
    rng: Rng,
}

impl Default for Hopper {
    fn default() -> Self {
        Self::new()
    }
}

impl Hopper {
    pub fn new() -> Self {
        let body = PlanarBody::new(&model());
        let n = body.nq();
        let inf = f32::INFINITY;
        let mut obs_low = vec![-inf; 2 * n - 1];
        let mut obs_high = vec![inf; 2 * n - 1];
        for i in n - 1..2 * n - 1 {
            obs_low[i] = -VEL_CLIP;
            obs_high[i] = VEL_CLIP;
        }
        Hopper {
            spec: EnvSpec {
                name: "hopper".into(),
                obs_dim: 2 * n - 1,
                act_dim: n - 3,
                obs_low,
                obs_high,
                act_low: vec![-1.0; n - 3],
                act_high: vec![1.0; n - 3],
                horizon: HORIZON,
                has_cost: false,
            },
            body,
            qpos: vec![0.0; n],
            qvel: vec![0.0; n],
            steps: 0,
            rng: Rng::new(0),
        }
    }

    pub fn body(&self) -> &PlanarBody {
        &self.body
    }

    pub fn set_state(&mut self, qpos: &[f32], qvel: &[f32]) {
        self.body.set_state(qpos, qvel);
        self.body.qpos(&mut self.qpos);
        self.body.qvel(&mut self.qvel);
    }

    /// Gymnasium's `is_healthy`, on the unclipped state.
    fn is_healthy(&self) -> bool {
        let (z, angle) = (self.qpos[1], self.qpos[2]);
        let state_ok = self.qpos[2..]
            .iter()
            .chain(&self.qvel)
            .all(|x| x.abs() < 100.0);
        state_ok && z > 0.7 && angle.abs() < 0.2
    }

    fn write_obs(&mut self, obs: &mut [f32]) {
        self.body.qpos(&mut self.qpos);
        self.body.qvel(&mut self.qvel);
        let n = self.qpos.len();
        obs[..n - 1].copy_from_slice(&self.qpos[1..]);
        for (o, v) in obs[n - 1..].iter_mut().zip(&self.qvel) {
            *o = v.clamp(-VEL_CLIP, VEL_CLIP);
        }
    }
}

impl Env for Hopper {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        if let Some(s) = seed {
            self.rng = Rng::new(s);
        }
        let n = self.qpos.len();
        let mut noise = || self.rng.uniform_range(-RESET_NOISE, RESET_NOISE) as f32;
        let mut qpos: Vec<f32> = (0..n).map(|_| noise()).collect();
        qpos[1] += 1.25;
        let qvel: Vec<f32> = (0..n).map(|_| noise()).collect();
        self.body.set_state(&qpos, &qvel);
        self.steps = 0;
        self.write_obs(obs);
    }

    fn step(&mut self, action: &[f32], obs: &mut [f32]) -> Step {
        let x_before = self.qpos[0];
        self.body.step(action);
        self.steps += 1;
        self.write_obs(obs);
        let x_velocity = (self.qpos[0] - x_before) / DT;
        let healthy = self.is_healthy();
        let ctrl_cost: f32 = CTRL_COST
            * action
                .iter()
                .map(|a| a.clamp(-1.0, 1.0).powi(2))
                .sum::<f32>();
        let bonus = if healthy { HEALTHY_REWARD } else { 0.0 };
        Step {
            reward: x_velocity + bonus - ctrl_cost,
            cost: 0.0,
            terminated: !healthy,
            truncated: healthy && self.steps >= HORIZON,
        }
    }

    fn is_terminal(&self, obs: &[f32]) -> bool {
        let (z, angle) = (obs[0], obs[1]);
        let finite = obs.iter().all(|x| x.is_finite());
        let state_ok = obs[1..5].iter().all(|x| x.abs() < 100.0);
        !(finite && state_ok && z > 0.7 && angle.abs() < 0.2)
    }

    fn control_dt(&self) -> Option<f32> {
        Some(DT)
    }

    fn scene(&self) -> Option<crate::scene::Scene> {
        Some(self.body.scene(0.8, 3.2))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_action_falls_over_and_terminates_like_mujoco() {
        let mut env = Hopper::new();
        let mut obs = vec![0.0; 11];
        env.reset(Some(0), &mut obs);
        let mut q = vec![0.0; 6];
        q[1] = 1.25;
        env.set_state(&q, &[0.0; 6]);
        let mut steps = 0;
        loop {
            let s = env.step(&[0.0; 3], &mut obs);
            steps += 1;
            if steps == 1 {
                // Free fall over 8 ms, as MuJoCo gives (1.2497).
                assert!((obs[0] - 1.2497).abs() < 2e-4, "{obs:?}");
            }
            if s.terminated {
                // No healthy bonus on the terminating step (v5).
                assert!(s.reward < 0.5, "{}", s.reward);
                break;
            }
            assert!(steps < 400, "the hopper should topple: {obs:?}");
        }
        eprintln!("hopper toppled after {steps} steps: {obs:?}");
        // MuJoCo (Hopper-v5, no noise) terminates at step 141 with the torso
        // tilted past 0.2 rad; here at 217 (227 with the compliant limits
        // the hopper had before MuJoCo's, 180 with rigid ones): falling out
        // of an unstable balance takes a different number of steps.
        assert!((100..=250).contains(&steps), "{steps}");
        assert!(obs[1].abs() >= 0.2 || obs[0] <= 0.7);
        assert!(env.is_terminal(&obs));
    }

    #[test]
    fn energy_stays_bounded_under_random_actions() {
        let mut env = Hopper::new();
        let mut obs = vec![0.0; 11];
        env.reset(Some(4), &mut obs);
        let mut rng = Rng::new(5);
        let mut worst = 0.0f32;
        for _ in 0..1000 {
            let a: Vec<f32> = (0..3).map(|_| rng.uniform_f32(-1.0, 1.0)).collect();
            let s = env.step(&a, &mut obs);
            worst = worst.max(env.body().kinetic_energy());
            if s.terminated || s.truncated {
                env.reset(None, &mut obs);
            }
        }
        // MuJoCo's hopper peaks at about 50 J under random actions.
        assert!(
            worst.is_finite() && worst < 150.0,
            "max kinetic energy {worst}"
        );
    }
}
