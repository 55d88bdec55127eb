//! Gymnasium's Walker2d-v5 (MuJoCo `walker2d_v5.xml`) on rapier2d.
//!
//! The model, transcribed: a torso capsule (radius 0.05, half-length 0.2)
//! at height 1.25 and two identical legs (thigh, leg, foot) with MuJoCo's
//! positions, ranges (thigh and leg [-150, 0] deg, foot [-45, 45] deg),
//! armature 0.01, damping 0.1 and gear 100; friction 0.9 against the floor
//! (1.9 for the feet, v5's value); masses from the geoms at density 1000;
//! timestep 0.002 with frame skip 4 (an env step is 0.008 s).
//!
//! Observation (17): `qpos[1..]` (torso height, torso angle, six joint
//! angles) then `qvel` (9) clipped to [-10, 10]. Action (6) in [-1, 1]
//! (right thigh, leg, foot, then left). Reward: forward velocity + 1 while
//! healthy - 0.001 |a|^2. Healthy: 0.8 < height < 2 and |angle| < 1; the
//! episode terminates when unhealthy (no healthy bonus on that step) and is
//! truncated at 1000 steps. Reset: qpos and qvel + U(-5e-3, 5e-3).
//!
//! Joint limits and floor contacts are MuJoCo's soft constraints with its
//! default solref and solimp ([`crate::planar::MujocoSoft`], the comment
//! under [`REPS`]). Where it differs from MuJoCo: rapier's friction is
//! rigid Coulomb where MuJoCo's is soft too, and a contact's push back out
//! after a landing is rapier's penetration correction, without MuJoCo's
//! rebound velocity; rapier steps
//! symplectic Euler ([`REPS`] pipeline steps of 1 ms, two per MuJoCo step)
//! where MuJoCo steps RK4 at 2 ms.

use saferl_num::rng::Rng;

use crate::planar::{Capsule, Hinge, Link, Model, MujocoContact, MujocoSoft, PlanarBody, Softness};
use crate::{Env, EnvSpec, Step};

pub const DT: f32 = 0.002 * 4.0;
/// Pipeline steps of 1 ms per env step (one solver substep each), two per
/// 2 ms MuJoCo step, the constraint problem solved before each: Euler with
/// the forces held over 1 ms comes nearer MuJoCo's RK4 than over 2 ms.
/// Mean relative one-step velocity error against Walker2d-v5
/// (`compare_mujoco_dynamics.py --env walker2d --only onestep --n 500`,
/// floor contact / none): 0.097 / 0.083 at 2 ms, 0.044 / 0.037 at 1 ms
/// (`results/envs/onestep-walker2d-constraints{,-reps8}.json`), for about
/// half the env's steps/s (issue 12).
pub const REPS: usize = 8;
// In 96 % of the states the walker visits some hinge is within 0.05 rad of
// the end of its range (thigh and leg rest at 0, their upper limit), so its
// limits are most of its dynamics. Measured with `scripts/compare_mujoco_dynamics.py
// --env walker2d --only onestep --n 500` (issue 12, mean relative one-step
// velocity error against MuJoCo, floor contact / none / lifted 1 m): rapier's
// rigid limits 0.63 / 0.70 / 0.62; compliant ones (20 Hz, damping ratio 2,
// as the hopper's) 0.31 / 0.26 / 0.23; MuJoCo's own soft limits
// (`MujocoSoft`) 0.27 / 0.21 / 0.12. Lifted with every hinge clear of its
// range the error is 0.011: mass, inertia, gear, damping and armature agree.
// SAC (seed 0, 200k steps) on rapier / in MuJoCo's Walker2d-v5: 782 / 424
// with these limits, 2281 / 620 rigid, 1310 / 281 compliant: the transfer
// ratio doubles (results/transfer/walker2d-*.json).
const HORIZON: usize = 1000;
const CTRL_COST: f32 = 1e-3;
const HEALTHY_REWARD: f32 = 1.0;
const RESET_NOISE: f64 = 5e-3;
const VEL_CLIP: f32 = 10.0;

