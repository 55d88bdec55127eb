//! `saferl bench nn [ALGO]|codec|env NAME`: the figures BENCHMARKS.md quotes.
//!
//! Every measurement runs on the calling thread (one core) for about
//! `--seconds` after a short warm-up.

use std::time::Instant;

use anyhow::{anyhow, Result};
use saferl_core::config::{Config, Registered};
use saferl_core::nn::{gemm, Activation, Mlp, MlpSpec, Strided};
use saferl_core::rng::Rng;
use saferl_learner::reward::Trajectories;
use saferl_learner::{make_agent, Batch, Expert, Learning, ReplayBuffer};
use saferl_wire::{self as wire, TransitionBatch, Weights};
use serde_json::{json, Value};

/// Calls per second over about `seconds`: the mean, and the best of chunks of
/// `chunk` calls (robust to other work on the machine).
fn rates(seconds: f64, chunk: usize, mut f: impl FnMut()) -> (f64, f64) {
    f();
    let start = Instant::now();
    let (mut n, mut best) = (0u64, 0.0f64);
    while start.elapsed().as_secs_f64() < seconds {
        let t = Instant::now();
        for _ in 0..chunk {
            f();
        }
        n += chunk as u64;
        best = best.max(chunk as f64 / t.elapsed().as_secs_f64());
    }
    (n as f64 / start.elapsed().as_secs_f64(), best)
}

/// Run `f` repeatedly for about `seconds` (after one call to warm up); returns calls per second.
fn rate(seconds: f64, mut f: impl FnMut()) -> f64 {
    f();
    let start = Instant::now();
    let mut n = 0u64;
    while start.elapsed().as_secs_f64() < seconds {
        f();
        n += 1;
    }
    n as f64 / start.elapsed().as_secs_f64()
}

pub fn bench(
    what: &str,
    name: Option<&str>,
    json_out: bool,
    vec: usize,
    seconds: f64,
) -> Result<()> {
    let value = match what {
        "nn" => bench_nn(name, seconds)?,
        "codec" => bench_codec(seconds),
        "planner" => saferl_planner::bench::bench_planner(seconds),
        "env" => {
            let name = name.ok_or_else(|| {
                anyhow!("bench env needs an environment name, e.g. saferl bench env pendulum")
            })?;
            bench_env(name, vec, seconds)?
        }
        other => {
            return Err(anyhow!(
                "bench {other:?}: allowed values are nn, codec, env, planner"
            ))
        }
    };
    if json_out {
        say!("{}", serde_json::to_string_pretty(&value)?);
    } else {
        print_flat("", &value);
    }
    Ok(())
}

fn print_flat(prefix: &str, v: &Value) {
    match v {
        Value::Object(m) => {
            for (k, x) in m {
                let p = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                print_flat(&p, x);
            }
        }
        Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                print_flat(&format!("{prefix}[{i}]"), x);
            }
        }
        Value::Number(n) => match n.as_f64() {
            Some(f) if f.fract() != 0.0 => say!("{prefix}: {f:.3}"),
            _ => say!("{prefix}: {n}"),
        },
        other => say!("{prefix}: {other}"),
    }
}

/// matrixmultiply's sgemm at (m, k, n), GFLOP/s (best of chunks: the machine's rate).
pub fn sgemm_gflops(m: usize, k: usize, n: usize, seconds: f64) -> f64 {
    let a = vec![0.5f32; m * k];
    let b = vec![0.25f32; k * n];
    let mut c = vec![0.0f32; m * n];
    let (_, best) = rates(seconds, 10, || {
        gemm(
            1.0,
            &a,
            Strided::row_major(m, k),
            &b,
            Strided::row_major(k, n),
            0.0,
            &mut c,
            Strided::row_major(m, n),
        );
    });
    best * 2.0 * (m * k * n) as f64 / 1e9
}

fn agent_config(algo: &str, hidden: &[usize]) -> Config {
    let mut text = format!(
        "[run]\nname = \"bench\"\nenv_steps = 1\n[env]\nname = \"pendulum\"\n[agent]\nalgo = \"{algo}\"\nhidden = {hidden:?}\nbatch_size = 256\n"
    );
    // Reward learning checks for expert data; the benchmark makes its own.
    text.push_str("[expert]\npath = \"bench-expert.mcap\"\n");
    Config::from_toml(&text, &[], Registered::default()).expect("a valid benchmark config")
}

