//! Micro-benchmark of the fused ops at the learner's shapes (batch 256, hidden 256):
//! thread CPU time per call, so other load on the machine matters less.
//!
//! usage: cargo run --release -p agents --example bench_ops

use agents::bench::thread_cpu_seconds;
use agents::ops;
use candle_core::{Device, Tensor, Var};

fn time(name: &str, n: usize, mut f: impl FnMut()) {
    f();
    let t = thread_cpu_seconds();
    for _ in 0..n {
        f();
    }
    let per = (thread_cpu_seconds() - t) / n as f64;
    println!("{name:<32} {:>9.1} us", per * 1e6);
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // SAFETY: first statement of main, no other threads yet.
    unsafe { agents::prepare_process() };
    agents::tune_allocator();
    let dev = Device::Cpu;
    let x = Var::from_vec(
        (0..256 * 256)
            .map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0)
            .collect(),
        (256, 256),
        &dev,
    )?;
    let p = Var::from_vec(
        (0..3 * 256)
            .map(|i| 1.0 + (i % 13) as f32 / 100.0)
            .collect(),
        (3, 256),
        &dev,
    )?;
    let w = Var::from_vec(
        (0..256 * 256)
            .map(|i| ((i * 31) % 97) as f32 / 970.0)
            .collect(),
        (256, 256),
        &dev,
    )?;
    time("ln_silu fwd [256,256]", 200, || {
        std::hint::black_box(ops::ln_silu(x.as_tensor(), p.as_tensor()).unwrap());
    });
    let xs = x.as_tensor().flatten_all()?.to_vec1::<f32>()?;
    let ps = p.as_tensor().flatten_all()?.to_vec1::<f32>()?;
    let mut out = vec![0.0f32; 256 * 256];
    time("ln_silu_slices fwd (no candle)", 500, || {
        ops::ln_silu_slices(&xs, &ps, 256, &mut out);
        std::hint::black_box(&out);
    });
    time("ln_silu fwd+bwd [256,256]", 200, || {
        let y = ops::ln_silu(x.as_tensor(), p.as_tensor()).unwrap();
        std::hint::black_box(y.sum_all().unwrap().backward().unwrap());
    });
    time("matmul [256,256]x[256,256]", 200, || {
        std::hint::black_box(x.as_tensor().matmul(w.as_tensor()).unwrap());
    });
    let z = Var::from_vec(
        (0..256 * 50).map(|i| (i % 17) as f32 - 8.0).collect(),
        (256, 50),
        &dev,
    )?;
    let y = Tensor::from_vec(
        (0..256 * 46).map(|i| (i % 23) as f32 - 11.0).collect(),
        (256, 46),
        &dev,
    )?;
    time("quantile_huber fwd [256,50]x46", 200, || {
        std::hint::black_box(ops::quantile_huber(z.as_tensor(), &y, 25, 10.0).unwrap());
    });
    time("add [256,256]", 200, || {
        std::hint::black_box((x.as_tensor() + w.as_tensor()).unwrap());
    });
    Ok(())
}
