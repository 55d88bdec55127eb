//! `saferl`: run, launch, record, replay, inspect, evaluate and benchmark.

/// `println!` that ignores write errors: a closed pipe (the launching
/// script gone, `saferl inspect --json | head`) must neither stop a run
/// before its recording and summary are finished nor panic a command.
macro_rules! say {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stdout(), $($arg)*);
    }};
}

/// `eprintln!`, ignoring write errors as [`say!`] does.
macro_rules! say_err {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stderr(), $($arg)*);
    }};
}

mod bench;
mod certs;
mod common;
mod export;
mod inspect;
mod launch;
mod plot;
mod render;
mod roles;
mod run;
mod tools;

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};
use roles::AloneArgs;
use saferl_wire::keys::Role;

#[derive(Parser)]
#[command(
    name = "saferl",
    version,
    about = "Safe and efficient deep RL over zenoh: LOOP, f-IRL, LBPO, TD3, SAC"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// Options every command that reads an experiment config takes.
#[derive(Args, Clone, Debug, Default)]
pub struct ExperimentArgs {
    /// Experiment file (TOML), e.g. configs/sac-pendulum.toml.
    pub config: PathBuf,
    /// Seed (overrides run.seed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Env-step budget over all actors (overrides run.env_steps).
    #[arg(long)]
    pub steps: Option<u64>,
    /// One actor in lockstep with the learner: bit-identical runs.
    #[arg(long)]
    pub lockstep: bool,
    /// Override any config key, e.g. --set agent.gamma=0.98 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Run name to join or create (overrides run.name; the key prefix saferl/<run>/).
    #[arg(long)]
    pub run: Option<String>,
    /// Run folder (default: <run.out_dir>/<run.name>/<time>-s<seed>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Expert recording for reward learning (overrides expert.path; see `saferl expert`).
    #[arg(long)]
    pub expert: Option<PathBuf>,
    /// Go on from a run's newest checkpoint (a run folder) or from a
    /// checkpoint folder: the run continues in its folder, bit for bit in
    /// lockstep. Only run.env_steps, run.reward_learner, checkpoint.*,
    /// eval.* and record.* may differ from the checkpoint's config.
    #[arg(long, value_name = "RUN_DIR|CHECKPOINT")]
    pub resume: Option<PathBuf>,
    /// Start the policy from a checkpoint's (a run folder's newest, or a
    /// checkpoint folder): the safe initial policy of the safe methods
    /// (overrides agent.init).
    #[arg(long, value_name = "RUN_DIR|CHECKPOINT")]
    pub init: Option<PathBuf>,
    /// Once the learner has left without a stop, wait for a restarted one
    /// (a year) instead of ending after run.learner_gone_s.
    #[arg(long)]
    pub wait_for_learner: bool,
}

/// How a process joins zenoh.
#[derive(Args, Clone, Debug, Default)]
pub struct NetArgs {
    /// zenoh mode: peer, client or router (default: peer).
    #[arg(long)]
    pub mode: Option<String>,
    /// Endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable).
    #[arg(long)]
    pub listen: Vec<String>,
    /// Endpoint to connect to (repeatable).
    #[arg(long)]
    pub connect: Vec<String>,
    /// zenoh JSON5 config file (see broker-config/).
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Enable multicast scouting (off by default so parallel runs never cross-talk).
    #[arg(long)]
    pub multicast: bool,
    /// Pin this process to one CPU core.
    #[arg(long)]
    pub cpu: Option<usize>,
}

/// `saferl learner --only`.
#[derive(Clone, Copy, clap::ValueEnum)]
enum LearnerHalf {
    Reward,
    Policy,
}

