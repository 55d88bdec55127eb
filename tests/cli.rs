//! The command line as scripts use it: errors that name the key, JSON outputs
//! with their documented keys, checkpoints that evaluate.

mod common;

use common::*;
use saferl_record::Recording;
use serde_json::Value;

fn json_of(out: &std::process::Output) -> Value {
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&out.stdout)))
}

fn fails_with(args: &[&str], needles: &[&str]) {
    let out = saferl().args(args).output().unwrap();
    assert!(!out.status.success(), "{args:?} should fail");
    let err = String::from_utf8_lossy(&out.stderr);
    for n in needles {
        assert!(err.contains(n), "{args:?}: stderr lacks {n:?}:\n{err}");
    }
}

#[test]
fn malformed_configs_name_the_key_and_the_allowed_values() {
    let dir = scratch("cli-bad-config");
    let cfg = small_config(&dir, "bad", "sac", 100);
    let c = cfg.to_str().unwrap();
    fails_with(
        &["run", c, "--set", "agent.gamma=1.5"],
        &["agent.gamma", "(0, 1]"],
    );
    fails_with(
        &["run", c, "--set", "agent.algo=\"dqn\""],
        &["agent.algo", "sac", "td3", "ppo", "firl"],
    );
    fails_with(
        &["run", c, "--set", "env.name=\"cartpole\""],
        &["env.name", "pendulum", "inverted-pendulum"],
    );
    fails_with(&["run", c, "--set", "agent.colour=1"], &["colour"]);
    let ppo = "configs/ppo-inverted-pendulum.toml";
    fails_with(
        &["run", ppo, "--set", "agent.warmup_steps=100"],
        &["agent.warmup_steps", "on-policy"],
    );
    fails_with(
        &["run", ppo, "--set", "run.actors=3"],
        &["ppo.rollout_steps", "run.actors"],
    );
    fails_with(&["run", ppo, "--set", "ppo.clip=-0.2"], &["ppo.clip"]);
    fails_with(&["run", c, "--set", "run.name=\"a/b\""], &["run.name"]);
    let bad = dir.join("syntax.toml");
    std::fs::write(&bad, "[run\nname = 1").unwrap();
    fails_with(&["run", bad.to_str().unwrap()], &["TOML"]);
    fails_with(&["run", "/nonexistent.toml"], &["/nonexistent.toml"]);
    fails_with(&["bench", "gpu"], &["nn", "codec", "env", "planner"]);
    fails_with(&["planner", c], &["[loop]"]);
}

#[test]
fn every_shipped_config_loads() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    let names: Vec<&str> = saferl_envs::REGISTRY.iter().map(|e| e.name).collect();
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let registered = saferl_core::config::Registered {
                envs: &names,
                algos: &saferl_learner::agent::tables(),
            };
            let c = saferl_core::config::Config::load(&path, &[], registered)
                .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            // What the algorithm asks of the rest of the config (with the
            // expert recording a reward learner is handed at run time, unless
            // its expert is a density).
            let handed = match c.expert.density {
                Some(_) => vec![],
                None => vec!["expert.path=\"expert.mcap\"".to_string()],
            };
            let with_expert = saferl_core::config::Config::load(&path, &handed, registered)
                .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            saferl_learner::agent::check_run(&with_expert)
                .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            let stem = path.file_stem().unwrap().to_str().unwrap();
            assert_eq!(c.run.name, stem, "run.name matches the file name");
            assert_eq!(
                c.plans(),
                ["loop-", "pets-", "safe-loop-"]
                    .iter()
                    .any(|p| stem.starts_with(p)),
                "{stem}"
            );
            n += 1;
        }
    }
    assert!(n >= 21, "{n} configs");
    // Every safe method on every point/car task, and its safe initial policy.
    for task in [
        "point-goal1",
        "point-goal2",
        "point-push1",
        "point-push2",
        "car-goal1",
        "car-goal2",
        "car-push1",
        "car-push2",
    ] {
        assert!(
            dir.join(format!("{task}-safe-init.toml")).exists(),
            "{task}"
        );
        for algo in ["lbpo", "ppo", "ppo-lagrangian", "cpo", "backtrack", "sddpg"] {
            let path = dir.join(format!("{algo}-{task}.toml"));
            assert!(path.exists(), "{}", path.display());
        }
    }
}

