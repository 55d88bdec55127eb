//! `saferl export`: a real run's transitions, episodes and metrics, read back
//! with numpy (the test needs python3 with numpy: `python3 -m pip install
//! --user numpy`; .ci/run installs it), as one run across segments.

mod common;

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use common::*;
use saferl_record::{resumed_segment, McapRecorder, Recording, RESUMED_FROM, SEGMENT};
use saferl_wire::AnyMessage;
use serde_json::Value;

/// Reads what export wrote with numpy and the csv module; prints JSON.
const CHECK: &str = r#"
import csv, json, os, sys
import numpy as np

npz_dir, csv_dir = sys.argv[1], sys.argv[2]
t = np.load(os.path.join(npz_dir, "transitions.npz"))
out = {
    "arrays": {k: {"shape": list(t[k].shape), "dtype": t[k].dtype.str} for k in t.files},
    # The bits of each float32 (JSON floats would not compare exactly).
    "reward_bits": [int(x) for x in t["reward"].view(np.uint32)],
    "env_steps": [int(x) for x in t["env_steps"]],
    "actor": [int(x) for x in t["actor"]],
    "obs_is_next_obs_shifted": bool(
        np.array_equal(t["obs"][1:][~(t["terminated"] | t["truncated"])[:-1]],
                       t["next_obs"][:-1][~(t["terminated"] | t["truncated"])[:-1]])),
}
with open(os.path.join(csv_dir, "transitions.csv")) as f:
    rows = list(csv.DictReader(f))
out["csv_rows"] = len(rows)
out["csv_columns"] = list(rows[0].keys()) if rows else []
for name in ["reward", "obs_0", "action_0", "next_obs_2"]:
    col = name if name in t.files else name.rsplit("_", 1)[0]
    want = t[col] if col == name else t[col][:, int(name.rsplit("_", 1)[1])]
    got = np.array([float(r[name]) for r in rows], dtype=np.float32)
    out["csv_" + name + "_matches"] = bool(np.allclose(got, want, rtol=1e-6, atol=0.0))
for table in ["episodes", "metrics"]:
    for d in [npz_dir, csv_dir]:
        with open(os.path.join(d, table + ".csv")) as f:
            reader = csv.DictReader(f)
            rows = list(reader)
        out.setdefault(table, []).append(len(rows))
        if table == "episodes":
            out["episode_returns"] = [float(r["return"]) for r in rows]
        else:
            out["metric_columns"] = reader.fieldnames
print(json.dumps(out))
"#;

/// numpy's view of two exports (npz, csv). Fails, with what to install,
/// when python3 or numpy is missing.
fn numpy_check(npz: &Path, csv: &Path) -> Value {
    let out = Command::new("python3")
        .args(["-c", CHECK, npz.to_str().unwrap(), csv.to_str().unwrap()])
        .output()
        .unwrap_or_else(|e| {
            panic!("this test needs python3 with numpy (python3 -m pip install --user numpy): {e}")
        });
    let stderr = String::from_utf8_lossy(&out.stderr);
    if stderr.contains("No module named 'numpy'") {
        panic!("this test needs numpy for python3: python3 -m pip install --user numpy\n{stderr}");
    }
    assert!(out.status.success(), "the numpy check failed:\n{stderr}");
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&out.stdout)))
}

fn inspect(path: &Path) -> Value {
    let out = run_ok(saferl().args(["inspect", path.to_str().unwrap(), "--json"]));
    serde_json::from_slice(&out.stdout).unwrap()
}

fn export(path: &Path, out: &Path, format: &str) -> String {
    let o = run_ok(saferl().args([
        "export",
        path.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--format",
        format,
    ]));
    String::from_utf8(o.stdout).unwrap()
}

/// The bits of every transition's reward, read in Rust.
fn reward_bits_in_rust(path: &Path) -> Vec<u64> {
    Recording::read_run(path)
        .unwrap()
        .transition_batches()
        .iter()
        .flat_map(|b| b.reward.iter().map(|&r| r.to_bits() as u64))
        .collect()
}

/// A second segment of the run, as a run resumed at `at` env steps would
/// write it: the actor's transitions and episodes after `at`, again.
fn write_resumed_segment(first: &Path, at: u64) -> std::path::PathBuf {
    let mut meta = BTreeMap::from([("run".to_string(), "export".to_string())]);
    let path = resumed_segment(first, &BTreeMap::from([(0, at)]), &mut meta);
    assert_eq!(meta[SEGMENT], "1");
    assert_eq!(meta[RESUMED_FROM], format!("{{\"0\":{at}}}"));
    let original = Recording::read(first).unwrap();
    let mut rec = McapRecorder::create(&path, &Default::default(), meta).unwrap();
    for (m, msg) in original.decoded() {
        let msg = msg.unwrap();
        let after = match &msg {
            AnyMessage::Transitions(b) => m.topic.contains("/exp/") && b.env_steps > at,
            AnyMessage::Episode(e) => e.env_steps > at,
            AnyMessage::Spec(_) => true,
            _ => false,
        };
        if after {
            rec.write(&m.topic, &m.data, &msg, m.log_time).unwrap();
        }
    }
    rec.finish().unwrap();
    path
}

