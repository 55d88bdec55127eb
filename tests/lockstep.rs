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

/// On-policy with two asynchronous actors of two envs each: the learner's
/// collection requests make every rollout exactly the same transitions, so
/// two runs agree bit for bit without lockstep, and no step is stale.
#[test]
fn on_policy_runs_with_two_async_actors_are_bit_identical() {
    let dir = scratch("on-policy-async");
    let cfg = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/configs/ppo-inverted-pendulum.toml"
    );
    let run = |tag: &str, seed: &str| {
        let out = dir.join(tag);
        let summary = dir.join(format!("{tag}.json"));
        run_ok(saferl().args([
            "run",
            cfg,
            "--quiet",
            "--steps",
            "8192",
            "--seed",
            seed,
            "--set",
            "run.actors=2",
            "--set",
            "env.num_envs=2",
            "--set",
            "ppo.rollout_steps=1024",
            "--set",
            "eval.every_steps=4096",
            "--out",
            out.to_str().unwrap(),
            "--summary",
            summary.to_str().unwrap(),
        ]));
        let s: serde_json::Value = read_json(&summary);
        (out.join("recording.mcap"), s)
    };
    let (a, sa) = run("a", "0");
    let (b, sb) = run("b", "0");
    assert_eq!(sa["run"], sb["run"]);
    assert!(!sa["lockstep"].as_bool().unwrap());
    assert_eq!(sa["updates"], 8, "8192 steps are 8 rollouts of 1024");
    assert_eq!(sa["stale_transitions"], 0);
    assert_eq!(last_weights(&a), last_weights(&b), "final weights differ");
    assert_eq!(evaluations(&a), evaluations(&b), "evaluations differ");
    let (c, _) = run("c", "1");
    assert_ne!(last_weights(&a), last_weights(&c));
}

/// Reward learning from an expert density in lockstep (f-IRL on the
/// reacher's Gaussian, the shipped config, 1,200 steps: 4 reward updates,
/// the KDE and the expert's draws included): every weights message, the
/// actor's and the reward's, is the same bit for bit in two runs, and
/// another seed changes them.
#[test]
fn reward_learning_from_a_density_is_bit_identical_in_lockstep() {
    let dir = scratch("lockstep-density");
    let run = |tag: &str, seed: &str| {
        let out = dir.join(tag);
        run_ok(saferl().args([
            "run",
            "configs/firl-reacher-trace.toml",
            "--lockstep",
            "--quiet",
            "--steps",
            "1200",
            "--seed",
            seed,
            "--set",
            "eval.every_steps=600",
            "--out",
            out.to_str().unwrap(),
        ]));
        let rec = Recording::read(&out.join("recording.mcap")).unwrap();
        let weights: Vec<(String, u64, Vec<u32>)> = rec
            .decoded()
            .filter_map(|(_, m)| match m {
                Ok(AnyMessage::Weights(w)) => Some((
                    w.net.clone(),
                    w.version,
                    w.params.iter().map(|p| p.to_bits()).collect(),
                )),
                _ => None,
            })
            .collect();
        weights
    };
    let (a, b) = (run("a", "0"), run("b", "0"));
    let rewards = a.iter().filter(|w| w.0 == "reward").count();
    assert!(rewards >= 4, "{rewards} reward versions recorded");
    assert_eq!(a, b, "weights differ between seeded lockstep runs");
    assert_ne!(a, run("c", "1"), "another seed gives the same weights");
}
