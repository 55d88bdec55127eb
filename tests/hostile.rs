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

/// A peer of the run at `endpoint`, once the run's learner is there.
fn hostile_peer(endpoint: &str, run: &str) -> zenoh::Session {
    let session = NetOptions {
        connect: vec![endpoint.to_string()],
        ..Default::default()
    }
    .open()
    .unwrap();
    assert!(
        saferl_bus::wait_for_liveliness(
            &session,
            &format!("saferl/{run}/alive/learner/*"),
            Duration::from_secs(30)
        )
        .unwrap(),
        "the run's learner never appeared"
    );
    session
}

#[test]
fn garbage_nan_and_wrong_dimensions_are_rejected_and_counted() {
    let dir = scratch("hostile");
    // Long enough (several seconds) for the hostile peer to connect and send.
    let cfg = small_config(&dir, "hostile", "sac", 30_000);
    let summary = dir.join("summary.json");
    let endpoint = free_endpoint();
    let mut run = Proc::spawn(
        "run",
        saferl().args([
            "run",
            cfg.to_str().unwrap(),
            "--lockstep",
            "--quiet",
            "--listen",
            &endpoint,
            "--out",
            dir.join("run").to_str().unwrap(),
            "--summary",
            summary.to_str().unwrap(),
        ]),
    );
    let session = hostile_peer(&endpoint, "hostile");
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
    let mut huge = TransitionBatch::new(0, 3, 1);
    huge.push(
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
    huge.seq = 1;
    huge.env_steps = 1_000_000_000_000_000;
    let mut stranger = huge.clone();
    stranger.actor = 7;
    stranger.env_steps = 1;
    stranger.seq = 0;
    let captured = session
        .declare_subscriber("saferl/hostile/exp/0")
        .wait()
        .unwrap()
        .recv_timeout(Duration::from_secs(30))
        .unwrap()
        .expect("a genuine batch to capture")
        .payload()
        .to_bytes()
        .into_owned();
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
    let endpoint = free_endpoint();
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
                "--listen",
                &endpoint,
            ])
            .arg("--out")
            .arg(&split)
            .arg("--summary")
            .arg(&summary),
    );
    let session = hostile_peer(&endpoint, "hostile-reward");
    let put = |key: &str, bytes: Vec<u8>| session.put(key, bytes).wait().unwrap();
    let spec = MlpSpec::new(vec![2, 4, 1], Activation::Relu, Activation::Identity);
    let net = |value: f32| Weights {
        net: "reward".into(),
        version: 1_000_000,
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
/// than the actor sent (which once switched lockstep off) and a stop on the
/// acknowledgement key. The lockstep run finishes its budget and learns bit
/// for bit what it learns alone.
#[test]
fn stops_and_acknowledgements_not_from_the_learner_are_rejected() {
    let dir = scratch("hostile-control");
    let cfg = small_config(&dir, "hostile-control", "sac", 20_000);
    let common = ["--lockstep", "--quiet"];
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
    let endpoint = free_endpoint();
    let attacked = dir.join("attacked");
    let mut run = Proc::spawn(
        "run",
        saferl()
            .arg("run")
            .arg(&cfg)
            .args(common)
            .args(["--listen", &endpoint, "--out"])
            .arg(&attacked)
            .arg("--summary")
            .arg(&summary),
    );
    let session = hostile_peer(&endpoint, "hostile-control");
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
    let captured = session
        .declare_subscriber("saferl/hostile-control/control/ack/0")
        .wait()
        .unwrap()
        .recv_timeout(Duration::from_secs(30))
        .unwrap()
        .expect("a genuine acknowledgement to capture")
        .payload()
        .to_bytes()
        .into_owned();
    // All at once, early in the run (it takes a few seconds).
    let put = |key: &str, bytes: Vec<u8>| session.put(key, bytes).wait().unwrap();
    let stop_key = "saferl/hostile-control/control/stop";
    let ack_key = "saferl/hostile-control/control/ack/0";
    let rounds = 20u64;
    for i in 0..rounds {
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
    run.wait_ok(Duration::from_secs(180));
    let s: serde_json::Value = read_json(&summary);
    assert_eq!(s["env_steps"], 20_000, "the run finished its budget: {s}");
    // The actor rejects all five (three on the stop key, two on its
    // acknowledgement key), the recorder at least the four stop-key and
    // misrouted ones.
    let unauthorised = s["rejected_by_cause"]["unauthorised"].as_u64().unwrap_or(0);
    assert!(unauthorised >= 9 * rounds, "rejections by cause: {s}");
    let model =
        |d: &std::path::Path| std::fs::read(d.join("checkpoints/final/model.safetensors")).unwrap();
    assert!(
        model(&one) == model(&attacked),
        "forged control messages changed what the run learnt"
    );
    // Nothing forged was recorded.
    let rec = Recording::read(std::path::Path::new(s["recording"].as_str().unwrap())).unwrap();
    let stops = rec.messages.iter().filter(|m| m.topic == stop_key).count();
    assert_eq!(stops, 1, "only the learner's own stop is recorded");
}
