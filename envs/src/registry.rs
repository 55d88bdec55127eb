//! Environments by name.

use crate::{Env, HalfCheetah, Hopper, InvertedPendulum, Pendulum, Walker2d};

/// One registered environment.
pub struct EnvInfo {
    pub name: &'static str,
    pub summary: &'static str,
    pub make: fn() -> Box<dyn Env>,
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
            a.reset(Some(42), &mut oa);
            b.reset(Some(42), &mut ob);
            assert_eq!(oa, ob);
            let mut rng = saferl_core::rng::Rng::new(9);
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