#[derive(Subcommand)]
enum Command {
    /// Run every role in one process on one embedded zenoh session (no router, no network).
    Run {
        #[command(flatten)]
        exp: ExperimentArgs,
        #[command(flatten)]
        net: NetArgs,
        /// Write machine-readable results (JSON) here.
        #[arg(long)]
        summary: Option<PathBuf>,
        /// No progress bar or progress lines.
        #[arg(long)]
        quiet: bool,
    },
    /// Start the roles as separate processes on this machine, pinned apart; Ctrl-C stops them cleanly.
    Launch {
        #[command(flatten)]
        exp: ExperimentArgs,
        /// Loopback port of the rendezvous endpoint (the learner listens there).
        #[arg(long, default_value_t = 17447)]
        port: u16,
        #[arg(long)]
        summary: Option<PathBuf>,
        /// Print the command of each process (one per line) instead of starting them.
        #[arg(long)]
        print: bool,
    },
    /// Run one actor process, joining a run by its name.
    Actor {
        #[command(flatten)]
        exp: ExperimentArgs,
        #[command(flatten)]
        net: NetArgs,
        /// Actor id (0-based).
        #[arg(long, default_value_t = 0)]
        id: u32,
    },
    /// Run the planner process (LOOP), joining a run by its name.
    Planner {
        #[command(flatten)]
        exp: ExperimentArgs,
        #[command(flatten)]
        net: NetArgs,
        /// Planner id (0-based).
        #[arg(long, default_value_t = 0)]
        id: u32,
    },
    /// Run the evaluator process: evaluates the weights the learner asks
    /// about on its own environment, so that the learner keeps updating.
    Evaluator {
        #[command(flatten)]
        exp: ExperimentArgs,
        #[command(flatten)]
        net: NetArgs,
        /// Evaluator id (0-based).
        #[arg(long, default_value_t = 0)]
        id: u32,
    },
    /// Run the learner process, joining a run by its name.
    Learner {
        #[command(flatten)]
        exp: ExperimentArgs,
        #[command(flatten)]
        net: NetArgs,
        #[arg(long)]
        summary: Option<PathBuf>,
        /// Learn offline from recorded transitions (a recording or a run
        /// folder; repeatable), in recorded order, without actors.
        #[arg(long = "from", value_name = "REC")]
        from: Vec<PathBuf>,
        /// A reward-learning algorithm's half: `reward` trains the reward
        /// model, `policy` the agent on its newest state (both imply
        /// `run.reward_learner = "separate"`; default: both in this process).
        #[arg(long, value_enum)]
        only: Option<LearnerHalf>,
    },
    /// Record a run's key space to MCAP.
    Record {
        #[command(flatten)]
        exp: ExperimentArgs,
        #[command(flatten)]
        net: NetArgs,
        /// Recording file (default: <run folder>/recording.mcap).
        #[arg(long)]
        path: Option<PathBuf>,
    },
    /// Republish a recording (a run folder or any of its segments: all of
    /// them, as one run) onto zenoh; control messages only with --with-control.
    Replay {
        file: PathBuf,
        #[command(flatten)]
        net: NetArgs,
        /// As fast as possible instead of at recorded pace.
        #[arg(long)]
        fast: bool,
        /// Pace multiplier (2 = twice as fast as recorded).
        #[arg(long, default_value_t = 1.0)]
        speed: f64,
        /// Publish under this run name instead of the recorded one.
        #[arg(long)]
        run: Option<String>,
        /// Also replay control messages (stop, acks, collection and
        /// evaluation requests): they steer whatever run has the name.
        #[arg(long)]
        with_control: bool,
    },
    /// Write a run's transitions (npz or csv), episodes and metrics (csv) for
    /// numpy and pandas: every segment of the run, superseded steps dropped.
    Export {
        /// A recording (.mcap, any segment) or a run folder.
        file: PathBuf,
        /// Folder to write into (created).
        #[arg(long)]
        out: PathBuf,
        /// Transitions as transitions.npz (numpy) or transitions.csv, or none (the tables alone).
        #[arg(long, value_enum, default_value_t = export::Format::Npz)]
        format: export::Format,
    },
    /// Print a recording's channels, counts, episodes and returns; draw its learning curve.
    Inspect {
        file: PathBuf,
        /// Machine-readable output.
        #[arg(long)]
        json: bool,
        /// Learning-curve picture (.png or .svg); default: next to the recording.
        #[arg(long)]
        plot: Option<PathBuf>,
    },
    /// Evaluation curves of several runs in one picture, grouped by label
    /// (`LABEL=REC[,REC...]`: the seeds of one method), with the first env
    /// step at which each run's evaluation reached `--solved`.
    Compare {
        /// `LABEL=RECORDING[,RECORDING...]`, one per method.
        groups: Vec<String>,
        /// Picture (.png or .svg).
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value = "evaluation return")]
        title: String,
        /// Evaluation return that counts as solved (may be negative: `--solved -200`).
        #[arg(long, allow_negative_numbers = true)]
        solved: Option<f64>,
        /// The episode-cost limit of a constrained task: adds the training
        /// cost picture (OUT's name with -cost) and each run's unsafe fraction.
        #[arg(long, allow_negative_numbers = true)]
        cost_limit: Option<f64>,
        #[arg(long)]
        json: bool,
    },
    /// Evaluate a checkpoint with deterministic actions (or, with
    /// `--explore`, as its actors acted).
    Eval {
        checkpoint: PathBuf,
        /// Environment (default: the checkpoint's).
        #[arg(long)]
        env: Option<String>,
        #[arg(long, default_value_t = 10)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Act as the behaviour policy: the head's exploration (a
        /// deterministic policy's action noise, a Gaussian's samples), seeded.
        #[arg(long)]
        explore: bool,
        #[arg(long)]
        json: bool,
    },
    /// Draw one episode as an animated GIF (.gif) or a picture strip (.png).
    Render {
        /// Environment to render.
        #[arg(long)]
        env: String,
        /// Act with this checkpoint's policy (deterministic); default: uniform random actions.
        #[arg(long)]
        policy: Option<PathBuf>,
        /// Output file (.gif or .png).
        #[arg(long)]
        out: PathBuf,
        /// Seed of the episode's reset.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Stop after this many steps (default: the environment's horizon).
        #[arg(long)]
        max_steps: Option<usize>,
    },
    /// Record a checkpoint's policy as expert data: one recording of N episodes.
    Expert {
        checkpoint: PathBuf,
        #[arg(long, default_value_t = 10)]
        episodes: usize,
        /// The recording to write (.mcap).
        #[arg(long)]
        out: PathBuf,
        /// Sample actions from the policy (default: its deterministic action).
        #[arg(long)]
        stochastic: bool,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// List the registered algorithms with their config tables and defaults.
    Algos {
        #[arg(long)]
        json: bool,
    },
    /// List the registered environments.
    Envs {
        #[arg(long)]
        json: bool,
    },
    /// Benchmarks: `nn [ALGO]` (sgemm, every algorithm's update or one), `codec`, `env NAME`, `planner`.
    Bench {
        /// nn, codec, env or planner.
        what: String,
        /// Environment name for `env`; for `nn`, one algorithm to time alone.
        name: Option<String>,
        #[arg(long)]
        json: bool,
        /// Copies stepped together (env).
        #[arg(long, default_value_t = 1)]
        vec: usize,
        /// Seconds per measurement.
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
    },
    /// Make a secured cluster's credentials: a CA, a certificate and a
    /// password per identity (router, learner, reward-learner, planner,
    /// evaluator, recorder, actor-0..N-1) and each one's zenoh config
    /// (TLS with client certificates, user/password, the router's access
    /// control by identity).
    Certs {
        /// Folder to write into (the configs name the files under it as given).
        #[arg(long)]
        out: PathBuf,
        /// Actors, one identity each.
        #[arg(long, default_value_t = 2)]
        actors: u32,
        /// The router's endpoint as clients reach it.
        #[arg(long, default_value = "tls/127.0.0.1:7447")]
        router: String,
        /// Another host name or IP address the certificates hold (repeatable;
        /// localhost and 127.0.0.1 always).
        #[arg(long = "host")]
        hosts: Vec<String>,
        /// Days the certificates are valid.
        #[arg(long, default_value_t = 365)]
        days: u32,
        /// Replace the folder's existing authority.
        #[arg(long)]
        force: bool,
    },
    /// Run a zenoh router (zenoh's own routing, access control and
    /// authentication, as zenohd would) until Ctrl-C.
    Router {
        #[command(flatten)]
        net: NetArgs,
    },
}