/// The MJCF of `walker2d_v5.xml`.
pub fn model() -> Model {
    let deg = std::f64::consts::PI / 180.0;
    let hinge = |pos: [f64; 2], range_deg: [f64; 2]| Hinge {
        pos,
        axis_y: -1.0,
        range: [range_deg[0] * deg, range_deg[1] * deg],
        damping: 0.1,
        stiffness: 0.0,
        armature: 0.01,
        gear: 100.0,
    };
    // MuJoCo takes the larger friction of a pair: the body geoms' 0.9 beats
    // the floor's 0.7, and so do the feet's 1.9.
    let (body_friction, foot_friction) = (0.9, 1.9);
    let leg = |first: usize, side: &'static [&'static str; 3]| {
        vec![
            Link {
                name: side[0],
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
                name: side[1],
                parent: first,
                pos: [0.0, -0.7],
                hinge: hinge([0.0, 0.25], [-150.0, 0.0]),
                geoms: vec![Capsule::centred([0.0, 0.0], 0.0, 0.25, 0.04, body_friction)],
            },
            Link {
                name: side[2],
                parent: first + 1,
                pos: [0.2, -0.35],
                hinge: hinge([-0.2, 0.1], [-45.0, 45.0]),
                // quat="0.7071 0 -0.7071 0": turned -90 deg about y, lying along -x.
                geoms: vec![Capsule::centred(
                    [-0.1, 0.1],
                    -std::f64::consts::FRAC_PI_2,
                    0.1,
                    0.06,
                    foot_friction,
                )],
            },
        ]
    };
    let mut links = leg(1, &["thigh", "leg", "foot"]);
    links.extend(leg(4, &["thigh_left", "leg_left", "foot_left"]));
    Model {
        torso_height: 1.25,
        rootz_ref: 1.25,
        torso: vec![Capsule::centred([0.0, 0.0], 0.0, 0.2, 0.05, body_friction)],
        links,
        density: crate::mjcf::DENSITY,
        total_mass: None,
        dt: DT,
        reps: REPS,
        substeps: 1,
        softness: Softness {
            mujoco_limit: Some(MujocoSoft::default()),
            mujoco_contact: Some(MujocoContact::default().pyramidal()),
            ..Softness::default()
        },
    }
}

/// Walk forward on two legs without falling (MuJoCo Walker2d-v5).
pub struct Walker2d {
    spec: EnvSpec,
    body: PlanarBody,
    qpos: Vec<f32>,
    qvel: Vec<f32>,
    steps: usize,
    rng: Rng,
}

impl Default for Walker2d {
    fn default() -> Self {
        Self::new()
    }
}

impl Walker2d {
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
        Walker2d {
            spec: EnvSpec {
                name: "walker2d".into(),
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

    /// Gymnasium's `is_healthy`.
    fn is_healthy(&self) -> bool {
        let (z, angle) = (self.qpos[1], self.qpos[2]);
        z > 0.8 && z < 2.0 && angle.abs() < 1.0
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

impl Env for Walker2d {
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
        // NaN compares false, so a non-finite height or angle is terminal.
        !(z > 0.8 && z < 2.0 && angle.abs() < 1.0)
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
    fn zero_action_collapses_and_terminates_like_mujoco() {
        let mut env = Walker2d::new();
        let mut obs = vec![0.0; 17];
        env.reset(Some(0), &mut obs);
        let mut q = vec![0.0; 9];
        q[1] = 1.25;
        env.set_state(&q, &[0.0; 9]);
        let mut steps = 0;
        loop {
            let s = env.step(&[0.0; 6], &mut obs);
            steps += 1;
            if steps == 1 {
                // Free fall over 8 ms, as MuJoCo gives (1.2497).
                assert!((obs[0] - 1.2497).abs() < 2e-4, "{obs:?}");
            }
            if s.terminated {
                break;
            }
            assert!(steps < 400, "the walker should collapse: {obs:?}");
        }
        eprintln!("walker collapsed after {steps} steps: {obs:?}");
        // MuJoCo (Walker2d-v5, no noise) terminates at step 135 with the torso
        // down to 0.79 m, knees folded to the limit.
        assert!((90..=220).contains(&steps), "{steps}");
        assert!(obs[0] <= 0.8 || obs[1].abs() >= 1.0, "{obs:?}");
        assert!(env.is_terminal(&obs));
    }

    #[test]
    fn energy_stays_bounded_under_random_actions() {
        let mut env = Walker2d::new();
        let mut obs = vec![0.0; 17];
        env.reset(Some(4), &mut obs);
        let mut rng = Rng::new(5);
        let mut worst = 0.0f32;
        for _ in 0..1000 {
            let a: Vec<f32> = (0..6).map(|_| rng.uniform_f32(-1.0, 1.0)).collect();
            let s = env.step(&a, &mut obs);
            worst = worst.max(env.body().kinetic_energy());
            if s.terminated || s.truncated {
                env.reset(None, &mut obs);
            }
        }
        // MuJoCo's walker peaks at about 150 J under random actions.
        assert!(
            worst.is_finite() && worst < 300.0,
            "max kinetic energy {worst}"
        );
    }
}
