//! The commands that are not roles: `eval`, `render`, `algos`, `envs`.

use std::path::Path;

use anyhow::{anyhow, Context, Result};
use saferl_core::checkpoint::Checkpoint;
use saferl_core::policy::Policy;
use saferl_learner::evaluate;
use serde_json::json;

/// The deterministic policy of a checkpoint, checked against an environment.
fn checkpoint_policy(checkpoint: &Path, env: &dyn saferl_envs::Env) -> Result<Policy> {
    let ck = Checkpoint::load(checkpoint)
        .with_context(|| format!("load checkpoint {}", checkpoint.display()))?;
    let spec = env.spec();
    let policy_in = ck.policy().spec().input();
    if spec.obs_dim != policy_in {
        return Err(anyhow!(
            "environment {} has {} observations; the checkpoint's policy takes {policy_in}",
            spec.name,
            spec.obs_dim
        ));
    }
    let policy = Policy::new(
        ck.policy().clone(),
        ck.meta.policy_head,
        ck.meta.weights_version,
    )?;
    if policy.act_dim() != spec.act_dim {
        return Err(anyhow!(
            "environment {} has {} action dimensions; the checkpoint's policy has {}",
            spec.name,
            spec.act_dim,
            policy.act_dim()
        ));
    }
    Ok(policy)
}

pub fn render(
    env: &str,
    policy: Option<&Path>,
    out: &Path,
    seed: u64,
    max_steps: Option<usize>,
) -> Result<()> {
    let mut e = saferl_envs::make(env).map_err(|e| anyhow!(e))?;
    let opts = crate::render::RenderOptions {
        seed,
        max_steps,
        ..Default::default()
    };
    let act_dim = e.spec().act_dim;
    let report = match policy {
        Some(ck) => {
            let mut p = checkpoint_policy(ck, e.as_ref())?;
            let mut rng = saferl_core::rng::Rng::new(seed);
            let mut act = |obs: &[f32]| {
                let mut a = vec![0.0; act_dim];
                p.act(obs, false, &mut rng, &mut a);
                a
            };
            crate::render::render_episode(e.as_mut(), &mut act, out, &opts)
        }
        None => {
            let mut act = crate::render::random_policy(act_dim, seed);
            crate::render::render_episode(e.as_mut(), &mut act, out, &opts)
        }
    }
    .map_err(|e| anyhow!(e))?;
    println!(
        "{}: {} steps, {} frames, return {:.1}, cost {:.1}{}",
        out.display(),
        report.steps,
        report.frames,
        report.episode_return,
        report.episode_cost,
        if report.terminated {
            " (terminated)"
        } else {
            ""
        }
    );
    Ok(())
}

pub fn eval(
    checkpoint: &Path,
    env: Option<&str>,
    episodes: usize,
    seed: u64,
    json_out: bool,
) -> Result<()> {
    let meta = Checkpoint::load(checkpoint)
        .with_context(|| format!("load checkpoint {}", checkpoint.display()))?
        .meta;
    let name = env.map_or(meta.env.name.clone(), str::to_string);
    // The policy acts at the action repeat it was trained with.
    let repeat = toml::from_str::<toml::Table>(&meta.config)
        .ok()
        .and_then(|t| t.get("env")?.get("action_repeat")?.as_integer())
        .unwrap_or(1) as usize;
    let mut env = saferl_envs::make_repeated(&name, repeat).map_err(|e| anyhow!(e))?;
    let mut policy = checkpoint_policy(checkpoint, env.as_ref())?;
    let r = evaluate(env.as_mut(), &mut policy, episodes, seed);
    if json_out {
        println!(
            "{}",
            serde_json::to_string_pretty(&json!({
                "env": name,
                "episodes": episodes,
                "return_mean": r.return_mean(),
                "return_std": r.return_std(),
                "cost_mean": r.cost_mean(),
                "returns": r.returns,
                "costs": r.costs,
                "lengths": r.lengths,
            }))?
        );
    } else {
        println!(
            "{name}: return {:.1} ± {:.1} over {episodes} episodes, cost {:.2}",
            r.return_mean(),
            r.return_std(),
            r.cost_mean()
        );
    }
    Ok(())
}

pub fn algos(json_out: bool) -> Result<()> {
    let algos = saferl_learner::ALGORITHMS;
    if json_out {
        let rows: Vec<serde_json::Value> = algos
            .iter()
            .map(|a| {
                json!({
                    "name": a.name,
                    "schedule": a.schedule.name(),
                    "table": a.name,
                    "defaults": (a.defaults)(),
                    "summary": a.doc,
                })
            })
            .collect();
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    for a in algos {
        println!("{:<8} {:<11} {}", a.name, a.schedule.name(), a.doc);
        let table = toml::to_string(&(a.defaults)())?;
        println!("  [{}]", a.name);
        for line in table.lines() {
            println!("  {line}");
        }
    }
    Ok(())
}

pub fn envs(json_out: bool) -> Result<()> {
    let rows: Vec<serde_json::Value> = saferl_envs::REGISTRY
        .iter()
        .map(|info| {
            let env = (info.make)();
            let s = env.spec();
            json!({
                "name": info.name,
                "obs_dim": s.obs_dim,
                "act_dim": s.act_dim,
                "horizon": s.horizon,
                "has_cost": s.has_cost,
                "summary": info.summary,
            })
        })
        .collect();
    if json_out {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        println!(
            "{:<22} {:>4} {:>4} {:>8} {:>5}  summary",
            "name", "obs", "act", "horizon", "cost"
        );
        for info in saferl_envs::REGISTRY {
            let env = (info.make)();
            let s = env.spec();
            println!(
                "{:<22} {:>4} {:>4} {:>8} {:>5}  {}",
                info.name,
                s.obs_dim,
                s.act_dim,
                s.horizon,
                if s.has_cost { "yes" } else { "no" },
                info.summary
            );
        }
    }
    Ok(())
}
