//! Prints the rendering benchmark as JSON (`cargo run --release --example bench_render -- 30`).

fn main() {
    let frames: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(30);
    let r = nfslam_sim::bench::render_bench(frames, 1);
    println!("{}", serde_json::to_string_pretty(&r).unwrap());
}