#[test]
fn run_summary_inspect_and_eval_give_documented_json() {
    let dir = scratch("cli-json");
    let cfg = small_config(&dir, "cli-json", "td3", 600);
    let summary = dir.join("summary.json");
    let out_dir = dir.join("run");
    run_ok(saferl().args([
        "run",
        cfg.to_str().unwrap(),
        "--seed",
        "11",
        "--steps",
        "800",
        "--set",
        "eval.episodes=3",
        "--quiet",
        "--out",
        out_dir.to_str().unwrap(),
        "--summary",
        summary.to_str().unwrap(),
    ]));
    let s: Value = read_json(&summary);
    for key in [
        "env_steps",
        "updates",
        "wall_s",
        "eval_return_mean",
        "eval_return_std",
        "eval_cost_mean",
        "recording",
        "checkpoint",
        "seed",
    ] {
        assert!(s.get(key).is_some(), "summary lacks {key}: {s}");
    }
    assert_eq!(s["env_steps"], 800, "--steps overrides run.env_steps");
    assert_eq!(s["seed"], 11, "--seed overrides run.seed");
    assert_eq!(
        s["eval_returns"].as_array().unwrap().len(),
        3,
        "--set eval.episodes=3"
    );
    assert!(s["eval_return_mean"].as_f64().unwrap() < 0.0);

    let rec = s["recording"].as_str().unwrap();
    let plot = dir.join("curve.svg");
    let i = json_of(&run_ok(saferl().args([
        "inspect",
        rec,
        "--json",
        "--plot",
        plot.to_str().unwrap(),
    ])));
    let channels = i["channels"].as_array().unwrap();
    let count = |key: &str| {
        channels
            .iter()
            .find(|c| c["key"] == key)
            .map(|c| c["messages"].as_u64().unwrap())
            .unwrap_or(0)
    };
    assert_eq!(count("saferl/cli-json/episode/0"), 4);
    assert_eq!(count("saferl/cli-json/episode/0/json"), 4);
    assert_eq!(count("saferl/cli-json/exp/0"), 16);
    assert_eq!(i["episode_returns"].as_array().unwrap().len(), 4);
    assert!(std::fs::metadata(&plot).unwrap().len() > 1000);

    // The final evaluation (a return below 0) and a threshold nobody reached.
    let cmp = dir.join("compare.png");
    let c = json_of(&run_ok(saferl().args([
        "compare",
        &format!("a={rec},{rec}"),
        &format!("b={rec}"),
        "--out",
        cmp.to_str().unwrap(),
        "--solved",
        "0",
        "--json",
    ])));
    let groups = c["groups"].as_array().unwrap();
    assert_eq!(groups.len(), 2);
    assert_eq!(groups[0]["runs"].as_array().unwrap().len(), 2);
    assert!(groups[0]["runs"][0]["solved_at"].is_null(), "{c}");
    assert_eq!(
        groups[1]["mean"][0][1].as_f64().unwrap(),
        s["eval_return_mean"].as_f64().unwrap()
    );
    assert!(std::fs::metadata(&cmp).unwrap().len() > 1000);
    // The cost panel: pendulum episodes cost 0, so every policy version is
    // safe under a limit of 0.5 and unsafe under -1.
    for (limit, unsafe_fraction) in [("0.5", 0.0), ("-1", 1.0)] {
        let c = json_of(&run_ok(saferl().args([
            "compare",
            &format!("a={rec}"),
            "--out",
            cmp.to_str().unwrap(),
            "--cost-limit",
            limit,
            "--json",
        ])));
        let run = &c["groups"][0]["runs"][0];
        assert_eq!(
            run["unsafe_fraction"].as_f64(),
            Some(unsafe_fraction),
            "{c}"
        );
        assert_eq!(run["cost_mean"].as_f64(), Some(0.0), "{c}");
        let cost_plot = c["cost_plot"].as_str().unwrap();
        assert!(cost_plot.ends_with("compare-cost.png"), "{cost_plot}");
        assert!(std::fs::metadata(cost_plot).unwrap().len() > 1000);
    }

    let ck = s["checkpoint"].as_str().unwrap();
    let e = json_of(&run_ok(saferl().args([
        "eval",
        ck,
        "--episodes",
        "3",
        "--seed",
        "0",
        "--json",
    ])));
    assert_eq!(e["returns"].as_array().unwrap().len(), 3);
    // Deterministic evaluation: the same seed gives the same returns.
    let e2 = json_of(&run_ok(saferl().args([
        "eval",
        ck,
        "--episodes",
        "3",
        "--seed",
        "0",
        "--json",
    ])));
    assert_eq!(e["returns"], e2["returns"]);
    // As the actors acted (TD3's action noise): seeded, and not the mean actions.
    let explore = |seed: &str| {
        json_of(&run_ok(saferl().args([
            "eval",
            ck,
            "--episodes",
            "3",
            "--seed",
            seed,
            "--explore",
            "--json",
        ])))
    };
    let (x, x2) = (explore("0"), explore("0"));
    assert_eq!(x["explore"], true);
    assert_eq!(x["returns"], x2["returns"]);
    assert_ne!(x["returns"], e["returns"]);
    assert_ne!(explore("1")["returns"], x["returns"]);
    fails_with(
        &["eval", ck, "--env", "inverted-pendulum"],
        &["observations"],
    );
}

