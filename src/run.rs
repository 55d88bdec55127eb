//! `saferl run`: every role in one process, on one zenoh session.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use saferl_actor::{run_actor, ActorOptions, ActorReport};
use saferl_core::bus::{decode_counted, Rejects};
use saferl_core::config::Config;
use saferl_core::keys::{Keys, Role};
use saferl_core::record::{run_recorder, RecorderReport};
use saferl_core::wire::{EpisodeSummary, Metrics};
use saferl_learner::{run_evaluator, run_learner, EvaluatorOptions, LearnerOptions, LearnerReport};
use serde_json::json;
use zenoh::{Session, Wait};

use crate::common::{
    load_config, net_options, planner_options, recording_metadata, run_dir, stop_flag, write_json,
};
use crate::{ExperimentArgs, NetArgs};

pub fn run(exp: &ExperimentArgs, net: &NetArgs, summary: Option<&Path>, quiet: bool) -> Result<()> {
    let config = load_config(exp)?;
    let dir = run_dir(&config, exp);
    std::fs::create_dir_all(&dir)
        .with_context(|| format!("create run folder {}", dir.display()))?;
    std::fs::write(dir.join("config.toml"), config.to_toml())?;
    let keys = Keys::new(&config.run.name).map_err(|e| anyhow!(e))?;
    let session = net_options(net).open()?;
    let stop = stop_flag();
    let start = Instant::now();

    // The recorder subscribes before anything is published.
    let recording_path = recording_path(&config, &dir);
    let recorder = match &recording_path {
        Some(path) => {
            let (ready_tx, ready_rx) = mpsc::channel();
            let (s, k, c, p, m, st) = (
                session.clone(),
                keys.clone(),
                config.record.clone(),
                path.clone(),
                recording_metadata(&config),
                stop.clone(),
            );
            let handle = thread::Builder::new()
                .name("recorder".into())
                .spawn(move || run_recorder(&s, &k, &c, &p, m, st, Some(ready_tx)))?;
            if ready_rx.recv_timeout(Duration::from_secs(30)).is_err() {
                return Err(anyhow!("the recorder did not start: {:?}", handle.join()));
            }
            Some(handle)
        }
        None => None,
    };
    let monitor = Monitor::start(&session, &keys, config.run.env_steps, quiet)?;

    // LOOP: the planner answers before the first actor asks.
    let planner_stop = Arc::new(AtomicBool::new(false));
    let planner = match config.mpc.as_ref().filter(|l| l.embedded_planner) {
        Some(_) => {
            let (ready_tx, ready_rx) = mpsc::channel();
            let opts = planner_options(&config, &keys, 0, planner_stop.clone(), Some(ready_tx))
                .expect("a LOOP config");
            let s = session.clone();
            let handle = thread::Builder::new()
                .name("planner".into())
                .spawn(move || saferl_planner::run_planner(&s, opts))?;
            if ready_rx.recv_timeout(Duration::from_secs(30)).is_err() {
                return Err(anyhow!("the planner did not start: {:?}", handle.join()));
            }
            Some(handle)
        }
        None => None,
    };
    // The evaluator listens before the learner can ask.
    let evaluator_stop = Arc::new(AtomicBool::new(false));
    let evaluator = {
        let (ready_tx, ready_rx) = mpsc::channel();
        let opts = EvaluatorOptions {
            config: config.clone(),
            keys: keys.clone(),
            id: 0,
            stop: evaluator_stop.clone(),
            ready: Some(ready_tx),
        };
        let s = session.clone();
        let handle = thread::Builder::new()
            .name("evaluator".into())
            .spawn(move || run_evaluator(&s, opts))?;
        if ready_rx.recv_timeout(Duration::from_secs(30)).is_err() {
            return Err(anyhow!("the evaluator did not start: {:?}", handle.join()));
        }
        handle
    };
    let learner = {
        let (s, opts) = (
            session.clone(),
            LearnerOptions {
                config: config.clone(),
                keys: keys.clone(),
                run_dir: dir.clone(),
                stop: stop.clone(),
            },
        );
        thread::Builder::new()
            .name("learner".into())
            .spawn(move || run_learner(&s, opts))?
    };
    let mut actors = Vec::new();
    for id in 0..config.run.actors {
        let (s, opts) = (
            session.clone(),
            ActorOptions {
                config: config.clone(),
                keys: keys.clone(),
                id,
                stop: stop.clone(),
                wait_for: vec![Role::Learner],
            },
        );
        actors.push(
            thread::Builder::new()
                .name(format!("actor-{id}"))
                .spawn(move || run_actor(&s, opts))?,
        );
    }
    let mut actor_reports: Vec<ActorReport> = Vec::new();
    for a in actors {
        match a.join().map_err(|_| anyhow!("an actor thread panicked"))? {
            Ok(r) => actor_reports.push(r),
            Err(e) => {
                // Without data the learner cannot finish: stop it, keep what it has.
                stop.store(true, Ordering::SeqCst);
                tracing::error!("{e:#}");
            }
        }
    }
    let learner_report = learner
        .join()
        .map_err(|_| anyhow!("the learner thread panicked"))??;
    planner_stop.store(true, Ordering::SeqCst);
    evaluator_stop.store(true, Ordering::SeqCst);
    evaluator
        .join()
        .map_err(|_| anyhow!("the evaluator thread panicked"))??;
    let planner_report = match planner {
        Some(h) => Some(
            h.join()
                .map_err(|_| anyhow!("the planner thread panicked"))??,
        ),
        None => None,
    };
    let recorder_report = match recorder {
        Some(h) => Some(
            h.join()
                .map_err(|_| anyhow!("the recorder thread panicked"))??,
        ),
        None => None,
    };
    monitor.finish();
    let wall_s = start.elapsed().as_secs_f64();
    report(
        &config,
        &dir,
        wall_s,
        &Reports {
            learner: &learner_report,
            actors: &actor_reports,
            recorder: recorder_report.as_ref(),
            planner: planner_report.as_ref(),
        },
        summary,
    )?;
    session
        .close()
        .wait()
        .map_err(|e| anyhow!("close zenoh session: {e}"))?;
    Ok(())
}