/// Updates per second of one algorithm at (obs_dim, act_dim), 256x256 networks, batch 256.
fn bench_update(algo: &str, obs_dim: usize, act_dim: usize, seconds: f64, peak: f64) -> Value {
    let cfg = agent_config(algo, &[256, 256]);
    let mut rng = Rng::new(0);
    let (Learning::OffPolicy(mut agent) | Learning::Imitation(mut agent)) =
        make_agent(&cfg, obs_dim, act_dim, &mut rng).expect("a registered algorithm")
    else {
        panic!("{algo}: the update benchmark times off-policy minibatch updates");
    };
    let mut buffer = ReplayBuffer::new(obs_dim, act_dim, 10_000);
    let (mut o, mut a, mut no) = (vec![0.0; obs_dim], vec![0.0; act_dim], vec![0.0; obs_dim]);
    for _ in 0..10_000 {
        rng.fill_normal(&mut o, 1.0);
        rng.fill_normal(&mut no, 1.0);
        for x in a.iter_mut() {
            *x = rng.uniform_f32(-1.0, 1.0);
        }
        buffer.push(&o, &a, rng.normal_f32(), 0.0, &no, rng.uniform() < 0.01);
    }
    let mut batch = Batch::new();
    // Time the gradient steps alone; sampling is reported separately.
    buffer.sample(256, &mut rng, &mut batch);
    let (ups, best) = rates(seconds, 10, || {
        agent.update(&batch, &mut rng);
    });
    let sample_per_s = rate(seconds.min(1.0), || {
        buffer.sample(256, &mut rng, &mut batch)
    });
    let flops = agent.flops_per_update(256);
    let gflops = ups * flops / 1e9;
    json!({
        "obs_dim": obs_dim,
        "act_dim": act_dim,
        "hidden": [256, 256],
        "batch": 256,
        "updates_per_s": ups,
        "best_updates_per_s": best,
        "ms_per_update": 1e3 / ups,
        "gflop_per_update": flops / 1e9,
        "gflops": gflops,
        "best_gflops": best * flops / 1e9,
        "fraction_of_sgemm": gflops / peak,
        "best_fraction_of_sgemm": best * flops / 1e9 / peak,
        "buffer_samples_per_s": sample_per_s,
    })
}

/// One reward update of a reward-learning algorithm (f-IRL's thesis
/// Algorithm 2 reward side, or a baseline's) with its default settings at
/// hopper's size: 4 expert episodes and the learner's 100 kept agent
/// trajectories of 1000 random 11-d states (3-d actions).
fn bench_reward_update(algo: &str, seconds: f64, peak: f64) -> Value {
    let (obs_dim, horizon) = (11, 1000);
    let cfg = agent_config(algo, &[256, 256]);
    let mut rng = Rng::new(0);
    let Learning::RewardLearning { mut reward, .. } =
        make_agent(&cfg, obs_dim, 3, &mut rng).expect("a registered algorithm")
    else {
        panic!("{algo}: the reward benchmark times reward-learning updates");
    };
    let mut episodes = |n: usize| -> Vec<TransitionBatch> {
        (0..n as u64)
            .map(|e| {
                let mut b = TransitionBatch::new(0, obs_dim, 3);
                let mut s = vec![0.0f32; obs_dim];
                for t in 0..horizon {
                    rng.fill_normal(&mut s, 1.0);
                    b.push(&s, &[0.0; 3], 0.0, 0.0, &s, false, t + 1 == horizon, e, 0);
                }
                b
            })
            .collect()
    };
    let expert = Expert::from_batches(&episodes(4), None).expect("expert episodes");
    let mut agent = Trajectories::new(obs_dim, 100);
    for b in episodes(100) {
        agent.observe(&b);
    }
    // The agent's replay holds its 100 trajectories' transitions (AIRL's
    // discriminator draws from it).
    let learner = saferl_learner::reward::StandIn::new(obs_dim, 3)
        .with_transitions(&episodes(100), 100 * horizon);
    let data = learner.data(&expert, &agent);
    let per_s = rate(seconds, || {
        reward.update(&data, &mut rng);
    });
    let flops = reward.flops_per_update(horizon);
    json!({
        "obs_dim": obs_dim,
        "trajectory_states": horizon,
        "seconds_per_update": 1.0 / per_s,
        "gflop_per_update": flops / 1e9,
        "gflops": per_s * flops / 1e9,
        "fraction_of_sgemm": per_s * flops / 1e9 / peak,
    })
}

