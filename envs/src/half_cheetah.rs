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
//! symplectic Euler with [`SUBSTEPS`] substeps of 0.01 s (MuJoCo: Euler at
//! 0.01 s), so the step size matches.

use saferl_num::rng::Rng;

use crate::planar::{Capsule, Hinge, Link, Model, PlanarBody, Softness};
use crate::{Env, EnvSpec, Step};

pub const DT: f32 = 0.01 * 5.0;
/// Rapier pipeline steps per env step, and solver substeps per pipeline step:
/// five substeps of 0.01 s reproduce MuJoCo's Euler steps (a free fall over
/// one env step matches to 1e-5 m; four substeps are 20 % faster but fall
/// 4 % further per step and flip the test gait).
pub const REPS: usize = 1;
pub const SUBSTEPS: usize = 5;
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
        softness: Softness::default(),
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

    #[test]
    fn an_open_loop_gait_runs_forward_upright() {
        let mut env = HalfCheetah::new();
        let mut obs = vec![0.0; 17];
        env.reset(Some(2), &mut obs);
        // Back and front legs out of phase by 3/4 pi at 10 rad/s, back foot
        // reversed (found by a small search over frequencies, phases and signs).
        let (ret, tilt) = rollout(&mut env, 200, |t| {
            let s = (10.0 * t as f32 * DT).sin();
            let c = (10.0 * t as f32 * DT + 0.75 * std::f32::consts::PI).sin();
            [s, s, -s, c, c, c]
        });
        let mut q = vec![0.0; 9];
        env.body().qpos(&mut q);
        assert!(q[0] > 8.0, "x after 10 s: {q:?}");
        assert!(ret > 150.0 && tilt < 0.6, "return {ret}, tilt {tilt}");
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