fn main() {
    common::init_tracing();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Run {
            exp,
            net,
            summary,
            quiet,
        } => run::run(&exp, &net, summary.as_deref(), quiet),
        Command::Launch {
            exp,
            port,
            summary,
            print,
        } => launch::launch(&exp, port, summary.as_deref(), print),
        Command::Actor { exp, net, id } => roles::alone(
            Role::Actor,
            &exp,
            &net,
            AloneArgs {
                id,
                ..Default::default()
            },
        ),
        Command::Planner { exp, net, id } => roles::alone(
            Role::Planner,
            &exp,
            &net,
            AloneArgs {
                id,
                ..Default::default()
            },
        ),
        Command::Evaluator { exp, net, id } => roles::alone(
            Role::Evaluator,
            &exp,
            &net,
            AloneArgs {
                id,
                ..Default::default()
            },
        ),
        Command::Learner {
            mut exp,
            net,
            summary,
            from,
            only,
        } => {
            if only.is_some() {
                exp.set.push("run.reward_learner=\"separate\"".into());
            }
            let role = match only {
                Some(LearnerHalf::Reward) => Role::RewardLearner,
                _ => Role::Learner,
            };
            roles::alone(
                role,
                &exp,
                &net,
                AloneArgs {
                    summary,
                    from,
                    ..Default::default()
                },
            )
        }
        Command::Record { exp, net, path } => roles::alone(
            Role::Recorder,
            &exp,
            &net,
            AloneArgs {
                recording: path,
                ..Default::default()
            },
        ),
        Command::Replay {
            file,
            net,
            fast,
            speed,
            run,
            with_control,
        } => inspect::replay(
            &file,
            &net,
            if fast { None } else { Some(speed) },
            run,
            with_control,
        ),
        Command::Export { file, out, format } => export::export(&file, &out, format),
        Command::Inspect { file, json, plot } => inspect::inspect(&file, json, plot.as_deref()),
        Command::Compare {
            groups,
            out,
            title,
            solved,
            cost_limit,
            json,
        } => inspect::compare(&groups, &out, &title, solved, cost_limit, json),
        Command::Eval {
            checkpoint,
            env,
            episodes,
            seed,
            explore,
            json,
        } => tools::eval(&checkpoint, env.as_deref(), episodes, seed, explore, json),
        Command::Render {
            env,
            policy,
            out,
            seed,
            max_steps,
        } => tools::render(&env, policy.as_deref(), &out, seed, max_steps),
        Command::Expert {
            checkpoint,
            episodes,
            out,
            stochastic,
            seed,
        } => tools::expert(&checkpoint, episodes, &out, stochastic, seed),
        Command::Algos { json } => tools::algos(json),
        Command::Envs { json } => tools::envs(json),
        Command::Bench {
            what,
            name,
            json,
            vec,
            seconds,
        } => bench::bench(&what, name.as_deref(), json, vec, seconds),
        Command::Certs {
            out,
            actors,
            router,
            hosts,
            days,
            force,
        } => certs::certs(&certs::CertsOptions {
            out,
            actors,
            hosts,
            router,
            days,
            force,
        }),
        Command::Router { net } => tools::router(&net),
    };
    if let Err(e) = result {
        say_err!("saferl: error: {e:#}");
        std::process::exit(1);
    }
}
