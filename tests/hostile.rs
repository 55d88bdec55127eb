//! Malformed and hostile messages are rejected, counted and logged; they
//! never reach a replay buffer, a policy or a recording, and never stop a run.

mod common;

use std::time::Duration;

use common::*;
use saferl_bus::NetOptions;
use saferl_core::nn::{Activation, MlpSpec};
use saferl_record::Recording;
use saferl_wire::{self as wire, TransitionBatch, Weights};
use zenoh::Wait;

/// A hostile peer listening on a free loopback endpoint for a run to
/// connect to: what it subscribes to before the run starts, it sees from
/// the run's first message on (a peer joining a short run once found it
/// over).
fn hostile_peer() -> (zenoh::Session, String) {
    let endpoint = free_endpoint();
    let session = NetOptions {
        listen: vec![endpoint.clone()],
        ..Default::default()
    }
    .open()
    .unwrap();
    (session, endpoint)
}

/// Waits until the run's learner has joined the hostile peer.
fn wait_for_learner(session: &zenoh::Session, run: &str) {
    assert!(
        saferl_bus::wait_for_liveliness(
            session,
            &format!("saferl/{run}/alive/learner/*"),
            Duration::from_secs(30)
        )
        .unwrap(),
        "the run's learner never appeared"
    );
}

/// A subscription to `key`, declared before the run starts, whose first
/// message `first` gives as bytes to replay (and ends: the peer's own puts
/// on the key would fill it, and a full one blocks them).
struct Capture {
    key: String,
    subscriber:
        zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
}

fn capture(session: &zenoh::Session, key: &str) -> Capture {
    Capture {
        key: key.to_string(),
        subscriber: session.declare_subscriber(key).wait().unwrap(),
    }
}

impl Capture {
    fn first(self) -> Vec<u8> {
        self.subscriber
            .recv_timeout(Duration::from_secs(60))
            .unwrap()
            .unwrap_or_else(|| panic!("nothing on {} to capture", self.key))
            .payload()
            .to_bytes()
            .into_owned()
    }
}

/// A batch of one pendulum transition from `actor`, to forge with.
fn one_transition(actor: u32) -> TransitionBatch {
    let mut b = TransitionBatch::new(actor, 3, 1);
    b.push(
        &[0.0, 1.0, 0.0],
        &[0.1],
        1.0,
        0.0,
        &[0.0, 1.0, 0.0],
        false,
        false,
        0,
        0,
    );
    b
}

/// A lockstep run of `cfg` alone, then its twin connected to the hostile
/// peer at `endpoint`: what the twin learns under attack is compared with
/// what the first learnt.
struct Twins {
    alone: std::path::PathBuf,
    attacked: std::path::PathBuf,
    summary: std::path::PathBuf,
    run: Proc,
}

fn twins(dir: &std::path::Path, cfg: &std::path::Path, endpoint: &str) -> Twins {
    let common = ["--lockstep", "--quiet"];
    let alone = dir.join("alone");
    run_ok(
        saferl()
            .arg("run")
            .arg(cfg)
            .args(common)
            .arg("--out")
            .arg(&alone),
    );
    let (summary, attacked) = (dir.join("summary.json"), dir.join("attacked"));
    let run = Proc::spawn(
        "run",
        saferl()
            .arg("run")
            .arg(cfg)
            .args(common)
            .args(["--connect", endpoint, "--out"])
            .arg(&attacked)
            .arg("--summary")
            .arg(&summary),
    );
    Twins {
        alone,
        attacked,
        summary,
        run,
    }
}

impl Twins {
    /// Whether the attacked run learnt bit for bit what the one alone did.
    fn learnt_the_same(&self) -> bool {
        let model = |d: &std::path::Path| {
            std::fs::read(d.join("checkpoints/final/model.safetensors")).unwrap()
        };
        model(&self.alone) == model(&self.attacked)
    }
}

