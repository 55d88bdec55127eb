//! The roles of a run, one table: `saferl run` starts them as threads,
//! `saferl launch` as processes, and `saferl <role>` runs one alone.
//!
//! Every role is `fn(&Session, RoleContext) -> Result<RoleReport>`; a new
//! role is one row of [`ROLES`] (and its subcommand in `main.rs`).

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::mpsc::Sender;
use std::sync::Arc;

use anyhow::{anyhow, bail, Result};
use saferl_actor::{run_actor, ActorOptions, ActorReport};
use saferl_core::config::{Config, RewardLearnerPlace};
use saferl_learner::{
    run_evaluator, run_learner, run_reward_learner, EvaluatorOptions, EvaluatorReport,
    LearnerOptions, LearnerReport, RewardLearnerOptions, RewardLearnerReport,
};
use saferl_planner::PlannerReport;
use saferl_record::{run_recorder, RecorderReport};
use saferl_wire::keys::{Keys, Role};
use zenoh::{Session, Wait};

use crate::common::{
    load_config, net_options, pin, planner_options, recording_metadata, resume_from, run_dir,
    stop_flag, write_json, ResumeFrom,
};
use crate::run::{recording_path, summary_json, Reports};
use crate::{ExperimentArgs, NetArgs};
use saferl_core::checkpoint::Checkpoint;
use saferl_learner::role::{decode_data, LearnerResume};
use saferl_record::Recording;

/// What a role is started with, whichever way it runs.
pub struct RoleContext {
    pub config: Config,
    pub keys: Keys,
    /// Its id among the instances of its role.
    pub id: u32,
    /// The run folder (checkpoints, the recording).
    pub run_dir: PathBuf,
    /// Where the recorder writes (default: the config's recording path).
    pub recording: Option<PathBuf>,
    /// Set to stop: Ctrl-C, or the end of the run for a role that serves.
    pub stop: Arc<AtomicBool>,
    /// Told once the role listens; whoever starts it waits, so that nothing
    /// the role must hear is published before it subscribed.
    pub ready: Option<Sender<()>>,
    /// The checkpoint the run goes on from (`--resume`).
    pub resume: Option<Arc<ResumeFrom>>,
    /// The learner learns from these recordings instead of actors (`--from`).
    pub offline: Vec<PathBuf>,
}

impl RoleContext {
    /// The run's recording (its first segment): `--path`, else the config's.
    fn recording_file(&self) -> PathBuf {
        self.recording
            .clone()
            .or_else(|| recording_path(&self.config, &self.run_dir))
            .unwrap_or_else(|| self.run_dir.join(saferl_record::RECORDING_FILE))
    }

    /// Tell the starter now (for roles that have nothing to subscribe to first).
    fn started(&mut self) {
        if let Some(r) = self.ready.take() {
            let _ = r.send(());
        }
    }
}

/// What a role reports when it ends.
pub enum RoleReport {
    Recorder(RecorderReport),
    Planner(PlannerReport),
    Evaluator(EvaluatorReport),
    Learner(Box<LearnerReport>),
    RewardLearner(RewardLearnerReport),
    Actor(ActorReport),
}

impl RoleReport {
    /// One line for the terminal when the role ran alone.
    pub fn line(&self, id: u32) -> String {
        match self {
            RoleReport::Recorder(r) => format!(
                "recording: {} ({} messages, {} rejected)",
                r.path.display(),
                r.messages,
                r.rejected
            ),
            RoleReport::Planner(r) => format!(
                "planner {id}: {} queries, {} replies in {} batches ({} without a model, {} dropped, {} rejected), {:.1} GFLOP/s",
                r.queries, r.replies, r.batches, r.no_model, r.dropped, r.rejected, r.gflops
            ),
            RoleReport::Evaluator(r) => format!(
                "evaluator {id}: {} evaluations, {} episodes in {:.1} s ({} rejected)",
                r.evaluations, r.episodes, r.eval_s, r.rejected
            ),
            RoleReport::Learner(r) => format!(
                "evaluation: return {:.1} ± {:.1} over {} episodes, cost {:.2}\ncheckpoint: {}",
                r.eval.return_mean(),
                r.eval.return_std(),
                r.eval.returns.len(),
                r.eval.cost_mean(),
                r.checkpoint.display()
            ),
            RoleReport::RewardLearner(r) => format!(
                "reward learner: {} reward updates in {:.1} s to {} env steps ({} rejected)",
                r.updates, r.fit_s, r.env_steps, r.rejected
            ),
            RoleReport::Actor(r) => format!(
                "actor {id}: {} env steps, {} episodes in {:.1} s",
                r.env_steps, r.episodes, r.wall_s
            ),
        }
    }
}

/// One row of [`ROLES`].
pub struct RoleRow {
    pub role: Role,
    /// The subcommand that runs one instance alone: `saferl <command...>`.
    pub command: &'static [&'static str],
    /// How many instances a run of this config starts (0: none).
    pub instances: fn(&Config) -> u32,
    /// Serves the others until the learner is done (then told to stop)
    /// rather than finishing work of its own.
    pub serves: bool,
    /// The rendezvous of `saferl launch`: it listens where the others
    /// connect, starts first and gets a core of its own.
    pub hub: bool,
    pub start: fn(&Session, RoleContext) -> Result<RoleReport>,
}

