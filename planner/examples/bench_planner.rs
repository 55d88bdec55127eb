//! `cargo run --release -p saferl-planner --example bench_planner [seconds]`:
//! the JSON of `saferl bench planner --json`, without the CLI.

fn main() {
    let seconds: f64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(3.0);
    if let Some(t) = std::env::args().nth(2).and_then(|s| {
        s.strip_prefix("profile")
            .map(|s| s.parse::<usize>().unwrap_or(1))
    }) {
        // Only the planner with t threads, for `perf record`.
        let r = saferl_planner::bench::time_planner(t, seconds);
        println!("{r:?}");
        return;
    }
    let v = saferl_planner::bench::bench_planner(seconds);
    println!("{}", serde_json::to_string_pretty(&v).unwrap());
}