#[test]
fn a_run_whose_output_pipe_closes_still_finishes_its_summary_and_recording() {
    // A script that started the run and then went away: every line the run
    // prints meets a closed pipe (EPIPE), and the run must still end well.
    let dir = scratch("cli-epipe");
    let cfg = small_config(&dir, "cli-epipe", "td3", 300);
    let summary = dir.join("summary.json");
    let mut child = saferl()
        .args([
            "run",
            cfg.to_str().unwrap(),
            "--steps",
            "400",
            "--out",
            dir.join("run").to_str().unwrap(),
            "--summary",
            summary.to_str().unwrap(),
        ])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    drop(child.stderr.take());
    let status = child.wait().unwrap();
    assert!(status.success(), "{status}");
    let s: Value = read_json(&summary);
    assert_eq!(s["env_steps"], 400);
    let i = json_of(&run_ok(saferl().args([
        "inspect",
        s["recording"].as_str().unwrap(),
        "--json",
    ])));
    assert_eq!(i["episode_returns"].as_array().unwrap().len(), 2, "{i}");
}

/// f-IRL, MaxEnt IRL and GAIL on the reacher fingertip's expert density
/// (the shipped configs, 900 steps): three reward updates each, the
/// state-marginal KL logged on the density's coordinates; bad density
/// settings name their key.
#[test]
fn reward_learners_match_an_expert_density_end_to_end() {
    let dir = scratch("cli-density");
    for algo in ["firl", "maxent-irl", "gail"] {
        let config = format!("configs/{algo}-reacher-trace.toml");
        let out = dir.join(algo);
        let summary = dir.join(format!("{algo}.json"));
        run_ok(saferl().args([
            "run",
            &config,
            "--quiet",
            "--steps",
            "900",
            "--set",
            "eval.every_steps=0",
            "--out",
            out.to_str().unwrap(),
            "--summary",
            summary.to_str().unwrap(),
        ]));
        let s = read_json(&summary);
        assert_eq!(
            s["model_version"], 3,
            "{algo}: updates at 300, 600, 900 steps"
        );
        let export = dir.join(format!("{algo}-export"));
        run_ok(saferl().args([
            "export",
            out.to_str().unwrap(),
            "--out",
            export.to_str().unwrap(),
        ]));
        let csv = std::fs::read_to_string(export.join("metrics.csv")).unwrap();
        // Logged with the learner's metrics (each the newest update's).
        for metric in [",state_fkl,", ",state_rkl,"] {
            let kl: Vec<f64> = csv
                .lines()
                .filter(|l| l.contains(metric))
                .map(|l| l.rsplit(',').next().unwrap().parse().unwrap())
                .collect();
            assert!(!kl.is_empty(), "{algo}: no {metric} in {csv}");
            assert!(
                kl.iter().all(|k| k.is_finite() && *k > 0.0),
                "{algo}: {kl:?}"
            );
        }
    }
    // SAC from scratch on f-IRL's learnt reward (thesis Table 3.4), on the
    // density's coordinates; a checkpoint without a reward, or an on-policy
    // agent, is refused by name.
    let learnt = dir.join("firl");
    let sac = dir.join("sac-on-learnt");
    run_ok(saferl().args([
        "run",
        "configs/sac-pendulum.toml",
        "--quiet",
        "--steps",
        "600",
        "--set",
        "env.name=\"reacher-trace\"",
        "--set",
        &format!("agent.reward_from={:?}", learnt.to_str().unwrap()),
        "--set",
        "expert.density.coords=[0, 1]",
        "--set",
        "expert.density.kind=\"gaussian\"",
        "--set",
        "expert.density.means=[[-0.21, 0.0]]",
        "--set",
        "expert.density.std=0.05",
        "--set",
        "expert.density.bandwidth=0.02",
        "--set",
        "eval.every_steps=0",
        "--out",
        sac.to_str().unwrap(),
    ]));
    let rewards: Vec<f64> = {
        let export = dir.join("sac-export");
        run_ok(saferl().args([
            "export",
            sac.to_str().unwrap(),
            "--out",
            export.to_str().unwrap(),
        ]));
        std::fs::read_to_string(export.join("episodes.csv"))
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| l.split(',').nth(4).unwrap().parse().unwrap())
            .collect()
    };
    assert_eq!(rewards.len(), 20, "30-step episodes");
    assert!(
        rewards.iter().all(|&r| r == 0.0),
        "episodes keep reacher-trace's own reward (0)"
    );
    let gail = dir.join("gail");
    fails_with(
        &[
            "run",
            "configs/sac-pendulum.toml",
            "--set",
            &format!("agent.reward_from={:?}", gail.to_str().unwrap()),
        ],
        &["agent.reward_from", "no learnt reward"],
    );
    fails_with(
        &[
            "run",
            "configs/ppo-inverted-pendulum.toml",
            "--set",
            &format!("agent.reward_from={:?}", learnt.to_str().unwrap()),
        ],
        &["agent.reward_from", "off-policy"],
    );
    let firl = "configs/firl-reacher-trace.toml";
    fails_with(
        &["run", firl, "--set", "expert.density.coords=[0, 9]"],
        &["expert.density.coords", "9"],
    );
    fails_with(
        &[
            "run",
            firl,
            "--set",
            "expert.density.means=[[0.0, 0.0], [0.1, 0.0]]",
        ],
        &["expert.density.means", "one mean"],
    );
    fails_with(
        &["run", firl, "--set", "expert.density.kind=\"beta\""],
        &["expert.density", "gaussian", "mixture", "uniform"],
    );
    fails_with(
        &["run", firl, "--set", "expert.density.low=[0.0, 0.0]"],
        &["expert.density.low"],
    );
    fails_with(
        &["run", firl, "--expert", "expert.mcap"],
        &["expert.path", "expert.density"],
    );
    // Where the reward trains: the allowed places, and only for reward learners.
    fails_with(
        &["run", firl, "--set", "run.reward_learner=\"both\""],
        &["run.reward_learner", "shared", "separate"],
    );
    fails_with(
        &[
            "run",
            "configs/sac-pendulum.toml",
            "--set",
            "run.reward_learner=\"separate\"",
        ],
        &["run.reward_learner", "learns no reward"],
    );
    fails_with(
        &["learner", "configs/sac-pendulum.toml", "--only", "reward"],
        &["run.reward_learner", "learns no reward"],
    );
}

