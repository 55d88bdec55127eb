//! LOOP end to end: actor, planner and learner as separate processes over
//! zenoh on loopback. Killing the planner mid-run makes the actor fall back
//! to its own policy and go on; a restarted planner picks up the current
//! weights (late join) and planning resumes. Safe LOOP runs with action
//! repeat and the cost the environment reads off predicted observations.

mod common;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::*;
use saferl_bus::{any, Latest, NetOptions, Rejects};
use saferl_record::Recording;
use saferl_wire::{AnyMessage, Metrics};

/// A tiny, fast LOOP-TD3 config on pendulum: small networks, a small
/// ensemble refitted often, a small CEM-AG population.
fn loop_config(dir: &Path, name: &str, steps: u64) -> PathBuf {
    let text = format!(
        r#"
[run]
name = "{name}"
seed = 5
env_steps = {steps}
max_lag_steps = 200
[env]
name = "pendulum"
[agent]
algo = "td3"
hidden = [32, 32]
batch_size = 32
warmup_steps = 200
publish_every = 20
[actor]
batch_steps = 20
wait_timeout_s = 30
[loop]
model_train_every = 200
plan_timeout_ms = 300
augment = true
{TINY_PLANNER}{TINY_MODEL}"#
    );
    write_config(dir, name, &text)
}

