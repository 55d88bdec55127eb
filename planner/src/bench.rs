//! `saferl bench planner`: milliseconds per planned action at the thesis's
//! settings, the GEMM rate that achieves, and the same with two threads.
//!
//! The work: population 100 + 5 actor trajectories, 20 elites, 5
//! iterations, horizon 5, 4 particles per sequence through each of 5 elite
//! members (of 7) of 4 x 200 SiLU, terminal value min(Q1, Q2) of twin
//! 256 x 256 critics at pi(s_H) of a 256 x 256 SAC actor, 17-dim state,
//! 6-dim action (HalfCheetah's sizes). Networks are random; the timing does
//! not depend on their values.

use std::time::Instant;

use saferl_core::nn::ensemble::{Ensemble, EnsembleConfig, PackedEnsemble};
use saferl_core::nn::packed::simd_kernel;
use saferl_core::nn::{gemm, Activation, Mlp, MlpSpec, Strided};
use saferl_core::rng::Rng;
use saferl_wire::{PolicyHead, Weights};
use serde_json::{json, Value};
use std::sync::Arc;

use crate::config::{PlannerConfig, Propagation, TerminalValue};
use crate::nets::{ActorNet, Dynamics, PackedPolicy, PackedValue, ValueNet};
use crate::plan::{Known, Nets, Plan, Planner, Query};

pub use crate::plan::thread_cpu_s;

/// Timing of repeated calls over about `seconds`, in chunks of `chunk` calls.
#[derive(Clone, Copy, Debug)]
pub struct Rates {
    /// Calls per wall second over the whole run.
    pub mean: f64,
    /// The best chunk, per wall second (the machine's rate when other work shares it).
    pub best: f64,
    /// The best chunk per second of this thread's CPU time.
    pub best_cpu: f64,
}

pub fn rates(seconds: f64, chunk: usize, mut f: impl FnMut()) -> Rates {
    f();
    let start = Instant::now();
    let (mut n, mut best, mut best_cpu) = (0u64, 0.0f64, 0.0f64);
    while start.elapsed().as_secs_f64() < seconds {
        let (t, c) = (Instant::now(), thread_cpu_s());
        for _ in 0..chunk {
            f();
        }
        n += chunk as u64;
        best = best.max(chunk as f64 / t.elapsed().as_secs_f64());
        best_cpu = best_cpu.max(chunk as f64 / (thread_cpu_s() - c).max(1e-9));
    }
    Rates {
        mean: n as f64 / start.elapsed().as_secs_f64(),
        best,
        best_cpu,
    }
}

/// matrixmultiply's sgemm (through `nn::gemm`) at m = k = n = 256, best of
/// chunks, GFLOP/s: the single-core rate `saferl bench nn` reports.
/// Returns (best-chunk wall rate, best-chunk CPU-time rate).
pub fn sgemm_gflops(seconds: f64) -> (f64, f64) {
    let n = 256;
    let a = vec![0.5f32; n * n];
    let b = vec![0.25f32; n * n];
    let mut c = vec![0.0f32; n * n];
    let s = Strided::row_major(n, n);
    let r = rates(seconds, 10, || gemm(1.0, &a, s, &b, s, 0.0, &mut c, s));
    let flop = 2.0 * (n * n * n) as f64 / 1e9;
    (r.best * flop, r.best_cpu * flop)
}

fn weights(net: &str, spec: MlpSpec, head: Option<PolicyHead>, rng: &mut Rng) -> Weights {
    let mlp: Mlp = Mlp::new(spec.clone(), rng);
    Weights {
        net: net.into(),
        version: 1,
        learner: 7,
        spec,
        params: mlp.params().to_vec(),
        head,
        trained_steps: 0,
        updates: 0,
    }
}

/// The thesis-sized networks, random.
pub fn thesis_nets(obs_dim: usize, act_dim: usize, seed: u64) -> Nets {
    let mut rng = Rng::new(seed);
    let ens = Ensemble::new(obs_dim, act_dim, false, EnsembleConfig::default(), &mut rng);
    let model: Arc<dyn Dynamics> = Arc::new(PackedEnsemble::from_ensemble(&ens, 1));
    let relu = Activation::Relu;
    let actor = weights(
        "actor",
        MlpSpec::new(
            vec![obs_dim, 256, 256, 2 * act_dim],
            relu,
            Activation::Identity,
        ),
        Some(PolicyHead::SquashedGaussian {
            log_std_min: -20.0,
            log_std_max: 2.0,
        }),
        &mut rng,
    );
    let actor: Arc<dyn ActorNet> =
        Arc::new(PackedPolicy::from_weights(&actor, obs_dim, false).unwrap());
    let q = |name: &str, rng: &mut Rng| -> Arc<dyn ValueNet> {
        let w = weights(
            name,
            MlpSpec::new(
                vec![obs_dim + act_dim, 256, 256, 1],
                relu,
                Activation::Identity,
            ),
            None,
            rng,
        );
        Arc::new(PackedValue::from_weights(&w, obs_dim, act_dim).unwrap())
    };
    let q1 = q("q1", &mut rng);
    let q2 = q("q2", &mut rng);
    Nets {
        model,
        actor: Some(actor),
        values: [Some(q1), Some(q2)],
    }
}