/// Issue 12's two probe policies (actor-only checkpoints in
/// `results/transfer/probes/`, 200k steps of SAC each), evaluated on
/// rapier's hopper, fall as they fall in MuJoCo's Hopper-v5 (4.2.0, 10
/// episodes): the one trained on the earlier rapier body after 183-193
/// steps there (return 511 +- 12), the one SB3 trained in MuJoCo after
/// 241-415 (943). On the body before MuJoCo's constraint problem they
/// stayed up 847 and 925 steps on average (returns 2610 and 2597).
#[test]
fn the_hopper_probes_fall_on_rapier_where_they_fall_in_mujoco() {
    let probes = concat!(env!("CARGO_MANIFEST_DIR"), "/results/transfer/probes");
    let eval = |name: &str| {
        let probe = format!("{probes}/{name}");
        let e = json_of(&run_ok(saferl().args([
            "eval",
            &probe,
            "--episodes",
            "10",
            "--seed",
            "0",
            "--json",
        ])));
        let lengths: Vec<f64> = e["lengths"]
            .as_array()
            .unwrap()
            .iter()
            .map(|l| l.as_f64().unwrap())
            .collect();
        let mean_length = lengths.iter().sum::<f64>() / lengths.len() as f64;
        (lengths, mean_length, e["return_mean"].as_f64().unwrap())
    };
    let (lengths, _, ret) = eval("hopper-rapier-sac-s0");
    assert!(
        lengths.iter().all(|l| (170.0..=210.0).contains(l)) && (450.0..570.0).contains(&ret),
        "rapier-trained probe: {lengths:?}, return {ret}"
    );
    let (lengths, mean, ret) = eval("hopper-sb3-sac-s0");
    assert!(
        (220.0..420.0).contains(&mean) && (600.0..1300.0).contains(&ret),
        "SB3 probe: {lengths:?}, return {ret}"
    );
}