/// sgemm, acting latency and every algorithm's update; `only` names one
/// algorithm to time alone (after the sgemm rate its fractions are quoted against).
fn bench_nn(only: Option<&str>, seconds: f64) -> Result<Value> {
    if let Some(name) = only {
        if !saferl_learner::ALGORITHMS.iter().any(|a| a.name == name) {
            let names: Vec<&str> = saferl_learner::ALGORITHMS.iter().map(|a| a.name).collect();
            return Err(anyhow!(
                "bench nn {name:?}: allowed values are {}",
                names.join(", ")
            ));
        }
    }
    let shapes = [
        (256, 256, 256),
        (256, 4, 256),
        (1, 256, 256),
        (200, 200, 400),
    ];
    let sgemm: Vec<Value> = shapes
        .iter()
        .map(|&(m, k, n)| json!({"m": m, "k": k, "n": n, "gflops": sgemm_gflops(m, k, n, seconds / 2.0)}))
        .collect();
    let peak = sgemm[0]["gflops"].as_f64().unwrap();
    // Acting latency: one observation through a 256x256 policy.
    let mut rng = Rng::new(1);
    let net: Mlp = Mlp::new(
        MlpSpec::new(
            vec![17, 256, 256, 12],
            Activation::Relu,
            Activation::Identity,
        ),
        &mut rng,
    );
    let mut tape = net.new_tape();
    let x = nalgebra::DMatrix::from_element(17, 1, 0.1f32);
    let fwd = rate(seconds / 2.0, || {
        net.forward(&mut tape, &x);
    });
    let mut out = json!({
        "sgemm_gflops": peak,
        "sgemm": sgemm,
        "policy_forward_batch1_us": 1e6 / fwd,
    });
    // Every off-policy algorithm's update, at Pendulum's and HalfCheetah's sizes.
    for a in saferl_learner::ALGORITHMS {
        if only.is_some_and(|name| name != a.name) {
            continue;
        }
        if matches!(
            a.schedule,
            saferl_learner::Schedule::OffPolicy | saferl_learner::Schedule::Imitation
        ) {
            out[a.name] = bench_update(a.name, 3, 1, seconds, peak);
            out[format!("{}_17x6", a.name)] = bench_update(a.name, 17, 6, seconds, peak);
        }
        if a.schedule == saferl_learner::Schedule::RewardLearning {
            out[a.name] = bench_reward_update(a.name, seconds, peak);
        }
        if a.schedule == saferl_learner::Schedule::OnPolicy {
            // PPO at SB3's sizes; the thesis's safe methods with their 3 x 256
            // policies at Safety Gym's point-goal1 sizes (60-d observation).
            let (hidden, sizes): (&[usize], &[(usize, usize)]) = match a.name {
                "ppo" => (&[64, 64], &[(3, 1), (17, 6)]),
                _ => (&[256, 256, 256], &[(60, 2)]),
            };
            for (i, &(od, ad)) in sizes.iter().enumerate() {
                let key = match i {
                    0 => a.name.to_string(),
                    _ => format!("{}_{od}x{ad}", a.name),
                };
                out[key] = bench_improvement(a.name, hidden, od, ad, seconds, peak);
            }
        }
    }
    Ok(out)
}

