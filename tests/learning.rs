//! Learning runs that must reach a stated return: SAC on Pendulum-v1 with
//! RL Zoo's settings reaches a mean evaluation return of at least -250 over
//! 10 episodes within 15,000 env steps (seeded, lockstep: the same result
//! on every run on the same machine), and so does SAC learning offline from
//! that run's recording; PPO balances the inverted pendulum; f-IRL moves the
//! reacher's fingertip towards an expert density.

mod common;

use common::*;

/// Run a shipped config (seed 0, no evaluations on the way) with `extra`
/// arguments and return its summary.
fn learn(name: &str, config: &str, extra: &[&str]) -> serde_json::Value {
    let dir = scratch(name);
    let summary = dir.join("summary.json");
    let config = format!("{}/configs/{config}", env!("CARGO_MANIFEST_DIR"));
    run_ok(
        saferl()
            .args(["run", &config, "--seed", "0", "--quiet"])
            .args(["--set", "eval.every_steps=0"])
            .args(["--out", dir.join("run").to_str().unwrap()])
            .args(["--summary", summary.to_str().unwrap()])
            .args(extra),
    );
    read_json(&summary)
}

#[test]
fn sac_solves_pendulum_within_15000_steps() {
    let s = learn(
        "learning-sac-pendulum",
        "sac-pendulum.toml",
        &["--lockstep"],
    );
    assert_eq!(s["env_steps"], 15000);
    let ret = s["eval_return_mean"].as_f64().unwrap();
    assert_eq!(s["eval_returns"].as_array().unwrap().len(), 10);
    assert!(
        ret >= -250.0,
        "mean evaluation return {ret} < -250 after 15,000 steps"
    );

    // Offline: another seed's learner (its own initialisation and
    // minibatches) on the run's recorded transitions, no actors.
    let run = std::path::Path::new(s["run_dir"].as_str().unwrap());
    let offline = run.with_file_name("offline");
    let summary = run.with_file_name("offline.json");
    let config = format!("{}/configs/sac-pendulum.toml", env!("CARGO_MANIFEST_DIR"));
    run_ok(saferl().args([
        "learner",
        &config,
        "--from",
        run.to_str().unwrap(),
        "--seed",
        "1",
        "--run",
        "offline-sac-pendulum",
        "--set",
        "eval.every_steps=0",
        "--out",
        offline.to_str().unwrap(),
        "--summary",
        summary.to_str().unwrap(),
    ]));
    let o = read_json(&summary);
    assert_eq!(
        o["env_steps"], 15000,
        "every recorded transition learnt from"
    );
    let ret = o["eval_return_mean"].as_f64().unwrap();
    assert!(
        ret >= -250.0,
        "offline: mean evaluation return {ret} < -250 from the run's 15,000 recorded steps"
    );
}

/// PPO (on-policy: rollouts of one version collected by the actors on the
/// learner's request) balances the rapier inverted pendulum for the whole
/// episode (1000) within 40,960 env steps; seeds 0, 1 and 2 all reach 1000
/// by 30,720 steps.
#[test]
fn ppo_solves_inverted_pendulum_within_40960_steps() {
    let s = learn(
        "learning-ppo-inverted-pendulum",
        "ppo-inverted-pendulum.toml",
        &["--steps", "40960"],
    );
    assert_eq!(s["updates"], 20, "40,960 steps are 20 rollouts of 2048");
    let ret = s["eval_return_mean"].as_f64().unwrap();
    assert!(
        ret >= 950.0,
        "mean evaluation return {ret} < 950 after 40,960 steps"
    );
}

/// f-IRL (FKL) matching the reacher fingertip's Gaussian expert density
/// (thesis section 3.6.1, the shipped config): within 20,000 env steps (66
/// reward updates from the density alone, no expert data) the logged
/// state-marginal FKL(expert || agent) falls below 0.6 of its first value
/// and RKL below 0.7 (seed 0, lockstep, AMD EPYC: 3.16 -> 1.47 and 7.36 ->
/// 3.93, the last five logged values' mean).
#[test]
fn firl_moves_the_reacher_to_an_expert_density_within_20000_steps() {
    let s = learn(
        "learning-firl-reacher",
        "firl-reacher-trace.toml",
        &["--lockstep", "--steps", "20000"],
    );
    assert_eq!(s["env_steps"], 20000);
    let run = s["run_dir"].as_str().unwrap();
    let export = std::path::Path::new(run).with_file_name("export");
    run_ok(saferl().args(["export", run, "--out", export.to_str().unwrap()]));
    let csv = std::fs::read_to_string(export.join("metrics.csv")).unwrap();
    for (metric, bound) in [(",state_fkl,", 0.6), (",state_rkl,", 0.7)] {
        let kl: Vec<f64> = csv
            .lines()
            .filter(|l| l.contains(metric))
            .map(|l| l.rsplit(',').next().unwrap().parse().unwrap())
            .collect();
        assert!(kl.len() >= 10, "{metric}: {kl:?}");
        let last = kl[kl.len() - 5..].iter().sum::<f64>() / 5.0;
        assert!(
            last < bound * kl[0],
            "{metric}: from {} to {last} (the last five), not below {bound} of the first: {kl:?}",
            kl[0]
        );
    }
}
