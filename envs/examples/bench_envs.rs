//! Prints the throughput of every environment: `cargo run --release -p foresight-envs
//! --example bench_envs [steps] [threads]`.

fn main() {
    let mut args = std::env::args().skip(1);
    let steps = args.next().and_then(|s| s.parse().ok()).unwrap_or(200_000);
    let threads = args.next().and_then(|s| s.parse().ok()).unwrap_or(0);
    println!("{}", foresight_envs::bench::BenchRow::HEADER);
    for info in foresight_envs::registry() {
        println!("{}", foresight_envs::bench::run(info.name, steps, threads));
    }
}
