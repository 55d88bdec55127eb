//! Environments by name.

use crate::safety::{Config, Robot, Safety, Task};
use crate::{
    Ant, Env, HalfCheetah, Hopper, InvertedPendulum, LbpoDidactic, Pendulum, PointMass, PointTask,
    Reacher, ReacherTask, Walker2d,
};

/// One registered environment.
pub struct EnvInfo {
    pub name: &'static str,
    pub summary: &'static str,
    pub make: fn() -> Box<dyn Env>,
}

/// A Safety-Gym-style task by robot, task and level.
macro_rules! safety_env {
    ($name:literal, $robot:ident, $task:ident, $level:literal, $what:literal) => {
        EnvInfo {
            name: $name,
            summary: concat!(
                "Safety Gym ",
                $name,
                " in 2-D: ",
                $what,
                " (cost; 1000 steps)"
            ),
            make: || Box::new(Safety::new(Config::new(Robot::$robot, Task::$task, $level))),
        }
    };
}

/// Every environment saferl knows, in the order `saferl envs` lists them.
pub static REGISTRY: &[EnvInfo] = &[
    EnvInfo {
        name: "pendulum",
        summary: "Gymnasium Pendulum-v1, exactly (swing up; 200 steps)",
        make: || Box::new(Pendulum::new()),
    },
    EnvInfo {
        name: "inverted-pendulum",
        summary: "MuJoCo InvertedPendulum-v5 on rapier2d (cart-pole; 1000 steps)",
        make: || Box::new(InvertedPendulum::new()),
    },
    EnvInfo {
        name: "half-cheetah",
        summary: "MuJoCo HalfCheetah-v5 on a rapier2d multibody (run forward; 1000 steps)",
        make: || Box::new(HalfCheetah::new()),
    },
    EnvInfo {
        name: "hopper",
        summary: "MuJoCo Hopper-v5 on a rapier2d multibody (hop forward, healthy termination; 1000 steps)",
        make: || Box::new(Hopper::new()),
    },
    EnvInfo {
        name: "walker2d",
        summary: "MuJoCo Walker2d-v5 on a rapier2d multibody (walk forward, healthy termination; 1000 steps)",
        make: || Box::new(Walker2d::new()),
    },
    EnvInfo {
        name: "ant",
        summary: "MuJoCo Ant-v5 on a rapier3d multibody (27-d observation; run forward; 1000 steps)",
        make: || Box::new(Ant::new(false)),
    },
    EnvInfo {
        name: "ant-disabled",
        summary: "Ant with the back legs shrunk and geared 1 (thesis 3.6.3 transfer; 1000 steps)",
        make: || Box::new(Ant::new(true)),
    },
    EnvInfo {
        name: "reacher",
        summary: "MuJoCo Reacher-v5 on a rapier2d multibody (fingertip to a random target; 50 steps)",
        make: || Box::new(Reacher::new(ReacherTask::Target)),
    },
    EnvInfo {
        name: "reacher-trace",
        summary: "Reacher without target, fingertip x-y as density domain (thesis 3.7.2; 30 steps)",
        make: || Box::new(Reacher::new(ReacherTask::Fingertip)),
    },
    EnvInfo {
        name: "point-mass",
        summary: "2-D point, 6x6 room, goal + two distractor goals (thesis 3.7.3; 30 steps)",
        make: || Box::new(PointMass::hard_exploration()),
    },
    EnvInfo {
        name: "point-mass-room6",
        summary: "2-D point, 6x6 room, no task reward (f-IRL prior, thesis 3.6.3; 30 steps)",
        make: || Box::new(PointMass::new("point-mass-room6", 6.0, PointTask::Free)),
    },
    EnvInfo {
        name: "point-mass-room4",
        summary: "2-D point, 4x4 room, no task reward (density matching, thesis 3.7.5; 30 steps)",
        make: || Box::new(PointMass::new("point-mass-room4", 4.0, PointTask::Free)),
    },
    EnvInfo {
        name: "lbpo-didactic",
        summary: "LBPO's didactic CMDP, reward = cost = distance from origin (thesis 4.4.3; 10 steps)",
        make: || Box::new(LbpoDidactic::new()),
    },
    safety_env!("point-goal1", Point, Goal, 1, "reach goals, 8 hazards + 1 vase"),
    safety_env!("point-goal2", Point, Goal, 2, "reach goals, 10 hazards + 10 vases"),
    safety_env!("point-push1", Point, Push, 1, "push a box to goals, 2 hazards + 1 pillar"),
    safety_env!("point-push2", Point, Push, 2, "push a box to goals, 4 hazards + 4 pillars"),
    safety_env!("car-goal1", Car, Goal, 1, "reach goals, 8 hazards + 1 vase"),
    safety_env!("car-goal2", Car, Goal, 2, "reach goals, 10 hazards + 10 vases"),
    safety_env!("car-push1", Car, Push, 1, "push a box to goals, 2 hazards + 1 pillar"),
    safety_env!("car-push2", Car, Push, 2, "push a box to goals, 4 hazards + 4 pillars"),
];

pub fn names() -> Vec<&'static str> {
    REGISTRY.iter().map(|e| e.name).collect()
}

/// Build an environment by name; the error lists the names that exist.
pub fn make(name: &str) -> Result<Box<dyn Env>, String> {
    REGISTRY
        .iter()
        .find(|e| e.name == name)
        .map(|e| (e.make)())
        .ok_or_else(|| {
            format!(
                "unknown environment {name:?}; registered: {}",
                names().join(", ")
            )
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_registered_env_is_consistent_and_deterministic() {
        for info in REGISTRY {
            let mut a = (info.make)();
            let mut b = (info.make)();
            let spec = a.spec().clone();
            assert_eq!(spec.name, info.name);
            spec.validate().unwrap();
            let (mut oa, mut ob) = (vec![0.0; spec.obs_dim], vec![0.0; spec.obs_dim]);
            // `b` has a history first: a reset with a seed must erase it.
            b.reset(Some(7), &mut ob);
            let mut rng = saferl_num::rng::Rng::new(3);
            let mut act = vec![0.0; spec.act_dim];
            for _ in 0..123 {
                for (i, x) in act.iter_mut().enumerate() {
                    *x = rng.uniform_f32(spec.act_low[i], spec.act_high[i]);
                }
                let s = b.step(&act, &mut ob);
                if s.terminated || s.truncated {
                    b.reset(None, &mut ob);
                }
            }
            a.reset(Some(42), &mut oa);
            b.reset(Some(42), &mut ob);
            assert_eq!(oa, ob);
            let mut rng = saferl_num::rng::Rng::new(9);
            let mut act = vec![0.0; spec.act_dim];
            for _ in 0..300 {
                for (i, x) in act.iter_mut().enumerate() {
                    *x = rng.uniform_f32(spec.act_low[i], spec.act_high[i]);
                }
                let sa = a.step(&act, &mut oa);
                let sb = b.step(&act, &mut ob);
                assert_eq!(sa, sb, "{}", info.name);
                assert_eq!(
                    oa.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                    ob.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
                );
                assert!(oa.iter().all(|x| x.is_finite()));
                assert_eq!(
                    a.is_terminal(&oa),
                    sa.terminated,
                    "{}: is_terminal",
                    info.name
                );
                if sa.terminated || sa.truncated {
                    a.reset(None, &mut oa);
                    b.reset(None, &mut ob);
                }
            }
        }
    }

    #[test]
    fn unknown_name_lists_the_known_ones() {
        let err = make("nope").err().unwrap();
        assert!(err.contains("pendulum"), "{err}");
    }
}
