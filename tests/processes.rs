//! Actor, learner and recorder as three OS processes over zenoh on loopback
//! (ports the OS picks, multicast off), and `saferl launch` stopping on Ctrl-C.

mod common;

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use zenoh::Wait as _;

use common::*;
use saferl_record::Recording;
use saferl_wire::AnyMessage;

#[test]
fn actor_learner_and_recorder_as_separate_processes() {
    let dir = scratch("three-processes");
    let cfg = small_config(&dir, "three-procs", "sac", 1500);
    let rendezvous = &free_endpoint();
    let (mut learner, summary) = learner_with_summary(&cfg, &dir, rendezvous);
    let mut recorder = role("record", &cfg, &dir, rendezvous, &[]);
    let mut actor = role("actor", &cfg, &dir, rendezvous, &["--id", "0"]);
    actor.wait_ok(Duration::from_secs(180));
    learner.wait_ok(Duration::from_secs(180));
    recorder.wait_ok(Duration::from_secs(60));

    let rec = Recording::read(&dir.join("recording.mcap")).unwrap();
    assert!(rec.truncated.is_none(), "{:?}", rec.truncated);
    let mut transitions = 0;
    let mut versions = Vec::new();
    for (m, msg) in rec.decoded() {
        match msg.expect("every recorded message decodes") {
            AnyMessage::Transitions(b) => {
                assert_eq!(m.topic, "saferl/three-procs/exp/0");
                assert_eq!(b.actor, 0);
                transitions += b.len();
            }
            AnyMessage::Weights(w) => versions.push(w.version),
            _ => {}
        }
    }
    assert_eq!(
        transitions, 1500,
        "every transition the actor produced is recorded"
    );
    assert!(versions.len() >= 10, "weights were published: {versions:?}");
    assert!(
        versions.windows(2).all(|w| w[0] < w[1]),
        "weights versions increase: {versions:?}"
    );
    let summary: serde_json::Value = read_json(&summary);
    assert_eq!(summary["env_steps"], 1500);
    assert_eq!(summary["updates"], 1300);
}

/// The recorder killed (SIGKILL) mid-run: the learner says so, the run goes
/// on to its budget, and the file reads up to its last complete chunk (at
/// least the ten batches it held when it was killed).
#[test]
fn a_killed_recorder_is_reported_and_the_run_goes_on() {
    let dir = scratch("recorder-killed");
    let steps = 60_000u64;
    let cfg = small_config(&dir, "recorder-killed", "sac", steps);
    let rendezvous = &free_endpoint();
    let (mut learner, summary) = learner_with_summary(&cfg, &dir, rendezvous);
    let mut recorder = role(
        "record",
        &cfg,
        &dir,
        rendezvous,
        &["--set", "record.flush_every_s=0.1"],
    );
    let mut actor = role("actor", &cfg, &dir, rendezvous, &["--id", "0"]);
    // Once its file holds ten of the actor's batches in complete chunks.
    let path = dir.join("recording.mcap");
    let exp = |rec: &Recording| {
        rec.messages
            .iter()
            .filter(|m| m.topic == "saferl/recorder-killed/exp/0")
            .count() as u64
    };
    let start = std::time::Instant::now();
    while Recording::read(&path).map_or(0, |r| exp(&r)) < 10 {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "nothing recorded"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    recorder.signal(libc::SIGKILL);
    let _ = recorder.child.take().unwrap().wait();
    assert!(
        learner.running(),
        "the run ended before the recorder was killed: make it longer"
    );
    actor.wait_ok(Duration::from_secs(180));
    let out = learner.wait_ok(Duration::from_secs(180));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("the recorder left the run"), "{stderr}");
    let s = read_json(&summary);
    assert_eq!(s["env_steps"], steps, "the run went on to its budget: {s}");
    let batches = exp(&Recording::read(&path).unwrap());
    assert!(
        (10..steps / 50).contains(&batches),
        "{batches} batches recorded"
    );
}

