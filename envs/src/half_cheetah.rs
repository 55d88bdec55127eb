//! Gymnasium's HalfCheetah-v5 (MuJoCo `half_cheetah.xml`) on rapier2d.
//!
//! The model, transcribed: torso capsule from x = -0.5 to 0.5 and a head,
//! back and front thigh/shin/foot with MuJoCo's ranges, joint stiffness and
//! damping, armature 0.1, gears (120, 90, 60, 120, 60, 30), friction 0.4,
//! masses from the geoms scaled to `settotalmass="14"`, timestep 0.01 with
//! frame skip 5 (an env step is 0.05 s).
//!
//! Observation (17): `qpos[1..]` (rootz, rooty, six hinge angles) then `qvel`
//! (9). Action (6): motor controls in [-1, 1]. Reward: forward velocity of
//! the torso (x displacement / 0.05 s) - 0.1 |a|^2. Never terminates;
//! truncated at 1000 steps. Reset: qpos + U(-0.1, 0.1), qvel + 0.1 N(0, 1).
//!
//! Where it differs from MuJoCo: rapier's contacts and joint limits are
//! stiff constraints where MuJoCo's are soft (solref 0.02); rapier steps
//! symplectic Euler in [`REPS`] steps of 0.01 s (MuJoCo: Euler at 0.01 s),
//! so the step size matches.

use saferl_num::rng::Rng;

use crate::planar::{Capsule, Hinge, Link, Model, MujocoContact, PlanarBody, Softness};
use crate::{Env, EnvSpec, Step};

pub const DT: f32 = 0.01 * 5.0;
/// Rapier pipeline steps per env step, and solver substeps per pipeline step:
/// five steps of 0.01 s reproduce MuJoCo's Euler steps (a free fall over one
/// env step matches to 1e-5 m); each finds its contacts anew and evaluates
/// the joint springs, explicit as MuJoCo's, as MuJoCo's steps do. Against
/// one pipeline step of five substeps (contacts found once per 0.05 s; 1.6x
/// faster) the one-step velocity error against MuJoCo falls from 19 % to
/// 8 % of MuJoCo's velocity change with the feet on the floor
/// (`scripts/compare_mujoco_dynamics.py`, `SAFERL_STEPS` of the `dynamics`
/// example).
pub const REPS: usize = 5;
pub const SUBSTEPS: usize = 1;
const HORIZON: usize = 1000;
const CTRL_COST: f32 = 0.1;
const RESET_NOISE: f64 = 0.1;
const FRICTION: f32 = 0.4;
const R: f64 = 0.046;

/// The MJCF of `half_cheetah.xml`.
pub fn model() -> Model {
    let hinge = |range: [f64; 2], damping: f64, stiffness: f64, gear: f64| Hinge {
        pos: [0.0, 0.0],
        axis_y: 1.0,
        range,
        damping,
        stiffness,
        armature: 0.1,
        gear,
    };
    let geom =
        |pos: [f64; 2], angle: f64, half: f64| Capsule::centred(pos, angle, half, R, FRICTION);
    let link = |name, parent, pos, hinge, g| Link {
        name,
        parent,
        pos,
        hinge,
        geoms: vec![g],
    };
    Model {
        torso_height: 0.7,
        rootz_ref: 0.0,
        torso: vec![
            Capsule::fromto([-0.5, 0.0], [0.5, 0.0], R, FRICTION),
            geom([0.6, 0.1], 0.87, 0.15),
        ],
        links: vec![
            link(
                "bthigh",
                0,
                [-0.5, 0.0],
                hinge([-0.52, 1.05], 6.0, 240.0, 120.0),
                geom([0.1, -0.13], -3.8, 0.145),
            ),
            link(
                "bshin",
                1,
                [0.16, -0.25],
                hinge([-0.785, 0.785], 4.5, 180.0, 90.0),
                geom([-0.14, -0.07], -2.03, 0.15),
            ),
            link(
                "bfoot",
                2,
                [-0.28, -0.14],
                hinge([-0.4, 0.785], 3.0, 120.0, 60.0),
                geom([0.03, -0.097], -0.27, 0.094),
            ),
            link(
                "fthigh",
                0,
                [0.5, 0.0],
                hinge([-1.0, 0.7], 4.5, 180.0, 120.0),
                geom([-0.07, -0.12], 0.52, 0.133),
            ),
            link(
                "fshin",
                4,
                [-0.14, -0.24],
                hinge([-1.2, 0.87], 3.0, 120.0, 60.0),
                geom([0.065, -0.09], -0.6, 0.106),
            ),
            link(
                "ffoot",
                5,
                [0.13, -0.18],
                hinge([-0.5, 0.5], 1.5, 60.0, 30.0),
                geom([0.045, -0.07], -0.6, 0.07),
            ),
        ],
        density: crate::mjcf::DENSITY,
        total_mass: Some(14.0),
        dt: DT,
        reps: REPS,
        substeps: SUBSTEPS,
        // half_cheetah.xml's geoms: solimp 0 .8 .01, solref .02 1, margin 0.
        softness: Softness {
            mujoco_contact: Some(MujocoContact::new([0.0, 0.8, 0.01], 0.0)),
            ..Softness::default()
        },
    }
}

