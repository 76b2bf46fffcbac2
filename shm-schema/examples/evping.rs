//! Event ping-pong between two processes: `cargo run --release -p shm-schema --example
//! evping -- socket|semaphore [N]` prints the round trip's p50 / p99 in microseconds.
use iceoryx2::prelude::*;
use std::time::{Duration, Instant};

fn run<S: Service>(child: bool, n: usize, tag: &str) {
    let node = NodeBuilder::new().create::<S>().unwrap();
    let ev = |name: &str| {
        node.service_builder(&format!("evping/{tag}/{name}").as_str().try_into().unwrap())
            .event()
            .open_or_create()
            .unwrap()
    };
    let (a, b) = (ev("a"), ev("b"));
    let (l, nt) = if child {
        (
            a.listener_builder().create().unwrap(),
            b.notifier_builder().create().unwrap(),
        )
    } else {
        (
            b.listener_builder().create().unwrap(),
            a.notifier_builder().create().unwrap(),
        )
    };
    let wait = || {
        let mut got = false;
        while !got {
            l.timed_wait(|_| got = true, Duration::from_millis(100))
                .unwrap();
        }
    };
    if child {
        // Ready: the parent starts once both ends exist.
        while nt.notify().unwrap() == 0 {
            std::thread::sleep(Duration::from_millis(10));
        }
        for _ in 0..n + 1 {
            let mut got = false;
            while !got {
                l.timed_wait(|_| got = true, Duration::from_secs(5))
                    .unwrap();
            }
            nt.notify().unwrap();
        }
        return;
    }
    wait();
    let mut v = Vec::with_capacity(n);
    for i in 0..n + 1 {
        let t = Instant::now();
        nt.notify().unwrap();
        let mut got = false;
        while !got {
            l.timed_wait(|_| got = true, Duration::from_secs(5))
                .unwrap();
        }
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
    if !child {
        let me = std::env::current_exe().unwrap();
        let mut c = std::process::Command::new(me)
            .args([kind.as_str(), &n.to_string(), "child", &tag])
            .spawn()
            .unwrap();
        match kind.as_str() {
            "socket" => run::<ipc::Service>(false, n, &tag),
            _ => run::<shm_schema::Ipc>(false, n, &tag),
        }
        c.wait().unwrap();
    } else {
        match kind.as_str() {
            "socket" => run::<ipc::Service>(true, n, &tag),
            _ => run::<shm_schema::Ipc>(true, n, &tag),
        }
    }
}