pub fn recording_path(config: &Config, dir: &Path) -> Option<PathBuf> {
    config.record.enabled.then(|| {
        config
            .record
            .path
            .as_ref()
            .map(PathBuf::from)
            .unwrap_or_else(|| dir.join("recording.mcap"))
    })
}

/// What each role reported at the end of a run.
pub struct Reports<'a> {
    pub learner: &'a LearnerReport,
    pub actors: &'a [ActorReport],
    pub recorder: Option<&'a RecorderReport>,
    pub planner: Option<&'a saferl_planner::PlannerReport>,
}

/// Print the end-of-run lines and write the summary JSON (keys documented in the README).
pub fn report(
    config: &Config,
    dir: &Path,
    wall_s: f64,
    reports: &Reports,
    summary: Option<&Path>,
) -> Result<()> {
    let Reports {
        learner,
        actors,
        recorder,
        planner,
    } = *reports;
    let eval = &learner.eval;
    println!(
        "evaluation: return {:.1} ± {:.1} over {} episodes, cost {:.2}",
        eval.return_mean(),
        eval.return_std(),
        eval.returns.len(),
        eval.cost_mean()
    );
    println!(
        "{} env steps, {} updates in {:.1} s ({:.0} updates/s, {:.1} GFLOP/s in updates)",
        learner.env_steps,
        learner.updates,
        wall_s,
        learner.updates as f64 / wall_s,
        learner.update_gflops
    );
    println!("checkpoint: {}", learner.checkpoint.display());
    if let Some(r) = recorder {
        println!("recording: {} ({} messages)", r.path.display(), r.messages);
    }
    let planned: u64 = actors.iter().map(|a| a.planned).sum();
    let fallbacks: u64 = actors.iter().map(|a| a.fallbacks).sum();
    if let Some(p) = planner {
        println!(
            "planner: {} plans in {} batches ({:.2} ms per plan, {:.1} GFLOP/s); actors planned {planned} steps, fell back on {fallbacks}",
            p.replies,
            p.batches,
            1e3 * p.plan_s / p.replies.max(1) as f64,
            p.gflops
        );
    }
    let value = json!({
        "run": config.run.name,
        "run_dir": dir,
        "env": config.env.name,
        "algo": config.agent.algo,
        "seed": config.run.seed,
        "lockstep": config.run.lockstep,
        "env_steps": learner.env_steps,
        "updates": learner.updates,
        "wall_s": wall_s,
        "eval_return_mean": eval.return_mean(),
        "eval_return_std": eval.return_std(),
        "eval_cost_mean": eval.cost_mean(),
        "eval_returns": eval.returns,
        "recording": recorder.map(|r| r.path.clone()),
        "checkpoint": learner.checkpoint,
        "weights_version": learner.weights_version,
        "update_gflops": learner.update_gflops,
        "actor_env_steps": actors.iter().map(|a| a.env_steps).collect::<Vec<_>>(),
        "eval_actor_return_mean": learner.eval_actor.as_ref().map(|e| e.return_mean()),
        "eval_plan_fallbacks": learner.eval_fallbacks,
        "model_version": learner.model_version,
        "model_fit_s": learner.model_fit_s,
        "imagined_transitions": learner.imagined,
        "planned_steps": planned,
        "plan_fallbacks": fallbacks,
        "planner": planner,
        "rejected": learner.rejected + actors.iter().map(|a| a.rejected).sum::<u64>()
            + recorder.map_or(0, |r| r.rejected) + planner.map_or(0, |p| p.rejected),
    });
    write_json(&dir.join("summary.json"), &value)?;
    if let Some(p) = summary {
        write_json(p, &value)?;
    }
    Ok(())
}