/// The benchmark's planner settings with `threads` threads.
pub fn thesis_config(threads: usize) -> PlannerConfig {
    PlannerConfig {
        horizon: 5,
        population: 100,
        actor_trajectories: 5,
        elites: 20,
        iterations: 5,
        particles: 4,
        propagation: Propagation::AllMembers,
        terminal_value: TerminalValue::Policy,
        value_heads: 2,
        threads,
        ..Default::default()
    }
}

/// One planner's timing at `threads` threads.
#[derive(Clone, Copy, Debug)]
pub struct PlannerTiming {
    pub rates: Rates,
    pub gflop_per_action: f64,
    /// CPU ms per action of the calling thread (shard 0 plus the serial
    /// CEM bookkeeping) and of the busiest other thread: with both cores
    /// free, the wall time per action is about their maximum.
    pub main_cpu_ms: f64,
    pub worker_cpu_ms: f64,
}

pub fn time_planner(threads: usize, seconds: f64) -> PlannerTiming {
    let (od, ad) = (17, 6);
    let nets = thesis_nets(od, ad, 1);
    let mut planner =
        Planner::new(thesis_config(threads), od, ad, &Known::default).expect("valid config");
    let mut rng = Rng::new(5);
    let mut obs = vec![0.0f32; od];
    rng.fill_normal(&mut obs, 1.0);
    let mut plans = vec![Plan::default()];
    let mut step = 0u64;
    let mut act = |planner: &mut Planner| {
        let q = Query {
            actor: 0,
            env_index: 0,
            episode: 0,
            step,
            obs: &obs,
            explore: true,
        };
        planner.plan(&nets, &[q], &mut plans);
        step += 1;
    };
    act(&mut planner);
    let (main0, shards0, n0) = (
        thread_cpu_s(),
        planner.shard_cpu_seconds(),
        planner.stats().queries,
    );
    let rates = rates(seconds, 2, || act(&mut planner));
    let actions = (planner.stats().queries - n0) as f64;
    let shards = planner.shard_cpu_seconds();
    let worker = (1..shards.len())
        .map(|w| shards[w] - shards0[w])
        .fold(0.0, f64::max);
    let stats = planner.stats();
    PlannerTiming {
        rates,
        gflop_per_action: stats.flops / stats.queries as f64 / 1e9,
        main_cpu_ms: 1e3 * (thread_cpu_s() - main0) / actions,
        worker_cpu_ms: 1e3 * worker / actions,
    }
}

/// The JSON `saferl bench planner --json` prints.
pub fn bench_planner(seconds: f64) -> Value {
    let (peak, peak_cpu) = sgemm_gflops(seconds.min(2.0));
    let one = time_planner(1, seconds);
    let two = time_planner(2, seconds);
    let gflop = one.gflop_per_action;
    let cfg = thesis_config(1);
    let ms = |rate: f64| 1e3 / rate;
    let (r1, r2) = (one.rates, two.rates);
    json!({
        "ms_per_action": ms(r1.best),
        "mean_ms_per_action": ms(r1.mean),
        "cpu_ms_per_action": ms(r1.best_cpu),
        "gflop_per_action": gflop,
        "gflops": gflop * r1.best,
        "cpu_gflops": gflop * r1.best_cpu,
        "sgemm_gflops": peak,
        "sgemm_cpu_gflops": peak_cpu,
        "fraction_of_sgemm": gflop * r1.best / peak,
        "cpu_fraction_of_sgemm": gflop * r1.best_cpu / peak_cpu,
        "kernel": simd_kernel(),
        "two_threads": {
            "ms_per_action": ms(r2.best),
            "mean_ms_per_action": ms(r2.mean),
            "gflops": gflop * r2.best,
            "speedup": r2.best / r1.best,
            "mean_speedup": r2.mean / r1.mean,
            // Busy CPU time per action of each thread: a speedup that does
            // not depend on other processes leaving the second core free.
            "main_thread_cpu_ms": two.main_cpu_ms,
            "worker_thread_cpu_ms": two.worker_cpu_ms,
            "cpu_bound_speedup": one.main_cpu_ms / two.main_cpu_ms.max(two.worker_cpu_ms),
        },
        "settings": {
            "population": cfg.population,
            "actor_trajectories": cfg.actor_trajectories,
            "elites": cfg.elites,
            "iterations": cfg.iterations,
            "horizon": cfg.horizon,
            "particles": cfg.particles,
            "members": 5,
            "member_layers": [23, 200, 200, 200, 200, 36],
            "actor_layers": [17, 256, 256, 12],
            "critic_layers": [23, 256, 256, 1],
            "value_heads": 2,
            "obs_dim": 17,
            "act_dim": 6,
        },
    })
}
