//! `saferl run`: every role in one process, on one zenoh session.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use saferl_actor::ActorReport;
use saferl_bus::{decode_counted, Rejects};
use saferl_core::config::Config;
use saferl_learner::LearnerReport;
use saferl_record::RecorderReport;
use saferl_wire::keys::{Keys, Role};
use saferl_wire::{EpisodeSummary, Metrics};
use serde_json::json;
use zenoh::{Session, Wait};

use crate::common::{load_config, net_options, pin, resume_from, run_dir, stop_flag, write_json};
use crate::roles::{RoleContext, RoleReport, ROLES};
use crate::{ExperimentArgs, NetArgs};

pub fn run(exp: &ExperimentArgs, net: &NetArgs, summary: Option<&Path>, quiet: bool) -> Result<()> {
    // Before any thread starts, so that every role's thread (and zenoh's)
    // inherits the pinning.
    pin(net.cpu);
    let config = load_config(exp)?;
    let dir = run_dir(&config, exp);
    let resume = resume_from(exp, &config)?;
    std::fs::create_dir_all(&dir)
        .with_context(|| format!("create run folder {}", dir.display()))?;
    std::fs::write(dir.join("config.toml"), config.to_toml())?;
    let keys = Keys::new(&config.run.name).map_err(|e| anyhow!(e))?;
    let session = net_options(net).open()?;
    let stop = stop_flag();
    let services_stop = Arc::new(AtomicBool::new(false));
    let start = Instant::now();
    let monitor = Monitor::start(&session, &keys, config.run.env_steps, quiet)?;

    // Every role as a thread, in table order; each is waited for until it
    // listens, so that nothing is published before its subscribers exist.
    let mut running = Vec::new();
    for row in ROLES {
        for id in 0..(row.instances)(&config) {
            let (ready_tx, ready_rx) = mpsc::channel();
            let ctx = RoleContext {
                config: config.clone(),
                keys: keys.clone(),
                id,
                run_dir: dir.clone(),
                recording: None,
                stop: if row.serves {
                    services_stop.clone()
                } else {
                    stop.clone()
                },
                ready: Some(ready_tx),
                resume: resume.clone(),
                offline: Vec::new(),
            };
            let s = session.clone();
            let name = format!("{}-{id}", row.role);
            let handle = thread::Builder::new()
                .name(name.clone())
                .spawn(move || (row.start)(&s, ctx))?;
            if ready_rx.recv_timeout(Duration::from_secs(30)).is_err() {
                let why = match handle.join() {
                    Ok(Err(e)) => format!("{e:#}"),
                    Ok(Ok(_)) => "it ended at once".into(),
                    Err(_) => "it panicked".into(),
                };
                return Err(anyhow!("{name} did not start: {why}"));
            }
            running.push((row, name, handle));
        }
    }
    // Actors and the learner finish on their own; then the services are told to.
    // Joined as they end: a learner (or evaluator) that fails stops the
    // actors at once rather than leaving them to wait out their timeouts.
    let mut reports = Vec::new();
    let (services, mut finishers): (Vec<_>, Vec<_>) =
        running.into_iter().partition(|(row, _, _)| row.serves);
    finishers.reverse();
    let mut failed = None;
    while !finishers.is_empty() {
        let Some(k) = finishers.iter().position(|(_, _, h)| h.is_finished()) else {
            thread::sleep(Duration::from_millis(20));
            continue;
        };
        let (row, name, handle) = finishers.remove(k);
        match handle.join().map_err(|_| anyhow!("{name} panicked"))? {
            Ok(r) => reports.push(r),
            // Without data the learner cannot finish: stop it, keep what it has.
            Err(e) if row.role == Role::Actor => {
                stop.store(true, Ordering::SeqCst);
                tracing::error!("{name}: {e:#}");
            }
            Err(e) => {
                stop.store(true, Ordering::SeqCst);
                failed.get_or_insert(e.context(name));
            }
        }
    }
    if let Some(e) = failed {
        return Err(e);
    }
    services_stop.store(true, Ordering::SeqCst);
    for (_, name, handle) in services {
        reports.push(handle.join().map_err(|_| anyhow!("{name} panicked"))??);
    }
    monitor.finish();
    let wall_s = start.elapsed().as_secs_f64();
    let mut actors = Vec::new();
    let (mut learner, mut recorder, mut planner) = (None, None, None);
    for r in reports {
        match r {
            RoleReport::Actor(a) => actors.push(a),
            RoleReport::Learner(l) => learner = Some(l),
            RoleReport::Recorder(r) => recorder = Some(r),
            RoleReport::Planner(p) => planner = Some(p),
            RoleReport::Evaluator(_) | RoleReport::RewardLearner(_) => {}
        }
    }
    actors.reverse(); // joined last to first
    let learner = learner.ok_or_else(|| anyhow!("the run had no learner"))?;
    report(
        &config,
        &dir,
        wall_s,
        &Reports {
            learner: &learner,
            actors: &actors,
            recorder: recorder.as_ref(),
            planner: planner.as_ref(),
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

/// Actor steps acted with a plan, and with the fallback policy (LOOP).
fn plan_counts(actors: &[ActorReport]) -> (u64, u64) {
    let sum = |f: fn(&ActorReport) -> u64| actors.iter().map(f).sum();
    (sum(|a| a.planned), sum(|a| a.fallbacks))
}

/// Rejected payloads by cause, summed over the roles' reports.
fn rejected_by_cause<'a>(
    reports: impl Iterator<Item = &'a std::collections::BTreeMap<&'static str, u64>>,
) -> std::collections::BTreeMap<&'static str, u64> {
    let mut total = std::collections::BTreeMap::new();
    for (cause, n) in reports.flatten() {
        *total.entry(*cause).or_default() += n;
    }
    total
}

/// The summary JSON of a run (keys documented in the README); fields that
/// only other roles know are left out when their reports are absent.
pub fn summary_json(
    config: &Config,
    dir: &Path,
    wall_s: f64,
    reports: &Reports,
    recording: Option<PathBuf>,
) -> serde_json::Value {
    let Reports {
        learner,
        actors,
        recorder,
        planner,
    } = *reports;
    let eval = &learner.eval;
    let (planned, fallbacks) = plan_counts(actors);
    let mut value = json!({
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
        "recording": recording,
        "recording_error": recorder.and_then(|r| r.error.clone()),
        "checkpoint": learner.checkpoint,
        "weights_version": learner.weights_version,
        "update_gflops": learner.update_gflops,
        "eval_actor_return_mean": learner.eval_actor.as_ref().map(|e| e.return_mean()),
        "eval_plan_fallbacks": learner.eval_fallbacks,
        "model_version": learner.model_version,
        "model_fit_s": learner.model_fit_s,
        "imagined_transitions": learner.imagined,
        "stale_transitions": learner.stale,
        "lost_batches": learner.lost_batches,
        "lost_env_steps": learner.lost_env_steps,
        // Over training: the episodes the actors finished while it learnt.
        "return_mean": learner.training.return_mean,
        "cost_mean": learner.training.cost_mean,
        "unsafe_fraction": learner.training.unsafe_fraction,
        "cost_limit": learner.training.cost_limit,
        "training_episodes": learner.training.episodes,
        "training_iterations": learner.training.iterations,
        "recovery_updates": learner.recovery_updates,
        "rejected": learner.rejected + actors.iter().map(|a| a.rejected).sum::<u64>()
            + recorder.map_or(0, |r| r.rejected) + planner.map_or(0, |p| p.rejected),
        "rejected_by_cause": rejected_by_cause(
            [&learner.rejected_by_cause]
                .into_iter()
                .chain(actors.iter().map(|a| &a.rejected_by_cause))
                .chain(recorder.map(|r| &r.rejected_by_cause))
                .chain(planner.map(|p| &p.rejected_by_cause)),
        ),
    });
    if !actors.is_empty() {
        value["actor_env_steps"] = json!(actors.iter().map(|a| a.env_steps).collect::<Vec<_>>());
        value["planned_steps"] = json!(planned);
        value["plan_fallbacks"] = json!(fallbacks);
    }
    if planner.is_some() {
        value["planner"] = json!(planner);
    }
    value
}

/// Print the end-of-run lines and write the summary JSON (keys documented in the README).
pub fn report(
    config: &Config,
    dir: &Path,
    wall_s: f64,
    reports: &Reports,
    summary: Option<&Path>,
) -> Result<()> {
    let (learner, recorder, planner) = (reports.learner, reports.recorder, reports.planner);
    // The summary first: the lines below may go to a reader that has gone.
    let value = summary_json(
        config,
        dir,
        wall_s,
        reports,
        recorder.map(|r| r.path.clone()),
    );
    write_json(&dir.join("summary.json"), &value)?;
    if let Some(p) = summary {
        write_json(p, &value)?;
    }
    let eval = &learner.eval;
    say!(
        "evaluation: return {:.1} ± {:.1} over {} episodes, cost {:.2}",
        eval.return_mean(),
        eval.return_std(),
        eval.returns.len(),
        eval.cost_mean()
    );
    say!(
        "{} env steps, {} updates in {:.1} s ({:.0} updates/s, {:.1} GFLOP/s in updates)",
        learner.env_steps,
        learner.updates,
        wall_s,
        learner.updates as f64 / wall_s,
        learner.update_gflops
    );
    say!("checkpoint: {}", learner.checkpoint.display());
    if let Some(r) = recorder {
        say!("recording: {} ({} messages)", r.path.display(), r.messages);
        if let Some(e) = &r.error {
            say!("recording stopped before the run did: {e}");
        }
    }
    let (planned, fallbacks) = plan_counts(reports.actors);
    if let Some(p) = planner {
        say!(
            "planner: {} plans in {} batches ({:.2} ms per plan, {:.1} GFLOP/s); actors planned {planned} steps, fell back on {fallbacks}",
            p.replies,
            p.batches,
            1e3 * p.plan_s / p.replies.max(1) as f64,
            p.gflops
        );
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
                    &saferl_bus::any,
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
                    &saferl_bus::any,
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
                            say_err!("{steps}/{total} env steps {msg}");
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