#[test]
fn garbage_nan_and_wrong_dimensions_are_rejected_and_counted() {
    let dir = scratch("hostile");
    // Long enough (several seconds) for the hostile peer to connect and send.
    let cfg = small_config(&dir, "hostile", "sac", 30_000);
    let summary = dir.join("summary.json");
    let (session, endpoint) = hostile_peer();
    let first_batch = capture(&session, "saferl/hostile/exp/0");
    let mut run = Proc::spawn(
        "run",
        saferl().args([
            "run",
            cfg.to_str().unwrap(),
            "--lockstep",
            "--quiet",
            "--connect",
            &endpoint,
            "--out",
            dir.join("run").to_str().unwrap(),
            "--summary",
            summary.to_str().unwrap(),
        ]),
    );
    wait_for_learner(&session, "hostile");
    let put = |key: &str, bytes: Vec<u8>| session.put(key, bytes).wait().unwrap();
    let mut nan = TransitionBatch::new(0, 3, 1);
    nan.push(
        &[0.0, 1.0, 0.0],
        &[0.1],
        f32::NAN,
        0.0,
        &[0.0, 1.0, 0.0],
        false,
        false,
        0,
        0,
    );
    let mut wrong_dims = TransitionBatch::new(0, 5, 1);
    wrong_dims.push(&[0.0; 5], &[0.1], 1.0, 0.0, &[0.0; 5], false, false, 0, 0);
    let spec = MlpSpec::new(vec![3, 4, 2], Activation::Relu, Activation::Identity);
    let poisoned = Weights {
        net: "actor".into(),
        version: 1_000_000,
        learner: 7,
        params: vec![f32::INFINITY; spec.num_params()],
        spec,
        head: None,
        trained_steps: 0,
        updates: 0,
    };
    // Well formed, but not the actor's next batch: none claiming the run's
    // budget (which once ended a run early) or 10^15 steps (which once
    // looped the learner for ever), one from an actor the run lacks, a
    // genuine batch captured and replayed.
    let empty_budget = {
        let mut b = TransitionBatch::new(0, 3, 1);
        b.seq = 1;
        b.env_steps = 30_000;
        b
    };
    let mut huge = one_transition(0);
    huge.seq = 1;
    huge.env_steps = 1_000_000_000_000_000;
    let mut stranger = huge.clone();
    stranger.actor = 7;
    stranger.env_steps = 1;
    stranger.seq = 0;
    let captured = first_batch.first();
    for _ in 0..20 {
        put("saferl/hostile/exp/0", wire::encode(&empty_budget));
        put("saferl/hostile/exp/0", wire::encode(&huge));
        put("saferl/hostile/exp/7", wire::encode(&stranger));
        put("saferl/hostile/exp/0", captured.clone());
    }
    for i in 0..20u8 {
        put("saferl/hostile/exp/0", vec![i; 7 + i as usize]);
        put("saferl/hostile/exp/0", wire::encode(&nan));
        put("saferl/hostile/exp/0", wire::encode(&wrong_dims));
        put("saferl/hostile/weights/actor", wire::encode(&poisoned));
        put("saferl/hostile/episode/0", vec![0xff; 64]);
        std::thread::sleep(Duration::from_millis(20));
    }
    run.wait_ok(Duration::from_secs(180));
    let s: serde_json::Value = read_json(&summary);
    assert_eq!(s["env_steps"], 30_000, "the run finished its budget");
    // Its actor's own steps, not a forged batch's claim, made the budget.
    let acted: u64 = s["actor_env_steps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(acted, 30_000, "{s}");
    assert!(s["eval_return_mean"].as_f64().unwrap().is_finite());
    // learner: 60 exp payloads; actor: 20 weights; recorder: all 100;
    // and the 80 forged batches, each by learner and recorder.
    assert!(
        s["rejected"].as_u64().unwrap() >= 80 + 2 * 80,
        "rejections counted: {s}"
    );
    assert_eq!(s["lost_batches"], 0, "{s}");
    // Nothing hostile was recorded: every stored message decodes and validates.
    let rec = Recording::read(std::path::Path::new(s["recording"].as_str().unwrap())).unwrap();
    for (m, msg) in rec.decoded() {
        assert!(msg.is_ok(), "{} holds an invalid message", m.topic);
    }
    let n_exp = rec
        .messages
        .iter()
        .filter(|m| m.topic == "saferl/hostile/exp/0")
        .count();
    assert_eq!(n_exp, 30_000 / 50, "only the actor's batches are recorded");
}

/// With a reward learner of its own, the messages between the two
/// learners are checked too: reward states of another model's shape, with
/// non-finite networks or not decoding, transitions of the wrong size on the
/// forwarding key and policies that are no policy are rejected and counted,
/// and the run learns bit for bit what the one-process learner learns.
#[test]
fn forged_reward_states_and_forwarded_batches_are_rejected() {
    let dir = scratch("hostile-reward");
    let cfg =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/firl-reacher-trace.toml");
    let common = [
        "--lockstep",
        "--quiet",
        "--steps",
        "6000",
        "--run",
        "hostile-reward",
    ];
    let one = dir.join("one");
    run_ok(
        saferl()
            .arg("run")
            .arg(&cfg)
            .args(common)
            .arg("--out")
            .arg(&one),
    );
    let summary = dir.join("summary.json");
    let (session, endpoint) = hostile_peer();
    let split = dir.join("split");
    let mut run = Proc::spawn(
        "run",
        saferl()
            .arg("run")
            .arg(&cfg)
            .args(common)
            .args([
                "--set",
                "run.reward_learner=\"separate\"",
                "--connect",
                &endpoint,
            ])
            .arg("--out")
            .arg(&split)
            .arg("--summary")
            .arg(&summary),
    );
    wait_for_learner(&session, "hostile-reward");
    let put = |key: &str, bytes: Vec<u8>| session.put(key, bytes).wait().unwrap();
    let spec = MlpSpec::new(vec![2, 4, 1], Activation::Relu, Activation::Identity);
    let net = |value: f32| Weights {
        net: "reward".into(),
        version: 1_000_000,
        learner: 7,
        params: vec![value; spec.num_params()],
        spec: spec.clone(),
        head: None,
        trained_steps: 0,
        updates: 0,
    };
    let state = |value: f32| wire::ModelState {
        model: "reward".into(),
        version: 1_000_000,
        trained_steps: 0,
        nets: vec![net(value)],
        tensors: vec![],
        metrics: vec![],
        fit_s: 0.0,
    };
    let mut wrong_dims = TransitionBatch::new(0, 5, 1);
    wrong_dims.push(&[0.0; 5], &[0.1], 1.0, 0.0, &[0.0; 5], false, false, 0, 0);
    for i in 0..20u8 {
        put(
            "saferl/hostile-reward/state/reward",
            wire::encode(&state(0.5)),
        );
        put(
            "saferl/hostile-reward/state/reward",
            wire::encode(&state(f32::NAN)),
        );
        put(
            "saferl/hostile-reward/state/reward",
            vec![i; 9 + i as usize],
        );
        put("saferl/hostile-reward/consumed", wire::encode(&wrong_dims));
        put(
            "saferl/hostile-reward/weights/reward-policy",
            wire::encode(&net(0.1)),
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    run.wait_ok(Duration::from_secs(180));
    let s: serde_json::Value = read_json(&summary);
    assert_eq!(s["env_steps"], 6000, "the run finished its budget");
    // The learner's own: 60 states (the recorder and the reward learner count theirs).
    assert!(
        s["rejected"].as_u64().unwrap() >= 60,
        "rejections counted: {s}"
    );
    let model =
        |d: &std::path::Path| std::fs::read(d.join("checkpoints/final/model.safetensors")).unwrap();
    assert!(
        model(&one) == model(&split),
        "forged messages changed what the split run learnt"
    );
}

/// Control messages that are not the run's learner's are rejected and
/// counted, never obeyed: a genuine acknowledgement captured from the run and
/// republished on `control/stop` (which once ended a run early), a stop that
/// names a learner that never joined (a stop recorded in another run), a
/// collection request on the stop key, an acknowledgement of more steps
/// than the actor sent (which once switched lockstep off), a stop on the
/// acknowledgement key and a policy of version `u64::MAX` from a learner
/// that never joined (which a version alone once installed for good). The
/// lockstep run finishes its budget and learns bit for bit what it learns
/// alone.
#[test]
fn weights_stops_and_acknowledgements_not_from_the_learner_are_rejected() {
    let dir = scratch("hostile-control");
    let cfg = small_config(&dir, "hostile-control", "sac", 20_000);
    let (session, endpoint) = hostile_peer();
    let first_ack = capture(&session, "saferl/hostile-control/control/ack/0");
    let mut twins = twins(&dir, &cfg, &endpoint);
    wait_for_learner(&session, "hostile-control");
    // The learner's incarnation, from its liveliness token.
    let token = session
        .liveliness()
        .get("saferl/hostile-control/alive/learner/*")
        .wait()
        .unwrap()
        .recv_timeout(Duration::from_secs(5))
        .unwrap()
        .unwrap()
        .into_result()
        .unwrap();
    let learner: u32 = token
        .key_expr()
        .as_str()
        .rsplit('/')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    let captured = first_ack.first();
    // All at once, early in the run (it takes a few seconds).
    let put = |key: &str, bytes: Vec<u8>| session.put(key, bytes).wait().unwrap();
    let stop_key = "saferl/hostile-control/control/stop";
    let ack_key = "saferl/hostile-control/control/ack/0";
    let weights_key = "saferl/hostile-control/weights/actor";
    let spec = MlpSpec::new(vec![3, 4, 2], Activation::Relu, Activation::Identity);
    let forged_policy = Weights {
        net: "actor".into(),
        version: u64::MAX,
        learner: learner.wrapping_add(1),
        params: vec![0.5; spec.num_params()],
        spec,
        head: Some(saferl_wire::PolicyHead::SquashedGaussian {
            log_std_min: -5.0,
            log_std_max: 2.0,
        }),
        trained_steps: 0,
        updates: 0,
    };
    let rounds = 20u64;
    for i in 0..rounds {
        put(weights_key, wire::encode(&forged_policy));
        put(stop_key, captured.clone());
        put(
            stop_key,
            wire::encode(&wire::Control::Stop {
                reason: "replayed".into(),
                learner: learner.wrapping_add(1 + i as u32),
            }),
        );
        put(
            stop_key,
            wire::encode(&wire::Control::Collect {
                weights_version: 1,
                steps: 50,
            }),
        );
        put(
            ack_key,
            wire::encode(&wire::Control::Ack {
                actor: 0,
                consumed_steps: u64::MAX,
                weights_version: 0,
                learner,
            }),
        );
        put(
            ack_key,
            wire::encode(&wire::Control::Stop {
                reason: "misrouted".into(),
                learner,
            }),
        );
    }
    twins.run.wait_ok(Duration::from_secs(180));
    let s: serde_json::Value = read_json(&twins.summary);
    assert_eq!(s["env_steps"], 20_000, "the run finished its budget: {s}");
    // The actor rejects all six (three on the stop key, two on its
    // acknowledgement key, the policy), the recorder at least the policy
    // and the four stop-key and misrouted ones.
    let unauthorised = s["rejected_by_cause"]["unauthorised"].as_u64().unwrap_or(0);
    assert!(unauthorised >= 11 * rounds, "rejections by cause: {s}");
    assert!(
        twins.learnt_the_same(),
        "forged control messages changed what the run learnt"
    );
    // Nothing forged was recorded.
    let rec = Recording::read(std::path::Path::new(s["recording"].as_str().unwrap())).unwrap();
    let stops = rec.messages.iter().filter(|m| m.topic == stop_key).count();
    assert_eq!(stops, 1, "only the learner's own stop is recorded");
    for (m, msg) in rec.decoded() {
        if let Ok(wire::AnyMessage::Weights(w)) = msg {
            assert_eq!(
                w.learner, learner,
                "{} from another learner recorded",
                m.topic
            );
        }
    }
}

/// The resident-set peak of process `pid` so far (VmHWM), in bytes.
fn peak_rss(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// A million hostile messages into a live lockstep run, random bytes and
/// well-formed forgeries mixed over the run's keys and ten thousand others,
/// with 600 MB of large payloads among them: the run finishes its budget,
/// learns bit for bit what it learns alone (nothing forged was learnt
/// from), records nothing forged, and its memory stays bounded (the
/// recorder drops what exceeds its queue, counted).
#[test]
fn a_million_message_flood_is_rejected_and_bounded() {
    let dir = scratch("hostile-flood");
    // Long enough (about 13 s alone on a 2-core EPYC, twice the flood's 6 s)
    // to outlast the flood on a machine whose other tests slow the sender.
    let steps = 400_000u64;
    let cfg = small_config(&dir, "hostile-flood", "sac", steps);
    let run_name = "hostile-flood";
    let key = |k: &str| format!("saferl/{run_name}/{k}");
    let (session, endpoint) = hostile_peer();
    let first_batch = capture(&session, &key("exp/0"));
    let mut twins = twins(&dir, &cfg, &endpoint);
    let pid = twins.run.child.as_ref().unwrap().id();
    let peak = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let watch = {
        let peak = peak.clone();
        std::thread::spawn(move || {
            while let Some(p) = peak_rss(pid) {
                peak.fetch_max(p, std::sync::atomic::Ordering::Relaxed);
                std::thread::sleep(Duration::from_millis(50));
            }
        })
    };
    wait_for_learner(&session, run_name);
    let captured = first_batch.first();
    let mut budget_claim = one_transition(0);
    budget_claim.seq = 1;
    budget_claim.env_steps = steps;
    let mut stranger = budget_claim.clone();
    stranger.actor = 7;
    stranger.seq = 0;
    stranger.env_steps = 1;
    let stranger_episode = wire::EpisodeSummary {
        actor: 7,
        episode: 0,
        env_index: 0,
        ret: 1e9,
        cost: 0.0,
        length: 200,
        env_steps: 200,
        policy_version: 0,
        terminated: false,
    };
    let forgeries: Vec<(String, Vec<u8>)> = vec![
        (key("exp/0"), captured),
        (key("exp/0"), wire::encode(&budget_claim)),
        (key("exp/7"), wire::encode(&stranger)),
        (key("episode/7"), wire::encode(&stranger_episode)),
        (
            key("control/stop"),
            wire::encode(&wire::Control::Stop {
                reason: "forged".into(),
                learner: 0,
            }),
        ),
        (
            key("control/ack/0"),
            wire::encode(&wire::Control::Ack {
                actor: 0,
                consumed_steps: u64::MAX,
                weights_version: 0,
                learner: 0,
            }),
        ),
    ];
    let known = [
        "exp/0",
        "episode/0",
        "spec/0",
        "weights/actor",
        "control/stop",
        "control/ack/0",
    ];
    let mut rng = saferl_core::rng::Rng::new(11);
    let total = 1_000_000u64;
    let big = vec![0xA5u8; 2 << 20];
    // Blocking, so that every message reaches the run (zenoh drops a put
    // its link cannot take at once by default).
    let put = |k: String, bytes: Vec<u8>| {
        session
            .put(k, bytes)
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .unwrap()
    };
    let start = std::time::Instant::now();
    for i in 0..total {
        match i % 10 {
            0..=4 => {
                let n = 1 + (rng.next_u64() % 64) as usize;
                let bytes: Vec<u8> = (0..n).map(|_| rng.next_u64() as u8).collect();
                let k = known[(rng.next_u64() % known.len() as u64) as usize];
                put(key(k), bytes);
            }
            5 => {
                let junk = key(&format!("junk/{}", i % 10_000));
                put(junk, vec![i as u8; 16]);
            }
            _ => {
                let (k, bytes) = &forgeries[(i % forgeries.len() as u64) as usize];
                put(k.clone(), bytes.clone());
            }
        }
        if i % 3_333 == 0 {
            put(key("junk/big"), big.clone());
        }
    }
    let sent_s = start.elapsed().as_secs_f64();
    assert!(
        twins.run.running(),
        "the run ended before the flood did: make it longer"
    );
    twins.run.wait_ok(Duration::from_secs(300));
    watch.join().unwrap();
    let s: serde_json::Value = read_json(&twins.summary);
    assert_eq!(s["env_steps"], steps, "{s}");
    // The recorder alone saw and rejected every one of them.
    assert!(s["rejected"].as_u64().unwrap() >= total, "{s}");
    assert!(
        twins.learnt_the_same(),
        "the flood changed what the run learnt"
    );
    let rec = Recording::read(std::path::Path::new(s["recording"].as_str().unwrap())).unwrap();
    for (m, msg) in rec.decoded() {
        assert!(msg.is_ok(), "{} holds an invalid message", m.topic);
        assert!(
            !m.topic.contains("/junk") && !m.topic.ends_with("/7"),
            "{} was recorded",
            m.topic
        );
    }
    let topic_count = |t: &str| rec.messages.iter().filter(|m| m.topic == key(t)).count();
    assert_eq!(
        topic_count("exp/0"),
        steps as usize / 50,
        "only the actor's batches"
    );
    assert_eq!(topic_count("control/stop"), 1, "only the learner's stop");
    let peak = peak.load(std::sync::atomic::Ordering::Relaxed);
    assert!(peak < 2 << 30, "the run's memory peaked at {peak} bytes");
    eprintln!(
        "flood: {total} messages in {sent_s:.1} s; the run rejected {} ({}), peak RSS {} MB",
        s["rejected"],
        s["rejected_by_cause"],
        peak >> 20
    );
}
