//! Prints the learner benchmark as JSON (the lead wires the same function into
//! `gains bench learner --json`). Threads: `RAYON_NUM_THREADS=1|2`.
//!
//! usage: cargo run --release -p agents --example bench_learner [-- --iters N --no-rss]

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // SAFETY: first statement of main, no other threads yet.
    unsafe { agents::prepare_process() };
    let mut opts = agents::bench::BenchOptions::default();
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--iters" => opts.iters = args.next().ok_or("--iters needs a value")?.parse()?,
            "--no-rss" => opts.rss_transitions = 0,
            other => return Err(format!("unknown argument {other}").into()),
        }
    }
    agents::tune_allocator();
    let dir = std::env::temp_dir().join(format!("agents-bench-{}", std::process::id()));
    let report = agents::bench::run_learner_bench(&opts, &dir)?;
    let _ = std::fs::remove_dir_all(&dir);
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}
