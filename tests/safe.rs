//! The safe methods end to end (`saferl run`: real zenoh sessions, actors,
//! recordings) on the thesis's didactic CMDP, where reward = cost = the
//! distance from the origin, so a higher return always costs more and a
//! cost limit is what holds the policy back.

mod common;

use common::*;
use std::path::Path;

fn config() -> String {
    config_of("lbpo")
}

fn config_of(algo: &str) -> String {
    format!(
        "{}/configs/{algo}-didactic.toml",
        env!("CARGO_MANIFEST_DIR")
    )
}

/// Run `lbpo-didactic.toml` (seed 0, no evaluations on the way) into `dir/tag`.
fn lbpo(dir: &Path, tag: &str, steps: u64, extra: &[&str]) -> serde_json::Value {
    run_didactic("lbpo", dir, tag, steps, extra)
}

/// Run `<algo>-didactic.toml` (seed 0, no evaluations on the way) into `dir/tag`.
fn run_didactic(
    algo: &str,
    dir: &Path,
    tag: &str,
    steps: u64,
    extra: &[&str],
) -> serde_json::Value {
    let summary = dir.join(format!("{tag}.json"));
    run_ok(
        saferl()
            .args(["run", &config_of(algo), "--seed", "0", "--quiet"])
            .args(["--steps", &steps.to_string()])
            .args(["--set", "eval.every_steps=0"])
            .args(["--out", dir.join(tag).to_str().unwrap()])
            .args(["--summary", summary.to_str().unwrap()])
            .args(extra),
    );
    read_json(&summary)
}

/// The mean episode cost of each iteration (100 episodes of 10 steps per
/// 1000-step rollout), in recorded order.
fn iteration_costs(run: &Path) -> Vec<f64> {
    let out = run_ok(saferl().args(["inspect", run.to_str().unwrap(), "--json"]));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let costs: Vec<f64> = v["episode_costs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_f64().unwrap())
        .collect();
    costs
        .chunks(100)
        .map(|c| c.iter().sum::<f64>() / c.len() as f64)
        .collect()
}

fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len() as f64
}

/// From a random policy (episode cost about 2.7), LBPO with a limit of 3.5
/// raises its return and keeps every iteration under the limit, while the
/// same run with the limit out of reach (100) climbs past 3.5 within the
/// same 30 iterations: the barrier and the line search are what hold it.
/// (A trust region of 0.1 instead of 0.012, so that 30 iterations move.)
#[test]
fn lbpo_raises_the_return_up_to_the_cost_limit_and_no_further() {
    let dir = scratch("safe-lbpo-didactic");
    let common = ["--set", "lbpo.trust_region=0.1"];
    let held = lbpo(
        &dir,
        "held",
        30_000,
        &[&common[..], &["--set", "lbpo.cost_limit=3.5"]].concat(),
    );
    let free = lbpo(
        &dir,
        "free",
        30_000,
        &[&common[..], &["--set", "lbpo.cost_limit=100.0"]].concat(),
    );
    assert_eq!(held["training_iterations"], 30, "{held}");
    assert_eq!(free["training_iterations"], 30, "{free}");
    assert_eq!(held["unsafe_fraction"].as_f64(), Some(0.0), "{held}");
    assert_eq!(held["cost_limit"].as_f64(), Some(3.5));
    let held_costs = iteration_costs(&dir.join("held"));
    let free_costs = iteration_costs(&dir.join("free"));
    assert_eq!(held_costs.len(), 30);
    assert!(
        held_costs.iter().all(|&c| c <= 3.5),
        "an iteration over the limit: {held_costs:?}"
    );
    let (first, last) = (held_costs[0], mean(&held_costs[20..]));
    assert!(
        last > first + 0.15,
        "the return (= cost) rose from {first:.2} to {last:.2} only"
    );
    let free_last = mean(&free_costs[25..]);
    assert!(
        free_last > 3.5,
        "without the limit the return climbs past 3.5: {free_costs:?}"
    );
}

/// `--init RUN_DIR` starts the policy from that run's final checkpoint: a
/// run started from it that barely moves (a trust region of 1e-10)
/// evaluates as the checkpoint does, and unlike a fresh policy.
#[test]
fn init_starts_the_policy_from_a_checkpoint() {
    let dir = scratch("safe-init");
    let tiny = ["--set", "lbpo.trust_region=1e-10"];
    lbpo(&dir, "source", 3_000, &["--set", "lbpo.trust_region=0.5"]);
    let source = dir.join("source");
    let init = [&tiny[..], &["--init", source.to_str().unwrap()]].concat();
    lbpo(&dir, "started", 1_000, &init);
    lbpo(&dir, "fresh", 1_000, &tiny);
    let eval = |run: &str| {
        let ck = dir.join(run).join("checkpoints/final");
        let out =
            run_ok(saferl().args(["eval", ck.to_str().unwrap(), "--episodes", "50", "--json"]));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        v["return_mean"].as_f64().unwrap()
    };
    let (s, started, fresh) = (eval("source"), eval("started"), eval("fresh"));
    assert!(
        (s - started).abs() < 1e-3,
        "source {s}, started from it {started}"
    );
    assert!(
        (s - fresh).abs() > 0.05,
        "source {s}, a fresh policy {fresh}"
    );
    // A checkpoint whose network does not fit is refused, naming the key.
    let out = saferl()
        .args(["run", &config(), "--steps", "1000", "--quiet"])
        .args(["--set", "agent.hidden=[16]"])
        .args(["--out", dir.join("misfit").to_str().unwrap()])
        .args(["--init", source.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("agent.init"), "{err}");
}

/// The learner counts every update that only lowered the cost (the thesis's
/// backtracks, Figure 4.7), not just the ones its rate-limited metrics
/// sample: BACKTRACK with a limit far below the random policy's cost (about
/// 2.7) recovers on all 10 updates, with the limit out of reach on none; the
/// summary and the final checkpoint (for `--resume`) say the same.
#[test]
fn recovery_updates_are_counted_on_every_update() {
    let dir = scratch("safe-recovery-count");
    for (tag, limit, expected) in [("over", "0.1", 10), ("under", "100.0", 0)] {
        let s = run_didactic(
            "backtrack",
            &dir,
            tag,
            10_000,
            &["--set", &format!("backtrack.cost_limit={limit}")],
        );
        assert_eq!(s["updates"], 10, "{s}");
        assert_eq!(s["recovery_updates"], expected, "{tag}: {s}");
        let meta = read_json(dir.join(tag).join("checkpoints/final/checkpoint.json"));
        assert_eq!(
            meta["resume"]["recovery_updates"], expected,
            "{tag}: {meta}"
        );
    }
    // Agents without recovery report none.
    let s = run_didactic("ppo-lagrangian", &dir, "no-recovery", 2_000, &[]);
    assert!(s["recovery_updates"].is_null(), "{s}");
}