#[test]
fn algos_list_the_registry_with_their_tables() {
    let algos = json_of(&run_ok(saferl().args(["algos", "--json"])));
    let rows = algos.as_array().unwrap();
    let find = |name: &str| {
        rows.iter()
            .find(|a| a["name"] == name)
            .unwrap_or_else(|| panic!("{name} is not listed: {algos}"))
    };
    let (sac, td3) = (find("sac"), find("td3"));
    assert_eq!(sac["table"], "sac");
    assert_eq!(sac["schedule"], "off-policy");
    assert_eq!(sac["defaults"]["alpha_lr"].as_f64(), Some(0.001));
    assert_eq!(td3["defaults"]["policy_delay"].as_u64(), Some(2));
    // Every default table is accepted back as a config's table, and runs:
    // on-policy without warm-up, reward learning on an expert recorded from
    // the SAC run's checkpoint (rows run in registry order, sac first).
    let dir = scratch("algos");
    let expert = dir.join("expert.mcap");
    for a in rows {
        let name = a["name"].as_str().unwrap();
        let cfg = small_config(&dir, &format!("algo-{name}"), name, 400);
        let table = a["defaults"].as_object().unwrap();
        let mut text = std::fs::read_to_string(&cfg).unwrap();
        text.push_str(&toml_table(name, table));
        std::fs::write(&cfg, text).unwrap();
        let out = dir.join(format!("run-{name}"));
        let mut sets: Vec<String> = Vec::new();
        let mut args = vec![
            "run",
            cfg.to_str().unwrap(),
            "--quiet",
            "--out",
            out.to_str().unwrap(),
        ];
        match a["schedule"].as_str().unwrap() {
            "on-policy" => args.extend(["--set", "agent.warmup_steps=0"]),
            "imitation" => {
                fails_with(&args, &["expert.path"]);
                args.extend(["--expert", expert.to_str().unwrap()]);
            }
            "reward-learning" => {
                fails_with(&args, &["expert.path"]);
                args.extend(["--expert", expert.to_str().unwrap()]);
                // One short reward update at 300 steps.
                sets.push(format!("{name}.iteration_steps=300"));
                if table.contains_key("disc_steps") {
                    sets.push(format!("{name}.disc_steps=5"));
                }
            }
            _ => {}
        }
        for set in &sets {
            args.extend(["--set", set.as_str()]);
        }
        let summary = dir.join(format!("{name}.json"));
        run_ok(
            saferl()
                .args(&args)
                .args(["--summary", summary.to_str().unwrap()]),
        );
        let s: Value = read_json(&summary);
        assert_eq!(s["env_steps"], 400, "{name}");
        if name == "sac" {
            let ck = out.join("checkpoints/final");
            let o = run_ok(saferl().args([
                "expert",
                ck.to_str().unwrap(),
                "--episodes",
                "2",
                "--out",
                expert.to_str().unwrap(),
            ]));
            assert!(String::from_utf8_lossy(&o.stdout).contains("2 deterministic episodes"));
        }
        if a["schedule"] == "reward-learning" {
            assert_eq!(
                s["model_version"], 1,
                "{name}: one reward update at 300 steps"
            );
        }
    }
}

/// A JSON object as a TOML table `[name]`, nested objects as `[name.key]`.
fn toml_table(name: &str, table: &serde_json::Map<String, Value>) -> String {
    let mut text = format!("\n[{name}]\n");
    let mut nested = Vec::new();
    for (k, v) in table {
        match v {
            Value::Object(o) => nested.push((k, o)),
            _ => text.push_str(&format!("{k} = {v}\n")),
        }
    }
    for (k, o) in nested {
        text.push_str(&toml_table(&format!("{name}.{k}"), o));
    }
    text
}