/// One on-policy improvement on a rollout of the algorithm's default
/// length drawn from its own policy (tanh networks of `hidden`), in
/// trajectories of 200 steps.
fn bench_improvement(
    algo: &str,
    hidden: &[usize],
    obs_dim: usize,
    act_dim: usize,
    seconds: f64,
    peak: f64,
) -> Value {
    let text = format!(
        "[run]\nname = \"bench\"\nenv_steps = 1\n[env]\nname = \"pendulum\"\n[agent]\nalgo = \"{algo}\"\nhidden = {hidden:?}\nactivation = \"tanh\"\nwarmup_steps = 0\n"
    );
    let registered = Registered {
        envs: &[],
        algos: &saferl_learner::agent::tables(),
    };
    let cfg = Config::from_toml(&text, &[], registered).expect("a valid benchmark config");
    let mut rng = Rng::new(0);
    let Learning::OnPolicy(mut agent) =
        make_agent(&cfg, obs_dim, act_dim, &mut rng).expect("a registered algorithm")
    else {
        panic!("{algo}: the improvement benchmark times on-policy updates");
    };
    let n = agent.rollout_steps() as usize;
    let (net, head) = agent.policy();
    let mut policy = saferl_core::policy::Policy::new(net.clone(), head, 1).expect("a policy");
    let mut r = saferl_learner::rollout::Rollout {
        obs: nalgebra::DMatrix::zeros(obs_dim, n),
        next_obs: nalgebra::DMatrix::zeros(obs_dim, n),
        action: nalgebra::DMatrix::zeros(act_dim, n),
        ..Default::default()
    };
    rng.fill_normal(r.obs.as_mut_slice(), 1.0);
    rng.fill_normal(r.next_obs.as_mut_slice(), 1.0);
    r.behaviour_logp = vec![0.0; n];
    let obs = r.obs.as_slice().to_vec();
    policy.act_logp(
        &obs,
        &mut rng,
        r.action.as_mut_slice(),
        &mut r.behaviour_logp,
    );
    r.reward = (0..n).map(|_| rng.normal_f32()).collect();
    r.cost = vec![0.0; n];
    r.terminated = vec![0.0; n];
    r.segment_end = (0..n).map(|i| i % 200 == 199).collect();
    r.episode_start = (0..n).map(|i| i % 200 == 0).collect();
    r.episode_end = r.segment_end.clone();
    let (ips, best) = rates(seconds, 1, || {
        agent.update(&r, &mut rng);
    });
    let flops = agent.flops_per_update(0);
    json!({
        "obs_dim": obs_dim,
        "act_dim": act_dim,
        "hidden": hidden,
        "rollout_steps": n,
        "improvements_per_s": ips,
        "ms_per_improvement": 1e3 / ips,
        "best_ms_per_improvement": 1e3 / best,
        "gflop_per_improvement": flops / 1e9,
        "gflops": ips * flops / 1e9,
        "fraction_of_sgemm": ips * flops / 1e9 / peak,
    })
}

fn bench_codec(seconds: f64) -> Value {
    let mut rng = Rng::new(2);
    let (od, ad, n) = (17, 6, 1000);
    let mut b = TransitionBatch::new(0, od, ad);
    let (mut o, mut a, mut no) = (vec![0.0; od], vec![0.0; ad], vec![0.0; od]);
    for i in 0..n {
        rng.fill_normal(&mut o, 1.0);
        rng.fill_normal(&mut a, 1.0);
        rng.fill_normal(&mut no, 1.0);
        b.push(&o, &a, 1.0, 0.0, &no, false, i == n - 1, 3, 7);
    }
    let spec = MlpSpec::new(
        vec![17, 256, 256, 12],
        Activation::Relu,
        Activation::Identity,
    );
    let net: Mlp = Mlp::new(spec.clone(), &mut rng);
    let w = Weights {
        net: "actor".into(),
        version: 1,
        learner: 7,
        spec,
        params: net.params().to_vec(),
        head: None,
        trained_steps: 0,
        updates: 0,
    };
    let measure = |bytes: Vec<u8>, enc: &dyn Fn() -> Vec<u8>, dec: &dyn Fn(&[u8]) -> bool| {
        let size = bytes.len();
        let e = rate(seconds / 2.0, || {
            std::hint::black_box(enc());
        });
        let d = rate(seconds / 2.0, || {
            assert!(dec(&bytes));
        });
        json!({
            "bytes": size,
            "encode_per_s": e, "encode_mb_per_s": e * size as f64 / 1e6,
            "decode_per_s": d, "decode_mb_per_s": d * size as f64 / 1e6,
        })
    };
    json!({
        "transitions_1000x17x6": measure(
            wire::encode(&b),
            &|| wire::encode(&b),
            &|x| wire::decode::<TransitionBatch>(x).is_ok(),
        ),
        "weights_17_256_256_12": measure(
            wire::encode(&w),
            &|| wire::encode(&w),
            &|x| wire::decode::<Weights>(x).is_ok(),
        ),
    })
}

/// Env steps per second on one core: pre-generated random actions, resets
/// included (saferl_envs::bench, calibrated to last about `seconds`).
pub fn bench_env(name: &str, copies: usize, seconds: f64) -> Result<Value> {
    let probe = saferl_envs::bench::steps_per_s(name, 1000, 0, copies).map_err(|e| anyhow!(e))?;
    let steps = ((probe.steps_per_s * seconds) as u64).max(1000);
    let b = saferl_envs::bench::steps_per_s(name, steps, 0, copies).map_err(|e| anyhow!(e))?;
    Ok(json!({
        "env": name,
        "copies": copies,
        "steps": b.steps,
        "episodes": b.episodes,
        "wall_s": b.wall_s,
        "steps_per_s": b.steps_per_s,
    }))
}