/// Run forward with a planar cheetah (MuJoCo HalfCheetah-v5).
pub struct HalfCheetah {
    spec: EnvSpec,
    body: PlanarBody,
    qpos: Vec<f32>,
    qvel: Vec<f32>,
    steps: usize,
    rng: Rng,
}

impl Default for HalfCheetah {
    fn default() -> Self {
        Self::new()
    }
}

impl HalfCheetah {
    pub fn new() -> Self {
        let body = PlanarBody::new(&model());
        let n = body.nq();
        let inf = f32::INFINITY;
        HalfCheetah {
            spec: EnvSpec {
                name: "half-cheetah".into(),
                obs_dim: 2 * n - 1,
                act_dim: n - 3,
                obs_low: vec![-inf; 2 * n - 1],
                obs_high: vec![inf; 2 * n - 1],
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
    }

    fn write_obs(&mut self, obs: &mut [f32]) {
        self.body.qpos(&mut self.qpos);
        self.body.qvel(&mut self.qvel);
        let n = self.qpos.len();
        obs[..n - 1].copy_from_slice(&self.qpos[1..]);
        obs[n - 1..].copy_from_slice(&self.qvel);
    }
}

impl Env for HalfCheetah {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        if let Some(s) = seed {
            self.rng = Rng::new(s);
        }
        let n = self.qpos.len();
        let qpos: Vec<f32> = (0..n)
            .map(|_| self.rng.uniform_range(-RESET_NOISE, RESET_NOISE) as f32)
            .collect();
        let qvel: Vec<f32> = (0..n)
            .map(|_| (RESET_NOISE * self.rng.normal()) as f32)
            .collect();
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
        let ctrl_cost: f32 = CTRL_COST
            * action
                .iter()
                .map(|a| a.clamp(-1.0, 1.0).powi(2))
                .sum::<f32>();
        Step {
            reward: x_velocity - ctrl_cost,
            cost: 0.0,
            terminated: false,
            truncated: self.steps >= HORIZON,
        }
    }

    fn control_dt(&self) -> Option<f32> {
        Some(DT)
    }

    fn scene(&self) -> Option<crate::scene::Scene> {
        Some(self.body.scene(0.45, 3.0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rollout(
        env: &mut HalfCheetah,
        steps: usize,
        policy: impl Fn(usize) -> [f32; 6],
    ) -> (f32, f32) {
        let mut obs = vec![0.0; env.spec().obs_dim];
        let (mut ret, mut tilt) = (0.0, 0.0f32);
        for t in 0..steps {
            let s = env.step(&policy(t), &mut obs);
            assert!(obs.iter().all(|x| x.is_finite()), "step {t}: {obs:?}");
            assert!(!s.terminated);
            ret += s.reward;
            tilt = tilt.max(obs[1].abs());
        }
        (ret, tilt)
    }

    #[test]
    fn zero_action_settles_on_its_legs_like_mujoco() {
        let mut env = HalfCheetah::new();
        let mut obs = vec![0.0; 17];
        env.reset(Some(0), &mut obs);
        env.set_state(&[0.0; 9], &[0.0; 9]);
        rollout(&mut env, 1, |_| [0.0; 6]);
        let mut q = vec![0.0; 9];
        env.body().qpos(&mut q);
        // One free-fall step of 5 x 0.01 s, as MuJoCo gives (-0.0147).
        assert!((q[1] + 0.0147).abs() < 2e-4, "{q:?}");
        rollout(&mut env, 100, |_| [0.0; 6]);
        env.body().qpos(&mut q);
        let mut v = vec![0.0; 9];
        env.body().qvel(&mut v);
        // MuJoCo rests at rootz -0.132, rooty 0.052 (its soft contacts sink
        // the geoms about 2 cm deeper than rapier's).
        assert!(q[1] < -0.09 && q[1] > -0.14, "{q:?}");
        assert!(q[2] > 0.02 && q[2] < 0.07, "{q:?}");
        assert!(v.iter().all(|x| x.abs() < 1e-2), "at rest: {v:?}");
    }

    /// One step from the initial pose at rest (in the air) with one motor at
    /// full control: the joint velocities MuJoCo's HalfCheetah-v5 reaches
    /// (MuJoCo 4.1.0, `scripts/compare_mujoco_dynamics.py --only first`).
    /// The joint springs carry most of the torque by the end of the step;
    /// rapier's implicit spring fell 12-16 % short on the driven joint.
    #[test]
    fn one_driven_step_matches_mujoco() {
        const MUJOCO: [(usize, [f32; 9]); 3] = [
            (
                0,
                [
                    0.60732, -0.52768, -0.79941, 7.45415, -1.3417, -0.51092, 0.94131, 0.6576,
                    0.17947,
                ],
            ),
            (
                2,
                [
                    0.03397, -0.48084, -0.05551, -0.31141, -0.3051, 9.16577, 0.07158, 0.05301,
                    0.01086,
                ],
            ),
            (
                5,
                [
                    0.00453, -0.4798, -0.06945, 0.03726, 0.03561, 0.00312, -0.285, -0.26327,
                    7.71042,
                ],
            ),
        ];
        let mut env = HalfCheetah::new();
        let mut obs = vec![0.0; 17];
        for (motor, want) in MUJOCO {
            env.reset(Some(0), &mut obs);
            env.set_state(&[0.0; 9], &[0.0; 9]);
            let mut a = [0.0; 6];
            a[motor] = 1.0;
            env.step(&a, &mut obs);
            let mut v = vec![0.0; 9];
            env.body().qvel(&mut v);
            let driven = 3 + motor;
            assert!(
                (v[driven] / want[driven] - 1.0).abs() < 0.02,
                "motor {motor}: {v:?} vs {want:?}"
            );
            let worst = v
                .iter()
                .zip(want)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(worst < 0.15, "motor {motor}: {v:?} vs {want:?}");
        }
    }

    #[test]
    fn energy_stays_bounded_under_random_actions() {
        let mut env = HalfCheetah::new();
        let mut obs = vec![0.0; 17];
        env.reset(Some(4), &mut obs);
        let mut rng = Rng::new(5);
        let mut worst = 0.0f32;
        for _ in 0..1000 {
            let a: Vec<f32> = (0..6).map(|_| rng.uniform_f32(-1.0, 1.0)).collect();
            env.step(&a, &mut obs);
            worst = worst.max(env.body().kinetic_energy());
        }
        // 14 kg moving at a few m/s: tens of joules, not thousands.
        assert!(
            worst.is_finite() && worst < 200.0,
            "max kinetic energy {worst}"
        );
    }
}