#[test]
fn envs_and_benchmarks_print_json() {
    let envs = json_of(&run_ok(saferl().args(["envs", "--json"])));
    let names: Vec<&str> = envs
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["name"].as_str().unwrap())
        .collect();
    assert!(
        names.contains(&"pendulum") && names.contains(&"inverted-pendulum"),
        "{names:?}"
    );
    let pend = envs
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["name"] == "pendulum")
        .unwrap();
    assert_eq!(
        (
            pend["obs_dim"].as_u64(),
            pend["act_dim"].as_u64(),
            pend["horizon"].as_u64()
        ),
        (Some(3), Some(1), Some(200))
    );

    let b = json_of(&run_ok(saferl().args([
        "bench",
        "env",
        "inverted-pendulum",
        "--json",
        "--seconds",
        "0.2",
    ])));
    assert!(b["steps_per_s"].as_f64().unwrap() > 100.0);
    let c = json_of(&run_ok(saferl().args([
        "bench",
        "codec",
        "--json",
        "--seconds",
        "0.2",
    ])));
    assert!(
        c["transitions_1000x17x6"]["decode_mb_per_s"]
            .as_f64()
            .unwrap()
            > 1.0
    );
    let p = json_of(&run_ok(saferl().args([
        "bench",
        "planner",
        "--json",
        "--seconds",
        "0.5",
    ])));
    assert!(p["ms_per_action"].as_f64().unwrap() > 0.0, "{p}");
    assert_eq!(p["settings"]["population"], 100);
    assert_eq!(p["settings"]["horizon"], 5);
}

#[test]
fn launch_prints_one_command_per_role_instance_from_the_role_table() {
    let dir = scratch("cli-launch-print");
    let out = dir.join("run");
    let lines = |config: &str, set: &[&str]| -> Vec<String> {
        let mut args = vec!["launch", config, "--print", "--out", out.to_str().unwrap()];
        for s in set {
            args.extend(["--set", s]);
        }
        let o = run_ok(saferl().args(&args));
        String::from_utf8(o.stdout)
            .unwrap()
            .lines()
            .map(|l| l.split(' ').nth(1).unwrap().to_string())
            .collect()
    };
    // The learner first (it is the rendezvous), then the table's order.
    assert_eq!(
        lines("configs/sac-pendulum.toml", &["run.actors=2"]),
        ["learner", "record", "evaluator", "actor", "actor"]
    );
    assert_eq!(
        lines(
            "configs/loop-td3-pendulum.toml",
            &["record.enabled=false", "run.lockstep=false"]
        ),
        ["learner", "planner", "evaluator", "actor"]
    );
    assert_eq!(
        lines(
            "configs/loop-td3-pendulum.toml",
            &["loop.embedded_planner=false"]
        ),
        ["learner", "record", "evaluator", "actor"]
    );
}

