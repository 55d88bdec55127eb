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
    let session = NetOptions {
        connect: vec![endpoint.clone()],
        ..Default::default()
    }
    .open()
    .unwrap();
    assert!(
        saferl_bus::wait_for_liveliness(
            &session,
            "saferl/hostile/alive/learner/*",
            Duration::from_secs(30)
        )
        .unwrap(),
        "the run's learner never appeared"
    );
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
    assert!(s["eval_return_mean"].as_f64().unwrap().is_finite());
    // learner: 60 exp payloads; actor: 20 weights; recorder: all 100.
    assert!(
        s["rejected"].as_u64().unwrap() >= 80,
        "rejections counted: {s}"
    );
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