/// Every role, in the order `saferl run` starts them: those that listen
/// (recorder, planner, evaluator) before those that publish.
pub static ROLES: &[RoleRow] = &[
    RoleRow {
        role: Role::Recorder,
        command: &["record"],
        instances: |c| c.record.enabled as u32,
        serves: false, // it stops on the learner's stop message
        hub: false,
        start: recorder,
    },
    RoleRow {
        role: Role::Planner,
        command: &["planner"],
        instances: |c| c.mpc.as_ref().is_some_and(|l| l.embedded_planner) as u32,
        serves: true,
        hub: false,
        start: planner,
    },
    RoleRow {
        role: Role::Evaluator,
        command: &["evaluator"],
        instances: |_| 1,
        serves: true,
        hub: false,
        start: evaluator,
    },
    RoleRow {
        role: Role::RewardLearner,
        command: &["learner", "--only", "reward"],
        instances: |c| (c.run.reward_learner == RewardLearnerPlace::Separate) as u32,
        serves: true,
        hub: false,
        start: reward_learner,
    },
    RoleRow {
        role: Role::Learner,
        command: &["learner"],
        instances: |_| 1,
        serves: false,
        hub: true,
        start: learner,
    },
    RoleRow {
        role: Role::Actor,
        command: &["actor"],
        instances: |c| c.run.actors,
        serves: false,
        hub: false,
        start: actor,
    },
];

pub fn row(role: Role) -> &'static RoleRow {
    ROLES
        .iter()
        .find(|r| r.role == role)
        .expect("every role has a row")
}

fn recorder(session: &Session, ctx: RoleContext) -> Result<RoleReport> {
    let mut path = ctx.recording_file();
    let mut metadata = recording_metadata(&ctx.config);
    // A resumed run records a new segment beside the old ones.
    if let Some(r) = &ctx.resume {
        let from = r.meta.resume.iter().flat_map(|p| &p.actors);
        let from = from.map(|(&a, p)| (a, p.env_steps)).collect();
        path = saferl_record::resumed_segment(&path, &from, &mut metadata);
    }
    let r = run_recorder(
        session,
        &ctx.keys,
        &ctx.config.record,
        &path,
        metadata,
        saferl_record::RecorderRun {
            stop: ctx.stop,
            ready: ctx.ready,
            learner_gone: std::time::Duration::from_secs_f64(ctx.config.run.learner_gone_s),
            actors: ctx.config.run.actors,
            max_batch: ctx.config.max_batch_len(),
            budget: ctx.config.run.env_steps,
        },
    )?;
    Ok(RoleReport::Recorder(r))
}

fn planner(session: &Session, ctx: RoleContext) -> Result<RoleReport> {
    let opts =
        planner_options(&ctx.config, &ctx.keys, ctx.id, ctx.stop, ctx.ready).ok_or_else(|| {
            anyhow!("the config has no [loop] table: a model-free run has nothing to plan")
        })?;
    Ok(RoleReport::Planner(saferl_planner::run_planner(
        session, opts,
    )?))
}

fn evaluator(session: &Session, ctx: RoleContext) -> Result<RoleReport> {
    let r = run_evaluator(
        session,
        EvaluatorOptions {
            config: ctx.config,
            keys: ctx.keys,
            id: ctx.id,
            stop: ctx.stop,
            ready: ctx.ready,
        },
    )?;
    Ok(RoleReport::Evaluator(r))
}

fn learner(session: &Session, mut ctx: RoleContext) -> Result<RoleReport> {
    ctx.started();
    let expert = crate::tools::load_expert(&ctx.config)?;
    if ctx.resume.is_some() && !ctx.offline.is_empty() {
        return Err(anyhow!(
            "--resume and --from together: an offline learner starts from its recordings' beginning"
        ));
    }
    let resume = match &ctx.resume {
        Some(r) => Some(learner_resume(r, &ctx)?),
        None => None,
    };
    let offline = match ctx.offline.is_empty() {
        true => None,
        false => Some(recorded_transitions(&ctx.offline)?),
    };
    let r = run_learner(
        session,
        LearnerOptions {
            config: ctx.config,
            keys: ctx.keys,
            run_dir: ctx.run_dir,
            stop: ctx.stop,
            expert,
            resume,
            offline,
        },
    )?;
    Ok(RoleReport::Learner(Box::new(r)))
}

fn reward_learner(session: &Session, ctx: RoleContext) -> Result<RoleReport> {
    let expert = crate::tools::load_expert(&ctx.config)?;
    let resume = match &ctx.resume {
        Some(r) => Some(Checkpoint::load(&r.dir)?),
        None => None,
    };
    let r = run_reward_learner(
        session,
        RewardLearnerOptions {
            config: ctx.config,
            keys: ctx.keys,
            stop: ctx.stop,
            ready: ctx.ready,
            expert,
            resume,
        },
    )?;
    Ok(RoleReport::RewardLearner(r))
}