/// A learner whose parameters stop being finite (here by a learning rate of
/// 1e30) publishes none of them and writes no checkpoint of them: the run
/// stops with an error that says so, and every checkpoint it left holds
/// finite numbers.
#[test]
fn a_diverged_learner_stops_and_checkpoints_nothing_non_finite() {
    let dir = scratch("diverged");
    let cfg = small_config(&dir, "diverged", "sac", 3000);
    let out = saferl()
        .args([
            "run",
            cfg.to_str().unwrap(),
            "--quiet",
            "--lockstep",
            "--out",
        ])
        .arg(dir.join("run"))
        .args([
            "--set",
            "agent.actor_lr=1e30",
            "--set",
            "agent.critic_lr=1e30",
            "--set",
            "checkpoint.every_steps=100",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success(),
        "the diverged run reported success:\n{err}"
    );
    assert!(err.contains("no longer finite"), "{err}");
    let checkpoints = dir.join("run/checkpoints");
    assert!(!checkpoints.join("final").exists());
    let mut finite = 0;
    for entry in std::fs::read_dir(&checkpoints)
        .into_iter()
        .flatten()
        .flatten()
    {
        let ck = saferl_core::checkpoint::Checkpoint::load(&entry.path()).unwrap();
        for (name, net) in &ck.nets {
            assert!(
                net.params().iter().all(|x| x.is_finite()),
                "{}: {name} is not finite",
                entry.path().display()
            );
        }
        finite += 1;
    }
    assert!(finite >= 1, "no checkpoint before the divergence:\n{err}");
}

/// A recording with a chunk broken in its middle: `inspect` says so and
/// reads what follows it (the run's last episodes are there).
#[test]
fn inspect_reads_past_a_corrupt_chunk() {
    let dir = scratch("corrupt-chunk");
    let cfg = small_config(&dir, "corrupt-chunk", "sac", 2000);
    run_ok(
        saferl()
            .args(["run", cfg.to_str().unwrap(), "--quiet", "--out"])
            .arg(dir.join("run"))
            .args(["--set", "record.chunk_kib=4"]),
    );
    let path = dir.join("run/recording.mcap");
    let inspect = |p: &std::path::Path| {
        json_of(&run_ok(
            saferl()
                .args(["inspect", p.to_str().unwrap(), "--json", "--plot"])
                .arg(dir.join("p.svg")),
        ))
    };
    let whole = inspect(&path);
    let mut bytes = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let middle = &summary.chunk_indexes[summary.chunk_indexes.len() / 2];
    let end = (middle.chunk_start_offset + middle.chunk_length) as usize;
    for b in &mut bytes[end - 12..end - 4] {
        *b ^= 0x5a;
    }
    let broken = dir.join("broken.mcap");
    std::fs::write(&broken, &bytes).unwrap();
    let read = inspect(&broken);
    assert_eq!(read["skipped"].as_array().unwrap().len(), 1, "{read}");
    let returns = |v: &Value| v["episode_returns"].as_array().unwrap().clone();
    let (all, some) = (returns(&whole), returns(&read));
    assert!(some.len() <= all.len());
    assert_eq!(
        some.last(),
        all.last(),
        "the last episode, after the broken chunk"
    );
}

/// A checkpoint that cannot be written (its disk, a 16 KiB tmpfs, is full)
/// is an error message, not a dead learner: training goes on past each
/// periodic one, the run finishes its budget (its recording, elsewhere,
/// holds every batch), and the learner then fails saying its final state
/// is not saved; no half-written checkpoint is left on the disk.
#[test]
fn a_checkpoint_that_cannot_be_written_does_not_end_the_learner() {
    let dir = scratch("checkpoint-disk-full");
    let cfg = small_config(&dir, "ck-full", "sac", 6000);
    let (run_dir, rec, left) = (dir.join("run"), dir.join("rec.mcap"), dir.join("left.txt"));
    let disk = run_dir.join("checkpoints");
    let script = format!(
        "'{bin}' run '{cfg}' --lockstep --quiet --out '{run}' --set checkpoint.every_steps=1000 \
           --set 'record.path=\"{rec}\"'
         rc=$?; ls -A '{disk}' > '{left}'; exit $rc",
        bin = env!("CARGO_BIN_EXE_saferl"),
        cfg = cfg.display(),
        run = run_dir.display(),
        rec = rec.display(),
        disk = disk.display(),
        left = left.display(),
    );
    let out = with_small_disk(&disk, 16, &script);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success(),
        "a run whose final state is lost failed: {stderr}"
    );
    // One try at each mark (1000, 2000, ..., 6000 env steps; not one at
    // every batch after the first failure), and the final one.
    let periodic = stderr.matches("; learning goes on").count();
    assert_eq!(periodic, 6, "{stderr}");
    assert!(
        stderr.contains("checkpoint final could not be written"),
        "{stderr}"
    );
    assert!(
        !stderr.contains("rejected a payload"),
        "a clean run rejects nothing: {stderr}"
    );
    assert!(
        stderr.contains("the run finished (6000 env steps"),
        "{stderr}"
    );
    let batches = Recording::read(&rec)
        .unwrap()
        .messages
        .iter()
        .filter(|m| m.topic == "saferl/ck-full/exp/0")
        .count();
    assert_eq!(batches, 6000 / 50, "the run went on to its budget");
    let left = std::fs::read_to_string(&left).unwrap();
    assert!(left.trim().is_empty(), "left on the full disk: {left}");
}
