//! `cargo run --release -p saferl-planner --example bench_planner [seconds]`:
//! the JSON of `saferl bench planner --json`, without the CLI.

fn main() {
    let seconds: f64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(3.0);
    if std::env::args().nth(2).as_deref() == Some("profile") {
        // Only the one-thread planner, for `perf record`.
        let r = saferl_planner::bench::time_planner(1, seconds);
        println!("{r:?}");
        return;
    }
    let v = saferl_planner::bench::bench_planner(seconds);
    println!("{}", serde_json::to_string_pretty(&v).unwrap());
}