/// The checkpoint and the data the learner had consumed up to it: the
/// checkpoint's own data file, else the run's recording (all segments).
fn learner_resume(r: &ResumeFrom, ctx: &RoleContext) -> Result<LearnerResume> {
    let checkpoint = Checkpoint::load(&r.dir)?;
    let point = r.meta.resume.clone().unwrap_or_default();
    let data = match &point.data_file {
        Some(file) => decode_data(&std::fs::read(r.dir.join(file))?)?,
        None => {
            let path = ctx.recording_file();
            if !path.exists() {
                return Err(anyhow!(
                    "--resume: the checkpoint holds no data and there is no recording at {} to refill the learner from (record the run, or set checkpoint.store_buffer = true)",
                    path.display()
                ));
            }
            Recording::run_transitions(&path)?
        }
    };
    Ok(LearnerResume { checkpoint, data })
}

/// Every recorded transition batch of these recordings, in recorded order;
/// each (recording, actor) pair becomes an actor of its own.
fn recorded_transitions(paths: &[PathBuf]) -> Result<Vec<saferl_wire::TransitionBatch>> {
    let mut ids: std::collections::BTreeMap<(usize, u32), u32> = Default::default();
    let mut out = Vec::new();
    for (k, path) in paths.iter().enumerate() {
        let batches = Recording::run_transitions(path)?;
        if batches.is_empty() {
            return Err(anyhow!(
                "--from {}: no recorded transitions",
                path.display()
            ));
        }
        for mut b in batches {
            let next = ids.len() as u32;
            b.actor = *ids.entry((k, b.actor)).or_insert(next);
            out.push(b);
        }
    }
    Ok(out)
}

fn actor(session: &Session, mut ctx: RoleContext) -> Result<RoleReport> {
    if ctx.id >= ctx.config.run.actors {
        return Err(anyhow!(
            "--id {}: the run has run.actors = {} (ids 0..{})",
            ctx.id,
            ctx.config.run.actors,
            ctx.config.run.actors
        ));
    }
    ctx.started();
    // Nothing is published before those who must hear it are there.
    let mut wait_for = vec![Role::Learner];
    if ctx.config.run.reward_learner == RewardLearnerPlace::Separate {
        wait_for.push(Role::RewardLearner);
    }
    if ctx.config.record.enabled {
        wait_for.push(Role::Recorder);
    }
    let r = run_actor(
        session,
        ActorOptions {
            config: ctx.config,
            keys: ctx.keys,
            id: ctx.id,
            stop: ctx.stop,
            wait_for,
            resume: ctx.resume.as_ref().and_then(|r| r.actor(ctx.id)),
        },
    )?;
    Ok(RoleReport::Actor(r))
}

/// What `saferl <role>` takes beyond the experiment and the network.
#[derive(Default)]
pub struct AloneArgs {
    pub id: u32,
    /// The learner's summary JSON.
    pub summary: Option<PathBuf>,
    /// The recorder's file.
    pub recording: Option<PathBuf>,
    /// The learner's recordings to learn from offline.
    pub from: Vec<PathBuf>,
}

/// `saferl <role>`: one instance of a role in this process, joining the
/// run by its name.
pub fn alone(role: Role, exp: &ExperimentArgs, net: &NetArgs, args: AloneArgs) -> Result<()> {
    pin(net.cpu);
    let config = load_config(exp)?;
    let dir = run_dir(&config, exp);
    let resume = resume_from(exp, &config)?;
    if role == Role::Learner {
        std::fs::create_dir_all(&dir)?;
    }
    let keys = Keys::new(&config.run.name).map_err(|e| anyhow!(e))?;
    let session = net_options(net).open()?;
    let start = std::time::Instant::now();
    let ctx = RoleContext {
        config: config.clone(),
        keys,
        id: args.id,
        run_dir: dir.clone(),
        recording: args.recording,
        stop: stop_flag(),
        ready: None,
        resume,
        offline: args.from,
    };
    let report = (row(role).start)(&session, ctx)?;
    say!("{}", report.line(args.id));
    if let (RoleReport::Learner(l), Some(path)) = (&report, &args.summary) {
        let reports = Reports {
            learner: l,
            actors: &[],
            recorder: None,
            planner: None,
        };
        let recording = recording_path(&config, &dir).filter(|p| p.exists());
        let value = summary_json(
            &config,
            &dir,
            start.elapsed().as_secs_f64(),
            &reports,
            recording,
        );
        write_json(path, &value)?;
    }
    session.close().wait().map_err(|e| anyhow!("{e}"))?;
    // A recorder alone exists to record: its file stopping early is its failure.
    if let RoleReport::Recorder(RecorderReport { error: Some(e), .. }) = &report {
        bail!("the recording stopped before the run did: {e}");
    }
    Ok(())
}
