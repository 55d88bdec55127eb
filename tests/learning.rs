//! A learning run that must reach a stated return: SAC on Pendulum-v1 with
//! RL Zoo's settings reaches a mean evaluation return of at least -250 over
//! 10 episodes within 15,000 env steps (seeded, lockstep: the same result
//! on every run on the same machine).

mod common;

use common::*;

#[test]
fn sac_solves_pendulum_within_15000_steps() {
    let dir = scratch("learning-sac-pendulum");
    let summary = dir.join("summary.json");
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/sac-pendulum.toml");
    run_ok(saferl().args([
        "run",
        config,
        "--seed",
        "0",
        "--lockstep",
        "--quiet",
        "--set",
        "eval.every_steps=0",
        "--out",
        dir.join("run").to_str().unwrap(),
        "--summary",
        summary.to_str().unwrap(),
    ]));
    let s: serde_json::Value = serde_json::from_slice(&std::fs::read(&summary).unwrap()).unwrap();
    assert_eq!(s["env_steps"], 15000);
    let ret = s["eval_return_mean"].as_f64().unwrap();
    assert_eq!(s["eval_returns"].as_array().unwrap().len(), 10);
    assert!(
        ret >= -250.0,
        "mean evaluation return {ret} < -250 after 15,000 steps"
    );
}