#[derive(Default)]
struct Progress {
    actor_steps: std::collections::BTreeMap<u32, u64>,
    steps_per_s: std::collections::BTreeMap<u32, f64>,
    updates: u64,
    updates_per_s: f64,
    returns: Vec<f64>,
    eval: Option<f64>,
}

/// Progress display from the run's own metrics and episodes: a bar on a
/// terminal, a line every 10 s otherwise.
pub struct Monitor {
    done: Arc<AtomicBool>,
    thread: Option<thread::JoinHandle<()>>,
    _subs: Vec<zenoh::pubsub::Subscriber<()>>,
}

impl Monitor {
    pub fn start(session: &Session, keys: &Keys, total: u64, quiet: bool) -> Result<Self> {
        let state = Arc::new(Mutex::new(Progress::default()));
        let rejects = Rejects::new();
        let (s1, r1) = (state.clone(), rejects.clone());
        let episodes = session
            .declare_subscriber(keys.episodes())
            .callback(move |sample| {
                let bytes = sample.payload().to_bytes();
                if let Some(e) = decode_counted::<EpisodeSummary>(
                    sample.key_expr().as_str(),
                    &bytes,
                    &r1,
                    &saferl_core::bus::any,
                ) {
                    let mut p = s1.lock().unwrap();
                    p.returns.push(e.ret);
                    let c = p.actor_steps.entry(e.actor).or_default();
                    *c = (*c).max(e.env_steps);
                }
            })
            .wait()
            .map_err(|e| anyhow!("{e}"))?;
        let s2 = state.clone();
        let metrics = session
            .declare_subscriber(format!("{}/metrics/**", keys.prefix()))
            .callback(move |sample| {
                let bytes = sample.payload().to_bytes();
                if let Some(m) = decode_counted::<Metrics>(
                    sample.key_expr().as_str(),
                    &bytes,
                    &rejects,
                    &saferl_core::bus::any,
                ) {
                    let mut p = s2.lock().unwrap();
                    match m.role.as_str() {
                        "actor" => {
                            let c = p.actor_steps.entry(m.id).or_default();
                            *c = (*c).max(m.env_steps);
                            if let Some(v) = m.get("steps_per_s") {
                                p.steps_per_s.insert(m.id, v);
                            }
                        }
                        "learner" => {
                            p.updates = m.updates;
                            if let Some(v) = m.get("updates_per_s") {
                                p.updates_per_s = v;
                            }
                            if let Some(v) = m.get("eval_return_mean") {
                                p.eval = Some(v);
                            }
                        }
                        "evaluator" => {
                            if let Some(v) = m.get("eval_return_mean") {
                                p.eval = Some(v);
                            }
                        }
                        _ => {}
                    }
                }
            })
            .wait()
            .map_err(|e| anyhow!("{e}"))?;
        let done = Arc::new(AtomicBool::new(false));
        let d = done.clone();
        let thread = (!quiet).then(|| {
            thread::spawn(move || {
                let tty = std::io::stderr().is_terminal();
                let bar = if tty {
                    let b = ProgressBar::new(total);
                    b.set_style(
                        ProgressStyle::with_template(
                            "{bar:30} {pos}/{len} env steps {elapsed_precise} {msg}",
                        )
                        .unwrap(),
                    );
                    Some(b)
                } else {
                    None
                };
                let mut last_line = Instant::now();
                while !d.load(Ordering::Relaxed) {
                    thread::sleep(Duration::from_millis(200));
                    let p = state.lock().unwrap();
                    let steps: u64 = p.actor_steps.values().sum();
                    let sps: f64 = p.steps_per_s.values().sum();
                    let recent = &p.returns[p.returns.len().saturating_sub(10)..];
                    let ret = if recent.is_empty() {
                        "-".to_string()
                    } else {
                        format!("{:.1}", recent.iter().sum::<f64>() / recent.len() as f64)
                    };
                    let eval = p.eval.map_or("-".into(), |e| format!("{e:.1}"));
                    let msg = format!(
                        "| {sps:.0} steps/s | {} updates ({:.0}/s) | return {ret} | eval {eval}",
                        p.updates, p.updates_per_s
                    );
                    match &bar {
                        Some(b) => {
                            b.set_position(steps.min(total));
                            b.set_message(msg);
                        }
                        None if last_line.elapsed() > Duration::from_secs(10) => {
                            last_line = Instant::now();
                            eprintln!("{steps}/{total} env steps {msg}");
                        }
                        None => {}
                    }
                }
                if let Some(b) = bar {
                    b.finish_and_clear();
                }
            })
        });
        Ok(Monitor {
            done,
            thread,
            _subs: vec![episodes, metrics],
        })
    }

    pub fn finish(mut self) {
        self.done.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