fn write_config(dir: &Path, name: &str, text: &str) -> PathBuf {
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

/// The actor's newest metrics, watched from the test's own zenoh session.
struct Watch {
    latest: Latest<Metrics>,
}

impl Watch {
    fn value(&self, name: &str) -> f64 {
        self.latest
            .with(|m| m.and_then(|m| m.get(name)))
            .unwrap_or(0.0)
    }
    fn steps(&self) -> u64 {
        self.latest.with(|m| m.map_or(0, |m| m.env_steps))
    }
    /// Wait until `ok` holds for the newest metrics; panic after `timeout`.
    fn until(&self, what: &str, timeout: Duration, ok: impl Fn(&Watch) -> bool) {
        let start = Instant::now();
        while !ok(self) {
            assert!(
                start.elapsed() < timeout,
                "{what}: not within {timeout:?} (actor at {} steps, planned {}, fallbacks {})",
                self.steps(),
                self.value("planned_steps"),
                self.value("plan_fallbacks")
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

/// A learner restarted without `--resume` counts its versions from 1
/// again: the actor and the planner, which ran on, forget the versions they
/// held when its predecessor's liveliness token went, and take the new
/// learner's weights and model (the actor acts with the new policy version,
/// the planner plans with the new model).
#[test]
fn a_restarted_learner_is_heard_by_the_actor_and_planner_that_ran_on() {
    let dir = scratch("learner-restart");
    let name = "learner-restart";
    let cfg = loop_config(&dir, name, 1_000_000);
    let hub = free_endpoint();
    // The test's session is the rendezvous, so that the learner can go and come.
    let session = NetOptions {
        listen: vec![hub.clone()],
        ..Default::default()
    }
    .open()
    .unwrap();
    let start_role = |role: &str, out: &str, extra: &[&str]| {
        let mut cmd = saferl();
        cmd.args([
            role,
            cfg.to_str().unwrap(),
            "--out",
            dir.join(out).to_str().unwrap(),
        ])
        .args(["--connect", &hub, "--listen", "tcp/127.0.0.1:0"])
        .args([
            "--set",
            "record.enabled=false",
            "--set",
            "actor.wait_timeout_s=60",
            // The roles that run on wait for the restarted learner however
            // long it takes to start and be seen (not run.learner_gone_s).
            "--wait-for-learner",
        ])
        .args(extra);
        Proc::spawn(role, &mut cmd)
    };
    let watch = Watch {
        latest: Latest::new(
            &session,
            format!("saferl/{name}/metrics/actor/0"),
            Rejects::new(),
            any,
            |old: &Metrics, new: &Metrics| new.wall_s >= old.wall_s,
        )
        .unwrap(),
    };
    let mut first = start_role("learner", "first", &[]);
    let mut planner = start_role("planner", "run", &[]);
    let mut actor = start_role("actor", "run", &[]);
    let minute = Duration::from_secs(60);
    watch.until("the first learner's versions grow", 2 * minute, |w| {
        w.value("policy_version") >= 30.0 && w.value("plan_model_version") >= 3.0
    });
    // What the actor and planner hold now (a later metrics message may
    // carry no plan diagnostics: read them before the kill).
    let (policy_before, model_before) = (
        watch.value("policy_version"),
        watch.value("plan_model_version"),
    );
    assert!(policy_before >= 30.0 && model_before >= 3.0);
    first.signal(libc::SIGKILL);
    let _ = first.child.take().map(|mut c| c.wait());
    // Its token goes when zenoh notices (the lease); then a new learner.
    let learner_key = format!("saferl/{name}/alive/learner/*");
    let gone = Instant::now();
    while saferl_bus::wait_for_liveliness(&session, &learner_key, Duration::from_millis(300))
        .unwrap()
    {
        assert!(gone.elapsed() < minute, "the killed learner's token stays");
    }
    // The new learner joins a run already thousands of steps in: with one
    // update per 100 steps it owes few, and with a model fit every 5,000
    // steps its versions stay below the first's for the rest of the test
    // (ignored, without forgetting).
    let slow = [
        "--set",
        "agent.updates_per_step=0.01",
        "--set",
        "loop.model_train_every=5000",
    ];
    let mut second = start_role("learner", "second", &slow);
    watch.until(
        "the actor acts with the new learner's weights",
        2 * minute,
        |w| {
            let v = w.value("policy_version");
            v >= 1.0 && v < policy_before
        },
    );
    watch.until(
        "the planner plans with the new learner's model",
        2 * minute,
        |w| {
            let m = w.value("plan_model_version");
            m >= 1.0 && m < model_before
        },
    );
    actor.signal(libc::SIGINT);
    actor.wait_ok(minute);
    second.signal(libc::SIGINT);
    second.wait_ok(2 * minute);
    planner.wait_ok(minute);
}

#[test]
fn killing_the_planner_makes_the_actor_fall_back_and_a_restart_resumes_planning() {
    let dir = scratch("loop-processes");
    let name = "loop-procs";
    // Far more steps than the test needs: it ends the run with Ctrl-C.
    let cfg = loop_config(&dir, name, 1_000_000);
    let rendezvous = &free_endpoint();
    let (mut learner, summary) = learner_with_summary(&cfg, &dir, rendezvous);
    let mut recorder = role("record", &cfg, &dir, rendezvous, &[]);
    let mut first_planner = role("planner", &cfg, &dir, rendezvous, &[]);
    let mut actor = role("actor", &cfg, &dir, rendezvous, &[]);

    let session = NetOptions {
        connect: vec![rendezvous.into()],
        listen: vec!["tcp/127.0.0.1:0".into()],
        ..Default::default()
    }
    .open()
    .unwrap();
    let watch = Watch {
        latest: Latest::new(
            &session,
            format!("saferl/{name}/metrics/actor/0"),
            Rejects::new(),
            any,
            |old: &Metrics, new: &Metrics| new.wall_s >= old.wall_s,
        )
        .unwrap(),
    };
    let minute = Duration::from_secs(60);
    watch.until("the actor plans", 2 * minute, |w| {
        w.value("planned_steps") >= 100.0
    });

    // SIGKILL: no goodbye; the actor must notice by itself.
    first_planner.signal(libc::SIGKILL);
    let _ = first_planner.child.take().map(|mut c| c.wait());
    std::thread::sleep(Duration::from_millis(1500));
    let planned_at_kill = watch.value("planned_steps");
    let fallbacks_at_kill = watch.value("plan_fallbacks");
    let steps_at_kill = watch.steps();
    watch.until("the actor falls back and goes on", minute, |w| {
        w.value("plan_fallbacks") >= fallbacks_at_kill + 200.0 && w.steps() >= steps_at_kill + 200
    });
    assert!(
        watch.value("planned_steps") <= planned_at_kill + 1.0,
        "nothing answers while the planner is down"
    );

    let planned_before_restart = watch.value("planned_steps");
    eprintln!(
        "killed at {steps_at_kill} steps ({planned_at_kill} planned, {fallbacks_at_kill} fallbacks); \
         restart at {} steps ({planned_before_restart} planned, {} fallbacks)",
        watch.steps(),
        watch.value("plan_fallbacks")
    );
    let mut second_planner = role("planner", &cfg, &dir, rendezvous, &[]);
    watch.until("planning resumes after the restart", minute, |w| {
        w.value("planned_steps") >= planned_before_restart + 100.0
    });

    eprintln!(
        "resumed: {} steps, {} planned, {} fallbacks",
        watch.steps(),
        watch.value("planned_steps"),
        watch.value("plan_fallbacks")
    );
    // Ctrl-C: the actor stops, the learner checkpoints, evaluates (through
    // the planner) and tells the planner and the recorder to stop.
    actor.signal(libc::SIGINT);
    actor.wait_ok(minute);
    learner.signal(libc::SIGINT);
    learner.wait_ok(2 * minute);
    second_planner.wait_ok(minute);
    recorder.wait_ok(minute);

    // The recording holds the published dynamics models, in version order.
    let rec = Recording::read(&dir.join("recording.mcap")).unwrap();
    let mut models = Vec::new();
    let mut transitions = 0;
    for (m, msg) in rec.decoded() {
        match msg.expect("every recorded message decodes") {
            AnyMessage::Model(m) => models.push(m.version),
            AnyMessage::Transitions(b) if m.topic.contains("/exp/") => transitions += b.len(),
            _ => {}
        }
    }
    let summary: serde_json::Value = read_json(&summary);
    let consumed = summary["env_steps"].as_u64().unwrap();
    assert!(
        consumed as usize <= transitions,
        "{consumed} > {transitions}"
    );
    assert!(
        models.len() as u64 >= consumed / 200 - 1,
        "a model every 200 steps of {consumed}: {models:?}"
    );
    assert!(models.windows(2).all(|w| w[0] < w[1]), "{models:?}");
    assert_eq!(summary["model_version"], *models.last().unwrap());
    // Replay augmentation: both planners sent imagined transitions.
    let imagined = summary["imagined_transitions"].as_u64().unwrap();
    assert!(imagined >= 2 * 256, "{imagined}");
    let recorded_imagined = rec
        .channel_counts()
        .iter()
        .filter(|(k, _)| k.starts_with(&format!("saferl/{name}/imagined/")))
        .map(|(_, n)| *n)
        .sum::<u64>();
    assert!(recorded_imagined >= 2, "{recorded_imagined}");
}

/// Safe LOOP end to end on a Safety Gym task: actions repeated 5 times (1000
/// env steps are 200 agent steps), the planner constraining the hazard cost
/// it reads off predicted observations and reporting what it judged safe.
/// A threshold the task cannot honour is refused before anything starts.
#[test]
fn safe_loop_plans_with_the_observed_cost_under_action_repeat() {
    let dir = scratch("safe-loop");
    let name = "safe-loop-tiny";
    let text = format!(
        r#"
[run]
name = "{name}"
seed = 3
env_steps = 450
lockstep = true
[env]
name = "point-goal1"
action_repeat = 5
[agent]
algo = "sac"
hidden = [32, 32]
batch_size = 32
warmup_steps = 150
[actor]
batch_steps = 50
[loop]
model_train_every = 150
plan_timeout_ms = 2000
[planner]
optimizer = "mppi"
horizon = 4
population = 16
actor_trajectories = 2
actor_sampling = true
elites = 4
iterations = 2
particles = 2
terminal_value = "last_action"
cost_threshold = 0.2
cost = "observed"
min_safe = 4
{TINY_MODEL}"#
    );
    let cfg = write_config(dir.as_path(), name, &text);
    let summary = dir.join("summary.json");
    run_ok(saferl().args([
        "run",
        cfg.to_str().unwrap(),
        "--quiet",
        "--out",
        dir.join("run").to_str().unwrap(),
        "--summary",
        summary.to_str().unwrap(),
    ]));
    let s: serde_json::Value = read_json(&summary);
    let rec = Recording::read(Path::new(s["recording"].as_str().unwrap())).unwrap();
    let lengths: Vec<u64> = rec
        .decoded()
        .filter_map(|(_, m)| match m {
            Ok(AnyMessage::Episode(e)) => Some(e.length),
            _ => None,
        })
        .collect();
    assert_eq!(
        lengths,
        vec![200, 200],
        "1000 env steps in 200 repeated actions"
    );
    let planner = &s["planner"];
    assert!(planner["replies"].as_u64().unwrap() > 100, "{planner}");
    let safe = planner["safe_fraction_mean"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&safe), "{planner}");

    // A threshold below every possible cost (the hazard cost is >= 0): no
    // sequence is ever safe, so the observed cost reached every plan.
    run_ok(saferl().args([
        "run",
        cfg.to_str().unwrap(),
        "--quiet",
        "--steps",
        "250",
        "--set",
        "planner.cost_threshold=-1.0",
        "--out",
        dir.join("never-safe").to_str().unwrap(),
        "--summary",
        summary.to_str().unwrap(),
    ]));
    let s: serde_json::Value = read_json(&summary);
    assert!(s["planner"]["replies"].as_u64().unwrap() > 50, "{s}");
    assert_eq!(
        s["planner"]["safe_fraction_mean"].as_f64(),
        Some(0.0),
        "{s}"
    );

    // On a task whose cost the observation does not give, "observed" is refused.
    let out = saferl()
        .args([
            "run",
            cfg.to_str().unwrap(),
            "--set",
            "env.name=\"lbpo-didactic\"",
            "--set",
            "env.action_repeat=1",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("planner.cost") && err.contains("learned"),
        "{err}"
    );
}

/// LOOP in lockstep: two seeded runs with evaluations on the way (the
/// evaluator's queries go to the planner too) train bit-identical weights
/// and episodes, and end with the same final evaluation. Training and
/// evaluation queries plan on separate planners; replay augmentation (its
/// imagined transitions reach the learner asynchronously) stays outside
/// the guarantee.
#[test]
fn loop_lockstep_runs_are_bit_identical_with_evaluations_on_the_way() {
    let dir = scratch("loop-lockstep");
    let cfg = loop_config(&dir, "loop-lockstep", 600);
    let run = |tag: &str| {
        let out = dir.join(tag);
        let summary = dir.join(format!("{tag}.json"));
        run_ok(saferl().args([
            "run",
            cfg.to_str().unwrap(),
            "--lockstep",
            "--quiet",
            "--set",
            "loop.augment=false",
            "--set",
            "eval.every_steps=200",
            "--out",
            out.to_str().unwrap(),
            "--summary",
            summary.to_str().unwrap(),
        ]));
        let s: serde_json::Value = read_json(&summary);
        let weights = std::fs::read(out.join("checkpoints/final/model.safetensors")).unwrap();
        (episode_returns(&out.join("recording.mcap")), weights, s)
    };
    let (ra, wa, sa) = run("a");
    let (rb, wb, sb) = run("b");
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(ra.len(), 3, "600 steps of pendulum are 3 episodes");
    assert_eq!(bits(&ra), bits(&rb), "episode returns differ");
    assert!(wa == wb, "final weights differ");
    assert_eq!(sa["eval_returns"], sb["eval_returns"]);
    assert!(sa["planned_steps"].as_u64().unwrap() > 0);
}

/// A peer that answers every plan query at once with a plan of its own,
/// as a planner that never joined (no liveliness token of its id): every
/// such plan is rejected and counted, and the lockstep LOOP run learns bit
/// for bit what it learns alone (the first reply once won).
#[test]
fn plans_from_a_planner_that_never_joined_are_rejected() {
    use zenoh::Wait;
    let dir = scratch("loop-forged-plans");
    let cfg = loop_config(&dir, "loop-forged-plans", 600);
    let run = |tag: &str, net: &[&str]| {
        let (out, summary) = (dir.join(tag), dir.join(format!("{tag}.json")));
        run_ok(
            saferl()
                .arg("run")
                .arg(&cfg)
                .args(["--lockstep", "--quiet", "--set", "loop.augment=false"])
                // A planner that takes a few milliseconds: the forger answers first.
                .args([
                    "--set",
                    "planner.population=400",
                    "--set",
                    "planner.horizon=10",
                ])
                .args(net)
                .arg("--out")
                .arg(&out)
                .arg("--summary")
                .arg(&summary),
        );
        let weights = std::fs::read(out.join("checkpoints/final/model.safetensors")).unwrap();
        (weights, read_json(&summary))
    };
    let (alone, s_alone) = run("alone", &[]);
    let endpoint = free_endpoint();
    let peer = NetOptions {
        listen: vec![endpoint.clone()],
        ..Default::default()
    }
    .open()
    .unwrap();
    let forged = saferl_wire::encode(&saferl_wire::PlanReply {
        planner: 99,
        action: vec![0.9],
        predicted_return: 1e6,
        actor_elite_fraction: 1.0,
        actor_distance: 0.0,
        model_version: u64::MAX,
        policy_version: u64::MAX,
        value_version: u64::MAX,
    });
    let answered = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let count = answered.clone();
    let _queryable = peer
        .declare_queryable("saferl/loop-forged-plans/plan")
        .callback(move |q| {
            count.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let _ = q.reply(q.key_expr().clone(), forged.clone()).wait();
        })
        .wait()
        .unwrap();
    let (attacked, s) = run("attacked", &["--connect", &endpoint]);
    let answered = answered.load(std::sync::atomic::Ordering::Relaxed);
    let planned = s["planned_steps"].as_u64().unwrap();
    assert!(
        planned > 0 && answered >= planned,
        "{answered} forged answers, {s}"
    );
    let unauthorised = s["rejected_by_cause"]["unauthorised"].as_u64().unwrap_or(0);
    // Most forged plans come first (338 of 400 on a 2-core EPYC); those
    // after the planner's are never read.
    assert!(
        unauthorised >= planned / 4,
        "{planned} plans, {unauthorised} rejected: {s}"
    );
    assert_eq!(s["planned_steps"], s_alone["planned_steps"]);
    assert_eq!(s["eval_returns"], s_alone["eval_returns"]);
    assert!(
        alone == attacked,
        "the forged plans changed what the run learnt"
    );
}
