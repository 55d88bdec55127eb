//! One seeded actor in lockstep: two runs give bit-identical recordings.

mod common;

use common::*;
use saferl_record::Recording;
use saferl_wire::AnyMessage;

fn run_once(dir: &std::path::Path, cfg: &std::path::Path, tag: &str) -> std::path::PathBuf {
    let out = dir.join(tag);
    run_ok(saferl().args([
        "run",
        cfg.to_str().unwrap(),
        "--lockstep",
        "--quiet",
        // Evaluations on the way, by the evaluator role: training must not
        // depend on them, and they must be as reproducible as training.
        "--set",
        "eval.every_steps=500",
        "--out",
        out.to_str().unwrap(),
    ]));
    out.join("recording.mcap")
}

/// Every evaluation the evaluator answered: (env steps, weights version, return bits).
fn evaluations(path: &std::path::Path) -> Vec<(u64, u64, Vec<u64>)> {
    let rec = Recording::read(path).unwrap();
    rec.decoded()
        .filter_map(|(_, m)| match m {
            Ok(AnyMessage::Evaluation(e)) => Some((
                e.env_steps,
                e.weights_version,
                e.returns.iter().map(|r| r.to_bits()).collect(),
            )),
            _ => None,
        })
        .collect()
}

/// The last published policy parameters, as bits.
fn last_weights(path: &std::path::Path) -> Vec<u32> {
    let rec = Recording::read(path).unwrap();
    rec.decoded()
        .filter_map(|(_, m)| match m {
            Ok(AnyMessage::Weights(w)) => Some(w.params.iter().map(|p| p.to_bits()).collect()),
            _ => None,
        })
        .last()
        .unwrap()
}

#[test]
fn two_lockstep_runs_are_bit_identical() {
    let dir = scratch("lockstep");
    for algo in ["sac", "td3"] {
        let cfg = small_config(&dir, &format!("lockstep-{algo}"), algo, 2000);
        let a = run_once(&dir, &cfg, &format!("{algo}-a"));
        let b = run_once(&dir, &cfg, &format!("{algo}-b"));
        let (ra, rb) = (episode_returns(&a), episode_returns(&b));
        assert_eq!(
            ra.len(),
            10,
            "{algo}: 2000 steps of pendulum are 10 episodes"
        );
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(
            bits(&ra),
            bits(&rb),
            "{algo}: episode returns differ between seeded lockstep runs"
        );
        assert_eq!(
            last_weights(&a),
            last_weights(&b),
            "{algo}: final weights differ"
        );
        let (ea, eb) = (evaluations(&a), evaluations(&b));
        let steps: Vec<u64> = ea.iter().map(|e| e.0).collect();
        assert_eq!(
            steps,
            [500, 1000, 1500, 2000],
            "{algo}: the evaluator answered every evaluation, the last at the end"
        );
        assert_eq!(
            ea, eb,
            "{algo}: evaluations differ between seeded lockstep runs"
        );
        // A different seed gives a different run (the comparison can fail).
        let other = dir.join(format!("lockstep-{algo}-other.toml"));
        std::fs::write(
            &other,
            std::fs::read_to_string(&cfg)
                .unwrap()
                .replace("seed = 3", "seed = 4"),
        )
        .unwrap();
        let c = run_once(&dir, &other, &format!("{algo}-c"));
        assert_ne!(bits(&ra), bits(&episode_returns(&c)));
    }
}