/// The learner killed (SIGKILL: no stop, no checkpoint on the way out): the
/// other roles see its liveliness token go and end within
/// `run.learner_gone_s` (10 s, the default) of it, so within twice zenoh's
/// lease (10 s) of the kill even on a host that vanished; the recorder
/// finishes its file, which reads whole. An actor told `--wait-for-learner`
/// waits on.
#[test]
fn a_killed_learners_run_ends_and_its_recording_is_finished() {
    let dir = scratch("learner-killed");
    let cfg = small_config(&dir, "learner-killed", "td3", 1_000_000);
    let rendezvous = &free_endpoint();
    let two = ["--set", "run.actors=2"];
    let learner = role("learner", &cfg, &dir, rendezvous, &two);
    let mut recorder = role("record", &cfg, &dir, rendezvous, &two);
    let mut evaluator = role("evaluator", &cfg, &dir, rendezvous, &two);
    let mut actor = role(
        "actor",
        &cfg,
        &dir,
        rendezvous,
        &[&two[..], &["--id", "0"]].concat(),
    );
    let mut patient = role(
        "actor",
        &cfg,
        &dir,
        rendezvous,
        &[&two[..], &["--id", "1", "--wait-for-learner"]].concat(),
    );
    // Learning: episodes (200 steps) on the recording's channels.
    let session = saferl_bus::NetOptions {
        connect: vec![rendezvous.clone()],
        ..Default::default()
    }
    .open()
    .unwrap();
    let episodes = Arc::new(AtomicU64::new(0));
    let e = episodes.clone();
    let _sub = session
        .declare_subscriber("saferl/learner-killed/episode/*")
        .callback(move |_| {
            e.fetch_add(1, Ordering::Relaxed);
        })
        .wait()
        .unwrap();
    let start = Instant::now();
    while episodes.load(Ordering::Relaxed) < 4 {
        assert!(start.elapsed() < Duration::from_secs(120), "no episodes");
        std::thread::sleep(Duration::from_millis(100));
    }
    // Every role in the run (a role that never saw the learner join waits
    // for one: on a loaded machine the evaluator once connected late), and
    // a moment for their watches to see the learner.
    for r in ["evaluator", "recorder", "actor"] {
        let key = format!("saferl/learner-killed/alive/{r}/*");
        let joined = saferl_bus::wait_for_liveliness(&session, &key, Duration::from_secs(60));
        assert!(joined.unwrap(), "no {r} joined");
    }
    std::thread::sleep(Duration::from_millis(500));
    learner.signal(libc::SIGKILL);
    let killed = Instant::now();
    let bound = Duration::from_secs(20);
    for p in [&mut actor, &mut recorder, &mut evaluator] {
        let left = bound.saturating_sub(killed.elapsed());
        p.wait_ok(left);
    }
    let ended = killed.elapsed();
    assert!(
        ended >= Duration::from_secs(10),
        "ended {ended:?} after the kill: before run.learner_gone_s"
    );
    assert!(
        patient.running(),
        "the actor told --wait-for-learner has ended too"
    );
    patient.signal(libc::SIGINT);
    patient.wait_ok(Duration::from_secs(30));
    let rec = Recording::read(&dir.join("recording.mcap")).unwrap();
    assert!(rec.truncated.is_none(), "{:?}", rec.truncated);
    let recorded = rec
        .decoded()
        .filter(|(_, m)| matches!(m, Ok(AnyMessage::Episode(_))))
        .count();
    assert!(recorded >= 4, "{recorded} episodes recorded");
}

/// Ctrl-C and SIGTERM (a cluster scheduler's pre-emption) stop a launched
/// run cleanly: complete recording, and a checkpoint to resume from.
#[test]
fn launch_runs_the_roles_as_processes_and_stops_cleanly_on_ctrl_c_and_sigterm() {
    for (name, sig) in [("int", libc::SIGINT), ("term", libc::SIGTERM)] {
        let dir = scratch(&format!("launch-stop-{name}"));
        // A budget far beyond what the test waits for: it must be interrupted.
        let cfg = small_config(&dir, &format!("launch-stop-{name}"), "td3", 1_000_000);
        let mut launch = Proc::spawn(
            "launch",
            saferl().args([
                "launch",
                cfg.to_str().unwrap(),
                "--out",
                dir.to_str().unwrap(),
                "--port",
                &free_port().to_string(),
            ]),
        );
        // Wait until training is visibly under way: the recorder has written chunks.
        let rec_path = dir.join("recording.mcap");
        let start = std::time::Instant::now();
        loop {
            let n = Recording::read(&rec_path)
                .map(|r| r.messages.len())
                .unwrap_or(0);
            if n > 50 {
                break;
            }
            assert!(
                start.elapsed() < Duration::from_secs(120),
                "no training progress within 120 s"
            );
            std::thread::sleep(Duration::from_millis(500));
        }
        launch.signal(sig);
        let out = launch.wait_ok(Duration::from_secs(90));
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(stdout.contains("recording:"), "{name}: {stdout}");
        // A clean stop: the recording is complete (summary and footer written)
        // and the learner left a checkpoint to resume from.
        let rec = Recording::read(&rec_path).unwrap();
        assert!(
            rec.truncated.is_none(),
            "{name}: recording cut off: {:?}",
            rec.truncated
        );
        let meta = read_json(dir.join("checkpoints/stopped/checkpoint.json"));
        assert!(meta["resume"]["actors"]["0"]["env_steps"].as_u64().unwrap() > 0);
        assert!(dir.join("checkpoints/stopped/model.safetensors").exists());
    }
}

