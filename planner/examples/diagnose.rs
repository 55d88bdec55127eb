//! Replay a LOOP run's final networks from its recording and watch the MPC
//! policy act in the real environment (development aid):
//! `cargo run --release -p saferl-planner --example diagnose RECORDING ENV [--set k=v ...]`.
//! Prints, per step, the observation, the planned action, the predicted
//! return and the one-step error of the elite members' mean prediction.
use std::sync::Arc;

use saferl_core::config::planner::{PlannerConfig, Propagation};
use saferl_core::nn::ensemble::{Ensemble, EnsembleConfig, PackedEnsemble};
use saferl_planner::{Nets, PackedPolicy, PackedValue, Plan, Planner, Query};
use saferl_record::Recording;
use saferl_wire::{AnyMessage, ModelWeights, Weights};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let (path, env_name) = (&args[1], &args[2]);
    let horizon: usize = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(5);
    let use_value = args.get(4).is_none_or(|s| s != "novalue");
    let rec = Recording::read(std::path::Path::new(path)).unwrap();
    let (mut model, mut actor, mut q1): (Option<ModelWeights>, Option<Weights>, Option<Weights>) =
        (None, None, None);
    for (_, m) in rec.decoded() {
        match m {
            Ok(AnyMessage::Model(w)) => model = Some(w),
            Ok(AnyMessage::Weights(w)) if w.net == "actor" => actor = Some(w),
            Ok(AnyMessage::Weights(w)) if w.net == "q1" => q1 = Some(w),
            _ => {}
        }
    }
    let (model, actor, q1) = (model.unwrap(), actor.unwrap(), q1.unwrap());
    let mut env = saferl_envs::make(env_name).unwrap();
    let spec = env.spec().clone();
    let (od, ad) = (spec.obs_dim, spec.act_dim);
    let ens = Ensemble::from_weights(
        &model,
        EnsembleConfig {
            members: model.members.len(),
            ..Default::default()
        },
    )
    .unwrap();
    let nets = Nets {
        model: Arc::new(PackedEnsemble::from_weights(&model).unwrap()),
        actor: Some(Arc::new(
            PackedPolicy::from_weights(&actor, od, false).unwrap(),
        )),
        values: [
            use_value.then(|| {
                Arc::new(PackedValue::from_weights(&q1, od, ad).unwrap())
                    as Arc<dyn saferl_planner::ValueNet>
            }),
            None,
        ],
    };
    let cfg = PlannerConfig {
        horizon,
        propagation: Propagation::TsInf,
        ..Default::default()
    };
    let name = env_name.clone();
    let known = move || saferl_planner::Known::of_env(&name);
    let mut planner = Planner::new(cfg, od, ad, &known).unwrap();
    let mut obs = vec![0.0f32; od];
    let mut next = vec![0.0f32; od];
    let mut scaled = vec![0.0f32; ad];
    env.reset(Some(1), &mut obs);
    let mut plans = vec![Plan::default()];
    let d = ens.spec().target_dim();
    let (mut mean, mut logvar) = (vec![0.0f32; d], vec![0.0f32; d]);
    for t in 0..1000u64 {
        let q = Query {
            actor: 0,
            env_index: 0,
            episode: 0,
            step: t,
            obs: &obs,
            explore: false,
        };
        planner.plan(&nets, &[q], &mut plans);
        let a = plans[0].action.clone();
        saferl_envs::scale_action(&a, &spec.act_low, &spec.act_high, &mut scaled);
        let s = env.step(&scaled, &mut next);
        let mut err = vec![0.0f32; od + 1];
        for &m in ens.elites() {
            ens.predict(m, &obs, &a, &mut mean, &mut logvar);
            for f in 0..od {
                err[f] += (obs[f] + mean[f] - next[f]) / ens.elites().len() as f32;
            }
            err[od] += (mean[od] - s.reward) / ens.elites().len() as f32;
        }
        println!(
            "{t:4} obs {:?} a {:?} pred_ret {:.2} elite_actor {:.2} err {:?} r {}",
            obs.iter()
                .map(|v| (v * 1000.0).round() / 1000.0)
                .collect::<Vec<_>>(),
            a.iter()
                .map(|v| (v * 100.0).round() / 100.0)
                .collect::<Vec<_>>(),
            plans[0].predicted_return,
            plans[0].actor_elite_fraction,
            err.iter()
                .map(|v| (v * 1000.0).round() / 1000.0)
                .collect::<Vec<_>>(),
            s.reward
        );
        obs.copy_from_slice(&next);
        if s.terminated || s.truncated {
            println!(
                "ended at {} ({})",
                t + 1,
                if s.terminated {
                    "terminated"
                } else {
                    "truncated"
                }
            );
            break;
        }
    }
}
