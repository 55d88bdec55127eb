//! One role per process (`saferl actor|planner|evaluator|learner|record`),
//! plus `eval`, `algos`, `envs` and `render`.

use std::path::Path;
use std::time::Instant;

use anyhow::{anyhow, Context, Result};
use saferl_actor::{run_actor, ActorOptions};
use saferl_core::checkpoint::Checkpoint;
use saferl_core::keys::{Keys, Role};
use saferl_core::policy::Policy;
use saferl_core::record::run_recorder;
use saferl_learner::{evaluate, run_evaluator, run_learner, EvaluatorOptions, LearnerOptions};
use serde_json::json;
use zenoh::Wait;

use crate::common::{
    load_config, net_options, pin, planner_options, recording_metadata, run_dir, stop_flag,
    write_json,
};
use crate::run::recording_path;
use crate::{ExperimentArgs, NetArgs};

pub fn actor(exp: &ExperimentArgs, net: &NetArgs, id: u32) -> Result<()> {
    pin(net.cpu);
    let config = load_config(exp)?;
    if id >= config.run.actors {
        return Err(anyhow!(
            "--id {id}: the run has run.actors = {} (ids 0..{})",
            config.run.actors,
            config.run.actors
        ));
    }
    let keys = Keys::new(&config.run.name).map_err(|e| anyhow!(e))?;
    let session = net_options(net).open()?;
    let mut wait_for = vec![Role::Learner];
    if config.record.enabled {
        wait_for.push(Role::Recorder);
    }
    let report = run_actor(
        &session,
        ActorOptions {
            config,
            keys,
            id,
            stop: stop_flag(),
            wait_for,
        },
    )?;
    eprintln!(
        "actor {id}: {} env steps, {} episodes in {:.1} s",
        report.env_steps, report.episodes, report.wall_s
    );
    session.close().wait().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

pub fn planner(exp: &ExperimentArgs, net: &NetArgs, id: u32) -> Result<()> {
    pin(net.cpu);
    let config = load_config(exp)?;
    let keys = Keys::new(&config.run.name).map_err(|e| anyhow!(e))?;
    let opts = planner_options(&config, &keys, id, stop_flag(), None).ok_or_else(|| {
        anyhow!("the config has no [loop] table: a model-free run has nothing to plan")
    })?;
    let session = net_options(net).open()?;
    let r = saferl_planner::run_planner(&session, opts)?;
    eprintln!(
        "planner {id}: {} queries, {} replies in {} batches ({} without a model, {} dropped, {} rejected), {:.1} GFLOP/s",
        r.queries, r.replies, r.batches, r.no_model, r.dropped, r.rejected, r.gflops
    );
    session.close().wait().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

pub fn evaluator(exp: &ExperimentArgs, net: &NetArgs, id: u32) -> Result<()> {
    pin(net.cpu);
    let config = load_config(exp)?;
    let keys = Keys::new(&config.run.name).map_err(|e| anyhow!(e))?;
    let session = net_options(net).open()?;
    let r = run_evaluator(
        &session,
        EvaluatorOptions {
            config,
            keys,
            id,
            stop: stop_flag(),
            ready: None,
        },
    )?;
    eprintln!(
        "evaluator {id}: {} evaluations, {} episodes in {:.1} s ({} rejected)",
        r.evaluations, r.episodes, r.eval_s, r.rejected
    );
    session.close().wait().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

pub fn learner(exp: &ExperimentArgs, net: &NetArgs, summary: Option<&Path>) -> Result<()> {
    pin(net.cpu);
    let config = load_config(exp)?;
    let dir = run_dir(&config, exp);
    std::fs::create_dir_all(&dir)?;
    let keys = Keys::new(&config.run.name).map_err(|e| anyhow!(e))?;
    let session = net_options(net).open()?;
    let start = Instant::now();
    let report = run_learner(
        &session,
        LearnerOptions {
            config: config.clone(),
            keys,
            run_dir: dir.clone(),
            stop: stop_flag(),
        },
    )?;
    let e = &report.eval;
    println!(
        "evaluation: return {:.1} ± {:.1} over {} episodes, cost {:.2}",
        e.return_mean(),
        e.return_std(),
        e.returns.len(),
        e.cost_mean()
    );
    println!("checkpoint: {}", report.checkpoint.display());
    let value = json!({
        "run": config.run.name,
        "run_dir": dir,
        "env": config.env.name,
        "algo": config.agent.algo,
        "seed": config.run.seed,
        "lockstep": config.run.lockstep,
        "env_steps": report.env_steps,
        "updates": report.updates,
        "wall_s": start.elapsed().as_secs_f64(),
        "eval_return_mean": e.return_mean(),
        "eval_return_std": e.return_std(),
        "eval_cost_mean": e.cost_mean(),
        "eval_returns": e.returns,
        "recording": recording_path(&config, &dir).filter(|p| p.exists()),
        "checkpoint": report.checkpoint,
        "weights_version": report.weights_version,
        "update_gflops": report.update_gflops,
        "rejected": report.rejected,
        "eval_actor_return_mean": report.eval_actor.as_ref().map(|e| e.return_mean()),
        "eval_plan_fallbacks": report.eval_fallbacks,
        "model_version": report.model_version,
        "model_fit_s": report.model_fit_s,
        "imagined_transitions": report.imagined,
    });
    if let Some(p) = summary {
        write_json(p, &value)?;
    }
    session.close().wait().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

pub fn record(exp: &ExperimentArgs, net: &NetArgs, path: Option<&Path>) -> Result<()> {
    pin(net.cpu);
    let config = load_config(exp)?;
    let dir = run_dir(&config, exp);
    let path = path
        .map(Path::to_path_buf)
        .or_else(|| recording_path(&config, &dir))
        .unwrap_or_else(|| dir.join("recording.mcap"));
    let keys = Keys::new(&config.run.name).map_err(|e| anyhow!(e))?;
    let session = net_options(net).open()?;
    let report = run_recorder(
        &session,
        &keys,
        &config.record,
        &path,
        recording_metadata(&config),
        stop_flag(),
        None,
    )?;
    println!(
        "recording: {} ({} messages, {} rejected)",
        report.path.display(),
        report.messages,
        report.rejected
    );
    session.close().wait().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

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