/// The learner of a launched run is killed (SIGKILL: no checkpoint on the
/// way out) past half its budget; `launch --resume` goes on from its last
/// periodic checkpoint, refilling the replay buffer from the recording.
/// The run completes its budget, every actor step recorded once across
/// the two segments, and learns as the uninterrupted seeds do.
#[test]
fn a_killed_learner_resumes_from_its_checkpoint_and_completes_the_run() {
    use std::io::BufRead;
    let dir = scratch("kill-resume");
    let budget = 8000u64;
    let cfg = dir.join("kill-resume.toml");
    std::fs::write(&cfg, KILL_RESUME_CONFIG).unwrap();
    let every = [
        "--set",
        "checkpoint.every_steps=500",
        "--set",
        "checkpoint.keep=2",
    ];
    let mut first = std::process::Command::new(env!("CARGO_BIN_EXE_saferl"));
    first
        .args([
            "launch",
            cfg.to_str().unwrap(),
            "--out",
            dir.to_str().unwrap(),
        ])
        .args(["--port", &free_port().to_string()])
        .args(every)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped());
    let mut launch = first.spawn().unwrap();
    let stderr = launch.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
        {
            if let Some(pid) = line
                .strip_prefix("launch: learner (pid ")
                .and_then(|r| r.strip_suffix(')'))
            {
                let _ = tx.send(pid.parse::<i32>().unwrap());
            }
        }
    });
    let learner_pid = rx
        .recv_timeout(Duration::from_secs(30))
        .expect("the learner's pid");
    // Past half the budget, with a checkpoint there.
    let start = std::time::Instant::now();
    let newest = || {
        std::fs::read_dir(dir.join("checkpoints"))
            .into_iter()
            .flatten()
            .flatten()
            .filter_map(|e| std::fs::read(e.path().join("checkpoint.json")).ok())
            .filter_map(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
            .filter_map(|m| m["env_steps"].as_u64())
            .max()
            .unwrap_or(0)
    };
    while newest() < budget / 2 {
        assert!(
            start.elapsed() < Duration::from_secs(300),
            "no checkpoint past half the budget"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    // SAFETY: kill(2) on the learner process launch started.
    unsafe {
        libc::kill(learner_pid, libc::SIGKILL);
    }
    let status = launch.wait().unwrap();
    assert!(!status.success(), "launch reports the killed learner");
    assert!(!dir.join("checkpoints/final").exists());
    let killed_at = newest();
    assert!(killed_at < budget, "killed before the end ({killed_at})");

    let summary = dir.join("resumed.json");
    run_ok(
        saferl()
            .args([
                "launch",
                cfg.to_str().unwrap(),
                "--resume",
                dir.to_str().unwrap(),
            ])
            .args(["--port", &free_port().to_string()])
            .args(every)
            .args(["--summary", summary.to_str().unwrap()]),
    );
    let s = read_json(&summary);
    assert_eq!(
        s["env_steps"], budget,
        "the resumed run completes its budget"
    );
    // Counters continuous: read as one run, the actor's batches follow each
    // other step for step, none lost and none twice.
    let rec = Recording::read_run(&dir).unwrap();
    let mut steps = 0u64;
    for b in rec.transition_batches() {
        assert_eq!(
            b.env_steps,
            steps + b.len() as u64,
            "batch {} follows on",
            b.seq
        );
        steps = b.env_steps;
    }
    assert_eq!(steps, budget);
    let mut last_episode_end = 0;
    for (_, m) in rec.decoded() {
        if let Ok(AnyMessage::Episode(e)) = m {
            assert!(e.env_steps > last_episode_end, "episodes in order");
            last_episode_end = e.env_steps;
        }
    }
    // Learning went on: within the spread of uninterrupted seeds.
    let ret = s["eval_return_mean"].as_f64().unwrap();
    assert!(ret >= KILLED_RUN_FLOOR, "final return {ret}");
}

/// `saferl run --cpu 0` pins every thread of the run (the roles', zenoh's),
/// as the README's long learning runs assume: each thread seen while the
/// run goes on may run on CPU 0 alone.
#[cfg(target_os = "linux")]
#[test]
fn run_with_cpu_pins_every_thread_of_the_process() {
    let dir = scratch("pinned-run");
    let config = dir.join("pinned.toml");
    std::fs::write(&config, KILL_RESUME_CONFIG.replace("kill-resume", "pinned")).unwrap();
    let mut child = saferl()
        .args([
            "run",
            config.to_str().unwrap(),
            "--cpu",
            "0",
            "--steps",
            "3000",
        ])
        .args(["--out", dir.join("run").to_str().unwrap()])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("start saferl");
    let tasks = format!("/proc/{}/task", child.id());
    let mut seen = std::collections::BTreeMap::new();
    let comm = format!("/proc/{}/comm", child.id());
    while child.try_wait().unwrap().is_none() {
        // Until the exec, the child is the test's own fork.
        if std::fs::read_to_string(&comm).unwrap_or_default().trim() != "saferl" {
            continue;
        }
        for task in std::fs::read_dir(&tasks).into_iter().flatten().flatten() {
            let read = |f: &str| std::fs::read_to_string(task.path().join(f)).unwrap_or_default();
            let allowed = read("status").lines().find_map(|l| {
                l.strip_prefix("Cpus_allowed_list:")
                    .map(|v| v.trim().to_string())
            });
            if let Some(allowed) = allowed {
                seen.insert(read("comm").trim().to_string(), allowed);
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(child.wait().unwrap().success());
    assert!(seen.len() > 3, "threads seen: {seen:?}");
    assert!(seen.contains_key("learner-0"), "threads seen: {seen:?}");
    assert!(
        seen.values().all(|a| a == "0"),
        "not all on CPU 0: {seen:?}"
    );
}

/// SAC on pendulum, small enough for CI (3 to 6 s a run on 2 cores).
const KILL_RESUME_CONFIG: &str = r#"
[run]
name = "kill-resume"
seed = 0
env_steps = 8000
[env]
name = "pendulum"
[agent]
algo = "sac"
hidden = [64, 64]
batch_size = 128
actor_lr = 1e-3
critic_lr = 1e-3
warmup_steps = 1000
publish_every = 20
[actor]
batch_steps = 50
wait_timeout_s = 30
[eval]
episodes = 4
"#;

/// Ten uninterrupted seeds (0-9) of this config with `saferl run` ended at
/// -227, -123, -122, -89, -120, -895, -146, -145, -184 and -199 (README,
/// Resume); an untrained policy scores about -1200 to -1500. The floor is
/// the worst seed's, rounded down.
const KILLED_RUN_FLOOR: f64 = -900.0;

/// The multi-host shape on one machine: the learner as a zenoh router, actor
/// and recorder as clients configured by broker-config/client.json5.
/// On-policy, two actors: the roles as processes (`saferl launch`) learn
/// exactly what they learn as threads of one process (`saferl run`), bit
/// for bit, because each rollout is fixed by the collection requests.
#[test]
fn on_policy_processes_and_threads_learn_the_same_weights() {
    let dir = scratch("on-policy-processes");
    let cfg = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/configs/ppo-inverted-pendulum.toml"
    );
    let common = [
        "--steps",
        "4096",
        "--set",
        "run.actors=2",
        "--set",
        "ppo.rollout_steps=1024",
        "--set",
        "record.enabled=false",
    ];
    let (threads, processes) = (dir.join("threads"), dir.join("processes"));
    run_ok(
        saferl()
            .args(["run", cfg, "--quiet", "--out", threads.to_str().unwrap()])
            .args(common),
    );
    let port = free_port().to_string();
    run_ok(
        saferl()
            .args([
                "launch",
                cfg,
                "--out",
                processes.to_str().unwrap(),
                "--port",
                &port,
            ])
            .args(common),
    );
    let weights =
        |d: &std::path::Path| std::fs::read(d.join("checkpoints/final/model.safetensors")).unwrap();
    assert_eq!(weights(&threads), weights(&processes));
    let s: serde_json::Value = read_json(processes.join("summary.json"));
    assert_eq!(s["updates"], 4);
    assert_eq!(s["stale_transitions"], 0);
}

#[test]
fn roles_meet_through_a_router_as_clients() {
    let dir = scratch("router-clients");
    let cfg = small_config(&dir, "router-clients", "td3", 600);
    let router = &free_endpoint();
    let client_cfg = concat!(env!("CARGO_MANIFEST_DIR"), "/broker-config/client.json5");
    let out = dir.to_str().unwrap();
    let mut learner = Proc::spawn(
        "learner",
        saferl().args([
            "learner",
            cfg.to_str().unwrap(),
            "--out",
            out,
            "--mode",
            "router",
            "--listen",
            router,
        ]),
    );
    let client = |role: &str, extra: &[&str]| {
        let mut c = saferl();
        c.args([
            role,
            cfg.to_str().unwrap(),
            "--out",
            out,
            "--zenoh-config",
            client_cfg,
            "--connect",
            router,
        ]);
        c.args(extra);
        c
    };
    let mut recorder = Proc::spawn("recorder", &mut client("record", &[]));
    let mut actor = Proc::spawn("actor", &mut client("actor", &["--id", "0"]));
    actor.wait_ok(Duration::from_secs(120));
    learner.wait_ok(Duration::from_secs(120));
    recorder.wait_ok(Duration::from_secs(60));
    assert_eq!(episode_returns(&dir.join("recording.mcap")).len(), 3);
}

#[test]
fn every_broker_config_parses() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("broker-config");
    let mut n = 0;
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "json5") {
            saferl_bus::NetOptions {
                config_file: Some(path.clone()),
                ..Default::default()
            }
            .zenoh_config()
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            n += 1;
        }
    }
    assert!(n >= 3);
}

/// No end-to-end test names a fixed TCP port: two test runs on one host (or
/// tests of one run in parallel) would collide on it. Ports come from
/// `common::free_port`. Flags a 4- or 5-digit number of at least 1024 within
/// 40 characters after the word `port` or after `127.0.0.1:`.
#[test]
fn no_test_names_a_fixed_port() {
    let sources = [
        ("common/mod.rs", include_str!("common/mod.rs")),
        ("cli.rs", include_str!("cli.rs")),
        ("hostile.rs", include_str!("hostile.rs")),
        ("learning.rs", include_str!("learning.rs")),
        ("lockstep.rs", include_str!("lockstep.rs")),
        ("planning.rs", include_str!("planning.rs")),
        ("processes.rs", include_str!("processes.rs")),
        ("recording.rs", include_str!("recording.rs")),
        ("secure.rs", include_str!("secure.rs")),
        (
            "planner/tests/service.rs",
            include_str!("../planner/tests/service.rs"),
        ),
        (
            "planner/tests/alloc.rs",
            include_str!("../planner/tests/alloc.rs"),
        ),
    ];
    let mut fixed = Vec::new();
    for (file, src) in sources {
        let b = src.as_bytes();
        let is_word = |c: u8| c.is_ascii_alphanumeric() || c == b'_';
        // Where a port may follow: after `127.0.0.1:`, or after `port(s)` as a word.
        let mut cues = Vec::new();
        for (i, _) in src.match_indices("127.0.0.1:") {
            cues.push(i + "127.0.0.1:".len());
        }
        for (i, _) in src.match_indices("port") {
            let end = i + 4 + usize::from(b.get(i + 4) == Some(&b's'));
            let before = i > 0 && is_word(b[i - 1]);
            if !before && !b.get(end).is_some_and(|&c| is_word(c)) {
                cues.push(end);
            }
        }
        for cue in cues {
            let window = &src[cue..(cue + 40).min(src.len())];
            let numbers = window
                .split(|c: char| !c.is_ascii_digit())
                .filter(|d| (4..=5).contains(&d.len()));
            for n in numbers {
                let n: u32 = n.parse().unwrap();
                if n >= 1024 {
                    let line = src[..cue].lines().count();
                    fixed.push(format!("{file}:{line}: {n}"));
                }
            }
        }
    }
    assert!(fixed.is_empty(), "fixed ports: {fixed:#?}");
}

/// A reward learner in its own process (`saferl learner --only reward`)
/// beside the policy learner (`--only policy`) and an actor, three OS
/// processes in lockstep: AIRL (its discriminator reads the agent's policy
/// and replay buffer at every update, sent across) learns bit for bit what
/// one learner process learns, checkpoint and all.
#[test]
fn a_reward_learner_in_its_own_process_learns_what_one_learner_does() {
    let dir = scratch("reward-process");
    let sac = small_config(&dir, "reward-process-expert", "sac", 400);
    let expert = dir.join("expert.mcap");
    run_ok(saferl().args([
        "run",
        sac.to_str().unwrap(),
        "--quiet",
        "--out",
        dir.join("sac").to_str().unwrap(),
    ]));
    run_ok(saferl().args([
        "expert",
        dir.join("sac/checkpoints/final").to_str().unwrap(),
        "--episodes",
        "2",
        "--out",
        expert.to_str().unwrap(),
    ]));
    let cfg = small_config(&dir, "reward-process", "airl", 1500);
    let sets = [
        "--expert",
        expert.to_str().unwrap(),
        "--lockstep",
        "--set",
        "airl.iteration_steps=300",
        "--set",
        "airl.disc_steps=20",
        "--set",
        "record.enabled=false",
    ];
    let one = dir.join("one");
    run_ok(
        saferl()
            .args(["run", cfg.to_str().unwrap(), "--quiet", "--out"])
            .arg(&one)
            .args(sets),
    );
    let split = dir.join("split");
    let rendezvous = &free_endpoint();
    let summary = dir.join("learner.json");
    let summary_arg = ["--summary", summary.to_str().unwrap()];
    let policy_args: Vec<&str> = [&["--only", "policy"][..], &summary_arg, &sets].concat();
    let mut policy = role("learner", &cfg, &split, rendezvous, &policy_args);
    // A learner process that connects rather than listens (`role` makes
    // every learner the rendezvous).
    let mut reward = Proc::spawn(
        "reward learner",
        saferl()
            .args([
                "learner",
                "--only",
                "reward",
                cfg.to_str().unwrap(),
                "--out",
            ])
            .arg(&split)
            .args(["--connect", rendezvous, "--listen", "tcp/127.0.0.1:0"])
            .args(sets),
    );
    let actor_args: Vec<&str> = [&["--id", "0"][..], &sets].concat();
    let mut actor = role("actor", &cfg, &split, rendezvous, &actor_args);
    actor.wait_ok(Duration::from_secs(180));
    policy.wait_ok(Duration::from_secs(180));
    let out = reward.wait_ok(Duration::from_secs(60));
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(said.contains("reward learner: 5 reward updates"), "{said}");
    let s: serde_json::Value = read_json(&summary);
    assert_eq!(s["model_version"], 5, "{s}");
    assert_eq!(s["rejected"], 0, "{s}");
    let weights =
        |d: &std::path::Path| std::fs::read(d.join("checkpoints/final/model.safetensors")).unwrap();
    assert!(
        weights(&one) == weights(&split),
        "the split learner's checkpoint differs from the one-process learner's"
    );
}

/// A reward learner of its own killed mid-run (SIGKILL) does not take the
/// asynchronous run with it: the policy learner goes on with the newest
/// reward it has, says so, and finishes its budget with a final checkpoint.
#[test]
fn a_killed_reward_learner_leaves_the_policy_learner_its_final_checkpoint() {
    let dir = scratch("reward-process-killed");
    let cfg =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/firl-reacher-trace.toml");
    let sets = [
        "--steps",
        "15000",
        "--set",
        "actor.wait_timeout_s=5",
        "--set",
        "record.enabled=false",
        "--set",
        "run.reward_learner=\"separate\"",
    ];
    let rendezvous = &free_endpoint();
    let summary = dir.join("learner.json");
    let policy_args: Vec<&str> = [&["--summary", summary.to_str().unwrap()][..], &sets].concat();
    let mut policy = role("learner", &cfg, &dir, rendezvous, &policy_args);
    let reward = Proc::spawn(
        "reward learner",
        saferl()
            .args(["learner", "--only", "reward"])
            .arg(&cfg)
            .arg("--out")
            .arg(&dir)
            .args(["--connect", rendezvous, "--listen", "tcp/127.0.0.1:0"])
            .args(sets),
    );
    let mut actor = role(
        "actor",
        &cfg,
        &dir,
        rendezvous,
        &[&["--id", "0"][..], &sets].concat(),
    );
    std::thread::sleep(Duration::from_secs(2));
    reward.signal(libc::SIGKILL);
    actor.wait_ok(Duration::from_secs(180));
    let out = policy.wait_ok(Duration::from_secs(180));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("the reward learner has left"), "{err}");
    let s: serde_json::Value = read_json(&summary);
    assert_eq!(s["env_steps"], 15000, "{s}");
    let updates = s["model_version"].as_u64().unwrap();
    assert!(
        updates < 50,
        "{updates} of 50 reward updates: the kill came too late"
    );
    assert!(dir.join("checkpoints/final/model.safetensors").exists());
}
