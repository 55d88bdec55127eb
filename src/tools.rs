//! The commands that are not roles: `eval`, `render`, `algos`, `envs`, `expert`.

use std::path::Path;

use anyhow::{anyhow, Context, Result};
use saferl_core::checkpoint::Checkpoint;
use saferl_core::planning::Act;
use saferl_core::policy::Policy;
use saferl_core::rng::Rng;
use saferl_learner::evaluate;
use serde_json::json;

/// The policy of a checkpoint, checked against an environment's spec.
pub fn checkpoint_policy(checkpoint: &Path, spec: &saferl_wire::EnvSpec) -> Result<Policy> {
    let ck = Checkpoint::load(checkpoint)
        .with_context(|| format!("load checkpoint {}", checkpoint.display()))?;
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

/// The action repeat a checkpoint's policy was trained with (it acts at it).
pub fn trained_action_repeat(meta: &saferl_core::checkpoint::CheckpointMeta) -> usize {
    toml::from_str::<toml::Table>(&meta.config)
        .ok()
        .and_then(|t| t.get("env")?.get("action_repeat")?.as_integer())
        .unwrap_or(1) as usize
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
            let mut p = checkpoint_policy(ck, e.spec())?;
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
    say!(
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

/// The exploration noise of `saferl eval --explore` draws from this stream.
const EXPLORE_STREAM: u64 = 0xE8B1;

/// A policy acting by its mean action, or as its actors do (its head's
/// exploration, seeded).
struct Acting {
    policy: Policy,
    explore: bool,
    rng: Rng,
}

impl Act for Acting {
    fn act(&mut self, obs: &[f32], out: &mut [f32]) {
        self.policy.act(obs, self.explore, &mut self.rng, out);
    }
}

pub fn eval(
    checkpoint: &Path,
    env: Option<&str>,
    episodes: usize,
    seed: u64,
    explore: bool,
    json_out: bool,
) -> Result<()> {
    let meta = Checkpoint::load(checkpoint)
        .with_context(|| format!("load checkpoint {}", checkpoint.display()))?
        .meta;
    let name = env.map_or(meta.env.name.clone(), str::to_string);
    let repeat = trained_action_repeat(&meta);
    let mut env = saferl_envs::make_repeated(&name, repeat).map_err(|e| anyhow!(e))?;
    let mut policy = Acting {
        policy: checkpoint_policy(checkpoint, env.spec())?,
        explore,
        rng: Rng::derive(seed, EXPLORE_STREAM),
    };
    let r = evaluate(env.as_mut(), &mut policy, episodes, seed);
    if json_out {
        say!(
            "{}",
            serde_json::to_string_pretty(&json!({
                "env": name,
                "episodes": episodes,
                "explore": explore,
                "return_mean": r.return_mean(),
                "return_std": r.return_std(),
                "cost_mean": r.cost_mean(),
                "returns": r.returns,
                "costs": r.costs,
                "lengths": r.lengths,
            }))?
        );
    } else {
        say!(
            "{name}: return {:.1} ± {:.1} over {episodes} {} episodes, cost {:.2}",
            r.return_mean(),
            r.return_std(),
            if explore {
                "exploring"
            } else {
                "deterministic"
            },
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
        say!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    for a in algos {
        say!("{:<8} {:<11} {}", a.name, a.schedule.name(), a.doc);
        let table = toml::to_string(&(a.defaults)())?;
        say!("  [{}]", a.name);
        for line in table.lines() {
            say!("  {line}");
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
        say!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        say!(
            "{:<22} {:>4} {:>4} {:>8} {:>5}  summary",
            "name",
            "obs",
            "act",
            "horizon",
            "cost"
        );
        for info in saferl_envs::REGISTRY {
            let env = (info.make)();
            let s = env.spec();
            say!(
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

/// `saferl expert`: roll out a checkpoint's policy and record its episodes
/// as an ordinary recording (transitions on `saferl/expert/exp/0`, one batch
/// per episode, and episode summaries), the expert data of f-IRL and the
/// imitation baselines.
pub fn expert(
    checkpoint: &Path,
    episodes: usize,
    out: &Path,
    stochastic: bool,
    seed: u64,
) -> Result<()> {
    use saferl_wire::{AnyMessage, EpisodeSummary, TransitionBatch};
    let meta = Checkpoint::load(checkpoint)
        .with_context(|| format!("load checkpoint {}", checkpoint.display()))?
        .meta;
    let mut envs =
        saferl_envs::VecEnv::repeated(&meta.env.name, trained_action_repeat(&meta), 1, seed)
            .map_err(|e| anyhow!(e))?;
    let spec = envs.spec().clone();
    let mut policy = checkpoint_policy(checkpoint, &spec)?;
    let (od, ad) = (spec.obs_dim, spec.act_dim);
    let metadata = std::collections::BTreeMap::from([
        ("run".to_string(), "expert".to_string()),
        ("env".to_string(), spec.name.clone()),
        (
            "expert_checkpoint".to_string(),
            checkpoint.display().to_string(),
        ),
        (
            "expert_policy".to_string(),
            if stochastic {
                "stochastic"
            } else {
                "deterministic"
            }
            .to_string(),
        ),
        ("seed".to_string(), seed.to_string()),
    ]);
    let mut rec = saferl_record::McapRecorder::create(
        out,
        &saferl_core::config::RecordConfig::default(),
        metadata,
    )?;
    let keys = saferl_wire::keys::Keys::new("expert").map_err(|e| anyhow!(e))?;
    let mut rng = saferl_core::rng::Rng::new(seed);
    let (mut action, mut logp) = (vec![0.0f32; ad], vec![0.0f32; 1]);
    let mut batch = TransitionBatch::new(0, od, ad);
    let mut returns = Vec::new();
    let mut steps = 0u64;
    let mut obs = vec![0.0f32; od];
    while returns.len() < episodes {
        obs.copy_from_slice(envs.obs());
        let exact = match stochastic {
            true => policy.act_logp(&obs, &mut rng, &mut action, &mut logp),
            false => {
                policy.act(&obs, false, &mut rng, &mut action);
                false
            }
        };
        envs.step_unit(&action);
        steps += 1;
        let r = envs.results()[0];
        batch.push(
            &obs,
            &action,
            r.step.reward,
            r.step.cost,
            envs.next_obs(),
            r.step.terminated,
            r.step.truncated,
            r.episode,
            policy.version,
        );
        if exact {
            batch.behaviour_logp.push(logp[0]);
        }
        if let Some((ret, cost, length)) = r.finished {
            batch.seq = returns.len() as u64;
            batch.env_steps = steps;
            let time = saferl_record::now_ns();
            let bytes = saferl_wire::encode(&batch);
            rec.write(
                &keys.exp(0),
                &bytes,
                &AnyMessage::Transitions(batch.clone()),
                time,
            )?;
            let ep = EpisodeSummary {
                actor: 0,
                episode: r.episode,
                env_index: 0,
                ret,
                cost,
                length,
                env_steps: steps,
                policy_version: policy.version,
                terminated: r.step.terminated,
            };
            let bytes = saferl_wire::encode(&ep);
            rec.write(&keys.episode(0), &bytes, &AnyMessage::Episode(ep), time)?;
            batch.clear();
            returns.push(ret);
        }
    }
    rec.finish()?;
    let mean = returns.iter().sum::<f64>() / returns.len().max(1) as f64;
    say!(
        "{}: {episodes} {} episodes of {} ({steps} steps), return {mean:.1}",
        out.display(),
        if stochastic {
            "stochastic"
        } else {
            "deterministic"
        },
        spec.name
    );
    Ok(())
}

/// The random stream of an expert density's draws.
const EXPERT_DRAWS: u64 = 0xE4DE;

/// The expert data a config names: the recording at `expert.path`, or the
/// density `[expert.density]` with its draws (seeded by the run's seed).
pub fn load_expert(
    config: &saferl_core::config::Config,
) -> Result<Option<std::sync::Arc<saferl_learner::Expert>>> {
    if let Some(d) = &config.expert.density {
        let seed = saferl_core::rng::Rng::derive(config.run.seed, EXPERT_DRAWS).next_u64();
        let expert = saferl_learner::Expert::from_density(d, seed).map_err(|e| anyhow!(e))?;
        tracing::info!(
            "expert: a {:?} density on observation coordinates {:?}, {} draws",
            d.kind,
            d.coords,
            expert.num_states()
        );
        return Ok(Some(std::sync::Arc::new(expert)));
    }
    let Some(path) = &config.expert.path else {
        return Ok(None);
    };
    // The same reading as `learner --from`: a recording or a run folder, all segments.
    let batches = saferl_record::Recording::run_transitions(Path::new(path))
        .with_context(|| format!("config key `expert.path`: read {path}"))?;
    let expert = saferl_learner::Expert::from_batches(&batches, config.expert.trajectories)
        .map_err(|e| anyhow!("config key `expert.path` ({path}): {e}"))?;
    tracing::info!(
        "expert: {} episodes, {} states from {path}",
        expert.episodes(),
        expert.num_states()
    );
    Ok(Some(std::sync::Arc::new(expert)))
}

/// `saferl router`: a zenoh router session held until Ctrl-C or SIGTERM.
pub fn router(net: &crate::NetArgs) -> Result<()> {
    if net.mode.as_deref().is_some_and(|m| m != "router") {
        return Err(anyhow!(
            "saferl router --mode {:?}: a router runs in mode router",
            net.mode.as_deref().unwrap_or_default()
        ));
    }
    crate::common::pin(net.cpu);
    let mut options = crate::common::net_options(net);
    options.mode = Some("router".into());
    let stop = crate::common::stop_flag();
    let session = options.open()?;
    say!("saferl router {} is up; Ctrl-C stops it", session.zid());
    while !stop.load(std::sync::atomic::Ordering::SeqCst) {
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    use zenoh::Wait as _;
    session
        .close()
        .wait()
        .map_err(|e| anyhow!("close the router session: {e}"))
}
