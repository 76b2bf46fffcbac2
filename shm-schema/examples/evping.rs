//! Event ping-pong between two processes: `cargo run --release -p shm-schema --example
//! evping -- socket|futex [N]` prints the round trip's p50 / p99 in microseconds
//! (`socket`: iceoryx2's `ipc::Service`; `futex`: `shm_schema::Ipc`).
use iceoryx2::prelude::*;
use shm_schema::wait;
use std::time::{Duration, Instant};

/// Blocks until `l` is notified.
fn wait_for<S: Service>(l: &iceoryx2::port::listener::Listener<S>) {
    while !wait(l, Duration::from_secs(5)).unwrap() {}
}

fn run<S: Service>(child: bool, n: usize, tag: &str) {
    let node = NodeBuilder::new().create::<S>().unwrap();
    let ev = |name: &str| {
        node.service_builder(&format!("evping/{tag}/{name}").as_str().try_into().unwrap())
            .event()
            .open_or_create()
            .unwrap()
    };
    // The child listens on `a` and answers on `b`; the parent the other way round.
    let (listen, answer) = if child { ("a", "b") } else { ("b", "a") };
    let l = ev(listen).listener_builder().create().unwrap();
    let nt = ev(answer).notifier_builder().create().unwrap();
    if child {
        // Ready: the parent starts once both ends exist.
        while nt.notify().unwrap() == 0 {
            std::thread::sleep(Duration::from_millis(10));
        }
        for _ in 0..=n {
            wait_for(&l);
            nt.notify().unwrap();
        }
        return;
    }
    wait_for(&l);
    let mut v = Vec::with_capacity(n);
    for i in 0..=n {
        let t = Instant::now();
        nt.notify().unwrap();
        wait_for(&l);
        if i > 0 {
            v.push(t.elapsed().as_secs_f64() * 1e6);
        }
    }
    v.sort_by(|x, y| x.partial_cmp(y).unwrap());
    println!("p50 {:.1} us  p99 {:.1} us", v[n / 2], v[n * 99 / 100]);
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let kind = args.get(1).cloned().unwrap_or("socket".into());
    let n: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(20000);
    let child = args.get(3).is_some_and(|s| s == "child");
    let tag = args
        .get(4)
        .cloned()
        .unwrap_or_else(|| format!("{kind}{}", std::process::id()));
    let peer = (!child).then(|| {
        std::process::Command::new(std::env::current_exe().unwrap())
            .args([kind.as_str(), &n.to_string(), "child", &tag])
            .spawn()
            .unwrap()
    });
    match kind.as_str() {
        "socket" => run::<ipc::Service>(child, n, &tag),
        _ => run::<shm_schema::Ipc>(child, n, &tag),
    }
    if let Some(mut c) = peer {
        c.wait().unwrap();
    }
}