#[test]
fn export_gives_numpy_the_transitions_inspect_counts() {
    let dir = scratch("export");
    let cfg = small_config(&dir, "export", "sac", 400);
    let run_dir = dir.join("run");
    run_ok(saferl().args([
        "run",
        cfg.to_str().unwrap(),
        "--quiet",
        "--out",
        run_dir.to_str().unwrap(),
    ]));
    let first = run_dir.join("recording.mcap");
    let i = inspect(&run_dir);
    let n = i["transitions"].as_u64().unwrap();
    assert_eq!(n, 400, "one actor, every env step: {i}");
    let rewards = reward_bits_in_rust(&first);
    assert_eq!(rewards.len() as u64, n);

    // npz from the run folder, csv from the recording file.
    let (npz, csv) = (dir.join("npz"), dir.join("csv"));
    let said = export(&run_dir, &npz, "npz");
    assert!(said.contains("400 transitions"), "{said}");
    export(&first, &csv, "csv");
    // The tables alone: the same episodes and metrics, no transitions.
    let tables = dir.join("tables");
    let said = export(&run_dir, &tables, "none");
    assert!(!said.contains("transitions"), "{said}");
    assert!(!tables.join("transitions.npz").exists() && !tables.join("transitions.csv").exists());
    for t in ["episodes.csv", "metrics.csv"] {
        assert_eq!(
            std::fs::read(tables.join(t)).unwrap(),
            std::fs::read(npz.join(t)).unwrap(),
            "{t}"
        );
    }
    let c = numpy_check(&npz, &csv);
    let arrays = c["arrays"].as_object().unwrap();
    let shape = |k: &str| arrays[k]["shape"].clone();
    let dtype = |k: &str| arrays[k]["dtype"].as_str().unwrap().to_string();
    assert_eq!(shape("obs"), serde_json::json!([400, 3]), "{c}");
    assert_eq!(shape("next_obs"), serde_json::json!([400, 3]));
    assert_eq!(shape("action"), serde_json::json!([400, 1]));
    for k in [
        "reward",
        "cost",
        "terminated",
        "truncated",
        "episode",
        "actor",
        "policy_version",
        "env_steps",
    ] {
        assert_eq!(shape(k), serde_json::json!([400]), "{k}");
    }
    assert_eq!(
        (
            dtype("obs"),
            dtype("terminated"),
            dtype("episode"),
            dtype("actor")
        ),
        ("<f4".into(), "|b1".into(), "<u8".into(), "<u4".into())
    );
    let np_rewards: Vec<u64> = c["reward_bits"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r.as_u64().unwrap())
        .collect();
    assert_eq!(np_rewards, rewards, "numpy's rewards are the recording's");
    let steps: Vec<u64> = c["env_steps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_u64().unwrap())
        .collect();
    assert_eq!(steps, (1..=400).collect::<Vec<u64>>());
    assert!(c["actor"].as_array().unwrap().iter().all(|a| a == 0));
    assert_eq!(
        c["obs_is_next_obs_shifted"], true,
        "within an episode a row's next_obs is the next row's obs"
    );
    assert_eq!(c["csv_rows"], 400);
    for k in [
        "csv_reward_matches",
        "csv_obs_0_matches",
        "csv_action_0_matches",
        "csv_next_obs_2_matches",
    ] {
        assert_eq!(c[k], true, "{k}: {c}");
    }
    let columns: Vec<&str> = c["csv_columns"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_str().unwrap())
        .collect();
    assert_eq!(columns[..3], ["obs_0", "obs_1", "obs_2"]);
    assert_eq!(columns.last(), Some(&"env_steps"));
    // Episodes: inspect's; metrics in long format; the same in both folders.
    let episodes = i["episodes"].as_u64().unwrap();
    assert_eq!(c["episodes"], serde_json::json!([episodes, episodes]));
    let floats = |v: &Value| -> Vec<f64> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    let (csv_returns, returns) = (floats(&c["episode_returns"]), floats(&i["episode_returns"]));
    assert_eq!(csv_returns.len(), returns.len());
    for (a, b) in csv_returns.iter().zip(&returns) {
        // (serde_json's float parsing is within an ulp, not exact.)
        assert!((a - b).abs() <= 1e-12 * b.abs(), "{a} vs {b}");
    }
    let metric_rows = c["metrics"][0].as_u64().unwrap();
    assert!(metric_rows > 0 && c["metrics"][1] == metric_rows, "{c}");
    assert_eq!(
        c["metric_columns"],
        serde_json::json!([
            "role",
            "id",
            "env_steps",
            "updates",
            "wall_s",
            "name",
            "value"
        ])
    );

    // The run resumed at 200 steps: its second segment repeats steps
    // 201..=400, and the first segment's are superseded. Read as one run,
    // whichever file or the folder is named, each step is there once.
    let second = write_resumed_segment(&first, 200);
    assert!(second.ends_with("recording-1.mcap"));
    for path in [&run_dir, &first, &second] {
        let i2 = inspect(path);
        assert_eq!(i2["transitions"], 400, "{}: {i2}", path.display());
        assert_eq!(i2["segments"].as_array().unwrap().len(), 2);
        assert!(i2["superseded"].as_u64().unwrap() > 0);
        assert_eq!(i2["episode_returns"], i["episode_returns"]);
    }
    let (npz2, csv2) = (dir.join("npz2"), dir.join("csv2"));
    let said = export(&second, &npz2, "npz");
    assert!(
        said.contains("2 segments") && said.contains("400 transitions"),
        "{said}"
    );
    export(&run_dir, &csv2, "csv");
    let c2 = numpy_check(&npz2, &csv2);
    assert_eq!(c2["reward_bits"], c["reward_bits"]);
    assert_eq!(c2["env_steps"], c["env_steps"]);
    assert_eq!(c2["csv_rows"], 400);
    assert_eq!(c2["episodes"], c["episodes"]);
    // The second segment carries no metrics: those after step 200 are gone.
    assert!(c2["metrics"][0].as_u64().unwrap() < metric_rows);
}
