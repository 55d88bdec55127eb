//! Steps per second of every registered environment (or the ones named),
//! single and vectorised, as JSON lines: the rapier side of
//! `scripts/bench_gym_envs.py`. Run pinned to one core, e.g.
//! `taskset -c 1 cargo run --release -p saferl-envs --example bench -- 20000 8`.

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let steps: u64 = args.first().and_then(|s| s.parse().ok()).unwrap_or(20_000);
    let n_vec: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(8);
    let names: Vec<String> = if args.len() > 2 {
        args[2..].to_vec()
    } else {
        saferl_envs::names().iter().map(|s| s.to_string()).collect()
    };
    for name in names {
        let single = saferl_envs::bench::steps_per_s(&name, steps, 0, 1).expect("bench");
        let vec = saferl_envs::bench::steps_per_s(&name, steps, 0, n_vec).expect("bench");
        println!(
            "{{\"env\": \"{name}\", \"steps_per_s\": {:.0}, \"episodes\": {}, \"vec\": {{\"n\": {n_vec}, \"steps_per_s\": {:.0}}}}}",
            single.steps_per_s, single.episodes, vec.steps_per_s
        );
    }
}
